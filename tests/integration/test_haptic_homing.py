"""A calibrated home pose: the daemon drives the haptic device there before its displacement commands
the UAM (teleopd.core.HapticCore, homing), on the virtual clock with in-process devices."""

from __future__ import annotations

import asyncio
import dataclasses
from typing import Any

import numpy as np
import pytest
import structlog
from recorders import MemoryRecorder

from drivers.mock.static import StaticAutopilot, StaticMocap, StaticServoBus
from teleopd import daemon as daemon_module
from teleopd.clock import VirtualClock
from teleopd.core import ControlCore
from teleopd.phase import Phase
from teleopd.wiring import Devices, load_params

START_RAD = np.array([0.2, -0.15, 0.1, 0.05, 0.3])
"""The device (4 joints, gripper) where the person left it, away from the calibrated home."""
HOME_RAD = (0.0, 0.0, 0.0, 0.0, 0.0)


class HeldServoBus(StaticServoBus):
    """A device a hand holds where it is: the goals never move it."""

    async def write_goals(self, goal_rad: np.ndarray) -> None:
        self.goals_written += 1


class HeldThenFreedServoBus(StaticServoBus):
    """A device a hand holds where it is for its first 1.5 s, then lets go (it follows its goals)."""

    async def write_goals(self, goal_rad: np.ndarray) -> None:
        if self._clock.now() >= 1.5:
            await super().write_goals(goal_rad)


def fly(
    seconds: float,
    home: tuple[float, ...] | None,
    bus: type[StaticServoBus] = StaticServoBus,
    overrides: tuple[str, ...] = (),
) -> tuple[daemon_module.Daemon, MemoryRecorder]:
    clock = VirtualClock()
    params = load_params(
        [],
        [*(f"devices.{d}.driver=mock" for d in ("haptic_bus", "arm_bus", "autopilot", "mocap")), *overrides],
    )
    devices = Devices(
        haptic_bus=bus("haptic_bus", clock, START_RAD, calibrated_home_rad=home),
        arm_bus=StaticServoBus("arm_bus", clock, np.zeros(3)),
        autopilot=StaticAutopilot(clock),
        mocap=StaticMocap(clock, np.array([0.0, 0.0, 1.0])),
    )
    rec = MemoryRecorder()
    daemon = daemon_module.Daemon(params, devices, clock, rec)
    asyncio.run(daemon.run(seconds))
    return daemon, rec


def test_the_device_is_driven_home_while_the_uam_holds_then_teleoperation_starts() -> None:
    daemon, rec = fly(3.0, HOME_RAD)
    states = rec.messages["/haptic/state"]
    homing = [m["homing"] for m in states]
    # Given a calibrated home away from where the device starts, then the first haptic ticks home it
    assert homing[0] is True
    assert False in homing, "homing never ended"
    end = homing.index(False)
    assert all(homing[:end]) and not any(homing[end:]), "homing ends once, for good"
    t_homed = states[end]["t"]
    # and meanwhile its goals walk from the start pose to home without a jump (the recovery law)
    goals = np.array([m["theta_d_rad"] for m in states[: end + 1]])
    steps = np.abs(np.diff(goals, axis=0))
    assert np.max(steps) < 0.02, "no goal jump"
    np.testing.assert_allclose(goals[0], START_RAD[:4], atol=0.01)
    assert np.max(np.abs(np.array(states[end]["theta_rad"]))) <= 0.02 + 1e-9
    # and the UAM's reference velocity stays zero until the device is home, though p_H was not
    assert max(np.linalg.norm(m["p_H_m"]) for m in states[:end]) > 0.01
    refs = rec.messages["/uam/reference"]
    during = [m for m in refs if m["t"] < t_homed]
    assert during, "control ran while homing"
    assert all(np.allclose(m["v_d_m_s"], 0.0) for m in during)
    # then the status says the device is home
    assert daemon.status()["haptic_homing"] is False


def test_the_status_says_homing_while_the_device_is_driven_home() -> None:
    daemon, rec = fly(0.1, HOME_RAD)
    assert all(m["homing"] for m in rec.messages["/haptic/state"])
    assert daemon.status()["haptic_homing"] is True


