"""Operator commands to PX4 (fact sheet ``shared/protocols/mavlink-px4.md`` section 3): each command as
PX4 takes it (the MAV_CMD, its params, the heartbeat that shows it done) and how the driver sends,
retries and confirms it.
"""

from __future__ import annotations

import asyncio
import contextlib
from dataclasses import dataclass
from typing import Any

import structlog
from pymavlink.dialects.v20 import common as mavlink

from drivers.mavlink import px4_modes
from drivers.mavlink.readings import _enum_name
from teleopd.messages import (
    AUTOPILOT_COMMANDS,
    CommandOutcome,
    CommandResult,
)

_NAN = float("nan")

CONFIRM_MARGIN_S = 0.5
"""Extra wait past ``heartbeat_timeout_s`` for the heartbeat that confirms an accepted command [s]."""

FORCE_DISARM_MAGIC = 21196.0
"""MAV_CMD_COMPONENT_ARM_DISARM param2 that forces a disarm even in flight (section 3: kill)."""

STATUSTEXT_REASON_GRACE_S = 0.25
"""After a refusal, how long to wait for the STATUSTEXT that says why [s] (PX4 sends its reason about
when it sends the ACK, not always before)."""

STATUSTEXT_REASON_MAX_SEVERITY = mavlink.MAV_SEVERITY_WARNING
"""STATUSTEXT severities at or above WARNING (numbers 0..4) count as a refusal's reason."""

_log = structlog.get_logger("teleopd.mavlink")


@dataclass(frozen=True)
class _CommandSpec:
    """One operator command: the MAV_CMD, its seven params, and what the heartbeat shows when done.

    ``expect_mode``: the mode the command selects; ``then_modes``: modes PX4 goes to by itself once that
    mode has done its job, which show the command done too (takeoff: AUTO.TAKEOFF, then AUTO.LOITER at
    the takeoff altitude; a short takeoff can be over before the next 1 Hz heartbeat). Neither is a
    mode loss when PX4 leaves OFFBOARD for it.
    """

    command_id: int
    params: tuple[float, float, float, float, float, float, float]
    expect_mode: str | None = None
    expect_armed: bool | None = None
    then_modes: tuple[str, ...] = ()

    @property
    def done_modes(self) -> tuple[str, ...]:
        """Modes in which the command counts as done (empty: the mode is not checked)."""
        return () if self.expect_mode is None else (self.expect_mode, *self.then_modes)


def _mode_spec(mode: str) -> _CommandSpec:
    r = px4_modes.mode_request(mode)
    return _CommandSpec(
        mavlink.MAV_CMD_DO_SET_MODE,
        (float(r.base_mode), float(r.main_mode), float(r.sub_mode), 0.0, 0.0, 0.0, 0.0),
        expect_mode=mode,
    )


_ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
COMMANDS: dict[str, _CommandSpec] = {
    "arm": _CommandSpec(_ARM, (1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), expect_armed=True),
    "disarm": _CommandSpec(_ARM, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), expect_armed=False),
    "kill": _CommandSpec(_ARM, (0.0, FORCE_DISARM_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0), expect_armed=False),
    "takeoff": _CommandSpec(
        mavlink.MAV_CMD_NAV_TAKEOFF,
        (0.0, 0.0, 0.0, _NAN, _NAN, _NAN, _NAN),
        expect_mode=px4_modes.TAKEOFF,
        then_modes=(px4_modes.HOLD,),
    ),
    "offboard": _mode_spec(px4_modes.OFFBOARD),
    "hold": _mode_spec(px4_modes.HOLD),
    "land": _mode_spec(px4_modes.LAND),
}
"""teleopd's operator commands as PX4 takes them (section 3). ``land`` is DO_SET_MODE AUTO.LAND (the
same mode MAV_CMD_NAV_LAND selects), so its outcome is confirmed from the heartbeat like hold's.
``takeoff`` is MAV_CMD_NAV_TAKEOFF with params 4-7 NaN (PX4: current yaw and position, altitude
MIS_TAKEOFF_ALT above home); its ACK is what decides it: accepted, it is confirmed by a heartbeat in
TAKEOFF or in LOITER (the takeoff already over)."""
assert set(COMMANDS) == set(AUTOPILOT_COMMANDS)


