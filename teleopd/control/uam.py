"""UAM-side pure laws of the nominal phase: teleop map (5), arm joints (6), position control (8),
thrust and attitude extraction (9), attitude rates (11), and the Euler kinematics.

Frames (method.md, "Frames and symbols"): world W is z up with gravity ``-g e3``; the body frame b
is x forward, z up; ``euler_rad = [roll, pitch, yaw]`` are ZYX Euler angles of b in W.

Every function here is pure (no I/O, no clock, no globals), does not mutate its inputs and is safe in
the hot loop unless its docstring says otherwise. Params are validated once, at construction, and
raise :class:`teleopd.errors.ConfigError` naming the field.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from teleopd.errors import ConfigError
from teleopd.types import FloatArray, fast_frozen_init, float_list

__all__ = [
    "ArmMapParams",
    "AttitudeParams",
    "PositionControlParams",
    "TeleopParams",
    "ThrustAttitude",
    "ThrustParams",
    "applied_thrust_vector",
    "applied_thrust_vector_floats",
    "arm_joint_targets",
    "arm_joint_targets_floats",
    "attitude_rate_command",
    "attitude_rate_command_floats",
    "body_to_world_velocity",
    "body_to_world_velocity_floats",
    "extract_thrust_attitude",
    "extract_thrust_attitude_floats",
    "position_control",
    "position_control_floats",
    "teleop_velocity_body",
    "teleop_velocity_body_floats",
    "wrap_angle_rad",
]

_TWO_PI = 2.0 * math.pi


# --------------------------------------------------------------------------------------------------
# validation helpers (construction time only)
# --------------------------------------------------------------------------------------------------


def _frozen_array(value: object, name: str, shape: tuple[int, ...], problems: list[str]) -> FloatArray:
    """Return ``value`` as a read-only float64 copy; record a problem if its shape or values are bad."""
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        problems.append(f"{name}: found {value!r}, expected a numeric array of shape {shape}")
        return np.full(shape, np.nan)
    if arr.shape != shape:
        problems.append(f"{name}: found shape {arr.shape}, expected shape {shape}")
        return np.full(shape, np.nan)
    if not np.all(np.isfinite(arr)):
        problems.append(f"{name}: found non-finite values {arr.tolist()}, expected finite numbers")
    arr.flags.writeable = False
    return arr


def _check_positive(arr: FloatArray, name: str, problems: list[str]) -> None:
    if np.all(np.isfinite(arr)) and not np.all(arr > 0.0):
        problems.append(f"{name}: found {arr.tolist()}, expected every element > 0")


def _check_spd(mat: FloatArray, name: str, problems: list[str]) -> None:
    """Record a problem unless ``mat`` is symmetric positive definite."""
    if not np.all(np.isfinite(mat)):
        return
    if not np.allclose(mat, mat.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.max(np.abs(mat))))):
        problems.append(f"{name}: found a non-symmetric matrix {mat.tolist()}, expected symmetric")
        return
    eig_min = float(np.min(np.linalg.eigvalsh(mat)))
    if eig_min <= 0.0:
        problems.append(f"{name}: smallest eigenvalue is {eig_min:.6g}, expected a positive definite matrix")


def _check_scalar(value: float, name: str, problems: list[str], *, positive: bool) -> None:
    numeric = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not numeric or not math.isfinite(value):
        problems.append(f"{name}: found {value!r}, expected a finite number")
    elif positive and value <= 0.0:
        problems.append(f"{name}: found {value!r}, expected a value > 0")


def _is_diagonal(mat: FloatArray) -> bool:
    """True when every off-diagonal entry is exactly zero (construction time only)."""
    return bool((mat == np.diag(np.diag(mat))).all())


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def wrap_angle_rad(a: float) -> float:
    """Wrap an angle to ``[-pi, pi)``.

    Input and output in rad. A non-finite ``a`` is returned unchanged (NaN stays NaN); callers that
    must never emit NaN check their inputs first. Safe in the hot loop.
    """
    if not math.isfinite(a):
        return a
    w = (a + math.pi) % _TWO_PI - math.pi
    # (a + pi) % 2pi can round up to exactly 2pi for tiny negative a + pi.
    if w >= math.pi:
        w -= _TWO_PI
    return w


# --------------------------------------------------------------------------------------------------
# Eq. (5): haptic displacement -> body velocity -> world velocity
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TeleopParams:
    """Params of the teleop velocity map, Eq. (5).

    v_max_m_s: (3,) maximum body-frame speed per body axis, m/s, each > 0 (paper: 0.4, 0.4, 0.4).
    p_h_max_m: (3,) haptic displacement scale per body axis, m, each > 0 (paper: 0.2, 0.2, 0.2).
    axis_map: body axis ``i`` is driven by haptic axis ``axis_map[i]``; a permutation of (0, 1, 2).
    axis_sign: (3,) +1 or -1 per body axis, applied to the haptic displacement.
    """

    v_max_m_s: FloatArray
    p_h_max_m: FloatArray
    axis_map: tuple[int, int, int] = (0, 1, 2)
    axis_sign: FloatArray = field(default_factory=lambda: np.ones(3))
    _index: tuple[int, int, int] = field(init=False, repr=False, compare=False)
    # Plain-float copies for the per-tick map (indexing numpy arrays per element is slow):
    _v_max: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _p_max: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _sign: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems: list[str] = []
        v_max = _frozen_array(self.v_max_m_s, "v_max_m_s", (3,), problems)
        p_max = _frozen_array(self.p_h_max_m, "p_h_max_m", (3,), problems)
        sign = _frozen_array(self.axis_sign, "axis_sign", (3,), problems)
        _check_positive(v_max, "v_max_m_s", problems)
        _check_positive(p_max, "p_h_max_m", problems)
        if np.all(np.isfinite(sign)) and not np.all(np.abs(sign) == 1.0):
            problems.append(f"axis_sign: found {sign.tolist()}, expected each element +1 or -1")
        raw = tuple(self.axis_map)
        integral = all(isinstance(i, (int, np.integer)) and not isinstance(i, bool) for i in raw)
        if not (len(raw) == 3 and integral and sorted(int(i) for i in raw) == [0, 1, 2]):
            problems.append(f"axis_map: found {self.axis_map!r}, expected a permutation of (0, 1, 2)")
        index = (int(raw[0]), int(raw[1]), int(raw[2])) if not problems else (0, 1, 2)
        if problems:
            raise ConfigError(problems)
        object.__setattr__(self, "v_max_m_s", v_max)
        object.__setattr__(self, "p_h_max_m", p_max)
        object.__setattr__(self, "axis_sign", sign)
        object.__setattr__(self, "axis_map", index)
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "_v_max", tuple(v_max.tolist()))
        object.__setattr__(self, "_p_max", tuple(p_max.tolist()))
        object.__setattr__(self, "_sign", tuple(sign.tolist()))


def teleop_velocity_body(p_h_m: FloatArray, params: TeleopParams) -> FloatArray:
    """Eq. (5): desired body-frame velocity from the haptic end-effector displacement.

    ``v_b,d[i] = v_max[i] * tanh(sign[i] * p_H[axis_map[i]] / p_H_max[i])``.

    Inputs: ``p_h_m`` (3,) displacement of the haptic end-effector from its initial position, m, in
    the haptic base frame. Output: (3,) desired velocity in the body (yaw) frame, m/s, each component
    bounded by ``v_max_m_s``. A non-finite input (NaN/inf, e.g. a stale haptic read) gives zeros, i.e.
    "hold position". Safe in the hot loop.
    """
    return np.array(teleop_velocity_body_floats(float_list(p_h_m), params))


def teleop_velocity_body_floats(p_h_m: Sequence[float], params: TeleopParams) -> tuple[float, float, float]:
    """Eq. (5) as :func:`teleop_velocity_body`, on the displacement as a 3-list of floats (m), returning
    the body velocity as three floats (m/s); zeros on a non-finite input. Hot-loop form."""
    i0, i1, i2 = params._index
    h0, h1, h2 = float(p_h_m[i0]), float(p_h_m[i1]), float(p_h_m[i2])
    if not (math.isfinite(h0) and math.isfinite(h1) and math.isfinite(h2)):
        return 0.0, 0.0, 0.0
    (v0, v1, v2), (p0, p1, p2), (s0, s1, s2) = params._v_max, params._p_max, params._sign
    return v0 * math.tanh(s0 * h0 / p0), v1 * math.tanh(s1 * h1 / p1), v2 * math.tanh(s2 * h2 / p2)


def body_to_world_velocity(v_body_m_s: FloatArray, yaw_rad: float) -> FloatArray:
    """Eq. (5): ``v_d = R_z(yaw) v_b,d``, the body (yaw) frame velocity expressed in W.

    Inputs: ``v_body_m_s`` (3,) m/s in the yaw frame; ``yaw_rad`` the yaw of b in W, rad.
    Output: (3,) m/s in W. Any non-finite input gives zeros ("hold position"). Safe in the hot loop.
    """
    vx, vy, vz = float_list(v_body_m_s)
    return np.array(body_to_world_velocity_floats(vx, vy, vz, yaw_rad))


def body_to_world_velocity_floats(
    vx: float, vy: float, vz: float, yaw_rad: float
) -> tuple[float, float, float]:
    """:func:`body_to_world_velocity` on three floats (m/s, yaw frame), returning three floats (m/s, W);
    zeros on any non-finite input. Hot-loop form."""
    if not (math.isfinite(vx) and math.isfinite(vy) and math.isfinite(vz) and math.isfinite(yaw_rad)):
        return 0.0, 0.0, 0.0
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return c * vx - s * vy, s * vx + c * vy, vz


# --------------------------------------------------------------------------------------------------
# Eq. (6): arm joint targets
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ArmMapParams:
    """Params of the UAM arm joint map, Eq. (6).

    haptic_gripper_open_rad / haptic_gripper_closed_rad: haptic gripper angles, rad, that map to
    uam_gripper_open_rad / uam_gripper_closed_rad, rad (a linear map; the two haptic values differ).
    joint_min_rad / joint_max_rad: (3,) limits of [arm joint 1, arm joint 2, gripper], rad, min < max.
    """

    haptic_gripper_open_rad: float
    haptic_gripper_closed_rad: float
    uam_gripper_open_rad: float
    uam_gripper_closed_rad: float
    joint_min_rad: FloatArray
    joint_max_rad: FloatArray
    _gain: float = field(init=False, repr=False, compare=False)
    _lo: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _hi: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems: list[str] = []
        for name in (
            "haptic_gripper_open_rad",
            "haptic_gripper_closed_rad",
            "uam_gripper_open_rad",
            "uam_gripper_closed_rad",
        ):
            _check_scalar(getattr(self, name), name, problems, positive=False)
        lo = _frozen_array(self.joint_min_rad, "joint_min_rad", (3,), problems)
        hi = _frozen_array(self.joint_max_rad, "joint_max_rad", (3,), problems)
        if np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and not np.all(lo < hi):
            problems.append(
                f"joint_min_rad/joint_max_rad: found min {lo.tolist()} and max {hi.tolist()}, "
                "expected min < max for every joint"
            )
        gain = 0.0
        if not problems:
            span = self.haptic_gripper_closed_rad - self.haptic_gripper_open_rad
            if span == 0.0:
                problems.append(
                    "haptic_gripper_closed_rad: equals haptic_gripper_open_rad "
                    f"({self.haptic_gripper_open_rad!r}), expected two different angles"
                )
            else:
                gain = (self.uam_gripper_closed_rad - self.uam_gripper_open_rad) / span
        if problems:
            raise ConfigError(problems)
        object.__setattr__(self, "joint_min_rad", lo)
        object.__setattr__(self, "joint_max_rad", hi)
        object.__setattr__(self, "_gain", gain)
        object.__setattr__(self, "_lo", tuple(lo.tolist()))
        object.__setattr__(self, "_hi", tuple(hi.tolist()))


def arm_joint_targets(euler_rad: FloatArray, haptic_gripper_rad: float, params: ArmMapParams) -> FloatArray:
    """Eq. (6): ``theta_A,d = [-roll, -pitch, map(theta_g)]``, clamped to the joint limits.

    The first two joints cancel the measured roll and pitch so the end-effector stays level; the
    gripper follows the haptic gripper through the linear map haptic open..closed -> UAM open..closed
    (extrapolated outside the range, then clamped to the joint limits).

    Inputs: ``euler_rad`` (3,) measured [roll, pitch, yaw], rad (yaw unused); ``haptic_gripper_rad``
    haptic gripper angle, rad. Output: (3,) joint targets, rad, always within the limits.
    NaN/stale inputs never reach the output: a non-finite roll or pitch gives 0 rad for that joint
    (arm neutral w.r.t. the body) and a non-finite gripper angle gives ``uam_gripper_closed_rad``
    (keep holding: dropping a grasped object is the worse failure). Safe in the hot loop.
    """
    roll, pitch, _ = float_list(euler_rad)
    return np.array(arm_joint_targets_floats(roll, pitch, haptic_gripper_rad, params))


def arm_joint_targets_floats(
    roll_rad: float, pitch_rad: float, haptic_gripper_rad: float, params: ArmMapParams
) -> tuple[float, float, float]:
    """Eq. (6) as :func:`arm_joint_targets`, on the measured roll and pitch and the haptic gripper angle
    (rad), returning the three clamped joint targets (rad). Hot-loop form."""
    roll, pitch = roll_rad, pitch_rad
    j0 = -roll if math.isfinite(roll) else 0.0
    j1 = -pitch if math.isfinite(pitch) else 0.0
    if math.isfinite(haptic_gripper_rad):
        j2 = params.uam_gripper_open_rad + params._gain * (
            haptic_gripper_rad - params.haptic_gripper_open_rad
        )
    else:
        j2 = params.uam_gripper_closed_rad
    (lo0, lo1, lo2), (hi0, hi1, hi2) = params._lo, params._hi
    return _clamp(j0, lo0, hi0), _clamp(j1, lo1, hi1), _clamp(j2, lo2, hi2)


# --------------------------------------------------------------------------------------------------
# Eq. (8): position control
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PositionControlParams:
    """Params of the position controller, Eq. (8).

    mass_kg: nominal total mass m^, kg, > 0 (paper 2.50). gravity_m_s2: nominal g^, m/s^2, > 0
    (paper 9.81). k_p: (3,3) position gain, 1/s^2 (paper diag(4, 4, 8)); k_d: (3,3) velocity gain,
    1/s (paper diag(3, 3, 4.8)); both symmetric positive definite.
    """

    mass_kg: float
    gravity_m_s2: float
    k_p: FloatArray
    k_d: FloatArray
    _k_p_rows: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)
    _k_d_rows: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems: list[str] = []
        _check_scalar(self.mass_kg, "mass_kg", problems, positive=True)
        _check_scalar(self.gravity_m_s2, "gravity_m_s2", problems, positive=True)
        k_p = _frozen_array(self.k_p, "k_p", (3, 3), problems)
        k_d = _frozen_array(self.k_d, "k_d", (3, 3), problems)
        _check_spd(k_p, "k_p", problems)
        _check_spd(k_d, "k_d", problems)
        if problems:
            raise ConfigError(problems)
        object.__setattr__(self, "k_p", k_p)
        object.__setattr__(self, "k_d", k_d)
        object.__setattr__(self, "_k_p_rows", tuple(tuple(row) for row in k_p.tolist()))
        object.__setattr__(self, "_k_d_rows", tuple(tuple(row) for row in k_d.tolist()))


def position_control(
    p_m: FloatArray,
    v_m_s: FloatArray,
    p_d_m: FloatArray,
    v_d_m_s: FloatArray,
    f_hat_world_n: FloatArray,
    params: PositionControlParams,
) -> FloatArray:
    """Eq. (8), W-frame decision: ``u_c,d = m^ (g^ e3 - K_D (v - v_d) - K_P (p - p_d)) - f^_W``.

    Inputs (all (3,), in W): position ``p_m`` and velocity ``v_m_s`` of the centre of mass, their
    desired values ``p_d_m``, ``v_d_m_s``, and the control observer's external force ``f_hat_world_n``
    (N; it is subtracted, i.e. the controller cancels it). Output: (3,) desired thrust vector u_c,d,
    N, in W. Non-finite inputs propagate to the output; :func:`extract_thrust_attitude` turns a
    non-finite u_c,d into a flagged safe command. Safe in the hot loop.
    """
    return np.array(
        position_control_floats(
            float_list(p_m),
            float_list(v_m_s),
            float_list(p_d_m),
            float_list(v_d_m_s),
            float_list(f_hat_world_n),
            params,
        )
    )


def position_control_floats(
    p_m: Sequence[float],
    v_m_s: Sequence[float],
    p_d_m: Sequence[float],
    v_d_m_s: Sequence[float],
    f_hat_world_n: Sequence[float],
    params: PositionControlParams,
) -> tuple[float, float, float]:
    """Eq. (8) as :func:`position_control`, on 3-lists of floats (same units, W), returning u_c,d as three
    floats (N, W). Hot-loop form."""
    px, py, pz = p_m
    vx, vy, vz = v_m_s
    pdx, pdy, pdz = p_d_m
    vdx, vdy, vdz = v_d_m_s
    fx, fy, fz = f_hat_world_n
    ep0, ep1, ep2 = px - pdx, py - pdy, pz - pdz
    ev0, ev1, ev2 = vx - vdx, vy - vdy, vz - vdz
    (p00, p01, p02), (p10, p11, p12), (p20, p21, p22) = params._k_p_rows
    (d00, d01, d02), (d10, d11, d12), (d20, d21, d22) = params._k_d_rows
    m = params.mass_kg
    return (
        m * (-(d00 * ev0 + d01 * ev1 + d02 * ev2) - (p00 * ep0 + p01 * ep1 + p02 * ep2)) - fx,
        m * (-(d10 * ev0 + d11 * ev1 + d12 * ev2) - (p10 * ep0 + p11 * ep1 + p12 * ep2)) - fy,
        m * (params.gravity_m_s2 - (d20 * ev0 + d21 * ev1 + d22 * ev2) - (p20 * ep0 + p21 * ep1 + p22 * ep2))
        - fz,
    )


# --------------------------------------------------------------------------------------------------
# Eq. (9): thrust and attitude extraction, and the applied-thrust model
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ThrustParams:
    """Limits of the extraction (9).

    thrust_min_n: lower thrust bound, N, > 0 (strictly positive so the angle formulas never divide by
    zero, and the autopilot keeps some authority). thrust_max_n: upper bound, N, > thrust_min_n.
    tilt_max_rad: bound on |roll_d|, |pitch_d| and on the measured |roll|, |pitch| used in the
    divisions, rad, in (0, pi/2).
    """

    thrust_min_n: float
    thrust_max_n: float
    tilt_max_rad: float

    def __post_init__(self) -> None:
        problems: list[str] = []
        _check_scalar(self.thrust_min_n, "thrust_min_n", problems, positive=True)
        _check_scalar(self.thrust_max_n, "thrust_max_n", problems, positive=True)
        _check_scalar(self.tilt_max_rad, "tilt_max_rad", problems, positive=True)
        if not problems:
            if self.thrust_max_n <= self.thrust_min_n:
                problems.append(
                    f"thrust_max_n: found {self.thrust_max_n!r}, expected > thrust_min_n "
                    f"({self.thrust_min_n!r})"
                )
            if self.tilt_max_rad >= math.pi / 2.0:
                problems.append(f"tilt_max_rad: found {self.tilt_max_rad!r}, expected < pi/2")
        if problems:
            raise ConfigError(problems)


@fast_frozen_init
@dataclass(frozen=True)
class ThrustAttitude:
    """Output of (9): total thrust, N, and desired roll and pitch, rad.

    ``saturated`` is True whenever a clamp acted (thrust, asin argument, desired tilt, or the measured
    tilt used in the divisions) or the input was invalid. ``valid`` is False only when the input (or
    an intermediate) was not finite; the output is then the fallback (thrust_min_n, level attitude).
    """

    thrust_n: float
    roll_d_rad: float
    pitch_d_rad: float
    saturated: bool
    valid: bool = True


def extract_thrust_attitude(
    u_c_d_n: FloatArray, euler_rad: FloatArray, params: ThrustParams
) -> ThrustAttitude:
    """Eq. (9), exactly as the paper: ``w = Psi(yaw) u_c,d``, ``F = w3 / (cos roll cos pitch)``,
    ``roll_d = asin(w2 / F)``, ``pitch_d = asin(w1 / (F cos roll))``, with the MEASURED roll, pitch.

    Inputs: ``u_c_d_n`` (3,) desired thrust vector in W, N (from :func:`position_control`);
    ``euler_rad`` (3,) measured [roll, pitch, yaw], rad. Output: :class:`ThrustAttitude`.

    Clamps, in order: measured roll and pitch to +-tilt_max (before the cosines, so no division by
    cos -> 0); F to [thrust_min_n, thrust_max_n] (a downward or zero w3 gives thrust_min_n); both asin
    arguments to [-1, 1]; roll_d and pitch_d to +-tilt_max. Each sets ``saturated``.

    Never NaN/inf. A non-finite input (or an overflowing intermediate) gives the fallback
    ``(thrust_min_n, 0, 0, saturated=True, valid=False)``: the hover thrust is not known to this law
    (the mass is not one of its params), so it returns the least thrust with a level attitude and
    leaves the policy (hold, land) to the safety filter, which sees ``valid``. Safe in the hot loop.
    """
    u0, u1, u2 = float_list(u_c_d_n)
    roll, pitch, yaw = float_list(euler_rad)
    return ThrustAttitude(*extract_thrust_attitude_floats(u0, u1, u2, roll, pitch, yaw, params))


def extract_thrust_attitude_floats(
    u0: float, u1: float, u2: float, roll: float, pitch: float, yaw: float, params: ThrustParams
) -> tuple[float, float, float, bool, bool]:
    """Eq. (9) as :func:`extract_thrust_attitude`, on u_c,d (N, W) and the measured roll, pitch, yaw
    (rad) as floats, returning the fields of :class:`ThrustAttitude` in order
    ``(thrust_n, roll_d_rad, pitch_d_rad, saturated, valid)``. Hot-loop form."""
    tilt = params.tilt_max_rad
    if not (
        math.isfinite(u0)
        and math.isfinite(u1)
        and math.isfinite(u2)
        and math.isfinite(roll)
        and math.isfinite(pitch)
        and math.isfinite(yaw)
    ):
        return params.thrust_min_n, 0.0, 0.0, True, False
    c, s = math.cos(yaw), math.sin(yaw)
    w1 = c * u0 + s * u1
    w2 = s * u0 - c * u1
    w3 = u2
    if not (math.isfinite(w1) and math.isfinite(w2)):
        return params.thrust_min_n, 0.0, 0.0, True, False

    roll_m = _clamp(roll, -tilt, tilt)
    pitch_m = _clamp(pitch, -tilt, tilt)
    saturated = roll_m != roll or pitch_m != pitch
    cos_roll = math.cos(roll_m)

    thrust = w3 / (cos_roll * math.cos(pitch_m))
    thrust_c = _clamp(thrust, params.thrust_min_n, params.thrust_max_n)
    saturated = saturated or thrust_c != thrust

    a_roll = w2 / thrust_c
    a_roll_c = _clamp(a_roll, -1.0, 1.0)
    roll_d = math.asin(a_roll_c)
    roll_d_c = _clamp(roll_d, -tilt, tilt)

    a_pitch = w1 / (thrust_c * cos_roll)
    a_pitch_c = _clamp(a_pitch, -1.0, 1.0)
    pitch_d = math.asin(a_pitch_c)
    pitch_d_c = _clamp(pitch_d, -tilt, tilt)

    saturated = saturated or a_roll_c != a_roll or roll_d_c != roll_d
    saturated = saturated or a_pitch_c != a_pitch or pitch_d_c != pitch_d
    return thrust_c, roll_d_c, pitch_d_c, saturated, True


def applied_thrust_vector(thrust_n: float, euler_rad: FloatArray) -> FloatArray:
    """The model of the applied thrust: ``u_c = F Psi(yaw) [cos r sin p, sin r, cos r cos p]``.

    This equals ``F R(phi) e3`` for ZYX Euler angles (tested). Inputs: total thrust ``thrust_n``, N
    (the commanded thrust being applied); ``euler_rad`` (3,) MEASURED [roll, pitch, yaw], rad.
    Output: (3,) thrust vector in W, N, the ``u_c`` the force observer (10) needs. Non-finite inputs
    propagate (the observer rejects them). Safe in the hot loop.
    """
    roll, pitch, yaw = float_list(euler_rad)
    return np.array(applied_thrust_vector_floats(thrust_n, roll, pitch, yaw))


def applied_thrust_vector_floats(
    thrust_n: float, roll: float, pitch: float, yaw: float
) -> tuple[float, float, float]:
    """:func:`applied_thrust_vector` on floats (N; measured roll, pitch, yaw in rad), returning u_c as
    three floats (N, W). Hot-loop form."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    c, s = math.cos(yaw), math.sin(yaw)
    b0, b1 = cr * sp, sr
    return thrust_n * (c * b0 + s * b1), thrust_n * (s * b0 - c * b1), thrust_n * cr * cp


