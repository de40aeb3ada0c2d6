"""The control socket under a connect/close flood and under idle connections (issue 13 item 5).

Starts ``teleopd run --duration D`` on the embedded simulated world (real clock) with its control
socket in a temporary directory, then, from other processes:

1. a quiet phase: the haptic and control tasks' rates (``status`` ``tasks``) and setpoints a second;
2. a flood: one unpaced process connecting and closing as fast as it can (bounded: at most
   ``--flood-max`` connections or ``--flood-s`` seconds), while this process samples ``status`` once a
   second; printed: the flood's connection rate, the lowest and mean haptic rate, setpoints a second,
   the daemon's refusal counters and how many ``control_socket_refused`` log lines it wrote;
3. idle connections: ``--idle`` processes (forked) each holding one connection open without a request,
   then ``teleopd ctl hold`` and ``teleopd stop`` (the CLI, as the operator types them) each timed
   wall-clock (with the interpreter's start-up), and the same requests' round trip in-process.

Prints figures only (no pass/fail): the goals are haptic >= 495 Hz, setpoints >= 248/s during the
flood, and hold / stop answered within 1 s with the idle connections open. Usage::

    python bench/socket_flood.py [--duration 40] [--flood-s 10] [--flood-max 200000] [--idle 40]
"""

from __future__ import annotations

import argparse
import contextlib
import multiprocessing
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _host import figure, speed_line

from teleopd.errors import TeleopdError
from teleopd.service.client import request


def flood(path: str, seconds: float, max_count: int, out: Any, nice: int = 0) -> None:
    """Connect and close at once, unpaced, until ``seconds`` or ``max_count``; puts (count, errors, s).
    ``nice``: the flooder's niceness increment (as an unprivileged local user's process would be below
    a daemon given a CPU priority)."""
    os.nice(nice)
    count = errors = 0
    t0 = time.perf_counter()
    deadline = t0 + seconds
    while count < max_count and time.perf_counter() < deadline:
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            s.connect(path)
        except OSError:
            errors += 1
        finally:
            s.close()
        count += 1
    out.put((count, errors, time.perf_counter() - t0))


