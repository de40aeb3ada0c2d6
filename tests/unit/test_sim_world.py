"""drivers.sim: the simulated plug-pulling world proves its physics independently of teleopd's laws.

Each test names one behaviour of the plant, the plug, the haptic arm, the operator, the mocap or the
parameter parser, and checks it against an independent expectation (closed-form physics, scipy's
rotations, energy), not against a snapshot of the simulator's own output.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from drivers.sim.haptic import HapticArm
from drivers.sim.mocap import quaternion_wxyz_from_euler
from drivers.sim.operator import Operator
from drivers.sim.params import SimParams, load_sim_params
from drivers.sim.plug import Plug
from drivers.sim.uam import UamPlant
from drivers.sim.world import Truth, World
from teleopd.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
URDF = ROOT / "config" / "haptic_arm.urdf"
SCENARIO = ROOT / "config" / "scenarios" / "plug_pull.yaml"


AIR_START = {"start": "air_offboard"}
"""The physics tests start in hover (the world's default start is now on the ground)."""


def params(overrides: dict[str, Any] | None = None) -> SimParams:
    mapping = dict(overrides or {})
    mapping["autopilot"] = {**AIR_START, **mapping.get("autopilot", {})}
    return SimParams.from_mapping(mapping, "test")


def world(overrides: dict[str, Any] | None = None, seed: int = 0, **kwargs: Any) -> World:
    return World(params(overrides), seed, URDF, **kwargs)


def haptic_arm(overrides: dict[str, Any] | None = None, dt_s: float = 0.002) -> HapticArm:
    p = params({"haptic": overrides or {}})
    return HapticArm(p.haptic, URDF, p.gravity_m_s2, dt_s, np.random.default_rng(0))


# ---- UAM plant -------------------------------------------------------------------------------------


def test_hover_with_weight_thrust_and_zero_rates_drifts_less_than_1_mm_over_5_s() -> None:
    # Given the world at its start hover, when nothing is commanded for 5 s,
    w = world()
    start = w.truth().p_m.copy()
    w.advance_to(5.0)
    # then the UAM stays put and level.
    t = w.truth()
    assert np.linalg.norm(t.p_m - start) < 1e-3
    assert np.allclose(t.euler_rad, 0.0)
    assert t.thrust_n == pytest.approx(2.7 * 9.81)


def test_extra_thrust_accelerates_upward_at_extra_force_over_true_mass() -> None:
    # Given no drag and a thrust 2.7 N above the weight of the 2.7 kg vehicle (expected 1 m/s^2),
    w = world({"uam": {"drag_n_s_m": 0.0}})
    w.command_uam(np.zeros(3), 2.7 * 9.81 + 2.7)
    # when the thrust lag has settled (1 s >> 0.03 s),
    w.advance_to(1.0)
    v1, z1 = w.truth().v_m_s[2], w.truth().p_m[2]
    w.advance_to(2.0)
    v2, z2 = w.truth().v_m_s[2], w.truth().p_m[2]
    # then one more second adds 1 m/s and z follows v1 t + a t^2 / 2.
    assert v2 - v1 == pytest.approx(1.0, abs=1e-3)
    assert z2 - z1 == pytest.approx(v1 + 0.5, abs=2e-3)


def test_drag_decays_velocity_with_time_constant_mass_over_drag() -> None:
    p = params()
    plant = UamPlant(p.uam, p.gravity_m_s2, p.physics_step_s, np.array([0.0, 0.0, 1.0]))
    plant.vx = 1.0
    for _ in range(1000):
        plant.step(0.0, 0.0, 0.0)
    assert plant.vx == pytest.approx(math.exp(-0.3 / 2.7 * 1.0), rel=1e-3)


def test_body_rate_lag_reaches_63_percent_of_a_step_at_one_time_constant() -> None:
    p = params()
    plant = UamPlant(p.uam, p.gravity_m_s2, p.physics_step_s, np.array([0.0, 0.0, 1.0]))
    plant.command(0.0, 1.0, 0.0, 2.7 * 9.81)
    for _ in range(50):  # 0.05 s = one rate time constant
        plant.step(0.0, 0.0, 0.0)
    assert plant.wy == pytest.approx(1.0 - math.exp(-1.0), abs=1e-9)
    for _ in range(100):  # three time constants in all
        plant.step(0.0, 0.0, 0.0)
    assert plant.wy == pytest.approx(1.0 - math.exp(-3.0), abs=1e-9)


def test_constant_body_roll_rate_at_zero_pitch_gives_roll_equal_rate_times_time() -> None:
    # Given a body roll rate of 0.5 rad/s already reached (no lag transient),
    p = params()
    plant = UamPlant(p.uam, p.gravity_m_s2, p.physics_step_s, np.array([0.0, 0.0, 1.0]))
    plant.place((0.0, 0.0, 1.0), (0.0, 0.0, 0.0), (0.5, 0.0, 0.0))
    # when 1 s passes,
    for _ in range(1000):
        plant.step(0.0, 0.0, 0.0)
    # then roll = rate x t and pitch and yaw stay zero.
    assert plant.roll == pytest.approx(0.5, abs=1e-9)
    assert plant.pitch == 0.0
    assert plant.yaw == 0.0


@settings(max_examples=40, deadline=None)
@given(
    roll=st.floats(-1.0, 1.0),
    pitch=st.floats(-1.2, 1.2),
    yaw=st.floats(-3.0, 3.0),
    w=st.tuples(st.floats(-2.0, 2.0), st.floats(-2.0, 2.0), st.floats(-2.0, 2.0)),
)
def test_euler_rates_reproduce_the_body_rates_of_the_rotation(
    roll: float, pitch: float, yaw: float, w: tuple[float, float, float]
) -> None:
    # Given any attitude and body rate, the plant's Euler rates phi_dot = Q^-1 omega must make
    # R(phi(t)) = Rz Ry Rx turn at omega in the body: R^T dR/dt = [omega]x (checked with scipy).
    p = params()
    plant = UamPlant(p.uam, p.gravity_m_s2, p.physics_step_s, np.array([0.0, 0.0, 1.0]))
    plant.place((0.0, 0.0, 1.0), (roll, pitch, yaw), w)
    plant.step(0.0, 0.0, 0.0)
    phi = np.array([roll, pitch, yaw])
    phi_dot = np.array([plant.roll_dot, plant.pitch_dot, plant.yaw_dot])

    def rot(e: np.ndarray) -> np.ndarray:
        matrix: np.ndarray = Rotation.from_euler("ZYX", [e[2], e[1], e[0]]).as_matrix()
        return matrix

    eps = 1e-6
    r_dot = (rot(phi + eps * phi_dot) - rot(phi - eps * phi_dot)) / (2 * eps)
    skew = rot(phi).T @ r_dot
    omega = np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
    assert np.allclose(omega, w, atol=1e-5)


def test_thrust_direction_follows_the_attitude_in_world() -> None:
    # Given a vehicle pitched 0.2 rad and yawed 90 deg with thrust = weight / cos(pitch), it accelerates
    # along R e3 = Rz(90) Ry(0.2) e3 = (0, sin 0.2, ...) horizontally: +y in W, and holds its height.
    p = params({"uam": {"drag_n_s_m": 0.0}})
    plant = UamPlant(p.uam, p.gravity_m_s2, p.physics_step_s, np.array([0.0, 0.0, 1.0]))
    plant.place((0.0, 0.0, 1.0), (0.0, 0.2, math.pi / 2), (0.0, 0.0, 0.0))
    thrust = 2.7 * 9.81 / math.cos(0.2)
    plant.thrust_n = thrust
    plant.command(0.0, 0.0, 0.0, thrust)
    plant.step(0.0, 0.0, 0.0)
    accel = np.array([plant.vx, plant.vy, plant.vz]) / p.physics_step_s
    assert np.allclose(accel, [0.0, 9.81 * math.tan(0.2), 0.0], atol=1e-9)


def test_nan_command_is_ignored_and_counted() -> None:
    w = world()
    w.command_uam(np.array([math.nan, 0.0, 0.0]), 40.0)
    w.command_haptic(np.array([0.0, math.inf, 0.0, 0.0]), 0.0)
    w.command_uam_arm(np.array([0.0, 0.0, math.nan]))
    w.advance_to(0.2)
    t = w.truth()
    assert t.nan_commands == 3
    assert t.thrust_n == pytest.approx(2.7 * 9.81)
    assert np.linalg.norm(t.p_m - np.array([0.0, 0.0, 1.0])) < 1e-9


# ---- plug ------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("closed", "distance_m", "attached"),
    [
        (False, 0.0, False),
        (False, 0.03, False),
        (True, 0.0, True),
        (True, 0.039, True),
        (True, 0.041, False),
        (True, 0.2, False),
    ],
)
def test_plug_attaches_only_when_the_gripper_is_closed_within_the_capture_radius(
    closed: bool, distance_m: float, attached: bool
) -> None:
    plug = Plug(params().plug)
    sx, sy, sz = plug.sx, plug.sy, plug.sz
    plug.update(0.0, sx, sy + distance_m, sz, 0.0, 0.0, 0.0, closed)
    assert plug.attached is attached
    assert plug.fx == plug.fy == plug.fz == 0.0


