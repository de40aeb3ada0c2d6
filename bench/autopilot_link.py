"""Benchmark: mocap sample arriving -> matching setpoint leaving the socket, and the setpoint rate achieved.

The model of the daemon's path (issue 5, item 7): a mocap source sends one UDP datagram per sample at
``--mocap-hz`` (120 Hz, OptiTrack's usual rate) to an asyncio endpoint that stamps its arrival into a
latest-value mailbox (what the NatNet driver does); the control task runs on teleopd's scheduler
(absolute deadlines, overruns skipped) at 250 or 500 Hz and, each tick, takes the newest sample, runs
the real ``ControlCore.step`` (the paper's laws, observers, detector, phase machine, safety filter) and
hands the setpoint to the MAVLink driver, which sends SET_ATTITUDE_TARGET over UDP loopback to the
PX4-like emulator. The daemon's side is one process and event loop, like ``teleopd run``; the PX4
emulator and the mocap source run in a child process of their own (``--peers process``, the default: on
the vehicle they are other machines) or in the benchmark's own loop (``--peers in-process``, the layout
of the figures quoted before 2026-12-17, which charges the emulator's work to teleopd's loop).

Printed per control rate (no assertion; benchmarks measure and print):

* ``arrival -> on wire``: from a sample's arrival to the moment ``sendto`` of the first setpoint computed
  from it returned (the packet has left teleopd for the kernel). With fixed-rate ticks this includes
  waiting for the next tick, uniform over one period for an unsynchronised mocap, so it is bounded
  below by the control period, not by the code.
* ``tick -> on wire``: from the tick's wake-up to ``sendto`` returning (inputs, laws, encoding, send):
  the part the code controls.
* the setpoint rate counted by the emulator over the run, and its error against the configured rate.

Each control rate runs three cases: ``sync none`` with 120 Hz mocap (the default config: free-running
ticks), ``sync mocap`` with mocap at the control rate (rates.control_sync: mocap, the control task's
deadlines phase-locked to the poses' arrivals, teleopd.scheduler) and ``sync mocap`` with 120 Hz mocap
(incommensurate: no lock, the rate must stay put). The loop is teleopd's real-clock loop
(``realtime_event_loop``).

Run: ``.venv/bin/python bench/autopilot_link.py [--duration-s 5] [--rates 250 500] [--peers process]``.
The machine may be shared: say so when quoting figures.
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import json
import socket
import statistics
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from _host import figure, speed_line

from drivers.emulators.px4 import Px4Emulator
from drivers.mavlink.autopilot import MavlinkAutopilot
from drivers.mavlink.settings import parse_mavlink_settings
from teleopd.clock import MonotonicClock, realtime_event_loop
from teleopd.config import load_raw
from teleopd.core import ControlCore, ControlInputs
from teleopd.messages import AttitudeSetpoint
from teleopd.scheduler import Scheduler
from teleopd.wiring import build_params

MOCAP_PACKET = struct.Struct("<Iddd")
"""The bench's mocap datagram: sequence number and a position [m] (the wire format does not matter)."""
WARM_UP_S = 0.5
"""Samples from the first half second are not counted (sockets, caches, the emulator's first ticks)."""


@dataclass
class _Sample:
    seq: int
    arrival_s: float
    position_m: np.ndarray


class _MocapEndpoint(asyncio.DatagramProtocol):
    def __init__(self, clock: MonotonicClock) -> None:
        self.clock = clock
        self.latest: _Sample | None = None
        self.on_arrival: Callable[[], None] | None = None
        """Called after each sample (the daemon's mocap task tells its scheduler: a control tick may
        wait for the pose, rates.control_sync_wait_s)."""

    def datagram_received(self, data: bytes, addr: Any) -> None:
        arrival = self.clock.now()
        seq, x, y, z = MOCAP_PACKET.unpack(data)
        self.latest = _Sample(seq, arrival, np.array([x, y, z]))
        if self.on_arrival is not None:
            self.on_arrival()


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _q(xs: list[float], p: int) -> float:
    return statistics.quantiles(xs, n=100)[p - 1] if len(xs) >= 2 else float("nan")


