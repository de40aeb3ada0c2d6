"""Extraction detector, Eq. (16): a linear Kalman filter over the detection observer's force.

Model, per axis of W (the three axes share it): state ``[f, f_dot]``, the continuous white-noise
acceleration model (the force rate is a random walk driven by white noise of spectral density
``q`` = ``rate_process_noise_n2_s3``, N^2/s^3), measured through ``z = f + n`` with
``std(n) = measurement_noise_n``::

    F(dt) = [[1, dt], [0, 1]]      Q(dt) = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]      H = [1, 0]

The axes share F, Q, H and R and start from the same covariance, so they never couple: the filter
is one 6-state filterpy ``KalmanFilter`` (states ``[f_x, f_y, f_z, rate_x, rate_y, rate_z]``) whose
matrices repeat the 2x2 per-axis ones on each axis. (A 2-state filter over a (2, 3) state also
works with filterpy's full ``update``, but its ``update_steadystate`` cannot take it; measured on the
development VM: 2-state full 38 us, 6-state full 48 us, 6-state constant-gain 16 us, so the 6-state
filter with a constant-gain fast path is used; that path now runs the same recursion in plain floats,
about 5 us, see :class:`ExtractionDetector`.) The covariance starts at the steady-state posterior
for the nominal dt (a discrete Riccati solve), so the detector has no start-up transient.

Switching condition (16): ``||f_dot^|| >= threshold_n_s`` (Table II: 7.50 N/s), ``trigger = "norm"``.
``trigger = "decrease"`` (not the paper's equation; its text speaks of the force's decrease speed) tests
instead the rate at which the force's norm falls, ``-(f^ . f_dot^) / ||f^|| >= threshold_n_s``, the
component of f_dot^ along -f^: a force that grows (an operator pulling harder) or turns at constant
norm does not fire it, a force that vanishes (the plug's release) does. ``||f^|| = 0``: no decrease (0).

Tuning (for dt = 1/250 s; the unit tests check each claim at q = 10, the default until the simulated
mission's tuning below): R = (0.2 N)^2, the per-axis noise of the hover force estimate, and q = 10
N^2/s^3. In steady state this is an alpha-beta filter with gains (0.086, 0.96 1/s); under 0.2 N white
force noise its rate estimate has a per-axis standard deviation of about 0.47 N/s, and over 60 s the
largest ||f_dot^|| measured was 2.0-2.2 N/s (three seeds), under a third of the 7.5 N/s threshold; under
a 2 N/s ramp plus that noise it stays below 3.9 N/s. A 10 N step drop is above the threshold 4 ms (one
sample) after the release; the same drop seen through the detection observer (a first-order low-pass,
0.2 s) is detected 36-44 ms after the release (ten seeds), and a 5 N drop 64-76 ms after it. Raising q
shortens these delays and raises the noise floor (q = 20: 32-40 ms, noise maximum 2.9 N/s); q = 10 keeps
a 3x margin on the noise with a 56 ms margin on the 100 ms closed-loop detection budget. A physical
reading of q: over 1 s the force rate may wander by sqrt(q * 1 s) ~ 3 N/s, the scale of an operator's
pull. The default is q = 20, tuned on the whole simulated mission, where the force noise is the mocap
velocity's through the observer rather than white (config/default.yaml, bench/detection.py).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from filterpy.common import inv_diagonal
from filterpy.kalman import KalmanFilter
from scipy.linalg import solve_discrete_are

from teleopd.errors import ConfigError
from teleopd.types import FloatArray, fast_frozen_init, float_list

__all__ = ["TRIGGERS", "DetectorOutput", "DetectorParams", "ExtractionDetector", "decrease_rate_n_s"]

TRIGGERS = ("norm", "decrease")
"""``DetectorParams.trigger`` values."""


def decrease_rate_n_s(fx: float, fy: float, fz: float, rx: float, ry: float, rz: float) -> float:
    """The rate at which ||f|| falls, ``-(f . f_dot) / ||f||`` [N/s], for a force f [N] and its rate f_dot
    [N/s]; 0 when ||f|| = 0 (no direction to fall along). Positive: the force's norm decreases."""
    norm = math.sqrt(fx * fx + fy * fy + fz * fz)
    if norm == 0.0:
        return 0.0
    return -(fx * rx + fy * ry + fz * rz) / norm


