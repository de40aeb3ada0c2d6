"""The NatNet client (drivers/natnet/client.py, link.py, clock_map.py, settings.py) on loopback.

Real sockets on the real clock: against the Motive-like emulator (drivers/emulators/natnet.py), and
against a small scripted fake server where the test must choose every byte. Waits are conditions
awaited with timeouts, never sleeps; nothing asserts timing beyond generous sanity bounds.
"""

from __future__ import annotations

import asyncio
import itertools
import math
import socket
from collections.abc import Awaitable, Callable, Coroutine
from typing import Any, TypeVar

import numpy as np
import pytest

from drivers.emulators.natnet import NatNetEmulator
from drivers.natnet import build
from drivers.natnet.client import NatNetMocap
from drivers.natnet.clock_map import RESET_JUMP_S, ServerClockMap
from drivers.natnet.factory import create, parse_settings
from drivers.natnet.link import BadPacketLog
from drivers.natnet.parse import parse_packet
from drivers.natnet.records import (
    NAT_CONNECT,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_SERVERINFO,
    FrameOfData,
    RigidBodyData,
    ServerInfo,
)
from drivers.natnet.settings import DEFAULTS, NatNetSettings
from teleopd.clock import MonotonicClock
from teleopd.config import load_raw
from teleopd.errors import ConfigError, DriverInitError, DriverIOError, DriverTimeoutError
from teleopd.messages import HealthState, MocapPose

T = TypeVar("T")
TEST_TIMEOUT_S = 20.0
"""Upper bound of one test's event loop (a hang fails the test instead of the suite)."""


def run(coro: Coroutine[Any, Any, T]) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, TEST_TIMEOUT_S)

    return asyncio.run(bounded())


