"""The MAVLink autopilot driver over real loopback sockets (and a pty), against a scripted PX4 peer.

``FakePx4`` is a few lines of pymavlink on a UDP socket that answers the way a test tells it to (ACK
accepted / denied / never, a STATUSTEXT reason, heartbeats stopped, a mode change of its own), so each
path of the driver can be forced. The driver runs on the monotonic clock with short timeouts; every wait
is an awaited condition with a timeout. The end-to-end tests against the PX4-like emulator are in
tests/contract/test_mavlink_contract.py and tests/integration/test_mavlink_run.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
from collections.abc import AsyncIterator, Awaitable, Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import common as mavlink

from drivers.emulators import px4_commander
from drivers.emulators.px4 import Px4Emulator
from drivers.mavlink import px4_modes
from drivers.mavlink.autopilot import PROBLEM_LOG_INTERVAL_S, MavlinkAutopilot
from drivers.mavlink.factory import create, parse_settings
from drivers.mavlink.link import MavlinkLink
from drivers.mavlink.probe import firmware_version_text, probe_autopilot_async
from drivers.mavlink.readings import decode_param_value
from drivers.mavlink.settings import (
    DEFAULTS,
    MavlinkSettings,
    SerialPort,
    UdpIn,
    UdpOut,
    parse_mavlink_settings,
)
from teleopd.clock import MonotonicClock
from teleopd.config import DEFAULT_CONFIG_PATH
from teleopd.errors import ConfigError, DriverInitError, DriverTimeoutError
from teleopd.messages import AttitudeSetpoint, CommandOutcome, HealthState, LandedState, MocapPose

POSCTL = px4_modes.pack_custom_mode(3, 0)
OFFBOARD = px4_modes.pack_custom_mode(6, 0)
LOITER = px4_modes.pack_custom_mode(4, 3)
LAND = px4_modes.pack_custom_mode(4, 6)
MODE_OF = {(3, 0): POSCTL, (6, 0): OFFBOARD, (4, 3): LOITER, (4, 6): LAND}
ARMED = mavlink.MAV_MODE_FLAG_SAFETY_ARMED | mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
DISARMED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
TEST_TIMEOUTS = {"heartbeat_timeout_s": 0.3, "command_timeout_s": 0.1, "command_retries": 2}
"""Short timeouts so each path runs in well under a second (the peer heartbeats at 20 Hz)."""
WAIT_S = 3.0
"""Generous bound for any awaited condition (a loaded CI machine)."""


def run(coro: Awaitable[Any]) -> Any:
    return asyncio.run(coro)  # type: ignore[arg-type]


async def until(cond: Callable[[], bool], timeout_s: float = WAIT_S, what: str = "condition") -> None:
    """Await ``cond()`` becoming true (polled on the event loop), failing after ``timeout_s``."""
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.005)


class FakePx4(asyncio.DatagramProtocol):
    """A scripted PX4 on UDP loopback: heartbeats (20 Hz) and ATTITUDE (50 Hz) to whoever talked to it.

    ``ack_script[command_id]`` lists the result of each successive try (None: no answer); without a
    script a command is ACCEPTED and applied (arming, DO_SET_MODE) unless ``apply_commands`` is False.
    ``refusal_text`` is sent as a CRITICAL STATUSTEXT after a refusal. ``silent`` drops everything both
    ways (a pulled cable).
    """

    def __init__(
        self,
        *,
        system_id: int = 1,
        component_id: int = 1,
        autopilot: int = mavlink.MAV_AUTOPILOT_PX4,
        signing_key: bytes | None = None,
    ) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.mav.robust_parsing = True
        if signing_key is not None:
            self.mav.signing.secret_key = signing_key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.timestamp = 123_456_789
        self.autopilot = autopilot
        self.received: list[Any] = []
        self.armed = False
        self.custom_mode = POSCTL
        self.attitude_ned = (0.05, -0.1, 0.5)
        self.rates_frd = (0.01, -0.02, 0.03)
        self.ack_script: dict[int, list[int | None]] = {}
        self.apply_commands = True
        self.refusal_text = ""
        self.params: dict[str, tuple[float, int]] = {}
        self.version: int | None = None
        self.silent = False
        self.system_status: int | None = None
        self.heartbeats = True
        self.takeoff_modes: list[int] = []
        """The modes an accepted NAV_TAKEOFF shows in the next heartbeats, one each (PX4: TAKEOFF, then
        LOITER at the takeoff altitude; [LOITER] for a takeoff over before the next heartbeat)."""
        self.peer: Any = None
        self._mode_sequence: list[int] = []
        self.transport: asyncio.DatagramTransport | None = None
        self._task: asyncio.Task[None] | None = None

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))
        self._task = asyncio.create_task(self._stream())

    @property
    def port(self) -> int:
        assert self.transport is not None
        return int(self.transport.get_extra_info("sockname")[1])

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        if self.transport is not None:
            self.transport.close()

    def send(self, msg: Any) -> None:
        if self.peer is not None and not self.silent and self.transport is not None:
            self.transport.sendto(msg.pack(self.mav), self.peer)

    def send_raw(self, data: bytes) -> None:
        assert self.transport is not None and self.peer is not None
        self.transport.sendto(data, self.peer)

    def heartbeat(self) -> None:
        if self._mode_sequence:
            self.custom_mode = self._mode_sequence.pop(0)
        base = ARMED if self.armed else DISARMED
        status = mavlink.MAV_STATE_ACTIVE if self.armed else mavlink.MAV_STATE_STANDBY
        if self.system_status is not None:
            status = self.system_status
        self.send(
            self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR, self.autopilot, base, self.custom_mode, status
            )
        )

    async def _stream(self) -> None:
        n = 0
        while True:
            if self.heartbeats and n % 5 == 0:
                self.heartbeat()
            r, p, y = self.attitude_ned
            self.send(self.mav.attitude_encode(n, r, p, y, *self.rates_frd))
            n += 1
            await asyncio.sleep(0.01)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        if self.silent:
            return
        self.peer = addr
        for msg in self.mav.parse_buffer(data) or []:
            if msg.get_type() == "BAD_DATA":
                continue
            self.received.append(msg)
            kind = msg.get_type()
            if kind == "COMMAND_LONG":
                self._answer(msg)
            elif kind == "PARAM_REQUEST_READ":
                name = msg.param_id
                if name in self.params:
                    value, ptype = self.params[name]
                    self.send(self.mav.param_value_encode(name.encode(), value, ptype, len(self.params), 0))

    def _answer(self, cmd: Any) -> None:
        script = self.ack_script.get(cmd.command)
        result: int | None = script.pop(0) if script else mavlink.MAV_RESULT_ACCEPTED
        if cmd.command == mavlink.MAV_CMD_REQUEST_MESSAGE and int(cmd.param1) == 148:
            if self.version is None:
                result = mavlink.MAV_RESULT_DENIED
            else:
                self.send(
                    self.mav.autopilot_version_encode(
                        0, self.version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, 0
                    )
                )
        if result is None:
            return
        if result == mavlink.MAV_RESULT_ACCEPTED and self.apply_commands:
            if cmd.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = cmd.param1 == 1.0
            elif cmd.command == mavlink.MAV_CMD_DO_SET_MODE:
                self.custom_mode = MODE_OF.get((int(cmd.param2), int(cmd.param3)), self.custom_mode)
            elif cmd.command == mavlink.MAV_CMD_NAV_TAKEOFF and self.takeoff_modes:
                self._mode_sequence = list(self.takeoff_modes)
        self.send(
            self.mav.command_ack_encode(
                cmd.command, result, 0, 0, cmd.get_srcSystem(), cmd.get_srcComponent()
            )
        )
        if result not in (mavlink.MAV_RESULT_ACCEPTED, mavlink.MAV_RESULT_IN_PROGRESS) and self.refusal_text:
            self.send(self.mav.statustext_encode(mavlink.MAV_SEVERITY_CRITICAL, self.refusal_text.encode()))

    def of_type(self, kind: str) -> list[Any]:
        return [m for m in self.received if m.get_type() == kind]

    def commands(self) -> list[Any]:
        """COMMAND_LONGs other than the driver's own connect-time stream-rate and message requests."""
        own = (mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_CMD_REQUEST_MESSAGE)
        return [m for m in self.of_type("COMMAND_LONG") if m.command not in own]


def make_settings(url: str, **overrides: Any) -> MavlinkSettings:
    return parse_mavlink_settings(
        {"driver": "mavlink", "url": url, **TEST_TIMEOUTS, **overrides}, "devices.autopilot"
    )


async def started(
    settings: dict[str, Any] | None = None, **peer_kwargs: Any
) -> tuple[FakePx4, MavlinkAutopilot, MonotonicClock]:
    """A peer, and a driver on ``udpout`` to it, open (its heartbeat makes the peer answer)."""
    peer = FakePx4(**peer_kwargs)
    await peer.start()
    clock = MonotonicClock()
    ap = MavlinkAutopilot(
        "autopilot", make_settings(f"udpout:127.0.0.1:{peer.port}", **(settings or {})), clock
    )
    await ap.open()
    return peer, ap, clock


@contextlib.asynccontextmanager
async def connected(
    settings: dict[str, Any] | None = None, **peer_kwargs: Any
) -> AsyncIterator[tuple[FakePx4, MavlinkAutopilot, MonotonicClock]]:
    """:func:`started`, closed on the way out: the driver, then the peer."""
    peer, ap, clock = await started(settings, **peer_kwargs)
    try:
        yield peer, ap, clock
    finally:
        try:
            await ap.close()
        finally:
            await peer.stop()


def setpoint(clock: MonotonicClock, rates: tuple[float, ...], thrust: float) -> AttitudeSetpoint:
    return AttitudeSetpoint(clock.now(), np.array(rates), 20.0, thrust)


# =============================================================================================
# Setpoints out
# =============================================================================================
def test_setpoints_carry_frd_body_rates_clamped_thrust_and_ignore_attitude() -> None:
    async def body() -> None:
        # given a connected driver
        async with connected() as (peer, ap, clock):
            # when the control tick sends three setpoints, one with thrust above 1 and one below 0
            for thrust in (0.45, 1.7, -0.2):
                await ap.send_setpoint(setpoint(clock, (0.1, 0.2, 0.3), thrust))
            await until(lambda: len(peer.of_type("SET_ATTITUDE_TARGET")) == 3, what="3 setpoints")
            # then each is a body-rate setpoint to the autopilot: FRD rates, thrust in [0, 1], mask 128
            sent = peer.of_type("SET_ATTITUDE_TARGET")
            for m in sent:
                assert (m.target_system, m.target_component) == (1, 1)
                assert m.type_mask == mavlink.ATTITUDE_TARGET_TYPEMASK_ATTITUDE_IGNORE
                assert (m.body_roll_rate, m.body_pitch_rate, m.body_yaw_rate) == pytest.approx(
                    (0.1, -0.2, -0.3)
                )
            assert [m.thrust for m in sent] == pytest.approx([0.45, 1.0, 0.0])
            assert ap.setpoints_thrust_clamped == 2
            assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for m in sent)

    run(body())


