"""Benchmark: how many sweep runs a core flies per minute, with and without a recording, and the local
pool's parallel efficiency with 2 workers against 1 (all in this one invocation).

Runs are the bench start of plug_pull in the air (``sim.autopilot.start=air_offboard``, no console script)
flown by :func:`teleopd.study.task.fly`, the function every backend calls, for ``--duration`` simulated
seconds. Figures:

- runs per core-minute, recording off and on: ``--runs`` runs one after the other in this process; the
  CPU time counted is this process's plus its children's (the MCAP writer process of a recorded run), so
  the recording's own process is paid for; the ratio off / on is the gain of flying without a file;
- where a run's time goes: with a recording, the flight (the simulation, the daemon and the recorder's
  encoding), then reading the MCAP back and computing the report; without, the flight, rebuilding the
  run in memory and the report (measured on one more run of each);
- parallel efficiency = wall(1 worker) / (2 x wall(2 workers)) for the same ``2 x --runs`` runs through
  :func:`teleopd.study.local.run_local` (1.0: two workers fly twice as fast).

No assertion (design: benchmarks measure and print). ``python bench/sweep.py [--runs 3 --duration 12]``.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

from _host import figure, speed_line

from teleopd.config import resolve_scenario
from teleopd.record.logs import configure_logging
from teleopd.study.local import run_local
from teleopd.study.task import RunTask, fly

AIR = ("sim.autopilot.start=air_offboard", "console.actions=[]", "mode=proposed")


def cpu_s() -> float:
    """CPU seconds of this process and its waited-for children (user + system)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def task(run: int, duration_s: float, recording: Path | None) -> RunTask:
    return RunTask(
        run=run,
        variant="proposed",
        seed=run,
        scenario=str(resolve_scenario("plug_pull")),
        overrides=AIR,
        duration_s=duration_s,
        parameters=(),
        recording=None if recording is None else str(recording),
    )


def per_core_minute(runs: int, duration_s: float, directory: Path | None) -> tuple[float, float]:
    """(runs per core-minute, mean wall s per run) of ``runs`` runs in this process."""
    cpu0, wall0 = cpu_s(), time.perf_counter()
    for k in range(runs):
        row = fly(task(k, duration_s, None if directory is None else directory / f"r{k}.mcap"))
        assert row["status"] == "ok", row["error"]
    cpu, wall = cpu_s() - cpu0, time.perf_counter() - wall0
    return runs / (cpu / 60.0), wall / runs


def breakdown(duration_s: float, directory: Path | None) -> dict[str, float]:
    """Wall seconds of one run's stages (module docstring)."""
    from teleopd.record.reader import read_run
    from teleopd.report import compute_report
    from teleopd.runner import run_simulation

    t0 = time.perf_counter()
    result = run_simulation(
        scenario=resolve_scenario("plug_pull"),
        overrides=AIR,
        out=None if directory is None else directory / "b.mcap",
        duration_s=duration_s,
        recording=directory is not None,
    )
    t1 = time.perf_counter()
    run = result.run if result.run is not None else read_run(result.path)
    t2 = time.perf_counter()
    compute_report(run)
    t3 = time.perf_counter()
    return {
        "flight (incl. the run in memory)" if directory is None else "flight": t1 - t0,
        "read the MCAP back": t2 - t1,
        "report": t3 - t2,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per measurement")
    ap.add_argument("--duration", type=float, default=12.0, help="simulated seconds of each run")
    args = ap.parse_args()
    configure_logging("warning")
    with tempfile.TemporaryDirectory() as d:
        directory = Path(d)
        per_core_minute(1, 1.0, directory)  # warm-up: imports, caches, the first writer process
        off, off_wall = per_core_minute(args.runs, args.duration, None)
        on, on_wall = per_core_minute(args.runs, args.duration, directory)
        print(
            f"{args.duration:g} s runs: recording off {off:.1f} runs per core-minute "
            f"({off_wall:.2f} s wall a run), on {on:.1f} ({on_wall:.2f} s wall a run, the writer "
            f"process's CPU counted): off / on = {off / on:.2f}"
        )
        figure(f"sweep: runs per core-minute, recording off ({args.duration:g} s runs)", round(off, 1), "")
        figure(f"sweep: runs per core-minute, recording on ({args.duration:g} s runs)", round(on, 1), "")
        figure("sweep: recording off / on speed", round(off / on, 2), "x", ">= x1.5", off / on >= 1.5)
        for label, where in (("recording on", directory), ("recording off", None)):
            parts = breakdown(args.duration, where)
            print(
                f"where a run's time goes, {label}: " + ", ".join(f"{k} {v:.2f} s" for k, v in parts.items())
            )
        tasks = [task(k, args.duration, None) for k in range(2 * args.runs)]
        walls = {}
        for workers in (1, 2):
            rows: list[dict[str, object]] = []
            t0 = time.perf_counter()
            run_local(tasks, workers, rows.append, lambda: False)
            walls[workers] = time.perf_counter() - t0
            assert all(r["status"] == "ok" for r in rows)
        print(
            f"local pool, {len(tasks)} runs: 1 worker {walls[1]:.1f} s, 2 workers {walls[2]:.1f} s wall: "
            f"parallel efficiency {walls[1] / (2 * walls[2]):.2f}"
        )
        efficiency = round(walls[1] / (2 * walls[2]), 2)
        figure(
            "sweep: local pool parallel efficiency, 2 workers vs 1",
            efficiency,
            "",
            ">= 0.85",
            efficiency >= 0.85,
        )


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
