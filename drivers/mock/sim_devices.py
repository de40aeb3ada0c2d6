"""In-process devices over the simulated world (``driver: sim``): fast, and exact in virtual time.

Each device advances the world to the daemon clock's ``now()`` before it reads or writes, so the
world is always integrated exactly to the instant a reading is taken. The autopilot is the PX4
emulator's pure PX4 model (``drivers.emulators.px4_commander`` / ``px4_vehicle``) without the wire.
What they do not model: bus timing and packet faults (see drivers/emulators for wire-level devices).

Faults to rehearse (``sim.faults``, drivers/sim/faults.py) are applied here, at the device edge, from
``world.params.faults``; the world itself never sees them (its physics and noise streams run as in
the undisturbed run): ``mocap_*`` by :class:`SimMocap`, ``servo_silent`` by the two buses,
``autopilot_link_loss`` by :class:`SimAutopilot`; ``stall`` by the daemon's virtual clock
(``VirtualClock.add_stall``, set by teleopd.wiring.build_devices).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from drivers.emulators.px4_commander import (
    ACCEPTED,
    FORCE_MAGIC,
    PARAM_SPECS,
    UNSUPPORTED,
    Commander,
    ParamStore,
    StatusText,
)
from drivers.emulators.px4_commander import CommandOutcome as Px4CommandOutcome
from drivers.emulators.px4_protocol import (
    LAND,
    LOITER,
    OFFBOARD,
    POSCTL,
    TAKEOFF,
    TERMINATION,
    Vec3,
    mode_named,
)
from drivers.emulators.px4_vehicle import FlightController, WorldPlant
from drivers.sim.faults import MocapFaults, MocapFrame, imu_offset_m_s2, of_kind, silent_servo_ids
from drivers.sim.motors import MotorModel
from teleopd.messages import (
    AUTOPILOT_COMMANDS,
    AttitudeReading,
    AttitudeSetpoint,
    AutopilotStatus,
    CommandOutcome,
    CommandResult,
    DeviceHealth,
    HealthState,
    LandedState,
    MocapPose,
    ServoReading,
)
from teleopd.ports import Clock
from teleopd.types import FloatArray, float_list

_OK = DeviceHealth(HealthState.OK)
_CLOSED = DeviceHealth(HealthState.LOST, "closed")
"""Shared health records (frozen): the health of a device is asked for at the control rate."""


class _SimDevice:
    def __init__(self, name: str, world: Any, clock: Clock) -> None:
        self.name = name
        self._world = world
        self._clock = clock
        self._open = False

    def _sync(self) -> None:
        now = self._clock.now()
        catch_up = self._world.catch_up_autopilot
        if catch_up is not None:
            catch_up(now)
        self._world.advance_to(now)

    async def open(self) -> None:
        self._open = True

    def health(self) -> DeviceHealth:
        return _OK if self._open else _CLOSED

    async def close(self) -> None:
        self._open = False


class _SimServoBus(_SimDevice):
    """A simulated servo bus with the ``servo_silent`` faults of the schedule for it.

    ``servo_ids``: the bus's servo ids in joint order (``devices.<bus>.ids``; default 1..n). While a
    servo is silent the bus behaves as a sync read with a servo missing does on the wire: the whole
    reading is invalid (the last good values and stamp, so its age grows), silent servos keep their
    previous goal, and a torque change reaches none (the world's torque switch is all-or-nothing).
    """

    home_rad: tuple[float, ...] | None = None
    goal_restarts = 0
    """The simulated servos never stop on their own (no Bus Watchdog modelled in-process)."""

    def __init__(self, name: str, world: Any, clock: Clock, n_joints: int, servo_ids: Any = None) -> None:
        super().__init__(name, world, clock)
        ids = list(range(1, n_joints + 1)) if servo_ids is None else [int(i) for i in servo_ids]
        if len(ids) != n_joints:
            raise ValueError(f"{name}: found {len(ids)} servo ids {ids}, expected {n_joints}")
        self.servo_ids = ids
        self._silences = tuple(f for f in of_kind(world.params.faults, "servo_silent") if f.bus == name)
        self._last_good: ServoReading | None = None
        self._last_goal: FloatArray | None = None

    def _silent_mask(self) -> FloatArray | None:
        """Per joint: True when silent now; None when no servo of this bus is silent (the usual case)."""
        if not self._silences:
            return None
        silent = silent_servo_ids(self._silences, self.name, self.servo_ids, self._clock.now())
        if not silent:
            return None
        return np.array([sid in silent for sid in self.servo_ids])

    def _reading(self, state: tuple[FloatArray, FloatArray, FloatArray]) -> ServoReading:
        pos, vel, eff = state
        if self._silences and self._silent_mask() is not None:
            last = self._last_good
            if last is None:  # silent from the start: nothing good yet
                nan = np.full(len(self.servo_ids), math.nan)
                return ServoReading(self._clock.now(), nan, nan.copy(), nan.copy(), False)
            return ServoReading(last.stamp_s, last.position_rad, last.velocity_rad_s, last.effort_nm, False)
        reading = ServoReading(self._clock.now(), pos, vel, eff, True)
        if self._silences:
            self._last_good = reading
        return reading

    def _goals(self, goal_rad: FloatArray) -> FloatArray:
        """The goals the servos take: the silent ones keep their previous goal (none yet: the new one
        is ignored for them, the current position held)."""
        if not self._silences:
            return goal_rad
        mask = self._silent_mask()
        goal = np.array(goal_rad, dtype=np.float64)
        if mask is not None:
            if self._last_goal is None:
                held = self._state()[0]
                self._last_goal = np.array(held, dtype=np.float64)
            goal = np.where(mask, self._last_goal, goal)
        self._last_goal = goal
        return goal

    def _state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(position, velocity, effort) of the joints now, new arrays (the world's)."""
        raise NotImplementedError

    async def read(self) -> ServoReading:
        self._sync()
        return self._reading(self._state())


class SimHapticBus(_SimServoBus):
    """The haptic arm's 5 servos (j1..j4, gripper) on the simulated world (home: the start-up pose)."""

    def __init__(self, world: Any, clock: Clock, servo_ids: Any = None) -> None:
        super().__init__("haptic_bus", world, clock, 5, servo_ids)

    def _state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        state: tuple[FloatArray, FloatArray, FloatArray] = self._world.haptic_state()
        return state

    async def write_goals(self, goal_rad: FloatArray) -> None:
        self._sync()
        goal = self._goals(goal_rad)
        self._world.command_haptic(goal[:4], float(goal[4]))  # the world copies the values

    async def set_torque(self, enabled: bool) -> None:
        self._sync()
        if self._silent_mask() is None:
            self._world.set_haptic_torque(enabled)

    async def close(self) -> None:
        if self._open:
            # Stop state of the haptic bus: torque off, so the person is free.
            self._world.set_haptic_torque(False)
        await super().close()


class SimArmBus(_SimServoBus):
    """The UAM arm's 3 servos (2 joints + gripper) on the simulated world."""

    def __init__(self, world: Any, clock: Clock, servo_ids: Any = None) -> None:
        super().__init__("arm_bus", world, clock, 3, servo_ids)

    def _state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        state: tuple[FloatArray, FloatArray, FloatArray] = self._world.uam_arm_state()
        return state

    async def write_goals(self, goal_rad: FloatArray) -> None:
        self._sync()
        self._world.command_uam_arm(self._goals(goal_rad))  # the world copies the values

    async def set_torque(self, enabled: bool) -> None:
        """The simulated arm always holds its goal (its stop state)."""


class SimAutopilot(_SimDevice):
    """A PX4 on the simulated world: the emulator's pure PX4 model (``drivers.emulators``: the
    commander's arming, modes, takeoff, offboard-loss failsafe and auto-disarm; the flight
    controller's position hold, takeoff and landing), flying the world's UAM through a WorldPlant.

    One PX4 model for the project, so a fault means the same here as on the wire. It starts as
    ``sim.autopilot.start`` says: ``ground`` (landed, disarmed in POSCTL) or ``air_offboard`` (in
    flight, armed in OFFBOARD, the failsafe armed at the first setpoint; until then the world keeps its
    start hover). COM_OF_LOSS_T is ``sim.autopilot.offboard_loss_timeout_s``, MIS_TAKEOFF_ALT
    ``sim.autopilot.takeoff_altitude_m``; the safety pilot's script ``sim.autopilot.pilot`` flips the RC
    mode switch (a new intended mode: POSCTL takes control back from OFFBOARD) and holds the sticks
    (POSCTL flies them as a velocity). With a pilot the RC counts as present for the failsafe (PX4 then
    falls back to Position on an offboard loss; without one it lands: COM_OBL_RC_ACT 0 -> NAV_RCL_ACT
    Return -> no global position -> Land).

    Timing: the commander and the flight controller run on a fixed 250 Hz grid of the daemon clock
    (as the PX4 emulator's control step), caught up whenever the device is used; OFFBOARD body-rate
    setpoints are flown on arrival (``thrust_n``, as before). :meth:`command` answers as the
    commander does (MAV_RESULT -> CommandOutcome, the STATUSTEXTs as the reason); :meth:`status`
    gives ``landed_state`` and ``offboard_under_control`` (armed in OFFBOARD with a live stream);
    ``latest_attitude().thrust_normalized`` is the thrust the vehicle is commanded, as the normalised
    thrust the vehicle's motors make it at (``drivers.sim.motors``, ``sim.motors``: the mapping the PX4
    emulator flies setpoints with); ``hover_thrust_normalized`` is only PX4's MPC_THR_HOVER parameter.
    The world's person starts (``note_controller_up``) at the first control step flown in OFFBOARD
    under setpoints. Not modelled: the estimator (attitude and position are the
    world's), RC loss, stick override out of OFFBOARD (COM_RC_OVERRIDE), geofence, battery.
    """

    CONTROL_PERIOD_S = 1.0 / 250.0
    """The commander + flight-controller step (the PX4 emulator's CONTROL_RATE_HZ)."""

    LINK_TIMEOUT_S = 2.0
    """During an ``autopilot_link_loss`` the link reads as lost (``connected`` False, health LOST) after
    this long without traffic [s]: the MAVLink driver's default ``heartbeat_timeout_s``."""

    def __init__(
        self,
        world: Any,
        clock: Clock,
        nominal_mass_kg: float,
        hover_thrust_normalized: float = 0.5,
    ) -> None:
        super().__init__("autopilot", world, clock)
        ap = world.params.autopilot
        in_air = ap.start == "air_offboard"
        self._motors = MotorModel.from_params(world.params.motors)
        self._pilot = tuple(ap.pilot)
        self.params = ParamStore(
            PARAM_SPECS,
            {
                "COM_OF_LOSS_T": ap.offboard_loss_timeout_s,
                "MIS_TAKEOFF_ALT": ap.takeoff_altitude_m,
                "MPC_THR_HOVER": hover_thrust_normalized,
                "COM_RC_IN_MODE": 0 if self._pilot else 4,
            },
        )
        """PX4's parameters as this autopilot uses them (names and meanings: px4_commander.PARAM_SPECS)."""
        self._commander = Commander(
            self.params,
            start_mode=OFFBOARD if in_air else POSCTL,
            start_armed=in_air,
            rc_available=bool(self._pilot),
        )
        self._plant = WorldPlant(world)
        self._controller = FlightController(nominal_mass_kg)
        self._next_step_s: float | None = None
        self._pilot_next = 0
        self._setpoint: tuple[FloatArray, float] | None = None
        self._flying_offboard = False
        self._controller_up_noted = False
        self._hold_active = False
        self._last_mode = self._commander.mode
        self._last_armed = self._commander.armed
        self.statustexts: deque[StatusText] = deque(maxlen=100)
        """The last STATUSTEXTs PX4 would have sent, oldest first (for tests and the curious)."""
        self._link_losses = of_kind(world.params.faults, "autopilot_link_loss")
        self._imu_offsets = of_kind(world.params.faults, "imu_offset")
        self._last_attitude: AttitudeReading | None = None
        self._last_status: AutopilotStatus | None = None
        self.setpoints_lost = 0
        """Setpoints dropped by an ``autopilot_link_loss`` fault."""
        stalls = of_kind(world.params.faults, "stall")
        self._stall_from_s = stalls[0].at_s if stalls else math.inf
        if stalls:
            # The world runs on through a stall of the daemon, and PX4 with it: from the first stall on,
            # whichever device advances the world first at resume brings PX4's 250 Hz steps along
            # (else the world would fly the held setpoint through the window before PX4's failsafe runs).
            world.catch_up_autopilot = self._catch_up

    def _catch_up(self, now: float) -> None:
        """PX4's steps up to ``now`` [s], once the first stall has begun (before: nothing, so a run is
        the undisturbed run's until then)."""
        if now >= self._stall_from_s:
            self._sync()

    def _lost_for_s(self, now: float) -> float | None:
        """How long [s] an ``autopilot_link_loss`` has cut the link at ``now``; None: the link is up."""
        for f in self._link_losses:
            if f.at_s <= now < f.end_s:
                return now - f.at_s
        return None

    # ---- the fixed-rate PX4 step ------------------------------------------------------------------

    def _sync(self) -> None:
        now = self._clock.now()
        if self._next_step_s is None:
            self._next_step_s = now
        period = self.CONTROL_PERIOD_S
        while self._next_step_s <= now + 1e-12:
            t = self._next_step_s
            self._world.advance_to(t)
            self._step(t)
            self._next_step_s = t + period
        self._world.advance_to(now)

    def _step(self, t: float) -> None:
        """One commander + flight-controller step at ``t`` [s] (the PX4 emulator's ``_control_step``)."""
        commander = self._commander
        sample = self._plant.sample()
        stick = self._pilot_at(t)
        self.statustexts.extend(commander.update(t, sample.landed, sample.position_m[2]))
        mode, armed = commander.mode, commander.armed
        previous = self._last_mode
        changed = mode is not previous or armed != self._last_armed
        self._last_mode, self._last_armed = mode, armed
        offboard = armed and mode is OFFBOARD
        if offboard and not self._flying_offboard and self._setpoint is not None:
            self._world.command_uam(*self._setpoint)  # OFFBOARD flies the newest setpoint at once
        self._flying_offboard = offboard
        if not armed or mode is TERMINATION:
            self._hold_active = False
            self._plant.command((0.0, 0.0, 0.0), 0.0)
            return
        if offboard:
            self._hold_active = False
            if self._setpoint is not None and not self._controller_up_noted:
                self._controller_up_noted = True  # teleopd's OFFBOARD flight begins: the person starts
                self._world.note_controller_up(t)
            return  # body rates are flown on arrival; before the first one the start hover is kept
        if changed or not self._hold_active:
            after_takeoff = previous is TAKEOFF and mode is LOITER and self._hold_active
            self._controller.begin(sample, self._controller.target_m if after_takeoff else None)
            self._hold_active = True
        dt = self.CONTROL_PERIOD_S
        if mode is TAKEOFF:
            target = commander.takeoff_target_m
            rates, thrust = self._controller.takeoff(
                sample,
                dt,
                sample.position_m[2] if target is None else target,
                self.params.get_float("MPC_TKO_SPEED"),
            )
        elif mode is LAND:
            rates, thrust = self._controller.land(sample, dt)
        else:  # POSCTL (with the pilot's sticks), LOITER, and the manual failsafe targets
            rates, thrust = self._controller.hold(sample, dt, stick if mode is POSCTL else None)
        self._plant.command(rates, thrust)

    def _pilot_at(self, t: float) -> Vec3 | None:
        """Apply the pilot's mode flips due by ``t`` [s]; the stick velocity held at ``t`` (None: centred)."""
        pilot = self._pilot
        while self._pilot_next < len(pilot) and pilot[self._pilot_next].at_s <= t:
            action = pilot[self._pilot_next]
            if action.mode is not None:
                self._commander.force_mode(mode_named(action.mode))
            self._pilot_next += 1
        stick: Vec3 | None = None
        for action in pilot:
            if action.stick_velocity_m_s is not None and action.at_s <= t < action.at_s + action.for_s:
                stick = action.stick_velocity_m_s
        return stick

    # ---- the Autopilot port -----------------------------------------------------------------------

    def latest_attitude(self) -> AttitudeReading | None:
        """The vehicle's attitude now; during a link loss the last one heard (its stamp ages)."""
        self._sync()
        # Read even when lost, so the world's noise stays in step; new arrays: no copy needed.
        euler, rates = self._world.uam_attitude()
        thrust = self._motors.thrust_normalized(self._world.uam_thrust_command_n())
        imu = self._world.uam_specific_force()
        now = self._clock.now()
        if imu is not None and self._imu_offsets:
            offset = imu_offset_m_s2(self._imu_offsets, now)
            if offset is not None:
                imu = (imu[0] + offset[0], imu[1] + offset[1], imu[2] + offset[2])
        reading = AttitudeReading(now, euler, rates, thrust, imu)
        if self._link_losses:
            if self._lost_for_s(reading.stamp_s) is not None:
                return self._last_attitude
            self._last_attitude = reading
        return reading

    async def send_setpoint(self, setpoint: AttitudeSetpoint) -> None:
        self._sync()
        if self._link_losses and self._lost_for_s(self._clock.now()) is not None:
            self.setpoints_lost += 1
            return  # lost on the link: PX4 never hears it (its offboard-loss failsafe acts)
        rates = setpoint.body_rate_rad_s
        if not (math.isfinite(setpoint.thrust_n) and all(map(math.isfinite, float_list(rates)))):
            return  # PX4 rejects a non-finite setpoint; teleopd's safety filter never sends one
        commander = self._commander
        commander.proof_of_life(self._clock.now())
        self._setpoint = (np.array(rates, dtype=np.float64), float(setpoint.thrust_n))
        if commander.armed and commander.mode is OFFBOARD:
            self._world.command_uam(*self._setpoint)  # PX4 ignores offboard setpoints outside OFFBOARD

    def status(self) -> AutopilotStatus:
        self._sync()
        now = self._clock.now()
        if self._link_losses:
            lost_s = self._lost_for_s(now)
            if lost_s is not None:
                return self._status_while_lost(now, lost_s)
        c = self._commander
        status = AutopilotStatus(
            stamp_s=now,
            connected=self._open,
            armed=c.armed,
            mode=c.mode.name,
            heartbeat_age_s=0.0 if self._open else None,
            offboard_under_control=c.armed and c.mode is OFFBOARD and c.offboard_stream_alive(now),
            landed_state=_LANDED_STATES[c.landed_state(self._plant.sample().landed)],
        )
        if self._link_losses:
            self._last_status = status
        return status

    def _status_while_lost(self, now: float, lost_s: float) -> AutopilotStatus:
        """What the MAVLink driver reports while nothing arrives: the last values heard, the heartbeat
        age growing, not connected after LINK_TIMEOUT_S, landed state unknown then."""
        last = self._last_status
        connected = self._open and lost_s < self.LINK_TIMEOUT_S
        return AutopilotStatus(
            stamp_s=now,
            connected=connected,
            armed=last.armed if last is not None else False,
            mode=last.mode if last is not None else "",
            heartbeat_age_s=lost_s if last is not None else None,
            offboard_under_control=False,
            landed_state=last.landed_state if last is not None and connected else LandedState.UNKNOWN,
        )

    def send_mocap_pose(self, pose: MocapPose) -> None:
        """Not modelled: this autopilot's attitude is the world's truth (no estimator to feed)."""

    async def command(self, name: str) -> CommandResult:
        self._sync()
        if name not in AUTOPILOT_COMMANDS:
            return CommandResult(
                name, CommandOutcome.UNSUPPORTED, f"use one of {', '.join(AUTOPILOT_COMMANDS)}"
            )
        now = self._clock.now()
        if self._link_losses and self._lost_for_s(now) is not None:
            return CommandResult(name, CommandOutcome.DENIED, "no answer from the autopilot (link lost)")
        c = self._commander
        landed = self._plant.sample().landed
        if name == "arm":
            outcome = c.arm_disarm(1.0, 0.0, now, landed)
        elif name == "disarm":
            outcome = c.arm_disarm(0.0, 0.0, now, landed)
        elif name == "kill":
            outcome = c.arm_disarm(0.0, float(FORCE_MAGIC), now, landed)
        elif name == "takeoff":
            outcome = c.takeoff(math.nan, now)
        elif name == "offboard":
            outcome = c.set_mode(1.0, float(OFFBOARD.main), float(OFFBOARD.sub), now)
        elif name == "hold":
            outcome = c.set_mode(1.0, float(LOITER.main), float(LOITER.sub), now)
        else:  # land
            outcome = c.land(now)
        self.statustexts.extend(outcome.texts)
        if not c.armed:
            self._plant.command((0.0, 0.0, 0.0), 0.0)  # a disarm (or kill) stops the motors at once
        return _command_result(name, outcome)

    def health(self) -> DeviceHealth:
        c = self._commander
        if self._open and self._link_losses:
            lost_s = self._lost_for_s(self._clock.now())
            if lost_s is not None and lost_s >= self.LINK_TIMEOUT_S:
                return DeviceHealth(HealthState.LOST, f"no heartbeat from the autopilot for {lost_s:.1f} s")
        if self._open and c.in_failsafe:
            return DeviceHealth(
                HealthState.DEGRADED, f"offboard setpoints stopped: autopilot failsafe ({c.mode.label})"
            )
        return super().health()


_LANDED_STATES = {
    int(mav.MAV_LANDED_STATE_ON_GROUND): LandedState.ON_GROUND,
    int(mav.MAV_LANDED_STATE_IN_AIR): LandedState.IN_AIR,
    int(mav.MAV_LANDED_STATE_TAKEOFF): LandedState.TAKEOFF,
    int(mav.MAV_LANDED_STATE_LANDING): LandedState.LANDING,
}
"""MAV_LANDED_STATE -> teleopd's LandedState."""


def _command_result(name: str, outcome: Px4CommandOutcome) -> CommandResult:
    """The commander's answer as the MAVLink driver reports it: ACCEPTED, UNSUPPORTED, else DENIED
    (TEMPORARILY_REJECTED, DENIED, FAILED, or no ACK), with PX4's STATUSTEXTs as the reason."""
    detail = "; ".join(t.text for t in outcome.texts)
    if outcome.result == ACCEPTED:
        return CommandResult(name, CommandOutcome.ACCEPTED)
    if outcome.result == UNSUPPORTED:
        return CommandResult(name, CommandOutcome.UNSUPPORTED, detail)
    return CommandResult(name, CommandOutcome.DENIED, detail or "refused by the autopilot")


class SimMocap(_SimDevice):
    """Motion capture of the simulated UAM: poses delivered at their arrival times."""

    def __init__(self, world: Any, clock: Clock) -> None:
        super().__init__("mocap", world, clock)
        self._pending: deque[MocapPose] = deque()
        self._faults = MocapFaults(world.params.faults)
        self._rate_hz = float(world.params.mocap.rate_hz)

    async def wait_pose(self) -> MocapPose:
        faults = self._faults
        while not self._pending:
            self._sync()
            for s in self._world.pop_mocap_samples():
                if faults.enabled:
                    self._deliver_faulted(s)
                    continue
                self._pending.append(
                    MocapPose(
                        stamp_s=s.capture_t_s,
                        arrival_s=s.arrival_t_s,
                        position_m=np.array(s.position_m),
                        quaternion_wxyz=np.array(s.quaternion_wxyz),
                        tracking_valid=True,
                    )
                )
            if not self._pending:
                await self._clock.sleep_until(self._world.next_mocap_arrival_s(), priority=-1)
        return self._pending.popleft()

    def _deliver_faulted(self, s: Any) -> None:
        """Queue what the ``mocap_*`` faults make of the world's sample ``s`` (maybe nothing)."""
        p = s.position_m.tolist()
        q = s.quaternion_wxyz.tolist()
        index = round(s.capture_t_s * self._rate_hz)
        out = self._faults.apply(
            MocapFrame(index, s.capture_t_s, (p[0], p[1], p[2]), (q[0], q[1], q[2], q[3]))
        )
        if out is None:
            return
        self._pending.append(
            MocapPose(
                stamp_s=out.capture_s,
                arrival_s=s.arrival_t_s,
                position_m=np.array(out.position_m),
                quaternion_wxyz=np.array(out.quaternion_wxyz),
                tracking_valid=True,
            )
        )