def test_the_autopilots_timesync_request_is_answered_on_the_daemon_clock() -> None:
    async def body() -> None:
        # given a connected driver
        async with connected() as (peer, ap, clock):
            # when the autopilot sends an answer to someone else's request and then a request (tc1 0)
            host_s = clock.host_monotonic_offset_s
            before_ns = int((clock.now() + host_s) * 1e9)
            peer.send(peer.mav.timesync_encode(55, 66))
            peer.send(peer.mav.timesync_encode(0, 987_654_321))
            await until(lambda: len(peer.of_type("TIMESYNC")) >= 1, what="the answer")
            after_ns = int((clock.now() + host_s) * 1e9)
            # then only the request was answered (the other, handled before it, was not): ts1 echoed,
            # tc1 now on the host's CLOCK_MONOTONIC in ns (the clock of the mocap stamps)
            (answer,) = peer.of_type("TIMESYNC")
            assert answer.ts1 == 987_654_321
            assert before_ns <= answer.tc1 <= after_ns
            assert ap.timesync_answered == 1 and ap.statistics()["timesync_answered"] == 1

    run(body())


def test_the_px4_emulators_offset_estimate_through_the_driver_is_the_clock_difference() -> None:
    async def body() -> None:
        clock = MonotonicClock()
        emu = Px4Emulator(clock, None, start_armed=True, start_position_m=(0.0, 0.0, 1.0))
        await emu.start()
        try:
            ap = MavlinkAutopilot("autopilot", make_settings(emu.url_for_driver()), clock)
            await ap.open()
            try:
                await until(lambda: emu.timesync is not None and emu.timesync.samples >= 3, what="3 answers")
                est = emu.timesync
                assert est is not None
                # the driver answers on the host's CLOCK_MONOTONIC; the emulator counts from its start (its
                # boot): the offset, known to half the round trip, is the emulator's boot on that clock
                expected_s = emu.boot_s + clock.host_monotonic_offset_s
                assert abs(est.offset_s - expected_s) <= est.rtt_s / 2 + 1e-6
            finally:
                await ap.close()
        finally:
            await emu.stop()

    run(body())


@pytest.mark.parametrize(
    ("rates", "thrust"),
    [
        ((math.nan, 0.0, 0.0), 0.5),
        ((0.0, math.inf, 0.0), 0.5),
        ((0.0, 0.0, 0.0), math.nan),
        ((0.0, 0.0), 0.5),
    ],
)
def test_non_finite_or_misshapen_setpoint_is_dropped_and_counted(
    rates: tuple[float, ...], thrust: float
) -> None:
    async def body() -> None:
        async with connected() as (peer, ap, clock):
            # given a connected driver; when a non-finite setpoint and then a good one are sent
            await ap.send_setpoint(setpoint(clock, rates, thrust))
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            await until(lambda: len(peer.of_type("SET_ATTITUDE_TARGET")) >= 1, what="the good setpoint")
            await asyncio.sleep(0.05)  # let anything else in flight arrive
            # then only the good one went out, and the bad one is counted
            assert len(peer.of_type("SET_ATTITUDE_TARGET")) == 1
            assert ap.setpoints_nonfinite == 1 and ap.setpoints_sent == 1

    run(body())


def test_setpoint_stream_matches_the_ticks_and_nothing_resends_after_they_stop() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, clock):
            # given a 250 Hz tick loop on absolute deadlines for 0.4 s
            n = 100
            t = clock.now()
            for _ in range(n):
                await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.1), 0.5))
                t += 0.004
                await clock.sleep_until(t)
            await until(lambda: len(peer.of_type("SET_ATTITUDE_TARGET")) == n, what="every tick's setpoint")
            first, last = (peer.of_type("SET_ATTITUDE_TARGET")[i].time_boot_ms for i in (0, -1))
            # then exactly one setpoint per tick arrived, at the tick rate (generous bound: shared machine)
            assert (n - 1) / ((last - first) / 1000.0) == pytest.approx(250.0, rel=0.2)
            # and when the ticks stop, no setpoint is re-sent by any timer (PX4's failsafe must see the gap)
            await asyncio.sleep(0.3)
            assert len(peer.of_type("SET_ATTITUDE_TARGET")) == n
            assert len(peer.of_type("HEARTBEAT")) >= 1, "the 1 Hz heartbeat still goes out"

    run(body())


def test_on_connect_the_attitude_rate_is_asked_and_failsafe_params_are_read() -> None:
    async def body() -> None:
        # given PX4 with COM_OF_LOSS_T 0.8 s (REAL32) and COM_OBL_RC_ACT 4 (INT32, bytewise)
        import struct

        peer = FakePx4()
        peer.params["COM_OF_LOSS_T"] = (0.8, mavlink.MAV_PARAM_TYPE_REAL32)
        peer.params["COM_OBL_RC_ACT"] = (
            struct.unpack("<f", struct.pack("<i", 4))[0],
            mavlink.MAV_PARAM_TYPE_INT32,
        )
        await peer.start()
        ap = MavlinkAutopilot(
            "autopilot",
            make_settings(f"udpout:127.0.0.1:{peer.port}", attitude_rate_hz=200.0),
            MonotonicClock(),
        )
        try:
            # when the driver connects
            await ap.open()
            await until(lambda: ap.offboard_loss_action is not None, what="params read")
            # then it asked for ATTITUDE every 5000 us, ATTITUDE_TARGET (the thrust PX4 flies) every
            # 20000 us (the 50 Hz default) and HIGHRES_IMU every 4000 us (the 250 Hz default), and knows
            # PX4's offboard-loss failsafe
            intervals = [
                c for c in peer.of_type("COMMAND_LONG") if c.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            ]
            assert [(c.param1, c.param2) for c in intervals] == [
                (30.0, 5000.0),
                (83.0, 20000.0),
                (105.0, 4000.0),
            ]
            assert ap.offboard_loss_timeout_s == pytest.approx(0.8) and ap.offboard_loss_action == 4
        finally:
            await ap.close()
            await peer.stop()

    run(body())


def test_udpin_sends_nothing_before_the_autopilot_has_been_heard_then_answers_its_address() -> None:
    async def body() -> None:
        clock = MonotonicClock()
        ap = MavlinkAutopilot("autopilot", make_settings("udpin:127.0.0.1:0"), clock)
        peer = FakePx4()
        await peer.start()
        open_task = asyncio.create_task(ap.open())
        try:
            await until(lambda: ap.link.is_open, what="the link bound")
            # given udpin and no packet yet; when a setpoint is sent; then it is counted as unsent
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            assert ap.setpoints_unsent == 1 and ap.link.stats.unsent_no_peer >= 1
            # when the autopilot starts sending to the driver's port (as PX4 SITL does to 14540)
            peer.peer = ap.link.local_address
            await open_task
            assert ap.status().connected
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            # then the driver answers the autopilot's address
            await until(lambda: len(peer.of_type("SET_ATTITUDE_TARGET")) == 1, what="a setpoint at the peer")
        finally:
            await ap.close()
            await peer.stop()

    run(body())


# =============================================================================================
# Telemetry in, heartbeat target selection
# =============================================================================================
def test_attitude_from_px4_is_converted_to_world_flu_and_stamped_on_arrival() -> None:
    async def body() -> None:
        async with connected() as (_peer, ap, clock):
            # given PX4 reports roll 0.05, pitch -0.1, yaw 0.5 (FRD in LOCAL_FRD) and FRD rates
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            a = ap.latest_attitude()
            assert a is not None
            # then the reading is ZYX Euler of body FLU in W and FLU rates, stamped no later than now
            assert a.euler_rad == pytest.approx([0.05, 0.1, -0.5])
            assert a.body_rate_rad_s == pytest.approx([0.01, 0.02, -0.03])
            assert 0.0 <= clock.now() - a.stamp_s < 1.0
            assert ap.health().state is HealthState.OK

    run(body())


def test_optional_telemetry_is_converted_when_present() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 sends ATTITUDE_QUATERNION, LOCAL_POSITION_NED and BATTERY_STATUS (in FRD/NED units)
            peer.send(peer.mav.attitude_quaternion_encode(1, 0.9659, 0.0, 0.0, -0.2588, 0.1, -0.2, -0.3))
            peer.send(peer.mav.local_position_ned_encode(1, 1.0, -2.0, -0.5, 0.2, -0.1, 0.05))
            cells = [4000, 4000, 4000, 4000] + [0xFFFF] * 6
            peer.send(peer.mav.battery_status_encode(0, 0, 0, 250, cells, 1234, -1, -1, 80))
            await until(lambda: ap.latest_battery() is not None, what="the battery reading")
            q, lp, bat = ap.latest_quaternion(), ap.latest_local_position(), ap.latest_battery()
            assert q is not None and lp is not None and bat is not None
            # then they are in W / FLU and SI units (the fact sheet's worked example, backwards)
            assert q.quaternion_wxyz == pytest.approx([0.9659, 0.0, 0.0, 0.2588])
            assert q.body_rate_rad_s == pytest.approx([0.1, 0.2, 0.3])
            assert lp.position_m == pytest.approx([1.0, 2.0, 0.5])
            assert lp.velocity_m_s == pytest.approx([0.2, 0.1, -0.05])
            assert bat.voltage_v == pytest.approx(16.0) and bat.current_a == pytest.approx(12.34)
            assert bat.remaining_fraction == pytest.approx(0.8)

    run(body())


def test_attitude_reading_carries_the_thrust_of_the_newest_attitude_target_nan_when_none_or_old() -> None:
    async def body() -> None:
        async with connected({"thrust_max_age_s": 0.1}) as (peer, ap, _):
            # given PX4's ATTITUDE stream and no ATTITUDE_TARGET yet: no thrust known
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            first = ap.latest_attitude()
            assert first is not None and math.isnan(first.thrust_normalized)
            # when PX4 reports the thrust it flies (ATTITUDE_TARGET, thrust 0.43)
            peer.send(peer.mav.attitude_target_encode(1, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.43))

            def thrust() -> float:
                a = ap.latest_attitude()
                return math.nan if a is None else a.thrust_normalized

            # then the attitude reading carries it (the angles and rates still ATTITUDE's)
            await until(lambda: thrust() == pytest.approx(0.43), what="the thrust in the reading")
            a = ap.latest_attitude()
            assert a is not None and a.euler_rad == pytest.approx([0.05, 0.1, -0.5])
            # a non-finite thrust is counted and not used
            peer.send(peer.mav.attitude_target_encode(2, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, math.nan))
            await until(lambda: ap.telemetry_invalid == 1, what="the bad thrust counted")
            assert thrust() == pytest.approx(0.43)
            # and once ATTITUDE_TARGET is older than thrust_max_age_s at a new ATTITUDE, the thrust is NaN
            await until(lambda: math.isnan(thrust()), what="the thrust aged out")

    run(body())


ACCEL_AND_GYRO = 0b111111
"""HIGHRES_IMU fields_updated as PX4 sends it: accel and gyro x, y, z (bits 0-5)."""


def highres_imu(
    peer: FakePx4, acc_frd: tuple[float, float, float], fields_updated: int = ACCEL_AND_GYRO
) -> Any:
    """A HIGHRES_IMU from ``peer``: accel ``acc_frd`` [m/s^2, body FRD], gyro 0, the rest 0."""
    return peer.mav.highres_imu_encode(1_000, *acc_frd, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0, 0, 0, fields_updated)


def specific_force(ap: MavlinkAutopilot) -> tuple[float, float, float] | None:
    a = ap.latest_attitude()
    return None if a is None else a.specific_force_m_s2


