"""Records -> NatNet 3.x / 4.x packets: the inverse of :mod:`drivers.natnet.parse`.

Written from the documented layout (fact sheet ``shared/protocols/natnet.md`` sections 3-5 and 7), not
from any vendor code. Used by the Motive-like emulator, by the client for its requests, and by the tests
(``parse_frame(build_frame(f, v), v) == f`` for every frame ``f`` that version ``v`` can carry).

Builders raise ``ValueError`` for content the chosen version cannot carry (assets before 4.1, a
precision timestamp in 3.x, an orientation offset before 4.2, ...). Pure functions; a 1-body frame
takes a few microseconds.
"""

from __future__ import annotations

import socket
import struct
from collections.abc import Sequence

from drivers.natnet.records import (
    DATASET_MARKER_SET,
    DATASET_RIGID_BODY,
    DATASET_SKELETON,
    SENDER_NAME_BYTES,
    AnalogData,
    FrameOfData,
    LabeledMarkerData,
    MarkerSetDescription,
    ModelDefinitions,
    OtherDescription,
    RigidBodyData,
    RigidBodyDescription,
    ServerInfo,
    SkeletonDescription,
    is_known_version,
    version_str,
)

_HEADER = struct.Struct("<HH")
_I32 = struct.Struct("<i")
_RB = struct.Struct("<i3f4ffH")
_MARKER = struct.Struct("<i3ffHf")
_TRAILER = struct.Struct("<IIdQQQ")
_PRECISION = struct.Struct("<II")
_END = struct.Struct("<Hi")
_SERVER_TAIL = struct.Struct("<QHB")
_RB_DESC_HEAD = struct.Struct("<ii3f")

MAX_PAYLOAD_BYTES = 0xFFFF
"""The header's uint16 payload count: the largest payload one message can announce."""


def _check_version(version: tuple[int, ...]) -> tuple[int, int]:
    if not is_known_version(version):
        raise ValueError(f"NatNet {version_str(version)} is not a layout this builder knows")
    return int(version[0]), int(version[1])


