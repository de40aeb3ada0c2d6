"""``teleopd console``: the operator's terminal - live status and the ground-station keys (issue 7, item 3).

It talks to the daemon only through :func:`teleopd.service.client.request` (``status`` at the refresh
rate, one request per key), so it runs on the NUC over ssh or anywhere the socket is reachable. The
drawing (:func:`render_status`, :func:`render_footer`) and the key handling (:func:`resolve_key`) are
pure functions, tested without a terminal; :func:`run_console` is the thin curses shell around them.

Keys (:data:`KEYMAP`): left arrow or ``[`` yaw left (+``YAW_RATE_STEP_RAD_S``, counter-clockwise seen from
above: positive yaw about the world's z-up axis), right arrow or ``]`` yaw right (-), space or down arrow
stop yawing; ``a`` arm, ``d`` disarm, ``o`` offboard, ``h`` hold, ``l`` land, ``m`` toggle the mode
(baseline <-> proposed), ``K`` kill (motors off: asks to confirm with a second ``K``; any other key
cancels), ``q`` quit (also stops a yaw rate this console left set, and only one it set).
"""

from __future__ import annotations

import contextlib
import math
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType
from typing import Any

from teleopd.clock import MonotonicClock
from teleopd.errors import TeleopdError
from teleopd.service.client import request

__all__ = [
    "KEYMAP",
    "YAW_RATE_STEP_RAD_S",
    "KeyOutcome",
    "render_footer",
    "render_status",
    "resolve_key",
    "run_console",
]

YAW_RATE_STEP_RAD_S = 0.3
"""Yaw rate one key press commands [rad/s] (~17 deg/s: a deliberate turn for a hovering UAM at a
socket; the daemon clamps it to ``control.yaw_rate_max_rad_s`` anyway)."""

QUIT = "quit"
"""The console's own command (not sent to the daemon)."""

KEYMAP: Mapping[str, tuple[str, dict[str, Any]]] = MappingProxyType(
    {
        "KEY_LEFT": ("set_yaw_rate", {"yaw_rate_rad_s": YAW_RATE_STEP_RAD_S}),
        "[": ("set_yaw_rate", {"yaw_rate_rad_s": YAW_RATE_STEP_RAD_S}),
        "KEY_RIGHT": ("set_yaw_rate", {"yaw_rate_rad_s": -YAW_RATE_STEP_RAD_S}),
        "]": ("set_yaw_rate", {"yaw_rate_rad_s": -YAW_RATE_STEP_RAD_S}),
        " ": ("set_yaw_rate", {"yaw_rate_rad_s": 0.0}),
        "KEY_DOWN": ("set_yaw_rate", {"yaw_rate_rad_s": 0.0}),
        "a": ("arm", {}),
        "d": ("disarm", {}),
        "t": ("takeoff", {}),
        "o": ("offboard", {}),
        "h": ("hold", {}),
        "l": ("land", {}),
        "m": ("set_mode", {}),  # the mode is filled in by resolve_key: the other one than the status's
        "K": ("kill", {"confirm": True}),  # sent only on a second K (resolve_key)
        "q": (QUIT, {}),
    }
)
"""Key (as curses' ``getkey`` names it) -> (command, args) on the control socket."""

KILL_KEY = "K"

KEY_HELP = (
    "<-/[ yaw+  ->/] yaw-  space stop yaw  a arm  d disarm  t takeoff  o offboard  h hold  l land  "
    "m mode  K kill  q quit"
)
"""The key help line (the console's last line)."""

_MODES = ("baseline", "proposed")

_STATUS_TIMEOUT_S = 1.0
"""Timeout of one status poll [s]: a status reply is immediate; a slow one shows as 'not connected'."""

_COMMAND_TIMEOUT_S = 20.0
"""Timeout of one key's command [s]: above the daemon's own bound on an autopilot command (15 s)."""

_BAR_WIDTH = 30
"""Characters of the force-rate bar (the threshold sits at ``_BAR_THRESHOLD_FRACTION`` of it)."""

