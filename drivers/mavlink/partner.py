"""The MAVLink driver's link partner: heartbeats in and out, target selection and the address lock,
spoof handling, the connection and flight-state events (fact sheet section 1, issue 13).
"""

from __future__ import annotations

import asyncio
from typing import Any

import structlog
from pymavlink.dialects.v20 import common as mavlink

from drivers.mavlink import px4_modes
from drivers.mavlink.readings import AutopilotIdentity, _address_text, _enum_name

_STATUS_ACTIVE = mavlink.MAV_STATE_ACTIVE

DEFAULT_OFFBOARD_LOSS_TIMEOUT_S = 1.0
"""PX4's COM_OF_LOSS_T default [s] (section 4), used until the parameter has been read."""

# -- protocol constants (fact sheet sections noted) --------------------------------------------
HEARTBEAT_PERIOD_S = 1.0
"""Companion heartbeat period [s] (section 1: 1 Hz)."""

SUPERVISE_PERIOD_S = 0.1
"""Period of the supervising task [s]: heartbeat due?, link lost?, serial port back? (10 Hz, so a
link loss is logged within 0.1 s of ``heartbeat_timeout_s``)."""

_log = structlog.get_logger("teleopd.mavlink")


class LinkPartner:
    """Who the autopilot is and whether it is there: the heartbeat out, the first autopilot heartbeat
    as the target, the address lock and its release, spoofed packets, the connection and flight-state
    events, and the gate every received message passes (module docstring of
    :mod:`drivers.mavlink.autopilot`, *Link* and *The autopilot's address is locked*).

    A part of :class:`~drivers.mavlink.autopilot.MavlinkAutopilot` (its base class): it uses the
    driver's state set up in ``MavlinkAutopilot.__init__``; not usable alone.
    """

    # -- derived state ------------------------------------------------------------------------
    def _connected(self, now: float) -> bool:
        last = self._last_heartbeat_s
        return self._open and last is not None and now - last <= self.settings.heartbeat_timeout_s

    def _under_control(self, now: float) -> bool:
        """Armed in OFFBOARD, connected, and teleopd's setpoints going out within COM_OF_LOSS_T."""
        last_sp = self._last_setpoint_s
        loss_s = self.offboard_loss_timeout_s or DEFAULT_OFFBOARD_LOSS_TIMEOUT_S
        return (
            self._armed
            and self._mode == px4_modes.OFFBOARD
            and self._mode_lost is None
            and self._connected(now)
            and last_sp is not None
            and now - last_sp <= loss_s
        )

    def _target_ids(self) -> tuple[int, int]:
        """Where setpoints and commands go: the target's ids, or (own system id, autopilot component 1)
        before the autopilot is known (a fixed-peer link can stream from start-up)."""
        t = self._target
        return t if t is not None else (self.settings.system_id, mavlink.MAV_COMP_ID_AUTOPILOT1)

    def _no_heartbeat_hint(self) -> str:
        return (
            "check that PX4 runs and sends to this link (SITL: port 14540; serial: MAV_x_CONFIG, "
            "MAV_x_MODE Onboard, the baud rate) and that nothing else holds the port"
        )

    # =========================================================================================
    # Supervision: heartbeat out, link-loss detection, serial reopen
    # =========================================================================================
    async def _supervise(self) -> None:
        clock = self._clock
        next_tick = clock.now()
        next_heartbeat = next_tick
        while True:
            now = clock.now()
            try:
                if now >= next_heartbeat:
                    self._send_heartbeat()
                    next_heartbeat += HEARTBEAT_PERIOD_S
                    if next_heartbeat <= now:  # we were stalled: no burst of heartbeats
                        next_heartbeat = now + HEARTBEAT_PERIOD_S
                self._check_link(now)
                self.link.maintain()
            except Exception as exc:  # never let supervision die on one bad step
                self._problem("autopilot_supervisor_error", error=repr(exc))
            next_tick += SUPERVISE_PERIOD_S
            if next_tick <= now:
                next_tick = now + SUPERVISE_PERIOD_S
            await clock.sleep_until(next_tick)

    def _send_heartbeat(self) -> None:
        msg = self._mav.heartbeat_encode(
            mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, _STATUS_ACTIVE
        )
        if self.link.send(msg):
            self.heartbeats_sent += 1

    def _check_link(self, now: float) -> None:
        if self._was_connected and not self._connected(now):
            self._was_connected = False
            self.link_losses += 1
            last = self._last_heartbeat_s
            _log.warning(
                "autopilot_link_lost",
                device=self.name,
                url=self.settings.url,
                heartbeat_age_s=None if last is None else round(now - last, 3),
                armed=self._armed,
                mode=self._mode,
                hint="PX4's offboard-loss failsafe acts if the setpoints do not get through",
            )

    # =========================================================================================
    # Receiving
    # =========================================================================================
    def _on_message(self, msg: Any, arrival_s: float, source: Any) -> None:
        msg_id = msg.get_msgId()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if src == self._target:
            if source == self._target_address:
                self._target_heard_s = arrival_s
            elif not self._may_move(msg, arrival_s):
                self._on_spoofed(msg, src, source, arrival_s)
                return
            else:
                self._move_target(source, arrival_s)
                self._target_heard_s = arrival_s
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            self._on_heartbeat(msg, src, arrival_s, source)
            return
        if src != self._target:
            if self._target is None:
                self.packets_before_target += 1  # maybe the autopilot's, before its first heartbeat
            else:
                self.foreign_packets += 1
            return
        handler = self._handlers.get(msg_id)
        if handler is not None:
            handler(msg, arrival_s)
        waiters = self._message_waiters.get(msg_id)
        if waiters:
            for f in waiters:
                if not f.done():
                    f.set_result(msg)

    def _on_heartbeat(self, msg: Any, src: tuple[int, int], t: float, source: Any) -> None:
        if self._target is None:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                self.non_autopilot_heartbeats += 1
                self._problem(
                    "autopilot_ignoring_non_autopilot_heartbeat",
                    system_id=src[0],
                    component_id=src[1],
                    mav_type=_enum_name("MAV_TYPE", msg.type, "MAV_TYPE_"),
                )
                return
            self._select_target(msg, src, source)
        elif src != self._target:
            if msg.autopilot == mavlink.MAV_AUTOPILOT_INVALID:
                self.non_autopilot_heartbeats += 1
            else:
                self.foreign_packets += 1
                self._problem("autopilot_second_autopilot_ignored", system_id=src[0], component_id=src[1])
            return
        connected_before = self._connected(t)
        if not connected_before:
            # A loss the supervisor has not noticed yet is still a loss: checked before the heartbeat's
            # time is taken (after it, the link would look connected and the loss go unlogged).
            self._check_link(t)
        armed = px4_modes.is_armed(msg.base_mode)
        mode = px4_modes.decode_px4_mode(msg.custom_mode)
        previous_armed, previous_mode = self._armed, self._mode
        self._last_heartbeat_s = t
        self._armed = armed
        self._mode = mode
        self._system_status = int(msg.system_status)
        if not connected_before:
            self._on_connected(t)
        if armed != previous_armed or mode != previous_mode:
            self._on_flight_state_change(previous_armed, previous_mode, armed, mode)
        self._heartbeat_seen.set()
        if self._heartbeat_waiters:
            for f in self._heartbeat_waiters:
                if not f.done():
                    f.set_result(None)
            self._heartbeat_waiters.clear()

    def _may_move(self, msg: Any, t: float) -> bool:
        """The lock release rule: a packet with the target's ids from another address may move the lock
        only if it is an autopilot heartbeat, the link is lost (no heartbeat from the locked address for
        ``heartbeat_timeout_s``) and the locked address has sent nothing at all with the autopilot's ids
        for that long either (PX4 streams ATTITUDE at 100 Hz: silence means it is gone). Never while
        the locked source is alive."""
        heard = self._target_heard_s
        return (
            msg.get_msgId() == mavlink.MAVLINK_MSG_ID_HEARTBEAT
            and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID
            and not self._connected(t)
            and (heard is None or t - heard > self.settings.heartbeat_timeout_s)
        )

    def _move_target(self, source: Any, t: float) -> None:
        self._check_link(t)  # the loss of the locked source is logged before the move
        old = self._target_address
        last = self._last_heartbeat_s
        self._target_address = source
        self.address_changes += 1
        self.link.set_peer(source)
        silent_s = None if last is None else round(t - last, 3)
        _log.warning(
            "autopilot_address_moved",
            device=self.name,
            url=self.settings.url,
            old_address=_address_text(old),
            new_address=_address_text(source),
            silent_s=silent_s,
            address_changes=self.address_changes,
            hint="the locked autopilot was silent past heartbeat_timeout_s and a heartbeat with its ids "
            "came from the new address (PX4 rebooted, a router restarted); if not, it is a spoofer: "
            "enable MAVLink 2 signing",
        )
        self._emit_event(
            "autopilot_address_moved",
            f"autopilot moved from {_address_text(old)} to {_address_text(source)} after {silent_s} s "
            "without its heartbeat",
            False,
        )

    def _on_spoofed(self, msg: Any, src: tuple[int, int], source: Any, t: float) -> None:
        """A packet with the autopilot's ids from an address that is not the autopilot's: dropped,
        counted, logged (rate-limited) and put on /events with the log line."""
        self.spoofed_packets += 1
        kind = str(msg.get_type())
        self._last_spoof = (t, source, src[0], src[1], kind)
        held = self._throttle.allow("mavlink_spoofed_source")
        if held is None:
            return
        _log.warning(
            "mavlink_spoofed_source",
            device=self.name,
            url=self.settings.url,
            address=_address_text(source),
            autopilot_address=_address_text(self._target_address),
            system_id=src[0],
            component_id=src[1],
            message=kind,
            count=self.spoofed_packets,
            held=held,
            hint="dropped: it neither re-targets the setpoints nor feeds the attitude; find the sender "
            "and enable MAVLink 2 signing (devices.autopilot.signing_key_file)",
        )
        self._emit_event(
            "mavlink_spoofed_source",
            f"{kind} with the autopilot's ids ({src[0]}, {src[1]}) from {_address_text(source)}, not "
            f"{_address_text(self._target_address)}: dropped ({self.spoofed_packets} so far)",
            False,
        )

    def _emit_event(self, event: str, detail: str, ok: bool) -> None:
        sink = self.event_sink
        if sink is None:
            return
        try:
            sink(event, detail, ok)
        except Exception as exc:  # the owner's sink must never break the receive path
            self._problem("autopilot_event_sink_failed", error=repr(exc))

    def _select_target(self, msg: Any, src: tuple[int, int], source: Any) -> None:
        self._target = src
        self._target_address = source
        self.link.set_peer(source)
        self.identity = AutopilotIdentity(
            system_id=src[0],
            component_id=src[1],
            autopilot=_enum_name("MAV_AUTOPILOT", msg.autopilot, "MAV_AUTOPILOT_"),
            vehicle_type=_enum_name("MAV_TYPE", msg.type, "MAV_TYPE_"),
        )
        _log.info(
            "autopilot_found",
            device=self.name,
            url=self.settings.url,
            system_id=src[0],
            component_id=src[1],
            address=_address_text(source),
            autopilot=self.identity.autopilot,
            vehicle_type=self.identity.vehicle_type,
        )
        if src[0] != self.settings.system_id:
            _log.warning(
                "autopilot_system_id_differs",
                device=self.name,
                autopilot_system_id=src[0],
                own_system_id=self.settings.system_id,
                hint="a companion normally uses the vehicle's system id (devices.autopilot.system_id)",
            )

    def _on_connected(self, t: float) -> None:
        if self._was_connected:
            return
        first = not self._heartbeat_seen.is_set()
        self._was_connected = True
        self._connected_since_s = t
        if not first:
            _log.info(
                "autopilot_link_restored",
                device=self.name,
                url=self.settings.url,
                link_losses=self.link_losses,
            )
        if self._connect_task is None or self._connect_task.done():
            self._connect_task = asyncio.get_running_loop().create_task(
                self._configure_stream(), name=f"{self.name}:mavlink-connect"
            )

    def _on_flight_state_change(self, was_armed: bool, was_mode: str, armed: bool, mode: str) -> None:
        _log.info(
            "autopilot_state",
            device=self.name,
            armed=armed,
            mode=mode,
            previous_armed=was_armed,
            previous_mode=was_mode,
        )
        expected = mode in self._requested_modes
        if expected and mode == self._requested_modes[-1]:
            self._requested_modes = ()  # the last mode the command leads to: nothing more to expect
        if mode == px4_modes.OFFBOARD or not armed or expected:
            if self._mode_lost is not None:
                _log.info("autopilot_mode_loss_cleared", device=self.name, armed=armed, mode=mode)
            self._mode_lost = None
            return
        if was_mode == px4_modes.OFFBOARD and was_armed:
            self.mode_losses += 1
            self._mode_lost = (
                f"PX4 left OFFBOARD by itself (now {mode}, armed): teleopd is not steering; "
                "the operator may command offboard again, or hold / land"
            )
            _log.warning(
                "autopilot_mode_lost",
                device=self.name,
                mode=mode,
                armed=armed,
                hint="a PX4 failsafe or RC override took over; setpoints are ignored outside OFFBOARD",
            )