PEERS_SCRIPT = """
import asyncio, json, sys
sys.path.insert(0, sys.argv[1])
from autopilot_link import _Peers
from teleopd.clock import MonotonicClock, realtime_event_loop

async def main(target_port, mocap_port, mocap_hz):
    peers = _Peers("in-process", MonotonicClock(), target_port, mocap_port, mocap_hz)
    await peers.start()
    print(json.dumps({"ready": True}), flush=True)
    reader = asyncio.StreamReader()
    loop = asyncio.get_running_loop()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader), sys.stdin)
    while (await reader.readline()).strip() == b"mark":
        t, n = await peers.mark()
        print(json.dumps({"t": t, "n": n}), flush=True)
    await peers.stop()

with asyncio.Runner(loop_factory=realtime_event_loop) as runner:
    runner.run(main(int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])))
"""
"""``--peers process``: :class:`_Peers` ``in-process`` run in a child process of its own (as the Pixhawk
and the mocap PC are other machines); on ``mark`` it prints its clock and setpoint count."""


class _Peers:
    """The PX4 emulator and the mocap source: in this process and loop (``in-process``) or in a child
    process (``process``). :meth:`mark` gives (time [s], setpoints the emulator has received)."""

    def __init__(self, where: str, clock: MonotonicClock, target_port: int, mocap_port: int, mocap_hz: float):
        self.where = where
        self._clock = clock
        self._args = (target_port, mocap_port, mocap_hz)
        self._emu: Px4Emulator | None = None
        self._proc: asyncio.subprocess.Process | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._tx: asyncio.DatagramTransport | None = None

    async def start(self) -> None:
        target_port, mocap_port, mocap_hz = self._args
        if self.where == "process":
            self._proc = await asyncio.create_subprocess_exec(
                sys.executable,
                "-c",
                PEERS_SCRIPT,
                str(Path(__file__).resolve().parent),
                *map(str, self._args),
                stdin=asyncio.subprocess.PIPE,
                stdout=asyncio.subprocess.PIPE,
            )
            await self._message("ready")
            return
        self._emu = Px4Emulator(
            self._clock,
            None,
            target=("127.0.0.1", target_port),
            start_armed=True,
            start_position_m=(0.0, 0.0, 1.0),
        )
        await self._emu.start()
        loop = asyncio.get_running_loop()
        self._tx, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, remote_addr=("127.0.0.1", mocap_port)
        )
        self._tasks.append(asyncio.create_task(self._mocap_source(mocap_hz)))

    async def _mocap_source(self, mocap_hz: float) -> None:
        assert self._tx is not None
        seq = 0
        t = self._clock.now()
        while True:
            self._tx.sendto(MOCAP_PACKET.pack(seq, 0.0, 0.0, 1.0))
            seq += 1
            t += 1.0 / mocap_hz
            await self._clock.sleep_until(t)

    async def _message(self, key: str) -> dict[str, Any]:
        assert self._proc is not None and self._proc.stdout is not None
        while line := await self._proc.stdout.readline():
            if line.startswith(b"{") and key in (msg := json.loads(line)):
                return dict(msg)
        raise RuntimeError(f"the peers' process ended before reporting {key!r}")

    async def mark(self) -> tuple[float, int]:
        if self._proc is None:
            assert self._emu is not None
            return self._clock.now(), self._emu.setpoints_received
        assert self._proc.stdin is not None
        self._proc.stdin.write(b"mark\n")
        msg = await self._message("n")
        return float(msg["t"]), int(msg["n"])

    async def stop(self) -> None:
        for task in self._tasks:
            task.cancel()
        if self._tx is not None:
            self._tx.close()
        if self._emu is not None:
            await self._emu.stop()
        if self._proc is not None:
            assert self._proc.stdin is not None
            self._proc.stdin.write(b"stop\n")
            self._proc.stdin.close()
            try:
                await asyncio.wait_for(self._proc.wait(), 10.0)
            except TimeoutError:
                self._proc.kill()