_BAR_THRESHOLD_FRACTION = 0.75

_MB = 1e6


@dataclass(frozen=True)
class KeyOutcome:
    """What one key does: ``request`` to send (command, args) or None, ``quit`` the console,
    ``kill_armed`` (the next ``K`` sends kill), ``message`` for the operator."""

    request: tuple[str, dict[str, Any]] | None
    quit: bool
    kill_armed: bool
    message: str


def resolve_key(key: str, status: Mapping[str, Any], kill_armed: bool) -> KeyOutcome:
    """The outcome of ``key`` given the last ``status`` reply and whether kill awaits its confirmation.

    While kill is armed, a second ``K`` sends ``kill`` with ``{"confirm": true}`` and any other key only
    cancels (it does not also act). ``m`` asks for the mode other than the status's (nothing when the
    status has no known mode). Keys not in :data:`KEYMAP` do nothing. Pure.
    """
    if kill_armed:
        if key == KILL_KEY:
            command, args = KEYMAP[KILL_KEY]
            return KeyOutcome((command, dict(args)), False, False, "kill sent")
        return KeyOutcome(None, False, False, "kill cancelled")
    entry = KEYMAP.get(key)
    if entry is None:
        return KeyOutcome(None, False, False, "" if key == "KEY_RESIZE" else f"key {key!r} does nothing")
    command, args = entry
    if command == QUIT:
        return KeyOutcome(None, True, False, "")
    if command == "kill":
        return KeyOutcome(
            None, False, True, "KILL stops the motors: press K again to confirm, any key cancels"
        )
    if command == "set_mode":
        mode = status.get("mode")
        if mode not in _MODES:
            return KeyOutcome(None, False, False, "mode unknown (no status yet): cannot toggle")
        other = _MODES[1 - _MODES.index(mode)]
        return KeyOutcome(("set_mode", {"mode": other}), False, False, f"set_mode {other}")
    return KeyOutcome((command, dict(args)), False, False, command)


# --- drawing ----------------------------------------------------------------------------------------