def test_slow_pull_releases_the_plug_at_the_withdrawal_force_and_then_it_exerts_nothing() -> None:
    # Given a held plug, when the gripper moves out along the normal at 1 cm/s,
    plug = Plug(params().plug)
    sx, sy, sz = plug.sx, plug.sy, plug.sz
    plug.update(0.0, sx, sy, sz, 0.0, 0.0, 0.0, True)
    n = np.array([plug.nx, plug.ny, plug.nz])
    dt, speed = 0.001, 0.01
    last_force = 0.0
    t = 0.0
    while plug.attached and t < 5.0:
        last_force = math.sqrt(plug.fx**2 + plug.fy**2 + plug.fz**2)
        t += dt
        gx, gy, gz = (np.array([sx, sy, sz]) + n * speed * t).tolist()
        vx, vy, vz = (n * speed).tolist()
        plug.update(t, gx, gy, gz, vx, vy, vz, True)
    # then it comes out with ~10 N on the UAM, pointing back into the socket,
    assert plug.released and plug.t_release_s is not None
    assert last_force == pytest.approx(10.0, rel=0.02)
    assert plug.pull_at_release_n == pytest.approx(10.0, rel=0.02)
    assert plug.t_release_s == pytest.approx((10.0 - 30.0 * speed) / 1500.0 / speed, abs=2 * dt)
    # and afterwards exerts nothing, even back at the socket with the gripper closed.
    plug.update(t + dt, sx, sy, sz, 0.0, 0.0, 0.0, True)
    assert not plug.attached
    assert plug.fx == plug.fy == plug.fz == 0.0


