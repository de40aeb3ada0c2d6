"""The detection observer's accelerometer-aided velocity on the simulated mission (issue 14, item 5).

The plug pull started in the air under teleopd (the take-over is rehearsed elsewhere), seed 0: the aided
velocity detects the release sooner than the mocap-only one; without an accelerometer stream the filter
runs on mocap alone and still detects; an accelerometer that lies in hover restarts the aided velocity
and the detection chain instead of flying a recovery for nothing; a recording with the aided velocity
replays identically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from teleopd.config import resolve_scenario
from teleopd.record.reader import Run, read_run
from teleopd.replay import format_replay, replay
from teleopd.report import RunReport, compute_report
from teleopd.runner import run_simulation

IN_THE_AIR = ["sim.autopilot.start=air_offboard", "console.actions=[]", "mode=proposed"]
PULL_S = 22.0
"""Simulated seconds of a pull started in the air (the release near 17 s)."""

RUNS = {
    "aided": [],
    "mocap": ["detection_velocity.source=mocap", "detector.rate_process_noise_n2_s3=20"],
    "no_imu": ["sim.imu.enabled=false"],
}


def fly(path: Path, overrides: list[str], duration_s: float) -> tuple[Run, RunReport]:
    """The plug pull started in the air with ``overrides``, seed 0, recorded at ``path`` and read back."""
    run_simulation(
        scenario=resolve_scenario("plug_pull"),
        overrides=[*IN_THE_AIR, *overrides],
        out=path,
        seed=0,
        duration_s=duration_s,
    )
    run = read_run(path)
    return run, compute_report(run)


@pytest.fixture(scope="module")
def runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Run, RunReport]]:
    d = tmp_path_factory.mktemp("detection_velocity")
    return {name: fly(d / f"{name}.mcap", overrides, PULL_S) for name, overrides in RUNS.items()}


def events(run: Run, name: str) -> list[dict[str, object]]:
    return [m for m in run.messages.get("/events", []) if m.get("event") == name]


def test_the_aided_velocity_detects_the_release_sooner_than_the_mocap_one(
    runs: dict[str, tuple[Run, RunReport]],
) -> None:
    aided, mocap = runs["aided"][1], runs["mocap"][1]
    assert aided.detection_delay_s is not None and mocap.detection_delay_s is not None
    assert aided.detections_before_release == 0 and mocap.detections_before_release == 0
    # measured: 32 ms against 56 ms
    assert aided.detection_delay_s <= mocap.detection_delay_s - 0.015
    assert aided.detection_delay_s <= 0.040


def test_the_recording_carries_the_accelerometer_and_the_aided_velocity(
    runs: dict[str, tuple[Run, RunReport]],
) -> None:
    run = runs["aided"][0]
    states = run.messages["/uam/state"]
    late = [m for m in states if m["t"] > 2.0]
    assert all(m["specific_force_m_s2"] is not None for m in late)
    assert all(m["v_detect_m_s"] is not None for m in late)
    # in hover the accelerometer reads the weight held up: about +g along body z
    hover = [m["specific_force_m_s2"][2] for m in late if m["t"] < 5.0]
    assert float(np.mean(hover)) == pytest.approx(9.81, abs=0.3)
    assert not events(run, "detection_velocity_reset")
    assert not any(m["detection_restarted"] for m in states)


def test_without_an_accelerometer_stream_the_mocap_positions_alone_still_detect(
    runs: dict[str, tuple[Run, RunReport]],
) -> None:
    run, report = runs["no_imu"]
    states = run.messages["/uam/state"]
    assert all(m["specific_force_m_s2"] is None for m in states)
    assert all(m["v_detect_m_s"] is not None for m in states if m["t"] > 2.0)
    assert report.detection_delay_s is not None and report.detection_delay_s <= 0.100
    assert report.detections_before_release == 0
    assert report.overshoot_m is not None and report.overshoot_m < runs["mocap"][1].overshoot_m + 0.05


def test_a_recording_with_the_aided_velocity_replays_identically(
    runs: dict[str, tuple[Run, RunReport]],
) -> None:
    run, report = runs["aided"]
    result = replay(run)
    assert result.identical, format_replay(result)
    assert result.replayed_t_e_s == report.t_e_s


LIES = (
    "[{at_s: 6.0, kind: imu_offset, offset_m_s2: [5.0, 0.0, 0.0], duration_s: 1.0},"
    " {at_s: 9.0, kind: imu_offset, offset_m_s2: [-19.0, 0.0, 0.0], duration_s: 0.1},"
    " {at_s: 12.0, kind: imu_offset, offset_m_s2: [0.0, 0.0, -8.0], duration_s: 0.3}]"
)
"""Accelerometer readings that lie, in hover: a 5 m/s^2 offset for 1 s, a ~2 g shock for 0.1 s, a
vertical 8 m/s^2 for 0.3 s (each within detection_velocity.max_accel_m_s2)."""


def test_an_accelerometer_that_lies_in_hover_restarts_the_detection_chain_instead_of_a_recovery(
    tmp_path: Path,
) -> None:
    run, report = fly(
        tmp_path / "lies.mcap", ["sim.operator.hover_duration_s=600", f"sim.faults={LIES}"], 15.0
    )
    assert report.t_e_s is None, "a lying accelerometer flew a recovery"
    resets = events(run, "detection_velocity_reset")
    assert resets, "the lies were not found out"
    assert all(6.0 <= float(m["t"]) < 12.5 for m in resets)  # type: ignore[arg-type]
    restarted = [m["t"] for m in run.messages["/uam/state"] if m["detection_restarted"]]
    assert restarted and restarted[0] >= 6.0
    # the setpoints stayed finite and the vehicle held its hover within a few centimetres
    cmds = run.messages["/uam/command"]
    assert all(np.isfinite(m["thrust_n"]) for m in cmds)
    p = np.array([m["p_m"] for m in run.messages["/uam/state"] if m["t"] > 5.0])
    assert float(np.max(np.linalg.norm(p - p[0], axis=1))) < 0.05


def test_a_vibrating_accelerometer_that_keeps_the_detector_unarmed_falls_back_to_the_mocap_velocity(
    tmp_path: Path,
) -> None:
    # Given an accelerometer three times noisier than PX4's default assumption (the filter told so too):
    # its noise keeps the force rate above the arming level, so the detector never arms on it
    noisy = ["sim.imu.noise_m_s2=1.0", "detection_velocity.accel_noise_m_s2=1.0"]
    run, report = fly(tmp_path / "vibrating.mcap", noisy, PULL_S)
    # Then after detection_velocity.fallback_after_s of unarmed nominal flight the detection observer
    # takes the mocap velocity, the detector arms, and the release is still detected
    fallback = events(run, "detection_velocity_fallback")
    assert len(fallback) == 1
    t_fallback = float(fallback[0]["t"])  # type: ignore[arg-type]
    assert 7.9 <= t_fallback <= 8.2  # 8 s after the take-over at 0.06 s
    later = [m for m in run.messages["/uam/state"] if m["t"] > t_fallback + 0.01]
    assert all(m["v_detect_m_s"] is None for m in later)
    assert report.detection_delay_s is not None and report.detection_delay_s <= 0.100
    assert report.detections_before_release == 0


def test_a_detector_that_cannot_arm_is_said_so(tmp_path: Path) -> None:
    # Given mocap positions four times noisier than a calibrated body (the filter told so) and the
    # mocap-only detection velocity: the force rate's noise stays above the arming level
    noisy_mocap = [
        "sim.operator.hover_duration_s=600",
        "sim.mocap.position_noise_m=0.0008",
        "mocap_filter.position_noise_m=0.0008",
        "detection_velocity.source=mocap",
    ]
    run, _ = fly(tmp_path / "unarmed.mcap", noisy_mocap, 21.0)
    armed = [m["detector_armed"] for m in run.messages["/phase"]]
    assert not any(armed)
    # Then it is logged after detector.unarmed_warn_after_s (10 s) and again every 10 s
    warned = [float(m["t"]) for m in events(run, "detector_unarmed")]  # type: ignore[arg-type]
    assert len(warned) == 2
    assert warned[0] == pytest.approx(10.06, abs=0.05)
    assert warned[1] == pytest.approx(20.06, abs=0.05)
