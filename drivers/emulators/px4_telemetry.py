"""The PX4 emulator's outgoing telemetry: each message it streams or answers with, encoded from the
vehicle's state and the commander's (wire frames and units as :mod:`drivers.emulators.px4` documents).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import common as mav

from drivers.emulators.px4_commander import (
    StatusText,
)
from drivers.emulators.px4_protocol import (
    LAND,
    OFFBOARD,
    TAKEOFF,
    TERMINATION,
    Vec3,
    body_flu_frd,
    euler_world_wire,
    heartbeat_base_mode,
    heartbeat_system_status,
    quaternion_from_euler,
    quaternion_world_wire,
    vector_world_wire,
)
from drivers.sim.faults import imu_offset_m_s2

if TYPE_CHECKING:
    pass


SYS_STATUS_SENSORS = (
    mav.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mav.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mav.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mav.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mav.MAV_SYS_STATUS_SENSOR_VISION_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mav.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mav.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mav.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mav.MAV_SYS_STATUS_AHRS
)
"""SYS_STATUS ``onboard_control_sensors_present`` / ``enabled`` / ``health`` of a mocap-fed PX4 (common.xml
MAV_SYS_STATUS_SENSOR): the IMU (gyro, accel), magnetometer and barometer, the external vision position
(the mocap pose: MAVSDK's ``is_local_position_ok`` reads this bit, ``telemetry_impl.cpp``
``process_sys_status``), PX4's controllers and the AHRS; all healthy. MAV_SYS_STATUS_PREARM_CHECK is
added to ``present``/``enabled`` always and to ``health`` while arming would pass (MAVSDK's
``is_armable``)."""
SYS_STATUS_LOAD_DECIPERCENT = 250
"""SYS_STATUS ``load``: main-loop use in 0.1 % (common.xml); a fixed 25 % (the emulator has no CPU model)."""
HOME_ORIGIN_DEG_E7_MM = (473_977_420, 85_455_940, 488_000)
"""HOME_POSITION latitude, longitude [deg x 1e7] and altitude [mm] of the local origin: PX4 SITL's default
home (PX4_HOME_LAT 47.397742, PX4_HOME_LON 8.545594, PX4_HOME_ALT 488 m). A mocap-only PX4 has a global
position only once its EKF origin is set (PX4's HOME_POSITION stream sends only a home with a valid
horizontal global position, ``streams/HOME_POSITION.hpp``); the emulator models a PX4 whose origin is set."""
HIGHRES_IMU_FIELDS = (
    mav.HIGHRES_IMU_UPDATED_XACC
    | mav.HIGHRES_IMU_UPDATED_YACC
    | mav.HIGHRES_IMU_UPDATED_ZACC
    | mav.HIGHRES_IMU_UPDATED_XGYRO
    | mav.HIGHRES_IMU_UPDATED_YGYRO
    | mav.HIGHRES_IMU_UPDATED_ZGYRO
)
"""HIGHRES_IMU ``fields_updated``: accel and gyro x, y, z (bits 0-5, common.xml HIGHRES_IMU_UPDATED_FLAGS)."""
_FIRMWARE_RELEASE_TYPE = 255
CAPABILITIES = (
    mav.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mav.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mav.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mav.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mav.MAV_PROTOCOL_CAPABILITY_MAVLINK2
)
"""AUTOPILOT_VERSION ``capabilities`` [FS6][CAP]."""
_UID_BASE = 0x5058_3445_4D55_0000
"""AUTOPILOT_VERSION ``uid``: "PX4EMU" then the system id (a fixed, recognisable board id)."""
STATUSTEXT_MAX_CHARS = 50
"""STATUSTEXT ``text`` length [FS]."""


class Px4Telemetry:
    """The messages :class:`~drivers.emulators.px4.Px4Emulator` sends: HEARTBEAT, the attitude, position and
    status streams, HOME_POSITION, AUTOPILOT_VERSION, STATUSTEXT, built from the vehicle and the commander.

    A part of ``Px4Emulator`` (its base class): it reads the emulator's state set up in
    ``Px4Emulator.__init__``; not usable alone.
    """

    # ---- sending -----------------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        if self.link_lost:
            self.counters["messages_dropped_link_loss"] += 1
            return
        peer, transport = self._peer, self._transport
        if peer is None or transport is None:
            self.counters["messages_dropped_no_peer"] += 1
            return
        buf = msg.pack(self._tx)
        self._tx.seq = (self._tx.seq + 1) % 256
        transport.sendto(buf, peer)
        self.counters["messages_sent"] += 1

    def _statustext(self, text: StatusText) -> None:
        self.statustexts.append(text)
        encoded = text.text.encode("ascii", errors="replace")[:STATUSTEXT_MAX_CHARS]
        self._send(self._tx.statustext_encode(text.severity, encoded))

    def _boot_ms(self, now: float) -> int:
        return int(max(0.0, now - self._boot_s) * 1000.0) & 0xFFFFFFFF

    def _heartbeat(self, now: float) -> Any:
        c = self._commander
        attitude_controlled = self._setpoint is not None and self._setpoint.kind == "attitude"
        return self._tx.heartbeat_encode(
            mav.MAV_TYPE_QUADROTOR,
            mav.MAV_AUTOPILOT_PX4,
            heartbeat_base_mode(c.mode, c.armed, attitude_controlled),
            c.mode.custom_mode,
            heartbeat_system_status(c.mode, c.armed, c.in_failsafe),
        )

    def _attitude(self, now: float) -> Any:
        s = self._plant.sample()
        roll, pitch, yaw = euler_world_wire(s.euler_rad, self._frame)
        p, q, r = body_flu_frd(s.body_rate_rad_s)
        return self._tx.attitude_encode(self._boot_ms(now), roll, pitch, yaw, p, q, r)

    def _attitude_quaternion(self, now: float) -> Any:
        s = self._plant.sample()
        qw, qx, qy, qz = quaternion_world_wire(quaternion_from_euler(s.euler_rad), self._frame)
        p, q, r = body_flu_frd(s.body_rate_rad_s)
        return self._tx.attitude_quaternion_encode(self._boot_ms(now), qw, qx, qy, qz, p, q, r)

    def _local_position(self, now: float) -> Any:
        s = self._plant.sample()
        x, y, z = vector_world_wire(s.position_m, self._frame)
        vx, vy, vz = vector_world_wire(s.velocity_m_s, self._frame)
        return self._tx.local_position_ned_encode(self._boot_ms(now), x, y, z, vx, vy, vz)

    def _attitude_target(self, now: float) -> Any:
        """ATTITUDE_TARGET (83): what the vehicle is flying now.

        ``thrust`` is the collective thrust the plant makes (``thrust_n``) as the normalised thrust the
        vehicle's motors make it at (``MotorModel.thrust_normalized``, the inverse of the newtons
        SET_ATTITUDE_TARGET's thrust is flown with): in OFFBOARD teleopd's setpoint thrust (clamped to [0,
        1]), in POSCTL / LOITER / LAND / TAKEOFF the flight controller's, 0 when disarmed. ``q``: the attitude
        setpoint of an attitude-setpoint OFFBOARD, else the attitude flown (wire frames); body rates: the
        offboard body-rate setpoint when flying one, else the body rates flown (FRD). ``type_mask`` 0, as
        PX4's stream sends it (``streams/ATTITUDE_TARGET.hpp``: q from ``vehicle_attitude_setpoint.q_d``,
        rates from ``vehicle_rates_setpoint``, thrust the norm of ``thrust_body``).

        Where PX4 differs: its stream sends only when a new ``vehicle_attitude_setpoint`` was published,
        and body-rate OFFBOARD publishes none (``mavlink_receiver.cpp`` sends body-rate setpoints
        straight to ``vehicle_rates_setpoint``), so a real PX4 may go silent on ATTITUDE_TARGET while
        teleopd steers with body rates; the emulator keeps streaming (teleopd's own thrust)."""
        s = self._plant.sample()
        c = self._commander
        armed = c.armed and c.mode is not TERMINATION
        thrust = self._motors.thrust_normalized(s.thrust_n) if armed else 0.0
        setpoint = self._setpoint
        flying_offboard = armed and c.mode is OFFBOARD and setpoint is not None
        if flying_offboard and setpoint is not None and setpoint.quaternion_wire is not None:
            q_wire = setpoint.quaternion_wire
        else:
            q_wire = quaternion_world_wire(quaternion_from_euler(s.euler_rad), self._frame)
        if flying_offboard and setpoint is not None and setpoint.body_rate_frd_rad_s is not None:
            rates = setpoint.body_rate_frd_rad_s
        else:
            rates = body_flu_frd(s.body_rate_rad_s)
        return self._tx.attitude_target_encode(self._boot_ms(now), 0, q_wire, *rates, thrust)

    def _highres_imu(self, now: float) -> Any:
        """HIGHRES_IMU (105): the plant's accelerometer (``Plant.specific_force``: the world's
        ``uam_specific_force()``, with its bias and noise) and gyro (the body rates flown), body FLU ->
        FRD; ``time_usec`` on the emulator's boot clock; ``fields_updated`` the accel and gyro bits (PX4's
        stream sets both in every message, ``streams/HIGHRES_IMU.hpp``; the magnetometer, pressure and
        temperature fields are 0 and not flagged). None (nothing sent) when the plant reports no specific
        force (``sim.imu.enabled`` false)."""
        force = self._plant.specific_force()
        if force is None:
            return None
        offset = imu_offset_m_s2(self._imu_offsets, now)  # sim.faults imu_offset, on the world clock
        if offset is not None:
            force = (force[0] + offset[0], force[1] + offset[1], force[2] + offset[2])
        ax, ay, az = body_flu_frd(force)
        p, q, r = body_flu_frd(self._plant.sample().body_rate_rad_s)
        return self._tx.highres_imu_encode(
            self._boot_us(now), ax, ay, az, p, q, r, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, HIGHRES_IMU_FIELDS
        )

    def _landed_state(self) -> int:
        """MAV_LANDED_STATE as PX4's EXTENDED_SYS_STATE stream derives it
        (``streams/EXTENDED_SYS_STATE.hpp``): ON_GROUND while the land detector says landed, whatever
        the mode; in the air TAKEOFF in mode TAKEOFF, LANDING in mode LAND (PX4: an auto mode whose
        current setpoint is a takeoff / a land), else IN_AIR."""
        if self._plant.sample().landed:
            return int(mav.MAV_LANDED_STATE_ON_GROUND)
        mode = self._commander.mode
        if mode is TAKEOFF:
            return int(mav.MAV_LANDED_STATE_TAKEOFF)
        if mode is LAND:
            return int(mav.MAV_LANDED_STATE_LANDING)
        return int(mav.MAV_LANDED_STATE_IN_AIR)

    def _extended_sys_state(self, now: float) -> Any:
        """EXTENDED_SYS_STATE (245): not a VTOL (MAV_VTOL_STATE_UNDEFINED) and :meth:`_landed_state`."""
        return self._tx.extended_sys_state_encode(mav.MAV_VTOL_STATE_UNDEFINED, self._landed_state())

    def _sys_status(self, now: float) -> Any:
        """SYS_STATUS (1): :data:`SYS_STATUS_SENSORS` present, enabled and healthy; PREARM_CHECK healthy
        while nothing scripted denies arming and the vehicle is not terminated; no battery model, so the
        battery fields say "not sent" (common.xml: ``voltage_battery`` UINT16_MAX, ``current_battery``
        -1, ``battery_remaining`` -1); ``load`` :data:`SYS_STATUS_LOAD_DECIPERCENT`; no comm errors."""
        prearm = int(mav.MAV_SYS_STATUS_PREARM_CHECK)
        present = SYS_STATUS_SENSORS | prearm
        health = SYS_STATUS_SENSORS | (prearm if self._arming_would_pass() else 0)
        return self._tx.sys_status_encode(
            present, present, health, SYS_STATUS_LOAD_DECIPERCENT, 0xFFFF, -1, -1, 0, 0, 0, 0, 0, 0
        )

    def _arming_would_pass(self) -> bool:
        """The preflight part of the arming checks: no scripted denial (:meth:`deny_arming`), not in
        Termination (latched until reboot)."""
        return not self._arming_denied_scripted and self._commander.mode is not TERMINATION

    def _home_position(self, now: float) -> Any:
        """HOME_POSITION (242) once home is set (None before: nothing is sent): the local position at
        arming in PX4's local frame, the global home :data:`HOME_ORIGIN_DEG_E7_MM` (the local origin;
        the emulator does not offset it by the local position), ``q`` identity (the surface is level),
        approach vector 0."""
        home = self._home_wire_m
        if home is None:
            return None
        lat, lon, alt = HOME_ORIGIN_DEG_E7_MM
        return self._tx.home_position_encode(
            lat, lon, alt, home[0], home[1], home[2], [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, self._boot_us(now)
        )

    def _boot_us(self, now: float) -> int:
        return int(max(0.0, now - self._boot_s) * 1e6)

    def _set_home(self) -> None:
        """Home = where the vehicle is now (PX4 sets home at arming), sent at once (the fact sheet's
        section 9: HOME_POSITION is sent when home is set)."""
        self._home_wire_m = vector_world_wire(self._plant.sample().position_m, self._frame)
        stream = self._streams[mav.MAVLINK_MSG_ID_HOME_POSITION]
        msg = stream.build(self._clock.now())
        if msg is not None:
            self._send(msg)

    @property
    def home_wire_m(self) -> Vec3 | None:
        """Home in PX4's local frame [m] (None before the first arming)."""
        return self._home_wire_m

    def _autopilot_version(self, now: float) -> Any:
        major, minor, patch = self._firmware
        version = (major << 24) | (minor << 16) | (patch << 8) | _FIRMWARE_RELEASE_TYPE
        zeros8 = [0] * 8
        return self._tx.autopilot_version_encode(
            CAPABILITIES,
            version,
            version,
            0,
            0,
            zeros8,
            zeros8,
            zeros8,
            0,
            0,
            _UID_BASE | self._system_id,
        )
