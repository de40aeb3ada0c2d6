"""The control core: the pure laws composed into the two loops' steps (no I/O, no clock).

:class:`ControlCore` is one control tick (method.md items 1-7, 12-16): applied thrust model ->
two force observers (10) -> extraction detector (16) -> teleop map (5) -> phase machine ->
position control (8) -> thrust and attitude (9) -> attitude rates (11) -> arm joints (6) ->
safety filter. :class:`HapticCore` is one haptic tick (items 8-11, 14): operator torque
observer (13) -> admittance with recentering and force feedback (12)(14), or the haptic
recovery (18) -> gripper (15) -> safety filter.

Both are small classes over explicit state: the state lives in frozen records replaced every
step, plus the detector's filterpy object. The daemon's tasks call them with a snapshot of
their inputs; replay and the benchmark call them the same way.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from teleopd.control.haptic import (
    AdmittanceParams,
    AdmittanceState,
    GripperParams,
    GripperState,
    HapticRecoveryParams,
    admittance_step,
    admittance_step_diagonal_floats,
    anti_windup_floats,
    gripper_step_floats,
    haptic_recovery_step,
    haptic_recovery_step_diagonal_floats,
)
from teleopd.control.thrust_model import ThrustModelParams, normalized_thrust, thrust_from_normalized
from teleopd.control.uam import (
    ArmMapParams,
    AttitudeParams,
    PositionControlParams,
    TeleopParams,
    ThrustParams,
    applied_thrust_vector_floats,
    arm_joint_targets_floats,
    attitude_rate_command_floats,
    body_to_world_velocity_floats,
    extract_thrust_attitude_floats,
    position_control_floats,
    teleop_velocity_body_floats,
    wrap_angle_rad,
)
from teleopd.estimation.detector import DetectorOutput, DetectorParams, ExtractionDetector
from teleopd.estimation.force_observer import (
    ForceObserverParams,
    ForceObserverState,
    force_observer_init,
    force_observer_step,
    force_observer_step_floats,
)
from teleopd.estimation.torque_observer import (
    TorqueObserverParams,
    torque_observer_init,
    torque_observer_step_floats,
)
from teleopd.model.haptic_arm import HapticArmModel
from teleopd.phase import (
    Mode,
    Phase,
    PhaseInputs,
    PhaseParams,
    PhaseState,
    bounded_entry_velocity,
    phase_disarm,
    phase_follow_vehicle,
    phase_init,
    phase_step,
)
from teleopd.safety import SafetyParams, safe_arm_goal_floats, safe_haptic_goal_floats, safe_setpoint_floats
from teleopd.types import FloatArray, fast_frozen_init, float_list


# ----------------------------------------------------------------------------------------------
# Control (UAM) side
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControlParams:
    """Everything one control tick needs, each law's params kept apart (design rule 8)."""

    teleop: TeleopParams
    yaw_rate_max_rad_s: float
    position_control: PositionControlParams
    thrust: ThrustParams
    attitude: AttitudeParams
    thrust_model: ThrustModelParams
    arm_map: ArmMapParams
    observer_control: ForceObserverParams
    observer_detection: ForceObserverParams
    detector: DetectorParams
    phase: PhaseParams
    safety: SafetyParams
    force_compensation: str = "keep"
    """What the control observer compensates from the detection instant t_e on (config
    ``recovery.force_compensation``): ``keep`` (the paper: its estimate runs on, still compensating the
    vanished contact force while it decays), ``zero`` (re-initialised at t_e to zero external force) or
    ``rebase`` (re-initialised at t_e to :attr:`ControlCore.free_flight_bias_n`, its own estimate before
    the contact: the free-flight bias such as a mass error stays compensated)."""
    rebase_average_s: float = 2.0
    """Time constant of the free-flight bias average (config ``recovery.rebase_average_s``) [s]."""
    rebase_grip_open_fraction: float = 0.5
    """The bias is averaged only while the haptic gripper lever is below this fraction of the way from
    open to closed (config ``recovery.rebase_grip_open_fraction``): no grasp, so no contact to pull on."""
    observer_gap_reinit_after_s: float = 0.1
    """A gap in valid ticks up to this long is bridged by the force observers (one exact step over the
    whole gap); a longer one re-initialises them at the next valid sample, keeping their estimates, and
    restarts the detector's quiet time (config ``observers.gap_reinit_after_s``) [s]."""
    takeover_brake_accel_m_s2: float = math.inf
    """The velocity the vehicle has on the take-over tick (bounded by the phase's ``max_entry_speed_m_s``)
    is carried into the nominal reference and braked to zero at this deceleration [m/s^2] (config
    ``uam.takeover_brake_accel_m_s2``; not the paper's): a vehicle taken over while moving (PX4's Land
    failsafe descending at 0.7 m/s) is stopped along a reference that starts at its own velocity instead
    of by eq. (8)'s D term against a reference at rest. ``inf``: the reference starts at rest."""


@fast_frozen_init
@dataclass(frozen=True)
class ControlInputs:
    """A snapshot of what the control tick reads, with validity already decided by the caller.

    ``p_m``/``v_m_s``: UAM position and velocity in W (mocap filter, extrapolated to ``t_s``);
    ``euler_rad``: autopilot attitude (roll, pitch, yaw); ``p_h_m``: haptic tooltip displacement
    in the haptic base frame; ``haptic_gripper_rad``: the haptic gripper angle; ``yaw_cmd_rad``:
    the operator's requested yaw (rate-limited here). ``steering``: the autopilot flies teleopd's
    setpoints (armed, OFFBOARD under them); False while a pilot or an autopilot mode flies the vehicle
    (see :meth:`ControlCore.step`). ``thrust_flown_normalized``: the collective thrust in [0, 1] the
    autopilot reports flying now (NaN: not reported). ``v_detect_m_s``: the detection observer's own
    velocity (below).
    """

    t_s: float
    p_m: FloatArray
    v_m_s: FloatArray
    state_valid: bool
    euler_rad: FloatArray
    attitude_valid: bool
    p_h_m: FloatArray
    haptic_gripper_rad: float
    haptic_valid: bool
    yaw_cmd_rad: float
    steering: bool = True
    thrust_flown_normalized: float = math.nan
    v_detect_m_s: FloatArray | None = None
    """The detection observer's velocity in W [m/s] (the accelerometer-aided one,
    teleopd.estimation.aided_velocity); None or not finite: ``v_m_s``, as for the control observer."""


