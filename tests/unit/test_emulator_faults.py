"""``sim.faults`` on the wire: the NatNet, PX4 and Dynamixel emulators apply the schedule of their
world (what ``teleopd emulate --set 'sim.faults=[...]'`` gives them) at the device edge, seen by
real peers (a raw NatNet client, a pymavlink endpoint, dynamixel-sdk on the pty)."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from test_dynamixel_emulator import Rig
from test_dynamixel_emulator import run as run_bus
from test_natnet_emulator import connected
from test_natnet_emulator import run as run_natnet
from test_px4_emulator import connect

from drivers.emulators.natnet import FRAME_NUMBER_BASE, NatNetEmulator
from drivers.emulators.px4 import Px4Emulator
from drivers.natnet import frames
from drivers.natnet.frame_parse import parse_frame
from drivers.natnet.records import NAT_FRAMEOFDATA
from drivers.sim.faults import Fault
from drivers.sim.params import SimParams
from drivers.sim.world import World
from teleopd.clock import MonotonicClock
from teleopd.config import DEFAULT_CONFIG_DIR

URDF = DEFAULT_CONFIG_DIR / "haptic_arm.urdf"
COMM_SUCCESS = 0
COMM_RX_TIMEOUT = -3001


def world_with(faults: list[dict[str, object]], seed: int = 3) -> World:
    params = SimParams.from_mapping({"autopilot": {"start": "air_offboard"}, "faults": faults}, "test")
    return World(params, seed=seed, haptic_urdf=URDF)


def test_natnet_emulator_sends_the_offset_frame_skips_the_gap_and_replays_an_old_frame() -> None:
    faults = [
        {"at_s": 0.3, "kind": "mocap_offset", "offset_m": [50.0, 0.0, 0.0]},
        {"at_s": 0.5, "kind": "mocap_gap", "duration_s": 0.2},
        {"at_s": 0.9, "kind": "mocap_replay", "age_s": 0.25},
    ]

    async def main() -> None:
        clock = MonotonicClock()
        world = world_with(faults)
        twin = world_with([])
        emulator = NatNetEmulator(clock, world, natnet_version=(4, 1))
        await emulator.start()
        client = await connected(emulator)
        got = []
        try:
            while clock.now() < 1.1:
                got.append(parse_frame((await client.next(NAT_FRAMEOFDATA))[0], (4, 1)))
        finally:
            client.close()
            await emulator.stop()
        twin.advance_to(clock.now())
        truth = {round(s.capture_t_s * 120): s for s in twin.pop_mocap_samples()}

        def position(f: object) -> np.ndarray:
            uam = f.rigid_body(1)  # type: ignore[attr-defined]
            return np.asarray(frames.position_to_world(uam.x_m, uam.y_m, uam.z_m))

        def capture_s(f: object) -> float:
            return float(f.stamp_mid_exposure_ticks / 1e7 - 1000.0)  # type: ignore[attr-defined]

        numbers = [f.frame_number - FRAME_NUMBER_BASE for f in got]
        # the frame captured at 0.3 s is 50 m off in x, the ones around it are true
        k = 36
        at = numbers.index(k)
        assert position(got[at]) - truth[k].position_m == pytest.approx([50.0, 0.0, 0.0], abs=1e-5)
        assert np.allclose(position(got[at + 1]), truth[numbers[at + 1]].position_m, atol=1e-5)
        # nothing captured in [0.5, 0.7) is sent
        assert 84 in numbers
        assert not any(60 <= n < 84 for n in numbers[: numbers.index(84)])
        assert numbers[numbers.index(59) + 1] == 84
        # the frame due at 0.9 s (k = 108) is the one captured 0.25 s earlier (k = 78): its number,
        # its Motive timestamp and its pose
        replay = got[numbers.index(84) + (108 - 84)]
        assert replay.frame_number - FRAME_NUMBER_BASE == 78
        assert capture_s(replay) == pytest.approx(truth[78].capture_t_s, abs=1e-6)
        assert np.allclose(position(replay), truth[78].position_m, atol=1e-5)

    run_natnet(main())


def test_px4_emulator_cuts_the_link_both_ways_in_the_scheduled_window() -> None:
    async def main() -> None:
        clock = MonotonicClock()
        world = world_with([{"at_s": 0.6, "kind": "autopilot_link_loss", "duration_s": 0.5}])
        emulator = Px4Emulator(clock, world, start_armed=True, start_mode="OFFBOARD")
        await emulator.start()
        peer = await connect(emulator)
        loop = asyncio.get_running_loop()
        offset = loop.time() - clock.now()  # peer stamps (loop time) -> emulator clock
        try:
            while clock.now() < 1.4:
                peer.rate_setpoint()
                await asyncio.sleep(0.02)
            dropped_in = emulator.counters["datagrams_dropped_link_loss"]
        finally:
            await emulator.stop()
            assert peer.transport is not None
            peer.transport.close()
        stamps = [t - offset for t, _ in peer.received]
        # then nothing arrives in the window, traffic flows before and after it, and the setpoints
        # sent meanwhile were dropped
        assert not any(0.62 < t < 1.08 for t in stamps)
        assert any(t < 0.6 for t in stamps) and any(t > 1.15 for t in stamps)
        assert dropped_in >= 15  # ~25 setpoints at 50 Hz in 0.5 s

    asyncio.run(asyncio.wait_for(main(), 20.0))


def test_dynamixel_emulator_silences_the_scheduled_servos_for_the_window() -> None:
    faults = [Fault(100.5, "servo_silent", bus="haptic_bus", ids=(3,), duration_s=1.0)]

    async def body(r: Rig) -> None:
        # given servo 3 silent in [100.5, 101.5) on the bus clock: it answers before,
        assert (await r.ping(3))[1] == COMM_SUCCESS
        r.clock.advance(1.0)
        # not during (servo 2 still does),
        assert (await r.ping(3))[1] == COMM_RX_TIMEOUT
        assert (await r.ping(2))[1] == COMM_SUCCESS
        r.clock.advance(1.0)
        # and again after
        assert (await r.ping(3))[1] == COMM_SUCCESS

    run_bus(body, faults=faults)


def test_dynamixel_emulator_silences_every_servo_for_ids_all() -> None:
    faults = [Fault(100.5, "servo_silent", bus="haptic_bus", ids=None, duration_s=1.0)]

    async def body(r: Rig) -> None:
        r.clock.advance(1.0)
        for sid in range(1, 6):
            assert (await r.ping(sid))[1] == COMM_RX_TIMEOUT
        r.clock.advance(1.0)
        assert (await r.ping(5))[1] == COMM_SUCCESS

    run_bus(body, faults=faults)