@dataclass(frozen=True)
class DetectorParams:
    """Params of the extraction detector, Eq. (16).

    threshold_n_s: threshold on ||f_dot^||, N/s, > 0 (Table II: 7.50).
    measurement_noise_n: standard deviation of the measured (detection observer) force per axis,
    N, > 0 (recommended 0.2). rate_process_noise_n2_s3: spectral density q of the white noise driving the
    force rate, N^2/s^3, > 0 (recommended 10; the module docstring says why).
    """

    threshold_n_s: float
    measurement_noise_n: float
    rate_process_noise_n2_s3: float
    trigger: str = "norm"
    """What is compared with the threshold: ``norm`` (eq. (16), ||f_dot^||) or ``decrease`` (the rate
    at which ||f^|| falls, see the module docstring)."""

    def __post_init__(self) -> None:
        problems: list[str] = []
        if self.trigger not in TRIGGERS:
            problems.append(f"trigger: found {self.trigger!r}, expected one of {', '.join(TRIGGERS)}")
        for name in ("threshold_n_s", "measurement_noise_n", "rate_process_noise_n2_s3"):
            value = getattr(self, name)
            numeric = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool)
            if not numeric or not math.isfinite(value) or value <= 0.0:
                problems.append(f"{name}: found {value!r}, expected a finite number > 0")
        if problems:
            raise ConfigError(problems)


@fast_frozen_init
@dataclass(frozen=True)
class DetectorOutput:
    """One detector output, all in W.

    force_n: (3,) filtered force, N. rate_n_s: (3,) its rate f_dot^, N/s. rate_norm_n_s: ||f_dot^||,
    N/s. above_threshold: the trigger's statistic (``rate_norm_n_s`` for ``norm``,
    ``decrease_rate_n_s`` for ``decrease``) ``>= threshold_n_s`` and the sample was valid. valid: False
    when the input sample was rejected (the outputs are then the prediction only). decrease_rate_n_s:
    -(f^ . f_dot^) / ||f^||, N/s, the rate at which ||f^|| falls (computed for either trigger).
    """

    force_n: FloatArray
    rate_n_s: FloatArray
    rate_norm_n_s: float
    above_threshold: bool
    valid: bool
    decrease_rate_n_s: float = 0.0


def _transition(dt_s: float, q: float) -> tuple[FloatArray, FloatArray]:
    """The 6-state F and Q for one step of dt_s (per-axis 2x2 blocks, states ordered [f_xyz, rate_xyz])."""
    dt2 = dt_s * dt_s
    f_mat = np.eye(6)
    q_mat = np.zeros((6, 6))
    for i in range(3):
        f_mat[i, i + 3] = dt_s
        q_mat[i, i] = q * dt2 * dt_s / 3.0
        q_mat[i, i + 3] = q_mat[i + 3, i] = q * dt2 / 2.0
        q_mat[i + 3, i + 3] = q * dt_s
    return f_mat, q_mat


