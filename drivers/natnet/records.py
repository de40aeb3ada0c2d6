"""NatNet 3.x / 4.x vocabulary: message ids, fixed sizes, the known versions, :class:`ParseError`, and
the immutable records the parsers return (fact sheet ``shared/protocols/natnet.md`` sections 2, 4, 5, 7).

Records are ``NamedTuple``s (built straight from ``struct`` tuples; see :mod:`drivers.natnet.parse`).
Positions and orientations are in Motive's frame as streamed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from teleopd.errors import DriverIOError

# ---- message ids (fact sheet section 2) ----------------------------------------------------------
NAT_CONNECT = 0
NAT_SERVERINFO = 1
NAT_REQUEST = 2
NAT_RESPONSE = 3
NAT_REQUEST_MODELDEF = 4
NAT_MODELDEF = 5
NAT_REQUEST_FRAMEOFDATA = 6
NAT_FRAMEOFDATA = 7
NAT_MESSAGESTRING = 8
NAT_DISCONNECT = 9
NAT_KEEPALIVE = 10
NAT_ECHOREQUEST = 12
NAT_ECHORESPONSE = 13
NAT_UNRECOGNIZED_REQUEST = 100

MESSAGE_NAMES = {
    NAT_CONNECT: "NAT_CONNECT",
    NAT_SERVERINFO: "NAT_SERVERINFO",
    NAT_REQUEST: "NAT_REQUEST",
    NAT_RESPONSE: "NAT_RESPONSE",
    NAT_REQUEST_MODELDEF: "NAT_REQUEST_MODELDEF",
    NAT_MODELDEF: "NAT_MODELDEF",
    NAT_REQUEST_FRAMEOFDATA: "NAT_REQUEST_FRAMEOFDATA",
    NAT_FRAMEOFDATA: "NAT_FRAMEOFDATA",
    NAT_MESSAGESTRING: "NAT_MESSAGESTRING",
    NAT_DISCONNECT: "NAT_DISCONNECT",
    NAT_KEEPALIVE: "NAT_KEEPALIVE",
    NAT_ECHOREQUEST: "NAT_ECHOREQUEST",
    NAT_ECHORESPONSE: "NAT_ECHORESPONSE",
    NAT_UNRECOGNIZED_REQUEST: "NAT_UNRECOGNIZED_REQUEST",
}

HEADER_BYTES = 4
"""uint16 message id + uint16 payload byte count in front of every message (fact sheet section 1)."""

SERVER_INFO_BYTES = 279
"""sServerDescription of NatNet 3.0 and later (fact sheet section 4)."""

SERVER_INFO_BYTES_V2 = 264
"""What a NatNet 2.x server sends: no clock frequency, no connection info (fact sheet section 4)."""

SENDER_NAME_BYTES = 256
"""The NUL-padded application name at the start of sSender / sServerDescription."""

CONNECT_PAYLOAD_BYTES = 269
"""sSender (264) + 'subscribed data only' (1) + requested bitstream version (4) (fact sheet section 3)."""

TRACKING_VALID = 0x01
"""Rigid-body params bit: the pose is a measurement (fact sheet sections 5 and 6)."""

FRAME_MODELS_CHANGED = 0x02
"""Frame params bit: the tracked model list changed; ask for the model definitions again."""

KNOWN_VERSIONS: tuple[tuple[int, int], ...] = ((3, 0), (3, 1), (4, 0), (4, 1), (4, 2))
"""(major, minor) NatNet bitstreams whose layout the fact sheet documents and this parser implements.

