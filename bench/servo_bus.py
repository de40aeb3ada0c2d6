"""Benchmark: the Dynamixel driver against the wire-level emulator (5 servos, through dynamixel-sdk).

Measures and prints (asserts nothing):

* back-to-back cycles (read of all 5 servos + goal write, as fast as they go): cycles per second and the
  p50 / p99 / max cycle period;
* paced cycles at a target rate (default 1 kHz, absolute deadlines, missed deadlines skipped as the
  daemon's scheduler does): achieved rate, p99 period, how late each tick woke, deadlines skipped;
* the event-loop busy time per tick: the wall time the loop spends running callbacks and task steps
  (every ``asyncio.Handle._run``, timed with ``perf_counter``) per paced tick, minus the same loop
  pacing itself with no bus calls, so only what read() + write_goals() cost the loop remains. (Not
  ``thread_time``: on this project's VM it charges ~0.2 ms per tick to a loop that only sleeps.)

The emulator runs in a child process (its own interpreter and GIL, as real servos are outside teleopd),
serving a pty with the first-order plant. Usage: ``python bench/servo_bus.py [--seconds S] [--rate-hz N]
[--sync-read] [--loop-wait sleep|spin]`` (``--sync-read``: SYNC READ 0x82 instead of FAST SYNC READ;
``--loop-wait``: config ``rates.loop_wait``).
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import statistics
import subprocess
import sys
import time
from typing import Any

import numpy as np
from _host import figure, speed_line

from drivers.dynamixel import factory
from teleopd.clock import MonotonicClock, realtime_event_loop
from teleopd.config import load_raw
from teleopd.wiring import RuntimeParams, load_params

EMULATOR_SCRIPT = """
import asyncio, json, sys
from drivers.emulators.dxl_servo import FirstOrderPlant
from drivers.emulators.dynamixel import DynamixelBusEmulator
from teleopd.clock import MonotonicClock

async def main():
    emu = DynamixelBusEmulator([(i, "XM430-W350") for i in range(1, 6)], MonotonicClock(), FirstOrderPlant(5))
    await emu.start()
    print(json.dumps({"port": emu.port_path}), flush=True)
    loop = asyncio.get_running_loop()
    await loop.run_in_executor(None, sys.stdin.read)  # serve until the parent closes stdin
    print(json.dumps({"packets": emu.stats.packets}), flush=True)
    await emu.stop()

