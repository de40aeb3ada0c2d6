"""Benchmark: the extraction detector's delay and its false detections (issue 14, item 5).

1. Delay: the plug pull started in the air under teleopd (``sim.autopilot.start=air_offboard``, no
   console script, 22 s: the release near 17 s), proposed mode, on seeds 0..N-1, with Motive at 120 Hz
   (the default sensing), 240 Hz and 360 Hz: t_e - t_release of the first detection at or after the
   release, min / median / max, and the detections before the release.
2. False detections: 60 s of hover in the air under teleopd with the person's hands on the device and
   no intent (``sim.operator.hover_duration_s`` longer than the run), on the same seeds: the detections
   (each one a recovery flight for nothing) and the margin, the largest trigger statistic
   (``-(f^ . f_dot^)/||f^||`` for ``detector.trigger: decrease``) after the first 2 s, against the
   threshold. It is computed from the recording, with the detection observer's force for f^ (the
   detector itself uses its Kalman filter's force, which is not recorded): close to, not equal to, the
   statistic the detector tested.

3. Variants at 120 Hz, same seeds, pull and hover: the detection velocity from the mocap filter alone
   (``detection_velocity.source=mocap`` with the q that source was tuned with, 20) and a vehicle whose
   accelerometer is three times noisier than PX4's default assumption (1.0 m/s^2, sim and filter).

No assertion (design: benchmarks measure and print). ``python bench/detection.py [--seeds 10] [--jobs 2]``
(10 seeds: 80 runs, ~10-15 min with 2 jobs; ``--no-variants``: 40). ``--set KEY=VALUE`` applies to
every run (e.g. to try another ``detector.rate_process_noise_n2_s3``).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from _host import figure, speed_line

from teleopd.config import resolve_scenario
from teleopd.record.reader import Run, read_run, series
from teleopd.report import compute_report, delay_after, detection_instants
from teleopd.runner import run_simulation

IN_THE_AIR = ["sim.autopilot.start=air_offboard", "console.actions=[]"]
"""Start hovering under teleopd (benches): the take-over is measured by bench/table3.py."""

PULL_DURATION_S = 22.0
"""Simulated seconds of a pull run started in the air (the release near 17 s, T_e = 5 s)."""

HOVER_DURATION_S = 60.0
"""Simulated seconds of a hover run (item 5: 0 detections in 60 s of hover)."""

HOVER_SKIP_S = 2.0
"""The trigger statistic's margin is taken after this (the detector's own quiet time is 1 s)."""

MOCAP_RATES_HZ = (120.0, 240.0, 360.0)
"""Motive's capture rates measured (120 Hz: the default sensing)."""

VARIANTS = {
    "mocap-only detection velocity (q 20)": [
        "detection_velocity.source=mocap",
        "detector.rate_process_noise_n2_s3=20",
    ],
    "accelerometer noise 1.0 m/s^2": ["sim.imu.noise_m_s2=1.0", "detection_velocity.accel_noise_m_s2=1.0"],
}
"""Measured at 120 Hz besides the default (item 3 of the docstring): name -> ``--set`` overrides."""


def fly(name: str, overrides: list[str], seed: int, duration_s: float, out_dir: str) -> Run:
    """One proposed-mode run started in the air, read back (its file deleted)."""
    out = Path(out_dir) / f"{name}_{seed}.mcap"
    run_simulation(
        scenario=resolve_scenario("plug_pull"),
        overrides=[*IN_THE_AIR, "mode=proposed", *overrides],
        out=out,
        seed=seed,
        duration_s=duration_s,
    )
    run = read_run(out)
    out.unlink()
    return run


def pull(rate_hz: float, seed: int, extra: list[str], out_dir: str) -> tuple[float, int, float | None, int]:
    """(rate, seed, delay after the release [s] or None, detections before the release) of one pull."""
    run = fly(f"pull_{rate_hz:g}", [f"sim.mocap.rate_hz={rate_hz}", *extra], seed, PULL_DURATION_S, out_dir)
    r = compute_report(run)
    return rate_hz, seed, delay_after(run, r.t_release_s), r.detections_before_release


