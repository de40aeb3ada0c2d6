"""The daemon on static mock devices in virtual time: stale or bad inputs never produce a setpoint.

A setpoint is sent only by a control tick that ran on fresh inputs (so the autopilot's own
offboard-loss failsafe takes over when teleopd's inputs stop); nothing non-finite leaves the core;
a short device outage between two diagnostics messages is still reported (latched).
"""

from __future__ import annotations

import asyncio
import math
from typing import Any

import numpy as np
import pytest
from recorders import MemoryRecorder

from drivers.mock.static import StaticAutopilot, StaticMocap, StaticServoBus
from teleopd.clock import VirtualClock
from teleopd.config import load_raw
from teleopd.daemon import Daemon
from teleopd.messages import AttitudeReading, DeviceHealth, HealthState, MocapPose
from teleopd.wiring import Devices, build_params


class GappyMocap(StaticMocap):
    """Poses at 120 Hz except during [gap_start_s, gap_end_s)."""

    def __init__(self, clock: VirtualClock, gap_start_s: float, gap_end_s: float) -> None:
        super().__init__(clock, np.array([0.0, 0.0, 1.0]))
        self.gap = (gap_start_s, gap_end_s)

    async def wait_pose(self) -> MocapPose:
        while True:
            pose = await super().wait_pose()
            if not self.gap[0] <= pose.stamp_s < self.gap[1]:
                return pose


class NanAttitudeAutopilot(StaticAutopilot):
    """Reports a NaN roll during [start_s, end_s) and degraded health then."""

    def __init__(self, clock: VirtualClock, start_s: float, end_s: float) -> None:
        super().__init__(clock)
        self.window = (start_s, end_s)
        self.clock = clock

    def _bad(self) -> bool:
        return self.window[0] <= self.clock.now() < self.window[1]

    def latest_attitude(self) -> AttitudeReading | None:
        a = super().latest_attitude()
        if a is not None and self._bad():
            return AttitudeReading(a.stamp_s, np.array([math.nan, 0.0, 0.0]), a.body_rate_rad_s)
        return a

    def health(self) -> DeviceHealth:
        if self._bad():
            return DeviceHealth(HealthState.DEGRADED, "attitude not finite")
        return super().health()


def run(
    devices_factory: Any, duration_s: float, overrides: list[str] | None = None
) -> tuple[MemoryRecorder, Any]:
    clock = VirtualClock()
    params = build_params(load_raw([], ["devices.haptic_bus.driver=mock", *(overrides or [])]))
    devices = devices_factory(clock)
    rec = MemoryRecorder()
    daemon = Daemon(params, devices, clock, rec)
    asyncio.run(daemon.run(duration_s))
    return rec, devices


def static_devices(clock: VirtualClock, *, mocap: Any = None, autopilot: Any = None) -> Devices:
    return Devices(
        haptic_bus=StaticServoBus("haptic_bus", clock, np.zeros(5)),
        arm_bus=StaticServoBus("arm_bus", clock, np.zeros(3)),
        autopilot=autopilot or StaticAutopilot(clock),
        mocap=mocap or StaticMocap(clock, np.array([0.0, 0.0, 1.0])),
    )


def sent_times(rec: MemoryRecorder) -> np.ndarray:
    return np.array([m["t"] for m in rec.messages["/uam/command"] if m["sent"]])


def test_setpoints_stop_while_mocap_is_stale_and_resume_after() -> None:
    rec, devices = run(lambda c: static_devices(c, mocap=GappyMocap(c, 1.0, 1.5)), 2.5)
    t = sent_times(rec)
    # given the last pose before the gap was captured just before 1.0 s, with a 0.1 s timeout:
    assert not np.any((t > 1.0 + 0.1 + 1e-9) & (t < 1.5)), "no setpoint from a stale pose"
    assert np.any(t > 1.51), "setpoints resume with the poses"
    assert len(devices.autopilot.setpoints) == len(t)


def test_a_nan_attitude_sends_nothing_and_never_a_nan() -> None:
    rec, devices = run(lambda c: static_devices(c, autopilot=NanAttitudeAutopilot(c, 1.0, 1.2)), 2.0)
    t = sent_times(rec)
    assert not np.any((t >= 1.0) & (t < 1.2))
    for sp in devices.autopilot.setpoints:
        assert math.isfinite(sp.thrust_n) and np.all(np.isfinite(sp.body_rate_rad_s))
    assert all(math.isfinite(m["thrust_n"]) for m in rec.messages["/uam/command"])


def test_a_short_outage_between_diagnostics_messages_is_latched() -> None:
    rec, _ = run(lambda c: static_devices(c, autopilot=NanAttitudeAutopilot(c, 1.3, 1.4)), 3.5)
    states = [(m["t"], m["devices"]["autopilot"]["state"]) for m in rec.messages["/diagnostics/devices"]]
    # (one message a second, staggered a fraction of a haptic period after the whole second)
    by_second = {round(t): state for t, state in states}
    assert len(by_second) == len(states)
    # the message after the outage (at t ~ 2.0) reports it; the ones before and long after do not
    assert by_second[2] == "degraded"
    assert by_second[1] == "ok"
    assert states[-1][1] == "ok"


def test_shutdown_is_safe_and_the_recording_is_closed() -> None:
    rec, devices = run(lambda c: static_devices(c), 0.5)
    assert rec.closed
    assert devices.haptic_bus.health().state is HealthState.LOST  # closed: torque off
    assert devices.haptic_bus.goals_written > 0


@pytest.mark.parametrize("topic", ["/uam/state", "/uam/command", "/force/estimate", "/haptic/state"])
def test_static_bench_records_every_control_topic(topic: str) -> None:
    rec, _ = run(lambda c: static_devices(c), 1.0)
    assert rec.messages.get(topic)
