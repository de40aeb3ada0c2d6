"""The Motive-like NatNet emulator (drivers/emulators/natnet.py) seen from raw sockets, as Motive's
clients see Motive (fact sheet shared/protocols/natnet.md sections 3-7). Real sockets, real clock."""

from __future__ import annotations

import asyncio
import itertools
import socket
import struct
from collections.abc import Coroutine
from typing import Any, TypeVar

import numpy as np
import pytest

from drivers.emulators.natnet import NatNetEmulator, create_emulator
from drivers.emulators.natnet_scene import GARBAGE_KINDS, path_pose
from drivers.natnet import build, frames
from drivers.natnet.frame_parse import parse_frame
from drivers.natnet.parse import (
    parse_echo_response,
    parse_model_definitions,
    parse_packet,
    parse_server_info,
    parse_text,
)
from drivers.natnet.records import (
    NAT_CONNECT,
    NAT_DISCONNECT,
    NAT_ECHOREQUEST,
    NAT_ECHORESPONSE,
    NAT_FRAMEOFDATA,
    NAT_KEEPALIVE,
    NAT_MODELDEF,
    NAT_REQUEST,
    NAT_REQUEST_MODELDEF,
    NAT_RESPONSE,
    NAT_SERVERINFO,
    NAT_UNRECOGNIZED_REQUEST,
    FrameOfData,
    ParseError,
)
from drivers.sim.params import SimParams
from drivers.sim.world import World
from teleopd.clock import MonotonicClock
from teleopd.config import DEFAULT_CONFIG_DIR
from teleopd.errors import ConfigError

T = TypeVar("T")


def run(coro: Coroutine[Any, Any, T]) -> T:
    async def bounded() -> T:
        return await asyncio.wait_for(coro, 20.0)

    return asyncio.run(bounded())


