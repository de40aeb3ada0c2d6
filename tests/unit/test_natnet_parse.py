"""The NatNet parser and builder (drivers/natnet/parse.py, build.py) and the axis map (frames.py).

Layout facts: shared/protocols/natnet.md. The hand-assembled frames below are packed field by field
with ``struct`` from the fact sheet's table, independently of build.py, so a layout mistake made the
same way in both the parser and the builder still fails here.
"""

from __future__ import annotations

import contextlib
import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers.emulators.natnet_scene import Scene
from drivers.natnet import build, frames
from drivers.natnet.frame_parse import parse_frame, parse_frame_bodies
from drivers.natnet.parse import (
    parse_connect,
    parse_echo_response,
    parse_model_definitions,
    parse_packet,
    parse_server_info,
)
from drivers.natnet.records import (
    KNOWN_VERSIONS,
    NAT_FRAMEOFDATA,
    AnalogData,
    AssetData,
    FrameOfData,
    LabeledMarkerData,
    MarkerSetData,
    MarkerSetDescription,
    ModelDefinitions,
    OtherDescription,
    ParseError,
    RigidBodyData,
    RigidBodyDescription,
    ServerInfo,
    SkeletonData,
    SkeletonDescription,
)

V31, V40, V41, V42 = (3, 1), (4, 0), (4, 1), (4, 2)


def i32(v: int) -> bytes:
    return struct.pack("<i", v)


def real_shaped_frame(version: tuple[int, int], tracked: bool = True) -> bytes:
    """What Motive sends for a UAM with 4 markers and one static stand body (emulator's scene)."""
    scene = Scene(body_id=1, extra_bodies=1, up_axis="y")
    frame = scene.frame(
        48213,
        (0.4, -0.2, 1.1),
        (0.9238795, 0.0, 0.0, 0.3826834),
        tracked,
        401.775,
        (10_000_000_000, 10_000_020_000, 10_000_080_000),
        (0, 0) if version[0] >= 4 else None,
    )
    return build.build_frame(frame, version)


# ---- known bytes -----------------------------------------------------------------------------------
def test_a_hand_packed_3_1_frame_parses_to_the_documented_fields() -> None:
    # given a 3.1 frame: one marker set of 1 marker, no unlabeled markers, one tracked rigid body,
    # no skeletons, one labeled marker, no force plates or devices, the trailer and the end tag
    payload = (
        i32(777)
        + i32(1)
        + b"uam\0"
        + i32(1)
        + struct.pack("<3f", 0.5, 1.5, -0.25)
        + i32(0)
        + i32(1)
        + struct.pack("<i3f4ffH", 1, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0, 0.001, 0x01)
        + i32(0)
        + i32(1)
        + struct.pack("<i3ffHf", (1 << 16) | 1, 0.5, 1.5, -0.25, 0.014, 0x04, 0.0002)
        + i32(0)
        + i32(0)
        + struct.pack("<IIdQQQ", 0x01020304, 2, 12.5, 1000, 1100, 1200)
        + struct.pack("<H", 0x02)
        + i32(0)
    )
    # when it is parsed as 3.1
    frame = parse_frame(payload, V31)
    # then every field is where the fact sheet says
    assert frame.frame_number == 777
    assert frame.marker_sets == (MarkerSetData("uam", (0.5, 1.5, -0.25)),)
    body = frame.rigid_bodies[0]
    assert (body.id, body.x_m, body.y_m, body.z_m, body.qw, body.tracking_valid) == (
        1,
        1.0,
        2.0,
        3.0,
        1.0,
        True,
    )
    assert frame.labeled_markers[0].id == 65537 and frame.labeled_markers[0].params == 0x04
    assert (frame.timecode, frame.timecode_subframe, frame.timestamp_s) == (0x01020304, 2, 12.5)
    assert (frame.stamp_mid_exposure_ticks, frame.stamp_data_received_ticks, frame.stamp_transmit_ticks) == (
        1000,
        1100,
        1200,
    )
    assert frame.params == 0x02 and frame.precision_timestamp is None
    # and the builder writes exactly these bytes back
    assert build.build_frame(frame, V31) == payload


