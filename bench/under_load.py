"""Benchmark: the daemon's loops beside one busy process per core, with and without service.realtime.

What issue 15 asks: ``teleopd run`` (``run_daemon``) on the real clock for ``--duration`` s, on the
embedded simulated world and with the haptic loop over the emulated Dynamixel bus (as
bench/haptic_loop.py runs it), in these cases, all in one run of this script:

* ``quiet none``: no load, ``service.realtime.policy: none`` (the reference);
* ``load none``: one busy process per core (``os.cpu_count()``), policy none (as shipped);
* ``load fifo``: the same load, ``policy: fifo`` (priority 50);
* ``load fifo+``: the same with ``gc: freeze`` and ``lock_memory: true`` as well.

Each case runs in a child process of its own (a fresh interpreter: the GC and the scheduling of one case
do not carry into the next); the busy processes are plain ``while True: pass`` interpreters at normal
priority. The bus emulator stands for the servos (hardware the load does not slow down), so with load it
runs under SCHED_FIFO 60 when that is permitted (said in the output). Per case: the haptic and control
tasks' rate over the whole run, lateness p50/p99/max over every tick (the scheduler's window is made large
enough), overruns (and as a share of the ticks), the longest gap between two haptic ticks, the bus health
per second (/diagnostics/devices), and the longest GC pause (gc.callbacks: start to stop of each
collection once the daemon is ready, with the generation). Figures cover the whole run, its first ticks
included. Asserts nothing (design: benchmarks measure and print).

Usage: ``python bench/under_load.py [--duration S] [--worlds embedded,bus] [--cases quiet-none,...]``.
"""

from __future__ import annotations

import argparse
import functools
import gc
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _host import figure, speed_line, task_timing

CASES: dict[str, tuple[bool, list[str]]] = {
    "quiet-none": (False, []),
    "load-none": (True, []),
    "load-fifo": (True, ["service.realtime.policy=fifo"]),
    "load-fifo+": (
        True,
        ["service.realtime.policy=fifo", "service.realtime.gc=freeze", "service.realtime.lock_memory=true"],
    ),
}
"""Case name -> (beside the busy processes, the config overrides)."""


