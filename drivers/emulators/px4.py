"""A PX4-like autopilot on UDP loopback, speaking MAVLink 2 (common dialect) over pymavlink.

What it is: PX4's onboard MAVLink link as teleopd's driver sees it, over a simulated vehicle
(``drivers.sim.world.World``, or a point mass for unit tests; see ``px4_vehicle``), with PX4's
commander behaviour (``px4_commander``: arming, modes, the offboard-loss failsafe, auto-disarm) and
PX4's mode and parameter conventions (``px4_protocol``). Facts come from the workspace fact sheet
``shared/protocols/mavlink-px4.md`` [FS] (section n: [FSn]) and the PX4 sources it cites, tagged as
it tags them: [RX] ``mavlink_receiver.cpp``, [CAP] ``mavlink_main.cpp`` (``send_autopilot_capabilities``),
[CTL] ``ModeUtil/control_mode.cpp``, [PM] ``mavlink_parameters.cpp``.

The link (one UDP socket, an asyncio datagram endpoint on the running loop):

* Sends, from system ``system_id`` component ``component_id`` (1, 1: PX4's autopilot [FS1]), to
  ``target`` when given (as PX4 SITL's onboard link sends to the companion's port 14540 [FS1]),
  else to its UDP partner: the sender of the first valid MAVLink packet, kept from then on (PX4's
  UDP instance has one partner, set once from the first sender, ``mavlink_receiver.cpp``
  ``set_client_source_initialized`` [FS9]). Packets from any other address are still handled, as
  PX4 handles every packet on its port, and counted (``counters["foreign_datagrams"]``); their
  answers go to the partner, as PX4's do. A second client never takes the stream over from a partner
  that is alive; one silent for ``partner_timeout_s`` is released (a restarted daemon gets the stream
  again; not PX4, which keeps its first partner). Nothing is sent before there is a partner.
* Streams on absolute deadlines (missed periods are skipped, never burst), at the onboard-mode
  defaults of current PX4 (``mavlink_main.cpp``, ``configure_streams_to_default``, case
  MAVLINK_MODE_ONBOARD): HEARTBEAT 1 Hz, ATTITUDE 100 Hz, ATTITUDE_QUATERNION 50 Hz,
  LOCAL_POSITION_NED 30 Hz. (Old releases, of the ``configure_stream`` era, streamed ATTITUDE at 250 Hz
  there.) 100 Hz is below teleopd's 250 Hz control rate, so a driver that wants fresher attitude asks
  with MAV_CMD_SET_MESSAGE_INTERVAL, which the emulator honours for every stream it has (interval 0:
  default, -1: off, at most 1 kHz; HEARTBEAT, whose rate PX4 does not let change, and messages it has
  no stream for: FAILED [FS3][RX]).
* Also streamed at PX4's onboard defaults: ATTITUDE_TARGET 10 Hz (the attitude and normalised thrust
  flown, see :meth:`Px4Emulator._attitude_target`), EXTENDED_SYS_STATE 5 Hz (landed state),
  SYS_STATUS 5 Hz (a mocap-fed PX4's sensors, no battery), HOME_POSITION 0.5 Hz once home is set
  (at arming: the position there; sent at once then). What a ground station expects of them [FS9].
* PING requests (target 0, 0) are sent back to the requester (MAVLink ping protocol, PX4's
  ``handle_message_ping``); FILE_TRANSFER_PROTOCOL requests get PX4-style NAKs (no files here), so a
  ground station's parameter download or metadata request falls back at once.
* HEARTBEAT: type QUADROTOR, autopilot PX4, ``base_mode``/``custom_mode``/``system_status`` from the
  mode and armed state (``px4_protocol.heartbeat_base_mode``) [FS2].
* ATTITUDE / ATTITUDE_QUATERNION / LOCAL_POSITION_NED in PX4's frames: body FRD, local frame FRD
  sharing W's x axis (``world_frame="flu"``, the mocap-room case) or NED with W = ENU
  (``world_frame="enu"``) [FS8]; ``time_boot_ms`` from the emulator's start.
* Receives SET_ATTITUDE_TARGET (body rates + normalised thrust when ``type_mask`` has bit 128; an
  attitude setpoint when bit 128 is clear; ignored when neither attitude nor roll and pitch rates are
  used; addressed to this system and component, or 0) [FS5]. Each accepted one is PX4's proof of life
  (counted in :attr:`Px4Emulator.setpoints_received`). Only armed in OFFBOARD are they flown: body
  rates FRD -> FLU and thrust [0, 1] -> newtons through the vehicle's motors
  (``drivers.sim.motors.MotorModel``: PX4's mixer, the motors' thrust curve and saturation, with the
  world's ``sim.motors`` parameters, or their defaults without a world), applied to the vehicle on
  arrival. A setpoint with a non-finite rate, thrust or
  quaternion is dropped and counted (teleopd never sends one). SET_POSITION_TARGET_LOCAL_NED /
  _GLOBAL_INT count as proof of life but are not flown (OFFBOARD then holds position).
* COMMAND_LONG / COMMAND_INT (one COMMAND_ACK to the sender each, retransmissions answered again):
  COMPONENT_ARM_DISARM, DO_SET_MODE, NAV_LAND, NAV_RETURN_TO_LAUNCH, DO_FLIGHTTERMINATION (see
  ``px4_commander``), REQUEST_MESSAGE (AUTOPILOT_VERSION 148 and every streamed message: the message,
  then ACCEPTED; DENIED for other ids and for HOME_POSITION before home is set [RX]),
  REQUEST_AUTOPILOT_CAPABILITIES (520), SET/GET_MESSAGE_INTERVAL; other commands UNSUPPORTED. A
  command to another system or component is answered FAILED; packets from this emulator's own
  system and component are dropped [FS1][FS3]. SET_MODE (11) is ACKed as DO_SET_MODE (176).
* PARAM_REQUEST_READ (by name or index; to system 0 ignored), PARAM_REQUEST_LIST, PARAM_SET
  (answered with PARAM_VALUE; unknown name: STATUSTEXT "[pm] unknown param: NAME"; type mismatch:
  "[pm] param types mismatch param: NAME"), INT32 values bytewise in the float field [FS6]
  (``px4_commander.PARAM_SPECS``: COM_OF_LOSS_T, COM_OBL_RC_ACT, COM_FAIL_ACT_T, ...).
* TIMESYNC requests (``tc1`` 0) answered with the emulator's boot time in ns [FS7]; and, as PX4 keeps
  its own offset estimate to the companion from round trips it starts [TS], a TIMESYNC request sent to
  the peer at ``timesync_rate_hz`` (the emulator's choice, 10 Hz by default; 0: never). Each answer
  (``tc1`` the peer's time in ns, ``ts1`` the emulator's request time echoed) gives one offset sample,
  peer clock minus emulator clock, taken at the round trip's midpoint: :attr:`Px4Emulator.timesync`.
* ODOMETRY, VISION_POSITION_ESTIMATE, ATT_POS_MOCAP: counted (:attr:`Px4Emulator.mocap_received`),
  the last one kept as sent (:attr:`Px4Emulator.last_mocap`) with whether EKF2 would fuse it [FS7].
  The emulator's own estimate is the world's truth, not a fusion of them.
* Anything else, and anything malformed (bad CRC, truncated, not MAVLink at all), is counted and
  dropped; a running emulator never raises out of its socket callback (a bug would be logged at a
  bounded rate and counted in ``counters["handler_errors"]``).

Not modelled: MAVLink 2 signing (its timestamps count from 2015-01-01 in wall-clock time, and the
Clock port offers only monotonic time), MAVLink 1 framing on send (it always sends MAVLink 2; it parses
both),
BATTERY_STATUS (and a battery in SYS_STATUS), the EVENT interface, missions, RC, geofence, battery
failsafes, FTP (answered, never served).

Timing: on the clock given (``teleopd.clock.MonotonicClock`` for real sockets). A virtual clock is
not supported: UDP delivery does not wait for virtual time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import structlog
from pymavlink.dialects.v20 import common as mav

from drivers.emulators.px4_commander import (
    ACCEPTED,
    DENIED,
    FAILED,
    INFO,
    PARAM_SPECS,
    UNSUPPORTED,
    Commander,
    CommandOutcome,
    ParamStore,
    StatusText,
    default_mode_for_start,
)
from drivers.emulators.px4_protocol import (
    LAND,
    LOITER,
    OFFBOARD,
    TAKEOFF,
    TERMINATION,
    Quat,
    Vec3,
    WorldFrame,
    body_flu_frd,
    euler_world_wire,
    heartbeat_base_mode,
    heartbeat_system_status,
    mode_named,
    normalized_quaternion,
    param_from_wire,
    param_id_text,
    param_to_wire,
    quaternion_from_euler,
    quaternion_world_wire,
    vector_world_wire,
)
from drivers.emulators.px4_vehicle import GRAVITY_M_S2, FlightController, Plant, PointMassPlant, WorldPlant
from drivers.sim.faults import active
from drivers.sim.motors import MotorModel
from drivers.sim.params import MotorParams
from teleopd.errors import ConfigError, DriverInitError
from teleopd.ports import Clock

if TYPE_CHECKING:
    from drivers.sim.world import World

_log = structlog.get_logger("teleopd.emulate.px4")

DEFAULT_HOVER_THRUST_NORMALIZED = 0.5
"""PX4's MPC_THR_HOVER default (the hover thrust PX4 is configured with)."""
DEFAULT_HOVER_THRUST_N = 2.5 * GRAVITY_M_S2
"""config/default.yaml ``uam.nominal_mass_kg`` x ``uam.gravity_m_s2`` [N]."""

