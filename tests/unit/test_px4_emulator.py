"""drivers.emulators.px4: a PX4-like autopilot on UDP loopback, checked from the outside through pymavlink.

Most tests talk to a running emulator over a real UDP socket on the monotonic clock, as teleopd's
driver will: a small pymavlink peer (component 191, an onboard computer) sends and collects messages.
They await conditions with timeouts and assert rates only within generous bounds. The commander's
decision tables, the frame maps and the parameter encoding are also checked directly (no sockets).
"""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import math
import random
import struct
from collections.abc import Callable, Coroutine
from pathlib import Path
from typing import Any

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as mav

from drivers.emulators.px4 import Px4Emulator, create_emulator
from drivers.emulators.px4_commander import (
    ACCEPTED,
    DENIED,
    PARAM_SPECS,
    TEMPORARILY_REJECTED,
    Commander,
    ParamStore,
)
from drivers.emulators.px4_protocol import (
    DISARM,
    LAND,
    LOITER,
    MISSION,
    OFFBOARD,
    POSCTL,
    STABILIZED,
    TERMINATION,
    WorldFrame,
    body_flu_frd,
    decode_set_mode,
    euler_from_quaternion,
    euler_world_wire,
    mode_named,
    offboard_loss_target,
    param_from_wire,
    param_to_wire,
    quaternion_from_euler,
    quaternion_world_wire,
    vector_world_wire,
)
from drivers.emulators.px4_telemetry import CAPABILITIES
from drivers.emulators.px4_vehicle import FlightController, PointMassPlant, WorldPlant
from teleopd.clock import MonotonicClock
from teleopd.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
URDF = ROOT / "config" / "haptic_arm.urdf"
WAIT_S = 2.0
"""Generous bound for anything the emulator should answer "at once" (a loaded CI machine)."""
BODY_RATES_ONLY = 128
"""SET_ATTITUDE_TARGET type_mask: attitude ignored -> body rates + thrust [fact sheet section 5]."""
ONBOARD = 191
"""MAV_COMP_ID_ONBOARD_COMPUTER: the test peer's component id."""


# ---- the test peer -----------------------------------------------------------------------------------


class Peer(asyncio.DatagramProtocol):
    """A pymavlink endpoint on UDP loopback that records every message it gets."""

    def __init__(self, system_id: int = 1, component_id: int = ONBOARD) -> None:
        self.mav = mav.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        self.received: list[tuple[float, Any]] = []
        self.transport: asyncio.DatagramTransport | None = None
        self.remote: tuple[str, int] | None = None
        self._mark = 0
        """Index into ``received`` at the last send: :meth:`wait_for` looks for replies from there."""
        self._event = asyncio.Event()
        self._loop = asyncio.get_running_loop()

    def connection_made(self, transport: Any) -> None:
        self.transport = transport

    def datagram_received(self, data: bytes, addr: Any) -> None:
        self.mav.buf = bytearray()
        self.mav.buf_index = 0
        for msg in self.mav.parse_buffer(data) or []:
            self.received.append((self._loop.time(), msg))
        if self.remote is None:
            self.remote = (addr[0], addr[1])
        self._event.set()

    @property
    def address(self) -> tuple[str, int]:
        assert self.transport is not None
        host, port = self.transport.get_extra_info("sockname")[:2]
        return (host, port)

    def send(self, msg: Any, to: tuple[str, int] | None = None) -> None:
        assert self.transport is not None
        target = to or self.remote
        assert target is not None, "no address to send to"
        self._mark = len(self.received)
        self.transport.sendto(msg.pack(self.mav), target)
        self.mav.seq = (self.mav.seq + 1) % 256

    def send_raw(self, data: bytes, to: tuple[str, int]) -> None:
        assert self.transport is not None
        self._mark = len(self.received)
        self.transport.sendto(data, to)

    def of_type(self, kind: str, since: float = -math.inf) -> list[Any]:
        return [m for t, m in self.received if m.get_type() == kind and t >= since]

    async def wait_for(
        self, kind: str, predicate: Callable[[Any], bool] = lambda m: True, timeout_s: float = WAIT_S
    ) -> Any:
        """The first message of ``kind`` satisfying ``predicate`` received since the last send (a reply may
        come before its ACK, e.g. a STATUSTEXT), waiting up to ``timeout_s`` for it."""
        start = self._mark
        deadline = self._loop.time() + timeout_s
        while True:
            for _, msg in self.received[start:]:
                if msg.get_type() == kind and predicate(msg):
                    return msg
            start = len(self.received)
            remaining = deadline - self._loop.time()
            if remaining <= 0:
                raise AssertionError(f"no {kind} within {timeout_s} s")
            self._event.clear()
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._event.wait(), timeout=remaining)

    async def command(self, command: int, *params: float, target: tuple[int, int] = (1, 1)) -> Any:
        """Send COMMAND_LONG and return its COMMAND_ACK."""
        p = [*params, *([0.0] * (7 - len(params)))]
        self.send(self.mav.command_long_encode(target[0], target[1], command, 0, *p))
        return await self.wait_for("COMMAND_ACK", lambda m: m.command == command)

    def rate_setpoint(
        self, rates_frd: tuple[float, float, float] = (0.0, 0.0, 0.0), thrust: float = 0.5
    ) -> None:
        self.send(
            self.mav.set_attitude_target_encode(0, 1, 1, BODY_RATES_ONLY, [1, 0, 0, 0], *rates_frd, thrust)
        )


async def connect(emulator: Px4Emulator) -> Peer:
    """A peer that has introduced itself (HEARTBEAT as an onboard computer) to a started emulator."""
    loop = asyncio.get_running_loop()
    _, peer = await loop.create_datagram_endpoint(Peer, local_addr=("127.0.0.1", 0))
    peer.remote = emulator.address
    peer.send(peer.mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
    await peer.wait_for("ATTITUDE")
    return peer


def run(body: Callable[..., Coroutine[Any, Any, None]], **emulator_kwargs: Any) -> None:
    """Run ``body(emulator, peer, clock)`` against a started point-mass emulator; always stop it."""

    # The emulator now starts on the ground disarmed by default; these tests fly from the in-air start
    # unless they say otherwise.
    emulator_kwargs.setdefault("start_armed", True)
    emulator_kwargs.setdefault("start_position_m", (0.0, 0.0, 1.0))

    async def main() -> None:
        clock = MonotonicClock()
        emulator = Px4Emulator(clock, **emulator_kwargs)
        await emulator.start()
        peer = await connect(emulator)
        try:
            await body(emulator, peer, clock)
            assert emulator.counters["handler_errors"] == 0
        finally:
            await emulator.stop()
            assert peer.transport is not None
            peer.transport.close()

    asyncio.run(main())


async def stream_setpoints(peer: Peer, duration_s: float, period_s: float = 0.02, **kwargs: Any) -> None:
    end = asyncio.get_running_loop().time() + duration_s
    while asyncio.get_running_loop().time() < end:
        peer.rate_setpoint(**kwargs)
        await asyncio.sleep(period_s)


async def until(condition: Callable[[], bool], timeout_s: float = WAIT_S, what: str = "condition") -> None:
    deadline = asyncio.get_running_loop().time() + timeout_s
    while not condition():
        if asyncio.get_running_loop().time() > deadline:
            raise AssertionError(f"{what} not reached within {timeout_s} s")
        await asyncio.sleep(0.005)


# ---- heartbeat and streams ---------------------------------------------------------------------------


def test_heartbeat_says_quadrotor_px4_armed_in_posctl_by_default() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a default emulator (armed, in flight, POSCTL), when its heartbeat arrives,
        hb = await peer.wait_for("HEARTBEAT")
        # then it is PX4's: quadrotor, POSCTL in custom_mode, CUSTOM_MODE + ARMED + MANUAL + STABILIZE.
        assert hb.type == mav.MAV_TYPE_QUADROTOR and hb.autopilot == mav.MAV_AUTOPILOT_PX4
        assert hb.custom_mode == 0x00030000 and mavutil.mode_string_v10(hb) == "POSCTL"
        assert hb.base_mode == 1 | 128 | 64 | 16
        assert hb.system_status == mav.MAV_STATE_ACTIVE
        assert hb.get_srcSystem() == 1 and hb.get_srcComponent() == 1

    run(body, heartbeat_rate_hz=20.0)


def test_heartbeat_of_a_disarmed_emulator_has_no_armed_flag_and_standby_status() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given an emulator started disarmed on the ground, when its heartbeat arrives,
        hb = await peer.wait_for("HEARTBEAT")
        # then bit 128 is clear and the state is STANDBY.
        assert not hb.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED and hb.system_status == mav.MAV_STATE_STANDBY
        assert not emulator.armed

    run(body, heartbeat_rate_hz=20.0, start_armed=False, start_position_m=(0.0, 0.0, 0.0))


def test_streams_run_at_px4_onboard_default_rates() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator at its default rates, when we listen for 0.5 s,
        t0 = asyncio.get_running_loop().time()
        await asyncio.sleep(0.5)
        counts = {k: len(peer.of_type(k, since=t0)) for k in ("ATTITUDE", "ATTITUDE_QUATERNION")}
        counts["LOCAL_POSITION_NED"] = len(peer.of_type("LOCAL_POSITION_NED", since=t0))
        # then (generous bounds) ATTITUDE ~100 Hz, ATTITUDE_QUATERNION ~50 Hz, LOCAL_POSITION_NED ~30 Hz,
        assert 35 <= counts["ATTITUDE"] <= 65
        assert 17 <= counts["ATTITUDE_QUATERNION"] <= 33
        assert 10 <= counts["LOCAL_POSITION_NED"] <= 20
        # the autopilot's time_boot_ms advances by the stream period (median 10 ms),
        stamps = [m.time_boot_ms for m in peer.of_type("ATTITUDE", since=t0)]
        gaps = sorted(b - a for a, b in itertools.pairwise(stamps))
        assert 8 <= gaps[len(gaps) // 2] <= 12
        # and GET_MESSAGE_INTERVAL reports PX4's onboard defaults, HEARTBEAT at 1 Hz included.
        expected_us = {0: 1_000_000, 30: 10_000, 31: 20_000, 32: 33_333}
        for msg_id, interval_us in expected_us.items():
            peer.send(peer.mav.command_long_encode(1, 1, 510, 0, msg_id, 0, 0, 0, 0, 0, 0))
            reply = await peer.wait_for("MESSAGE_INTERVAL")
            assert (reply.message_id, reply.interval_us) == (msg_id, interval_us)

    run(body)


def test_set_message_interval_speeds_up_and_turns_off_a_stream() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given ATTITUDE at its default 100 Hz, when the driver asks for 250 Hz (4000 us),
        ack = await peer.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, 4000)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        t0 = asyncio.get_running_loop().time()
        await asyncio.sleep(0.3)
        # then about 75 arrive in 0.3 s (well above the 30 of the default rate),
        assert len(peer.of_type("ATTITUDE", since=t0)) >= 50
        # and GET_MESSAGE_INTERVAL reports 4000 us;
        peer.send(
            peer.mav.command_long_encode(1, 1, mav.MAV_CMD_GET_MESSAGE_INTERVAL, 0, 30, 0, 0, 0, 0, 0, 0)
        )
        interval = await peer.wait_for("MESSAGE_INTERVAL", lambda m: m.message_id == 30)
        assert interval.interval_us == 4000
        # when it asks for -1, the stream stops; an unknown stream is FAILED.
        await peer.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_ATTITUDE, -1)
        await asyncio.sleep(0.05)
        t1 = asyncio.get_running_loop().time()
        await asyncio.sleep(0.2)
        assert peer.of_type("ATTITUDE", since=t1) == []
        failed = await peer.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_BATTERY_STATUS, 1000)
        assert failed.result == mav.MAV_RESULT_FAILED

    run(body)