async def measure(
    control_hz: int,
    duration_s: float,
    mocap_hz: float,
    sync: str,
    peers_where: str,
    sync_wait_s: float | None = None,
) -> dict[str, float]:
    clock = MonotonicClock()
    params = build_params(load_raw())
    wait_s = params.control_sync_wait_s if sync_wait_s is None else sync_wait_s
    port = _free_udp_port()
    loop = asyncio.get_running_loop()
    mocap = _MocapEndpoint(clock)
    rx, _ = await loop.create_datagram_endpoint(lambda: mocap, local_addr=("127.0.0.1", 0))
    peers = _Peers(peers_where, clock, port, rx.get_extra_info("sockname")[1], mocap_hz)
    settings = parse_mavlink_settings({"url": f"udpin:127.0.0.1:{port}"}, "bench")
    ap = MavlinkAutopilot("autopilot", settings, clock)
    await peers.start()
    await ap.open()

    dt = 1.0 / control_hz
    core = ControlCore(params.control, np.array([0.0, 0.0, 1.0]), np.zeros(3), 0.0, dt)
    to_wire_s: list[float] = []
    tick_s: list[float] = []
    last_seq = -1
    t_start = clock.now()

    async def control_tick(deadline_s: float) -> None:
        nonlocal last_seq
        t_wake = clock.now()
        sample = mocap.latest
        att = ap.latest_attitude()
        if sample is None or att is None:
            return
        out = core.step(
            ControlInputs(
                t_s=t_wake,
                p_m=sample.position_m,
                v_m_s=np.zeros(3),
                state_valid=True,
                euler_rad=att.euler_rad,
                attitude_valid=True,
                p_h_m=np.zeros(3),
                haptic_gripper_rad=0.0,
                haptic_valid=True,
                yaw_cmd_rad=0.0,
            ),
            dt,
        )
        await ap.send_setpoint(
            AttitudeSetpoint(t_wake, out.body_rate_d_rad_s, out.thrust_n, out.thrust_normalized)
        )
        t_sent = clock.now()
        if t_wake - t_start < WARM_UP_S:
            return
        tick_s.append(t_sent - t_wake)
        if sample.seq != last_seq:
            last_seq = sample.seq
            to_wire_s.append(t_sent - sample.arrival_s)

    def phase_ref() -> float | None:
        sample = mocap.latest
        return None if sample is None else sample.arrival_s + params.control_sync_delay_s

    scheduler = Scheduler(clock, control_hz)
    scheduler.add(
        "control",
        control_hz,
        control_tick,
        priority=1,
        phase_ref=phase_ref if sync == "mocap" else None,
        max_slew=params.control_sync_slew,
        ref_wait_s=wait_s,
    )
    if sync == "mocap":
        mocap.on_arrival = functools.partial(scheduler.reference_arrived, "control")
    try:
        async with asyncio.TaskGroup() as tg:
            tasks = scheduler.start(tg)
            await clock.sleep_until(t_start + WARM_UP_S)
            t0, n0 = await peers.mark()
            await clock.sleep_until(clock.now() + duration_s)
            t1, n1 = await peers.mark()
            for task in tasks:
                task.cancel()
    finally:
        rx.close()
        await ap.close()
        await peers.stop()
    if len(to_wire_s) < 2 or len(tick_s) < 2:
        raise SystemExit(
            f"control {control_hz} Hz, sync {sync}: {len(to_wire_s)} sample(s) reached the wire and "
            f"{len(tick_s)} tick(s) were timed in {duration_s} s: nothing to take percentiles of; run longer "
            "(--duration-s) or check that the peers started (their output above)"
        )
    rate = (n1 - n0) / (t1 - t0)
    stats = next(s for s in scheduler.statistics() if s.name == "control")
    return {
        "control_hz": control_hz,
        "arrival_p50_ms": 1e3 * statistics.median(to_wire_s),
        "arrival_p99_ms": 1e3 * _q(to_wire_s, 99),
        "tick_p50_ms": 1e3 * statistics.median(tick_s),
        "tick_p99_ms": 1e3 * _q(tick_s, 99),
        "rate_hz": rate,
        "rate_error_pct": 100.0 * (rate - control_hz) / control_hz,
        "overruns": stats.overruns,
        "lateness_p99_ms": 1e3 * stats.lateness_p99_s,
        "samples": len(to_wire_s),
        "ref_waits": stats.ref_waits,
        "ref_wait_timeouts": stats.ref_wait_timeouts,
    }


