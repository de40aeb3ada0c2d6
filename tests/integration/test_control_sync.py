"""rates.control_sync: mocap on the simulated mission (virtual clock): the control task's deadlines lock
onto the poses' arrivals when the mocap rate divides the control rate, and the setpoint rate is kept."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from recorders import MemoryRecorder

from drivers.mock.static import StaticAutopilot, StaticMocap, StaticServoBus
from teleopd.clock import VirtualClock
from teleopd.config import resolve_scenario
from teleopd.daemon import Daemon
from teleopd.messages import MocapPose
from teleopd.record.reader import read_run
from teleopd.runner import run_simulation
from teleopd.wiring import Devices, load_params

DURATION_S = 4.0
FREE_RUNNING_OFFSET_US = 1000
"""Free-running control ticks sit half a 500 Hz haptic period after the whole 4 ms (the stagger)."""


@pytest.mark.parametrize(("sync", "mocap_hz"), [("mocap", 125.0), ("none", 125.0)])
def test_control_ticks_lock_onto_the_pose_arrivals_only_when_asked(
    tmp_path: Path, sync: str, mocap_hz: float
) -> None:
    # given the plug-pull scenario with 125 Hz mocap (every other 250 Hz control tick)
    out = tmp_path / "run.mcap"
    run_simulation(
        scenario=resolve_scenario("plug_pull"),
        overrides=[f"rates.control_sync={sync}", f"sim.mocap.rate_hz={mocap_hz}"],
        out=out,
        duration_s=DURATION_S,
    )
    run = read_run(out)
    timing = [m["tasks"]["control"] for m in run.messages["/diagnostics/timing"]]
    states = run.messages["/uam/state"]
    span = states[-1]["t"] - states[0]["t"]
    # then the control task still runs at 250 Hz
    assert len(states) / span == pytest.approx(250.0, rel=0.01)
    if sync == "mocap":
        # and its phase error has settled (the last pose's arrival + delay on a deadline, to 10 us)
        assert abs(timing[-1]["phase_error_s"]) < 1e-5, timing[-1]
        # and the grid moved off its free-running phase (half a haptic period after the haptic grid)
        offsets = {round((m["t"] % 0.004) * 1e6) for m in states if m["t"] > DURATION_S - 1.0}
        assert len(offsets) == 1 and offsets.pop() != FREE_RUNNING_OFFSET_US
    else:
        assert all(t["phase_error_s"] is None for t in timing)
        assert {round((m["t"] % 0.004) * 1e6) for m in states} == {FREE_RUNNING_OFFSET_US}


class LatePoseMocap(StaticMocap):
    """Poses at ``rate_hz`` whose one at ``late_at_s`` arrives ``late_by_s`` late (a network hiccup)."""

    def __init__(self, clock: VirtualClock, rate_hz: float, late_at_s: float, late_by_s: float) -> None:
        super().__init__(clock, np.array([0.0, 0.0, 1.0]), rate_hz)
        self.late_at_s, self.late_by_s = late_at_s, late_by_s
        self.late_arrival_s: float | None = None

    async def wait_pose(self) -> MocapPose:
        t = self._next
        if self.late_arrival_s is None and t >= self.late_at_s:
            self.late_arrival_s = t + self.late_by_s
            self._next = self.late_arrival_s  # the base class sleeps until _next and stamps the capture there
            pose = await super().wait_pose()
            self._next = t + self._period
            return MocapPose(t, pose.arrival_s, pose.position_m, pose.quaternion_wxyz, True)
        return await super().wait_pose()


@pytest.mark.parametrize(("wait_s", "waits"), [(0.0005, 1), (0.0, 0)])
def test_a_locked_control_tick_waits_for_a_late_pose_and_runs_on_it(wait_s: float, waits: int) -> None:
    # given the daemon phase-locked to 250 Hz poses, one of which (at ~2 s) arrives 0.6 ms late
    clock = VirtualClock()
    params = load_params(
        [],
        [
            *(f"devices.{d}.driver=mock" for d in ("haptic_bus", "arm_bus", "autopilot", "mocap")),
            "rates.control_sync=mocap",
            f"rates.control_sync_wait_s={wait_s}",
        ],
    )
    mocap = LatePoseMocap(clock, 250.0, late_at_s=2.0, late_by_s=0.0006)
    devices = Devices(
        haptic_bus=StaticServoBus("haptic_bus", clock, np.zeros(5)),
        arm_bus=StaticServoBus("arm_bus", clock, np.zeros(3)),
        autopilot=StaticAutopilot(clock),
        mocap=mocap,
    )
    rec = MemoryRecorder()
    daemon = Daemon(params, devices, clock, rec)
    asyncio.run(daemon.run(3.0))
    stats = next(s for s in daemon.scheduler.statistics() if s.name == "control")
    # then with a wait the tick meant for that pose waited once and ran at its arrival; without, none did
    assert (stats.ref_waits, stats.ref_wait_timeouts) == (waits, 0)
    assert mocap.late_arrival_s is not None
    ticks = [m["t"] for m in rec.messages["/uam/state"]]
    ran_at_arrival = any(abs(t - mocap.late_arrival_s) < 1e-9 for t in ticks)
    assert ran_at_arrival is (waits == 1)
    last = rec.messages["/diagnostics/timing"][-1]["tasks"]["control"]
    assert (last["ref_waits"], last["ref_wait_timeouts"]) == (waits, 0)
