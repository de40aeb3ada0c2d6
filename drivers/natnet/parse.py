"""NatNet 3.x / 4.x packets -> records: pure functions of bytes, no I/O, no clock, no logging.

Layout facts are from the project's fact sheet ``shared/protocols/natnet.md`` (sections 2, 4, 5, 7,
9), which names its sources (OptiTrack's NatNet SDK samples and header, and two independent parsers).
Everything is little-endian. Every ``parse_*`` either returns a complete record or raises
:class:`ParseError` naming the field and the byte offset where the packet stopped making sense; no
other exception escapes, whatever the bytes (the unit tests fuzz this). Checks made before anything
is returned (fact sheet section 9):

* every count is bounded by the bytes left before it is looped over (a negative or huge count is a
  corrupt packet, rejected at once instead of looping over it);
* in NatNet 4.1 and later each section's byte size is checked against the bytes it really used;
* a frame must end exactly at the end of its payload, with the end-of-data tag (0);
* floats must be finite, except the pose fields of a rigid body whose tracking-valid bit is clear
  (they are not a measurement then; the client never uses them as one).

Records are ``NamedTuple``s (immutable; built straight from ``struct`` tuples, several times cheaper
than frozen dataclasses, which matters at 120 frames/s on the flight computer). Positions and
orientations are in **Motive's frame** as streamed (Y-up by default): the change to teleopd's world
happens once, in :mod:`drivers.natnet.frames`. Marker position lists are flat ``(x0, y0, z0, x1,
...)`` tuples in metres.

This module parses the packet header and every message but frames of data; those are in
:mod:`drivers.natnet.frame_parse` (the hot path), the records and :class:`ParseError` in
:mod:`drivers.natnet.records`, the bounds-checked reader in :mod:`drivers.natnet.cursor`.

Cost (``bench/natnet_parse.py``, 2 shared cores): ``parse_frame_bodies``, the client's path, ~13-16 us
per real-shaped 1-body frame; ``parse_frame`` (everything decoded) ~35-50 us. Safe in the receive
callback at Motive's rates.
"""

from __future__ import annotations

from drivers.natnet.cursor import (
    _ECHO_RESPONSE,
    _I32,
    _QU64,
    _RB_DESC_HEAD,
    _SERVER_TAIL,
    _U16,
    _as_bytes,
    _Cursor,
    _finite,
    _ints,
)
from drivers.natnet.records import (
    CONNECT_PAYLOAD_BYTES,
    DATASET_MARKER_SET,
    DATASET_NAMES,
    DATASET_RIGID_BODY,
    DATASET_SKELETON,
    HEADER_BYTES,
    SENDER_NAME_BYTES,
    SERVER_INFO_BYTES,
    SERVER_INFO_BYTES_V2,
    ConnectRequest,
    Description,
    MarkerSetDescription,
    ModelDefinitions,
    OtherDescription,
    ParseError,
    RigidBodyDescription,
    ServerInfo,
    SkeletonDescription,
    _layout,
    version_str,
)


# ---- packets -------------------------------------------------------------------------------------
def parse_packet(datagram: bytes | bytearray | memoryview) -> tuple[int, bytes]:
    """Split one datagram into (message id, payload).

    Raises ParseError when it is shorter than the 4-byte header or its length is not exactly
    ``4 + payload_bytes`` (truncated, or trailing junk). Offsets here are from the datagram's start.
    """
    data = _as_bytes(datagram)
    if len(data) < HEADER_BYTES:
        raise ParseError("header", 0, f"{len(data)} bytes, shorter than the 4-byte header")
    message_id, payload_bytes = _U16.unpack_from(data, 0)[0], _U16.unpack_from(data, 2)[0]
    if len(data) != HEADER_BYTES + payload_bytes:
        raise ParseError(
            "header.payload_bytes",
            2,
            f"says {payload_bytes} payload bytes, the datagram holds {len(data) - HEADER_BYTES}",
        )
    return message_id, data[HEADER_BYTES:]


def parse_server_info(payload: bytes | bytearray | memoryview) -> ServerInfo:
    """NAT_SERVERINFO payload -> ServerInfo (279 bytes for NatNet 3.0+, 264 for a 2.x server).

    Longer payloads keep the documented 279 bytes and ignore the rest (a later server may append).
    """
    data = _as_bytes(payload)
    n = len(data)
    if n < SERVER_INFO_BYTES_V2 or SERVER_INFO_BYTES_V2 < n < SERVER_INFO_BYTES:
        raise ParseError(
            "server_info", n, f"{n} bytes, expected {SERVER_INFO_BYTES} (or 264 from NatNet 2.x)"
        )
    raw_name = data[:SENDER_NAME_BYTES].split(b"\0", 1)[0]
    name = raw_name.decode("utf-8", errors="replace")
    app_version = tuple(data[256:260])
    natnet_version = tuple(data[260:264])
    if n == SERVER_INFO_BYTES_V2:
        return ServerInfo(name, app_version, natnet_version)  # type: ignore[arg-type]
    values = _SERVER_TAIL.unpack_from(data, 256)
    frequency, port, multicast = values[8], values[9], values[10]
    group = ".".join(str(b) for b in values[11:15])
    return ServerInfo(
        name,
        app_version,  # type: ignore[arg-type]
        natnet_version,  # type: ignore[arg-type]
        clock_frequency_hz=frequency,
        data_port=port,
        multicast=bool(multicast),
        multicast_group=group,
    )