class ExtractionDetector:
    """Kalman filter of Eq. (16) over explicit state (a filterpy ``KalmanFilter``), no I/O.

    Construct it with the current detection-observer force and the nominal tick; call :meth:`update`
    once per control tick. Not thread-safe; :meth:`copy` gives an independent copy.

    Two ways through the same filter, with the same results (to rounding): while dt equals the nominal
    tick and the covariance is at its steady state, the gain is constant and the step is the per-axis
    alpha-beta recursion ``f += dt r; y = z - f; f += K_f y; r += K_r y`` that filterpy's
    ``predict_steadystate`` / ``update_steadystate`` compute with 6x6 products, done here in plain
    floats (about 5x cheaper than filterpy's calls). On that path the state is held as six floats and
    written back to the filter's ``x`` before filterpy next runs; filterpy's ``x_prior`` / ``x_post`` /
    ``y`` bookkeeping is not kept (the detector never reads it). After a different dt or a rejected
    sample, filterpy's full ``predict`` / ``update`` propagate the covariance, until it is back at the
    steady state (relative tolerance ``_STEADY_RTOL``). Pass the
    scheduler's nominal period as dt_s (an exact, repeated value) so the fast path applies; a dt that
    jitters every tick stays on the full path.
    """

    _STEADY_RTOL = 1e-9

    def __init__(self, params: DetectorParams, f0_n: FloatArray, dt_s: float) -> None:
        """Inputs: ``params``; ``f0_n`` (3,) initial force, N in W, finite; ``dt_s`` the nominal tick, s,
        > 0 (the covariance starts at the steady state for it, so there is no start-up transient).
        ValueError on a bad f0_n or dt_s. Not for the hot loop (solves a Riccati equation).
        """
        f0 = np.array(f0_n, dtype=np.float64)
        if f0.shape != (3,) or not np.all(np.isfinite(f0)):
            raise ValueError(f"ExtractionDetector: f0_n must be a finite (3,) vector, found {f0_n!r}")
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"ExtractionDetector: dt_s must be finite and > 0, found {dt_s!r}")
        self._params = params
        self._decrease = params.trigger == "decrease"
        r = params.measurement_noise_n**2
        q = params.rate_process_noise_n2_s3
        f_mat, q_mat = _transition(dt_s, q)
        # Steady-state prior covariance of one axis (the three axes are identical and independent).
        f2, q2 = f_mat[::3, ::3], q_mat[::3, ::3]
        prior = np.asarray(solve_discrete_are(f2.T, np.array([[1.0], [0.0]]), q2, np.array([[r]])))
        gain2 = prior[:, :1] / (prior[0, 0] + r)
        post2 = prior - gain2 @ prior[:1, :]
        eye = np.eye(3)
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.F, kf.Q = f_mat, q_mat
        kf.H = np.hstack([eye, np.zeros((3, 3))])
        kf.R = r * eye
        kf.x = np.concatenate([f0, np.zeros(3)])
        kf.P = np.kron(post2, eye)
        kf.K = np.kron(gain2, eye)
        # The innovation covariance is exactly diagonal (the axes never couple).
        kf.inv = inv_diagonal
        self._kf = kf
        self._nominal_dt_s = dt_s
        self._nominal_f, self._nominal_q = f_mat, q_mat
        self._steady_p = kf.P.copy()
        self._steady_k = kf.K.copy()
        self._steady_diag = (float(post2[0, 0]), float(post2[0, 1]), float(post2[1, 1]))
        self._steady_gain = (float(gain2[0, 0]), float(gain2[1, 0]))  # K_f, K_r of every axis
        self._dt_s = dt_s
        self._steady = True
        # On the constant-gain path the state lives here as plain floats (a newer value than kf.x);
        # _sync_x writes it back to the filter before filterpy (or _output) reads kf.x.
        self._x_steady: list[float] | None = None

    @property
    def params(self) -> DetectorParams:
        """The params this detector was built with."""
        return self._params

    @property
    def covariance(self) -> FloatArray:
        """The current 2x2 posterior covariance of [f, f_dot] (shared by the three axes), a copy."""
        out: FloatArray = np.array(self._kf.P[::3, ::3], dtype=np.float64)
        return out

    def update(self, f_det_n: FloatArray, dt_s: float) -> DetectorOutput:
        """Predict over ``dt_s`` and update with the detection observer's force.

        Inputs: ``f_det_n`` (3,) N in W, from the detection observer (nu 0.20); ``dt_s`` the time since
        the last call, s. F and Q are rebuilt only when dt_s changes.
        A non-finite force: predict only (the covariance grows), ``valid=False``,
        ``above_threshold=False``. A non-finite or non-positive dt_s: nothing changes, the current
        estimate is returned with ``valid=False``.
        Safe in the hot loop: about 5 us on the steady path, 60 us on the full path (2-core dev VM).
        """
        fx, fy, fz = float_list(f_det_n)
        return self.update_floats(fx, fy, fz, dt_s)

    def update_floats(self, fx: float, fy: float, fz: float, dt_s: float) -> DetectorOutput:
        """:meth:`update` with the force given as three floats (N, W): the same step, one conversion
        fewer (the control core's form). Safe in the hot loop."""
        kf = self._kf
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            self._sync_x()
            return self._output(valid=False)
        if dt_s != self._dt_s:
            if dt_s == self._nominal_dt_s:
                kf.F, kf.Q = self._nominal_f, self._nominal_q
            else:
                kf.F, kf.Q = _transition(dt_s, self._params.rate_process_noise_n2_s3)
                self._steady = False
            self._dt_s = dt_s
        valid = math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)
        if self._steady and valid:
            return self._steady_step(fx, fy, fz)
        self._steady = False
        self._sync_x()
        z = np.array([fx, fy, fz])
        kf.predict()
        if not valid:
            return self._output(valid=False)
        kf.update(z)
        if dt_s == self._nominal_dt_s and self._covariance_is_steady():
            kf.P = self._steady_p.copy()
            kf.K = self._steady_k.copy()
            self._steady = True
        return self._output(valid=True)

    def _steady_step(self, zx: float, zy: float, zz: float) -> DetectorOutput:
        """Constant-gain predict + update at the nominal dt, per axis in plain floats (see the class)."""
        dt = self._nominal_dt_s
        k_f, k_r = self._steady_gain
        xs = self._x_steady
        x0, x1, x2, r0, r1, r2 = self._kf.x.tolist() if xs is None else xs
        # predict: f += dt r (F x); update: y = z - f (z - H x), x += K y.
        x0 += dt * r0
        x1 += dt * r1
        x2 += dt * r2
        y0, y1, y2 = zx - x0, zy - x1, zz - x2
        x0, x1, x2 = x0 + k_f * y0, x1 + k_f * y1, x2 + k_f * y2
        r0, r1, r2 = r0 + k_r * y0, r1 + k_r * y1, r2 + k_r * y2
        self._x_steady = [x0, x1, x2, r0, r1, r2]
        norm = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2)
        dec = decrease_rate_n_s(x0, x1, x2, r0, r1, r2)
        stat = dec if self._decrease else norm
        # DetectorOutput(force_n, rate_n_s, rate_norm_n_s, above_threshold, valid, decrease_rate_n_s)
        return DetectorOutput(
            np.array([x0, x1, x2]),
            np.array([r0, r1, r2]),
            norm,
            stat >= self._params.threshold_n_s,
            True,
            dec,
        )

    def _sync_x(self) -> None:
        """Write the constant-gain path's state back into the filterpy filter (see __init__)."""
        if self._x_steady is not None:
            self._kf.x = np.array(self._x_steady)
            self._x_steady = None

    def _covariance_is_steady(self) -> bool:
        p = self._kf.P
        tol = self._STEADY_RTOL
        s00, s01, s11 = self._steady_diag
        return (
            abs(float(p[0, 0]) - s00) <= tol * abs(s00)
            and abs(float(p[0, 3]) - s01) <= tol * abs(s01)
            and abs(float(p[3, 3]) - s11) <= tol * abs(s11)
        )

    def _output(self, *, valid: bool) -> DetectorOutput:
        x = self._kf.x
        rate = x[3:6].copy()
        force = x[0:3].copy()
        rx, ry, rz = rate.tolist()
        fx, fy, fz = force.tolist()
        norm = math.sqrt(rx * rx + ry * ry + rz * rz)
        dec = decrease_rate_n_s(fx, fy, fz, rx, ry, rz)
        stat = dec if self._decrease else norm
        return DetectorOutput(
            force_n=force,
            rate_n_s=rate,
            rate_norm_n_s=norm,
            above_threshold=valid and stat >= self._params.threshold_n_s,
            valid=valid,
            decrease_rate_n_s=dec,
        )

    def reset(self, f0_n: FloatArray) -> None:
        """Restart from the force ``f0_n`` (3,) [N, W] with a zero rate and the steady-state covariance
        of the nominal tick, as a new detector would (the take-over, an observer re-initialisation). A
        non-finite ``f0_n`` restarts from zero force. Cheap (no Riccati solve); not per tick."""
        f0 = np.array(f0_n, dtype=np.float64)
        if f0.shape != (3,) or not np.all(np.isfinite(f0)):
            f0 = np.zeros(3)
        kf = self._kf
        kf.x = np.concatenate([f0, np.zeros(3)])
        kf.P = self._steady_p.copy()
        kf.K = self._steady_k.copy()
        kf.F, kf.Q = self._nominal_f, self._nominal_q
        self._dt_s = self._nominal_dt_s
        self._steady = True
        self._x_steady = None

    @property
    def on_steady_path(self) -> bool:
        """True while the constant-gain path is in use (dt nominal, covariance at steady state)."""
        return self._steady

    def copy(self) -> ExtractionDetector:
        """An independent deep copy (for replay and testing)."""
        return copy.deepcopy(self)
