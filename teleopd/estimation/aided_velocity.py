"""The detection observer's velocity: mocap positions fused with the autopilot's accelerometer.

Why: the detection observer (eq. (10) with nu 0.20) passes its velocity input straight to its force
(gain m^/nu = 12.5 N per m/s), so the extraction detector sees the velocity's noise, and a mocap-only
velocity (teleopd.estimation.mocap_filter) learns of an acceleration only through positions that are
8 ms late and 8 ms apart. The accelerometer senses the release at once. Here the accelerometer drives
the prediction and the mocap positions correct it (the usual loosely coupled position + IMU filter,
e.g. Farrell, "Aided Navigation", 2008, ch. 7), so the velocity is both quieter and earlier. The control
law keeps the mocap filter's velocity (``source: mocap`` gives the detector that one too).

Model per axis of W, state ``[p, v, b]`` (b: the accelerometer's bias expressed in W, a random walk):

    p_dot = v,   v_dot = a_imu - b + w_a,   b_dot = w_b

with ``a_imu = R(phi) f_b - g e3`` (the measured specific force f_b rotated into W, gravity removed),
``w_a`` white of density ``accel_psd`` (the accelerometer's noise: std sigma through a first-order
low-pass at f_c has the low-frequency density ``sigma^2 / (pi f_c)``) and ``w_b`` white of density
``bias_psd``. A reading taken at a control tick stands for the interval since the previous reading
(it is what the accelerometer sensed over it: a backward hold) and is held on until the next. A tick
without a usable accelerometer reading is a segment with ``a_imu = b`` (no acceleration known) and the mocap
filter's white-acceleration density: the filter degrades to the mocap-only one, without a jump. The
three axes share the model, so one 3x3 covariance serves all three.

Timing: the state lives at the capture time of the last mocap position, like the mocap filter's; the
inputs since then are kept (at most ``max_inputs``; older ones are folded into the state as prediction
steps) and replayed to reach a new capture time or the control tick's time. So the mocap latency
delays nothing the accelerometer already saw.

Only positions the mocap track accepted are applied (the daemon's rule: one judgement per pose). An
innovation beyond ``reset_innovation_m``, or beyond ``reset_sigma`` standard deviations of its prediction
on an axis (an accelerometer that lies: in the simulation a 5 m/s^2 offset passed 6 sigma within 2-4
frames of its start, 17-33 ms, while a whole plug pull stayed under 3.4 sigma, its release under 2.5),
says the estimate is wrong: the caller restarts it from the mocap filter's (:func:`aided_start`) and
restarts the detection chain that was fed the false velocity.

Written here rather than on filterpy (the detector's library): the filter must replay the inputs held
since a delayed measurement's capture time and fold old ones, which filterpy's KalmanFilter does not do,
and its generic 3x3 matrix steps cost several times the closed form below in the control tick.

Pure functions over frozen states: no clock, no I/O. Safe in the hot loop: the mean and the covariance
(symmetric 3x3, six floats) in plain floats; the covariance is propagated only when a position is
applied (120 Hz).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from teleopd.types import FloatArray, fast_frozen_init, float_list

__all__ = [
    "SOURCES",
    "AidedState",
    "AidedVelocityParams",
    "accel_plausible",
    "aided_init",
    "aided_input",
    "aided_predict",
    "aided_start",
    "aided_update",
    "imu_acceleration_w",
]

SOURCES = ("imu_aided", "mocap")
"""``detection_velocity.source`` values: the accelerometer-aided velocity, or the mocap filter's."""

Input = tuple[float, float, float, float, bool]
"""(t [s], a_x, a_y, a_z [m/s^2, W, gravity removed], known): one held input from t on (t: the previous
reading's time); ``known`` False: no accelerometer reading for this segment (the acceleration entries are
then 0)."""


