"""rates.control_sync: mocap on the simulated mission (virtual clock): the control task's deadlines lock
onto the poses' arrivals when the mocap rate divides the control rate, and the setpoint rate is kept."""

from __future__ import annotations

from pathlib import Path

import pytest

from teleopd.config import resolve_scenario
from teleopd.record.reader import read_run
from teleopd.runner import run_simulation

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
