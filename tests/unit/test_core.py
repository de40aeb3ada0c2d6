"""The composed ticks: haptic phase transitions are continuous; the control tick hovers at m g."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teleopd.config import load_raw
from teleopd.core import ControlCore, ControlInputs, HapticCore, HapticInputs, HapticOutputs
from teleopd.model.haptic_arm import HapticArmModel
from teleopd.phase import Phase
from teleopd.wiring import RuntimeParams, build_params

DT_H = 1 / 500
DT_C = 1 / 250


@pytest.fixture(scope="module")
def params() -> RuntimeParams:
    return build_params(load_raw())


def hin(
    t: float, theta: np.ndarray, phase: Phase, epoch: int, gripper: float = 0.5, tau_g: float = 0.0
) -> HapticInputs:
    return HapticInputs(
        t_s=t,
        theta_rad=theta,
        theta_dot_rad_s=np.zeros(4),
        tau_h_nm=np.zeros(4),
        gripper_rad=gripper,
        gripper_tau_nm=tau_g,
        valid=True,
        phase=phase,
        phase_epoch=epoch,
        f_feedback_body_n=np.zeros(3),
        feedback_valid=True,
    )


def drive(
    core: HapticCore,
    theta: np.ndarray,
    phase: Phase,
    epoch: int,
    ticks: int,
    t0: float,
    tau_g: float = 0.0,
    grip: float = 0.0,
) -> tuple[HapticOutputs, np.ndarray, float]:
    """Ideal servos: each reading (arm and gripper) is the previous goal. Returns (last output, theta, t)."""
    out = None
    t = t0
    for _ in range(ticks):
        out = core.step(hin(t, theta, phase, epoch, gripper=grip, tau_g=tau_g), DT_H)
        theta, grip = out.theta_d_rad, out.gripper_d_rad
        t += DT_H
    assert out is not None
    return out, theta, t


def test_entering_recovery_keeps_theta_d_continuous_and_holds_the_gripper(params: RuntimeParams) -> None:
    theta0 = np.zeros(4)
    core = HapticCore(params.model, params.haptic, theta0, np.zeros(4), 0.0)
    # given the device displaced in nominal (with no servo torque reported the observer reads the
    # arm's weight as an operator torque, and the admittance yields to it until K_fb balances it)
    # and the operator squeezing the gripper lever (the servo reads minus the operator's torque)
    out, theta, t = drive(core, theta0, Phase.NOMINAL, 0, 1000, 0.0, tau_g=-0.2)
    assert np.max(np.abs(theta - theta0)) > 0.01
    grip_te = out.gripper_d_rad
    assert grip_te > 0.2
    before = out.theta_d_rad
    # when the phase machine enters recovery (the person squeezes harder meanwhile)
    first = core.step(hin(t, theta, Phase.RECOVERY, 1, gripper=grip_te, tau_g=-0.4), DT_H)
    # then theta_d moves by at most K_rec |theta - theta0| dt, and the gripper goal is held at theta_g(t_e)
    k_rec = np.diag(params.haptic.recovery.k_recovery)
    assert np.all(np.abs(first.theta_d_rad - before) <= k_rec * np.abs(theta - theta0) * DT_H + 1e-12)
    assert first.gripper_d_rad == pytest.approx(grip_te)
    later, theta, t = drive(
        core, first.theta_d_rad, Phase.RECOVERY, 1, 500, t + DT_H, tau_g=-0.4, grip=grip_te
    )
    assert later.gripper_d_rad == pytest.approx(grip_te), "the squeeze does not move the held gripper"
    # eq. (18) with servos that follow: each joint decays as exp(-K_rec t), here over 1 s (500 ticks)
    expected = np.abs(before - theta0) * np.exp(-k_rec * 500 * DT_H)
    np.testing.assert_allclose(np.abs(theta - theta0), expected, rtol=0.02, atol=1e-6)


def test_return_to_nominal_rebases_theta_d_on_theta(params: RuntimeParams) -> None:
    core = HapticCore(params.model, params.haptic, np.zeros(4), np.zeros(4), 0.0)
    _, theta, t = drive(core, np.zeros(4), Phase.NOMINAL, 0, 500, 0.0)
    _, theta, t = drive(core, theta, Phase.RECOVERY, 1, 50, t)
    # the servos lag their goal a little at the switch: the reading differs from theta_d
    reading = theta + np.array([0.004, -0.003, 0.002, 0.0])
    out = core.step(hin(t, reading, Phase.NOMINAL, 2), DT_H)
    # theta_d restarts from the reading, at rest: one admittance step away at most
    assert np.max(np.abs(out.theta_d_rad - reading)) < 1e-4


def test_control_tick_hovers_at_nominal_weight_with_no_error(params: RuntimeParams) -> None:
    p0 = np.array([0.0, 0.0, 1.0])
    core = ControlCore(params.control, p0, np.zeros(3), 0.0, DT_C)
    x = ControlInputs(
        t_s=0.0,
        p_m=p0,
        v_m_s=np.zeros(3),
        state_valid=True,
        euler_rad=np.zeros(3),
        attitude_valid=True,
        p_h_m=np.zeros(3),
        haptic_gripper_rad=0.0,
        haptic_valid=True,
        yaw_cmd_rad=0.0,
    )
    out = core.step(x, DT_C)
    m, g = params.control.position_control.mass_kg, params.control.position_control.gravity_m_s2
    assert out.send_setpoint
    assert out.thrust_n == pytest.approx(m * g, rel=1e-9)
    np.testing.assert_allclose(out.body_rate_d_rad_s, 0.0, atol=1e-12)
    assert out.thrust_normalized == pytest.approx(params.control.thrust_model.hover_thrust_normalized)


def test_control_tick_on_stale_state_sends_nothing(params: RuntimeParams) -> None:
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT_C)
    x = ControlInputs(
        t_s=0.0,
        p_m=np.zeros(3),
        v_m_s=np.zeros(3),
        state_valid=False,
        euler_rad=np.zeros(3),
        attitude_valid=True,
        p_h_m=np.zeros(3),
        haptic_gripper_rad=0.0,
        haptic_valid=True,
        yaw_cmd_rad=0.0,
    )
    assert not core.step(x, DT_C).send_setpoint


def test_yaw_command_is_rate_limited(params: RuntimeParams) -> None:
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT_C)
    base = dict(
        p_m=np.zeros(3),
        v_m_s=np.zeros(3),
        state_valid=True,
        euler_rad=np.zeros(3),
        attitude_valid=True,
        p_h_m=np.zeros(3),
        haptic_gripper_rad=0.0,
        haptic_valid=True,
    )
    out = None
    for k in range(250):
        out = core.step(ControlInputs(t_s=k * DT_C, yaw_cmd_rad=1.0, **base), DT_C)  # type: ignore[arg-type]
    assert out is not None
    assert out.yaw_d_rad == pytest.approx(params.control.yaw_rate_max_rad_s * 1.0, rel=1e-6)


# --- homing: a calibrated home pose away from the start pose ---------------------------------------
START = np.array([0.2, -0.15, 0.1, 0.05])
"""Where the device is when the daemon starts (rad), away from the calibrated home (zeros)."""


def test_a_device_away_from_its_calibrated_home_is_driven_home_first(params: RuntimeParams) -> None:
    home = np.zeros(4)
    core = HapticCore(params.model, params.haptic, home, np.zeros(4), 0.0, start_rad=START)
    assert core.homing
    # Given the device at START and ideal servos, when the core ticks, then its first goal is at the
    # start pose plus one recovery-law step (no jump toward home),
    first = core.step(hin(0.0, START, Phase.NOMINAL, 0, gripper=0.0), DT_H)
    assert first.homing and first.valid
    k_rec = np.diag(params.haptic.recovery.k_recovery)
    np.testing.assert_allclose(first.theta_d_rad, START - k_rec * START * DT_H, rtol=1e-9, atol=1e-12)
    # and its p_H is the true displacement from home (the caller must not command the UAM with it)
    assert np.linalg.norm(first.p_h_m) > 0.01
    # and homing ends once every joint is within the tolerance; it then stays off
    tol = params.haptic.homing_tolerance_rad
    theta, t, ticks = first.theta_d_rad, DT_H, 1
    out = first
    while out.homing and ticks < 5000:
        out = core.step(hin(t, theta, Phase.NOMINAL, 0, gripper=0.0), DT_H)
        theta, t, ticks = out.theta_d_rad, t + DT_H, ticks + 1
    assert not out.homing, "homing never ended"
    slowest = float(np.min(np.diag(params.haptic.recovery.k_recovery)))
    assert ticks * DT_H < 1.5 * np.log(np.max(np.abs(START)) / tol) / slowest + 0.1
    assert np.max(np.abs(theta - home)) <= tol + 0.01
    assert not core.homing and core.homing_ended_by == "home"
    # then nominal starts from where the device is: its displacement is that small remainder
    assert np.linalg.norm(out.p_h_m) < 0.01
    later, _, _ = drive(core, theta, Phase.NOMINAL, 0, 10, t)
    assert not later.homing


def test_a_device_already_at_its_calibrated_home_is_not_homed(params: RuntimeParams) -> None:
    near = np.full(4, 0.5 * params.haptic.homing_tolerance_rad)
    core = HapticCore(params.model, params.haptic, np.zeros(4), np.zeros(4), 0.0, start_rad=near)
    assert not core.homing and core.homing_ended_by is None
    out = core.step(hin(0.0, near, Phase.NOMINAL, 0, gripper=0.0), DT_H)
    assert not out.homing


def test_a_recovery_during_homing_ends_homing(params: RuntimeParams) -> None:
    core = HapticCore(params.model, params.haptic, np.zeros(4), np.zeros(4), 0.0, start_rad=START)
    core.step(hin(0.0, START, Phase.NOMINAL, 0, gripper=0.0), DT_H)
    out = core.step(hin(DT_H, START, Phase.RECOVERY, 1, gripper=0.0), DT_H)
    assert not out.homing and not core.homing
    assert core.homing_ended_by == "phase transition"


def test_an_invalid_reading_while_homing_holds_the_goal_and_stays_homing(params: RuntimeParams) -> None:
    core = HapticCore(params.model, params.haptic, np.zeros(4), np.zeros(4), 0.0, start_rad=START)
    first = core.step(hin(0.0, START, Phase.NOMINAL, 0, gripper=0.0), DT_H)
    bad = hin(DT_H, np.full(4, np.nan), Phase.NOMINAL, 0, gripper=0.0)
    out = core.step(bad, DT_H)
    assert out.homing and not out.valid
    np.testing.assert_array_equal(out.theta_d_rad, first.theta_d_rad)


@pytest.mark.parametrize("start", [np.zeros(3), np.array([0.0, np.nan, 0.0, 0.0])])
def test_a_bad_start_pose_is_refused(params: RuntimeParams, start: np.ndarray) -> None:
    with pytest.raises(ValueError, match="start_rad"):
        HapticCore(params.model, params.haptic, np.zeros(4), np.zeros(4), 0.0, start_rad=start)


# --- anti-windup: the laws' states follow the clamped goals ----------------------------------------
def test_a_squeeze_held_at_the_gripper_limit_does_not_wind_up_and_lets_go_at_once(
    params: RuntimeParams,
) -> None:
    # given an operator squeezing the lever (servo torque -0.8 N m) for 4 s, the lever at its goal
    core = HapticCore(params.model, params.haptic, np.zeros(4), np.zeros(4), 0.0)
    limit = params.haptic.safety.haptic_gripper_max_rad
    theta, grip, t = np.zeros(4), 0.0, 0.0
    for _ in range(2000):
        out = core.step(hin(t, theta, Phase.NOMINAL, 0, gripper=grip, tau_g=-0.8), DT_H)
        grip, t = out.gripper_d_rad, t + DT_H
        # then the law's state never passes the limit its goal is held at (unbounded: 22 rad after 4 s)
        assert core.gripper_state.theta_g_d_rad <= limit
    assert grip == limit
    # and when the hand lets go, the goal leaves the limit on the next tick (unbounded: after 3.8 s)
    released = []
    for _ in range(250):
        out = core.step(hin(t, theta, Phase.NOMINAL, 0, gripper=grip, tau_g=0.0), DT_H)
        grip, t = out.gripper_d_rad, t + DT_H
        released.append(grip)
    assert released[0] < limit
    assert released[-1] < 0.5 * limit, "0.5 s after release the lever is on its way back to open"


def test_an_operator_pushing_a_joint_against_its_limit_does_not_wind_up_the_admittance(
    params: RuntimeParams,
) -> None:
    # given the operator pushing j1 (base yaw: no gravity) with 6 N m for 4 s, more than K_fb can balance
    # inside its range (6 / 3 = 2 rad > 1.5708 rad), the servos holding the arm's weight
    model = params.model
    core = HapticCore(model, params.haptic, np.zeros(4), np.zeros(4), 0.0)
    limit = float(params.haptic.safety.haptic_joint_max_rad[0])
    push = np.array([-6.0, 0.0, 0.0, 0.0])  # the servo reads minus the operator's torque
    theta, t = np.zeros(4), 0.0

    def reading(t: float, theta: np.ndarray, push: np.ndarray) -> HapticInputs:
        return dataclasses.replace(hin(t, theta, Phase.NOMINAL, 0), tau_h_nm=model.gravity(theta) + push)

    for _ in range(2000):
        out = core.step(reading(t, theta, push), DT_H)
        theta, t = out.theta_d_rad, t + DT_H
        # then the admittance's state stays at the limit with its goal (unbounded: 39 rad after 4 s)
        assert core.admittance_state.theta_d_rad[0] <= limit
    assert theta[0] == limit
    # and once the push ends the goal leaves the limit within the observer's lag (unbounded: 2.7 s)
    ticks = 0
    while theta[0] == limit and ticks < 1000:
        out = core.step(reading(t, theta, np.zeros(4)), DT_H)
        theta, t, ticks = out.theta_d_rad, t + DT_H, ticks + 1
    assert ticks * DT_H <= 0.05


# --- haptic recovery (18): a held device is not wound up --------------------------------------------
HELD = np.array([0.2, -0.15, 0.1, 0.05])
"""A pose (rad) a hand holds the device at during recovery, away from theta_H,0 = 0."""


def test_recovery_with_the_device_held_still_keeps_the_goals_near_the_held_pose(
    params: RuntimeParams,
) -> None:
    # given a recovery while a hand holds the device still at HELD for the whole 5 s (the core starts
    # there, its goal at the held pose: a start away from home, whose homing the recovery ends)
    core = HapticCore(params.model, params.haptic, np.zeros(4), np.zeros(4), 0.0, start_rad=HELD)
    lead = params.haptic.recovery.max_lead_rad
    for k in range(2500):
        out = core.step(hin(k * DT_H, HELD, Phase.RECOVERY, 1), DT_H)
        # then every goal stays within the lead bound of the held pose (the printed law runs them
        # toward the joint limits at K_rec |theta - theta0|, up to the 4 rad/s goal rate limit)
        assert np.all(np.abs(out.theta_d_rad - HELD) <= lead + 1e-12)
    # and at the end each goal rests at the bound, on the side of home
    np.testing.assert_allclose(out.theta_d_rad, HELD - lead * np.sign(HELD), atol=1e-12)


def test_recovery_with_a_device_that_follows_is_the_paper_law_bit_for_bit(params: RuntimeParams) -> None:
    # given two cores, one with the lead bound and one without (the paper's law as printed), recovering
    # from HELD with devices that follow their goals
    unbounded = dataclasses.replace(
        params.haptic, recovery=dataclasses.replace(params.haptic.recovery, max_lead_rad=math.inf)
    )
    cores = [
        HapticCore(params.model, h, np.zeros(4), np.zeros(4), 0.0, start_rad=HELD)
        for h in (params.haptic, unbounded)
    ]
    thetas = [HELD.copy(), HELD.copy()]
    for k in range(1500):
        outs = [
            core.step(hin(k * DT_H, th, Phase.RECOVERY, 1), DT_H)
            for core, th in zip(cores, thetas, strict=True)
        ]
        # then they command the same goals, bit for bit
        np.testing.assert_array_equal(outs[0].theta_d_rad, outs[1].theta_d_rad)
        thetas = [o.theta_d_rad for o in outs]
    assert np.max(np.abs(thetas[0])) < 0.01, "the device came home"


# --- torque observer (13) across reading gaps -------------------------------------------------------
SWING_HOME = np.array([0.0, 0.3, -0.4, 0.2])
SWING_AMP = np.array([0.3, 0.3, 0.4, 0.4])
SWING_W = 2.0 * math.pi  # rad/s: a 1 Hz swing, peak rates 1.9 to 2.5 rad/s


def swing_reading(model: HapticArmModel, t: float, valid: bool = True) -> HapticInputs:
    """The arm swinging, its servos applying exactly the inverse dynamics (no operator torque)."""
    q = SWING_HOME + SWING_AMP * np.sin(SWING_W * t)
    v = SWING_AMP * SWING_W * np.cos(SWING_W * t)
    a = -SWING_AMP * SWING_W**2 * np.sin(SWING_W * t)
    mass, cor, grav = model.dynamics(q, v)
    reading = hin(t, q, Phase.NOMINAL, 0)
    return dataclasses.replace(reading, theta_dot_rad_s=v, tau_h_nm=mass @ a + cor @ v + grav, valid=valid)


def swing_estimates(params: RuntimeParams, gap: tuple[int, int] = (0, 0)) -> np.ndarray:
    """tau_hat (600, 4) over 1.2 s of swing, the readings of ticks gap[0] <= k < gap[1] invalid."""
    first = swing_reading(params.model, 0.0)
    core = HapticCore(params.model, params.haptic, first.theta_rad, first.theta_dot_rad_s, 0.0)
    estimates = []
    for k in range(600):
        out = core.step(swing_reading(params.model, k * DT_H, not gap[0] <= k < gap[1]), DT_H)
        estimates.append(out.tau_ext_hat_nm)
    return np.array(estimates)


def test_a_short_reading_gap_is_bridged_and_the_estimate_stays_continuous(params: RuntimeParams) -> None:
    # given the swing with no operator torque, and the same with 10 readings lost (t = 0.5 to 0.52 s)
    steady = swing_estimates(params)
    gapped = swing_estimates(params, (250, 260))
    h = 11 * DT_H  # the bridged step: from the last accepted sample to the first after the gap
    assert h < params.haptic.torque_observer.reinit_after_s
    # then after the gap the estimate stays within what it shows without a gap plus the trapezoid rule's
    # error over the bridged step, K_I h^3 / 12 max|p'''| (p = M theta_dot, differentiated numerically)
    ts = np.arange(0.0, 1.2, 1e-3)
    momentum = np.array(
        [
            swing_reading(params.model, t).theta_dot_rad_s
            @ params.model.mass_matrix(swing_reading(params.model, t).theta_rad)
            for t in ts
        ]
    )
    p3_max = np.max(np.abs(np.diff(momentum, 3, axis=0)), axis=0) / 1e-9
    k_i = np.diag(params.haptic.torque_observer.k_i)
    bound = np.max(np.abs(steady[50:]), axis=0) + k_i * h**3 / 12.0 * p3_max  # about 1 mN m
    assert np.all(np.abs(gapped[260:]) <= bound), "the gap left a spike (one step of dt: 54 mN m on j2)"


def test_a_long_reading_gap_restarts_the_estimate_from_zero(params: RuntimeParams) -> None:
    # given the swing with 100 readings lost (0.2 s, beyond haptic.observer_reinit_after_s)
    steady = swing_estimates(params)
    gapped = swing_estimates(params, (250, 350))
    assert params.haptic.torque_observer.reinit_after_s < 101 * DT_H
    # then the first estimate after the gap is the observer's initial one, zero, and it then tracks as
    # a freshly started observer does: no spike from the integral that missed the gap (else 1.1 N m)
    np.testing.assert_array_equal(gapped[350], np.zeros(4))
    assert np.all(np.abs(gapped[351:]) <= 2.0 * np.max(np.abs(steady[50:]), axis=0))


# --- not steering: the reference follows the vehicle ------------------------------------------------
def hover_inputs(t: float, p: np.ndarray, yaw: float = 0.0) -> ControlInputs:
    return ControlInputs(
        t_s=t,
        p_m=p,
        v_m_s=np.zeros(3),
        state_valid=True,
        euler_rad=np.array([0.0, 0.0, yaw]),
        attitude_valid=True,
        p_h_m=np.zeros(3),
        haptic_gripper_rad=0.0,
        haptic_valid=True,
        yaw_cmd_rad=yaw,
    )


def test_follow_vehicle_moves_the_nominal_reference_and_yaw_to_the_vehicle(params: RuntimeParams) -> None:
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT_C)
    p = np.array([0.3, -0.2, 1.1])
    # Given the vehicle flown elsewhere by a pilot, when the core follows it, then the next tick's
    # reference is the vehicle's position and its yaw reference the vehicle's yaw
    core.follow_vehicle(p, 0.4)
    out = core.step(hover_inputs(0.0, p, yaw=0.4), DT_C)
    np.testing.assert_allclose(out.p_d_m, p, atol=1e-12)
    assert out.yaw_d_rad == pytest.approx(0.4)
    # and a non-finite position changes nothing
    core.follow_vehicle(np.array([np.nan, 0.0, 0.0]), 0.0)
    np.testing.assert_allclose(core.phase_state.p_d_m, out.p_d_m)


def test_follow_vehicle_ends_a_recovery_the_pilot_flew_away_from(params: RuntimeParams) -> None:
    # (Deliberate change: a recovery used to be left alone, so a return to OFFBOARD after a pilot's
    # interlude would have flown back to a p_e the pilot had left.)
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT_C)
    state = core.phase_state
    core._phase = type(state)(**{**state.__dict__, "phase": Phase.RECOVERY})
    core.follow_vehicle(np.array([1.0, 1.0, 1.0]), 0.0)
    assert core.phase_state.phase is Phase.NOMINAL
    assert core.phase_state.epoch == state.epoch + 1  # the haptic side sees the transition
    np.testing.assert_allclose(core.phase_state.p_d_m, np.ones(3))


# --- force compensation at the detection instant (recovery.force_compensation) ----------------------
def contact_inputs(k: int) -> ControlInputs:
    """Hover tilted (a free-flight bias in the estimate) with the gripper open for 2.4 s, then the gripper
    closes (a grasp), and from tick 700 the vehicle decelerates along x at 2 m/s^2 for 0.2 s (a release)."""
    v_x = -2.0 * DT_C * min(max(k - 700, 0), 50)
    return ControlInputs(
        t_s=k * DT_C,
        p_m=np.array([0.0, 0.0, 1.5]),
        v_m_s=np.array([v_x, 0.0, 0.0]),
        state_valid=True,
        euler_rad=np.array([0.05, 0.0, 0.0]),
        attitude_valid=True,
        p_h_m=np.zeros(3),
        haptic_gripper_rad=0.0 if k < 600 else 0.7,
        haptic_valid=True,
        yaw_cmd_rad=0.0,
    )


def run_contact(params: RuntimeParams, compensation: str) -> tuple[ControlCore, list[np.ndarray], int, tuple]:
    """Returns the core, f^_c of every tick, the index of the t_e tick, and the bias just before it."""
    # (trigger norm: the synthetic release is a force rising from the hover estimate, which decrease,
    # the default, rightly ignores; the option under test acts at whichever t_e the detector gives.)
    detector = dataclasses.replace(params.control.detector, trigger="norm")
    c = dataclasses.replace(params.control, force_compensation=compensation, detector=detector)
    core = ControlCore(c, np.array([0.0, 0.0, 1.5]), np.zeros(3), 0.0, DT_C)
    forces: list[np.ndarray] = []
    k_e, bias = -1, None
    for k in range(1, 1400):
        before = core.free_flight_bias_n
        out = core.step(contact_inputs(k), DT_C)
        forces.append(out.f_control_n)
        if k_e < 0 and out.phase is Phase.RECOVERY:
            k_e, bias = len(forces) - 1, before
    assert k_e > 0, "no detection"
    return core, forces, k_e, bias


@pytest.mark.parametrize("compensation", ["keep", "zero", "rebase"])
def test_force_compensation_reinitialises_the_control_observer_as_stated_at_t_e_only(
    params: RuntimeParams, compensation: str
) -> None:
    # Given a tilted hover with the gripper open (a free-flight bias in y), a grasp, then a release,
    _, keep_f, keep_e, _ = run_contact(params, "keep")
    core, f, k_e, bias = run_contact(params, compensation)
    assert k_e == keep_e  # the detection itself does not depend on the option
    # the bias is the open-gripper estimate: a force along y, frozen since the grasp
    assert bias is not None and abs(bias[1]) > 0.5 and bias == core.free_flight_bias_n
    np.testing.assert_array_equal(f[k_e - 1], keep_f[k_e - 1])  # nothing changes before t_e
    # then at t_e the control observer's estimate is what the option states,
    stated = {"keep": keep_f[k_e], "zero": np.zeros(3), "rebase": np.array(bias)}[compensation]
    np.testing.assert_allclose(f[k_e], stated, atol=1e-12)
    if compensation != "keep":
        assert np.linalg.norm(keep_f[k_e] - stated) > 0.5  # (a real change from the paper's estimate)
    # and only at t_e: one re-initialisation in the whole run, the estimate continuous after it
    assert core.force_compensations == (0 if compensation == "keep" else 1)
    steps = [np.linalg.norm(f[i + 1] - f[i]) for i in range(k_e, len(f) - 1)]
    assert max(steps) < 0.1