@dataclass(frozen=True)
class AidedVelocityParams:
    """Params of the aided filter (config ``detection_velocity`` and ``mocap_filter``).

    position_noise_m: std of one mocap position [m]; accel_psd_m2_s3: the accelerometer noise's density
    [m^2/s^3]; bias_psd_m2_s5: the bias random walk's density [m^2/s^5]; unaided_psd_m2_s3: the
    white-acceleration density of a segment without a reading [m^2/s^3] (the mocap filter's);
    initial_bias_std_m_s2: the bias's std when the filter starts [m/s^2]; reset_innovation_m: an
    innovation norm beyond this asks for a restart [m]; max_inputs: inputs kept between positions;
    max_reading_age_s: an accelerometer reading older than this is not used [s] (the caller's rule);
    gravity_m_s2: g^ removed from the specific force [m/s^2].
    """

    position_noise_m: float
    accel_psd_m2_s3: float
    bias_psd_m2_s5: float
    unaided_psd_m2_s3: float
    initial_bias_std_m_s2: float
    reset_innovation_m: float
    max_inputs: int
    max_reading_age_s: float
    gravity_m_s2: float
    max_accel_m_s2: float = math.inf
    """A reading implying a larger acceleration [m/s^2, W] is not used (:func:`accel_plausible`)."""
    reset_sigma: float = math.inf
    """An innovation beyond this many std of its prediction on an axis is ``inconsistent``."""
    fallback_after_s: float = math.inf
    """The daemon's rule: a detector kept unarmed this long in nominal flight gives up this velocity [s]."""


@fast_frozen_init
@dataclass(frozen=True)
class AidedState:
    """The estimate at ``stamp_s`` (capture time of the last position; None: not started), its 3x3
    covariance (one axis, shared), the inputs held since (oldest first; the first may start
    before ``stamp_s``: it is the one in force at the stamp), and the time of the last reading (None
    before the first)."""

    stamp_s: float | None
    p_m: tuple[float, float, float]
    v_m_s: tuple[float, float, float]
    bias_m_s2: tuple[float, float, float]
    cov6: Cov6
    """The covariance's upper triangle (pp, pv, pb, vv, vb, bb) [SI]."""
    inputs: tuple[Input, ...]
    last_input_s: float | None = None

    @property
    def covariance(self) -> FloatArray:
        """The per-axis 3x3 covariance of [p, v, b] as a new array."""
        a, b, c, d, e, f = self.cov6
        return np.array([[a, b, c], [b, d, e], [c, e, f]])


_ZERO3 = (0.0, 0.0, 0.0)

Cov6 = tuple[float, float, float, float, float, float]
"""A symmetric 3x3 covariance as its upper triangle (00, 01, 02, 11, 12, 22)."""


def aided_init() -> AidedState:
    """Not started: :func:`aided_start` starts it (from the mocap filter's estimate)."""
    return AidedState(None, _ZERO3, _ZERO3, _ZERO3, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), (), None)


def aided_start(
    state: AidedState,
    stamp_s: float,
    p_m: FloatArray,
    v_m_s: FloatArray,
    p_var_m2: float,
    v_var_m2_s2: float,
    params: AidedVelocityParams,
) -> AidedState:
    """Start (or restart) at the mocap filter's estimate ``p_m``, ``v_m_s`` [W] at ``stamp_s`` with
    its variances; a previous bias estimate is kept (it belongs to the sensor, not to the track) and
    the inputs are kept. Non-finite inputs: the state unchanged."""
    p = float_list(p_m)
    v = float_list(v_m_s)
    if not all(math.isfinite(x) for x in (*p, *v, stamp_s, p_var_m2, v_var_m2_s2)):
        return state
    started = state.stamp_s is not None
    b_var = state.cov6[5] if started else params.initial_bias_std_m_s2**2
    cov: Cov6 = (max(p_var_m2, 0.0), 0.0, 0.0, max(v_var_m2_s2, 0.0), 0.0, b_var)
    bias = state.bias_m_s2 if started else _ZERO3
    return AidedState(
        stamp_s, (p[0], p[1], p[2]), (v[0], v[1], v[2]), bias, cov, state.inputs, state.last_input_s
    )


def imu_acceleration_w(
    specific_force_b_m_s2: tuple[float, float, float] | None, euler_rad: FloatArray, gravity_m_s2: float
) -> tuple[float, float, float] | None:
    """``R(phi) f_b - g e3`` [m/s^2, W]: the measured specific force ``f_b`` (body FLU) rotated into W with
    the ZYX Euler angles ``euler_rad`` (roll, pitch, yaw) and gravity removed; None when there is no
    reading or anything is not finite. Safe in the hot loop."""
    if specific_force_b_m_s2 is None:
        return None
    fx, fy, fz = specific_force_b_m_s2
    roll, pitch, yaw = float_list(euler_rad)
    if not all(math.isfinite(x) for x in (fx, fy, fz, roll, pitch, yaw)):
        return None
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    # R = Rz(yaw) Ry(pitch) Rx(roll) applied to f_b, one rotation at a time.
    y1 = cr * fy - sr * fz
    z1 = sr * fy + cr * fz
    x2 = cp * fx + sp * z1
    z2 = -sp * fx + cp * z1
    return (cy * x2 - sy * y1, sy * x2 + cy * y1, z2 - gravity_m_s2)