def test_attitude_quaternion_and_attitude_describe_the_same_frd_attitude() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a vehicle rolled and pitched by offboard body rates (FRD roll + and pitch +),
        await stream_setpoints(peer, 0.1)
        assert (await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)).result == mav.MAV_RESULT_ACCEPTED
        await stream_setpoints(peer, 0.2, rates_frd=(0.6, 0.45, 0.0))
        peer.rate_setpoint((0.0, 0.0, 0.0))
        await asyncio.sleep(0.05)
        # when both messages arrive,
        att = await peer.wait_for("ATTITUDE")
        q = await peer.wait_for("ATTITUDE_QUATERNION")
        # then the roll and pitch are positive in FRD (PX4's convention), and the quaternion is the same
        # rotation as the Euler angles (the vehicle is no longer turning).
        assert att.roll > 0.05 and att.pitch > 0.05
        roll, pitch, yaw = euler_from_quaternion((q.q1, q.q2, q.q3, q.q4))
        assert roll == pytest.approx(att.roll, abs=1e-3) and pitch == pytest.approx(att.pitch, abs=1e-3)
        assert yaw == pytest.approx(att.yaw, abs=1e-3)

    run(body)


# ---- arming ------------------------------------------------------------------------------------------


def test_arm_then_disarm_on_the_ground_are_accepted_and_show_in_the_heartbeat() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a disarmed vehicle on the ground, when it is armed,
        ack = await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        # then the ACK is ACCEPTED, addressed to us, and the next heartbeat has the armed flag;
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert (ack.target_system, ack.target_component) == (1, ONBOARD)
        await peer.wait_for("HEARTBEAT", lambda m: bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED))
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "Armed by external command")
        # when it is disarmed, the same.
        assert (await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)).result == mav.MAV_RESULT_ACCEPTED
        await peer.wait_for("HEARTBEAT", lambda m: not m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
        assert not emulator.armed

    run(body, heartbeat_rate_hz=20.0, start_armed=False, start_position_m=(0.0, 0.0, 0.0))


def test_disarm_in_flight_is_refused_but_the_21196_kill_disarms() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given an armed vehicle in flight, when a plain disarm comes,
        ack = await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0)
        # then PX4 refuses it and says why;
        assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        text = await peer.wait_for("STATUSTEXT", lambda m: "Disarming denied" in m.text)
        assert text.text == "Disarming denied: not landed" and text.severity == mav.MAV_SEVERITY_CRITICAL
        assert emulator.armed
        # when the kill (param2 21196) comes, it disarms at once, in flight.
        assert (
            await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
        ).result == mav.MAV_RESULT_ACCEPTED
        assert not emulator.armed

    run(body)


def test_arm_with_an_unsupported_param1_gets_a_statustext_and_no_ack() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a disarmed vehicle, when COMPONENT_ARM_DISARM comes with param1 = 2,
        peer.send(peer.mav.command_long_encode(1, 1, 400, 0, 2, 0, 0, 0, 0, 0, 0))
        # then PX4 complains in a STATUSTEXT and sends no ACK (Commander leaves the result UNSUPPORTED
        # and answers nothing).
        await peer.wait_for("STATUSTEXT", lambda m: m.text.startswith("Unsupported ARM_DISARM param"))
        await asyncio.sleep(0.1)
        assert peer.of_type("COMMAND_ACK") == []
        assert not emulator.armed

    run(body, start_armed=False, start_position_m=(0.0, 0.0, 0.0))


def test_scripted_preflight_failure_refuses_arming_with_the_reason() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a scripted preflight failure, when arming is asked (even with 21196: MAVLink arming
        # always runs the checks),
        emulator.deny_arming("battery low")
        ack = await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196)
        # then it is TEMPORARILY_REJECTED with the reason; once cleared, arming works.
        assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "Arming denied: battery low")
        emulator.deny_arming(None)
        assert (await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mav.MAV_RESULT_ACCEPTED

    run(body, start_armed=False, start_position_m=(0.0, 0.0, 0.0))


def test_arming_without_takeoff_auto_disarms_after_com_disarm_prflt() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given COM_DISARM_PRFLT 0.2 s, when the vehicle is armed on the ground and does not take off,
        await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        # then it disarms by itself.
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "Disarmed by auto preflight disarming")
        assert not emulator.armed

    run(body, start_armed=False, start_position_m=(0.0, 0.0, 0.0), disarm_preflight_delay_s=0.2)


# ---- modes -------------------------------------------------------------------------------------------


def test_offboard_is_refused_without_setpoints_and_accepted_with_a_stream_above_2_hz() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given no setpoints, when OFFBOARD is asked (DO_SET_MODE 1, 6, 0),
        ack = await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        # then it is refused, with PX4's text;
        assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        await peer.wait_for(
            "STATUSTEXT", lambda m: m.text == "Switching to Offboard is currently not available"
        )
        # given one setpoint 0.6 s ago (slower than 2 Hz), still refused;
        peer.rate_setpoint()
        await asyncio.sleep(0.6)
        assert (
            await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        ).result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        # given a 50 Hz stream, accepted, and the heartbeat says OFFBOARD with only CUSTOM_MODE + ARMED.
        await stream_setpoints(peer, 0.2)
        assert (await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)).result == mav.MAV_RESULT_ACCEPTED
        hb = await peer.wait_for("HEARTBEAT", lambda m: m.custom_mode == 0x00060000)
        assert hb.base_mode == 1 | 128 and mavutil.mode_string_v10(hb) == "OFFBOARD"
        assert emulator.mode == "OFFBOARD" and emulator.setpoints_received >= 5

    run(body, heartbeat_rate_hz=20.0)


def test_hold_and_land_by_do_set_mode_and_nav_land_then_auto_disarm_on_the_ground() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a vehicle at 0.2 m in POSCTL, when Hold is asked (1, 4, 3),
        assert (await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 3)).result == mav.MAV_RESULT_ACCEPTED
        hb = await peer.wait_for("HEARTBEAT", lambda m: m.custom_mode == 0x03040000)
        assert mavutil.mode_string_v10(hb) == "LOITER" and emulator.mode == "LOITER"
        # when NAV_LAND comes, then Land (AUTO.LAND) with "Landing at current position",
        assert (await peer.command(mav.MAV_CMD_NAV_LAND)).result == mav.MAV_RESULT_ACCEPTED
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "Landing at current position")
        await peer.wait_for("HEARTBEAT", lambda m: m.custom_mode == 0x06040000)
        # the vehicle descends (LOCAL_POSITION_NED z grows towards 0 from -0.2: FRD z is down),
        descending = await peer.wait_for("LOCAL_POSITION_NED", lambda m: m.vz > 0.2)
        assert -0.2 < descending.z < 0.0
        # and once on the ground PX4 disarms by itself after COM_DISARM_LAND (0.1 s here).
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "Disarmed by landing")
        last = peer.of_type("LOCAL_POSITION_NED")[-1]
        assert last.z == pytest.approx(0.0, abs=1e-6) and not emulator.armed

    run(body, heartbeat_rate_hz=20.0, start_position_m=(0.0, 0.0, 0.2), disarm_land_delay_s=0.1)


def test_nav_takeoff_over_the_wire_climbs_to_mis_takeoff_alt_then_holds_and_lands_back() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a vehicle on the ground, disarmed in POSCTL, MIS_TAKEOFF_ALT 0.6 m,
        # when NAV_TAKEOFF comes disarmed, then it is refused (arm first);
        ack = await peer.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        assert ack.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        # armed, then AUTO.TAKEOFF,
        assert (await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mav.MAV_RESULT_ACCEPTED
        ack = await peer.command(mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, math.nan)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        await peer.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "TAKEOFF")
        # and it climbs (FRD z goes negative) until PX4 switches to Hold by itself near 0.6 m.
        await peer.wait_for("HEARTBEAT", lambda m: m.custom_mode == 0x03040000, timeout_s=5.0)
        up = peer.of_type("LOCAL_POSITION_NED")[-1]
        assert -0.7 < up.z < -0.5 and emulator.mode == "LOITER"
        # NAV_LAND then brings it down and PX4 disarms on the ground, back in a mode that allows arming.
        assert (await peer.command(mav.MAV_CMD_NAV_LAND)).result == mav.MAV_RESULT_ACCEPTED
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "Disarmed by landing", timeout_s=5.0)
        assert not emulator.armed and emulator.mode == "LOITER"
        assert (await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mav.MAV_RESULT_ACCEPTED

    run(
        body,
        heartbeat_rate_hz=20.0,
        start_armed=False,
        start_position_m=(0.0, 0.0, 0.0),
        takeoff_altitude_m=0.6,
        disarm_land_delay_s=0.1,
    )


def test_do_set_mode_with_the_packed_custom_mode_word_is_acked_but_changes_nothing() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given POSCTL, when DO_SET_MODE carries the packed word 0x00060000 in param2 (a common bug),
        ack = await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, float(0x00060000), 0)
        # then PX4 answers ACCEPTED (its uint8 cast matches no mode) and the mode is unchanged.
        assert ack.result == mav.MAV_RESULT_ACCEPTED and emulator.mode == "POSCTL"
        hb = await peer.wait_for("HEARTBEAT")
        assert hb.custom_mode == 0x00030000

    run(body, heartbeat_rate_hz=20.0)


def test_set_mode_message_is_acked_as_do_set_mode() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given POSCTL, when the deprecated SET_MODE asks for Hold (custom_mode 0x03040000),
        peer.send(peer.mav.set_mode_encode(1, 1, 0x03040000))
        # then the ACK is for command 176 and the mode is LOITER.
        ack = await peer.wait_for("COMMAND_ACK")
        assert ack.command == mav.MAV_CMD_DO_SET_MODE and ack.result == mav.MAV_RESULT_ACCEPTED
        assert emulator.mode == "LOITER"

    run(body)


