"""Position and velocity of the UAM from motion-capture positions: a constant-velocity Kalman filter.

Per axis the state is [p, v] with white acceleration of spectral density ``q`` (m^2/s^3) and a
position measurement of standard deviation ``sigma`` (m). The three axes share one model, so
one 2x2 covariance serves all three (the gains are identical). Each sample is applied at its
capture time (not its arrival time), so mocap latency does not bias the velocity; the
controller queries the estimate extrapolated to its own tick time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from teleopd.types import FloatArray, fast_frozen_init, float_list


@dataclass(frozen=True)
class MocapFilterParams:
    position_noise_m: float
    acceleration_psd_m2_s3: float


@fast_frozen_init
@dataclass(frozen=True)
class MocapFilterState:
    """Estimate at ``stamp_s`` (capture time of the last sample); ``None`` stamp before the first."""

    stamp_s: float | None
    p_m: FloatArray
    v_m_s: FloatArray
    p00: float
    p01: float
    p11: float


def mocap_filter_init() -> MocapFilterState:
    """No estimate yet; the first sample sets p with zero velocity and a wide velocity variance."""
    return MocapFilterState(None, np.zeros(3), np.zeros(3), 0.0, 0.0, 0.0)


def mocap_filter_update(
    state: MocapFilterState, stamp_s: float, position_m: FloatArray, params: MocapFilterParams
) -> MocapFilterState:
    """Apply one position sample captured at ``stamp_s``.

    A non-finite sample, or one not newer than the last, leaves the state unchanged (counted by
    the caller). Safe in the hot loop (scalar covariance algebra; the three axes in plain floats, the
    same IEEE operations as the element-wise numpy form).
    """
    z0, z1, z2 = float_list(position_m)
    if not (math.isfinite(z0) and math.isfinite(z1) and math.isfinite(z2) and math.isfinite(stamp_s)):
        return state
    r = params.position_noise_m**2
    if state.stamp_s is None:
        return MocapFilterState(stamp_s, np.array([z0, z1, z2]), np.zeros(3), r, 0.0, 1.0)
    dt = stamp_s - state.stamp_s
    if dt <= 0.0:
        return state
    q = params.acceleration_psd_m2_s3
    # Predict: x = F x, P = F P F^T + Q with F = [[1, dt], [0, 1]].
    p0, p1, p2 = state.p_m.tolist()
    v0, v1, v2 = state.v_m_s.tolist()
    x0, x1, x2 = p0 + dt * v0, p1 + dt * v1, p2 + dt * v2
    a00 = state.p00 + 2 * dt * state.p01 + dt * dt * state.p11 + q * dt**3 / 3.0
    a01 = state.p01 + dt * state.p11 + q * dt**2 / 2.0
    a11 = state.p11 + q * dt
    # Update with H = [1, 0].
    s = a00 + r
    k0 = a00 / s
    k1 = a01 / s
    i0, i1, i2 = z0 - x0, z1 - x1, z2 - x2  # the innovation
    return MocapFilterState(
        stamp_s,
        np.array([x0 + k0 * i0, x1 + k0 * i1, x2 + k0 * i2]),
        np.array([v0 + k1 * i0, v1 + k1 * i1, v2 + k1 * i2]),
        (1 - k0) * a00,
        (1 - k0) * a01,
        a11 - k1 * a01,
    )


def mocap_filter_predict(state: MocapFilterState, t_s: float) -> tuple[FloatArray, FloatArray]:
    """(p_m, v_m_s) extrapolated to ``t_s`` at constant velocity; zeros before the first sample.

    New arrays (the state's are not shared). Safe in the hot loop (plain floats).
    """
    if state.stamp_s is None:
        return np.zeros(3), np.zeros(3)
    dt = t_s - state.stamp_s
    dt = dt if dt > 0.0 else 0.0  # max(0.0, dt) without the builtin (a NaN gives 0.0 in both)
    p0, p1, p2 = state.p_m.tolist()
    v = state.v_m_s
    v0, v1, v2 = v.tolist()
    return np.array([p0 + dt * v0, p1 + dt * v1, p2 + dt * v2]), v.copy()