# --------------------------------------------------------------------------------------------------
# Eq. (11): attitude rates, and the Euler kinematics
# --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class AttitudeParams:
    """Params of the attitude law, Eq. (11).

    k_r: (3,3) gain, 1/s, symmetric positive definite (paper diag(12, 12, 10)).
    body_rate_max_rad_s: (3,) per-axis bound on the commanded body rates, rad/s, each > 0.
    """

    k_r: FloatArray
    body_rate_max_rad_s: FloatArray
    _k_r_rows: tuple[tuple[float, ...], ...] = field(init=False, repr=False, compare=False)
    _rate_max: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _diagonal: bool = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems: list[str] = []
        k_r = _frozen_array(self.k_r, "k_r", (3, 3), problems)
        _check_spd(k_r, "k_r", problems)
        rate_max = _frozen_array(self.body_rate_max_rad_s, "body_rate_max_rad_s", (3,), problems)
        _check_positive(rate_max, "body_rate_max_rad_s", problems)
        if problems:
            raise ConfigError(problems)
        object.__setattr__(self, "k_r", k_r)
        object.__setattr__(self, "body_rate_max_rad_s", rate_max)
        object.__setattr__(self, "_k_r_rows", tuple(tuple(row) for row in k_r.tolist()))
        object.__setattr__(self, "_rate_max", tuple(rate_max.tolist()))
        object.__setattr__(self, "_diagonal", _is_diagonal(k_r))