def test_modes_the_emulator_does_not_fly_are_refused_with_a_reason() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given POSCTL, when Mission (1, 4, 4) or Return (NAV_RETURN_TO_LAUNCH) is asked,
        mission = await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 4, 4)
        rtl = await peer.command(mav.MAV_CMD_NAV_RETURN_TO_LAUNCH)
        # then both are TEMPORARILY_REJECTED with PX4's "not available" text, the mode is unchanged.
        assert mission.result == rtl.result == mav.MAV_RESULT_TEMPORARILY_REJECTED
        await peer.wait_for(
            "STATUSTEXT", lambda m: m.text == "Switching to Return is currently not available"
        )
        assert emulator.mode == "POSCTL"

    run(body)


def test_force_mode_changes_the_reported_mode_without_any_command() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given OFFBOARD under a stream, when PX4 switches to Hold by itself (e.g. an RC switch),
        await stream_setpoints(peer, 0.1)
        await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        emulator.force_mode("AUTO.LOITER")
        # then the next heartbeat says LOITER (the driver's "mode lost" case).
        await peer.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "LOITER")
        assert emulator.mode == "LOITER"

    run(body, heartbeat_rate_hz=20.0)


def test_flight_termination_needs_armed_and_then_reports_termination() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given an armed vehicle, when DO_FLIGHTTERMINATION param1 0 comes, then DENIED;
        assert (await peer.command(mav.MAV_CMD_DO_FLIGHTTERMINATION, 0)).result == mav.MAV_RESULT_DENIED
        # with param1 1, ACCEPTED and the heartbeat reports FLIGHT_TERMINATION.
        assert (await peer.command(mav.MAV_CMD_DO_FLIGHTTERMINATION, 1)).result == mav.MAV_RESULT_ACCEPTED
        hb = await peer.wait_for("HEARTBEAT", lambda m: m.system_status == mav.MAV_STATE_FLIGHT_TERMINATION)
        assert (hb.custom_mode >> 16) & 0xFF == 10

    run(body, heartbeat_rate_hz=20.0)


# ---- the offboard-loss failsafe ----------------------------------------------------------------------


def test_offboard_loss_lands_after_com_of_loss_t_and_resumes_offboard_when_setpoints_return() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given OFFBOARD under a stream, COM_OF_LOSS_T 0.2 s and PX4's defaults (COM_OBL_RC_ACT 0
        # Position; without RC that becomes NAV_RCL_ACT 2 Return; without a global position, Land),
        await stream_setpoints(peer, 0.1)
        assert (await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)).result == mav.MAV_RESULT_ACCEPTED
        await stream_setpoints(peer, 0.1)
        # when the setpoints stop,
        stopped = asyncio.get_running_loop().time()
        hb = await peer.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "LAND")
        left = asyncio.get_running_loop().time()
        # then after about COM_OF_LOSS_T PX4 lands, in failsafe (CRITICAL), and says so;
        assert 0.15 <= left - stopped <= 1.5
        assert hb.system_status == mav.MAV_STATE_CRITICAL and emulator.in_failsafe
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "Failsafe activated")
        # when the setpoints come back, PX4 flies OFFBOARD again by itself (the intended mode never
        # changed; the fallback clears with its condition), with no command.
        n_commands = len(emulator.commands)
        peer.rate_setpoint()
        hb = await peer.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "OFFBOARD")
        assert hb.system_status == mav.MAV_STATE_ACTIVE and not emulator.in_failsafe
        assert len(emulator.commands) == n_commands

    run(body, heartbeat_rate_hz=20.0, com_of_loss_t_s=0.2)


def test_offboard_loss_holds_when_the_rc_loss_action_is_hold() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given NAV_RCL_ACT 1 (Hold) and no RC, in OFFBOARD, when the setpoints stop,
        await stream_setpoints(peer, 0.1)
        await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        # then the Position fallback becomes Hold.
        await peer.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) == "LOITER")
        assert emulator.in_failsafe

    run(body, heartbeat_rate_hz=20.0, com_of_loss_t_s=0.15, rc_loss_action=1)


def test_an_operator_mode_change_during_the_failsafe_ends_it_and_offboard_does_not_come_back() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given the offboard-loss failsafe flying Land,
        await stream_setpoints(peer, 0.1)
        await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        await until(lambda: emulator.in_failsafe, what="the failsafe")
        # when the operator asks for POSCTL and setpoints then return,
        assert (await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 3, 0)).result == mav.MAV_RESULT_ACCEPTED
        await stream_setpoints(peer, 0.1)
        # then PX4 stays in POSCTL (the new intention), out of the failsafe.
        assert emulator.mode == "POSCTL" and not emulator.in_failsafe

    run(body, com_of_loss_t_s=0.15)


def test_offboard_loss_with_the_land_action_lands_at_once_without_a_hold_first() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given COM_OBL_RC_ACT 4 (Land), in OFFBOARD, when the setpoints stop,
        await stream_setpoints(peer, 0.1)
        await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        await stream_setpoints(peer, 0.1)
        # then PX4 lands, with no Hold before it (COM_FAIL_ACT_T does not delay this fallback), even
        # though COM_FAIL_ACT_T is 5 s.
        hb = await peer.wait_for("HEARTBEAT", lambda m: mavutil.mode_string_v10(m) != "OFFBOARD")
        assert mavutil.mode_string_v10(hb) == "LAND" and emulator.params.get("COM_FAIL_ACT_T") == 5.0

    run(body, heartbeat_rate_hz=50.0, com_of_loss_t_s=0.1, offboard_loss_action=4)


def test_without_resume_the_failsafe_mode_stays_when_setpoints_return() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given resume_offboard_on_signal False (a test knob, not PX4) and the failsafe flying Hold
        # (NAV_RCL_ACT 1),
        await stream_setpoints(peer, 0.1)
        await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        await until(lambda: emulator.in_failsafe, what="the failsafe")
        # when setpoints return, then the vehicle stays in Hold until the operator asks for OFFBOARD.
        await stream_setpoints(peer, 0.1)
        assert emulator.mode == "LOITER"
        assert (await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)).result == mav.MAV_RESULT_ACCEPTED
        assert emulator.mode == "OFFBOARD" and not emulator.in_failsafe

    run(body, com_of_loss_t_s=0.15, resume_offboard_on_signal=False, rc_loss_action=1)


def test_a_link_loss_drops_everything_both_ways_and_triggers_px4s_failsafe() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given OFFBOARD under a stream, when the link is cut,
        await stream_setpoints(peer, 0.1)
        await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)
        emulator.set_link_loss(True)
        cut = asyncio.get_running_loop().time()
        await stream_setpoints(peer, 0.3)
        # then nothing arrives, the setpoints sent meanwhile are dropped (the failsafe acts),
        await asyncio.sleep(0.05)
        assert [m for t, m in peer.received if t > cut + 0.02] == []
        assert emulator.counters["datagrams_dropped_link_loss"] > 0
        assert emulator.mode == "LAND"
        # and when the link returns, the streams do too; the first setpoints put it back in OFFBOARD.
        emulator.set_link_loss(False)
        await peer.wait_for("ATTITUDE")
        assert emulator.mode == "LAND"
        peer.rate_setpoint()
        await until(lambda: emulator.mode == "OFFBOARD", what="OFFBOARD again")

    run(body, com_of_loss_t_s=0.15)


# ---- parameters, version, timesync -----------------------------------------------------------------


def test_param_request_read_of_com_of_loss_t_answers_param_value() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given COM_OF_LOSS_T 1.5 s, when it is read by name (index -1),
        peer.send(peer.mav.param_request_read_encode(1, 1, b"COM_OF_LOSS_T", -1))
        value = await peer.wait_for("PARAM_VALUE")
        # then PARAM_VALUE gives its name, float value, REAL32 type, index and count.
        assert value.param_id == "COM_OF_LOSS_T" and value.param_value == pytest.approx(1.5)
        assert value.param_type == mav.MAV_PARAM_TYPE_REAL32
        assert value.param_count == len(PARAM_SPECS) and value.param_index == list(PARAM_SPECS).index(
            "COM_OF_LOSS_T"
        )

    run(body, com_of_loss_t_s=1.5)


def test_int32_params_travel_bytewise_and_param_set_changes_the_failsafe_action() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given COM_OBL_RC_ACT (INT32), when it is set to 4 (the int's bytes in the float field),
        wire = struct.unpack("<f", struct.pack("<i", 4))[0]
        peer.send(peer.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", wire, mav.MAV_PARAM_TYPE_INT32))
        value = await peer.wait_for("PARAM_VALUE")
        # then the answer carries the same bytes, and the emulator's failsafe now lands.
        assert value.param_type == mav.MAV_PARAM_TYPE_INT32
        assert struct.unpack("<i", struct.pack("<f", value.param_value))[0] == 4
        assert emulator.params.get("COM_OBL_RC_ACT") == 4
        # An unknown name or a type mismatch is refused in a STATUSTEXT (PX4's wording).
        peer.send(peer.mav.param_set_encode(1, 1, b"NOT_A_PARAM", 1.0, mav.MAV_PARAM_TYPE_REAL32))
        await peer.wait_for("STATUSTEXT", lambda m: m.text == "[pm] unknown param: NOT_A_PARAM")
        peer.send(peer.mav.param_set_encode(1, 1, b"COM_OBL_RC_ACT", 1.0, mav.MAV_PARAM_TYPE_REAL32))
        await peer.wait_for(
            "STATUSTEXT", lambda m: m.text == "[pm] param types mismatch param: COM_OBL_RC_ACT"
        )
        assert emulator.params.get("COM_OBL_RC_ACT") == 4

    run(body)


def test_param_requests_to_system_0_or_for_unknown_names_get_no_answer() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator, when a read goes to system 0 and another asks an unknown name,
        peer.send(peer.mav.param_request_read_encode(0, 0, b"COM_OF_LOSS_T", -1))
        peer.send(peer.mav.param_request_read_encode(1, 1, b"NOPE", -1))
        # then nothing answers (PX4 ignores both), while a PARAM_REQUEST_LIST returns every parameter.
        await asyncio.sleep(0.15)
        assert peer.of_type("PARAM_VALUE") == []
        peer.send(peer.mav.param_request_list_encode(1, 1))
        await until(lambda: len(peer.of_type("PARAM_VALUE")) == len(PARAM_SPECS), what="all params")

    run(body)


def test_request_message_148_answers_autopilot_version_then_accepted() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator, when AUTOPILOT_VERSION is requested (REQUEST_MESSAGE param1 148),
        ack = await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, 148)
        # then the message came before the ACCEPTED ack: v1.14.3 release, PX4's capabilities;
        version = peer.of_type("AUTOPILOT_VERSION")
        assert ack.result == mav.MAV_RESULT_ACCEPTED and len(version) == 1
        assert version[0].flight_sw_version == 0x010E03FF
        assert version[0].capabilities == CAPABILITIES
        assert version[0].capabilities & mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
        # a message it has no stream for (BATTERY_STATUS: no battery model) is DENIED.
        assert (await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, 147)).result == mav.MAV_RESULT_DENIED

    run(body)