def parse_connect(payload: bytes | bytearray | memoryview) -> ConnectRequest:
    """NAT_CONNECT payload -> ConnectRequest, tolerant as servers are (fact sheet section 3): an empty
    payload, a bare name, or the 269/271-byte sSender form. Missing fields read as zero."""
    data = _as_bytes(payload)
    name = data[:SENDER_NAME_BYTES].split(b"\0", 1)[0].decode("utf-8", errors="replace")
    padded = data[:CONNECT_PAYLOAD_BYTES].ljust(CONNECT_PAYLOAD_BYTES, b"\0")
    return ConnectRequest(
        name,
        tuple(padded[256:260]),  # type: ignore[arg-type]
        tuple(padded[260:264]),  # type: ignore[arg-type]
        tuple(padded[265:269]),  # type: ignore[arg-type]
    )


def parse_text(payload: bytes | bytearray | memoryview) -> str:
    """A NUL-terminated string payload (NAT_REQUEST, NAT_MESSAGESTRING, a string NAT_RESPONSE)."""
    data = _as_bytes(payload)
    return data.split(b"\0", 1)[0].decode("utf-8", errors="replace")


def parse_echo_request(payload: bytes | bytearray | memoryview) -> int:
    """NAT_ECHOREQUEST payload -> the client's 8-byte token (fewer bytes are zero-padded)."""
    data = _as_bytes(payload)[:8].ljust(8, b"\0")
    token: int = _QU64.unpack(data)[0]
    return token


def parse_echo_response(payload: bytes | bytearray | memoryview) -> tuple[int, int]:
    """NAT_ECHORESPONSE payload -> (client token, server clock ticks at receipt) (fact sheet section 6)."""
    data = _as_bytes(payload)
    if len(data) != _ECHO_RESPONSE.size:
        raise ParseError("echo_response", 0, f"{len(data)} bytes, expected {_ECHO_RESPONSE.size}")
    token, ticks = _ECHO_RESPONSE.unpack(data)
    return token, ticks


def parse_request_modeldef(payload: bytes | bytearray | memoryview) -> int | None:
    """NAT_REQUEST_MODELDEF payload -> the dataset type mask, or None when absent (fact sheet section 7)."""
    data = _as_bytes(payload)
    if len(data) >= 4:
        mask: int = _I32.unpack_from(data, 0)[0]
        return mask
    return None


# ---- model definitions ---------------------------------------------------------------------------
def _rigid_body_description(cur: _Cursor, version: tuple[int, int], field: str) -> RigidBodyDescription:
    name = cur.string(f"{field}.name")
    body_id, parent, ox, oy, oz = cur.unpack(_RB_DESC_HEAD, f"{field}.id")
    if not _finite((ox, oy, oz)):
        raise ParseError(f"{field}.offset", cur.off - 12, "non-finite value")
    orientation = None
    if version >= (4, 2):
        orientation = cur.floats(4, f"{field}.orientation_offset")
    n = cur.count(f"{field}.markers", 16)
    positions = cur.floats(3 * n, f"{field}.marker_positions")
    labels: tuple[int, ...] = cur.unpack(_ints(n), f"{field}.marker_labels") if n else ()  # type: ignore[assignment]
    names = None
    if version >= (4, 0):
        names = tuple(cur.string(f"{field}.marker_names[{k}]") for k in range(n))
    return RigidBodyDescription(
        name,
        int(body_id),
        int(parent),
        (float(ox), float(oy), float(oz)),
        orientation,  # type: ignore[arg-type]
        positions,
        labels,
        names,
    )


def parse_model_definitions(
    payload: bytes | bytearray | memoryview, version: tuple[int, ...]
) -> ModelDefinitions:
    """A NAT_MODELDEF payload of NatNet ``version`` -> ModelDefinitions (fact sheet section 7).

    Marker sets, rigid bodies and skeletons are decoded; in 4.1+ any other dataset is kept as bytes
    (its size is on the wire). Before 4.1 another dataset type cannot be stepped over, so it raises
    ParseError naming it. Not for the hot loop (sent once, and when the models change).
    """
    layout = _layout(version)
    data = _as_bytes(payload)
    cur = _Cursor(data, 0, len(data))
    sized = layout >= (4, 1)
    n = cur.count("datasets", 8 if sized else 4)
    out: list[Description] = []
    for i in range(n):
        field = f"datasets[{i}]"
        kind = cur.i32(f"{field}.type")
        size_at = cur.off
        end = cur.section(field, sized)
        if kind == DATASET_MARKER_SET:
            name = cur.string(f"{field}.name")
            count = cur.count(f"{field}.markers", 1)
            names = tuple(cur.string(f"{field}.marker_names[{k}]") for k in range(count))
            out.append(MarkerSetDescription(name, names))
        elif kind == DATASET_RIGID_BODY:
            out.append(_rigid_body_description(cur, layout, field))
        elif kind == DATASET_SKELETON:
            name = cur.string(f"{field}.name")
            skeleton_id = cur.i32(f"{field}.id")
            count = cur.count(f"{field}.rigid_bodies", 25)
            bodies = tuple(
                _rigid_body_description(cur, layout, f"{field}.rigid_bodies[{k}]") for k in range(count)
            )
            out.append(SkeletonDescription(name, skeleton_id, bodies))
        elif sized:
            out.append(OtherDescription(kind, data[cur.off : end]))
            cur.off = end
        else:
            what = DATASET_NAMES.get(kind, "unknown")
            raise ParseError(
                f"{field}.type",
                size_at - 4,
                f"dataset type {kind} ({what}) cannot be decoded in NatNet {version_str(version)}",
            )
        cur.close_section(field, end, size_at)
    if cur.off != cur.end:
        raise ParseError("datasets", cur.off, f"{cur.end - cur.off} bytes after the last dataset")
    return ModelDefinitions(tuple(out))
