"""The control core while teleopd is not steering, at the take-over, across reading gaps, and its
hardened outputs (gripper latched in recovery, nothing sent when eq. (9) cannot be evaluated)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from teleopd.config import load_raw
from teleopd.control.thrust_model import normalized_thrust
from teleopd.core import ControlCore, ControlInputs, ControlOutputs
from teleopd.phase import Detection, Phase
from teleopd.trajectory.minsnap import min_snap_trajectory
from teleopd.wiring import RuntimeParams, build_params

DT = 1 / 250
TRUE_MASS_KG = 2.7
"""The vehicle's true mass (the controller's nominal m^ is 2.5 kg, as in the simulated scenario)."""
G = 9.81


@pytest.fixture(scope="module")
def params() -> RuntimeParams:
    return build_params(load_raw())


def inputs(
    t: float,
    p: np.ndarray,
    v: np.ndarray,
    *,
    steering: bool,
    thrust_flown_normalized: float = math.nan,
    valid: bool = True,
    gripper: float = 0.0,
) -> ControlInputs:
    return ControlInputs(
        t_s=t,
        p_m=p,
        v_m_s=v,
        state_valid=valid,
        euler_rad=np.zeros(3),
        attitude_valid=True,
        p_h_m=np.zeros(3),
        haptic_gripper_rad=gripper,
        haptic_valid=True,
        yaw_cmd_rad=0.0,
        steering=steering,
        thrust_flown_normalized=thrust_flown_normalized,
    )


def pilot_climb(
    core: ControlCore, params: RuntimeParams, report_thrust: bool, climb_m: float = 1.4, rate_m_s: float = 0.2
) -> tuple[float, np.ndarray, list[ControlOutputs]]:
    """A pilot takes the vehicle from the ground up ``climb_m`` at ``rate_m_s`` and hovers 3 s (POSCTL,
    teleopd not steering). Level flight: the autopilot flies m_true (g + a) with the acceleration of the
    profile (0.5 s ramps at the ends of the climb). Returns (t, p, outputs)."""
    model = params.control.thrust_model
    ramp_s = 0.5
    accel = rate_m_s / ramp_s
    cruise_s = climb_m / rate_m_s - ramp_s
    profile = [(ramp_s, accel), (cruise_s - ramp_s, 0.0), (ramp_s, -accel), (3.0, 0.0)]
    t, p, v = 0.0, np.array([0.0, 0.0, 0.0]), np.zeros(3)
    outs = []
    for duration, a in profile:
        for _ in range(round(duration / DT)):
            flown = normalized_thrust(TRUE_MASS_KG * (G + a), model) if report_thrust else math.nan
            outs.append(
                core.step(inputs(t, p.copy(), v.copy(), steering=False, thrust_flown_normalized=flown), DT)
            )
            v = v + np.array([0.0, 0.0, a * DT])
            p = p + v * DT
            t += DT
    return t, p, outs


@pytest.mark.parametrize("report_thrust", [True, False])
def test_a_pilots_climb_winds_nothing_up_and_the_take_over_continues_the_hover(
    params: RuntimeParams, report_thrust: bool
) -> None:
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT)
    hover_n = params.control.position_control.mass_kg * G
    # Given a pilot climbing 1.4 m at 0.2 m/s, then hovering, while teleopd does not steer
    t, p, outs = pilot_climb(core, params, report_thrust)
    # then no detection fires and the phase stays nominal, with the reference on the vehicle
    assert all(o.phase is Phase.NOMINAL for o in outs)
    assert core.phase_state.detections == 0
    np.testing.assert_allclose(outs[-1].p_d_m, p, atol=1e-3)
    # and the control observer does not wind up: it tracks the mass error (the vehicle is 0.2 kg heavier
    # than m^) when the thrust is reported, and holds (no estimate yet) when it is not
    expected_z = -(TRUE_MASS_KG - params.control.position_control.mass_kg) * G if report_thrust else 0.0
    assert abs(outs[-1].f_control_n[2] - expected_z) < 0.3
    assert max(abs(o.f_control_n[2]) for o in outs[-250:]) < 2.5
    # When the operator takes over (steering from this tick on), the vehicle holding still
    thrusts = []
    taken = []
    for _ in range(round(1.0 / DT)):
        out = core.step(inputs(t, p, np.zeros(3), steering=True), DT)
        thrusts.append(out.thrust_n)
        taken.append(out.took_over)
        t += DT
    # then the first tick is the take-over, and the thrust over the first second stays within 15 % of
    # the nominal hover thrust m^ g (the issue measured 6.6 N against 24.5 N before this)
    assert taken[0] and not any(taken[1:])
    assert core.takeovers == 1
    assert max(abs(f - hover_n) for f in thrusts) <= 0.15 * hover_n, (min(thrusts), max(thrusts))
    if report_thrust:  # it continues what the vehicle flew: m_true g, not m^ g
        assert thrusts[0] == pytest.approx(TRUE_MASS_KG * G, rel=0.02)


def test_the_detector_arms_only_after_its_quiet_time_under_teleopds_control(params: RuntimeParams) -> None:
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT)
    t, p, _ = pilot_climb(core, params, report_thrust=True)
    quiet_s = params.control.phase.arm_after_quiet_s
    # Given a long hover before the take-over (the detector would have armed long ago had it run)
    assert not core.phase_state.armed
    armed_at = None
    for k in range(round((quiet_s + 0.5) / DT)):
        out = core.step(inputs(t, p, np.zeros(3), steering=True), DT)
        if k == 0:
            # then the take-over restarts the detector from the force with a zero rate
            assert out.detector.rate_norm_n_s < 0.5
        if armed_at is None and out.phase_state.armed:
            armed_at = k * DT
        t += DT
    # and it arms only once its quiet time has passed with teleopd steering
    assert armed_at is not None and armed_at >= quiet_s - DT


def test_a_recovery_ends_when_a_pilot_takes_control_back(params: RuntimeParams) -> None:
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT)
    state = core.phase_state
    p = np.array([0.0, 0.0, 1.0])
    core._phase = dataclasses.replace(state, phase=Phase.RECOVERY)
    out = core.step(inputs(0.0, p + 0.3, np.zeros(3), steering=False), DT)
    assert out.phase is Phase.NOMINAL
    assert out.phase_state.epoch == state.epoch + 1
    np.testing.assert_allclose(out.p_d_m, p + 0.3, atol=1e-9)


def run_accelerating(
    params: RuntimeParams, gap_ticks: range, accel: float = 2.0, ticks: int = 200, *, stalled: bool = False
) -> list[ControlOutputs]:
    """The vehicle accelerates at ``accel`` along x (the autopilot reports a constant thrust, so the
    observers' u_c is the same whatever the gaps); the samples in ``gap_ticks`` are invalid (stale mocap),
    or, ``stalled``, those ticks never run (a stalled daemon: the outputs hold the last tick's there)."""
    core = ControlCore(params.control, np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0, DT)
    flown = normalized_thrust(params.control.position_control.mass_kg * G, params.control.thrust_model)
    outs = []
    for k in range(ticks):
        t = k * DT
        v = np.array([accel * t, 0.0, 0.0])
        p = np.array([0.5 * accel * t * t, 0.0, 1.0])
        valid = k not in gap_ticks
        if stalled and not valid:
            outs.append(outs[-1])
            continue
        outs.append(
            core.step(inputs(t, p, v, steering=False, thrust_flown_normalized=flown, valid=valid), DT)
        )
    return outs


def test_a_short_reading_gap_is_bridged_by_the_observers(params: RuntimeParams) -> None:
    # Given a vehicle accelerating smoothly, once with every sample and once with 15 stale ticks (60 ms)
    gap = range(100, 115)
    full = run_accelerating(params, range(0))
    gapped = run_accelerating(params, gap)
    # then the first estimate after the gap is the one the uninterrupted observers give (bridged over the
    # gap), where stepping over one tick took the whole velocity change as one step (a spike)
    k = gap.stop
    for name in ("f_control_n", "f_detection_n"):
        np.testing.assert_allclose(getattr(gapped[k], name), getattr(full[k], name), atol=1e-6)


def test_a_long_reading_gap_reinitialises_the_observers_and_restarts_the_quiet_time(
    params: RuntimeParams,
) -> None:
    gap_s = 2 * params.control.observer_gap_reinit_after_s
    gap = range(100, 100 + round(gap_s / DT))
    outs = run_accelerating(params, gap, ticks=100 + len(gap) + 50)
    before, after = outs[gap.start - 1], outs[gap.stop]
    # then the estimates carry on from before the gap (no jump from the velocity change across it)
    np.testing.assert_allclose(after.f_detection_n, before.f_detection_n, atol=0.05)
    np.testing.assert_allclose(after.f_control_n, before.f_control_n, atol=0.05)
    assert after.detector.rate_norm_n_s < 0.5


def test_ticks_that_never_ran_are_a_gap_that_reinitialises_the_observers(params: RuntimeParams) -> None:
    # Given a vehicle accelerating smoothly, when the control loop stalls for 3 s (no ticks at all: the
    # first tick after it sees t_s jump) while the vehicle goes on accelerating
    gap = range(100, 100 + round(3.0 / DT))
    outs = run_accelerating(params, gap, ticks=100 + len(gap) + 50, stalled=True)
    before, after = outs[gap.start - 1], outs[gap.stop]
    # then the observers restart at the new velocity keeping their estimates (without: a 6 m/s step in one
    # tick, a force spike of hundreds of newtons) and the detector sees no rate
    np.testing.assert_allclose(after.f_detection_n, before.f_detection_n, atol=0.05)
    np.testing.assert_allclose(after.f_control_n, before.f_control_n, atol=0.05)
    assert after.detector.rate_norm_n_s < 0.5


def test_restart_estimate_puts_the_reference_on_the_vehicle_and_restarts_the_observers(
    params: RuntimeParams,
) -> None:
    core = ControlCore(params.control, np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0, DT)
    p = np.array([0.0, 0.0, 1.0])
    for k in range(300):
        core.step(inputs(k * DT, p, np.zeros(3), steering=True), DT)
    assert core.phase_state.armed
    # When the mocap filter re-acquired the body 10 cm away (Motive re-solved it)
    moved = p + np.array([0.1, 0.0, 0.0])
    core.restart_estimate(moved, 0.0)
    out = core.step(inputs(300 * DT, moved, np.zeros(3), steering=True), DT)
    # then the reference is where the vehicle now is (no 10 cm pull), the observers re-initialised and the
    # detector must be quiet again before it arms
    np.testing.assert_allclose(out.p_d_m, moved, atol=1e-12)
    assert core.observer_reinits == 1
    assert not out.phase_state.armed


def test_the_uam_gripper_holds_theta_g_at_t_e_for_the_whole_recovery(params: RuntimeParams) -> None:
    core = ControlCore(params.control, np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0, DT)
    p = np.array([0.0, 0.0, 1.0])
    squeeze = params.control.arm_map.haptic_gripper_closed_rad
    # Given the operator squeezing the gripper, steering, in nominal
    core.step(inputs(0.0, p, np.zeros(3), steering=True, gripper=squeeze), DT)
    held = core.step(inputs(DT, p, np.zeros(3), steering=True, gripper=squeeze), DT).arm_joint_d_rad[2]
    # When a recovery begins and the hand opens the lever during it
    traj_state = core.phase_state
    core._phase = dataclasses.replace(
        traj_state,
        phase=Phase.RECOVERY,
        detection=Detection(2 * DT, p, np.zeros(3)),
        trajectory=min_snap_trajectory(p, np.zeros(3), params.control.phase.recovery_duration_s),
        epoch=traj_state.epoch + 1,
    )
    goals = [
        core.step(
            inputs((2 + k) * DT, p, np.zeros(3), steering=True, gripper=squeeze if k == 0 else 0.0), DT
        ).arm_joint_d_rad[2]
        for k in range(250)
    ]
    # then the UAM gripper keeps its goal (the object stays held)
    assert min(goals) == pytest.approx(held)
    # and after the recovery the gripper follows the lever again
    t = (2 + 250) * DT + params.control.phase.recovery_duration_s
    late = [core.step(inputs(t + k * DT, p, np.zeros(3), steering=True, gripper=0.0), DT) for k in range(100)]
    assert late[-1].phase is Phase.NOMINAL
    assert late[-1].arm_joint_d_rad[2] < held


def test_nothing_is_sent_when_eq_9_cannot_be_evaluated(params: RuntimeParams) -> None:
    core = ControlCore(params.control, np.zeros(3), np.zeros(3), 0.0, DT)
    # Given a finite but absurd position (the position error overflows in eq. (8))
    out = core.step(inputs(0.0, np.array([1e308, 0.0, 0.0]), np.zeros(3), steering=True), DT)
    # then no setpoint goes out (it used to be a level 5 N setpoint) and the tick is counted
    assert not out.send_setpoint
    assert core.invalid_extractions == 1


def test_a_take_over_of_a_descending_vehicle_starts_the_reference_at_its_velocity_and_brakes_it(
    params: RuntimeParams,
) -> None:
    # Given PX4's Land failsafe descending at 0.7 m/s, flown by the autopilot (teleopd not steering)
    core = ControlCore(params.control, np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0, DT)
    v = np.array([0.0, 0.0, -0.7])
    hover = normalized_thrust(TRUE_MASS_KG * G, params.control.thrust_model)
    t, p = 0.0, np.array([0.0, 0.0, 1.0])
    for _ in range(250):
        core.step(inputs(t, p.copy(), v, steering=False, thrust_flown_normalized=hover), DT)
        p, t = p + v * DT, t + DT
    brake = params.control.takeover_brake_accel_m_s2
    # When teleopd takes over while it descends
    first = core.step(inputs(t, p.copy(), v, steering=True), DT)
    # Then the first reference moves with the vehicle (no D-term yank toward a reference at rest) ...
    assert first.took_over
    np.testing.assert_allclose(first.v_d_m_s, v, atol=1e-12)
    np.testing.assert_allclose(first.p_d_m, p, atol=1e-12)  # (followed last tick, integrated since)
    # ... and its velocity falls by the braking deceleration per tick to rest, then stays there
    speeds = []
    for _ in range(round(1.0 / DT)):
        p, t = p + v * DT, t + DT
        speeds.append(-core.step(inputs(t, p.copy(), v, steering=True), DT).v_d_m_s[2])
    np.testing.assert_allclose(np.diff(speeds)[:50], -brake * DT, rtol=1e-9)
    stop = 0.7 / brake
    assert speeds[round(stop / DT) + 1 :] == [0.0] * len(speeds[round(stop / DT) + 1 :])
    assert np.all(core.takeover_velocity_m_s == 0.0)


def test_the_carried_take_over_velocity_is_dropped_when_the_vehicle_leaves_teleopds_hands(
    params: RuntimeParams,
) -> None:
    core = ControlCore(params.control, np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0, DT)
    v = np.array([0.3, 0.0, 0.0])
    p = np.array([0.0, 0.0, 1.0])
    core.step(inputs(0.0, p, v, steering=False), DT)
    core.step(inputs(DT, p, v, steering=True), DT)
    assert core.takeover_velocity_m_s[0] > 0.29
    # a pilot switching away while it is still braking leaves nothing for the next take-over to inherit
    out = core.step(inputs(2 * DT, p, np.zeros(3), steering=False), DT)
    assert np.all(core.takeover_velocity_m_s == 0.0)
    again = core.step(inputs(3 * DT, p, np.zeros(3), steering=True), DT)
    assert again.took_over and np.all(again.v_d_m_s == 0.0) and out.v_d_m_s is not None
    # and with the braking off (inf) a take-over starts the reference at rest, as before
    off = ControlCore(
        dataclasses.replace(params.control, takeover_brake_accel_m_s2=math.inf), p, np.zeros(3), 0.0, DT
    )
    off.step(inputs(0.0, p, v, steering=False), DT)
    assert np.all(off.step(inputs(DT, p, v, steering=True), DT).v_d_m_s == 0.0)