@pytest.mark.parametrize("home", [None, tuple(float(x) for x in START_RAD)])
def test_without_a_calibration_or_at_home_there_is_no_homing(home: tuple[float, ...] | None) -> None:
    daemon, rec = fly(0.5, home)
    assert not any(m["homing"] for m in rec.messages["/haptic/state"])
    assert daemon.status()["haptic_homing"] is False


def test_homing_that_does_not_end_is_logged_with_each_joints_error_while_the_uam_holds() -> None:
    # Given a calibrated home and a device held away from it (it never follows its goals)
    with structlog.testing.capture_logs() as logs:
        daemon, rec = fly(2.5, HOME_RAD, HeldServoBus, ("haptic.homing_warn_after_s=1.0",))
    # then homing goes on, the UAM is not commanded, and the log says so once per homing_warn_after_s
    states = rec.messages["/haptic/state"]
    assert all(m["homing"] for m in states)
    assert all(np.allclose(m["v_d_m_s"], 0.0) for m in rec.messages["/uam/reference"])
    # and the goals glide to home and stop there: never wound up past it (it would swing there when let go)
    goals = np.array([m["theta_d_rad"] for m in states])
    low, high = np.minimum(START_RAD[:4], HOME_RAD[:4]), np.maximum(START_RAD[:4], HOME_RAD[:4])
    assert np.all(goals >= low - 1e-9) and np.all(goals <= high + 1e-9), (goals.min(0), goals.max(0))
    np.testing.assert_allclose(goals[-1], HOME_RAD[:4], atol=0.01)
    slow = [e for e in logs if e["event"] == "haptic_homing_slow"]
    assert [round(e["homing_for_s"]) for e in slow] == [1, 2]
    np.testing.assert_allclose(slow[0]["joint_error_rad"], START_RAD[:4], atol=1e-4)
    assert "let the device move" in slow[0]["hint"]
    assert daemon.status()["haptic_homing"] is True


def test_homing_that_ends_in_time_logs_no_slow_warning() -> None:
    with structlog.testing.capture_logs() as logs:
        fly(3.0, HOME_RAD, StaticServoBus, ("haptic.homing_warn_after_s=2.0",))
    assert [e for e in logs if e["event"] == "haptic_homed"]
    assert not [e for e in logs if e["event"] == "haptic_homing_slow"]


def test_the_slow_homing_warning_stops_once_the_device_is_home() -> None:
    with structlog.testing.capture_logs() as logs:
        daemon, _ = fly(4.0, HOME_RAD, HeldThenFreedServoBus, ("haptic.homing_warn_after_s=1.0",))
    events = [e["event"] for e in logs if e["event"] in ("haptic_homing_slow", "haptic_homed")]
    assert events == ["haptic_homing_slow", "haptic_homed"]
    assert daemon.status()["haptic_homing"] is False


def test_a_phase_transition_during_homing_ends_it_and_the_log_says_so_with_the_joints_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Given a device held away from its calibrated home, and the control loop entering recovery at 0.5 s
    # (a detection: here forced on the control core's outputs, as the haptic task sees them)
    real_step = ControlCore.step

    def step_into_recovery_at_half_a_second(self: ControlCore, x: Any, dt_s: float) -> Any:
        out = real_step(self, x, dt_s)
        if x.t_s < 0.5:
            return out
        ps = dataclasses.replace(out.phase_state, phase=Phase.RECOVERY, epoch=1)
        return dataclasses.replace(out, phase=Phase.RECOVERY, phase_state=ps)

    monkeypatch.setattr(ControlCore, "step", step_into_recovery_at_half_a_second)
    with structlog.testing.capture_logs() as logs:
        daemon, rec = fly(1.0, HOME_RAD, HeldServoBus)
    # then homing ends at the transition (recovery drives the device home by itself) and the log says why
    # and how far from home the device was
    ended = [e for e in logs if e["event"] in ("haptic_homing_ended", "haptic_homed")]
    assert [e["event"] for e in ended] == ["haptic_homing_ended"]
    assert ended[0]["reason"] == "phase transition"
    assert ended[0]["took_s"] == pytest.approx(0.5, abs=0.02)
    assert ended[0]["joint_error_max_rad"] == pytest.approx(float(np.max(np.abs(START_RAD[:4]))), abs=1e-4)
    states = rec.messages["/haptic/state"]
    assert states[0]["homing"] and not states[-1]["homing"]
    assert daemon.status()["haptic_homing"] is False