def test_timesync_request_gets_a_reply_echoing_ts1() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator, when a TIMESYNC request (tc1 0) comes,
        peer.send(peer.mav.timesync_encode(0, 123456789))
        reply = await peer.wait_for("TIMESYNC", lambda m: m.tc1 != 0)  # (not one of its own requests)
        # then the reply echoes ts1 and carries the autopilot's time in ns.
        assert reply.ts1 == 123456789 and reply.tc1 > 0

    run(body)


def test_the_emulator_starts_timesync_round_trips_and_estimates_the_peers_offset() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator, its TIMESYNC requests reach the peer (tc1 0, ts1 its boot time in ns)
        request = await peer.wait_for("TIMESYNC", lambda m: m.tc1 == 0)
        assert request.ts1 >= 0
        assert emulator.timesync is None
        # when the peer answers with a clock 5 s ahead of the emulator's boot clock,
        peer_offset_ns = 5_000_000_000
        peer.send(peer.mav.timesync_encode(request.ts1 + peer_offset_ns, request.ts1))
        await until(lambda: emulator.timesync is not None, what="an offset estimate")
        est = emulator.timesync
        assert est is not None
        # then its estimate is that offset, less half the round trip (the answer left at once)
        assert est.samples == 1 and 0.0 <= est.rtt_s < 0.5
        assert est.offset_s == pytest.approx(5.0 - est.rtt_s / 2, abs=1e-6)
        # and an answer echoing a time it never sent (in its future) is counted, not used
        peer.send(peer.mav.timesync_encode(1, 10**18))
        await until(lambda: emulator.counters["timesync_bad_answers"] == 1, what="the bad answer counted")
        assert emulator.timesync is est

    run(body)


def test_timesync_requests_can_be_turned_off() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        await asyncio.sleep(0.35)  # 3-4 requests at 10 Hz
        assert not [m for _, m in peer.received if m.get_type() == "TIMESYNC"]

    run(body, timesync_rate_hz=0.0)


# ---- addressing, garbage, mocap --------------------------------------------------------------------


def test_commands_to_another_system_are_failed_and_setpoints_to_it_do_not_count() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator (system 1), when a command goes to system 2,
        ack = await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 0, target=(2, 1))
        # then it is answered FAILED; a setpoint to system 2 is no proof of life.
        assert ack.result == mav.MAV_RESULT_FAILED
        peer.send(peer.mav.set_attitude_target_encode(0, 2, 1, BODY_RATES_ONLY, [1, 0, 0, 0], 0, 0, 0, 0.5))
        await until(lambda: emulator.counters["setpoints_not_addressed"] == 1)
        assert emulator.setpoints_received == 0

    run(body)


def test_packets_from_the_autopilots_own_ids_are_dropped() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a peer that (wrongly) uses the autopilot's own ids 1/1, when it sends an arm command,
        impostor = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        peer.send_raw(
            impostor.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0).pack(impostor),
            emulator.address,
        )
        # then PX4 ignores it (no ACK, still armed).
        await until(lambda: emulator.counters["own_id_packets"] == 1)
        assert peer.of_type("COMMAND_ACK") == [] and emulator.armed

    run(body)


def test_garbage_datagrams_are_counted_and_ignored_and_the_link_keeps_working() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator, when random bytes, truncated packets and a bad-CRC packet arrive,
        rng = random.Random(5)
        good = peer.mav.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(peer.mav)
        for _ in range(100):
            peer.send_raw(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 80))), emulator.address)
        peer.send_raw(good[: len(good) // 2], emulator.address)
        bad_crc = bytearray(good)
        bad_crc[-1] ^= 0xFF
        peer.send_raw(bytes(bad_crc), emulator.address)
        peer.send_raw(b"\xfd" + bytes(300), emulator.address)
        # then nothing crashes, the bad ones are counted, and a command afterwards is answered.
        ack = await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, 148)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        assert emulator.counters["bad_packets"] + emulator.counters["truncated_datagrams"] > 0
        assert emulator.counters["handler_errors"] == 0

    run(body)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=400))
def test_any_datagram_never_raises_out_of_the_receive_path(data: bytes) -> None:
    # Given an emulator that is not started (no socket: replies are dropped), when any bytes arrive,
    emulator = _UNSTARTED
    # then handle_datagram returns normally and counts no handler error.
    emulator.handle_datagram(data, ("127.0.0.1", 9))
    emulator.handle_datagram(b"\xfd" + data, ("127.0.0.1", 9))
    assert emulator.counters["handler_errors"] == 0


_UNSTARTED = Px4Emulator(MonotonicClock())


def test_mocap_messages_are_counted_and_kept_as_sent_with_whether_ekf2_fuses_them() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator, when an ODOMETRY (VISION, LOCAL_FRD) arrives,
        nan21 = [math.nan] * 21
        peer.send(
            peer.mav.odometry_encode(
                1000, mav.MAV_FRAME_LOCAL_FRD, mav.MAV_FRAME_BODY_FRD, 1.0, -2.0, -0.5,
                [0.9659, 0, 0, -0.2588], 0.2, -0.1, 0.05, 0, 0, 0, nan21, nan21, 0,
                mav.MAV_ESTIMATOR_TYPE_VISION,
            )
        )  # fmt: skip
        await until(lambda: emulator.mocap_received == 1)
        # then it is kept as sent, fused;
        m = emulator.last_mocap
        assert m is not None and m.kind == "odometry" and m.fused and m.frame_id == mav.MAV_FRAME_LOCAL_FRD
        assert m.position_m == pytest.approx((1.0, -2.0, -0.5)) and m.quaternion_wxyz[3] == pytest.approx(
            -0.2588
        )
        # an ODOMETRY with estimator MOCAP is not fused (EKF2 does not read it); a VISION_POSITION_ESTIMATE
        # is.
        peer.send(
            peer.mav.odometry_encode(
                2000,
                1,
                12,
                0,
                0,
                0,
                [1, 0, 0, 0],
                0,
                0,
                0,
                0,
                0,
                0,
                nan21,
                nan21,
                0,
                mav.MAV_ESTIMATOR_TYPE_MOCAP,
            )
        )
        await until(lambda: emulator.mocap_received == 2)
        assert emulator.last_mocap is not None and not emulator.last_mocap.fused
        peer.send(peer.mav.vision_position_estimate_encode(3000, 1.0, -2.0, -0.5, 0.0, 0.0, -0.5236))
        await until(lambda: emulator.mocap_received == 3)
        vpe = emulator.last_mocap
        assert vpe is not None and vpe.kind == "vision_position_estimate" and vpe.fused
        assert euler_from_quaternion(vpe.quaternion_wxyz)[2] == pytest.approx(-0.5236, abs=1e-6)

    run(body)


# ---- what a ground station expects of a PX4 (fact sheet section 9) -----------------------------------

GROUND = {"start_armed": False, "start_position_m": (1.0, 2.0, 0.0)}
"""Emulator options: disarmed on the ground at W (1, 2, 0) (stated explicitly: the defaults may change)."""
FLYING = {"start_armed": True, "start_position_m": (0.0, 0.0, 1.0)}
"""Emulator options: armed in POSCTL, hovering 1 m up."""
MOCAP_PX4_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
)


def _ftp_payload(seq: int, opcode: int, data: bytes = b"", session: int = 0) -> list[int]:
    """A MAVLink FTP request payload (mavlink.io FTP: seq, session, opcode, size, req_opcode,
    burst_complete, padding, offset, data), padded to the field's 251 bytes."""
    head = seq.to_bytes(2, "little") + bytes([session, opcode, len(data), 0, 0, 0]) + bytes(4)
    return list((head + data).ljust(251, b"\0"))


def test_extended_sys_state_says_on_ground_disarmed_and_not_a_vtol() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a disarmed vehicle on the ground, when EXTENDED_SYS_STATE arrives (at its 5 Hz default),
        state = await peer.wait_for("EXTENDED_SYS_STATE")
        # then it is on the ground and not a VTOL,
        assert state.landed_state == mav.MAV_LANDED_STATE_ON_GROUND
        assert state.vtol_state == mav.MAV_VTOL_STATE_UNDEFINED
        # and its interval and SYS_STATUS's are PX4's onboard defaults (200 ms each).
        for msg_id in (mav.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, mav.MAVLINK_MSG_ID_SYS_STATUS):
            peer.send(peer.mav.command_long_encode(1, 1, 510, 0, msg_id, 0, 0, 0, 0, 0, 0))
            reply = await peer.wait_for("MESSAGE_INTERVAL", lambda m, i=msg_id: m.message_id == i)
            assert reply.interval_us == 200_000

    run(body, **GROUND)


def test_extended_sys_state_follows_the_flight_in_air_taking_off_and_landing() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a vehicle hovering in POSCTL, its landed state is IN_AIR;
        in_air = await peer.wait_for("EXTENDED_SYS_STATE")
        assert in_air.landed_state == mav.MAV_LANDED_STATE_IN_AIR
        # when PX4 flies AUTO.TAKEOFF (here forced: the takeoff command is not this test's), TAKEOFF;
        emulator.force_mode("TAKEOFF")
        peer.send(peer.mav.command_long_encode(1, 1, 512, 0, 245, 0, 0, 0, 0, 0, 0))
        taking_off = await peer.wait_for("EXTENDED_SYS_STATE")
        assert taking_off.landed_state == mav.MAV_LANDED_STATE_TAKEOFF
        # when it is told to land, LANDING while it descends.
        assert (await peer.command(mav.MAV_CMD_NAV_LAND)).result == mav.MAV_RESULT_ACCEPTED
        landing = await peer.wait_for("EXTENDED_SYS_STATE")
        assert landing.landed_state == mav.MAV_LANDED_STATE_LANDING

    run(body, **FLYING)


def test_sys_status_reports_a_mocap_px4s_sensors_healthy_no_battery_and_armability() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a disarmed emulator, when SYS_STATUS arrives,
        status = await peer.wait_for("SYS_STATUS")
        # then gyro, accel, mag, baro and the vision position are present, enabled and healthy,
        for field in ("present", "enabled", "health"):
            bits = getattr(status, f"onboard_control_sensors_{field}")
            assert bits & MOCAP_PX4_SENSORS == MOCAP_PX4_SENSORS, field
        # the pre-arm check passes, the battery is "not sent" (no battery model), the load is in 0..1000;
        assert status.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK
        assert (status.voltage_battery, status.current_battery, status.battery_remaining) == (0xFFFF, -1, -1)
        assert 0 < status.load < 1000
        # when a preflight check fails, the pre-arm bit is no longer healthy (still present).
        emulator.deny_arming("Preflight Fail: no mocap")
        peer.send(peer.mav.command_long_encode(1, 1, 512, 0, 1, 0, 0, 0, 0, 0, 0))
        failing = await peer.wait_for("SYS_STATUS")
        assert failing.onboard_control_sensors_present & mav.MAV_SYS_STATUS_PREARM_CHECK
        assert not failing.onboard_control_sensors_health & mav.MAV_SYS_STATUS_PREARM_CHECK

    run(body, **GROUND)


