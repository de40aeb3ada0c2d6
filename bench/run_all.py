"""Run every benchmark once and write docs/benchmarks.md: one row per figure, its goal, the measured value
and the host-speed line of that benchmark's run, with the date and the commit it measured.

Each script in ``BENCHMARKS`` reports its headline figures through ``bench/_host.py``'s ``figure()``,
which appends them to the JSON-lines file named by ``TELEOPD_BENCH_FIGURES``; this script sets it, runs
the scripts one after another (never two at once: they measure time), and rebuilds the table from
docs/benchmarks.json (the same rows, machine-readable). ``--only NAME ...`` re-runs some benchmarks and
keeps the other rows as they were (each row says when and at which commit it was measured).

``python bench/run_all.py`` (all, ~25 min on this project's 2-core machine) or
``python bench/run_all.py --only control_step sim_speed``. ``--quick``: each benchmark's shortest
arguments (seconds; for checking that the pipeline works, not for figures).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
BENCH = ROOT / "bench"
DOCS = ROOT / "docs"


@dataclass(frozen=True)
class Benchmark:
    """One script: its arguments for the table's run, its quick arguments, and a wall-time limit [s]."""

    script: str
    args: tuple[str, ...]
    quick: tuple[str, ...]
    timeout_s: float


BENCHMARKS: tuple[Benchmark, ...] = (
    Benchmark("control_step.py", (), ("--ticks", "150"), 300),
    Benchmark("sim_speed.py", ("--duration", "20"), ("--duration", "0.5"), 600),
    Benchmark("natnet_parse.py", (), ("--calls", "200", "--latency-samples", "50"), 600),
    Benchmark("servo_bus.py", (), ("--seconds", "0.3"), 600),
    Benchmark("haptic_loop.py", ("--seconds", "10"), ("--seconds", "2"), 600),
    Benchmark("autopilot_link.py", (), ("--duration-s", "0.3", "--rates", "250", "--micro-n", "200"), 900),
    Benchmark("socket_flood.py", (), ("--duration", "15", "--flood-s", "2", "--quiet-s", "1",
                                      "--idle", "4"), 900),
    Benchmark("under_load.py", ("--duration", "15"), ("--duration", "1", "--worlds", "embedded", "--cases",
                                                       "quiet-none"), 1800),
    Benchmark("table3.py", ("--seeds", "10"), ("--seeds", "1", "--cases", "baseline", "keep"), 3600),
    Benchmark("detection.py", ("--seeds", "10"), ("--seeds", "1"), 3600),
    Benchmark("sweep.py", (), ("--runs", "1", "--duration", "2"), 3600),
    Benchmark("foxglove_live.py", ("--duration", "15", "--repeat", "2", "--client-nice", "19"),
              ("--duration", "2", "--repeat", "1"), 1800),
)  # fmt: skip
"""Every benchmark, in the order run (the cheap ones first)."""


