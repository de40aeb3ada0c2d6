"""``rates.loop_wait: spin``: the real-clock event loop waits in short select() slices instead of one long
wait; it must still be a complete event loop: timers, sockets, wake-ups from other threads (no timing is
asserted here beyond "not early": bench/autopilot_link.py measures)."""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import pytest

from teleopd.clock import SpinningSelector, realtime_event_loop


def run_on(wait: str, coro_fn) -> object:  # type: ignore[no-untyped-def]
    with asyncio.Runner(loop_factory=lambda: realtime_event_loop(wait)) as runner:
        return runner.run(coro_fn())


@pytest.mark.parametrize("wait", ["sleep", "spin"])
def test_timers_sockets_and_other_threads_wake_the_loop(wait: str) -> None:
    async def body() -> tuple[float, bytes, str, bool]:
        loop = asyncio.get_running_loop()
        spinning = isinstance(loop._selector, SpinningSelector)  # type: ignore[attr-defined]
        # a timer fires, not early
        t0 = time.perf_counter()
        await asyncio.sleep(0.01)
        slept = time.perf_counter() - t0
        # a datagram that arrives while the loop waits is delivered
        got: asyncio.Future[bytes] = loop.create_future()

        class Rx(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: object) -> None:
                if not got.done():
                    got.set_result(data)

        rx, _ = await loop.create_datagram_endpoint(Rx, local_addr=("127.0.0.1", 0))
        port = rx.get_extra_info("sockname")[1]
        tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sender = threading.Timer(0.02, lambda: tx.sendto(b"pose", ("127.0.0.1", port)))
        sender.start()
        data = await asyncio.wait_for(got, 5.0)
        rx.close()
        tx.close()
        # a thread's call_soon_threadsafe and run_in_executor wake it too
        woken: asyncio.Future[str] = loop.create_future()
        threading.Timer(0.02, lambda: loop.call_soon_threadsafe(woken.set_result, "woken")).start()
        note = await asyncio.wait_for(woken, 5.0)
        assert await loop.run_in_executor(None, lambda: 41 + 1) == 42
        return slept, data, note, spinning

    slept, data, note, spinning = run_on(wait, body)  # type: ignore[misc]
    assert slept >= 0.01
    assert data == b"pose" and note == "woken"
    assert spinning is (wait == "spin")


def test_an_unknown_wait_is_refused_naming_the_choices() -> None:
    with pytest.raises(ValueError, match="'sleep' or 'spin'"):
        realtime_event_loop("busy")


def test_the_daemon_runs_its_tasks_on_a_spinning_loop(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from teleopd.config import load_raw
    from teleopd.record.reader import read_run
    from teleopd.runner import run_daemon

    overrides = ["rates.loop_wait=spin"]
    if "service" in load_raw().values:
        overrides.append(f"service.control_socket={tmp_path / 'control.sock'}")
    result = run_daemon(overrides=overrides, out=tmp_path / "run.mcap", duration_s=1.5)
    assert result.summary["setpoints_sent"] > 0
    run = read_run(tmp_path / "run.mcap")
    assert len(run.messages["/haptic/state"]) > 100 and len(run.messages["/uam/command"]) > 50


def test_a_spinning_wait_is_made_of_real_waits_so_other_threads_get_the_gil(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    # (a pure busy-wait held the GIL: a thread's 1 ms sleep came back 7 ms late at p50, 107 ms at worst)
    import selectors

    from teleopd.clock import SPIN_POLL_S

    waits: list[float] = []
    inside_s = [0.0]
    real = selectors.SelectSelector.select

    def recording(self, timeout=None):  # type: ignore[no-untyped-def]
        waits.append(timeout)
        t = time.perf_counter()
        try:
            return real(self, timeout)
        finally:
            inside_s[0] += time.perf_counter() - t

    monkeypatch.setattr(selectors.SelectSelector, "select", recording)
    sel = SpinningSelector()
    t0 = time.perf_counter()
    assert sel.select(0.005) == []
    total = time.perf_counter() - t0
    sel.close()
    assert total >= 0.005
    # every slice is a real wait with a timeout (the GIL released), and the time is spent in them
    assert waits and all(w is not None and 0 < w <= SPIN_POLL_S for w in waits[:-1]), waits[:5]
    assert inside_s[0] >= 0.5 * total, (inside_s[0], total)