def test_a_hand_packed_4_1_frame_with_section_sizes_and_an_asset_parses() -> None:
    # given a 4.1 frame: every section count is followed by its byte size; an asset section
    body = struct.pack("<i3f4ffH", 7, 0.1, 0.2, 0.3, 0.0, 0.7071068, 0.0, 0.7071068, 0.0, 0x01)
    asset = i32(9) + i32(0) + i32(1) + struct.pack("<i3ffHf", 3, 1.0, 1.0, 1.0, 0.01, 0, 0.0)
    payload = (
        i32(5)
        + i32(0) + i32(0)  # marker sets
        + i32(0) + i32(0)  # unlabeled
        + i32(1) + i32(38) + body  # rigid bodies
        + i32(0) + i32(0)  # skeletons
        + i32(1) + i32(len(asset)) + asset  # assets
        + i32(0) + i32(0)  # labeled markers
        + i32(0) + i32(0)  # force plates
        + i32(0) + i32(0)  # devices
        + struct.pack("<IIdQQQ", 0, 0, 1.0, 5, 6, 7)
        + struct.pack("<II", 11, 22)  # precision timestamp
        + struct.pack("<H", 0)
        + i32(0)
    )  # fmt: skip
    frame = parse_frame(payload, V41)
    assert frame.rigid_body(7) is not None and frame.rigid_body(7).qy == pytest.approx(0.7071068)
    assert frame.assets == (
        AssetData(9, (), (LabeledMarkerData(3, 1.0, 1.0, 1.0, pytest.approx(0.01), 0, 0.0),)),
    )
    assert frame.precision_timestamp == (11, 22)
    assert build.build_frame(frame, V41) == payload
    # and the client's fast path reads the same body and stamps
    fast = parse_frame_bodies(payload, V41)
    assert fast.rigid_bodies == frame.rigid_bodies and fast.stamp_transmit_ticks == 7


def test_a_3_x_frame_is_refused_as_4_1_and_vice_versa() -> None:
    # given frames of one version, when parsed with the other version's layout, then ParseError
    with pytest.raises(ParseError):
        parse_frame(real_shaped_frame(V31), V41)
    with pytest.raises(ParseError):
        parse_frame(real_shaped_frame(V41), V31)


@pytest.mark.parametrize("version", [(2, 9), (4, 3), (5, 0), (3, 2)])
def test_an_unknown_version_is_refused_not_guessed(version: tuple[int, int]) -> None:
    with pytest.raises(ParseError) as err:
        parse_frame(real_shaped_frame(V41), version)
    assert err.value.field == "version"
    with pytest.raises(ParseError):
        parse_frame_bodies(real_shaped_frame(V41), version)


# ---- strategies ------------------------------------------------------------------------------------
f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
i32s = st.integers(-(2**31), 2**31 - 1)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
names = st.text(st.characters(blacklist_characters="\0", blacklist_categories=("Cs",)), max_size=8)
xyz = st.lists(st.tuples(f32, f32, f32), max_size=3).map(lambda ps: tuple(c for p in ps for c in p))
bodies = st.builds(RigidBodyData, i32s, f32, f32, f32, f32, f32, f32, f32, f32, u16)
markers = st.builds(LabeledMarkerData, i32s, f32, f32, f32, f32, u16, f32)
analog = st.builds(AnalogData, i32s, st.lists(st.lists(f32, max_size=3).map(tuple), max_size=2).map(tuple))


def tup(s: st.SearchStrategy[object], n: int = 3) -> st.SearchStrategy[tuple[object, ...]]:
    return st.lists(s, max_size=n).map(tuple)


