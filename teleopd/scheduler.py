"""Fixed-rate tasks on absolute deadlines with overrun accounting (design rule 6).

Each task's k-th deadline is ``t0 + k / rate_hz + offset`` (integer tick counts, so no drift). After a
tick the task sleeps until its next deadline; when a tick ran past one or more deadlines those
cycles are skipped (counted as overruns), never run in a burst. Lateness (wake time minus
deadline) is kept in a ring buffer per task for the p50/p99/max of :meth:`Scheduler.statistics`.

Phase lock (``phase_ref``): a task may follow a reference event, e.g. the control task the mocap poses'
arrivals, so that a pose is used right after it arrives rather than up to a period later. After each
tick the task asks ``phase_ref()`` for the time its ticks should fall on (the newest event plus a
margin); for a new reference it takes the phase error (that time against the deadline grid, modulo
one period, in [-period/2, period/2)) and moves ``offset`` toward it by at most ``max_slew`` periods.
Deadlines stay evenly spaced except for those bounded steps, so the rate changes by at most
``max_slew`` for one period and the mean rate is the configured one. The grid locks when the reference
rate divides the task rate (a pose every tick or every n-th tick); otherwise the error wraps around and
the offset only wanders within its bound (no lock, no harm). Pure arithmetic on the injected clock:
the virtual clock runs it deterministically.

Waiting for the reference (``ref_wait_s``): a phase-locked tick that finds no reference newer than the
one the previous tick used, while the stream's spacing (the shorter of its last two) puts the next one
within ``ref_wait_s`` of this tick's deadline, waits for it, until ``deadline + ref_wait_s`` at
most, before it runs: a late event is then used by the tick it was meant for instead of one period
later. The reference's owner calls :meth:`Scheduler.reference_arrived` when one comes. A stream whose
next event is not due near the deadline (a slower one between its events, one whose event was lost a
period ago) is not waited for, so those ticks keep their grid; the grid itself never moves for a wait.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import numpy as np

from teleopd.ports import Clock

TickFn = Callable[[float], Awaitable[None]]
"""A task body: called with its deadline (s, daemon clock); may await I/O with timeouts."""

PhaseRef = Callable[[], "float | None"]
"""Where a phase-locked task's ticks should fall [s, daemon clock]: the newest reference event plus its
margin, or None while there is none."""

PHASE_GAIN = 0.5
"""Fraction of the phase error corrected per reference event (before the ``max_slew`` bound): a first-
order loop that settles in a few events once the bound stops limiting it."""


@dataclass(frozen=True, kw_only=True)
class TaskStatistics:
    """Timing of one task over its recent window (built by keyword: eleven numbers in a row are easy to
    misorder)."""

    name: str
    rate_hz: float
    """Achieved rate over the statistics window (ticks per second)."""
    target_hz: float
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float
    overruns: int
    """Deadlines skipped because a tick ran past them, since start."""
    ticks: int
    phase_error_s: float | None = None
    """Phase-locked tasks: the latest phase error [s] (reference time minus deadline grid, wrapped to
    half a period; near 0 when locked); None for a task without ``phase_ref``."""
    ref_waits: int = 0
    """Ticks that waited for a late reference (``ref_wait_s``), since start."""
    ref_wait_timeouts: int = 0
    """Of those, the ones whose reference did not come within ``ref_wait_s`` (ran on the previous one)."""
    max_gap_s: float = 0.0
    """The longest time between two successive ticks' wake-ups since start [s] (one period when every
    tick ran on time; 0 before the second tick): what a stall or a preemption cost the task at worst."""


class _TaskState:
    def __init__(
        self,
        name: str,
        rate_hz: float,
        tick: TickFn,
        priority: int,
        window: int,
        phase_ref: PhaseRef | None,
        max_slew: float,
        offset_s: float,
        ref_wait_s: float,
    ) -> None:
        self.name = name
        self.rate_hz = rate_hz
        self.tick = tick
        self.priority = priority
        self.phase_ref = phase_ref
        self.max_slew = max_slew
        self.offset_s = offset_s
        """The deadline grid's offset from the common start [s]: ``phase_s``, then moved by the phase lock."""
        self.phase_error_s: float | None = None
        self.ref_wait_s = ref_wait_s
        self.ref_waiter: asyncio.Future[None] | None = None
        """Set while a tick waits for its reference; :meth:`Scheduler.reference_arrived` completes it."""
        self.ref_waits = 0
        self.ref_wait_timeouts = 0
        # Plain lists (a store costs a fraction of a numpy item store); numpy at statistics() time.
        self.lateness = [0.0] * window
        self.wake_times = [0.0] * window
        self.count = 0
        self.overruns = 0
        self.max_gap_s = 0.0


