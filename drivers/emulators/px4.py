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
  (at arming: the position there; sent at once then), HIGHRES_IMU 50 Hz (the vehicle's accelerometer
  and gyro in body FRD, see :meth:`Px4Emulator._highres_imu`; none from a world whose ``sim.imu`` is
  off). What a ground station expects of them [FS9].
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

The parts, one file each: this module is the emulator itself (its state, the fixed-rate loop, the
agreed API) and :func:`create_emulator`; ``px4_telemetry`` builds what it sends, ``px4_receive``
takes each datagram and holds one handler per message (both base classes of :class:`Px4Emulator`),
``px4_records`` the records of what it received, ``px4_options`` the argument and option checks.

Timing: on the clock given (``teleopd.clock.MonotonicClock`` for real sockets). A virtual clock is
not supported: UDP delivery does not wait for virtual time.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING, Any

import structlog
from pymavlink.dialects.v20 import common as mav

from drivers.emulators.px4_commander import (
    PARAM_SPECS,
    Commander,
    ParamStore,
    StatusText,
    default_mode_for_start,
)
from drivers.emulators.px4_options import _OPTION_TYPES, MAX_STREAM_RATE_HZ, _check_arguments, _coerce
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
    mode_named,
)
from drivers.emulators.px4_receive import Px4Receiver
from drivers.emulators.px4_records import CommandRecord, MocapRecord, SetpointRecord, TimesyncEstimate
from drivers.emulators.px4_telemetry import Px4Telemetry
from drivers.emulators.px4_vehicle import GRAVITY_M_S2, FlightController, Plant, PointMassPlant, WorldPlant
from drivers.sim.faults import active, of_kind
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
HIGHRES_IMU_RATE_HZ = 50.0
"""PX4's onboard-link defaults for these streams (``mavlink_main.cpp``, ``configure_streams_to_default``
case MAVLINK_MODE_ONBOARD): ATTITUDE_TARGET 10 Hz, EXTENDED_SYS_STATE 5 Hz, SYS_STATUS 5 Hz,
HOME_POSITION 0.5 Hz, HIGHRES_IMU 50 Hz."""
TIMESYNC_RATE_HZ = 10.0
"""How often the emulator starts a TIMESYNC round trip with its peer [Hz] (its own choice: the fact sheet
gives no PX4 rate)."""
FIRMWARE_VERSION = (1, 14, 3)
"""Reported in AUTOPILOT_VERSION: PX4 v1.14.3, official release (type 255) [FS6]."""
_RECORDS_KEPT = 256
"""How many commands, STATUSTEXTs and mocap messages are kept for assertions (oldest dropped)."""
LOG_INTERVAL_S = 1.0
"""At most one log line per event kind per this many seconds (bounded-rate logging) [s]."""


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


class Px4Emulator(Px4Telemetry, Px4Receiver):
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
            mav.MAVLINK_MSG_ID_HIGHRES_IMU: _Stream("HIGHRES_IMU", HIGHRES_IMU_RATE_HZ, self._highres_imu),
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
        self._imu_offsets = of_kind(getattr(getattr(world, "params", None), "faults", ()), "imu_offset")
        """``sim.faults`` of kind imu_offset: HIGHRES_IMU sent in their windows is moved by their offset."""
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


def _next_deadline(deadline_s: float, period_s: float, now_s: float) -> float:
    """The first deadline on the grid ``deadline_s + k period_s`` after ``now_s`` (missed ones skipped)."""
    missed = math.floor((now_s - deadline_s) / period_s) + 1
    return deadline_s + max(1, missed) * period_s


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


__all__ = [
    "Px4Emulator",
    "create_emulator",
]
