"""In-process devices over the simulated world (``driver: sim``): fast, and exact in virtual time.

Each device advances the world to the daemon clock's ``now()`` before it reads or writes, so the
world is always integrated exactly to the instant a reading is taken. What they do not model:
bus timing and packet faults (see drivers/emulators for wire-level devices).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

from drivers.mock.flight_state import HOLD, LAND, OFFBOARD, FlightState
from teleopd.messages import (
    AttitudeReading,
    AttitudeSetpoint,
    AutopilotStatus,
    CommandResult,
    DeviceHealth,
    HealthState,
    MocapPose,
    ServoReading,
)
from teleopd.ports import Clock
from teleopd.types import FloatArray, float_list

_OK = DeviceHealth(HealthState.OK)
_CLOSED = DeviceHealth(HealthState.LOST, "closed")
_FAILSAFE = DeviceHealth(HealthState.DEGRADED, "offboard setpoints stopped: autopilot failsafe (land)")
"""Shared health records (frozen): the health of a device is asked for at the control rate."""


class _SimDevice:
    def __init__(self, name: str, world: Any, clock: Clock) -> None:
        self.name = name
        self._world = world
        self._clock = clock
        self._open = False

    def _sync(self) -> None:
        self._world.advance_to(self._clock.now())

    async def open(self) -> None:
        self._open = True

    def health(self) -> DeviceHealth:
        return _OK if self._open else _CLOSED

    async def close(self) -> None:
        self._open = False


class SimHapticBus(_SimDevice):
    """The haptic arm's 5 servos (j1..j4, gripper) on the simulated world (home: the start-up pose)."""

    home_rad: tuple[float, ...] | None = None

    def __init__(self, world: Any, clock: Clock) -> None:
        super().__init__("haptic_bus", world, clock)

    async def read(self) -> ServoReading:
        self._sync()
        pos, vel, eff = self._world.haptic_state()  # new arrays: no copy needed
        return ServoReading(self._clock.now(), pos, vel, eff, True)

    async def write_goals(self, goal_rad: FloatArray) -> None:
        self._sync()
        self._world.command_haptic(goal_rad[:4], float(goal_rad[4]))  # the world copies the values

    async def set_torque(self, enabled: bool) -> None:
        self._sync()
        self._world.set_haptic_torque(enabled)

    async def close(self) -> None:
        if self._open:
            # Stop state of the haptic bus: torque off, so the person is free.
            self._world.set_haptic_torque(False)
        await super().close()


class SimArmBus(_SimDevice):
    """The UAM arm's 3 servos (2 joints + gripper) on the simulated world."""

    home_rad: tuple[float, ...] | None = None

    def __init__(self, world: Any, clock: Clock) -> None:
        super().__init__("arm_bus", world, clock)

    async def read(self) -> ServoReading:
        self._sync()
        pos, vel, eff = self._world.uam_arm_state()  # new arrays: no copy needed
        return ServoReading(self._clock.now(), pos, vel, eff, True)

    async def write_goals(self, goal_rad: FloatArray) -> None:
        self._sync()
        self._world.command_uam_arm(goal_rad)  # the world copies the values

    async def set_torque(self, enabled: bool) -> None:
        """The simulated arm always holds its goal (its stop state)."""


class SimAutopilot(_SimDevice):
    """A PX4 stand-in: passes body rates + thrust to the world's UAM, with an offboard-loss failsafe.

    The scenario starts in flight, armed in OFFBOARD. When no setpoint has arrived for
    ``offboard_timeout_s`` (PX4's COM_OF_LOSS_T, default 1 s: here 0.5 s) it levels the vehicle and
    descends slowly, as PX4's land failsafe would. The operator's commands (:meth:`command`) follow
    ``drivers.mock.flight_state``: out of OFFBOARD the setpoints are ignored; ``hold`` levels the
    vehicle at hover thrust (nominal mass: it drifts like a hold without position feedback),
    ``land`` is the failsafe descent, ``kill`` cuts the thrust.
    """

    def __init__(
        self,
        world: Any,
        clock: Clock,
        nominal_mass_kg: float,
        offboard_timeout_s: float = 0.5,
        failsafe_descent_thrust_fraction: float = 0.9,
        failsafe_level_gain_1_s: float = 3.0,
    ) -> None:
        super().__init__("autopilot", world, clock)
        self._timeout = offboard_timeout_s
        self._last_setpoint_s: float | None = None
        self._failsafe = False
        self._failsafe_thrust_n = nominal_mass_kg * 9.81 * failsafe_descent_thrust_fraction
        self._hover_thrust_n = nominal_mass_kg * 9.81
        self._level_gain = failsafe_level_gain_1_s
        self._flight = FlightState(armed=True, mode=OFFBOARD, in_flight=True)

    def latest_attitude(self) -> AttitudeReading | None:
        self._sync()
        self._check_failsafe()
        euler, rates = self._world.uam_attitude()  # new arrays: no copy needed
        return AttitudeReading(self._clock.now(), euler, rates)

    async def send_setpoint(self, setpoint: AttitudeSetpoint) -> None:
        self._sync()
        rates = setpoint.body_rate_rad_s
        if not (math.isfinite(setpoint.thrust_n) and all(map(math.isfinite, float_list(rates)))):
            return  # PX4 rejects a non-finite setpoint; teleopd's safety filter never sends one
        now = self._clock.now()
        self._last_setpoint_s = now
        self._flight.last_setpoint_s = now
        flight = self._flight
        if not flight.armed or flight.mode != OFFBOARD:
            return  # PX4 ignores offboard setpoints outside OFFBOARD
        self._failsafe = False
        self._world.command_uam(rates, float(setpoint.thrust_n))  # the world copies the values

    def status(self) -> AutopilotStatus:
        return self._flight.status(self._clock.now(), self._open)

    def send_mocap_pose(self, pose: MocapPose) -> None:
        """Not modelled: this autopilot's attitude is the world's truth (no estimator to feed)."""

    async def command(self, name: str) -> CommandResult:
        self._sync()
        result = self._flight.command(name, self._clock.now())
        self._apply_mode()
        return result

    def _level(self, thrust_n: float) -> None:
        euler, _ = self._world.uam_attitude()
        rates = np.array([-self._level_gain * euler[0], -self._level_gain * euler[1], 0.0])
        self._world.command_uam(rates, thrust_n)

    def _apply_mode(self) -> None:
        flight = self._flight
        if not flight.armed:
            self._world.command_uam(np.zeros(3), 0.0)
        elif flight.mode == HOLD:
            self._level(self._hover_thrust_n)
        elif flight.mode == LAND:
            self._level(self._failsafe_thrust_n)

    def _check_failsafe(self) -> None:
        if self._flight.mode != OFFBOARD or not self._flight.armed:
            self._apply_mode()
            return
        if self._last_setpoint_s is None:
            return
        if self._clock.now() - self._last_setpoint_s > self._timeout:
            self._failsafe = True
            self._level(self._failsafe_thrust_n)

    def health(self) -> DeviceHealth:
        if self._failsafe:
            return _FAILSAFE
        return super().health()


class SimMocap(_SimDevice):
    """Motion capture of the simulated UAM: poses delivered at their arrival times."""

    def __init__(self, world: Any, clock: Clock) -> None:
        super().__init__("mocap", world, clock)
        self._pending: deque[MocapPose] = deque()

    async def wait_pose(self) -> MocapPose:
        while not self._pending:
            self._sync()
            for s in self._world.pop_mocap_samples():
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