def test_pushing_the_plug_into_its_socket_does_not_release_it() -> None:
    plug = Plug(params().plug)
    plug.update(0.0, plug.sx, plug.sy, plug.sz, 0.0, 0.0, 0.0, True)
    plug.update(0.1, plug.sx + 0.02, plug.sy, plug.sz, 0.0, 0.0, 0.0, True)  # 2 cm deeper (+x)
    assert plug.attached
    assert plug.fx == pytest.approx(-30.0)


def test_closing_the_uam_gripper_at_the_socket_attaches_the_plug_in_the_world() -> None:
    p = params()
    socket = np.array(p.plug.socket_position_m)
    offset = np.array(p.uam_arm.gripper_offset_body_m)
    at = world(hover_position_m=socket - offset)
    off = world(hover_position_m=socket - offset + np.array([0.0, 0.06, 0.0]))
    for w in (at, off):
        w.command_uam_arm(np.array([0.0, 0.0, 0.7]))
        w.advance_to(0.5)
    assert at.truth().attached and at.truth().t_attach_s is not None
    assert not off.truth().attached and off.truth().t_attach_s is None


# ---- haptic arm ------------------------------------------------------------------------------------


def test_haptic_servo_tracks_a_goal_within_0_01_rad_against_gravity() -> None:
    arm = haptic_arm()
    goal = np.array([0.3, 0.4, -0.3, 0.2])
    arm.command(goal, 0.0)
    for _ in range(1500):  # 3 s at 2 ms
        arm.step()
    pos, vel, eff = arm.state(0)
    gravity = arm.gravity_torque_nm()
    assert np.abs(gravity[1:]).max() > 0.2  # the pose does load the servos
    assert np.abs(pos[:4] - goal).max() < 0.01
    assert np.abs(vel[:4]).max() < 0.01
    assert np.allclose(eff[:4], gravity, atol=0.05)  # the servos carry the weight