def test_attitude_reading_carries_the_newest_highres_imu_specific_force_in_flu_none_when_old() -> None:
    async def body() -> None:
        async with connected({"imu_max_age_s": 0.1}) as (peer, ap, _):
            # given PX4's ATTITUDE stream and no HIGHRES_IMU yet: no specific force known
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            assert specific_force(ap) is None
            # when PX4 reports its accelerometer in body FRD: 0.5 forward, 0.3 right, 9.81 "down" (level
            # hover reads -g on FRD z: the thrust pushes up)
            peer.send(highres_imu(peer, (0.5, 0.3, -9.81)))
            # then the reading carries it in body FLU (x, -y, -z), the angles still ATTITUDE's
            await until(lambda: specific_force(ap) is not None, what="the specific force in the reading")
            assert specific_force(ap) == pytest.approx((0.5, -0.3, 9.81))
            a = ap.latest_attitude()
            assert a is not None and a.euler_rad == pytest.approx([0.05, 0.1, -0.5])
            assert ap.imu_received == 1 and ap.statistics()["imu_received"] == 1
            # and once HIGHRES_IMU is older than imu_max_age_s at a new ATTITUDE, it is None again
            await until(lambda: specific_force(ap) is None, what="the specific force aged out")

    run(body())


def test_highres_imu_not_finite_or_beyond_16_g_is_rejected_counted_logged_and_the_last_good_kept() -> None:
    async def body() -> None:
        # given a good HIGHRES_IMU in the reading (a long max age: the ATTITUDE stream keeps it)
        async with connected({"imu_max_age_s": 1.0}) as (peer, ap, _):
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            peer.send(highres_imu(peer, (0.0, 0.0, -9.81)))
            await until(lambda: ap.imu_received == 1, what="the good sample")
            # when PX4 (or a corrupt packet) reports a NaN, an infinity and 17 g on one axis
            with structlog.testing.capture_logs() as logs:
                peer.send(highres_imu(peer, (math.nan, 0.0, -9.81)))
                peer.send(highres_imu(peer, (0.0, math.inf, -9.81)))
                peer.send(highres_imu(peer, (0.0, 0.0, -17.0 * 9.80665)))
                await until(lambda: ap.imu_rejected == 3, what="three rejected")
            # then each is counted, none is used, and the problem is logged once (rate-limited)
            assert ap.telemetry_invalid == 3 and ap.statistics()["imu_rejected"] == 3
            assert specific_force(ap) == pytest.approx((0.0, 0.0, 9.81))
            assert [e["event"] for e in logs].count("autopilot_imu_rejected") == 1
            # and 15.9 g is a measurement (inside the sensor's 16 g range), as is 12 g on two axes (17 g in
            # all: the range is per axis)
            peer.send(highres_imu(peer, (0.0, 0.0, -15.9 * 9.80665)))
            await until(lambda: ap.imu_received == 2, what="the large good sample")
            assert specific_force(ap) == pytest.approx((0.0, 0.0, 15.9 * 9.80665))
            peer.send(highres_imu(peer, (12.0 * 9.80665, 0.0, -12.0 * 9.80665)))
            await until(lambda: ap.imu_received == 3, what="the two-axis sample")
            assert ap.imu_rejected == 3

    run(body())


def test_highres_imu_without_the_accel_updated_bits_is_not_taken_as_a_new_accel_sample() -> None:
    async def body() -> None:
        async with connected({"imu_max_age_s": 1.0}) as (peer, ap, _):
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            # given a sender that fills fields_updated: only the gyro bits, then only x and y accel
            peer.send(highres_imu(peer, (1.0, 2.0, 3.0), fields_updated=0b111000))
            peer.send(highres_imu(peer, (1.0, 2.0, 3.0), fields_updated=0b011))
            # and one that leaves it 0 (says nothing: taken as new)
            peer.send(highres_imu(peer, (4.0, 5.0, 6.0), fields_updated=0))
            await until(lambda: ap.imu_received == 1, what="one sample taken")
            # then only the last was taken, and nothing was counted as bad
            assert specific_force(ap) == pytest.approx((4.0, -5.0, -6.0))
            assert ap.imu_rejected == 0 and ap.telemetry_invalid == 0

    run(body())


def test_imu_rate_0_neither_asks_for_highres_imu_nor_uses_it() -> None:
    async def body() -> None:
        async with connected({"imu_rate_hz": 0.0}) as (peer, ap, _):
            # given the driver done with its stream requests (it reads the failsafe params after them)
            await until(lambda: len(peer.of_type("PARAM_REQUEST_READ")) > 0, what="the param reads")
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            # when PX4 streams HIGHRES_IMU anyway (its onboard default is 50 Hz), then an ATTITUDE_TARGET
            peer.send(highres_imu(peer, (0.0, 0.0, -9.81)))
            peer.send(peer.mav.attitude_target_encode(1, 0, [1, 0, 0, 0], 0.0, 0.0, 0.0, 0.43))

            def thrust_seen() -> bool:
                a = ap.latest_attitude()
                return a is not None and not math.isnan(a.thrust_normalized)

            await until(thrust_seen, what="the ATTITUDE_TARGET after it")
            # then the reading has no specific force, and no HIGHRES_IMU rate was asked for
            assert specific_force(ap) is None and ap.imu_received == 0
            intervals = [
                c.param1
                for c in peer.of_type("COMMAND_LONG")
                if c.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
            ]
            assert float(mavlink.MAVLINK_MSG_ID_HIGHRES_IMU) not in intervals

    run(body())


@pytest.mark.parametrize(
    ("landed_state", "expected"),
    [
        (mavlink.MAV_LANDED_STATE_ON_GROUND, LandedState.ON_GROUND),
        (mavlink.MAV_LANDED_STATE_IN_AIR, LandedState.IN_AIR),
        (mavlink.MAV_LANDED_STATE_TAKEOFF, LandedState.TAKEOFF),
        (mavlink.MAV_LANDED_STATE_LANDING, LandedState.LANDING),
    ],
)
def test_status_landed_state_comes_from_extended_sys_state_and_is_unknown_when_stale(
    landed_state: int, expected: LandedState
) -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given no EXTENDED_SYS_STATE yet: unknown
            assert ap.status().landed_state is LandedState.UNKNOWN
            # when PX4 reports a landed state, then status() says it
            arrived = asyncio.create_task(ap.wait_message(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, WAIT_S))
            await asyncio.sleep(0)
            peer.send(peer.mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, landed_state))
            assert await arrived is not None
            assert ap.status().landed_state is expected
            # MAV_LANDED_STATE_UNDEFINED says nothing: UNKNOWN
            arrived = asyncio.create_task(ap.wait_message(mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, WAIT_S))
            await asyncio.sleep(0)
            peer.send(peer.mav.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_UNDEFINED))
            assert await arrived is not None
            assert ap.status().landed_state is LandedState.UNKNOWN
            peer.send(peer.mav.extended_sys_state_encode(0, landed_state))
            # and when it stops coming for heartbeat_timeout_s (0.3 s here), UNKNOWN again
            await until(lambda: ap.status().landed_state is LandedState.UNKNOWN, what="stale -> unknown")

    run(body())


@pytest.mark.parametrize(
    ("start_armed", "position", "thrust", "landed"),
    [(False, (0.0, 0.0, 0.0), 0.0, LandedState.ON_GROUND), (True, (0.0, 0.0, 1.0), 0.5, LandedState.IN_AIR)],
)
def test_against_the_px4_emulator_thrust_and_landed_state_are_what_it_flies(
    start_armed: bool, position: tuple[float, float, float], thrust: float, landed: LandedState
) -> None:
    async def body() -> None:
        # given the PX4 emulator disarmed on the ground, or armed hovering in POSCTL
        clock = MonotonicClock()
        emu = Px4Emulator(clock, None, start_armed=start_armed, start_position_m=position)
        await emu.start()
        try:
            ap = MavlinkAutopilot("autopilot", make_settings(emu.url_for_driver()), clock)
            await ap.open()
            try:
                # when the driver has heard ATTITUDE_TARGET and EXTENDED_SYS_STATE
                def reading() -> float:
                    a = ap.latest_attitude()
                    return math.nan if a is None else a.thrust_normalized

                await until(lambda: not math.isnan(reading()), what="a thrust")
                await until(lambda: ap.status().landed_state is not LandedState.UNKNOWN, what="landed")
                # then the thrust is what PX4 flies (0 disarmed; the hover thrust in POSCTL) and the
                # landed state is PX4's
                assert reading() == pytest.approx(thrust, abs=0.02)
                assert ap.status().landed_state is landed
            finally:
                await ap.close()
        finally:
            await emu.stop()

    run(body())


def test_against_the_px4_emulator_the_reading_carries_the_worlds_specific_force() -> None:
    from drivers.sim.params import SimParams
    from drivers.sim.world import World

    async def body() -> None:
        # given the emulator hovering the world, whose accelerometer is noise-free with a bias large
        # enough to tell each axis's sign (1, 2, 0) m/s^2 in body FLU
        sim = {
            "autopilot": {"start": "air_offboard"},
            "imu": {"noise_m_s2": 0.0, "bias_m_s2": [1.0, 2.0, 0.0]},
        }
        world = World(SimParams.from_mapping(sim, "test"), 0, DEFAULT_CONFIG_PATH.parent / "haptic_arm.urdf")
        clock = MonotonicClock()
        emu = Px4Emulator(clock, world, start_armed=True)
        await emu.start()
        try:
            # when the driver connects with the default settings (HIGHRES_IMU asked at 250 Hz)
            ap = MavlinkAutopilot("autopilot", make_settings(emu.url_for_driver()), clock)
            await ap.open()
            try:
                await until(lambda: specific_force(ap) is not None, what="a specific force")
                # then the reading's specific force is the world's (FRD on the wire, FLU again here)
                got, expected = specific_force(ap), world.uam_specific_force()
                assert got is not None and expected is not None
                assert got == pytest.approx(expected, abs=0.2)
                assert got == pytest.approx((1.0, 2.0, 9.8), abs=0.5)
                # and the emulator streams it faster than PX4's 50 Hz onboard default (the rate asked)
                n0 = ap.imu_received
                await asyncio.sleep(0.5)
                assert ap.imu_received - n0 > 50
                assert ap.imu_rejected == 0
            finally:
                await ap.close()
        finally:
            await emu.stop()

    run(body())


def test_a_ground_station_heartbeat_is_never_the_target() -> None:
    async def body() -> None:
        # given a ground station (system 255, MAV_AUTOPILOT_INVALID) and the PX4 on the same link
        gcs = FakePx4(system_id=255, component_id=190, autopilot=mavlink.MAV_AUTOPILOT_INVALID)
        gcs.attitude_ned = (1.0, 1.0, 1.0)
        await gcs.start()
        clock = MonotonicClock()
        ap = MavlinkAutopilot("autopilot", make_settings("udpin:127.0.0.1:0"), clock)
        px4 = FakePx4()
        await px4.start()
        open_task = asyncio.create_task(ap.open())
        try:
            await until(lambda: ap.link.is_open, what="the link bound")
            gcs.peer = ap.link.local_address  # the ground station speaks first
            await until(lambda: ap.non_autopilot_heartbeats >= 2, what="GCS heartbeats seen")
            assert not ap.status().connected and ap.identity is None
            # when the autopilot's heartbeat arrives
            px4.peer = ap.link.local_address
            await open_task
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            # then PX4 is the target; the GCS's attitude is foreign and ignored
            assert ap.identity is not None
            assert (ap.identity.system_id, ap.identity.component_id, ap.identity.autopilot) == (1, 1, "PX4")
            assert ap.identity.vehicle_type == "QUADROTOR"
            await until(lambda: ap.foreign_packets > 5, what="GCS packets counted as foreign")
            a = ap.latest_attitude()
            assert a is not None and a.euler_rad[0] == pytest.approx(0.05)
        finally:
            await ap.close()
            await px4.stop()
            await gcs.stop()

    run(body())


