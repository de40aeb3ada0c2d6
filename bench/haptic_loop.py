"""Benchmark: the daemon's haptic loop on the dynamixel driver over the wire-level servo emulator.

What issue 4's "done when" asks: ``teleopd run`` with the haptic bus on the emulator, its haptic task at
the configured 500 Hz. The emulator runs in a child process (its own interpreter, as real servos are
outside teleopd) with its own simulated world, serving a pty; the daemon (``run_daemon``, what
``teleopd run`` calls) runs here on the real clock with the other devices simulated, for ``--seconds``.
Prints the haptic task's achieved rate, its lateness and skipped deadlines, and the bus's counters.
Asserts nothing (design: benchmarks measure and print).

Usage: ``python bench/haptic_loop.py [--seconds S] [--hot-cycle loop|worker] [--loop-wait sleep|spin]
[--haptic-hz N] [--others sim|mock]``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from _host import figure, speed_line

from teleopd.record.reader import read_run
from teleopd.runner import run_daemon

EMULATOR_SCRIPT = """
import asyncio, json, sys
from drivers.emulators.dynamixel import create_emulator
from drivers.sim.params import SimParams
from drivers.sim.world import World
from teleopd.clock import MonotonicClock, realtime_event_loop
from teleopd.config import DEFAULT_CONFIG_DIR

async def main():
    clock = MonotonicClock()
    world = World(SimParams.defaults(), seed=0, haptic_urdf=DEFAULT_CONFIG_DIR / "haptic_arm.urdf")
    emu = create_emulator("haptic_bus", world, clock, {})
    await emu.start()
    print(json.dumps({"port": emu.port_path}), flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
    print(json.dumps({"packets": emu.stats.packets}), flush=True)
    await emu.stop()

with asyncio.Runner(loop_factory=realtime_event_loop) as r:
    r.run(main())
"""


def read_port(proc: subprocess.Popen[str]) -> str:
    assert proc.stdout is not None
    for line in proc.stdout:
        if line.startswith("{") and "port" in (msg := json.loads(line)):
            return str(msg["port"])
    raise RuntimeError("the emulator ended before reporting its port")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--hot-cycle", choices=["loop", "worker"], default="loop")
    ap.add_argument("--loop-wait", choices=["sleep", "spin"], default="sleep", help="config rates.loop_wait")
    ap.add_argument("--haptic-hz", type=int, default=None, help="default: config's rates.haptic_hz")
    ap.add_argument(
        "--others",
        choices=["sim", "mock"],
        default="sim",
        help="the other devices: sim (this process runs a simulated world for them) or mock (static)",
    )
    args = ap.parse_args()
    proc = subprocess.Popen(
        [sys.executable, "-c", EMULATOR_SCRIPT], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        port = read_port(proc)
        with tempfile.TemporaryDirectory() as d:
            out = Path(d) / "run.mcap"
            overrides = [
                "devices.haptic_bus.driver=dynamixel",
                f"devices.haptic_bus.port={port}",
                f"devices.haptic_bus.hot_cycle={args.hot_cycle}",
                f"rates.loop_wait={args.loop_wait}",
                f"service.control_socket={Path(d) / 'control.sock'}",
            ]
            if args.others == "mock":
                overrides += [f"devices.{d}.driver=mock" for d in ("arm_bus", "autopilot", "mocap")]
            if args.haptic_hz is not None:
                overrides.append(f"rates.haptic_hz={args.haptic_hz}")
            result = run_daemon(overrides=overrides, out=out, duration_s=args.seconds)
            run = read_run(out)
        timing: dict[str, Any] = result.summary["tasks"]["haptic"]
        states = run.messages.get("/haptic/state", [])
        if len(states) < 2:
            raise SystemExit(
                f"the haptic task recorded {len(states)} state(s) in {args.seconds} s: no rate to measure "
                f"(task summary {json.dumps(timing)}); run longer (--seconds) or see the daemon's log above"
            )
        span = states[-1]["t"] - states[0]["t"]
        devices = [m["devices"]["haptic_bus"]["state"] for m in run.messages["/diagnostics/devices"]]
        print(
            f"haptic task: target {timing['target_hz']} Hz, achieved {len(states) / span:.1f} Hz over "
            f"{span:.1f} s; summary {json.dumps({k: v for k, v in timing.items() if k != 'target_hz'})}"
        )
        print(f"haptic_bus health per second: {' '.join(devices)}")
        rate = round(len(states) / span, 1)
        target = float(timing["target_hz"])
        figure(
            "haptic task over the emulated bus", rate, "Hz", f">= {0.99 * target:g} Hz", rate >= 0.99 * target
        )
        ok = sum(1 for d in devices if d == "ok")
        figure("haptic bus ok per 1 s diagnostics", f"{ok}/{len(devices)}", "", "all", ok == len(devices))
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        assert proc.stdout is not None
        tail = proc.stdout.read()
        proc.wait(20)
        print(f"emulator: {tail.strip()}")


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
