"""NatNet frames of data (NAT_FRAMEOFDATA) -> records: :func:`parse_frame` (everything decoded) and
:func:`parse_frame_bodies` (the client's path: rigid bodies and the trailer only). Pure functions of
bytes with the checks of :mod:`drivers.natnet.parse` (every count bounded, section sizes checked,
the end-of-data tag, finite floats).
"""

from __future__ import annotations

import math
import struct
from typing import NamedTuple

from drivers.natnet.cursor import (
    _END,
    _I32,
    _MARKER,
    _PRECISION,
    _RB,
    _TRAILER,
    _TRAILER_TAIL_BYTES,
    _TRAILER_TAIL_WITH_PRECISION_BYTES,
    _floats,
)
from drivers.natnet.records import (
    KNOWN_VERSIONS,
    TRACKING_VALID,
    AnalogData,
    AssetData,
    FrameOfData,
    LabeledMarkerData,
    MarkerSetData,
    ParseError,
    RigidBodyData,
    SkeletonData,
    _layout,
)

# ---- frames --------------------------------------------------------------------------------------
# The frame parser is written flat (local variables, one struct call per record array, field names
# formatted only when raising) because it runs on every datagram: about 3x faster than the cursor
# used for the model definitions below.
_i32_at = _I32.unpack_from
_ii_at = struct.Struct("<ii").unpack_from
_RB_AT = _RB.unpack_from
_tuple_new = tuple.__new__
PRECISION_NONE, PRECISION_OPTIONAL, PRECISION_REQUIRED = 0, 1, 2
_FRAME_LAYOUTS = {
    v: (
        v >= (4, 1),
        PRECISION_REQUIRED if v >= (4, 1) else PRECISION_OPTIONAL if v[0] >= 4 else PRECISION_NONE,
    )
    for v in KNOWN_VERSIONS
}
"""(major, minor) -> (sections carry a byte size and there is an asset section, precision timestamp).

The precision timestamp: absent in 3.x; read for every 4.1+ frame by both OptiTrack samples (its
*value* is what is "optionally present": 0 without a precision time source); in 4.0 one sample reads
it and the other does not, so a 4.0 frame may carry it or not (told apart by the bytes left)."""


def _truncated(field: str, off: int, need: int, end: int) -> ParseError:
    return ParseError(field, off, f"truncated: needs {need} bytes, {end - off} left")


def _head(buf: bytes, off: int, end: int, sized: bool, min_item: int, field: str) -> tuple[int, int, int]:
    """A section's int32 count (and, in 4.1+, int32 byte size): (count, offset after them, section end).

    The count must fit in the bytes left at ``min_item`` bytes per item; the section end is -1 before 4.1.
    """
    if sized:
        if off + 8 > end:
            raise _truncated(field + ".count", off, 8, end)
        n, size = _ii_at(buf, off)
        body = off + 8
        if size < 0 or size > end - body:
            raise ParseError(field + ".size", off + 4, f"{size} bytes, {end - body} left")
        if n < 0 or n * min_item > size or (n == 0 and size != 0):
            raise ParseError(field + ".count", off, f"{n} items do not match the section's {size} bytes")
        return n, body, body + size
    if off + 4 > end:
        raise _truncated(field + ".count", off, 4, end)
    n = _i32_at(buf, off)[0]
    body = off + 4
    if n < 0 or n * min_item > end - body:
        raise ParseError(field + ".count", off, f"{n} items cannot fit in the {end - body} bytes left")
    return n, body, -1


def _close(field: str, off: int, section_end: int, body: int) -> None:
    if section_end >= 0 and off != section_end:
        raise ParseError(
            field + ".size", body - 4, f"says {section_end - body} bytes, the section used {off - body}"
        )


def _rigid_bodies(
    buf: bytes, off: int, end: int, n: int, field: str
) -> tuple[tuple[RigidBodyData, ...], int]:
    stop = off + n * 38
    if stop > end:
        raise _truncated(field, off, n * 38, end)
    return _rigid_body_records(buf, off, n, field), stop


def _markers(buf: bytes, off: int, end: int, n: int, field: str) -> tuple[tuple[LabeledMarkerData, ...], int]:
    stop = off + n * 26
    if stop > end:
        raise _truncated(field, off, n * 26, end)
    out = tuple(map(LabeledMarkerData._make, _MARKER.iter_unpack(buf[off:stop])))
    if not math.isfinite(sum(map(sum, out))):
        raise ParseError(field, off, "non-finite value")
    return out, stop