def test_haptic_arm_falls_under_gravity_with_torque_disabled() -> None:
    w = world()
    w.set_haptic_torque(False)
    w.advance_to(0.3)
    pos, _, eff = w.haptic_state()
    assert pos[2] > 0.1  # the elbow drops (forearm points forward at home)
    assert np.abs(eff).max() < 0.05  # no servo torque, only sensor noise


def test_haptic_free_fall_without_damping_conserves_energy_within_1_percent_over_1_s() -> None:
    arm = haptic_arm(
        {
            "torque_enabled_at_start": False,
            "urdf_damping_scale": 0.0,
            "limit_stop_stiffness_nm_rad": 0.0,
            "limit_stop_damping_nm_s_rad": 0.0,
        }
    )
    e0 = arm.arm_energy_j()
    drift = 0.0
    kinetic_max = 0.0
    for _ in range(500):  # 1 s at the default 2 ms haptic step
        arm.step()
        drift = max(drift, abs(arm.arm_energy_j() - e0))
        kinetic_max = max(kinetic_max, pin.computeKineticEnergy(arm.model, arm.data, arm.q, arm.v))
    assert kinetic_max > 0.5  # it really fell
    assert drift < 0.01 * kinetic_max


def test_a_world_without_its_haptic_arm_leaves_it_at_rest_and_still_flies_the_uam() -> None:
    # given a world for a daemon whose haptic bus is elsewhere, with haptic torque off (it would fall)
    w = world(simulate_haptic=False)
    w.set_haptic_torque(False)
    start_pos, _, _ = w.haptic_state()
    w.command_uam(np.zeros(3), 1.2 * w.params.uam.mass_kg * w.params.gravity_m_s2)
    w.advance_to(0.3)
    # then the haptic arm and the operator did not move, while the UAM climbed
    pos, _, _ = w.haptic_state()
    assert np.array_equal(pos, start_pos)
    assert w.operator.phase == "hover"
    assert w.truth().p_m[2] > w.params.uam.start_position_m[2] + 0.01


def test_a_held_person_hovers_until_the_controller_is_up_then_runs_the_scenario_from_there() -> None:
    # given a world whose person waits for the controller (teleopd emulate)
    w = world()
    w.hold_operator()
    hover_s = w.params.operator.hover_duration_s
    # when time passes with no controller: still hovering, hands on, no intent
    w.advance_to(hover_s + 3.0)
    assert w.operator.phase == "hover" and w.operator.intent_m == [0.0, 0.0, 0.0]
    # when the controller's first setpoint arrives at t0: hover_duration_s more, then the approach
    t0 = w.t_s
    w.note_controller_up(t0)
    w.note_controller_up(t0 + 0.5)  # idempotent: a later call does not restart the hover
    w.advance_to(t0 + hover_s - 0.05)
    assert w.operator.phase == "hover"
    w.advance_to(t0 + hover_s + 0.1)
    assert w.operator.phase == "approach"


def test_haptic_lever_holds_against_a_squeeze_and_reads_minus_the_squeeze() -> None:
    arm = haptic_arm()
    arm.squeeze_nm = 0.4
    for _ in range(1000):
        arm.step()
    pos, _, eff = arm.state(0)
    assert abs(pos[4]) < 0.01
    assert eff[4] == pytest.approx(-0.4, abs=0.04)