def test_heartbeat_gives_armed_state_and_pymavlink_mode_name() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 disarmed in POSCTL; then the status says so
            s = ap.status()
            assert s.connected and not s.armed and s.mode == "POSCTL" and s.heartbeat_age_s is not None
            # when PX4 reports armed in AUTO.LOITER; then status follows with pymavlink's name
            peer.armed, peer.custom_mode = True, LOITER
            await until(lambda: ap.status().mode == "LOITER" and ap.status().armed, what="LOITER armed")
            assert not ap.status().offboard_under_control

    run(body())


@pytest.mark.parametrize(
    ("custom_mode", "name"),
    [
        (0x00030000, "POSCTL"),
        (0x00060000, "OFFBOARD"),
        (0x03040000, "LOITER"),
        (0x06040000, "LAND"),
        (0x05040000, "RTL"),
        (0x00010000, "MANUAL"),
        (0x00070000, "STABILIZED"),
        (0x09040000, "PRECLAND"),
        (0x0B040000, "EXTERNAL1"),
        (0x000A0000, "TERMINATION"),
        (0x00FF0000, "UNKNOWN"),
        (0, "UNKNOWN"),
    ],
)
def test_px4_custom_mode_decodes_to_pymavlink_names(custom_mode: int, name: str) -> None:
    assert px4_modes.decode_px4_mode(custom_mode) == name


def test_mode_requests_use_small_main_and_sub_numbers() -> None:
    # given the fact sheet's DO_SET_MODE params: OFFBOARD 1, 6, 0; Hold 1, 4, 3; Land 1, 4, 6
    for mode, expected in (
        (px4_modes.OFFBOARD, (1, 6, 0)),
        (px4_modes.HOLD, (1, 4, 3)),
        (px4_modes.LAND, (1, 4, 6)),
    ):
        r = px4_modes.mode_request(mode)
        assert (r.base_mode, r.main_mode, r.sub_mode) == expected


def test_int32_param_values_are_reinterpreted_bytewise() -> None:
    # given PX4's PARAM_VALUE for an INT32 param 5 (the int's bytes copied into the float field)
    import struct

    wire = struct.unpack("<f", struct.pack("<i", 5))[0]
    assert decode_param_value(wire, mavlink.MAV_PARAM_TYPE_INT32) == 5
    assert decode_param_value(1.5, mavlink.MAV_PARAM_TYPE_REAL32) == 1.5


# =============================================================================================
# Commands
# =============================================================================================
def test_arm_accepted_is_confirmed_from_the_heartbeat_and_logged() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given a disarmed PX4 that accepts arming; when the operator asks to arm
            with structlog.testing.capture_logs() as logs:
                result = await ap.command("arm")
            # then the result is accepted, the heartbeat shows armed, and request + result were logged
            assert result.outcome is CommandOutcome.ACCEPTED, result
            assert ap.status().armed
            cmds = peer.commands()
            assert [(c.command, c.param1, c.target_system, c.target_component) for c in cmds] == [
                (mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 1, 1)
            ]
            events = [e["event"] for e in logs]
            assert "autopilot_command" in events and "autopilot_command_result" in events

    run(body())


def test_denied_command_reports_px4_statustext_reason() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 refuses OFFBOARD with its reason in a STATUSTEXT
            peer.ack_script[mavlink.MAV_CMD_DO_SET_MODE] = [mavlink.MAV_RESULT_TEMPORARILY_REJECTED]
            peer.refusal_text = "Switching to Offboard is currently not available"
            # when the operator asks for offboard
            result = await ap.command("offboard")
            # then it is denied with PX4's reason, after one try, and the mode is unchanged
            assert result.outcome is CommandOutcome.DENIED
            assert "TEMPORARILY_REJECTED" in result.detail and "not available" in result.detail
            assert len(peer.commands()) == 1
            assert ap.status().mode == "POSCTL"

    run(body())


def test_unanswered_command_is_retried_with_confirmation_then_times_out() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 never answers arming
            peer.ack_script[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = [None, None, None]
            # when the operator asks to arm
            result = await ap.command("arm")
            # then 1 + command_retries tries went out with confirmation 0, 1, 2, and the result is timeout
            assert result.outcome is CommandOutcome.TIMEOUT
            assert [c.confirmation for c in peer.commands()] == [0, 1, 2]
            assert "3 tries" in result.detail

    run(body())


def test_ack_after_a_retry_is_accepted() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given the first try is lost and the second is accepted
            peer.ack_script[mavlink.MAV_CMD_DO_SET_MODE] = [None, mavlink.MAV_RESULT_ACCEPTED]
            await ap.send_setpoint(setpoint(MonotonicClock(), (0.0, 0.0, 0.0), 0.5))
            result = await ap.command("hold")
            # then the command succeeds after two tries and the heartbeat shows LOITER
            assert result.outcome is CommandOutcome.ACCEPTED, result
            assert len(peer.commands()) == 2 and ap.status().mode == "LOITER"

    run(body())


def test_in_progress_ack_waits_for_the_final_answer_without_resending() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 answers IN_PROGRESS; then (to the retry-less wait) nothing more until we script it
            peer.ack_script[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = [mavlink.MAV_RESULT_IN_PROGRESS]
            task = asyncio.create_task(ap.command("arm"))
            await until(lambda: len(peer.commands()) == 1, what="the command")
            await asyncio.sleep(0.05)
            # when the final ACCEPTED comes
            peer.armed = True
            peer.send(peer.mav.command_ack_encode(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 0, 0, 1, 191))
            result = await task
            # then it is accepted; the in-progress answer kept the driver from re-sending at once
            assert result.outcome is CommandOutcome.ACCEPTED
            assert len(peer.commands()) == 1

    run(body())


def test_mode_change_acked_but_not_seen_in_the_heartbeat_is_reported_denied() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 ACKs the mode request as accepted but stays in POSCTL (the packed-word pitfall)
            peer.apply_commands = False
            result = await ap.command("land")
            # then the driver does not believe the ACK: denied, saying what the heartbeat still says
            assert result.outcome is CommandOutcome.DENIED
            assert "POSCTL" in result.detail

    run(body())


def test_takeoff_sends_nav_takeoff_with_px4_defaults_and_counts_a_finished_takeoff_as_accepted() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given an armed PX4 on the ground in POSCTL whose takeoff is over before its next heartbeat
            peer.armed = True
            await until(lambda: ap.status().armed, what="armed")
            peer.takeoff_modes = [LOITER]
            # when the operator asks for a takeoff
            result = await ap.command("takeoff")
            # then MAV_CMD_NAV_TAKEOFF went out with params 4-7 NaN (PX4: its own yaw, position and
            # MIS_TAKEOFF_ALT), and PX4 already in LOITER counts: the ACK accepted it
            (cmd,) = peer.commands()
            assert cmd.command == mavlink.MAV_CMD_NAV_TAKEOFF
            assert (cmd.param1, cmd.param2, cmd.param3) == (0.0, 0.0, 0.0)
            assert all(math.isnan(p) for p in (cmd.param4, cmd.param5, cmd.param6, cmd.param7))
            assert result.outcome is CommandOutcome.ACCEPTED, result
            assert ap.status().mode == "LOITER"

    run(body())


def test_takeoff_straight_to_loiter_from_offboard_is_no_mode_loss() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, clock):
            # given teleopd steering in OFFBOARD, and a takeoff PX4 finishes between two heartbeats
            peer.armed, peer.custom_mode = True, OFFBOARD
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            await until(lambda: ap.status().mode == "OFFBOARD", what="offboard")
            peer.takeoff_modes = [LOITER]
            # when the operator asks for a takeoff, then it is accepted and no mode loss is reported
            result = await ap.command("takeoff")
            assert result.outcome is CommandOutcome.ACCEPTED, result
            assert ap.mode_losses == 0 and ap.health().state is HealthState.OK

    run(body())


def test_takeoff_against_the_px4_emulator_over_before_the_next_heartbeat_is_accepted(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    async def body() -> None:
        # given the PX4 emulator armed, hovering in POSCTL, whose NAV_TAKEOFF is scripted here (the
        # emulator's own takeoff is not this test's): ACCEPTED, and the takeoff over at once (LOITER)
        clock = MonotonicClock()
        emu = Px4Emulator(
            clock, None, start_armed=True, start_position_m=(0.0, 0.0, 1.0), heartbeat_rate_hz=20.0
        )
        real = emu._run_command

        def scripted(command: int, p: tuple[float, ...], now: float) -> px4_commander.CommandOutcome:
            if command == mavlink.MAV_CMD_NAV_TAKEOFF:
                emu.force_mode("LOITER")
                return px4_commander.CommandOutcome(px4_commander.ACCEPTED)
            return real(command, p, now)

        monkeypatch.setattr(emu, "_run_command", scripted)
        await emu.start()
        try:
            ap = MavlinkAutopilot("autopilot", make_settings(emu.url_for_driver()), clock)
            await ap.open()
            try:
                # when the operator asks for a takeoff
                result = await ap.command("takeoff")
                # then the emulator got NAV_TAKEOFF, and its heartbeat in LOITER confirms it: accepted
                assert [c.command for c in emu.commands if c.command == mavlink.MAV_CMD_NAV_TAKEOFF] == [22]
                assert result.outcome is CommandOutcome.ACCEPTED, result
                assert ap.status().mode == "LOITER" and ap.mode_losses == 0
            finally:
                await ap.close()
        finally:
            await emu.stop()

    run(body())


def test_takeoff_refused_by_px4_is_denied_with_its_reason() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 refuses the takeoff (e.g. disarmed) with a reason
            peer.ack_script[mavlink.MAV_CMD_NAV_TAKEOFF] = [mavlink.MAV_RESULT_DENIED]
            peer.refusal_text = "Takeoff denied: disarmed"
            result = await ap.command("takeoff")
            # then the outcome is denied with PX4's reason, and the mode did not change
            assert result.outcome is CommandOutcome.DENIED and "disarmed" in result.detail
            assert ap.status().mode == "POSCTL"

    run(body())


def test_unknown_command_is_unsupported_and_sends_nothing() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            result = await ap.command("self-destruct")
            assert result.outcome is CommandOutcome.UNSUPPORTED
            await asyncio.sleep(0.05)
            assert peer.commands() == []

    run(body())


def test_command_without_an_autopilot_times_out_at_once_and_sends_nothing() -> None:
    async def body() -> None:
        # given a driver with nobody on the other end
        clock = MonotonicClock()
        ap = MavlinkAutopilot("autopilot", make_settings("udpin:127.0.0.1:0"), clock)
        await ap.open()
        try:
            result = await ap.command("arm")
            assert result.outcome is CommandOutcome.TIMEOUT and "not connected" in result.detail
            assert ap.link.stats.packets_sent == 0
            assert ap.health().state is HealthState.LOST
            assert ap.status().heartbeat_age_s is None and ap.status().mode == ""
        finally:
            await ap.close()

    run(body())


# =============================================================================================
# Link loss, mode loss
# =============================================================================================
def test_link_is_lost_after_the_heartbeat_timeout_and_ok_when_heartbeats_return() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            assert ap.status().connected and ap.health().state is HealthState.OK
            # when the link goes silent (cable pulled)
            with structlog.testing.capture_logs() as logs:
                peer.silent = True
                await until(lambda: not ap.status().connected, what="the link lost")
                assert ap.health().state is HealthState.LOST
                age = ap.status().heartbeat_age_s
                assert age is not None and age > 0.3
                await until(lambda: ap.link_losses == 1, what="the loss logged")
                # and comes back
                peer.silent = False
                await until(
                    lambda: ap.status().connected and ap.health().state is HealthState.OK, what="ok again"
                )
            events = [e["event"] for e in logs]
            assert "autopilot_link_lost" in events and "autopilot_link_restored" in events

    run(body())


def test_px4_leaving_offboard_by_itself_is_a_reported_mode_loss() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, clock):
            # given PX4 armed in OFFBOARD following teleopd's stream
            peer.armed, peer.custom_mode = True, OFFBOARD
            await until(lambda: ap.status().mode == "OFFBOARD", what="OFFBOARD")
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            assert ap.status().offboard_under_control
            # when PX4 switches to POSCTL on its own (RC override or failsafe)
            with structlog.testing.capture_logs() as logs:
                peer.custom_mode = POSCTL
                await until(lambda: ap.status().mode == "POSCTL", what="POSCTL")
            # then the driver reports it: degraded, not under control, a warning event
            assert ap.mode_losses == 1
            h = ap.health()
            assert h.state is HealthState.DEGRADED and h.error is not None and "left OFFBOARD" in h.error
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            assert not ap.status().offboard_under_control
            assert any(e["event"] == "autopilot_mode_lost" for e in logs)
            # and when the operator brings it back to OFFBOARD, the loss is cleared
            assert (await ap.command("offboard")).outcome is CommandOutcome.ACCEPTED
            assert ap.health().state is HealthState.OK

    run(body())


def test_px4_in_a_failsafe_degrades_the_health() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # given PX4 armed, then reporting system_status CRITICAL (armed in a failsafe)
            peer.armed = True
            await until(lambda: ap.status().armed and ap.health().state is HealthState.OK, what="armed, ok")
            peer.system_status = mavlink.MAV_STATE_CRITICAL
            # then the driver's health says so
            await until(lambda: ap.health().state is HealthState.DEGRADED, what="degraded")
            assert "CRITICAL" in (ap.health().error or "")

    run(body())


def test_commanded_mode_change_is_not_a_mode_loss() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, clock):
            peer.armed, peer.custom_mode = True, OFFBOARD
            await until(lambda: ap.status().mode == "OFFBOARD", what="OFFBOARD")
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            # when the operator commands hold
            assert (await ap.command("hold")).outcome is CommandOutcome.ACCEPTED
            # then leaving OFFBOARD was expected
            assert ap.mode_losses == 0 and ap.health().state is HealthState.OK

    run(body())