@fast_frozen_init
@dataclass(frozen=True)
class ControlOutputs:
    t_s: float
    phase: Phase
    phase_state: PhaseState
    p_d_m: FloatArray
    v_d_m_s: FloatArray
    yaw_d_rad: float
    thrust_n: float
    thrust_normalized: float
    euler_d_rad: FloatArray
    body_rate_d_rad_s: FloatArray
    arm_joint_d_rad: FloatArray
    f_control_n: FloatArray
    f_detection_n: FloatArray
    detector: DetectorOutput
    f_feedback_body_n: FloatArray
    """The control observer's force in the UAM yaw frame (for the haptic force feedback)."""
    send_setpoint: bool
    """False when an input was stale/invalid, eq. (9) could not be evaluated or the setpoint was not
    finite: send nothing."""
    clamped: bool
    took_over: bool = False
    """This is the first tick teleopd steers after a tick it did not (the take-over, or a return to
    OFFBOARD after a failsafe or a pilot's interlude): the observers and the detector were re-initialised."""


_ObserverFloats = tuple[list[float] | tuple[float, ...], list[float] | tuple[float, ...], list[float], float]
"""A force observer's state as the control core keeps it: (zeta, chi, v_prev, skipped_s), plain floats
(the fields of :class:`teleopd.estimation.force_observer.ForceObserverState`, without its arrays)."""


def _observer_floats(state: ForceObserverState) -> _ObserverFloats:
    return (state.zeta_m_s.tolist(), state.chi_m_s2.tolist(), state.v_prev_m_s.tolist(), state.skipped_s)


def _observer_step(
    state: _ObserverFloats,
    v: list[float],
    u: tuple[float, float, float],
    params: ForceObserverParams,
    dt_s: float,
) -> tuple[_ObserverFloats, tuple[float, float, float]]:
    """Eq. (10) on the core's float state: :func:`force_observer_step_floats`, or, when it rejects the
    sample, :func:`force_observer_step`'s hold (rare: the core feeds the observers only valid ticks)."""
    vx, vy, vz = v
    ux, uy, uz = u
    out = force_observer_step_floats(
        state[0], state[1], state[2], state[3], vx, vy, vz, ux, uy, uz, params, dt_s
    )
    if out is None:
        held, f = force_observer_step(
            ForceObserverState(np.array(state[0]), np.array(state[1]), np.array(state[2]), state[3]),
            np.array(v),
            np.array(u),
            params,
            dt_s,
        )
        f0, f1, f2 = f.tolist()
        return _observer_floats(held), (f0, f1, f2)
    return (out[0:3], out[3:6], v, 0.0), (out[6], out[7], out[8])


def _observer_reinit(
    v: list[float], f_keep: tuple[float, float, float], params: ForceObserverParams
) -> _ObserverFloats:
    """Eq. (10)'s state re-initialised at the velocity ``v`` [m/s, W] so that its estimate is ``f_keep``
    [N, W]: zeta = v (the typo decision's start) and chi = g^ e3 - f_keep / m^, so f^ = f_keep."""
    m, g = params.mass_kg, params.gravity_m_s2
    chi = (-f_keep[0] / m, -f_keep[1] / m, g - f_keep[2] / m)
    return (list(v), chi, list(v), 0.0)


def _finite_lists(*values: list[float]) -> bool:
    """Every element of the float lists is finite (one summation; an overflow is settled exactly)."""
    total = 0.0
    for v in values:
        total += sum(v)
    return math.isfinite(total) or all(math.isfinite(e) for v in values for e in v)