def _float_run(buf: bytes, off: int, end: int, n: int, field: str) -> tuple[tuple[float, ...], int]:
    stop = off + 4 * n
    if stop > end:
        raise _truncated(field, off, 4 * n, end)
    values: tuple[float, ...] = _floats(n).unpack_from(buf, off) if n else ()
    if not math.isfinite(sum(values)):
        raise ParseError(field, off, "non-finite value")
    return values, stop


def _analog(buf: bytes, off: int, end: int, n: int, field: str) -> tuple[tuple[AnalogData, ...], int]:
    items: list[AnalogData] = []
    for i in range(n):
        if off + 8 > end:
            raise _truncated(f"{field}[{i}].id", off, 8, end)
        item_id, channel_count = _ii_at(buf, off)
        off += 8
        if channel_count < 0 or channel_count * 4 > end - off:
            raise ParseError(f"{field}[{i}].channels.count", off - 4, f"{channel_count} channels do not fit")
        channels = []
        for c in range(channel_count):
            if off + 4 > end:
                raise _truncated(f"{field}[{i}].channels[{c}].count", off, 4, end)
            samples = _i32_at(buf, off)[0]
            off += 4
            if samples < 0 or samples * 4 > end - off:
                raise ParseError(
                    f"{field}[{i}].channels[{c}].count", off - 4, f"{samples} samples do not fit"
                )
            values, off = _float_run(buf, off, end, samples, f"{field}[{i}].channels[{c}]")
            channels.append(values)
        items.append(AnalogData(item_id, tuple(channels)))
    return tuple(items), off


class FrameBodies(NamedTuple):
    """What the client needs of a frame (:func:`parse_frame_bodies`): the rigid bodies and the trailer.

    Fields as in :class:`FrameOfData`.
    """

    frame_number: int
    rigid_bodies: tuple[RigidBodyData, ...]
    timestamp_s: float
    stamp_mid_exposure_ticks: int
    stamp_data_received_ticks: int
    stamp_transmit_ticks: int
    params: int

    def rigid_body(self, body_id: int) -> RigidBodyData | None:
        """The rigid body with this streaming id (matched by id, never by position), or None."""
        for body in self.rigid_bodies:
            if body.id == body_id:
                return body
        return None


def _rigid_body_records(buf: bytes, off: int, n: int, field: str) -> tuple[RigidBodyData, ...]:
    # The caller has checked that n records fit.
    out = []
    for i in range(n):
        values = _RB_AT(buf, off)
        # An untracked record is not a measurement: its pose fields may hold anything (section 6).
        if values[9] & TRACKING_VALID and not math.isfinite(sum(values)):
            raise ParseError(f"{field}[{i}]", off, "non-finite value in a tracked record")
        out.append(_tuple_new(RigidBodyData, values))
        off += 38
    return tuple(out)


def _skip_records(buf: bytes, off: int, end: int, n: int, size: int, field: str) -> int:
    stop = off + n * size
    if stop > end:
        raise _truncated(field, off, n * size, end)
    return stop


def _skip_marker_sets(buf: bytes, off: int, end: int, n: int) -> int:
    for i in range(n):
        nul = buf.find(b"\0", off, end)
        if nul < 0:
            raise ParseError(f"marker_sets[{i}].name", off, "string without a NUL terminator before the end")
        off = nul + 1
        if off + 4 > end:
            raise _truncated(f"marker_sets[{i}].markers.count", off, 4, end)
        count = _i32_at(buf, off)[0]
        if count < 0 or count * 12 > end - off - 4:
            raise ParseError(f"marker_sets[{i}].markers.count", off, f"{count} markers do not fit")
        off += 4 + 12 * count
    return off


def _skip_analog(buf: bytes, off: int, end: int, n: int, field: str) -> int:
    for i in range(n):
        if off + 8 > end:
            raise _truncated(f"{field}[{i}].id", off, 8, end)
        channel_count = _ii_at(buf, off)[1]
        off += 8
        if channel_count < 0 or channel_count * 4 > end - off:
            raise ParseError(f"{field}[{i}].channels.count", off - 4, f"{channel_count} channels do not fit")
        for c in range(channel_count):
            if off + 4 > end:
                raise _truncated(f"{field}[{i}].channels[{c}].count", off, 4, end)
            samples = _i32_at(buf, off)[0]
            if samples < 0 or samples * 4 > end - off - 4:
                raise ParseError(f"{field}[{i}].channels[{c}].count", off, f"{samples} samples do not fit")
            off += 4 + 4 * samples
    return off