# =============================================================================================
# Stop
# =============================================================================================
@pytest.mark.parametrize(("stop_action", "sub_mode"), [("hold", 3), ("land", 6)])
def test_close_commands_the_stop_action_when_steering(stop_action: str, sub_mode: int) -> None:
    async def body() -> None:
        peer, ap, clock = await started(settings={"stop_action": stop_action})
        try:
            # given PX4 armed in OFFBOARD and teleopd streaming
            peer.armed, peer.custom_mode = True, OFFBOARD
            await until(lambda: ap.status().mode == "OFFBOARD", what="OFFBOARD")
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
        finally:
            # when the driver closes (twice: idempotent)
            await ap.close()
            await ap.close()
        await asyncio.sleep(0.05)
        await peer.stop()
        # then exactly one DO_SET_MODE to the stop mode went out
        cmds = peer.commands()
        assert [(c.command, c.param2, c.param3) for c in cmds] == [
            (mavlink.MAV_CMD_DO_SET_MODE, 4.0, float(sub_mode))
        ]
        assert ap.health().state is HealthState.LOST

    run(body())


@pytest.mark.parametrize("situation", ["disarmed", "armed_posctl", "offboard_not_streaming"])
def test_close_sends_no_command_when_not_steering(situation: str) -> None:
    async def body() -> None:
        peer, ap, clock = await started()
        try:
            if situation == "armed_posctl":
                peer.armed = True
                await until(lambda: ap.status().armed, what="armed")
                await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            elif situation == "offboard_not_streaming":
                peer.armed, peer.custom_mode = True, OFFBOARD
                await until(lambda: ap.status().mode == "OFFBOARD", what="OFFBOARD")
            else:
                await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
        finally:
            await ap.close()
        await asyncio.sleep(0.05)
        await peer.stop()
        assert peer.commands() == [], "no command unless teleopd was steering"

    run(body())


# =============================================================================================
# Mocap to EKF2
# =============================================================================================
def mocap(t: float, valid: bool = True) -> MocapPose:
    half = math.radians(30.0) / 2
    return MocapPose(
        t, t + 0.002, np.array([1.0, 2.0, 0.5]), np.array([math.cos(half), 0, 0, math.sin(half)]), valid
    )


def test_mocap_pose_goes_out_as_odometry_in_local_frd() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, clock):
            # given a pose in W (the fact sheet's example); when sent
            ap.send_mocap_pose(mocap(1.5))
            await until(lambda: len(peer.of_type("ODOMETRY")) == 1, what="ODOMETRY")
            m = peer.of_type("ODOMETRY")[0]
            # then ODOMETRY carries it in LOCAL_FRD / body FRD, as VISION, with unknown velocity
            assert (
                m.frame_id == mavlink.MAV_FRAME_LOCAL_FRD and m.child_frame_id == mavlink.MAV_FRAME_BODY_FRD
            )
            assert (m.x, m.y, m.z) == pytest.approx((1.0, -2.0, -0.5))
            assert m.q == pytest.approx([0.9659, 0.0, 0.0, -0.2588], abs=1e-4)
            assert m.estimator_type == mavlink.MAV_ESTIMATOR_TYPE_VISION
            assert math.isnan(m.vx) and math.isnan(m.pose_covariance[0])
            # stamped with its capture time on the host's CLOCK_MONOTONIC (the TIMESYNC answers' clock)
            assert m.time_usec == int((1.5 + clock.host_monotonic_offset_s) * 1e6) and m.reset_counter == 0
            # and after a tracking gap the reset counter moves on
            ap.send_mocap_pose(mocap(1.6, valid=False))
            ap.send_mocap_pose(mocap(1.7))
            await until(lambda: len(peer.of_type("ODOMETRY")) == 2, what="second ODOMETRY")
            assert peer.of_type("ODOMETRY")[1].reset_counter == 1
            assert ap.mocap_dropped == 1 and ap.mocap_sent == 2
            # and a non-finite pose is dropped too, never sent
            bad = MocapPose(1.8, 1.801, np.array([math.nan, 0.0, 0.0]), np.array([1.0, 0, 0, 0]))
            ap.send_mocap_pose(bad)
            assert ap.mocap_dropped == 2 and ap.mocap_sent == 2

    run(body())


def test_mocap_pose_as_vision_position_estimate_in_local_ned_for_an_enu_world() -> None:
    async def body() -> None:
        async with connected(
            settings={"mocap_message": "vision_position_estimate", "world_frame": "enu"}
        ) as (peer, ap, clock):
            ap.send_mocap_pose(mocap(2.0))
            await until(lambda: len(peer.of_type("VISION_POSITION_ESTIMATE")) == 1, what="VPE")
            m = peer.of_type("VISION_POSITION_ESTIMATE")[0]
            assert (m.x, m.y, m.z) == pytest.approx((2.0, 1.0, -0.5))
            assert (m.roll, m.pitch) == pytest.approx((0.0, 0.0), abs=1e-9)
            assert m.yaw == pytest.approx(math.radians(60.0))
            assert m.usec == int((2.0 + clock.host_monotonic_offset_s) * 1e6)

    run(body())


# =============================================================================================
# Robustness of the reader
# =============================================================================================
class _NullClock:
    def now(self) -> float:
        return 0.0


def _reader() -> tuple[MavlinkLink, list[Any]]:
    got: list[Any] = []
    link = MavlinkLink(
        device="autopilot",
        url="udpin:127.0.0.1:0",
        endpoint=UdpIn("127.0.0.1", 0),
        system_id=1,
        component_id=191,
        clock=_NullClock(),  # type: ignore[arg-type]
        handler=lambda msg, t, src: got.append(msg),
    )
    return link, got


_PX4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
GOOD = _PX4.attitude_encode(7, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0).pack(_PX4)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(garbage=st.binary(max_size=600))
def test_fuzzed_datagrams_never_crash_the_reader_and_the_next_good_one_decodes(garbage: bytes) -> None:
    # given any bytes at all as one datagram; when fed to the reader; then nothing raises
    link, got = _reader()
    link.feed_datagram(garbage, ("127.0.0.1", 1))
    # and a good packet in the next datagram still decodes (a datagram never spoils the next)
    got.clear()
    link.feed_datagram(GOOD, ("127.0.0.1", 1))
    assert [m.get_type() for m in got] == ["ATTITUDE"]


@settings(max_examples=200, deadline=None)
@given(garbage=st.binary(max_size=400), cut=st.integers(min_value=0, max_value=len(GOOD)))
def test_fuzzed_serial_stream_never_crashes_and_recovers(garbage: bytes, cut: int) -> None:
    # given garbage, a packet split across two reads, then clean packets one read each (over 280 bytes,
    # the longest MAVLink 2 frame, so any bogus frame begun in the garbage completes and fails its CRC)
    link, got = _reader()
    link.feed_stream(garbage)
    link.feed_stream(GOOD[:cut])
    link.feed_stream(GOOD[cut:])
    for _ in range(12):
        link.feed_stream(GOOD)
    # then the reader survives and is back in step: the last packet decodes, with its values
    attitudes = [m for m in got if m.get_type() == "ATTITUDE"]
    assert len(attitudes) >= 3 and got[-1].get_type() == "ATTITUDE"
    assert (got[-1].roll, got[-1].pitch, got[-1].yaw) == pytest.approx((0.1, 0.2, 0.3))


def test_a_bogus_length_byte_on_a_serial_line_costs_only_itself() -> None:
    # given a stray magic byte whose "length" (253) swallows the next 9 packets of 28 bytes (pymavlink
    # alone drops them all when the bogus frame fails its CRC)
    link, got = _reader()
    link.feed_stream(b"\xfd")
    for _ in range(12):
        link.feed_stream(GOOD)
    # then, re-parsed from the byte after the magic, every real packet is recovered
    assert [m.get_type() for m in got].count("ATTITUDE") == 12
    assert link.stats.malformed >= 1


@settings(max_examples=100, deadline=None)
@given(
    position=st.integers(min_value=0, max_value=len(GOOD) - 1), value=st.integers(min_value=0, max_value=255)
)
def test_a_corrupted_byte_is_counted_never_delivered_wrong(position: int, value: int) -> None:
    # given a good packet with one byte changed
    link, got = _reader()
    corrupt = bytearray(GOOD)
    if corrupt[position] == value:
        return
    corrupt[position] = value
    link.feed_datagram(bytes(corrupt), None)
    # then it is dropped and counted, or (a changed header id/seq/src) decodes to a message whose payload
    # still matches: the CRC protects the payload
    for m in got:
        if m.get_type() == "ATTITUDE":
            assert (m.roll, m.pitch, m.yaw) == pytest.approx((0.1, 0.2, 0.3))
    if not got:
        s = link.stats
        assert s.malformed + s.unknown_messages >= 1