def test_measured_effort_is_quantised_to_one_current_unit() -> None:
    w = world()
    w.advance_to(0.1)
    _, _, eff = w.haptic_state()
    quantum = 0.00269 * 1.78
    assert np.allclose(eff / quantum, np.round(eff / quantum), atol=1e-9)
    assert np.array_equal(eff, w.haptic_state()[2])  # one instant, one reading


# ---- operator --------------------------------------------------------------------------------------


def test_operator_starts_approaching_after_hover_and_aims_at_the_socket() -> None:
    w = world()
    hover_s = w.params.operator.hover_duration_s
    w.advance_to(hover_s - 0.1)
    assert w.truth().operator_phase == "hover"
    w.advance_to(hover_s + 0.2)
    t = w.truth()
    assert t.operator_phase == "approach"
    assert t.operator_intent_m[0] == pytest.approx(0.06)  # clipped: the socket is 0.6 m ahead
    assert np.allclose(t.operator_intent_m[1:], 0.0, atol=1e-6)
    assert w.haptic.hand_force_n[0] > 1.0  # the hand pushes the tip forward


@pytest.mark.parametrize(
    ("phase", "time_in_phase_s", "distance_m", "attached", "released_ago_s", "expected"),
    [
        ("hover", 2.9, 0.6, False, None, "hover"),  # hover_duration_s 3.0
        ("hover", 3.0, 0.6, False, None, "approach"),
        ("approach", 3.0, 0.03, False, None, "approach"),
        ("approach", 3.0, 0.01, False, None, "grasp"),
        ("grasp", 0.5, 0.01, True, None, "grasp"),
        ("grasp", 1.0, 0.01, False, None, "grasp"),
        ("grasp", 1.0, 0.01, True, None, "pull"),
        ("pull", 2.0, 0.01, True, None, "pull"),
        ("pull", 2.0, 0.05, False, 0.24, "pull"),
        ("pull", 2.0, 0.05, False, 0.25, "return"),
        ("return", 1.9, 0.3, False, 5.0, "return"),  # return_time_s 2.0
        ("return", 2.0, 0.3, False, 5.0, "done"),
    ],
)
def test_operator_phase_transitions(
    phase: str,
    time_in_phase_s: float,
    distance_m: float,
    attached: bool,
    released_ago_s: float | None,
    expected: str,
) -> None:
    p = params()
    op = Operator(p.operator, np.random.default_rng(0))
    arm = HapticArm(p.haptic, URDF, p.gravity_m_s2, 0.002, np.random.default_rng(0))
    plug = Plug(p.plug)
    t = 10.0
    op.phase, op.t_phase_s = phase, t - time_in_phase_s
    plug.attached = attached
    if released_ago_s is not None:
        plug.released, plug.t_release_s = True, t - released_ago_s
    grip = (plug.sx - distance_m, plug.sy, plug.sz)
    op.update(t, arm, plug, 0.0, grip, (0.0, 0.0, 0.0))
    assert op.phase == expected


def test_operator_pulls_along_the_socket_normal_and_keeps_squeezing() -> None:
    p = params()
    op = Operator(p.operator, np.random.default_rng(0))
    arm = HapticArm(p.haptic, URDF, p.gravity_m_s2, 0.002, np.random.default_rng(0))
    plug = Plug(p.plug)
    plug.attached = True
    op.phase, op.t_phase_s, op.squeeze_nm = "pull", 0.0, 0.4
    op.update(1.0, arm, plug, 0.0, (plug.sx, plug.sy, plug.sz), (0.0, 0.0, 0.0))
    assert op.intent_m == pytest.approx([-0.02, 0.0, 0.0])  # 2 cm/s for 1 s, back along -x
    assert arm.squeeze_nm == pytest.approx(0.4)


