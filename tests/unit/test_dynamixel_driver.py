"""The Dynamixel driver against the wire-level emulator, through the real dynamixel-sdk on a pty.

Each test starts an emulator (drivers.emulators.dynamixel) on a fresh pseudo-terminal and the driver on
the monotonic clock; conditions are awaited with deadlines (no wall-clock sleeps for synchronisation).
The emulator runs on the test's event loop; the driver's SDK calls run on its worker thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import functools
import math
import os
import random
import re
import termios
import threading
import tty
from collections.abc import AsyncIterator, Awaitable, Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import serial  # type: ignore[import-untyped]

from drivers.dynamixel import bus as bus_module
from drivers.dynamixel import bus_cycle as bus_cycle_module
from drivers.dynamixel import bus_startup as bus_startup_module
from drivers.dynamixel import factory
from drivers.dynamixel.bus import CLOSE_TIMEOUT_S, DynamixelBus
from drivers.dynamixel.calibrate import CalibrationError, calibrate_haptic
from drivers.dynamixel.probe import format_servo_table, probe_servos
from drivers.dynamixel.sdk import Port, SdkLink, ServoStatus
from drivers.dynamixel.tables import (
    BUS_WATCHDOG,
    GOAL_POSITION,
    OPERATING_MODE,
    PRESENT_CURRENT,
    PRESENT_POSITION,
    RETURN_DELAY_TIME,
    TORQUE_ENABLE,
    ControlItem,
    supported_table,
)
from drivers.dynamixel.units import RAD_PER_COUNT
from drivers.emulators.dxl_servo import FirstOrderPlant, ServoDrive, ServoMotion
from drivers.emulators.dynamixel import DynamixelBusEmulator
from teleopd.clock import MonotonicClock, VirtualClock
from teleopd.config import load_raw
from teleopd.errors import DriverInitError, DriverIOError
from teleopd.messages import HealthState, ServoReading
from teleopd.wiring import RuntimeParams, load_params

HAPTIC = [(i, "XM430-W350") for i in range(1, 6)]
ARM = [(1, "XM540-W270"), (2, "XM430-W350"), (3, "XM430-W350")]
TABLE = supported_table("XM430-W350")
TEST_TIMEOUT_S = 30.0
TICK_S = 0.002
LENIENT = {"reply_timeout_s": 0.02, "read_wait_timeout_s": 0.05, "retry_period_s": 0.02}
"""Hot-loop timeouts for a shared, loaded test machine (the emulator shares this process): a late reply
must not pass for a fault. The defaults (4 ms) are for a real bus."""


@functools.cache
def base_params() -> RuntimeParams:
    return load_params([], [])


def settings_for(device: str, port: str, **changes: Any) -> Any:
    section = dict(load_raw().values["devices"][device])
    section.update(driver="dynamixel", port=port, **{**LENIENT, **changes})
    return factory.parse_settings(device, section, f"devices.{device}")


def run(coro: Awaitable[Any]) -> Any:
    async def main() -> Any:
        return await asyncio.wait_for(coro, TEST_TIMEOUT_S)

    return asyncio.run(main())


def item_value(emu: DynamixelBusEmulator, sid: int, name: str) -> int:
    item: ControlItem = TABLE.item(name)
    raw = int.from_bytes(emu.control_table(sid)[item.address : item.address + item.size], "little")
    return item.decode(raw)


@contextlib.asynccontextmanager
async def emulated(
    device: str = "haptic_bus",
    servos: Sequence[tuple[int, str]] = HAPTIC,
    start_rad: Sequence[float] | None = None,
    emulator_options: Mapping[str, Any] | None = None,
    open_bus: bool = True,
    port: str | None = None,
    clock: MonotonicClock | None = None,
    **changes: Any,
) -> AsyncIterator[tuple[DynamixelBusEmulator, DynamixelBus, MonotonicClock]]:
    """An emulator with a first-order plant starting at ``start_rad`` and a bus on it (opened); both on
    ``clock`` (default: a new MonotonicClock)."""
    clock = clock if clock is not None else MonotonicClock()
    plant = FirstOrderPlant(len(servos), list(start_rad) if start_rad is not None else None)
    emu = DynamixelBusEmulator(servos, clock, plant, **(emulator_options or {}))
    await emu.start()
    bus = factory.create(device, settings_for(device, port or emu.port_path, **changes), clock, base_params())
    try:
        if open_bus:
            await bus.open()
        yield emu, bus, clock
    finally:
        await bus.close()
        await emu.stop()


async def tick_until(
    bus: DynamixelBus,
    clock: MonotonicClock,
    done: Callable[[ServoReading], bool],
    goal: Sequence[float] | None = None,
    within_s: float = 3.0,
) -> ServoReading:
    """Run the read -> write loop at 500 Hz until ``done(reading)``; fail after ``within_s``."""
    deadline = clock.now() + within_s
    t = clock.now()
    while True:
        r = await bus.read()
        if goal is not None:
            await bus.write_goals(np.asarray(goal, dtype=np.float64))
        if done(r):
            return r
        assert clock.now() < deadline, f"condition not met within {within_s} s; health {bus.health()}"
        t += TICK_S
        await clock.sleep_until(t)


async def ticks(
    bus: DynamixelBus, clock: MonotonicClock, n: int, goal: Sequence[float] | None = None
) -> list[Any]:
    out = []
    for _ in range(n):
        out.append(await tick_until(bus, clock, lambda r: True, goal))
        await clock.sleep_until(clock.now() + TICK_S)
    return out


# ------------------------------------------------------------------------------------------------
# Start-up
# ------------------------------------------------------------------------------------------------
def test_open_configures_each_servo_and_enables_torque_at_the_present_position() -> None:
    async def body() -> None:
        start = [0.1, -0.2, 0.3, 0.0, 0.2]
        async with emulated(start_rad=start) as (emu, bus, _clock):
            assert bus.health().state is HealthState.OK
            for sid, q in zip(range(1, 6), start, strict=True):
                assert item_value(emu, sid, OPERATING_MODE) == 5, "current-based position mode"
                assert item_value(emu, sid, RETURN_DELAY_TIME) == 0
                assert item_value(emu, sid, TORQUE_ENABLE) == 1
                goal = item_value(emu, sid, GOAL_POSITION)
                assert abs(goal - (2048 + q / RAD_PER_COUNT)) <= 1, "goal = present: no lurch at torque on"
            r = await bus.read()
            assert r.valid
            np.testing.assert_allclose(r.position_rad, start, atol=RAD_PER_COUNT)
            assert bus.uses_fast_sync_read

    run(body())


def test_readings_and_goals_convert_through_sign_offset_and_model_units_on_both_models() -> None:
    async def body() -> None:
        # given the arm bus (XM540 + 2 x XM430) with joint 1 mirrored and offset
        async with emulated(
            "arm_bus", ARM, start_rad=[0.0, 0.1, 0.2], sign=[-1, 1, 1], offset_rad=[0.3, 0.0, 0.0]
        ) as (emu, bus, clock):
            r = await bus.read()
            # then joint = sign x servo + offset
            np.testing.assert_allclose(r.position_rad, [0.3, 0.1, 0.2], atol=RAD_PER_COUNT)
            # when goals are written
            goal = [0.25, 0.15, 0.3]
            r = await tick_until(
                bus, clock, lambda r: bool(np.all(np.abs(r.position_rad - goal) < 0.003)), goal
            )
            # then the servo's Goal Position is the inverse conversion
            expected = [
                2048 + (-(0.25 - 0.3)) / RAD_PER_COUNT,
                2048 + 0.15 / RAD_PER_COUNT,
                2048 + 0.3 / RAD_PER_COUNT,
            ]
            for sid, want in zip((1, 2, 3), expected, strict=True):
                assert abs(item_value(emu, sid, GOAL_POSITION) - want) <= 1
            # and effort = sign x Present Current x 2.69 mA x the model's torque constant
            kt = {1: 2.41, 2: 1.78, 3: 1.78}
            sign = {1: -1.0, 2: 1.0, 3: 1.0}
            await bus.write_goals(np.array([0.0, 0.0, 0.0]))  # moving: the plant draws current
            await clock.sleep_until(clock.now() + 0.01)
            r = await bus.read()
            for i, sid in enumerate((1, 2, 3)):
                current = item_value(emu, sid, PRESENT_CURRENT)
                assert r.effort_nm[i] == pytest.approx(sign[sid] * current * 0.00269 * kt[sid], abs=1e-9)
            assert np.any(r.effort_nm != 0.0)

    run(body())


def test_a_model_mismatch_fails_start_up_naming_the_id_the_expected_and_the_found_model() -> None:
    async def body() -> None:
        servos = [
            (1, "XM430-W350"),
            (2, "XM540-W270"),
            (3, "XM430-W350"),
            (4, "XM430-W350"),
            (5, "XM430-W350"),
        ]
        async with emulated(servos=servos, open_bus=False) as (emu, bus, _):
            with pytest.raises(DriverInitError) as info:
                await bus.open()
            text = str(info.value)
            assert "servo id 2 (j2) is XM540-W270 (model number 1120)" in text
            assert "expected XM430-W350 (model number 1020)" in text
            assert item_value(emu, 2, TORQUE_ENABLE) == 0, "no servo was touched"

    run(body())


def test_a_missing_servo_fails_start_up_naming_the_port_the_id_and_what_to_check() -> None:
    async def body() -> None:
        async with emulated(servos=HAPTIC[:4], open_bus=False, startup_tries=2) as (emu, bus, _):
            with pytest.raises(DriverInitError) as info:
                await bus.open()
            text = str(info.value)
            assert emu.port_path in text and "servo id 5 (gripper) did not answer 2 pings" in text
            assert "power" in text and "--scan-baud" in text
            assert bus.health().state is HealthState.LOST

    run(body())


def test_a_hardware_error_fails_start_up_unless_a_reboot_is_allowed() -> None:
    async def body() -> None:
        async with emulated(open_bus=False, emulator_options={"reboot_time_s": 0.1}) as (emu, bus, _):
            emu.set_fault(3, "hardware_error")
            with pytest.raises(
                DriverInitError, match=r"servo id 3 \(j3\) reports a hardware error: overload"
            ):
                await bus.open()
        async with emulated(
            open_bus=False, emulator_options={"reboot_time_s": 0.1}, reboot_on_hardware_error=True
        ) as (emu, bus, _):
            emu.set_fault(3, "hardware_error")
            await bus.open()
            assert bus.health().state is HealthState.OK
            assert item_value(emu, 3, TORQUE_ENABLE) == 1

    run(body())


def test_a_joint_outside_its_limits_at_start_up_fails_with_torque_off() -> None:
    async def body() -> None:
        async with emulated(start_rad=[0.0, 1.5, 0.0, 0.0, 0.0], open_bus=False) as (emu, bus, _):
            with pytest.raises(
                DriverInitError, match=r"servo id 2 \(j2\) is at 1.500 rad, outside its limits"
            ):
                await bus.open()
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 0 for sid in range(1, 6))

    run(body())


def test_fast_sync_read_falls_back_to_sync_read_on_firmware_without_it() -> None:
    async def body() -> None:
        async with emulated(emulator_options={"fast_read": False}) as (_emu, bus, clock):
            assert not bus.uses_fast_sync_read
            readings = await ticks(bus, clock, 20)
            assert all(r.valid for r in readings)
            assert bus.statistics().sync_reads >= 20
        async with emulated(
            emulator_options={"fast_read": False}, open_bus=False, fast_sync_read="always"
        ) as (
            _emu,
            bus,
            _,
        ):
            with pytest.raises(DriverInitError, match="FAST SYNC READ"):
                await bus.open()

    run(body())


def test_a_port_that_cannot_be_opened_fails_naming_it_and_the_dialout_group(tmp_path: Path) -> None:
    async def body() -> None:
        clock = MonotonicClock()
        missing = str(tmp_path / "ttyUSB9")
        bus = factory.create("haptic_bus", settings_for("haptic_bus", missing), clock, base_params())
        with pytest.raises(DriverInitError, match=r"cannot open .*ttyUSB9.*dialout"):
            await bus.open()
        await bus.close()
        assert bus.health().state is HealthState.LOST

    run(body())


def test_the_driver_refuses_a_virtual_clock() -> None:
    with pytest.raises(DriverInitError, match="needs the real clock"):
        factory.create("haptic_bus", settings_for("haptic_bus", "/dev/null"), VirtualClock(), base_params())


def test_a_high_usb_latency_timer_warns_or_fails_as_configured(monkeypatch: pytest.MonkeyPatch) -> None:
    # given an adapter whose latency timer reads 16 ms (the FTDI default)
    monkeypatch.setattr(bus_startup_module, "read_latency_timer_ms", lambda port: 16)

    async def body() -> None:
        async with emulated(open_bus=False, latency_timer_check="fail") as (_emu, bus, _):
            with pytest.raises(DriverInitError, match=r"latency timer is 16 ms.*echo 1 \| sudo tee"):
                await bus.open()
        async with emulated(latency_timer_check="warn") as (_emu, bus, _):
            assert bus.health().state is HealthState.OK  # it warns and widens its reply window

    run(body())


# ------------------------------------------------------------------------------------------------
# Hot loop: goals
# ------------------------------------------------------------------------------------------------
def test_goals_are_clamped_to_the_joint_limits_rate_limited_per_tick_and_never_nan() -> None:
    async def body() -> None:
        async with emulated() as (emu, bus, clock):
            await bus.read()
            # when a goal far beyond j1's limit (1.5708 rad) arrives with a NaN for j2
            await bus.write_goals(np.array([5.0, np.nan, 0.0, 0.0, 0.0]))
            await tick_until(bus, clock, lambda r: bus.statistics().goals_written >= 1)
            # then one tick moves j1's goal by at most 4.8 rad/s x 2 ms, and j2 keeps its last goal
            step = item_value(emu, 1, GOAL_POSITION) - 2048
            assert 0 < step * RAD_PER_COUNT <= 4.8 * TICK_S + RAD_PER_COUNT
            assert item_value(emu, 2, GOAL_POSITION) == 2048
            stats = bus.statistics()
            assert stats.nan_goals == 1 and stats.clamped_goals == 1 and stats.rate_limited_goals >= 1
            # and held long enough, j1's goal stops at its limit
            await tick_until(
                bus, clock, lambda r: abs(r.position_rad[0] - 1.5708) < 0.01, [5.0, 0, 0, 0, 0], within_s=3.0
            )
            assert abs(item_value(emu, 1, GOAL_POSITION) - (2048 + 1.5708 / RAD_PER_COUNT)) <= 1

    run(body())


# ------------------------------------------------------------------------------------------------
# Faults
# ------------------------------------------------------------------------------------------------
HOT_CYCLES = [
    pytest.param({"hot_cycle": "loop", "read_ahead": True}, id="loop-read-ahead"),
    pytest.param({"hot_cycle": "loop", "read_ahead": False}, id="loop"),
    pytest.param({"hot_cycle": "worker", "read_ahead": False}, id="worker"),
]
"""The three ways a healthy bus runs its hot cycle (devices.*.hot_cycle, read_ahead); faults must look
the same through each."""


@pytest.mark.parametrize("hot", HOT_CYCLES)
def test_a_servo_silent_for_one_second_degrades_then_faults_frees_the_haptic_device_and_recovers(
    hot: dict[str, Any],
) -> None:
    async def body() -> None:
        async with emulated(**hot) as (emu, bus, clock):
            home = [0.0] * 5
            await ticks(bus, clock, 10, home)
            t_silent = clock.now()
            emu.set_fault(3, "silent")
            # then: degraded, the others still read every tick (their ages stay small)
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.DEGRADED, home)
            r = await tick_until(bus, clock, lambda r: bus.reading_ages_s()[2] > 0.1, home)
            assert not r.valid
            ages = bus.reading_ages_s()
            assert max(ages[i] for i in (0, 1, 3, 4)) < 0.05, ages
            assert "servo id 3 (j3): timeout" in (bus.health().error or "")
            # then past fault_after_s: fault, and the haptic safe state: torque off on every servo
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.FAULT, home)

            # (the emulator shares this loop: it takes the broadcast off the pty at its next turn)
            def torque_is(value: int, ids: Sequence[int]) -> Callable[[ServoReading], bool]:
                return lambda r: all(item_value(emu, sid, TORQUE_ENABLE) == value for sid in ids)

            await tick_until(bus, clock, torque_is(0, (1, 2, 4, 5)), home, within_s=0.1)
            assert bus.health().state is HealthState.FAULT
            await tick_until(bus, clock, lambda r: clock.now() - t_silent >= 1.0, home)
            # when the servo answers again: back to ok, torque on at goal = present
            emu.set_fault(3, None)
            r = await tick_until(bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK, home)
            await tick_until(bus, clock, torque_is(1, range(1, 6)), home, within_s=0.1)
            assert max(bus.reading_ages_s()) < 0.05
            stats = bus.statistics()
            assert stats.faults == 1 and stats.recoveries >= 2 and stats.failures_by_servo[3] >= 1
            # Cut off for a second with torque on (it never heard the torque off), its Bus Watchdog had
            # tripped: the probe cleared it, and torque came back with it armed again (5 x 20 ms).
            assert stats.watchdog_trips >= 1 and item_value(emu, 3, BUS_WATCHDOG) == 5

    run(body())


@pytest.mark.parametrize("hot", HOT_CYCLES)
def test_a_read_no_servo_answers_blames_none_and_the_group_is_retried(hot: dict[str, Any]) -> None:
    # (a whole reply late or lost: on the emulator under load, or a USB hiccup. Blaming all five would
    # take them out of the group and probe them one at a time, which outlasts fault_after_s.)
    async def body() -> None:
        async with emulated(**hot) as (emu, bus, clock):
            home = [0.0] * 5
            await ticks(bus, clock, 10, home)
            fault_after_s = bus._settings.fault_after_s
            # Given every servo silent for half of fault_after_s,
            for sid in range(1, 6):
                emu.set_fault(sid, "silent")
            t0 = clock.now()
            seen: list[str] = []
            await tick_until(
                bus,
                clock,
                lambda r: seen.append(bus.health().error or "") or clock.now() - t0 > 0.5 * fault_after_s,
                home,
            )
            for sid in range(1, 6):
                emu.set_fault(sid, None)
            # then the bus was degraded with no servo blamed, never in fault,
            assert any("no servo answered the last read" in e for e in seen), seen[-3:]
            assert not any("timeout" in e for e in seen), [e for e in seen if "timeout" in e][:2]
            # and the next group read that gets through makes it ok again, no probe needed, no fault
            await tick_until(bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK, home)
            stats = bus.statistics()
            assert stats.silent_cycles >= 1 and stats.faults == 0
            assert sum(stats.failures_by_servo.values()) == 0

    run(body())


@pytest.mark.parametrize("hot", HOT_CYCLES)
def test_a_bus_silent_past_fault_after_s_faults_and_recovers_when_it_answers(hot: dict[str, Any]) -> None:
    async def body() -> None:
        async with emulated(**hot) as (emu, bus, clock):
            home = [0.0] * 5
            await ticks(bus, clock, 10, home)
            for sid in range(1, 6):
                emu.set_fault(sid, "silent")
            # Given the whole bus silent (unplugged, no power), then it goes to fault by the readings' age
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.FAULT, home)
            assert not (await bus.read()).valid
            for sid in range(1, 6):
                emu.set_fault(sid, None)
            # and when the servos answer again it resumes: ok, torque on
            await tick_until(bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK, home)
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 1 for sid in range(1, 6))
            assert bus.statistics().faults == 1

    run(body())


def test_the_arm_bus_holds_its_last_goal_in_fault_and_keeps_torque_on() -> None:
    async def body() -> None:
        async with emulated("arm_bus", ARM) as (emu, bus, clock):
            goal = [0.1, 0.1, 0.1]
            await tick_until(bus, clock, lambda r: bool(np.all(np.abs(r.position_rad - goal) < 0.003)), goal)
            emu.set_fault(3, "silent")
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.FAULT, [0.5, 0.5, 0.5])
            held = [item_value(emu, sid, GOAL_POSITION) for sid in (1, 2)]
            # new goals are not sent in fault: the arm keeps its last goal with torque on
            await ticks(bus, clock, 10, [0.5, 0.5, 0.5])
            assert [item_value(emu, sid, GOAL_POSITION) for sid in (1, 2)] == held
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 1 for sid in (1, 2))
            assert bus.statistics().goals_held >= 10
            emu.set_fault(3, None)
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.OK, [0.5, 0.5, 0.5])
            await tick_until(bus, clock, lambda r: r.position_rad[0] > 0.2, [0.5, 0.5, 0.5])

    run(body())


@pytest.mark.parametrize("hot", HOT_CYCLES)
def test_crc_errors_mark_only_that_servo_stale_and_it_recovers_when_they_stop(hot: dict[str, Any]) -> None:
    async def body() -> None:
        async with emulated(**hot) as (emu, bus, clock):
            await ticks(bus, clock, 5)
            emu.set_fault(1, "crc")
            await tick_until(bus, clock, lambda r: "servo id 1 (j1): crc" in (bus.health().error or ""))
            r = await tick_until(bus, clock, lambda r: bus.reading_ages_s()[0] > 0.05)
            assert max(bus.reading_ages_s()[1:]) < 0.05, "the other four keep being read"
            assert not r.valid
            emu.set_fault(1, None)
            await tick_until(bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK)

    run(body())


@pytest.mark.parametrize("hot", HOT_CYCLES)
def test_a_healthy_bus_cycles_on_the_event_loop_a_degraded_one_on_its_worker(hot: dict[str, Any]) -> None:
    async def body() -> None:
        async with emulated(**hot) as (emu, bus, clock):
            # given a healthy bus: every cycle is direct (on the loop) unless hot_cycle is worker
            await ticks(bus, clock, 20, [0.0] * 5)
            s0 = bus.statistics()
            if hot["hot_cycle"] == "loop":
                assert s0.direct_cycles >= 20 and s0.cycles - s0.direct_cycles <= 1, s0
            else:
                assert s0.direct_cycles == 0 and s0.cycles >= 20
            # when a servo goes silent: cycles move to the worker, which probes it
            emu.set_fault(2, "silent")
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.DEGRADED, [0.0] * 5)
            await ticks(bus, clock, 10, [0.0] * 5)
            s1 = bus.statistics()
            assert s1.cycles - s0.cycles >= 10
            assert s1.direct_cycles - s0.direct_cycles <= 2, "a degraded bus cycles on its worker"
            assert s1.probes > s0.probes
            # then when it answers again the bus is ok and (hot_cycle loop) cycles return to the loop
            emu.set_fault(2, None)
            await tick_until(
                bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK, [0.0] * 5
            )
            await ticks(bus, clock, 10, [0.0] * 5)
            s2 = bus.statistics()
            # (a cycle may still meet the worker busy with its upkeep and run there: most, not all)
            expected_direct = 7 if hot["hot_cycle"] == "loop" else 0
            assert s2.direct_cycles - s1.direct_cycles >= expected_direct

    run(body())


@pytest.mark.parametrize("read_ahead", [True, False])
def test_a_read_after_a_goal_write_is_taken_after_that_write(read_ahead: bool) -> None:
    async def body() -> None:
        async with emulated(hot_cycle="loop", read_ahead=read_ahead) as (_emu, bus, clock):
            await ticks(bus, clock, 5, [0.0] * 5)
            for _ in range(20):
                # when goals are written, then read (the daemon's order across two ticks)
                t_write = clock.now()
                await bus.write_goals(np.zeros(5))
                await clock.sleep_until(clock.now() + TICK_S)
                r = await bus.read()
                # then the reading was taken after the write (its stamp is the exchange's midpoint)
                assert r.valid and t_write <= r.stamp_s <= clock.now()
            # and a read-ahead nobody consumed is superseded by the next write, never returned stale
            # (a goal within one tick's rate limit, reached by the plant within the 0.3 s wait)
            await bus.write_goals(np.full(5, 0.005))
            await clock.sleep_until(clock.now() + 0.3)
            t_write = clock.now()
            await bus.write_goals(np.full(5, 0.005))
            r = await bus.read()
            assert r.stamp_s >= t_write
            assert np.all(np.abs(r.position_rad - 0.005) < 0.002), r.position_rad

    run(body())


def test_a_hardware_error_at_run_time_is_stale_named_and_cleared_by_a_reboot_when_allowed() -> None:
    async def body() -> None:
        async with emulated(emulator_options={"reboot_time_s": 0.05}, fault_after_s=5.0) as (emu, bus, clock):
            await ticks(bus, clock, 5)
            emu.set_fault(4, "hardware_error")
            await tick_until(bus, clock, lambda r: "overload" in (bus.health().error or ""))
            assert bus.health().state is HealthState.DEGRADED
            assert "servo id 4 (j4): hardware error (overload)" in (bus.health().error or "")
        async with emulated(
            emulator_options={"reboot_time_s": 0.05}, reboot_on_hardware_error=True, fault_after_s=5.0
        ) as (emu, bus, clock):
            await ticks(bus, clock, 5)
            emu.set_fault(4, "hardware_error")
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.DEGRADED)
            await tick_until(
                bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK, within_s=5.0
            )
            assert item_value(emu, 4, TORQUE_ENABLE) == 1, "rebooted and restored"

    run(body())


class GarbageRelay:
    """A pty between the driver and the emulator, forwarding both ways, adding garbage toward the driver."""

    def __init__(self, emulator_path: str, seed: int = 0) -> None:
        self._rng = random.Random(seed)
        self.garbage = False
        self.injected = 0
        master, slave = os.openpty()
        tty.setraw(slave)
        self._master, self._slave = master, slave
        self.path = os.ttyname(slave)
        self._emu = os.open(emulator_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self._emu)
        os.set_blocking(master, False)
        loop = asyncio.get_running_loop()
        loop.add_reader(master, self._from_driver)
        loop.add_reader(self._emu, self._from_emulator)
        self._loop = loop

    def _from_driver(self) -> None:
        with contextlib.suppress(BlockingIOError):
            os.write(self._emu, os.read(self._master, 4096))

    def _from_emulator(self) -> None:
        try:
            data = os.read(self._emu, 4096)
        except BlockingIOError:
            return
        if self.garbage:
            noise = bytes(self._rng.getrandbits(8) for _ in range(self._rng.randint(1, 12)))
            self.injected += len(noise)
            data = noise + data
        with contextlib.suppress(BlockingIOError):
            os.write(self._master, data)

    def close(self) -> None:
        self._loop.remove_reader(self._master)
        self._loop.remove_reader(self._emu)
        for fd in (self._master, self._slave, self._emu):
            with contextlib.suppress(OSError):
                os.close(fd)


def test_a_garbage_byte_stream_is_dropped_and_the_loop_keeps_reading() -> None:
    async def body() -> None:
        clock = MonotonicClock()
        emu = DynamixelBusEmulator(HAPTIC, clock, FirstOrderPlant(5), check_baud=False)
        await emu.start()
        relay = GarbageRelay(emu.port_path)
        bus = factory.create("haptic_bus", settings_for("haptic_bus", relay.path), clock, base_params())
        try:
            await bus.open()
            # when noise precedes the servos' replies for a while
            relay.garbage = True
            readings = await ticks(bus, clock, 150, [0.0] * 5)
            assert relay.injected > 0
            assert sum(r.valid for r in readings) > 0, "reads keep succeeding through the noise"
            # then once the line is clean every servo is read again
            relay.garbage = False
            await tick_until(bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK)
        finally:
            await bus.close()
            relay.close()
            await emu.stop()

    run(body())


def test_open_on_a_line_of_pure_noise_fails_cleanly() -> None:
    async def body() -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        rng = random.Random(1)
        loop = asyncio.get_running_loop()
        stop = asyncio.Event()

        async def noise() -> None:
            while not stop.is_set():
                with contextlib.suppress(BlockingIOError):
                    os.write(master, bytes(rng.getrandbits(8) for _ in range(64)))
                await asyncio.sleep(0.001)
                with contextlib.suppress(BlockingIOError):
                    os.read(master, 4096)  # drain what the driver sends

        task = loop.create_task(noise())
        clock = MonotonicClock()
        bus = factory.create(
            "haptic_bus", settings_for("haptic_bus", os.ttyname(slave), startup_tries=1), clock, base_params()
        )
        try:
            with pytest.raises(DriverInitError, match="did not answer"):
                await bus.open()
        finally:
            stop.set()
            await task
            await bus.close()
            os.close(master)
            os.close(slave)

    run(body())


# ------------------------------------------------------------------------------------------------
# Stop
# ------------------------------------------------------------------------------------------------
def test_close_applies_the_stop_state_and_is_idempotent() -> None:
    async def body() -> None:
        async with emulated() as (emu, bus, clock):
            await ticks(bus, clock, 5)
            await bus.close()
            await bus.close()
            assert bus.health().state is HealthState.LOST
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 0 for sid in range(1, 6)), "haptic: torque off"
            r = await bus.read()  # after close: the last reading, never an exception
            assert r.position_rad.shape == (5,)
            await bus.write_goals(np.zeros(5))
        async with emulated("arm_bus", ARM) as (emu, bus, clock):
            await ticks(bus, clock, 5)
            await bus.close()
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 1 for sid in (1, 2, 3)), "arm: holds"

    run(body())


def test_a_close_the_worker_cannot_finish_still_turns_the_haptic_torque_off_from_the_loop() -> None:
    # (CI once saw a close time out with torque left on: the worker never ran its stop job.)
    async def body() -> None:
        async with emulated() as (emu, bus, clock):
            await ticks(bus, clock, 5)
            stuck = threading.Event()
            worker = bus._worker
            assert worker is not None
            worker.post(stuck.wait, 10.0)  # a job that holds the port lock past CLOSE_TIMEOUT_S
            try:
                t0 = clock.now()
                await bus.close()
                assert clock.now() - t0 < CLOSE_TIMEOUT_S + 0.4, "close returned within its budget"
                deadline = clock.now() + 2.0
                while clock.now() < deadline and any(
                    item_value(emu, sid, TORQUE_ENABLE) for sid in range(1, 6)
                ):
                    await asyncio.sleep(0.01)
                torque = [item_value(emu, sid, TORQUE_ENABLE) for sid in range(1, 6)]
            finally:
                stuck.set()
            assert torque == [0, 0, 0, 0, 0], "the person is free although the worker never ran the stop"
            assert bus.health().state is HealthState.LOST

    run(body())


def test_set_torque_off_and_on_restarts_from_the_present_position() -> None:
    async def body() -> None:
        async with emulated(start_rad=[0.2, 0.0, 0.0, 0.0, 0.0]) as (emu, bus, _clock):
            await bus.set_torque(False)
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 0 for sid in range(1, 6))
            await bus.set_torque(True)
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 1 for sid in range(1, 6))
            assert abs(item_value(emu, 1, GOAL_POSITION) - (2048 + 0.2 / RAD_PER_COUNT)) <= 1
            r = await bus.read()
            assert r.valid

    run(body())


# ------------------------------------------------------------------------------------------------
# Bus Watchdog
# ------------------------------------------------------------------------------------------------
class StoppableClock(MonotonicClock):
    """The monotonic clock, plus :meth:`stop_process_for`: time jumps ahead while nothing runs, as a
    process stopped by SIGSTOP (or hung) and continued sees it. Real to the driver (not virtual)."""

    def __init__(self) -> None:
        super().__init__()
        self._stopped_s = 0.0

    def now(self) -> float:
        return super().now() + self._stopped_s

    def stop_process_for(self, seconds: float) -> None:
        self._stopped_s += seconds


async def until_true(done: Callable[[], bool], within_s: float = 2.0) -> None:
    """Let the loop run (the emulator's timers) until ``done()``; fail after ``within_s``."""
    deadline = asyncio.get_running_loop().time() + within_s
    while not done():
        assert asyncio.get_running_loop().time() < deadline, "condition not met"
        await asyncio.sleep(0.005)


def test_start_up_clears_a_tripped_bus_watchdog_and_arms_it_once_torque_is_on() -> None:
    async def body() -> None:
        # Given servos left by an earlier run with torque on and their Bus Watchdog tripped (goal writes
        # refused until it is written 0),
        preset = {"Operating Mode": 5, "Torque Enable": 1, "Bus Watchdog": 0xFF}
        async with emulated(emulator_options={"preset": preset}) as (emu, bus, _clock):
            # when the haptic bus starts (bus_watchdog_s 0.1 by default), then it came up, torque on,
            # and every servo's watchdog is armed at 5 x 20 ms.
            assert bus.health().state is HealthState.OK
            for sid in range(1, 6):
                assert item_value(emu, sid, TORQUE_ENABLE) == 1
                assert item_value(emu, sid, BUS_WATCHDOG) == 5
            assert bus.goal_restarts == 0

    run(body())


def test_a_bus_watchdog_on_firmware_without_it_fails_start_up_and_off_leaves_the_register_alone() -> None:
    async def body() -> None:
        # Given servos with firmware 37 (the e-Manual: Bus Watchdog from v38),
        old: dict[str, Any] = {"firmware_version": 37}
        # when the haptic bus would arm it, then start-up fails naming the firmware, the key and the fixes;
        async with emulated(emulator_options=old, open_bus=False) as (_emu, bus, _clock):
            with pytest.raises(DriverInitError) as info:
                await bus.open()
        text = str(info.value)
        assert "servo id 1: firmware 37" in text and "devices.haptic_bus.bus_watchdog_s: 0" in text
        assert "firmware 38 or later" in text
        # with it off, the bus starts and never writes the register (100 as found stays 100).
        old["preset"] = {"Bus Watchdog": 100}
        async with emulated(emulator_options=old, bus_watchdog_s=0) as (emu, bus, _clock):
            assert bus.health().state is HealthState.OK
            assert all(item_value(emu, sid, BUS_WATCHDOG) == 100 for sid in range(1, 6))

    run(body())


def test_a_bus_silent_longer_than_its_watchdog_is_re_armed_when_it_answers_again() -> None:
    async def body() -> None:
        # (a cable or adapter hiccup: the driver keeps sending, nothing reaches the servos, no servo is
        # blamed; fault_after_s is raised so that the bus does not reach its fault and torque-on path)
        async with emulated(fault_after_s=2.0) as (emu, bus, clock):
            r = await tick_until(bus, clock, lambda r: r.valid)
            home = r.position_rad.copy()
            await ticks(bus, clock, 10, home)
            # Given the whole bus silent for 0.15 s, longer than its 0.1 s watchdog,
            for sid in range(1, 6):
                emu.set_fault(sid, "silent")
            t_silent = clock.now()
            await tick_until(bus, clock, lambda r: clock.now() - t_silent > 0.15, home)
            assert all(emu.servo(sid).table[98] == 0xFF for sid in range(1, 6))
            # when it answers again, then every servo is cleared and armed again, goals restart there.
            for sid in range(1, 6):
                emu.set_fault(sid, None)
            armed = lambda r: r.valid and all(item_value(emu, i, BUS_WATCHDOG) == 5 for i in range(1, 6))  # noqa: E731
            await tick_until(bus, clock, armed, home)
            assert bus.statistics().watchdog_trips == 5 and bus.statistics().faults == 0
            assert bus.goal_restarts >= 1

    run(body())


def test_after_a_stall_the_servos_hold_and_on_resume_the_goals_restart_from_the_present_position() -> None:
    async def body() -> None:
        clock = StoppableClock()
        async with emulated(clock=clock) as (emu, bus, _clock):
            # Given the daemon driving joint 1 toward a goal 1 rad away (rate-limited: it is on its way),
            r = await tick_until(bus, clock, lambda r: r.valid)
            goal = r.position_rad.copy()
            goal[0] += 1.0
            await ticks(bus, clock, 20, goal)
            # when the daemon stops for 0.3 s (nothing is sent: SIGSTOP, a hang),
            clock.stop_process_for(0.3)
            # then every servo's watchdog trips: it holds where it was 0.1 s after the last packet and
            # refuses goals.
            await until_true(lambda: all(emu.servo(sid).table[98] == 0xFF for sid in range(1, 6)))
            held = item_value(emu, 1, GOAL_POSITION)
            assert abs(item_value(emu, 1, "Present Position") - held) <= 1
            assert emu.servo(1).check_write(116, (held + 100).to_bytes(4, "little"))[0] == 4  # range error
            # When it resumes, its first reading restarts the goal stream: each watchdog cleared and
            # armed again, Goal Position = the present position, the restart counted,
            restarts = bus.goal_restarts
            r = await tick_until(bus, clock, lambda r: bus.goal_restarts > restarts and r.valid)
            assert all(item_value(emu, sid, BUS_WATCHDOG) == 5 for sid in range(1, 6))
            assert item_value(emu, 1, GOAL_POSITION) == held
            assert abs(r.position_rad[0] - (held - 2048) * RAD_PER_COUNT) < 2 * RAD_PER_COUNT
            stats = bus.statistics()
            assert stats.watchdog_trips == 5 and stats.watchdog_checks >= 1 and stats.goal_restarts >= 1
            # and the stale goal computed before the stall is accepted again but only one rate-limited
            # step from where the servo held (4.8 rad/s x 2 ms = 6.3 counts), not the 0.8 rad left.
            await bus.write_goals(goal)
            await bus.read()
            step = item_value(emu, 1, GOAL_POSITION) - held
            assert 0 < step <= 7, step

    run(body())


# ------------------------------------------------------------------------------------------------
# Probe (read only) and calibration
# ------------------------------------------------------------------------------------------------
CONFIG_END = 116
"""Control-table bytes below Goal Position's end hold configuration and goals: a probe must not change
them (the present values above change as the servos move)."""


def test_probe_finds_every_servo_and_describes_it_without_writing() -> None:
    async def body() -> None:
        async with emulated(start_rad=[0.0, math.pi / 2, 0.0, 0.0, 0.0], open_bus=False) as (emu, _bus, _):
            before = {sid: emu.control_table(sid)[:CONFIG_END] for sid in range(1, 6)}
            loop = asyncio.get_running_loop()
            rows = await loop.run_in_executor(None, probe_servos, emu.port_path, 4_000_000, None, False)
            assert [r["id"] for r in rows] == [1, 2, 3, 4, 5]
            row = rows[1]
            assert row["model_number"] == 1020 and row["model_name"] == "XM430-W350"
            assert row["operating_mode"] == "position" and row["torque_enabled"] is False
            assert row["present_position_rad"] == pytest.approx(math.pi / 2, abs=RAD_PER_COUNT)
            assert row["hardware_error"] == [] and row["baud_rate"] == 4_000_000
            assert isinstance(row["firmware_version"], int)
            assert {sid: emu.control_table(sid)[:CONFIG_END] for sid in range(1, 6)} == before, "read only"
            table = format_servo_table(rows)
            assert table.splitlines()[0].startswith("id  model")
            assert len(table.splitlines()) == 6 and "XM430-W350" in table and "+1.5708" in table
            # and with ids, only those are pinged
            rows = await loop.run_in_executor(None, probe_servos, emu.port_path, None, [2, 4, 9], False)
            assert [r["id"] for r in rows] == [2, 4]

    run(body())


def test_probe_scans_baud_rates_factory_rate_first_and_names_hardware_errors() -> None:
    async def body() -> None:
        loop = asyncio.get_running_loop()
        async with emulated(open_bus=False, emulator_options={"baud_rate": 57_600}) as (emu, _bus, _):
            emu.set_fault(2, "hardware_error")
            rows = await loop.run_in_executor(None, probe_servos, emu.port_path, None, [1, 2], True)
            assert [(r["id"], r["baud_rate"]) for r in rows][:2] == [(1, 57_600), (2, 57_600)]
            assert rows[1]["hardware_error"] == ["overload"]

    run(body())


def test_probe_says_what_to_check_when_nothing_answers() -> None:
    async def body() -> None:
        master, slave = os.openpty()  # a line with nothing on it
        tty.setraw(slave)
        try:
            loop = asyncio.get_running_loop()
            with pytest.raises(DriverInitError, match=r"no servo answered ids \[1, 2\].*power.*--scan-baud"):
                await loop.run_in_executor(None, probe_servos, os.ttyname(slave), None, [1, 2], False)
            with pytest.raises(DriverInitError, match=r"cannot open .*dialout"):
                await loop.run_in_executor(None, probe_servos, "/dev/ttyUSB_absent", None, None, False)
        finally:
            os.close(master)
            os.close(slave)

    run(body())


class HandPlant:
    """Servos moved by hand (the test sets the positions); no motor (calibration runs torque off)."""

    def __init__(self, n: int) -> None:
        self.position_rad = [0.0] * n

    def observe(self, now_s: float) -> list[ServoMotion]:
        return [ServoMotion(q, 0.0, 0.0) for q in self.position_rad]

    def command(self, now_s: float, drives: Sequence[ServoDrive]) -> None:
        pass


def test_calibration_records_each_joints_range_and_the_home_pose_with_torque_off() -> None:
    async def body() -> None:
        clock = MonotonicClock()
        hand = HandPlant(5)
        emu = DynamixelBusEmulator(HAPTIC, clock, hand)
        await emu.start()
        settings = settings_for("haptic_bus", emu.port_path, sign=[1, -1, 1, 1, 1])
        lows, highs, home = (
            [-1.0, -0.8, -0.9, -1.2, 0.0],
            [1.1, 0.9, 0.7, 1.3, 0.8],
            [0.1, 0.2, -0.1, 0.0, 0.05],
        )

        def seen_by_sampler() -> None:
            # the calibration samples with one sync read per sample: wait for a few more
            target = emu.stats.packets + 3
            deadline = clock.now() + 5.0
            while emu.stats.packets < target:
                assert clock.now() < deadline, "the calibration stopped sampling"
                threading.Event().wait(0.002)

        def wait_for_range() -> None:
            for pose in (lows, highs):
                hand.position_rad = [s * q for s, q in zip(settings.sign, pose, strict=True)]
                seen_by_sampler()

        def wait_for_home() -> None:
            hand.position_rad = [s * q for s, q in zip(settings.sign, home, strict=True)]

        try:
            overlay = await asyncio.get_running_loop().run_in_executor(
                None, calibrate_haptic, settings, wait_for_range, wait_for_home, clock
            )
            cal = overlay["devices"]["haptic_bus"]["calibration"]
            np.testing.assert_allclose(cal["joint_min_rad"], lows, atol=RAD_PER_COUNT)
            np.testing.assert_allclose(cal["joint_max_rad"], highs, atol=RAD_PER_COUNT)
            np.testing.assert_allclose(cal["home_rad"], home, atol=RAD_PER_COUNT)
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 0 for sid in range(1, 6))
            # and the overlay is a valid config for the driver
            s = settings_for("haptic_bus", emu.port_path, calibration=cal)
            assert s.calibration.home_rad == tuple(cal["home_rad"])
            # a joint left where it was fails the calibration
            with pytest.raises(CalibrationError, match=r"servo id 5 \(gripper\) moved only 0.000 rad"):
                await asyncio.get_running_loop().run_in_executor(
                    None,
                    calibrate_haptic,
                    settings,
                    lambda: hand.position_rad.__setitem__(0, 0.5),
                    lambda: None,
                    clock,
                )
        finally:
            await emu.stop()

    run(body())