def test_handler_exceptions_are_counted_not_raised() -> None:
    def boom(msg: Any, t: float, src: Any) -> None:
        raise RuntimeError("bug in a handler")

    link = MavlinkLink(
        device="autopilot",
        url="udpin:127.0.0.1:0",
        endpoint=UdpIn("127.0.0.1", 0),
        system_id=1,
        component_id=191,
        clock=_NullClock(),  # type: ignore[arg-type]
        handler=boom,
    )
    link.feed_datagram(GOOD * 2, None)
    assert link.stats.handler_errors == 2


def test_garbage_over_the_socket_is_counted_and_the_link_stays_up() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            # when the peer sends random datagrams between its good packets
            rng = np.random.default_rng(0)
            for _ in range(50):
                peer.send_raw(bytes([0xFD]) + rng.bytes(int(rng.integers(0, 80))))
            await until(lambda: ap.link.stats.malformed >= 40, what="garbage counted")
            # then the driver still reads the autopilot
            n = ap.attitude_received
            await until(lambda: ap.attitude_received > n + 3, what="attitude still flowing")
            assert ap.status().connected

    run(body())


# =============================================================================================
# Serial port (a pty stands in for the Pixhawk's USB port)
# =============================================================================================
def test_serial_link_over_a_pty_reads_heartbeats_and_sends_setpoints() -> None:
    async def body() -> None:
        master, slave = os.openpty()
        path = os.ttyname(slave)
        os.set_blocking(master, False)
        px4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        parser = mavlink.MAVLink(None)
        parser.robust_parsing = True
        got: list[Any] = []
        loop = asyncio.get_running_loop()

        def readable() -> None:
            with contextlib.suppress(BlockingIOError, OSError):
                got.extend(
                    m for m in parser.parse_buffer(os.read(master, 4096)) or [] if m.get_type() != "BAD_DATA"
                )

        loop.add_reader(master, readable)
        clock = MonotonicClock()
        ap = MavlinkAutopilot("autopilot", make_settings(f"{path},921600"), clock)
        assert isinstance(ap.settings.endpoint, SerialPort)

        async def px4_side() -> None:
            for n in range(1000):
                hb = px4.heartbeat_encode(
                    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, DISARMED, POSCTL, 3
                )
                os.write(master, hb.pack(px4) + px4.attitude_encode(n, 0.0, 0.0, 0.2, 0, 0, 0).pack(px4))
                await asyncio.sleep(0.02)

        feeder = asyncio.create_task(px4_side())
        try:
            await ap.open()
            assert ap.status().connected and ap.status().mode == "POSCTL"
            await ap.send_setpoint(setpoint(clock, (0.1, 0.0, 0.0), 0.4))
            await until(
                lambda: any(m.get_type() == "SET_ATTITUDE_TARGET" for m in got), what="setpoint on the pty"
            )
            assert any(
                m.get_type() == "HEARTBEAT" and m.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER for m in got
            )
            a = ap.latest_attitude()
            assert a is not None and a.euler_rad[2] == pytest.approx(-0.2)
        finally:
            feeder.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await feeder
            await ap.close()
            loop.remove_reader(master)
            os.close(master)
            os.close(slave)

    run(body())


def test_missing_serial_device_is_an_init_error_naming_it() -> None:
    async def body() -> None:
        ap = MavlinkAutopilot("autopilot", make_settings("/dev/ttyACM_not_there,921600"), MonotonicClock())
        with pytest.raises(DriverInitError, match=r"/dev/ttyACM_not_there.*plugged in"):
            await ap.open()
        await ap.close()

    run(body())


def test_busy_udp_port_is_an_init_error_naming_the_url() -> None:
    async def body() -> None:
        first = MavlinkAutopilot("autopilot", make_settings("udpin:127.0.0.1:0"), MonotonicClock())
        await first.open()
        port = first.link.local_address[1]
        try:
            second = MavlinkAutopilot("autopilot", make_settings(f"udpin:127.0.0.1:{port}"), MonotonicClock())
            with pytest.raises(DriverInitError, match=rf"udpin:127.0.0.1:{port}.*bound to that port"):
                await second.open()
        finally:
            await first.close()

    run(body())


# =============================================================================================
# Signing
# =============================================================================================
KEY = bytes(range(32))


def test_signed_link_accepts_only_signed_packets_and_signs_its_own(tmp_path: Path) -> None:
    async def body() -> None:
        key_file = tmp_path / "mavlink.key"
        key_file.write_text(KEY.hex() + "\n")
        clock = MonotonicClock()
        ap = MavlinkAutopilot(
            "autopilot", make_settings("udpin:127.0.0.1:0", signing_key_file=str(key_file)), clock
        )
        # given a driver with a key and a PX4 that signs with the same key and speaks first
        peer = FakePx4(signing_key=KEY)
        await peer.start()
        open_task = asyncio.create_task(ap.open())
        try:
            await until(lambda: ap.link.is_open, what="the link bound")
            # before the first signed packet the driver sends nothing (no signing timestamp yet)
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            assert ap.link.stats.unsent_signing >= 1
            peer.peer = ap.link.local_address
            await open_task
            assert ap.status().connected
            await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
            await until(lambda: len(peer.of_type("SET_ATTITUDE_TARGET")) == 1, what="a signed setpoint")
            # then what the driver sends is signed (the peer's parser verified it) ...
            assert peer.mav.signing.goodsig_count >= 1
            # ... and an unsigned packet from the peer's system is rejected and counted
            plain = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
            peer.send_raw(plain.attitude_encode(1, 3.0, 0.0, 0.0, 0, 0, 0).pack(plain))
            await until(lambda: ap.link.stats.bad_signature >= 1, what="unsigned packet rejected")
            a = ap.latest_attitude()
            assert a is not None and a.euler_rad[0] != pytest.approx(3.0)
        finally:
            await ap.close()
            await peer.stop()

    run(body())


def test_signed_driver_ignores_an_unsigned_autopilot(tmp_path: Path) -> None:
    async def body() -> None:
        key_file = tmp_path / "mavlink.key"
        key_file.write_text(KEY.hex())
        ap = MavlinkAutopilot(
            "autopilot", make_settings("udpin:127.0.0.1:0", signing_key_file=str(key_file)), MonotonicClock()
        )
        peer = FakePx4()  # does not sign
        await peer.start()
        open_task = asyncio.create_task(ap.open())
        try:
            await until(lambda: ap.link.is_open, what="the link bound")
            peer.peer = ap.link.local_address
            await open_task
            # then nothing it sends is accepted, and the driver sends nothing back
            assert not ap.status().connected and ap.identity is None
            assert ap.link.stats.bad_signature > 3 and peer.received == []
        finally:
            await ap.close()
            await peer.stop()

    run(body())


def test_signing_on_udpout_is_a_config_error(tmp_path: Path) -> None:
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY.hex())
    with pytest.raises(ConfigError, match=r"devices.autopilot.signing_key_file: .*udpin or serial"):
        make_settings("udpout:127.0.0.1:14580", signing_key_file=str(key_file))


# =============================================================================================
# Settings
# =============================================================================================
def test_default_yaml_autopilot_block_matches_the_driver_defaults() -> None:
    block = yaml.safe_load(DEFAULT_CONFIG_PATH.read_text())["devices"]["autopilot"]
    assert block["driver"] == "sim", "the default stays the simulated autopilot"
    assert {k: v for k, v in block.items() if k != "driver"} == dict(DEFAULTS)
    s = parse_settings("autopilot", block, "devices.autopilot")
    assert s.endpoint == UdpIn("0.0.0.0", 14540) and (s.system_id, s.component_id) == (1, 191)
    assert s.signing_key is None


@pytest.mark.parametrize(
    ("url", "endpoint"),
    [
        ("udpin:0.0.0.0:14540", UdpIn("0.0.0.0", 14540)),
        ("udp:127.0.0.1:14550", UdpIn("127.0.0.1", 14550)),
        ("udpout:localhost:14580", UdpOut("localhost", 14580)),
        ("/dev/ttyACM0,921600", SerialPort("/dev/ttyACM0", 921600)),
        ("/dev/ttyUSB0", SerialPort("/dev/ttyUSB0", 921600)),
    ],
)
def test_connection_strings_parse(url: str, endpoint: object) -> None:
    assert make_settings(url).endpoint == endpoint


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("imu_rate_hz", -1.0, "[0, 1000]"),
        ("imu_rate_hz", 2000.0, "[0, 1000]"),
        ("imu_rate_hz", "fast", "[0, 1000]"),
        ("imu_max_age_s", 0.0, "(0, 1]"),
        ("imu_max_age_s", 5.0, "(0, 1]"),
        ("imu_max_age_s", math.nan, "(0, 1]"),
    ],
)
def test_imu_settings_out_of_bounds_are_refused_naming_the_key(key: str, value: Any, expected: str) -> None:
    # given a HIGHRES_IMU rate or age outside its bounds; then the error names the key and the range
    with pytest.raises(ConfigError) as err:
        make_settings("udpin:0.0.0.0:14540", **{key: value})
    (problem,) = err.value.problems
    assert problem.startswith(f"devices.autopilot.{key}: found ") and expected in problem


def test_imu_settings_default_to_250_hz_and_20_ms_and_0_turns_the_stream_off() -> None:
    s = make_settings("udpin:0.0.0.0:14540")
    assert (s.imu_rate_hz, s.imu_max_age_s) == (250.0, 0.02)
    assert make_settings("udpin:0.0.0.0:14540", imu_rate_hz=0).imu_rate_hz == 0.0


def test_every_settings_problem_is_reported_at_once_with_its_key_path(tmp_path: Path) -> None:
    bad_key = tmp_path / "short.key"
    bad_key.write_text("abcd")
    section = {
        "driver": "mavlink",
        "url": "tcp:1.2.3.4:5760",
        "system_id": 0,
        "component_id": "191",
        "heartbeat_timeout_s": -1,
        "command_timeout_s": float("nan"),
        "command_retries": 99,
        "mocap_message": "att_pos_mocap",
        "world_frame": "ned",
        "stop_action": "rtl",
        "signing_key_file": str(bad_key),
        "attitude_rate_hz": "fast",
        "baud": 57600,
    }
    with pytest.raises(ConfigError) as err:
        parse_settings("autopilot", section, "devices.autopilot")
    problems = err.value.problems
    for key in (
        "url",
        "system_id",
        "component_id",
        "heartbeat_timeout_s",
        "command_timeout_s",
        "command_retries",
        "mocap_message",
        "world_frame",
        "stop_action",
        "signing_key_file",
        "attitude_rate_hz",
        "baud",
    ):
        assert any(p.startswith(f"devices.autopilot.{key}: ") for p in problems), (key, problems)
    assert len(problems) == 12
    assert any("udpin:HOST:PORT" in p for p in problems)
    assert any("unknown key" in p for p in problems)


@pytest.mark.parametrize(
    ("url", "expected"),
    [
        ("udpin:0.0.0.0", "malformed"),
        ("udpin:0.0.0.0:99999", "0..65535"),
        ("udpout:127.0.0.1:0", "1..65535"),
        ("/dev/ttyACM0,fast", "not a number"),
        ("/dev/ttyACM0,1234", "baud rate"),
        ("", "expected udpin"),
    ],
)
def test_bad_urls_say_what_is_expected(url: str, expected: str) -> None:
    with pytest.raises(ConfigError, match=expected):
        make_settings(url)