async def micro(n: int) -> dict[str, float]:
    """Per-call CPU cost of the driver's two hot paths, with nobody slow on the other end: one
    ``send_setpoint`` (checks, FLU -> FRD, encode, sendto) and one received ATTITUDE (parse, convert,
    publish). Medians and p99 in microseconds."""
    from pymavlink.dialects.v20 import common as mavlink

    clock = MonotonicClock()
    loop = asyncio.get_running_loop()
    sink, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0))
    port = sink.get_extra_info("sockname")[1]
    ap = MavlinkAutopilot(
        "autopilot", parse_mavlink_settings({"url": f"udpout:127.0.0.1:{port}"}, "bench"), clock
    )
    await ap.open()  # nobody answers: waits heartbeat_timeout_s, then streams to the fixed peer
    px4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    ap._target = (1, 1)  # bench only: accept the synthetic ATTITUDE below as the autopilot's
    packet = px4.attitude_encode(1, 0.1, 0.2, 0.3, 0.01, 0.02, 0.03).pack(px4)
    sp = AttitudeSetpoint(0.0, np.array([0.1, 0.2, 0.3]), 24.5, 0.5)
    send_us: list[float] = []
    recv_us: list[float] = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        await ap.send_setpoint(sp)
        t1 = time.perf_counter_ns()
        ap.link.feed_datagram(packet, None)
        t2 = time.perf_counter_ns()
        send_us.append((t1 - t0) / 1e3)
        recv_us.append((t2 - t1) / 1e3)
        if len(send_us) % 256 == 0:
            await asyncio.sleep(0)  # let the transport drain
    await ap.close()
    sink.close()
    return {
        "send_p50_us": statistics.median(send_us),
        "send_p99_us": _q(send_us, 99),
        "recv_p50_us": statistics.median(recv_us),
        "recv_p99_us": _q(recv_us, 99),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration-s", type=float, default=5.0, help="measured seconds per rate")
    ap.add_argument("--rates", type=int, nargs="+", default=[250, 500], help="control rates [Hz]")
    ap.add_argument("--mocap-hz", type=float, default=120.0)
    ap.add_argument("--micro-n", type=int, default=5000, help="calls timed per hot path (0: skip)")
    ap.add_argument(
        "--loop-wait",
        choices=["sleep", "spin"],
        default="sleep",
        help="the event loop's wait (config rates.loop_wait): sleep in select() or busy-wait",
    )
    ap.add_argument(
        "--peers",
        choices=["process", "in-process"],
        default="process",
        help="the PX4 emulator and the mocap source in a child process (default: as on the vehicle, where "
        "they are other machines) or in the benchmark's own loop",
    )
    ap.add_argument(
        "--sync-wait-s",
        type=float,
        default=None,
        help="with sync mocap: rates.control_sync_wait_s (default: config's; 0: ticks never wait for a pose)",
    )
    args = ap.parse_args()
    if args.micro_n > 0:
        m = asyncio.run(micro(args.micro_n))
        print(
            f"driver hot paths: send_setpoint p50 {m['send_p50_us']:.1f} us, p99 {m['send_p99_us']:.1f} us; "
            f"one ATTITUDE received p50 {m['recv_p50_us']:.1f} us, p99 {m['recv_p99_us']:.1f} us"
        )
    for rate in args.rates:
        for sync, mocap_hz in (("none", args.mocap_hz), ("mocap", float(rate)), ("mocap", args.mocap_hz)):
            with asyncio.Runner(loop_factory=lambda: realtime_event_loop(args.loop_wait)) as runner:
                r = runner.run(measure(rate, args.duration_s, mocap_hz, sync, args.peers, args.sync_wait_s))
            print(
                f"[peers {args.peers}, loop {args.loop_wait}] "
                f"control {r['control_hz']:4.0f} Hz, sync {sync:5s}, "
                f"mocap {mocap_hz:5.0f} Hz: "
                "arrival -> wire "
                f"p50 {r['arrival_p50_ms']:.3f} ms, p99 {r['arrival_p99_ms']:.3f} ms (n={r['samples']:.0f}); "
                f"tick -> wire p50 {r['tick_p50_ms']:.3f} ms, p99 {r['tick_p99_ms']:.3f} ms; "
                f"setpoint rate {r['rate_hz']:.1f} Hz ({r['rate_error_pct']:+.2f} %), overruns "
                f"{r['overruns']:.0f}, tick lateness p99 {r['lateness_p99_ms']:.3f} ms"
                + (
                    f"; waited for a late pose {r['ref_waits']:.0f} times ({r['ref_wait_timeouts']:.0f} "
                    "timed out)"
                    if sync == "mocap"
                    else ""
                )
            )
            err = abs(r["rate_error_pct"])
            figure(
                f"setpoint rate error at {rate} Hz (sync {sync}, mocap {mocap_hz:g} Hz)",
                round(err, 3),
                "%",
                "<= 1 %",
                err <= 1.0,
            )
            if sync == "mocap" and mocap_hz == float(rate):
                p99 = round(r["arrival_p99_ms"], 3)
                figure(
                    f"mocap arrival -> setpoint on the wire p99 at {rate} Hz (phase-locked)",
                    p99,
                    "ms",
                    "<= 1 ms",
                    p99 <= 1.0,
                )


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