def test_operator_keeps_pulling_until_reacting_then_returns_p_h_to_zero_over_the_return_time() -> None:
    # Given a person pulling from t = 0, the plug coming out at 1.5 s, and from then on a force of 10 N
    # pushing the tip toward the socket (+x: the force feedback of the vanished contact),
    p = params()
    reaction_s, return_s = p.operator.reaction_time_s, p.operator.return_time_s
    op = Operator(p.operator, np.random.default_rng(0))
    arm = HapticArm(p.haptic, URDF, p.gravity_m_s2, 0.002, np.random.default_rng(0))
    plug = Plug(p.plug)
    plug.attached = True
    op.phase, op.t_phase_s, op.squeeze_nm = "pull", 0.0, 0.4
    t_release = 1.5
    log: list[tuple[float, str, float, float]] = []  # (t, phase, intent x, p_H x)
    for k in range(int((t_release + reaction_s + return_s + 1.5) / 0.01)):
        t = k * 0.01
        if t >= t_release and not plug.released:
            plug.attached, plug.released, plug.t_release_s = False, True, t_release
        op.update(t, arm, plug, 0.0, (plug.sx, plug.sy, plug.sz), (0.0, 0.0, 0.0))
        if plug.released:
            arm.hand_extra_force_n = [arm.hand_extra_force_n[0] + 10.0, *arm.hand_extra_force_n[1:]]
        for _ in range(5):
            arm.step()
        log.append((t, op.phase, op.intent_m[0], arm.tip_m[0] - arm.tip_home_m[0]))
    t_react = t_release + reaction_s
    # then until the reaction time has passed the person keeps pulling (the intent still grows outward),
    before = [(ph, ix) for t, ph, ix, _ in log if t_release <= t < t_react - 1e-9]
    assert all(ph == "pull" for ph, _ in before)
    assert before[-1][1] == pytest.approx(-0.02 * (t_react - 0.01), abs=1e-9)
    # then the intent goes back to zero linearly over the return time (half way at half of it),
    i_react = next(i for i, (_, ph, _, _) in enumerate(log) if ph == "return")
    start = log[i_react][2]
    mid = next(ix for t, _, ix, _ in log if t >= log[i_react][0] + return_s / 2 - 1e-9)
    assert mid == pytest.approx(start / 2, rel=0.02)
    after = [(ph, ix, ph_x) for t, ph, ix, ph_x in log if t >= log[i_react][0] + return_s + 0.01]
    assert all(ph == "done" and ix == 0.0 for ph, ix, _ in after)
    # and the person holds p_H near zero against the push (a hand letting go to a 30 N/m spring at home
    # would yield ~2.6 cm to it).
    assert max(abs(ph_x) for _, _, ph_x in after) < 0.005
    assert all(ph_x > -0.005 for t, _, _, ph_x in log if t >= t_react)  # no lunge back along the pull


# ---- mocap -----------------------------------------------------------------------------------------


def test_mocap_samples_arrive_at_120_hz_with_the_configured_latency() -> None:
    w = world()
    w.advance_to(1.0)
    samples = w.pop_mocap_samples()
    captures = np.array([s.capture_t_s for s in samples])
    arrivals = np.array([s.arrival_t_s for s in samples])
    assert len(samples) == 120  # captures 0 .. 119/120 s arrive by 1.0 s
    assert np.allclose(captures, np.arange(120) / 120.0)
    assert np.allclose(arrivals - captures, 0.008)
    assert w.pop_mocap_samples() == []
    assert w.next_mocap_arrival_s() == pytest.approx(1.0 + 0.008)
    w.advance_to(w.next_mocap_arrival_s())
    assert [s.capture_t_s for s in w.pop_mocap_samples()] == [pytest.approx(1.0)]


def test_mocap_with_zero_latency_delivers_the_first_sample_at_t0_without_an_advance() -> None:
    # Regression: with latency 0 the first sample's arrival is t = 0, where advance_to(0) is a no-op; a
    # consumer waiting for it (SimMocap.wait_pose on the virtual clock) spun forever at t = 0.
    w = world({"mocap": {"latency_s": 0.0}})
    assert w.next_mocap_arrival_s() == 0.0
    assert [s.capture_t_s for s in w.pop_mocap_samples()] == [0.0]
    assert w.next_mocap_arrival_s() == pytest.approx(1 / 120)


def test_mocap_first_sample_is_the_same_whether_captured_at_start_or_on_the_first_advance() -> None:
    a = world()
    a.advance_to(0.5)
    b = world()
    b.advance_to(0.1)
    b.advance_to(0.5)
    first_a, first_b = a.pop_mocap_samples()[0], b.pop_mocap_samples()[0]
    assert first_a.capture_t_s == first_b.capture_t_s == 0.0
    assert np.array_equal(first_a.position_m, first_b.position_m)


