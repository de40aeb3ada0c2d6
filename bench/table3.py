"""Benchmark: Table III re-measured on the simulated plug pull, with the recovery's options (issue 14).

Flies the plug_pull scenario (virtual clock, ~6 s wall a run on an idle machine) on seeds 0..N-1 and
prints, each as min / median / max over the seeds:

1. Table III: the overshoot max||p - p_e|| over [t_e, t_e + T_e] of baseline and proposed (the paper's
   method: ``recovery.force_compensation: keep``, ``detector.trigger: norm``) and their ratio, beside
   the paper's real-flight figures.
2. Force compensation at t_e (proposed): ``keep`` / ``zero`` / ``rebase``: the overshoot, its ratio to
   the same seed's baseline, the largest tilt inside the recovery window and the error at t_e + T_e.
3. Detection (proposed): ``detector.trigger`` ``norm`` / ``decrease`` on the standard scenario and on a
   hard pull (``sim.operator.pull_rate_m_s`` and ``pull_limit_m`` doubled): the detection delay
   t_e - t_release and the detections before the release.

No assertion (design: benchmarks measure and print). Run inside the project's environment:
``python bench/table3.py [--seeds 10] [--jobs 2]``. 10 seeds: 70 runs, ~4-8 min with 2 jobs.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _host import figure, speed_line

from teleopd.config import resolve_scenario
from teleopd.record.reader import read_run, series
from teleopd.report import (
    PAPER_OVERSHOOT_BASELINE_M,
    PAPER_OVERSHOOT_PROPOSED_M,
    PAPER_OVERSHOOT_RATIO,
    compute_report,
    delay_after,
    resolve_recovery_duration_s,
)
from teleopd.runner import run_simulation

HARD_PULL = ["sim.operator.pull_rate_m_s=0.04", "sim.operator.pull_limit_m=0.08"]
"""The hard-pull variant: the standard pull rate (0.02 m/s) and limit (0.04 m) doubled."""

CASES: dict[str, list[str]] = {
    "baseline": ["mode=baseline"],
    "keep": ["mode=proposed", "recovery.force_compensation=keep", "detector.trigger=norm"],
    "zero": ["mode=proposed", "recovery.force_compensation=zero", "detector.trigger=norm"],
    "rebase": ["mode=proposed", "recovery.force_compensation=rebase", "detector.trigger=norm"],
    "decrease": ["mode=proposed", "recovery.force_compensation=keep", "detector.trigger=decrease"],
    "hard norm": ["mode=proposed", "detector.trigger=norm", *HARD_PULL],
    "hard decrease": ["mode=proposed", "detector.trigger=decrease", *HARD_PULL],
}
"""Run name -> ``--set`` overrides (every run: the plug_pull scenario, one seed)."""


@dataclass(frozen=True)
class Figures:
    """One run's figures (None where the run does not define them)."""

    overshoot_m: float | None
    final_error_m: float | None
    recovery_tilt_rad: float | None
    """The largest tilt inside [t_e, t_e + T_e] [rad] (the report's max tilt spans the whole flight)."""
    delay_s: float | None
    """t_e - t_release of the first detection (negative: it came before the release) [s]."""
    early_detections: int
    delay_after_release_s: float | None
    """t_e - t_release of the first detection at or after the release [s] (None: none)."""
    takeover_thrust_deviation: float | None
    """Largest |thrust - m^ g| / m^ g over the first second after the take-over (the report's)."""
    takeover_altitude_change_m: float | None
    """Altitude change over the first 2 s after the take-over [m] (the report's)."""


def fly(case: str, seed: int, out_dir: str) -> tuple[str, int, Figures]:
    out = Path(out_dir) / f"{case.replace(' ', '_')}_{seed}.mcap"
    run_simulation(scenario=resolve_scenario("plug_pull"), overrides=CASES[case], out=out, seed=seed)
    run = read_run(out)
    r = compute_report(run)
    tilt: float | None = None
    if r.t_e_s is not None:
        t, euler = series(run, "/uam/state", "euler_rad")
        window = (t >= r.t_e_s) & (t <= r.t_e_s + resolve_recovery_duration_s(run))
        cos_tilt = np.cos(euler[window, 0]) * np.cos(euler[window, 1])
        tilts = np.arccos(np.clip(cos_tilt[np.isfinite(cos_tilt)], -1.0, 1.0))
        tilt = float(tilts.max()) if tilts.size else None
    after = delay_after(run, r.t_release_s)
    out.unlink()
    figures = Figures(
        r.overshoot_m,
        r.recovery_final_error_m,
        tilt,
        r.detection_delay_s,
        r.detections_before_release,
        after,
        r.takeover_thrust_deviation,
        r.takeover_altitude_change_m,
    )
    return case, seed, figures


