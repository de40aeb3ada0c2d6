"""The detection observer's accelerometer-aided velocity (teleopd.estimation.aided_velocity)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleopd.estimation.aided_velocity import (
    AidedState,
    AidedVelocityParams,
    aided_init,
    aided_input,
    aided_predict,
    aided_start,
    aided_update,
    imu_acceleration_w,
)
from teleopd.estimation.mocap_filter import (
    MocapFilterParams,
    mocap_filter_init,
    mocap_filter_predict,
    mocap_filter_update,
)

G = 9.81
TICK_S = 0.004
MOCAP_PERIOD_S = 1.0 / 120.0
LATENCY_S = 0.008
PARAMS = AidedVelocityParams(
    position_noise_m=2e-4,
    accel_psd_m2_s3=0.35**2 / (math.pi * 30.0),
    bias_psd_m2_s5=0.03**2,
    unaided_psd_m2_s3=0.5,
    initial_bias_std_m_s2=0.3,
    reset_innovation_m=0.02,
    max_inputs=64,
    max_reading_age_s=0.02,
    gravity_m_s2=G,
    max_accel_m_s2=20.0,
    reset_sigma=6.0,
)


def started(v0: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> AidedState:
    return aided_start(aided_init(), 0.0, np.zeros(3), np.array(v0), 4e-8, 1e-4, PARAMS)


def fly(
    accel_w: object,
    duration_s: float,
    *,
    imu_bias: tuple[float, float, float] = (0.0, 0.0, 0.0),
    imu: bool = True,
    position_noise_m: float = 0.0,
    seed: int = 0,
) -> tuple[list[float], list[np.ndarray], list[np.ndarray], AidedState]:
    """A point moving with the true acceleration ``accel_w(t)`` [W, gravity removed] from rest at the
    origin: the aided filter fed one input per 4 ms tick (the true acceleration plus ``imu_bias``, or
    none) and mocap positions captured at 120 Hz arriving 8 ms late. Returns the tick times, the aided
    velocities, the true velocities and the last state."""
    rng = np.random.default_rng(seed)
    dt = 1e-4  # truth integration step
    p = np.zeros(3)
    v = np.zeros(3)
    st = started()
    ticks, est, true_v = [], [], []
    t = 0.0
    next_tick = TICK_S
    next_capture = MOCAP_PERIOD_S
    captured: list[tuple[float, np.ndarray]] = []
    while t < duration_s - 1e-12:
        a = np.asarray(accel_w(t), dtype=float)  # type: ignore[operator]
        v = v + a * dt
        p = p + v * dt
        t += dt
        if t >= next_capture - 1e-12:
            captured.append((next_capture, p + position_noise_m * rng.standard_normal(3)))
            next_capture += MOCAP_PERIOD_S
        if t >= next_tick - 1e-12:
            reading = tuple(float(x) for x in np.asarray(accel_w(t)) + imu_bias) if imu else None
            st = aided_input(st, next_tick, reading, PARAMS)  # type: ignore[arg-type]
            while captured and captured[0][0] <= next_tick - LATENCY_S:
                stamp, z = captured.pop(0)
                st, why = aided_update(st, stamp, z, PARAMS)
                assert why == "", why
            predicted = aided_predict(st, next_tick)
            assert predicted is not None
            ticks.append(next_tick)
            est.append(predicted[1])
            true_v.append(v.copy())
            next_tick += TICK_S
    return ticks, est, true_v, st


def test_specific_force_in_level_hover_is_no_acceleration() -> None:
    # Given the accelerometer of a level vehicle at rest, whatever its heading
    for yaw in (0.0, 1.0, -2.5):
        # When it is turned into W with gravity removed
        a = imu_acceleration_w((0.0, 0.0, G), np.array([0.0, 0.0, yaw]), G)
        # Then nothing accelerates
        assert a is not None
        assert np.allclose(a, 0.0, atol=1e-12)


def test_specific_force_is_rotated_by_the_attitude() -> None:
    # Given a vehicle pitched nose-down by 0.1 rad, heading +90 deg, making its thrust along body z
    pitch, yaw = 0.1, math.pi / 2
    thrust = G / math.cos(pitch)
    a = imu_acceleration_w((0.0, 0.0, thrust), np.array([0.0, pitch, yaw]), G)
    # Then the thrust tilted forward along the heading (+y of W) accelerates it there, and holds its weight
    assert a is not None
    assert a[0] == pytest.approx(0.0, abs=1e-9)
    assert a[1] == pytest.approx(G * math.tan(pitch), rel=1e-9)
    assert a[2] == pytest.approx(0.0, abs=1e-9)


def test_no_or_bad_reading_is_none() -> None:
    assert imu_acceleration_w(None, np.zeros(3), G) is None
    assert imu_acceleration_w((math.nan, 0.0, G), np.zeros(3), G) is None
    assert imu_acceleration_w((0.0, 0.0, G), np.array([0.0, math.inf, 0.0]), G) is None


def test_an_acceleration_step_shows_at_once_in_the_aided_velocity_not_in_the_mocap_one() -> None:
    # Given hover, then a 4.6 m/s^2 step along -x at t = 1 s (a 12 N pull let go on 2.7 kg)
    def accel(t: float) -> tuple[float, float, float]:
        return (-4.6, 0.0, 0.0) if t >= 1.0 else (0.0, 0.0, 0.0)

    ticks, est, true_v, _ = fly(accel, 1.05)
    # The mocap-only filter on the same captures, read at the same ticks
    mparams = MocapFilterParams(position_noise_m=2e-4, acceleration_psd_m2_s3=0.5)
    mf = mocap_filter_init()
    k = 1
    mocap_v: list[float] = []
    for tick in ticks:
        while k * MOCAP_PERIOD_S <= tick - LATENCY_S:
            s = k * MOCAP_PERIOD_S
            x = -0.5 * 4.6 * (s - 1.0) ** 2 if s > 1.0 else 0.0
            mf = mocap_filter_update(mf, s, np.array([x, 0.0, 0.0]), mparams)
            k += 1
        mocap_v.append(float(mocap_filter_predict(mf, tick)[1][0]))
    # When 12 ms have passed since the step (before a capture after it has arrived)
    i = ticks.index(min(ticks, key=lambda x: abs(x - 1.012)))
    # Then the aided velocity has followed the truth (within 10 %) and the mocap one has not begun to
    assert est[i][0] == pytest.approx(true_v[i][0], rel=0.1)
    assert abs(mocap_v[i]) < 0.2 * abs(true_v[i][0])


def test_a_biased_accelerometer_is_corrected_by_the_mocap_positions() -> None:
    # Given a vehicle swaying (0.5 m/s^2 at 1 Hz) whose accelerometer reads 0.2 m/s^2 off on every axis
    def accel(t: float) -> tuple[float, float, float]:
        a = 0.5 * math.sin(2 * math.pi * t)
        return (a, -a, 0.3 * a)

    bias = (0.2, 0.2, 0.2)
    ticks, est, true_v, st = fly(accel, 10.0, imu_bias=bias, position_noise_m=2e-4)
    # Then after the first 5 s the velocity error is the positions' noise (~0.01 m/s), unbiased (an
    # uncorrected bias would have reached 1 m/s by then)
    late = [i for i, t in enumerate(ticks) if t > 5.0]
    errors = np.array([est[i] - true_v[i] for i in late])
    assert np.abs(errors).max() < 0.03
    assert np.abs(errors.mean(axis=0)).max() < 0.003
    # And the filter has learnt the bias
    assert np.allclose(st.bias_m_s2, bias, atol=0.03)


def test_without_readings_it_keeps_following_the_mocap_positions() -> None:
    # Given a steady 0.3 m/s motion along y and no accelerometer at all
    def accel(t: float) -> tuple[float, float, float]:
        return (0.0, 0.0, 0.0)

    st = started((0.0, 0.3, 0.0))
    # (the truth starts at rest: move it with a constant velocity by shifting the positions instead)
    t = 0.0
    k = 1
    for i in range(1, 500):
        t = i * TICK_S
        st = aided_input(st, t, None, PARAMS)
        while k * MOCAP_PERIOD_S <= t - LATENCY_S:
            s = k * MOCAP_PERIOD_S
            st, why = aided_update(st, s, np.array([0.0, 0.3 * s, 0.0]), PARAMS)
            assert why == ""
            k += 1
    predicted = aided_predict(st, t)
    assert predicted is not None
    # Then it is the constant-velocity filter: the velocity and the extrapolated position are right
    assert predicted[1][1] == pytest.approx(0.3, abs=1e-3)
    assert predicted[0][1] == pytest.approx(0.3 * t, abs=1e-3)
    assert len(st.inputs) <= 4  # only the inputs since the last position are kept


def test_a_position_far_from_the_prediction_asks_for_a_restart() -> None:
    # Given a started filter at rest
    st = aided_input(started(), TICK_S, (0.0, 0.0, 0.0), PARAMS)
    # When a position 5 cm away arrives
    after, why = aided_update(st, 0.008, np.array([0.05, 0.0, 0.0]), PARAMS)
    # Then it is refused as an innovation (the state unchanged), while a close one is applied
    assert why == "innovation"
    assert after is st
    applied, why = aided_update(st, 0.008, np.array([0.001, 0.0, 0.0]), PARAMS)
    assert why == ""
    assert applied.stamp_s == 0.008


def test_positions_before_the_start_or_not_newer_are_refused() -> None:
    assert aided_update(aided_init(), 0.1, np.zeros(3), PARAMS)[1] == "start"
    st = started()
    assert aided_update(st, 0.0, np.zeros(3), PARAMS)[1] == "old"
    assert aided_update(st, 0.1, np.array([math.nan, 0.0, 0.0]), PARAMS)[1] == "old"
    assert aided_predict(aided_init(), 1.0) is None


def test_inputs_stay_bounded_when_positions_stop() -> None:
    # Given a started filter moving at 1 m/s along x with a 1 m/s^2 reading along x, and no more positions
    st = started((1.0, 0.0, 0.0))
    for i in range(1, 1001):  # 4 s of ticks
        st = aided_input(st, i * TICK_S, (1.0, 0.0, 0.0), PARAMS)
    # Then only max_inputs inputs are kept (the rest folded into the state)...
    assert len(st.inputs) == PARAMS.max_inputs
    # ...and the prediction is still the integral over the whole time from the first reading (4 ms):
    # v = 1 + 1 * 3.996, p = 4 + 3.996^2 / 2 (+ 0.004 at 1 m/s before it)
    predicted = aided_predict(st, 4.0)
    assert predicted is not None
    assert predicted[1][0] == pytest.approx(1.0 + 3.996, rel=1e-9)
    assert predicted[0][0] == pytest.approx(4.0 + 0.5 * 3.996**2, rel=1e-9)
    assert np.all(np.isfinite(st.covariance))


def test_an_old_or_repeated_input_is_ignored() -> None:
    st = aided_input(started(), 0.004, (1.0, 0.0, 0.0), PARAMS)
    assert aided_input(st, 0.004, (5.0, 0.0, 0.0), PARAMS) is st
    assert aided_input(st, 0.002, (5.0, 0.0, 0.0), PARAMS) is st
    assert aided_input(st, math.nan, (5.0, 0.0, 0.0), PARAMS) is st


def test_a_restart_keeps_the_bias_learnt() -> None:
    # Given a filter that learnt a bias
    _, _, _, st = fly(lambda t: (0.0, 0.0, 0.0), 6.0, imu_bias=(0.1, 0.0, -0.1))
    assert st.bias_m_s2[0] == pytest.approx(0.1, abs=0.02)
    # When it restarts on the mocap filter's estimate
    again = aided_start(st, 7.0, np.ones(3), np.zeros(3), 4e-8, 1e-4, PARAMS)
    # Then the position and velocity are the new ones, the bias and its variance are kept
    assert again.p_m == (1.0, 1.0, 1.0)
    assert again.bias_m_s2 == st.bias_m_s2
    assert again.covariance[2, 2] == st.covariance[2, 2]


def test_an_accelerometer_that_lies_is_found_out_by_the_next_positions() -> None:
    # Given a filter that has settled at rest for 2 s, the positions staying at the origin (nothing moves)
    st = started()
    verdicts: list[str] = []
    k = 1
    lie_s = 2.0
    for i in range(1, 600):
        t = i * TICK_S
        # When from 2 s on the accelerometer reports 5 m/s^2 along x (a plug-release-sized lie)
        st = aided_input(st, t, (5.0, 0.0, 0.0) if t > lie_s else (0.0, 0.0, 0.0), PARAMS)
        while k * MOCAP_PERIOD_S <= t - LATENCY_S:
            st2, why = aided_update(st, k * MOCAP_PERIOD_S, np.zeros(3), PARAMS)
            verdicts.append(why)
            if why:
                break
            st = st2
            k += 1
        if verdicts and verdicts[-1]:
            break
    # Then a position captured within 35 ms of the lie's start (the 4th frame: 1.6 mm off the prediction
    # while the bias estimate takes up part of it) declares it inconsistent
    assert verdicts[-1] == "inconsistent"
    assert k * MOCAP_PERIOD_S - lie_s <= 0.035
    assert all(v == "" for v in verdicts[:-1])


def test_the_config_offers_exactly_the_sources_there_are() -> None:
    from teleopd.config import VELOCITY_SOURCES
    from teleopd.estimation.aided_velocity import SOURCES

    assert VELOCITY_SOURCES == SOURCES
