"""The Dynamixel bus's start-up sequence: from a closed port to every servo configured, at its present
pose, with torque on.
"""

from __future__ import annotations

import threading
from typing import TYPE_CHECKING

import structlog

from drivers.dynamixel.bus_faults import _OK, REBOOT_WAIT_S
from drivers.dynamixel.identify import identify_servos
from drivers.dynamixel.latency import fix_hint, read_latency_timer_ms
from drivers.dynamixel.sdk import SdkLink
from drivers.dynamixel.tables import (
    BUS_WATCHDOG_MIN_FIRMWARE,
    CURRENT_LIMIT,
    FIRMWARE_VERSION,
    GOAL_CURRENT,
    HARDWARE_ERROR_STATUS,
    MAX_POSITION_LIMIT,
    MIN_POSITION_LIMIT,
    OPERATING_MODE,
    OPERATING_MODES,
    POSITION_COUNTS_PER_REV,
    PRESENT_POSITION,
    RETURN_DELAY_TIME,
    SINGLE_TURN_MODES,
    STATUS_ALERT_BIT,
    hardware_error_names,
)
from teleopd.errors import DriverError, DriverInitError

if TYPE_CHECKING:
    from drivers.dynamixel.bus import _Servo

MS_PER_S = 1000.0

REBOOT_POLL_S = 0.05
"""Ping period while waiting for a rebooted servo."""

USB_REPLY_MARGIN_S = 0.002
"""Added to twice the adapter's latency timer when that timer forces a longer reply window."""

_log = structlog.get_logger("teleopd.dynamixel")