def dummy_listener(path: str, rate_per_s: float, seconds: float) -> None:
    """A listener in its own process accepting and closing at ``rate_per_s``: the control phase (the
    same flood's cost to the machine, none to the daemon)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as listener:
        listener.bind(path)
        listener.listen(64)
        listener.settimeout(0.5)
        end = time.monotonic() + seconds + 5.0
        period_s = 1.0 / rate_per_s
        next_s = time.monotonic()
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                conn, _ = listener.accept()
                conn.close()
            next_s += period_s
            time.sleep(max(0.0, next_s - time.monotonic()))


def sample(path: Path) -> dict[str, Any] | None:
    try:
        reply = request(path, "status", timeout_s=2.0)
    except TeleopdError:
        return None
    return reply if reply.get("ok") else None


def rates(before: dict[str, Any], after: dict[str, Any]) -> tuple[float, float]:
    """(haptic rate [Hz] from the daemon's window, setpoints a second between the two samples)."""
    dt = after["uptime_s"] - before["uptime_s"]
    sp = (after["setpoints_sent"] - before["setpoints_sent"]) / dt if dt > 0 else float("nan")
    return after["tasks"]["haptic"]["rate_hz"], sp


def watch(path: Path, seconds: float) -> list[tuple[float, float, float]]:
    """Samples once a second: (haptic Hz, control Hz, setpoints/s over the last second); prints the
    haptic task's missed deadlines (overruns) and worst p99 lateness over the phase."""
    out = []
    first = prev = sample(path)
    worst_p99_s = 0.0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        time.sleep(1.0)
        cur = sample(path)
        if prev is not None and cur is not None:
            haptic, sp = rates(prev, cur)
            out.append((haptic, cur["tasks"]["control"]["rate_hz"], sp))
            worst_p99_s = max(worst_p99_s, cur["tasks"]["haptic"]["lateness_p99_s"])
        prev = cur if cur is not None else prev
    if first is not None and prev is not None:
        missed = prev["tasks"]["haptic"]["overruns"] - first["tasks"]["haptic"]["overruns"]
        print(f"  haptic: {missed} deadlines missed, worst p99 lateness {1e3 * worst_p99_s:.2f} ms")
    return out


def cpu_s(pid: int) -> float:
    """The process's user + system CPU time so far [s] (/proc/<pid>/stat, proc(5))."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def summary(label: str, samples: list[tuple[float, float, float]], goals: bool = False) -> None:
    """Print the phase's rates; ``goals``: also as figures against the flood goals (haptic mean >= 495 Hz,
    setpoints mean >= 248/s)."""
    if not samples:
        print(f"{label}: no status sample answered")
        if goals:
            figure(
                "haptic rate during the socket flood (mean)", None, "no status sample answered", ">= 495 Hz"
            )
        return
    h = [s[0] for s in samples]
    c = [s[1] for s in samples]
    sp = [s[2] for s in samples]
    print(
        f"{label}: {len(samples)} samples; haptic min {min(h):.1f} mean {sum(h) / len(h):.1f} Hz; "
        f"control min {min(c):.1f} Hz; setpoints min {min(sp):.1f} mean {sum(sp) / len(sp):.1f} /s"
    )
    if goals:
        h_mean = round(sum(h) / len(h), 1)
        sp_mean = round(sum(sp) / len(sp), 1)
        figure("haptic rate during the socket flood (mean)", h_mean, "Hz", ">= 495 Hz", h_mean >= 495)
        figure("setpoints during the socket flood (mean)", sp_mean, "/s", ">= 248/s", sp_mean >= 248)


def hold_idle(path: str, ready: Any, release: Any) -> None:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        s.connect(path)
        ready.release()
        release.wait(60.0)
    except OSError:
        ready.release()
    finally:
        s.close()


def timed_cli(argv: list[str], env: dict[str, str]) -> tuple[float, int, str]:
    t0 = time.perf_counter()
    done = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=30)
    return time.perf_counter() - t0, done.returncode, (done.stdout + done.stderr).strip().splitlines()[-1:]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=40.0, help="the daemon's --duration [s]")
    ap.add_argument("--quiet-s", type=float, default=4.0)
    ap.add_argument("--flood-s", type=float, default=10.0)
    ap.add_argument("--flood-max", type=int, default=200_000)
    ap.add_argument("--idle", type=int, default=40)
    ap.add_argument("--flood-nice", type=int, default=0, help="niceness increment of the flooder")
    args = ap.parse_args()

    print(speed_line("before"))
    tmp = Path(tempfile.mkdtemp(prefix="tflood", dir="/tmp"))
    sock = tmp / "control.sock"
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parent.parent)}
    common = ["--set", f"service.control_socket={sock}"]
    log_path = tmp / "daemon.log"
    with open(log_path, "w") as log:
        daemon = subprocess.Popen(
            [sys.executable, "-m", "teleopd", "run", "--duration", str(args.duration), "--out",
             str(tmp / "run.mcap"), *common],
            env=env, stdout=log, stderr=subprocess.STDOUT,
        )  # fmt: skip
    try:
        deadline = time.monotonic() + 30.0
        while sample(sock) is None:
            if time.monotonic() > deadline or daemon.poll() is not None:
                print("the daemon did not come up; log:", log_path.read_text()[-2000:])
                return 1
            time.sleep(0.2)
        time.sleep(2.0)  # let the statistics windows fill
        c0, t0 = cpu_s(daemon.pid), time.monotonic()
        summary("quiet", watch(sock, args.quiet_s))
        print(f"  daemon CPU {100 * (cpu_s(daemon.pid) - c0) / (time.monotonic() - t0):.0f} % of a core")

        # control: the same flood against a listener in another process, paced as the daemon paces it
        dummy = tmp / "dummy.sock"
        listener = multiprocessing.Process(
            target=dummy_listener, args=(str(dummy), 1000.0, args.flood_s), daemon=True
        )
        listener.start()
        while not dummy.exists():
            time.sleep(0.01)
        results: Any = multiprocessing.Queue()
        flooder = multiprocessing.Process(
            target=flood,
            args=(str(dummy), args.flood_s, args.flood_max, results, args.flood_nice),
            daemon=True,
        )
        flooder.start()
        samples = watch(sock, args.flood_s)
        flooder.join(args.flood_s + 10.0)
        count, errors, took_s = results.get(timeout=5.0)
        listener.terminate()
        print(f"control flood at another process's socket: {count / took_s:.0f}/s")
        summary("  during the control flood", samples)

        flooder = multiprocessing.Process(
            target=flood,
            args=(str(sock), args.flood_s, args.flood_max, results, args.flood_nice),
            daemon=True,
        )
        c0, t0 = cpu_s(daemon.pid), time.monotonic()
        flooder.start()
        samples = watch(sock, args.flood_s)
        flood_cpu = 100 * (cpu_s(daemon.pid) - c0) / (time.monotonic() - t0)
        flooder.join(args.flood_s + 10.0)
        count, errors, took_s = results.get(timeout=5.0)
        print(
            f"flood: {count} connect/close in {took_s:.1f} s = {count / took_s:.0f}/s "
            f"({errors} connect errors)"
        )
        summary("during the flood", samples, goals=True)
        figure("socket flood rate (connect/close by one unpaced client)", round(count / took_s), "/s")
        print(f"  daemon CPU {flood_cpu:.0f} % of a core")
        summary("quiet after the flood", watch(sock, args.quiet_s))

        ready = multiprocessing.Semaphore(0)
        release = multiprocessing.Event()
        holders = [
            multiprocessing.Process(target=hold_idle, args=(str(sock), ready, release), daemon=True)
            for _ in range(args.idle)
        ]
        for h in holders:
            h.start()
        for _ in holders:
            ready.acquire(timeout=10.0)
        time.sleep(0.5)
        print(f"{args.idle} idle connections (one process each):")
        for command in ("status", "hold"):
            t0 = time.perf_counter()
            try:
                reply = request(sock, command, timeout_s=10.0)
                said = "ok" if reply["ok"] else f"refused: {reply.get('error')}"
            except TeleopdError as exc:
                said = f"error: {exc}"
            print(f"  {command} in-process {1e3 * (time.perf_counter() - t0):.1f} ms: {said[:120]}")
        cli = [sys.executable, "-m", "teleopd"]
        took, rc, last = timed_cli([*cli, "ctl", "hold", *common], env)
        print(f"  teleopd ctl hold: {took:.2f} s wall (interpreter start-up included), exit {rc}: {last}")
        figure(
            f"`teleopd ctl hold` with {args.idle} idle connections",
            round(took, 2),
            "s wall",
            "<= 1 s",
            took <= 1.0 and rc == 0,
        )
        took, rc, last = timed_cli([*cli, "stop", *common], env)
        print(f"  teleopd stop: {took:.2f} s wall, exit {rc}: {last}")
        figure(
            f"`teleopd stop` with {args.idle} idle connections",
            round(took, 2),
            "s wall",
            "<= 1 s",
            took <= 1.0 and rc == 0,
        )
        release.set()
        daemon.wait(30.0)
        print(f"daemon exit {daemon.returncode}")
    finally:
        if daemon.poll() is None:
            daemon.send_signal(signal.SIGINT)
            with contextlib.suppress(subprocess.TimeoutExpired):
                daemon.wait(20.0)
            if daemon.poll() is None:
                daemon.kill()
        text = log_path.read_text()
        lines = text.splitlines()
        refused = [ln for ln in lines if "control_socket_refused" in ln]
        print(f"daemon log: {len(lines)} lines, {len(refused)} control_socket_refused lines")
        for ln in refused[:6]:
            print("  " + ln[:300])
        shutil.rmtree(tmp, ignore_errors=True)
    print(speed_line("after"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