def test_mocap_noise_is_seeded_and_has_the_configured_spread() -> None:
    def positions(seed: int) -> np.ndarray:
        w = world(seed=seed)
        w.advance_to(2.0)
        return np.array([s.position_m for s in w.pop_mocap_samples()])

    a, b, c = positions(1), positions(1), positions(2)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    err = a - np.array([0.0, 0.0, 1.0])
    assert np.std(err) == pytest.approx(SimParams.defaults().mocap.position_noise_m, rel=0.2)


def test_mocap_quaternion_matches_scipy_for_a_known_attitude() -> None:
    q = quaternion_wxyz_from_euler(0.3, -0.2, 1.0)
    x, y, z, w = Rotation.from_euler("ZYX", [1.0, -0.2, 0.3]).as_quat()
    assert np.allclose(q, np.sign(w) * np.array([w, x, y, z]))


# ---- parameters ------------------------------------------------------------------------------------


def test_scenario_file_sim_section_equals_the_defaults() -> None:
    assert load_sim_params(SCENARIO) == SimParams.defaults()


def test_default_world_starts_landed_motors_off_under_the_start_point_with_the_person_waiting() -> None:
    # Given the default parameters (sim.autopilot.start: ground), start point (0.2, -0.1, 1.0),
    p = SimParams.from_mapping({"uam": {"start_position_m": [0.2, -0.1, 1.0], "ground_height_m": 0.05}}, "t")
    w = World(p, 0, URDF)
    # when 3 s pass with nothing commanded,
    w.advance_to(3.0)
    # then the UAM rests on the ground under the start point with no thrust, and the person waits.
    t = w.truth()
    assert t.on_ground and t.thrust_n == 0.0 and w.uam_thrust_command_n() == 0.0
    assert np.allclose(t.p_m, [0.2, -0.1, 0.05])
    assert t.operator_phase == "hover" and w.operator.waiting
    w.note_controller_up(3.0)
    assert not w.operator.waiting


def test_pilot_script_parses_mode_flips_and_stick_holds_in_time_order() -> None:
    pilot = [
        {"at_s": 5.0, "mode": "POSCTL"},
        {"at_s": 1.0, "stick_velocity_m_s": [0.0, 0.0, 0.5], "for_s": 2.0},
    ]
    p = SimParams.from_mapping({"autopilot": {"pilot": pilot}}, "t").autopilot
    assert [(a.at_s, a.mode, a.stick_velocity_m_s, a.for_s) for a in p.pilot] == [
        (1.0, None, (0.0, 0.0, 0.5), 2.0),
        (5.0, "POSCTL", None, 0.0),
    ]


@pytest.mark.parametrize(
    "pilot",
    [
        [{"at_s": 1.0}],  # nothing to do
        [{"at_s": -1.0, "mode": "POSCTL"}],
        [{"at_s": 1.0, "mode": "ACRO"}],
        [{"at_s": 1.0, "stick_velocity_m_s": [0.0, 0.0, 0.5]}],  # no for_s
        [{"at_s": 1.0, "mode": "POSCTL", "for_s": 2.0}],  # for_s without sticks
        [{"at_s": 1.0, "mode": "POSCTL", "throttle": 1.0}],
        "POSCTL",
    ],
)
def test_pilot_script_refuses_bad_actions_naming_the_key(pilot: Any) -> None:
    with pytest.raises(ConfigError) as err:
        SimParams.from_mapping({"autopilot": {"pilot": pilot}}, "t")
    assert err.value.problems[0].startswith("t: sim.autopilot.pilot: found ")
    assert "expected a list of mappings, each with at_s" in err.value.problems[0]


def test_from_mapping_rejects_an_unknown_key_naming_its_path() -> None:
    with pytest.raises(ConfigError) as err:
        SimParams.from_mapping({"uam": {"mas_kg": 2.7}}, "plug_pull.yaml")
    assert err.value.problems == [
        "plug_pull.yaml: sim.uam.mas_kg: found an unknown key, expected one of "
        + ", ".join(f.name for f in dataclasses.fields(SimParams.defaults().uam))
    ]