def _trailer(
    buf: bytes, off: int, end: int, precision_mode: int
) -> tuple[tuple[int, int, float, int, int, int], tuple[int, int] | None, int]:
    """Timecode .. stamps (section 10-12), the 4.x precision timestamp, the params; checks the frame
    ends right after the end-of-data tag."""
    left = end - off
    if left < 46:
        raise _truncated("timestamps", off, 46, end)
    stamps = _TRAILER.unpack_from(buf, off)
    if not math.isfinite(stamps[2]):
        raise ParseError("timestamp", off + 8, "non-finite")
    off += 40
    left -= 40
    precision: tuple[int, int] | None = None
    if precision_mode and left == _TRAILER_TAIL_WITH_PRECISION_BYTES:
        precision = _PRECISION.unpack_from(buf, off)
        off += 8
    elif left != _TRAILER_TAIL_BYTES or precision_mode == PRECISION_REQUIRED:
        expected = {0: "6", 1: "6, or 14 with a precision timestamp", 2: "14 (precision timestamp included)"}[
            precision_mode
        ]
        raise ParseError(
            "frame_params", off, f"{left} bytes left for params and end tag, expected {expected}"
        )
    params, end_tag = _END.unpack_from(buf, off)
    if end_tag != 0:
        raise ParseError("end_of_data", off + 2, f"end-of-data tag {end_tag}, expected 0")
    return stamps, precision, params


def _skip_skeletons(buf: bytes, off: int, end: int, sized: bool) -> int:
    n, off, sec = _head(buf, off, end, sized, 8, "skeletons")
    body = off
    for i in range(n):
        if off + 8 > end:
            raise _truncated(f"skeletons[{i}].id", off, 8, end)
        bones = _ii_at(buf, off)[1]
        if bones < 0 or bones * 38 > end - off - 8:
            raise ParseError(f"skeletons[{i}].bones.count", off + 4, f"{bones} bones do not fit")
        off += 8 + 38 * bones
    _close("skeletons", off, sec, body)
    return off


def _skip_assets(buf: bytes, off: int, end: int) -> int:
    n, off, sec = _head(buf, off, end, True, 12, "assets")
    body = off
    for i in range(n):
        if off + 8 > end:
            raise _truncated(f"assets[{i}].id", off, 8, end)
        rbs = _ii_at(buf, off)[1]
        if rbs < 0 or rbs * 38 > end - off - 8:
            raise ParseError(f"assets[{i}].rigid_bodies.count", off + 4, f"{rbs} records do not fit")
        off += 8 + 38 * rbs
        if off + 4 > end:
            raise _truncated(f"assets[{i}].markers.count", off, 4, end)
        ms = _i32_at(buf, off)[0]
        if ms < 0 or ms * 26 > end - off - 4:
            raise ParseError(f"assets[{i}].markers.count", off, f"{ms} markers do not fit")
        off += 4 + 26 * ms
    _close("assets", off, sec, body)
    return off


def _skip_analog_section(buf: bytes, off: int, end: int, sized: bool, field: str) -> int:
    n, off, sec = _head(buf, off, end, sized, 8, field)
    if n:
        body = off
        off = _skip_analog(buf, off, end, n, field)
        _close(field, off, sec, body)
    return off


_4i_at = struct.Struct("<4i").unpack_from
_ZEROS4 = (0, 0, 0, 0)
_ZEROS2 = (0, 0)


