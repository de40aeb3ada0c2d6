"""The mocap Kalman filter: exact on noiseless constant velocity, applied at capture time; its plausibility
tests reject a bad pose, re-acquire after a sustained jump and restart after a gap (issue 13)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from teleopd.estimation.mocap_filter import (
    MocapFilterParams,
    MocapTrack,
    MocapVerdict,
    mocap_filter_init,
    mocap_filter_predict,
    mocap_filter_update,
    mocap_track_init,
    mocap_track_step,
)

P = MocapFilterParams(position_noise_m=0.0005, acceleration_psd_m2_s3=2.0)


def test_converges_to_a_constant_velocity_and_extrapolates() -> None:
    s = mocap_filter_init()
    v = np.array([0.3, -0.2, 0.1])
    for k in range(240):
        t = k / 120
        s = mocap_filter_update(s, t, np.array([1.0, 2.0, 3.0]) + v * t, P)
    p, vv = mocap_filter_predict(s, 2.0 + 0.01)
    np.testing.assert_allclose(vv, v, atol=1e-6)
    np.testing.assert_allclose(p, np.array([1.0, 2.0, 3.0]) + v * 2.01, atol=1e-6)


def test_velocity_noise_in_hover_is_small() -> None:
    rng = np.random.default_rng(1)
    s = mocap_filter_init()
    vs = []
    for k in range(1200):
        s = mocap_filter_update(s, k / 120, rng.normal(0, 0.0005, 3), P)
        if k > 120:
            vs.append(s.v_m_s.copy())
    # finite differences at 120 Hz would give sqrt(2) * 0.5 mm * 120 = 0.085 m/s
    assert float(np.std(np.array(vs))) < 0.06


def test_non_finite_or_old_samples_are_ignored() -> None:
    s = mocap_filter_update(mocap_filter_init(), 1.0, np.zeros(3), P)
    assert mocap_filter_update(s, 1.1, np.array([np.nan, 0, 0]), P) is s
    assert mocap_filter_update(s, 0.9, np.ones(3), P) is s


def test_no_estimate_before_the_first_sample() -> None:
    p, v = mocap_filter_predict(mocap_filter_init(), 1.0)
    assert np.all(p == 0) and np.all(v == 0)


# -- plausibility (issue 13 item 2) ------------------------------------------------------------------

G = MocapFilterParams(
    position_noise_m=0.0002,
    acceleration_psd_m2_s3=2.0,
    gate_sigma=5.0,
    max_speed_m_s=5.0,
    max_velocity_step_m_s=0.7,
    max_accel_m_s2=20.0,
    reacquire_frames=6,
    reinit_after_s=0.1,
)
RATE_HZ = 120.0
V = np.array([0.3, -0.1, 0.05])
P0 = np.array([0.2, 0.0, 1.0])


def truth(k: int) -> np.ndarray:
    return P0 + V * (k / RATE_HZ)


def fly(
    frames: range, track: MocapTrack, rng: np.random.Generator, offset: dict[int, np.ndarray] | None = None
) -> tuple[MocapTrack, list[MocapVerdict]]:
    """Feed the noisy true poses of ``frames`` (plus ``offset`` on some), returning the track and verdicts."""
    verdicts: list[MocapVerdict] = []
    for k in frames:
        z = truth(k) + rng.normal(0.0, 0.0002, 3) + (offset or {}).get(k, 0.0)
        track, check = mocap_track_step(track, k / RATE_HZ, z, G)
        verdicts.append(check.verdict)
    return track, verdicts


def steady(rng: np.random.Generator) -> MocapTrack:
    track, verdicts = fly(range(240), mocap_track_init(), rng)
    assert verdicts[:5] == [MocapVerdict.PENDING] * 5 and verdicts[5] is MocapVerdict.REACQUIRED
    assert set(verdicts[6:]) == {MocapVerdict.ACCEPTED}
    return track


@pytest.mark.parametrize("offset_m", [[0.05, 0, 0], [0, 0, -1.0], [50.0, 0, 0], [0, 0.01, 0]])
def test_a_single_offset_pose_is_rejected_and_the_estimate_holds(offset_m: list[float]) -> None:
    # Given a filter tracking a vehicle at constant velocity
    rng = np.random.default_rng(3)
    track = steady(rng)
    # When one pose is off by offset_m (5 cm, 1 m low, x = 50 m, 1 cm)
    track, verdicts = fly(range(240, 300), track, rng, {241: np.array(offset_m)})
    # Then that pose alone is rejected, the state is never invalid, and the estimate is the truth's
    assert verdicts[1] is MocapVerdict.REJECTED
    assert verdicts.count(MocapVerdict.ACCEPTED) == len(verdicts) - 1
    assert not track.reacquiring
    p, v = mocap_filter_predict(track.filter, 299 / RATE_HZ)
    np.testing.assert_allclose(p, truth(299), atol=0.001)
    np.testing.assert_allclose(v, V, atol=0.05)


def test_the_estimate_is_unchanged_by_the_rejected_pose() -> None:
    rng = np.random.default_rng(4)
    track = steady(rng)
    held, check = mocap_track_step(track, 240 / RATE_HZ, truth(240) + np.array([0.0, 0.0, -1.0]), G)
    assert check.verdict is MocapVerdict.REJECTED and check.reason == "gate"
    assert check.innovation_m > 0.99 and check.gate_m < 0.012
    assert held.filter is track.filter  # the filter holds its prediction


def test_a_replayed_two_second_old_pose_is_rejected() -> None:
    # Given a filter that has tracked for 4 s
    rng = np.random.default_rng(5)
    track, _ = fly(range(480), mocap_track_init(), rng)
    # When the pose of 2 s ago (239 frames back) comes again, with its own old stamp or a fresh one
    old_k = 480 - 239
    _, with_old_stamp = mocap_track_step(track, old_k / RATE_HZ, truth(old_k), G)
    _, with_new_stamp = mocap_track_step(track, 480 / RATE_HZ, truth(old_k), G)
    # Then neither is applied
    assert with_old_stamp.verdict is MocapVerdict.OLD
    assert with_new_stamp.verdict is MocapVerdict.REJECTED


def test_a_sustained_jump_is_reacquired_after_k_consistent_poses_and_invalid_meanwhile() -> None:
    # Given a tracking filter
    rng = np.random.default_rng(6)
    track = steady(rng)
    jump = np.array([0.1, 0.0, 0.0])
    # When every pose from frame 240 on is 10 cm away (Motive re-solved the body)
    reacquiring = []
    verdicts: list[MocapVerdict] = []
    for k in range(240, 260):
        track, check = mocap_track_step(track, k / RATE_HZ, truth(k) + jump + rng.normal(0, 2e-4, 3), G)
        verdicts.append(check.verdict)
        reacquiring.append(track.reacquiring)
    # Then the first five are rejected, the state is invalid from the second to the re-acquisition, the
    # sixth re-initialises the filter on them, and it then tracks the new position at the right velocity
    assert verdicts[:5] == [MocapVerdict.REJECTED] * 5
    assert verdicts[5] is MocapVerdict.REACQUIRED
    assert set(verdicts[6:]) == {MocapVerdict.ACCEPTED}
    assert reacquiring[:6] == [False, True, True, True, True, False] and not any(reacquiring[6:])
    p, v = mocap_filter_predict(track.filter, 259 / RATE_HZ)
    np.testing.assert_allclose(p, truth(259) + jump, atol=0.002)
    np.testing.assert_allclose(v, V, atol=0.1)


def test_after_a_gap_the_filter_restarts_on_fresh_poses_without_a_jump() -> None:
    # Given a filter whose velocity estimate says 0.3 m/s along x
    rng = np.random.default_rng(7)
    track = steady(rng)
    # When 2 s of poses are lost while the vehicle stopped where it was at frame 239
    stop = truth(239)
    checks = []
    for k in range(480, 490):
        track, check = mocap_track_step(track, k / RATE_HZ, stop + rng.normal(0, 2e-4, 3), G)
        checks.append(check)
    # Then the fresh poses re-initialise it (not one alone) and the estimate is where the vehicle is,
    # not 0.6 m further along the old velocity
    assert [c.verdict for c in checks[:5]] == [MocapVerdict.PENDING] * 5
    assert checks[5].verdict is MocapVerdict.REACQUIRED and checks[5].reason == "gap"
    p, v = mocap_filter_predict(track.filter, 489 / RATE_HZ)
    np.testing.assert_allclose(p, stop, atol=0.002)
    assert float(np.linalg.norm(v)) < 0.1


def test_wild_poses_that_disagree_with_each_other_never_reacquire() -> None:
    rng = np.random.default_rng(8)
    track = steady(rng)
    verdicts: list[MocapVerdict] = []
    for k in range(240, 300):
        wild = rng.uniform(-1.0, 1.0, 3)
        track, check = mocap_track_step(track, k / RATE_HZ, truth(k) + wild, G)
        verdicts.append(check.verdict)
    # (after reinit_after_s without an accepted pose they are candidates of a restart: none agree)
    assert set(verdicts) == {MocapVerdict.REJECTED, MocapVerdict.PENDING}
    assert track.filter.stamp_s == 239 / RATE_HZ


@pytest.mark.parametrize("psd_m2_s3", [0.5, 2.0])
def test_a_touchdown_at_land_speed_is_accepted_whatever_the_filters_smoothing(psd_m2_s3: float) -> None:
    # Given a filter (smoothing psd_m2_s3) tracking a vehicle descending at PX4's land speed, 0.7 m/s
    params = dataclasses.replace(G, acceleration_psd_m2_s3=psd_m2_s3)
    rng = np.random.default_rng(9)
    v_land = np.array([0.0, 0.0, -0.7])
    track = mocap_track_init()
    verdicts: list[MocapVerdict] = []
    for k in range(240):
        track, check = mocap_track_step(
            track, k / RATE_HZ, P0 + v_land * k / RATE_HZ + rng.normal(0, 2e-4, 3), params
        )
        verdicts.append(check.verdict)
    ground = P0 + v_land * 239 / RATE_HZ
    # When the ground stops it between two poses and it rests there
    checks = []
    for k in range(240, 300):
        track, check = mocap_track_step(track, k / RATE_HZ, ground + rng.normal(0, 2e-4, 3), params)
        checks.append(check)
    # Then every pose is applied (the stop is real motion, not a bad frame) and the estimate is at rest
    assert set(verdicts[6:]) == {MocapVerdict.ACCEPTED}
    assert [c.verdict for c in checks] == [MocapVerdict.ACCEPTED] * len(checks), checks[0]
    assert checks[0].innovation_m > 0.005  # (the stop is larger than the noise-only spread, ~2.5 mm)
    p, v = mocap_filter_predict(track.filter, 299 / RATE_HZ)
    np.testing.assert_allclose(p, ground, atol=0.001)
    assert float(np.linalg.norm(v)) < 0.1


def test_the_gate_is_noise_plus_the_motion_allowances() -> None:
    # Given a steady filter, the pose one frame later is allowed its spread plus dv_max dt + a_max dt^2 / 2
    rng = np.random.default_rng(10)
    track = steady(rng)
    dt = 1 / RATE_HZ
    _, check = mocap_track_step(track, 240 / RATE_HZ, truth(240), G)
    f = track.filter
    spread = (f.p00 + 2 * dt * f.p01 + dt * dt * f.p11 + G.position_noise_m**2) ** 0.5
    expected = G.gate_sigma * spread + G.max_velocity_step_m_s * dt + 0.5 * G.max_accel_m_s2 * dt * dt
    assert check.verdict is MocapVerdict.ACCEPTED
    assert check.gate_m == pytest.approx(expected, rel=1e-12)
    # and a pose just beyond that is rejected by the gate, one just inside accepted
    direction = np.array([1.0, 0.0, 0.0])
    pred = f.p_m + f.v_m_s * dt
    assert mocap_track_step(track, 240 / RATE_HZ, pred + 1.001 * expected * direction, G)[1].reason == "gate"
    assert mocap_track_step(track, 240 / RATE_HZ, pred + 0.999 * expected * direction, G)[1].verdict is (
        MocapVerdict.ACCEPTED
    )
