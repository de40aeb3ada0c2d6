"""Benchmark: what the Foxglove live view costs the loops (issue 17 item 3).

``teleopd run`` (``run_daemon``: the embedded simulated world on the real clock, as ``sim --realtime``
flies it) for ``--duration`` s, in these cases, each in a child process of its own (a fresh interpreter):

* ``off``: ``service.foxglove.enabled: false`` (the reference);
* ``idle``: the live view on, no client;
* ``watch``: one client subscribed to every topic, reading everything for the whole run (live use);
* ``churn``: a client that connects, subscribes to every topic, reads for ``--hold`` s and disconnects
  (alternately cleanly and by dropping the TCP connection), again and again for the whole run;
* ``watch-all``: ``watch`` with ``service.foxglove.max_rate_hz: 10000`` (every message, no rate cap; the
  other cases use the default cap, 50 messages a second per topic).

The clients run in this (parent) process, with the ``websockets`` library and the ``foxglove.sdk.v1``
subprotocol, so their work is not on the daemon's interpreter (they still share the machine's cores).
Per case: the haptic and control tasks' rate over the whole run, wake-up lateness p50/p99/max over every
tick (the scheduler's window is made large enough), overruns, the longest gap between two ticks; the
daemon process's CPU time (user + system, all its threads: the loops, the recorder's drain thread, the
live view's drain thread; the recorder's writer process and the live view's server process, which runs
the SDK, are not counted),
also per haptic tick, which depends less on what other jobs take from the shared cores than the rates do;
the live view's messages sent and dropped (teleopd's queue) and the client's sessions, frames received
and CPU time. Figures
cover the whole run, its first ticks included. Asserts nothing (design: benchmarks measure and print).

Usage: ``python bench/foxglove_live.py [--duration S] [--hold S] [--cases off,idle,watch,churn]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import functools
import json
import math
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _host import figure, speed_line, task_timing

CASES: dict[str, tuple[bool, str, list[str]]] = {
    "off": (False, "none", []),
    "idle": (True, "none", []),
    "watch": (True, "watch", []),
    "churn": (True, "churn", []),
    "watch-all": (True, "watch", ["service.foxglove.max_rate_hz=10000"]),
}
"""Case name -> (service.foxglove.enabled, what the client does, more overrides)."""

SUBPROTOCOL = "foxglove.sdk.v1"


def child(spec: dict[str, Any], duration_s: float) -> dict[str, Any]:
    """One case, in this (child) process: run the daemon, return its figures."""
    import teleopd.daemon
    import teleopd.runner
    from teleopd.scheduler import Scheduler

    teleopd.daemon.Scheduler = functools.partial(Scheduler, window=2**21)  # type: ignore[misc]
    views: list[Any] = []
    real_start = teleopd.runner._start_live_view

    def start_live_view(params: Any, clock: Any) -> Any:  # keep the live view for its counters
        view = real_start(params, clock)
        views.append(view)
        return view

    teleopd.runner._start_live_view = start_live_view  # type: ignore[assignment]
    with tempfile.TemporaryDirectory() as d:
        overrides = [*spec["overrides"], f"service.control_socket={Path(d) / 'control.sock'}"]
        t0, cpu0 = time.perf_counter(), os.times()
        out = Path(d) / "run.mcap"
        result = teleopd.runner.run_daemon(overrides=overrides, out=out, duration_s=duration_s)
        wall, cpu1 = time.perf_counter() - t0, os.times()
    tasks = result.summary["tasks"]
    live = views[0].statistics() if views and views[0] is not None else None
    return {
        "tasks": task_timing(tasks),
        "sent": None if live is None else live.sent,
        "dropped": None if live is None else live.dropped,
        "live_error": None if live is None else live.error,
        "wall_s": wall,
        "cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system),
    }


async def _session(port: int, hold_s: float, abrupt: bool, frames: list[int]) -> None:
    """Connect, subscribe to every advertised topic, read for ``hold_s``, disconnect."""
    import websockets

    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=2.0)
    try:
        channels: list[dict[str, Any]] = []
        for _ in range(5):  # serverInfo, then advertise
            message = json.loads(await asyncio.wait_for(ws.recv(), 2.0))
            if message["op"] == "advertise":
                channels = message["channels"]
                break
        subscriptions = [{"id": i, "channelId": c["id"]} for i, c in enumerate(channels)]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": subscriptions}))
        end = time.monotonic() + hold_s
        while (left := end - time.monotonic()) > 0:
            with contextlib.suppress(TimeoutError):
                if isinstance(await asyncio.wait_for(ws.recv(), left), bytes):
                    frames[0] += 1
    finally:
        if abrupt:
            ws.transport.abort()
        else:

            async def read_rest() -> None:
                with contextlib.suppress(websockets.ConnectionClosed):
                    async for _ in ws:
                        pass

            reader = asyncio.create_task(read_rest())
            await ws.close()
            await asyncio.wait_for(reader, 5.0)


async def client(kind: str, port: int, duration_s: float, hold_s: float) -> dict[str, Any]:
    """The client side of a case: from the server's start, for about the daemon's ``duration_s`` (its
    loops start a moment after the server; bounded rounds)."""
    frames, rounds, failures = [0], 0, 0
    for _ in range(600):  # the server comes up before the loops: wait for it (at most ~30 s)
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                break
        except OSError:
            time.sleep(0.05)
    import websockets

    until = time.monotonic() + duration_s
    if kind == "watch":
        # A client in a child process starts later than the daemon and may outlive it: the server's
        # close at the daemon's stop ends the session.
        with contextlib.suppress(websockets.ConnectionClosed):
            await _session(port, max(0.0, until - time.monotonic()), False, frames)
        return {"rounds": 1, "frames": frames[0], "failures": 0}
    for n in range(100_000):
        if time.monotonic() + hold_s > until:
            break
        try:
            await _session(port, hold_s, abrupt=n % 2 == 1, frames=frames)
            rounds += 1
        except (OSError, TimeoutError, json.JSONDecodeError, websockets.ConnectionClosed):
            failures += 1
            await asyncio.sleep(0.05)
    return {"rounds": rounds, "frames": frames[0], "failures": failures}


READER_SCRIPT = """
import asyncio, json, sys, websockets
async def main(port):
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"]) as ws:
        channels = []
        while not channels:
            channels = json.loads(await asyncio.wait_for(ws.recv(), 5.0)).get("channels", [])
        ids = [c["id"] for c in channels if c["topic"] == "/force/estimate"]
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": ids[0]}]}))
        try:
            async for _ in ws:
                pass
        except websockets.ConnectionClosed:
            pass
