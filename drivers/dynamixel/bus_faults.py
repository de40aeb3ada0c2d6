"""The Dynamixel bus's fault handling: servo and port failures, the safe state and recovery from it,
the servo watchdog, and the upkeep of stale servos.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import structlog

from drivers.dynamixel.bus_cycle import status_port_failed
from drivers.dynamixel.sdk import HOT_BLOCK, SdkLink
from drivers.dynamixel.tables import (
    BUS_WATCHDOG_TRIPPED,
    GOAL_CURRENT,
    HARDWARE_ERROR_STATUS,
    PRESENT_CURRENT,
    PRESENT_POSITION,
    STATUS_ALERT_BIT,
    hardware_error_names,
)
from teleopd.errors import DriverError
from teleopd.messages import DeviceHealth, HealthState

if TYPE_CHECKING:
    from drivers.dynamixel.bus import _Servo


_OK = DeviceHealth(HealthState.OK)

REBOOT_WAIT_S = 1.5
"""How long a rebooted servo may take to answer again (e-Manual: unreachable for a short while)."""

_log = structlog.get_logger("teleopd.dynamixel")


class BusFaultHandling:
    """Fault handling of :class:`~drivers.dynamixel.bus.DynamixelBus`: a servo or the port failing, the
    bus state (ok, degraded, safe state), entering and leaving the safe state, the watchdog and its
    re-arming, the broadcast torque off, the upkeep that probes and revives stale servos (module
    docstring of :mod:`drivers.dynamixel.bus`).

    A part of ``DynamixelBus`` (its base class): it uses the bus's state set up in
    ``DynamixelBus.__init__``; not usable alone.
    """

    def _servo_failed(self, s: _Servo, reason: str, now: float) -> None:
        self._stats.failures_by_servo[s.sid] += 1
        if s.fault is None:
            s.fault = reason
            s.fault_since_s = now
            s.next_probe_s = now + self._settings.retry_period_s
            suppressed = self._logs.allow(f"stale:{s.sid}")
            if suppressed is not None:
                _log.warning(
                    "dynamixel_servo_stale",
                    device=self.name,
                    port=self._settings.port,
                    servo=s.label,
                    reason=reason,
                    suppressed=suppressed,
                )

    def _direct_port_error(self, operation: str, exc: BaseException) -> None:
        """A direct cycle's port failure, named through the SDK wrapper (kept for the health text)."""
        link = self._link
        if link is not None:
            link.port_error(operation, exc)

    def _on_port_error(self, now: float) -> None:
        self._stats.port_errors += 1
        if not self._port_failed:
            link = self._link
            error = link.last_port_error if link is not None else None
            self._port_error = str(error) if error is not None else f"{self._settings.port}: port error"
            self._reopen_error = None
            self._port_failed = True
            self._next_reopen_s = now + self._settings.retry_period_s
            for s in self._servos:
                if s.fault is None:
                    s.fault = "port error"
                    s.fault_since_s = now
            _log.error(
                "dynamixel_port_error", device=self.name, port=self._settings.port, error=self._port_error
            )

    # ---------------------------------------------------------------------------------------------
    # Worker: health, safe state, recovery
    # ---------------------------------------------------------------------------------------------
    def _update_state(self, now: float) -> None:
        st = self._settings
        servos = self._servos
        oldest = min(s.last_ok_s for s in servos)
        faulted = [s for s in servos if s.fault is not None]
        complete = self._last_cycle_complete
        if now - oldest > st.fault_after_s:
            state = HealthState.FAULT
        else:
            if self._safe_state and not faulted and complete and st.resume_after_fault:
                self._resume(now)
            if self._safe_state:
                state = HealthState.FAULT  # latched, or its recovery has not succeeded yet
            elif faulted or not complete:
                state = HealthState.DEGRADED
            else:
                state = HealthState.OK
        if state is HealthState.FAULT and not self._safe_state:
            self._enter_fault(now)
        self._state = state
        if state is HealthState.OK:
            self._health = _OK
            return
        parts = []
        for s in servos:
            age = now - s.last_ok_s
            if s.fault is not None:
                extra = f" ({', '.join(s.hw_errors)})" if s.hw_errors and "hardware" in s.fault else ""
                parts.append(f"{s.label}: {s.fault}{extra}, last good reading {age:.3f} s ago")
        if self._port_failed and self._port_error is not None:
            again = f"reopening every {st.retry_period_s:g} s"
            if self._reopen_error is not None:
                again += f", last try: {self._reopen_error}"
            parts.insert(0, f"{self._port_error} ({again})")
        if not parts and not self._last_cycle_complete:
            if self._last_cycle_silent:
                parts.append("no servo answered the last read (retrying the group)")
            else:
                parts.append("the last read was incomplete (retrying with SYNC READ)")
        if self._safe_state:
            parts.append(f"safe state: {st.fault_action}" + ("" if st.resume_after_fault else " (latched)"))
        self._health = DeviceHealth(state, f"{self.name} on {st.port}: " + "; ".join(parts))

    def _enter_fault(self, now: float) -> None:
        st = self._settings
        self._stats.faults += 1
        if st.fault_action == "torque_off" and self._link is not None:
            self._broadcast_torque_off(self._link)
        self._safe_state = True
        _log.error(
            "dynamixel_fault",
            device=self.name,
            port=st.port,
            safe_state=st.fault_action,
            stale=[s.label for s in self._servos if now - s.last_ok_s > st.fault_after_s],
        )

    def _resume(self, now: float) -> None:
        link = self._link
        if link is None:
            return
        if self._torque_wanted:
            # Torque back on at goal = present (torque_off), or on any servo that lost it while the bus
            # held (hold: a power-cycled servo comes back with torque off); the rate limit restarts there.
            try:
                self._torque_on_at_present(link)
            except DriverError as exc:
                suppressed = self._logs.allow("resume")
                if suppressed is not None:
                    _log.warning(
                        "dynamixel_resume_failed", device=self.name, error=str(exc), suppressed=suppressed
                    )
                return
        self._safe_state = False
        self._stats.recoveries += 1
        _log.info("dynamixel_resumed", device=self.name, port=self._settings.port)

    def _torque_on_at_present(self, link: SdkLink) -> None:
        """Goal = present position, then torque on, servo by servo; the rate limit restarts there. Bus
        Watchdog is cleared first (a trip refuses the goal write) and armed again once torque is on."""
        wd = self._watchdog_item
        for s in self._servos:
            if s.fault is not None:
                continue
            if self._watchdog_writable:
                link.write(s.sid, wd, 0)
            raw, _ = link.read(s.sid, s.table.item(PRESENT_POSITION))
            link.write(s.sid, self._goal_item, raw)
            link.write(s.sid, self._torque_item, 1)
            if self._watchdog_units:
                link.write(s.sid, wd, self._watchdog_units)
            s.position_rad = s.units.position_rad(raw)
            s.goal_rad = s.position_rad
        self._count_goal_restart()

    def _count_goal_restart(self) -> None:
        self._goal_restarts += 1
        self._stats.goal_restarts += 1

    def _check_watchdog(self, link: SdkLink) -> bool:
        """After a gap of more than _stall_check_s without a packet: read Bus Watchdog of every answering
        servo (one SYNC READ) and restart each that tripped (:meth:`_rearm_tripped`). True when one did.
        A servo that does not answer is left to the fault handling (its probe reads the register too)."""
        self._watchdog_check = False
        stats = self._stats
        stats.watchdog_checks += 1
        now = self._clock.now()
        gap_s = now - self._last_tx_s
        active = [s for s in self._servos if s.fault is None]
        if not active:
            return False
        item = self._watchdog_item
        statuses = link.sync_read([s.sid for s in active], item.address, item.size)
        if any(st.data is not None for st in statuses):
            self._last_tx_s = now
        if status_port_failed(statuses):
            self._on_port_error(self._clock.now())
            return False
        tripped = [
            s
            for s, st in zip(active, statuses, strict=True)
            if st.data is not None and st.data[0] == BUS_WATCHDOG_TRIPPED
        ]
        if not tripped:
            return False
        rearmed = self._rearm_tripped(link, tripped)
        suppressed = self._logs.allow("watchdog")
        if suppressed is not None:
            fields: dict[str, Any] = {
                "device": self.name,
                "port": self._settings.port,
                "servos": [s.label for s in tripped],
                "rearmed": [s.label for s in rearmed],
                "since_last_packet_s": round(gap_s, 3),
                "bus_watchdog_s": self._settings.bus_watchdog_s,
                "suppressed": suppressed,
            }
            if stats.goals_written:
                _log.warning("dynamixel_watchdog_tripped", **fields)
            else:  # before the first goal: the servos only held their start pose (a slow start-up)
                _log.info("dynamixel_watchdog_tripped_before_first_goal", **fields)
        return bool(rearmed)

    def _rearm_tripped(self, link: SdkLink, servos: list[_Servo]) -> list[_Servo]:
        """For each servo whose Bus Watchdog tripped: write it 0 (clears the trip), read the present
        position, write it as Goal Position (within the position-limit registers), arm the watchdog
        again; the rate limit restarts there. One status-checked call at a time; a servo that fails one
        is marked stale (its probe tries again). Returns the servos re-armed (counted as one restart)."""
        wd = self._watchdog_item
        done = []
        for s in servos:
            self._stats.watchdog_trips += 1
            try:
                link.write(s.sid, wd, 0)
                raw, _ = link.read(s.sid, s.table.item(PRESENT_POSITION))
                goal = s.raw_lo if raw < s.raw_lo else s.raw_hi if raw > s.raw_hi else raw
                link.write(s.sid, self._goal_item, goal)
                link.write(s.sid, wd, self._watchdog_units)
            except DriverError as exc:
                self._servo_failed(s, f"bus watchdog re-arm failed ({exc})", self._clock.now())
                continue
            s.position_rad = s.units.position_rad(raw)
            s.goal_rad = s.units.position_rad(goal)
            done.append(s)
        if done:
            self._count_goal_restart()
        return done

    def _broadcast_torque_off(self, link: SdkLink) -> bool:
        """Torque Enable = 0 to every servo in one SYNC WRITE (reaches every servo that listens)."""
        params: list[int] = []
        for sid in self._ids:
            params += (sid, 0)
        return link.sync_write(self._torque_item.address, self._torque_item.size, params, len(self._ids))

    def _upkeep(self) -> None:
        """Between jobs: reopen a failed port, probe at most one stale servo (retry budget)."""
        link = self._link
        if link is None or self._closed:
            return
        now = self._clock.now()
        if self._port_failed:
            if now >= self._next_reopen_s:
                self._next_reopen_s = now + self._settings.retry_period_s
                if link.reopen():
                    self._port_failed = False
                    self._port_error = self._reopen_error = None
                    for s in self._servos:
                        s.next_probe_s = now
                    _log.info("dynamixel_port_reopened", device=self.name, port=self._settings.port)
                elif link.last_port_error is not None:
                    self._reopen_error = str(link.last_port_error)  # why it cannot be opened yet
            return
        due = [s for s in self._servos if s.fault is not None and now >= s.next_probe_s]
        if not due:
            return
        s = min(due, key=lambda x: x.next_probe_s)
        s.next_probe_s = now + self._settings.retry_period_s
        self._probe(link, s)

    def _probe(self, link: SdkLink, s: _Servo) -> None:
        st = self._settings
        self._stats.probes += 1
        base = self._probe_address
        status = link.read_block(s.sid, base, self._probe_length, st.retry_timeout_s)
        now = self._clock.now()
        if status.failure is not None or status.data is None:
            if status.failure == "port":
                self._on_port_error(now)
            else:
                s.fault = status.failure
            return
        data = status.data
        table = s.table
        hw = data[table.item(HARDWARE_ERROR_STATUS).address - base]
        if status.error & STATUS_ALERT_BIT or hw:
            s.hw_errors = hardware_error_names(hw)
            s.fault = "hardware error"
            if st.reboot_on_hardware_error and now - s.rebooted_s > REBOOT_WAIT_S:
                s.rebooted_s = now  # no second reboot within REBOOT_WAIT_S; probes go on meanwhile
                _log.warning("dynamixel_reboot", device=self.name, servo=s.label, hardware_error=s.hw_errors)
                link.reboot(s.sid)
            return
        torque_on = data[0]
        item_cur = table.item(PRESENT_CURRENT)
        off = item_cur.address - base
        current, velocity, position = HOT_BLOCK.unpack(data[off : off + HOT_BLOCK.size])
        tripped = self._watchdog_writable and data[self._watchdog_item.address - base] == BUS_WATCHDOG_TRIPPED
        restarted = False
        try:
            model = link.model_number(s.sid, table)
            if model != table.model_number:
                s.fault = f"model changed: now model number {model}"
                return
            if tripped:
                # Cut off long enough for its Bus Watchdog to trip: clear it (goal writes are refused).
                self._stats.watchdog_trips += 1
                link.write(s.sid, self._watchdog_item, 0)
            driving = self._torque_wanted and not self._safe_state
            if driving and not torque_on:
                # It lost its RAM (power cycle or reboot): restore its goal current, goal, torque.
                if s.mode == "current_based_position":
                    link.write(s.sid, table.item(GOAL_CURRENT), s.current_limit_raw)
                link.write(s.sid, self._goal_item, position)
                link.write(s.sid, self._torque_item, 1)
                restarted = True
            elif tripped:
                goal = s.raw_lo if position < s.raw_lo else s.raw_hi if position > s.raw_hi else position
                link.write(s.sid, self._goal_item, goal)
                restarted = True
            if driving and restarted and self._watchdog_units:
                link.write(s.sid, self._watchdog_item, self._watchdog_units)
        except DriverError as exc:
            suppressed = self._logs.allow(f"restore:{s.sid}")
            if suppressed is not None:
                _log.warning("dynamixel_restore_failed", device=self.name, servo=s.label, error=str(exc))
            return
        s.store(current, velocity, position, now)
        s.goal_rad = s.position_rad
        s.fault = None
        s.hw_errors = []
        self._stats.recoveries += 1
        if restarted:
            self._count_goal_restart()
        _log.info(
            "dynamixel_servo_back",
            device=self.name,
            servo=s.label,
            stale_for_s=round(now - s.fault_since_s, 3),
        )
