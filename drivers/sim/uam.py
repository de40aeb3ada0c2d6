"""The simulated UAM: translational plant (paper Eq. (3)), stand-ins for PX4's rate loop and the ESCs,
Euler kinematics (paper Eq. (4)), and the arm's three servos.

Independent of teleopd's controller code on purpose: this is the plant the controller is tested on.

Frames: world W is z-up (gravity -g e3); attitude phi = ZYX Euler [roll, pitch, yaw]; the thrust acts
along R(phi) e3 = Psi(yaw) [cos r sin p, sin r, cos r cos p] with Psi = [[c, s, 0], [s, -c, 0], [0, 0, 1]];
body rates omega are about the body axes (x forward, z up) and phi_dot = Q(phi)^-1 omega.

Both classes keep their state as plain floats and update it in place: they are the inner loop of
``World.advance_to`` (one call per physics step, no allocation).
"""

from __future__ import annotations

import math

import numpy as np

from drivers.sim.params import UamArmParams, UamParams
from teleopd.types import FloatArray

_COS_PITCH_MIN = 1e-3
"""Smallest |cos(pitch)| used in Q^-1 (a guard against the Euler singularity at pitch = +-90 deg)."""


class UamPlant:
    """Point-mass UAM with first-order thrust and body-rate lags.

    Dynamics per physics step ``dt_s``, in this order (semi-implicit Euler for v then p with F and phi of
    the step start; exact zero-order-hold update of the two lags; explicit Euler for the attitude with
    the updated rates):
      m v_dot = -m g e3 + F R(phi) e3 + f_ext - c_drag v        (Eq. (3), f_ext in W, N)
    (``specific_force_w`` keeps v_dot + g e3 of the step: the accelerometer's quantity.)
      F <- F + (clip(F_cmd, 0, F_max) - F) (1 - exp(-dt/T_F))
      omega <- omega + (omega_cmd - omega) (1 - exp(-dt/T_omega))
      phi <- phi + dt Q(phi)^-1 omega
    A flat ground at ``ground_height_m`` stops a falling vehicle (position clamped, velocity zeroed).
    """

    def __init__(
        self,
        params: UamParams,
        gravity_m_s2: float,
        dt_s: float,
        start_position_m: FloatArray,
        on_ground: bool = False,
    ):
        """Start at ``start_position_m`` [m, W], level, at rest, making its weight in thrust; with
        ``on_ground``, landed at the ground height under that x, y instead, motors off (no thrust)."""
        self.mass_kg = params.mass_kg
        self.gravity_m_s2 = gravity_m_s2
        self.drag_n_s_m = params.drag_n_s_m
        self.thrust_max_n = params.thrust_max_n
        self.ground_height_m = params.ground_height_m
        self.dt_s = dt_s
        self._a_thrust = 1.0 - math.exp(-dt_s / params.thrust_time_constant_s)
        self._a_rate = 1.0 - math.exp(-dt_s / params.rate_time_constant_s)
        self.px, self.py, self.pz = (float(x) for x in start_position_m)
        self.vx = self.vy = self.vz = 0.0
        self.roll = self.pitch = 0.0
        self.yaw = params.start_yaw_rad
        self.roll_dot = self.pitch_dot = self.yaw_dot = 0.0
        self.wx = self.wy = self.wz = 0.0
        self.thrust_n = 0.0 if on_ground else self.mass_kg * gravity_m_s2
        self.cmd_wx = self.cmd_wy = self.cmd_wz = 0.0
        self.cmd_thrust_n = self.thrust_n
        self.on_ground = on_ground
        self.specific_force_w: tuple[float, float, float] = (0.0, 0.0, gravity_m_s2)
        """Non-gravitational acceleration over the last step [m/s^2, W] (what an accelerometer senses,
        before rotation into the body): (F R e3 + f_ext - c v) / m; (0, 0, g) at rest in hover or on
        the ground."""
        if on_ground:
            self.pz = self.ground_height_m
        self._cache_trig(self.roll, self.pitch, self.yaw)

    def place(
        self,
        position_m: tuple[float, float, float],
        euler_rad: tuple[float, float, float],
        body_rate_rad_s: tuple[float, float, float],
    ) -> None:
        """Put the vehicle at a pose, at rest, turning at ``body_rate_rad_s`` (also made the setpoint).

        For tests and scenario set-up; not used by the world's loop.
        """
        self.px, self.py, self.pz = position_m
        self.vx = self.vy = self.vz = 0.0
        self.roll, self.pitch, self.yaw = euler_rad
        self.wx, self.wy, self.wz = body_rate_rad_s
        self.cmd_wx, self.cmd_wy, self.cmd_wz = body_rate_rad_s
        self._cache_trig(self.roll, self.pitch, self.yaw)

    def command(self, wx: float, wy: float, wz: float, thrust_n: float) -> None:
        """Hold body-rate [rad/s, body axes] and thrust [N] setpoints; the thrust clamps to [0, F_max]."""
        self.cmd_wx, self.cmd_wy, self.cmd_wz = wx, wy, wz
        self.cmd_thrust_n = min(max(thrust_n, 0.0), self.thrust_max_n)

    def step(self, fx: float, fy: float, fz: float) -> None:
        """Advance one physics step with the external force (fx, fy, fz) in W [N] held over it.

        The attitude terms (thrust direction, Q^-1) are taken at the start of the step; their sines and
        cosines are cached from the end of the previous step (``cy``/``sy`` are public for the world).
        """
        dt = self.dt_s
        sr = self._sr
        cr = self._cr
        sp = self._sp
        cp = self._cp
        cy = self.cy
        sy = self.sy
        # Translational dynamics, Eq. (3), thrust along Psi(yaw) [cr sp, sr, cr cp].
        F = self.thrust_n
        m = self.mass_kg
        c = self.drag_n_s_m
        b1 = cr * sp
        inv_m_dt = dt / m
        nx = F * (cy * b1 + sy * sr) + fx - c * self.vx  # the non-gravitational force [N, W]
        ny = F * (sy * b1 - cy * sr) + fy - c * self.vy
        nz = F * cr * cp + fz - c * self.vz
        vx = self.vx = self.vx + nx * inv_m_dt
        vy = self.vy = self.vy + ny * inv_m_dt
        vz = self.vz = self.vz + (nz - m * self.gravity_m_s2) * inv_m_dt
        self.px += vx * dt
        self.py += vy * dt
        self.pz += vz * dt
        if self.pz <= self.ground_height_m and vz <= 0.0:
            self.pz = self.ground_height_m
            self.vx = self.vy = self.vz = 0.0
            self.on_ground = True
            self.specific_force_w = (0.0, 0.0, self.gravity_m_s2)  # the ground holds it: weight reacted
        else:
            self.on_ground = False
            self.specific_force_w = (nx / m, ny / m, nz / m)
        # Actuator lags (exact for a setpoint held over the step).
        self.thrust_n = F + (self.cmd_thrust_n - F) * self._a_thrust
        a = self._a_rate
        wx = self.wx = self.wx + (self.cmd_wx - self.wx) * a
        wy = self.wy = self.wy + (self.cmd_wy - self.wy) * a
        wz = self.wz = self.wz + (self.cmd_wz - self.wz) * a
        # Euler kinematics phi_dot = Q^-1 omega (Eq. (4)), guarded at the pitch singularity.
        if abs(cp) < _COS_PITCH_MIN:
            cp = math.copysign(_COS_PITCH_MIN, cp)
        u = (sr * wy + cr * wz) / cp
        self.roll_dot = wx + sp * u
        self.pitch_dot = cr * wy - sr * wz
        self.yaw_dot = u
        roll = self.roll = self.roll + dt * self.roll_dot
        pitch = self.pitch = self.pitch + dt * self.pitch_dot
        yaw = self.yaw + dt * u
        if yaw > math.pi:
            yaw -= 2.0 * math.pi
        elif yaw < -math.pi:
            yaw += 2.0 * math.pi
        self.yaw = yaw
        self._cache_trig(roll, pitch, yaw)

    def _cache_trig(self, roll: float, pitch: float, yaw: float) -> None:
        self._sr = math.sin(roll)
        self._cr = math.cos(roll)
        self._sp = math.sin(pitch)
        self._cp = math.cos(pitch)
        self.sy = math.sin(yaw)
        self.cy = math.cos(yaw)