asyncio.run(main(int(sys.argv[1])))
"""
"""A client in a process of its own that subscribes to /force/estimate and reads until the server closes."""


def per_message_costs(n: int = 2000, repeats: int = 5) -> dict[str, float]:
    """Best-of-``repeats`` cost per message [us] on this thread of: ``offer_nowait`` of a topic no client
    subscribed to, ``offer_nowait`` of a subscribed one, and the drain thread's work (encode a batch + write
    it to the server process's pipe, no rate cap) with one client reading in a process of its own."""
    import numpy as np

    from teleopd.record.live import FoxgloveLive

    live = FoxgloveLive("127.0.0.1", 0, queue_size=n, drain_period_s=3600.0)  # drained by hand below
    live.start()
    message = {
        "control_n": np.array([0.1, -0.2, 3.0]),
        "detection_n": np.array([0.1, -0.2, 3.1]),
        "rate_n_s": np.array([0.01, 0.02, -0.3]),
        "rate_norm_n_s": 0.3,
        "threshold_n_s": 7.5,
    }
    best = {"idle": math.inf, "subscribed": math.inf, "drain": math.inf}
    reader: subprocess.Popen[bytes] | None = None
    try:
        for _ in range(repeats):
            t0 = time.perf_counter()
            for i in range(n):
                live.offer_nowait("/phase", float(i), message)
            best["idle"] = min(best["idle"], (time.perf_counter() - t0) / n)
        reader = subprocess.Popen([sys.executable, "-c", READER_SCRIPT, str(live.port)])
        for _ in range(200):
            live.drain()  # (reads the server process's reports)
            if live.statistics().clients == 1:
                break
            time.sleep(0.05)
        for _ in range(repeats):
            t0 = time.perf_counter()
            for i in range(n):
                live.offer_nowait("/force/estimate", float(i), message)
            best["subscribed"] = min(best["subscribed"], (time.perf_counter() - t0) / n)
            c0 = time.thread_time()  # CPU time on this thread (the server process's is its own)
            sent = live.drain(max_batch=n)
            best["drain"] = min(best["drain"], (time.thread_time() - c0) / max(1, sent))
            time.sleep(0.2)  # let the client read them
    finally:
        live.close()
        if reader is not None:
            try:
                reader.wait(10.0)
            except subprocess.TimeoutExpired:
                reader.kill()
                reader.wait()
    return {k: 1e6 * v for k, v in best.items()}


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return int(probe.getsockname()[1])