def git(*args: str) -> str:
    try:
        return subprocess.run(
            ["git", *args], cwd=ROOT, capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return ""


def commit_label() -> str:
    """The short commit, with ``+changes`` when the work tree differs from it (``unknown`` outside git)."""
    head = git("rev-parse", "--short", "HEAD") or "unknown"
    return head + ("+changes" if git("status", "--porcelain", "--untracked-files=no") else "")


def run_one(b: Benchmark, quick: bool) -> dict[str, Any]:
    """Run one script; its figures, host lines, exit code, wall time and the tail of its output."""
    with tempfile.TemporaryDirectory() as d:
        figures_path = Path(d) / "figures.jsonl"
        env = {**os.environ, "TELEOPD_BENCH_FIGURES": str(figures_path)}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
        t0 = time.perf_counter()
        try:
            done = subprocess.run(
                [sys.executable, str(BENCH / b.script), *(b.quick if quick else b.args)],
                cwd=ROOT,
                env=env,
                capture_output=True,
                text=True,
                timeout=b.timeout_s,
            )
            code, out, err = done.returncode, done.stdout, done.stderr
        except subprocess.TimeoutExpired as exc:
            code, out, err = -1, str(exc.stdout or ""), f"timed out after {b.timeout_s:.0f} s"
        wall_s = time.perf_counter() - t0
        records = []
        if figures_path.exists():
            records = [json.loads(line) for line in figures_path.read_text().splitlines() if line.strip()]
    hosts = {r["host"]: r for r in records if "host" in r}
    return {
        "script": b.script,
        "args": list(b.quick if quick else b.args),
        "quick": quick,
        "exit": code,
        "wall_s": round(wall_s, 1),
        "date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "commit": commit_label(),
        "host": {k: hosts[k] for k in ("before", "after") if k in hosts},
        "figures": [r for r in records if "name" in r],
        "error": "" if code == 0 else (err or out)[-600:].strip(),
    }


def host_text(host: dict[str, Any]) -> str:
    """``loop 71 -> 74 ms, sleep p99 0.2 ms`` from a run's before/after host lines."""
    before, after = host.get("before"), host.get("after")
    if before is None:
        return "n/a"
    loop = f"{before['loop_ms']:.0f}" + (f" -> {after['loop_ms']:.0f}" if after else "")
    p99 = max(h["sleep_late_p99_ms"] for h in (before, after) if h)
    return f"loop {loop} ms, sleep late p99 {p99:.2f} ms"


def value_text(f: dict[str, Any]) -> str:
    v = f["value"]
    if v is None:
        return f"not measured ({f['unit']})" if f["unit"] else "not measured"
    shown = f"{v:.4g}" if isinstance(v, float) else str(v)
    return f"{shown} {f['unit']}".strip()


def met_text(f: dict[str, Any]) -> str:
    if not f.get("goal"):
        return ""
    return {True: "met", False: "**not met**"}.get(f.get("met"), "n/a")


def render(runs: list[dict[str, Any]]) -> str:
    lines = [
        "# Benchmarks",
        "",
        "Written by `python bench/run_all.py` (do not edit by hand): every benchmark run once, one row per",
        "figure. Host: the reference loop's time before -> after that benchmark (`bench/_host.py`: a",
        "1 M-iteration Python loop, lower is faster) and how late a 1 ms sleep woke at worst; this",
        "project's machines are shared 2-core VMs whose speed moves 2-3x within a day, so compare figures",
        "only at similar host values. No timing is asserted in the tests; goals come from the issues.",
        "",
        f"Machine of the last run: {platform.node() or 'unknown'}, {os.cpu_count()} CPUs, "
        f"Python {platform.python_version()}.",
        "",
        "| benchmark | figure | goal | measured | | host | run |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        when = f"{r['date']}, {r['commit']}" + (", quick" if r.get("quick") else "")
        name = f"`{r['script']}`"
        if r["exit"] != 0 and not r["figures"]:
            lines.append(f"| {name} | failed (exit {r['exit']}) | | {r['error'][:200]!r} | | | {when} |")
            continue
        for f in r["figures"]:
            cells = [
                name,
                f["name"],
                f.get("goal") or "",
                value_text(f),
                met_text(f),
                host_text(r["host"]),
                when,
            ]
            lines.append("| " + " | ".join(c.replace("|", "/") for c in cells) + " |")
        if r["exit"] != 0:
            lines.append(
                f"| {name} | exited {r['exit']} after these figures | | {r['error'][:200]!r} | | | {when} |"
            )
    return "\n".join(lines) + "\n"


def main() -> None:
    names = [b.script.removesuffix(".py") for b in BENCHMARKS]
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--only", nargs="+", default=None, metavar="NAME", help=f"some of: {' '.join(names)}")
    ap.add_argument(
        "--quick", action="store_true", help="each benchmark's shortest arguments (pipeline check)"
    )
    ap.add_argument(
        "--out", type=Path, default=DOCS / "benchmarks.md", help="the table (default docs/benchmarks.md)"
    )
    args = ap.parse_args()
    unknown = sorted(set(args.only or []) - set(names))
    if unknown:
        ap.error(f"--only: unknown {', '.join(unknown)}; expected some of {', '.join(names)}")
    store = args.out.with_suffix(".json")
    previous: dict[str, dict[str, Any]] = {}
    if store.exists() and args.only:
        previous = {r["script"]: r for r in json.loads(store.read_text())}
    runs = []
    for b in BENCHMARKS:
        if args.only and b.script.removesuffix(".py") not in args.only:
            if b.script in previous:
                runs.append(previous[b.script])
            continue
        if not (BENCH / b.script).exists():
            print(f"{b.script}: not in bench/ (skipped)", flush=True)
            continue
        print(f"{b.script} {' '.join(b.quick if args.quick else b.args)} ...", flush=True)
        r = run_one(b, args.quick)
        runs.append(r)
        status = "ok" if r["exit"] == 0 else f"exit {r['exit']}: {r['error'][-200:]}"
        print(f"  {len(r['figures'])} figures in {r['wall_s']:.0f} s ({status})", flush=True)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    store.write_text(json.dumps(runs, indent=1) + "\n")
    args.out.write_text(render(runs))
    print(f"wrote {args.out} and {store}")


if __name__ == "__main__":
    main()
