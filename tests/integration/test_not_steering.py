"""While teleopd is not steering (the autopilot not armed in OFFBOARD under its setpoints: a pilot flying
in POSCTL, a PX4 failsafe), the UAM reference follows the vehicle, so OFFBOARD starts where the vehicle is
(ControlCore.follow_vehicle); on the virtual clock with in-process devices."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import numpy as np
from recorders import MemoryRecorder

from drivers.mock.static import StaticAutopilot, StaticMocap, StaticServoBus
from teleopd.clock import VirtualClock
from teleopd.config import dump_yaml
from teleopd.daemon import Daemon
from teleopd.messages import MocapPose, ServoReading
from teleopd.record.reader import Run
from teleopd.replay import format_replay, replay
from teleopd.wiring import Devices, load_params

CLIMB_M_S = 0.2
"""The pilot climbs in POSCTL at this rate [m/s] (the autopilot here obeys nobody: the mocap says so)."""
T_OFFBOARD_S = 2.0


class QuietHaptic(StaticServoBus):
    """A haptic bus whose readings are never valid: the operator commands no velocity (teleop v = 0)."""

    async def read(self) -> ServoReading:
        r = await super().read()
        return ServoReading(r.stamp_s, r.position_rad, r.velocity_rad_s, r.effort_nm, False)


class ClimbingMocap(StaticMocap):
    """A pose climbing at CLIMB_M_S from z = 0.1 m (taken off after the daemon started on the ground)."""

    async def wait_pose(self) -> MocapPose:
        pose = await super().wait_pose()
        position = pose.position_m + np.array([0.0, 0.0, CLIMB_M_S * pose.stamp_s])
        return MocapPose(pose.stamp_s, pose.arrival_s, position, pose.quaternion_wxyz, True)


class SlowHeartbeatAutopilot(StaticAutopilot):
    """Answers a command only after CONFIRM_S, as a driver confirming a mode from PX4's 1 Hz heartbeat does
    (the vehicle may already fly the new mode meanwhile)."""

    CONFIRM_S = 0.5

    async def command(self, name: str) -> Any:
        await self._clock.sleep_until(self._clock.now() + self.CONFIRM_S, priority=5)
        return await super().command(name)


def fly(
    commands: list[tuple[float, str]], duration_s: float, autopilot: type[StaticAutopilot] = StaticAutopilot
) -> tuple[MemoryRecorder, list[Any], str]:
    clock = VirtualClock()
    params = load_params(
        [], [f"devices.{d}.driver=mock" for d in ("haptic_bus", "arm_bus", "autopilot", "mocap")]
    )
    devices = Devices(
        haptic_bus=QuietHaptic("haptic_bus", clock, np.zeros(5)),
        arm_bus=StaticServoBus("arm_bus", clock, np.zeros(3)),
        autopilot=autopilot(clock),
        mocap=ClimbingMocap(clock, np.array([0.0, 0.0, 0.1])),
    )
    rec = MemoryRecorder()
    daemon = Daemon(params, devices, clock, rec)
    replies: list[Any] = []

    async def operator() -> None:
        with clock.participant():
            for t_s, command in commands:
                await clock.sleep_until(t_s, priority=5)
                replies.append(await daemon.handle_command(command, {}))

    async def main() -> None:
        await asyncio.gather(daemon.run(duration_s), operator())

    asyncio.run(main())
    return rec, replies, dump_yaml(params.raw)


def test_the_reference_follows_the_vehicle_until_offboard_then_holds_where_it_began() -> None:
    rec, replies, _ = fly([(T_OFFBOARD_S - 0.1, "arm"), (T_OFFBOARD_S, "offboard")], 3.0)
    assert [r.get("outcome", r) for r in replies] and all("denied" not in str(r) for r in replies), replies
    states = rec.messages["/uam/state"]
    refs = rec.messages["/uam/reference"]
    # Given a pilot climbing in POSCTL (teleopd not steering), then the reference stays on the vehicle
    # (within the mocap filter's lag), where before it stayed at the daemon's start-up position
    before = [(s, r) for s, r in zip(states, refs, strict=True) if 0.5 <= s["t"] < T_OFFBOARD_S - 0.05]
    assert before
    gap = max(abs(r["p_d_m"][2] - s["p_m"][2]) for s, r in before)
    assert gap < 0.01, gap
    assert before[-1][1]["p_d_m"][2] > 0.1 + 0.8 * CLIMB_M_S * (T_OFFBOARD_S - 0.1), "it climbed with it"
    # when the operator has OFFBOARD, then the reference no longer follows: it starts at the vehicle's climb
    # and brakes it to rest at uam.takeover_brake_accel_m_s2 (CLIMB_M_S^2 / 2a higher: 1.3 cm), then holds
    # (the operator commands nothing) while this autopilot, which obeys nobody, keeps climbing (over
    # 0.4 s: later the position error this makes reads as an external force and the detector fires)
    brake = params_brake_accel_m_s2()
    window = (T_OFFBOARD_S + 0.05, T_OFFBOARD_S + 0.45)
    phases = {m["phase"] for m in rec.messages["/phase"] if window[0] <= m["t"] <= window[1]}
    assert phases == {"nominal"}
    at_switch = next(s["p_m"][2] for s in states if s["t"] >= T_OFFBOARD_S)
    stopped_s = T_OFFBOARD_S + CLIMB_M_S / brake + 0.02
    braking = [r["p_d_m"][2] for r in refs if T_OFFBOARD_S <= r["t"] <= stopped_s]
    held = [r["p_d_m"][2] for r in refs if stopped_s <= r["t"] <= window[1]]
    assert all(b <= a for a, b in zip(braking[1:], braking, strict=False)), "it rises while it brakes"
    assert max(held) - min(held) < 1e-9
    assert abs(braking[0] - at_switch) < 0.02
    assert held[0] - braking[0] <= CLIMB_M_S**2 / (2 * brake) + 0.002
    climbed = next(s["p_m"][2] for s in states if s["t"] >= window[1]) - held[-1]
    assert climbed > 0.5 * CLIMB_M_S * (window[1] - T_OFFBOARD_S) - CLIMB_M_S**2 / (2 * brake)


def params_brake_accel_m_s2() -> float:
    return float(load_params([], []).control.takeover_brake_accel_m_s2)


def test_a_flight_teleopd_did_not_steer_replays_identically() -> None:
    # Given a recording in which the reference followed the vehicle (no offboard: teleopd never steered),
    # then the offline replay rebuilds the same references from the recorded flag
    rec, _, config_yaml = fly([], 1.5)
    refs = rec.messages["/uam/reference"]
    assert all(r["following_vehicle"] for r in refs[1:])
    run = Run(Path("not-steering.mcap"), {"teleopd": {"config_yaml": config_yaml}}, rec.messages)
    result = replay(run)
    assert result.identical, format_replay(result)


def test_teleopd_stops_steering_as_soon_as_a_command_leaving_offboard_goes_out() -> None:
    # Given teleopd steering in OFFBOARD, when the operator asks to land and the autopilot confirms it
    # only 0.5 s later (the vehicle already landing meanwhile)
    rec, replies, _ = fly(
        [(0.5, "arm"), (1.0, "offboard"), (2.0, "land")], 3.2, autopilot=SlowHeartbeatAutopilot
    )
    assert [r["outcome"] for r in replies] == ["accepted"] * 3
    phase = rec.messages["/phase"]
    # then teleopd counts as not steering from the moment the land command went out (t = 2.0 s), not
    # from its confirmation (2.5 s): the observers no longer integrate its own unapplied commands
    steering = [(m["t"], m["steering"]) for m in phase]
    assert any(s for t, s in steering if 1.6 < t < 2.0)
    assert not any(s for t, s in steering if t > 2.0 + 0.01)


class EventfulAutopilot(StaticAutopilot):
    """An autopilot driver that reports its own safety events (as the MAVLink driver's event_sink)."""

    event_sink: Any = None

    async def send_setpoint(self, setpoint: Any) -> None:
        await super().send_setpoint(setpoint)
        if len(self.setpoints) == 10 and self.event_sink is not None:
            self.event_sink(
                "mavlink_spoofed_source", "packets with the autopilot's ids from 127.0.0.1:9", False
            )


def test_a_drivers_own_safety_events_reach_the_recording() -> None:
    rec, _, _ = fly([], 0.5, autopilot=EventfulAutopilot)
    assert [(e["event"], e["ok"]) for e in rec.messages["/events"]] == [("mavlink_spoofed_source", False)]
