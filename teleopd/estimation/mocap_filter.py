"""Position and velocity of the UAM from motion-capture positions: a constant-velocity Kalman filter.

Per axis the state is [p, v] with white acceleration of spectral density ``q`` (m^2/s^3) and a
position measurement of standard deviation ``sigma`` (m). The three axes share one model, so
one 2x2 covariance serves all three (the gains are identical). Each sample is applied at its
capture time (not its arrival time), so mocap latency does not bias the velocity; the
controller queries the estimate extrapolated to its own tick time.

Plausibility (design rule 15; :func:`mocap_track_step`, the daemon's entry): each pose is judged against
the filter's prediction before it is applied. Rejected (the filter holds its prediction) when

* the innovation ``nu = z - p_pred`` exceeds what noise and physical motion allow (``gate``):
  ``gate_sigma`` standard deviations of the estimate's own spread (the prediction's and the sample's; the
  three axes share it), plus the motion the prediction cannot know of: a velocity change of up to
  ``max_velocity_step_m_s`` at the start of the interval (a touchdown or a bump stops the vehicle within
  a frame) and an acceleration of up to ``max_accel_m_s2`` over it: ``||nu|| > gate_sigma sqrt(S_0) +
  dv_max dt + a_max dt^2 / 2``. The gate does not use the filter's white-acceleration density, so the
  filter can be tuned for smoothness (a low density) without rejecting real motion; or
* the implied speed from the last estimate, ``||z - p|| / dt``, exceeds ``max_speed_m_s``.

Re-acquisition: poses the filter rejects are tracked by a second filter (the *candidate*), started on the
first of them and judged by the same tests; a pose inconsistent with the candidate restarts it. After
``reacquire_frames`` consecutive poses consistent with each other (Motive re-solving the body: a sustained
jump) the candidate *becomes* the filter (verdict ``reacquired``). While a candidate of two frames or more
is building the track is ``reacquiring``: its estimate is not to be flown (the caller withholds
setpoints). The first poses ever and the first after a gap longer than ``reinit_after_s`` (a lost stream,
a stalled daemon) go the same way: the filter is (re-)initialised on ``reacquire_frames`` consistent fresh
poses, never on one, so nothing jumps in one tick and one wild pose cannot seed it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np

from teleopd.types import FloatArray, fast_frozen_init, float_list


@dataclass(frozen=True)
class MocapFilterParams:
    position_noise_m: float
    acceleration_psd_m2_s3: float
    gate_sigma: float = math.inf
    """Innovation gate [std of the predicted innovation] (config ``mocap_filter.gate_sigma``)."""
    max_speed_m_s: float = math.inf
    """Largest speed a pose may imply from the last estimate [m/s]."""
    max_velocity_step_m_s: float = math.inf
    """Largest velocity change within one frame the gate allows for [m/s] (a touchdown, a bump)."""
    max_accel_m_s2: float = math.inf
    """Largest acceleration the gate allows for over the interval [m/s^2]."""
    reacquire_frames: int = 1
    """Consecutive mutually consistent poses that (re-)initialise the filter (module docstring)."""
    reinit_after_s: float = math.inf
    """A pose captured longer than this after the last accepted one re-initialises the filter [s]."""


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


class MocapVerdict(StrEnum):
    """What :func:`mocap_track_step` did with one pose."""

    ACCEPTED = "accepted"
    """Applied to the filter."""
    REACQUIRED = "reacquired"
    """The filter was (re-)initialised on the last ``reacquire_frames`` consistent poses (this one too)."""
    REJECTED = "rejected"
    """Inconsistent with the filter (gate or speed): the filter holds its prediction."""
    PENDING = "pending"
    """The filter is being (re-)initialised (no estimate yet, or after a gap): kept as a candidate."""
    OLD = "old"
    """Not newer than the filter's last sample (a replayed or reordered pose): ignored."""
    INVALID = "invalid"
    """A non-finite position or stamp: ignored."""


@fast_frozen_init
@dataclass(frozen=True)
class MocapTrack:
    """The filter plus the re-acquisition candidate (see the module docstring)."""

    filter: MocapFilterState
    candidate: MocapFilterState | None
    candidate_frames: int
    """Consecutive mutually consistent poses in ``candidate`` (0 without one)."""

    @property
    def reacquiring(self) -> bool:
        """A sustained jump or a (re-)initialisation is being confirmed: the estimate is not to be flown."""
        return self.candidate_frames >= 2 or self.filter.stamp_s is None


