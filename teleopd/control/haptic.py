"""Haptic-side pure laws: admittance (Eq. (12)), recentering (Eq. (14)), gripper (Eq. (15)),
haptic recovery (Eq. (18)) and the tooltip displacement ``p_H`` (method.md items 1, 8, 10, 11, 14).

Every law takes ``(state, inputs, params, dt_s)`` and returns a new state; nothing here does I/O, reads
a clock, logs, or mutates its inputs. All joint vectors are (4,) float64 in the order of the haptic
model's ``arm_joints`` (rad, rad/s, N m); Cartesian vectors are in the haptic base frame.

Discretisation of the second-order laws (12) and (15), chosen for teleopd:
    the inputs (estimated operator torque, recentering torque from the *measured* angle, force
    feedback) are held over the step (zero-order hold). The velocity is then advanced by the exact
    solution of ``M_d v_dot + D_d v = u`` (an exponential integrator, done in the modal coordinates of
    the pencil (D_d, M_d), which are computed once when the params are built), and the position by the
    end-of-step velocity, ``theta_d += dt v_new`` (semi-implicit). Consequences:
    * damping is integrated exactly: no dt makes the damping part unstable, and with zero stiffness the
      velocity reached after a time t does not depend on dt;
    * when the servo makes theta follow theta_d, the loop closed through K_fb is a symplectic-Euler
      oscillator whose per-step determinant (per mode) is exp(-dt D_d / M_d) < 1, so the sampled
      stiffness adds no energy; advancing the angle by the exact zero-order-hold displacement instead
      would give, without damping, a determinant 1 + dt^2 K_fb / (2 M_d) > 1 (slow growth). The loop is
      stable while dt sqrt(K_fb / M_d) < 2: 0.06 for the paper's gains at dt = 10 ms, 0.03 for (15).
Anti-windup (decision, not the paper's): the safety filter clamps the goals to the joint limits and a
rate limit; the caller feeds each clamp back into the law's state with :func:`admittance_anti_windup` /
:func:`gripper_anti_windup` (back-calculation: the state takes the clamped goal, its rate no more than the
goal's in the clamped direction), so no state winds up beyond what the servo is told. Eq. (18) also bounds
how far its goal may lead the measured pose (:class:`HapticRecoveryParams`).
NaN policy: if any input (or the state) is not finite, or dt_s is negative, the desired angle is held
and the desired velocity set to zero, so the servos are told to stay where they were told to be. The check
is made on the result (one sum), not input by input, to keep the step cheap; an inf input can therefore
make numpy emit a RuntimeWarning ("invalid value encountered") before the hold is returned.

Speed: with diagonal gain matrices (the paper's Table I) the joints decouple, and (12), (14) and (18) run
per joint in plain floats (the params detect this once); the modal form with 4x4 numpy products is the
general path. Both compute the same law and differ only by rounding.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from teleopd.errors import ConfigError
from teleopd.types import FloatArray, fast_frozen_init, float_list

_N_JOINTS = 4
"""theta_H has four joints (the haptic arm of the paper)."""

_SYMMETRY_RTOL = 1e-9
"""Relative asymmetry ||A - A^T|| / ||A|| tolerated in a gain matrix (rounding of config values)."""


# ---------------------------------------------------------------------------------------------- helpers


def _matrix_field(name: str, value: object, *, definite: bool) -> tuple[FloatArray, list[str]]:
    """A read-only float64 (4, 4) copy of ``value`` and its problems (shape, finite, symmetric, PD/PSD)."""
    problems: list[str] = []
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        return np.zeros((_N_JOINTS, _N_JOINTS)), [
            f"{name}: found {value!r}; expected a 4x4 matrix of numbers"
        ]
    if a.shape != (_N_JOINTS, _N_JOINTS):
        return np.zeros((_N_JOINTS, _N_JOINTS)), [f"{name}: found shape {a.shape}; expected (4, 4)"]
    if not np.all(np.isfinite(a)):
        problems.append(f"{name}: found non-finite entries {a.tolist()}; expected finite numbers")
    else:
        scale = float(np.linalg.norm(a))
        if float(np.linalg.norm(a - a.T)) > _SYMMETRY_RTOL * max(scale, 1.0):
            problems.append(f"{name}: found a non-symmetric matrix {a.tolist()}; expected a symmetric one")
        else:
            eig_min = float(np.linalg.eigvalsh(a)[0])
            if definite and eig_min <= 0.0:
                problems.append(
                    f"{name}: smallest eigenvalue is {eig_min}; expected a positive definite matrix"
                )
            if not definite and eig_min < 0.0:
                problems.append(
                    f"{name}: smallest eigenvalue is {eig_min}; expected a positive semi-definite matrix"
                )
    a.flags.writeable = False
    return a, problems


def _is_diagonal(a: FloatArray) -> bool:
    """True when every off-diagonal entry is exactly zero."""
    return bool((a == np.diag(np.diag(a))).all())


def _finite(a: FloatArray) -> bool:
    """True when every element is finite (NaN and +-inf both poison a sum)."""
    return math.isfinite(sum(a.ravel().tolist()))


def _clip(x: float, lo: float, hi: float) -> float:
    """``min(max(x, lo), hi)`` on floats (numpy's clip and minimum/maximum for lo <= hi; x itself inside)."""
    y = lo if x < lo else x
    return hi if y > hi else y


def _hold(state_theta_d_rad: FloatArray, theta_rad: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Held desired angle (the old one; the measured one if the old one is corrupt) and zero velocity."""
    held = state_theta_d_rad
    if not _finite(held):
        held = theta_rad if _finite(theta_rad) else held
    return np.array(held, dtype=np.float64), np.zeros(_N_JOINTS)


# --------------------------------------------------------------------------------- tooltip displacement


def tip_displacement(tip_position_m: FloatArray, tip0_position_m: FloatArray) -> FloatArray:
    """``p_H`` (3,), m: displacement of the tooltip from its initial position, in the haptic base frame.

    Feeds the teleoperation map Eq. (5). NaN in, NaN out. Hot-loop safe.
    """
    p: FloatArray = tip_position_m - tip0_position_m
    return p


# --------------------------------------------------------------------------------------- admittance (12)


@dataclass(frozen=True)
class AdmittanceParams:
    """Gains of the haptic admittance Eq. (12) with the recentering Eq. (14) (Table I).

    Fields:
        m_d: desired inertia ``M_H,d`` (4, 4), kg m^2 (N m s^2/rad); symmetric positive definite.
        d_d: desired damping ``D_H,d`` (4, 4), N m s/rad; symmetric positive definite.
        k_fb: recentering stiffness ``K_fb`` (4, 4), N m/rad; symmetric positive semi-definite (zero turns
            recentering off).
        force_feedback_gain: scale on the control observer's force before ``J^T`` maps it to joint torque
            (dimensionless, >= 0; config default 1).
    The modal decomposition used by the integrator, and whether all three matrices are diagonal (then
    the per-joint plain-float path is used), are derived here once (fields with a leading ``_``).
    Raises ConfigError naming the field when a matrix is not (4, 4), finite, symmetric and definite.
    """

    m_d: FloatArray
    d_d: FloatArray
    k_fb: FloatArray
    force_feedback_gain: float
    _modal_shape: FloatArray = field(init=False, repr=False, compare=False)
    _modal_shape_t: FloatArray = field(init=False, repr=False, compare=False)
    _modal_shape_t_m: FloatArray = field(init=False, repr=False, compare=False)
    _modal_neg_rate_1_s: FloatArray = field(init=False, repr=False, compare=False)
    _modal_neg_inv_rate_s: FloatArray = field(init=False, repr=False, compare=False)
    _diagonal: bool = field(init=False, repr=False, compare=False)
    """All three matrices diagonal: the per-joint plain-float path of :func:`admittance_step`."""
    _joint_rate_1_s: tuple[float, ...] = field(init=False, repr=False, compare=False)  # D_ii / M_ii
    _joint_damping: tuple[float, ...] = field(init=False, repr=False, compare=False)  # D_ii
    _joint_stiffness: tuple[float, ...] = field(init=False, repr=False, compare=False)  # K_fb,ii

    def __post_init__(self) -> None:
        m_d, p_m = _matrix_field("m_d", self.m_d, definite=True)
        d_d, p_d = _matrix_field("d_d", self.d_d, definite=True)
        k_fb, p_k = _matrix_field("k_fb", self.k_fb, definite=False)
        problems = p_m + p_d + p_k
        gain = self.force_feedback_gain
        if not (isinstance(gain, int | float) and math.isfinite(gain) and gain >= 0.0):
            problems.append(f"force_feedback_gain: found {gain!r}; expected a finite number >= 0")
        if problems:
            raise ConfigError(problems)
        # Modal coordinates of M v_dot + D v = u: with D V = M V diag(rate) and V^T M V = I, the velocity
        # is v = V z and each z_i obeys z_i_dot + rate_i z_i = (V^T u)_i; z = V^T M v.
        chol = np.linalg.cholesky(m_d)
        chol_inv = np.linalg.inv(chol)
        rate, w = np.linalg.eigh(chol_inv @ d_d @ chol_inv.T)
        shape = chol_inv.T @ w
        for name, value in (
            ("m_d", m_d),
            ("d_d", d_d),
            ("k_fb", k_fb),
            ("force_feedback_gain", float(gain)),
            ("_modal_shape", shape),
            ("_modal_shape_t", np.ascontiguousarray(shape.T)),
            ("_modal_shape_t_m", shape.T @ m_d),
            ("_modal_neg_rate_1_s", -rate),
            ("_modal_neg_inv_rate_s", -1.0 / rate),
        ):
            if isinstance(value, np.ndarray):
                value.flags.writeable = False
            object.__setattr__(self, name, value)
        m_ii, d_ii, k_ii = np.diag(m_d), np.diag(d_d), np.diag(k_fb)
        object.__setattr__(self, "_diagonal", _is_diagonal(m_d) and _is_diagonal(d_d) and _is_diagonal(k_fb))
        object.__setattr__(self, "_joint_rate_1_s", tuple((d_ii / m_ii).tolist()))
        object.__setattr__(self, "_joint_damping", tuple(d_ii.tolist()))
        object.__setattr__(self, "_joint_stiffness", tuple(k_ii.tolist()))


@fast_frozen_init
@dataclass(frozen=True)
class AdmittanceState:
    """State of the admittance integrator: the desired joint angles sent to the servos and their rate.

    Fields: ``theta_d_rad`` (4,) rad, ``theta_d_dot_rad_s`` (4,) rad/s.
    """

    theta_d_rad: FloatArray
    theta_d_dot_rad_s: FloatArray


def admittance_state_at(theta_rad: FloatArray) -> AdmittanceState:
    """A state at rest at ``theta_rad`` (the start, and the return to nominal, method.md item 15)."""
    return AdmittanceState(np.array(theta_rad, dtype=np.float64), np.zeros(_N_JOINTS))


def admittance_step(
    state: AdmittanceState,
    theta_rad: FloatArray,
    theta0_rad: FloatArray,
    tau_ext_hat_nm: FloatArray,
    tip_jacobian: FloatArray,
    f_feedback_n: FloatArray,
    params: AdmittanceParams,
    dt_s: float,
) -> AdmittanceState:
    """Eq. (12) with (14): ``M_d theta_dd_d + D_d theta_dot_d = tau_hat + tau_fb + J^T (gain f)``, one step.

    Inputs:
        state: the previous desired angles and rates.
        theta_rad: measured joint angles (4,), rad (the recentering torque uses these).
        theta0_rad: the initial pose ``theta_H,0`` (4,), rad.
        tau_ext_hat_nm: the operator torque estimate of Eq. (13) (4,), N m.
        tip_jacobian: translational Jacobian of the tooltip at ``theta_rad`` (3, 4), m/rad, base frame.
        f_feedback_n: the control force observer's force (3,), N, in the UAM body (yaw) frame already
            mapped by the caller onto the haptic base axes.
        params: gains; dt_s: step length, s (any dt >= 0; see the module notes for stability).
    Output: the new state. The inputs are held over the step; the velocity is advanced exactly, the
    angle by the end-of-step velocity (module notes). Any non-finite input or state, or dt_s < 0: the
    desired angle is held and its rate set to zero. Hot-loop safe (no solves; a few 4-vector ops).
    """
    theta_d = state.theta_d_rad
    if not 0.0 <= dt_s < math.inf:
        held, zero = _hold(theta_d, theta_rad)
        return AdmittanceState(held, zero)
    if params._diagonal:
        return _admittance_step_diagonal(
            state, theta_rad, theta0_rad, tau_ext_hat_nm, tip_jacobian, f_feedback_n, params, dt_s
        )
    # (ndarray.dot is used over @ for speed on these tiny arrays; f.dot(J) is J^T f.)
    u = tau_ext_hat_nm - params.k_fb.dot(theta_rad - theta0_rad)
    u += params.force_feedback_gain * f_feedback_n.dot(tip_jacobian)
    x = params._modal_neg_rate_1_s * dt_s
    z = np.exp(x) * params._modal_shape_t_m.dot(state.theta_d_dot_rad_s)
    z += np.expm1(x) * params._modal_neg_inv_rate_s * params._modal_shape_t.dot(u)
    v_new: FloatArray = params._modal_shape.dot(z)
    theta_new = theta_d + dt_s * v_new
    # Every input reaches theta_new through element-wise ops or as the vector of a product, so a NaN or
    # inf anywhere makes it non-finite; the Jacobian is checked on its own because a BLAS may skip the
    # columns of a matrix whose vector entry is zero.
    if not math.isfinite(sum(theta_new.tolist()) + sum(tip_jacobian.ravel().tolist())):
        held, zero = _hold(theta_d, theta_rad)
        return AdmittanceState(held, zero)
    return AdmittanceState(theta_new, v_new)


def _admittance_step_diagonal(
    state: AdmittanceState,
    theta_rad: FloatArray,
    theta0_rad: FloatArray,
    tau_ext_hat_nm: FloatArray,
    tip_jacobian: FloatArray,
    f_feedback_n: FloatArray,
    params: AdmittanceParams,
    dt_s: float,
) -> AdmittanceState:
    """:func:`admittance_step` for diagonal M_d, D_d, K_fb: per joint, in plain floats.

    Joint i: ``u = tau_i - K_ii (theta_i - theta0_i) + gain (J^T f)_i``, then the exact velocity
    ``v = exp(-r h) v + (1 - exp(-r h)) / D_ii u`` with ``r = D_ii / M_ii``, and ``theta_d += h v``.
    Every input and state element enters a product or a sum on the way to theta_d (the Jacobian's through
    ``J^T f``, where 0 * inf is NaN), so one finite sum of the new angles checks them all.
    """
    out = admittance_step_diagonal_floats(
        float_list(state.theta_d_rad),
        float_list(state.theta_d_dot_rad_s),
        float_list(theta_rad),
        float_list(theta0_rad),
        float_list(tau_ext_hat_nm),
        float_list(tip_jacobian),
        float_list(f_feedback_n),
        params,
        dt_s,
    )
    if out is None:
        held, zero = _hold(state.theta_d_rad, theta_rad)
        return AdmittanceState(held, zero)
    d0, d1, d2, d3, w0, w1, w2, w3 = out
    return AdmittanceState(np.array([d0, d1, d2, d3]), np.array([w0, w1, w2, w3]))


def admittance_step_diagonal_floats(
    theta_d_rad: Sequence[float],
    theta_d_dot_rad_s: Sequence[float],
    theta_rad: Sequence[float],
    theta0_rad: Sequence[float],
    tau_ext_hat_nm: Sequence[float],
    tip_jacobian: Sequence[Sequence[float]],
    f_feedback_n: Sequence[float],
    params: AdmittanceParams,
    dt_s: float,
) -> tuple[float, float, float, float, float, float, float, float] | None:
    """Eq. (12) with (14) for diagonal gains, in plain floats: the arithmetic of :func:`admittance_step`'s
    per-joint path (``params._diagonal`` must be True; dt_s >= 0 and finite, checked by the caller).

    Inputs: the state (theta_d rad, its rate rad/s) and theta, theta0 (rad), tau_hat (N m) as 4-lists,
    the Jacobian rows (3x4, m/rad) and the force feedback (3, N), as :func:`admittance_step` takes them.
    Output: ``(theta_d (4), theta_d_dot (4))``, or None when an input or the state is not finite (the
    caller holds, see ``_hold``). Pure; for the hot loop.
    """
    # Unrolled over the four joints: a Python loop or comprehension costs more than the arithmetic.
    fx, fy, fz = f_feedback_n
    (ja0, ja1, ja2, ja3), (jb0, jb1, jb2, jb3), (jc0, jc1, jc2, jc3) = tip_jacobian
    t0, t1, t2, t3 = theta_rad
    s0, s1, s2, s3 = theta0_rad
    q0, q1, q2, q3 = tau_ext_hat_nm
    d0, d1, d2, d3 = theta_d_rad
    w0, w1, w2, w3 = theta_d_dot_rad_s
    k0, k1, k2, k3 = params._joint_stiffness
    r0, r1, r2, r3 = params._joint_rate_1_s
    b0, b1, b2, b3 = params._joint_damping
    g = params.force_feedback_gain
    # u = tau_hat + tau_fb + gain J^T f (held over the step)
    u0 = q0 - k0 * (t0 - s0) + g * (fx * ja0 + fy * jb0 + fz * jc0)
    u1 = q1 - k1 * (t1 - s1) + g * (fx * ja1 + fy * jb1 + fz * jc1)
    u2 = q2 - k2 * (t2 - s2) + g * (fx * ja2 + fy * jb2 + fz * jc2)
    u3 = q3 - k3 * (t3 - s3) + g * (fx * ja3 + fy * jb3 + fz * jc3)
    # exact velocity over the step, then the semi-implicit angle
    x0, x1, x2, x3 = r0 * dt_s, r1 * dt_s, r2 * dt_s, r3 * dt_s
    w0 = math.exp(-x0) * w0 - math.expm1(-x0) / b0 * u0
    w1 = math.exp(-x1) * w1 - math.expm1(-x1) / b1 * u1
    w2 = math.exp(-x2) * w2 - math.expm1(-x2) / b2 * u2
    w3 = math.exp(-x3) * w3 - math.expm1(-x3) / b3 * u3
    d0, d1, d2, d3 = d0 + dt_s * w0, d1 + dt_s * w1, d2 + dt_s * w2, d3 + dt_s * w3
    if not math.isfinite(d0 + d1 + d2 + d3):
        return None
    return d0, d1, d2, d3, w0, w1, w2, w3


# ------------------------------------------------------------------------------------------ gripper (15)


@dataclass(frozen=True)
class GripperParams:
    """Gains of the haptic gripper law Eq. (15) (Table I).

    Fields: ``k_d_g`` damping rate, 1/s; ``k_fb_g`` recentering stiffness, 1/s^2; ``k_tau`` torque to
    acceleration gain, rad/(s^2 N m). All positive and finite (ConfigError naming the field otherwise).
    """

    k_d_g: float
    k_fb_g: float
    k_tau: float

    def __post_init__(self) -> None:
        problems = [
            f"{name}: found {value!r}; expected a finite number > 0"
            for name, value in (("k_d_g", self.k_d_g), ("k_fb_g", self.k_fb_g), ("k_tau", self.k_tau))
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0.0)
        ]
        if problems:
            raise ConfigError(problems)


@fast_frozen_init
@dataclass(frozen=True)
class GripperState:
    """Desired gripper angle ``theta_g,d`` (rad) and its rate (rad/s)."""

    theta_g_d_rad: float
    theta_g_d_dot_rad_s: float


def gripper_step(
    state: GripperState,
    theta_g_rad: float,
    theta_g0_rad: float,
    tau_g_nm: float,
    params: GripperParams,
    dt_s: float,
) -> GripperState:
    """Eq. (15): ``theta_dd_g,d = -k_d,g theta_dot_g,d - k_fb,g (theta_g - theta_g(t0)) + k_tau tau_g``.

    Inputs: measured gripper angle ``theta_g_rad`` and its initial value ``theta_g0_rad`` (rad), the
    gripper joint torque ``tau_g_nm`` (N m, the operator's squeeze as seen by the servo), gains, step s.
    Same discretisation as Eq. (12) (module notes): inputs held, exact velocity, semi-implicit angle.
    Non-finite input or state, or dt_s < 0: hold the desired angle, zero rate. No range clamp here (the
    safety filter clamps the goal to the gripper limits; :func:`gripper_anti_windup` feeds the clamp back).
    Hot-loop safe (plain floats).
    """
    theta, rate = gripper_step_floats(
        state.theta_g_d_rad, state.theta_g_d_dot_rad_s, theta_g_rad, theta_g0_rad, tau_g_nm, params, dt_s
    )
    return GripperState(theta, rate)


def gripper_step_floats(
    theta_g_d_rad: float,
    theta_g_d_dot_rad_s: float,
    theta_g_rad: float,
    theta_g0_rad: float,
    tau_g_nm: float,
    params: GripperParams,
    dt_s: float,
) -> tuple[float, float]:
    """Eq. (15) as :func:`gripper_step`, on the state's two floats: returns the new ``(theta_g,d rad,
    its rate rad/s)`` (the hold on a non-finite input included). Hot-loop form."""
    theta_d = theta_g_d_rad
    v = theta_g_d_dot_rad_s
    if not (0.0 <= dt_s < math.inf and math.isfinite(theta_d + v + theta_g_rad + theta_g0_rad + tau_g_nm)):
        held = theta_d if math.isfinite(theta_d) else theta_g_rad
        return held, 0.0
    accel = -params.k_fb_g * (theta_g_rad - theta_g0_rad) + params.k_tau * tau_g_nm
    x = params.k_d_g * dt_s
    v_new = math.exp(-x) * v - math.expm1(-x) / params.k_d_g * accel
    return theta_d + dt_s * v_new, v_new


# ------------------------------------------------------------------------------------------- anti-windup


def anti_windup_floats(
    theta_d_rad: float, rate_rad_s: float, goal_rad: float, last_goal_rad: float, dt_s: float
) -> tuple[float, float]:
    """Back-calculation of one joint's law state onto the goal the safety filter let through.

    The laws (12), (15) and (18) integrate their own state ``theta_d``; the safety filter
    (:func:`teleopd.safety.safe_haptic_goal`) then clamps the goal sent to the servo to the joint limits
    and to a rate limit. Without feedback of the clamp the state winds up beyond the goal (a squeeze held
    against the gripper limit drove theta_g,d to 22 rad in 4 s, and the goal stayed at the limit for 3.8 s
    after release while the state unwound). Decision: after the clamp the state takes the clamped goal,
    and its rate is limited, in the direction the clamp acted, to the rate the goal actually moved this
    tick, ``(goal - last_goal) / dt`` (zero at a joint limit, the slew rate while rate-limited), and never
    reversed by it: the law then continues from what the servo was told, as if it had reached the limit
    itself. An unclamped joint (``theta_d == goal``) is returned as is, bit for bit.

    Inputs: the law's new state (angle rad, rate rad/s) before the clamp, the clamped goal and the
    previous goal (rad), the step (s; a non-positive or non-finite dt counts as no motion of the goal).
    A non-finite state becomes the goal at rest. Returns ``(theta_d, rate)``. Pure; hot-loop form.
    """
    if theta_d_rad == goal_rad:
        return theta_d_rad, rate_rad_s
    if not math.isfinite(theta_d_rad + rate_rad_s):
        return goal_rad, 0.0
    moved = (goal_rad - last_goal_rad) / dt_s if 0.0 < dt_s < math.inf else 0.0
    if theta_d_rad > goal_rad:  # clamped from above: the rate may not exceed the goal's (nor 0)
        cap = moved if moved > 0.0 else 0.0
        return goal_rad, (cap if rate_rad_s > cap else rate_rad_s)
    cap = moved if moved < 0.0 else 0.0  # clamped from below
    return goal_rad, (cap if rate_rad_s < cap else rate_rad_s)


def admittance_anti_windup(
    state: AdmittanceState, goal_rad: FloatArray, last_goal_rad: FloatArray, dt_s: float
) -> AdmittanceState:
    """:func:`anti_windup_floats` per joint on the state of (12) or (18): the state after the safety filter's
    clamp of ``goal_rad`` (4,) rad from ``last_goal_rad`` (4,) rad over ``dt_s``. Hot-loop safe."""
    out = [
        anti_windup_floats(d, w, g, last, dt_s)
        for d, w, g, last in zip(
            float_list(state.theta_d_rad),
            float_list(state.theta_d_dot_rad_s),
            float_list(goal_rad),
            float_list(last_goal_rad),
            strict=True,
        )
    ]
    return AdmittanceState(np.array([d for d, _ in out]), np.array([w for _, w in out]))


def gripper_anti_windup(
    state: GripperState, goal_rad: float, last_goal_rad: float, dt_s: float
) -> GripperState:
    """:func:`anti_windup_floats` on the state of (15): the state after the safety filter's clamp of the
    gripper goal (rad) from ``last_goal_rad`` (rad) over ``dt_s``. Hot-loop safe."""
    theta, rate = anti_windup_floats(
        state.theta_g_d_rad, state.theta_g_d_dot_rad_s, goal_rad, last_goal_rad, dt_s
    )
    return GripperState(theta, rate)


# -------------------------------------------------------------------------------- haptic recovery (18)


@dataclass(frozen=True)
class HapticRecoveryParams:
    """Eq. (18)'s gain ``K_recovery`` (4, 4), 1/s, symmetric positive definite (Table I), and a lead bound.

    The loop closed through the servo (theta following theta_d) is stable for dt K_recovery < 2
    (largest eigenvalue); the paper's 15 1/s at 10 ms gives 0.15.

    ``max_lead_rad`` (rad, > 0; inf: no bound, the paper's law as printed): after each step, every joint's
    ``theta_d`` is kept within ``max_lead_rad`` of the measured ``theta`` (not the paper's; decision). Eq.
    (18) drives the goal from the *measured* pose, so while a hand holds the device still the goal runs on
    at ``K_recovery |theta - theta0|`` until the joint limits (up to the goal rate limit, 4 rad/s), and the
    servo pulls ever harder; let go, the device swings to that far goal. With the bound the lead stops
    growing at ``max_lead_rad``; while the device follows its goal the lead is the servo's tracking error,
    below the bound, and the law is the paper's bit for bit. Config ``haptic.recovery_max_lead_rad``.
    Raises ConfigError naming the field for a bad gain or bound.
    """

    k_recovery: FloatArray
    max_lead_rad: float = math.inf
    _diagonal: bool = field(init=False, repr=False, compare=False)
    """K_recovery diagonal: the per-joint plain-float path of :func:`haptic_recovery_step`."""
    _joint_gain_1_s: tuple[float, ...] = field(init=False, repr=False, compare=False)  # K_recovery,ii

    def __post_init__(self) -> None:
        k, problems = _matrix_field("k_recovery", self.k_recovery, definite=True)
        lead = self.max_lead_rad
        if not (isinstance(lead, int | float) and lead > 0.0):  # (NaN fails the comparison)
            problems.append(f"max_lead_rad: found {lead!r}; expected a number > 0 (inf: no bound)")
        if problems:
            raise ConfigError(problems)
        object.__setattr__(self, "k_recovery", k)
        object.__setattr__(self, "max_lead_rad", float(lead))
        object.__setattr__(self, "_diagonal", _is_diagonal(k))
        object.__setattr__(self, "_joint_gain_1_s", tuple(np.diag(k).tolist()))


def haptic_recovery_step(
    state: AdmittanceState,
    theta_rad: FloatArray,
    theta0_rad: FloatArray,
    params: HapticRecoveryParams,
    dt_s: float,
) -> AdmittanceState:
    """Eq. (18): ``theta_dot_d = -K_recovery (theta - theta0)``; ``theta_d`` integrates it over the step.

    Inputs: the admittance state (continued, so switching in and out of recovery does not jump), the
    measured angles ``theta_rad`` (4,) rad, the initial pose ``theta0_rad`` (4,) rad, gains, step s.
    The rate is held over the step (it depends on the measured angle only), so
    ``theta_d += dt theta_dot_d`` is exact for the sampled input. Then each joint's ``theta_d`` is clipped
    to ``theta +- params.max_lead_rad`` (see :class:`HapticRecoveryParams`), and a clipped joint's rate is
    set to zero (its goal rests at the bound and moves only with theta); an unclipped joint is the law as
    printed, bit for bit. Non-finite input or state, or dt_s < 0: hold the desired angle, zero rate.
    Hot-loop safe.
    """
    theta_d = state.theta_d_rad
    if not 0.0 <= dt_s < math.inf:
        held, zero = _hold(theta_d, theta_rad)
        return AdmittanceState(held, zero)
    if params._diagonal:
        out = haptic_recovery_step_diagonal_floats(
            float_list(theta_d), float_list(theta_rad), float_list(theta0_rad), params, dt_s
        )
        if out is None:
            held, zero = _hold(theta_d, theta_rad)
            return AdmittanceState(held, zero)
        d0, d1, d2, d3, v0, v1, v2, v3 = out
        return AdmittanceState(np.array([d0, d1, d2, d3]), np.array([v0, v1, v2, v3]))
    v_new: FloatArray = -params.k_recovery.dot(theta_rad - theta0_rad)
    theta_new = theta_d + dt_s * v_new
    if not math.isfinite(sum(theta_new.tolist())):
        held, zero = _hold(theta_d, theta_rad)
        return AdmittanceState(held, zero)
    lead = params.max_lead_rad
    bounded = np.minimum(np.maximum(theta_new, theta_rad - lead), theta_rad + lead)
    v_new = np.where(bounded == theta_new, v_new, 0.0)
    return AdmittanceState(bounded, v_new)


def haptic_recovery_step_diagonal_floats(
    theta_d_rad: Sequence[float],
    theta_rad: Sequence[float],
    theta0_rad: Sequence[float],
    params: HapticRecoveryParams,
    dt_s: float,
) -> tuple[float, float, float, float, float, float, float, float] | None:
    """Eq. (18) for a diagonal K_recovery, in plain floats: the arithmetic of
    :func:`haptic_recovery_step`'s per-joint path (``params._diagonal`` must be True; dt_s >= 0 and
    finite, checked by the caller). Inputs are 4-lists (rad). Output: ``(theta_d (4) rad, theta_d_dot
    (4) rad/s)``, or None when not finite (the caller holds). The lead bound ``params.max_lead_rad`` as
    there (a bounded joint's rate is zero). Pure; for the hot loop.
    """
    # Per joint in plain floats, unrolled over the four joints.
    k0, k1, k2, k3 = params._joint_gain_1_s
    t0, t1, t2, t3 = theta_rad
    s0, s1, s2, s3 = theta0_rad
    v0, v1, v2, v3 = -(k0 * (t0 - s0)), -(k1 * (t1 - s1)), -(k2 * (t2 - s2)), -(k3 * (t3 - s3))
    d0, d1, d2, d3 = theta_d_rad
    d0, d1, d2, d3 = d0 + dt_s * v0, d1 + dt_s * v1, d2 + dt_s * v2, d3 + dt_s * v3
    if not math.isfinite(d0 + d1 + d2 + d3):
        return None
    lead = params.max_lead_rad
    if lead < math.inf:  # |theta_d - theta| <= lead per joint; a bounded joint rests there (rate zero)
        b0, b1 = _clip(d0, t0 - lead, t0 + lead), _clip(d1, t1 - lead, t1 + lead)
        b2, b3 = _clip(d2, t2 - lead, t2 + lead), _clip(d3, t3 - lead, t3 + lead)
        if b0 != d0 or b1 != d1 or b2 != d2 or b3 != d3:
            v0, v1 = (v0 if b0 == d0 else 0.0), (v1 if b1 == d1 else 0.0)
            v2, v3 = (v2 if b2 == d2 else 0.0), (v3 if b3 == d3 else 0.0)
            d0, d1, d2, d3 = b0, b1, b2, b3
    return d0, d1, d2, d3, v0, v1, v2, v3
