"""Measure the NatNet client's costs and print them (no assertion: the machine may be shared).

1. Parse time per frame, real-shaped (each body with 4 labeled markers and its marker set, as Motive
   streams them), 1 and 20 rigid bodies, NatNet 3.1 and 4.1: the client's fast path
   ``parse_frame_bodies`` and the complete ``parse_frame``. Goal (issue 6): <= 20 us per 1-body frame.
2. The whole receive callback per datagram (header check, parse, clock map, axes, mailbox).
3. Datagram-to-mailbox latency on loopback: from ``sendto`` on a fake server socket to ``wait_pose()``
   returning in the same event loop (kernel + event loop wake-up + callback + task switch).

Run: ``.venv/bin/python bench/natnet_parse.py``
"""

from __future__ import annotations

import argparse
import asyncio
import functools
import statistics
import time
from collections.abc import Callable
from typing import Any

from _host import figure, speed_line

from drivers.emulators.natnet_scene import Scene
from drivers.natnet import build
from drivers.natnet.client import NatNetMocap
from drivers.natnet.factory import parse_settings
from drivers.natnet.frame_parse import parse_frame, parse_frame_bodies
from drivers.natnet.parse import parse_packet
from drivers.natnet.records import NAT_CONNECT, NAT_FRAMEOFDATA, NAT_SERVERINFO, ServerInfo
from teleopd.clock import MonotonicClock

REPEATS = 7
"""Timing runs per figure; the median run is reported (the least disturbed by other load is the min)."""
CALLS = 5000
"""Calls per timing run."""
LATENCY_SAMPLES = 500
"""Frames sent for the latency figure, one every LATENCY_PERIOD_S."""
LATENCY_PERIOD_S = 0.002


def frame_payload(bodies: int, version: tuple[int, int], number: int = 4321) -> bytes:
    scene = Scene(body_id=1, extra_bodies=bodies - 1, up_axis="y")
    frame = scene.frame(
        number,
        (0.4, -0.2, 1.1),
        (0.9238795, 0.0, 0.0, 0.3826834),
        True,
        12.5,
        (
            10_000_000_000 + number * 83_333,
            10_000_020_000 + number * 83_333,
            10_000_080_000 + number * 83_333,
        ),
        (0, 0) if version[0] >= 4 else None,
    )
    return build.build_frame(frame, version)


def per_call_us(fn: Callable[[], Any]) -> tuple[float, float]:
    runs = []
    for _ in range(REPEATS):
        t0 = time.perf_counter()
        for _ in range(CALLS):
            fn()
        runs.append((time.perf_counter() - t0) / CALLS * 1e6)
    return statistics.median(runs), min(runs)


def parse_figures() -> None:
    print("parse time per frame [us]  (median of runs / best run)")
    for version in ((3, 1), (4, 1)):
        for bodies in (1, 20):
            payload = frame_payload(bodies, version)
            fast = per_call_us(functools.partial(parse_frame_bodies, payload, version))
            full = per_call_us(functools.partial(parse_frame, payload, version))
            print(
                f"  NatNet {version[0]}.{version[1]}, {bodies:2d} bodies, {len(payload):5d} bytes: "
                f"parse_frame_bodies {fast[0]:6.1f} / {fast[1]:6.1f}   "
                f"parse_frame {full[0]:6.1f} / {full[1]:6.1f}"
            )
            if bodies == 1:
                us = round(fast[0], 1)
                figure(
                    f"NatNet {version[0]}.{version[1]} client parse per 1-body frame (median)",
                    us,
                    "us",
                    "<= 20 us",
                    us <= 20,
                )


def settings(port: int) -> Any:
    return parse_settings(
        "mocap",
        {"server_address": "127.0.0.1", "local_address": "127.0.0.1", "connection": "unicast",
         "command_port": port, "echo_interval_s": 0.0, "max_latency_s": 1.0},
        "devices.mocap",
    )  # fmt: skip


def callback_figure() -> None:
    # The receive path without sockets: the link's datagram handler fed pre-built datagrams.
    mocap = NatNetMocap(settings(1510), MonotonicClock())
    mocap.link._adopt(ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, False, "0.0.0.0"))
    datagrams = [
        build.build_packet(NAT_FRAMEOFDATA, frame_payload(1, (4, 1), n))
        for n in range(1, CALLS * REPEATS + 2)
    ]
    source = ("127.0.0.1", 1511)
    it = iter(datagrams)

    def one() -> None:
        mocap.link._on_datagram(next(it), source)
        mocap.latest_pose_nowait()

    median, best = per_call_us(one)
    print(
        "receive callback per 1-body 4.1 datagram (parse + clock map + axes + mailbox): "
        f"{median:.1f} / {best:.1f} us"
    )


class FakeMotive(asyncio.DatagramProtocol):
    def __init__(self) -> None:
        self.client: tuple[str, int] | None = None
        self.transport: Any = None

    def datagram_received(self, data: bytes, addr: Any) -> None:
        message_id, _ = parse_packet(data)
        if message_id == NAT_CONNECT:
            self.client = addr
            info = ServerInfo("Motive", (3, 1, 0, 0), (4, 1, 0, 0), 10_000_000, 1511, False, "0.0.0.0")
            self.transport.sendto(build.build_packet(NAT_SERVERINFO, build.build_server_info(info)), addr)


async def latency_figure() -> None:
    loop = asyncio.get_running_loop()
    fake = FakeMotive()
    fake.transport, _ = await loop.create_datagram_endpoint(lambda: fake, local_addr=("127.0.0.1", 0))
    port = fake.transport.get_extra_info("sockname")[1]
    clock = MonotonicClock()
    mocap = NatNetMocap(settings(port), clock)
    await mocap.open()
    datagrams = [
        build.build_packet(NAT_FRAMEOFDATA, frame_payload(1, (4, 1), n))
        for n in range(1, LATENCY_SAMPLES + 1)
    ]
    to_mailbox: list[float] = []
    to_task: list[float] = []
    try:
        for datagram in datagrams:
            await asyncio.sleep(LATENCY_PERIOD_S)
            t_send = clock.now()
            fake.transport.sendto(datagram, fake.client)
            pose = await asyncio.wait_for(mocap.wait_pose(), 1.0)
            t_task = clock.now()
            to_mailbox.append(pose.arrival_s - t_send)
            to_task.append(t_task - t_send)
    finally:
        await mocap.close()
        fake.transport.close()

    def q(values: list[float], p: float) -> float:
        return sorted(values)[min(len(values) - 1, int(p * len(values)))] * 1e6

    print(
        f"datagram-to-mailbox latency on loopback ({LATENCY_SAMPLES} frames): sendto -> receive callback "
        f"median {q(to_mailbox, 0.5):.0f} us, p99 {q(to_mailbox, 0.99):.0f} us; "
        f"sendto -> wait_pose() returns median {q(to_task, 0.5):.0f} us, p99 {q(to_task, 0.99):.0f} us"
    )
    figure("NatNet datagram -> wait_pose() on loopback p99", round(q(to_task, 0.99)), "us")


def main() -> None:
    global CALLS, LATENCY_SAMPLES
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=CALLS, help="calls per timing run")
    ap.add_argument(
        "--latency-samples", type=int, default=LATENCY_SAMPLES, help="frames for the latency figure"
    )
    args = ap.parse_args()
    CALLS, LATENCY_SAMPLES = args.calls, args.latency_samples
    parse_figures()
    callback_figure()
    asyncio.run(latency_figure())


if __name__ == "__main__":
    print(speed_line("before"))
    main()
    print(speed_line("after"))
