"""The cores' plain-float hot path computes exactly what the array laws compute, and the fast records stay
frozen dataclasses.

ControlCore and HapticCore call the laws' ``*_floats`` forms on state they keep as floats (for speed). These
tests compose the public array laws by hand, in the order the module docstring of teleopd.core gives, and
require bit-for-bit equal outputs over many ticks of varied inputs: a core that skipped, reordered or
changed a law would fail them.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teleopd.config import load_raw
from teleopd.control.haptic import (
    AdmittanceState,
    GripperState,
    admittance_anti_windup,
    admittance_step,
    gripper_anti_windup,
    gripper_step,
    haptic_recovery_step,
)
from teleopd.control.thrust_model import normalized_thrust
from teleopd.control.uam import (
    applied_thrust_vector,
    arm_joint_targets,
    attitude_rate_command,
    body_to_world_velocity,
    extract_thrust_attitude,
    position_control,
    teleop_velocity_body,
    wrap_angle_rad,
)
from teleopd.core import ControlCore, ControlInputs, HapticCore, HapticInputs
from teleopd.estimation.detector import ExtractionDetector
from teleopd.estimation.force_observer import force_observer_init, force_observer_step
from teleopd.estimation.torque_observer import torque_observer_init, torque_observer_step
from teleopd.phase import Phase, PhaseInputs, phase_init, phase_step
from teleopd.safety import safe_arm_goal, safe_haptic_goal, safe_setpoint
from teleopd.types import fast_frozen_init
from teleopd.wiring import RuntimeParams, build_params


def body_to_haptic(f_body: np.ndarray, axis_map: tuple[int, int, int], axis_sign: np.ndarray) -> np.ndarray:
    """Reference: a body-frame vector on the haptic base axes, the inverse of the teleop axis map."""
    out = np.zeros(3)
    out[list(axis_map)] = np.asarray(axis_sign, dtype=np.float64) * np.asarray(f_body, dtype=np.float64)
    return out


DT_C = 1 / 250
DT_H = 1 / 500


@pytest.fixture(scope="module")
def params() -> RuntimeParams:
    return build_params(load_raw())


QUIET_TICKS = 600
"""Hover with small noise (2.4 s): the detector arms after its quiet time."""
PULL_TICKS = 50
"""Then the vehicle decelerates along x at 2 m/s^2 for 0.2 s: the force estimate drops, a detection."""
TILTED_TICKS = range(700, 760)
"""Ticks measured at a roll beyond the tilt limit (eq. (9) saturates)."""
CONTROL_TICKS = QUIET_TICKS + PULL_TICKS + 1500
"""Then the recovery (T_e = 5 s) and nominal again."""


def _control_inputs(rng: np.random.Generator, k: int) -> ControlInputs:
    # Every 37th tick (after the quiet hover, whose quiet time a stale tick would restart) the state is
    # stale and every 53rd the haptic reading: the invalid paths too.
    t = k * DT_C
    quiet = k < QUIET_TICKS
    v_x = -2.0 * DT_C * min(max(k - QUIET_TICKS, 0), PULL_TICKS)
    euler = rng.normal(0, 0.002 if quiet else 0.05, 3)
    if k in TILTED_TICKS:
        euler[0] = 0.7
    return ControlInputs(
        t_s=t,
        p_m=np.array([0.0, 0.0, 1.5]) + rng.normal(0, 0.0005 if quiet else 0.05, 3),
        v_m_s=np.array([v_x, 0.0, 0.0]) + rng.normal(0, 0.0005 if quiet else 0.2, 3),
        state_valid=k < QUIET_TICKS or k % 37 != 0,
        euler_rad=euler,
        attitude_valid=True,
        p_h_m=rng.normal(0, 0.05, 3),
        haptic_gripper_rad=float(rng.uniform(0.0, 0.6)),
        haptic_valid=k % 53 != 0,
        yaw_cmd_rad=float(rng.normal(0, 0.3)),
    )


def test_control_core_equals_the_array_laws_composed_in_order(params: RuntimeParams) -> None:
    # given a core and, beside it, the same laws composed by hand on arrays, through a quiet hover, a
    # detection, the recovery and the return to nominal, with stale ticks and saturated ticks on the way
    c = params.control
    core = ControlCore(c, np.array([0.0, 0.0, 1.5]), np.zeros(3), 0.0, DT_C)
    obs_c = force_observer_init(np.zeros(3), c.observer_control)
    obs_d = force_observer_init(np.zeros(3), c.observer_detection)
    f_c = np.zeros(3)
    detector = ExtractionDetector(c.detector, np.zeros(3), DT_C)
    phase = phase_init(np.array([0.0, 0.0, 1.5]))
    yaw_d, arm_goal = 0.0, np.zeros(3)
    grip_last, grip_latch = math.nan, None
    thrust = c.position_control.mass_kg * c.position_control.gravity_m_s2
    rng = np.random.default_rng(7)
    seen = {"recovery": 0, "back to nominal": 0, "saturated": 0}
    for k in range(1, CONTROL_TICKS):
        x = _control_inputs(rng, k)
        # when both take the tick
        out = core.step(x, DT_C)
        valid = x.state_valid and x.attitude_valid
        yaw = float(x.euler_rad[2]) if valid else yaw_d
        if valid:
            u_c = applied_thrust_vector(thrust, x.euler_rad)
            obs_c, f_c = force_observer_step(obs_c, x.v_m_s, u_c, c.observer_control, DT_C)
            obs_d, f_d = force_observer_step(obs_d, x.v_m_s, u_c, c.observer_detection, DT_C)
            det = detector.update(f_d, DT_C)
        else:  # the observers hold and count the gap, which the next valid step bridges
            obs_c, _ = force_observer_step(obs_c, np.full(3, np.nan), u_c, c.observer_control, DT_C)
            obs_d, _ = force_observer_step(obs_d, np.full(3, np.nan), u_c, c.observer_detection, DT_C)
            det = detector.update(np.full(3, np.nan), DT_C)
        v_body = teleop_velocity_body(x.p_h_m, c.teleop) if x.haptic_valid else np.zeros(3)
        err = wrap_angle_rad(x.yaw_cmd_rad - yaw_d)
        step = c.yaw_rate_max_rad_s * DT_C
        yaw_d = wrap_angle_rad(yaw_d + min(max(err, -step), step))
        was = phase.phase
        phase, ph = phase_step(
            phase,
            PhaseInputs(
                x.t_s,
                x.p_m,
                x.v_m_s,
                body_to_world_velocity(v_body, yaw),
                det.above_threshold and det.valid,
                det.rate_norm_n_s,
                valid,
            ),
            c.phase,
            DT_C,
        )
        if ph.phase is Phase.RECOVERY:
            seen["recovery"] += 1
        elif was is Phase.RECOVERY:
            seen["back to nominal"] += 1
        if valid:
            u_d = position_control(x.p_m, x.v_m_s, ph.p_d_m, ph.v_d_m_s, f_c, c.position_control)
            ta = extract_thrust_attitude(u_d, x.euler_rad, c.thrust)
            euler_d = np.array([ta.roll_d_rad, ta.pitch_d_rad, yaw_d])
            safe = safe_setpoint(
                attitude_rate_command(euler_d, x.euler_rad, c.attitude), ta.thrust_n, c.safety
            )
            assert safe is not None
            rates, thrust, clamped = safe
            clamped = clamped or ta.saturated
            seen["saturated"] += ta.saturated
        else:
            euler_d, rates, clamped = np.array([0.0, 0.0, yaw_d]), np.zeros(3), False
        grip = x.haptic_gripper_rad if x.haptic_valid else math.nan
        grip_last = grip if math.isfinite(grip) else grip_last
        if ph.phase is Phase.RECOVERY:  # theta_g(t_e) held through the recovery
            grip_latch = grip_last if grip_latch is None else grip_latch
            grip = grip_latch
        else:
            grip_latch = None
        arm = arm_joint_targets(x.euler_rad if valid else np.zeros(3), grip, c.arm_map)
        arm_goal, arm_clamped = safe_arm_goal(arm, arm_goal, c.safety)
        # then every output is the same, bit for bit
        np.testing.assert_array_equal(out.f_control_n, f_c)
        np.testing.assert_array_equal(out.detector.rate_n_s, det.rate_n_s)
        np.testing.assert_array_equal(out.p_d_m, ph.p_d_m)
        np.testing.assert_array_equal(out.v_d_m_s, ph.v_d_m_s)
        np.testing.assert_array_equal(out.euler_d_rad, euler_d)
        np.testing.assert_array_equal(out.body_rate_d_rad_s, rates)
        np.testing.assert_array_equal(out.arm_joint_d_rad, arm_goal)
        assert out.phase is ph.phase
        assert out.thrust_n == thrust
        assert out.thrust_normalized == normalized_thrust(thrust, c.thrust_model)
        assert out.send_setpoint == valid
        assert out.clamped == (clamped or arm_clamped)
        cy, sy = math.cos(yaw), math.sin(yaw)
        fc0, fc1, fc2 = f_c.tolist()
        np.testing.assert_array_equal(out.f_feedback_body_n, [cy * fc0 + sy * fc1, -sy * fc0 + cy * fc1, fc2])
    # and the run went through every path it claims to cover
    assert phase.detections >= 1
    assert seen["recovery"] > 1000 and seen["back to nominal"] == 1 and seen["saturated"] > 10, seen


def test_haptic_core_equals_the_array_laws_composed_in_order(params: RuntimeParams) -> None:
    # given a haptic core and the same laws composed by hand on arrays (nominal phase)
    h, model = params.haptic, params.model
    theta = np.array([0.0, 0.05, -0.05, 0.0])
    core = HapticCore(model, h, theta, np.zeros(4), 0.3)
    tip0 = model.tip_position(theta)
    obs = torque_observer_init(model.mass_matrix(theta), np.zeros(4))
    adm = AdmittanceState(theta.copy(), np.zeros(4))
    grip = GripperState(0.3, 0.0)
    goal, grip_goal = theta.copy(), 0.3
    rng = np.random.default_rng(3)
    for k in range(1, 400):
        # when both take a reading near the previous goal, with torque noise and force feedback
        theta = goal + rng.normal(0, 1e-3, 4)
        x = HapticInputs(
            t_s=k * DT_H,
            theta_rad=theta,
            theta_dot_rad_s=rng.normal(0, 0.05, 4),
            tau_h_nm=rng.normal(0, 0.05, 4),
            gripper_rad=grip_goal + float(rng.normal(0, 1e-3)),
            gripper_tau_nm=float(rng.normal(-0.01, 0.01)),
            valid=True,
            phase=Phase.NOMINAL,
            phase_epoch=0,
            f_feedback_body_n=rng.normal(0, 1.0, 3),
            feedback_valid=k % 29 != 0,
        )
        out = core.step(x, DT_H)
        mass, cor, grav = model.dynamics(x.theta_rad, x.theta_dot_rad_s)
        tip, jac = model.kinematics(x.theta_rad)
        obs, tau_hat = torque_observer_step(
            obs, mass, cor, grav, x.theta_dot_rad_s, x.tau_h_nm, h.torque_observer, DT_H
        )
        f_h = (
            body_to_haptic(x.f_feedback_body_n, h.axis_map, h.axis_sign) if x.feedback_valid else np.zeros(3)
        )
        adm = admittance_step(adm, x.theta_rad, core.theta0_rad, tau_hat, jac, f_h, h.admittance, DT_H)
        grip = gripper_step(grip, x.gripper_rad, 0.3, -x.gripper_tau_nm, h.gripper, DT_H)
        goal, grip_goal, clamped = safe_haptic_goal(
            adm.theta_d_rad, grip.theta_g_d_rad, goal, grip_goal, h.safety, DT_H
        )
        # then the goals, the estimate and p_H are the same, bit for bit
        np.testing.assert_array_equal(out.tau_ext_hat_nm, tau_hat)
        np.testing.assert_array_equal(out.theta_d_rad, goal)
        assert out.gripper_d_rad == grip_goal
        assert out.clamped == clamped
        np.testing.assert_array_equal(out.p_h_m, tip - tip0)


HELD = np.array([0.2, -0.15, 0.1, 0.05])
"""Where a hand holds the device still during the first second of the recovery (rad)."""


def _haptic_script(k: int, rng: np.random.Generator) -> tuple[Phase, int, bool, np.ndarray, float, bool]:
    """What the device and the control loop do at haptic tick k of the long run (2 ms ticks): (phase,
    epoch, reading valid, operator torque push (4) N m as the servo reads it, squeeze (servo torque on the
    lever) N m, device held still).

    0-700 homing from START (slew-limited at first), 700-1200 nominal with j1 pushed past what K_fb holds
    inside its range and the lever squeezed into its limit (joint, gripper and slew clamps, anti-windup),
    1200-1500 released, with a 5-reading gap (bridged) and a 31-reading gap (re-initialises the observer),
    1500-2500 recovery, the device held still at HELD at first (the lead bound) then following, 2500-2900
    back to nominal."""
    push, squeeze, held = np.zeros(4), float(rng.normal(-0.01, 0.01)), False
    if 700 <= k < 1200:
        push, squeeze = np.array([-6.0, 0.0, 0.0, 0.0]), -0.8
    valid = not (1300 <= k < 1305 or 1400 <= k < 1431)
    if 1500 <= k < 2500:
        return Phase.RECOVERY, 1, valid, push, squeeze, k < 2000
    return Phase.NOMINAL, 0 if k < 2500 else 2, valid, push, squeeze, held


def test_haptic_core_equals_the_array_laws_through_homing_clamps_gaps_and_a_recovery(
    params: RuntimeParams,
) -> None:
    # given a core started away from its home pose, and beside it the laws composed by hand on arrays:
    # homing, nominal (12)(14)(15) with the safety filter's clamps fed back (anti-windup), the torque
    # observer (13) bridging or re-initialising over reading gaps, recovery (18) with its lead bound, and
    # the return to nominal (item 15)
    h, model = params.haptic, params.model
    home, start = np.zeros(4), np.array([0.2, -0.15, 0.45, 0.05])
    core = HapticCore(model, h, home, np.zeros(4), 0.3, start_rad=start)
    tip0 = model.tip_position(home)
    obs = torque_observer_init(model.mass_matrix(start), np.zeros(4))
    last_t, gap, gap_s = None, False, 0.0
    adm, grip = AdmittanceState(start.copy(), np.zeros(4)), GripperState(0.3, 0.0)
    goal, grip_goal = start.copy(), 0.3
    phase, epoch, homing = Phase.NOMINAL, 0, True
    tau_hat, p_h = np.zeros(4), np.zeros(3)
    seen = {"clamped": 0, "joint limit": 0, "gripper limit": 0, "lead bound": 0, "reinit": 0, "bridged": 0}
    rng = np.random.default_rng(5)
    for k in range(2900):
        ph, ep, valid, push, squeeze, held = _haptic_script(k, rng)
        # the servo follows its goal, within a little noise, unless a hand holds the device
        theta = HELD if held else goal + rng.normal(0, 1e-3, 4)
        theta_dot = rng.normal(0, 0.05, 4)
        x = HapticInputs(
            t_s=k * DT_H,
            theta_rad=theta,
            theta_dot_rad_s=theta_dot,
            tau_h_nm=model.gravity(theta) + push + rng.normal(0, 0.05, 4),
            gripper_rad=grip_goal + float(rng.normal(0, 1e-3)),
            gripper_tau_nm=squeeze,
            valid=valid,
            phase=ph,
            phase_epoch=ep,
            f_feedback_body_n=rng.normal(0, 1.0, 3),
            feedback_valid=k % 29 != 0,
        )
        # when both take the tick
        out = core.step(x, DT_H)
        if not valid:
            gap, gap_s = True, gap_s + DT_H
            assert not out.valid
            np.testing.assert_array_equal(out.theta_d_rad, goal)
            assert out.gripper_d_rad == grip_goal
            continue
        if ep != epoch:
            epoch, phase, homing = ep, ph, False
            if ph is Phase.RECOVERY:
                grip = GripperState(x.gripper_rad, 0.0)
            else:
                adm, grip = AdmittanceState(theta.copy(), np.zeros(4)), GripperState(grip.theta_g_d_rad, 0.0)
        mass, cor, grav = model.dynamics(x.theta_rad, x.theta_dot_rad_s)
        tip, jac = model.kinematics(x.theta_rad)
        obs_dt = x.t_s - last_t if gap and last_t is not None else DT_H
        if gap:
            seen["reinit" if obs_dt > h.torque_observer.reinit_after_s else "bridged"] += 1
        obs, tau_hat = torque_observer_step(
            obs, mass, cor, grav, x.theta_dot_rad_s, x.tau_h_nm, h.torque_observer, obs_dt
        )
        last_t, gap, gap_s = x.t_s, False, 0.0
        p_h = tip - tip0
        if homing and np.max(np.abs(theta - home)) <= h.homing_tolerance_rad:
            homing, adm = False, AdmittanceState(theta.copy(), np.zeros(4))
        if homing:
            adm = haptic_recovery_step(adm, adm.theta_d_rad, home, h.recovery, DT_H)
        elif phase is Phase.RECOVERY:
            adm = haptic_recovery_step(adm, x.theta_rad, home, h.recovery, DT_H)
            seen["lead bound"] += int(np.any(np.abs(adm.theta_d_rad - theta) == h.recovery.max_lead_rad))
        else:
            f_h = (
                body_to_haptic(x.f_feedback_body_n, h.axis_map, h.axis_sign)
                if x.feedback_valid
                else np.zeros(3)
            )
            adm = admittance_step(adm, x.theta_rad, home, tau_hat, jac, f_h, h.admittance, DT_H)
            grip = gripper_step(grip, x.gripper_rad, 0.3, -x.gripper_tau_nm, h.gripper, DT_H)
        new_goal, new_grip_goal, clamped = safe_haptic_goal(
            adm.theta_d_rad, grip.theta_g_d_rad, goal, grip_goal, h.safety, DT_H
        )
        adm = admittance_anti_windup(adm, new_goal, goal, DT_H)
        grip = gripper_anti_windup(grip, new_grip_goal, grip_goal, DT_H)
        goal, grip_goal = new_goal, new_grip_goal
        seen["clamped"] += int(clamped)
        seen["joint limit"] += int(goal[0] == h.safety.haptic_joint_max_rad[0])
        seen["gripper limit"] += int(grip_goal == h.safety.haptic_gripper_max_rad)
        # then the goals, the laws' states, the estimate, p_H and the flags are the same, bit for bit
        np.testing.assert_array_equal(out.tau_ext_hat_nm, tau_hat)
        np.testing.assert_array_equal(out.theta_d_rad, goal)
        assert out.gripper_d_rad == grip_goal
        np.testing.assert_array_equal(core.admittance_state.theta_d_rad, adm.theta_d_rad)
        np.testing.assert_array_equal(core.admittance_state.theta_d_dot_rad_s, adm.theta_d_dot_rad_s)
        assert (core.gripper_state.theta_g_d_rad, core.gripper_state.theta_g_d_dot_rad_s) == (
            grip.theta_g_d_rad,
            grip.theta_g_d_dot_rad_s,
        )
        assert out.clamped == clamped
        assert out.homing == homing
        np.testing.assert_array_equal(out.p_h_m, p_h)
    # and the run went through every path it claims to
    assert core.homing_ended_by == "home"
    assert all(n > 0 for n in seen.values()), seen


@fast_frozen_init
@dataclasses.dataclass(frozen=True)
class _Record:
    a: float
    b: np.ndarray
    c: int | None = None


def test_fast_init_records_keep_the_dataclass_contract() -> None:
    # given a record with the fast constructor
    r = _Record(1.0, np.zeros(2))
    # then defaults, keywords, equality, repr and replace behave as the generated ones, and it is frozen
    assert r.c is None and _Record(a=2.0, b=r.b, c=3).c == 3
    assert _Record(1.0, r.b) == r and "a=1.0" in repr(r)
    assert dataclasses.replace(r, c=5).c == 5
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.a = 2.0  # type: ignore[misc]
    with pytest.raises(TypeError):
        _Record(1.0)  # type: ignore[call-arg]


def test_fast_init_refuses_what_it_cannot_honour() -> None:
    # given dataclasses with a __post_init__ or a default factory, then the decorator refuses them
    @dataclasses.dataclass(frozen=True)
    class WithPost:
        a: float

        def __post_init__(self) -> None:
            pass

    @dataclasses.dataclass(frozen=True)
    class WithFactory:
        a: list[float] = dataclasses.field(default_factory=list)

    for cls in (WithPost, WithFactory):
        with pytest.raises(TypeError):
            fast_frozen_init(cls)
