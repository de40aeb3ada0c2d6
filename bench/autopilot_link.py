"""Benchmark: mocap sample arriving -> matching setpoint leaving the socket, and the setpoint rate achieved.

The model of the daemon's path (issue 5, item 7): a mocap source sends one UDP datagram per sample at
``--mocap-hz`` (120 Hz, OptiTrack's usual rate) to an asyncio endpoint that stamps its arrival into a
latest-value mailbox (what the NatNet driver does); the control task runs on teleopd's scheduler
(absolute deadlines, overruns skipped) at 250 or 500 Hz and, each tick, takes the newest sample, runs
the real ``ControlCore.step`` (the paper's laws, observers, detector, phase machine, safety filter) and
hands the setpoint to the MAVLink driver, which sends SET_ATTITUDE_TARGET over UDP loopback to the
PX4-like emulator. All in one process and event loop, like ``teleopd run``.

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

Run: ``.venv/bin/python bench/autopilot_link.py [--duration-s 5] [--rates 250 500]``. The machine may be
shared: say so when quoting figures.
"""

from __future__ import annotations

import argparse
import asyncio
import socket
import statistics
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np
from _host import speed_line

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

    def datagram_received(self, data: bytes, addr: Any) -> None:
        arrival = self.clock.now()
        seq, x, y, z = MOCAP_PACKET.unpack(data)
        self.latest = _Sample(seq, arrival, np.array([x, y, z]))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _q(xs: list[float], p: int) -> float:
    return statistics.quantiles(xs, n=100)[p - 1] if len(xs) >= 2 else float("nan")


async def measure(control_hz: int, duration_s: float, mocap_hz: float, sync: str) -> dict[str, float]:
    clock = MonotonicClock()
    params = build_params(load_raw())
    port = _free_udp_port()
    emu = Px4Emulator(clock, None, target=("127.0.0.1", port))
    await emu.start()
    settings = parse_mavlink_settings({"url": f"udpin:127.0.0.1:{port}"}, "bench")
    ap = MavlinkAutopilot("autopilot", settings, clock)
    await ap.open()
    loop = asyncio.get_running_loop()
    mocap = _MocapEndpoint(clock)
    rx, _ = await loop.create_datagram_endpoint(lambda: mocap, local_addr=("127.0.0.1", 0))
    tx, _ = await loop.create_datagram_endpoint(
        asyncio.DatagramProtocol, remote_addr=rx.get_extra_info("sockname")
    )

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

    async def mocap_source() -> None:
        seq = 0
        t = clock.now()
        while True:
            tx.sendto(MOCAP_PACKET.pack(seq, 0.0, 0.0, 1.0))
            seq += 1
            t += 1.0 / mocap_hz
            await clock.sleep_until(t)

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
    )
    try:
        async with asyncio.TaskGroup() as tg:
            tasks = [tg.create_task(mocap_source()), *scheduler.start(tg)]
            await clock.sleep_until(t_start + WARM_UP_S)
            n0, t0 = emu.setpoints_received, clock.now()
            await clock.sleep_until(t0 + duration_s)
            n1, t1 = emu.setpoints_received, clock.now()
            for task in tasks:
                task.cancel()
    finally:
        tx.close()
        rx.close()
        await ap.close()
        await emu.stop()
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
    args = ap.parse_args()
    if args.micro_n > 0:
        m = asyncio.run(micro(args.micro_n))
        print(
            f"driver hot paths: send_setpoint p50 {m['send_p50_us']:.1f} us, p99 {m['send_p99_us']:.1f} us; "
            f"one ATTITUDE received p50 {m['recv_p50_us']:.1f} us, p99 {m['recv_p99_us']:.1f} us"
        )
    for rate in args.rates:
        for sync, mocap_hz in (("none", args.mocap_hz), ("mocap", float(rate)), ("mocap", args.mocap_hz)):
            with asyncio.Runner(loop_factory=realtime_event_loop) as runner:
                r = runner.run(measure(rate, args.duration_s, mocap_hz, sync))
            print(
                f"control {r['control_hz']:4.0f} Hz, sync {sync:5s}, mocap {mocap_hz:5.0f} Hz: "
                "arrival -> wire "
                f"p50 {r['arrival_p50_ms']:.3f} ms, p99 {r['arrival_p99_ms']:.3f} ms (n={r['samples']:.0f}); "
                f"tick -> wire p50 {r['tick_p50_ms']:.3f} ms, p99 {r['tick_p99_ms']:.3f} ms; "
                f"setpoint rate {r['rate_hz']:.1f} Hz ({r['rate_error_pct']:+.2f} %), overruns "
                f"{r['overruns']:.0f}, tick lateness p99 {r['lateness_p99_ms']:.3f} ms"
            )


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
