"""The haptic laws integrate the time that really passed: after skipped (overrun) cycles the step is
the whole number of periods since the last tick, bounded."""

from __future__ import annotations

import asyncio
from collections.abc import Mapping
from typing import Any

import numpy as np
import pytest

from drivers.mock.static import StaticAutopilot, StaticMocap, StaticServoBus
from teleopd import daemon as daemon_module
from teleopd.clock import VirtualClock
from teleopd.core import HapticCore
from teleopd.messages import ServoReading
from teleopd.wiring import Devices, load_params


class NullRecorder:
    def offer_nowait(self, topic: str, t_s: float, message: Mapping[str, object]) -> bool:
        return True

    def close(self, timeout_s: float = 10.0) -> None:
        pass


class SlowBus(StaticServoBus):
    """A haptic bus whose read takes ``read_s`` of (virtual) time from ``slow_from_s`` on."""

    def __init__(self, clock: VirtualClock, read_s: float, slow_from_s: float) -> None:
        super().__init__("haptic_bus", clock, np.zeros(5))
        self.clock = clock
        self.read_s = read_s
        self.slow_from_s = slow_from_s

    async def read(self) -> ServoReading:
        if self.clock.now() >= self.slow_from_s:
            await self.clock.sleep_until(self.clock.now() + self.read_s)
        return await super().read()


@pytest.mark.parametrize(("read_s", "expected_periods"), [(0.003, 2), (0.005, 3), (0.05, 4)])
def test_haptic_steps_cover_the_skipped_periods_up_to_the_bound(
    monkeypatch: pytest.MonkeyPatch, read_s: float, expected_periods: int
) -> None:
    steps: list[float] = []
    real_step = HapticCore.step

    def spy(self: HapticCore, x: Any, dt_s: float) -> Any:
        steps.append(dt_s)
        return real_step(self, x, dt_s)

    monkeypatch.setattr(HapticCore, "step", spy)
    clock = VirtualClock()
    params = load_params([], ["devices.haptic_bus.driver=mock"])
    devices = Devices(
        haptic_bus=SlowBus(clock, read_s, slow_from_s=0.5),
        arm_bus=StaticServoBus("arm_bus", clock, np.zeros(3)),
        autopilot=StaticAutopilot(clock),
        mocap=StaticMocap(clock, np.array([0.0, 0.0, 1.0])),
    )
    asyncio.run(daemon_module.Daemon(params, devices, clock, NullRecorder()).run(1.0))
    period = 1.0 / params.haptic_hz
    before, after = steps[:200], steps[-5:]
    assert before == [period] * len(before), "one period a tick while the bus keeps up"
    assert after == pytest.approx([expected_periods * period] * len(after))
    assert expected_periods <= daemon_module.MAX_PERIODS_PER_TICK


class SlowOpenBus(StaticServoBus):
    """A haptic bus whose open takes ``open_s`` of (virtual) time, as a real bus's scan does."""

    def __init__(self, clock: VirtualClock, open_s: float) -> None:
        super().__init__("haptic_bus", clock, np.zeros(5))
        self.clock = clock
        self.open_s = open_s
        self.ticks_at_s: list[float] = []

    async def open(self) -> None:
        with self.clock.participant():
            await self.clock.sleep_until(self.clock.now() + self.open_s)
        await super().open()

    async def read(self) -> ServoReading:
        self.ticks_at_s.append(self.clock.now())
        return await super().read()


def test_the_run_duration_counts_from_the_start_of_the_tasks_not_from_opening_the_devices() -> None:
    clock = VirtualClock()
    params = load_params([], ["devices.haptic_bus.driver=mock"])
    bus = SlowOpenBus(clock, open_s=2.0)
    devices = Devices(
        haptic_bus=bus,
        arm_bus=StaticServoBus("arm_bus", clock, np.zeros(3)),
        autopilot=StaticAutopilot(clock),
        mocap=StaticMocap(clock, np.array([0.0, 0.0, 1.0])),
    )
    asyncio.run(daemon_module.Daemon(params, devices, clock, NullRecorder()).run(0.5))
    assert bus.ticks_at_s[0] == pytest.approx(2.0, abs=0.01)
    assert bus.ticks_at_s[-1] - bus.ticks_at_s[0] == pytest.approx(0.5, abs=2.0 / params.haptic_hz)
