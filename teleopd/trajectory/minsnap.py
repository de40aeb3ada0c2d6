"""Minimum-snap recovery trajectory, Eq. (17).

At the detection instant t_e, with ``p_e = p_c(t_e)`` and ``v_e = v(t_e)``, each axis of W gets a
7th-order polynomial ``p(tau) = sum_i c_i tau^i``, ``tau = t - t_e``, that minimises
``integral_0^T ||p''''(tau)||^2 dtau`` subject to ``p(0) = p_e``, ``p'(0) = v_e``, ``p(T) = p_e``,
``p'(T) = p''(T) = p'''(T) = 0``.

It is solved as an equality-constrained QP through its KKT system. For conditioning the unknowns are
the scaled coefficients ``d_i = c_i T^i`` of the polynomial in ``s = tau / T`` on [0, 1]: there the
snap Hessian and the constraint matrix do not depend on T at all (only the right-hand side does,
through ``v_e T``), and the cost in tau is ``T^-7 d^T H_s d``. The three axes share the KKT matrix
and are solved together.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from teleopd.types import FloatArray

__all__ = ["MinSnapTrajectory", "min_snap_trajectory"]

_N_COEFF = 8
_N_CONSTRAINTS = 6


def _falling(i: int, k: int) -> float:
    """i (i-1) ... (i-k+1): the factor of the k-th derivative of s^i."""
    out = 1.0
    for j in range(k):
        out *= i - j
    return out


def _snap_hessian_unit() -> FloatArray:
    """Hessian (times 1/2) of integral_0^1 (d^4 p / ds^4)^2 ds in the coefficients d_0..d_7."""
    h = np.zeros((_N_COEFF, _N_COEFF))
    for i in range(4, _N_COEFF):
        for j in range(4, _N_COEFF):
            h[i, j] = _falling(i, 4) * _falling(j, 4) / (i + j - 7)
    return h


def _constraint_matrix_unit() -> FloatArray:
    """Rows: p(0), p'(0), p(1), p'(1), p''(1), p'''(1), all in s, as linear maps of d_0..d_7."""
    a = np.zeros((_N_CONSTRAINTS, _N_COEFF))
    a[0, 0] = 1.0
    a[1, 1] = 1.0
    for k in range(4):
        for i in range(_N_COEFF):
            a[2 + k, i] = _falling(i, k)
    return a


_H_UNIT = _snap_hessian_unit()
_A_UNIT = _constraint_matrix_unit()
_KKT = np.block([[2.0 * _H_UNIT, _A_UNIT.T], [_A_UNIT, np.zeros((_N_CONSTRAINTS, _N_CONSTRAINTS))]])
_H_UNIT.flags.writeable = False
_A_UNIT.flags.writeable = False
_KKT.flags.writeable = False


@dataclass(frozen=True)
class MinSnapTrajectory:
    """A recovery trajectory of Eq. (17).

    coefficients: (8, 3) ascending c_0..c_7 per axis (columns x, y, z of W) in ``tau = t - t_e``, s;
    so ``p(tau) = sum_i coefficients[i] tau^i`` in m. duration_s: T_e, s, > 0.
    """

    coefficients: FloatArray
    duration_s: float
    _pva: FloatArray = field(init=False, repr=False, compare=False)
    """(8, 9): [c | c' | c''] in ascending powers of tau, so ``[p, v, a] = [1, tau, ..., tau^7] @ _pva``."""

    def __post_init__(self) -> None:
        c = np.array(self.coefficients, dtype=np.float64)
        if c.shape != (_N_COEFF, 3) or not np.all(np.isfinite(c)):
            raise ValueError(f"MinSnapTrajectory: coefficients must be a finite (8, 3) array, found {c!r}")
        if not (math.isfinite(self.duration_s) and self.duration_s > 0.0):
            raise ValueError(
                f"MinSnapTrajectory: duration_s must be finite and > 0, found {self.duration_s!r}"
            )
        c.flags.writeable = False
        object.__setattr__(self, "coefficients", c)
        # Coefficients of the first and second derivatives in the same powers tau^0..tau^7 (zero-padded):
        # p' = sum_j (j + 1) c_(j+1) tau^j, p'' = sum_j (j + 2) (j + 1) c_(j+2) tau^j.
        pva = np.zeros((_N_COEFF, 9))
        pva[:, 0:3] = c
        for j in range(_N_COEFF - 1):
            pva[j, 3:6] = (j + 1) * c[j + 1]
        for j in range(_N_COEFF - 2):
            pva[j, 6:9] = (j + 2) * (j + 1) * c[j + 2]
        pva.flags.writeable = False
        object.__setattr__(self, "_pva", pva)

    def evaluate(self, tau_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """Desired position, velocity and acceleration at ``tau_s`` s after t_e, all (3,) in W.

        Returns ``(p_m, v_m_s, a_m_s2)``. tau is clipped to [0, duration_s]: before the start it gives
        the start state, after the end it holds the end state (p_e at rest). A NaN tau raises
        ValueError (the caller's clock never produces one). Safe in the hot loop (one small product, no
        solves; about 3 us).
        """
        if math.isnan(tau_s):
            raise ValueError("MinSnapTrajectory.evaluate: tau_s is NaN")
        tau = 0.0 if tau_s < 0.0 else self.duration_s if tau_s > self.duration_s else float(tau_s)
        t2 = tau * tau
        t3 = t2 * tau
        t4 = t3 * tau
        t5 = t4 * tau
        t6 = t5 * tau
        # One (8,) @ (8, 9) product gives p, v and a (the derivative coefficients are precomputed).
        pva = np.array([1.0, tau, t2, t3, t4, t5, t6, t6 * tau]).dot(self._pva)
        return pva[0:3], pva[3:6], pva[6:9]


def min_snap_trajectory(p_e_m: FloatArray, v_e_m_s: FloatArray, duration_s: float) -> MinSnapTrajectory:
    """Eq. (17): the minimum-snap trajectory from ``(p_e, v_e)`` back to ``p_e`` at rest after T_e.

    Inputs: ``p_e_m`` (3,) position at detection, m in W; ``v_e_m_s`` (3,) velocity at detection, m/s
    in W; ``duration_s`` T_e, s, finite and > 0. Output: :class:`MinSnapTrajectory`.
    Invalid input (non-finite values, wrong shape, duration <= 0) raises ValueError naming it; the
    caller guards. Called once per detection: a 14x14 linear solve, a few tens of microseconds.
    """
    p_e = np.array(p_e_m, dtype=np.float64)
    v_e = np.array(v_e_m_s, dtype=np.float64)
    problems = []
    if p_e.shape != (3,) or not np.all(np.isfinite(p_e)):
        problems.append(f"p_e_m must be a finite (3,) vector, found {p_e_m!r}")
    if v_e.shape != (3,) or not np.all(np.isfinite(v_e)):
        problems.append(f"v_e_m_s must be a finite (3,) vector, found {v_e_m_s!r}")
    numeric = isinstance(duration_s, (int, float, np.integer, np.floating)) and not isinstance(
        duration_s, bool
    )
    if not numeric or not math.isfinite(duration_s) or duration_s <= 0.0:
        problems.append(f"duration_s must be finite and > 0, found {duration_s!r}")
    if problems:
        raise ValueError("min_snap_trajectory: " + "; ".join(problems))
    t = float(duration_s)
    rhs = np.zeros((_N_COEFF + _N_CONSTRAINTS, 3))
    rhs[_N_COEFF + 0] = p_e
    rhs[_N_COEFF + 1] = v_e * t
    rhs[_N_COEFF + 2] = p_e
    d = np.linalg.solve(_KKT, rhs)[:_N_COEFF]
    scale = t ** -np.arange(_N_COEFF, dtype=np.float64)
    return MinSnapTrajectory(coefficients=d * scale[:, None], duration_s=t)