def frames_of(version: tuple[int, int]) -> st.SearchStrategy[FrameOfData]:
    assets = (
        tup(st.builds(AssetData, i32s, tup(bodies, 2), tup(markers, 2)), 2) if version >= V41 else st.just(())
    )
    if version >= V41:
        precision: st.SearchStrategy[object] = st.tuples(u32, u32)
    elif version[0] >= 4:
        precision = st.none() | st.tuples(u32, u32)
    else:
        precision = st.none()
    return st.builds(
        FrameOfData,
        i32s,
        tup(st.builds(MarkerSetData, names, xyz)),
        xyz,
        tup(bodies, 4),
        tup(st.builds(SkeletonData, i32s, tup(bodies, 2)), 2),
        assets,
        tup(markers, 4),
        tup(analog, 2),
        tup(analog, 2),
        u32,
        u32,
        st.floats(allow_nan=False, allow_infinity=False),
        u64,
        u64,
        u64,
        precision,
        u16,
    )


VERSIONS = [V31, V40, V41, V42, (3, 0)]


@pytest.mark.parametrize("version", VERSIONS)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_every_frame_round_trips_through_build_and_parse(
    version: tuple[int, int], data: st.DataObject
) -> None:
    # given any frame this version can carry
    frame = data.draw(frames_of(version))
    # when it is built and parsed again
    payload = build.build_frame(frame, version)
    back = parse_frame(payload, version)
    # then nothing is lost or changed, and the fast path agrees on what it reads
    assert back == frame
    fast = parse_frame_bodies(payload, version)
    assert fast.rigid_bodies == frame.rigid_bodies
    assert (fast.frame_number, fast.timestamp_s, fast.params) == (
        frame.frame_number,
        frame.timestamp_s,
        frame.params,
    )
    assert fast.stamp_mid_exposure_ticks == frame.stamp_mid_exposure_ticks


# ---- malformed input -------------------------------------------------------------------------------
@pytest.mark.parametrize("version", [V31, V41])
@pytest.mark.parametrize("tracked", [True, False])
def test_truncation_at_every_byte_offset_raises_parse_error(version: tuple[int, int], tracked: bool) -> None:
    # given a real-shaped frame (two marker sets, two bodies, eight labeled markers)
    payload = real_shaped_frame(version, tracked)
    datagram = build.build_packet(NAT_FRAMEOFDATA, payload)
    for cut in range(len(payload)):
        # when only the first `cut` bytes arrive, then both parsers raise ParseError (and nothing else)
        with pytest.raises(ParseError):
            parse_frame(payload[:cut], version)
        with pytest.raises(ParseError):
            parse_frame_bodies(payload[:cut], version)
        # and the datagram's header gives the truncation away too
        with pytest.raises(ParseError):
            parse_packet(datagram[: 4 + cut])
    assert parse_frame(payload, version).frame_number == 48213


@pytest.mark.parametrize("version", [V31, V41])
@settings(max_examples=300, deadline=None)
@given(junk=st.binary(max_size=600))
def test_random_bytes_give_parse_error_or_a_frame_never_another_exception(
    version: tuple[int, int], junk: bytes
) -> None:
    for parse in (parse_frame, parse_frame_bodies, parse_model_definitions):
        with contextlib.suppress(ParseError):
            parse(junk, version)
    for other in (parse_server_info, parse_packet, parse_echo_response, parse_connect):
        with contextlib.suppress(ParseError):
            other(junk)


@pytest.mark.parametrize("version", [V31, V41])
@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_corrupted_frames_never_escape_as_another_exception_or_a_non_finite_tracked_pose(
    version: tuple[int, int], data: st.DataObject
) -> None:
    # given a real-shaped frame with a few bytes overwritten anywhere
    payload = bytearray(real_shaped_frame(version))
    for _ in range(data.draw(st.integers(1, 4))):
        payload[data.draw(st.integers(0, len(payload) - 1))] = data.draw(st.integers(0, 255))
    # when it is parsed, then it is refused, or every tracked body in it is finite
    for parse in (parse_frame, parse_frame_bodies):
        try:
            frame = parse(bytes(payload), version)
        except ParseError:
            continue
        for body in frame.rigid_bodies:
            if body.tracking_valid:
                assert all(math.isfinite(v) for v in body[1:9])