def attitude_rate_command(
    euler_d_rad: FloatArray, euler_rad: FloatArray, params: AttitudeParams
) -> FloatArray:
    """Eq. (11): ``omega_b,d = K_R (phi_d - phi)``, the yaw error wrapped to [-pi, pi) (shortest turn).

    Inputs: desired and measured [roll, pitch, yaw], (3,) rad. Output: (3,) body-rate command, rad/s,
    clamped per axis to +-body_rate_max_rad_s. Any non-finite input gives zeros (no rotation
    commanded). Roll and pitch errors are not wrapped (both stay within the tilt envelope). Safe in the
    hot loop.
    """
    d0, d1, d2 = float_list(euler_d_rad)
    m0, m1, m2 = float_list(euler_rad)
    return np.array(attitude_rate_command_floats(d0, d1, d2, m0, m1, m2, params))


def attitude_rate_command_floats(
    d0: float, d1: float, d2: float, m0: float, m1: float, m2: float, params: AttitudeParams
) -> tuple[float, float, float]:
    """Eq. (11) as :func:`attitude_rate_command`, on the desired (d) and measured (m) roll, pitch, yaw as
    floats (rad), returning the three clamped body rates (rad/s). Hot-loop form."""
    e0, e1, e2 = d0 - m0, d1 - m1, d2 - m2
    if not (math.isfinite(e0) and math.isfinite(e1) and math.isfinite(e2)):
        return 0.0, 0.0, 0.0
    e2 = wrap_angle_rad(e2)
    (k00, k01, k02), (k10, k11, k12), (k20, k21, k22) = params._k_r_rows
    r0, r1, r2 = params._rate_max
    if params._diagonal:
        return _clamp(k00 * e0, -r0, r0), _clamp(k11 * e1, -r1, r1), _clamp(k22 * e2, -r2, r2)
    return (
        _clamp(k00 * e0 + k01 * e1 + k02 * e2, -r0, r0),
        _clamp(k10 * e0 + k11 * e1 + k12 * e2, -r1, r1),
        _clamp(k20 * e0 + k21 * e1 + k22 * e2, -r2, r2),
    )