def spread(values: list[float | None], fmt: str = "{:.3f}", scale: float = 1.0) -> str:
    """``min / median / max`` of the defined values (and how many are undefined)."""
    v = [x * scale for x in values if x is not None and math.isfinite(x)]
    if not v:
        return "n/a"
    text = " / ".join(fmt.format(x) for x in (min(v), statistics.median(v), max(v)))
    missing = len(values) - len(v)
    return text + (f" ({missing} n/a)" if missing else "")


def table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def ratio(a: Figures, b: Figures) -> float | None:
    if a.overshoot_m is None or b.overshoot_m is None or b.overshoot_m <= 0.0:
        return None
    return a.overshoot_m / b.overshoot_m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1")
    ap.add_argument("--jobs", type=int, default=2, help="runs in parallel (processes)")
    ap.add_argument("--cases", nargs="*", default=list(CASES), choices=list(CASES))
    args = ap.parse_args()
    seeds = list(range(args.seeds))
    results: dict[str, dict[int, Figures]] = {c: {} for c in args.cases}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d, ProcessPoolExecutor(args.jobs) as pool:
        futures = [pool.submit(fly, c, s, d) for c in args.cases for s in seeds]
        for f in futures:
            case, seed, figures = f.result()
            results[case][seed] = figures
            print(f"  {case} seed {seed}: {figures}", file=sys.stderr, flush=True)
    print(f"{len(futures)} runs in {time.perf_counter() - t0:.0f} s wall ({args.jobs} jobs)\n")

    def col(case: str, field: str) -> list[float | None]:
        return [getattr(results[case][s], field) for s in seeds] if case in results else []

    if "baseline" in results:
        base = results["baseline"]
        print(f"Table III, seeds 0-{args.seeds - 1}: min / median / max [m]")
        rows = [["baseline", spread(col("baseline", "overshoot_m")), f"{PAPER_OVERSHOOT_BASELINE_M:.3f}"]]
        for case in ("keep", "zero", "rebase", "decrease"):
            if case in results:
                label = "proposed (paper: keep, norm)" if case == "keep" else f"proposed, {case}"
                rat = [ratio(results[case][s], base[s]) for s in seeds]
                rows.append([label, spread(col(case, "overshoot_m")), ""])
                rows.append(["  ratio to baseline (same seed)", spread(rat), ""])
        rows[1][2] = f"{PAPER_OVERSHOOT_PROPOSED_M:.3f}" if len(rows) > 1 else ""
        if len(rows) > 2:
            rows[2][2] = f"{PAPER_OVERSHOOT_RATIO:.3f}"
        print(table(["run", "sim: min / median / max", "paper, real flight"], rows))
        print()

    comp = [c for c in ("keep", "zero", "rebase") if c in results]
    if comp:
        print("Force compensation at t_e (proposed, trigger norm): min / median / max")
        rows = [
            [
                c,
                spread(col(c, "overshoot_m")),
                spread(col(c, "recovery_tilt_rad"), "{:.1f}", 180.0 / math.pi),
                spread(col(c, "final_error_m"), "{:.1f}", 1000.0),
            ]
            for c in comp
        ]
        print(
            table(
                [
                    "force_compensation",
                    "overshoot [m]",
                    "tilt in [t_e, t_e+T_e] [deg]",
                    "error at t_e+T_e [mm]",
                ],
                rows,
            )
        )
        print()

    det = [c for c in ("keep", "decrease", "hard norm", "hard decrease") if c in results]
    if det:
        print(
            "Detection (proposed): first detection's t_e - t_release, the first one at or after the release,"
            " min / median / max, detections before the release"
        )
        names = {"keep": "standard, norm", "decrease": "standard, decrease"}
        rows = [
            [
                names.get(c, c.replace("hard ", "hard pull, ")),
                spread(col(c, "delay_s"), "{:.0f}", 1000.0),
                spread(col(c, "delay_after_release_s"), "{:.0f}", 1000.0),
                str(sum(results[c][s].early_detections for s in seeds)),
                str(sum(1 for s in seeds if results[c][s].early_detections)),
            ]
            for c in det
        ]
        header = ["scenario, trigger", "first [ms]", "after release [ms]", "early (total)", "seeds with one"]
        print(table(header, rows))
    print()
    headline(results, seeds)