def corrupt(payload: bytes, offset: int, value: bytes) -> bytes:
    return payload[:offset] + value + payload[offset + len(value) :]


def test_a_huge_count_is_refused_at_once_naming_the_section() -> None:
    payload = corrupt(real_shaped_frame(V31), 4, i32(2**31 - 1))
    with pytest.raises(ParseError) as err:
        parse_frame(payload, V31)
    assert err.value.field == "marker_sets.count" and err.value.offset == 4


def test_a_negative_count_is_refused() -> None:
    with pytest.raises(ParseError) as err:
        parse_frame_bodies(corrupt(real_shaped_frame(V31), 4, i32(-1)), V31)
    assert err.value.field == "marker_sets.count"


def test_a_4_1_section_size_that_disagrees_with_its_content_is_refused() -> None:
    # given a 4.1 frame whose marker-set section says one byte more than it holds
    payload = real_shaped_frame(V41)
    size = struct.unpack_from("<i", payload, 8)[0]
    bad = corrupt(payload, 8, i32(size + 1))
    for parse in (parse_frame, parse_frame_bodies):
        with pytest.raises(ParseError) as err:
            parse(bad, V41)
        assert err.value.field.startswith("marker_sets")


def nan_in_body(tracked: bool) -> tuple[bytes, FrameOfData]:
    frame = FrameOfData(
        1, (), (), (RigidBodyData(1, math.nan, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1 if tracked else 0),),
        (), (), (), (), (), 0, 0, 0.0, 1, 2, 3, None, 0,
    )  # fmt: skip
    return build.build_frame(frame, V31), frame


def test_a_non_finite_value_in_a_tracked_body_is_refused_naming_the_record() -> None:
    payload, _ = nan_in_body(tracked=True)
    for parse in (parse_frame, parse_frame_bodies):
        with pytest.raises(ParseError) as err:
            parse(payload, V31)
        assert err.value.field == "rigid_bodies[0]"


def test_a_non_finite_value_in_an_untracked_body_is_kept_as_not_a_measurement() -> None:
    payload, _ = nan_in_body(tracked=False)
    body = parse_frame_bodies(payload, V31).rigid_bodies[0]
    assert not body.tracking_valid and math.isnan(body.x_m)


def test_a_non_finite_marker_is_refused_by_the_full_parser() -> None:
    frame = parse_frame(real_shaped_frame(V31), V31)
    bad = frame._replace(labeled_markers=(frame.labeled_markers[0]._replace(x_m=math.inf),))
    with pytest.raises(ParseError) as err:
        parse_frame(build.build_frame(bad, V31), V31)
    assert err.value.field == "labeled_markers"


def test_a_wrong_end_tag_and_trailing_bytes_are_refused() -> None:
    payload = real_shaped_frame(V31)
    with pytest.raises(ParseError) as err:
        parse_frame(corrupt(payload, len(payload) - 4, i32(7)), V31)
    assert err.value.field == "end_of_data"
    with pytest.raises(ParseError) as err:
        parse_frame_bodies(payload + b"\0\0", V31)
    assert err.value.field == "frame_params"


def test_the_precision_timestamp_is_required_in_4_1_optional_in_4_0_and_absent_in_3_x() -> None:
    # given the same content built as 4.0 with and without the precision timestamp
    frame = parse_frame(real_shaped_frame(V40), V40)
    assert frame.precision_timestamp == (0, 0)
    without = build.build_frame(frame._replace(precision_timestamp=None), V40)
    assert parse_frame(without, V40).precision_timestamp is None
    # then a 4.1 frame without it is truncated, and a 3.1 frame with 8 more bytes is malformed
    with pytest.raises(ValueError):
        build.build_frame(frame._replace(precision_timestamp=None), V41)
    four_one = real_shaped_frame(V41)
    with pytest.raises(ParseError):
        parse_frame(four_one[:-14] + four_one[-6:], V41)
    three = real_shaped_frame(V31)
    with pytest.raises(ParseError):
        parse_frame(three[:-6] + bytes(8) + three[-6:], V31)