CONTROL_RATE_HZ = 250.0
"""Rate of the emulator's commander + flight-controller step [Hz] (failsafe checks, holds, landing,
attitude setpoints). PX4's attitude loop runs about this fast; its rate loop is the world's lag."""
HEARTBEAT_RATE_HZ = 1.0
ATTITUDE_RATE_HZ = 100.0
ATTITUDE_QUATERNION_RATE_HZ = 50.0
LOCAL_POSITION_RATE_HZ = 30.0
"""PX4 v1.14 onboard-link defaults (module docstring)."""
PARTNER_TIMEOUT_S = 5.0
"""How long the UDP partner may stay silent before another sender may become the partner [s] (the
emulator's choice, not PX4's: five missed 1 Hz heartbeats of a companion, see :class:`Px4Emulator`)."""
ATTITUDE_TARGET_RATE_HZ = 10.0
EXTENDED_SYS_STATE_RATE_HZ = 5.0
SYS_STATUS_RATE_HZ = 5.0
HOME_POSITION_RATE_HZ = 0.5
"""PX4's onboard-link defaults for these streams (``mavlink_main.cpp``, ``configure_streams_to_default``
case MAVLINK_MODE_ONBOARD): ATTITUDE_TARGET 10 Hz, EXTENDED_SYS_STATE 5 Hz, SYS_STATUS 5 Hz,
HOME_POSITION 0.5 Hz."""
SYS_STATUS_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
)
"""SYS_STATUS ``onboard_control_sensors_present`` / ``enabled`` / ``health`` of a mocap-fed PX4 (common.xml
MAV_SYS_STATUS_SENSOR): the IMU (gyro, accel), magnetometer and barometer, the external vision position
(the mocap pose: MAVSDK's ``is_local_position_ok`` reads this bit, ``telemetry_impl.cpp``
``process_sys_status``), PX4's controllers and the AHRS; all healthy. MAV_SYS_STATUS_PREARM_CHECK is
added to ``present``/``enabled`` always and to ``health`` while arming would pass (MAVSDK's
``is_armable``)."""
SYS_STATUS_LOAD_DECIPERCENT = 250
"""SYS_STATUS ``load``: main-loop use in 0.1 % (common.xml); a fixed 25 % (the emulator has no CPU model)."""
HOME_ORIGIN_DEG_E7_MM = (473_977_420, 85_455_940, 488_000)
"""HOME_POSITION latitude, longitude [deg x 1e7] and altitude [mm] of the local origin: PX4 SITL's default
home (PX4_HOME_LAT 47.397742, PX4_HOME_LON 8.545594, PX4_HOME_ALT 488 m). A mocap-only PX4 has a global
position only once its EKF origin is set (PX4's HOME_POSITION stream sends only a home with a valid
horizontal global position, ``streams/HOME_POSITION.hpp``); the emulator models a PX4 whose origin is set."""
TIMESYNC_RATE_HZ = 10.0
"""How often the emulator starts a TIMESYNC round trip with its peer [Hz] (its own choice: the fact sheet
gives no PX4 rate)."""
MAX_STREAM_RATE_HZ = 1000.0
"""Fastest stream SET_MESSAGE_INTERVAL may ask for here (1 ms; PX4 limits by link bandwidth)."""
FIRMWARE_VERSION = (1, 14, 3)
"""Reported in AUTOPILOT_VERSION: PX4 v1.14.3, official release (type 255) [FS6]."""
_FIRMWARE_RELEASE_TYPE = 255
CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
"""AUTOPILOT_VERSION ``capabilities`` [FS6][CAP]."""
_UID_BASE = 0x5058_3445_4D55_0000
"""AUTOPILOT_VERSION ``uid``: "PX4EMU" then the system id (a fixed, recognisable board id)."""
STATUSTEXT_MAX_CHARS = 50
"""STATUSTEXT ``text`` length [FS]."""
_RECORDS_KEPT = 256
"""How many commands, STATUSTEXTs and mocap messages are kept for assertions (oldest dropped)."""
LOG_INTERVAL_S = 1.0
"""At most one log line per event kind per this many seconds (bounded-rate logging) [s]."""

# MAVLink FTP (mavlink.io "File Transfer Protocol", payload layout and error codes; PX4 ``MavlinkFTP.cpp``).
_FTP_RSP_ACK = 128
_FTP_RSP_NAK = 129
_FTP_ERR_FAIL = 1
_FTP_ERR_INVALID_SESSION = 4
_FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_ERR_FILE_NOT_FOUND = 10
_FTP_RESET_SESSIONS = 2
_FTP_SESSION_OPS = frozenset({1, 5, 7, 15})
"""TerminateSession, ReadFile, WriteFile, BurstReadFile: need an open session (none ever is)."""
_FTP_PATH_OPS = frozenset({3, 4, 8, 10, 12, 13, 14})
"""ListDirectory, OpenFileRO, RemoveFile, RemoveDirectory, TruncateFile, Rename, CalcFileCRC32: name a
path (the emulator has no files)."""
_FTP_CREATE_OPS = frozenset({6, 9, 11})
"""CreateFile, CreateDirectory, OpenFileWO: would create something (the emulator has no storage)."""

# SET_ATTITUDE_TARGET type_mask bits [FS5].
_IGNORE_ROLL_RATE = 1
_IGNORE_PITCH_RATE = 2
_IGNORE_YAW_RATE = 4
_IGNORE_THRUST = 64
_IGNORE_ATTITUDE = 128

_FUSED_ODOMETRY_ESTIMATORS = (
    mav.MAV_ESTIMATOR_TYPE_UNKNOWN,
    mav.MAV_ESTIMATOR_TYPE_VISION,
    mav.MAV_ESTIMATOR_TYPE_VIO,
)
"""ODOMETRY estimator types that reach EKF2's vehicle_visual_odometry [FS7]."""
_FUSED_ODOMETRY_FRAMES = (
    mav.MAV_FRAME_LOCAL_NED,
    mav.MAV_FRAME_LOCAL_FRD,
    mav.MAV_FRAME_LOCAL_ENU,
    mav.MAV_FRAME_LOCAL_FLU,
)
"""ODOMETRY pose frames PX4 >= 1.14 takes [FS7]."""

_BROADCAST = 0
"""MAVLink target id 0: all systems / all components."""


@dataclass(frozen=True)
class SetpointRecord:
    """The last accepted offboard setpoint, as it came (wire frames).

    ``kind``: ``body_rate``, ``attitude`` or ``position``. ``body_rate_frd_rad_s`` and ``quaternion_wire``
    (w, x, y, z, body FRD in PX4's local frame) are None when not used; ``thrust_normalized`` is the
    clamped thrust, None when the type_mask ignores it.
    """

    arrival_s: float
    kind: str
    type_mask: int
    body_rate_frd_rad_s: Vec3 | None
    quaternion_wire: Quat | None
    thrust_normalized: float | None


@dataclass(frozen=True)
class MocapRecord:
    """A mocap message as PX4 received it (wire frames, unconverted).

    ``kind``: ``odometry``, ``vision_position_estimate`` or ``att_pos_mocap``. ``quaternion_wxyz`` is the
    message's (ODOMETRY, ATT_POS_MOCAP) or built from its ZYX Euler angles (VISION_POSITION_ESTIMATE).
    ``fused``: whether EKF2 would fuse it [FS7] (ATT_POS_MOCAP and ODOMETRY with estimator MOCAP: no).
    """

    kind: str
    arrival_s: float
    time_usec: int
    position_m: Vec3
    quaternion_wxyz: Quat
    velocity_m_s: Vec3 | None
    frame_id: int | None
    estimator_type: int | None
    reset_counter: int
    fused: bool


@dataclass(frozen=True)
class CommandRecord:
    """One command handled: when, which (MAV_CMD), from whom, and the result (None: no ACK was sent)."""

    stamp_s: float
    command: int
    result: int | None
    source: tuple[int, int]


@dataclass(frozen=True)
class TimesyncEstimate:
    """One TIMESYNC round trip the emulator started: ``offset_s`` is the peer's clock minus the emulator's
    boot clock at the round trip's midpoint, ``rtt_s`` the round trip, ``samples`` the answers so far."""

    offset_s: float
    rtt_s: float
    samples: int


class _Stream:
    """One periodic message on absolute deadlines; rate 0 = off."""

    def __init__(self, name: str, default_hz: float, build: Callable[[float], Any]) -> None:
        self.name = name
        self.default_hz = default_hz
        self.rate_hz = default_hz
        self.next_s = math.inf
        self.build = build

    def set_rate(self, rate_hz: float, now_s: float) -> None:
        self.rate_hz = rate_hz
        self.next_s = now_s if rate_hz > 0.0 else math.inf

    def advance(self, now_s: float) -> None:
        """Move the deadline past ``now_s`` on the stream's grid (missed periods skipped)."""
        period = 1.0 / self.rate_hz
        missed = math.floor((now_s - self.next_s) / period) + 1
        self.next_s += max(1, missed) * period


class _BoundedLog:
    """Structlog warnings at most once per ``interval_s`` per event name, with the count suppressed."""

    def __init__(self, clock: Clock, interval_s: float = LOG_INTERVAL_S) -> None:
        self._clock = clock
        self._interval = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def warning(self, event: str, **fields: Any) -> None:
        now = self._clock.now()
        last = self._last.get(event)
        if last is not None and now - last < self._interval:
            self._suppressed[event] = self._suppressed.get(event, 0) + 1
            return
        self._last[event] = now
        _log.warning(event, suppressed=self._suppressed.pop(event, 0), **fields)


class _Endpoint(asyncio.DatagramProtocol):
    def __init__(self, owner: Px4Emulator) -> None:
        self._owner = owner

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self._owner.handle_datagram(data, (str(addr[0]), int(addr[1])))

    def error_received(self, exc: Exception) -> None:
        self._owner._socket_error(exc)