class TorqueWatchingPlant(FirstOrderPlant):
    """Records whether any servo was ever commanded with torque off."""

    def __init__(self, n: int) -> None:
        super().__init__(n)
        self.torque_off_seen = False

    def command(self, now_s: float, drives: Sequence[Any]) -> None:
        self.torque_off_seen |= not all(d.torque_enabled for d in drives)
        super().command(now_s, drives)


@pytest.mark.parametrize("configured", [True, False])
def test_servos_configured_by_an_earlier_run_keep_their_torque_through_start_up(configured: bool) -> None:
    # given servos left in current-based position mode with teleopd's Return Delay Time, current limits
    # and torque on (a daemon restart), or factory servos
    settings = settings_for("haptic_bus", "/dev/null")
    current = [round(a / 0.00269) for a in settings.current_limit_a]
    preset = (
        {"Operating Mode": 5, "Return Delay Time": 0, "Current Limit": current, "Torque Enable": 1}
        if configured
        else {"Torque Enable": 1}
    )

    async def body() -> bool:
        clock = MonotonicClock()
        plant = TorqueWatchingPlant(5)
        emu = DynamixelBusEmulator(HAPTIC, clock, plant, preset=preset)
        await emu.start()
        bus = factory.create("haptic_bus", settings_for("haptic_bus", emu.port_path), clock, base_params())
        try:
            await bus.open()  # when the driver starts on them
            assert all(item_value(emu, sid, TORQUE_ENABLE) == 1 for sid in range(1, 6))
            return plant.torque_off_seen
        finally:
            await bus.close()
            await emu.stop()

    # then a configured device is never let go; a factory one must be (its EEPROM needs torque off)
    assert run(body()) is (not configured)