async def until(condition: Callable[[], bool], timeout_s: float = 5.0, what: str = "condition") -> None:
    """Await ``condition()`` becoming true, polling the loop; fail after ``timeout_s``."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while not condition():
        if loop.time() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.005)


def settings_for(emulator: NatNetEmulator, **extra: Any) -> NatNetSettings:
    section: dict[str, Any] = {}
    for key, value in emulator.config_overrides().items():
        name = key.split(".")[-1]
        section[name] = int(value) if name in ("command_port", "data_port", "rigid_body_id") else value
    section.update(extra)
    return parse_settings("mocap", section, "devices.mocap")


async def poses(mocap: NatNetMocap, n: int) -> list[MocapPose]:
    return [await mocap.wait_pose() for _ in range(n)]


def sent_frame_of(emulator: NatNetEmulator, pose: MocapPose) -> tuple[Any, ...]:
    """The emulator's record of the frame this pose came from, found by its position (float32-exact),
    so the match does not depend on how well the clock map has settled yet."""
    sent = list(emulator.sent)
    distances = np.linalg.norm(np.array([entry[2] for entry in sent]) - pose.position_m, axis=1)
    best = int(np.argmin(distances))
    assert distances[best] < 2e-6, f"no frame sent with position {pose.position_m}"
    return tuple(sent[best])


def same_rotation(a: np.ndarray, b: tuple[float, ...], atol: float = 1e-6) -> bool:
    return bool(np.allclose(a, b, atol=atol) or np.allclose(a, -np.asarray(b), atol=atol))


# ---- settings --------------------------------------------------------------------------------------
def test_the_default_config_gives_motives_defaults() -> None:
    # given the shipped devices.mocap block, when parsed for the natnet driver
    raw = load_raw()
    s = parse_settings("mocap", raw.values["devices"]["mocap"], "devices.mocap")
    # then Motive's documented defaults (fact sheet section 1) and Y-up
    assert (s.connection, s.multicast_group, s.command_port, s.data_port) == (
        "multicast",
        "239.255.42.99",
        1510,
        1511,
    )
    assert (s.rigid_body_id, s.up_axis) == (1, "y")
    assert s == DEFAULTS


def test_every_bad_key_is_reported_at_once_with_its_full_key_path() -> None:
    section = {
        "driver": "natnet",
        "server_address": "motive.local",
        "connection": "broadcast",
        "data_port": 70000,
        "up_axis": "x",
        "lost_after_s": -1,
        "rigid_body_id": "uam",
        "multicast_group": "10.0.0.1",
        "colour": "red",
    }
    with pytest.raises(ConfigError) as err:
        parse_settings("mocap", section, "devices.mocap")
    problems = err.value.problems
    for key in (
        "server_address",
        "connection",
        "data_port",
        "up_axis",
        "lost_after_s",
        "rigid_body_id",
        "multicast_group",
        "colour",
    ):
        assert any(p.startswith(f"devices.mocap.{key}: ") for p in problems), key
    assert len(problems) == 8


def test_the_late_threshold_must_be_below_the_lost_one_and_ports_must_differ() -> None:
    with pytest.raises(ConfigError) as err:
        parse_settings(
            "mocap", {"late_after_s": 0.5, "lost_after_s": 0.25, "data_port": 1510}, "devices.mocap"
        )
    assert any(p.startswith("devices.mocap.late_after_s:") for p in err.value.problems)
    assert any(p.startswith("devices.mocap.data_port:") for p in err.value.problems)


def test_the_natnet_driver_serves_only_the_mocap_device() -> None:
    with pytest.raises(ConfigError) as err:
        parse_settings("autopilot", {}, "devices.autopilot")
    assert err.value.problems[0].startswith("devices.autopilot.driver:")


def test_wiring_builds_natnet_settings_from_a_set_override() -> None:
    from teleopd.wiring import device_settings

    settings = device_settings(
        load_raw([], ["devices.mocap.driver=natnet", "devices.mocap.connection=unicast"])
    )
    assert settings["mocap"].connection == "unicast"
    with pytest.raises(ConfigError) as err:
        device_settings(load_raw([], ["devices.mocap.driver=natnet", "devices.mocap.command_port=0"]))
    assert any("devices.mocap.command_port:" in p for p in err.value.problems)


# ---- clock map -------------------------------------------------------------------------------------
def test_the_clock_map_takes_the_smallest_transit_as_the_offset() -> None:
    # given frames transmitted at server second 100 + k/120 arriving 5 + k/120 + transit, transit 1-9 ms
    cm = ServerClockMap(1e7, window_s=10.0)
    transits = [0.009, 0.004, 0.001, 0.007, 0.002]
    for k, transit in enumerate(transits):
        t_server = 100.0 + k / 120
        cm.observe_frame(t_server - 95.0 + transit, round(t_server * 1e7))
    # then the offset is the true one (-95 s) plus the smallest transit
    assert cm.offset_s() == pytest.approx(-95.0 + 0.001, abs=1e-7)
    assert cm.to_daemon_s(round(101.0 * 1e7)) == pytest.approx(6.001, abs=1e-6)


def test_an_echo_tightens_the_offset_inside_the_frame_bound() -> None:
    cm = ServerClockMap(1e7, window_s=10.0)
    cm.observe_frame(5.004, round(100.0 * 1e7))  # bound: -94.996 (4 ms transit)
    # an echo sent at 5.0000, answered at 5.0002 with server time 100.0001: offset -95.0000 +- 0.0001
    cm.observe_echo(5.0, 5.0002, round(100.0001 * 1e7))
    assert cm.offset_s() == pytest.approx(-95.0, abs=2e-4)
    assert cm.offset_s() < -94.996


def test_a_server_clock_jump_back_restarts_the_map() -> None:
    cm = ServerClockMap(1e7, window_s=10.0)
    cm.observe_frame(5.0, round(100.0 * 1e7))
    # the server restarted: its ticks went back by an hour
    cm.observe_frame(5.1, round((100.1 - 3600.0) * 1e7))
    assert cm.resets == 1
    assert cm.offset_s() == pytest.approx(5.1 - (100.1 - 3600.0))
    assert RESET_JUMP_S < 3600.0


def test_old_bounds_leave_the_window_so_drift_is_followed() -> None:
    cm = ServerClockMap(1e7, window_s=1.0)
    cm.observe_frame(0.0, round(100.0 * 1e7))  # offset bound -100.000
    cm.observe_frame(2.0, round(101.999 * 1e7))  # the clocks drifted 1 ms: bound -99.999
    assert cm.offset_s() == pytest.approx(-99.999, abs=1e-7)


def test_bad_packets_are_logged_at_a_bounded_rate_but_all_counted() -> None:
    class FakeClock:
        t = 0.0

        def now(self) -> float:
            return self.t

    clock = FakeClock()
    log = BadPacketLog("mocap", "127.0.0.1:1510", clock, interval_s=5.0)  # type: ignore[arg-type]
    for _ in range(1000):
        log.note("malformed_frame", "x")
        clock.t += 0.001  # 1000 drops in one second
    assert log.counts == {"malformed_frame": 1000}
    assert log.lines_logged == 1
    clock.t = 7.0
    log.note("foreign_source", "y")
    assert log.lines_logged == 2 and log.total == 1001


# ---- against the emulator --------------------------------------------------------------------------
async def session(
    body: Callable[[NatNetEmulator, NatNetMocap], Awaitable[None]],
    *,
    emulator_kw: dict[str, Any] | None = None,
    settings_kw: dict[str, Any] | None = None,
) -> None:
    clock = MonotonicClock()
    emulator = NatNetEmulator(clock, **(emulator_kw or {}))
    await emulator.start()
    # Health thresholds with room for a loaded CI machine, unless a test sets its own.
    chosen = {"late_after_s": 0.2, "lost_after_s": 0.3, "max_latency_s": 0.2, **(settings_kw or {})}
    mocap = create("mocap", settings_for(emulator, **chosen), clock, None)
    try:
        await mocap.open()
        await body(emulator, mocap)
    finally:
        await mocap.close()
        await emulator.stop()


@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
def test_poses_follow_the_emulated_body_in_world_axes_stamped_at_capture(version: tuple[int, int]) -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        # when 60 poses are taken
        got = await poses(mocap, 60)
        for k, pose in enumerate(got):
            # then each is the emulator's pose of a frame, in W (z up), stamped at that frame's capture
            _number, capture_s, _position, quaternion, tracked = sent_frame_of(emulator, pose)
            assert tracked and pose.tracking_valid
            assert same_rotation(pose.quaternion_wxyz, quaternion)
            settled = k >= 30  # the clock map's minimum-transit bound tightens over the first frames
            assert abs(pose.stamp_s - capture_s) < (2e-3 if settled else 2e-2), "stamped at capture"
            assert pose.arrival_s >= pose.stamp_s
            assert pose.position_m[2] > 0.8, "z is up: the body flies about 1 m above the floor"
        # and the poses are each taken once, in order
        stamps = [p.stamp_s for p in got]
        assert all(b > a for a, b in itertools.pairwise(stamps))
        assert mocap.health().state is HealthState.OK

    run(session(body, emulator_kw={"natnet_version": version}, settings_kw={"connection": "unicast"}))


def test_latency_is_capture_to_arrival_not_zero() -> None:
    # given an emulator that sends each frame 30 ms after its capture
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        got = await poses(mocap, 20)
        latencies = [p.arrival_s - p.stamp_s for p in got]
        # then every pose is stamped about 30 ms before it arrived
        assert all(0.028 < lat < 0.1 for lat in latencies), latencies
        stats = mocap.statistics()
        assert stats["latency_mean_s"] == pytest.approx(0.03, abs=0.01)

    run(session(body, emulator_kw={"latency_s": 0.03}, settings_kw={"max_latency_s": 0.2}))


def test_the_server_clock_is_mapped_by_echo_and_frames() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await until(lambda: mocap.link.echoes_answered >= 1, what="an echo answer")
        await poses(mocap, 5)
        offset = mocap.statistics()["clock_offset_s"]
        # the emulator's server clock runs 1000 s ahead of the shared clock: offset -1000 s
        assert isinstance(offset, float) and offset == pytest.approx(-1000.0, abs=1e-3)

    run(session(body))


def test_the_body_is_matched_by_streaming_id_not_position_in_the_list() -> None:
    # given the emulator listing a static stand (id 2) before the UAM (id 1), when asking for id 2
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        pose = (await poses(mocap, 3))[-1]
        # then the stand's pose comes, not the first or last body's
        assert np.allclose(pose.position_m, (1.5, 0.5, 0.0), atol=1e-6)
        await until(lambda: mocap.link.model_definitions is not None, what="model definitions")
        assert mocap.link.model_definitions is not None
        assert mocap.link.model_definitions.rigid_body_names() == {1: "uam", 2: "stand1"}

    run(session(body, settings_kw={"rigid_body_id": 2}))


def test_a_body_missing_from_the_frames_is_delivered_invalid_and_health_says_why() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        got = await poses(mocap, 5)
        assert not any(p.tracking_valid for p in got)
        assert all(np.all(np.isfinite(p.position_m)) and np.all(np.isfinite(p.quaternion_wxyz)) for p in got)
        health = mocap.health()
        assert (
            health.state is HealthState.DEGRADED
            and health.error is not None
            and "Streaming ID" in health.error
        )

    run(session(body, settings_kw={"rigid_body_id": 99}))


def test_tracking_loss_is_delivered_as_invalid_poses_never_reused_then_recovers() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await poses(mocap, 5)
        # when Motive loses the body for 0.3 s
        emulator.script_tracking_loss(0.3)
        await until(lambda: mocap.health().state is HealthState.DEGRADED, what="degraded health")
        assert mocap.health().error is not None and "not tracked" in str(mocap.health().error)
        invalid: list[MocapPose] = []
        while True:
            pose = await mocap.wait_pose()
            if pose.tracking_valid:
                break
            invalid.append(pose)
        # then the lost frames came through as tracking_valid=False, finite, never an old pose
        assert len(invalid) >= 10
        for pose in invalid:
            assert np.all(np.isfinite(pose.position_m)) and np.allclose(pose.position_m, 0.0)
            assert np.allclose(pose.quaternion_wxyz, (1.0, 0.0, 0.0, 0.0))
        # and tracking comes back with the emulated body's pose and health ok
        good = await mocap.wait_pose()
        assert good.tracking_valid and sent_frame_of(emulator, good)[4]
        await until(lambda: mocap.health().state is HealthState.OK, what="ok health")
        assert mocap.statistics()["poses_invalid"] == len(invalid)

    run(session(body))


def test_a_dropout_makes_health_lost_then_the_stream_resumes() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await poses(mocap, 5)
        # when nothing gets through for 0.4 s
        emulator.script_dropout(0.4)
        await until(lambda: mocap.health().state is HealthState.LOST, what="lost health")
        assert "no NatNet frame" in str(mocap.health().error)
        # then the frames and ok health come back, with the missed frame numbers counted
        await until(lambda: not emulator.dropout_active, what="the end of the dropout")
        pose = await mocap.wait_pose()
        await until(lambda: mocap.health().state is HealthState.OK, what="ok health")
        assert pose.tracking_valid
        assert mocap.link.frames_missed >= 30

    run(session(body, settings_kw={"lost_after_s": 0.1, "late_after_s": 0.05}))


def test_a_unicast_subscription_is_kept_alive_by_keepalives() -> None:
    # given a server that forgets silent unicast clients after 0.5 s and keep-alives every 0.1 s
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await until(lambda: emulator.keepalives_received >= 12, timeout_s=5.0, what="12 keep-alives")
        # then the client was never dropped: one NAT_CONNECT, no reconnect, still a destination
        assert emulator.connects_received == 1 and mocap.link.reconnects == 0
        assert len(emulator.clients) == 1

    run(
        session(
            body,
            emulator_kw={"client_timeout_s": 0.5},
            settings_kw={"keepalive_interval_s": 0.1, "echo_interval_s": 0.0, "reconnect_after_s": 5.0},
        )
    )


def test_a_client_the_server_forgot_connects_again_after_a_silence() -> None:
    # given keep-alives too rare for the server's 0.3 s timeout
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await poses(mocap, 3)
        await until(lambda: mocap.link.reconnects >= 1, timeout_s=5.0, what="a reconnect")
        # then after the NAT_CONNECT frames flow again
        before = mocap.link.frames_accepted
        await until(lambda: mocap.link.frames_accepted > before + 5, what="frames after the reconnect")
        assert emulator.connects_received >= 2

    run(
        session(
            body,
            emulator_kw={"client_timeout_s": 0.3},
            settings_kw={"keepalive_interval_s": 10.0, "echo_interval_s": 0.0, "reconnect_after_s": 0.3},
        )
    )


def test_garbage_is_counted_logged_once_and_dropped_and_the_stream_goes_on() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await poses(mocap, 3)
        # when 30 bad datagrams of ten kinds arrive among the frames
        emulator.send_garbage(30)
        await until(lambda: mocap.link.bad.total >= 30, what="30 drops")
        got = await poses(mocap, 20)
        # then each is counted by its reason and none became a pose
        counts = mocap.link.bad.counts
        assert counts == {"malformed_header": 18, "malformed_frame": 9, "unknown_message": 3}, counts
        assert mocap.link.bad.lines_logged == 1
        for pose in got:
            assert pose.tracking_valid and np.all(np.isfinite(pose.position_m))
            assert sent_frame_of(emulator, pose)[4]

    run(session(body))


def test_datagrams_from_another_address_are_dropped_and_counted() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await poses(mocap, 3)
        transport = mocap.link._command
        assert transport is not None
        target = transport.get_extra_info("sockname")
        # when a second "Motive" on 127.0.0.2 sends well-formed frames with a far-away body
        frame = FrameOfData(
            10**6, (), (), (RigidBodyData(1, 50.0, 50.0, 50.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1),),
            (), (), (), (), (), 0, 0, 0.0, 1, 2, 3, (0, 0), 0,
        )  # fmt: skip
        foreign = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            foreign.bind(("127.0.0.2", 0))
            for _ in range(5):
                foreign.sendto(build.build_packet(NAT_FRAMEOFDATA, build.build_frame(frame, (4, 1))), target)
        finally:
            foreign.close()
        await until(lambda: mocap.link.bad.counts.get("foreign_source", 0) == 5, what="5 foreign drops")
        # then none of them became a pose
        for pose in await poses(mocap, 10):
            assert np.linalg.norm(pose.position_m) < 5.0

    run(session(body))


def test_in_unicast_a_datagram_from_another_port_of_the_servers_host_is_foreign() -> None:
    # given a stale stream from another program on Motive's machine (same address, another port)
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await poses(mocap, 2)
        transport = mocap.link._command
        assert transport is not None
        stray = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            stray.bind(("127.0.0.1", 0))
            stray.sendto(emulator._last_packet or b"", transport.get_extra_info("sockname"))
        finally:
            stray.close()
        # then it is dropped as foreign, not taken as a (duplicate) frame
        await until(lambda: mocap.link.bad.counts.get("foreign_source", 0) == 1, what="the foreign drop")
        assert "stale_frame" not in mocap.link.bad.counts

    run(session(body))


def test_a_connection_type_different_from_motives_is_refused_at_open() -> None:
    async def main() -> None:
        clock = MonotonicClock()
        emulator = NatNetEmulator(clock, connection="multicast")
        await emulator.start()
        try:
            mocap = NatNetMocap(settings_for(emulator, connection="unicast"), clock)
            with pytest.raises(DriverInitError) as err:
                await mocap.open()
            assert "streams multicast" in str(err.value) and "devices.mocap.connection" in str(err.value)
            await mocap.close()
        finally:
            await emulator.stop()

    run(main())


def test_a_server_that_never_answers_raises_a_timeout_naming_it() -> None:
    async def main() -> None:
        silent = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        silent.bind(("127.0.0.1", 0))
        port = silent.getsockname()[1]
        try:
            s = parse_settings(
                "mocap",
                {"server_address": "127.0.0.1", "connection": "unicast", "command_port": port,
                 "connect_timeout_s": 0.1, "connect_tries": 2},
                "devices.mocap",
            )  # fmt: skip
            mocap = NatNetMocap(s, MonotonicClock())
            with pytest.raises(DriverTimeoutError) as err:
                await mocap.open()
            assert f"127.0.0.1:{port}" in str(err.value) and "2 NAT_CONNECT tries" in str(err.value)
            assert mocap.health().state is HealthState.LOST
        finally:
            silent.close()

    run(main())


def test_close_is_idempotent_and_a_closed_client_says_so() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        await poses(mocap, 2)
        await mocap.close()
        await mocap.close()
        assert mocap.health().state is HealthState.LOST and mocap.health().error == "closed"
        with pytest.raises(DriverIOError):
            await mocap.wait_pose()
        await until(lambda: emulator.disconnects_received == 1, what="NAT_DISCONNECT")

    run(session(body))


def test_a_waiter_is_woken_by_close() -> None:
    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        emulator.script_dropout(5.0)
        await asyncio.sleep(0)
        mocap.latest_pose_nowait()
        waiter = asyncio.ensure_future(mocap.wait_pose())
        await asyncio.sleep(0.05)
        await mocap.close()
        with pytest.raises(DriverIOError):
            await asyncio.wait_for(waiter, 1.0)

    run(session(body))


# ---- against a scripted fake server ----------------------------------------------------------------
class FakeMotive(asyncio.DatagramProtocol):
    """Answers NAT_CONNECT with ``info`` and sends whatever datagrams the test gives it to the client."""

    def __init__(self, info: ServerInfo) -> None:
        self.info = info
        self.client: tuple[str, int] | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.received: list[int] = []

    async def start(self) -> int:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        port: int = self.transport.get_extra_info("sockname")[1]
        return port

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        message_id, _ = parse_packet(data)
        self.received.append(message_id)
        if message_id == NAT_CONNECT:
            self.client = (str(addr[0]), int(addr[1]))
            assert self.transport is not None
            self.transport.sendto(
                build.build_packet(NAT_SERVERINFO, build.build_server_info(self.info)), addr
            )

    def send(self, message_id: int, payload: bytes) -> None:
        assert self.transport is not None and self.client is not None
        self.transport.sendto(build.build_packet(message_id, payload), self.client)


def info(version: tuple[int, ...] = (4, 1, 0, 0), frequency: int | None = 1_000_000) -> ServerInfo:
    return ServerInfo("Motive", (3, 1, 0, 0), version, frequency, 1511, False, "0.0.0.0")  # type: ignore[arg-type]


def frame(
    number: int, *, qw: float = 1.0, tracked: bool = True, transmit: int = 2_000_000, timestamp: float = 0.0
) -> bytes:
    body = RigidBodyData(1, 0.1, 1.0, 0.2, 0.0, 0.0, 0.0, qw, 0.0, 1 if tracked else 0)
    f = FrameOfData(
        number,
        (),
        (),
        (body,),
        (),
        (),
        (),
        (),
        (),
        0,
        0,
        timestamp,
        transmit - 1000,
        transmit - 500,
        transmit,
        (0, 0),
        0,
    )
    return build.build_frame(f, (4, 1))


async def fake_session(
    server_info: ServerInfo, body: Callable[[FakeMotive, NatNetMocap], Awaitable[None]], **extra: Any
) -> None:
    fake = FakeMotive(server_info)
    port = await fake.start()
    s = parse_settings(
        "mocap",
        {"server_address": "127.0.0.1", "local_address": "127.0.0.1", "connection": "unicast",
         "command_port": port, "connect_timeout_s": 0.2, "connect_tries": 2, "echo_interval_s": 0.0, **extra},
        "devices.mocap",
    )  # fmt: skip
    mocap = NatNetMocap(s, MonotonicClock())
    try:
        await mocap.open()
        await body(fake, mocap)
    finally:
        await mocap.close()
        assert fake.transport is not None
        fake.transport.close()


def test_stale_and_duplicate_frames_are_dropped_and_a_restart_is_followed() -> None:
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        delivered = []

        def handled() -> int:
            return mocap.link.frames_accepted + mocap.link.bad.counts.get("stale_frame", 0)

        # frames 1000, 1001, 1001 (duplicate), 999 (reordered), 1002, then 5 and 6 (Motive restarted: its
        # timestamp went back too, and 6 follows 5; 5 is held back until 6 confirms it)
        for k, number in enumerate((1000, 1001, 1001, 999, 1002, 5, 6)):
            t = number / 120  # (after the restart Motive counts from 0 again)
            fake.send(NAT_FRAMEOFDATA, frame(number, transmit=2_000_000 + number, timestamp=t))
            await until(
                lambda k=k: handled() + mocap.link.bad.counts.get("restart_unconfirmed", 0) == k + 1,
                what=f"frame {number} handled",
            )
            if mocap.latest_pose_nowait() is not None:
                delivered.append(mocap.link.last_frame_number)
        assert delivered == [1000, 1001, 1002, 6]
        assert mocap.link.bad.counts["stale_frame"] == 2 and mocap.link.restarts_seen == 1

    run(fake_session(info(), body))


def test_a_frame_far_back_is_a_restart_only_when_motives_timestamp_goes_back_and_the_next_confirms() -> None:
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        counts = mocap.link.bad.counts

        def handled() -> int:
            return (
                mocap.link.frames_accepted
                + counts.get("stale_frame", 0)
                + counts.get("restart_unconfirmed", 0)
            )

        delivered = []
        # frames 1000..1004; 761 replayed (239 frames, 2 s back) with a fresh timestamp; 1005; 761 replayed
        # with its own old timestamp; 1006 (the stream goes on: no restart); 1007
        script = [(n, n / 120) for n in range(1000, 1005)]
        script += [
            (761, 1004.5 / 120),
            (1005, 1005 / 120),
            (761, 761 / 120),
            (1006, 1006 / 120),
            (1007, 1007 / 120),
        ]
        expected = 0
        for number, t in script:
            fake.send(NAT_FRAMEOFDATA, frame(number, transmit=2_000_000 + number, timestamp=t))
            expected += 2 if number == 1006 else 1  # (1006 also drops the held 761 as stale)
            await until(lambda e=expected: handled() == e, what=f"frame {number} handled")
            pose = mocap.latest_pose_nowait()
            if pose is not None:
                delivered.append(mocap.link.last_frame_number)
        assert delivered == [1000, 1001, 1002, 1003, 1004, 1005, 1006, 1007]
        assert mocap.link.restarts_seen == 0
        # (the second replay is held as a possible restart, then dropped when 1006 continues the numbering)
        assert counts["stale_frame"] == 2 and counts["restart_unconfirmed"] == 1

    run(fake_session(info(), body))


def test_a_tracked_record_whose_quaternion_is_not_a_rotation_is_not_delivered() -> None:
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        fake.send(NAT_FRAMEOFDATA, frame(10, qw=0.5))
        await until(lambda: mocap.link.bad.counts.get("bad_pose", 0) == 1, what="the bad pose")
        assert mocap.latest_pose_nowait() is None
        fake.send(NAT_FRAMEOFDATA, frame(11))
        pose = await mocap.wait_pose()
        assert pose.tracking_valid and np.allclose(pose.position_m, (0.1, -0.2, 1.0), atol=1e-6)

    run(fake_session(info(), body))


def test_without_a_server_clock_a_pose_is_stamped_at_its_arrival() -> None:
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        fake.send(NAT_FRAMEOFDATA, frame(1))
        pose = await mocap.wait_pose()
        assert pose.stamp_s == pose.arrival_s and mocap.stamps_unmapped == 1

    run(fake_session(info(frequency=0), body))


@pytest.mark.parametrize("version", [(4, 4, 0, 0), (2, 10, 0, 0), (5, 0, 0, 0)])
def test_an_unknown_natnet_version_is_refused_at_open_with_the_fix(version: tuple[int, ...]) -> None:
    async def main() -> None:
        with pytest.raises(DriverInitError) as err:
            await fake_session(info(version), lambda fake, mocap: asyncio.sleep(0))
        text = str(err.value)
        assert f"NatNet {'.'.join(map(str, version))}" in text and "known: 3.0, 3.1, 4.0, 4.1, 4.2" in text

    run(main())


def test_a_server_switching_to_an_unknown_version_mid_stream_is_a_fault_and_its_frames_refused() -> None:
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        fake.send(NAT_FRAMEOFDATA, frame(1))
        await mocap.wait_pose()
        fake.send(NAT_SERVERINFO, build.build_server_info(info((4, 4, 0, 0))))
        await until(lambda: mocap.health().state is HealthState.FAULT, what="fault health")
        fake.send(NAT_FRAMEOFDATA, frame(2))
        await until(lambda: mocap.link.bad.counts.get("unknown_version", 0) == 1, what="refused frame")
        assert mocap.latest_pose_nowait() is None

    run(fake_session(info(), body))


def test_the_client_sends_its_keepalives_to_the_command_port_in_unicast() -> None:
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        await until(lambda: fake.received.count(NAT_KEEPALIVE) >= 2, what="two keep-alives")

    run(fake_session(info(), body, keepalive_interval_s=0.1))


def test_poses_are_never_nan_whatever_the_untracked_record_holds() -> None:
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        record = RigidBodyData(1, math.nan, math.inf, 0.0, math.nan, 0.0, 0.0, 0.0, math.nan, 0)
        f = FrameOfData(7, (), (), (record,), (), (), (), (), (), 0, 0, 0.0, 1, 2, 3, (0, 0), 0)
        fake.send(NAT_FRAMEOFDATA, build.build_frame(f, (4, 1)))
        pose = await mocap.wait_pose()
        assert not pose.tracking_valid
        assert np.all(np.isfinite(pose.position_m)) and np.all(np.isfinite(pose.quaternion_wxyz))

    run(fake_session(info(), body))


def test_an_untracked_record_holding_an_old_pose_is_not_passed_on_as_one() -> None:
    # given Motive streaming the body untracked with its last pose still in the record
    async def body(fake: FakeMotive, mocap: NatNetMocap) -> None:
        fake.send(NAT_FRAMEOFDATA, frame(1, tracked=False))
        pose = await mocap.wait_pose()
        # then the pose is flagged and carries the origin and identity, not the stale numbers
        assert not pose.tracking_valid
        assert np.array_equal(pose.position_m, np.zeros(3))
        assert np.array_equal(pose.quaternion_wxyz, np.array([1.0, 0.0, 0.0, 0.0]))

    run(fake_session(info(), body))


def test_multicast_frames_reach_the_client_when_the_loopback_can_join_the_group() -> None:
    if not _loopback_multicast_works():
        pytest.skip("this machine's loopback cannot join a multicast group (container without multicast)")

    async def body(emulator: NatNetEmulator, mocap: NatNetMocap) -> None:
        got = await poses(mocap, 30)
        for pose in got:
            assert sent_frame_of(emulator, pose)[4]
        assert mocap.health().state is HealthState.OK

    run(session(body, emulator_kw={"connection": "multicast"}))


def _loopback_multicast_works() -> bool:
    group = "239.255.42.99"
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        receiver.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        receiver.bind((group, 0))
        receiver.setsockopt(
            socket.IPPROTO_IP,
            socket.IP_ADD_MEMBERSHIP,
            socket.inet_aton(group) + socket.inet_aton("127.0.0.1"),
        )
        receiver.settimeout(1.0)
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, socket.inet_aton("127.0.0.1"))
        sender.setsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_TTL, 0)
        sender.sendto(b"probe", (group, receiver.getsockname()[1]))
        return receiver.recv(16) == b"probe"
    except OSError:
        return False
    finally:
        receiver.close()
        sender.close()