class ControlCore:
    """One UAM control tick at a time; see the module docstring for the order of the laws.

    The tick calls the laws' plain-float forms (``*_floats``: the same arithmetic as the array
    functions, which wrap them), so only the outputs are built as arrays.

    Not steering (``ControlInputs.steering`` False: a pilot in POSCTL, a take-off, an autopilot
    failsafe): the nominal reference and yaw follow the vehicle, a recovery in progress ends, the
    detector is disarmed, and the force observers do not integrate teleopd's own unapplied commands:
    they track the vehicle with the thrust the autopilot reports flying (``thrust_flown_normalized``)
    or, when it reports none, hold. On the take-over tick (steering again) the observers are
    re-initialised at the measured velocity keeping their estimates, and the detector restarts from
    the detection observer's force with a zero rate, so the first setpoints continue what the vehicle
    was doing and the detector arms only after its quiet time under teleopd's control. The nominal
    reference starts at the vehicle's velocity too and brakes it at ``takeover_brake_accel_m_s2``
    (``takeover_velocity_m_s``: what is left of it; a recovery or the vehicle leaving teleopd's hands
    drops it).

    Gaps: invalid ticks, and ticks that never ran (``t_s`` further from the previous tick's than
    1.5 ``dt_s``: a stalled daemon), add to the gap the observers bridge or, past
    ``observer_gap_reinit_after_s``, re-initialise after; :meth:`restart_estimate` forces the latter.
    """

    def __init__(
        self, params: ControlParams, p0_m: FloatArray, v0_m_s: FloatArray, yaw0_rad: float, dt_s: float
    ):
        self.params = params
        m, g = params.position_control.mass_kg, params.position_control.gravity_m_s2
        self._thrust_n = m * g
        self._obs_c = _observer_floats(force_observer_init(v0_m_s, params.observer_control))
        self._obs_d = _observer_floats(force_observer_init(v0_m_s, params.observer_detection))
        self._f_c_t: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._f_d_t: tuple[float, float, float] = (0.0, 0.0, 0.0)
        self._f_c = np.zeros(3)
        self._f_d = np.zeros(3)
        self._detector = ExtractionDetector(params.detector, np.zeros(3), dt_s)
        self._phase = phase_init(p0_m)
        self._yaw_d = float(yaw0_rad)
        self._arm_goal = np.zeros(3)
        self._steering = True
        """Whether the previous tick was steered (a change to True is the take-over)."""
        self._gap_s = 0.0
        """Time not integrated by the observers since their last step beyond one tick [s]."""
        self._detection_restart = False
        """:meth:`restart_detection` was called: done at the next valid tick."""
        self.detection_restarts = 0
        """Restarts of the detection chain done (:meth:`restart_detection`)."""
        self._grip_last = math.nan
        """The last valid haptic gripper angle [rad]."""
        self._grip_latch: float | None = None
        """theta_g(t_e): the haptic gripper angle held for the UAM gripper during a recovery [rad]."""
        self.invalid_extractions = 0
        """Ticks on which eq. (9) could not be evaluated on valid inputs (nothing was sent)."""
        self.takeovers = 0
        """Take-over ticks so far (see the class docstring)."""
        self._carry: tuple[float, float, float] = (0.0, 0.0, 0.0)
        """What is left of the take-over velocity in the nominal reference [m/s, W]."""
        self.observer_reinits = 0
        """Re-initialisations of the observers after a gap longer than ``observer_gap_reinit_after_s``."""
        self._last_t_s: float | None = None
        """The previous tick's ``t_s``: ticks that did not happen (a stalled loop) count as a gap."""
        self._bias_n: tuple[float, float, float] | None = None
        """The free-flight bias of the control observer [N, W] (None: no free-flight tick yet)."""
        self.force_compensations = 0
        """Detection instants at which the control observer was re-initialised (``zero`` / ``rebase``)."""

    @property
    def free_flight_bias_n(self) -> tuple[float, float, float] | None:
        """The control observer's estimate before the contact [N, W]: a first-order average (time constant
        ``rebase_average_s``) of f^_c over the valid, steered, nominal ticks on which the haptic gripper is
        open (below ``rebase_grip_open_fraction`` of its travel): teleopd's own signals say nothing is held,
        so nothing is pulled on. Frozen otherwise (grasping, pulling, recovering, not steering, stale
        haptic reading). None before the first such tick. **Decision:** the gripper, not the force, gates
        it: a gate on ||f^ - bias|| would absorb a slow pull and freeze for good after a real bias change.
        A contact without a grasp (pushing on a surface) is not excluded."""
        return self._bias_n

    def _update_bias(self, grip_rad: float, dt_s: float) -> None:
        p = self.params
        am = p.arm_map
        span = am.haptic_gripper_closed_rad - am.haptic_gripper_open_rad
        if not math.isfinite(grip_rad) or (grip_rad - am.haptic_gripper_open_rad) / span >= (
            p.rebase_grip_open_fraction
        ):
            return
        f = self._f_c_t
        b = self._bias_n
        if b is None:
            self._bias_n = f
            return
        a = dt_s / (p.rebase_average_s + dt_s)
        self._bias_n = (b[0] + a * (f[0] - b[0]), b[1] + a * (f[1] - b[1]), b[2] + a * (f[2] - b[2]))

    def _compensate_at_detection(self, v_l: list[float]) -> None:
        """t_e: re-initialise the control observer as ``force_compensation`` says (``keep``: nothing)."""
        mode = self.params.force_compensation
        if mode == "keep":
            return
        f: tuple[float, float, float] = (0.0, 0.0, 0.0)
        if mode == "rebase" and self._bias_n is not None:
            f = self._bias_n
        self._obs_c = _observer_reinit(v_l, f, self.params.observer_control)
        self._f_c_t = f
        self._f_c = np.array(f)
        self.force_compensations += 1

    @property
    def phase_state(self) -> PhaseState:
        return self._phase

    def set_applied_thrust(self, thrust_n: float) -> None:
        """The thrust [N] being applied until the next tick (replay: the recorded command of the previous
        tick). A live core sets it itself from its own setpoint; a non-finite value is ignored."""
        if math.isfinite(thrust_n):
            self._thrust_n = float(thrust_n)

    @property
    def takeover_velocity_m_s(self) -> FloatArray:
        """The take-over velocity still carried by the nominal reference [m/s, W] (class docstring)."""
        return np.array(self._carry)

    def _brake_carry(self, dt_s: float) -> tuple[float, float, float]:
        """The carried take-over velocity for this tick, then reduced in norm by the braking deceleration
        over ``dt_s`` (direction kept) for the next one."""
        carry = self._carry
        c0, c1, c2 = carry
        speed = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
        if speed == 0.0:
            return carry
        left = speed - self.params.takeover_brake_accel_m_s2 * dt_s
        if left > 0.0:
            k = left / speed
            self._carry = (c0 * k, c1 * k, c2 * k)
        else:
            self._carry = (0.0, 0.0, 0.0)
        return carry

    def follow_vehicle(self, p_m: FloatArray, yaw_rad: float) -> None:
        """Put the nominal reference p_c,d and yaw_d on the vehicle (measured position [m, W], yaw [rad]),
        ending a recovery in progress (:func:`teleopd.phase.phase_follow_vehicle`); a non-finite input
        changes nothing. :meth:`step` does this itself on every valid tick that is not steered."""
        if not math.isfinite(yaw_rad):
            return
        followed = phase_follow_vehicle(self._phase, p_m)
        if followed is not self._phase:
            self._phase = followed
            self._yaw_d = float(yaw_rad)

    def restart_estimate(self, p_m: FloatArray, yaw_rad: float) -> None:
        """The state estimate was re-initialised (mocap re-acquired after a sustained jump, a gap or a
        stall): what the observers integrated no longer continues, so they re-initialise at the next valid
        tick (the detector's quiet time restarts), and the nominal reference and yaw are put on the vehicle
        (``p_m`` [m, W], ``yaw_rad``) as when not steering, so the resumed setpoints fly from where the
        vehicle is (a recovery in progress ends: its p_e was measured on the old estimate)."""
        self._gap_s = math.inf
        self._phase = phase_disarm(self._phase)
        self._carry = (0.0, 0.0, 0.0)
        self.follow_vehicle(p_m, yaw_rad)

    def restart_detection(self) -> None:
        """The detection observer's velocity was false (the accelerometer-aided one disagreed with the
        positions and restarted): at the next valid tick the detection observer re-initialises at the
        velocity it is then given, keeping its estimate, the detector restarts from it and is disarmed
        until its quiet time has passed; the control observer, the reference and a recovery in progress
        are untouched."""
        self._detection_restart = True

    def set_mode(self, mode: Mode) -> None:
        """Switch baseline/proposed from the next tick on (the operator's ``set_mode``). A recovery in
        progress runs to its end; the mode decides what the next detection does."""
        self.params = dataclasses.replace(
            self.params, phase=dataclasses.replace(self.params.phase, mode=mode)
        )

    def _observe(
        self,
        v_l: list[float],
        v_d_l: list[float],
        thrust_n: float,
        roll: float,
        pitch: float,
        yaw: float,
        dt_s: float,
    ) -> bool:
        """Step both observers (10) on the thrust ``thrust_n`` [N] applied with the measured attitude (the
        control observer on the velocity ``v_l``, the detection observer on ``v_d_l``), bridging a short
        gap or re-initialising after a long one. Returns True when they re-initialised."""
        p = self.params
        gap, self._gap_s = self._gap_s, 0.0
        if gap > p.observer_gap_reinit_after_s:
            self._reinit_observers(v_l, v_d_l)
            self.observer_reinits += 1
            return True
        if gap > 0.0:  # bridge: the next step integrates over the whole gap (force_observer_step)
            self._obs_c = (*self._obs_c[:3], gap)
            self._obs_d = (*self._obs_d[:3], gap)
        u_c = applied_thrust_vector_floats(thrust_n, roll, pitch, yaw)
        self._obs_c, f_c = _observer_step(self._obs_c, v_l, u_c, p.observer_control, dt_s)
        self._obs_d, f_d = _observer_step(self._obs_d, v_d_l, u_c, p.observer_detection, dt_s)
        self._f_c_t, self._f_d_t = f_c, f_d
        self._f_c, self._f_d = np.array(f_c), np.array(f_d)
        return False

    def _reinit_observers(self, v_l: list[float], v_d_l: list[float]) -> None:
        """Both observers restart at their velocities (``v_l``, ``v_d_l``) keeping their estimates; the
        detector restarts from the detection estimate with a zero rate and is disarmed until its quiet
        time has passed."""
        self._obs_c = _observer_reinit(v_l, self._f_c_t, self.params.observer_control)
        self._gap_s = 0.0
        self._reinit_detection(v_d_l)

    def _reinit_detection(self, v_d_l: list[float]) -> None:
        """The detection observer restarts at the velocity ``v_d_l`` keeping its estimate; the detector
        restarts from that estimate with a zero rate and is disarmed until its quiet time has passed."""
        self._obs_d = _observer_reinit(v_d_l, self._f_d_t, self.params.observer_detection)
        self._detector.reset(self._f_d)
        self._phase = phase_disarm(self._phase)

    def step(self, x: ControlInputs, dt_s: float) -> ControlOutputs:
        """One tick; never raises on bad input values (they make the tick invalid instead)."""
        p = self.params
        last, self._last_t_s = self._last_t_s, x.t_s
        missed = x.t_s - last - dt_s if last is not None else 0.0
        if missed > 0.5 * dt_s:
            # Ticks that never ran (a stalled or overrun loop): their time is a gap like invalid ticks'.
            self._gap_s += missed
        valid = False
        if x.state_valid and x.attitude_valid:
            p_l = float_list(x.p_m)
            v_l = float_list(x.v_m_s)
            e_l = float_list(x.euler_rad)
            valid = _finite_lists(p_l, v_l, e_l)
            v_d_l = v_l
            if x.v_detect_m_s is not None:
                v_d = float_list(x.v_detect_m_s)
                if _finite_lists(v_d):
                    v_d_l = v_d
        if valid and self._detection_restart:
            self._detection_restart = False
            self.detection_restarts += 1
            self._reinit_detection(v_d_l)
        steering = x.steering
        took_over = steering and not self._steering and valid
        if valid:
            self._steering = steering  # a take-over is only taken on a valid tick
        if valid:
            roll, pitch, yaw = e_l
            flown = x.thrust_flown_normalized
            flown_n = thrust_from_normalized(flown, p.thrust_model) if math.isfinite(flown) else None
            if not steering:
                self.follow_vehicle(x.p_m, yaw)
            if took_over:
                # The take-over: the period that ends now was flown by the autopilot (its thrust when it
                # reports one); then restart the observers and the detector on what the vehicle does.
                thrust_n = flown_n if flown_n is not None else self._thrust_n
                self._observe(v_l, v_d_l, thrust_n, roll, pitch, yaw, dt_s)
                self._reinit_observers(v_l, v_d_l)
                self.takeovers += 1
                if math.isfinite(p.takeover_brake_accel_m_s2):
                    c0, c1, c2 = float_list(bounded_entry_velocity(x.v_m_s, p.phase.max_entry_speed_m_s))
                    self._carry = (c0, c1, c2)
                det = self._detector.update_floats(*self._f_d_t, dt_s)
            elif steering or flown_n is not None:
                # Steered: the thrust teleopd commanded. Not steered: the thrust the autopilot flies.
                applied_n = self._thrust_n if steering or flown_n is None else flown_n
                reinit = self._observe(v_l, v_d_l, applied_n, roll, pitch, yaw, dt_s)
                f_d = self._f_d_t
                det = self._detector.update_floats(f_d[0], f_d[1], f_d[2], dt_s)
                if reinit:
                    det = dataclasses.replace(det, above_threshold=False)
            else:
                # Not steered and no thrust reported: the observers hold (their estimates are kept).
                self._gap_s += dt_s
                det = self._detector.update_floats(math.nan, math.nan, math.nan, dt_s)
            if not steering:
                self._phase = phase_disarm(self._phase)
                self._carry = (0.0, 0.0, 0.0)
        else:
            yaw = self._yaw_d
            self._gap_s += dt_s
            det = self._detector.update_floats(math.nan, math.nan, math.nan, dt_s)
        # Operator velocity command (5), zero when the haptic reading is stale.
        # (teleop_velocity_body_floats itself returns zeros on a non-finite p_h_m.)
        if x.haptic_valid:
            vb0, vb1, vb2 = teleop_velocity_body_floats(float_list(x.p_h_m), p.teleop)
        else:
            vb0 = vb1 = vb2 = 0.0
        w0, w1, w2 = body_to_world_velocity_floats(vb0, vb1, vb2, yaw)
        if valid and steering and self._phase.phase is Phase.NOMINAL:
            c0, c1, c2 = self._brake_carry(dt_s)
            w0, w1, w2 = w0 + c0, w1 + c1, w2 + c2
        v_d_nom = np.array([w0, w1, w2])
        # Yaw command, rate limited.
        if steering and math.isfinite(x.yaw_cmd_rad):
            err = wrap_angle_rad(x.yaw_cmd_rad - self._yaw_d)
            step = p.yaw_rate_max_rad_s * dt_s
            err = -step if err < -step else err  # min(max(err, -step), step) without the builtins
            err = step if err > step else err
            self._yaw_d = wrap_angle_rad(self._yaw_d + err)
        self._phase, ph = phase_step(
            self._phase,
            PhaseInputs(
                x.t_s,
                x.p_m,
                x.v_m_s,
                v_d_nom,
                det.above_threshold and det.valid and steering,
                det.rate_norm_n_s,
                valid,
            ),
            p.phase,
            dt_s,
        )
        if valid and steering:
            if ph.entered_recovery:
                self._carry = (0.0, 0.0, 0.0)
                self._compensate_at_detection(v_l)
            elif ph.phase is Phase.NOMINAL:
                self._update_bias(x.haptic_gripper_rad if x.haptic_valid else math.nan, dt_s)
        # Position control (8), thrust and attitude (9), attitude rates (11).
        send = False
        clamped = False
        if valid:
            u0, u1, u2 = position_control_floats(
                p_l, v_l, float_list(ph.p_d_m), float_list(ph.v_d_m_s), self._f_c_t, p.position_control
            )
            thrust_d, roll_d, pitch_d, saturated, extracted = extract_thrust_attitude_floats(
                u0, u1, u2, roll, pitch, yaw, p.thrust
            )
            euler_d = np.array([roll_d, pitch_d, self._yaw_d])
            r0, r1, r2 = attitude_rate_command_floats(
                roll_d, pitch_d, self._yaw_d, roll, pitch, yaw, p.attitude
            )
            safe = safe_setpoint_floats(r0, r1, r2, thrust_d, p.safety) if extracted else None
            if not extracted:
                self.invalid_extractions += 1
            if safe is not None:
                r0, r1, r2, self._thrust_n, clamped = safe
                clamped = clamped or saturated
                send = True
            rates = np.array([r0, r1, r2])
            roll_a, pitch_a = roll, pitch
        else:
            euler_d = np.array([0.0, 0.0, self._yaw_d])
            rates = np.zeros(3)
            roll_a = pitch_a = 0.0
        thrust_norm = normalized_thrust(self._thrust_n, p.thrust_model)
        # Arm joints (6): level end-effector, gripper follows the haptic gripper; during a recovery the
        # gripper holds theta_g(t_e) (method.md item 14), so the hand cannot open it then.
        grip = x.haptic_gripper_rad if x.haptic_valid else math.nan
        if math.isfinite(grip):
            self._grip_last = grip
        if ph.phase is Phase.RECOVERY:
            if self._grip_latch is None:
                self._grip_latch = self._grip_last
            grip = self._grip_latch
        else:
            self._grip_latch = None
        a0, a1, a2 = arm_joint_targets_floats(roll_a, pitch_a, grip, p.arm_map)
        a0, a1, a2, arm_clamped = safe_arm_goal_floats(a0, a1, a2, self._arm_goal, p.safety)
        self._arm_goal = np.array([a0, a1, a2])
        # Force feedback in the yaw frame: R_z(yaw)^T f^_W.
        c, s = math.cos(yaw), math.sin(yaw)
        f0, f1, f2 = self._f_c_t
        f_b = np.array([c * f0 + s * f1, -s * f0 + c * f1, f2])
        return ControlOutputs(
            x.t_s,
            ph.phase,
            self._phase,
            ph.p_d_m,
            ph.v_d_m_s,
            self._yaw_d,
            self._thrust_n,
            thrust_norm,
            euler_d,
            rates,
            self._arm_goal,
            self._f_c,
            self._f_d,
            det,
            f_b,
            send,
            clamped or arm_clamped,
            took_over,
        )