def _defined(values: list[float | None]) -> list[float]:
    return [v for v in values if v is not None and math.isfinite(v)]


def headline(results: dict[str, dict[int, Figures]], seeds: list[int]) -> None:
    """The figures bench/run_all.py puts in docs/benchmarks.md, against issue 12's and 14's goals."""
    n = f"seeds 0-{seeds[-1]}"
    base = results.get("baseline")
    if base is not None:
        b = _defined([base[s].overshoot_m for s in seeds])
        if b:
            figure(f"Table III baseline overshoot, median ({n})", round(statistics.median(b), 3), "m")
        for case, goal in (("keep", 0.75), ("zero", None), ("rebase", 0.30)):
            if case not in results:
                continue
            o = _defined([results[case][s].overshoot_m for s in seeds])
            rat = _defined([ratio(results[case][s], base[s]) for s in seeds])
            if o:
                figure(
                    f"Table III proposed ({case}) overshoot, median ({n})",
                    round(statistics.median(o), 3),
                    "m",
                )
            if rat:
                med, worst = round(statistics.median(rat), 3), round(max(rat), 3)
                g = f"<= {goal}" if goal is not None else ""
                figure(
                    f"ratio proposed ({case}) / baseline, median ({n})",
                    med,
                    "",
                    g,
                    med <= goal if goal is not None else None,
                )
                figure(
                    f"ratio proposed ({case}) / baseline, worst seed ({n})",
                    worst,
                    "",
                    g,
                    worst <= goal if goal is not None else None,
                )
    if "keep" in results and "rebase" in results:
        tk = _defined([results["keep"][s].recovery_tilt_rad for s in seeds])
        tr = _defined([results["rebase"][s].recovery_tilt_rad for s in seeds])
        if tk and tr:
            figure(
                f"largest tilt in the recovery, rebase vs keep ({n})",
                f"{math.degrees(max(tr)):.1f} vs {math.degrees(max(tk)):.1f}",
                "deg",
                "rebase <= keep",
                max(tr) <= max(tk) + 1e-9,
            )
        err = _defined([results["rebase"][s].final_error_m for s in seeds])
        if err:
            figure(
                f"rebase: error at t_e + T_e, worst ({n})",
                round(1e3 * max(err), 1),
                "mm",
                "<= 50 mm",
                max(err) <= 0.05,
            )
    for case in ("decrease", "keep"):
        if case in results:
            d = _defined([results[case][s].delay_after_release_s for s in seeds])
            trig = "decrease" if case == "decrease" else "norm"
            if d:
                figure(
                    f"detection delay after the release, trigger {trig}, median / worst ({n})",
                    f"{1e3 * statistics.median(d):.0f} / {1e3 * max(d):.0f}",
                    "ms",
                    "<= 40 ms",
                    max(d) <= 0.040,
                )
    for case in ("decrease", "hard decrease", "hard norm"):
        if case in results:
            early = sum(results[case][s].early_detections for s in seeds)
            label = {
                "decrease": "standard pull, decrease",
                "hard decrease": "hard pull, decrease",
                "hard norm": "hard pull, norm",
            }[case]
            goal = "0" if "decrease" in case else ""
            figure(
                f"detections before the release ({label}, {n})", early, "", goal, early == 0 if goal else None
            )
    for case in ("baseline", "keep", "decrease"):
        if case in results:
            th = _defined([results[case][s].takeover_thrust_deviation for s in seeds])
            alt = _defined([results[case][s].takeover_altitude_change_m for s in seeds])
            if th:
                worst = max(th)
                figure(
                    f"take-over: thrust in its first second vs m^ g, worst ({case}, {n})",
                    round(100 * worst, 1),
                    "%",
                    "<= 15 %",
                    worst <= 0.15,
                )
            if alt:
                worst = max(abs(a) for a in alt)
                figure(
                    f"take-over: altitude change over 2 s, worst ({case}, {n})",
                    round(100 * worst, 1),
                    "cm",
                    "<= 5 cm",
                    worst <= 0.05,
                )
            break


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