def test_a_datagram_whose_length_disagrees_with_its_header_is_refused() -> None:
    datagram = build.build_packet(NAT_FRAMEOFDATA, real_shaped_frame(V41))
    assert parse_packet(datagram)[0] == NAT_FRAMEOFDATA
    for bad in (b"", b"\x07\x00", datagram + b"x", datagram[:-1]):
        with pytest.raises(ParseError) as err:
            parse_packet(bad)
        assert err.value.field.startswith("header")


# ---- server info, connect, echo, model definitions -------------------------------------------------
@settings(max_examples=100, deadline=None)
@given(
    name=st.text(st.characters(blacklist_characters="\0", blacklist_categories=("Cs",)), max_size=40).filter(
        lambda s: len(s.encode()) < 256
    ),
    app=st.tuples(*[st.integers(0, 255)] * 4),
    natnet=st.tuples(*[st.integers(0, 255)] * 4),
    frequency=u64,
    port=u16,
    multicast=st.booleans(),
    group=st.tuples(*[st.integers(0, 255)] * 4),
)
def test_server_info_round_trips(
    name: str,
    app: tuple[int, ...],
    natnet: tuple[int, ...],
    frequency: int,
    port: int,
    multicast: bool,
    group: tuple[int, ...],
) -> None:
    info = ServerInfo(name, app, natnet, frequency, port, multicast, ".".join(map(str, group)))  # type: ignore[arg-type]
    payload = build.build_server_info(info)
    assert len(payload) == 279
    assert parse_server_info(payload) == info


def test_server_info_of_natnet_2_is_read_without_connection_fields_and_other_lengths_refused() -> None:
    short = build.build_server_info(ServerInfo("Motive", (1, 10, 0, 0), (2, 10, 0, 0)))
    assert len(short) == 264
    info = parse_server_info(short)
    assert info.natnet_version == (2, 10, 0, 0) and info.clock_frequency_hz is None
    for n in (0, 100, 270, 278):
        with pytest.raises(ParseError):
            parse_server_info(bytes(n))


def test_connect_is_read_from_the_269_byte_form_a_bare_name_or_nothing() -> None:
    request = parse_connect(build.build_connect("Ping", (4, 1, 0, 0), (4, 1, 0, 0), (3, 1, 0, 0)))
    assert (request.name, request.requested_version) == ("Ping", (3, 1, 0, 0))
    assert parse_connect(b"Ping\0").name == "Ping"
    assert parse_connect(b"").requested_version == (0, 0, 0, 0)


def test_echo_response_is_token_then_server_ticks() -> None:
    assert parse_echo_response(build.build_echo_response(0xABCDEF, 123456789)) == (0xABCDEF, 123456789)
    with pytest.raises(ParseError):
        parse_echo_response(b"\0" * 8)


def model_definitions(version: tuple[int, int]) -> ModelDefinitions:
    names4 = ("a", "b", "c") if version >= V40 else None
    body = RigidBodyDescription(
        "uam", 1, -1, (0.0, 0.5, 0.0), (0.0, 0.0, 0.0, 1.0) if version >= V42 else None,
        (0.25, 0.0, 0.0, -0.25, 0.0, 0.0, 0.0, 0.0, 0.5), (1, 2, 3), names4,
    )  # fmt: skip
    datasets: list[object] = [
        MarkerSetDescription("uam", ("uam_1", "uam_2", "uam_3")),
        body,
        SkeletonDescription("person", 4, (body,)),
    ]
    if version >= V41:
        datasets.append(OtherDescription(5, b"camera bytes"))
    return ModelDefinitions(tuple(datasets))  # type: ignore[arg-type]


@pytest.mark.parametrize("version", [V31, V40, V41, V42])
def test_model_definitions_round_trip_for_each_layout(version: tuple[int, int]) -> None:
    defs = model_definitions(version)
    back = parse_model_definitions(build.build_model_definitions(defs, version), version)
    assert back == defs
    assert back.rigid_body_names() == {1: "uam"}