# ----------------------------------------------------------------------------------------------
# Haptic side
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class HapticParams:
    admittance: AdmittanceParams
    gripper: GripperParams
    recovery: HapticRecoveryParams
    torque_observer: TorqueObserverParams
    axis_map: tuple[int, int, int]
    """Body axis i is driven by haptic axis axis_map[i] (the teleop map's, used backwards here)."""
    axis_sign: FloatArray
    safety: SafetyParams
    homing_tolerance_rad: float
    """Homing (a calibrated home pose away from the start pose) ends when every arm joint is within this
    of theta_H,0 [rad] (config ``haptic.homing_tolerance_rad``)."""


@fast_frozen_init
@dataclass(frozen=True)
class HapticInputs:
    """One haptic bus reading plus what the control loop last published.

    ``theta_rad``/``theta_dot_rad_s``/``tau_h_nm``: the 4 arm joints; ``gripper_*``: the lever;
    ``phase``/``phase_epoch``: the control loop's phase (a new epoch = a transition);
    ``f_feedback_body_n``: the force to render, in the UAM yaw frame.
    """

    t_s: float
    theta_rad: FloatArray
    theta_dot_rad_s: FloatArray
    tau_h_nm: FloatArray
    gripper_rad: float
    gripper_tau_nm: float
    valid: bool
    phase: Phase
    phase_epoch: int
    f_feedback_body_n: FloatArray
    feedback_valid: bool


