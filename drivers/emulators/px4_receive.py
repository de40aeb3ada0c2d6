"""The PX4 emulator's receiving side: datagrams -> MAVLink messages -> the handler of each (what PX4 does
with a setpoint, a command, a mode change, a parameter request, FTP, PING, TIMESYNC and mocap input).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import structlog
from pymavlink.dialects.v20 import common as mav

from drivers.emulators.px4_commander import (
    ACCEPTED,
    DENIED,
    FAILED,
    INFO,
    UNSUPPORTED,
    CommandOutcome,
    StatusText,
)
from drivers.emulators.px4_options import MAX_STREAM_RATE_HZ
from drivers.emulators.px4_protocol import (
    OFFBOARD,
    normalized_quaternion,
    param_from_wire,
    param_id_text,
    param_to_wire,
    quaternion_from_euler,
    quaternion_world_wire,
)
from drivers.emulators.px4_records import CommandRecord, MocapRecord, SetpointRecord, TimesyncEstimate

if TYPE_CHECKING:
    pass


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


_log = structlog.get_logger("teleopd.emulate.px4")


class Px4Receiver:
    """How :class:`~drivers.emulators.px4.Px4Emulator` takes each datagram: parsing, the partner, addressing,
    and one handler per message (setpoints, commands, modes, parameters, FTP, PING, TIMESYNC, mocap).

    A part of ``Px4Emulator`` (its base class): it reads and updates the emulator's state set up in
    ``Px4Emulator.__init__``; not usable alone.
    """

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


_HANDLERS: dict[int, Callable[[Px4Receiver, Any, float], None]] = {
    mav.MAVLINK_MSG_ID_HEARTBEAT: Px4Receiver._on_heartbeat,
    mav.MAVLINK_MSG_ID_PING: Px4Receiver._on_ping,
    mav.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: Px4Receiver._on_file_transfer_protocol,
    mav.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: Px4Receiver._on_set_attitude_target,
    mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: Px4Receiver._on_set_position_target,
    mav.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: Px4Receiver._on_set_position_target,
    mav.MAVLINK_MSG_ID_COMMAND_LONG: Px4Receiver._on_command_long,
    mav.MAVLINK_MSG_ID_COMMAND_INT: Px4Receiver._on_command_int,
    mav.MAVLINK_MSG_ID_SET_MODE: Px4Receiver._on_set_mode,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_READ: Px4Receiver._on_param_request_read,
    mav.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: Px4Receiver._on_param_request_list,
    mav.MAVLINK_MSG_ID_PARAM_SET: Px4Receiver._on_param_set,
    mav.MAVLINK_MSG_ID_TIMESYNC: Px4Receiver._on_timesync,
    mav.MAVLINK_MSG_ID_ODOMETRY: Px4Receiver._on_odometry,
    mav.MAVLINK_MSG_ID_VISION_POSITION_ESTIMATE: Px4Receiver._on_vision_position_estimate,
    mav.MAVLINK_MSG_ID_ATT_POS_MOCAP: Px4Receiver._on_att_pos_mocap,
}
"""Message id -> handler; anything else is counted as unhandled."""