def test_model_definitions_with_a_dataset_3_x_cannot_step_over_are_refused_naming_it() -> None:
    payload = i32(1) + i32(3) + b"forceplate bytes"
    with pytest.raises(ParseError) as err:
        parse_model_definitions(payload, V31)
    assert err.value.field == "datasets[0].type" and "force plate" in err.value.detail


def test_truncated_model_definitions_raise_parse_error_at_every_offset() -> None:
    payload = build.build_model_definitions(model_definitions(V41), V41)
    for cut in range(len(payload)):
        with pytest.raises(ParseError):
            parse_model_definitions(payload[:cut], V41)


# ---- axes: Motive Y-up -> teleopd Z-up -------------------------------------------------------------
R_MOTIVE_TO_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def test_lifting_in_motive_raises_z_in_the_world_and_the_axes_map_as_documented() -> None:
    # given a body 1.2 m up (Motive +Y), 0.3 m along Motive +X and 0.4 m along Motive +Z
    assert frames.position_to_world(0.3, 1.2, 0.4) == (0.3, -0.4, 1.2)
    # and the inverse gives the Motive position back
    assert frames.position_from_world(0.3, -0.4, 1.2) == (0.3, 1.2, 0.4)
    # with Motive streaming Z-up the position passes through
    assert frames.position_to_world(0.3, 1.2, 0.4, "z") == (0.3, 1.2, 0.4)


def test_a_yaw_about_motive_up_is_a_yaw_about_world_up() -> None:
    # given a 30 deg turn about Motive's +Y (quaternion x, y, z, w)
    half = math.radians(30.0) / 2
    q = frames.quaternion_to_world(0.0, math.sin(half), 0.0, math.cos(half))
    # then it is a 30 deg turn about the world's +Z (yaw increases)
    assert q is not None
    yaw = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_euler("ZYX")[0]
    assert yaw == pytest.approx(math.radians(30.0))


def test_a_body_level_in_motive_is_level_in_the_world() -> None:
    q = frames.quaternion_to_world(0.0, 0.0, 0.0, 1.0)
    assert q == (1.0, 0.0, 0.0, 0.0)


unit_quaternions = st.tuples(*[st.floats(-1.0, 1.0)] * 4).filter(
    lambda q: math.sqrt(sum(c * c for c in q)) > 0.1
)


@given(q=unit_quaternions)
def test_the_attitude_map_is_the_change_of_axes_on_both_sides(q: tuple[float, float, float, float]) -> None:
    # given any rotation R_m streamed by Motive (normalised; x, y, z, w)
    n = math.sqrt(sum(c * c for c in q))
    qx, qy, qz, qw = (c / n for c in q)
    r_m = Rotation.from_quat([qx, qy, qz, qw]).as_matrix()
    # when mapped to the world
    w = frames.quaternion_to_world(qx, qy, qz, qw)
    assert w is not None
    r_w = Rotation.from_quat([w[1], w[2], w[3], w[0]]).as_matrix()
    # then R_w = R R_m R^T, the quaternion is unit, and the inverse map gives Motive's quaternion back
    assert np.allclose(r_w, R_MOTIVE_TO_WORLD @ r_m @ R_MOTIVE_TO_WORLD.T, atol=1e-9)
    assert math.isclose(math.sqrt(sum(c * c for c in w)), 1.0, rel_tol=1e-12)
    back = frames.quaternion_from_world(*w)
    assert np.allclose(back, (qx, qy, qz, qw), atol=1e-12)


def test_a_quaternion_that_is_not_a_rotation_is_refused() -> None:
    assert frames.quaternion_to_world(0.0, 0.0, 0.0, 0.0) is None
    assert frames.quaternion_to_world(0.0, 0.0, 0.0, 1.5) is None
    assert frames.quaternion_to_world(math.nan, 0.0, 0.0, 1.0) is None
    # while float32 rounding of a unit quaternion is accepted and normalised
    q = frames.quaternion_to_world(0.0, 0.0, 0.0, 1.0000001)
    assert q is not None and q[0] == 1.0


