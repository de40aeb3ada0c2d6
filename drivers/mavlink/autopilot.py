"""The real :class:`teleopd.ports.Autopilot`: PX4 offboard body-rate control over MAVLink 2.

What it does (issue 5; facts from ``shared/protocols/mavlink-px4.md``, cited by section):

* **Link** (section 1): HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER from a supervising task on the
  event loop (it stops when the loop stops). The autopilot is the sender of the first heartbeat whose
  ``autopilot`` field is not MAV_AUTOPILOT_INVALID: a ground station, router or another companion is
  never the target, and once chosen the target does not change. ``connected`` means a target heartbeat
  arrived within ``heartbeat_timeout_s``; the link is ``lost`` after that and ``ok`` again when
  heartbeats return (both logged). Packets from anyone else are counted and dropped.
* **The autopilot's address is locked** (issue 13): the autopilot is the (address, system id, component
  id) of its first heartbeat: on ``udpin`` the UDP source of that heartbeat, on ``udpout`` the configured
  address (the connected socket receives from nothing else), on serial the port. Setpoints, commands
  and TIMESYNC answers go to that address only. A packet carrying the autopilot's ids from any other
  address is spoofed (or a second, misconfigured link): it is dropped, counted (``spoofed_packets``),
  logged as ``mavlink_spoofed_source`` at most once per PROBLEM_LOG_INTERVAL_S (address, ids, message,
  count), reported through :attr:`MavlinkAutopilot.event_sink`, and makes the health DEGRADED while
  such packets keep coming (SPOOF_HEALTH_WINDOW_S); it never re-targets the stream and never feeds the
  attitude, thrust, status, mode, landed state, command ACKs, parameters or TIMESYNC. Packets from the
  locked address with other ids are handled as from anyone else (counted as foreign; a ground
  station's heartbeat is never the target). Release rule: the lock moves only when the locked address
  has sent no heartbeat (the link is lost, logged) and no packet at all with the autopilot's ids for
  ``heartbeat_timeout_s`` AND then a heartbeat with the autopilot's ids arrives from a new address (PX4
  rebooted onto a new port, a router restarted): logged ``autopilot_address_moved`` and counted
  (``address_changes``); never while the locked source is alive. Only MAVLink 2 signing
  (``signing_key_file``) stops a spoofer that speaks first or during a link loss; ``teleopd doctor``
  warns when a UDP link runs unsigned.
* **In** (sections 2, 5): HEARTBEAT -> armed (base_mode bit 128) and the PX4 mode name
  (:mod:`drivers.mavlink.px4_modes`); ATTITUDE -> :meth:`latest_attitude` (the controller's phi);
  ATTITUDE_TARGET -> the reading's ``thrust_normalized`` (the collective thrust PX4 flies, whatever
  mode flies it: what a bumpless take-over needs; asked at ``attitude_target_rate_hz``, NaN when older
  than ``thrust_max_age_s``); HIGHRES_IMU -> the reading's ``specific_force_m_s2`` (the accelerometer's
  specific force, body FRD -> FLU, for the extraction detector's velocity; asked at ``imu_rate_hz``,
  None when older than ``imu_max_age_s``, and unused with ``imu_rate_hz`` 0; a value that is not finite or
  beyond 16 g is counted in ``imu_rejected`` and logged at a bounded rate); EXTENDED_SYS_STATE ->
  ``status().landed_state``;
  ATTITUDE_QUATERNION, LOCAL_POSITION_NED, BATTERY_STATUS when present; STATUSTEXT to the log at a
  bounded rate, and kept as the reason for a refused command; the autopilot's TIMESYNC requests are
  answered on the daemon clock (section 7), so PX4 can map the mocap poses' capture stamps. Every
  reading is converted to teleopd's frames (:mod:`drivers.mavlink.frames`) and stamped with its
  arrival time on the daemon clock (the link latency, well under a millisecond on USB or loopback,
  is not subtracted).
* **Out** (sections 4, 5, 7): SET_ATTITUDE_TARGET only from :meth:`send_setpoint`, i.e. only by a
  control tick that ran on fresh inputs: no timer ever re-sends an old setpoint, so when teleopd stalls
  PX4's offboard-loss failsafe (COM_OF_LOSS_T) takes over. Body rates FLU -> FRD, type_mask 128
  (attitude ignored), thrust clamped to [0, 1]; a non-finite setpoint is dropped and counted. The
  mocap pose to EKF2 with :meth:`send_mocap_pose` (ODOMETRY or VISION_POSITION_ESTIMATE).
* **Commands** (section 3), only when the operator asks (:meth:`command`): COMMAND_LONG retried with
  ``confirmation`` incremented until COMMAND_ACK or ``command_retries`` tries of
  ``command_timeout_s``; an accepted command is then confirmed from the next heartbeats (PX4 ACKs a
  malformed mode request as accepted and changes nothing). The result says accepted / denied (with
  PX4's STATUSTEXT reason) / timeout / unsupported, and both the request and its result are logged.
  teleopd never arms or changes mode by itself.
* **Mode loss**: when PX4 leaves OFFBOARD by itself while armed (failsafe, RC override), the driver
  logs ``autopilot_mode_lost``, reports DEGRADED health and ``offboard_under_control`` False: teleopd
  is no longer steering. The control tick's setpoints still go out (PX4 ignores them outside OFFBOARD;
  they are the stream PX4 wants to see before the operator may re-enter OFFBOARD); meanwhile the
  daemon's reference follows the vehicle (``ControlCore.follow_vehicle``), so they hold it where it is.
* **Stop** (:meth:`close`): the configured stop action (hold or land) is commanded only when the
  autopilot is armed in OFFBOARD under teleopd's control; otherwise nothing is sent.

The parts, one file each: this module is the driver itself (its state, open/close, the port's
readings, setpoints and mocap out, health and statistics); ``partner`` (the link partner and the
receive gate), ``telemetry`` (each message into the readings), ``commands`` (operator commands) and
``requests`` (stream rates, parameters, one-off messages) are its base classes; ``readings`` holds
the extra reading records.

Not thread-safe: every method runs on the event loop. The sync methods never block.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
from collections import deque
from collections.abc import Callable
from typing import Any

import structlog
from pymavlink.dialects.v20 import common as mavlink

from drivers.mavlink.commands import _NAN, AutopilotCommands
from drivers.mavlink.frames import (
    WorldFrame,
    body_flu_to_frd,
    quaternion_to_euler_zyx,
    quaternion_world_to_px4,
    vector_world_to_px4,
)
from drivers.mavlink.link import MavlinkLink
from drivers.mavlink.partner import LinkPartner
from drivers.mavlink.readings import (
    AutopilotIdentity,
    BatteryReading,
    LocalPositionReading,
    QuaternionReading,
    _address_text,
    _finite,
)
from drivers.mavlink.requests import _US_PER_S, AutopilotRequests
from drivers.mavlink.settings import MavlinkSettings, MocapMessage
from drivers.mavlink.telemetry import TelemetryIntake
from drivers.mavlink.throttle import LogThrottle, RateBudget
from teleopd.clock import MonotonicClock
from teleopd.messages import (
    AttitudeReading,
    AttitudeSetpoint,
    AutopilotStatus,
    DeviceHealth,
    HealthState,
    LandedState,
    MocapPose,
)
from teleopd.ports import Clock
from teleopd.types import float_list

_log = structlog.get_logger("teleopd.mavlink")

SETPOINT_TYPE_MASK = mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
"""SET_ATTITUDE_TARGET type_mask 128: body rates + thrust, attitude ignored (section 5)."""
_IDENTITY_Q = (1.0, 0.0, 0.0, 0.0)
"""The (ignored) attitude field of a body-rate setpoint: the identity quaternion (w, x, y, z)."""
_UINT32_MOD = 1 << 32
"""``time_boot_ms`` is uint32: wraps after 49.7 days."""
_MS_PER_S = 1000.0
STATUSTEXT_KEPT = 32
"""Recent STATUSTEXTs kept to explain a refusal."""
STATUSTEXT_LOG_RATE_PER_S = 5.0
STATUSTEXT_LOG_BURST = 20
"""STATUSTEXT log budget: bursts of 20 lines (PX4's boot and preflight messages), then 5 per second."""
PROBLEM_LOG_INTERVAL_S = 5.0
"""A repeating problem (dropped setpoint, foreign packet) is logged at most once per this interval [s]."""
SPOOF_HEALTH_WINDOW_S = 5.0
"""The health stays DEGRADED for this long after the last spoofed packet [s] (as long as the log's
interval, so every ``mavlink_spoofed_source`` line has a DEGRADED health beside it)."""
CLOSE_COMMAND_BUDGET_S = 1.5
"""Longest the stop command may take inside :meth:`close` [s]: the daemon gives close() 2 s."""
_UNKNOWN_COVARIANCE = (_NAN,) + (0.0,) * 20
"""A MAVLink 21-element covariance whose first element is NaN: "unknown" (section 7)."""


_OK = DeviceHealth(HealthState.OK)
_CLOSED = DeviceHealth(HealthState.LOST, "closed")
_PX4_CRITICAL = DeviceHealth(
    HealthState.DEGRADED, "PX4 reports system_status CRITICAL (armed in a failsafe): see its STATUSTEXT"
)


class MavlinkAutopilot(LinkPartner, TelemetryIntake, AutopilotCommands, AutopilotRequests):
    """PX4 over MAVLink 2 as the :class:`teleopd.ports.Autopilot` port (see the module docstring).

    ``device`` is the config device name (``autopilot``), used in errors and logs; ``settings`` from
    :func:`drivers.mavlink.settings.parse_mavlink_settings`; ``clock`` the daemon clock (the
    :class:`teleopd.clock.MonotonicClock` for real I/O: command timeouts are awaited on the event loop).
    """

    def __init__(self, device: str, settings: MavlinkSettings, clock: Clock) -> None:
        self.name = device
        self.settings = settings
        self._clock = clock
        self._frame: WorldFrame = settings.world_frame
        self.link = MavlinkLink(
            device=device,
            url=settings.url,
            endpoint=settings.endpoint,
            system_id=settings.system_id,
            component_id=settings.component_id,
            clock=clock,
            handler=self._on_message,
            signing_key=settings.signing_key,
        )
        self._mav = self.link.mav
        self._open = False
        self._closed = False
        # The target autopilot and what its heartbeats say.
        self._target: tuple[int, int] | None = None
        self._target_address: Any = None
        """Where the target's first heartbeat came from (the UDP address; None on serial): the lock."""
        self._target_heard_s: float | None = None
        """When the locked address last sent anything with the target's ids [s] (the release rule)."""
        self._last_spoof: tuple[float, Any, int, int, str] | None = None
        """The newest spoofed packet: (arrival [s], source address, system id, component id, message)."""
        self.event_sink: Callable[[str, str, bool], None] | None = None
        """Set by the owner (the daemon's ``record_event``) to put the driver's security events
        (``mavlink_spoofed_source`` once per log interval, ``autopilot_address_moved``) on ``/events``:
        ``sink(event, detail, ok)``. None: logged only. Must not block."""
        self.identity: AutopilotIdentity | None = None
        self._last_heartbeat_s: float | None = None
        self._armed = False
        self._mode = ""
        self._system_status = 0
        self._was_connected = False
        self._connected_since_s = 0.0
        """When the current connection began [s] (the grace for the first ATTITUDE after it)."""
        self._heartbeat_seen = asyncio.Event()
        self._heartbeat_waiters: list[asyncio.Future[None]] = []
        # Mode loss: the mode teleopd last asked for, and the loss being reported (None: none).
        self._requested_modes: tuple[str, ...] = ()
        self._mode_lost: str | None = None
        # Readings.
        self._attitude: AttitudeReading | None = None
        self._quaternion: QuaternionReading | None = None
        self._local_position: LocalPositionReading | None = None
        self._battery: BatteryReading | None = None
        self._thrust: tuple[float, float] | None = None
        """The newest ATTITUDE_TARGET: (arrival [s], collective thrust [0, 1])."""
        self._imu: tuple[float, tuple[float, float, float]] | None = None
        """The newest HIGHRES_IMU: (arrival [s], specific force in body FLU [m/s^2])."""
        self._landed: tuple[float, LandedState] | None = None
        """The newest EXTENDED_SYS_STATE: (arrival [s], landed state)."""
        # Out.
        self._last_setpoint_s: float | None = None
        self._mocap_reset_counter = 0
        self._mocap_tracking_lost = False
        self.offboard_loss_timeout_s: float | None = None
        """COM_OF_LOSS_T as read from the autopilot at connect time [s] (None until answered)."""
        self.offboard_loss_action: int | None = None
        """COM_OBL_RC_ACT as read from the autopilot at connect time (None until answered)."""
        # Commands, params, messages requested.
        self._command_lock = asyncio.Lock()
        self._ack_waiters: dict[int, list[asyncio.Queue[Any]]] = {}
        self._param_waiters: dict[str, list[asyncio.Future[float | int]]] = {}
        self._message_waiters: dict[int, list[asyncio.Future[Any]]] = {}
        self._statustexts: deque[tuple[float, int, str]] = deque(maxlen=STATUSTEXT_KEPT)
        self._statustext_event = asyncio.Event()
        # Tasks the driver owns (cancelled by close()).
        self._supervisor: asyncio.Task[None] | None = None
        self._connect_task: asyncio.Task[None] | None = None
        # Logging budgets.
        self._throttle = LogThrottle(clock, PROBLEM_LOG_INTERVAL_S)
        self._statustext_budget = RateBudget(clock, STATUSTEXT_LOG_RATE_PER_S, STATUSTEXT_LOG_BURST)
        # Counters (read them; never reset).
        self.setpoints_sent = 0
        self.setpoints_unsent = 0
        self.setpoints_nonfinite = 0
        self.setpoints_thrust_clamped = 0
        self.mocap_sent = 0
        self.mocap_dropped = 0
        self.attitude_received = 0
        self.imu_received = 0
        self.imu_rejected = 0
        self.telemetry_invalid = 0
        self.foreign_packets = 0
        self.spoofed_packets = 0
        self.address_changes = 0
        self.packets_before_target = 0
        self.non_autopilot_heartbeats = 0
        self.statustexts_received = 0
        self.timesync_answered = 0
        self._stamp_offset_s = clock.host_monotonic_offset_s if isinstance(clock, MonotonicClock) else 0.0
        """Added to daemon-clock times sent to PX4 (mocap ``time_usec``, TIMESYNC ``tc1``): on the real clock
        they go out on the host's CLOCK_MONOTONIC, so a restarted daemon does not jump the clock PX4 keeps
        its TIMESYNC offset to."""
        self.heartbeats_sent = 0
        self.mode_losses = 0
        self.link_losses = 0
        self._handlers: dict[int, Callable[[Any, float], None]] = {
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._on_attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._on_attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._on_local_position,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._on_battery,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET: self._on_attitude_target,
            mavlink.MAVLINK_MSG_ID_HIGHRES_IMU: self._on_highres_imu,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._on_extended_sys_state,
            mavlink.MAVLINK_MSG_ID_STATUSTEXT: self._on_statustext,
            mavlink.MAVLINK_MSG_ID_COMMAND_ACK: self._on_command_ack,
            mavlink.MAVLINK_MSG_ID_PARAM_VALUE: self._on_param_value,
            mavlink.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
        }

    # =========================================================================================
    # Lifecycle
    # =========================================================================================
    async def open(self) -> None:
        """Open the link, start the 1 Hz heartbeat, and wait up to ``heartbeat_timeout_s`` for the
        autopilot's first heartbeat. Raises DriverInitError when the socket or port cannot be opened;
        an autopilot that has not answered yet is not an error (logged; ``health()`` says LOST until it
        does, and the link keeps listening). Idempotent."""
        if self._open:
            return
        if self._closed:
            raise RuntimeError(f"{self.name}: open() after close(); make a new driver")
        await self.link.open()
        self._open = True
        self._supervisor = asyncio.create_task(self._supervise(), name=f"{self.name}:mavlink-supervisor")
        try:
            async with asyncio.timeout(self.settings.heartbeat_timeout_s):
                await self._heartbeat_seen.wait()
        except TimeoutError:
            _log.warning(
                "autopilot_not_found_yet",
                device=self.name,
                url=self.settings.url,
                waited_s=self.settings.heartbeat_timeout_s,
                hint=self._no_heartbeat_hint(),
            )

    async def close(self) -> None:
        """Command the stop action when teleopd is steering (armed, OFFBOARD, streaming), then stop the
        tasks and release the link. Otherwise sends no command. Idempotent; bounded by
        CLOSE_COMMAND_BUDGET_S plus the link's close."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._open and self._under_control(self._clock.now()):
                action = self.settings.stop_action.value
                try:
                    async with asyncio.timeout(CLOSE_COMMAND_BUDGET_S):
                        await self._run_command(action, confirm=False, reason="stop")
                except TimeoutError:
                    _log.error(
                        "autopilot_stop_command_unanswered",
                        device=self.name,
                        command=action,
                        budget_s=CLOSE_COMMAND_BUDGET_S,
                        hint="PX4's offboard-loss failsafe (COM_OF_LOSS_T, COM_OBL_RC_ACT) takes over",
                    )
            else:
                _log.info(
                    "autopilot_stop_no_command",
                    device=self.name,
                    armed=self._armed,
                    mode=self._mode,
                    connected=self._connected(self._clock.now()),
                )
        finally:
            for task in (self._connect_task, self._supervisor):
                if task is not None and not task.done():
                    task.cancel()
                    with contextlib.suppress(asyncio.CancelledError, Exception):
                        await task
            self._fail_waiters()
            await self.link.close()
            self._open = False
            _log.info("autopilot_closed", device=self.name, **self.statistics())

    def _fail_waiters(self) -> None:
        # Wake a command waiting for a confirming heartbeat: it sees the driver closed and returns.
        for hb in self._heartbeat_waiters:
            if not hb.done():
                hb.set_result(None)
        self._heartbeat_waiters.clear()

    # =========================================================================================
    # The port: readings, setpoints, status, health
    # =========================================================================================
    def latest_attitude(self) -> AttitudeReading | None:
        """The newest ATTITUDE as ZYX Euler (roll, pitch, yaw) [rad] of body FLU in W and body rates FLU
        [rad/s], stamped on arrival; None before the first one. A stale reading keeps its old stamp
        (its age grows). ``thrust_normalized`` is the collective thrust [0, 1] of the newest
        ATTITUDE_TARGET (what PX4's controllers fly in any mode) when that arrived at most
        ``thrust_max_age_s`` before the reading (or after it), else NaN: none yet, or PX4 stopped
        sending it (PX4 publishes no attitude setpoint while it flies teleopd's body rates in OFFBOARD,
        so there its ATTITUDE_TARGET may stop). ``specific_force_m_s2`` is the newest HIGHRES_IMU's
        accelerometer reading in body FLU [m/s^2] (level hover about (0, 0, +9.81)) by the same rule with
        ``imu_max_age_s``, else None (none yet, PX4 stopped sending it, or ``imu_rate_hz`` 0). Never
        blocks; safe in the hot loop."""
        return self._attitude

    def latest_quaternion(self) -> QuaternionReading | None:
        """The newest ATTITUDE_QUATERNION in W (None if PX4 sends none). Safe in the hot loop."""
        return self._quaternion

    def latest_local_position(self) -> LocalPositionReading | None:
        """The newest LOCAL_POSITION_NED converted to W (None if none). Safe in the hot loop."""
        return self._local_position

    def latest_battery(self) -> BatteryReading | None:
        """The newest BATTERY_STATUS (None if none). Safe in the hot loop."""
        return self._battery

    async def send_setpoint(self, setpoint: AttitudeSetpoint) -> None:
        """Send one SET_ATTITUDE_TARGET now: body rates (b, FLU -> FRD) [rad/s] and
        ``thrust_normalized`` clamped to [0, 1]; attitude ignored (type_mask 128). Called only by a
        control tick that ran on fresh inputs. A non-finite rate or thrust is dropped and counted;
        a packet the link cannot send yet (no peer, no signing timestamp) is counted. Never blocks;
        safe in the hot loop (~30 us)."""
        self.send_setpoint_nowait(setpoint)

    def send_setpoint_nowait(self, setpoint: AttitudeSetpoint) -> bool:
        """:meth:`send_setpoint` as a plain call; True when the packet went out."""
        try:
            rates = float_list(setpoint.body_rate_rad_s)
            thrust = float(setpoint.thrust_normalized)
            valid = len(rates) == 3 and _finite(rates[0], rates[1], rates[2], thrust)
        except (TypeError, ValueError):  # a wrongly shaped array: as bad as a NaN
            valid = False
        if not valid:
            self.setpoints_nonfinite += 1
            self._problem("autopilot_setpoint_dropped", reason="non-finite body rate or thrust")
            return False
        if thrust < 0.0 or thrust > 1.0:
            thrust = 0.0 if thrust < 0.0 else 1.0
            self.setpoints_thrust_clamped += 1
        roll_rate, pitch_rate, yaw_rate = body_flu_to_frd(rates)
        now = self._clock.now()
        target_system, target_component = self._target_ids()
        msg = self._mav.set_attitude_target_encode(
            int(now * _MS_PER_S) % _UINT32_MOD,
            target_system,
            target_component,
            SETPOINT_TYPE_MASK,
            _IDENTITY_Q,
            roll_rate,
            pitch_rate,
            yaw_rate,
            thrust,
        )
        if self.link.send(msg):
            self.setpoints_sent += 1
            self._last_setpoint_s = now
            return True
        self.setpoints_unsent += 1
        return False

    def send_mocap_pose(self, pose: MocapPose) -> None:
        """Send one mocap pose to PX4's EKF2 now (ODOMETRY or VISION_POSITION_ESTIMATE, per config).

        ``pose`` is in W (position [m], quaternion (w, x, y, z) of body FLU in W), converted here to
        PX4's local frame (LOCAL_FRD for ``world_frame: flu``, LOCAL_NED for ``enu``) and body FRD;
        stamped with its capture time ``stamp_s`` in microseconds, on the host's CLOCK_MONOTONIC when the
        daemon runs on the real clock (the clock the driver's TIMESYNC answers use: PX4 maps the stamp
        through TIMESYNC when that has converged, else stamps on arrival: set EKF2_EV_DELAY to the
        mocap-to-PX4 latency). Velocity and covariances are sent as unknown (NaN). A pose that is
        not tracking-valid or not finite is dropped and counted; the first pose after such a gap
        increments ``reset_counter`` (the pose may jump). Never blocks; safe in the mocap loop.
        """
        if not pose.tracking_valid:
            self.mocap_dropped += 1
            self._mocap_tracking_lost = True
            return
        try:
            p = float_list(pose.position_m)
            q = float_list(pose.quaternion_wxyz)
            valid = len(p) == 3 and len(q) == 4 and _finite(*p, *q) and math.isfinite(pose.stamp_s)
        except (TypeError, ValueError):  # a wrongly shaped array: as bad as a NaN
            valid = False
        if not valid:
            self.mocap_dropped += 1
            self._mocap_tracking_lost = True
            self._problem("autopilot_mocap_dropped", reason="non-finite pose")
            return
        if self._mocap_tracking_lost:
            self._mocap_reset_counter = (self._mocap_reset_counter + 1) % 256
            self._mocap_tracking_lost = False
        frame = self._frame
        x, y, z = vector_world_to_px4(p, frame)
        q_px4 = quaternion_world_to_px4(q, frame)
        usec = max(0, int((pose.stamp_s + self._stamp_offset_s) * _US_PER_S))
        msg: Any
        if self.settings.mocap_message is MocapMessage.ODOMETRY:
            pose_frame = (
                mavlink.MAV_FRAME_LOCAL_FRD if frame is WorldFrame.FLU else mavlink.MAV_FRAME_LOCAL_NED
            )
            msg = self._mav.odometry_encode(
                usec,
                pose_frame,
                mavlink.MAV_FRAME_BODY_FRD,
                x,
                y,
                z,
                q_px4,
                _NAN,
                _NAN,
                _NAN,
                _NAN,
                _NAN,
                _NAN,
                _UNKNOWN_COVARIANCE,
                _UNKNOWN_COVARIANCE,
                self._mocap_reset_counter,
                mavlink.MAV_ESTIMATOR_TYPE_VISION,
                0,
            )
        else:
            roll, pitch, yaw = quaternion_to_euler_zyx(q_px4)
            msg = self._mav.vision_position_estimate_encode(
                usec, x, y, z, roll, pitch, yaw, _UNKNOWN_COVARIANCE, self._mocap_reset_counter
            )
        if self.link.send(msg):
            self.mocap_sent += 1
        else:
            self.mocap_dropped += 1

    def status(self) -> AutopilotStatus:
        """Link and flight state now: connected (a target heartbeat within ``heartbeat_timeout_s``),
        armed, PX4 mode name (``""`` before the first heartbeat; the last known values while lost),
        heartbeat age [s] (None before the first), whether teleopd is steering, and the landed state
        from EXTENDED_SYS_STATE (:meth:`_landed_state`). Never blocks."""
        now = self._clock.now()
        last = self._last_heartbeat_s
        age = None if last is None else now - last
        connected = self._connected(now)
        return AutopilotStatus(
            stamp_s=now,
            connected=connected,
            armed=self._armed,
            mode=self._mode,
            heartbeat_age_s=age,
            offboard_under_control=self._under_control(now),
            landed_state=self._landed_state(now),
        )

    def _landed_state(self, now: float) -> LandedState:
        """The newest EXTENDED_SYS_STATE's landed state; UNKNOWN before the first one or when it is
        older than ``heartbeat_timeout_s`` (PX4 streams it at 5 Hz on its onboard link)."""
        landed = self._landed
        if landed is None or now - landed[0] > self.settings.heartbeat_timeout_s:
            return LandedState.UNKNOWN
        return landed[1]

    def health(self) -> DeviceHealth:
        """OK; LOST (closed, no autopilot heartbeat yet, or none for ``heartbeat_timeout_s``);
        DEGRADED (PX4 left OFFBOARD by itself, PX4 in a failsafe (system_status CRITICAL), packets with
        the autopilot's ids from another address within SPOOF_HEALTH_WINDOW_S, or heartbeats but no
        ATTITUDE). Safe in the hot loop."""
        if not self._open:
            return _CLOSED
        now = self._clock.now()
        last = self._last_heartbeat_s
        timeout = self.settings.heartbeat_timeout_s
        if last is None:
            return DeviceHealth(
                HealthState.LOST,
                f"no autopilot heartbeat yet on {self.settings.url}; {self._no_heartbeat_hint()}",
            )
        if now - last > timeout:
            return DeviceHealth(
                HealthState.LOST,
                f"no heartbeat from the autopilot for {now - last:.1f} s on {self.settings.url} "
                f"(limit {timeout} s): check the cable or network and that PX4 is running",
            )
        if self._mode_lost is not None:
            return DeviceHealth(HealthState.DEGRADED, self._mode_lost)
        if self._system_status == mavlink.MAV_STATE_CRITICAL:
            return _PX4_CRITICAL
        spoof = self._last_spoof
        if spoof is not None and now - spoof[0] <= SPOOF_HEALTH_WINDOW_S:
            return DeviceHealth(
                HealthState.DEGRADED,
                f"packets with the autopilot's ids (system {spoof[2]}, component {spoof[3]}) from "
                f"{_address_text(spoof[1])}, not the autopilot's {_address_text(self._target_address)}: "
                f"dropped ({self.spoofed_packets} so far); a spoofer or a second link on the network: "
                "find the sender, and enable MAVLink 2 signing (devices.autopilot.signing_key_file)",
            )
        att = self._attitude
        newest = self._connected_since_s if att is None else max(att.stamp_s, self._connected_since_s)
        if now - newest > timeout:
            return DeviceHealth(
                HealthState.DEGRADED,
                f"heartbeats but no ATTITUDE for over {timeout} s: check the link's stream "
                "(MAV_x_MODE Onboard, attitude_rate_hz)",
            )
        return _OK

    def statistics(self) -> dict[str, int]:
        """Counters of the driver and its link (for diagnostics and the closing log line)."""
        s = self.link.stats
        return {
            "setpoints_sent": self.setpoints_sent,
            "setpoints_unsent": self.setpoints_unsent,
            "setpoints_nonfinite": self.setpoints_nonfinite,
            "setpoints_thrust_clamped": self.setpoints_thrust_clamped,
            "mocap_sent": self.mocap_sent,
            "mocap_dropped": self.mocap_dropped,
            "attitude_received": self.attitude_received,
            "imu_received": self.imu_received,
            "imu_rejected": self.imu_rejected,
            "telemetry_invalid": self.telemetry_invalid,
            "heartbeats_sent": self.heartbeats_sent,
            "foreign_packets": self.foreign_packets,
            "spoofed_packets": self.spoofed_packets,
            "address_changes": self.address_changes,
            "packets_before_target": self.packets_before_target,
            "non_autopilot_heartbeats": self.non_autopilot_heartbeats,
            "statustexts_received": self.statustexts_received,
            "timesync_answered": self.timesync_answered,
            "link_losses": self.link_losses,
            "mode_losses": self.mode_losses,
            "packets_received": s.packets_received,
            "packets_sent": s.packets_sent,
            "malformed": s.malformed,
            "bad_signature": s.bad_signature,
            "unknown_messages": s.unknown_messages,
            "handler_errors": s.handler_errors,
            "send_dropped": s.send_dropped,
            "unsent_no_peer": s.unsent_no_peer,
            "unsent_signing": s.unsent_signing,
            "io_errors": s.io_errors,
        }

    # -- logging ------------------------------------------------------------------------------
    def _problem(self, event: str, **fields: Any) -> None:
        held = self._throttle.allow(event)
        if held is not None:
            _log.warning(event, device=self.name, held=held, **fields)
