"""The MAVLink driver's handlers of the autopilot's telemetry: each message converted to teleopd's frames
and stamped with its arrival on the daemon clock (fact sheet sections 2, 5, 7).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import structlog
from pymavlink.dialects.v20 import common as mavlink

from drivers.mavlink.commands import _NAN
from drivers.mavlink.frames import (
    body_frd_to_flu,
    euler_px4_to_world,
    quaternion_px4_to_world,
    vector_px4_to_world,
)
from drivers.mavlink.readings import (
    BatteryReading,
    LocalPositionReading,
    QuaternionReading,
    _enum_name,
    _finite,
    decode_param_value,
)
from teleopd.messages import (
    AttitudeReading,
    LandedState,
)

_CA_PER_A = 100.0
"""BATTERY_STATUS current is in centiamperes (common.xml)."""

_LANDED_STATES = {
    mavlink.MAV_LANDED_STATE_ON_GROUND: LandedState.ON_GROUND,
    mavlink.MAV_LANDED_STATE_IN_AIR: LandedState.IN_AIR,
    mavlink.MAV_LANDED_STATE_TAKEOFF: LandedState.TAKEOFF,
    mavlink.MAV_LANDED_STATE_LANDING: LandedState.LANDING,
}
"""EXTENDED_SYS_STATE ``landed_state`` (MAV_LANDED_STATE, common.xml) -> teleopd's; anything else
(0 UNDEFINED, unknown values) is UNKNOWN."""

_MV_PER_V = 1000.0

_PERCENT = 100

_UINT16_MAX = 0xFFFF
"""BATTERY_STATUS cell voltage meaning "no such cell" (common.xml)."""

_STANDARD_GRAVITY_M_S2 = 9.80665
"""g0 [m/s^2] (ISO 80000-3): the unit of accelerometer ranges."""

ACCEL_LIMIT_M_S2 = 16.0 * _STANDARD_GRAVITY_M_S2
"""Largest specific force a HIGHRES_IMU may report on any axis [m/s^2]: 16 g, the accelerometer full scale
PX4's IMU drivers configure on Pixhawk-class boards (the InvenSense drivers' ACCEL_FS_SEL_16G,
``src/drivers/imu/invensense/``; the range is per axis). A larger value cannot be a measurement: a
corrupt or foreign packet."""

_ACCEL_UPDATED = (
    mavlink.HIGHRES_IMU_UPDATED_XACC | mavlink.HIGHRES_IMU_UPDATED_YACC | mavlink.HIGHRES_IMU_UPDATED_ZACC
)
"""HIGHRES_IMU ``fields_updated`` bits 0-2 (common.xml HIGHRES_IMU_UPDATED_FLAGS): xacc, yacc, zacc are
new. PX4 sets them (and the gyro's) in every message (``streams/HIGHRES_IMU.hpp``)."""

_log = structlog.get_logger("teleopd.mavlink")


class TelemetryIntake:
    """The autopilot's messages into the driver's latest-value readings: ATTITUDE, ATTITUDE_TARGET,
    HIGHRES_IMU, EXTENDED_SYS_STATE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, BATTERY_STATUS, STATUSTEXT,
    COMMAND_ACK, TIMESYNC, PARAM_VALUE (module docstring of :mod:`drivers.mavlink.autopilot`, *In*).

    A part of :class:`~drivers.mavlink.autopilot.MavlinkAutopilot` (its base class): it uses the
    driver's state set up in ``MavlinkAutopilot.__init__``; not usable alone.
    """

    def _on_attitude(self, msg: Any, t: float) -> None:
        e = (msg.roll, msg.pitch, msg.yaw)
        w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not _finite(*e, *w):
            self.telemetry_invalid += 1
            return
        self._attitude = AttitudeReading(
            t,
            np.array(euler_px4_to_world(e, self._frame)),
            np.array(body_frd_to_flu(w)),
            self._thrust_at(t),
            self._specific_force_at(t),
        )
        self.attitude_received += 1

    def _thrust_at(self, t: float) -> float:
        """The newest ATTITUDE_TARGET thrust if it arrived within ``thrust_max_age_s`` before ``t``."""
        thrust = self._thrust
        if thrust is None or t - thrust[0] > self.settings.thrust_max_age_s:
            return _NAN
        return thrust[1]

    def _on_attitude_target(self, msg: Any, t: float) -> None:
        """ATTITUDE_TARGET (83): keep its ``thrust`` (PX4: the norm of the attitude setpoint's
        ``thrust_body``, in [0, 1]) and give the current attitude reading the new thrust. A non-finite
        thrust is counted and ignored."""
        thrust = float(msg.thrust)
        if not math.isfinite(thrust):
            self.telemetry_invalid += 1
            return
        self._thrust = (t, thrust)
        att = self._attitude
        if att is not None:
            self._attitude = AttitudeReading(
                att.stamp_s, att.euler_rad, att.body_rate_rad_s, thrust, att.specific_force_m_s2
            )

    def _specific_force_at(self, t: float) -> tuple[float, float, float] | None:
        """The newest HIGHRES_IMU specific force if it arrived within ``imu_max_age_s`` before ``t``."""
        imu = self._imu
        if imu is None or t - imu[0] > self.settings.imu_max_age_s:
            return None
        return imu[1]

    def _on_highres_imu(self, msg: Any, t: float) -> None:
        """HIGHRES_IMU (105): keep its accelerometer reading ``xacc, yacc, zacc`` (the specific force,
        m/s^2, body FRD; PX4: the selected IMU's, minus EKF2's bias estimate) in body FLU and give the
        current attitude reading the new one (as ATTITUDE_TARGET's thrust). Ignored when ``imu_rate_hz``
        is 0 (not used), and when ``fields_updated`` is set but lacks the accel bits (no new accel in
        this message; 0, as a sender that does not fill it sends, is taken as new). A non-finite value
        or one beyond :data:`ACCEL_LIMIT_M_S2` on an axis is counted (``imu_rejected``,
        ``telemetry_invalid``), logged at most once per PROBLEM_LOG_INTERVAL_S, and not used."""
        if self.settings.imu_rate_hz <= 0.0:
            return
        updated = int(msg.fields_updated)
        if updated and updated & _ACCEL_UPDATED != _ACCEL_UPDATED:
            return
        a = (float(msg.xacc), float(msg.yacc), float(msg.zacc))
        if not _finite(*a) or max(abs(a[0]), abs(a[1]), abs(a[2])) > ACCEL_LIMIT_M_S2:
            self.telemetry_invalid += 1
            self.imu_rejected += 1
            self._problem(
                "autopilot_imu_rejected",
                reason=f"specific force not finite or beyond {ACCEL_LIMIT_M_S2:.0f} m/s^2 (16 g) on an axis",
                xyz_frd_m_s2=a,
                count=self.imu_rejected,
            )
            return
        force = body_frd_to_flu(a)
        self._imu = (t, force)
        self.imu_received += 1
        att = self._attitude
        if att is not None:
            self._attitude = AttitudeReading(
                att.stamp_s, att.euler_rad, att.body_rate_rad_s, att.thrust_normalized, force
            )

    def _on_extended_sys_state(self, msg: Any, t: float) -> None:
        """EXTENDED_SYS_STATE (245): the landed state (:data:`_LANDED_STATES`)."""
        self._landed = (t, _LANDED_STATES.get(int(msg.landed_state), LandedState.UNKNOWN))

    def _on_attitude_quaternion(self, msg: Any, t: float) -> None:
        q = (msg.q1, msg.q2, msg.q3, msg.q4)
        w = (msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        if not _finite(*q, *w):
            self.telemetry_invalid += 1
            return
        self._quaternion = QuaternionReading(
            t, np.array(quaternion_px4_to_world(q, self._frame)), np.array(body_frd_to_flu(w))
        )

    def _on_local_position(self, msg: Any, t: float) -> None:
        p = (msg.x, msg.y, msg.z)
        v = (msg.vx, msg.vy, msg.vz)
        if not _finite(*p, *v):
            self.telemetry_invalid += 1
            return
        self._local_position = LocalPositionReading(
            t, np.array(vector_px4_to_world(p, self._frame)), np.array(vector_px4_to_world(v, self._frame))
        )

    def _on_battery(self, msg: Any, t: float) -> None:
        # MAVLink common.xml BATTERY_STATUS: cell voltages in mV, UINT16_MAX = not present; current in
        # cA, -1 = unknown; remaining in %, -1 = unknown.
        cells_mv = [v for v in msg.voltages if v != _UINT16_MAX]
        voltage_v = sum(cells_mv) / _MV_PER_V if cells_mv else _NAN
        current_a = msg.current_battery / _CA_PER_A if msg.current_battery >= 0 else _NAN
        remaining = msg.battery_remaining / _PERCENT if 0 <= msg.battery_remaining <= _PERCENT else _NAN
        self._battery = BatteryReading(t, voltage_v, current_a, remaining)

    def _on_statustext(self, msg: Any, t: float) -> None:
        text = str(msg.text).strip()
        severity = int(msg.severity)
        self.statustexts_received += 1
        self._statustexts.append((t, severity, text))
        self._statustext_event.set()
        held = self._statustext_budget.allow()
        if held is None:
            return
        level = (
            "error"
            if severity <= mavlink.MAV_SEVERITY_ERROR
            else "warning"
            if severity == mavlink.MAV_SEVERITY_WARNING
            else "debug"
            if severity >= mavlink.MAV_SEVERITY_DEBUG
            else "info"
        )
        getattr(_log, level)(
            "autopilot_statustext",
            device=self.name,
            severity=_enum_name("MAV_SEVERITY", severity, "MAV_SEVERITY_"),
            text=text,
            held=held,
        )

    def _on_command_ack(self, msg: Any, t: float) -> None:
        own = (self.settings.system_id, self.settings.component_id)
        if msg.target_system not in (0, own[0]) or msg.target_component not in (0, own[1]):
            self.foreign_packets += 1  # an ACK for someone else on a shared link
            return
        queues = self._ack_waiters.get(int(msg.command))
        if not queues:
            _log.debug("autopilot_unexpected_ack", device=self.name, command=msg.command, result=msg.result)
            return
        for q in queues:
            q.put_nowait(msg)

    def _on_timesync(self, msg: Any, t: float) -> None:
        """Answer the autopilot's TIMESYNC request (``tc1`` 0): ``tc1`` = now in ns on the clock the mocap
        poses' ``time_usec`` is on (the host's CLOCK_MONOTONIC on the real clock), ``ts1`` echoed (fact
        sheet section 7 [TS]). From these round trips PX4 estimates the offset between the clocks; once
        that has converged it maps the poses' capture stamps onto its own clock instead of stamping them
        on arrival. An answer (``tc1`` not 0) is to someone else's request (teleopd sends none) and is
        ignored."""
        try:
            tc1, ts1 = int(msg.tc1), int(msg.ts1)
        except (TypeError, ValueError, OverflowError):
            self.telemetry_invalid += 1
            return
        if tc1 != 0:
            return
        now_ns = int((self._clock.now() + self._stamp_offset_s) * 1e9)
        if now_ns <= 0 or not -(2**63) <= ts1 < 2**63:
            self.telemetry_invalid += 1
            return
        if self.link.send(self._mav.timesync_encode(now_ns, ts1)):
            self.timesync_answered += 1

    def _on_param_value(self, msg: Any, t: float) -> None:
        name = str(msg.param_id)
        waiters = self._param_waiters.pop(name, None)
        if not waiters:
            return
        value = decode_param_value(float(msg.param_value), int(msg.param_type))
        for f in waiters:
            if not f.done():
                f.set_result(value)
