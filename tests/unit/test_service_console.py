"""The operator console (teleopd.service.console): pure drawing and keys, and the curses shell on a pty."""

from __future__ import annotations

import asyncio
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.errors import TeleopdError
from teleopd.service.console import (
    KEYMAP,
    YAW_RATE_STEP_RAD_S,
    YawRateOwnership,
    render_footer,
    render_status,
    resolve_key,
    run_console,
)

STATUS: dict[str, Any] = {
    "ok": True,
    "ready": True,
    "pid": 4242,
    "uptime_s": 3723.9,
    "mode": "proposed",
    "phase": "recovery",
    "armed": True,
    "autopilot_mode": "OFFBOARD",
    "yaw_rate_cmd_rad_s": 0.3,
    "devices": {
        "haptic_bus": {"state": "ok", "error": None},
        "mocap": {"state": "lost", "error": "no frame for 0.5 s: check Motive streaming"},
    },
    "tasks": {
        "control": {"rate_hz": 249.8, "lateness_p50_s": 0.00012, "lateness_p99_s": 0.0011, "overruns": 3}
    },
    "realtime": {
        "policy": "fifo",
        "priority": 50,
        "cpus": [2, 3],
        "memory_locked": True,
        "gc_frozen": True,
        "haptic_max_gap_s": 0.00213,
    },
    "force_n": [1.5, -0.25, 9.75],
    "force_rate_n_s": 9.0,
    "threshold_n_s": 7.5,
    "recording": {
        "path": "/var/lib/teleopd/teleopd-20261217T031500Z.mcap",
        "bytes": 12_345_678,
        "error": None,
    },
    "foxglove": {
        "enabled": True,
        "address": "ws://127.0.0.1:8765",
        "clients": 2,
        "subscriptions": 5,
        "sent": 12345,
        "dropped": 7,
        "error": None,
    },
}


def test_render_status_shows_every_field_of_a_full_status() -> None:
    text = "\n".join(render_status(STATUS, 200))
    for expected in [
        "pid 4242",
        "up 1:02:03",
        "ready yes",
        "phase RECOVERY",
        "mode proposed",
        "autopilot OFFBOARD",
        "armed yes",
        "yaw rate cmd +0.30 rad/s",
        "[  +1.50   -0.25   +9.75] N",
        "|f| 9.87 N",
        "9.00 N/s  threshold 7.50 N/s",
        "OVER",
        "haptic_bus ok  mocap LOST",
        "  mocap: no frame for 0.5 s: check Motive streaming",
        "control           249.8    0.120    1.100         3",
        "recording /var/lib/teleopd/teleopd-20261217T031500Z.mcap  12.3 MB",
        "realtime fifo 50  cpus 2,3  mlock yes  gc frozen yes  haptic max gap 2.13 ms",
        "foxglove ws://127.0.0.1:8765  clients 2  sent 12345  dropped 7",
    ]:
        assert expected in text, expected


def test_the_foxglove_line_shows_why_the_live_view_is_not_serving_and_nothing_when_disabled() -> None:
    error = "service.foxglove.port: cannot serve the live view on 127.0.0.1:8765 (in use)"
    failed = {**STATUS, "foxglove": {**STATUS["foxglove"], "address": "", "clients": 0, "error": error}}
    line = next(ln for ln in render_status(failed, 300) if ln.startswith("foxglove"))
    assert line.startswith("foxglove NOT SERVING  clients 0") and line.endswith(f"ERROR {error}")
    disabled = {**STATUS, "foxglove": {"enabled": False}}
    assert not any(ln.startswith("foxglove") for ln in render_status(disabled, 300))


def test_the_rate_bar_fills_in_proportion_and_marks_the_threshold() -> None:
    below = next(
        line for line in render_status({**STATUS, "force_rate_n_s": 3.75}, 200) if line.startswith("rate")
    )
    assert "OVER" not in below
    bar = below[below.index("[") + 1 : below.index("]")]
    # half the threshold, which sits at 75 % of the 30 cells (cell 22): 11 cells filled
    assert bar.count("#") == 11 and bar[22] == "|" and len(bar) == 30


def test_render_status_of_an_empty_status_shows_question_marks_without_raising() -> None:
    lines = render_status({}, 80)
    assert lines[0].startswith("teleopd  pid ?  up ?  ready ?  phase ?")
    assert "force    ? (no estimate yet)" in lines
    assert "devices  ?" in lines and "recording ?" in lines


json_like = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)
status_keys = st.sampled_from([*sorted(STATUS), "other"])


@settings(max_examples=150, deadline=None)
@given(st.dictionaries(status_keys, json_like, max_size=12), st.integers(min_value=-5, max_value=300))
def test_render_status_never_raises_and_never_exceeds_the_width(status: dict[str, Any], width: int) -> None:
    lines = render_status(status, width)
    assert lines and all(isinstance(line, str) and len(line) <= max(1, width) for line in lines)