def _num(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _fmt(value: Any, spec: str, unknown: str = "?") -> str:
    number = _num(value)
    return unknown if number is None else format(number, spec)


def _yes_no(value: Any) -> str:
    return "yes" if value is True else "no" if value is False else "?"


def _word(value: Any) -> str:
    return value if isinstance(value, str) and value else "?"


def _duration(value: Any) -> str:
    seconds = _num(value)
    if seconds is None or seconds < 0:
        return "?"
    whole = int(seconds)
    return f"{whole // 3600}:{whole // 60 % 60:02d}:{whole % 60:02d}"


def _bar(rate: float | None, threshold: float | None) -> str:
    if rate is None or threshold is None or threshold <= 0:
        return ""
    full = threshold / _BAR_THRESHOLD_FRACTION
    filled = max(0, min(_BAR_WIDTH, round(_BAR_WIDTH * rate / full)))
    mark = round(_BAR_WIDTH * _BAR_THRESHOLD_FRACTION)
    cells = ["#" if i < filled else "." for i in range(_BAR_WIDTH)]
    cells[min(mark, _BAR_WIDTH - 1)] = "|"
    return "[" + "".join(cells) + "]" + (" OVER" if rate >= threshold else "")


def render_status(status: Mapping[str, Any], width: int) -> list[str]:
    """The lines drawing one ``status`` reply, each at most ``width`` characters (at least 1).

    Shows what is present and ``?`` for what is missing or of the wrong type (never raises): header (pid,
    uptime, ready, phase, mode), autopilot (mode, armed, landed state, whether teleopd steers, yaw rate
    command), the geofence (inside / outside, by how much, holds requested), the force estimate [N] and its
    rate's norm against the threshold [N/s] with a bar, device health (with each non-ok device's error),
    per-task rate [Hz], lateness p50/p99 [ms] and overruns, the real-time settings in effect (policy,
    priority, CPUs, memory locked, GC frozen) with the longest gap between two haptic ticks [ms], the
    recording (path, size [MB]), and the Foxglove live view when it is enabled (address, clients, messages
    sent and dropped, why it is not serving). Pure.
    """
    width = max(1, int(width))
    lines = [
        f"teleopd  pid {_fmt(status.get('pid'), '.0f')}  up {_duration(status.get('uptime_s'))}  "
        f"ready {_yes_no(status.get('ready'))}  phase {_word(status.get('phase')).upper()}  "
        f"mode {_word(status.get('mode'))}",
        f"autopilot {_word(status.get('autopilot_mode'))}  armed {_yes_no(status.get('armed'))}  "
        f"{_word(status.get('landed_state'))}  steering {_yes_no(status.get('offboard_under_control'))}  "
        f"yaw rate cmd {_fmt(status.get('yaw_rate_cmd_rad_s'), '+.2f')} rad/s",
    ]
    fence = status.get("geofence")
    if isinstance(fence, Mapping):
        lines.append(
            f"geofence {_word(fence.get('state'))}  outside {_fmt(fence.get('outside_m'), '.2f')} m  "
            f"holds {_fmt(fence.get('holds_requested'), '.0f')}"
        )
    force = status.get("force_n")
    if isinstance(force, Sequence) and not isinstance(force, str) and len(force) == 3:
        parts = [_fmt(f, "+7.2f", "      ?") for f in force]
        numbers = [_num(f) for f in force]
        norm = (
            math.sqrt(sum(f * f for f in numbers if f is not None))
            if all(n is not None for n in numbers)
            else None
        )
        lines.append(f"force    [{' '.join(parts)}] N   |f| {_fmt(norm, '.2f')} N")
    else:
        lines.append("force    ? (no estimate yet)")
    rate, threshold = _num(status.get("force_rate_n_s")), _num(status.get("threshold_n_s"))
    bar = _bar(rate, threshold)
    lines.append(f"rate     {_fmt(rate, '6.2f')} N/s  threshold {_fmt(threshold, '.2f')} N/s  {bar}".rstrip())
    devices = status.get("devices")
    if isinstance(devices, Mapping) and devices:
        summary, problems = [], []
        for name, health in devices.items():
            state = _word(health.get("state")) if isinstance(health, Mapping) else "?"
            summary.append(f"{name} {state if state == 'ok' else state.upper()}")
            error = health.get("error") if isinstance(health, Mapping) else None
            if state != "ok" and isinstance(error, str) and error:
                problems.append(f"  {name}: {error}")
        lines.append("devices  " + "  ".join(summary))
        lines.extend(problems)
    else:
        lines.append("devices  ?")
    tasks = status.get("tasks")
    if isinstance(tasks, Mapping) and tasks:
        lines.append(f"{'task':<14}{'rate Hz':>9}{'p50 ms':>9}{'p99 ms':>9}{'overruns':>10}")
        for name, stats in tasks.items():
            stats = stats if isinstance(stats, Mapping) else {}
            p50 = _num(stats.get("lateness_p50_s"))
            p99 = _num(stats.get("lateness_p99_s"))
            lines.append(
                f"{name!s:<14}{_fmt(stats.get('rate_hz'), '9.1f', '        ?')}"
                f"{_fmt(None if p50 is None else p50 * 1e3, '9.3f', '        ?')}"
                f"{_fmt(None if p99 is None else p99 * 1e3, '9.3f', '        ?')}"
                f"{_fmt(stats.get('overruns'), '10.0f', '         ?')}"
            )
    rt = status.get("realtime")
    if isinstance(rt, Mapping):
        gap = _num(rt.get("haptic_max_gap_s"))
        cpus = rt.get("cpus")
        cpu_text = (
            ",".join(str(c) for c in cpus)
            if isinstance(cpus, Sequence) and not isinstance(cpus, str)
            else "?"
        )
        lines.append(
            f"realtime {_word(rt.get('policy'))} {_fmt(rt.get('priority'), '.0f')}  cpus {cpu_text or '?'}  "
            f"mlock {_yes_no(rt.get('memory_locked'))}  gc frozen {_yes_no(rt.get('gc_frozen'))}  "
            f"haptic max gap {_fmt(None if gap is None else gap * 1e3, '.2f')} ms"
        )
    recording = status.get("recording")
    if isinstance(recording, Mapping) and recording:
        size = _num(recording.get("bytes"))
        error = recording.get("error")
        lines.append(
            f"recording {_word(recording.get('path'))}  "
            f"{_fmt(None if size is None else size / _MB, '.1f')} MB"
            + (f"  ERROR {error}" if isinstance(error, str) and error else "")
        )
    else:
        lines.append("recording ?")
    fox = status.get("foxglove")
    if isinstance(fox, Mapping) and fox.get("enabled") is True:
        error = fox.get("error")
        lines.append(
            f"foxglove {_word(fox.get('address')) if fox.get('address') else 'NOT SERVING'}  "
            f"clients {_fmt(fox.get('clients'), '.0f')}  sent {_fmt(fox.get('sent'), '.0f')}  "
            f"dropped {_fmt(fox.get('dropped'), '.0f')}"
            + (f"  ERROR {error}" if isinstance(error, str) and error else "")
        )
    return [line[:width] for line in lines]


def render_footer(message: str, kill_armed: bool, connection_error: str | None, width: int) -> list[str]:
    """The bottom lines: the connection problem (if any), the last message, the key help; each at most
    ``width`` characters. Pure."""
    width = max(1, int(width))
    lines = []
    if connection_error:
        lines.append(f"NOT CONNECTED: {connection_error}")
    if kill_armed:
        lines.append("KILL: press K again to stop the motors; any other key cancels")
    elif message:
        lines.append(message)
    lines.append(KEY_HELP)
    return [line[:width] for line in lines]


class YawRateOwnership:
    """Whether the daemon's yaw rate command is one this console set, so quitting resets only that.

    ``sent(rate, prior)`` after a set_yaw_rate this console got accepted (``rate``: the rate in force
    from the reply [rad/s], ``prior``: the status's rate before it, None when unknown); ``polled(rate)``
    with each status reply's rate: a rate that is neither the console's nor the prior one (the status
    snapshot lags by up to one status period) means another client set it, and the console no longer
    owns it. ``reset_on_quit`` is True when the console owns a non-zero rate. Pure.
    """

    _TOLERANCE_RAD_S = 1e-9

    def __init__(self) -> None:
        self._own: float | None = None
        self._prior: float | None = None

    def sent(self, rate_rad_s: float, prior_rad_s: float | None) -> None:
        self._own, self._prior = rate_rad_s, prior_rad_s

    def polled(self, rate_rad_s: float | None) -> None:
        if self._own is None or rate_rad_s is None:
            return
        if abs(rate_rad_s - self._own) <= self._TOLERANCE_RAD_S:
            self._prior = None  # the snapshot caught up: from now on any other rate is someone else's
            return
        if self._prior is not None and abs(rate_rad_s - self._prior) <= self._TOLERANCE_RAD_S:
            return
        self._own = self._prior = None

    @property
    def reset_on_quit(self) -> bool:
        return self._own is not None and self._own != 0.0


# --- the curses shell -------------------------------------------------------------------------------


def run_console(socket_path: Path, refresh_hz: float = 10.0) -> int:
    """The console on this terminal until ``q``; returns the exit code (0).

    Polls ``status`` at ``refresh_hz`` [Hz] and shows 'NOT CONNECTED' (and keeps retrying) while the
    daemon does not answer; each key's command is sent at once and its reply shown (the screen waits for
    that reply, at most ``_COMMAND_TIMEOUT_S``). On quit, a non-zero yaw rate this console set (and no
    other client changed since) is set back to 0 (:class:`YawRateOwnership`).
    Raises TeleopdError when not on a terminal or for a non-positive ``refresh_hz``.
    """
    if not refresh_hz > 0:
        raise TeleopdError(f"teleopd console: refresh rate must be > 0 Hz, found {refresh_hz}")
    if not (sys.stdin.isatty() and sys.stdout.isatty()):
        raise TeleopdError("teleopd console needs a terminal; for scripts use `teleopd status --json`")
    import curses

    console = _Console(socket_path, refresh_hz)
    code: int = curses.wrapper(console.run)
    return code


class _Console:
    def __init__(self, socket_path: Path, refresh_hz: float) -> None:
        self._path = socket_path
        self._period_s = 1.0 / refresh_hz
        self._status: dict[str, Any] = {}
        self._error: str | None = "connecting..."
        self._message = ""
        self._kill_armed = False
        self._yaw = YawRateOwnership()

    def run(self, screen: Any) -> int:
        import curses

        with contextlib.suppress(curses.error):  # a terminal without an invisible cursor
            curses.curs_set(0)
        screen.keypad(True)
        clock = MonotonicClock()
        next_poll_s = clock.now()
        while True:
            now_s = clock.now()
            if now_s >= next_poll_s:
                self._poll()
                next_poll_s = now_s + self._period_s
            self._draw(screen)
            screen.timeout(max(1, int((next_poll_s - clock.now()) * 1000)))
            try:
                key = screen.getkey()
            except curses.error:  # no key within the timeout
                continue
            outcome = resolve_key(key, self._status, self._kill_armed)
            self._kill_armed = outcome.kill_armed
            self._message = outcome.message
            if outcome.quit:
                self._stop_yaw()
                return 0
            if outcome.request is not None:
                self._draw(screen)
                self._send(*outcome.request)

    def _poll(self) -> None:
        try:
            reply = request(self._path, "status", timeout_s=_STATUS_TIMEOUT_S)
        except TeleopdError as exc:
            self._error = str(exc)
            return
        if reply.get("ok"):
            self._status, self._error = reply, None
            self._yaw.polled(_num(reply.get("yaw_rate_cmd_rad_s")))
        else:
            self._error = str(reply.get("error", "status refused"))

    def _send(self, command: str, args: dict[str, Any]) -> None:
        try:
            reply = request(self._path, command, args, timeout_s=_COMMAND_TIMEOUT_S)
        except TeleopdError as exc:
            self._message = f"{command}: {exc}"
            return
        if reply.get("ok"):
            if command == "set_yaw_rate":
                rate = _num(reply.get("yaw_rate_rad_s"))
                requested = _num(args.get("yaw_rate_rad_s"))
                in_force = rate if rate is not None else requested
                if in_force is not None:
                    self._yaw.sent(in_force, _num(self._status.get("yaw_rate_cmd_rad_s")))
            details = ", ".join(f"{k}={v}" for k, v in reply.items() if k != "ok")
            self._message = f"{command}: ok" + (f" ({details})" if details else "")
        else:
            self._message = f"{command}: REFUSED: {reply.get('error', 'no reason given')}"

    def _stop_yaw(self) -> None:
        if self._yaw.reset_on_quit:
            self._send("set_yaw_rate", {"yaw_rate_rad_s": 0.0})

    def _draw(self, screen: Any) -> None:
        import curses

        height, width = screen.getmaxyx()
        usable = max(1, width - 1)  # the bottom-right cell cannot be written without an error
        body = render_status(self._status, usable)
        footer = render_footer(self._message, self._kill_armed, self._error, usable)
        screen.erase()
        rows = max(0, height - len(footer))
        for row, line in enumerate(body[:rows]):
            attribute = curses.A_BOLD if row == 0 else curses.A_NORMAL
            if " LOST" in line or " FAULT" in line or "OVER" in line or "ERROR" in line:
                attribute = curses.A_BOLD
            _put(screen, row, line, attribute)
        for offset, line in enumerate(footer):
            attribute = curses.A_REVERSE if line.startswith(("KILL", "NOT CONNECTED")) else curses.A_NORMAL
            _put(screen, max(0, height - len(footer)) + offset, line, attribute)
        screen.refresh()


def _put(screen: Any, row: int, text: str, attribute: int) -> None:
    import curses

    with contextlib.suppress(curses.error):  # off a tiny screen
        screen.addstr(row, 0, text, attribute)
