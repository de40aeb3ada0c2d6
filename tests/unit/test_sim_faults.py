"""Faults to rehearse (``sim.faults``): parsing, and each kind's effect at the in-process device edge.

The wire side (NatNet, PX4 and Dynamixel emulators) is in tests/unit/test_emulator_faults.py; whole
flights with faults in tests/integration/test_faults_rehearsed.py.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable, Coroutine
from typing import Any

import numpy as np
import pytest

from drivers.mock.sim_devices import SimArmBus, SimAutopilot, SimHapticBus, SimMocap
from drivers.sim.faults import FAULT_KINDS, Fault, MocapFaults, MocapFrame
from drivers.sim.params import SimParams
from drivers.sim.world import World
from teleopd.clock import VirtualClock
from teleopd.config import DEFAULT_CONFIG_DIR, resolve_scenario
from teleopd.errors import ConfigError
from teleopd.messages import AttitudeSetpoint, CommandOutcome, HealthState, MocapPose
from teleopd.wiring import build_devices, load_params

URDF = DEFAULT_CONFIG_DIR / "haptic_arm.urdf"


def sim(faults: list[dict[str, Any]], **more: Any) -> SimParams:
    return SimParams.from_mapping({"autopilot": {"start": "air_offboard"}, "faults": faults, **more}, "test")


def problems(faults: Any) -> list[str]:
    with pytest.raises(ConfigError) as err:
        SimParams.from_mapping({"faults": faults}, "test")
    return err.value.problems


def run(clock: VirtualClock, body: Callable[[], Coroutine[Any, Any, None]]) -> None:
    async def main() -> None:
        with clock.participant():
            await asyncio.wait_for(body(), 30.0)

    asyncio.run(main())


# ---- parsing ---------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("faults", "expected"),
    [
        ("x", "test: sim.faults: found 'x', expected a list of faults"),
        ([3], "test: sim.faults[0]: found 3, expected a mapping"),
        ([{"at_s": 1.0}], "test: sim.faults[0].kind: missing, expected one of mocap_offset"),
        (
            [{"at_s": 1.0, "kind": "boom"}],
            "sim.faults[0].kind: found 'boom', expected one of " + ", ".join(FAULT_KINDS),
        ),
        ([{"kind": "stall", "duration_s": 1.0}], "sim.faults[0].at_s: missing"),
        (
            [{"at_s": -1.0, "kind": "stall", "duration_s": 1.0}],
            "sim.faults[0].at_s: found -1.0, expected a finite number >= 0",
        ),
        (
            [{"at_s": 1.0, "kind": "stall"}],
            "sim.faults[0].duration_s: missing, a stall fault needs duration_s",
        ),
        (
            [{"at_s": 1.0, "kind": "stall", "duration_s": 0}],
            "sim.faults[0].duration_s: found 0, expected a finite number > 0",
        ),
        (
            [{"at_s": 1.0, "kind": "stall", "duration_s": 1, "frames": 2}],
            "sim.faults[0].frames: found an unknown key for a stall fault",
        ),
        (
            [{"at_s": 1.0, "kind": "mocap_offset", "offset_m": [0.05, 0.0]}],
            "sim.faults[0].offset_m: found [0.05, 0.0], expected a list of 3 finite numbers",
        ),
        (
            [{"at_s": 1.0, "kind": "mocap_offset", "offset_m": [0, 0, math.inf]}],
            "sim.faults[0].offset_m: found [0, 0, inf]",
        ),
        (
            [{"at_s": 1.0, "kind": "mocap_offset", "offset_m": [0, 0, 1], "frames": 0}],
            "sim.faults[0].frames: found 0, expected a whole number from 1",
        ),
        (
            [{"at_s": 1.0, "kind": "mocap_replay", "age_s": -2.0}],
            "sim.faults[0].age_s: found -2.0, expected a finite number > 0",
        ),
        (
            [{"at_s": 1.0, "kind": "servo_silent", "bus": "can", "ids": "all", "duration_s": 1}],
            "sim.faults[0].bus: found 'can', expected one of haptic_bus, arm_bus",
        ),
        (
            [{"at_s": 1.0, "kind": "servo_silent", "bus": "arm_bus", "ids": [], "duration_s": 1}],
            "sim.faults[0].ids: found [], expected all or a non-empty list of servo ids",
        ),
        (
            [
                {"at_s": 1.0, "kind": "mocap_gap", "duration_s": 1},
                {"at_s": 2.0, "kind": "autopilot_link_loss"},
            ],
            "sim.faults[1].duration_s: missing",
        ),
        (
            [{"at_s": 1.0, "kind": "imu_offset", "offset_m_s2": [5.0, 0.0], "duration_s": 1}],
            "sim.faults[0].offset_m_s2: found [5.0, 0.0], expected a list of 3 finite numbers "
            "[m/s^2, body FLU]",
        ),
        (
            [{"at_s": 1.0, "kind": "imu_offset", "offset_m_s2": [5.0, 0.0, 0.0]}],
            "sim.faults[0].duration_s: missing, a imu_offset fault needs offset_m_s2, duration_s",
        ),
    ],
)
def test_a_bad_fault_is_an_error_naming_its_index_key_and_fix(faults: Any, expected: str) -> None:
    assert any(expected in p for p in problems(faults)), problems(faults)


def test_faults_may_be_listed_in_any_order_and_are_kept_by_time() -> None:
    p = sim(
        [
            {"at_s": 5.0, "kind": "mocap_gap", "duration_s": 0.5},
            {"at_s": 1.0, "kind": "servo_silent", "bus": "arm_bus", "ids": [3, 2], "duration_s": 1},
            {"at_s": 3.0, "kind": "mocap_offset", "offset_m": [0.05, 0, 0]},
        ]
    )
    assert [f.at_s for f in p.faults] == [1.0, 3.0, 5.0]
    assert p.faults[0].ids == (2, 3) and p.faults[1].frames == 1 and p.faults[1].offset_m == (0.05, 0.0, 0.0)


def test_faults_are_settable_with_set() -> None:
    params = load_params(
        [resolve_scenario("plug_pull")],
        ["sim.faults=[{at_s: 12.0, kind: mocap_offset, offset_m: [0.05, 0.0, 0.0]}]"],
    )
    assert params.sim.faults == (Fault(12.0, "mocap_offset", offset_m=(0.05, 0.0, 0.0)),)


# ---- the mocap faults on a frame stream ------------------------------------------------------------


def stream(n: int, rate_hz: float = 100.0) -> list[MocapFrame]:
    return [MocapFrame(k, k / rate_hz, (k * 0.01, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0)) for k in range(n)]


def test_mocap_offset_moves_the_next_frames_after_at_s_only() -> None:
    faults = MocapFaults([Fault(0.5, "mocap_offset", offset_m=(0.0, 0.0, -1.0), frames=2)])
    out = [faults.apply(f) for f in stream(100)]
    moved = [o.index for o, f in zip(out, stream(100), strict=True) if o is not None and o != f]
    assert moved == [50, 51]
    assert out[50] is not None and out[50].position_m == (0.5, 0.0, 0.0)


def test_mocap_replay_delivers_the_frame_captured_age_s_earlier_with_its_stamp_and_number() -> None:
    faults = MocapFaults([Fault(0.5, "mocap_replay", age_s=0.2, frames=1)])
    frames = stream(100)
    out = [faults.apply(f) for f in frames]
    assert out[50] == frames[30]
    assert out[49] == frames[49] and out[51] == frames[51]


def test_mocap_gap_delivers_nothing_captured_in_the_window() -> None:
    faults = MocapFaults([Fault(0.5, "mocap_gap", duration_s=0.1)])
    out = [faults.apply(f) for f in stream(100)]
    assert [k for k, o in enumerate(out) if o is None] == list(range(50, 60))


# ---- the in-process devices ------------------------------------------------------------------------


def poses(faults: list[dict[str, Any]], until_s: float) -> tuple[list[MocapPose], list[MocapPose]]:
    """(poses from SimMocap with the faults, poses of an undisturbed twin world) until ``until_s``."""
    out: list[list[MocapPose]] = []
    for schedule in (faults, []):
        clock = VirtualClock()
        mocap = SimMocap(World(sim(schedule), 0, URDF), clock)
        got: list[MocapPose] = []

        async def body(m: SimMocap = mocap, c: VirtualClock = clock, g: list[MocapPose] = got) -> None:
            while c.now() < until_s:
                g.append(await m.wait_pose())

        run(clock, body)
        out.append(got)
    return out[0], out[1]


def test_sim_mocap_delivers_an_offset_frame_then_the_true_stream() -> None:
    faulted, true = poses([{"at_s": 0.5, "kind": "mocap_offset", "offset_m": [50.0, 0.0, 0.0]}], 1.0)
    diffs = [
        k
        for k, (a, b) in enumerate(zip(faulted, true, strict=True))
        if not np.array_equal(a.position_m, b.position_m)
    ]
    assert diffs == [60]  # the capture at 0.5 s (120 Hz)
    assert faulted[60].position_m[0] == pytest.approx(true[60].position_m[0] + 50.0)


def test_sim_mocap_replays_an_old_frame_with_its_old_stamp() -> None:
    faulted, true = poses([{"at_s": 0.5, "kind": "mocap_replay", "age_s": 0.25}], 1.0)
    assert faulted[60].stamp_s == true[30].stamp_s and np.array_equal(
        faulted[60].position_m, true[30].position_m
    )
    assert faulted[60].arrival_s == true[60].arrival_s  # it arrives now
    assert [p.stamp_s for p in faulted[61:]] == [p.stamp_s for p in true[61:]]


def test_sim_mocap_gap_delivers_no_pose_in_the_window() -> None:
    faulted, true = poses([{"at_s": 0.5, "kind": "mocap_gap", "duration_s": 0.25}], 1.5)
    stamps = [p.stamp_s for p in faulted]
    assert not any(0.5 <= t < 0.75 for t in stamps)
    assert stamps == [p.stamp_s for p in true if not 0.5 <= p.stamp_s < 0.75][: len(stamps)]


def test_silent_servos_make_the_reading_invalid_and_keep_their_goal() -> None:
    faults = [{"at_s": 0.1, "kind": "servo_silent", "bus": "arm_bus", "ids": [3], "duration_s": 0.2}]
    world = World(sim(faults), 0, URDF)
    clock = VirtualClock()
    arm = SimArmBus(world, clock, [1, 2, 3])
    haptic = SimHapticBus(world, clock)
    seen: dict[str, Any] = {}

    async def body() -> None:
        await arm.open()
        await clock.sleep_until(0.05)
        seen["before"] = await arm.read()
        await arm.write_goals(np.array([0.1, 0.2, 0.0]))
        await clock.sleep_until(0.15)
        seen["during"] = await arm.read()
        seen["haptic"] = await haptic.read()
        await arm.write_goals(np.array([0.3, 0.4, 1.0]))  # the gripper (id 3) does not hear it
        await clock.sleep_until(0.29)
        await clock.sleep_until(0.35)
        seen["after"] = await arm.read()

    run(clock, body)
    before, during, after = seen["before"], seen["during"], seen["after"]
    assert before.valid and not during.valid and after.valid
    assert during.stamp_s == before.stamp_s  # the age grows
    assert seen["haptic"].valid  # another bus is not affected
    q = world.uam_arm_state()[0]
    assert q[2] < 0.1  # the gripper stayed at its old goal (0.0)
    assert q[0] > 0.2  # the others took the new one


def test_a_link_loss_drops_setpoints_freezes_attitude_and_loses_the_link() -> None:
    faults = [{"at_s": 0.5, "kind": "autopilot_link_loss", "duration_s": 3.0}]
    world = World(sim(faults), 0, URDF)
    clock = VirtualClock()
    ap = SimAutopilot(world, clock, 2.5)
    seen: dict[str, Any] = {}
    setpoint = AttitudeSetpoint(0.0, np.zeros(3), 2.7 * 9.81, 0.5)

    async def body() -> None:
        await ap.open()
        while clock.now() < 3.6:
            ap.latest_attitude()  # as the daemon does every tick
            ap.status()
            await ap.send_setpoint(setpoint)
            if abs(clock.now() - 0.4) < 1e-9:
                seen["before"] = ap.latest_attitude()
            if abs(clock.now() - 3.0) < 1e-9:
                seen["stale"] = ap.latest_attitude()
                seen["status"] = ap.status()
                seen["health"] = ap.health()
                seen["command"] = await ap.command("hold")
            await clock.sleep_until(round(clock.now() + 0.004, 9))
        seen["after"] = ap.latest_attitude()
        seen["status_after"] = ap.status()

    run(clock, body)
    stale = seen["stale"]
    assert stale is not None and stale.stamp_s < 0.5  # the last attitude heard before the loss
    assert not seen["status"].connected and seen["status"].heartbeat_age_s == pytest.approx(2.5)
    assert seen["health"].state is HealthState.LOST
    assert seen["command"].outcome is CommandOutcome.DENIED
    assert ap.setpoints_lost == pytest.approx(750, abs=2)  # 3 s at 250 Hz
    assert seen["status_after"].connected and seen["after"].stamp_s == pytest.approx(3.6, abs=0.005)
    # PX4 heard no setpoint for 3 s: its offboard-loss failsafe took over
    assert any("Failsafe activated" in t.text for t in ap.statustexts), [t.text for t in ap.statustexts]


def test_a_stall_stops_every_waiter_on_the_virtual_clock_for_its_window() -> None:
    # given a clock with a stall of 3 s at 1 s and a task ticking every 10 ms
    clock = VirtualClock()
    clock.add_stall(1.0, 3.0)
    ticks: list[float] = []

    async def body() -> None:
        t = 0.0
        while t < 5.0:
            t = round(t + 0.01, 9)
            await clock.sleep_until(t)
            ticks.append(clock.now())

    run(clock, body)
    # then no tick runs in [1, 4); the first one after it sees the clock jumped to 4 s
    assert not any(1.0 <= t < 4.0 for t in ticks)
    assert ticks[ticks.index(0.99) + 1] == 4.0


def test_build_devices_puts_the_stalls_on_the_virtual_clock() -> None:
    params = load_params(
        [resolve_scenario("plug_pull")], ["sim.faults=[{at_s: 2.0, kind: stall, duration_s: 1.5}]"]
    )
    clock = VirtualClock()
    build_devices(params, clock, seed=0)
    woke: list[float] = []

    async def body() -> None:
        await clock.sleep_until(2.5)
        woke.append(clock.now())

    run(clock, body)
    assert woke == [3.5]


def test_through_a_stall_px4_steps_on_even_when_another_device_advances_the_world_first() -> None:
    # given a stall in the schedule, PX4 flying a pitch-rate setpoint until 1 s, then nothing
    world = World(sim([{"at_s": 1.0, "kind": "stall", "duration_s": 2.0}]), 0, URDF)
    clock = VirtualClock()
    ap = SimAutopilot(world, clock, 2.5)
    haptic = SimHapticBus(world, clock)
    setpoint = AttitudeSetpoint(0.0, np.array([0.0, 0.3, 0.0]), 2.7 * 9.81, 0.5)

    async def body() -> None:
        await ap.open()
        while clock.now() < 1.0:
            ap.latest_attitude()
            await ap.send_setpoint(setpoint)
            await clock.sleep_until(round(clock.now() + 0.004, 9))
        await clock.sleep_until(3.0)
        # when the haptic bus is the first device used at resume
        await haptic.read()

    run(clock, body)
    # then PX4's offboard-loss failsafe (0.5 s) flew the vehicle in the window: it levelled it, rather
    # than the world flying the held 0.3 rad/s pitch rate for 2 s (0.9 rad more)
    assert any("Failsafe activated" in t.text for t in ap.statustexts)
    assert abs(world.truth().euler_rad[1]) < 0.5


def test_an_imu_offset_moves_the_accelerometer_readings_in_its_window_only() -> None:
    faults = [{"at_s": 0.2, "kind": "imu_offset", "offset_m_s2": [5.0, 0.0, -1.0], "duration_s": 0.098}]
    clean = SimAutopilot(World(sim([]), 0, URDF), VirtualClock(), 2.5)
    world = World(sim(faults), 0, URDF)
    clock = VirtualClock()
    ap = SimAutopilot(world, clock, 2.5)
    clean_clock = clean._clock  # the same ticks on an undisturbed world of the same seed
    seen: list[tuple[float, Any, Any]] = []

    async def body() -> None:
        await ap.open()
        while clock.now() < 0.4:
            seen.append((clock.now(), ap.latest_attitude(), None))
            await clock.sleep_until(round(clock.now() + 0.004, 9))

    run(clock, body)
    ref: list[Any] = []

    async def body_clean() -> None:
        await clean.open()
        while clean_clock.now() < 0.4:
            ref.append(clean.latest_attitude())
            await clean_clock.sleep_until(round(clean_clock.now() + 0.004, 9))

    run(clean_clock, body_clean)
    assert len(ref) == len(seen)
    for (t, reading, _), base in zip(seen, ref, strict=True):
        d = np.subtract(reading.specific_force_m_s2, base.specific_force_m_s2)
        if 0.2 <= t < 0.298:
            np.testing.assert_allclose(d, [5.0, 0.0, -1.0], atol=1e-9)
        else:
            np.testing.assert_allclose(d, 0.0, atol=1e-12)