def accel_plausible(accel_w_m_s2: tuple[float, float, float], params: AidedVelocityParams) -> bool:
    """Whether the acceleration (W, gravity removed) is within ``max_accel_m_s2``: a reading beyond it (a
    shock, a bad sample) is not integrated into the velocity (the caller counts it and holds no input
    for the tick). Safe in the hot loop."""
    ax, ay, az = accel_w_m_s2
    return math.sqrt(ax * ax + ay * ay + az * az) <= params.max_accel_m_s2


def _predict_cov(cov: Cov6, dt: float, q_v: float, q_b: float) -> Cov6:
    """``F P F^T + Q`` for one segment of ``dt`` [s] with ``F = [[1, dt, -dt^2/2], [0, 1, -dt], [0, 0, 1]]``,
    velocity noise density ``q_v`` and bias density ``q_b`` (the exact Q of the continuous model)."""
    a, b, c, d, e, f = cov
    h = 0.5 * dt * dt
    # rows of F P
    r00, r01, r02 = a + dt * b - h * c, b + dt * d - h * e, c + dt * e - h * f
    r11, r12 = d - dt * e, e - dt * f
    dt2 = dt * dt
    dt3 = dt2 * dt
    return (
        r00 + dt * r01 - h * r02 + q_v * dt3 / 3.0 + q_b * dt2 * dt3 / 20.0,
        r01 - dt * r02 + q_v * dt2 / 2.0 - q_b * dt2 * dt2 / 8.0,
        r02 + q_b * dt3 / 6.0,
        r11 - dt * r12 + q_v * dt + q_b * dt3 / 3.0,
        r12 - q_b * dt2 / 2.0,
        f + q_b * dt,
    )


def _segments(inputs: tuple[Input, ...], t0: float, t1: float) -> list[tuple[float, Input | None]]:
    """The (duration, input) pieces covering [t0, t1] (None before the first input)."""
    out: list[tuple[float, Input | None]] = []
    t = t0
    current: Input | None = None
    for inp in inputs:
        if inp[0] <= t0:
            current = inp
            continue
        if inp[0] >= t1:
            break
        out.append((inp[0] - t, current))
        t, current = inp[0], inp
    out.append((t1 - t, current))
    return out


def _propagate_mean(
    p: tuple[float, float, float],
    v: tuple[float, float, float],
    b: tuple[float, float, float],
    pieces: list[tuple[float, Input | None]],
) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    p0, p1, p2 = p
    v0, v1, v2 = v
    b0, b1, b2 = b
    for dt, inp in pieces:
        if dt <= 0.0:
            continue
        if inp is not None and inp[4]:
            a0, a1, a2 = inp[1] - b0, inp[2] - b1, inp[3] - b2
            h = 0.5 * dt * dt
            p0, p1, p2 = p0 + v0 * dt + a0 * h, p1 + v1 * dt + a1 * h, p2 + v2 * dt + a2 * h
            v0, v1, v2 = v0 + a0 * dt, v1 + a1 * dt, v2 + a2 * dt
        else:
            p0, p1, p2 = p0 + v0 * dt, p1 + v1 * dt, p2 + v2 * dt
    return (p0, p1, p2), (v0, v1, v2)


def _propagate_cov(cov: Cov6, pieces: list[tuple[float, Input | None]], params: AidedVelocityParams) -> Cov6:
    for dt, inp in pieces:
        if dt <= 0.0:
            continue
        known = inp is not None and inp[4]
        q_v = params.accel_psd_m2_s3 if known else params.unaided_psd_m2_s3
        cov = _predict_cov(cov, dt, q_v, params.bias_psd_m2_s5)
    return cov