class BusStartup:
    """The start-up of :class:`~drivers.dynamixel.bus.DynamixelBus` (on its worker): the port, the USB
    latency timer, identification, hardware errors, the registers (read first, written only when
    different), the start pose and FAST SYNC READ detection (module docstring of
    :mod:`drivers.dynamixel.bus`, *Start-up*).

    A part of ``DynamixelBus`` (its base class): it uses the bus's state set up in
    ``DynamixelBus.__init__``; not usable alone.
    """

    # ---------------------------------------------------------------------------------------------
    # Worker: start-up
    # ---------------------------------------------------------------------------------------------
    def _open_blocking(self) -> None:
        st = self._settings
        link = SdkLink(st.device, st.port, st.baud_rate, self._clock, st.reply_timeout_s)
        link.open()
        self._link = link
        try:
            self._check_latency(link)
            self._identify(link)
            self._check_watchdog_firmware()
            self._clear_hardware_errors(link)
            for s in self._servos:
                self._configure(link, s)
            self._start_pose(link)
            self._detect_fast_read(link)
        except BaseException:
            link.close()
            self._link = None
            raise
        now = self._clock.now()
        for s in self._servos:
            s.next_probe_s = now
        self._health = _OK
        reading = self._read_cycle()
        cal = st.calibration
        _log.info(
            "dynamixel_open",
            device=self.name,
            port=st.port,
            baud_rate=st.baud_rate,
            ids=list(st.ids),
            firmware=self.firmware_versions,
            fast_sync_read=self._use_fast,
            first_read_valid=reading.valid,
            bus_watchdog_s=st.bus_watchdog_s,
        )
        if not cal.has_range or cal.home_rad is None:
            _log.info(
                "dynamixel_uncalibrated",
                device=self.name,
                note=(
                    "no calibration in devices."
                    + self.name
                    + ".calibration: the home pose is the pose at start-up and the joint limits are config's"
                    " (teleopd calibrate haptic --out SITE.yaml records them)"
                ),
            )

    def _check_latency(self, link: SdkLink) -> None:
        st = self._settings
        if st.latency_timer_check == "ignore":
            return
        value_ms = read_latency_timer_ms(st.port)
        if value_ms is None:
            _log.debug("dynamixel_no_latency_timer", device=self.name, port=st.port)
            return
        if value_ms <= st.latency_timer_max_ms:
            return
        fix = fix_hint(st.port)
        if st.latency_timer_check == "fail":
            raise DriverInitError(
                f"{self.name}: {st.port}: the USB latency timer is {value_ms} ms, above "
                f"devices.{self.name}.latency_timer_max_ms = {st.latency_timer_max_ms} ms; {fix}"
            )
        window_s = max(st.reply_timeout_s, 2.0 * value_ms / MS_PER_S + USB_REPLY_MARGIN_S)
        link.set_reply_window(window_s)
        _log.warning(
            "dynamixel_latency_timer_high",
            device=self.name,
            port=st.port,
            latency_timer_ms=value_ms,
            reply_window_s=window_s,
            fix=fix,
        )

    def _identify(self, link: SdkLink) -> None:
        st = self._settings
        identify_servos(link, st)
        for s in self._servos:
            self.firmware_versions[s.sid] = link.read(
                s.sid, s.table.item(FIRMWARE_VERSION), st.startup_tries
            )[0]

    def _check_watchdog_firmware(self) -> None:
        """Bus Watchdog needs firmware v38+ (e-Manual): refuse to start when it is to be armed on older
        servos; with it off, leave the register alone on them (it may not exist)."""
        st = self._settings
        old = {s.sid: self.firmware_versions[s.sid] for s in self._servos}
        old = {sid: fw for sid, fw in old.items() if fw < BUS_WATCHDOG_MIN_FIRMWARE}
        if not old:
            return
        if self._watchdog_units:
            found = ", ".join(f"servo id {sid}: firmware {fw}" for sid, fw in old.items())
            raise DriverInitError(
                f"{self.name}: {st.port}: {found}; the Bus Watchdog that devices.{self.name}.bus_watchdog_s "
                f"= {st.bus_watchdog_s:g} arms needs firmware {BUS_WATCHDOG_MIN_FIRMWARE} or later: update "
                f"the firmware (DYNAMIXEL Wizard 2.0) or set devices.{self.name}.bus_watchdog_s: 0"
            )
        self._watchdog_writable = False

    def _clear_hardware_errors(self, link: SdkLink) -> None:
        st = self._settings
        problems = []
        for s in self._servos:
            item = s.table.item(HARDWARE_ERROR_STATUS)
            status, _ = link.read(s.sid, item, st.startup_tries)
            if status and st.reboot_on_hardware_error:
                _log.warning(
                    "dynamixel_reboot",
                    device=self.name,
                    servo=s.sid,
                    hardware_error=hardware_error_names(status),
                )
                self._reboot_and_wait(link, s)
                status, _ = link.read(s.sid, item, st.startup_tries)
            if status:
                problems.append(
                    f"{self.name}: {st.port}: {s.label} reports a hardware error: "
                    f"{', '.join(hardware_error_names(status))}; find the cause (power, load, "
                    f"temperature), then power-cycle it, or set "
                    f"devices.{self.name}.reboot_on_hardware_error: true to reboot it"
                )
        if problems:
            raise DriverInitError("\n".join(problems))

    def _reboot_and_wait(self, link: SdkLink, s: _Servo) -> None:
        link.reboot(s.sid)
        clock = self._clock
        deadline = clock.now() + REBOOT_WAIT_S
        pause = threading.Event()
        while clock.now() < deadline:
            pause.wait(REBOOT_POLL_S)
            if link.ping(s.sid)[0] is not None:
                return
        raise DriverInitError(
            f"{self.name}: {self._settings.port}: {s.label} did not answer within {REBOOT_WAIT_S} s "
            "of a reboot"
        )

    def _ensure(self, link: SdkLink, s: _Servo, name: str, wanted: int) -> None:
        """Read a configuration register and write it only when it differs (EEPROM wear)."""
        tries = self._settings.startup_tries
        item = s.table.item(name)
        value, _ = link.read(s.sid, item, tries)
        if value != wanted:
            link.write(s.sid, item, wanted, tries)
            _log.info(
                "dynamixel_register_written",
                device=self.name,
                servo=s.sid,
                register=name,
                old=value,
                new=wanted,
            )

    def _configure(self, link: SdkLink, s: _Servo) -> None:
        """Operating mode, Return Delay Time and limits (EEPROM), written only where they differ. Torque
        goes off only when one of them must change (EEPROM is writable only with torque off): a servo
        already configured by an earlier run keeps holding (a daemon restart does not drop the device
        from the person's hand, nor the arm)."""
        st = self._settings
        tries = st.startup_tries
        try:
            if self._watchdog_writable:
                # Bus Watchdog 0 first (RAM, no wear): a trip left by an earlier run refuses goal items.
                link.write(s.sid, self._watchdog_item, 0, tries)
            wanted = [
                (OPERATING_MODE, OPERATING_MODES[s.mode]),
                (RETURN_DELAY_TIME, st.return_delay_time_us // 2),
                (CURRENT_LIMIT, s.current_limit_raw),
            ]
            if s.mode in SINGLE_TURN_MODES:
                s.raw_lo, s.raw_hi = self._position_limit_registers(s)
                wanted += [(MAX_POSITION_LIMIT, s.raw_hi), (MIN_POSITION_LIMIT, s.raw_lo)]
            differs = [
                (name, value)
                for name, value in wanted
                if link.read(s.sid, s.table.item(name), tries)[0] != value
            ]
            if differs:
                link.write(s.sid, self._torque_item, 0, tries)
                for name, value in differs:
                    self._ensure(link, s, name, value)
            if s.mode == "current_based_position":
                link.write(s.sid, s.table.item(GOAL_CURRENT), s.current_limit_raw, tries)
        except DriverInitError:
            raise
        except DriverError as exc:
            raise DriverInitError(f"{exc}; start-up of {self.name} stopped (torque stays off)") from exc

    def _position_limit_registers(self, s: _Servo) -> tuple[int, int]:
        """Min/Max Position Limit [counts] for single-turn position mode: the software limits widened by
        ``limit_tolerance_rad`` (so the start pose is a legal goal) and one count, within 0..4095."""
        tol = self._settings.limit_tolerance_rad
        a = s.units.position_raw(s.min_rad - tol)
        b = s.units.position_raw(s.max_rad + tol)
        lo, hi = min(a, b) - 1, max(a, b) + 1
        top = POSITION_COUNTS_PER_REV - 1
        if lo < -1 or hi > top + 1:
            raise DriverInitError(
                f"{self.name}: {s.label}: its limits [{s.min_rad:.3f}, {s.max_rad:.3f}] rad map to counts "
                f"[{lo}, {hi}], outside 0..{top} of single-turn position mode; adjust "
                f"devices.{self.name}.offset_rad or use extended_position"
            )
        return max(lo, 0), min(hi, top)

    def _start_pose(self, link: SdkLink) -> None:
        st = self._settings
        tries = st.startup_tries
        problems = []
        raw_positions = {}
        for s in self._servos:
            raw, _ = link.read(s.sid, s.table.item(PRESENT_POSITION), tries)
            raw_positions[s.sid] = raw
            q = s.units.position_rad(raw)
            s.position_rad = q
            s.goal_rad = q
            tol = st.limit_tolerance_rad
            if not s.min_rad - tol <= q <= s.max_rad + tol:
                problems.append(
                    f"{self.name}: {s.label} is at {q:.3f} rad, outside its limits [{s.min_rad:.3f}, "
                    f"{s.max_rad:.3f}] rad by more than limit_tolerance_rad = {tol} rad; move it inside by "
                    f"hand (torque is off) or check devices.{self.name}.sign / offset_rad / calibration "
                    "and the limits"
                )
        if problems:
            raise DriverInitError("\n".join(problems))
        try:
            for s in self._servos:
                link.write(s.sid, self._goal_item, raw_positions[s.sid], tries)
            for s in self._servos:
                link.write(s.sid, self._torque_item, 1, tries)
            if self._watchdog_units:
                for s in self._servos:
                    link.write(s.sid, self._watchdog_item, self._watchdog_units, tries)
        except DriverError as exc:
            self._broadcast_torque_off(link)
            raise DriverInitError(f"{exc}; start-up of {self.name} stopped (torque off)") from exc
        self._torque_wanted = True

    def _detect_fast_read(self, link: SdkLink) -> None:
        mode = self._settings.fast_sync_read
        if mode == "never":
            self._use_fast = False
            return
        statuses = link.fast_sync_read(self._ids, self._hot_address, self._hot_length)
        ok = statuses is not None and all(st.error & STATUS_ALERT_BIT == 0 for st in statuses)
        if not ok and mode == "always":
            self._broadcast_torque_off(link)
            raise DriverInitError(
                f"{self.name}: {self._settings.port}: the servos do not answer FAST SYNC READ (0x8A); update "
                f"their firmware or set devices.{self.name}.fast_sync_read: auto"
            )
        self._use_fast = ok
        if not ok:
            _log.info("dynamixel_fast_sync_read_unavailable", device=self.name, fallback="sync read (0x82)")