class Client(asyncio.DatagramProtocol):
    """A raw UDP socket on loopback that records every datagram with its source."""

    def __init__(self) -> None:
        self.queue: asyncio.Queue[tuple[bytes, tuple[str, int]]] = asyncio.Queue()
        self.transport: asyncio.DatagramTransport | None = None

    @classmethod
    async def open(
        cls, local: tuple[str, int] = ("127.0.0.1", 0), sock: socket.socket | None = None
    ) -> Client:
        loop = asyncio.get_running_loop()
        client = cls()
        if sock is not None:
            client.transport, _ = await loop.create_datagram_endpoint(lambda: client, sock=sock)
        else:
            client.transport, _ = await loop.create_datagram_endpoint(lambda: client, local_addr=local)
        return client

    def datagram_received(self, data: bytes, addr: tuple[str | Any, int]) -> None:
        self.queue.put_nowait((data, (str(addr[0]), int(addr[1]))))

    def send(self, emulator: NatNetEmulator, message_id: int, payload: bytes = b"") -> None:
        assert self.transport is not None
        self.transport.sendto(
            build.build_packet(message_id, payload), (emulator.address, emulator.command_port)
        )

    async def next(self, message_id: int, timeout_s: float = 2.0) -> tuple[bytes, tuple[str, int]]:
        """The next datagram with this message id (others are skipped)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            data, source = await asyncio.wait_for(self.queue.get(), max(0.0, deadline - loop.time()))
            try:
                got, payload = parse_packet(data)
            except ParseError:
                continue
            if got == message_id:
                return payload, source

    def drain(self) -> int:
        n = 0
        while not self.queue.empty():
            self.queue.get_nowait()
            n += 1
        return n

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


async def started(**kw: Any) -> NatNetEmulator:
    emulator = NatNetEmulator(MonotonicClock(), **kw)
    await emulator.start()
    return emulator


async def connected(emulator: NatNetEmulator) -> Client:
    client = await Client.open()
    client.send(emulator, NAT_CONNECT, build.build_connect("test"))
    await client.next(NAT_SERVERINFO)
    return client


@pytest.mark.parametrize(("version", "motive"), [((3, 1), (2, 3, 0, 0)), ((4, 1), (3, 1, 0, 0))])
def test_nat_connect_is_answered_with_server_info_to_its_source(
    version: tuple[int, int], motive: tuple[int, ...]
) -> None:
    async def main() -> None:
        emulator = await started(natnet_version=version)
        client = await Client.open()
        try:
            client.send(emulator, NAT_CONNECT, build.build_connect("test"))
            payload, source = await client.next(NAT_SERVERINFO)
            info = parse_server_info(payload)
            assert source == (emulator.address, emulator.command_port), "replies come from the command port"
            assert (info.application, info.application_version, info.natnet_version) == (
                "Motive",
                motive,
                (*version, 0, 0),
            )
            assert (info.clock_frequency_hz, info.data_port, info.multicast) == (
                10_000_000,
                emulator.data_port,
                False,
            )
        finally:
            client.close()
            await emulator.stop()

    run(main())


@pytest.mark.parametrize("version", [(3, 1), (4, 1)])
def test_unicast_frames_come_at_120_hz_from_the_data_port_with_the_path_pose(
    version: tuple[int, int],
) -> None:
    async def main() -> None:
        emulator = await started(natnet_version=version)
        client = await connected(emulator)
        try:
            got: list[FrameOfData] = []
            sources = set()
            for _ in range(36):
                payload, source = await client.next(NAT_FRAMEOFDATA)
                got.append(parse_frame(payload, version))
                sources.add(source)
            # frames from the data port, numbered consecutively, stamped 1/120 s apart
            assert sources == {(emulator.address, emulator.data_port)}
            numbers = [f.frame_number for f in got]
            assert numbers == list(range(numbers[0], numbers[0] + 36))
            mids = [f.stamp_mid_exposure_ticks for f in got]
            assert all(b - a == pytest.approx(1e7 / 120, abs=2) for a, b in itertools.pairwise(mids))
            # the stand (id 2) comes first, the UAM (id 1) after; the UAM is on the known path
            t0 = got[0].timestamp_s
            for f in got:
                assert [b.id for b in f.rigid_bodies] == [2, 1]
                uam = f.rigid_body(1)
                assert uam is not None and uam.tracking_valid
                position, quaternion = path_pose(f.timestamp_s)
                world = frames.position_to_world(uam.x_m, uam.y_m, uam.z_m)
                assert np.allclose(world, position, atol=1e-6)
                q = frames.quaternion_to_world(uam.qx, uam.qy, uam.qz, uam.qw)
                assert q is not None and np.allclose(q, quaternion, atol=1e-6)
                assert len(f.labeled_markers) == 8 and [m.name for m in f.marker_sets] == [
                    "uam",
                    "stand1",
                    "all",
                ]
            assert got[-1].timestamp_s - t0 == pytest.approx(35 / 120, abs=1e-9)
        finally:
            client.close()
            await emulator.stop()

    run(main())


def test_a_silent_unicast_client_is_forgotten_and_keepalives_keep_it() -> None:
    async def main() -> None:
        emulator = await started(client_timeout_s=0.3)
        silent = await connected(emulator)
        alive = await connected(emulator)
        try:
            loop = asyncio.get_running_loop()
            end = loop.time() + 0.8
            while loop.time() < end:
                alive.send(emulator, NAT_KEEPALIVE)
                await asyncio.sleep(0.1)
            silent.drain()
            alive.drain()
            await alive.next(NAT_FRAMEOFDATA)  # the keep-alive client still gets frames
            assert len(emulator.clients) == 1 and emulator.keepalives_received >= 7
            with pytest.raises(TimeoutError):
                await silent.next(NAT_FRAMEOFDATA, timeout_s=0.2)
        finally:
            silent.close()
            alive.close()
            await emulator.stop()

    run(main())


def test_nat_disconnect_stops_the_frames() -> None:
    async def main() -> None:
        emulator = await started()
        client = await connected(emulator)
        try:
            await client.next(NAT_FRAMEOFDATA)
            client.send(emulator, NAT_DISCONNECT)
            await asyncio.wait_for(_until(lambda: not emulator.clients), 2.0)
            client.drain()
            with pytest.raises(TimeoutError):
                await client.next(NAT_FRAMEOFDATA, timeout_s=0.2)
        finally:
            client.close()
            await emulator.stop()

    run(main())


async def _until(condition: Any) -> None:
    while not condition():
        await asyncio.sleep(0.005)


def test_requests_get_motives_answers() -> None:
    async def main() -> None:
        emulator = await started(natnet_version=(4, 1))
        client = await connected(emulator)
        try:
            # echo: the token back and the server clock (1000 s ahead of ours at 10 MHz)
            client.send(emulator, NAT_ECHOREQUEST, build.build_echo_request(0xC0FFEE))
            payload, _ = await client.next(NAT_ECHORESPONSE)
            token, ticks = parse_echo_response(payload)
            assert token == 0xC0FFEE
            assert ticks / 1e7 == pytest.approx(emulator.clock.now() + 1000.0, abs=0.1)
            # frame rate and bitstream
            client.send(emulator, NAT_REQUEST, build.build_text("FrameRate"))
            payload, _ = await client.next(NAT_RESPONSE)
            assert struct.unpack("<f", payload)[0] == 120.0
            client.send(emulator, NAT_REQUEST, build.build_text("Bitstream"))
            payload, _ = await client.next(NAT_RESPONSE)
            assert parse_text(payload) == "Bitstream,4.1"
            client.send(emulator, NAT_REQUEST, build.build_text("SelfDestruct"))
            await client.next(NAT_UNRECOGNIZED_REQUEST)
            # model definitions, with the mask Motive 3.1 wants
            client.send(emulator, NAT_REQUEST_MODELDEF, build.build_request_modeldef(0x3))
            payload, _ = await client.next(NAT_MODELDEF)
            defs = parse_model_definitions(payload, (4, 1))
            assert defs.rigid_body_names() == {1: "uam", 2: "stand1"}
        finally:
            client.close()
            await emulator.stop()

    run(main())


def test_a_scripted_dropout_silences_everything_and_skips_frame_numbers() -> None:
    async def main() -> None:
        emulator = await started()
        client = await connected(emulator)
        try:
            payload, _ = await client.next(NAT_FRAMEOFDATA)
            before = parse_frame(payload, (4, 1)).frame_number
            emulator.script_dropout(0.3)
            client.drain()
            client.send(emulator, NAT_CONNECT, build.build_connect("test"))
            with pytest.raises(TimeoutError):
                await client.next(NAT_SERVERINFO, timeout_s=0.2)  # nothing heard, nothing answered
            payload, _ = await client.next(NAT_FRAMEOFDATA, timeout_s=1.0)
            after = parse_frame(payload, (4, 1)).frame_number
            assert after - before >= 0.3 * 120 - 2
            assert emulator.frames_dropped_scripted >= 30
        finally:
            client.close()
            await emulator.stop()

    run(main())


def test_a_scripted_tracking_loss_streams_the_body_untracked() -> None:
    async def main() -> None:
        emulator = await started()
        client = await connected(emulator)
        try:
            emulator.script_tracking_loss(0.2)
            client.drain()
            payload, _ = await client.next(NAT_FRAMEOFDATA)
            lost = parse_frame(payload, (4, 1))
            uam = lost.rigid_body(1)
            assert uam is not None and not uam.tracking_valid and (uam.x_m, uam.qw) == (0.0, 0.0)
            assert all(m.params & 0x01 for m in lost.labeled_markers if m.id >> 16 == 1), "markers occluded"
            stand = lost.rigid_body(2)
            assert stand is not None and stand.tracking_valid
            await asyncio.sleep(0.25)
            client.drain()
            payload, _ = await client.next(NAT_FRAMEOFDATA)
            back = parse_frame(payload, (4, 1)).rigid_body(1)
            assert back is not None and back.tracking_valid
        finally:
            client.close()
            await emulator.stop()

    run(main())


def test_garbage_covers_every_kind_and_none_of_it_is_a_valid_frame() -> None:
    async def main() -> None:
        emulator = await started()
        client = await connected(emulator)
        try:
            await client.next(NAT_FRAMEOFDATA)
            emulator.script_dropout(0.5)  # only garbage on the wire from now
            client.drain()
            emulator.send_garbage(len(GARBAGE_KINDS))
            seen = []
            for _ in GARBAGE_KINDS:
                data, source = await asyncio.wait_for(client.queue.get(), 1.0)
                seen.append(data)
                assert source == (emulator.address, emulator.data_port)
                try:
                    message_id, payload = parse_packet(data)
                except ParseError:
                    continue
                if message_id == NAT_FRAMEOFDATA:
                    with pytest.raises(ParseError):
                        parse_frame(payload, (4, 1))
                else:
                    assert message_id not in (NAT_SERVERINFO, NAT_MODELDEF)
            assert b"" in seen and emulator.garbage_sent == len(GARBAGE_KINDS)
        finally:
            client.close()
            await emulator.stop()

    run(main())


def test_with_a_world_the_frames_carry_the_worlds_mocap_samples_in_motive_axes() -> None:
    urdf = DEFAULT_CONFIG_DIR / "haptic_arm.urdf"

    async def main() -> None:
        clock = MonotonicClock()
        hovering = SimParams.from_mapping({"autopilot": {"start": "air_offboard"}}, "test")
        world = World(hovering, seed=3, haptic_urdf=urdf)
        twin = World(hovering, seed=3, haptic_urdf=urdf)
        emulator = NatNetEmulator(clock, world, natnet_version=(3, 1))
        await emulator.start()
        client = await connected(emulator)
        try:
            got = [parse_frame((await client.next(NAT_FRAMEOFDATA))[0], (3, 1)) for _ in range(12)]
            # then each frame is the twin world's sample of the same capture time, converted to Y-up
            twin.advance_to(clock.now())
            samples = {round(s.capture_t_s * 120): s for s in twin.pop_mocap_samples()}
            for f in got:
                sample = samples[f.frame_number - 1000]
                uam = f.rigid_body(1)
                assert uam is not None
                assert np.allclose(
                    frames.position_to_world(uam.x_m, uam.y_m, uam.z_m), sample.position_m, atol=1e-6
                )
                assert uam.y_m > 0.5, "Motive is Y-up: the hovering body's height is its y"
                mid_s = f.stamp_mid_exposure_ticks / 1e7 - 1000.0
                assert mid_s == pytest.approx(sample.capture_t_s, abs=1e-6)
                assert (f.stamp_transmit_ticks - f.stamp_mid_exposure_ticks) / 1e7 >= 0.008 - 1e-6
        finally:
            client.close()
            await emulator.stop()

    run(main())


def test_multicast_frames_go_to_the_group_when_the_loopback_can_join_it() -> None:
    async def main() -> None:
        group = "239.255.42.99"
        emulator = await started(connection="multicast", multicast_group=group)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind((group, emulator.data_port))
            sock.setsockopt(
                socket.IPPROTO_IP,
                socket.IP_ADD_MEMBERSHIP,
                socket.inet_aton(group) + socket.inet_aton("127.0.0.1"),
            )
        except OSError as exc:
            sock.close()
            await emulator.stop()
            pytest.skip(f"the loopback cannot join a multicast group here: {exc}")
        listener = await Client.open(sock=sock)
        try:
            payload, source = await listener.next(NAT_FRAMEOFDATA)
            assert source == ("127.0.0.1", emulator.data_port)
            assert parse_frame(payload, (4, 1)).rigid_body(1) is not None
            command = await Client.open()
            command.send(emulator, NAT_CONNECT)
            info = parse_server_info((await command.next(NAT_SERVERINFO))[0])
            assert info.multicast and info.multicast_group == group
            command.close()
        except TimeoutError:
            pytest.skip("no multicast traffic on this loopback (joined, but nothing delivered)")
        finally:
            listener.close()
            await emulator.stop()

    run(main())


def test_the_emulator_refuses_any_address_but_loopback() -> None:
    with pytest.raises(ValueError):
        NatNetEmulator(MonotonicClock(), address="192.0.2.2")


def test_create_emulator_reads_options_and_names_every_bad_one() -> None:
    emulator = create_emulator(
        "mocap", None, MonotonicClock(), {"natnet_version": "3.1", "command_port": 0, "data_port": 0}
    )
    assert emulator.natnet_version == (3, 1) and (emulator.command_port, emulator.data_port) == (0, 0)
    with pytest.raises(ConfigError) as err:
        create_emulator(
            "mocap", None, MonotonicClock(), {"natnet_version": "2.9", "data_port": -1, "colour": 1}
        )
    assert len(err.value.problems) == 3
    assert all(p.startswith("emulate.mocap.") for p in err.value.problems)
    default = create_emulator("mocap", None, MonotonicClock(), {})
    assert (default.command_port, default.data_port) == (1510, 1511), "Motive's ports unless told otherwise"


def test_config_overrides_point_the_natnet_driver_at_the_emulator() -> None:
    async def main() -> None:
        emulator = await started(connection="unicast", rigid_body_id=3)
        try:
            overrides = emulator.config_overrides()
            assert overrides["devices.mocap.driver"] == "natnet"
            assert overrides["devices.mocap.command_port"] == str(emulator.command_port)
            assert overrides["devices.mocap.rigid_body_id"] == "3"
            from teleopd.config import load_raw
            from teleopd.wiring import device_settings

            raw = load_raw([], [f"{k}={v}" for k, v in overrides.items()])
            settings = device_settings(raw)["mocap"]
            assert (settings.server_address, settings.command_port, settings.connection) == (
                "127.0.0.1",
                emulator.command_port,
                "unicast",
            )
        finally:
            await emulator.stop()
            await emulator.stop()  # idempotent

    run(main())
