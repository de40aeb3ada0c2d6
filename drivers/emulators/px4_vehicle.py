"""The emulated PX4's vehicle: what it flies on, and how it flies the modes that are not OFFBOARD.

Two plants behind one small interface (:class:`Plant`), both in teleopd's frames (world W z-up, body
FLU; the wire's NED/FRD is converted in ``px4.py`` only):

* :class:`WorldPlant` - the simulated world (``drivers.sim.world.World``): attitude from
  ``world.uam_attitude()`` (with the world's attitude-sensing noise), position, velocity, thrust and
  ground contact as ``world.truth()`` gives them (read from ``world.uam``, the UAM plant, which is
  cheaper; PX4's EKF2 is taken as perfect: not a sensor model), commands
  to ``world.command_uam(body_rates, thrust_n)``. The world is advanced to the clock's ``now()`` before
  every read or write, as the in-process sim devices do.
* :class:`PointMassPlant` - for unit tests without a world: a point mass of the nominal mass with an
  ideal rate loop (the body rates are the commanded ones), thrust along body z, ZYX Euler kinematics
  and a flat ground at z = 0. Deterministic, no noise, no drag.

:class:`FlightController` is the part of PX4 the emulator needs outside OFFBOARD: a position hold
(POSCTL and Hold; in POSCTL the pilot's sticks move the held point at the velocity they command, as
PX4's POSCTL turns sticks into a velocity setpoint), a takeoff climb (Takeoff: a vertical velocity
setpoint of MPC_TKO_SPEED, slowing by the position gain near the target altitude, holding x, y and
heading) and a landing descent (Land), a cascade of PX4's shape and default gains
(mc_pos_control: position P -> velocity PI -> thrust vector -> attitude; mc_att_control: attitude P ->
body rates), and the attitude P law for OFFBOARD attitude setpoints. Gains are PX4's defaults
(MPC_XY_P 0.95, MPC_Z_P 1.0, MPC_XY_VEL_P_ACC 1.8, MPC_XY_VEL_I_ACC 0.4, MPC_Z_VEL_P_ACC 4.0,
MPC_Z_VEL_I_ACC 2.0, MC_ROLL_P = MC_PITCH_P 6.5, MC_YAW_P 2.8, MPC_TILTMAX_AIR 45 deg, MPC_LAND_SPEED
0.7 m/s; PX4 ``mc_pos_control_params`` / ``mc_att_control_params``); the velocity D terms, the jerk-limited
setpoint smoothing and the hover-thrust estimator are left out. The vertical integrator starts from
the thrust the vehicle is making when a hold begins (PX4's converged hover-thrust estimate), so a hold
entered in flight does not sag. ``hold_kind="level"`` instead reproduces the in-process sim's HOLD:
level the vehicle at the nominal hover thrust with no position feedback (it drifts with any mass
error), and land at 0.9 of it. On the ground, a hold whose target is not above the vehicle idles
the motors (no thrust, no rates), as PX4's land detector keeps a landed vehicle on the ground.

Nothing here does I/O or reads a clock; the callers pass ``dt_s``. All of it is plain-float math,
a few microseconds per call: safe at the emulator's 250 Hz.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from drivers.emulators.px4_protocol import (
    Quat,
    Vec3,
    quaternion_conjugate,
    quaternion_from_euler,
    quaternion_from_z_axis_and_yaw,
    quaternion_multiply,
)

GRAVITY_M_S2 = 9.81
"""Nominal gravity [m/s^2] (teleopd's ``uam.gravity_m_s2`` default): nominal mass = hover thrust / g."""

_COS_PITCH_MIN = 1e-3
"""Smallest |cos(pitch)| used in the Euler kinematics (guard at the pitch = +-90 deg singularity)."""

_LIFT_OFF_MARGIN_M = 0.01
"""A landed vehicle's hold idles unless its target is more than this above it [m] (the pilot's climb
stick, or a hold target in the air, lifts it off)."""


@dataclass(frozen=True)
class PlantSample:
    """The vehicle now, in W (z-up) and body FLU.

    ``euler_rad`` (roll, pitch, yaw) ZYX of the body in W; ``body_rate_rad_s`` about the body FLU axes;
    ``position_m``, ``velocity_m_s`` in W; ``thrust_n`` the collective thrust the vehicle makes [N];
    ``landed`` True while it rests on the ground.
    """

    euler_rad: Vec3
    body_rate_rad_s: Vec3
    position_m: Vec3
    velocity_m_s: Vec3
    thrust_n: float
    landed: bool


class Plant(Protocol):
    """What the emulator flies: advanced to a time, sampled, commanded with body rates and thrust."""

    def advance_to(self, t_s: float) -> None:
        """Integrate up to ``t_s`` [s] (no-op when it is not ahead of the plant's time)."""

    def sample(self) -> PlantSample:
        """The state at the plant's time."""

    def command(self, body_rate_rad_s: Vec3, thrust_n: float) -> None:
        """Hold a body-rate setpoint [rad/s, body FLU] and collective thrust [N] from now on."""

    def note_controller_up(self, t_s: float) -> None:
        """The offboard controller's first setpoint arrived at ``t_s`` [s] (a world starts its person)."""

    def specific_force(self) -> Vec3 | None:
        """The accelerometer's specific force at the plant's time [m/s^2, body FLU] (level hover about
        (0, 0, +g)); None when the plant has no IMU to report."""


class WorldPlant:
    """The simulated world's UAM (see the module docstring). The world may be shared with other devices."""

    def __init__(self, world: Any) -> None:
        self._world = world
        self._cache_t: float | None = None
        self._cache: PlantSample | None = None

    def advance_to(self, t_s: float) -> None:
        self._world.advance_to(t_s)

    def sample(self) -> PlantSample:
        t = float(self._world.t_s)
        if self._cache is not None and self._cache_t == t:
            return self._cache
        euler, rates = self._world.uam_attitude()
        e = euler.tolist()
        w = rates.tolist()
        uam = getattr(self._world, "uam", None)
        if uam is not None:
            # The UAM plant's own state: what world.truth() reports for it, without truth()'s haptic-arm
            # kinematics (~30 us a call, at up to 430 samples/s).
            position = (float(uam.px), float(uam.py), float(uam.pz))
            velocity = (float(uam.vx), float(uam.vy), float(uam.vz))
            thrust_n, landed = float(uam.thrust_n), bool(uam.on_ground)
        else:
            truth = self._world.truth()
            p, v = truth.p_m, truth.v_m_s
            position = (float(p[0]), float(p[1]), float(p[2]))
            velocity = (float(v[0]), float(v[1]), float(v[2]))
            thrust_n, landed = float(truth.thrust_n), bool(truth.on_ground)
        sample = PlantSample(
            euler_rad=(e[0], e[1], e[2]),
            body_rate_rad_s=(w[0], w[1], w[2]),
            position_m=position,
            velocity_m_s=velocity,
            thrust_n=thrust_n,
            landed=landed,
        )
        self._cache_t = t
        self._cache = sample
        return sample

    def command(self, body_rate_rad_s: Vec3, thrust_n: float) -> None:
        self._world.command_uam(np.array(body_rate_rad_s, dtype=np.float64), float(thrust_n))
        self._cache = None  # the thrust of a later sample may differ even at the same time

    def note_controller_up(self, t_s: float) -> None:
        note = getattr(self._world, "note_controller_up", None)
        if note is not None:
            note(t_s)

    def specific_force(self) -> Vec3 | None:
        """``world.uam_specific_force()``: the world's accelerometer (its bias and vibration noise), None
        when ``sim.imu.enabled`` is false (or the world has no IMU model)."""
        read = getattr(self._world, "uam_specific_force", None)
        if read is None:
            return None
        force = read()
        if force is None:
            return None
        return (float(force[0]), float(force[1]), float(force[2]))


class PointMassPlant:
    """A point mass with an ideal rate loop (see the module docstring); for tests without a world.

    Integrates on a fixed grid of ``step_s`` (semi-implicit Euler: v then p, then the attitude), so
    results do not depend on how ``advance_to`` calls are cut. Starts at ``position_m``, level, at rest,
    at yaw ``yaw_rad``, making the hover thrust when above the ground (else none).
    """

    def __init__(
        self,
        mass_kg: float,
        position_m: Vec3 = (0.0, 0.0, 1.0),
        yaw_rad: float = 0.0,
        step_s: float = 0.001,
        gravity_m_s2: float = GRAVITY_M_S2,
    ) -> None:
        if not mass_kg > 0.0 or not step_s > 0.0:
            raise ValueError(f"PointMassPlant: mass_kg {mass_kg} and step_s {step_s} must be > 0")
        self._m = float(mass_kg)
        self._g = float(gravity_m_s2)
        self._dt = float(step_s)
        self._n = 0
        self._p = [float(c) for c in position_m]
        self._v = [0.0, 0.0, 0.0]
        self._e = [0.0, 0.0, float(yaw_rad)]
        self._landed = self._p[2] <= 0.0
        if self._landed:
            self._p[2] = 0.0
        self._w = (0.0, 0.0, 0.0)
        self._thrust_n = 0.0 if self._landed else self._m * self._g

    def advance_to(self, t_s: float) -> None:
        n_target = math.floor(t_s / self._dt + 1e-9)
        while self._n < n_target:
            self._step()
            self._n += 1

    def _step(self) -> None:
        dt = self._dt
        roll, pitch, yaw = self._e
        sr, cr = math.sin(roll), math.cos(roll)
        sp, cp = math.sin(pitch), math.cos(pitch)
        sy, cy = math.sin(yaw), math.cos(yaw)
        a = self._thrust_n / self._m
        # Thrust along the body z axis R(phi) e3 (ZYX), gravity along -z.
        ax = a * (cy * sp * cr + sy * sr)
        ay = a * (sy * sp * cr - cy * sr)
        az = a * cr * cp - self._g
        v = self._v
        v[0] += ax * dt
        v[1] += ay * dt
        v[2] += az * dt
        p = self._p
        p[0] += v[0] * dt
        p[1] += v[1] * dt
        p[2] += v[2] * dt
        if p[2] <= 0.0 and v[2] <= 0.0:
            p[2] = 0.0
            v[0] = v[1] = v[2] = 0.0
            self._landed = True
        else:
            self._landed = False
        wx, wy, wz = self._w
        if abs(cp) < _COS_PITCH_MIN:
            cp = math.copysign(_COS_PITCH_MIN, cp)
        u = (sr * wy + cr * wz) / cp
        self._e[0] = roll + dt * (wx + sp * u)
        self._e[1] = pitch + dt * (cr * wy - sr * wz)
        self._e[2] = math.remainder(yaw + dt * u, 2.0 * math.pi)

    def sample(self) -> PlantSample:
        p, v, e = self._p, self._v, self._e
        return PlantSample(
            euler_rad=(e[0], e[1], e[2]),
            body_rate_rad_s=self._w,
            position_m=(p[0], p[1], p[2]),
            velocity_m_s=(v[0], v[1], v[2]),
            thrust_n=self._thrust_n,
            landed=self._landed,
        )

    def command(self, body_rate_rad_s: Vec3, thrust_n: float) -> None:
        wx, wy, wz = (float(c) for c in body_rate_rad_s)
        thrust = float(thrust_n)
        if math.isfinite(wx + wy + wz + thrust):
            self._w = (wx, wy, wz)
            self._thrust_n = max(0.0, thrust)

    def note_controller_up(self, t_s: float) -> None:
        """Nothing to start on a point mass."""

    def specific_force(self) -> Vec3 | None:
        """An ideal accelerometer: in the air only the thrust acts besides gravity, (0, 0, thrust / m) in
        body FLU; on the ground the ground holds the weight, (0, 0, g) in W turned into the body frame
        (ZYX Euler: R^T e3 g = g (-sin pitch, sin roll cos pitch, cos roll cos pitch)). No noise, no bias."""
        if not self._landed:
            return (0.0, 0.0, self._thrust_n / self._m)
        roll, pitch, _ = self._e
        g, cp = self._g, math.cos(pitch)
        return (-g * math.sin(pitch), g * math.sin(roll) * cp, g * math.cos(roll) * cp)


@dataclass(frozen=True)
class FlightControllerParams:
    """PX4 defaults (see the module docstring); per axis x, y, z of W or body roll, pitch, yaw."""

    position_p_1_s: Vec3 = (0.95, 0.95, 1.0)
    """MPC_XY_P, MPC_XY_P, MPC_Z_P: position error [m] -> velocity setpoint [m/s]."""
    velocity_p_1_s: Vec3 = (1.8, 1.8, 4.0)
    """MPC_XY_VEL_P_ACC, MPC_Z_VEL_P_ACC: velocity error [m/s] -> acceleration [m/s^2]."""
    velocity_i_1_s2: Vec3 = (0.4, 0.4, 2.0)
    """MPC_XY_VEL_I_ACC, MPC_Z_VEL_I_ACC."""
    integrator_max_m_s2: Vec3 = (2.0, 2.0, 5.0)
    """Anti-windup bound of the velocity integrator [m/s^2] (the emulator's choice: +-half g vertically
    covers a 50 % mass error)."""
    velocity_max_m_s: Vec3 = (12.0, 12.0, 1.0)
    """MPC_XY_VEL_MAX horizontally; vertically 1 m/s, the hold's climb or sink bound (MPC_Z_VEL_MAX_DN)."""
    land_speed_m_s: float = 0.7
    """MPC_LAND_SPEED: the Land mode's descent rate."""
    tilt_max_rad: float = math.radians(45.0)
    """MPC_TILTMAX_AIR: the largest tilt of the thrust vector."""
    thrust_min_accel_m_s2: float = 0.12 * GRAVITY_M_S2 / 0.5
    """Lowest collective thrust in flight, as an acceleration: MPC_THR_MIN 0.12 at MPC_THR_HOVER 0.5."""
    attitude_p_1_s: Vec3 = (6.5, 6.5, 2.8)
    """MC_ROLL_P, MC_PITCH_P, MC_YAW_P: attitude error [rad] -> body rate [rad/s]."""
    body_rate_max_rad_s: Vec3 = (math.radians(220.0), math.radians(220.0), math.radians(200.0))
    """MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX."""
    level_gain_1_s: float = 3.0
    """``hold_kind="level"``: roll/pitch -> rate gain of the sim's HOLD (drivers/mock/sim_devices.py)."""
    level_land_thrust_fraction: float = 0.9
    """``hold_kind="level"``: Land thrust as a fraction of the nominal hover thrust (the sim's failsafe)."""


class FlightController:
    """PX4's position hold, landing and attitude P law over a :class:`Plant` (module docstring).

    ``mass_kg`` is the nominal mass (hover thrust / g); ``hold_kind`` is ``"position"`` (PX4-like) or
    ``"level"`` (the sim's HOLD). Call :meth:`begin` when a hold or land begins, then :meth:`hold` or
    :meth:`land` at a fixed rate with that step. Outputs are body rates [rad/s, FLU] and thrust [N].
    """

    def __init__(
        self,
        mass_kg: float,
        hold_kind: str = "position",
        params: FlightControllerParams | None = None,
        gravity_m_s2: float = GRAVITY_M_S2,
    ) -> None:
        if hold_kind not in ("position", "level"):
            raise ValueError(f"hold_kind: found {hold_kind!r}, expected 'position' or 'level'")
        self._m = float(mass_kg)
        self._g = float(gravity_m_s2)
        self._kind = hold_kind
        self.params = params or FlightControllerParams()
        self._target_m: Vec3 = (0.0, 0.0, 0.0)
        self._yaw_rad = 0.0
        self._integ = [0.0, 0.0, 0.0]

    @property
    def target_m(self) -> Vec3:
        """The position [m, W] the hold keeps (land keeps its x, y)."""
        return self._target_m

    def begin(self, sample: PlantSample, target_m: Vec3 | None = None) -> None:
        """Hold where the vehicle is now (position and heading), or at ``target_m`` [m, W] (a Hold after a
        takeoff keeps the takeoff's target); the vertical integrator takes over the thrust the vehicle
        makes now, so the hold starts without a jump."""
        self._target_m = sample.position_m if target_m is None else target_m
        self._yaw_rad = sample.euler_rad[2]
        roll, pitch, _ = sample.euler_rad
        vertical_accel = sample.thrust_n / self._m * math.cos(roll) * math.cos(pitch)
        bound = self.params.integrator_max_m_s2[2]
        initial = vertical_accel - self._g if sample.thrust_n > 0.0 and not sample.landed else 0.0
        self._integ = [0.0, 0.0, max(-bound, min(bound, initial))]

    def hold(self, sample: PlantSample, dt_s: float, velocity_m_s: Vec3 | None = None) -> tuple[Vec3, float]:
        """Body rates and thrust that keep the vehicle at :attr:`target_m` with its heading.

        ``velocity_m_s`` [m/s, W]: the pilot's sticks in POSCTL (None or zero: hold). The target moves at
        that velocity, which is also fed forward (PX4: stick -> velocity setpoint; the position locks
        where the sticks are let go). On the ground with the target not above the vehicle: motors idle.
        """
        if velocity_m_s is not None:
            t, v = self._target_m, velocity_m_s
            self._target_m = (t[0] + v[0] * dt_s, t[1] + v[1] * dt_s, t[2] + v[2] * dt_s)
        if sample.landed and self._target_m[2] <= sample.position_m[2] + _LIFT_OFF_MARGIN_M:
            self._integ = [0.0, 0.0, 0.0]
            # A landed vehicle does not slide after the sticks: the target stays over it.
            self._target_m = (sample.position_m[0], sample.position_m[1], self._target_m[2])
            return (0.0, 0.0, 0.0), 0.0
        if self._kind == "level":
            return self._level(sample, self._m * self._g)
        return self._position(sample, dt_s, descend_m_s=None, feedforward_m_s=velocity_m_s)

    def takeoff(
        self, sample: PlantSample, dt_s: float, target_altitude_m: float, climb_m_s: float
    ) -> tuple[Vec3, float]:
        """Climb to ``target_altitude_m`` [m, W z] at ``climb_m_s`` [m/s] (MPC_TKO_SPEED) over the x, y
        and heading of :meth:`begin`: the vertical velocity setpoint is the climb rate, or less near the
        target (MPC_Z_P times the altitude error); afterwards :attr:`target_m` is the takeoff point."""
        t = self._target_m
        self._target_m = (t[0], t[1], float(target_altitude_m))
        if self._kind == "level":
            return self._level(sample, self._m * self._g)
        return self._position(sample, dt_s, descend_m_s=None, climb_max_m_s=climb_m_s)

    def land(self, sample: PlantSample, dt_s: float) -> tuple[Vec3, float]:
        """Descend at MPC_LAND_SPEED over the target's x, y; on the ground: motors idle (no thrust)."""
        if sample.landed:
            self._integ = [0.0, 0.0, 0.0]
            return (0.0, 0.0, 0.0), 0.0
        if self._kind == "level":
            return self._level(sample, self.params.level_land_thrust_fraction * self._m * self._g)
        return self._position(sample, dt_s, descend_m_s=self.params.land_speed_m_s)

    def attitude_rates(self, euler_rad: Vec3, q_desired: Quat) -> Vec3:
        """Body rates [rad/s, FLU] turning the attitude ``euler_rad`` (of body in W) towards ``q_desired``
        (w, x, y, z, body FLU in W): PX4's attitude P law on the quaternion error, rates clamped."""
        q = quaternion_from_euler(euler_rad)
        qe = quaternion_multiply(quaternion_conjugate(q), q_desired)
        sign = 1.0 if qe[0] >= 0.0 else -1.0
        k = self.params.attitude_p_1_s
        lim = self.params.body_rate_max_rad_s
        return (
            _clamp(2.0 * sign * k[0] * qe[1], lim[0]),
            _clamp(2.0 * sign * k[1] * qe[2], lim[1]),
            _clamp(2.0 * sign * k[2] * qe[3], lim[2]),
        )

    def _level(self, sample: PlantSample, thrust_n: float) -> tuple[Vec3, float]:
        k = self.params.level_gain_1_s
        roll, pitch, _ = sample.euler_rad
        return (-k * roll, -k * pitch, 0.0), thrust_n

    def _position(
        self,
        sample: PlantSample,
        dt_s: float,
        descend_m_s: float | None,
        feedforward_m_s: Vec3 | None = None,
        climb_max_m_s: float | None = None,
    ) -> tuple[Vec3, float]:
        p = self.params
        pos, vel = sample.position_m, sample.velocity_m_s
        accel = [0.0, 0.0, 0.0]
        for i in range(3):
            if i == 2 and descend_m_s is not None:
                v_sp = -descend_m_s
            elif i == 2 and climb_max_m_s is not None:
                v_sp = _clamp(p.position_p_1_s[2] * (self._target_m[2] - pos[2]), climb_max_m_s)
            else:
                v_ff = 0.0 if feedforward_m_s is None else feedforward_m_s[i]
                v_sp = _clamp(
                    v_ff + p.position_p_1_s[i] * (self._target_m[i] - pos[i]), p.velocity_max_m_s[i]
                )
            err = v_sp - vel[i]
            self._integ[i] = _clamp(
                self._integ[i] + p.velocity_i_1_s2[i] * err * dt_s, p.integrator_max_m_s2[i]
            )
            accel[i] = p.velocity_p_1_s[i] * err + self._integ[i]
        # Thrust vector per unit mass: the acceleration plus gravity, never pointing down, tilt limited.
        tx, ty = accel[0], accel[1]
        tz = max(accel[2] + self._g, p.thrust_min_accel_m_s2)
        horizontal = math.hypot(tx, ty)
        horizontal_max = tz * math.tan(p.tilt_max_rad)
        if horizontal > horizontal_max:
            scale = horizontal_max / horizontal
            tx, ty = tx * scale, ty * scale
        norm = math.sqrt(tx * tx + ty * ty + tz * tz)
        q_desired = quaternion_from_z_axis_and_yaw((tx / norm, ty / norm, tz / norm), self._yaw_rad)
        return self.attitude_rates(sample.euler_rad, q_desired), self._m * norm


def _clamp(x: float, limit: float) -> float:
    return max(-limit, min(limit, x))