def test_home_position_is_denied_before_arming_then_sent_at_arming_and_on_request() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a disarmed vehicle on the ground at W (1, 2, 0), when a client asks for HOME_POSITION,
        denied = await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
        # then PX4 has no home yet: DENIED, and nothing is sent;
        assert denied.result == mav.MAV_RESULT_DENIED and peer.of_type("HOME_POSITION") == []
        # when it is armed, home is set where it stands and sent at once (FRD local frame: y and z flip);
        assert (await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mav.MAV_RESULT_ACCEPTED
        home = await peer.wait_for("HOME_POSITION")
        assert (home.x, home.y, home.z) == pytest.approx((1.0, -2.0, 0.0), abs=1e-6)
        assert home.latitude != 0 and list(home.q) == [1.0, 0.0, 0.0, 0.0]
        # and a request now gets it, then ACCEPTED.
        accepted = await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HOME_POSITION)
        assert accepted.result == mav.MAV_RESULT_ACCEPTED
        assert len(peer.of_type("HOME_POSITION")) >= 2

    run(body, **GROUND)


def test_request_message_answers_every_streamed_message_and_autopilot_version() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given an armed emulator (so home is set), when each streamed message is requested,
        streamed = {
            0: "HEARTBEAT",
            1: "SYS_STATUS",
            30: "ATTITUDE",
            31: "ATTITUDE_QUATERNION",
            32: "LOCAL_POSITION_NED",
            83: "ATTITUDE_TARGET",
            148: "AUTOPILOT_VERSION",
            242: "HOME_POSITION",
            245: "EXTENDED_SYS_STATE",
        }
        for msg_id, kind in streamed.items():
            start = len(peer.received)
            ack = await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, msg_id)
            # then each is answered ACCEPTED, the message having come before the ACK;
            assert ack.result == mav.MAV_RESULT_ACCEPTED, kind
            ack_index = next(i for i, (_, m) in enumerate(peer.received) if m is ack)
            assert any(m.get_type() == kind for _, m in peer.received[start:ack_index]), kind
        # a message without a stream here is DENIED, as PX4 answers one it cannot send.
        ack = await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_GPS_RAW_INT)
        assert ack.result == mav.MAV_RESULT_DENIED

    run(body, **FLYING, heartbeat_rate_hz=0.2)


def test_set_message_interval_reaches_the_new_streams_but_not_heartbeat_or_unknown_ids() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given EXTENDED_SYS_STATE at its 5 Hz default, when it is asked for at 50 Hz (20000 us),
        ack = await peer.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, 245, 20_000)
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        t0 = asyncio.get_running_loop().time()
        await asyncio.sleep(0.4)
        # then about 20 arrive in 0.4 s (the default rate gives 2);
        assert len(peer.of_type("EXTENDED_SYS_STATE", since=t0)) >= 10
        # interval 0 restores the default, which GET_MESSAGE_INTERVAL then reports;
        interval = mav.MAV_CMD_SET_MESSAGE_INTERVAL
        assert (await peer.command(interval, 245, 0)).result == mav.MAV_RESULT_ACCEPTED
        peer.send(peer.mav.command_long_encode(1, 1, 510, 0, 245, 0, 0, 0, 0, 0, 0))
        assert (await peer.wait_for("MESSAGE_INTERVAL")).interval_us == 200_000
        # -1 turns ATTITUDE_TARGET off;
        assert (await peer.command(interval, 83, -1)).result == mav.MAV_RESULT_ACCEPTED
        await asyncio.sleep(0.05)
        t1 = asyncio.get_running_loop().time()
        await asyncio.sleep(0.3)
        assert peer.of_type("ATTITUDE_TARGET", since=t1) == []
        # HEARTBEAT's rate cannot be changed and an id without a stream is refused: FAILED, as PX4 does.
        for msg_id in (mav.MAVLINK_MSG_ID_HEARTBEAT, mav.MAVLINK_MSG_ID_GPS_RAW_INT, 60_000):
            ack = await peer.command(interval, msg_id, 100_000)
            assert ack.result == mav.MAV_RESULT_FAILED, msg_id

    run(body, **FLYING)


def test_a_ping_request_is_returned_to_the_requester_with_its_seq_and_time() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator, when a PING to nobody in particular (target 0, 0) comes,
        peer.send(peer.mav.ping_encode(123_456_789, 42, 0, 0))
        # then it comes back with the same time_usec and seq, addressed to the requester (1, 191);
        pong = await peer.wait_for("PING")
        assert (pong.time_usec, pong.seq) == (123_456_789, 42)
        assert (pong.target_system, pong.target_component) == (1, ONBOARD)
        assert pong.get_srcSystem() == 1 and pong.get_srcComponent() == 1
        # a PING addressed to the autopilot is an answer to one of its own pings: not echoed.
        peer.send(peer.mav.ping_encode(5, 43, 1, 1))
        peer.send(peer.mav.ping_encode(6, 44, 0, 0))
        await peer.wait_for("PING", lambda m: m.seq == 44)
        assert [m.seq for m in peer.of_type("PING")] == [42, 44]
        assert emulator.counters["pings_answered"] == 2

    run(body, **FLYING)


@pytest.mark.parametrize(
    ("opcode", "data", "reply_opcode", "error"),
    [
        (4, b"@PARAM/param.pck", 129, 10),  # OpenFileRO (QGC's parameter download): file not found
        (3, b"/", 129, 10),  # ListDirectory
        (5, b"", 129, 4),  # ReadFile without an open session: invalid session
        (6, b"/fs/microsd/x", 129, 1),  # CreateFile: fail (no storage)
        (99, b"", 129, 7),  # an opcode FTP does not have: unknown command
        (2, b"", 128, None),  # ResetSessions: ACKed (nothing to reset)
    ],
)
def test_ftp_requests_get_a_nak_with_the_error_code_instead_of_silence(
    opcode: int, data: bytes, reply_opcode: int, error: int | None
) -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a running emulator (it has no files), when an FTP request (seq 7) comes,
        peer.send(peer.mav.file_transfer_protocol_encode(0, 1, 1, _ftp_payload(7, opcode, data, session=3)))
        reply = await peer.wait_for("FILE_TRANSFER_PROTOCOL")
        payload = bytes(reply.payload)
        # then the answer is addressed to us, with seq + 1, the same session and the request's opcode,
        assert (reply.target_network, reply.target_system, reply.target_component) == (0, 1, ONBOARD)
        assert int.from_bytes(payload[0:2], "little") == 8 and payload[2] == 3 and payload[5] == opcode
        # a NAK with one byte of data: the error code (an ACK for ResetSessions, no data).
        assert payload[3] == reply_opcode
        if error is None:
            assert payload[4] == 0
        else:
            assert payload[4] == 1 and payload[12] == error

    run(body, **FLYING)