class AutopilotCommands:
    """The operator's commands (:meth:`command`): COMMAND_LONG with retries, the ACK's meaning, the
    confirmation from the heartbeats and PX4's STATUSTEXT reason for a refusal (module docstring of
    :mod:`drivers.mavlink.autopilot`, *Commands*).

    A part of :class:`~drivers.mavlink.autopilot.MavlinkAutopilot` (its base class): it uses the
    driver's state set up in ``MavlinkAutopilot.__init__``; not usable alone.
    """

    # =========================================================================================
    # Commands
    # =========================================================================================
    async def command(self, name: str) -> CommandResult:
        """Run one operator command (``arm``, ``disarm``, ``takeoff``, ``offboard``, ``hold``, ``land``,
        ``kill``).

        COMMAND_LONG to the target, re-sent with ``confirmation`` + 1 every ``command_timeout_s``
        until a COMMAND_ACK (IN_PROGRESS waits on), at most ``command_retries`` + 1 tries; an accepted
        command is confirmed from the heartbeat (armed state or mode) within ``heartbeat_timeout_s``
        + CONFIRM_MARGIN_S. Outcomes: ACCEPTED; DENIED (refused, failed, or accepted but not done;
        ``detail`` is PX4's STATUSTEXT reason when one came); TIMEOUT (no ACK, or not connected:
        nothing sent); UNSUPPORTED (unknown name: nothing sent; or the autopilot does not support
        it). Never raises for a refusal. Commands run one at a time. Logs the request and the result.
        """
        if name not in COMMANDS:
            result = CommandResult(
                name, CommandOutcome.UNSUPPORTED, f"use one of {', '.join(AUTOPILOT_COMMANDS)}"
            )
            _log.info(
                "autopilot_command_result",
                device=self.name,
                command=name,
                outcome=result.outcome.value,
                detail=result.detail,
                tries=0,
            )
            return result
        async with self._command_lock:
            return await self._run_command(name, confirm=True, reason="operator")

    async def _run_command(self, name: str, *, confirm: bool, reason: str) -> CommandResult:
        spec = COMMANDS[name]
        t0 = self._clock.now()
        _log.info(
            "autopilot_command",
            device=self.name,
            command=name,
            requested_by=reason,
            mode=self._mode,
            armed=self._armed,
        )
        tries = 0
        if not self._connected(t0):
            result = CommandResult(
                name,
                CommandOutcome.TIMEOUT,
                f"not connected (no autopilot heartbeat within {self.settings.heartbeat_timeout_s} s on "
                f"{self.settings.url}); nothing sent",
            )
        else:
            if spec.expect_mode is not None:
                self._requested_modes = spec.done_modes  # so leaving OFFBOARD for them is no mode loss
            ack, tries = await self.command_long(spec.command_id, spec.params)
            result = await self._interpret_ack(name, spec, ack, tries, t0, confirm)
        _log.info(
            "autopilot_command_result",
            device=self.name,
            command=name,
            outcome=result.outcome.value,
            detail=result.detail,
            tries=tries,
            elapsed_s=round(self._clock.now() - t0, 3),
            mode=self._mode,
            armed=self._armed,
        )
        return result

    async def command_long(
        self, command_id: int, params: tuple[float, float, float, float, float, float, float]
    ) -> tuple[Any | None, int]:
        """Send COMMAND_LONG to the target and wait for its final COMMAND_ACK (IN_PROGRESS waits on):
        ``command_timeout_s`` per try, ``command_retries`` re-sends with ``confirmation`` incremented.
        Returns (the ACK message or None on timeout, tries). Every wait is bounded."""
        timeout_s = self.settings.command_timeout_s
        queue: asyncio.Queue[Any] = asyncio.Queue()
        self._ack_waiters.setdefault(command_id, []).append(queue)
        tries = 0
        try:
            for attempt in range(self.settings.command_retries + 1):
                target_system, target_component = self._target_ids()
                self.link.send(
                    self._mav.command_long_encode(
                        target_system, target_component, command_id, attempt % 256, *params
                    )
                )
                tries = attempt + 1
                deadline = self._clock.now() + timeout_s
                while True:
                    remaining = deadline - self._clock.now()
                    if remaining <= 0.0:
                        break
                    try:
                        async with asyncio.timeout(remaining):
                            ack = await queue.get()
                    except TimeoutError:
                        break
                    if ack.result == mavlink.MAV_RESULT_IN_PROGRESS:
                        deadline = self._clock.now() + timeout_s  # still working: wait, do not re-send
                        continue
                    return ack, tries
            return None, tries
        finally:
            queues = self._ack_waiters.get(command_id, [])
            if queue in queues:
                queues.remove(queue)
            if not queues:
                self._ack_waiters.pop(command_id, None)

    async def _interpret_ack(
        self, name: str, spec: _CommandSpec, ack: Any | None, tries: int, t0: float, confirm: bool
    ) -> CommandResult:
        budget = self.settings.command_budget_s
        if ack is None:
            return CommandResult(
                name, CommandOutcome.TIMEOUT, f"no COMMAND_ACK after {tries} tries over {budget:.2f} s"
            )
        result = int(ack.result)
        result_name = _enum_name("MAV_RESULT", result, "MAV_RESULT_")
        if result == mavlink.MAV_RESULT_ACCEPTED:
            if not confirm:
                return CommandResult(
                    name, CommandOutcome.ACCEPTED, "acknowledged (not waited for the heartbeat)"
                )
            done, state = await self._wait_confirmed(spec)
            if done:
                return CommandResult(name, CommandOutcome.ACCEPTED)
            self._requested_modes = ()
            return CommandResult(
                name,
                CommandOutcome.DENIED,
                f"acknowledged as accepted, but the heartbeat still says {state} after "
                f"{self.settings.heartbeat_timeout_s + CONFIRM_MARGIN_S:.1f} s",
            )
        if spec.expect_mode is not None:
            self._requested_modes = ()
        if result == mavlink.MAV_RESULT_UNSUPPORTED:
            return CommandResult(name, CommandOutcome.UNSUPPORTED, f"the autopilot answered {result_name}")
        reason = await self._refusal_reason(t0)
        detail = f"{result_name}: {reason}" if reason else f"{result_name} (no reason given)"
        return CommandResult(name, CommandOutcome.DENIED, detail)

    async def _wait_confirmed(self, spec: _CommandSpec) -> tuple[bool, str]:
        def state() -> str:
            return f"{'armed' if self._armed else 'disarmed'}, {self._mode or 'no mode'}"

        def done() -> bool:
            if spec.expect_mode is not None and self._mode not in spec.done_modes:
                return False
            return spec.expect_armed is None or self._armed == spec.expect_armed

        deadline = self._clock.now() + self.settings.heartbeat_timeout_s + CONFIRM_MARGIN_S
        while not done():
            remaining = deadline - self._clock.now()
            if remaining <= 0.0:
                return False, state()
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._heartbeat_waiters.append(fut)
            try:
                async with asyncio.timeout(remaining):
                    await fut
            except TimeoutError:
                return False, state()
            if self._closed:
                return False, state()
        return True, state()

    async def _refusal_reason(self, t0: float) -> str:
        """PX4's STATUSTEXT reasons (WARNING or worse) since ``t0``; waits STATUSTEXT_REASON_GRACE_S
        for one when none came yet."""

        def reasons() -> list[str]:
            return [
                text
                for t, severity, text in self._statustexts
                if t >= t0 and severity <= STATUSTEXT_REASON_MAX_SEVERITY and text
            ]

        found = reasons()
        deadline = self._clock.now() + STATUSTEXT_REASON_GRACE_S
        while not found:
            remaining = deadline - self._clock.now()
            if remaining <= 0.0:
                break
            self._statustext_event.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(remaining):
                    await self._statustext_event.wait()
            found = reasons()
        return "; ".join(found)
