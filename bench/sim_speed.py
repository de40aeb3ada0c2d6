"""Benchmark: how much faster than real time the simulated plug-pull mission runs (virtual clock).

Runs the whole daemon (all tasks, the simulated world, the recorder) on the plug_pull scenario for
``--duration`` simulated seconds and prints simulated / wall time. No assertion (design: benchmarks
measure and print). Run inside the project's environment: ``python bench/sim_speed.py``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from _host import figure, speed_line

from teleopd.config import resolve_scenario
from teleopd.runner import run_simulation


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds")
    ap.add_argument("--mode", choices=["baseline", "proposed"], default="proposed")
    ap.add_argument("--repeat", type=int, default=1)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        for k in range(args.repeat):
            out = Path(d) / f"run{k}.mcap"
            t0 = time.perf_counter()
            r = run_simulation(
                scenario=resolve_scenario("plug_pull"),
                overrides=[f"mode={args.mode}"],
                out=out,
                duration_s=args.duration,
            )
            wall = time.perf_counter() - t0
            print(
                f"{r.sim_duration_s:.1f} s simulated in {wall:.2f} s wall (incl. start-up): "
                f"x{r.sim_duration_s / wall:.1f} real time; loop only x{r.sim_duration_s / r.wall_s:.1f}"
            )
            speed = round(r.sim_duration_s / r.wall_s, 2)
            figure(
                f"simulated mission speed ({args.duration:g} s, loop only)",
                speed,
                "x real time",
                ">= x10",
                speed >= 10,
            )


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