@settings(max_examples=60, deadline=None)
@given(
    st.dictionaries(st.sampled_from(sorted(STATUS)), json_like, max_size=12), st.sampled_from(sorted(STATUS))
)
def test_render_status_tolerates_any_value_under_any_known_key(status: dict[str, Any], key: str) -> None:
    render_status({**STATUS, **status}, 120)


def test_render_footer_shows_connection_problems_the_kill_prompt_and_the_help() -> None:
    lines = render_footer(
        "arm: ok", kill_armed=False, connection_error="no teleopd control socket", width=300
    )
    assert lines[0] == "NOT CONNECTED: no teleopd control socket"
    assert lines[1] == "arm: ok"
    assert "K kill" in lines[-1] and "q quit" in lines[-1]
    assert render_footer("x", kill_armed=True, connection_error=None, width=300)[0].startswith(
        "KILL: press K"
    )
    assert all(len(line) <= 10 for line in render_footer("long message", True, "err", 10))


def test_the_keymap_has_the_ground_station_keys_and_sends_only_known_commands() -> None:
    commands = {
        "status",
        "arm",
        "disarm",
        "takeoff",
        "offboard",
        "hold",
        "land",
        "kill",
        "set_yaw_rate",
        "set_mode",
        "stop",
    }
    assert {"KEY_LEFT", "KEY_RIGHT", "[", "]", "a", "d", "t", "o", "h", "l", "m", "K", "q"} <= set(KEYMAP)
    assert {command for command, _ in KEYMAP.values()} - {"quit"} <= commands
    assert KEYMAP["KEY_LEFT"] == ("set_yaw_rate", {"yaw_rate_rad_s": YAW_RATE_STEP_RAD_S})
    assert KEYMAP["]"] == ("set_yaw_rate", {"yaw_rate_rad_s": -YAW_RATE_STEP_RAD_S})
    assert KEYMAP[" "] == ("set_yaw_rate", {"yaw_rate_rad_s": 0.0})


@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("a", ("arm", {})),
        ("d", ("disarm", {})),
        ("o", ("offboard", {})),
        ("h", ("hold", {})),
        ("l", ("land", {})),
        ("KEY_LEFT", ("set_yaw_rate", {"yaw_rate_rad_s": YAW_RATE_STEP_RAD_S})),
        ("KEY_DOWN", ("set_yaw_rate", {"yaw_rate_rad_s": 0.0})),
        ("x", None),
    ],
)
def test_a_key_sends_its_command(key: str, expected: tuple[str, dict[str, Any]] | None) -> None:
    outcome = resolve_key(key, STATUS, kill_armed=False)
    assert outcome.request == expected and not outcome.quit and not outcome.kill_armed


@pytest.mark.parametrize(("mode", "other"), [("baseline", "proposed"), ("proposed", "baseline")])
def test_m_asks_for_the_other_mode(mode: str, other: str) -> None:
    assert resolve_key("m", {"mode": mode}, False).request == ("set_mode", {"mode": other})


def test_m_without_a_known_mode_sends_nothing() -> None:
    outcome = resolve_key("m", {}, False)
    assert outcome.request is None and "cannot toggle" in outcome.message


def test_kill_needs_a_second_k_and_any_other_key_cancels_it() -> None:
    # given K pressed once: nothing is sent, the console asks for confirmation
    first = resolve_key("K", STATUS, kill_armed=False)
    assert first.request is None and first.kill_armed
    # when K again: kill with confirm
    assert resolve_key("K", STATUS, kill_armed=True).request == ("kill", {"confirm": True})
    # when another key instead: cancelled, and that key does not act either
    cancelled = resolve_key("a", STATUS, kill_armed=True)
    assert cancelled.request is None and not cancelled.kill_armed and cancelled.message == "kill cancelled"


def test_q_quits() -> None:
    assert resolve_key("q", STATUS, False).quit


def test_quit_resets_no_yaw_rate_the_console_never_set() -> None:
    # given a console that sent no yaw rate while the status shows one set by another client
    yaw = YawRateOwnership()
    yaw.polled(0.3)
    # then quitting resets nothing
    assert not yaw.reset_on_quit


def test_quit_resets_the_yaw_rate_the_console_set_even_before_the_status_shows_it() -> None:
    yaw = YawRateOwnership()
    yaw.sent(0.1, prior_rad_s=0.0)
    assert yaw.reset_on_quit
    yaw.polled(0.0)  # a status snapshot older than the set
    assert yaw.reset_on_quit
    yaw.polled(0.1)
    assert yaw.reset_on_quit