def test_the_udp_partner_is_the_first_sender_and_a_second_client_does_not_take_the_stream() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given the driver's peer is the partner, when a second client on another port sends to the emulator,
        loop = asyncio.get_running_loop()
        _, other = await loop.create_datagram_endpoint(
            lambda: Peer(system_id=255, component_id=190), local_addr=("127.0.0.1", 0)
        )
        try:
            other.remote = emulator.address
            other.send(other.mav.heartbeat_encode(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4))
            other.send(other.mav.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
            await until(lambda: emulator.counters["foreign_datagrams"] == 2, what="both datagrams counted")
            t0 = loop.time()
            await asyncio.sleep(0.2)
            # then the stream keeps going to the first partner and nothing goes to the second;
            assert len(peer.of_type("ATTITUDE", since=t0)) >= 5
            assert other.received == []
            # its messages are still handled, as PX4 handles every packet on the port, and the answer
            # goes to the partner (PX4 sends only there).
            ack = await peer.wait_for("COMMAND_ACK", lambda m: m.target_system == 255)
            assert ack.command == mav.MAV_CMD_REQUEST_MESSAGE and ack.result == mav.MAV_RESULT_ACCEPTED
        finally:
            assert other.transport is not None
            other.transport.close()

    run(body, **FLYING)


def test_a_partner_silent_for_the_partner_timeout_is_replaced_by_the_next_sender() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a partner that goes silent (a daemon that exited) past the partner timeout (here 0.2 s),
        emulator.partner_timeout_s = 0.2
        await asyncio.sleep(0.3)
        # when a new client (another port) sends,
        loop = asyncio.get_running_loop()
        _, other = await loop.create_datagram_endpoint(Peer, local_addr=("127.0.0.1", 0))
        try:
            other.remote = emulator.address
            other.send(other.mav.heartbeat_encode(mav.MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4))
            # then it becomes the partner and gets the stream.
            await other.wait_for("ATTITUDE")
            assert emulator.counters["partner_changes"] == 1
            assert emulator.counters["foreign_datagrams"] == 0
        finally:
            assert other.transport is not None
            other.transport.close()

    run(body, **FLYING)


def test_attitude_target_is_zero_thrust_when_disarmed() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a disarmed vehicle on the ground, when ATTITUDE_TARGET arrives (10 Hz default),
        target = await peer.wait_for("ATTITUDE_TARGET")
        # then it flies nothing: thrust 0, level attitude (type_mask 0, as PX4 sends it).
        assert target.thrust == 0.0 and target.type_mask == 0
        assert list(target.q) == pytest.approx([1.0, 0.0, 0.0, 0.0], abs=1e-6)

    run(body, **GROUND)


def test_attitude_target_in_posctl_is_the_flight_controllers_hover_thrust() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a point mass hovering in POSCTL (its flight controller makes its weight), when
        # ATTITUDE_TARGET arrives,
        await asyncio.sleep(0.3)
        target = await peer.wait_for("ATTITUDE_TARGET")
        # then its thrust is the hover thrust through the thrust model (MPC_THR_HOVER 0.5).
        assert target.thrust == pytest.approx(0.5, abs=0.02)

    run(body, **FLYING)


def test_attitude_target_in_offboard_is_teleopds_setpoint_thrust_and_rates() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a vehicle flown in OFFBOARD by body-rate setpoints with thrust 0.62,
        await stream_setpoints(peer, 0.1, thrust=0.62, rates_frd=(0.05, -0.04, 0.03))
        assert (await peer.command(mav.MAV_CMD_DO_SET_MODE, 1, 6, 0)).result == mav.MAV_RESULT_ACCEPTED
        await stream_setpoints(peer, 0.2, thrust=0.62, rates_frd=(0.05, -0.04, 0.03))
        # when ATTITUDE_TARGET arrives,
        target = await peer.wait_for("ATTITUDE_TARGET")
        # then it carries the setpoint's thrust (newtons and back through the thrust model) and rates.
        assert target.thrust == pytest.approx(0.62, abs=1e-4)
        rates = (target.body_roll_rate, target.body_pitch_rate, target.body_yaw_rate)
        assert rates == pytest.approx((0.05, -0.04, 0.03), abs=1e-6)

    run(body, **FLYING)


# ---- target mode, overrides, options ------------------------------------------------------------------


def test_with_a_target_the_emulator_sends_first_and_gives_a_udpin_url() -> None:
    async def main() -> None:
        # Given a peer listening like the companion on PX4 SITL's 14540 (here an ephemeral port),
        loop = asyncio.get_running_loop()
        _, peer = await loop.create_datagram_endpoint(Peer, local_addr=("127.0.0.1", 0))
        emulator = Px4Emulator(MonotonicClock(), target=peer.address)
        await emulator.start()
        try:
            # when the emulator starts, then it streams to the target before hearing anything,
            hb = await peer.wait_for("HEARTBEAT")
            assert hb.autopilot == mav.MAV_AUTOPILOT_PX4
            # and tells the driver to listen there; its replies go back to the emulator's address.
            host, port = peer.address
            assert emulator.url_for_driver() == f"udpin:{host}:{port}"
            assert emulator.config_overrides() == {
                "devices.autopilot.driver": "mavlink",
                "devices.autopilot.url": f"udpin:{host}:{port}",
                "devices.autopilot.world_frame": "flu",
            }
            assert peer.remote == emulator.address
        finally:
            await emulator.stop()
            assert peer.transport is not None
            peer.transport.close()

    asyncio.run(main())


def test_without_a_target_the_driver_url_is_udpout_to_the_emulator() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        host, port = emulator.address
        assert emulator.url_for_driver() == f"udpout:{host}:{port}"
        assert emulator.config_overrides()["devices.autopilot.system_id"] == "7"

    run(body, system_id=7)


def test_stop_is_idempotent_and_closes_the_socket() -> None:
    async def main() -> None:
        emulator = Px4Emulator(MonotonicClock())
        await emulator.start()
        await emulator.stop()
        await emulator.stop()
        with pytest.raises(RuntimeError):
            _ = emulator.address

    asyncio.run(main())


def test_create_emulator_reads_string_options_and_refuses_bad_ones_all_at_once() -> None:
    # Given options as `--set` would give them, when the emulator is created, then they are applied;
    emulator = create_emulator(
        "autopilot",
        None,
        MonotonicClock(),
        {"start_mode": "OFFBOARD", "com_of_loss_t_s": "0.5", "start_armed": "false"},
    )  # type: ignore[arg-type]
    assert emulator.mode == "OFFBOARD" and not emulator.armed and emulator.params.get("COM_OF_LOSS_T") == 0.5
    # given bad options, every problem is named with its key path.
    with pytest.raises(ConfigError) as err:
        create_emulator(
            "autopilot",
            None,
            MonotonicClock(),
            {"start_mode": "ACRO", "hover_thrust_normalized": 1.5, "listen_port": 70000, "colour": "red"},
        )
    problems = err.value.problems
    assert len(problems) == 4
    for key in ("start_mode", "hover_thrust_normalized", "listen_port", "colour"):
        assert any(p.startswith(f"emulators.autopilot.{key}:") for p in problems), key
    with pytest.raises(ConfigError, match=r"emulators\.haptic_bus"):
        create_emulator("haptic_bus", None, MonotonicClock(), {})


# ---- the world ---------------------------------------------------------------------------------------


def _world() -> Any:
    from drivers.sim.params import SimParams
    from drivers.sim.world import World

    return World(SimParams.from_mapping({"autopilot": {"start": "air_offboard"}}, "test"), 0, URDF)


def test_with_a_world_offboard_rates_turn_the_vehicle_and_thrust_maps_through_the_thrust_model() -> None:
    async def main() -> None:
        # Given the world in its start hover and the emulator in OFFBOARD (the rehearsal start),
        world = _world()
        emulator = Px4Emulator(MonotonicClock(), world, start_mode="OFFBOARD", start_armed=True)
        await emulator.start()
        peer = await connect(emulator)
        try:
            # when FRD body rates (roll +0.5, pitch +0.3 rad/s) and the hover fraction 0.5 are streamed,
            await stream_setpoints(peer, 0.3, period_s=0.004, rates_frd=(0.5, 0.3, 0.0), thrust=0.5)
            truth = world.truth()
            # then the world (FLU) rolls + and pitches - (FRD pitch up is FLU pitch down)...
            assert truth.euler_rad[0] > 0.05 and truth.euler_rad[1] < -0.03
            # ...ATTITUDE reports it back in FRD (roll +, pitch +),
            att = await peer.wait_for("ATTITUDE")
            assert att.roll > 0.05 and att.pitch > 0.03
            # and the thrust is the thrust model's newtons for 0.5: the nominal weight 2.5 kg x 9.81.
            assert truth.thrust_n == pytest.approx(2.5 * 9.81, rel=0.02)
        finally:
            await emulator.stop()
            assert peer.transport is not None
            peer.transport.close()

    asyncio.run(main())


def test_with_a_world_posctl_holds_position_despite_the_mass_error() -> None:
    async def main() -> None:
        # Given the world (true mass 2.7 kg, nominal 2.5 kg) and the emulator in POSCTL, armed in flight,
        world = _world()
        start = world.truth().p_m.copy()
        emulator = Px4Emulator(MonotonicClock(), world, start_armed=True)
        await emulator.start()
        try:
            # when nothing is commanded for 0.8 s,
            await asyncio.sleep(0.8)
            # then PX4's hold keeps the vehicle within 2 cm of where it was (levelling at the nominal hover
            # thrust, as the sim's HOLD does, would have sunk it ~0.25 m by now).
            assert float(abs(world.truth().p_m - start).max()) < 0.02
        finally:
            await emulator.stop()

    asyncio.run(main())


def test_with_a_world_the_person_starts_when_offboard_flight_begins_not_at_the_first_setpoint() -> None:
    async def main() -> None:
        # Given the world in hover with its person waiting, PX4 armed in POSCTL, setpoints streaming,
        world = _world()
        world.hold_operator()
        emulator = Px4Emulator(MonotonicClock(), world, start_armed=True)
        await emulator.start()
        peer = await connect(emulator)
        try:
            await stream_setpoints(peer, 0.3, period_s=0.01, thrust=0.5)
            # then the person still waits (the stream alone is not teleopd flying),
            assert world.operator.waiting and emulator.mode == "POSCTL"
            # and once OFFBOARD is accepted and flown under the stream, the person starts.
            peer.send(peer.mav.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_MODE, 0, 1, 6, 0, 0, 0, 0, 0))
            await stream_setpoints(peer, 0.2, period_s=0.01, thrust=0.5)
            assert emulator.mode == "OFFBOARD" and not world.operator.waiting
        finally:
            await emulator.stop()
            assert peer.transport is not None
            peer.transport.close()

    asyncio.run(main())


def test_nav_takeoff_by_command_int_is_accepted_and_flies_the_takeoff() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given a vehicle armed on the ground, when NAV_TAKEOFF comes as COMMAND_INT (z = param7 = NaN),
        assert (await peer.command(mav.MAV_CMD_COMPONENT_ARM_DISARM, 1)).result == mav.MAV_RESULT_ACCEPTED
        peer.send(
            peer.mav.command_int_encode(1, 1, 1, mav.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 0, 0, math.nan)
        )
        ack = await peer.wait_for("COMMAND_ACK", lambda m: m.command == mav.MAV_CMD_NAV_TAKEOFF)
        # then it is accepted and the vehicle lifts off in AUTO.TAKEOFF.
        assert ack.result == mav.MAV_RESULT_ACCEPTED
        await peer.wait_for("LOCAL_POSITION_NED", lambda m: m.z < -0.1, timeout_s=3.0)
        assert emulator.mode in ("TAKEOFF", "LOITER")

    run(body, start_armed=False, start_position_m=(0.0, 0.0, 0.0), takeoff_altitude_m=0.5)


# ---- pure parts: frames, modes, commander, params, vehicle ------------------------------------------


def test_frame_maps_give_the_fact_sheets_worked_example() -> None:
    # Given the fact sheet's pose (section 8): p (1, 2, 0.5), v (0.2, 0.1, -0.05), yaw +30 deg,
    # body rates (0.1, 0.2, 0.3),
    p, v, q = (1.0, 2.0, 0.5), (0.2, 0.1, -0.05), (0.9659, 0.0, 0.0, 0.2588)
    # when mapped to PX4's LOCAL_FRD, then the sheet's numbers come out;
    assert vector_world_wire(p, WorldFrame.FLU) == pytest.approx((1.0, -2.0, -0.5))
    assert vector_world_wire(v, WorldFrame.FLU) == pytest.approx((0.2, -0.1, 0.05))
    assert quaternion_world_wire(q, WorldFrame.FLU) == pytest.approx((0.9659, 0.0, 0.0, -0.2588))
    assert body_flu_frd((0.1, 0.2, 0.3)) == pytest.approx((0.1, -0.2, -0.3))
    assert euler_world_wire((0.0, 0.0, math.radians(30)), WorldFrame.FLU)[2] == pytest.approx(
        -0.5236, abs=1e-4
    )
    # and with W = ENU, LOCAL_NED: p (2, 1, -0.5), v (0.1, 0.2, 0.05), q (0.8660, 0, 0, 0.5) = yaw 60 deg.
    assert vector_world_wire(p, WorldFrame.ENU) == pytest.approx((2.0, 1.0, -0.5))
    assert vector_world_wire(v, WorldFrame.ENU) == pytest.approx((0.1, 0.2, 0.05))
    assert quaternion_world_wire(q, WorldFrame.ENU) == pytest.approx((0.8660, 0.0, 0.0, 0.5), abs=1e-4)
    assert euler_world_wire((0.0, 0.0, math.radians(30)), WorldFrame.ENU)[2] == pytest.approx(
        math.radians(60)
    )


_angle = st.floats(-3.0, 3.0)
_pitch = st.floats(-1.4, 1.4)


@given(st.tuples(_angle, _pitch, _angle), st.sampled_from(list(WorldFrame)))
def test_frame_maps_are_their_own_inverse_and_agree_between_euler_and_quaternion(
    euler: tuple[float, float, float], frame: WorldFrame
) -> None:
    # Given any attitude, when it goes W -> wire both as Euler angles and as a quaternion,
    q_wire = quaternion_world_wire(quaternion_from_euler(euler), frame)
    e_wire = euler_world_wire(euler, frame)
    # then both describe the same rotation, and mapping back gives the start (up to sign / wrap).
    assert _same_rotation(quaternion_from_euler(e_wire), q_wire)
    assert _same_rotation(quaternion_world_wire(q_wire, frame), quaternion_from_euler(euler))
    assert _same_rotation(
        quaternion_from_euler(euler_world_wire(e_wire, frame)), quaternion_from_euler(euler)
    )
    assert vector_world_wire(vector_world_wire(euler, frame), frame) == pytest.approx(euler)


