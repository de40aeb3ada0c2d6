"""External force observer, Eq. (10), discretised exactly.

Continuous law (method.md item 7), all vectors in W::

    zeta_dot = -(1/nu) Gamma_zeta (zeta - v)
    chi_dot  = -(1/nu) Gamma_chi  (chi - u_c / m^)
    f^       = -(m^/nu) Gamma_zeta (zeta - v) + m^ g^ e3 - m^ chi

with ``zeta(t0) = v(t0)`` (the typo decision) and ``chi(t0) = g^ e3``. For the point-mass model
``m a = -m g e3 + u_c + f`` and ``Gamma_zeta = Gamma_chi = Gamma`` this gives exactly
``f^_dot = (1/nu) Gamma (f - f^)``: a first-order low-pass of the true force with time constants
``nu / eig(Gamma)`` (0.9 s for the control instance, 0.2 s for the detection instance, Gamma = I).

Discretisation (exact at the samples, for any dt):

* ``u_c`` is the applied thrust; the autopilot holds it between commands, so it is zero-order held:
  the ``u_c_n`` passed to a step is the thrust that acted over the interval that ends at this
  sample (the thrust commanded at the previous tick, with the attitude measured now).
* the velocity is continuous (the integral of a piecewise-constant acceleration), so it is
  first-order held: linear between the previous and the current sample. A zero-order hold on the
  velocity would bias the estimate during a velocity ramp by ``+-Gamma dt / (2 nu)`` (1 % at
  nu = 0.2, 250 Hz); the first-order hold removes that, and with it the observer reproduces the
  continuous one at the samples whenever the acceleration is constant over each interval.

Order: update, then output. A step propagates (zeta, chi) from the previous sample to this one and
then forms f^ from the new state and the current velocity, so the estimate has no one-tick lag.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from teleopd.errors import ConfigError
from teleopd.types import FloatArray, fast_frozen_init, float_list

__all__ = [
    "ForceObserverParams",
    "ForceObserverState",
    "force_observer_estimate",
    "force_observer_init",
    "force_observer_step",
    "force_observer_step_floats",
]


def _spd_matrix(value: object, name: str, problems: list[str]) -> FloatArray:
    try:
        mat = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        problems.append(f"{name}: found {value!r}, expected a symmetric positive definite 3x3 matrix")
        return np.eye(3)
    if mat.shape != (3, 3):
        problems.append(f"{name}: found shape {mat.shape}, expected (3, 3)")
        return np.eye(3)
    if not np.all(np.isfinite(mat)):
        problems.append(f"{name}: found non-finite values {mat.tolist()}, expected finite numbers")
        return np.eye(3)
    if not np.allclose(mat, mat.T, rtol=0.0, atol=1e-12 * max(1.0, float(np.max(np.abs(mat))))):
        problems.append(f"{name}: found a non-symmetric matrix {mat.tolist()}, expected symmetric")
        return np.eye(3)
    eig_min = float(np.min(np.linalg.eigvalsh(mat)))
    if eig_min <= 0.0:
        problems.append(f"{name}: smallest eigenvalue is {eig_min:.6g}, expected positive definite")
    mat.flags.writeable = False
    return mat


def _scalar(value: float, name: str, problems: list[str]) -> None:
    numeric = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
    if not numeric or not math.isfinite(value) or value <= 0.0:
        problems.append(f"{name}: found {value!r}, expected a finite number > 0")


def _rows(mat: FloatArray) -> tuple[tuple[float, float, float], ...]:
    return tuple((float(r[0]), float(r[1]), float(r[2])) for r in mat)


@dataclass(frozen=True)
class ForceObserverParams:
    """Params of the force observer, Eq. (10).

    nu: the observer's time scale, dimensionless, 0 < nu < 1 (paper: 0.90 control, 0.20 detection).
    gamma_zeta, gamma_chi: (3,3) gains, symmetric positive definite (paper: identity).
    mass_kg: nominal total mass m^, kg, > 0 (paper 2.50). gravity_m_s2: nominal g^, m/s^2, > 0 (9.81).

    The eigen-decompositions of ``Gamma / nu`` are precomputed here, so a step costs three
    exponentials per filter and, for non-diagonal gains, seven 3x3 products in the eigenbases.
    """

    nu: float
    gamma_zeta: FloatArray
    gamma_chi: FloatArray
    mass_kg: float
    gravity_m_s2: float
    # Precomputed for the step (plain-float tuples are cheaper than numpy at 3x3):
    _diagonal: bool = field(init=False, repr=False, compare=False)
    _rate_zeta_t: tuple[float, ...] = field(init=False, repr=False, compare=False)  # eig(Gamma_zeta)/nu
    _rate_chi_t: tuple[float, ...] = field(init=False, repr=False, compare=False)  # eig(Gamma_chi)/nu
    _basis_zeta_t: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)
    _basis_chi_t: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)
    _gain_out: FloatArray = field(init=False, repr=False, compare=False)  # (m^/nu) Gamma_zeta
    _gain_out_rows: tuple[tuple[float, float, float], ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        problems: list[str] = []
        numeric = isinstance(self.nu, (int, float, np.integer, np.floating)) and not isinstance(self.nu, bool)
        if not numeric or not (0.0 < self.nu < 1.0):
            problems.append(f"nu: found {self.nu!r}, expected 0 < nu < 1")
        g_zeta = _spd_matrix(self.gamma_zeta, "gamma_zeta", problems)
        g_chi = _spd_matrix(self.gamma_chi, "gamma_chi", problems)
        _scalar(self.mass_kg, "mass_kg", problems)
        _scalar(self.gravity_m_s2, "gravity_m_s2", problems)
        if problems:
            raise ConfigError(problems)
        diagonal = bool(
            np.all(g_zeta == np.diag(np.diag(g_zeta))) and np.all(g_chi == np.diag(np.diag(g_chi)))
        )
        if diagonal:
            rate_zeta, basis_zeta = np.diag(g_zeta) / self.nu, np.eye(3)
            rate_chi, basis_chi = np.diag(g_chi) / self.nu, np.eye(3)
        else:
            lam_zeta, basis_zeta = np.linalg.eigh(g_zeta)
            lam_chi, basis_chi = np.linalg.eigh(g_chi)
            rate_zeta, rate_chi = lam_zeta / self.nu, lam_chi / self.nu
        gain_out = (self.mass_kg / self.nu) * g_zeta
        gain_out.flags.writeable = False
        object.__setattr__(self, "gamma_zeta", g_zeta)
        object.__setattr__(self, "gamma_chi", g_chi)
        object.__setattr__(self, "_diagonal", diagonal)
        object.__setattr__(self, "_rate_zeta_t", tuple(rate_zeta.tolist()))
        object.__setattr__(self, "_rate_chi_t", tuple(rate_chi.tolist()))
        object.__setattr__(self, "_basis_zeta_t", _rows(basis_zeta))
        object.__setattr__(self, "_basis_chi_t", _rows(basis_chi))
        object.__setattr__(self, "_gain_out", gain_out)
        object.__setattr__(self, "_gain_out_rows", _rows(gain_out))


@fast_frozen_init
@dataclass(frozen=True)
class ForceObserverState:
    """State of the observer (10), in W.

    zeta_m_s: (3,) filtered velocity, m/s. chi_m_s2: (3,) filtered ``u_c / m^``, m/s^2.
    v_prev_m_s: (3,) the velocity at the last valid sample (the start of the first-order hold, and
    the velocity the last estimate was formed with). skipped_s: time since the last valid sample
    that has not been integrated yet, s (> 0 only after invalid samples; the next valid step bridges
    the whole gap).
    """

    zeta_m_s: FloatArray
    chi_m_s2: FloatArray
    v_prev_m_s: FloatArray
    skipped_s: float = 0.0


def force_observer_init(v0_m_s: FloatArray, params: ForceObserverParams) -> ForceObserverState:
    """Initial state: ``zeta = v(t0)`` (method.md typo decision), ``chi = g^ e3`` (hover).

    Input: ``v0_m_s`` (3,) the velocity at t0 in W, m/s; it must be finite (ValueError otherwise: the
    caller starts the observer only from a valid sample). The initial estimate is zero. Not for the
    hot loop (called once per start).
    """
    v0 = np.array(v0_m_s, dtype=np.float64)
    if v0.shape != (3,) or not np.all(np.isfinite(v0)):
        raise ValueError(f"force_observer_init: v0_m_s must be a finite (3,) vector, found {v0_m_s!r}")
    return ForceObserverState(
        zeta_m_s=v0.copy(), chi_m_s2=np.array([0.0, 0.0, params.gravity_m_s2]), v_prev_m_s=v0
    )


def force_observer_estimate(state: ForceObserverState, params: ForceObserverParams) -> FloatArray:
    """The estimate the state stands for: ``f^ = -(m^/nu) Gamma_zeta (zeta - v_prev) + m^ g^ e3 - m^ chi``.

    Output: (3,) N in W; equals the estimate returned by the step that produced ``state``. Safe in the
    hot loop.
    """
    f: FloatArray = (
        -(params._gain_out @ (state.zeta_m_s - state.v_prev_m_s)) - params.mass_kg * state.chi_m_s2
    )
    f[2] += params.mass_kg * params.gravity_m_s2
    return f


def force_observer_step(
    state: ForceObserverState,
    v_m_s: FloatArray,
    u_c_n: FloatArray,
    params: ForceObserverParams,
    dt_s: float,
) -> tuple[ForceObserverState, FloatArray]:
    """One exact step of Eq. (10): propagate over ``dt_s`` (plus any skipped time), then output.

    Inputs: ``v_m_s`` (3,) the velocity of the centre of mass at this sample, m/s in W; ``u_c_n`` (3,)
    the APPLIED thrust vector that acted over the interval ending now, N in W (from the measured
    attitude and the commanded thrust, :func:`teleopd.control.uam.applied_thrust_vector`; not u_c,d);
    ``dt_s`` the time since the previous call, s.

    Output: ``(new_state, f_hat_world_n)``, the estimate (3,) in N, in W.

    Invalid input (any non-finite v or u, or dt_s not finite and > 0): nothing is integrated; the
    returned state equals the input state except that a finite positive ``dt_s`` is added to
    ``skipped_s``, and the returned estimate is the previous one (``force_observer_estimate(state)``).
    The caller knows the input was invalid (it holds it) and flags the estimate as held;
    ``new_state.skipped_s > 0`` also says so. The next valid step integrates over ``skipped_s + dt_s``,
    holding its ``u_c_n`` over the gap and interpolating the velocity linearly across it.

    Safe in the hot loop: about 10 us with diagonal gains, 22 us with full ones (2-core dev VM). The
    arithmetic is :func:`force_observer_step_floats` (the control core calls that form directly).
    """
    vx, vy, vz = float_list(v_m_s)
    ux, uy, uz = float_list(u_c_n)
    out = force_observer_step_floats(
        state.zeta_m_s.tolist(),
        state.chi_m_s2.tolist(),
        state.v_prev_m_s.tolist(),
        state.skipped_s,
        vx,
        vy,
        vz,
        ux,
        uy,
        uz,
        params,
        dt_s,
    )
    if out is None:
        skipped = state.skipped_s + dt_s if (math.isfinite(dt_s) and dt_s > 0.0) else state.skipped_s
        held = ForceObserverState(state.zeta_m_s, state.chi_m_s2, state.v_prev_m_s, skipped)
        return held, force_observer_estimate(state, params)
    z0, z1, z2, c0, c1, c2, f0, f1, f2 = out
    new_state = ForceObserverState(np.array([z0, z1, z2]), np.array([c0, c1, c2]), np.array([vx, vy, vz]))
    return new_state, np.array([f0, f1, f2])


def force_observer_step_floats(
    zeta_m_s: Sequence[float],
    chi_m_s2: Sequence[float],
    v_prev_m_s: Sequence[float],
    skipped_s: float,
    vx: float,
    vy: float,
    vz: float,
    ux: float,
    uy: float,
    uz: float,
    params: ForceObserverParams,
    dt_s: float,
) -> tuple[float, float, float, float, float, float, float, float, float] | None:
    """Eq. (10), one exact step, in plain floats: the arithmetic of :func:`force_observer_step`.

    Inputs: the state's ``zeta`` (m/s), ``chi`` (m/s^2) and ``v_prev`` (m/s) as 3-lists and its
    ``skipped_s``; this sample's velocity ``v`` (m/s) and applied thrust ``u_c`` (N), W; the step dt_s.
    Output: ``(zeta_x, zeta_y, zeta_z, chi_x, chi_y, chi_z, f_x, f_y, f_z)``, the new state (whose
    ``v_prev`` is this ``v`` and ``skipped_s`` zero) and the estimate f^ (N, W); or None when an input
    is not finite or dt_s is not finite and > 0 (the caller then holds the state, as
    :func:`force_observer_step` documents). Pure; for the hot loop (no allocation but the result).
    """
    # One sum: NaN or inf anywhere makes it non-finite (so does an overflow of absurdly large values,
    # which are rejected with them: integrating them would poison the state).
    if not (math.isfinite(vx + vy + vz + ux + uy + uz) and math.isfinite(dt_s) and dt_s > 0.0):
        return None
    h = skipped_s + dt_s
    m = params.mass_kg
    z0, z1, z2 = zeta_m_s
    c0, c1, c2 = chi_m_s2
    w0, w1, w2 = v_prev_m_s
    um0, um1, um2 = ux / m, uy / m, uz / m
    e0, e1, e2 = c0 - um0, c1 - um1, c2 - um2  # chi - u_c / m^
    rz0, rz1, rz2 = params._rate_zeta_t
    rc0, rc1, rc2 = params._rate_chi_t
    if params._diagonal:
        # The channels are decoupled in W itself. First-order hold on v (module notes):
        # zeta(h) = a zeta0 + (g - a) v0 + (1 - g) v1, a = exp(-x), g = (1 - a) / x, x = rate h.
        x = rz0 * h
        a, g = math.exp(-x), -math.expm1(-x) / x
        z0 = a * z0 + (g - a) * w0 + (1.0 - g) * vx
        x = rz1 * h
        a, g = math.exp(-x), -math.expm1(-x) / x
        z1 = a * z1 + (g - a) * w1 + (1.0 - g) * vy
        x = rz2 * h
        a, g = math.exp(-x), -math.expm1(-x) / x
        z2 = a * z2 + (g - a) * w2 + (1.0 - g) * vz
        e0 *= math.exp(-rc0 * h)
        e1 *= math.exp(-rc1 * h)
        e2 *= math.exp(-rc2 * h)
        (k0, _, _), (_, k1, _), (_, _, k2) = params._gain_out_rows
        f0, f1, f2 = k0 * (z0 - vx), k1 * (z1 - vy), k2 * (z2 - vz)
    else:
        # Work in the eigenbases of Gamma_zeta and Gamma_chi, where the channels decouple.
        bz, bc = params._basis_zeta_t, params._basis_chi_t
        zeta_e, v0_e, v1_e = _mtv(bz, [z0, z1, z2]), _mtv(bz, [w0, w1, w2]), _mtv(bz, [vx, vy, vz])
        chi_e = _mtv(bc, [e0, e1, e2])
        for i, (r_zeta, r_chi) in enumerate(((rz0, rc0), (rz1, rc1), (rz2, rc2))):
            x = r_zeta * h
            a, g = math.exp(-x), -math.expm1(-x) / x
            zeta_e[i] = a * zeta_e[i] + (g - a) * v0_e[i] + (1.0 - g) * v1_e[i]
            chi_e[i] *= math.exp(-r_chi * h)
        z0, z1, z2 = _mv(bz, zeta_e)
        e0, e1, e2 = _mv(bc, chi_e)
        f0, f1, f2 = _mv(params._gain_out_rows, [z0 - vx, z1 - vy, z2 - vz])
    c0, c1, c2 = um0 + e0, um1 + e1, um2 + e2
    return z0, z1, z2, c0, c1, c2, -f0 - m * c0, -f1 - m * c1, -f2 - m * c2 + m * params.gravity_m_s2


def _mv(rows: tuple[tuple[float, float, float], ...], x: list[float]) -> list[float]:
    """rows @ x for a 3x3 matrix given as row tuples (plain floats: cheaper than numpy at this size)."""
    return [r[0] * x[0] + r[1] * x[1] + r[2] * x[2] for r in rows]


def _mtv(rows: tuple[tuple[float, float, float], ...], x: list[float]) -> list[float]:
    """rows.T @ x for a 3x3 matrix given as row tuples."""
    r0, r1, r2 = rows
    return [r0[j] * x[0] + r1[j] * x[1] + r2[j] * x[2] for j in range(3)]