def child(spec: dict[str, Any], duration_s: float) -> dict[str, Any]:
    """One case, in this (child) process: run the daemon, return its figures."""
    import teleopd.daemon
    from teleopd.record.reader import read_run
    from teleopd.runner import run_daemon
    from teleopd.scheduler import Scheduler
    from teleopd.service import realtime

    # every tick's lateness kept (the default window is the last 1024)
    teleopd.daemon.Scheduler = functools.partial(Scheduler, window=2**21)  # type: ignore[misc]
    pauses: list[tuple[float, int]] = []
    started: list[float] = [0.0]
    counting = [False]

    def on_gc(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            started[0] = time.perf_counter()
        elif counting[0]:
            pauses.append((time.perf_counter() - started[0], int(info["generation"])))

    real_freeze = realtime.freeze_gc

    def at_ready(rt: Any) -> None:  # the collections that count: those once the loops run (after READY)
        real_freeze(rt)
        counting[0] = True

    realtime.freeze_gc = at_ready  # type: ignore[assignment]

    gc.callbacks.append(on_gc)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "run.mcap"
        overrides = [*spec["overrides"], f"service.control_socket={Path(d) / 'control.sock'}"]
        t0 = time.perf_counter()
        result = run_daemon(overrides=overrides, out=out, duration_s=duration_s)
        wall = time.perf_counter() - t0
        gc.callbacks.remove(on_gc)
        run = read_run(out)
    tasks = result.summary["tasks"]
    devices = [m["devices"]["haptic_bus"]["state"] for m in run.messages.get("/diagnostics/devices", [])]
    timing = run.messages.get("/diagnostics/timing", [])
    rt = timing[-1].get("realtime", {}) if timing else {}
    worst = max(pauses, default=(0.0, -1))
    return {
        "tasks": task_timing(tasks),
        "bus": devices,
        "gc_max_pause_s": worst[0],
        "gc_max_pause_generation": worst[1],
        "gc_collections": len(pauses),
        "gc_full_collections": sum(1 for _, g in pauses if g == 2),
        "realtime": rt,
        "wall_s": wall,
    }


def fifo_permitted() -> bool:
    return subprocess.run(["chrt", "-f", "50", "true"], capture_output=True).returncode == 0


def start_emulator(fifo: bool) -> tuple[subprocess.Popen[str], str]:
    from haptic_loop import EMULATOR_SCRIPT, read_port

    cmd = [sys.executable, "-c", EMULATOR_SCRIPT]
    if fifo:
        cmd = ["chrt", "-f", "60", *cmd]
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    return proc, read_port(proc)


def stop_emulator(proc: subprocess.Popen[str]) -> None:
    assert proc.stdin is not None and proc.stdout is not None
    proc.stdin.close()
    proc.stdout.read()
    proc.wait(20)


def run_case(world: str, case: str, duration_s: float, emulator_fifo: bool) -> dict[str, Any]:
    loaded, overrides = CASES[case]
    busy = (
        [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(os.cpu_count() or 1)]
        if loaded
        else []
    )
    emulator = None
    try:
        spec_overrides = list(overrides)
        if world == "bus":
            emulator, port = start_emulator(emulator_fifo and loaded)
            spec_overrides += [
                "devices.haptic_bus.driver=dynamixel",
                f"devices.haptic_bus.port={port}",
                *(f"devices.{d}.driver=mock" for d in ("arm_bus", "autopilot", "mocap")),
            ]
        spec = json.dumps({"overrides": spec_overrides})
        proc = subprocess.run(
            [sys.executable, __file__, "--child", spec, "--duration", str(duration_s)],
            capture_output=True,
            text=True,
            timeout=duration_s + 120,
        )
        lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
        if proc.returncode != 0 or not lines:
            raise SystemExit(
                f"{world} {case}: the daemon failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
            )
        return dict(json.loads(lines[-1][len("RESULT ") :]))
    finally:
        for p in busy:
            p.kill()
            p.wait()
        if emulator is not None:
            stop_emulator(emulator)


def show(world: str, case: str, r: dict[str, Any]) -> None:
    parts = []
    for name, t in r["tasks"].items():
        share = 100.0 * t["overruns"] / max(1, t["ticks"] + t["overruns"])
        parts.append(
            f"{name} {t['rate_hz']:.1f} Hz p50 {t['lateness_p50_s'] * 1e3:.3f} "
            f"p99 {t['lateness_p99_s'] * 1e3:.3f} max {t['lateness_max_s'] * 1e3:.2f} ms, "
            f"overruns {t['overruns']} ({share:.2f} %), "
            f"max gap {t['max_gap_s'] * 1e3:.2f} ms"
        )
    rt = r["realtime"]
    print(f"{world:<8} {case:<11} [{rt.get('policy')} {rt.get('priority')}] " + " | ".join(parts))
    bus = r["bus"]
    bus_text = f"bus ok {bus.count('ok')}/{len(bus)} s: {' '.join(bus)}" if world == "bus" else ""
    print(
        f"{'':<20} gc: longest pause {r['gc_max_pause_s'] * 1e3:.2f} ms (generation "
        f"{r['gc_max_pause_generation']}), {r['gc_collections']} collections, {r['gc_full_collections']} full"
        f"{'; ' + bus_text if bus_text else ''}"
    )
    h = r["tasks"]["haptic"]
    fifo_loaded = case.startswith("load-fifo")
    rate = round(h["rate_hz"], 1)
    p99_ms = round(h["lateness_p99_s"] * 1e3, 2)
    share = round(100.0 * h["overruns"] / max(1, h["ticks"] + h["overruns"]), 2)
    tag = f"{world} world, {case}"
    # The goals hold for the fifo cases under load; the others are the comparison.
    for label, value, unit, goal, met in (
        ("haptic rate", rate, "Hz", ">= 499 Hz", rate >= 499),
        ("haptic lateness p99", p99_ms, "ms", "<= 0.3 ms", p99_ms <= 0.3),
        ("haptic overruns", share, "%", "<= 0.1 %", share <= 0.1),
    ):
        figure(f"{label} ({tag})", value, unit, goal if fifo_loaded else "", met if fifo_loaded else None)
    figure(f"longest GC pause ({tag})", round(r["gc_max_pause_s"] * 1e3, 2), "ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="seconds per case (default 30)")
    ap.add_argument("--worlds", default="embedded,bus", help="embedded, bus or both (comma-separated)")
    ap.add_argument("--cases", default=",".join(CASES), help=f"of {', '.join(CASES)}")
    ap.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child is not None:
        print("RESULT " + json.dumps(child(json.loads(args.child), args.duration)), flush=True)
        return
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        raise SystemExit(f"--cases: unknown {unknown}; expected some of {', '.join(CASES)}")
    permitted = fifo_permitted()
    if not permitted:
        print("SCHED_FIFO is not permitted here (chrt -f 50 true failed): the fifo cases are skipped")
        cases = [c for c in cases if "fifo" not in c]
    print(
        f"{os.cpu_count()} CPUs, one busy process per CPU under load; {args.duration:.0f} s per case; "
        f"bus emulator under load at SCHED_FIFO 60: {'yes' if permitted else 'no (not permitted)'}"
    )
    for world in [w for w in args.worlds.split(",") if w]:
        if world not in ("embedded", "bus"):
            raise SystemExit(f"--worlds: unknown {world!r}; expected embedded and/or bus")
        for case in cases:
            show(world, case, run_case(world, case, args.duration, permitted))


if __name__ == "__main__":
    if "--child" not in sys.argv:
        print(speed_line("before"))
    main()
    if "--child" not in sys.argv:
        print(speed_line("after"))