def _same_rotation(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    return abs(abs(sum(x * y for x, y in zip(a, b, strict=True))) - 1.0) < 1e-9


@pytest.mark.parametrize(
    ("params", "expected"),
    [
        ((1, 6, 0), OFFBOARD),
        ((1, 4, 3), LOITER),
        ((1, 4, 6), LAND),
        ((1, 3, 0), POSCTL),
        ((1, 4, 0), MISSION),  # AUTO with sub 0 is Mission
        ((1, float(0x00060000), 0), None),  # the packed word: no mode, still ACCEPTED
        ((1, 99, 0), None),
        ((0, 0, 0), None),  # no custom flag, no base-mode bits
        ((64 | 16, 0, 0), STABILIZED),  # base mode only: MANUAL_INPUT + STABILIZE
        ((1, math.nan, 0), None),
    ],
)
def test_do_set_mode_decodes_like_px4s_commander(params: tuple[float, float, float], expected: Any) -> None:
    decision = decode_set_mode(*params)
    assert decision.mode is expected


def test_do_set_mode_with_an_unknown_auto_sub_mode_is_rejected() -> None:
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=POSCTL, start_armed=True)
    outcome = commander.set_mode(1, 4, 42, 0.0)
    assert outcome.result == TEMPORARILY_REJECTED and outcome.texts[0].text == "Unsupported auto mode"


@pytest.mark.parametrize(
    ("action", "rc", "rc_loss", "expected"),
    [
        (
            0,
            False,
            2,
            LAND,
        ),  # PX4's defaults without RC: Position -> RC loss Return -> no global position: Land
        (0, False, 1, LOITER),
        (0, True, 2, POSCTL),
        (1, False, 3, LAND),
        (2, True, 2, STABILIZED),
        (2, False, 6, DISARM),
        (3, True, 2, LAND),  # Return needs a global position: Land
        (4, False, 2, LAND),
        (5, True, 2, LOITER),
        (6, False, 2, TERMINATION),
        (7, False, 2, DISARM),
    ],
)
def test_offboard_loss_target_follows_com_obl_rc_act_and_nav_rcl_act(
    action: int, rc: bool, rc_loss: int, expected: Any
) -> None:
    assert offboard_loss_target(action, rc, rc_loss) == expected


@pytest.mark.parametrize(
    ("action", "flown", "armed_after"),
    [
        (0, "LAND", True),
        (4, "LAND", True),
        (5, "LOITER", True),
        (6, "TERMINATION", True),
        (7, "OFFBOARD", False),
    ],
)
def test_commander_offboard_loss_timeline_on_virtual_time(action: int, flown: str, armed_after: bool) -> None:
    # Given COM_OF_LOSS_T 1 s, COM_OBL_RC_ACT ``action``, armed in OFFBOARD, the last setpoint at 0.1 s,
    params = ParamStore(PARAM_SPECS, {"COM_OBL_RC_ACT": action})
    commander = Commander(params, start_mode=POSCTL, start_armed=True)
    commander.proof_of_life(0.0)
    assert commander.set_mode(1, 6, 0, 0.05).result == ACCEPTED
    commander.proof_of_life(0.1)
    # when time passes, then OFFBOARD holds until 1.1 s,
    assert commander.update(1.05, landed=False) == () and commander.mode is OFFBOARD
    # and then the action runs at once: the fallback mode (or a disarm), with "Failsafe activated".
    texts = commander.update(1.15, landed=False)
    assert texts[0].text == "Failsafe activated"
    assert commander.mode.name == flown and commander.armed == armed_after
    # Setpoints again: a fallback mode gives way to OFFBOARD; termination never does.
    commander.proof_of_life(2.0)
    commander.update(2.0, landed=False)
    assert commander.mode.name == ("TERMINATION" if action == 6 else "OFFBOARD")


def test_commander_runs_no_failsafe_while_disarmed() -> None:
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=POSCTL, start_armed=False)
    commander.proof_of_life(0.0)
    assert commander.set_mode(1, 6, 0, 0.1).result == ACCEPTED
    assert commander.update(5.0, landed=True) == () and commander.mode is OFFBOARD


def test_commander_rehearsal_start_in_offboard_waits_for_the_first_setpoint() -> None:
    # Given a start in OFFBOARD (the rehearsal case), when no setpoint has come for 10 s, then no failsafe;
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=OFFBOARD, start_armed=True)
    assert commander.update(10.0, landed=False) == () and commander.mode is OFFBOARD
    # after the first setpoint, the failsafe is armed as usual.
    commander.proof_of_life(10.0)
    commander.update(11.5, landed=False)
    assert commander.mode is LAND


def test_land_is_refused_while_disarmed_and_arming_is_refused_in_land() -> None:
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=LAND, start_armed=False)
    assert commander.arm_disarm(1, 0, 0.0, landed=True).result == TEMPORARILY_REJECTED
    commander.force_mode(POSCTL)
    assert commander.land(0.0).result == TEMPORARILY_REJECTED
    assert commander.terminate(1).result == DENIED


_TAKEOFF_TABLE: list[tuple[str, float, float, int | None, str, bool]] = [
    # (step, time [s], altitude [m], command result, mode flown after, armed after)
    ("takeoff", 0.0, 0.0, TEMPORARILY_REJECTED, "POSCTL", False),  # disarmed: arm first
    ("arm", 0.1, 0.0, ACCEPTED, "POSCTL", True),  # home altitude 0 m
    ("takeoff", 0.2, 0.0, ACCEPTED, "TAKEOFF", True),  # to MIS_TAKEOFF_ALT 2.5 m above home
    ("climbing", 1.0, 1.0, None, "TAKEOFF", True),
    ("climbing", 2.0, 2.4, None, "TAKEOFF", True),  # 0.1 m short: still climbing
    ("climbing", 2.1, 2.46, None, "LOITER", True),  # within the tolerance: Hold by itself
    ("land", 3.0, 2.46, ACCEPTED, "LAND", True),
    ("landed", 6.0, 0.0, None, "LAND", True),  # touchdown: COM_DISARM_LAND (2 s) starts
    ("landed", 8.1, 0.0, None, "LOITER", False),  # auto-disarm: back to Hold, a mode that arms
    ("arm", 9.0, 0.0, ACCEPTED, "LOITER", True),
]


def test_commander_takeoff_hold_land_disarm_table() -> None:
    # Given a commander disarmed on the ground in POSCTL (PX4 defaults: MIS_TAKEOFF_ALT 2.5 m),
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=POSCTL, start_armed=False)
    for step, t, altitude, result, mode, armed in _TAKEOFF_TABLE:
        # when the vehicle is at ``altitude`` at ``t`` (landed at 0 m) and the step's command comes,
        commander.update(t, landed=altitude == 0.0, altitude_m=altitude)
        outcome = None
        if step == "arm":
            outcome = commander.arm_disarm(1, 0, t, landed=True).result
        elif step == "takeoff":
            outcome = commander.takeoff(math.nan, t).result
        elif step == "land":
            outcome = commander.land(t).result
        # then the result, the mode flown and the armed flag are as the row says.
        row = (step, t)
        assert outcome == result, row
        assert (commander.mode.name, commander.armed) == (mode, armed), row


def test_commander_takeoff_param7_is_the_target_altitude_and_home_is_the_altitude_at_arming() -> None:
    # Given the vehicle armed at 0.3 m (a raised pad),
    commander = Commander(
        ParamStore(PARAM_SPECS, {"MIS_TAKEOFF_ALT": 1.0}), start_mode=POSCTL, start_armed=False
    )
    commander.update(0.0, landed=True, altitude_m=0.3)
    assert commander.arm_disarm(1, 0, 0.0, landed=True).result == ACCEPTED
    # when a takeoff has no param7, then it climbs to home + MIS_TAKEOFF_ALT;
    assert commander.takeoff(
        math.nan, 0.1
    ).result == ACCEPTED and commander.takeoff_target_m == pytest.approx(1.3)
    # with param7 4.0, to 4.0 (the local altitude stands for AMSL).
    assert commander.takeoff(4.0, 0.2).result == ACCEPTED and commander.takeoff_target_m == pytest.approx(4.0)


def test_commander_mode_changes_while_disarmed_are_allowed_except_modes_preventing_arming() -> None:
    # Given a disarmed vehicle and no setpoint stream,
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=POSCTL, start_armed=False)
    # when OFFBOARD is asked, then it is selected (PX4 checks it at arming, not now),
    assert commander.set_mode(1, 6, 0, 0.0).result == ACCEPTED and commander.mode is OFFBOARD
    # and arming in it is refused without the stream; Land is not selectable disarmed.
    assert commander.arm_disarm(1, 0, 0.0, landed=True).result == TEMPORARILY_REJECTED
    assert commander.land(0.0).result == TEMPORARILY_REJECTED and commander.mode is OFFBOARD


def test_commander_after_a_kill_returns_to_the_last_mode_that_allows_arming() -> None:
    # Given armed, POSCTL -> Hold -> Land in flight,
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=POSCTL, start_armed=True)
    assert commander.set_mode(1, 4, 3, 0.0).result == ACCEPTED
    assert commander.land(0.1).result == ACCEPTED
    # when killed, then disarmed and back in Hold (PX4: the mode after disarming), so arming works.
    assert commander.arm_disarm(0, 21196, 0.2, landed=False).result == ACCEPTED
    assert commander.mode is LOITER and not commander.armed
    assert commander.arm_disarm(1, 0, 0.3, landed=True).result == ACCEPTED


def test_flight_controller_takeoff_climbs_a_point_mass_from_the_ground_and_holds_at_the_altitude() -> None:
    # Given a point mass (10 % heavier than the controller thinks) on the ground, armed, taking off to 2.5 m
    plant = PointMassPlant(2.75, (0.3, -0.2, 0.0))
    controller = FlightController(2.5)
    commander = Commander(ParamStore(PARAM_SPECS), start_mode=POSCTL, start_armed=False)
    commander.update(0.0, landed=True, altitude_m=0.0)
    commander.arm_disarm(1, 0, 0.0, landed=True)
    commander.takeoff(math.nan, 0.0)
    controller.begin(plant.sample())
    dt = 0.004
    peak_climb = 0.0
    was_takeoff = True
    # when the commander and the controller run at 250 Hz for 8 s (Takeoff, then Hold by itself),
    for n in range(2000):
        s = plant.sample()
        commander.update(n * dt, s.landed, s.position_m[2])
        if commander.mode.name == "TAKEOFF":
            rates, thrust = controller.takeoff(s, dt, commander.takeoff_target_m or 0.0, 1.5)
        else:
            if was_takeoff:
                controller.begin(s, controller.target_m)
                was_takeoff = False
            rates, thrust = controller.hold(s, dt)
        plant.command(rates, thrust)
        plant.advance_to((n + 1) * dt)
        peak_climb = max(peak_climb, s.velocity_m_s[2])
    # then it climbed at about MPC_TKO_SPEED, switched to Hold and holds 2.5 m over its start x, y.
    s = plant.sample()
    assert commander.mode.name == "LOITER"
    assert 1.3 < peak_climb < 1.7
    assert s.position_m[2] == pytest.approx(2.5, abs=0.03)
    assert s.position_m[0] == pytest.approx(0.3, abs=0.01) and s.position_m[1] == pytest.approx(
        -0.2, abs=0.01
    )