def run_client(kind: str, port: int, duration_s: float, hold_s: float, nice: int) -> dict[str, Any]:
    """The client of a case, in this process (``nice`` 0) or in a child process at that niceness (the
    ground station's client does not share the flight computer's cores; ``--client-nice`` approximates
    that on one machine). Its CPU seconds are in ``cpu_s``."""
    if nice == 0:
        cpu0 = os.times()
        clients = asyncio.run(client(kind, port, duration_s, hold_s))
        cpu1 = os.times()
        return {**clients, "cpu_s": (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)}
    spec = json.dumps({"kind": kind, "port": port, "hold_s": hold_s})
    done = subprocess.run(
        [sys.executable, __file__, "--client", spec, "--duration", str(duration_s)],
        capture_output=True,
        text=True,
        timeout=duration_s + 120,
        preexec_fn=lambda: os.nice(nice),
    )
    lines = [ln for ln in done.stdout.splitlines() if ln.startswith("CLIENT ")]
    if done.returncode != 0 or not lines:
        raise SystemExit(f"the client failed (exit {done.returncode}):\n{done.stderr[-2000:]}")
    return dict(json.loads(lines[-1][len("CLIENT ") :]))


def run_case(case: str, duration_s: float, hold_s: float, client_nice: int = 0) -> dict[str, Any]:
    enabled, kind, more = CASES[case]
    port = free_port()
    overrides = [
        f"service.foxglove.enabled={'true' if enabled else 'false'}",
        f"service.foxglove.port={port}",
        *more,
    ]
    spec = json.dumps({"overrides": overrides})
    proc = subprocess.Popen(
        [sys.executable, __file__, "--child", spec, "--duration", str(duration_s)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    clients: dict[str, Any] = {}
    try:
        if kind != "none":
            clients = run_client(kind, port, duration_s, hold_s, client_nice)
        out, err = proc.communicate(timeout=duration_s + 120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    lines = [ln for ln in out.splitlines() if ln.startswith("RESULT ")]
    if proc.returncode != 0 or not lines:
        raise SystemExit(f"{case}: the daemon failed (exit {proc.returncode}):\n{err[-3000:]}")
    return {**json.loads(lines[-1][len("RESULT ") :]), "client": clients}


def show(case: str, r: dict[str, Any]) -> None:
    parts = []
    for name, t in r["tasks"].items():
        parts.append(
            f"{name} {t['rate_hz']:.1f} Hz p50 {t['lateness_p50_s'] * 1e3:.3f} "
            f"p99 {t['lateness_p99_s'] * 1e3:.3f} max {t['lateness_max_s'] * 1e3:.2f} ms, "
            f"overruns {t['overruns']}, max gap {t['max_gap_s'] * 1e3:.2f} ms"
        )
    print(f"{case:<6} " + " | ".join(parts))
    c = r["client"]
    live = "live view off" if r["sent"] is None else f"live view sent {r['sent']} dropped {r['dropped']}"
    if r.get("live_error"):
        live += f" ERROR {r['live_error']}"
    client_text = (
        f"; client: {c['rounds']} sessions, {c['frames']} frames received, {c['failures']} failed, "
        f"its process {c['cpu_s']:.1f} s CPU"
        if c
        else ""
    )
    per_tick = 1e6 * r["cpu_s"] / max(1, r["tasks"]["haptic"]["ticks"])
    cpu = f"daemon process {r['cpu_s']:.1f} s CPU in {r['wall_s']:.1f} s ({per_tick:.0f} us per haptic tick)"
    print(f"{'':<6} {cpu}; {live}{client_text}")


def _median(values: list[float]) -> float:
    ordered = sorted(values)
    mid = len(ordered) // 2
    return ordered[mid] if len(ordered) % 2 else 0.5 * (ordered[mid - 1] + ordered[mid])


def summarize(results: dict[str, list[dict[str, Any]]], tag: str = "") -> None:
    """Per case, the median over the rounds of each task's rate, p99 lateness and overruns, and the
    ratio of the p99 to the ``off`` case's (when it ran)."""
    print("medians over the rounds (ratio of p99 to off's):")
    reference = results.get("off")
    for case, runs in results.items():
        parts = []
        for name in ("haptic", "control"):
            rate = _median([r["tasks"][name]["rate_hz"] for r in runs])
            p99 = _median([r["tasks"][name]["lateness_p99_s"] for r in runs])
            overruns = _median([float(r["tasks"][name]["overruns"]) for r in runs])
            ratio = ""
            if reference:
                p99_off = _median([r["tasks"][name]["lateness_p99_s"] for r in reference])
                ratio = f" (x{p99 / p99_off:.2f})" if p99_off > 0 else ""
            parts.append(f"{name} {rate:.1f} Hz p99 {p99 * 1e3:.3f} ms{ratio} overruns {overruns:.0f}")
        cpu = _median([r["cpu_s"] / r["wall_s"] for r in runs])
        per_tick = _median([1e6 * r["cpu_s"] / max(1, r["tasks"]["haptic"]["ticks"]) for r in runs])
        parts.append(f"daemon CPU {100 * cpu:.0f} % of a core, {per_tick:.0f} us per haptic tick")
        sent = [r["sent"] for r in runs if r["sent"] is not None]
        dropped = [r["dropped"] for r in runs if r["dropped"] is not None]
        live = f"; sent {_median(sent):.0f} dropped {_median(dropped):.0f}" if sent else ""
        print(f"  {case:<6} " + " | ".join(parts) + live)
        rate = round(_median([r["tasks"]["haptic"]["rate_hz"] for r in runs]), 1)
        figure(f"live view {case}{tag}: haptic rate (median of {len(runs)})", rate, "Hz")
        if reference and case != "off":
            p99 = _median([r["tasks"]["haptic"]["lateness_p99_s"] for r in runs])
            p99_off = _median([r["tasks"]["haptic"]["lateness_p99_s"] for r in reference])
            if p99_off > 0:
                ratio = round(p99 / p99_off, 2)
                goal = "<= x1.1" if case in ("idle", "churn") else ""
                figure(
                    f"live view {case}{tag}: haptic lateness p99 / off's",
                    ratio,
                    "x",
                    goal,
                    ratio <= 1.1 if goal else None,
                )
        if dropped:
            figure(f"live view {case}{tag}: messages dropped by teleopd", int(_median(dropped)), "")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=20.0, help="seconds each case runs the daemon")
    parser.add_argument("--hold", type=float, default=0.3, help="seconds a churn session stays subscribed")
    parser.add_argument("--cases", default=",".join(CASES), help="comma-separated: " + ", ".join(CASES))
    parser.add_argument(
        "--repeat", type=int, default=2, help="rounds of all the cases, interleaved (medians at the end)"
    )
    parser.add_argument("--skip-micro", action="store_true", help="leave out the per-message costs")
    parser.add_argument(
        "--client-nice",
        type=int,
        default=0,
        help="run the client in a child process at this niceness (0: in this process, as before)",
    )
    parser.add_argument("--child", help=argparse.SUPPRESS)
    parser.add_argument("--client", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print("RESULT " + json.dumps(child(json.loads(args.child), args.duration)))
        return
    if args.client is not None:
        c = json.loads(args.client)
        cpu0 = os.times()
        result = asyncio.run(client(c["kind"], c["port"], args.duration, c["hold_s"]))
        cpu1 = os.times()
        result["cpu_s"] = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
        print("CLIENT " + json.dumps(result))
        return
    if not 0 <= args.client_nice <= 19:
        parser.error(f"--client-nice: found {args.client_nice}, expected 0..19")
    cases = [c for c in args.cases.split(",") if c]
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        parser.error(f"--cases: unknown {', '.join(unknown)}; expected some of {', '.join(CASES)}")
    load = os.getloadavg()
    print(
        f"machine: {os.cpu_count()} cores, shared with other jobs (load average {load[0]:.2f} {load[1]:.2f} "
        f"{load[2]:.2f} at the start): the figures are indicative; compare the cases within this run"
    )
    print(speed_line("before"))
    if not args.skip_micro:
        costs = per_message_costs()
        print(
            f"per message (best of 5 x 2000, /force/estimate): offer_nowait {costs['idle']:.2f} us with no "
            f"subscriber, {costs['subscribed']:.2f} us subscribed (the loop's cost); the drain thread's "
            f"batch encode + pipe write {costs['drain']:.1f} us CPU (off the loop)"
        )
        figure(
            "live view: offer per message, subscribed (the loop's cost)", round(costs["subscribed"], 2), "us"
        )
    print(f"each case: teleopd run on the real clock (embedded sim world) for {args.duration:.0f} s")
    results: dict[str, list[dict[str, Any]]] = {c: [] for c in cases}
    for n in range(max(1, args.repeat)):
        print(f"round {n + 1}")
        for case in cases:
            results[case].append(run_case(case, args.duration, args.hold, args.client_nice))
            show(case, results[case][-1])
    print(speed_line("after"))
    summarize(results, f" (client at nice {args.client_nice})" if args.client_nice else "")


if __name__ == "__main__":
    main()