def parse_frame_bodies(payload: bytes | bytearray | memoryview, version: tuple[int, ...]) -> FrameBodies:
    """The client's fast path: a NAT_FRAMEOFDATA payload -> its rigid bodies and time stamps.

    Every structural check of :func:`parse_frame` is made (counts bounded, 4.1+ sizes matched, strings
    terminated, exact end with the end-of-data tag, tracked rigid bodies finite), but the marker,
    skeleton, asset and analog sections are stepped over without being decoded (so a non-finite value
    inside them is not looked for: nothing there is used), and the sections Motive usually streams
    empty (skeletons, assets, force plates, devices) are recognised in one read. Raises ParseError like
    :func:`parse_frame`. Pure; safe in the hot loop (``bench/natnet_parse.py``).
    """
    layout = _FRAME_LAYOUTS.get((version[0], version[1]) if len(version) >= 2 else (-1, -1))
    if layout is None:
        _layout(version)  # raises the unknown-version ParseError
        raise AssertionError  # unreachable
    sized, precision_mode = layout
    buf = payload if type(payload) is bytes else bytes(payload)
    end = len(buf)
    if end < 4:
        raise _truncated("frame_number", 0, 4, end)
    frame_number: int = _i32_at(buf, 0)[0]

    n, off, sec = _head(buf, 4, end, sized, 5, "marker_sets")
    if n:
        body = off
        off = _skip_marker_sets(buf, off, end, n)
        _close("marker_sets", off, sec, body)

    n, off, sec = _head(buf, off, end, sized, 12, "unlabeled_markers")
    if n:
        body = off
        off = _skip_records(buf, off, end, n, 12, "unlabeled_markers")
        _close("unlabeled_markers", off, sec, body)

    n, off, sec = _head(buf, off, end, sized, 38, "rigid_bodies")
    bodies: tuple[RigidBodyData, ...] = ()
    if n:
        body = off
        bodies = _rigid_body_records(buf, off, n, "rigid_bodies")
        off += 38 * n
        _close("rigid_bodies", off, sec, body)

    if sized:  # skeletons and assets: count, size each; both empty is 16 zero bytes
        if off + 16 <= end and _4i_at(buf, off) == _ZEROS4:
            off += 16
        else:
            off = _skip_assets(buf, _skip_skeletons(buf, off, end, True), end)
    elif off + 4 <= end and _i32_at(buf, off)[0] == 0:
        off += 4
    else:
        off = _skip_skeletons(buf, off, end, False)

    n, off, sec = _head(buf, off, end, sized, 26, "labeled_markers")
    if n:
        body = off
        off = _skip_records(buf, off, end, n, 26, "labeled_markers")
        _close("labeled_markers", off, sec, body)

    # force plates and devices, both empty: 16 (4.1+) or 8 zero bytes
    if sized and off + 16 <= end and _4i_at(buf, off) == _ZEROS4:
        off += 16
    elif not sized and off + 8 <= end and _ii_at(buf, off) == _ZEROS2:
        off += 8
    else:
        off = _skip_analog_section(buf, off, end, sized, "force_plates")
        off = _skip_analog_section(buf, off, end, sized, "devices")

    stamps, _precision, params = _trailer(buf, off, end, precision_mode)
    return _tuple_new(FrameBodies, (frame_number, bodies, stamps[2], stamps[3], stamps[4], stamps[5], params))