def test_missing_signing_key_file_is_a_config_error(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match=r"devices.autopilot.signing_key_file: .*no file at"):
        make_settings("udpin:0.0.0.0:14540", signing_key_file=str(tmp_path / "nope.key"))


def test_config_load_with_mavlink_driver_builds_settings_through_wiring() -> None:
    from teleopd.config import load_raw
    from teleopd.wiring import device_settings

    def load_params(files: list[Path], overrides: list[str]) -> Any:
        return device_settings(load_raw(files, overrides))  # what wiring.build_params calls

    # given the defaults with the autopilot switched to mavlink and a URL from --set
    p = load_params([], ["devices.autopilot.driver=mavlink", "devices.autopilot.url=udpin:127.0.0.1:14541"])
    s = p["autopilot"]
    assert isinstance(s, MavlinkSettings) and s.endpoint == UdpIn("127.0.0.1", 14541)
    # and a bad value is reported with its source and key path
    with pytest.raises(
        ConfigError, match=r"--set devices.autopilot.system_id: devices.autopilot.system_id: found 300"
    ):
        load_params([], ["devices.autopilot.driver=mavlink", "devices.autopilot.system_id=300"])
    ap = create("autopilot", s, MonotonicClock(), None)
    assert isinstance(ap, MavlinkAutopilot) and ap.name == "autopilot"


# =============================================================================================
# Probe
# =============================================================================================
def test_probe_reports_identity_mode_version_and_offboard_loss_timeout() -> None:
    async def body() -> None:
        peer = FakePx4()
        peer.version = 0x010E03FF  # v1.14.3 release
        peer.params["COM_OF_LOSS_T"] = (0.5, mavlink.MAV_PARAM_TYPE_REAL32)
        await peer.start()
        try:
            info = await probe_autopilot_async(f"udpout:127.0.0.1:{peer.port}", 1.0)
        finally:
            await peer.stop()
        assert info["autopilot"] == "PX4" and info["vehicle_type"] == "QUADROTOR"
        assert (info["system_id"], info["component_id"], info["armed"], info["mode"]) == (
            1,
            1,
            False,
            "POSCTL",
        )
        assert info["firmware_version"] == "1.14.3" and info["offboard_loss_timeout_s"] == 0.5
        assert peer.of_type("SET_ATTITUDE_TARGET") == [], "the probe never sends a setpoint"
        assert peer.commands() == [], "the probe commands nothing"
        assert any(c.command == mavlink.MAV_CMD_REQUEST_MESSAGE for c in peer.of_type("COMMAND_LONG"))

    run(body())


def test_probe_unanswered_questions_are_none(monkeypatch: pytest.MonkeyPatch) -> None:
    import drivers.mavlink.requests as requests_module

    monkeypatch.setattr(requests_module, "PARAM_READ_TIMEOUT_S", 0.1)  # 3 unanswered tries: 0.3 s

    async def body() -> None:
        peer = FakePx4()
        await peer.start()
        try:
            info = await probe_autopilot_async(f"udpout:127.0.0.1:{peer.port}", 0.3)
        finally:
            await peer.stop()
        assert info["firmware_version"] is None and info["offboard_loss_timeout_s"] is None

    run(body())


def test_probe_with_nobody_answering_names_the_url() -> None:
    with pytest.raises(DriverTimeoutError, match=r"udpin:127.0.0.1:0 within 0.2 s"):
        run(probe_autopilot_async("udpin:127.0.0.1:0", 0.2))


def test_firmware_version_text() -> None:
    assert firmware_version_text(0x010E03FF) == "1.14.3"
    assert firmware_version_text(0x010F0000) == "1.15.0-dev"


def test_doctor_with_nobody_answering_fails_naming_the_url() -> None:
    from drivers.mavlink.factory import doctor_checks

    checks = doctor_checks("autopilot", make_settings("udpin:127.0.0.1:0", heartbeat_timeout_s=0.2), None)
    assert [c[0] for c in checks] == ["autopilot", "autopilot signing"]
    name, level, detail, fix = checks[0]
    assert (name, level) == ("autopilot", "fail") and "udpin:127.0.0.1:0" in detail and "14540" in fix


def test_doctor_with_a_missing_serial_port_fails_with_the_init_error() -> None:
    from drivers.mavlink.factory import doctor_checks

    checks = doctor_checks("autopilot", make_settings("/dev/ttyACM_not_there"), None)
    assert [(c[0], c[1]) for c in checks] == [("autopilot", "fail")] and "plugged in" in checks[0][2]


# =============================================================================================
# The autopilot's address is locked (issue 13 item 4)
# =============================================================================================
class Spoofer(asyncio.DatagramProtocol):
    """A second UDP socket on 127.0.0.1 that sends packets with the autopilot's ids (1, 1) to the
    driver: what anyone on the network can do without signing. Counts the setpoints it receives."""

    def __init__(self, system_id: int = 1, component_id: int = 1) -> None:
        self.mav = mavlink.MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        self.transport: asyncio.DatagramTransport | None = None
        self.setpoints_received = 0

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        self.transport, _ = await loop.create_datagram_endpoint(lambda: self, local_addr=("127.0.0.1", 0))

    @property
    def address(self) -> tuple[str, int]:
        assert self.transport is not None
        host, port = self.transport.get_extra_info("sockname")[:2]
        return (str(host), int(port))

    def datagram_received(self, data: bytes, addr: Any) -> None:
        for msg in self.mav.parse_buffer(data) or []:
            if msg.get_type() == "SET_ATTITUDE_TARGET":
                self.setpoints_received += 1

    def send_to(self, to: Any, msg: Any) -> None:
        assert self.transport is not None
        self.transport.sendto(msg.pack(self.mav), to)

    def heartbeat_and_attitude(self, to: Any, roll_rad: float = 1.0) -> None:
        """An armed-in-OFFBOARD PX4 heartbeat, a rolled ATTITUDE and an in-air EXTENDED_SYS_STATE."""
        self.send_to(
            to,
            self.mav.heartbeat_encode(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_PX4,
                ARMED,
                OFFBOARD,
                mavlink.MAV_STATE_ACTIVE,
            ),
        )
        self.send_to(to, self.mav.attitude_encode(0, roll_rad, 0.0, 0.0, 0.0, 0.0, 0.0))
        self.send_to(to, self.mav.extended_sys_state_encode(0, mavlink.MAV_LANDED_STATE_IN_AIR))

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


def test_spoofed_heartbeats_and_attitude_from_another_port_change_nothing() -> None:
    async def body() -> None:
        # given the driver on udpin and the PX4 emulator sending to it (PX4 SITL's onboard link), on
        # the ground, disarmed, level
        clock = MonotonicClock()
        # (the emulator heartbeats at 1 Hz, as PX4 does: the default 2 s heartbeat timeout)
        ap = MavlinkAutopilot("autopilot", make_settings("udpin:127.0.0.1:0", heartbeat_timeout_s=2.0), clock)
        events: list[tuple[str, str, bool]] = []
        ap.event_sink = lambda event, detail, ok: events.append((event, detail, ok))
        open_task = asyncio.create_task(ap.open())
        await until(lambda: ap.link.is_open, what="the link bound")
        emu = Px4Emulator(clock, None, target=ap.link.local_address)
        await emu.start()
        spoofer = Spoofer()
        await spoofer.start()
        try:
            await open_task
            await until(lambda: ap.latest_attitude() is not None, what="the emulator's attitude")
            assert ap.identity is not None and ap.link.peer == emu.address
            # when, while the emulator streams, a second socket sends HEARTBEAT (armed, OFFBOARD),
            # ATTITUDE (roll 1 rad) and EXTENDED_SYS_STATE (in air) with the autopilot's ids every
            # control tick, and the control loop sends N setpoints at 250 Hz
            n = 250
            before = emu.setpoints_received
            t0 = clock.now()
            rolls: list[float] = []
            with structlog.testing.capture_logs() as logs:
                t = t0
                for _ in range(n):
                    spoofer.heartbeat_and_attitude(ap.link.local_address)
                    await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.0))
                    a = ap.latest_attitude()
                    assert a is not None
                    rolls.append(float(a.euler_rad[0]))
                    t += 0.004
                    await clock.sleep_until(t)
                await until(
                    lambda: emu.setpoints_received - before >= n, what="every setpoint at the emulator"
                )
                health = ap.health()
                status = ap.status()
            elapsed_s = clock.now() - t0
            # then every setpoint reached the real emulator (one per tick: the control rate) and none
            # the spoofer; the stream still goes to the emulator's address
            assert emu.setpoints_received - before == n and spoofer.setpoints_received == 0
            assert ap.link.peer == emu.address
            # the attitude was the emulator's (level) at every tick, never the spoofer's 1 rad roll;
            # status, mode and landed state are the emulator's
            assert max(abs(r) for r in rolls) < 0.05
            assert not status.armed and status.mode == "POSCTL"
            assert status.landed_state is LandedState.ON_GROUND
            # the spoofed packets were counted ...
            assert ap.spoofed_packets >= 3 * n - 3
            assert ap.statistics()["spoofed_packets"] == ap.spoofed_packets
            # ... logged with the address, ids, message and count, at most once per log interval ...
            lines = [e for e in logs if e["event"] == "mavlink_spoofed_source"]
            assert 1 <= len(lines) <= 1 + elapsed_s / PROBLEM_LOG_INTERVAL_S
            first = lines[0]
            assert first["address"] == f"127.0.0.1:{spoofer.address[1]}"
            assert first["autopilot_address"] == f"{emu.address[0]}:{emu.address[1]}"
            assert (first["system_id"], first["component_id"]) == (1, 1)
            assert first["message"] in ("HEARTBEAT", "ATTITUDE", "EXTENDED_SYS_STATE")
            assert first["count"] >= 1
            # ... with an /events entry for each log line, and the health says so
            assert [e[0] for e in events] == ["mavlink_spoofed_source"] * len(lines)
            assert health.state is HealthState.DEGRADED and health.error is not None
            assert "signing_key_file" in health.error and str(spoofer.address[1]) in health.error
        finally:
            spoofer.close()
            await ap.close()
            await emu.stop()

    run(body())


async def _udpin_with(peers: list[FakePx4]) -> MavlinkAutopilot:
    """A udpin driver, open, the first peer locked as the autopilot (the others start later)."""
    ap = MavlinkAutopilot("autopilot", make_settings("udpin:127.0.0.1:0"), MonotonicClock())
    for p in peers:
        await p.start()
    open_task = asyncio.create_task(ap.open())
    await until(lambda: ap.link.is_open, what="the link bound")
    peers[0].peer = ap.link.local_address
    await open_task
    assert ap.status().connected
    return ap