def test_quit_leaves_a_yaw_rate_another_client_set_after_the_console() -> None:
    yaw = YawRateOwnership()
    yaw.sent(0.1, prior_rad_s=0.0)
    yaw.polled(0.1)
    yaw.polled(0.0)  # another client stopped it: after the snapshot caught up, this is not a lag
    assert not yaw.reset_on_quit
    yaw.sent(-0.1, prior_rad_s=0.0)
    yaw.polled(0.25)  # another client's rate
    assert not yaw.reset_on_quit


def test_quit_after_the_console_set_the_rate_to_zero_sends_nothing() -> None:
    yaw = YawRateOwnership()
    yaw.sent(0.1, prior_rad_s=None)
    yaw.sent(0.0, prior_rad_s=0.1)
    assert not yaw.reset_on_quit


def test_run_console_refuses_without_a_terminal_and_with_a_bad_rate(tmp_path: Path) -> None:
    with pytest.raises(TeleopdError, match="refresh rate must be > 0"):
        run_console(tmp_path / "c.sock", refresh_hz=0.0)
    if not (sys.stdin.isatty() and sys.stdout.isatty()):
        with pytest.raises(TeleopdError, match="needs a terminal"):
            run_console(tmp_path / "c.sock")


# --- the curses shell on a real pseudo-terminal, against a real control socket --------------------------

CONSOLE_CHILD = (
    "import sys; from pathlib import Path; from teleopd.service.console import run_console; "
    "sys.exit(run_console(Path(sys.argv[1]), refresh_hz=20.0))"
)


@pytest.fixture
def sock_dir() -> Iterator[Path]:
    directory = Path(tempfile.mkdtemp(prefix="tcon", dir="/tmp"))
    yield directory
    shutil.rmtree(directory, ignore_errors=True)


@pytest.mark.parametrize(
    ("key", "sent", "reset_on_quit"),
    [
        (b"a", ("arm", {}), False),
        (b"[", ("set_yaw_rate", {"yaw_rate_rad_s": YAW_RATE_STEP_RAD_S}), True),
    ],
)
def test_the_console_on_a_terminal_shows_status_and_sends_keys(
    sock_dir: Path, key: bytes, sent: tuple[str, dict[str, Any]], reset_on_quit: bool
) -> None:
    from teleopd.service.control import ControlServer

    calls: list[tuple[str, dict[str, Any]]] = []

    async def handler(command: str, args: Mapping[str, Any]) -> Mapping[str, Any]:
        calls.append((command, dict(args)))
        return STATUS if command == "status" else {"command": command}

    async def read_until(master: int, needle: bytes, seen: bytearray) -> None:
        loop = asyncio.get_running_loop()
        while needle not in seen:
            ready: Any = await loop.run_in_executor(None, select.select, [master], [], [], 0.1)
            if ready[0]:
                seen += os.read(master, 65536)

    async def body() -> None:
        server = ControlServer(sock_dir / "c.sock", handler, commands=list(KEYMAP_COMMANDS))
        await server.start()
        master, slave = os.openpty()
        env = {**os.environ, "TERM": "xterm", "LINES": "30", "COLUMNS": "120"}
        child = subprocess.Popen(
            [sys.executable, "-c", CONSOLE_CHILD, str(sock_dir / "c.sock")],
            stdin=slave,
            stdout=slave,
            stderr=slave,
            env=env,
            start_new_session=True,
        )
        os.close(slave)
        seen = bytearray()
        try:
            # then the status is drawn
            await asyncio.wait_for(read_until(master, b"OFFBOARD", seen), 10.0)
            # when the operator presses a key (a: arm, or [: yaw left), then q
            os.write(master, key)
            await asyncio.wait_for(_until(lambda: sent in calls), 10.0)
            os.write(master, b"q")
            code = await asyncio.wait_for(asyncio.get_running_loop().run_in_executor(None, child.wait), 10.0)
        finally:
            if child.poll() is None:
                os.killpg(child.pid, signal.SIGKILL)
                child.wait()
            os.close(master)
            await server.close()
        # then the key's command was sent, the exit code is 0, and quitting set the yaw rate back to 0
        # only when this console had set it (the status's 0.3 was set by someone else)
        assert code == 0
        assert (("set_yaw_rate", {"yaw_rate_rad_s": 0.0}) in calls) is reset_on_quit
        assert json.dumps(calls)  # plain data only

    asyncio.run(body())


KEYMAP_COMMANDS = (
    "status",
    "arm",
    "disarm",
    "offboard",
    "hold",
    "land",
    "kill",
    "set_yaw_rate",
    "set_mode",
    "stop",
)


async def _until(condition: Any) -> None:
    while not condition():
        await asyncio.sleep(0.01)