# ------------------------------------------------------------------------------------------------
# Port errors: whatever the serial stack raises becomes a bus fault, never an escape (issue 13 item 7)
# ------------------------------------------------------------------------------------------------
def _serial_exception_from(number: int) -> serial.SerialException:
    """As pyserial raises it: ``SerialException("write failed: ...")`` inside ``except OSError``."""
    try:
        raise OSError(number, os.strerror(number))
    except OSError as cause:
        try:
            raise serial.SerialException(f"write failed: {cause}")
        except serial.SerialException as exc:
            return exc


PORT_ERRORS = [
    pytest.param(lambda: termios.error(errno.EIO, "Input/output error"), "EIO (errno 5)", id="termios-EIO"),
    pytest.param(lambda: _serial_exception_from(errno.EIO), "EIO (errno 5)", id="serial-EIO"),
    pytest.param(
        lambda: serial.SerialTimeoutException("Write timeout"), "SerialTimeoutException", id="timeout"
    ),
    pytest.param(lambda: OSError(errno.EIO, "Input/output error"), "EIO (errno 5)", id="EIO"),
    pytest.param(lambda: OSError(errno.ENXIO, "No such device or address"), "ENXIO (errno 6)", id="ENXIO"),
    pytest.param(lambda: OSError(errno.EBADF, "Bad file descriptor"), "EBADF (errno 9)", id="EBADF"),
    pytest.param(lambda: OSError(errno.ENODEV, "No such device"), "ENODEV (errno 19)", id="ENODEV"),
    pytest.param(lambda: OSError(errno.EAGAIN, "Resource temporarily unavailable"), "EAGAIN", id="EAGAIN"),
]
"""Each kind of error pyserial (3.5) or the OS raises for a failing port, and how its message names it.
termios.error is what an unplugged adapter (or a revoked pty) raises first: dynamixel-sdk flushes the
input buffer (tcflush) before every instruction, and pyserial does not wrap termios.error."""