def test_from_mapping_rejects_a_wrong_shape_naming_its_path() -> None:
    with pytest.raises(ConfigError) as err:
        SimParams.from_mapping({"plug": {"socket_position_m": [1.0, 2.0]}}, "plug_pull.yaml")
    assert err.value.problems == [
        "plug_pull.yaml: sim.plug.socket_position_m: found [1.0, 2.0], expected a list of 3 numbers"
    ]


@pytest.mark.parametrize(
    ("mapping", "path"),
    [
        ({"uam": {"mass_kg": -1.0}}, "sim.uam.mass_kg"),
        ({"uam": {"mass_kg": True}}, "sim.uam.mass_kg"),
        ({"plug": {"stiffness_n_m": 0.0}}, "sim.plug.stiffness_n_m"),
        ({"plug": {"normal_world": [1.0, 1.0, 0.0]}}, "sim.plug.normal_world"),
        ({"haptic": {"step_multiple": 0}}, "sim.haptic.step_multiple"),
        ({"haptic": {"arm_joint_names": ["j1", "j1", "j3", "j4"]}}, "sim.haptic.arm_joint_names"),
        ({"uam": {"thrust_max_n": 20.0}}, "sim.uam.thrust_max_n"),
        ({"operator": {"update_period_s": 0.0015}}, "sim.operator.update_period_s"),
        ({"mocap": "fast"}, "sim.mocap"),
        ({"autopilot": {"start": "flying"}}, "sim.autopilot.start"),
        ({"autopilot": {"offboard_loss_timeout_s": -0.1}}, "sim.autopilot.offboard_loss_timeout_s"),
    ],
)
def test_from_mapping_rejects_bad_values_naming_the_key(mapping: dict[str, Any], path: str) -> None:
    with pytest.raises(ConfigError) as err:
        SimParams.from_mapping(mapping, "s.yaml")
    assert len(err.value.problems) == 1
    assert err.value.problems[0].startswith(f"s.yaml: {path}: found ")


def test_from_mapping_lists_every_problem_in_one_error() -> None:
    bad = {"gravity_m_s2": 0, "uam": {"drag_n_s_m": -1}, "mocap": {"rate_hz": "fast", "jitter_s": 0.1}}
    with pytest.raises(ConfigError) as err:
        SimParams.from_mapping(bad, "s.yaml")
    assert len(err.value.problems) == 4


# ---- determinism -----------------------------------------------------------------------------------


def _drive(w: World, step_s: float) -> Truth:
    t = 0.0
    commands = {
        0.1: lambda: w.command_uam(np.array([0.05, -0.02, 0.1]), 27.0),
        0.2: lambda: w.command_haptic(np.array([0.1, 0.1, -0.1, 0.0]), 0.2),
        0.3: lambda: w.command_uam_arm(np.array([0.1, -0.1, 0.5])),
    }
    for when in sorted(commands):
        while t + step_s <= when + 1e-12:
            t += step_s
            w.advance_to(t)
        w.advance_to(when)
        t = when
        commands[when]()
    w.advance_to(0.6)
    return w.truth()


def test_same_seed_and_commands_give_identical_truth_however_the_time_is_cut() -> None:
    a = _drive(world(seed=7), 0.001)
    b = _drive(world(seed=7), 0.0137)
    for f in dataclasses.fields(Truth):
        va, vb = getattr(a, f.name), getattr(b, f.name)
        assert np.array_equal(va, vb), f.name
    assert a.t_s == pytest.approx(0.6)


def test_haptic_arm_rejects_joint_names_missing_from_the_urdf() -> None:
    with pytest.raises(ConfigError) as err:
        haptic_arm({"arm_joint_names": ["j1", "j2", "elbow", "j4"]})
    assert err.value.problems == [
        f"{URDF}: sim.haptic.arm_joint_names: found 'elbow', expected a joint of the URDF"
    ]