@fast_frozen_init
@dataclass(frozen=True)
class HapticOutputs:
    t_s: float
    theta_d_rad: FloatArray
    gripper_d_rad: float
    p_h_m: FloatArray
    tau_ext_hat_nm: FloatArray
    valid: bool
    clamped: bool
    homing: bool = False
    """The device is being driven to its home pose theta_H,0 (see :class:`HapticCore`): ``p_h_m`` is its
    true displacement but must not command the UAM yet."""


class HapticCore:
    """One haptic tick at a time: observer (13), admittance (12)(14) or recovery (18), gripper (15).

    Gripper torque decision: the paper's tau_g in (15) must push theta_g,d the way the operator
    squeezes; the servo's measured torque opposes the operator's, so tau_g = -(servo torque)
    (quasi-static: the lever's inertia J_g times its acceleration is neglected).

    The tick calls the laws' plain-float forms (the same arithmetic as the array functions, which wrap
    them) on state kept as floats; a held step (a non-finite value) and non-diagonal gains go through
    the array functions themselves.

    Home pose: ``theta0_rad`` is theta_H,0, the pose p_H is measured from and recovery returns to.
    Without a calibration it is the pose at start-up (the paper's). With a calibrated home pose the
    device may start elsewhere (``start_rad``): then the core first *homes* it, driving the goals to
    theta_H,0 with the gripper held, its outputs marked ``homing`` (the
    caller must not command the UAM from that p_H), until every arm joint is within
    ``params.homing_tolerance_rad``; then nominal starts from where the device is, as after a
    recovery (item 15). A phase transition ends homing too (recovery drives to theta_H,0 itself).
    Homing law (not the paper's; decision): the recovery law (18) applied to the goal instead of the
    measured pose, theta_H,d' = -K_recovery (theta_H,d - theta_H,0): the goal glides to home at
    K_recovery's rates and stops there, so a device held still is pulled home (the servos' current
    limit bounds the pull) but never toward a goal wound up past home, as (18) on the measured pose
    would do while it cannot move.

    Anti-windup: when the safety filter clamps a goal (joint or gripper limit, goal rate limit), the law's
    state is wound back onto the clamped goal (:func:`teleopd.control.haptic.anti_windup_floats`: the state
    takes the goal, its rate at most the goal's in the clamped direction), in every phase and while
    homing; a goal the filter did not touch leaves the state as the law made it. Eq. (18) itself keeps
    each goal within ``recovery.max_lead_rad`` of the measured pose (a device held still is not wound up).

    Reading gaps: an invalid reading is skipped (the goals held). The torque observer (13) then takes, on
    the next valid tick, one step over the gap's real length (``t_s`` minus its last accepted sample's;
    the sum of the skipped ticks' ``dt_s`` when the stamps are not usable), which bridges a short gap and,
    past ``torque_observer.reinit_after_s``, re-initialises it (estimate from 0): see
    :mod:`teleopd.estimation.torque_observer`. The admittance and gripper laws take the tick's ``dt_s``.
    """

    def __init__(
        self,
        model: HapticArmModel,
        params: HapticParams,
        theta0_rad: FloatArray,
        theta_dot0_rad_s: FloatArray,
        gripper0_rad: float,
        start_rad: FloatArray | None = None,
    ) -> None:
        self.model = model
        self.params = params
        self.theta0_rad = np.array(theta0_rad, dtype=np.float64)
        self._theta0_l: list[float] = self.theta0_rad.tolist()
        self.gripper0_rad = float(gripper0_rad)
        self.tip0_m = model.tip_position(self.theta0_rad)
        self._tip0_x, self._tip0_y, self._tip0_z = float_list(self.tip0_m)
        start = self.theta0_rad if start_rad is None else np.array(start_rad, dtype=np.float64)
        if start.shape != (4,) or not np.all(np.isfinite(start)):
            raise ValueError(f"HapticCore start_rad: found {start_rad!r}, expected 4 finite joint angles")
        self.homing = bool(np.max(np.abs(start - self.theta0_rad)) > params.homing_tolerance_rad)
        """True while the device is driven to theta_H,0 (see the class docstring)."""
        self.homing_ended_by: str | None = None
        """Why homing ended: ``"home"`` (every joint within the tolerance) or ``"phase transition"``;
        None while homing or when there was none."""
        m0, _, _ = model.dynamics(start, np.asarray(theta_dot0_rad_s, dtype=np.float64))
        obs = torque_observer_init(m0, np.asarray(theta_dot0_rad_s, dtype=np.float64))
        # Eq. (13)'s state as floats: integral, momentum0, tau_hat, previous known rate (None at first).
        self._obs_integral: list[float] | tuple[float, ...] = obs.integral_nm_s.tolist()
        self._obs_momentum0: list[float] = obs.momentum0.tolist()
        self._obs_tau_hat: list[float] | tuple[float, ...] = obs.tau_hat_nm.tolist()
        self._obs_prev: list[float] | tuple[float, ...] | None = None
        # Gap bookkeeping for (13): the t_s of its last accepted sample, whether a tick was skipped since,
        # and the skipped ticks' dt_s summed (used when the stamps do not give the gap).
        self._obs_t_s: float | None = None
        self._obs_gap = False
        self._obs_gap_s = 0.0
        # Eq. (12)/(18)'s state: theta_H,d and its rate; Eq. (15)'s: theta_g,d and its rate. They start
        # at the start pose, so no goal jumps (homing then glides them home at K_recovery's rates).
        self._adm_d: list[float] | tuple[float, ...] = start.tolist()
        self._adm_w: list[float] | tuple[float, ...] = [0.0, 0.0, 0.0, 0.0]
        self._grip: tuple[float, float] = (self.gripper0_rad, 0.0)
        self._epoch = 0
        self._phase = Phase.NOMINAL
        self._goal = start.copy()
        self._goal_l: list[float] | tuple[float, ...] = start.tolist()
        self._grip_goal = self.gripper0_rad
        self._tau_hat = np.zeros(4)
        self._p_h = np.zeros(3)
        self._axis_sign = float_list(params.axis_sign)

    def restart_goals(self, theta_rad: FloatArray, theta_dot_rad_s: FloatArray, gripper_rad: float) -> None:
        """The bus restarted its goal stream from the present position (a servo's Bus Watchdog tripped on a
        stall and was re-armed, or torque came back on): the laws' goals restart from this reading's joints
        ``theta_rad`` [rad] and lever ``gripper_rad`` [rad] with zero rates, as at start-up, and the torque
        observer (13) restarts at this pose and rate (``theta_dot_rad_s`` [rad/s]; a stall breaks its
        momentum integral), so nothing lurches toward a goal computed before the stall. The home pose,
        the phase and homing are kept. Non-finite values are refused (ValueError). Not per tick."""
        th = np.array(theta_rad, dtype=np.float64)
        td = np.array(theta_dot_rad_s, dtype=np.float64)
        if th.shape != (4,) or td.shape != (4,) or not (np.all(np.isfinite(th)) and np.all(np.isfinite(td))):
            raise ValueError(
                f"restart_goals: found {theta_rad!r}, {theta_dot_rad_s!r}; expected 4 finite joints"
            )
        if not math.isfinite(gripper_rad):
            raise ValueError(f"restart_goals: gripper_rad {gripper_rad!r} must be finite")
        m0, _, _ = self.model.dynamics(th, td)
        obs = torque_observer_init(m0, td)
        self._obs_integral = obs.integral_nm_s.tolist()
        self._obs_momentum0 = obs.momentum0.tolist()
        self._obs_tau_hat = obs.tau_hat_nm.tolist()
        self._obs_prev = None
        self._obs_t_s, self._obs_gap, self._obs_gap_s = None, False, 0.0
        self._tau_hat = np.zeros(4)
        self._adm_d, self._adm_w = th.tolist(), [0.0, 0.0, 0.0, 0.0]
        self._grip = (float(gripper_rad), 0.0)
        self._goal, self._goal_l = th.copy(), th.tolist()
        self._grip_goal = float(gripper_rad)

    def _body_to_haptic(self, f_body: list[float]) -> list[float]:
        """Map a body-frame vector onto the haptic base axes (the inverse of the teleop axis map), with this
        core's axis map and signs (the signs converted once)."""
        out = [0.0, 0.0, 0.0]
        f0, f1, f2 = f_body
        s0, s1, s2 = self._axis_sign
        i0, i1, i2 = self.params.axis_map
        out[i0], out[i1], out[i2] = s0 * f0, s1 * f1, s2 * f2
        return out

    def step(self, x: HapticInputs, dt_s: float) -> HapticOutputs:
        p = self.params
        valid = False
        if x.valid:
            th = float_list(x.theta_rad)
            td = float_list(x.theta_dot_rad_s)
            tau = float_list(x.tau_h_nm)
            valid = _finite_lists(th, td, tau) and math.isfinite(x.gripper_rad)
        if not valid:
            # Hold the last goals: the servos keep the device where it is. The observer misses this sample.
            self._obs_gap = True
            self._obs_gap_s += dt_s
            return HapticOutputs(
                x.t_s, self._goal, self._grip_goal, self._p_h, self._tau_hat, False, False, self.homing
            )
        if x.phase_epoch != self._epoch:
            self._on_transition(x)
        mass, cor, grav, tip, jac = self.model.tick_terms(x.theta_rad, x.theta_dot_rad_s)
        obs_dt_s = self._observer_gap_s(x.t_s, dt_s) if self._obs_gap else dt_s
        obs = torque_observer_step_floats(
            self._obs_integral,
            self._obs_momentum0,
            self._obs_tau_hat,
            self._obs_prev,
            mass,
            cor,
            grav,
            td,
            tau,
            p.torque_observer,
            obs_dt_s,
        )
        if obs is not None:
            self._obs_tau_hat, self._obs_integral, self._obs_prev = obs[0:4], obs[4:8], obs[8:12]
            self._tau_hat = np.array(self._obs_tau_hat)
            self._obs_t_s, self._obs_gap, self._obs_gap_s = x.t_s, False, 0.0
        else:  # held: the state and its estimate stay, and this sample counts as part of a gap
            self._obs_gap = True
            self._obs_gap_s += dt_s
        t0, t1, t2 = tip  # p_H = tip - tip0 in plain floats (cheaper than a ufunc on a 3-vector)
        self._p_h = np.array((t0 - self._tip0_x, t1 - self._tip0_y, t2 - self._tip0_z))
        timed = 0.0 <= dt_s < math.inf
        homing = self.homing
        tol = p.homing_tolerance_rad
        if homing and max(abs(a - b) for a, b in zip(th, self._theta0_l, strict=True)) <= tol:
            # Home: nominal starts from where the device is, as after a recovery (item 15).
            self.homing = homing = False
            self.homing_ended_by = "home"
            self._adm_d = list(th)
            self._adm_w = [0.0, 0.0, 0.0, 0.0]
        if homing or self._phase is Phase.RECOVERY:
            # Recovery: eq. (18) on the measured pose, as the paper. Homing: the same law on the goal itself
            # (theta_H,d -> theta_H,0 at K_recovery's rates), so a device a hand holds still does not wind
            # its goal up past home (and swing there when let go).
            driven_l = self._adm_d if homing else th
            adm = None
            if p.recovery._diagonal and timed:
                adm = haptic_recovery_step_diagonal_floats(
                    self._adm_d, driven_l, self._theta0_l, p.recovery, dt_s
                )
            if adm is None:
                driven = np.array(driven_l, dtype=np.float64) if homing else x.theta_rad
                st = haptic_recovery_step(self._admittance_state(), driven, self.theta0_rad, p.recovery, dt_s)
                self._adm_d, self._adm_w = st.theta_d_rad.tolist(), st.theta_d_dot_rad_s.tolist()
            else:
                self._adm_d, self._adm_w = adm[0:4], adm[4:8]
        else:
            f_l = float_list(x.f_feedback_body_n)
            if x.feedback_valid and (math.isfinite(sum(f_l)) or all(map(math.isfinite, f_l))):
                f_h = self._body_to_haptic(f_l)
            else:
                f_h = [0.0, 0.0, 0.0]
            adm = None
            if p.admittance._diagonal and timed:
                adm = admittance_step_diagonal_floats(
                    self._adm_d,
                    self._adm_w,
                    th,
                    self._theta0_l,
                    self._obs_tau_hat,
                    jac,
                    f_h,
                    p.admittance,
                    dt_s,
                )
            if adm is None:
                st = admittance_step(
                    self._admittance_state(),
                    x.theta_rad,
                    self.theta0_rad,
                    self._tau_hat,
                    np.array(jac),
                    np.array(f_h),
                    p.admittance,
                    dt_s,
                )
                self._adm_d, self._adm_w = st.theta_d_rad.tolist(), st.theta_d_dot_rad_s.tolist()
            else:
                self._adm_d, self._adm_w = adm[0:4], adm[4:8]
            tau_g = -x.gripper_tau_nm if math.isfinite(x.gripper_tau_nm) else 0.0
            self._grip = gripper_step_floats(
                self._grip[0], self._grip[1], x.gripper_rad, self.gripper0_rad, tau_g, p.gripper, dt_s
            )
        last_l, last_grip = self._goal_l, self._grip_goal
        g0, g1, g2, g3, grip_goal, clamped = safe_haptic_goal_floats(
            self._adm_d, self._grip[0], last_l, last_grip, p.safety, dt_s
        )
        if clamped:
            # Anti-windup: the laws' states follow the clamped goals (an untouched goal equals its state).
            d0, d1, d2, d3 = self._adm_d
            w0, w1, w2, w3 = self._adm_w
            l0, l1, l2, l3 = last_l
            d0, w0 = anti_windup_floats(d0, w0, g0, l0, dt_s)
            d1, w1 = anti_windup_floats(d1, w1, g1, l1, dt_s)
            d2, w2 = anti_windup_floats(d2, w2, g2, l2, dt_s)
            d3, w3 = anti_windup_floats(d3, w3, g3, l3, dt_s)
            self._adm_d, self._adm_w = (d0, d1, d2, d3), (w0, w1, w2, w3)
            self._grip = anti_windup_floats(self._grip[0], self._grip[1], grip_goal, last_grip, dt_s)
        self._goal_l = (g0, g1, g2, g3)
        self._goal = goal = np.array(self._goal_l)
        self._grip_goal = grip_goal
        return HapticOutputs(x.t_s, goal, grip_goal, self._p_h, self._tau_hat, True, clamped, homing)

    def _observer_gap_s(self, t_s: float, dt_s: float) -> float:
        """The time since the observer's last accepted sample [s], for the step after skipped ticks: from
        the stamps, or the skipped ticks' dt_s plus this one's when the stamps do not give one."""
        last = self._obs_t_s
        gap = t_s - last if last is not None else math.nan
        return gap if 0.0 <= gap < math.inf else self._obs_gap_s + dt_s

    def _admittance_state(self) -> AdmittanceState:
        """The admittance state as the array laws take it (for their rare paths)."""
        return AdmittanceState(
            np.array(self._adm_d, dtype=np.float64), np.array(self._adm_w, dtype=np.float64)
        )

    @property
    def admittance_state(self) -> AdmittanceState:
        """The state of (12)/(18) (or of homing) after the last tick: theta_H,d [rad] and its rate [rad/s]."""
        return self._admittance_state()

    @property
    def gripper_state(self) -> GripperState:
        """The state of (15) after the last tick: theta_g,d [rad] and its rate [rad/s]."""
        return GripperState(self._grip[0], self._grip[1])

    def _on_transition(self, x: HapticInputs) -> None:
        self._epoch = x.phase_epoch
        self._phase = x.phase
        if self.homing:
            self.homing = False
            self.homing_ended_by = "phase transition"
        if x.phase is Phase.RECOVERY:
            # Hold the gripper at theta_g(t_e) so the UAM keeps holding the object (item 14).
            self._grip = (float(x.gripper_rad), 0.0)
        else:
            # Back to nominal: theta_H,d = theta_H so nothing jumps (item 15).
            self._adm_d = np.array(x.theta_rad, dtype=np.float64).tolist()
            self._adm_w = [0.0, 0.0, 0.0, 0.0]
            self._grip = (self._grip[0], 0.0)