PORT_HOOKS = ["clearPort", "writePort", "readPort"]
"""Where the SDK touches the port in every exchange: the input flush, the write, the read."""

_LINK_CALLS: dict[str, Callable[[Any], Any]] = {
    "ping": lambda link: link.ping(1),
    "broadcast ping": lambda link: link.broadcast_ping(),
    "reading Present Position": lambda link: link.read(1, TABLE.item(PRESENT_POSITION), tries=2),
    "writing Goal Position": lambda link: link.write(1, TABLE.item(GOAL_POSITION), 2048, tries=2),
    "reboot": lambda link: link.reboot(1),
    "reading 5 bytes at 64": lambda link: link.read_block(1, 64, 5, 0.001),
    "sync read": lambda link: link.sync_read([1, 2], 126, 10),
    "fast sync read": lambda link: link.fast_sync_read([1, 2], 126, 10),
    "sync write": lambda link: link.sync_write(116, 4, [1, 0, 8, 0, 0], 1),
}
"""One call of every kind the bus makes, keyed by the operation its port error names. ping, broadcast
ping, read and write raise; reboot and the group calls never raise (they report ``"port"``)."""

_RAISING = {"ping", "broadcast ping", "reading Present Position", "writing Goal Position"}


@pytest.fixture
def bare_pty() -> Iterator[str]:
    """A pty with nobody on the master side (writes are buffered, reads find nothing)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        yield os.ttyname(slave)
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize("operation", list(_LINK_CALLS))
@pytest.mark.parametrize("hook", PORT_HOOKS)
@pytest.mark.parametrize(("make_error", "named"), PORT_ERRORS)
def test_every_serial_error_on_every_sdk_call_is_a_driver_io_error_naming_port_operation_and_errno(
    bare_pty: str, operation: str, hook: str, make_error: Callable[[], BaseException], named: str
) -> None:
    if hook == "readPort" and operation == "sync write":
        pytest.skip("a broadcast SYNC WRITE reads nothing back")
    link = SdkLink("haptic_bus", bare_pty, 1_000_000, MonotonicClock(), 0.001)
    link.open()
    try:
        # Given a port whose input flush, write or read fails with this kind of error
        def fail(*_: Any) -> Any:
            raise make_error()

        setattr(link.port, hook, fail)
        call = _LINK_CALLS[operation]
        # when the bus calls the SDK through the wrapper
        if operation in _RAISING:
            with pytest.raises(DriverIOError) as caught:
                call(link)
            error: BaseException | None = caught.value
        else:
            outcome = call(link)
            # then the call reports the port failed, without raising
            if operation.endswith("sync read") and outcome is not None:
                assert {s.failure for s in outcome} == {"port"}
            assert outcome in (None, False) or isinstance(outcome, (list, ServoStatus))
            if isinstance(outcome, ServoStatus):
                assert outcome.failure == "port"
            error = link.last_port_error
        # then a DriverIOError names the port, the operation and the errno, and the port is free again
        assert isinstance(error, DriverIOError)
        assert f"haptic_bus: {bare_pty}" in str(error) and operation in str(error), str(error)
        assert named in str(error), str(error)
        assert link.port.is_using is False, "the SDK would answer COMM_PORT_BUSY forever"
    finally:
        link.close()


@pytest.mark.parametrize(("make_error", "named"), PORT_ERRORS)
def test_a_serial_error_opening_the_port_fails_start_up_naming_the_port_and_errno(
    bare_pty: str, make_error: Callable[[], BaseException], named: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Given the port's set-up (open, termios attributes, the first input flush) failing with this error
    def fail(*_: Any) -> Any:
        raise make_error()

    monkeypatch.setattr(Port, "setBaudRate", fail)
    link = SdkLink("haptic_bus", bare_pty, 1_000_000, MonotonicClock(), 0.001)
    # then open fails with a DriverInitError naming the port and the errno, and reopen says False
    with pytest.raises(DriverInitError, match=rf"cannot open {bare_pty}: {re.escape(named)}"):
        link.open()
    assert link.reopen() is False
    assert link.last_port_error is not None and named in str(link.last_port_error)
    link.close()  # never raises


@pytest.mark.parametrize(("make_error", "named"), PORT_ERRORS)
def test_a_serial_error_closing_the_port_is_swallowed(
    bare_pty: str, make_error: Callable[[], BaseException], named: str
) -> None:
    link = SdkLink("haptic_bus", bare_pty, 1_000_000, MonotonicClock(), 0.001)
    link.open()
    ser = link.port.ser
    real_close = ser.close

    def fail() -> None:
        real_close()
        raise make_error()

    ser.close = fail
    link.close()  # then it never raises
    link.close()
    assert not link.is_open


def _inject(bus: DynamixelBus, make_error: Callable[[], BaseException]) -> Callable[[], None]:
    """Make every SDK exchange of the bus's port fail (flush, write, raw goal write), and every direct
    exchange on the loop (os.write / os.read of bus.py); returns the undo."""
    link = bus._link
    assert link is not None
    port = link.port

    def fail(*_: Any) -> Any:
        raise make_error()

    def os_error() -> OSError:  # (os.read / os.write raise only OSError)
        exc = make_error()
        return exc if isinstance(exc, OSError) else OSError(errno.EIO, "Input/output error")

    saved = {name: port.__dict__.get(name) for name in ("clearPort", "writePort")}
    for name in saved:
        setattr(port, name, fail)
    real_os = bus_module.os

    class FailingOs:
        def __getattr__(self, name: str) -> Any:
            return getattr(real_os, name)

        @staticmethod
        def write(fd: int, data: bytes) -> int:
            raise os_error()

        @staticmethod
        def read(fd: int, n: int) -> bytes:
            raise os_error()

    ser = port.ser
    real_write = ser.write
    ser.write = fail
    bus_module.os = FailingOs()  # type: ignore[assignment]
    bus_cycle_module.os = FailingOs()  # type: ignore[assignment]

    def undo() -> None:
        bus_module.os = real_os
        bus_cycle_module.os = real_os
        for name, value in saved.items():
            if value is None:
                port.__dict__.pop(name, None)
            else:
                setattr(port, name, value)
        ser.write = real_write

    return undo


@pytest.mark.parametrize("hot", HOT_CYCLES)
@pytest.mark.parametrize("faulted_first", [False, True], ids=["healthy", "already-faulted"])
@pytest.mark.parametrize(("make_error", "named"), PORT_ERRORS)
def test_a_serial_error_on_a_healthy_or_an_already_faulted_bus_is_a_fault_never_an_escape(
    hot: dict[str, Any], faulted_first: bool, make_error: Callable[[], BaseException], named: str
) -> None:
    async def body() -> None:
        async with emulated(**hot) as (emu, bus, clock):
            home = [0.0] * 5
            await ticks(bus, clock, 10, home)
            if faulted_first:
                # Given a bus already in fault (a servo silent past fault_after_s: the safe state applies)
                emu.set_fault(3, "silent")
                await tick_until(bus, clock, lambda r: bus.health().state is HealthState.FAULT, home)
            # when its port starts failing with this error on every exchange (reads on the loop and the
            # worker, goal writes, probes, the safe state's torque-off write, the reopened port's exchanges)
            undo = _inject(bus, make_error)
            try:
                seen: list[str] = []
                t0 = clock.now()

                def note(r: ServoReading) -> bool:
                    seen.append(bus.health().error or "")
                    return bus.health().state is HealthState.FAULT and clock.now() - t0 > 0.5

                # then every read returns, nothing raises, and the bus goes to (or stays in) fault naming
                # the port, the failed operation and the errno
                await tick_until(bus, clock, note, home)
                assert not (await bus.read()).valid
                assert any(named in e and bus.settings.port in e for e in seen), seen[-3:]
                assert bus.statistics().port_errors >= 1
            finally:
                undo()
            # and when the port works again (and the servo answers), it recovers as configured
            emu.set_fault(3, None)
            await tick_until(bus, clock, lambda r: r.valid and bus.health().state is HealthState.OK, home)

    run(body())


@pytest.mark.parametrize(("make_error", "named"), PORT_ERRORS)
def test_a_serial_error_in_a_worker_job_is_a_driver_error_and_close_never_raises(
    make_error: Callable[[], BaseException], named: str
) -> None:
    async def body() -> None:
        async with emulated() as (_emu, bus, clock):
            await ticks(bus, clock, 5, [0.0] * 5)
            undo = _inject(bus, make_error)
            try:
                # when set_torque (a worker job of single-servo writes) meets the failing port
                with pytest.raises(DriverIOError, match=re.escape(named)):
                    await bus.set_torque(False)
                # then the next reads return; and close (the stop state's torque-off writes) never raises
                await ticks(bus, clock, 5, [0.0] * 5)
                await bus.close()
            finally:
                undo()
            assert bus.health().state is HealthState.LOST

    run(body())


@pytest.mark.parametrize("hot", HOT_CYCLES)
@pytest.mark.parametrize("faulted_first", [False, True], ids=["healthy", "already-faulted"])
def test_an_adapter_unplugged_eio_on_the_pty_is_a_named_fault_the_bus_keeps_reopening(
    hot: dict[str, Any], faulted_first: bool
) -> None:
    # (the user's case: EIO on the haptic port while its bus was already in fault escaped as a bug)
    async def body() -> None:
        async with emulated(**hot) as (emu, bus, clock):
            home = [0.0] * 5
            await ticks(bus, clock, 10, home)
            if faulted_first:
                emu.set_fault(3, "silent")
                await tick_until(bus, clock, lambda r: bus.health().state is HealthState.FAULT, home)
            # when both ends of the pty close under the driver (EIO, then the port gone: ENOENT)
            await emu.stop()
            # then reads keep returning, the bus goes to fault and says what failed
            await tick_until(bus, clock, lambda r: bus.health().state is HealthState.FAULT, home)
            await tick_until(
                bus, clock, lambda r: "last try" in (bus.health().error or ""), home, within_s=2.0
            )
            error = bus.health().error or ""
            assert bus.settings.port in error and "errno" in error, error
            assert "ENOENT" in error, error  # the reopen: the pty is gone
            r = await bus.read()
            assert not r.valid
            await bus.close()  # and close never raises
            assert bus.health().state is HealthState.LOST

    run(body())


def test_an_unreadable_latency_timer_never_stops_start_up(monkeypatch: pytest.MonkeyPatch) -> None:
    from drivers.dynamixel import latency

    # Given a sysfs latency-timer attribute that fails to read with EIO
    real_read_text = Path.read_text

    def fail(self: Path, *args: Any, **kwargs: Any) -> str:
        if self.name == "latency_timer":
            raise OSError(errno.EIO, "Input/output error")
        return real_read_text(self, *args, **kwargs)

    monkeypatch.setattr(latency.Path, "read_text", fail)
    assert latency.read_latency_timer_ms("/dev/ttyUSB0") is None

    async def body() -> None:
        async with emulated(latency_timer_check="fail") as (_emu, bus, _):
            assert bus.health().state is HealthState.OK  # then start-up goes on (no timer to check)

    run(body())
