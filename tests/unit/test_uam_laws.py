"""Laws (5), (6), (8), (9), (11) and the Euler kinematics of the UAM (teleopd.control.uam)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from teleopd.control.uam import (
    ArmMapParams,
    AttitudeParams,
    PositionControlParams,
    TeleopParams,
    ThrustParams,
    applied_thrust_vector,
    arm_joint_targets,
    attitude_rate_command,
    body_to_world_velocity,
    extract_thrust_attitude,
    position_control,
    teleop_velocity_body,
    wrap_angle_rad,
)
from teleopd.errors import ConfigError

MASS_KG = 2.5
G_M_S2 = 9.81
TILT_MAX_RAD = 0.6
THRUST = ThrustParams(thrust_min_n=2.0, thrust_max_n=60.0, tilt_max_rad=TILT_MAX_RAD)
TELEOP = TeleopParams(
    v_max_m_s=np.array([0.4, 0.5, 0.3]),
    p_h_max_m=np.array([0.2, 0.1, 0.25]),
    axis_map=(0, 1, 2),
    axis_sign=np.array([1.0, 1.0, 1.0]),
)
ARM = ArmMapParams(
    haptic_gripper_open_rad=0.2,
    haptic_gripper_closed_rad=1.0,
    uam_gripper_open_rad=-0.5,
    uam_gripper_closed_rad=1.5,
    joint_min_rad=np.array([-1.0, -1.0, -1.0]),
    joint_max_rad=np.array([1.0, 1.0, 1.2]),
)
POSITION = PositionControlParams(
    mass_kg=MASS_KG,
    gravity_m_s2=G_M_S2,
    k_p=np.diag([4.0, 4.0, 8.0]),
    k_d=np.diag([3.0, 3.0, 4.8]),
)
ATTITUDE = AttitudeParams(k_r=np.diag([12.0, 12.0, 10.0]), body_rate_max_rad_s=np.array([3.0, 3.0, 2.5]))

finite = st.floats(min_value=-1e3, max_value=1e3, allow_nan=False)
anything = st.floats(allow_nan=True, allow_infinity=True)


def rotation_zyx(euler_rad: np.ndarray) -> np.ndarray:
    """R = R_z(yaw) R_y(pitch) R_x(roll), built from scipy (independent of teleopd)."""
    roll, pitch, yaw = euler_rad
    return np.asarray(Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_matrix())


# ------------------------------------------------------------------------------------------ Eq. (5)


def test_teleop_velocity_saturates_at_v_max() -> None:
    # given a displacement far beyond p_h_max on every axis
    p_h = np.array([10.0, -10.0, 10.0])
    # when mapped
    v = teleop_velocity_body(p_h, TELEOP)
    # then each axis sits at its own v_max, with the sign of the displacement
    np.testing.assert_allclose(v, [0.4, -0.5, 0.3], rtol=1e-12)


@given(st.tuples(finite, finite, finite))
def test_teleop_velocity_is_odd_and_bounded(p: tuple[float, float, float]) -> None:
    p_h = np.array(p)
    v = teleop_velocity_body(p_h, TELEOP)
    np.testing.assert_allclose(teleop_velocity_body(-p_h, TELEOP), -v, atol=1e-15)
    assert np.all(np.abs(v) <= TELEOP.v_max_m_s)


def test_teleop_velocity_slope_at_zero_is_v_max_over_p_max() -> None:
    eps = 1e-7
    for axis in range(3):
        p_h = np.zeros(3)
        p_h[axis] = eps
        slope = teleop_velocity_body(p_h, TELEOP)[axis] / eps
        assert slope == pytest.approx(TELEOP.v_max_m_s[axis] / TELEOP.p_h_max_m[axis], rel=1e-9)


def test_teleop_velocity_matches_tanh_law_away_from_zero() -> None:
    p_h = np.array([0.1, -0.05, 0.3])
    expected = TELEOP.v_max_m_s * np.tanh(p_h / TELEOP.p_h_max_m)
    np.testing.assert_allclose(teleop_velocity_body(p_h, TELEOP), expected, rtol=1e-14)


def test_teleop_axis_map_and_sign_route_each_haptic_axis_to_its_body_axis() -> None:
    # given body x <- haptic z (negated), body y <- haptic x, body z <- haptic y
    params = TeleopParams(
        v_max_m_s=np.array([0.4, 0.5, 0.3]),
        p_h_max_m=np.array([0.2, 0.1, 0.25]),
        axis_map=(2, 0, 1),
        axis_sign=np.array([-1.0, 1.0, 1.0]),
    )
    table = [
        # haptic axis moved, body axis that must move, sign
        (2, 0, -1.0),
        (0, 1, 1.0),
        (1, 2, 1.0),
    ]
    for haptic_axis, body_axis, sign in table:
        p_h = np.zeros(3)
        p_h[haptic_axis] = 0.05
        v = teleop_velocity_body(p_h, params)
        expected = np.zeros(3)
        expected[body_axis] = (
            sign * params.v_max_m_s[body_axis] * math.tanh(0.05 / params.p_h_max_m[body_axis])
        )
        np.testing.assert_allclose(v, expected, atol=1e-15)


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_teleop_velocity_of_invalid_displacement_is_zero(bad: float) -> None:
    assert np.array_equal(teleop_velocity_body(np.array([0.1, bad, 0.0]), TELEOP), np.zeros(3))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"v_max_m_s": np.array([0.4, -0.4, 0.4])}, "v_max_m_s"),
        ({"p_h_max_m": np.array([0.2, 0.0, 0.2])}, "p_h_max_m"),
        ({"axis_map": (0, 0, 2)}, "axis_map"),
        ({"axis_sign": np.array([1.0, 0.5, 1.0])}, "axis_sign"),
        ({"v_max_m_s": np.array([0.4, 0.4])}, "v_max_m_s"),
    ],
)
def test_teleop_params_reject_bad_fields_naming_them(kwargs: dict[str, object], field: str) -> None:
    base: dict[str, object] = {
        "v_max_m_s": np.array([0.4, 0.4, 0.4]),
        "p_h_max_m": np.array([0.2, 0.2, 0.2]),
        "axis_map": (0, 1, 2),
        "axis_sign": np.ones(3),
    }
    base.update(kwargs)
    with pytest.raises(ConfigError, match=field):
        TeleopParams(**base)  # type: ignore[arg-type]


def test_body_to_world_velocity_rotates_by_yaw() -> None:
    table = [
        # yaw, body velocity, world velocity
        (0.0, [1.0, 0.0, 0.2], [1.0, 0.0, 0.2]),
        (math.pi / 2, [1.0, 0.0, 0.2], [0.0, 1.0, 0.2]),
        (math.pi / 2, [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]),
        (math.pi, [0.3, -0.4, 0.0], [-0.3, 0.4, 0.0]),
    ]
    for yaw, v_body, v_world in table:
        np.testing.assert_allclose(body_to_world_velocity(np.array(v_body), yaw), v_world, atol=1e-15)


@given(finite, st.tuples(finite, finite, finite))
def test_body_to_world_velocity_equals_rz_times_v(yaw: float, v: tuple[float, float, float]) -> None:
    r_z = np.asarray(Rotation.from_euler("z", yaw).as_matrix())
    np.testing.assert_allclose(body_to_world_velocity(np.array(v), yaw), r_z @ np.array(v), atol=1e-9)


def test_body_to_world_velocity_of_invalid_input_is_zero() -> None:
    assert np.array_equal(body_to_world_velocity(np.array([0.1, 0.2, 0.0]), math.nan), np.zeros(3))


# ------------------------------------------------------------------------------------------ Eq. (6)


def test_arm_joints_cancel_roll_and_pitch() -> None:
    targets = arm_joint_targets(np.array([0.1, -0.2, 2.0]), 0.2, ARM)
    np.testing.assert_allclose(targets[:2], [-0.1, 0.2], atol=1e-15)


def test_arm_gripper_maps_haptic_range_linearly_onto_uam_range() -> None:
    table = [
        # haptic gripper, UAM gripper
        (0.2, -0.5),  # open -> open
        (0.6, 0.5),  # midpoint -> midpoint
        (0.8, 1.0),
    ]
    for haptic, uam in table:
        assert arm_joint_targets(np.zeros(3), haptic, ARM)[2] == pytest.approx(uam, abs=1e-12)


def test_arm_gripper_closed_maps_to_uam_closed_within_limits() -> None:
    # the closed value (1.5) is beyond the joint limit (1.2): the limit wins
    assert arm_joint_targets(np.zeros(3), 1.0, ARM)[2] == pytest.approx(1.2)


def test_arm_joints_are_clamped_to_their_limits() -> None:
    targets = arm_joint_targets(np.array([1.5, -1.5, 0.0]), -5.0, ARM)
    np.testing.assert_allclose(targets, [-1.0, 1.0, -1.0])


def test_arm_joints_of_invalid_inputs_are_neutral_and_holding() -> None:
    targets = arm_joint_targets(np.array([math.nan, 0.1, 0.0]), math.nan, ARM)
    np.testing.assert_allclose(targets, [0.0, -0.1, 1.2])


def test_arm_params_reject_equal_haptic_gripper_angles() -> None:
    with pytest.raises(ConfigError, match="haptic_gripper_closed_rad"):
        ArmMapParams(0.5, 0.5, 0.0, 1.0, -np.ones(3), np.ones(3))


# ------------------------------------------------------------------------------------------ Eq. (8)


def test_position_control_with_zero_error_and_no_force_is_hover_thrust() -> None:
    z = np.zeros(3)
    u = position_control(np.array([1.0, 2.0, 3.0]), z, np.array([1.0, 2.0, 3.0]), z, z, POSITION)
    np.testing.assert_allclose(u, [0.0, 0.0, MASS_KG * G_M_S2], atol=1e-12)


def test_position_control_terms_have_the_signs_of_eq_8() -> None:
    z = np.zeros(3)
    hover = np.array([0.0, 0.0, MASS_KG * G_M_S2])
    table = [
        # p, v, p_d, v_d, f_hat, expected u - hover
        ([0.0, 0.0, 0.5], z, z, z, z, [0.0, 0.0, -MASS_KG * 8.0 * 0.5]),  # too high -> less thrust
        ([0.2, 0.0, 0.0], z, z, z, z, [-MASS_KG * 4.0 * 0.2, 0.0, 0.0]),  # ahead -> push back
        (z, [0.0, 0.1, 0.0], z, z, z, [0.0, -MASS_KG * 3.0 * 0.1, 0.0]),  # too fast -> brake
        (z, z, z, [0.0, 0.0, 0.2], z, [0.0, 0.0, MASS_KG * 4.8 * 0.2]),  # v_d up -> more thrust
        (z, z, [0.0, -0.3, 0.0], z, z, [0.0, -MASS_KG * 4.0 * 0.3, 0.0]),  # p_d behind -> go there
        (z, z, z, z, [5.0, 0.0, -2.0], [-5.0, 0.0, 2.0]),  # cancel the external force
    ]
    for p, v, p_d, v_d, f_hat, delta in table:
        u = position_control(
            np.array(p), np.array(v), np.array(p_d), np.array(v_d), np.array(f_hat), POSITION
        )
        np.testing.assert_allclose(u - hover, delta, atol=1e-12)


def test_position_control_uses_full_gain_matrices() -> None:
    params = PositionControlParams(
        mass_kg=2.0,
        gravity_m_s2=10.0,
        k_p=np.array([[4.0, 1.0, 0.0], [1.0, 4.0, 0.0], [0.0, 0.0, 8.0]]),
        k_d=np.array([[3.0, 0.0, 0.5], [0.0, 3.0, 0.0], [0.5, 0.0, 4.0]]),
    )
    p, v = np.array([0.1, 0.2, 0.3]), np.array([-0.1, 0.0, 0.2])
    p_d, v_d = np.array([0.0, 0.1, 0.0]), np.array([0.1, 0.1, 0.1])
    f_hat = np.array([1.0, -1.0, 0.5])
    expected = 2.0 * (np.array([0.0, 0.0, 10.0]) - params.k_d @ (v - v_d) - params.k_p @ (p - p_d)) - f_hat
    np.testing.assert_allclose(position_control(p, v, p_d, v_d, f_hat, params), expected, atol=1e-12)


def test_position_params_reject_a_gain_that_is_not_positive_definite() -> None:
    with pytest.raises(ConfigError, match="k_d"):
        PositionControlParams(2.5, 9.81, np.eye(3), np.diag([3.0, -1.0, 4.8]))


# ------------------------------------------------------------------------------------------ Eq. (9)


euler_in_envelope = st.tuples(
    st.floats(min_value=-0.99 * TILT_MAX_RAD, max_value=0.99 * TILT_MAX_RAD),
    st.floats(min_value=-0.99 * TILT_MAX_RAD, max_value=0.99 * TILT_MAX_RAD),
    st.floats(min_value=-math.pi, max_value=math.pi),
)


@given(st.floats(min_value=0.0, max_value=100.0), st.tuples(finite, finite, finite))
def test_applied_thrust_vector_equals_f_r_e3_for_zyx_euler(
    thrust: float, euler: tuple[float, float, float]
) -> None:
    phi = np.array(euler)
    expected = thrust * rotation_zyx(phi) @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(applied_thrust_vector(thrust, phi), expected, atol=1e-9)


@settings(max_examples=300)
@given(st.floats(min_value=2.5, max_value=59.5), euler_in_envelope)
def test_extraction_inverts_the_thrust_model(thrust: float, euler: tuple[float, float, float]) -> None:
    # given the thrust vector the model says F and phi produce, measured at attitude phi
    phi = np.array(euler)
    u = applied_thrust_vector(thrust, phi)
    # when extracted
    out = extract_thrust_attitude(u, phi, THRUST)
    # then F, roll and pitch come back
    assert out.thrust_n == pytest.approx(thrust, abs=1e-9)
    assert out.roll_d_rad == pytest.approx(phi[0], abs=1e-9)
    assert out.pitch_d_rad == pytest.approx(phi[1], abs=1e-9)
    assert not out.saturated
    assert out.valid


def test_extraction_divides_by_the_measured_tilt() -> None:
    # given a purely vertical demand and a measured roll of 0.2 rad
    u = np.array([0.0, 0.0, 24.0])
    out = extract_thrust_attitude(u, np.array([0.2, -0.1, 0.3]), THRUST)
    # then F = w3 / (cos roll cos pitch) with the measured angles, and the level attitude is asked for
    assert out.thrust_n == pytest.approx(24.0 / (math.cos(0.2) * math.cos(-0.1)), rel=1e-12)
    assert out.roll_d_rad == pytest.approx(0.0, abs=1e-12)
    assert out.pitch_d_rad == pytest.approx(0.0, abs=1e-12)


def test_extraction_pitch_uses_the_measured_roll() -> None:
    # w1 / (F cos roll) with the measured roll: w = [3, 0, 20] at yaw 0
    roll = 0.3
    out = extract_thrust_attitude(np.array([3.0, 0.0, 20.0]), np.array([roll, 0.0, 0.0]), THRUST)
    thrust = 20.0 / math.cos(roll)
    assert out.pitch_d_rad == pytest.approx(math.asin(3.0 / (thrust * math.cos(roll))), rel=1e-12)


def test_extraction_clamps_and_flags_saturation() -> None:
    table = [
        # u_c,d, measured euler, thrust, roll_d, pitch_d
        ([0.0, 0.0, -5.0], [0.0, 0.0, 0.0], 2.0, 0.0, 0.0),  # downward demand -> thrust_min
        ([0.0, 0.0, 500.0], [0.0, 0.0, 0.0], 60.0, 0.0, 0.0),  # beyond thrust_max
        ([0.0, -50.0, 20.0], [0.0, 0.0, 0.0], 20.0, TILT_MAX_RAD, 0.0),  # w2 = +50 > F -> tilt clamp
        ([40.0, 0.0, 20.0], [0.0, 0.0, 0.0], 20.0, 0.0, TILT_MAX_RAD),  # asin argument > 1
        ([0.0, 0.0, 20.0], [1.5, 0.0, 0.0], 20.0 / math.cos(TILT_MAX_RAD), 0.0, 0.0),  # measured tilt
    ]
    for u, euler, thrust, roll_d, pitch_d in table:
        out = extract_thrust_attitude(np.array(u), np.array(euler), THRUST)
        assert (out.thrust_n, out.roll_d_rad, out.pitch_d_rad) == pytest.approx((thrust, roll_d, pitch_d))
        assert out.saturated
        assert out.valid


def test_extraction_of_invalid_input_is_the_flagged_fallback() -> None:
    out = extract_thrust_attitude(np.array([0.0, math.nan, 20.0]), np.zeros(3), THRUST)
    assert (out.thrust_n, out.roll_d_rad, out.pitch_d_rad, out.saturated, out.valid) == (
        2.0,
        0.0,
        0.0,
        True,
        False,
    )


@settings(max_examples=400)
@given(st.tuples(anything, anything, anything), st.tuples(anything, anything, anything))
def test_extraction_never_emits_nan_or_out_of_range(
    u: tuple[float, float, float], euler: tuple[float, float, float]
) -> None:
    out = extract_thrust_attitude(np.array(u), np.array(euler), THRUST)
    assert THRUST.thrust_min_n <= out.thrust_n <= THRUST.thrust_max_n
    assert abs(out.roll_d_rad) <= TILT_MAX_RAD
    assert abs(out.pitch_d_rad) <= TILT_MAX_RAD
    if not all(math.isfinite(x) for x in (*u, *euler)):
        assert out.saturated
        assert not out.valid


def test_thrust_params_reject_tilt_at_or_beyond_ninety_degrees() -> None:
    with pytest.raises(ConfigError, match="tilt_max_rad"):
        ThrustParams(1.0, 50.0, math.pi / 2)


def test_thrust_params_reject_max_below_min() -> None:
    with pytest.raises(ConfigError, match="thrust_max_n"):
        ThrustParams(10.0, 5.0, 0.5)


# ----------------------------------------------------------------------------------------- Eq. (11)


def test_attitude_rate_is_k_r_times_the_error() -> None:
    omega = attitude_rate_command(np.array([0.1, -0.05, 0.2]), np.array([0.0, 0.05, 0.1]), ATTITUDE)
    np.testing.assert_allclose(omega, [12.0 * 0.1, 12.0 * -0.1, 10.0 * 0.1], atol=1e-12)


def test_attitude_yaw_error_takes_the_short_way_across_pi() -> None:
    # given desired yaw pi - 0.1 and measured yaw -pi + 0.1: the short turn is -0.2 rad (clockwise)
    omega = attitude_rate_command(
        np.array([0.0, 0.0, math.pi - 0.1]), np.array([0.0, 0.0, -math.pi + 0.1]), ATTITUDE
    )
    assert omega[2] == pytest.approx(10.0 * -0.2, abs=1e-12)
    # and the other way round turns the other way
    omega = attitude_rate_command(
        np.array([0.0, 0.0, -math.pi + 0.1]), np.array([0.0, 0.0, math.pi - 0.1]), ATTITUDE
    )
    assert omega[2] == pytest.approx(10.0 * 0.2, abs=1e-12)


def test_attitude_rate_is_clamped_per_axis() -> None:
    omega = attitude_rate_command(np.array([1.0, -1.0, 1.0]), np.zeros(3), ATTITUDE)
    np.testing.assert_allclose(omega, [3.0, -3.0, 2.5])


def test_attitude_rate_of_invalid_input_is_zero() -> None:
    assert np.array_equal(
        attitude_rate_command(np.array([0.1, math.nan, 0.0]), np.zeros(3), ATTITUDE), np.zeros(3)
    )


@given(st.floats(min_value=-1e6, max_value=1e6))
def test_wrap_angle_lands_in_minus_pi_to_pi_on_the_same_angle(a: float) -> None:
    w = wrap_angle_rad(a)
    assert -math.pi <= w < math.pi
    turns = (a - w) / (2.0 * math.pi)
    assert turns == pytest.approx(round(turns), abs=1e-6)


def test_wrap_angle_of_pi_is_minus_pi() -> None:
    assert wrap_angle_rad(math.pi) == -math.pi
    assert wrap_angle_rad(-math.pi) == -math.pi
    assert wrap_angle_rad(3.0 * math.pi / 2) == pytest.approx(-math.pi / 2)
