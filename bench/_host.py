"""The host's speed at the time of a benchmark, printed beside its figures.

This project's machines are shared virtual machines whose speed changes by 2-3x within a day (the same
control tick measured 68 us and 122 us an hour apart, with no steal time reported), so a figure means
little without the host's speed at the moment it was taken. :func:`speed_line` times a fixed
interpreter workload (a plain Python loop: what the daemon's per-tick code is made of) and how late
short sleeps wake (other tenants taking the CPU), and returns a line to print before and after a
benchmark: two benchmark figures compare only at about the same
index, and an index that changed during a run says the run straddled a change of speed.
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

FIGURES_ENV = "TELEOPD_BENCH_FIGURES"
"""When set, the path of a JSON-lines file each benchmark appends its figures and host lines to
(``bench/run_all.py`` sets it and builds docs/benchmarks.md from it)."""

REFERENCE_ITERATIONS = 1_000_000
"""Iterations of the reference loop (about 0.2-0.4 s on this project's VM)."""


def reference_loop_ms() -> float:
    """Best of three timings of the reference loop [ms] (lower is faster)."""
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        total = 0
        for i in range(REFERENCE_ITERATIONS):
            total += i
        best = min(best, time.perf_counter() - t0)
    return 1e3 * best


WAKE_UPS = 200
"""1 ms sleeps timed for the wake-up lateness (0.2 s)."""


def wake_up_lateness_ms() -> tuple[float, float]:
    """(p50, p99) of how late ``time.sleep(1 ms)`` returns [ms]: a host whose other tenants take the CPU
    shows here first (the loop's best-of-three speed hides it)."""
    late = []
    for _ in range(WAKE_UPS):
        t0 = time.perf_counter()
        time.sleep(1e-3)
        late.append(time.perf_counter() - t0 - 1e-3)
    late.sort()
    return 1e3 * late[WAKE_UPS // 2], 1e3 * late[int(0.99 * WAKE_UPS)]


def speed_line(when: str) -> str:
    """``host speed (WHEN): 1 M-iteration Python loop in X ms; 1 ms sleep late p50 / p99`` for the
    benchmark's output."""
    p50, p99 = wake_up_lateness_ms()
    loop_ms = reference_loop_ms()
    _append({"host": when, "loop_ms": round(loop_ms, 1), "sleep_late_p50_ms": p50, "sleep_late_p99_ms": p99})
    return (
        f"host speed ({when}): {REFERENCE_ITERATIONS / 1e6:g} M-iteration Python loop in "
        f"{loop_ms:.0f} ms; a 1 ms sleep wakes late by p50 {p50:.2f} ms, p99 {p99:.2f} ms "
        "(lower is faster; compare figures only at similar values)"
    )


TIMING_FIELDS = (
    "rate_hz",
    "target_hz",
    "ticks",
    "lateness_p50_s",
    "lateness_p99_s",
    "lateness_max_s",
    "overruns",
    "max_gap_s",
)
"""The fields of a task's statistics (a daemon summary's ``tasks[name]``) a benchmark child reports."""


def task_timing(
    tasks: dict[str, dict[str, float]], names: tuple[str, ...] = ("haptic", "control")
) -> dict[str, dict[str, float]]:
    """``TIMING_FIELDS`` of the named tasks of a daemon summary's ``tasks``."""
    return {name: {k: tasks[name][k] for k in TIMING_FIELDS} for name in names}


def _append(record: dict[str, object]) -> None:
    path = os.environ.get(FIGURES_ENV)
    if not path:
        return
    record = {"bench": Path(sys.argv[0]).name, **record}
    with open(path, "a", encoding="utf-8") as f:
        f.write(json.dumps(record) + "\n")


def figure(
    name: str, value: float | int | str | None, unit: str = "", goal: str = "", met: bool | None = None
) -> None:
    """Print one headline figure of a benchmark (``FIGURE name: value unit; goal ...: met``) and, under
    ``bench/run_all.py``, append it to the figures file. ``goal``: the target as text (``>= 495 Hz``),
    empty when the figure has none; ``met``: whether this run met it (None: no goal, or not decidable).
    ``value`` None: not measured in this run (say why in ``unit``)."""
    shown = "not measured" if value is None else (f"{value:.4g}" if isinstance(value, float) else str(value))
    tail = ""
    if goal:
        tail = f"; goal {goal}: " + ("met" if met else "not met" if met is not None else "n/a")
    print(f"FIGURE {name}: {shown}{' ' + unit if unit else ''}{tail}", flush=True)
    _append({"name": name, "value": value, "unit": unit, "goal": goal, "met": met})
