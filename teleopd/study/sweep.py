"""``teleopd sweep``: fly every (run, variant) of a spec into ``DIR`` and keep the results as they come.

``DIR/spec.yaml``: the resolved spec (written first; a resumed sweep must have the same).
``DIR/results.csv``: the rows (:mod:`teleopd.study.results`), appended as runs finish.
``DIR/summary.json``: the counts, the sweep's settings and each variant's figures
(:func:`teleopd.study.report.summarize`), written at the end (also after a stop).
``DIR/recordings/``: with ``keep_recordings`` K > 0 every run is recorded and only the MCAPs of the K
worst runs of each variant are kept (worst: a failed run, then a missed detection, then the largest
overshoot; ties to the lower run), the others deleted as soon as K worse ones exist.

Resume: the rows already in ``results.csv`` are kept and only the missing (run, variant) pairs are flown
(a failed run has its row: it is not flown again). The rows do not depend on the workers, the backend or
an interruption (each run's seed and parameters come from the spec alone; ``wall_s`` aside).
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from teleopd.errors import TeleopdError
from teleopd.study.design import design_points, world_seed
from teleopd.study.results import RESULTS_FILE, STATUS_FAILED, columns, open_results, sort_results
from teleopd.study.spec import SweepSpec, spec_header
from teleopd.study.task import RunTask

SPEC_FILE = "spec.yaml"
SUMMARY_FILE = "summary.json"
RECORDINGS_DIR = "recordings"
BACKENDS = ("local", "ray")


@dataclass(frozen=True)
class SweepOptions:
    workers: int = max(1, os.cpu_count() or 1)
    backend: str = "local"
    ray_address: str | None = None
    resume: bool = False
    keep_recordings: int = 0
    run_timeout_s: float | None = None


@dataclass
class SweepProgress:
    """What the progress display shows (updated as rows arrive)."""

    total: int
    done: int
    failed: int
    started_s: float = field(default_factory=time.perf_counter)
    flown: int = 0
    """Rows added by this invocation (the ETA's rate)."""

    def eta_s(self) -> float | None:
        elapsed = time.perf_counter() - self.started_s
        if self.flown == 0 or elapsed <= 0:
            return None
        return (self.total - self.done) * elapsed / self.flown


@dataclass(frozen=True)
class SweepOutcome:
    out_dir: Path
    total: int
    done: int
    failed: int
    complete: bool
    wall_s: float


def build_tasks(spec: SweepSpec, out_dir: Path, options: SweepOptions) -> list[RunTask]:
    """Every (run, variant) of the spec, in run order then the spec's variant order."""
    tasks = []
    for run, point in enumerate(design_points(spec)):
        seed = world_seed(spec.design.seed, run)
        for variant in spec.variants:
            recording = (
                str(out_dir / RECORDINGS_DIR / f"run{run:05d}_{variant.name}.mcap")
                if options.keep_recordings > 0
                else None
            )
            tasks.append(
                RunTask(
                    run=run,
                    variant=variant.name,
                    seed=seed,
                    scenario=str(spec.scenario_path),
                    overrides=tuple(spec.overrides(variant, point)),
                    duration_s=spec.duration_s,
                    parameters=tuple((p.key, point[p.key]) for p in spec.parameters),
                    recording=recording,
                    timeout_s=options.run_timeout_s,
                )
            )
    return tasks


def _badness(row: dict[str, Any]) -> tuple[int, float, int]:
    if row.get("status") == STATUS_FAILED:
        return (2, 0.0, -int(row["run"]))
    overshoot = row.get("overshoot_m")
    if not isinstance(overshoot, int | float):
        return (1, 0.0, -int(row["run"]))
    return (0, float(overshoot), -int(row["run"]))


class _KeptRecordings:
    """The K worst recordings of each variant (module docstring); deletes the others."""

    def __init__(self, keep: int, recordings: Path) -> None:
        self.keep = keep
        self.dir = recordings
        self.by_variant: dict[str, list[tuple[tuple[int, float, int], Path]]] = {}

    def path(self, row: dict[str, Any]) -> Path:
        return self.dir / f"run{int(row['run']):05d}_{row['variant']}.mcap"

    def offer(self, row: dict[str, Any]) -> None:
        path = self.path(row)
        if not path.exists():
            return
        kept = self.by_variant.setdefault(str(row["variant"]), [])
        kept.append((_badness(row), path))
        kept.sort(key=lambda item: item[0], reverse=True)
        for _, extra in kept[self.keep :]:
            extra.unlink(missing_ok=True)
        del kept[self.keep :]

    def tidy(self, rows: list[dict[str, Any]]) -> None:
        """Delete the recordings that belong to no row (runs cut short by a stop or a kill)."""
        if not self.dir.is_dir():
            return
        wanted = {path for kept in self.by_variant.values() for _, path in kept}
        for path in self.dir.glob("*.mcap"):
            if path not in wanted:
                path.unlink(missing_ok=True)


def _write_atomic(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)


def prepare(spec: SweepSpec, out_dir: Path, resume: bool) -> None:
    """Create ``out_dir`` and its ``spec.yaml``; an existing sweep there needs ``resume`` and the same
    resolved spec (TeleopdError otherwise)."""
    resolved = spec.resolved()
    spec_path = out_dir / SPEC_FILE
    results = out_dir / RESULTS_FILE
    if results.exists() and not resume:
        raise TeleopdError(
            f"{out_dir}: holds a sweep already ({RESULTS_FILE}); pass --resume to fly what is missing, "
            "or choose another --out"
        )
    if resume and spec_path.exists():
        try:
            previous = yaml.safe_load(spec_path.read_text(encoding="utf-8")) or {}
        except yaml.YAMLError as exc:
            raise TeleopdError(f"{spec_path}: not readable YAML ({exc}); cannot resume") from exc
        previous = {k: v for k, v in previous.items() if k in resolved}
        if previous != resolved:
            changed = sorted(k for k in resolved if previous.get(k) != resolved[k])
            raise TeleopdError(
                f"{out_dir}: --resume with another spec than the sweep there (differs in: "
                f"{', '.join(changed)}); use the same spec, or another --out"
            )
    out_dir.mkdir(parents=True, exist_ok=True)
    noted = ", ".join(f"{k} {v}" for k, v in spec_header().items())
    text = f"# the resolved sweep spec of {spec.path} ({noted})\n" + yaml.safe_dump(
        resolved, sort_keys=False, default_flow_style=None, width=100
    )
    _write_atomic(spec_path, text)


def run_sweep(
    spec: SweepSpec,
    out_dir: Path,
    options: SweepOptions,
    *,
    should_stop: Callable[[], bool] = lambda: False,
    on_progress: Callable[[SweepProgress], None] | None = None,
) -> SweepOutcome:
    """Fly the sweep (module docstring). ``should_stop`` is polled (a signal handler sets it): the runs in
    flight are then dropped and the sweep ends with what it finished. Raises TeleopdError for a bad
    ``out_dir`` or options."""
    if options.backend not in BACKENDS:
        raise TeleopdError(f"--backend {options.backend!r}: expected one of {', '.join(BACKENDS)}")
    if options.workers < 1:
        raise TeleopdError(f"--workers {options.workers}: expected at least 1")
    if options.keep_recordings < 0:
        raise TeleopdError(f"--keep-recordings {options.keep_recordings}: expected 0 or more")
    if options.run_timeout_s is not None and not options.run_timeout_s > 0:
        raise TeleopdError(f"--run-timeout-s {options.run_timeout_s}: expected a number of seconds > 0")
    wall0 = time.perf_counter()
    out_dir = Path(out_dir)
    prepare(spec, out_dir, options.resume)
    header = columns(spec)
    results_path = out_dir / RESULTS_FILE
    writer, rows = open_results(results_path, header)
    tasks = build_tasks(spec, out_dir, options)
    known = {t.key for t in tasks}
    done = {(int(r["run"]), str(r["variant"])) for r in rows} & known
    todo = [t for t in tasks if t.key not in done]
    kept = _KeptRecordings(options.keep_recordings, out_dir / RECORDINGS_DIR)
    if options.keep_recordings > 0:
        (out_dir / RECORDINGS_DIR).mkdir(exist_ok=True)
        for r in rows:
            kept.offer(r)
    progress = SweepProgress(
        total=len(tasks), done=len(done), failed=sum(1 for r in rows if r.get("status") == STATUS_FAILED)
    )

    def on_row(row: dict[str, Any]) -> None:
        writer.append(row)
        rows.append(row)
        progress.done += 1
        progress.flown += 1
        progress.failed += row.get("status") == STATUS_FAILED
        if options.keep_recordings > 0:
            kept.offer(row)
        if on_progress is not None:
            on_progress(progress)

    if on_progress is not None:
        on_progress(progress)
    try:
        if options.backend == "ray":
            from teleopd.study.ray_backend import run_ray

            complete = run_ray(todo, options.workers, options.ray_address, on_row, should_stop)
        else:
            from teleopd.study.local import run_local

            complete = run_local(todo, options.workers, on_row, should_stop)
    finally:
        writer.close()
        if options.keep_recordings > 0:
            kept.tidy(rows)
    sort_results(results_path, header, [v.name for v in spec.variants])
    outcome = SweepOutcome(
        out_dir=out_dir,
        total=len(tasks),
        done=progress.done,
        failed=progress.failed,
        complete=complete and progress.done == len(tasks),
        wall_s=time.perf_counter() - wall0,
    )
    write_summary(spec, out_dir, options, outcome)
    return outcome


def write_summary(spec: SweepSpec, out_dir: Path, options: SweepOptions, outcome: SweepOutcome) -> None:
    """``DIR/summary.json``: the sweep's counts and settings and each variant's figures."""
    from teleopd.study.report import load_sweep, summarize

    sweep = load_sweep(out_dir)
    summary = {
        "spec": str(spec.path),
        "runs": len(design_points(spec)),
        "variants": [v.name for v in spec.variants],
        "rows": outcome.done,
        "rows_expected": outcome.total,
        "failed": outcome.failed,
        "complete": outcome.complete,
        "last_invocation": {
            "backend": options.backend,
            "workers": options.workers,
            "wall_s": round(outcome.wall_s, 3),
            "keep_recordings": options.keep_recordings,
            "run_timeout_s": options.run_timeout_s,
        },
        "figures": summarize(sweep),
    }
    _write_atomic(out_dir / SUMMARY_FILE, json.dumps(summary, indent=2, allow_nan=False) + "\n")