def hover(seed: int, extra: list[str], out_dir: str) -> tuple[int, int, float, float]:
    """(seed, detections, largest decrease rate [N/s], largest rate norm [N/s]) over 60 s of hover."""
    hold = f"sim.operator.hover_duration_s={10 * HOVER_DURATION_S}"
    run = fly("hover", [hold, *extra], seed, HOVER_DURATION_S, out_dir)
    t, f = series(run, "/force/estimate", "detection_n")
    _, rate = series(run, "/force/estimate", "rate_n_s")
    after = t > HOVER_SKIP_S
    decrease = -(f * rate).sum(axis=1) / np.maximum(np.linalg.norm(f, axis=1), 1e-9)
    return (
        seed,
        len(detection_instants(run)),
        float(decrease[after].max()),
        float(np.linalg.norm(rate, axis=1)[after].max()),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0 .. N-1")
    ap.add_argument("--jobs", type=int, default=2, help="runs in parallel (processes)")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--no-variants", action="store_true", help="skip item 3 (the variants)")
    args = ap.parse_args()
    if args.seeds < 1:
        ap.error(f"--seeds: found {args.seeds}, expected 1 or more")
    seeds = list(range(args.seeds))
    t0 = time.perf_counter()
    delays: dict[float, list[float | None]] = {r: [] for r in MOCAP_RATES_HZ}
    early: dict[float, int] = dict.fromkeys(MOCAP_RATES_HZ, 0)
    hovers: list[tuple[int, int, float, float]] = []
    variants = {} if args.no_variants else VARIANTS
    with tempfile.TemporaryDirectory() as d, ProcessPoolExecutor(args.jobs) as pool:
        pulls = [pool.submit(pull, r, s, args.extra, d) for r in MOCAP_RATES_HZ for s in seeds]
        hovering = [pool.submit(hover, s, args.extra, d) for s in seeds]
        varied = {
            name: (
                [pool.submit(pull, 120.0, s, [*args.extra, *extra], d) for s in seeds],
                [pool.submit(hover, s, [*args.extra, *extra], d) for s in seeds],
            )
            for name, extra in variants.items()
        }
        for f in pulls:
            rate_hz, seed, delay, before = f.result()
            delays[rate_hz].append(delay)
            early[rate_hz] += before
            print(f"  pull {rate_hz:g} Hz seed {seed}: delay {delay}, before {before}", file=sys.stderr)
        for h in hovering:
            hovers.append(h.result())
            print(f"  hover seed {hovers[-1][0]}: {hovers[-1][1:]}", file=sys.stderr)
        variant_results = {
            name: ([f.result() for f in vp], [f.result() for f in vh]) for name, (vp, vh) in varied.items()
        }
    runs = len(pulls) + len(hovering) + 2 * len(seeds) * len(variants)
    print(f"{runs} runs in {time.perf_counter() - t0:.0f} s wall ({args.jobs} jobs)")
    if args.extra:
        print(f"with --set {' '.join(args.extra)}")
    n = f"seeds 0-{seeds[-1]}"
    print(f"\nDetection delay after the true release, proposed, {n}: min / median / max [ms]")
    for rate_hz in MOCAP_RATES_HZ:
        got = [x for x in delays[rate_hz] if x is not None]
        missed = len(delays[rate_hz]) - len(got)
        if got:
            text = " / ".join(f"{1e3 * x:.0f}" for x in (min(got), statistics.median(got), max(got)))
        else:
            text = "none detected"
        print(
            f"  Motive {rate_hz:5.0f} Hz: {text}; missed {missed}; "
            f"detections before the release {early[rate_hz]}"
        )
        default = rate_hz == MOCAP_RATES_HZ[0]
        worst = max(got) if got else None
        figure(
            f"detection delay, Motive {rate_hz:g} Hz, median / worst ({n})",
            f"{1e3 * statistics.median(got):.0f} / {1e3 * worst:.0f}" if got and worst is not None else None,
            "ms",
            "<= 40 ms" if default else "",
            (worst is not None and worst <= 0.040 and missed == 0) if default else None,
        )
    detections = sum(h[1] for h in hovers)
    margin = max(h[2] for h in hovers)
    print(
        f"\n60 s hover, {n}: detections {detections} (per seed {[h[1] for h in hovers]}); largest decrease "
        f"rate {margin:.2f} N/s, largest rate norm {max(h[3] for h in hovers):.2f} N/s"
    )
    figure(f"false detections in 60 s of hover ({n})", detections, "", "0", detections == 0)
    figure(f"largest trigger statistic in hover ({n})", round(margin, 2), "N/s")
    for name, (vp, vh) in variant_results.items():
        got = [x[2] for x in vp if x[2] is not None]
        early_v = sum(x[3] for x in vp)
        false_v = sum(h[1] for h in vh)
        worst_stat = max(h[2] for h in vh)
        delay_text = (
            f"{1e3 * min(got):.0f} / {1e3 * statistics.median(got):.0f} / {1e3 * max(got):.0f}"
            if got
            else "none"
        )
        print(
            f"\n{name}, Motive 120 Hz, {n}: delay min / median / max {delay_text} ms, missed "
            f"{len(vp) - len(got)}, before the release {early_v}; hover: detections {false_v}, largest "
            f"statistic {worst_stat:.2f} N/s"
        )
        figure(
            f"detection delay, {name}, median / worst ({n})",
            f"{1e3 * statistics.median(got):.0f} / {1e3 * max(got):.0f}" if got else None,
            "ms",
        )
        figure(
            f"hover with {name}: false detections / largest statistic ({n})",
            f"{false_v} / {worst_stat:.2f}",
            "N/s",
        )


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