def test_flight_controller_hold_idles_on_the_ground_and_pilot_sticks_move_the_target() -> None:
    # Given a point mass on the ground in a hold,
    plant = PointMassPlant(2.5, (0.0, 0.0, 0.0))
    controller = FlightController(2.5)
    controller.begin(plant.sample())
    # when the hold runs with the sticks centred, or pushed only sideways, then the motors idle and the
    # target stays over the vehicle;
    assert controller.hold(plant.sample(), 0.004) == ((0.0, 0.0, 0.0), 0.0)
    for _ in range(100):
        assert controller.hold(plant.sample(), 0.004, (0.5, 0.0, 0.0)) == ((0.0, 0.0, 0.0), 0.0)
    assert controller.target_m[0] == 0.0
    # when the pilot commands 0.5 m/s up and 0.4 m/s along x for 2 s, then sticks centred for 3 s,
    dt = 0.004
    for n in range(1250):
        stick = (0.4, 0.0, 0.5) if n < 500 else None
        rates, thrust = controller.hold(plant.sample(), dt, stick)
        plant.command(rates, thrust)
        plant.advance_to((n + 1) * dt)
    # then the vehicle went about 0.8 m along x and 1 m up, and holds there.
    s = plant.sample()
    assert s.position_m[0] == pytest.approx(0.8, abs=0.1) and s.position_m[2] == pytest.approx(1.0, abs=0.1)
    assert abs(s.velocity_m_s[0]) < 0.05 and abs(s.velocity_m_s[2]) < 0.05


def _float32_pattern_is_nan(value: int) -> bool:
    return math.isnan(struct.unpack("<f", struct.pack("<i", value))[0])


@given(st.integers(-(2**31), 2**31 - 1).filter(lambda v: not _float32_pattern_is_nan(v)))
def test_int32_param_values_survive_the_bytewise_float_field(value: int) -> None:
    # Given any INT32 whose 4 bytes are not a float NaN (a signalling NaN cannot cross a Python float:
    # pymavlink decodes the field into a double), when it goes into the float field and back, then it
    # is unchanged.
    assert param_from_wire(param_to_wire(value, 6), 6) == value


def test_mode_names_accept_pymavlink_and_auto_dot_spellings() -> None:
    assert mode_named("AUTO.LOITER") is mode_named("loiter") is mode_named("HOLD") is LOITER
    assert mode_named("AUTO.LAND") is LAND
    with pytest.raises(KeyError):
        mode_named("WARP")


def test_point_mass_integrates_body_rates_and_hovers_at_its_weight() -> None:
    # Given a point mass hovering at 1 m, when it rolls at 0.5 rad/s for 0.2 s with the hover thrust,
    plant = PointMassPlant(2.5, (0.0, 0.0, 1.0))
    plant.command((0.5, 0.0, 0.0), 2.5 * 9.81)
    plant.advance_to(0.2)
    # then it has rolled 0.1 rad and started to slide towards -y (FLU: roll + tilts the thrust to -y).
    s = plant.sample()
    assert s.euler_rad[0] == pytest.approx(0.1, abs=1e-3) and s.velocity_m_s[1] < 0.0


def test_flight_controller_hold_brings_a_displaced_point_mass_back() -> None:
    # Given a point mass hold target at its start and the vehicle then pushed 0.5 m aside,
    plant = PointMassPlant(2.5, (0.0, 0.0, 1.0))
    controller = FlightController(2.5)
    controller.begin(plant.sample())
    plant = PointMassPlant(2.5, (0.5, 0.0, 1.0))
    # when the hold runs for 10 s at 250 Hz,
    for n in range(2500):
        rates, thrust = controller.hold(plant.sample(), 0.004)
        plant.command(rates, thrust)
        plant.advance_to((n + 1) * 0.004)
    # then the vehicle is back over the target, level, at its altitude.
    s = plant.sample()
    assert abs(s.position_m[0]) < 0.02 and abs(s.position_m[2] - 1.0) < 0.02
    assert abs(s.euler_rad[0]) < 0.01 and abs(s.euler_rad[1]) < 0.01


def test_world_plant_reports_what_the_worlds_truth_and_attitude_say() -> None:
    # Given the world after 0.7 s of an arbitrary rate and thrust command given through the plant,
    world = _world()
    plant = WorldPlant(world)
    plant.command((0.3, -0.2, 0.1), 20.0)
    plant.advance_to(0.7)
    # when the plant is sampled, then it is the world's truth (position, velocity, thrust, ground contact)
    # and the world's attitude reading.
    s, truth = plant.sample(), world.truth()
    euler, rates = world.uam_attitude()
    assert s.position_m == pytest.approx(tuple(truth.p_m)) and s.velocity_m_s == pytest.approx(
        tuple(truth.v_m_s)
    )
    assert s.thrust_n == truth.thrust_n and s.landed == truth.on_ground
    assert s.euler_rad == pytest.approx(tuple(euler)) and s.body_rate_rad_s == pytest.approx(tuple(rates))
    assert s.body_rate_rad_s[0] > 0.2  # the command reached the world


# ---- HIGHRES_IMU -------------------------------------------------------------------------------------

IMU_BIAS_FLU = (1.0, 2.0, 0.0)
"""A calibration bias [m/s^2, body FLU] large enough to tell each axis's sign on the wire."""


def _imu_world(enabled: bool = True) -> Any:
    """The world hovering, its accelerometer noise-free with :data:`IMU_BIAS_FLU` (or off)."""
    from drivers.sim.params import SimParams
    from drivers.sim.world import World

    sim = {
        "autopilot": {"start": "air_offboard"},
        "imu": {"enabled": enabled, "noise_m_s2": 0.0, "bias_m_s2": list(IMU_BIAS_FLU)},
    }
    return World(SimParams.from_mapping(sim, "test"), 0, URDF)


def test_with_a_world_highres_imu_streams_its_accelerometer_in_frd_at_the_requested_rate() -> None:
    async def main() -> None:
        # Given the world hovering (PX4 holding it in POSCTL) with a biased, noise-free accelerometer,
        world = _imu_world()
        emulator = Px4Emulator(MonotonicClock(), world, start_armed=True)
        await emulator.start()
        peer = await connect(emulator)
        try:
            # when the driver asks for HIGHRES_IMU at 250 Hz (4000 us; PX4's onboard default is 50 Hz),
            ack = await peer.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HIGHRES_IMU, 4000)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            t0 = asyncio.get_running_loop().time()
            await asyncio.sleep(0.3)
            msgs = peer.of_type("HIGHRES_IMU", since=t0)
            force_flu = world.uam_specific_force()
            # then about 75 arrive in 0.3 s (well above the 15 of the default rate),
            assert len(msgs) >= 40
            # time_usec counts on the emulator's boot clock in steps of the period (median 4000 us),
            stamps = [m.time_usec for m in msgs]
            gaps = sorted(b - a for a, b in itertools.pairwise(stamps))
            assert 3000 <= gaps[len(gaps) // 2] <= 5000
            assert 0 < stamps[-1] / 1e6 <= asyncio.get_running_loop().time() - t0 + 10.0
            # each flags accel and gyro as updated (as PX4's stream does),
            assert {m.fields_updated for m in msgs} == {0b111111}
            # and the accel is the world's specific force in body FRD: +x, -y (the +2 bias left), -z (the
            # hover's +g up); the gyro is the body rates flown (hovering: near 0)
            last = msgs[-1]
            assert force_flu is not None
            assert (last.xacc, last.yacc, last.zacc) == pytest.approx(body_flu_frd(force_flu), abs=0.2)
            assert last.yacc == pytest.approx(-2.0, abs=0.2) and last.zacc == pytest.approx(-9.8, abs=0.5)
            assert max(abs(last.xgyro), abs(last.ygyro), abs(last.zgyro)) < 0.5
        finally:
            await emulator.stop()
            assert peer.transport is not None
            peer.transport.close()

    asyncio.run(main())


def test_with_a_world_whose_imu_is_off_no_highres_imu_is_sent() -> None:
    async def main() -> None:
        # Given a world with sim.imu.enabled false,
        emulator = Px4Emulator(MonotonicClock(), _imu_world(enabled=False), start_armed=True)
        await emulator.start()
        peer = await connect(emulator)
        try:
            # when HIGHRES_IMU is asked for at 250 Hz and once by REQUEST_MESSAGE,
            ack = await peer.command(mav.MAV_CMD_SET_MESSAGE_INTERVAL, mav.MAVLINK_MSG_ID_HIGHRES_IMU, 4000)
            assert ack.result == mav.MAV_RESULT_ACCEPTED
            once = await peer.command(mav.MAV_CMD_REQUEST_MESSAGE, mav.MAVLINK_MSG_ID_HIGHRES_IMU)
            await asyncio.sleep(0.2)
            # then none comes (there is nothing to report) and the request is DENIED, as PX4 denies a
            # stream with nothing to send [RX]; the other streams flow
            assert peer.of_type("HIGHRES_IMU") == [] and once.result == mav.MAV_RESULT_DENIED
            assert peer.of_type("ATTITUDE")
        finally:
            await emulator.stop()
            assert peer.transport is not None
            peer.transport.close()

    asyncio.run(main())


def test_point_mass_highres_imu_is_the_thrust_over_the_mass_in_the_air_and_g_on_the_ground() -> None:
    async def body(emulator: Px4Emulator, peer: Peer, clock: Any) -> None:
        # Given the point mass hovering at its hover thrust, when HIGHRES_IMU arrives at its default rate,
        msg = await peer.wait_for("HIGHRES_IMU")
        # then its accel is the thrust over the mass along body z: -g on FRD z, nothing on x and y.
        assert (msg.xacc, msg.yacc, msg.zacc) == pytest.approx((0.0, 0.0, -9.81), abs=1e-4)

    run(body)
    # and a point mass resting level on the ground reads the ground's push, g up, too
    plant = PointMassPlant(2.5, (0.0, 0.0, 0.0))
    assert plant.specific_force() == pytest.approx((0.0, 0.0, 9.81))
