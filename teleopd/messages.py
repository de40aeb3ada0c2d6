"""Frozen records that cross the ports: stamp first, SI units and frames in the field names.

The world frame W is z-up, right-handed; the body frame b is x forward, z up (method.md, Frames).
A reading's ``stamp_s`` is when the quantity was true, on the daemon clock; its age is
``now - stamp_s``. Drivers convert vendor units and frames before building these records.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from teleopd.types import FloatArray, fast_frozen_init


class HealthState(StrEnum):
    """Device health, ordered from best to worst (``worst`` latches on this order)."""

    OK = "ok"
    DEGRADED = "degraded"
    FAULT = "fault"
    LOST = "lost"

    @property
    def severity(self) -> int:
        return _SEVERITY[self]


_SEVERITY = {HealthState.OK: 0, HealthState.DEGRADED: 1, HealthState.FAULT: 2, HealthState.LOST: 3}


@fast_frozen_init
@dataclass(frozen=True)
class DeviceHealth:
    """Health of one device and, when not ok, what is wrong and what to check."""

    state: HealthState
    error: str | None = None


@fast_frozen_init
@dataclass(frozen=True)
class ServoReading:
    """One sync read of a servo bus, all joints at once, SI units, in the joint order of config.

    ``position_rad``, ``velocity_rad_s``, ``effort_nm`` (present current x torque constant);
    ``valid`` is False when the read failed (the arrays then hold the last good values and the
    stamp is the last good stamp, so the age grows).
    """

    stamp_s: float
    position_rad: FloatArray
    velocity_rad_s: FloatArray
    effort_nm: FloatArray
    valid: bool = True


@fast_frozen_init
@dataclass(frozen=True)
class AttitudeReading:
    """The autopilot's attitude estimate: ZYX Euler (roll, pitch, yaw) of b in W, and body rates.

    ``thrust_normalized`` is the collective thrust in [0, 1] the autopilot is flying now, whatever mode
    flies it (PX4: ATTITUDE_TARGET's thrust, the attitude controller's own setpoint), or NaN when the
    autopilot does not report it. The control core uses it while teleopd is not steering, so its force
    observers track the vehicle with the thrust it really makes (a bumpless take-over).
    ``specific_force_m_s2`` aids the detection observer's velocity (teleopd.estimation.aided_velocity).
    """

    stamp_s: float
    euler_rad: FloatArray
    body_rate_rad_s: FloatArray
    thrust_normalized: float = math.nan
    specific_force_m_s2: tuple[float, float, float] | None = None
    """The accelerometer's specific force (non-gravitational acceleration) in body FLU [m/s^2], level hover
    about (0, 0, +g); None when the autopilot reports none recent (PX4: HIGHRES_IMU)."""


@fast_frozen_init
@dataclass(frozen=True)
class MocapPose:
    """A rigid-body pose from motion capture in W: captured at ``stamp_s``, arrived at ``arrival_s``."""

    stamp_s: float
    arrival_s: float
    position_m: FloatArray
    quaternion_wxyz: FloatArray
    tracking_valid: bool = True


@fast_frozen_init
@dataclass(frozen=True)
class AttitudeSetpoint:
    """What the control tick sends the autopilot: body rates (b) and total thrust.

    ``thrust_normalized`` in [0, 1] is ``thrust_n`` through the configured thrust model.
    """

    stamp_s: float
    body_rate_rad_s: FloatArray
    thrust_n: float
    thrust_normalized: float


AUTOPILOT_COMMANDS = ("arm", "disarm", "takeoff", "offboard", "hold", "land", "kill")
"""What the operator may ask of the autopilot (control socket). teleopd sends one by itself only as a
safety action while it steers: ``hold`` on a geofence breach, and the stop action on stop.
``takeoff`` is PX4's AUTO.TAKEOFF to its takeoff altitude (MAV_CMD_NAV_TAKEOFF), then AUTO.LOITER."""


CONTROL_COMMANDS = ("status", *AUTOPILOT_COMMANDS, "set_yaw_rate", "set_mode", "stop")
COMMAND_TIMEOUT_S = 15.0
"""Longest an operator command may take end to end (the autopilot driver retries within its own
``command_timeout_s``; this only bounds a driver that does not answer)."""
"""Every command of the control socket (`teleopd ctl`, the console keys, a scripted console)."""


class LandedState(StrEnum):
    """The landed state the autopilot reports (MAVLink EXTENDED_SYS_STATE, MAV_LANDED_STATE)."""

    UNKNOWN = ""
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKEOFF = "takeoff"
    LANDING = "landing"


class CommandOutcome(StrEnum):
    """How an autopilot command ended."""

    ACCEPTED = "accepted"
    DENIED = "denied"
    TIMEOUT = "timeout"
    UNSUPPORTED = "unsupported"


@dataclass(frozen=True)
class CommandResult:
    """The result of one operator command: ``detail`` is the autopilot's reason when it gave one."""

    command: str
    outcome: CommandOutcome
    detail: str = ""


@dataclass(frozen=True)
class AutopilotStatus:
    """The autopilot's link and flight state (recorded on ``/autopilot/status``).

    ``mode`` uses PX4's mode names as pymavlink's PX4 mode map spells them (``OFFBOARD``, ``POSCTL``,
    ``LOITER`` (hold), ``LAND``, ...), or ``""`` when unknown; ``heartbeat_age_s`` is None before
    the first heartbeat. ``offboard_under_control`` is True while the autopilot is armed in OFFBOARD
    and following teleopd's setpoints (what the stop path checks before it commands hold or land).
    """

    stamp_s: float
    connected: bool
    armed: bool
    mode: str
    heartbeat_age_s: float | None
    offboard_under_control: bool = False
    landed_state: LandedState = LandedState.UNKNOWN
    """On the ground, taking off, in the air, landing; UNKNOWN when the autopilot has not said."""
