"""One run of a sweep: :func:`fly` flies it and returns its results row (every backend calls it).

A run is ``teleopd sim`` then ``teleopd report --json`` in one call: :func:`teleopd.runner.run_simulation`
(the same virtual-time simulation, with the run's ``--set`` options and seed) and
:func:`teleopd.report.compute_report` (the same metrics) on the recording, or, without one, on the run kept
in memory (the same data; tests/unit/test_sweep_memory.py). A run that fails is a row: an exception
(``status`` failed, ``error`` its type and message), a non-finite figure or lost values (the report's
``nan_count``; the metrics are kept), or a timeout (``timeout_s`` of wall time, checked at each half
simulated second: the run ends through the daemon's safe stop like any exception).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from teleopd.errors import TeleopdError
from teleopd.study.results import METRICS, STATUS_FAILED, STATUS_OK


class RunTimeoutError(TeleopdError):
    """A sweep run took longer than its ``--run-timeout-s`` of wall time."""


@dataclass(frozen=True)
class RunTask:
    """What one worker needs to fly one run (plain data: pickled to a process or to Ray).

    ``overrides``: the run's ``--set`` options (spec set, variant, parameters); ``parameters``: the
    parameter values for the row; ``recording``: the MCAP path, or None to fly without a file;
    ``timeout_s``: wall-time limit (None: none).
    """

    run: int
    variant: str
    seed: int
    scenario: str
    overrides: tuple[str, ...]
    duration_s: float | None
    parameters: tuple[tuple[str, Any], ...]
    recording: str | None = None
    timeout_s: float | None = None

    @property
    def key(self) -> tuple[int, str]:
        return (self.run, self.variant)


def base_row(task: RunTask) -> dict[str, Any]:
    """The row's identity columns (run, variant, seed, parameters) with every metric None."""
    row: dict[str, Any] = {"run": task.run, "variant": task.variant, "seed": task.seed}
    row.update(dict(task.parameters))
    row.update(dict.fromkeys(METRICS))
    return row


def failed_row(task: RunTask, error: str, wall_s: float) -> dict[str, Any]:
    """The row of a run that produced no report (an exception, a timeout, a worker that died)."""
    row = base_row(task)
    row.update(status=STATUS_FAILED, error=" ".join(error.split()), wall_s=wall_s)
    return row


def _leaf(exc: BaseException) -> BaseException:
    while isinstance(exc, BaseExceptionGroup) and exc.exceptions:
        exc = exc.exceptions[0]
    return exc


def _deadline(timeout_s: float | None) -> Callable[[float], Callable[[float], None]] | None:
    if timeout_s is None:
        return None
    start = time.perf_counter()

    def factory(total_s: float) -> Callable[[float], None]:
        def check(t_s: float) -> None:
            wall_s = time.perf_counter() - start
            if wall_s > timeout_s:
                raise RunTimeoutError(
                    f"timeout: {wall_s:.1f} s wall > --run-timeout-s {timeout_s:g} "
                    f"at {t_s:.1f} of {total_s:.1f} s simulated"
                )

        return check

    return factory


def fly(task: RunTask) -> dict[str, Any]:
    """Fly ``task`` and return its row (columns of :func:`teleopd.study.results.columns`). Never raises
    for a failed run (the row says it); KeyboardInterrupt and SystemExit propagate."""
    from teleopd.record.reader import read_run
    from teleopd.report import compute_report, report_to_dict
    from teleopd.runner import run_simulation

    start = time.perf_counter()
    try:
        result = run_simulation(
            scenario=Path(task.scenario),
            overrides=task.overrides,
            out=None if task.recording is None else Path(task.recording),
            seed=task.seed,
            duration_s=task.duration_s,
            progress=_deadline(task.timeout_s),
            recording=task.recording is not None,
        )
        run = result.run if result.run is not None else read_run(result.path)
        metrics = report_to_dict(compute_report(run))
    except Exception as exc:
        leaf = _leaf(exc)
        return failed_row(task, f"{type(leaf).__name__}: {leaf}", time.perf_counter() - start)
    row = base_row(task)
    row.update(metrics)
    bad = [k for k, v in metrics.items() if isinstance(v, float) and not math.isfinite(v)]
    problems = [f"non-finite {', '.join(bad)}"] if bad else []
    if metrics.get("nan_count"):
        problems.append(f"{metrics['nan_count']} null or non-finite values in the run (nan_count)")
    row.update(
        status=STATUS_FAILED if problems else STATUS_OK,
        error="; ".join(problems) if problems else None,
        wall_s=time.perf_counter() - start,
    )
    return row