# ---- independent parsers from PyPI -----------------------------------------------------------------
@pytest.mark.parametrize("version", [V31, V41])
@pytest.mark.parametrize("tracked", [True, False])
def test_the_independent_natnet_package_reads_our_frames_the_same_way(
    version: tuple[int, int], tracked: bool
) -> None:
    """PyPI ``natnet`` 0.3.0 (T. Schneider; fact sheet source [TS]). It never reads the 4.x precision
    timestamp, so only the fields before it are compared for 4.1."""
    natnet = pytest.importorskip("natnet", reason="PyPI natnet (independent parser) is not installed")
    del natnet
    from natnet.data_frame import DataFrame
    from natnet.packet_buffer import PacketBuffer
    from natnet.version import Version

    payload = real_shaped_frame(version, tracked)
    ours = parse_frame(payload, version)
    theirs = DataFrame.read_from_buffer(PacketBuffer(payload), Version(*version))
    assert theirs.prefix.frame_number == ours.frame_number
    assert [(m.model_name, [c for p in m.marker_pos_list for c in p]) for m in theirs.marker_sets] == [
        (m.name, list(m.positions_m)) for m in ours.marker_sets
    ]
    assert [(b.id_num, *b.pos, *b.rot, b.tracking_valid) for b in theirs.rigid_bodies] == [
        (b.id, b.x_m, b.y_m, b.z_m, b.qx, b.qy, b.qz, b.qw, b.tracking_valid) for b in ours.rigid_bodies
    ]
    assert [(m.id_num, *m.pos, m.param) for m in theirs.labeled_markers] == [
        (m.id, m.x_m, m.y_m, m.z_m, m.params) for m in ours.labeled_markers
    ]
    suffix = theirs.suffix
    assert (suffix.timestamp, suffix.stamp_camera_mid_exposure, suffix.stamp_transmit) == (
        ours.timestamp_s,
        ours.stamp_mid_exposure_ticks,
        ours.stamp_transmit_ticks,
    )


@pytest.mark.parametrize("version", [V31, V41])
def test_the_independent_new_natnet_client_package_reads_our_frames_the_same_way(
    version: tuple[int, int],
) -> None:
    """PyPI ``new-natnet-client`` 4.1.2 (fact sheet source [NC]), with its separate 3.0 and 4.1 unpackers."""
    pytest.importorskip(
        "new_natnet_client", reason="PyPI new-natnet-client (independent parser) is not installed"
    )
    from new_natnet_client.Unpackers import DataUnpackerV3_0, DataUnpackerV4_1

    payload = real_shaped_frame(version)
    ours = parse_frame(payload, version)
    unpacker = DataUnpackerV4_1 if version >= V41 else DataUnpackerV3_0
    theirs = unpacker.unpack_mocap_data(payload)
    assert theirs.prefix_data.frame_number == ours.frame_number
    assert [
        (b.id, b.pos.x, b.pos.y, b.pos.z, b.rot.x, b.rot.y, b.rot.z, b.rot.w, b.tracking)
        for b in theirs.rigid_body_data.rigid_bodies
    ] == [(b.id, b.x_m, b.y_m, b.z_m, b.qx, b.qy, b.qz, b.qw, b.tracking_valid) for b in ours.rigid_bodies]
    assert [m.id for m in theirs.labeled_marker_data.markers] == [m.id for m in ours.labeled_markers]
    suffix = theirs.suffix_data
    assert (suffix.timestamp, suffix.camera_mid_exposure, suffix.stamp_transmit) == (
        ours.timestamp_s,
        ours.stamp_mid_exposure_ticks,
        ours.stamp_transmit_ticks,
    )
    assert suffix.tracked_models_changed == bool(ours.params & 0x02)


def test_every_known_version_has_a_builder_and_parser() -> None:
    for version in KNOWN_VERSIONS:
        assert parse_frame(real_shaped_frame(version), version).rigid_body(1) is not None