def test_the_lock_moves_only_after_the_locked_autopilot_was_silent_for_the_heartbeat_timeout() -> None:
    async def body() -> None:
        # given PX4 at one port, locked, and a second sender with the same ids (PX4 rebooted onto a
        # new port, or a spoofer) at another, streaming a different attitude
        first, second = FakePx4(), FakePx4()
        second.attitude_ned = (0.3, 0.0, 0.0)
        ap = await _udpin_with([first, second])
        clock = MonotonicClock()
        try:
            with structlog.testing.capture_logs() as logs:
                second.peer = ap.link.local_address
                await until(lambda: ap.spoofed_packets > 20, what="the second sender's packets dropped")
                # while the locked source is alive: the lock holds, setpoints go to the first only
                await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
                await until(lambda: len(first.of_type("SET_ATTITUDE_TARGET")) == 1, what="setpoint at first")
                a = ap.latest_attitude()
                assert a is not None and a.euler_rad[0] == pytest.approx(0.05)
                assert ap.address_changes == 0 and second.of_type("SET_ATTITUDE_TARGET") == []
                # when the first goes silent past the heartbeat timeout (0.3 s)
                first.silent = True
                await until(lambda: ap.address_changes == 1, what="the lock moved")
                # then the link was lost first, and the second's heartbeat moved the lock: the stream
                # and the attitude are now the second's
                events = [e["event"] for e in logs]
                assert events.index("autopilot_link_lost") < events.index("autopilot_address_moved")
                moved = next(e for e in logs if e["event"] == "autopilot_address_moved")
                assert moved["silent_s"] >= 0.3 and moved["new_address"].endswith(f":{second.port}")
                await until(lambda: ap.status().connected, what="connected again")
                await until(
                    lambda: (a := ap.latest_attitude()) is not None and a.euler_rad[0] == pytest.approx(0.3),
                    what="the second's attitude",
                )
                await ap.send_setpoint(setpoint(clock, (0.0, 0.0, 0.0), 0.5))
                await until(
                    lambda: len(second.of_type("SET_ATTITUDE_TARGET")) == 1, what="setpoint at second"
                )
                # and when the first comes back while the second is alive, the lock does not flip back
                spoofed = ap.spoofed_packets
                first.silent = False
                await until(lambda: ap.spoofed_packets > spoofed + 20, what="the first's packets dropped now")
                assert ap.address_changes == 1 and ap.link.peer[1] == second.port
        finally:
            await ap.close()
            await first.stop()
            await second.stop()

    run(body())


def test_packets_from_the_locked_address_with_other_ids_are_foreign_not_spoofed() -> None:
    async def body() -> None:
        async with connected() as (peer, ap, _):
            await until(lambda: ap.latest_attitude() is not None, what="an attitude")
            # when the autopilot's own address sends a ground station's heartbeat and attitude (a router
            # forwarding them): not the autopilot's, so foreign, and never a spoof
            gcs = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
            peer.send_raw(
                gcs.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(gcs)
            )
            foreign = ap.foreign_packets
            peer.send_raw(gcs.attitude_encode(0, 2.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(gcs))
            await until(lambda: ap.foreign_packets > foreign, what="the GCS attitude counted")
            a = ap.latest_attitude()
            assert a is not None and a.euler_rad[0] == pytest.approx(0.05)
            assert ap.spoofed_packets == 0 and ap.health().state is HealthState.OK

    run(body())


def test_doctor_warns_when_a_udp_link_runs_without_signing(tmp_path: Path) -> None:
    from drivers.mavlink.factory import doctor_checks
    from drivers.mavlink.probe import signing_check

    # given an unsigned udpin link with nobody answering: the link fails, and signing is warned about
    checks = doctor_checks("autopilot", make_settings("udpin:127.0.0.1:0", heartbeat_timeout_s=0.2), None)
    warn = [c for c in checks if c[0] == "autopilot signing"]
    assert len(warn) == 1
    _, level, detail, fix = warn[0]
    assert level == "warn" and "udpin:127.0.0.1:0" in detail and "without MAVLink 2 signing" in detail
    assert "devices.autopilot.signing_key_file" in fix and "SETUP_SIGNING" in fix and "MAV_SIGN_CFG" in fix
    # an unsigned udpout link is warned about too
    out = signing_check("autopilot", make_settings("udpout:127.0.0.1:14580"))
    assert out is not None and out[1] == "warn"
    # a signed link is ok; an unsigned serial link (a wire) gets no line
    key_file = tmp_path / "mavlink.key"
    key_file.write_text(KEY.hex())
    signed = signing_check("autopilot", make_settings("udpin:127.0.0.1:0", signing_key_file=str(key_file)))
    assert signed is not None and signed[1] == "ok"
    assert signing_check("autopilot", make_settings("/dev/ttyACM0")) is None


def test_doctor_warns_when_highres_imu_does_not_stream_and_skips_the_check_when_it_is_not_used() -> None:
    import struct

    from drivers.mavlink.factory import doctor_checks

    async def body() -> None:
        # given a PX4 that answers everything but streams no HIGHRES_IMU (a link not in Onboard mode)
        peer = FakePx4()
        peer.version = 0x010E03FF
        peer.params["COM_OF_LOSS_T"] = (1.0, mavlink.MAV_PARAM_TYPE_REAL32)
        peer.params["COM_OBL_RC_ACT"] = (struct.unpack("<f", struct.pack("<i", 0))[0], 6)
        await peer.start()
        try:
            url = f"udpout:127.0.0.1:{peer.port}"
            # when the doctor runs with the default imu_rate_hz, and with 0 (not used)
            used = await asyncio.to_thread(doctor_checks, "autopilot", make_settings(url), None)
            unused = await asyncio.to_thread(
                doctor_checks, "autopilot", make_settings(url, imu_rate_hz=0.0), None
            )
        finally:
            await peer.stop()
        # then the first warns, naming the fallback and the two fixes; the second has no IMU line
        (imu,) = [c for c in used if c[0] == "autopilot HIGHRES_IMU"]
        assert imu[1] == "warn" and "mocap-only velocity" in imu[2]
        assert "MAV_x_MODE" in imu[3] and "devices.autopilot.imu_rate_hz: 0" in imu[3]
        assert not [c for c in unused if c[0] == "autopilot HIGHRES_IMU"]
        # and the doctor asked for no stream rate (read only)
        assert not [
            c for c in peer.of_type("COMMAND_LONG") if c.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        ]

    run(body())


def test_a_spoofed_command_ack_or_timesync_request_is_dropped() -> None:
    async def body() -> None:
        # given PX4 locked on udpin that never answers the arm command, and a spoofer with its ids
        peer = FakePx4()
        peer.ack_script[mavlink.MAV_CMD_COMPONENT_ARM_DISARM] = [None, None, None]
        ap = await _udpin_with([peer])
        spoofer = Spoofer()
        await spoofer.start()
        to = ap.link.local_address
        try:
            answered = ap.timesync_answered
            # when the spoofer answers the command's first try ACCEPTED and asks for a TIMESYNC
            task = asyncio.create_task(ap.command("arm"))
            await until(lambda: len(peer.commands()) == 1, what="the first try of the command")
            spoofer.send_to(
                to,
                spoofer.mav.command_ack_encode(
                    mavlink.MAV_CMD_COMPONENT_ARM_DISARM, mavlink.MAV_RESULT_ACCEPTED, 0, 0, 1, 191
                ),
            )
            spoofer.send_to(to, spoofer.mav.timesync_encode(0, 123_456))
            result = await task
            # then the spoofed ACK was not PX4's: the command was retried and timed out; the TIMESYNC
            # request was not answered
            assert result.outcome is CommandOutcome.TIMEOUT and len(peer.commands()) == 3
            assert ap.spoofed_packets == 2 and ap.timesync_answered == answered
            assert peer.of_type("TIMESYNC") == []
        finally:
            spoofer.close()
            await ap.close()
            await peer.stop()

    run(body())


class _ManualClock:
    """A clock the test moves by hand; its sleeps never end (the driver's supervisor stays asleep, so
    only the packets the test feeds decide the link's state)."""

    def __init__(self) -> None:
        self.t = 100.0

    def now(self) -> float:
        return self.t

    async def sleep_until(self, t_s: float, priority: int = 0) -> None:
        await asyncio.Event().wait()


def _fed_driver() -> tuple[MavlinkAutopilot, _ManualClock, Callable[[Any, tuple[str, int]], None]]:
    clock = _ManualClock()
    ap = MavlinkAutopilot("autopilot", make_settings("udpin:127.0.0.1:0"), clock)  # type: ignore[arg-type]
    px4 = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)

    def feed(msg: Any, source: tuple[str, int]) -> None:
        ap.link.feed_datagram(msg.pack(px4), source)

    return ap, clock, feed


def _px4_heartbeat(custom_mode: int = POSCTL) -> Any:
    return mavlink.MAVLink_heartbeat_message(
        mavlink.MAV_TYPE_QUADROTOR,
        mavlink.MAV_AUTOPILOT_PX4,
        DISARMED,
        custom_mode,
        mavlink.MAV_STATE_STANDBY,
        3,
    )


def _attitude(roll_rad: float) -> Any:
    return mavlink.MAVLink_attitude_message(0, roll_rad, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_the_lock_release_rule_step_by_step_on_the_drivers_clock() -> None:
    async def body() -> None:
        # given a driver (heartbeat timeout 0.3 s) whose supervisor never runs, and PX4 at A
        ap, clock, feed = _fed_driver()
        a, b = ("127.0.0.1", 5001), ("127.0.0.1", 5002)
        await ap.open()
        try:
            with structlog.testing.capture_logs() as logs:
                feed(_px4_heartbeat(), a)
                assert ap.identity is not None and ap.link.peer == a
                # a heartbeat with PX4's ids from B while A is alive: dropped
                clock.t += 0.2
                feed(_px4_heartbeat(LOITER), b)
                assert ap.spoofed_packets == 1 and ap.status().mode == "POSCTL"
                # A's heartbeat is 0.4 s old (past the timeout) but A still streams ATTITUDE: B still
                # cannot take the lock
                clock.t += 0.1
                feed(_attitude(0.1), a)
                clock.t += 0.1
                feed(_px4_heartbeat(LOITER), b)
                assert ap.spoofed_packets == 2 and ap.address_changes == 0 and ap.link.peer == a
                # A silent for over the timeout (heartbeat and everything else): B's heartbeat moves the
                # lock; the loss is logged before the move
                clock.t += 0.35
                feed(_px4_heartbeat(LOITER), b)
                assert ap.address_changes == 1 and ap.link.peer == b and ap.status().mode == "LOITER"
                feed(_attitude(0.2), b)
                reading = ap.latest_attitude()
                assert reading is not None and reading.euler_rad[0] == pytest.approx(0.2)
                # A coming back while B is alive is now the one dropped
                clock.t += 0.05
                feed(_px4_heartbeat(), a)
                feed(_attitude(0.1), a)
                assert ap.spoofed_packets == 4 and ap.link.peer == b and ap.status().mode == "LOITER"
            events = [e["event"] for e in logs]
            assert events.index("autopilot_link_lost") < events.index("autopilot_address_moved")
            assert ap.link_losses == 1
            moved = next(e for e in logs if e["event"] == "autopilot_address_moved")
            assert (moved["old_address"], moved["new_address"]) == ("127.0.0.1:5001", "127.0.0.1:5002")
        finally:
            await ap.close()

    run(body())


def test_a_link_loss_the_supervisor_did_not_see_is_still_logged_and_counted() -> None:
    async def body() -> None:
        # given PX4 heard, then silent for longer than the heartbeat timeout with the supervisor asleep
        ap, clock, feed = _fed_driver()
        await ap.open()
        try:
            feed(_px4_heartbeat(), ("127.0.0.1", 5001))
            clock.t += 1.0
            with structlog.testing.capture_logs() as logs:
                # when its next heartbeat arrives
                feed(_px4_heartbeat(), ("127.0.0.1", 5001))
            # then the loss is logged and counted, then the restoration
            assert [e["event"] for e in logs if e["event"].startswith("autopilot_link")] == [
                "autopilot_link_lost",
                "autopilot_link_restored",
            ]
            assert ap.link_losses == 1
        finally:
            await ap.close()

    run(body())