def build_packet(message_id: int, payload: bytes = b"") -> bytes:
    """Header (uint16 id, uint16 payload bytes) + payload: one datagram."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"payload of {len(payload)} bytes does not fit the uint16 length field")
    return _HEADER.pack(message_id, len(payload)) + payload


def _name_block(name: str) -> bytes:
    raw = name.encode("utf-8")[: SENDER_NAME_BYTES - 1]
    return raw.ljust(SENDER_NAME_BYTES, b"\0")


def _version_bytes(version: Sequence[int]) -> bytes:
    return bytes([*version, 0, 0, 0, 0][:4])


def build_server_info(info: ServerInfo) -> bytes:
    """NAT_SERVERINFO payload: 279 bytes (264, the NatNet 2.x form, when the connection fields are None)."""
    head = _name_block(info.application) + _version_bytes(info.application_version)
    head += _version_bytes(info.natnet_version)
    if info.clock_frequency_hz is None:
        return head
    group = socket.inet_aton(info.multicast_group or "0.0.0.0")
    tail = _SERVER_TAIL.pack(info.clock_frequency_hz, info.data_port or 0, 1 if info.multicast else 0)
    return head + tail + group


def build_connect(
    name: str = "teleopd",
    client_version: Sequence[int] = (0, 1, 0, 0),
    natnet_version: Sequence[int] = (4, 1, 0, 0),
    requested_version: Sequence[int] = (0, 0, 0, 0),
) -> bytes:
    """NAT_CONNECT payload (269 bytes): sSender, 'subscribed data only' = 0, the requested bitstream
    version (all zero: the server's own) (fact sheet section 3)."""
    return (
        _name_block(name)
        + _version_bytes(client_version)
        + _version_bytes(natnet_version)
        + b"\0"
        + _version_bytes(requested_version)
    )


def build_text(text: str) -> bytes:
    """A NUL-terminated UTF-8 string payload (NAT_REQUEST, NAT_MESSAGESTRING, string NAT_RESPONSE)."""
    return text.encode("utf-8") + b"\0"


def build_echo_request(token: int) -> bytes:
    """NAT_ECHOREQUEST payload: the 8-byte client token."""
    return struct.pack("<Q", token & 0xFFFFFFFFFFFFFFFF)


def build_echo_response(token: int, server_ticks: int) -> bytes:
    """NAT_ECHORESPONSE payload: the token, then the server's uint64 clock ticks at receipt."""
    return struct.pack("<QQ", token & 0xFFFFFFFFFFFFFFFF, server_ticks & 0xFFFFFFFFFFFFFFFF)


def build_request_modeldef(mask: int | None = None) -> bytes:
    """NAT_REQUEST_MODELDEF payload: empty, or a 4-byte dataset type mask (bit n = type n)."""
    return b"" if mask is None else _I32.pack(mask)


# ---- frames --------------------------------------------------------------------------------------
def _floats(values: Sequence[float]) -> bytes:
    return struct.pack(f"<{len(values)}f", *values)


def _bodies(bodies: Sequence[RigidBodyData]) -> bytes:
    return b"".join(_RB.pack(*b) for b in bodies)


def _markers(markers: Sequence[LabeledMarkerData]) -> bytes:
    return b"".join(_MARKER.pack(*m) for m in markers)


def _analog(items: Sequence[AnalogData]) -> bytes:
    out = []
    for item in items:
        out.append(_I32.pack(item.id) + _I32.pack(len(item.channels)))
        for channel in item.channels:
            out.append(_I32.pack(len(channel)) + _floats(channel))
    return b"".join(out)


def _section(count: int, body: bytes, sized: bool) -> bytes:
    return _I32.pack(count) + (_I32.pack(len(body)) if sized else b"") + body


def build_frame(frame: FrameOfData, version: tuple[int, ...]) -> bytes:
    """NAT_FRAMEOFDATA payload of NatNet ``version`` (fact sheet section 5), sizes filled in for 4.1+."""
    major, minor = _check_version(version)
    sized = (major, minor) >= (4, 1)
    if frame.assets and not sized:
        raise ValueError(f"assets cannot be carried by NatNet {major}.{minor} frames (4.1+ only)")
    if frame.precision_timestamp is not None and major < 4:
        raise ValueError("a precision timestamp cannot be carried by NatNet 3.x frames")
    if frame.precision_timestamp is None and sized:
        raise ValueError("NatNet 4.1+ frames always carry the precision timestamp: use (0, 0) for none")
    parts = [_I32.pack(frame.frame_number)]
    sets = b"".join(
        s.name.encode("utf-8") + b"\0" + _I32.pack(len(s.positions_m) // 3) + _floats(s.positions_m)
        for s in frame.marker_sets
    )
    parts.append(_section(len(frame.marker_sets), sets, sized))
    unlabeled = frame.unlabeled_markers_m
    parts.append(_section(len(unlabeled) // 3, _floats(unlabeled), sized))
    parts.append(_section(len(frame.rigid_bodies), _bodies(frame.rigid_bodies), sized))
    skeletons = b"".join(
        _I32.pack(s.id) + _I32.pack(len(s.bones)) + _bodies(s.bones) for s in frame.skeletons
    )
    parts.append(_section(len(frame.skeletons), skeletons, sized))
    if sized:
        assets = b"".join(
            _I32.pack(a.id)
            + _I32.pack(len(a.rigid_bodies))
            + _bodies(a.rigid_bodies)
            + _I32.pack(len(a.markers))
            + _markers(a.markers)
            for a in frame.assets
        )
        parts.append(_section(len(frame.assets), assets, sized))
    parts.append(_section(len(frame.labeled_markers), _markers(frame.labeled_markers), sized))
    parts.append(_section(len(frame.force_plates), _analog(frame.force_plates), sized))
    parts.append(_section(len(frame.devices), _analog(frame.devices), sized))
    parts.append(
        _TRAILER.pack(
            frame.timecode,
            frame.timecode_subframe,
            frame.timestamp_s,
            frame.stamp_mid_exposure_ticks,
            frame.stamp_data_received_ticks,
            frame.stamp_transmit_ticks,
        )
    )
    if frame.precision_timestamp is not None:
        parts.append(_PRECISION.pack(*frame.precision_timestamp))
    parts.append(_END.pack(frame.params, 0))
    return b"".join(parts)


# ---- model definitions ---------------------------------------------------------------------------
def _rigid_body_description(d: RigidBodyDescription, layout: tuple[int, int]) -> bytes:
    n = len(d.marker_labels)
    if len(d.marker_positions_m) != 3 * n:
        raise ValueError(f"rigid body {d.name!r}: {len(d.marker_positions_m)} coordinates for {n} markers")
    out = [d.name.encode("utf-8") + b"\0", _RB_DESC_HEAD.pack(d.id, d.parent_id, *d.offset_m)]
    if layout >= (4, 2):
        out.append(_floats(d.orientation_offset_xyzw or (0.0, 0.0, 0.0, 1.0)))
    elif d.orientation_offset_xyzw is not None:
        raise ValueError("an orientation offset needs NatNet 4.2+")
    out.append(_I32.pack(n) + _floats(d.marker_positions_m) + struct.pack(f"<{n}i", *d.marker_labels))
    if layout >= (4, 0):
        names = d.marker_names if d.marker_names is not None else tuple(f"Marker{k + 1}" for k in range(n))
        if len(names) != n:
            raise ValueError(f"rigid body {d.name!r}: {len(names)} marker names for {n} markers")
        out.append(b"".join(name.encode("utf-8") + b"\0" for name in names))
    elif d.marker_names is not None:
        raise ValueError("marker names in rigid-body descriptions need NatNet 4.0+")
    return b"".join(out)


def build_model_definitions(defs: ModelDefinitions, version: tuple[int, ...]) -> bytes:
    """NAT_MODELDEF payload of NatNet ``version`` (fact sheet section 7), per-dataset sizes for 4.1+."""
    layout = _check_version(version)
    sized = layout >= (4, 1)
    parts = [_I32.pack(len(defs.datasets))]
    for d in defs.datasets:
        if isinstance(d, MarkerSetDescription):
            kind = DATASET_MARKER_SET
            body = d.name.encode("utf-8") + b"\0" + _I32.pack(len(d.marker_names))
            body += b"".join(name.encode("utf-8") + b"\0" for name in d.marker_names)
        elif isinstance(d, RigidBodyDescription):
            kind, body = DATASET_RIGID_BODY, _rigid_body_description(d, layout)
        elif isinstance(d, SkeletonDescription):
            kind = DATASET_SKELETON
            body = d.name.encode("utf-8") + b"\0" + _I32.pack(d.id) + _I32.pack(len(d.rigid_bodies))
            body += b"".join(_rigid_body_description(b, layout) for b in d.rigid_bodies)
        else:
            if not sized:
                raise ValueError(f"dataset type {d.type} can only be carried (as bytes) by NatNet 4.1+")
            assert isinstance(d, OtherDescription)
            kind, body = d.type, d.raw
        parts.append(_I32.pack(kind) + (_I32.pack(len(body)) if sized else b"") + body)
    return b"".join(parts)