def parse_frame(payload: bytes | bytearray | memoryview, version: tuple[int, ...]) -> FrameOfData:
    """A NAT_FRAMEOFDATA payload of NatNet ``version`` (major, minor, ...) -> FrameOfData.

    Raises ParseError for an unknown version or anything malformed (offsets from the payload start).
    Pure (``bench/natnet_parse.py``: ~35-50 us for a real-shaped 1-body frame on the project machine;
    the client uses :func:`parse_frame_bodies`).
    """
    layout = _FRAME_LAYOUTS.get((version[0], version[1]) if len(version) >= 2 else (-1, -1))
    if layout is None:
        _layout(version)  # raises the unknown-version ParseError
        raise AssertionError  # unreachable
    sized, precision_mode = layout
    buf = payload if type(payload) is bytes else bytes(payload)
    end = len(buf)
    if end < 4:
        raise _truncated("frame_number", 0, 4, end)
    frame_number: int = _i32_at(buf, 0)[0]

    # 2. marker sets: name, int32 n, n x 3 float32
    n, off, sec = _head(buf, 4, end, sized, 5, "marker_sets")
    body = off
    marker_sets = []
    for i in range(n):
        nul = buf.find(b"\0", off, end)
        if nul < 0:
            raise ParseError(f"marker_sets[{i}].name", off, "string without a NUL terminator before the end")
        try:
            name = buf[off:nul].decode("utf-8")
        except UnicodeDecodeError as exc:
            raise ParseError(f"marker_sets[{i}].name", off, f"not UTF-8 ({exc.reason})") from None
        off = nul + 1
        if off + 4 > end:
            raise _truncated(f"marker_sets[{i}].markers.count", off, 4, end)
        count = _i32_at(buf, off)[0]
        if count < 0 or count * 12 > end - off - 4:
            raise ParseError(f"marker_sets[{i}].markers.count", off, f"{count} markers do not fit")
        positions, off = _float_run(buf, off + 4, end, 3 * count, f"marker_sets[{i}].markers")
        marker_sets.append(MarkerSetData(name, positions))
    _close("marker_sets", off, sec, body)

    # 3. legacy unlabeled markers: n x 3 float32
    n, off, sec = _head(buf, off, end, sized, 12, "unlabeled_markers")
    body = off
    unlabeled, off = _float_run(buf, off, end, 3 * n, "unlabeled_markers")
    _close("unlabeled_markers", off, sec, body)

    # 4. rigid bodies: 38-byte records
    n, off, sec = _head(buf, off, end, sized, 38, "rigid_bodies")
    body = off
    bodies: tuple[RigidBodyData, ...] = ()
    if n:
        bodies, off = _rigid_bodies(buf, off, end, n, "rigid_bodies")
    _close("rigid_bodies", off, sec, body)

    # 5. skeletons: int32 id, int32 n, n x 38-byte records
    n, off, sec = _head(buf, off, end, sized, 8, "skeletons")
    body = off
    skeletons = []
    for i in range(n):
        if off + 8 > end:
            raise _truncated(f"skeletons[{i}].id", off, 8, end)
        skeleton_id, bones = _ii_at(buf, off)
        if bones < 0 or bones * 38 > end - off - 8:
            raise ParseError(f"skeletons[{i}].bones.count", off + 4, f"{bones} bones do not fit")
        bone_records, off = _rigid_bodies(buf, off + 8, end, bones, f"skeletons[{i}].bones")
        skeletons.append(SkeletonData(skeleton_id, bone_records))
    _close("skeletons", off, sec, body)

    # 6. assets (4.1+): int32 id, n rigid-body records, m marker records
    assets = []
    if sized:
        n, off, sec = _head(buf, off, end, sized, 12, "assets")
        body = off
        for i in range(n):
            if off + 8 > end:
                raise _truncated(f"assets[{i}].id", off, 8, end)
            asset_id, rbs = _ii_at(buf, off)
            if rbs < 0 or rbs * 38 > end - off - 8:
                raise ParseError(f"assets[{i}].rigid_bodies.count", off + 4, f"{rbs} records do not fit")
            asset_bodies, off = _rigid_bodies(buf, off + 8, end, rbs, f"assets[{i}].rigid_bodies")
            if off + 4 > end:
                raise _truncated(f"assets[{i}].markers.count", off, 4, end)
            ms = _i32_at(buf, off)[0]
            if ms < 0 or ms * 26 > end - off - 4:
                raise ParseError(f"assets[{i}].markers.count", off, f"{ms} markers do not fit")
            asset_markers, off = _markers(buf, off + 4, end, ms, f"assets[{i}].markers")
            assets.append(AssetData(asset_id, asset_bodies, asset_markers))
        _close("assets", off, sec, body)

    # 7. labeled markers: 26-byte records
    n, off, sec = _head(buf, off, end, sized, 26, "labeled_markers")
    body = off
    labeled: tuple[LabeledMarkerData, ...] = ()
    if n:
        labeled, off = _markers(buf, off, end, n, "labeled_markers")
    _close("labeled_markers", off, sec, body)

    # 8., 9. force plates and devices
    n, off, sec = _head(buf, off, end, sized, 8, "force_plates")
    body = off
    plates: tuple[AnalogData, ...] = ()
    if n:
        plates, off = _analog(buf, off, end, n, "force_plates")
    _close("force_plates", off, sec, body)
    n, off, sec = _head(buf, off, end, sized, 8, "devices")
    body = off
    devices: tuple[AnalogData, ...] = ()
    if n:
        devices, off = _analog(buf, off, end, n, "devices")
    _close("devices", off, sec, body)

    # 10.-15. timecode, timestamp, stamps, [precision timestamp], params, end-of-data tag
    (timecode, subframe, timestamp, mid, received, transmit), precision, params = _trailer(
        buf, off, end, precision_mode
    )
    return FrameOfData(
        frame_number,
        tuple(marker_sets),
        unlabeled,
        bodies,
        tuple(skeletons),
        tuple(assets),
        labeled,
        plates,
        devices,
        timecode,
        subframe,
        timestamp,
        mid,
        received,
        transmit,
        precision,
        params,
    )