Any other version (2.x: different frames; 4.3 and later: not documented in our sources) is refused
rather than misparsed."""

DATASET_MARKER_SET = 0
DATASET_RIGID_BODY = 1
DATASET_SKELETON = 2
DATASET_NAMES = {
    0: "marker set",
    1: "rigid body",
    2: "skeleton",
    3: "force plate",
    4: "device",
    5: "camera",
    6: "asset",
}
"""Model-definition dataset types (fact sheet section 7)."""


class ParseError(DriverIOError):
    """A NatNet packet that does not follow the layout of its version.

    ``field`` names where it went wrong (e.g. ``rigid_bodies[0].record``, ``labeled_markers.count``),
    ``offset`` is the byte offset of that field from the start of the bytes given to the parse
    function (the payload, or the whole datagram for :func:`parse_packet`), ``detail`` says what was
    found and what was expected.
    """

    def __init__(self, field: str, offset: int, detail: str = "") -> None:
        self.field = field
        self.offset = offset
        self.detail = detail
        text = f"malformed NatNet packet at {field} (byte {offset})"
        super().__init__(f"{text}: {detail}" if detail else text)


def version_str(version: tuple[int, ...]) -> str:
    """``(4, 1, 0, 0)`` -> ``"4.1.0.0"``."""
    return ".".join(str(v) for v in version)


def is_known_version(version: tuple[int, ...]) -> bool:
    """Whether frames of this NatNet version (major, minor, ...) can be parsed (:data:`KNOWN_VERSIONS`)."""
    return tuple(version[:2]) in KNOWN_VERSIONS


def _layout(version: tuple[int, ...]) -> tuple[int, int]:
    major_minor = (int(version[0]), int(version[1])) if len(version) >= 2 else (-1, -1)
    if major_minor not in KNOWN_VERSIONS:
        known = ", ".join(f"{a}.{b}" for a, b in KNOWN_VERSIONS)
        raise ParseError("version", 0, f"NatNet {version_str(version)} is not a known layout ({known})")
    return major_minor


# ---- records -------------------------------------------------------------------------------------
class RigidBodyData(NamedTuple):
    """One 38-byte rigid-body record of a frame (Motive frame, metres, quaternion x, y, z, w).

    When ``tracking_valid`` is False the pose fields are not a measurement (zeros, an old pose, or
    even non-finite values): never use them as one.
    """

    id: int
    x_m: float
    y_m: float
    z_m: float
    qx: float
    qy: float
    qz: float
    qw: float
    mean_error_m: float
    params: int

    @property
    def tracking_valid(self) -> bool:
        return bool(self.params & TRACKING_VALID)


class MarkerSetData(NamedTuple):
    """A named marker set: ``positions_m`` flat (x0, y0, z0, x1, ...), Motive frame."""

    name: str
    positions_m: tuple[float, ...]


class SkeletonData(NamedTuple):
    id: int
    bones: tuple[RigidBodyData, ...]


class LabeledMarkerData(NamedTuple):
    """A 26-byte labeled marker (also the layout of an asset marker): id (model id << 16 | member id),
    position [m, Motive frame], size [m], params bits (0x01 occluded, ...), residual [m]."""

    id: int
    x_m: float
    y_m: float
    z_m: float
    size_m: float
    params: int
    residual_m: float


class AssetData(NamedTuple):
    """An asset (NatNet 4.1+): its rigid bodies and markers."""

    id: int
    rigid_bodies: tuple[RigidBodyData, ...]
    markers: tuple[LabeledMarkerData, ...]


class AnalogData(NamedTuple):
    """A force plate or a device: per channel, its samples (float32 values as streamed)."""

    id: int
    channels: tuple[tuple[float, ...], ...]


class FrameOfData(NamedTuple):
    """One NAT_FRAMEOFDATA (fact sheet section 5), every section kept (so it can be rebuilt exactly).

    ``timestamp_s``: Motive's software clock [s]. ``stamp_*_ticks``: the server's high-resolution clock
    at camera mid-exposure, camera data received and transmit (divide by ``ServerInfo.clock_frequency_hz``).
    ``precision_timestamp``: (seconds, fraction) in 4.1+ frames (zeros without a precision time source)
    and 4.0 frames that carry it, else None.
    ``params``: 0x01 recording, 0x02 tracked model list changed.
    """

    frame_number: int
    marker_sets: tuple[MarkerSetData, ...]
    unlabeled_markers_m: tuple[float, ...]
    rigid_bodies: tuple[RigidBodyData, ...]
    skeletons: tuple[SkeletonData, ...]
    assets: tuple[AssetData, ...]
    labeled_markers: tuple[LabeledMarkerData, ...]
    force_plates: tuple[AnalogData, ...]
    devices: tuple[AnalogData, ...]
    timecode: int
    timecode_subframe: int
    timestamp_s: float
    stamp_mid_exposure_ticks: int
    stamp_data_received_ticks: int
    stamp_transmit_ticks: int
    precision_timestamp: tuple[int, int] | None
    params: int

    def rigid_body(self, body_id: int) -> RigidBodyData | None:
        """The rigid body with this streaming id (matched by id, never by position), or None."""
        for body in self.rigid_bodies:
            if body.id == body_id:
                return body
        return None


@dataclass(frozen=True)
class ServerInfo:
    """NAT_SERVERINFO (sServerDescription, fact sheet section 4).

    Versions are (major, minor, build, revision). The connection fields are None for a NatNet 2.x
    server's short reply. ``clock_frequency_hz``: ticks per second of the frame stamps.
    """

    application: str
    application_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    clock_frequency_hz: int | None = None
    data_port: int | None = None
    multicast: bool | None = None
    multicast_group: str | None = None


@dataclass(frozen=True)
class ConnectRequest:
    """What a client's NAT_CONNECT says (the emulator reads it; every field optional on the wire)."""

    name: str
    client_version: tuple[int, int, int, int]
    natnet_version: tuple[int, int, int, int]
    requested_version: tuple[int, int, int, int]


@dataclass(frozen=True)
class MarkerSetDescription:
    name: str
    marker_names: tuple[str, ...]


@dataclass(frozen=True)
class RigidBodyDescription:
    """A rigid body's definition: ``offset_m`` pivot offset, ``orientation_offset_xyzw`` (4.2+, else
    None), marker positions flat [m], active labels, marker names (4.0+, else None)."""

    name: str
    id: int
    parent_id: int
    offset_m: tuple[float, float, float]
    orientation_offset_xyzw: tuple[float, float, float, float] | None
    marker_positions_m: tuple[float, ...]
    marker_labels: tuple[int, ...]
    marker_names: tuple[str, ...] | None


@dataclass(frozen=True)
class SkeletonDescription:
    name: str
    id: int
    rigid_bodies: tuple[RigidBodyDescription, ...]


@dataclass(frozen=True)
class OtherDescription:
    """A dataset this parser does not decode (force plate, device, camera, asset), kept as bytes; only
    possible in NatNet 4.1+, where each dataset carries its size."""

    type: int
    raw: bytes


Description = MarkerSetDescription | RigidBodyDescription | SkeletonDescription | OtherDescription


@dataclass(frozen=True)
class ModelDefinitions:
    """NAT_MODELDEF: the datasets in the server's order."""

    datasets: tuple[Description, ...]

    def rigid_body_names(self) -> dict[int, str]:
        """Streaming id -> name of every top-level rigid body."""
        return {d.id: d.name for d in self.datasets if isinstance(d, RigidBodyDescription)}
