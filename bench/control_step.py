"""Benchmark: the time of one full control step (UAM laws + haptic laws + detector).

One "step" here is one ControlCore tick plus one HapticCore tick (``--haptic-per-control 2``
gives what the daemon does per 4 ms control period at the default rates), on realistic inputs.
Prints the median and p99 of the per-control-tick time; no assertion (design: benchmarks
measure and print). Run: `./dev teleopd` environment, `python bench/control_step.py`.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from _host import figure, speed_line

from teleopd.config import load_raw
from teleopd.core import ControlCore, ControlInputs, HapticCore, HapticInputs
from teleopd.phase import Phase
from teleopd.wiring import build_params

WARM_UP_TICKS = 100
"""Ticks run before timing starts (caches, the detector's and observers' first steps)."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=5000)
    ap.add_argument("--haptic-per-control", type=int, default=1)
    args = ap.parse_args()
    if args.ticks < WARM_UP_TICKS + 2:
        ap.error(
            f"--ticks: found {args.ticks}, expected at least {WARM_UP_TICKS + 2} "
            f"(the first {WARM_UP_TICKS} are warm-up)"
        )
    if args.haptic_per_control < 0:
        ap.error(f"--haptic-per-control: found {args.haptic_per_control}, expected 0 or more")
    params = build_params(load_raw())
    dt_c = 1.0 / params.control_hz
    dt_h = 1.0 / params.haptic_hz
    rng = np.random.default_rng(0)
    ctrl = ControlCore(params.control, np.array([0.0, 0.0, 1.5]), np.zeros(3), 0.0, dt_c)
    theta0 = np.array([0.0, 0.05, -0.05, 0.0])
    hap = HapticCore(params.model, params.haptic, theta0, np.zeros(4), 0.0)
    times_all: list[float] = []
    times_ctrl: list[float] = []
    for k in range(args.ticks):
        t = k * dt_c
        x = ControlInputs(
            t_s=t,
            p_m=np.array([0.0, 0.0, 1.5]) + rng.normal(0, 1e-3, 3),
            v_m_s=rng.normal(0, 0.02, 3),
            state_valid=True,
            euler_rad=rng.normal(0, 0.01, 3),
            attitude_valid=True,
            p_h_m=np.array([0.02, 0.0, 0.0]),
            haptic_gripper_rad=0.3,
            haptic_valid=True,
            yaw_cmd_rad=0.0,
        )
        # Inputs are built before the timed window: the bench measures the core only.
        haptic_inputs = [
            HapticInputs(
                t_s=t + j * dt_h,
                theta_rad=theta0 + rng.normal(0, 1e-3, 4),
                theta_dot_rad_s=rng.normal(0, 0.01, 4),
                tau_h_nm=rng.normal(0, 0.05, 4),
                gripper_rad=0.3,
                gripper_tau_nm=-0.01,
                valid=True,
                phase=Phase.NOMINAL,
                phase_epoch=0,
                f_feedback_body_n=np.array([1.0, 0.0, -2.0]),
                feedback_valid=True,
            )
            for j in range(args.haptic_per_control)
        ]
        t0 = time.perf_counter_ns()
        ctrl.step(x, dt_c)
        t1 = time.perf_counter_ns()
        for hx in haptic_inputs:
            hap.step(hx, dt_h)
        t2 = time.perf_counter_ns()
        if k >= WARM_UP_TICKS:
            times_ctrl.append((t1 - t0) / 1e3)
            times_all.append((t2 - t0) / 1e3)

    def line(name: str, xs: list[float]) -> str:
        q = statistics.quantiles(xs, n=100)
        return f"{name:<44} median {statistics.median(xs):7.1f} us   p99 {q[98]:7.1f} us   (n={len(xs)})"

    print(line("control tick (UAM laws + observers + detector)", times_ctrl))
    print(line(f"full step (control + {args.haptic_per_control} haptic ticks)", times_all))
    figure("control tick median", round(statistics.median(times_ctrl), 1), "us")
    full = round(statistics.median(times_all), 1)
    label = f"full step median (control + {args.haptic_per_control} haptic)"
    figure(label, full, "us", "<= 100 us", full <= 100.0)


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