@fast_frozen_init
@dataclass(frozen=True)
class MocapCheck:
    """Why a pose was judged so: ``reason`` is ``gate`` | ``speed`` (REJECTED), ``gap`` |
    ``start`` (PENDING / REACQUIRED after a gap or at start), ``jump`` (REACQUIRED after rejections) or
    ``""``; ``innovation_m`` the innovation's norm against the filter's prediction [m] (NaN without one),
    ``gate_m`` the largest innovation the tests allowed [m] (NaN without one)."""

    verdict: MocapVerdict
    reason: str
    innovation_m: float
    gate_m: float


def mocap_track_init() -> MocapTrack:
    """No estimate yet: the first ``reacquire_frames`` consistent poses start the filter."""
    return MocapTrack(mocap_filter_init(), None, 0)


def _judge(
    state: MocapFilterState, stamp_s: float, z: tuple[float, float, float], params: MocapFilterParams
) -> tuple[str, float, float]:
    """("" when consistent else gate | speed, innovation norm [m], allowed innovation [m]) of the pose
    ``z`` at ``stamp_s`` against ``state`` (which has a sample older than ``stamp_s``)."""
    assert state.stamp_s is not None
    dt = stamp_s - state.stamp_s
    p0, p1, p2 = state.p_m.tolist()
    v0, v1, v2 = state.v_m_s.tolist()
    i0, i1, i2 = z[0] - (p0 + dt * v0), z[1] - (p1 + dt * v1), z[2] - (p2 + dt * v2)
    innovation = math.sqrt(i0 * i0 + i1 * i1 + i2 * i2)
    known = state.p00 + 2 * dt * state.p01 + dt * dt * state.p11 + params.position_noise_m**2
    allowed = (
        params.gate_sigma * math.sqrt(known)
        + params.max_velocity_step_m_s * dt
        + 0.5 * params.max_accel_m_s2 * dt * dt
    )
    if innovation > allowed:
        return "gate", innovation, allowed
    d0, d1, d2 = z[0] - p0, z[1] - p1, z[2] - p2
    if math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) > params.max_speed_m_s * dt:
        return "speed", innovation, allowed
    return "", innovation, allowed


def mocap_track_step(
    track: MocapTrack, stamp_s: float, position_m: FloatArray, params: MocapFilterParams
) -> tuple[MocapTrack, MocapCheck]:
    """Judge one pose captured at ``stamp_s`` [s] at ``position_m`` [m, W] and apply it if it is plausible
    (module docstring). Pure; safe in the hot loop (plain floats, a few records per pose)."""
    z0, z1, z2 = float_list(position_m)
    if not (math.isfinite(z0) and math.isfinite(z1) and math.isfinite(z2) and math.isfinite(stamp_s)):
        return track, MocapCheck(MocapVerdict.INVALID, "", math.nan, math.nan)
    z = (z0, z1, z2)
    f = track.filter
    if f.stamp_s is not None and stamp_s <= f.stamp_s:
        return track, MocapCheck(MocapVerdict.OLD, "", math.nan, math.nan)
    fresh = f.stamp_s is not None and stamp_s - f.stamp_s <= params.reinit_after_s
    if fresh:
        reason, innovation, allowed = _judge(f, stamp_s, z, params)
        if not reason:
            return (
                MocapTrack(mocap_filter_update(f, stamp_s, position_m, params), None, 0),
                MocapCheck(MocapVerdict.ACCEPTED, "", innovation, allowed),
            )
    else:
        reason = "start" if f.stamp_s is None else "gap"
        innovation = allowed = math.nan
    # Not applied to the filter: a candidate for a re-acquisition.
    cand, frames = track.candidate, track.candidate_frames
    if (
        cand is not None
        and cand.stamp_s is not None
        and stamp_s > cand.stamp_s
        and not _judge(cand, stamp_s, z, params)[0]
    ):
        cand, frames = mocap_filter_update(cand, stamp_s, position_m, params), frames + 1
    else:
        cand, frames = mocap_filter_update(mocap_filter_init(), stamp_s, position_m, params), 1
    if frames >= params.reacquire_frames:
        why = reason if not fresh else "jump"
        return MocapTrack(cand, None, 0), MocapCheck(MocapVerdict.REACQUIRED, why, innovation, allowed)
    verdict = MocapVerdict.REJECTED if fresh else MocapVerdict.PENDING
    return MocapTrack(f, cand, frames), MocapCheck(verdict, reason, innovation, allowed)