def aided_input(
    state: AidedState,
    t_s: float,
    accel_w_m_s2: tuple[float, float, float] | None,
    params: AidedVelocityParams,
) -> AidedState:
    """The reading ``accel_w_m_s2`` [m/s^2, W, gravity removed; :func:`imu_acceleration_w`] taken at
    ``t_s``: it stands for the time since the previous reading and is held on (None: no reading, see the
    module docstring). Not newer than the last reading: ignored. Beyond ``max_inputs`` the oldest inputs
    are folded into the state (prediction steps), so the list stays bounded when positions stop coming.
    Safe in the hot loop."""
    last = state.last_input_s
    if not math.isfinite(t_s) or (last is not None and t_s <= last):
        return state
    start = last if last is not None else t_s
    if accel_w_m_s2 is not None and all(math.isfinite(a) for a in accel_w_m_s2):
        entry: Input = (start, accel_w_m_s2[0], accel_w_m_s2[1], accel_w_m_s2[2], True)
    else:
        entry = (start, 0.0, 0.0, 0.0, False)
    inputs = (*state.inputs, entry)
    if state.stamp_s is None:  # nothing to fold into yet: keep the newest
        inputs = inputs[-params.max_inputs :]
    if state.stamp_s is None or len(inputs) <= params.max_inputs:
        return AidedState(state.stamp_s, state.p_m, state.v_m_s, state.bias_m_s2, state.cov6, inputs, t_s)
    # Fold the oldest segment: advance the state to the second-oldest input's time.
    t_new = inputs[1][0] if inputs[1][0] > state.stamp_s else state.stamp_s
    pieces = _segments(inputs, state.stamp_s, t_new)
    p, v = _propagate_mean(state.p_m, state.v_m_s, state.bias_m_s2, pieces)
    cov = _propagate_cov(state.cov6, pieces, params)
    return AidedState(t_new, p, v, state.bias_m_s2, cov, inputs[1:], t_s)


def aided_update(
    state: AidedState, stamp_s: float, position_m: FloatArray, params: AidedVelocityParams
) -> tuple[AidedState, str]:
    """Apply one accepted mocap position captured at ``stamp_s`` [s] (``position_m`` [m, W]).

    Returns (state, why): ``why`` is "" when applied, else the state is unchanged and it says why:
    ``start`` (not started), ``old`` (not newer than the state, or not finite), ``innovation``
    (its norm beyond ``reset_innovation_m``) or ``inconsistent`` (an axis beyond ``reset_sigma`` standard
    deviations of the predicted innovation: the accelerometer told a motion the positions do not show).
    On ``start``, ``innovation`` and ``inconsistent`` the caller (re)starts the filter from the mocap
    filter's estimate (and, on the last two, the detection chain: what the velocity fed it was false).
    Safe in the hot loop (one small covariance propagation per segment).
    """
    z = float_list(position_m)
    if state.stamp_s is None:
        return state, "start"
    if not (stamp_s > state.stamp_s) or not all(math.isfinite(x) for x in z):
        return state, "old"
    pieces = _segments(state.inputs, state.stamp_s, stamp_s)
    (x0, x1, x2), (v0, v1, v2) = _propagate_mean(state.p_m, state.v_m_s, state.bias_m_s2, pieces)
    a, b, c, d, e, f = _propagate_cov(state.cov6, pieces, params)
    i0, i1, i2 = z[0] - x0, z[1] - x1, z[2] - x2
    s = a + params.position_noise_m**2
    worst = max(abs(i0), abs(i1), abs(i2))
    if math.sqrt(i0 * i0 + i1 * i1 + i2 * i2) > params.reset_innovation_m:
        return state, "innovation"
    if worst > params.reset_sigma * math.sqrt(s):
        return state, "inconsistent"
    k0, k1, k2 = a / s, b / s, c / s
    cov: Cov6 = (a - k0 * a, b - k0 * b, c - k0 * c, d - k1 * b, e - k1 * c, f - k2 * c)
    b0, b1, b2 = state.bias_m_s2
    # Keep the input in force at the new stamp and every later one.
    kept = [inp for inp in state.inputs if inp[0] > stamp_s]
    older = [inp for inp in state.inputs if inp[0] <= stamp_s]
    if older:
        kept.insert(0, older[-1])
    return (
        AidedState(
            stamp_s,
            (x0 + k0 * i0, x1 + k0 * i1, x2 + k0 * i2),
            (v0 + k1 * i0, v1 + k1 * i1, v2 + k1 * i2),
            (b0 + k2 * i0, b1 + k2 * i1, b2 + k2 * i2),
            cov,
            tuple(kept),
            state.last_input_s,
        ),
        "",
    )


def aided_predict(state: AidedState, t_s: float) -> tuple[FloatArray, FloatArray] | None:
    """(p_m, v_m_s) [W] at ``t_s``, the state carried over the inputs held since its stamp; None when
    not started. A ``t_s`` before the stamp gives the stamp's estimate. Safe in the hot loop."""
    if state.stamp_s is None:
        return None
    t = t_s if t_s > state.stamp_s else state.stamp_s
    pieces = _segments(state.inputs, state.stamp_s, t)
    p, v = _propagate_mean(state.p_m, state.v_m_s, state.bias_m_s2, pieces)
    return np.array(p), np.array(v)