asyncio.run(main())
"""


@functools.cache
def params() -> RuntimeParams:
    return load_params([], [])


def make_bus(port: str, clock: MonotonicClock, sync_read: bool) -> Any:
    section = dict(load_raw().values["devices"]["haptic_bus"])
    section.update(driver="dynamixel", port=port, fast_sync_read="never" if sync_read else "auto")
    settings = factory.parse_settings("haptic_bus", section, "devices.haptic_bus")
    return factory.create("haptic_bus", settings, clock, params())


def percentiles_us(periods_s: list[float]) -> str:
    a = np.asarray(periods_s) * 1e6
    return f"p50 {np.percentile(a, 50):.0f} us, p99 {np.percentile(a, 99):.0f} us, max {a.max():.0f} us"


async def back_to_back(bus: Any, clock: MonotonicClock, seconds: float) -> None:
    goal = np.zeros(5)
    stamps = []
    invalid = 0
    end = clock.now() + seconds
    while clock.now() < end:
        r = await bus.read()
        invalid += not r.valid
        await bus.write_goals(goal)
        stamps.append(clock.now())
    periods = np.diff(stamps).tolist()
    rate = len(periods) / (stamps[-1] - stamps[0])
    print(f"back-to-back: {rate:.0f} cycles/s; {percentiles_us(periods)}; invalid readings {invalid}")
    figure("servo bus read + write back to back (5 servos)", round(rate), "cycles/s", ">= 1000", rate >= 1000)


async def paced(
    bus: Any | None, clock: MonotonicClock, seconds: float, rate_hz: float
) -> tuple[float, int, float]:
    """Run ticks on absolute deadlines; returns (loop-thread CPU seconds, ticks, achieved rate [Hz])."""
    goal = np.zeros(5)
    period = 1.0 / rate_hz
    n = int(seconds * rate_hz)
    t0 = clock.now() + 0.01
    starts = []
    lateness = []
    invalid = 0
    skipped = 0
    busy0 = LOOP_BUSY.seconds
    k = 0
    for _ in range(n):
        await clock.sleep_until(t0 + k * period)
        now = clock.now()
        starts.append(now)
        lateness.append(now - (t0 + k * period))
        if bus is not None:
            r = await bus.read()
            invalid += not r.valid
            await bus.write_goals(goal)
        k += 1
        behind = (
            int((clock.now() - t0) / period) + 1 - k
        )  # deadlines already past: skipped, as the scheduler does
        if behind > 0:
            skipped += behind
            k += behind
    cpu = LOOP_BUSY.seconds - busy0
    periods = np.diff(starts).tolist()
    achieved = len(periods) / (starts[-1] - starts[0])
    if bus is not None:
        print(
            f"paced at {rate_hz:.0f} Hz: achieved {achieved:.0f} Hz; "
            f"period {percentiles_us(periods)}; wake-up lateness {percentiles_us(lateness)}; "
            f"deadlines skipped {skipped}; invalid readings {invalid}"
        )
    return cpu, n, achieved


class _LoopBusy:
    """Sums the wall time of every callback and task step the event loop runs (bench only: it wraps
    ``asyncio.events.Handle._run``)."""

    def __init__(self) -> None:
        self.seconds = 0.0
        original = asyncio.events.Handle._run
        perf = time.perf_counter

        def timed(handle: asyncio.Handle) -> None:
            t0 = perf()
            try:
                original(handle)
            finally:
                self.seconds += perf() - t0

        asyncio.events.Handle._run = timed  # type: ignore[method-assign]


LOOP_BUSY = _LoopBusy()


def read_message(stream: Any, key: str) -> Any:
    """The value of ``key`` in the next JSON line of ``stream`` that has it (log lines are skipped)."""
    for line in stream:
        if line.startswith("{") and key in (msg := json.loads(line)):
            return msg[key]
    raise RuntimeError(f"the emulator ended before reporting {key!r}")


async def main(seconds: float, rate_hz: float, sync_read: bool) -> None:
    proc = subprocess.Popen(
        [sys.executable, "-c", EMULATOR_SCRIPT], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdin is not None
    port = read_message(proc.stdout, "port")
    clock = MonotonicClock()
    bus = make_bus(port, clock, sync_read)
    await bus.open()
    try:
        kind = "FAST SYNC READ" if bus.uses_fast_sync_read else "SYNC READ"
        print(f"emulator pty {port}; hot-loop read: {kind}")
        await back_to_back(bus, clock, seconds)
        base_cpu, base_n, _ = await paced(None, clock, seconds, rate_hz)
        busy = []
        rates = []
        for _ in range(3):
            cpu, n, achieved = await paced(bus, clock, seconds, rate_hz)
            busy.append((cpu / n - base_cpu / base_n) * 1e6)
            rates.append(achieved)
        print(
            f"event-loop busy time per tick (callbacks' wall time; read + write_goals, minus pacing alone): "
            f"median {statistics.median(busy):.1f} us over 3 runs ({', '.join(f'{b:.1f}' for b in busy)}); "
            f"pacing alone {base_cpu / base_n * 1e6:.1f} us per tick"
        )
        worst = min(rates)
        figure(
            f"servo bus paced at {rate_hz:g} Hz (worst of 3)",
            round(worst),
            "Hz",
            f">= {0.99 * rate_hz:g} Hz",
            worst >= 0.99 * rate_hz,
        )
        busy_us = round(statistics.median(busy), 1)
        figure(
            "servo bus event-loop busy time per tick (median of 3)", busy_us, "us", "<= 50 us", busy_us <= 50
        )
        s = bus.statistics()
        print(
            f"bus statistics: cycles {s.cycles}, fast {s.fast_sync_reads}, sync {s.sync_reads}, "
            f"read waits timed out {s.read_wait_timeouts}, incomplete {s.incomplete_cycles}"
        )
    finally:
        await bus.close()
        proc.stdin.close()
        tail = proc.stdout.read()
        proc.wait(10)
        print(f"emulator: {tail.strip()}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--rate-hz", type=float, default=1000.0)
    ap.add_argument("--sync-read", action="store_true")
    ap.add_argument("--loop-wait", choices=["sleep", "spin"], default="sleep", help="config rates.loop_wait")
    a = ap.parse_args()
    print(speed_line("before"))
    with asyncio.Runner(loop_factory=lambda: realtime_event_loop(a.loop_wait)) as runner:  # as `teleopd run`
        runner.run(main(a.seconds, a.rate_hz, a.sync_read))
    print(speed_line("after"))