class UamArm:
    """Three servos (arm joint 1, arm joint 2, gripper) following their goals like position servos.

    Per step: each joint moves by (goal - q)(1 - exp(-dt/T)) clipped to +-v_max dt (a first-order lag
    with a velocity limit). The reported effort is a proxy, clip(k (goal - q), +-tau_max) [N m].
    The gripper is closed when its joint angle is at or above ``gripper_closed_rad`` (angles grow as it
    closes).
    """

    def __init__(self, params: UamArmParams, dt_s: float):
        self.dt_s = dt_s
        self._a = 1.0 - math.exp(-dt_s / params.time_constant_s)
        self._max_step_rad = params.velocity_limit_rad_s * dt_s
        self.stiffness_nm_rad = params.stiffness_nm_rad
        self.torque_limit_nm = params.torque_limit_nm
        self.closed_rad = params.gripper_closed_rad
        self.q = [float(x) for x in params.start_rad]
        self.qd = [0.0, 0.0, 0.0]
        self.goal = list(self.q)

    def command(self, goal_rad: tuple[float, float, float]) -> None:
        """Hold new goal positions [rad]."""
        self.goal[0], self.goal[1], self.goal[2] = goal_rad

    def step(self) -> None:
        """Advance one physics step."""
        a = self._a
        lim = self._max_step_rad
        q = self.q
        qd = self.qd
        goal = self.goal
        inv_dt = 1.0 / self.dt_s
        for i in range(3):
            d = (goal[i] - q[i]) * a
            if d > lim:
                d = lim
            elif d < -lim:
                d = -lim
            q[i] += d
            qd[i] = d * inv_dt

    @property
    def gripper_closed(self) -> bool:
        return self.q[2] >= self.closed_rad

    def state(self) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(position [rad], velocity [rad/s], effort proxy [N m]), each shape (3,), new arrays."""
        k = self.stiffness_nm_rad
        effort = [
            min(max(k * (self.goal[i] - self.q[i]), -self.torque_limit_nm[i]), self.torque_limit_nm[i])
            for i in range(3)
        ]
        return np.array(self.q), np.array(self.qd), np.array(effort)