class Scheduler:
    """Runs fixed-rate tasks on one clock, each as an asyncio task in the caller's TaskGroup."""

    def __init__(self, clock: Clock, base_hz: int, *, window: int = 1024) -> None:
        self._clock = clock
        self._base_hz = base_hz
        self._tasks: list[_TaskState] = []
        self._by_name: dict[str, _TaskState] = {}
        self._window = window
        self._t0: float | None = None

    def add(
        self,
        name: str,
        rate_hz: float,
        tick: TickFn,
        *,
        priority: int = 0,
        phase_ref: PhaseRef | None = None,
        max_slew: float = 0.005,
        phase_s: float = 0.0,
        ref_wait_s: float = 0.0,
    ) -> None:
        """Register a task; ``rate_hz`` must divide the base rate (validated at config load too).

        ``phase_ref``/``max_slew``: phase-lock the task's deadlines to a reference (module docstring);
        ``max_slew`` is the largest step per reference event as a fraction of the period, in (0, 0.5).
        ``phase_s``: the grid's initial offset from the common start [s] (e.g. to put a slow task's
        ticks between a fast one's), in [0, period). ``ref_wait_s``: with ``phase_ref``, how long a tick may
        wait for a late reference (module docstring), in [0, one period); 0: never."""
        if rate_hz <= 0 or not math.isclose((self._base_hz / rate_hz) % 1.0, 0.0, abs_tol=1e-9):
            raise ValueError(
                f"task {name!r}: rate {rate_hz} Hz does not divide the base rate {self._base_hz}"
            )
        if not 0.0 < max_slew < 0.5:
            raise ValueError(f"task {name!r}: max_slew {max_slew} is not in (0, 0.5)")
        if not 0.0 <= phase_s < 1.0 / rate_hz:
            raise ValueError(f"task {name!r}: phase_s {phase_s} is not in [0, one period)")
        if not 0.0 <= ref_wait_s < 1.0 / rate_hz:
            raise ValueError(f"task {name!r}: ref_wait_s {ref_wait_s} is not in [0, one period)")
        if name in self._by_name:
            raise ValueError(f"task {name!r}: added twice")
        task = _TaskState(
            name, rate_hz, tick, priority, self._window, phase_ref, max_slew, phase_s, ref_wait_s
        )
        self._tasks.append(task)
        self._by_name[name] = task

    def reference_arrived(self, name: str) -> None:
        """A new reference event for task ``name`` (e.g. a pose for the control task): a tick of it that
        waits for one (``ref_wait_s``) runs now. Cheap; a no-op when nothing waits."""
        waiter = self._by_name[name].ref_waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    def start(self, tg: asyncio.TaskGroup) -> list[asyncio.Task[None]]:
        """Start every task in ``tg``; all share one start time so their deadlines line up."""
        self._t0 = self._clock.now()
        return [tg.create_task(self._run(task), name=f"task:{task.name}") for task in self._tasks]

    async def _run(self, task: _TaskState) -> None:
        assert self._t0 is not None
        t0 = self._t0
        period = 1.0 / task.rate_hz
        clock = self._clock
        window = self._window
        lateness = task.lateness
        wake_times = task.wake_times
        tick = task.tick
        priority = task.priority
        phase_ref = task.phase_ref
        max_step = task.max_slew * period
        last_ref: float | None = None
        wait_s = task.ref_wait_s if phase_ref is not None else 0.0
        used_ref: float | None = None  # the reference the previous tick ran on
        # The two distinct ones before it: the shorter of the last two spacings predicts the next (a late
        # reference lengthens one spacing and shortens the next; the shorter one is the stream's or less).
        prior_ref: float | None = None
        prior2_ref: float | None = None
        prev_woke: float | None = None
        k = 0
        with clock.participant():
            while True:
                deadline = t0 + k * period + task.offset_s
                await clock.sleep_until(deadline, priority)
                woke = clock.now()
                i = task.count % window
                late = woke - deadline
                lateness[i] = late if late > 0.0 else 0.0
                wake_times[i] = woke
                if prev_woke is not None and woke - prev_woke > task.max_gap_s:
                    task.max_gap_s = woke - prev_woke
                prev_woke = woke
                task.count += 1
                if wait_s > 0.0:
                    assert phase_ref is not None
                    ref = phase_ref()
                    if (
                        ref is not None
                        and ref == used_ref
                        and prior2_ref is not None
                        and prior_ref is not None
                        and woke < deadline + wait_s
                        and abs(ref + min(ref - prior_ref, prior_ref - prior2_ref) - deadline) <= wait_s
                    ):
                        # No new reference yet, and the stream's spacing says it is due about now: wait.
                        task.ref_waits += 1
                        waiter = task.ref_waiter = asyncio.get_running_loop().create_future()
                        try:
                            if not await clock.wait_until(waiter, deadline + wait_s, priority):
                                task.ref_wait_timeouts += 1
                        finally:
                            task.ref_waiter = None
                        ref = phase_ref()
                    if ref != used_ref:
                        prior2_ref, prior_ref, used_ref = prior_ref, used_ref, ref
                await tick(deadline)
                k += 1
                if phase_ref is not None:
                    ref = phase_ref()
                    if ref is not None and ref != last_ref:
                        last_ref = ref
                        error = phase_error(ref, t0 + task.offset_s, period)
                        task.phase_error_s = error
                        step = PHASE_GAIN * error
                        task.offset_s += max(-max_step, min(max_step, step))
                done = clock.now()
                # Skip (never burst) the deadlines that passed while the tick ran.
                grid0 = t0 + task.offset_s
                next_deadline = grid0 + k * period
                if done > next_deadline:
                    skipped = math.floor((done - grid0) / period) - k + 1
                    if skipped > 0:
                        task.overruns += skipped
                        k += skipped

    def statistics(self) -> list[TaskStatistics]:
        """Per task: achieved rate, lateness p50/p99/max over the window, overruns; cheap (1 Hz)."""
        out = []
        for task in self._tasks:
            n = min(task.count, self._window)
            if n == 0:
                out.append(
                    TaskStatistics(
                        name=task.name,
                        rate_hz=0.0,
                        target_hz=task.rate_hz,
                        lateness_p50_s=0.0,
                        lateness_p99_s=0.0,
                        lateness_max_s=0.0,
                        overruns=task.overruns,
                        ticks=0,
                        phase_error_s=task.phase_error_s,
                        ref_waits=task.ref_waits,
                        ref_wait_timeouts=task.ref_wait_timeouts,
                    )
                )
                continue
            lat = np.array(task.lateness[:n])
            wakes = np.array(task.wake_times[:n])
            span = float(np.max(wakes) - np.min(wakes))
            rate = (n - 1) / span if n > 1 and span > 0 else 0.0
            p50, p99 = np.percentile(lat, [50, 99])
            out.append(
                TaskStatistics(
                    name=task.name,
                    rate_hz=rate,
                    target_hz=task.rate_hz,
                    lateness_p50_s=float(p50),
                    lateness_p99_s=float(p99),
                    lateness_max_s=float(np.max(lat)),
                    overruns=task.overruns,
                    ticks=task.count,
                    phase_error_s=task.phase_error_s,
                    ref_waits=task.ref_waits,
                    ref_wait_timeouts=task.ref_wait_timeouts,
                    max_gap_s=task.max_gap_s,
                )
            )
        return out


def phase_error(ref_s: float, grid0_s: float, period_s: float) -> float:
    """Where ``ref_s`` falls against the grid ``grid0_s + k * period_s`` [s], wrapped into
    [-period_s / 2, period_s / 2): positive when the reference is later than the nearest deadline."""
    return (ref_s - grid0_s + 0.5 * period_s) % period_s - 0.5 * period_s