class Px4Emulator:
    """A PX4-like autopilot on UDP (module docstring). Not thread-safe: one event loop owns it.

    With ``target`` None it sends to its UDP partner, the first sender, not the last one as the line
    on ``target`` below says (module docstring). ``partner_timeout_s`` (an attribute;
    :data:`PARTNER_TIMEOUT_S`): a partner silent for longer than this is released, so a packet from a
    new address makes that the partner (a restarted daemon gets the stream again; PX4 itself keeps its
    first partner until it reboots). A partner that sends (the driver's 1 Hz heartbeat) is never
    displaced.

    ``world``: the simulated world it flies (None: a point mass at ``start_position_m``). ``target``:
    where to send (None: to the UDP partner, the first sender of a valid packet). ``listen``: where to
    bind (port 0: ephemeral).
    ``com_of_loss_t_s``: COM_OF_LOSS_T. ``start_mode`` (POSCTL, OFFBOARD, LOITER, LAND) and
    ``start_armed``: the state at start (default: disarmed in POSCTL, as a vehicle on the ground before
    its pilot arms; an in-air start passes ``start_armed=True``); the vehicle starts where the world (or
    ``start_position_m``, default on the ground) puts it, in flight when above the ground.
    ``takeoff_altitude_m``/``takeoff_speed_m_s``: MIS_TAKEOFF_ALT / MPC_TKO_SPEED, what
    MAV_CMD_NAV_TAKEOFF (22, COMMAND_LONG or COMMAND_INT; ``px4_commander``) flies before Hold.
    The world's person starts (``note_controller_up``) at the first control step flown in OFFBOARD
    under setpoints, not at the first setpoint (setpoints stream before OFFBOARD is asked for).
    ``hover_thrust_normalized``: MPC_THR_HOVER (a parameter PX4 is configured with; the thrust flown
    comes from the vehicle's motors, ``sim.motors`` of the world). ``hover_thrust_n``: the weight [N]
    its flight controller holds (and the point mass's weight without a world). Stream rates [Hz] (0: off).
    ``world_frame``: ``flu`` (local FRD) or ``enu`` (local NED). ``offboard_loss_action``:
    COM_OBL_RC_ACT; ``resume_offboard_on_signal``: PX4 returns to OFFBOARD when setpoints are fresh
    again after an offboard-loss failsafe (True, PX4's behaviour; False keeps the failsafe mode until a
    mode change, for tests); ``rc_available``: an RC is connected (failsafe fallbacks);
    ``rc_loss_action``: NAV_RCL_ACT (what replaces a manual failsafe target without RC);
    ``hold_controller``: ``position`` (PX4-like) or ``level`` (the sim's HOLD);
    ``disarm_land_delay_s``/``disarm_preflight_delay_s``: COM_DISARM_LAND / COM_DISARM_PRFLT.
    Raises ValueError (naming the argument) for a bad argument; :func:`create_emulator` checks
    options first and raises ConfigError.
    """

    partner_timeout_s: float = PARTNER_TIMEOUT_S

    def __init__(
        self,
        clock: Clock,
        world: World | None = None,
        *,
        system_id: int = 1,
        component_id: int = 1,
        target: tuple[str, int] | None = None,
        listen: tuple[str, int] = ("127.0.0.1", 0),
        com_of_loss_t_s: float = 1.0,
        start_mode: str = "POSCTL",
        start_armed: bool = False,
        hover_thrust_normalized: float = DEFAULT_HOVER_THRUST_NORMALIZED,
        hover_thrust_n: float = DEFAULT_HOVER_THRUST_N,
        heartbeat_rate_hz: float = HEARTBEAT_RATE_HZ,
        attitude_rate_hz: float = ATTITUDE_RATE_HZ,
        attitude_quaternion_rate_hz: float = ATTITUDE_QUATERNION_RATE_HZ,
        local_position_rate_hz: float = LOCAL_POSITION_RATE_HZ,
        world_frame: str = "flu",
        offboard_loss_action: int = 0,
        resume_offboard_on_signal: bool = True,
        rc_available: bool = False,
        rc_loss_action: int = 2,
        hold_controller: str = "position",
        disarm_land_delay_s: float = 2.0,
        disarm_preflight_delay_s: float = 10.0,
        start_position_m: Vec3 = (0.0, 0.0, 0.0),
        takeoff_altitude_m: float = 2.5,
        takeoff_speed_m_s: float = 1.5,
        firmware_version: tuple[int, int, int] = FIRMWARE_VERSION,
        timesync_rate_hz: float = TIMESYNC_RATE_HZ,
    ) -> None:
        problems = _check_arguments(
            system_id=system_id,
            component_id=component_id,
            com_of_loss_t_s=com_of_loss_t_s,
            start_mode=start_mode,
            hover_thrust_normalized=hover_thrust_normalized,
            hover_thrust_n=hover_thrust_n,
            rates=(
                heartbeat_rate_hz,
                attitude_rate_hz,
                attitude_quaternion_rate_hz,
                local_position_rate_hz,
                timesync_rate_hz,
            ),
            world_frame=world_frame,
            offboard_loss_action=offboard_loss_action,
            hold_controller=hold_controller,
        )
        if problems:
            raise ValueError("Px4Emulator: " + "; ".join(problems))
        self._clock = clock
        self._system_id = system_id
        self._component_id = component_id
        self._target = (target[0], int(target[1])) if target is not None else None
        self._listen = (listen[0], int(listen[1]))
        self._frame = WorldFrame(world_frame)
        self._firmware = firmware_version
        self._motors = MotorModel.from_params(world.params.motors if world is not None else MotorParams())
        mass_kg = hover_thrust_n / GRAVITY_M_S2
        self._plant: Plant = (
            WorldPlant(world) if world is not None else PointMassPlant(mass_kg, start_position_m)
        )
        self._controller = FlightController(mass_kg, hold_controller)
        self.params = ParamStore(
            PARAM_SPECS,
            {
                "COM_OF_LOSS_T": com_of_loss_t_s,
                "COM_OBL_RC_ACT": offboard_loss_action,
                "COM_DISARM_LAND": disarm_land_delay_s,
                "COM_DISARM_PRFLT": disarm_preflight_delay_s,
                "COM_RC_IN_MODE": 0 if rc_available else 4,
                "NAV_RCL_ACT": rc_loss_action,
                "MPC_THR_HOVER": hover_thrust_normalized,
                "MIS_TAKEOFF_ALT": takeoff_altitude_m,
                "MPC_TKO_SPEED": takeoff_speed_m_s,
                "MAV_SYS_ID": system_id,
                "MAV_COMP_ID": component_id,
            },
        )
        """The emulated parameters (PARAM_SET over the link changes them; the failsafe reads them live)."""
        self._boot_s = clock.now()
        self._commander = Commander(
            self.params,
            start_mode=default_mode_for_start(start_mode),
            start_armed=start_armed,
            rc_available=rc_available,
            resume_offboard_on_signal=resume_offboard_on_signal,
        )
        self._tx = mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx = mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self._rx.robust_parsing = True
        self._streams: dict[int, _Stream] = {
            mav.MAVLINK_MSG_ID_HEARTBEAT: _Stream("HEARTBEAT", heartbeat_rate_hz, self._heartbeat),
            mav.MAVLINK_MSG_ID_ATTITUDE: _Stream("ATTITUDE", attitude_rate_hz, self._attitude),
            mav.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _Stream(
                "ATTITUDE_QUATERNION", attitude_quaternion_rate_hz, self._attitude_quaternion
            ),
            mav.MAVLINK_MSG_ID_LOCAL_POSITION_NED: _Stream(
                "LOCAL_POSITION_NED", local_position_rate_hz, self._local_position
            ),
            mav.MAVLINK_MSG_ID_ATTITUDE_TARGET: _Stream(
                "ATTITUDE_TARGET", ATTITUDE_TARGET_RATE_HZ, self._attitude_target
            ),
            mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: _Stream(
                "EXTENDED_SYS_STATE", EXTENDED_SYS_STATE_RATE_HZ, self._extended_sys_state
            ),
            mav.MAVLINK_MSG_ID_SYS_STATUS: _Stream("SYS_STATUS", SYS_STATUS_RATE_HZ, self._sys_status),
            mav.MAVLINK_MSG_ID_HOME_POSITION: _Stream(
                "HOME_POSITION", HOME_POSITION_RATE_HZ, self._home_position
            ),
        }
        self._home_wire_m: Vec3 | None = None
        """Home in PX4's local frame [m] (x, y, z as LOCAL_POSITION_NED): the position at arming; None
        before the first arming (HOME_POSITION is then not sent and REQUEST_MESSAGE for it is DENIED)."""
        self._arming_denied_scripted = False
        self._peer_heard_s = -math.inf
        """When the UDP partner last sent a valid packet (see :attr:`partner_timeout_s`)."""
        self._periodic = [
            *self._streams.values(),
            _Stream("TIMESYNC", timesync_rate_hz, self._timesync_request),
        ]
        """Everything sent on deadlines: the streams, and the emulator's own TIMESYNC requests (not a
        stream: SET_MESSAGE_INTERVAL does not reach it)."""
        self._timesync: TimesyncEstimate | None = None
        self._control_period_s = 1.0 / CONTROL_RATE_HZ
        self._control_next_s = math.inf
        self._transport: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task[None] | None = None
        self._link_losses = tuple(
            f
            for f in getattr(getattr(world, "params", None), "faults", ())
            if f.kind == "autopilot_link_loss"
        )
        """``sim.faults`` of kind autopilot_link_loss: the link is cut in their windows (as by
        :meth:`set_link_loss`), judged at each datagram in or out on the emulator's clock."""
        self._stopped = False
        self._peer: tuple[str, int] | None = self._target
        self._link_lost = False
        self._log = _BoundedLog(clock)
        # Setpoints and what the vehicle is doing with them.
        self._setpoint: SetpointRecord | None = None
        self._setpoint_thrust_n: float | None = None
        self._attitude_target_world: Quat | None = None
        self._flying_offboard = False
        self._controller_up_noted = False
        self._last_mode = self._commander.mode
        self._last_armed = self._commander.armed
        self._hold_active = False
        # Counters and records for assertions.
        self._setpoints_received = 0
        self._mocap_received = 0
        self._last_mocap: MocapRecord | None = None
        self.counters: dict[str, int] = dict.fromkeys(
            (
                "datagrams_received",
                "datagrams_dropped_link_loss",
                "packets_received",
                "bad_packets",
                "truncated_datagrams",
                "own_id_packets",
                "unhandled_messages",
                "setpoints_ignored",
                "setpoints_invalid",
                "setpoints_not_addressed",
                "position_setpoints",
                "messages_sent",
                "messages_dropped_link_loss",
                "messages_dropped_no_peer",
                "socket_errors",
                "handler_errors",
                "timesync_replies",
                "timesync_answers",
                "timesync_bad_answers",
                "peer_heartbeats",
                "foreign_datagrams",
                "partner_changes",
                "pings_answered",
                "ftp_requests",
            ),
            0,
        )
        """Counts of what the link did (names are self-describing; all start at 0)."""
        self.commands: deque[CommandRecord] = deque(maxlen=_RECORDS_KEPT)
        """The last commands handled, oldest first."""
        self.statustexts: deque[StatusText] = deque(maxlen=_RECORDS_KEPT)
        """The last STATUSTEXTs sent (or that would have been sent during a link loss), oldest first."""

    # ---- the agreed API ----------------------------------------------------------------------------

    async def start(self) -> None:
        """Bind the UDP socket on the running loop and start the streams; DriverInitError if the address
        cannot be bound. Calling it twice is an error (RuntimeError)."""
        if self._transport is not None or self._stopped:
            raise RuntimeError("Px4Emulator.start: already started (an emulator starts once)")
        loop = asyncio.get_running_loop()
        try:
            transport, _ = await loop.create_datagram_endpoint(
                lambda: _Endpoint(self), local_addr=self._listen
            )
        except OSError as exc:
            raise DriverInitError(
                f"px4 emulator: cannot bind UDP {self._listen[0]}:{self._listen[1]} ({exc}); "
                "check that the port is free (use port 0 for an ephemeral one)"
            ) from exc
        self._transport = transport
        now = self._clock.now()
        self._boot_s = now
        self._control_next_s = now
        for stream in self._periodic:
            stream.set_rate(stream.rate_hz, now)
        if self._commander.armed:
            self._set_home()  # started armed: home is where it was armed, i.e. where it starts
        self._task = asyncio.create_task(self._run(), name="px4-emulator")
        _log.info("px4_emulator_started", listen=self.address, target=self._target, mode=self.mode)

    @property
    def address(self) -> tuple[str, int]:
        """(host, port) the emulator listens on (after :meth:`start`)."""
        if self._transport is None:
            raise RuntimeError("Px4Emulator.address: not started")
        host, port = self._transport.get_extra_info("sockname")[:2]
        return (str(host), int(port))

    def url_for_driver(self) -> str:
        """The pymavlink URL the driver should use: ``udpin:TARGET`` when the emulator sends to a fixed
        target (the driver listens there), else ``udpout:ADDRESS`` (the driver sends to the emulator)."""
        if self._target is not None:
            return f"udpin:{self._target[0]}:{self._target[1]}"
        host, port = self.address
        return f"udpout:{host}:{port}"

    def config_overrides(self) -> dict[str, str]:
        """``--set`` options that point teleopd's mavlink driver at this emulator (its URL and the world
        frame the emulator uses; the system id too when it is not 1)."""
        out = {
            "devices.autopilot.driver": "mavlink",
            "devices.autopilot.url": self.url_for_driver(),
            "devices.autopilot.world_frame": self._frame.value,
        }
        if self._system_id != 1:
            out["devices.autopilot.system_id"] = str(self._system_id)
        return out

    def set_link_loss(self, lost: bool) -> None:
        """Scripted link loss: while ``lost``, every datagram in and out is dropped (and counted). The
        vehicle flies on, so PX4's own failsafe acts as on a real cut."""
        self._link_lost = bool(lost)

    @property
    def link_lost(self) -> bool:
        """The link is cut now: by :meth:`set_link_loss` or by an ``autopilot_link_loss`` fault."""
        return self._link_lost or (bool(self._link_losses) and active(self._link_losses, self._clock.now()))

    def force_mode(self, mode: str) -> None:
        """PX4 changes mode by itself (a mode loss for teleopd): ``mode`` by pymavlink name or
        AUTO.LOITER / AUTO.LAND / HOLD. KeyError for an unknown name."""
        self._commander.force_mode(mode_named(mode))

    def deny_arming(self, reason: str | None) -> None:
        """Scripted preflight failure: arming is TEMPORARILY_REJECTED with "Arming denied: <reason>"
        until called with None. SYS_STATUS reports the PREARM_CHECK bit unhealthy meanwhile."""
        self._commander.deny_arming(reason)
        self._arming_denied_scripted = reason is not None

    @property
    def armed(self) -> bool:
        """PX4's armed state now."""
        return self._commander.armed

    @property
    def mode(self) -> str:
        """PX4's mode now, by pymavlink's name (``POSCTL``, ``OFFBOARD``, ``LOITER``, ``LAND``, ...), the
        same names the driver decodes from HEARTBEAT."""
        return self._commander.mode.name

    @property
    def in_failsafe(self) -> bool:
        """True while the offboard-loss failsafe flies instead of OFFBOARD; it ends when setpoints are fresh
        again (back to OFFBOARD), on a mode change, or on disarm."""
        return self._commander.in_failsafe

    @property
    def setpoints_received(self) -> int:
        """Accepted SET_ATTITUDE_TARGET messages (proof of life), whatever the mode."""
        return self._setpoints_received

    @property
    def last_setpoint(self) -> SetpointRecord | None:
        """The last accepted offboard setpoint (any kind), or None."""
        return self._setpoint

    @property
    def boot_s(self) -> float:
        """The emulator's boot time on its clock [s] (``time_boot_ms`` and TIMESYNC times count from it)."""
        return self._boot_s

    @property
    def timesync(self) -> TimesyncEstimate | None:
        """The last offset sample from the peer's answers to the emulator's TIMESYNC requests (None before
        the first)."""
        return self._timesync

    @property
    def mocap_received(self) -> int:
        """ODOMETRY + VISION_POSITION_ESTIMATE + ATT_POS_MOCAP messages received."""
        return self._mocap_received

    @property
    def last_mocap(self) -> MocapRecord | None:
        """The last mocap message received, as sent (wire frames), or None."""
        return self._last_mocap

    async def stop(self) -> None:
        """Stop streaming and close the socket; idempotent. The vehicle keeps its last command."""
        if self._stopped:
            return
        self._stopped = True
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, TimeoutError):
                await asyncio.wait_for(task, timeout=1.0)
        transport, self._transport = self._transport, None
        if transport is not None:
            transport.close()
        _log.info("px4_emulator_stopped", counters=dict(self.counters))

    # ---- the loop ----------------------------------------------------------------------------------

    async def _run(self) -> None:
        while True:
            due = min(self._control_next_s, *(s.next_s for s in self._periodic))
            await self._clock.sleep_until(due)
            now = self._clock.now()
            try:
                self._plant.advance_to(now)
                if self._control_next_s <= now:
                    self._control_step(now)
                    self._control_next_s = _next_deadline(self._control_next_s, self._control_period_s, now)
                for stream in self._periodic:
                    if stream.next_s <= now:
                        msg = stream.build(now)
                        if msg is not None:  # None: nothing to send yet (HOME_POSITION before home)
                            self._send(msg)
                        stream.advance(now)
            except Exception as exc:  # a bug must not stop the emulated autopilot
                self.counters["handler_errors"] += 1
                self._log.warning("px4_emulator_tick_failed", error=repr(exc))
                self._control_next_s = now + self._control_period_s
                for stream in self._periodic:
                    if stream.next_s <= now:
                        stream.advance(now)

    def _control_step(self, now: float) -> None:
        """Commander (failsafe, auto-disarm, end of a takeoff), then whatever the mode flies."""
        sample = self._plant.sample()
        for text in self._commander.update(now, sample.landed, sample.position_m[2]):
            self._statustext(text)
        commander = self._commander
        mode, armed = commander.mode, commander.armed
        previous = self._last_mode
        changed = mode is not previous or armed != self._last_armed
        self._last_mode, self._last_armed = mode, armed
        offboard = armed and mode is OFFBOARD
        if offboard and not self._flying_offboard:
            self._flying_offboard = True
            self._apply_latest_setpoint(now)
        self._flying_offboard = offboard
        if offboard and self._setpoint is not None and not self._controller_up_noted:
            self._controller_up_noted = True  # teleopd's OFFBOARD flight begins: the person starts
            self._plant.note_controller_up(now)
        if not armed or mode is TERMINATION:
            self._hold_active = False
            self._plant.command((0.0, 0.0, 0.0), 0.0)
            return
        if offboard:
            setpoint = self._setpoint
            if (
                setpoint is not None
                and setpoint.kind == "attitude"
                and self._attitude_target_world is not None
            ):
                rates = self._controller.attitude_rates(sample.euler_rad, self._attitude_target_world)
                self._plant.command(rates, self._thrust_for(sample))
                self._hold_active = False
                return
            if setpoint is not None and setpoint.kind == "body_rate":
                self._hold_active = False
                return  # flown on arrival
            # A position setpoint (not flown) or none yet: hold where the vehicle is.
        if changed or not self._hold_active:
            # A Hold that ends a takeoff keeps the takeoff's target (PX4 holds the takeoff waypoint).
            after_takeoff = previous is TAKEOFF and mode is LOITER and self._hold_active
            self._controller.begin(sample, self._controller.target_m if after_takeoff else None)
            self._hold_active = True
        if mode is TAKEOFF:
            target = commander.takeoff_target_m
            rates, thrust = self._controller.takeoff(
                sample,
                self._control_period_s,
                sample.position_m[2] if target is None else target,
                self.params.get_float("MPC_TKO_SPEED"),
            )
        elif mode is LAND:
            rates, thrust = self._controller.land(sample, self._control_period_s)
        elif mode is OFFBOARD and self._setpoint is None:
            return  # the rehearsal start: the world holds its initial hover until the first setpoint
        else:  # POSCTL, LOITER, and the manual failsafe targets (flown as a position hold)
            rates, thrust = self._controller.hold(sample, self._control_period_s)
        self._plant.command(rates, thrust)

    def _thrust_for(self, sample: Any) -> float:
        thrust = self._setpoint_thrust_n
        return sample.thrust_n if thrust is None else thrust

    def _apply_latest_setpoint(self, now: float) -> None:
        setpoint = self._setpoint
        if setpoint is None or setpoint.kind != "body_rate" or setpoint.body_rate_frd_rad_s is None:
            return
        self._plant.advance_to(now)
        thrust = self._setpoint_thrust_n
        if thrust is None:
            thrust = self._plant.sample().thrust_n
        self._plant.command(body_flu_frd(setpoint.body_rate_frd_rad_s), thrust)

    # ---- sending -----------------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        if self.link_lost:
            self.counters["messages_dropped_link_loss"] += 1
            return
        peer, transport = self._peer, self._transport
        if peer is None or transport is None:
            self.counters["messages_dropped_no_peer"] += 1
            return
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        transport.sendto(buf, peer)
        self.counters["messages_sent"] += 1

    def _statustext(self, text: StatusText) -> None:
        self.statustexts.append(text)
        encoded = text.text.encode("ascii", errors="replace")[:STATUSTEXT_MAX_CHARS]
        self._send(self._tx.statustext_encode(text.severity, encoded))

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self._boot_s) * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self, now: float) -> Any:
        c = self._commander
        attitude_controlled = self._setpoint is not None and self._setpoint.kind == "attitude"
        return self._tx.heartbeat_encode(
            mav.MAV_TYPE_QUADROTOR,
            mav.MAV_AUTOPILOT_PX4,
            heartbeat_base_mode(c.mode, c.armed, attitude_controlled),
            c.mode.custom_mode,
            heartbeat_system_status(c.mode, c.armed, c.in_failsafe),
        )

    def _attitude(self, now: float) -> Any:
        s = self._plant.sample()
        roll, pitch, yaw = euler_world_wire(s.euler_rad, self._frame)
        p, q, r = body_flu_frd(s.body_rate_rad_s)
        return self._tx.attitude_encode(self._boot_ms(now), roll, pitch, yaw, p, q, r)

    def _attitude_quaternion(self, now: float) -> Any:
        s = self._plant.sample()
        qw, qx, qy, qz = quaternion_world_wire(quaternion_from_euler(s.euler_rad), self._frame)
        p, q, r = body_flu_frd(s.body_rate_rad_s)
        return self._tx.attitude_quaternion_encode(self._boot_ms(now), qw, qx, qy, qz, p, q, r)

    def _local_position(self, now: float) -> Any:
        s = self._plant.sample()
        x, y, z = vector_world_wire(s.position_m, self._frame)
        vx, vy, vz = vector_world_wire(s.velocity_m_s, self._frame)
        return self._tx.local_position_ned_encode(self._boot_ms(now), x, y, z, vx, vy, vz)

    def _attitude_target(self, now: float) -> Any:
        """ATTITUDE_TARGET (83): what the vehicle is flying now.

        ``thrust`` is the collective thrust the plant makes (``thrust_n``) as the normalised thrust the
        vehicle's motors make it at (``MotorModel.thrust_normalized``, the inverse of the newtons
        SET_ATTITUDE_TARGET's thrust is flown with): in OFFBOARD teleopd's setpoint thrust (clamped to [0,
        1]), in POSCTL / LOITER / LAND / TAKEOFF the flight controller's, 0 when disarmed. ``q``: the attitude
        setpoint of an attitude-setpoint OFFBOARD, else the attitude flown (wire frames); body rates: the
        offboard body-rate setpoint when flying one, else the body rates flown (FRD). ``type_mask`` 0, as
        PX4's stream sends it (``streams/ATTITUDE_TARGET.hpp``: q from ``vehicle_attitude_setpoint.q_d``,
        rates from ``vehicle_rates_setpoint``, thrust the norm of ``thrust_body``).

        Where PX4 differs: its stream sends only when a new ``vehicle_attitude_setpoint`` was published,
        and body-rate OFFBOARD publishes none (``mavlink_receiver.cpp`` sends body-rate setpoints
        straight to ``vehicle_rates_setpoint``), so a real PX4 may go silent on ATTITUDE_TARGET while
        teleopd steers with body rates; the emulator keeps streaming (teleopd's own thrust)."""
        s = self._plant.sample()
        c = self._commander
        armed = c.armed and c.mode is not TERMINATION
        thrust = self._motors.thrust_normalized(s.thrust_n) if armed else 0.0
        setpoint = self._setpoint
        flying_offboard = armed and c.mode is OFFBOARD and setpoint is not None
        if flying_offboard and setpoint is not None and setpoint.quaternion_wire is not None:
            q_wire = setpoint.quaternion_wire
        else:
            q_wire = quaternion_world_wire(quaternion_from_euler(s.euler_rad), self._frame)
        if flying_offboard and setpoint is not None and setpoint.body_rate_frd_rad_s is not None:
            rates = setpoint.body_rate_frd_rad_s
        else:
            rates = body_flu_frd(s.body_rate_rad_s)
        return self._tx.attitude_target_encode(self._boot_ms(now), 0, q_wire, *rates, thrust)

    def _landed_state(self) -> int:
        """MAV_LANDED_STATE as PX4's EXTENDED_SYS_STATE stream derives it
        (``streams/EXTENDED_SYS_STATE.hpp``): ON_GROUND while the land detector says landed, whatever
        the mode; in the air TAKEOFF in mode TAKEOFF, LANDING in mode LAND (PX4: an auto mode whose
        current setpoint is a takeoff / a land), else IN_AIR."""
        if self._plant.sample().landed:
            return int(mav.MAV_LANDED_STATE_ON_GROUND)
        mode = self._commander.mode
        if mode is TAKEOFF:
            return int(mav.MAV_LANDED_STATE_TAKEOFF)
        if mode is LAND:
            return int(mav.MAV_LANDED_STATE_LANDING)
        return int(mav.MAV_LANDED_STATE_IN_AIR)

    def _extended_sys_state(self, now: float) -> Any:
        """EXTENDED_SYS_STATE (245): not a VTOL (MAV_VTOL_STATE_UNDEFINED) and :meth:`_landed_state`."""
        return self._tx.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _sys_status(self, now: float) -> Any:
        """SYS_STATUS (1): :data:`SYS_STATUS_SENSORS` present, enabled and healthy; PREARM_CHECK healthy
        while nothing scripted denies arming and the vehicle is not terminated; no battery model, so the
        battery fields say "not sent" (common.xml: ``voltage_battery`` UINT16_MAX, ``current_battery``
        -1, ``battery_remaining`` -1); ``load`` :data:`SYS_STATUS_LOAD_DECIPERCENT`; no comm errors."""
        prearm = int(mav.MAV_SYS_STATUS_PREARM_CHECK)
        present = SYS_STATUS_SENSORS | prearm
        health = SYS_STATUS_SENSORS | (prearm if self._arming_would_pass() else 0)
        return self._tx.sys_status_encode(
            present, present, health, SYS_STATUS_LOAD_DECIPERCENT, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0
        )

    def _arming_would_pass(self) -> bool:
        """The preflight part of the arming checks: no scripted denial (:meth:`deny_arming`), not in
        Termination (latched until reboot)."""
        return not self._arming_denied_scripted and self._commander.mode is not TERMINATION

    def _home_position(self, now: float) -> Any:
        """HOME_POSITION (242) once home is set (None before: nothing is sent): the local position at
        arming in PX4's local frame, the global home :data:`HOME_ORIGIN_DEG_E7_MM` (the local origin;
        the emulator does not offset it by the local position), ``q`` identity (the surface is level),
        approach vector 0."""
        home = self._home_wire_m
        if home is None:
            return None
        lat, lon, alt = HOME_ORIGIN_DEG_E7_MM
        return self._tx.home_position_encode(
            lat, lon, alt, home[0], home[1], home[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._boot_us(now)
        )

    def _boot_us(self, now: float) -> int:
        return int(max(0.0, now - self._boot_s) * 1e6)

    def _set_home(self) -> None:
        """Home = where the vehicle is now (PX4 sets home at arming), sent at once (the fact sheet's
        section 9: HOME_POSITION is sent when home is set)."""
        self._home_wire_m = vector_world_wire(self._plant.sample().position_m, self._frame)
        stream = self._streams[mav.MAVLINK_MSG_ID_HOME_POSITION]
        msg = stream.build(self._clock.now())
        if msg is not None:
            self._send(msg)

    @property
    def home_wire_m(self) -> Vec3 | None:
        """Home in PX4's local frame [m] (None before the first arming)."""
        return self._home_wire_m

    def _autopilot_version(self, now: float) -> Any:
        major, minor, patch = self._firmware
        version = (major << 24) | (minor << 16) | (patch << 8) | _FIRMWARE_RELEASE_TYPE
        zeros8 = [0] * 8
        return self._tx.autopilot_version_encode(
            CAPABILITIES,
            version,
            version,
            0,
            0,
            zeros8,
            zeros8,
            zeros8,
            0,
            0,
            _UID_BASE | self._system_id,
        )

    # ---- receiving ---------------------------------------------------------------------------------

    def handle_datagram(self, data: bytes, addr: tuple[str, int]) -> None:
        """Everything one received datagram holds (the socket callback; also callable from tests).

        Never raises: malformed data is counted and dropped, a handler bug is counted and logged.
        """
        counters = self.counters
        counters["datagrams_received"] += 1
        if self.link_lost:
            counters["datagrams_dropped_link_loss"] += 1
            return
        try:
            messages = self._parse(data)
            now = self._clock.now()
            if messages and self._peer is not None and addr != self._peer:
                if self._target is None and now - self._peer_heard_s > self.partner_timeout_s:
                    self._peer = None  # the partner went silent (a restarted driver): the next one may come
                    counters["partner_changes"] += 1
                else:
                    counters["foreign_datagrams"] += 1
            for msg in messages:
                if msg.get_srcSystem() == self._system_id and msg.get_srcComponent() == self._component_id:
                    counters["own_id_packets"] += 1
                    continue
                counters["packets_received"] += 1
                if self._peer is None:
                    self._peer = addr  # the partner: the first sender of a valid packet, kept from then on
                    _log.info("px4_emulator_partner", partner=addr)
                if addr == self._peer:
                    self._peer_heard_s = now
                self._dispatch(msg, now)
        except Exception as exc:
            counters["handler_errors"] += 1
            self._log.warning("px4_emulator_datagram_failed", error=repr(exc), source=addr)

    def _parse(self, data: bytes) -> list[Any]:
        """The valid MAVLink messages of one datagram. A datagram holds whole packets (nothing carries
        over to the next one), so the parser starts afresh on each."""
        rx = self._rx
        rx.buf = bytearray()
        rx.buf_index = 0
        rx.expected_length = mav.HEADER_LEN_V1 + 2
        rx.have_prefix_error = False
        try:
            parsed = rx.parse_buffer(bytes(data)) or []
        except Exception as exc:  # pymavlink raises for some malformed input even when robust
            self.counters["bad_packets"] += 1
            self._log.warning("px4_emulator_bad_packet", error=repr(exc))
            return []
        if rx.buf_len() > 0:
            self.counters["truncated_datagrams"] += 1
        good: list[Any] = []
        for msg in parsed:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                self.counters["bad_packets"] += 1
                self._log.warning("px4_emulator_bad_packet", reason=str(getattr(msg, "reason", "")))
            elif kind.startswith("UNKNOWN"):
                self.counters["unhandled_messages"] += 1
            else:
                good.append(msg)
        return good

    def _dispatch(self, msg: Any, now: float) -> None:
        msg_id = msg.get_msgId()
        handler = _HANDLERS.get(msg_id)
        if handler is None:
            self.counters["unhandled_messages"] += 1
            return
        handler(self, msg, now)

    def _socket_error(self, exc: Exception) -> None:
        self.counters["socket_errors"] += 1
        self._log.warning("px4_emulator_socket_error", error=repr(exc), peer=self._peer)

    def _addressed(self, target_system: int, target_component: int) -> bool:
        return target_system in (self._system_id, _BROADCAST) and target_component in (
            self._component_id,
            _BROADCAST,
        )

    # ---- message handlers --------------------------------------------------------------------------

    def _on_heartbeat(self, msg: Any, now: float) -> None:
        self.counters["peer_heartbeats"] += 1

    def _on_set_attitude_target(self, msg: Any, now: float) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            self.counters["setpoints_not_addressed"] += 1
            return
        mask = int(msg.type_mask)
        use_thrust = not mask & _IGNORE_THRUST
        thrust_u: float | None = float(msg.thrust) if use_thrust else None
        if thrust_u is not None and not math.isfinite(thrust_u):
            self.counters["setpoints_invalid"] += 1
            return
        if thrust_u is not None:
            thrust_u = min(1.0, max(0.0, thrust_u))
        if not mask & _IGNORE_ATTITUDE:
            q_wire = normalized_quaternion(msg.q)
            if q_wire is None:
                self.counters["setpoints_invalid"] += 1
                return
            record = SetpointRecord(now, "attitude", mask, None, q_wire, thrust_u)
            self._attitude_target_world = quaternion_world_wire(q_wire, self._frame)
        elif not mask & _IGNORE_ROLL_RATE and not mask & _IGNORE_PITCH_RATE:
            yaw_rate = 0.0 if mask & _IGNORE_YAW_RATE else float(msg.body_yaw_rate)
            rates = (float(msg.body_roll_rate), float(msg.body_pitch_rate), yaw_rate)
            if not math.isfinite(sum(rates)):
                self.counters["setpoints_invalid"] += 1
                return
            record = SetpointRecord(now, "body_rate", mask, rates, None, thrust_u)
            self._attitude_target_world = None
        else:
            self.counters["setpoints_ignored"] += 1
            return
        self._setpoints_received += 1
        self._setpoint = record
        if thrust_u is not None:
            self._setpoint_thrust_n = self._motors.thrust_n(thrust_u)
        self._commander.proof_of_life(now)
        if record.kind == "body_rate" and self._commander.armed and self._commander.mode is OFFBOARD:
            self._flying_offboard = True
            self._apply_latest_setpoint(now)

    def _on_set_position_target(self, msg: Any, now: float) -> None:
        if not self._addressed(msg.target_system, msg.target_component):
            self.counters["setpoints_not_addressed"] += 1
            return
        self.counters["position_setpoints"] += 1
        self._setpoint = SetpointRecord(now, "position", int(msg.type_mask), None, None, None)
        self._attitude_target_world = None
        self._commander.proof_of_life(now)

    def _on_command_long(self, msg: Any, now: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._command(msg, int(msg.command), tuple(float(p) for p in params), now)

    def _on_command_int(self, msg: Any, now: float) -> None:
        params = (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z)
        self._command(msg, int(msg.command), tuple(float(p) for p in params), now)

    def _on_set_mode(self, msg: Any, now: float) -> None:
        if msg.target_system != self._system_id:
            return
        custom = int(msg.custom_mode)
        params = (
            float(msg.base_mode),
            float((custom >> 16) & 0xFF),
            float((custom >> 24) & 0xFF),
            0,
            0,
            0,
            0,
        )
        # Turned into DO_SET_MODE and ACKed as 176 [FS3][RX].
        self._command(msg, mav.MAV_CMD_DO_SET_MODE, tuple(float(p) for p in params), now, check_target=False)

    def _command(
        self, msg: Any, command: int, p: tuple[float, ...], now: float, check_target: bool = True
    ) -> None:
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        if check_target and not self._command_target_ok(command, msg.target_system, msg.target_component):
            self._ack(command, FAILED, source, now)
            return
        was_armed = self._commander.armed
        outcome = self._run_command(command, p, now)
        if self._commander.armed and not was_armed:
            self._set_home()  # PX4's commander sets home at arming
        for text in outcome.texts:
            self._statustext(text)
        if outcome.result is None:
            self.commands.append(CommandRecord(now, command, None, source))
            return
        self._ack(command, outcome.result, source, now)

    def _command_target_ok(self, command: int, target_system: int, target_component: int) -> bool:
        """PX4's ``evaluate_target_ok`` [RX]: capability requests may be broadcast to any component."""
        if command in (mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, mav.MAV_CMD_REQUEST_PROTOCOL_VERSION):
            return target_system in (_BROADCAST, self._system_id)
        return target_system == self._system_id and target_component in (self._component_id, _BROADCAST)

    def _run_command(self, command: int, p: tuple[float, ...], now: float) -> CommandOutcome:
        c = self._commander
        if command == mav.MAV_CMD_COMPONENT_ARM_DISARM:
            self._plant.advance_to(now)
            return c.arm_disarm(p[0], p[1], now, self._plant.sample().landed)
        if command == mav.MAV_CMD_DO_SET_MODE:
            return c.set_mode(p[0], p[1], p[2], now)
        if command == mav.MAV_CMD_NAV_TAKEOFF:
            return c.takeoff(p[6], now)
        if command == mav.MAV_CMD_NAV_LAND:
            return c.land(now)
        if command == mav.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return c.return_to_launch(now)
        if command == mav.MAV_CMD_DO_FLIGHTTERMINATION:
            return c.terminate(p[0])
        if command == mav.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(p[0], now)
        if command == mav.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            if p[0] >= 0.5:
                self._send(self._autopilot_version(now))
                return CommandOutcome(ACCEPTED)
            return CommandOutcome(DENIED)
        if command == mav.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_message_interval(p[0], p[1], now)
        if command == mav.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._get_message_interval(p[0])
        return CommandOutcome(UNSUPPORTED)

    def _request_message(self, message_id: float, now: float) -> CommandOutcome:
        if not math.isfinite(message_id):
            return CommandOutcome(DENIED)
        msg_id = int(message_id)
        if msg_id == mav.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            self._send(self._autopilot_version(now))
            return CommandOutcome(ACCEPTED)
        stream = self._streams.get(msg_id)
        if stream is None:
            return CommandOutcome(DENIED)  # PX4: no stream of that id -> DENIED [RX]
        self._plant.advance_to(now)
        msg = stream.build(now)
        if msg is None:
            return CommandOutcome(DENIED)  # nothing to send yet (HOME_POSITION before home is set) [RX]
        self._send(msg)
        return CommandOutcome(ACCEPTED)

    def _set_message_interval(self, message_id: float, interval_us: float, now: float) -> CommandOutcome:
        """PX4's ``set_message_interval`` [RX]: HEARTBEAT's rate cannot be changed and a message it has no
        stream for cannot be configured (both FAILED); interval < 0 turns the stream off, 0 restores its
        default rate, > 0 sets 1e6 / interval Hz (at most MAX_STREAM_RATE_HZ here)."""
        msg_id = int(message_id) if math.isfinite(message_id) else None
        stream = self._streams.get(msg_id) if msg_id is not None else None
        if stream is None or msg_id == mav.MAVLINK_MSG_ID_HEARTBEAT or not math.isfinite(interval_us):
            return CommandOutcome(FAILED)
        if interval_us < 0:
            rate = 0.0
        elif interval_us == 0:
            rate = stream.default_hz
        else:
            rate = min(MAX_STREAM_RATE_HZ, 1e6 / interval_us)
        stream.set_rate(rate, now)
        return CommandOutcome(ACCEPTED)

    def _get_message_interval(self, message_id: float) -> CommandOutcome:
        stream = self._streams.get(int(message_id)) if math.isfinite(message_id) else None
        if stream is None:
            self._send(
                self._tx.message_interval_encode(int(message_id) if math.isfinite(message_id) else 0, 0)
            )
            return CommandOutcome(ACCEPTED)
        interval = -1 if stream.rate_hz <= 0.0 else round(1e6 / stream.rate_hz)
        self._send(self._tx.message_interval_encode(int(message_id), interval))
        return CommandOutcome(ACCEPTED)

    def _ack(self, command: int, result: int, source: tuple[int, int], now: float) -> None:
        self.commands.append(CommandRecord(now, command, result, source))
        self._send(self._tx.command_ack_encode(command, result, 0, 0, source[0], source[1]))

    def _on_ping(self, msg: Any, now: float) -> None:
        """PING (4), MAVLink's ping protocol as PX4 answers it (``handle_message_ping`` [RX]): a request
        (target 0, 0) is sent back with the same ``seq`` and ``time_usec``, addressed to the requester.
        A PING addressed to this system is an answer to a ping of its own (the emulator sends none):
        ignored, as is a PING to anyone else."""
        if int(msg.target_system) != _BROADCAST or int(msg.target_component) != _BROADCAST:
            return
        self.counters["pings_answered"] += 1
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        self._send(self._tx.ping_encode(int(msg.time_usec), int(msg.seq), *source))

    def _on_file_transfer_protocol(self, msg: Any, now: float) -> None:
        """FILE_TRANSFER_PROTOCOL (110): an FTP server with no files and no storage, so a client (QGC's
        parameter download, MAVSDK's component metadata) gets an answer at once instead of retrying
        until its timeout. Payload (mavlink.io FTP): seq_number (uint16 LE), session, opcode, size,
        req_opcode, burst_complete, padding, offset (uint32), data. The answer, as PX4's ``MavlinkFTP``
        builds it: seq_number + 1, the same session, opcode NAK (129) with ``req_opcode`` the request's
        and ``size`` 1, ``data[0]`` the error: InvalidSession (4) for session operations (none is ever
        open), FileNotFound (10) for path operations, Fail (1) for the ones that create something,
        UnknownCommand (7) for any other opcode; ResetSessions (2) is ACKed (there is nothing to
        reset). Addressed to the sender with ``target_network`` 0; requests to another system or
        component are ignored. AUTOPILOT_VERSION does not claim MAV_PROTOCOL_CAPABILITY_FTP."""
        if not self._addressed(int(msg.target_system), int(msg.target_component)):
            return
        self.counters["ftp_requests"] += 1
        request = bytes(msg.payload)
        seq = int.from_bytes(request[0:2], "little")
        session, opcode = request[2], request[3]
        if opcode == _FTP_RESET_SESSIONS:
            reply_opcode, size, error = _FTP_RSP_ACK, 0, 0
        else:
            reply_opcode, size = _FTP_RSP_NAK, 1
            if opcode in _FTP_SESSION_OPS:
                error = _FTP_ERR_INVALID_SESSION
            elif opcode in _FTP_PATH_OPS:
                error = _FTP_ERR_FILE_NOT_FOUND
            elif opcode in _FTP_CREATE_OPS:
                error = _FTP_ERR_FAIL
            else:
                error = _FTP_ERR_UNKNOWN_COMMAND
        reply = bytearray(len(request))
        reply[0:2] = ((seq + 1) % 0x10000).to_bytes(2, "little")
        reply[2], reply[3], reply[4], reply[5] = session, reply_opcode, size, opcode
        reply[8:12] = request[8:12]
        if size:
            reply[12] = error
        source = (msg.get_srcSystem(), msg.get_srcComponent())
        self._send(self._tx.file_transfer_protocol_encode(0, *source, list(reply)))

    def _on_param_request_read(self, msg: Any, now: float) -> None:
        if msg.target_system != self._system_id or msg.target_component not in (
            self._component_id,
            _BROADCAST,
        ):
            return  # PX4 answers only requests to its own system [FS6]
        index = int(msg.param_index)
        if index >= 0:
            name = self.params.name_at(index)
            if name is None:
                self._statustext(StatusText(INFO, f"[pm] unknown param ID: {index}"))
                return
        else:
            name = param_id_text(msg.param_id)
            if name not in self.params:
                return  # PX4 sends nothing for an unknown name [PM]
        self._send_param(name)

    def _on_param_request_list(self, msg: Any, now: float) -> None:
        if msg.target_system != self._system_id or msg.target_component not in (
            self._component_id,
            _BROADCAST,
        ):
            return
        for name in self.params.names():
            self._send_param(name)

    def _on_param_set(self, msg: Any, now: float) -> None:
        if msg.target_system != self._system_id or msg.target_component not in (
            self._component_id,
            _BROADCAST,
        ):
            return
        name = param_id_text(msg.param_id)
        if name not in self.params:
            self._statustext(StatusText(INFO, f"[pm] unknown param: {name}"))
            return
        param_type = self.params.type_of(name)
        if int(msg.param_type) != param_type:
            self._statustext(StatusText(INFO, f"[pm] param types mismatch param: {name}"))
            return
        self.params.set(name, param_from_wire(float(msg.param_value), param_type))
        self._send_param(name)

    def _send_param(self, name: str) -> None:
        param_type = self.params.type_of(name)
        self._send(
            self._tx.param_value_encode(
                name.encode("ascii"),
                param_to_wire(self.params.get(name), param_type),
                param_type,
                len(self.params),
                self.params.index_of(name),
            )
        )

    def _timesync_request(self, now: float) -> Any:
        return self._tx.timesync_encode(0, self._boot_ns(now))

    def _boot_ns(self, now: float) -> int:
        return int(max(0.0, now - self._boot_s) * 1e9)

    def _on_timesync(self, msg: Any, now: float) -> None:
        if int(msg.tc1) > 0:
            # An answer to one of the emulator's requests: ts1 is the request's send time (ns since boot).
            sent_ns, now_ns = int(msg.ts1), self._boot_ns(now)
            if 0 <= sent_ns <= now_ns:
                self.counters["timesync_answers"] += 1
                rtt_ns = now_ns - sent_ns
                offset_ns = int(msg.tc1) - (sent_ns + now_ns) // 2
                self._timesync = TimesyncEstimate(
                    offset_ns / 1e9, rtt_ns / 1e9, self.counters["timesync_answers"]
                )
            else:
                self.counters["timesync_bad_answers"] += 1
            return
        if int(msg.tc1) < 0:
            self.counters["timesync_bad_answers"] += 1
            return
        self.counters["timesync_replies"] += 1
        self._send(self._tx.timesync_encode(self._boot_ns(now), int(msg.ts1)))

    def _on_odometry(self, msg: Any, now: float) -> None:
        estimator = int(msg.estimator_type)
        frame = int(msg.frame_id)
        fused = estimator in _FUSED_ODOMETRY_ESTIMATORS and frame in _FUSED_ODOMETRY_FRAMES
        q = tuple(float(c) for c in msg.q)
        self._mocap(
            MocapRecord(
                kind="odometry",
                arrival_s=now,
                time_usec=int(msg.time_usec),
                position_m=(float(msg.x), float(msg.y), float(msg.z)),
                quaternion_wxyz=(q[0], q[1], q[2], q[3]),
                velocity_m_s=(float(msg.vx), float(msg.vy), float(msg.vz)),
                frame_id=frame,
                estimator_type=estimator,
                reset_counter=int(msg.reset_counter),
                fused=fused,
            )
        )

    def _on_vision_position_estimate(self, msg: Any, now: float) -> None:
        self._mocap(
            MocapRecord(
                kind="vision_position_estimate",
                arrival_s=now,
                time_usec=int(msg.usec),
                position_m=(float(msg.x), float(msg.y), float(msg.z)),
                quaternion_wxyz=quaternion_from_euler((float(msg.roll), float(msg.pitch), float(msg.yaw))),
                velocity_m_s=None,
                frame_id=None,
                estimator_type=None,
                reset_counter=int(msg.reset_counter),
                fused=True,
            )
        )

    def _on_att_pos_mocap(self, msg: Any, now: float) -> None:
        q = tuple(float(c) for c in msg.q)
        self._mocap(
            MocapRecord(
                kind="att_pos_mocap",
                arrival_s=now,
                time_usec=int(msg.time_usec),
                position_m=(float(msg.x), float(msg.y), float(msg.z)),
                quaternion_wxyz=(q[0], q[1], q[2], q[3]),
                velocity_m_s=None,
                frame_id=None,
                estimator_type=None,
                reset_counter=0,
                fused=False,  # goes to vehicle_mocap_odometry, which EKF2 does not read [FS7]
            )
        )

    def _mocap(self, record: MocapRecord) -> None:
        self._mocap_received += 1
        self._last_mocap = record


def _next_deadline(deadline_s: float, period_s: float, now_s: float) -> float:
    """The first deadline on the grid ``deadline_s + k period_s`` after ``now_s`` (missed ones skipped)."""
    missed = math.floor((now_s - deadline_s) / period_s) + 1
    return deadline_s + max(1, missed) * period_s


_HANDLERS: dict[int, Callable[[Px4Emulator, Any, float], None]] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: Px4Emulator._on_heartbeat,
    mav.MAVLINK_MSG_ID_PING: Px4Emulator._on_ping,
    mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: Px4Emulator._on_file_transfer_protocol,
    mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: Px4Emulator._on_set_attitude_target,
    mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: Px4Emulator._on_set_position_target,
    mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: Px4Emulator._on_set_position_target,
    mav.MAVLINK_MSG_ID_COMMAND_LONG: Px4Emulator._on_command_long,
    mav.MAVLINK_MSG_ID_COMMAND_INT: Px4Emulator._on_command_int,
    mav.MAVLINK_MSG_ID_SET_MODE: Px4Emulator._on_set_mode,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ: Px4Emulator._on_param_request_read,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: Px4Emulator._on_param_request_list,
    mav.MAVLINK_MSG_ID_PARAM_SET: Px4Emulator._on_param_set,
    mav.MAVLINK_MSG_ID_TIMESYNC: Px4Emulator._on_timesync,
    mav.MAVLINK_MSG_ID_ODOMETRY: Px4Emulator._on_odometry,
    mav.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE: Px4Emulator._on_vision_position_estimate,
    mav.MAVLINK_MSG_ID_ATT_POS_MOCAP: Px4Emulator._on_att_pos_mocap,
}
"""Message id -> handler; anything else is counted as unhandled."""


# ---- arguments and options -------------------------------------------------------------------------


def _check_arguments(
    *,
    system_id: Any,
    component_id: Any,
    com_of_loss_t_s: Any,
    start_mode: Any,
    hover_thrust_normalized: Any,
    hover_thrust_n: Any,
    rates: tuple[Any, ...],
    world_frame: Any,
    offboard_loss_action: Any,
    hold_controller: Any,
) -> list[str]:
    problems: list[str] = []
    for name, value in (("system_id", system_id), ("component_id", component_id)):
        if not _is_int(value) or not 1 <= value <= 255:
            problems.append(f"{name}: found {value!r}, expected an integer in 1..255")
    if not _is_number(com_of_loss_t_s) or not 0.0 <= com_of_loss_t_s <= 60.0:
        problems.append(
            f"com_of_loss_t_s: found {com_of_loss_t_s!r}, expected a number in 0..60 s (COM_OF_LOSS_T)"
        )
    try:
        default_mode_for_start(str(start_mode))
    except KeyError as exc:
        problems.append(f"start_mode: {exc.args[0]}")
    if not _is_number(hover_thrust_normalized) or not 0.0 < hover_thrust_normalized < 1.0:
        problems.append(
            f"hover_thrust_normalized: found {hover_thrust_normalized!r}, expected a number in (0, 1)"
        )
    if not _is_number(hover_thrust_n) or not hover_thrust_n > 0.0:
        problems.append(f"hover_thrust_n: found {hover_thrust_n!r}, expected a number > 0 [N]")
    for rate in rates:
        if not _is_number(rate) or not 0.0 <= rate <= MAX_STREAM_RATE_HZ:
            problems.append(f"stream rate: found {rate!r}, expected a number in 0..{MAX_STREAM_RATE_HZ:g} Hz")
    if world_frame not in ("flu", "enu"):
        problems.append(f"world_frame: found {world_frame!r}, expected 'flu' or 'enu'")
    if not _is_int(offboard_loss_action) or not 0 <= offboard_loss_action <= 7:
        problems.append(
            f"offboard_loss_action: found {offboard_loss_action!r}, expected an integer 0..7 (COM_OBL_RC_ACT)"
        )
    if hold_controller not in ("position", "level"):
        problems.append(f"hold_controller: found {hold_controller!r}, expected 'position' or 'level'")
    return problems


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(float(v))


_OPTION_TYPES: Mapping[str, str] = {
    "system_id": "int",
    "component_id": "int",
    "listen_host": "str",
    "listen_port": "port",
    "target_host": "str",
    "target_port": "port",
    "com_of_loss_t_s": "float",
    "start_mode": "str",
    "start_armed": "bool",
    "takeoff_altitude_m": "float",
    "takeoff_speed_m_s": "float",
    "hover_thrust_normalized": "float",
    "hover_thrust_n": "float",
    "heartbeat_rate_hz": "float",
    "attitude_rate_hz": "float",
    "attitude_quaternion_rate_hz": "float",
    "local_position_rate_hz": "float",
    "timesync_rate_hz": "float",
    "world_frame": "str",
    "offboard_loss_action": "int",
    "resume_offboard_on_signal": "bool",
    "rc_available": "bool",
    "rc_loss_action": "int",
    "hold_controller": "str",
    "disarm_land_delay_s": "float",
    "disarm_preflight_delay_s": "float",
}
"""The ``options`` :func:`create_emulator` takes (each the constructor argument of that name, except
``listen_host``/``listen_port`` and ``target_host``/``target_port``, which make ``listen`` and ``target``)."""


def create_emulator(
    device: str, world: World | None, clock: Clock, options: Mapping[str, Any]
) -> Px4Emulator:
    """A :class:`Px4Emulator` over ``world`` (None: a point mass) for ``device`` (must be ``autopilot``),
    from ``options``.

    Options (all optional; defaults as the constructor's, listen 127.0.0.1:0, no target): see
    :data:`_OPTION_TYPES`. Numbers given as strings (``--set``-style) are accepted. Raises ConfigError
    with every problem, each starting with its key path ``emulators.autopilot.<key>``.
    """
    prefix = f"emulators.{device}"
    if device != "autopilot":
        raise ConfigError([f"{prefix}: the PX4 emulator emulates the 'autopilot' device, not {device!r}"])
    problems: list[str] = []
    values: dict[str, Any] = {}
    for key, raw in options.items():
        kind = _OPTION_TYPES.get(key)
        if kind is None:
            problems.append(
                f"{prefix}.{key}: unknown option; expected one of: {', '.join(sorted(_OPTION_TYPES))}"
            )
            continue
        try:
            values[key] = _coerce(raw, kind)
        except ValueError as exc:
            problems.append(f"{prefix}.{key}: found {raw!r}, expected {exc}")
    if ("target_host" in values) != ("target_port" in values):
        problems.append(f"{prefix}.target_host: target_host and target_port go together (both or neither)")
    kwargs = {
        k: v
        for k, v in values.items()
        if k not in ("listen_host", "listen_port", "target_host", "target_port")
    }
    kwargs.setdefault("start_mode", "POSCTL")
    kwargs.setdefault("hover_thrust_normalized", DEFAULT_HOVER_THRUST_NORMALIZED)
    kwargs.setdefault("hover_thrust_n", DEFAULT_HOVER_THRUST_N)
    checked = _check_arguments(
        system_id=kwargs.get("system_id", 1),
        component_id=kwargs.get("component_id", 1),
        com_of_loss_t_s=kwargs.get("com_of_loss_t_s", 1.0),
        start_mode=kwargs["start_mode"],
        hover_thrust_normalized=kwargs["hover_thrust_normalized"],
        hover_thrust_n=kwargs["hover_thrust_n"],
        rates=(),
        world_frame=kwargs.get("world_frame", "flu"),
        offboard_loss_action=kwargs.get("offboard_loss_action", 0),
        hold_controller=kwargs.get("hold_controller", "position"),
    )
    problems += [f"{prefix}.{p}" for p in checked]
    for key in (
        "heartbeat_rate_hz",
        "attitude_rate_hz",
        "attitude_quaternion_rate_hz",
        "local_position_rate_hz",
    ):
        if key in kwargs and not 0.0 <= kwargs[key] <= MAX_STREAM_RATE_HZ:
            problems.append(
                f"{prefix}.{key}: found {kwargs[key]!r}, expected 0..{MAX_STREAM_RATE_HZ:g} Hz (0: off)"
            )
    for key in ("disarm_land_delay_s", "disarm_preflight_delay_s"):
        if key in kwargs and not math.isfinite(kwargs[key]):
            problems.append(f"{prefix}.{key}: found {kwargs[key]!r}, expected a finite number [s]")
    if problems:
        raise ConfigError(problems)
    listen = (values.get("listen_host", "127.0.0.1"), values.get("listen_port", 0))
    target = (values["target_host"], values["target_port"]) if "target_host" in values else None
    return Px4Emulator(clock, world, listen=listen, target=target, **kwargs)


def _coerce(raw: Any, kind: str) -> Any:
    """An option value as ``kind`` (int, float, bool, str, port); ValueError says what is expected."""
    if kind == "str":
        if not isinstance(raw, str) or not raw.strip():
            raise ValueError("a non-empty string")
        return raw.strip()
    if kind == "bool":
        if isinstance(raw, bool):
            return raw
        if isinstance(raw, str) and raw.strip().lower() in ("true", "false", "1", "0", "yes", "no"):
            return raw.strip().lower() in ("true", "1", "yes")
        raise ValueError("true or false")
    if kind in ("int", "port"):
        if isinstance(raw, bool):
            raise ValueError("an integer")
        try:
            value = int(raw) if isinstance(raw, int) else int(str(raw).strip())
        except ValueError:
            raise ValueError("an integer") from None
        if kind == "port" and not 0 <= value <= 65535:
            raise ValueError("a UDP port in 0..65535")
        return value
    if isinstance(raw, bool):
        raise ValueError("a number")
    try:
        value_f = float(raw)
    except (TypeError, ValueError):
        raise ValueError("a number") from None
    if not math.isfinite(value_f):
        raise ValueError("a finite number")
    return value_f


__all__ = [
    "CommandRecord",
    "MocapRecord",
    "Px4Emulator",
    "SetpointRecord",
    "create_emulator",
]
