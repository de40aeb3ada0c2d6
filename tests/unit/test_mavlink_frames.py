"""ENU/FLU <-> NED/FRD conversions of the MAVLink driver: round trips, rotation algebra, known poses.

The reference for the rotation checks is scipy's Rotation (an independent implementation): a map of the
world axes P and of the body axes T turn an attitude R (body in world) into P R T. Known poses are the
worked example of the fact sheet (shared/protocols/mavlink-px4.md, section 8).
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers.mavlink.frames import (
    WorldFrame,
    body_flu_to_frd,
    body_frd_to_flu,
    euler_px4_to_world,
    euler_world_to_px4,
    quaternion_px4_to_world,
    quaternion_to_euler_zyx,
    quaternion_world_to_px4,
    vector_px4_to_world,
    vector_world_to_px4,
    wrap_pi,
)

FRAMES = list(WorldFrame)
finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite)
angle = st.floats(min_value=-math.pi, max_value=math.pi, allow_nan=False)
pitch_away_from_gimbal_lock = st.floats(min_value=-1.4, max_value=1.4, allow_nan=False)
unit_quaternion = (
    st.tuples(*(st.floats(min_value=-1.0, max_value=1.0, allow_nan=False) for _ in range(4)))
    .filter(lambda q: sum(c * c for c in q) > 1e-3)
    .map(lambda q: tuple(c / math.sqrt(sum(x * x for x in q)) for c in q))
)

WORLD_AXES = {
    WorldFrame.FLU: np.diag([1.0, -1.0, -1.0]),  # FLU-local -> FRD-local
    WorldFrame.ENU: np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),  # ENU -> NED
}
BODY_AXES = np.diag([1.0, -1.0, -1.0])  # FLU -> FRD


def rotation_wxyz(q: tuple[float, ...]) -> Rotation:
    return Rotation.from_quat([q[1], q[2], q[3], q[0]])  # scipy is scalar-last


def same_rotation(a: tuple[float, ...], b: tuple[float, ...], tol: float = 1e-9) -> bool:
    """Quaternions q and -q are the same rotation."""
    d = sum(x * y for x, y in zip(a, b, strict=True))
    return abs(abs(d) - 1.0) < tol


@pytest.mark.parametrize("frame", FRAMES)
@given(v=vec3)
def test_world_vector_round_trip_returns_the_input(frame: WorldFrame, v: tuple[float, float, float]) -> None:
    # given a world vector; when it goes to PX4's frame and back; then it is unchanged
    assert vector_px4_to_world(vector_world_to_px4(v, frame), frame) == pytest.approx(v)


@pytest.mark.parametrize("frame", FRAMES)
@given(v=vec3)
def test_world_vector_map_is_the_axis_permutation_matrix(
    frame: WorldFrame, v: tuple[float, float, float]
) -> None:
    # given a world vector; when converted; then it equals P v for the frame's axis map P
    assert vector_world_to_px4(v, frame) == pytest.approx(tuple(WORLD_AXES[frame] @ np.array(v)))


@given(v=vec3)
def test_body_vector_flu_frd_round_trip_and_axes(v: tuple[float, float, float]) -> None:
    # given a body-frame rate; when mapped FLU -> FRD and back; then y and z flip once and return
    frd = body_flu_to_frd(v)
    assert frd == pytest.approx(tuple(BODY_AXES @ np.array(v)))
    assert body_frd_to_flu(frd) == pytest.approx(v)


@pytest.mark.parametrize("frame", FRAMES)
@given(q=unit_quaternion)
def test_quaternion_round_trip_is_the_same_rotation(frame: WorldFrame, q: tuple[float, ...]) -> None:
    # given an attitude quaternion; when converted to PX4 and back; then the rotation is unchanged
    back = quaternion_px4_to_world(quaternion_world_to_px4(q, frame), frame)
    assert same_rotation(back, q)


@pytest.mark.parametrize("frame", FRAMES)
@given(q=unit_quaternion)
def test_quaternion_map_equals_world_and_body_axis_change(frame: WorldFrame, q: tuple[float, ...]) -> None:
    # given body FLU in W as R; when converted; then it is P R T (world axes P, body axes T), unit length
    q_px4 = quaternion_world_to_px4(q, frame)
    assert math.isclose(math.fsum(c * c for c in q_px4), 1.0, rel_tol=1e-9)
    expected = WORLD_AXES[frame] @ rotation_wxyz(q).as_matrix() @ BODY_AXES
    assert np.allclose(rotation_wxyz(q_px4).as_matrix(), expected, atol=1e-9)


@pytest.mark.parametrize("frame", FRAMES)
@given(roll=angle, pitch=pitch_away_from_gimbal_lock, yaw=angle)
def test_euler_map_agrees_with_the_quaternion_map(
    frame: WorldFrame, roll: float, pitch: float, yaw: float
) -> None:
    # given ZYX Euler angles in W; when converted directly and through the quaternion; then they agree
    q = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()  # x, y, z, w
    q_wxyz = (q[3], q[0], q[1], q[2])
    via_quaternion = quaternion_to_euler_zyx(quaternion_world_to_px4(q_wxyz, frame))
    direct = euler_world_to_px4((roll, pitch, yaw), frame)
    # (roll and yaw compared modulo 2 pi: -pi and pi are the same angle)
    assert wrap_pi(direct[0] - via_quaternion[0]) == pytest.approx(0.0, abs=1e-7)
    assert direct[1] == pytest.approx(via_quaternion[1], abs=1e-7)
    assert wrap_pi(direct[2] - via_quaternion[2]) == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize("frame", FRAMES)
@given(roll=angle, pitch=pitch_away_from_gimbal_lock, yaw=angle)
def test_euler_round_trip_returns_the_input(frame: WorldFrame, roll: float, pitch: float, yaw: float) -> None:
    back = euler_px4_to_world(euler_world_to_px4((roll, pitch, yaw), frame), frame)
    assert back[0] == pytest.approx(roll) and back[1] == pytest.approx(pitch)
    assert wrap_pi(back[2] - yaw) == pytest.approx(0.0, abs=1e-9)


@given(q=unit_quaternion)
def test_quaternion_to_euler_rebuilds_the_same_rotation(q: tuple[float, ...]) -> None:
    # given a unit quaternion; when converted to ZYX Euler; then scipy's rotation of those angles is q
    r, p, y = quaternion_to_euler_zyx(q)
    assert -math.pi / 2 <= p <= math.pi / 2
    rebuilt = Rotation.from_euler("ZYX", [y, p, r]).as_matrix()
    tol = 1e-9 if abs(p) < 1.4 else 1e-6  # asin loses precision next to the ZYX singularity
    assert np.allclose(rebuilt, rotation_wxyz(q).as_matrix(), atol=tol)


# -- the fact sheet's worked example (section 8) --------------------------------------------------
P_W = (1.0, 2.0, 0.5)
V_W = (0.2, 0.1, -0.05)
YAW_30 = math.radians(30.0)
Q_W = (math.cos(YAW_30 / 2), 0.0, 0.0, math.sin(YAW_30 / 2))
RATES_FLU = (0.1, 0.2, 0.3)


def test_worked_example_to_local_frd() -> None:
    # given the example pose in a z-up room frame; when sent as LOCAL_FRD; then the sheet's values
    f = WorldFrame.FLU
    assert vector_world_to_px4(P_W, f) == pytest.approx((1.0, -2.0, -0.5))
    assert vector_world_to_px4(V_W, f) == pytest.approx((0.2, -0.1, 0.05))
    assert quaternion_world_to_px4(Q_W, f) == pytest.approx((0.9659, 0.0, 0.0, -0.2588), abs=1e-4)
    assert euler_world_to_px4((0.0, 0.0, YAW_30), f) == pytest.approx((0.0, 0.0, -YAW_30))
    assert body_flu_to_frd(RATES_FLU) == pytest.approx((0.1, -0.2, -0.3))


def test_worked_example_to_local_ned_when_the_world_is_enu() -> None:
    # given the example pose with W = ENU; when sent as LOCAL_NED; then yaw is 60 deg from north
    f = WorldFrame.ENU
    assert vector_world_to_px4(P_W, f) == pytest.approx((2.0, 1.0, -0.5))
    assert vector_world_to_px4(V_W, f) == pytest.approx((0.1, 0.2, 0.05))
    assert quaternion_world_to_px4(Q_W, f) == pytest.approx((0.8660, 0.0, 0.0, 0.5000), abs=1e-4)
    assert euler_world_to_px4((0.0, 0.0, YAW_30), f)[2] == pytest.approx(math.radians(60.0))


def test_attitude_from_px4_with_yaw_minus_30_deg_is_world_yaw_plus_30_deg() -> None:
    # given PX4's ATTITUDE (0, 0, -0.5236) in LOCAL_FRD; when converted back; then world yaw is +30 deg
    roll, pitch, yaw = euler_px4_to_world((0.0, 0.0, -0.5236), WorldFrame.FLU)
    assert (roll, pitch) == (0.0, 0.0)
    assert math.degrees(yaw) == pytest.approx(30.0, abs=1e-3)


def test_nose_down_pitch_in_world_is_nose_down_in_frd() -> None:
    # given body x tilted down 10 deg (positive pitch about FLU y, which points left, lowers the nose);
    # when converted; then PX4's pitch is -10 deg (FRD pitch is positive nose-up about y right)
    pitch = math.radians(10.0)
    assert euler_world_to_px4((0.0, pitch, 0.0), WorldFrame.FLU)[1] == pytest.approx(-pitch)
    # and the nose's world direction agrees in both frames
    nose_world = Rotation.from_euler("ZYX", [0.0, pitch, 0.0]).apply([1.0, 0.0, 0.0])
    assert nose_world[2] < 0.0, "positive FLU pitch lowers the nose"
    assert vector_world_to_px4(tuple(nose_world), WorldFrame.FLU)[2] > 0.0, "down is +z in FRD"


@pytest.mark.parametrize("pitch_deg", [90.0, -90.0])
@pytest.mark.parametrize("yaw_deg", [0.0, 40.0, -130.0])
def test_quaternion_to_euler_at_gimbal_lock_keeps_the_rotation(pitch_deg: float, yaw_deg: float) -> None:
    # given an attitude pitched exactly +-90 deg; when decomposed; then roll is 0 and the rotation is kept
    r = Rotation.from_euler("ZYX", [math.radians(yaw_deg), math.radians(pitch_deg), 0.3])
    x, y, z, w = r.as_quat()
    roll, pitch, yaw = quaternion_to_euler_zyx((w, x, y, z))
    assert roll == 0.0 and pitch == pytest.approx(math.radians(pitch_deg))
    assert np.allclose(Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix(), r.as_matrix(), atol=1e-9)
