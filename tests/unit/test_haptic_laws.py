"""Haptic-side laws (teleopd.control.haptic): admittance (12), recentering (14), gripper (15), recovery (18).

Where a test says "theta tracks theta_d", the servo is taken as perfect: the measured angle fed to a
step is the desired angle of the previous step.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.control.haptic import (
    AdmittanceParams,
    AdmittanceState,
    GripperParams,
    GripperState,
    HapticRecoveryParams,
    admittance_anti_windup,
    admittance_state_at,
    admittance_step,
    anti_windup_floats,
    gripper_anti_windup,
    gripper_step,
    haptic_recovery_step,
    tip_displacement,
)
from teleopd.errors import ConfigError
from teleopd.types import FloatArray

# Table I of the paper.
M_D = np.diag([0.2, 0.2, 0.2, 0.2])
D_D = np.diag([0.1, 0.5, 0.1, 0.1])
K_FB = np.diag([3.0, 1.0, 7.5, 7.5])
K_REC = np.diag([6.0, 2.0, 15.0, 15.0])
PAPER_GRIPPER = GripperParams(k_d_g=0.5, k_fb_g=8.0, k_tau=15.0)

THETA0 = np.array([0.1, -0.2, 0.3, 0.05])
ZERO3 = np.zeros(3)
ZERO4 = np.zeros(4)
J_ZERO = np.zeros((3, 4))
SETTINGS = settings(max_examples=40, deadline=None)
INF_ARITHMETIC = "ignore:invalid value encountered:RuntimeWarning"  # numpy warns on inf - inf, 0 * inf


def _spd(seed: int, scale: float, spread: float = 0.5) -> FloatArray:
    """A non-diagonal symmetric positive definite matrix with eigenvalues in [scale, scale (1 + spread)]."""
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    result: FloatArray = q @ np.diag(scale * (1.0 + spread * rng.random(4))) @ q.T
    return 0.5 * (result + result.T)


def _params(
    m_d: FloatArray = M_D, d_d: FloatArray = D_D, k_fb: FloatArray = K_FB, gain: float = 1.0
) -> AdmittanceParams:
    return AdmittanceParams(m_d=m_d, d_d=d_d, k_fb=k_fb, force_feedback_gain=gain)


def _run_admittance_tracking(
    params: AdmittanceParams, tau: FloatArray, theta_start: FloatArray, dt_s: float, duration_s: float
) -> tuple[AdmittanceState, float]:
    """Run (12) with theta tracking theta_d; return the end state and the largest |theta - theta0|."""
    state = admittance_state_at(theta_start)
    worst = 0.0
    for _ in range(round(duration_s / dt_s)):
        state = admittance_step(state, state.theta_d_rad, THETA0, tau, J_ZERO, ZERO3, params, dt_s)
        worst = max(worst, float(np.max(np.abs(state.theta_d_rad - THETA0))))
    return state, worst


# --------------------------------------------------------------------------------- recentering (14)


def test_tip_displacement_is_current_minus_initial_tip_position() -> None:
    p = tip_displacement(np.array([0.25, 0.01, 0.2]), np.array([0.21, 0.0, 0.25]))
    np.testing.assert_allclose(p, [0.04, 0.01, -0.05])


# --------------------------------------------------------------------------------- admittance (12)


@pytest.mark.parametrize("dt_s", [0.002, 0.01])
@pytest.mark.parametrize(("m_d", "d_d"), [(M_D, D_D), (_spd(2, 0.2), _spd(3, 0.3))])
def test_admittance_velocity_converges_to_inverse_damping_times_torque_without_recentering(
    m_d: FloatArray, d_d: FloatArray, dt_s: float
) -> None:
    # given K_fb = 0, no feedback and a constant torque, when run for many time constants M/D
    params = _params(m_d, d_d, np.zeros((4, 4)))
    tau = np.array([0.2, -0.1, 0.05, 0.3])
    state = admittance_state_at(THETA0)
    for _ in range(round(40.0 / dt_s)):  # 20 time constants of the slowest mode
        state = admittance_step(state, state.theta_d_rad, THETA0, tau, J_ZERO, ZERO3, params, dt_s)
    # then the desired rate is D^-1 tau
    np.testing.assert_allclose(state.theta_d_dot_rad_s, np.linalg.solve(d_d, tau), rtol=1e-7, atol=1e-12)


@pytest.mark.parametrize("dt_s", [0.001, 0.01])
def test_admittance_velocity_follows_the_exact_first_order_response_for_any_step(dt_s: float) -> None:
    # given diagonal M, D and a constant torque, then v(t) = D^-1 tau (1 - exp(-D t / M)) at every tick
    params = _params(k_fb=np.zeros((4, 4)))
    tau = np.array([0.2, -0.1, 0.05, 0.3])
    state = admittance_state_at(THETA0)
    d, m = np.diag(D_D), np.diag(M_D)
    for k in range(1, round(3.0 / dt_s) + 1):
        state = admittance_step(state, THETA0, THETA0, tau, J_ZERO, ZERO3, params, dt_s)
        expected = tau / d * (1.0 - np.exp(-d / m * k * dt_s))
        np.testing.assert_allclose(state.theta_d_dot_rad_s, expected, rtol=1e-10, atol=1e-14)


@pytest.mark.parametrize("dt_s", [0.002, 0.01])
@pytest.mark.parametrize("k_fb", [K_FB, _spd(4, 2.0)])
def test_admittance_with_recentering_settles_at_inverse_stiffness_times_torque(
    k_fb: FloatArray, dt_s: float
) -> None:
    # given theta tracking theta_d and a constant operator torque, then theta - theta0 -> K_fb^-1 tau
    params = _params(_spd(5, 0.2), _spd(6, 1.0), k_fb)
    tau = np.array([0.3, -0.2, 0.4, 0.1])
    state, _ = _run_admittance_tracking(params, tau, THETA0, dt_s, 25.0)
    np.testing.assert_allclose(state.theta_d_rad - THETA0, np.linalg.solve(k_fb, tau), atol=1e-8)
    np.testing.assert_allclose(state.theta_d_dot_rad_s, ZERO4, atol=1e-8)


def test_admittance_with_paper_gains_at_10_ms_returns_to_the_initial_pose_without_growth() -> None:
    # given the paper's lightly damped gains at the slowest tick, released 0.2 rad off the initial pose
    start = THETA0 + 0.2
    state, worst = _run_admittance_tracking(_params(), ZERO4, start, 0.01, 80.0)
    # then the oscillation never grows past the release amplitude and decays to the initial pose
    assert worst <= 0.2 * 1.02
    np.testing.assert_allclose(state.theta_d_rad, THETA0, atol=1e-6)


def test_admittance_is_stable_at_10_ms_with_damping_far_beyond_the_explicit_euler_limit() -> None:
    # given D/M = 500 1/s (explicit Euler diverges for dt > 2 M/D = 4 ms), when stepped at 10 ms
    params = _params(np.eye(4) * 0.01, np.eye(4) * 5.0, np.zeros((4, 4)))
    tau = np.array([1.0, -1.0, 0.5, 2.0])
    state = admittance_state_at(THETA0)
    rates = []
    for _ in range(20):
        state = admittance_step(state, THETA0, THETA0, tau, J_ZERO, ZERO3, params, 0.01)
        rates.append(state.theta_d_dot_rad_s)
    # then the rate approaches D^-1 tau monotonically, with no overshoot
    target = tau / 5.0
    errors = np.abs(np.array(rates) - target)
    assert np.all(np.diff(errors, axis=0) <= 1e-15)
    np.testing.assert_allclose(rates[-1], target, rtol=1e-12)


@SETTINGS
@given(
    jac=st.lists(st.floats(-0.3, 0.3), min_size=12, max_size=12),
    force=st.lists(st.floats(-20.0, 20.0), min_size=3, max_size=3),
    gain=st.floats(0.0, 3.0),
)
def test_force_feedback_enters_as_gain_times_jacobian_transpose_times_force(
    jac: list[float], force: list[float], gain: float
) -> None:
    # given a Jacobian and a feedback force, then the step equals one driven by the torque gain J^T f
    j, f = np.array(jac).reshape(3, 4), np.array(force)
    params = _params(_spd(7, 0.2), _spd(8, 0.4), _spd(9, 2.0), gain)
    state = AdmittanceState(THETA0 + 0.01, np.array([0.1, -0.2, 0.0, 0.3]))
    theta = THETA0 + 0.02
    with_force = admittance_step(state, theta, THETA0, ZERO4, j, f, params, 0.002)
    as_torque = admittance_step(state, theta, THETA0, gain * (j.T @ f), J_ZERO, ZERO3, params, 0.002)
    np.testing.assert_allclose(
        with_force.theta_d_dot_rad_s, as_torque.theta_d_dot_rad_s, rtol=1e-9, atol=1e-12
    )
    np.testing.assert_allclose(with_force.theta_d_rad, as_torque.theta_d_rad, rtol=1e-12, atol=1e-15)


def test_force_feedback_pushes_the_tip_along_the_force() -> None:
    # given a force on the tip and the arm otherwise at rest, then the tip starts moving along the force
    j = np.array([[0.0, 0.15, 0.0, 0.0], [0.21, 0.0, 0.0, 0.0], [0.0, -0.21, -0.21, -0.06]])
    f = np.array([3.0, -1.0, 2.0])
    state = admittance_step(admittance_state_at(THETA0), THETA0, THETA0, ZERO4, j, f, _params(), 0.002)
    tip_velocity = j @ state.theta_d_dot_rad_s
    assert tip_velocity @ f > 0.0


def test_admittance_step_with_zero_dt_leaves_the_state_unchanged() -> None:
    state = AdmittanceState(THETA0 + 0.1, np.array([0.1, 0.2, -0.3, 0.0]))
    new = admittance_step(state, THETA0, THETA0, np.ones(4), J_ZERO, ZERO3, _params(), 0.0)
    np.testing.assert_array_equal(new.theta_d_rad, state.theta_d_rad)
    np.testing.assert_allclose(new.theta_d_dot_rad_s, state.theta_d_dot_rad_s, rtol=1e-14)


_GOOD = {
    "theta": THETA0 + 0.05,
    "theta0": THETA0,
    "tau": np.array([0.1, 0.0, 0.0, 0.0]),
    "jac": np.ones((3, 4)) * 0.1,
    "force": np.array([1.0, 0.0, 0.0]),
}


def _poisoned(name: str, value: float) -> dict[str, FloatArray]:
    inputs = {k: v.copy() for k, v in _GOOD.items()}
    inputs[name].flat[0] = value
    return inputs


@pytest.mark.filterwarnings(INF_ARITHMETIC)
@pytest.mark.parametrize("name", list(_GOOD))
@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_admittance_holds_theta_d_with_zero_rate_on_a_non_finite_input(name: str, bad: float) -> None:
    state = AdmittanceState(THETA0 + 0.1, np.array([0.1, 0.2, -0.3, 0.0]))
    i = _poisoned(name, bad)
    new = admittance_step(state, i["theta"], i["theta0"], i["tau"], i["jac"], i["force"], _params(), 0.002)
    np.testing.assert_array_equal(new.theta_d_rad, state.theta_d_rad)
    np.testing.assert_array_equal(new.theta_d_dot_rad_s, ZERO4)


@pytest.mark.parametrize("dt_s", [math.nan, math.inf, -0.002])
def test_admittance_holds_theta_d_with_zero_rate_on_a_bad_step(dt_s: float) -> None:
    state = AdmittanceState(THETA0 + 0.1, np.array([0.1, 0.2, -0.3, 0.0]))
    g = _GOOD
    new = admittance_step(state, g["theta"], g["theta0"], g["tau"], g["jac"], g["force"], _params(), dt_s)
    np.testing.assert_array_equal(new.theta_d_rad, state.theta_d_rad)
    np.testing.assert_array_equal(new.theta_d_dot_rad_s, ZERO4)


def test_admittance_restarts_from_the_measured_angle_when_its_state_is_corrupt() -> None:
    state = AdmittanceState(np.full(4, math.nan), ZERO4)
    g = _GOOD
    new = admittance_step(state, g["theta"], g["theta0"], g["tau"], g["jac"], g["force"], _params(), 0.002)
    np.testing.assert_array_equal(new.theta_d_rad, g["theta"])
    np.testing.assert_array_equal(new.theta_d_dot_rad_s, ZERO4)


def test_admittance_step_does_not_mutate_its_inputs() -> None:
    state = AdmittanceState(THETA0 + 0.1, np.array([0.1, 0.2, -0.3, 0.0]))
    inputs = {k: v.copy() for k, v in _GOOD.items()}
    before = (state.theta_d_rad.copy(), state.theta_d_dot_rad_s.copy())
    admittance_step(state, *inputs.values(), _params(), 0.002)  # type: ignore[arg-type]
    for k, v in inputs.items():
        np.testing.assert_array_equal(v, _GOOD[k])
    np.testing.assert_array_equal(state.theta_d_rad, before[0])
    np.testing.assert_array_equal(state.theta_d_dot_rad_s, before[1])


@pytest.mark.parametrize(
    ("field", "value", "fragment"),
    [
        ("m_d", np.diag([0.2, 0.2, -0.1, 0.2]), "positive definite"),
        ("m_d", np.zeros((4, 4)), "positive definite"),
        ("d_d", np.triu(np.ones((4, 4))), "symmetric"),
        ("d_d", np.eye(3), "shape"),
        ("k_fb", np.diag([3.0, -1.0, 7.5, 7.5]), "semi-definite"),
        ("k_fb", np.full((4, 4), math.nan), "non-finite"),
        ("force_feedback_gain", -1.0, ">= 0"),
        ("force_feedback_gain", math.nan, ">= 0"),
    ],
)
def test_admittance_params_reject_bad_gains_naming_the_field(
    field: str, value: object, fragment: str
) -> None:
    kwargs: dict[str, object] = {
        "m_d": M_D,
        "d_d": D_D,
        "k_fb": K_FB,
        "force_feedback_gain": 1.0,
        field: value,
    }
    with pytest.raises(ConfigError) as err:
        AdmittanceParams(**kwargs)  # type: ignore[arg-type]
    assert str(err.value).startswith(f"{field}:")
    assert fragment in str(err.value)


def test_admittance_params_accept_zero_stiffness_and_keep_a_read_only_copy() -> None:
    k = np.zeros((4, 4))
    params = _params(k_fb=k)
    k[0, 0] = 5.0
    assert params.k_fb[0, 0] == 0.0
    with pytest.raises(ValueError):
        params.m_d[0, 0] = 1.0


# ------------------------------------------------------------------------------------ gripper (15)


def test_gripper_settles_where_stiffness_times_deflection_equals_k_tau_times_torque() -> None:
    # given the paper's gains, the gripper servo following theta_g_d and a constant squeeze torque
    theta_g0, tau_g = 0.3, 0.05
    state = GripperState(theta_g0, 0.0)
    for _ in range(round(80.0 / 0.01)):  # 20 time constants 2 / k_d,g
        state = gripper_step(state, state.theta_g_d_rad, theta_g0, tau_g, PAPER_GRIPPER, 0.01)
    # then theta_g_d_dot = 0 and k_fb (theta_g - theta_g0) = k_tau tau_g
    assert state.theta_g_d_dot_rad_s == pytest.approx(0.0, abs=1e-9)
    assert PAPER_GRIPPER.k_fb_g * (state.theta_g_d_rad - theta_g0) == pytest.approx(
        PAPER_GRIPPER.k_tau * tau_g
    )


@pytest.mark.parametrize("dt_s", [0.001, 0.01])
def test_gripper_rate_follows_the_exact_first_order_response_at_the_initial_angle(dt_s: float) -> None:
    # given the measured angle held at theta_g0 (no recentering), then v(t) = k_tau tau / k_d (1 - e^-k_d t)
    p, tau_g = PAPER_GRIPPER, 0.02
    state = GripperState(0.3, 0.0)
    for k in range(1, round(2.0 / dt_s) + 1):
        state = gripper_step(state, 0.3, 0.3, tau_g, p, dt_s)
        expected = p.k_tau * tau_g / p.k_d_g * (1.0 - math.exp(-p.k_d_g * k * dt_s))
        assert state.theta_g_d_dot_rad_s == pytest.approx(expected, rel=1e-10)


@pytest.mark.parametrize(
    "bad",
    [
        {"theta_g_rad": math.nan},
        {"theta_g0_rad": math.inf},
        {"tau_g_nm": math.nan},
        {"dt_s": -0.01},
        {"dt_s": math.nan},
    ],
)
def test_gripper_holds_its_goal_with_zero_rate_on_a_bad_input(bad: dict[str, float]) -> None:
    args = {"theta_g_rad": 0.4, "theta_g0_rad": 0.3, "tau_g_nm": 0.05, "dt_s": 0.01, **bad}
    new = gripper_step(GripperState(0.45, 0.2), params=PAPER_GRIPPER, **args)
    assert (new.theta_g_d_rad, new.theta_g_d_dot_rad_s) == (0.45, 0.0)


@pytest.mark.parametrize("field", ["k_d_g", "k_fb_g", "k_tau"])
@pytest.mark.parametrize("value", [0.0, -1.0, math.nan])
def test_gripper_params_reject_non_positive_gains_naming_the_field(field: str, value: float) -> None:
    kwargs = {"k_d_g": 0.5, "k_fb_g": 8.0, "k_tau": 15.0, field: value}
    with pytest.raises(ConfigError) as err:
        GripperParams(**kwargs)
    assert str(err.value).startswith(f"{field}:")


# ---------------------------------------------------------------------------- haptic recovery (18)


@pytest.mark.parametrize("dt_s", [0.0005, 0.001])
def test_recovery_returns_theta_to_theta0_exponentially_at_the_rates_of_k_recovery(dt_s: float) -> None:
    # given the paper's K_recovery and theta tracking theta_d from a displaced pose
    params = HapticRecoveryParams(K_REC)
    e0 = np.array([0.2, -0.15, 0.1, 0.05])
    state = admittance_state_at(THETA0 + e0)
    duration = 0.3
    for _ in range(round(duration / dt_s)):
        state = haptic_recovery_step(state, state.theta_d_rad, THETA0, params, dt_s)
    # then each joint's error decays geometrically at the Euler rate of its own gain, which is
    # K_recovery's rate within k dt / 2 (0.75 % for 15 1/s at 1 ms)
    k = np.diag(K_REC)
    rates = -np.log((state.theta_d_rad - THETA0) / e0) / duration
    np.testing.assert_allclose(rates, -np.log(1.0 - k * dt_s) / dt_s, rtol=1e-9)
    np.testing.assert_allclose(rates, k, rtol=0.008)


def test_recovery_with_a_coupled_gain_follows_the_matrix_exponential() -> None:
    k = _spd(10, 5.0)
    e0 = np.array([0.2, -0.15, 0.1, 0.05])
    state = admittance_state_at(THETA0 + e0)
    for _ in range(500):
        state = haptic_recovery_step(state, state.theta_d_rad, THETA0, HapticRecoveryParams(k), 0.001)
    w, v = np.linalg.eigh(k)
    expected = v @ np.diag(np.exp(-w * 0.5)) @ v.T @ e0
    np.testing.assert_allclose(state.theta_d_rad - THETA0, expected, atol=2e-3 * np.max(np.abs(e0)))


@SETTINGS
@given(
    offset=st.lists(st.floats(-0.5, 0.5), min_size=4, max_size=4),
    error=st.lists(st.floats(-0.5, 0.5), min_size=4, max_size=4),
    rate=st.lists(st.floats(-3.0, 3.0), min_size=4, max_size=4),
)
def test_recovery_first_step_moves_theta_d_by_at_most_k_recovery_error_dt(
    offset: list[float], error: list[float], rate: list[float]
) -> None:
    # given any admittance state at the switch (its own rate is ignored), then the first step is bounded
    state = AdmittanceState(THETA0 + np.array(offset), np.array(rate))
    theta = THETA0 + np.array(error)
    new = haptic_recovery_step(state, theta, THETA0, HapticRecoveryParams(K_REC), 0.002)
    bound = np.abs(K_REC @ np.array(error)) * 0.002
    assert np.all(np.abs(new.theta_d_rad - state.theta_d_rad) <= bound * (1 + 1e-12) + 1e-15)
    np.testing.assert_allclose(new.theta_d_dot_rad_s, -K_REC @ np.array(error), rtol=1e-12, atol=1e-15)


def test_recovery_at_10_ms_converges_without_overshoot() -> None:
    params = HapticRecoveryParams(K_REC)
    state = admittance_state_at(THETA0 + 0.2)
    for _ in range(1000):
        state = haptic_recovery_step(state, state.theta_d_rad, THETA0, params, 0.01)
        assert np.all(state.theta_d_rad - THETA0 >= 0.0)
    np.testing.assert_allclose(state.theta_d_rad, THETA0, atol=1e-6)


@pytest.mark.filterwarnings(INF_ARITHMETIC)
@pytest.mark.parametrize("which", ["theta", "theta0", "dt"])
def test_recovery_holds_theta_d_with_zero_rate_on_a_non_finite_input(which: str) -> None:
    state = AdmittanceState(THETA0 + 0.1, np.array([0.1, 0.2, -0.3, 0.0]))
    theta, theta0, dt_s = THETA0 + 0.05, THETA0.copy(), 0.002
    if which == "theta":
        theta[2] = math.nan
    elif which == "theta0":
        theta0[0] = math.inf
    else:
        dt_s = math.nan
    new = haptic_recovery_step(state, theta, theta0, HapticRecoveryParams(K_REC), dt_s)
    np.testing.assert_array_equal(new.theta_d_rad, state.theta_d_rad)
    np.testing.assert_array_equal(new.theta_d_dot_rad_s, ZERO4)


def test_recovery_params_reject_a_gain_that_is_not_positive_definite() -> None:
    with pytest.raises(ConfigError) as err:
        HapticRecoveryParams(np.diag([6.0, 0.0, 15.0, 15.0]))
    assert str(err.value).startswith("k_recovery:")


@pytest.mark.parametrize("lead", [0.0, -0.1, math.nan])
def test_recovery_params_reject_a_lead_bound_that_is_not_positive_naming_it(lead: float) -> None:
    with pytest.raises(ConfigError) as err:
        HapticRecoveryParams(K_REC, max_lead_rad=lead)
    assert str(err.value).startswith("max_lead_rad:")


@pytest.mark.parametrize("k", [K_REC, _spd(11, 8.0)], ids=["diagonal", "coupled"])
def test_recovery_keeps_the_goal_of_a_device_held_still_within_the_lead_bound(k: FloatArray) -> None:
    # given a device held still away from theta0 for 5 s of recovery (the hand does not let it follow)
    held = THETA0 + np.array([0.2, -0.15, 0.1, 0.05])
    bounded, free = HapticRecoveryParams(k, max_lead_rad=0.1), HapticRecoveryParams(k)
    b, f = admittance_state_at(held), admittance_state_at(held)
    for _ in range(2500):
        b = haptic_recovery_step(b, held, THETA0, bounded, 0.002)
        f = haptic_recovery_step(f, held, THETA0, free, 0.002)
        # then the bounded goal never leads the held pose by more than the bound
        assert np.all(np.abs(b.theta_d_rad - held) <= 0.1 + 1e-15)
    # while the paper's law as printed winds its goal up by K_rec |theta - theta0| 5 s (0.5 to 7.5 rad)
    assert np.min(np.abs(f.theta_d_rad - held)) > 0.4
    # and the bounded goal rests at the bound on the side toward theta0, with a zero rate
    np.testing.assert_allclose(b.theta_d_rad, held - 0.1 * np.sign(k @ (held - THETA0)))
    np.testing.assert_array_equal(b.theta_d_dot_rad_s, ZERO4)


@pytest.mark.parametrize("k", [K_REC, _spd(12, 8.0)], ids=["diagonal", "coupled"])
def test_recovery_of_a_device_that_follows_is_the_paper_law_bit_for_bit(k: FloatArray) -> None:
    # given a device whose servo follows its goal one tick late (the lead is one step of the law)
    bounded, free = HapticRecoveryParams(k, max_lead_rad=0.1), HapticRecoveryParams(k)
    b = f = admittance_state_at(THETA0 + np.array([0.3, -0.25, 0.2, 0.1]))
    theta = b.theta_d_rad
    for _ in range(1500):
        b = haptic_recovery_step(b, theta, THETA0, bounded, 0.002)
        f = haptic_recovery_step(f, theta, THETA0, free, 0.002)
        # then, the bound never reached, the bounded law is the law as printed, bit for bit
        np.testing.assert_array_equal(b.theta_d_rad, f.theta_d_rad)
        np.testing.assert_array_equal(b.theta_d_dot_rad_s, f.theta_d_dot_rad_s)
        theta = b.theta_d_rad


# ------------------------------------------------------------------------------------------ anti-windup


def test_anti_windup_leaves_a_goal_the_filter_did_not_touch_as_the_law_made_it() -> None:
    assert anti_windup_floats(0.3, 2.5, 0.3, 0.29, 0.002) == (0.3, 2.5)


@pytest.mark.parametrize("side", [1.0, -1.0])
def test_anti_windup_at_a_joint_limit_takes_the_goal_and_stops_the_outward_rate(side: float) -> None:
    # given a law state past a limit the goal rests at, moving outward or already back inward
    limit = side * 1.2
    out = anti_windup_floats(limit + side * 0.05, side * 3.0, limit, limit, 0.002)
    back = anti_windup_floats(limit + side * 0.05, -side * 0.4, limit, limit, 0.002)
    # then the state is the goal; the outward rate is zeroed, the inward one kept
    assert out == (limit, 0.0)
    assert back == (limit, -side * 0.4)


def test_anti_windup_under_the_rate_limit_keeps_the_goal_rate() -> None:
    # given a law that wants 6 rad/s while the filter lets the goal slew at 4 rad/s (8 mrad per 2 ms)
    theta, rate = anti_windup_floats(0.112, 6.0, 0.108, 0.1, 0.002)
    # then the state is the goal and its rate the goal's, not zero (the law keeps slewing)
    assert theta == 0.108
    assert rate == pytest.approx(4.0)


def test_anti_windup_never_turns_the_rate_around() -> None:
    # given a goal pulled inside the limit from a last goal outside it (a start pose beyond a limit):
    # the goal moved inward by 0.1 rad in one tick, the state wants outward
    theta, rate = anti_windup_floats(1.3, 0.5, 1.2, 1.3, 0.002)
    # then the outward rate stops at zero instead of taking the goal's -50 rad/s
    assert (theta, rate) == (1.2, 0.0)


def test_anti_windup_puts_a_non_finite_state_at_rest_on_the_goal() -> None:
    assert anti_windup_floats(math.nan, 1.0, 0.4, 0.4, 0.002) == (0.4, 0.0)
    assert anti_windup_floats(0.5, math.inf, 0.4, 0.4, 0.002) == (0.4, 0.0)


def test_anti_windup_array_forms_are_the_float_form_per_joint() -> None:
    state = AdmittanceState(np.array([1.3, -0.2, 0.112, 0.0]), np.array([2.0, -1.0, 6.0, 0.3]))
    goal, last = np.array([1.2, -0.2, 0.108, -0.1]), np.array([1.2, -0.21, 0.1, -0.1])
    new = admittance_anti_windup(state, goal, last, 0.002)
    rows = zip(state.theta_d_rad.tolist(), state.theta_d_dot_rad_s.tolist(), goal, last, strict=True)
    expected = [anti_windup_floats(d, w, g, last_g, 0.002) for d, w, g, last_g in rows]
    np.testing.assert_array_equal(new.theta_d_rad, [e[0] for e in expected])
    np.testing.assert_array_equal(new.theta_d_dot_rad_s, [e[1] for e in expected])
    grip = gripper_anti_windup(GripperState(22.0, 7.0), 1.0, 1.0, 0.002)
    assert (grip.theta_g_d_rad, grip.theta_g_d_dot_rad_s) == (1.0, 0.0)
