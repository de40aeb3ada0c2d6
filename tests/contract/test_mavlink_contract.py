"""The Autopilot contract over the MAVLink driver: on the PX4-like emulator (UDP loopback, monotonic
clock), both link directions (the driver listening as for PX4 SITL, and the driver sending first), on a
point-mass vehicle and on the simulated world; and on a real autopilot when ``TELEOPD_TEST_MAVLINK_URL``
names one (e.g. ``udpin:0.0.0.0:14540`` for PX4 SITL, ``/dev/ttyACM0,921600`` for a Pixhawk on USB).

The contract sends setpoints but no command other than an unknown one: nothing is armed, no mode is
changed, so it is safe on a vehicle on the bench (props off).
"""

from __future__ import annotations

import asyncio
import os
import socket
from typing import Any

import pytest
from contracts import autopilot_contract

from drivers.emulators.px4 import Px4Emulator
from drivers.mavlink import factory
from drivers.sim.params import SimParams
from drivers.sim.world import World
from teleopd.clock import MonotonicClock
from teleopd.config import DEFAULT_CONFIG_DIR, load_raw

HARDWARE_URL = os.environ.get("TELEOPD_TEST_MAVLINK_URL")


def free_udp_port() -> int:
    """A UDP port free right now on loopback (the emulator sends there; the driver binds it next)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def make_driver(url: str, clock: MonotonicClock, **changes: Any) -> Any:
    section = dict(load_raw().values["devices"]["autopilot"])
    section.update(driver="mavlink", url=url, **changes)
    settings = factory.parse_settings("autopilot", section, "devices.autopilot")
    return factory.create("autopilot", settings, clock, None)


@pytest.mark.parametrize("direction", ["driver-listens", "driver-sends-first"])
@pytest.mark.parametrize("vehicle", ["point-mass", "world"])
def test_autopilot_contract_on_the_px4_emulator(direction: str, vehicle: str) -> None:
    async def body() -> None:
        clock = MonotonicClock()
        world = None
        if vehicle == "world":
            in_air = SimParams.from_mapping({"autopilot": {"start": "air_offboard"}}, "test")
            world = World(in_air, seed=0, haptic_urdf=DEFAULT_CONFIG_DIR / "haptic_arm.urdf")
        target = ("127.0.0.1", free_udp_port()) if direction == "driver-listens" else None
        emu = Px4Emulator(clock, world, target=target, start_armed=True)  # in the air, armed
        await emu.start()
        try:
            ap = make_driver(emu.url_for_driver(), clock)
            # (the emulator streams its accelerometer, HIGHRES_IMU, on either vehicle)
            await autopilot_contract(ap, clock, expect_specific_force=True)
            # and the link really carried the stream: the emulator counted the contract's 25 setpoints
            assert emu.setpoints_received >= 25
        finally:
            await emu.stop()

    asyncio.run(body())


@pytest.mark.skipif(HARDWARE_URL is None, reason="set TELEOPD_TEST_MAVLINK_URL to run on a real autopilot")
def test_autopilot_contract_on_real_hardware() -> None:
    async def body() -> None:
        assert HARDWARE_URL is not None
        clock = MonotonicClock()
        await autopilot_contract(make_driver(HARDWARE_URL, clock), clock)

    asyncio.run(body())


def test_probe_on_the_px4_emulator_reports_px4_its_version_and_com_of_loss_t() -> None:
    from drivers.mavlink.probe import probe_autopilot_async

    async def body() -> dict[str, object]:
        emu = Px4Emulator(
            MonotonicClock(), None, com_of_loss_t_s=0.7, start_armed=True, start_position_m=(0.0, 0.0, 1.0)
        )
        await emu.start()
        try:
            return await probe_autopilot_async(emu.url_for_driver(), 3.0)
        finally:
            await emu.stop()

    info = asyncio.run(body())
    assert info["autopilot"] == "PX4" and info["vehicle_type"] == "QUADROTOR"
    assert (info["system_id"], info["component_id"]) == (1, 1)
    assert info["firmware_version"] == "1.14.3"
    assert info["offboard_loss_timeout_s"] == pytest.approx(0.7)
    assert info["mode"] == "POSCTL" and info["armed"] is True


def test_doctor_on_the_px4_emulator_passes_every_check() -> None:
    # given the emulator serving on a port; when teleopd doctor's autopilot checks run against it
    result: dict[str, Any] = {}

    async def serve_and_check() -> None:
        emu = Px4Emulator(MonotonicClock(), None, start_armed=True, start_position_m=(0.0, 0.0, 1.0))
        await emu.start()
        try:
            section = dict(load_raw().values["devices"]["autopilot"])
            section.update(driver="mavlink", url=emu.url_for_driver())
            settings = factory.parse_settings("autopilot", section, "devices.autopilot")
            # doctor_checks runs its own event loop (the CLI is synchronous): run it on a thread
            result["checks"] = await asyncio.to_thread(factory.doctor_checks, "autopilot", settings, None)
            result["commands"] = [c.command for c in emu.commands]
        finally:
            await emu.stop()

    asyncio.run(serve_and_check())
    checks = result["checks"]
    # then every link line is ok: PX4 found, v1.14.3, both failsafe params read, ATTITUDE and HIGHRES_IMU
    # streaming; the last line warns that this UDP link is unsigned (the emulator does not model signing)
    assert [level for _, level, _, _ in checks] == ["ok"] * 6 + ["warn"], checks
    assert checks[5][0] == "autopilot HIGHRES_IMU" and "250 Hz" in checks[5][2]
    assert checks[6][0] == "autopilot signing" and "signing_key_file" in checks[6][3]
    assert "PX4 QUADROTOR" in checks[0][2] and "1.14.3" in checks[1][2]
    assert "1 s offboard-loss" in checks[2][2] and "(Position)" in checks[3][2]
    # and it changed nothing: its only command was the request for AUTOPILOT_VERSION
    assert set(result["commands"]) <= {512}
