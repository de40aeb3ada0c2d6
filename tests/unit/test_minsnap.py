"""Minimum-snap recovery trajectory, Eq. (17) (teleopd.trajectory.minsnap)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.polynomial import polynomial as npoly
from scipy.linalg import null_space

from teleopd.trajectory.minsnap import MinSnapTrajectory, min_snap_trajectory

position = st.floats(min_value=-20.0, max_value=20.0)
velocity = st.floats(min_value=-3.0, max_value=3.0)
duration = st.floats(min_value=1.0, max_value=10.0)
vec3 = st.tuples(position, position, position)
vel3 = st.tuples(velocity, velocity, velocity)


def derivative_at(coefficients: np.ndarray, order: int, tau: float) -> np.ndarray:
    """The order-th derivative of each axis' polynomial at tau (numpy's polynomial module)."""
    return np.array([npoly.polyval(tau, npoly.polyder(coefficients[:, k], order)) for k in range(3)])


def constraint_matrix_scaled() -> np.ndarray:
    """Rows p(0), p'(0), p(1), p'(1), p''(1), p'''(1) of sum_i d_i s^i (built independently here)."""
    rows = []
    for order, s in [(0, 0.0), (1, 0.0), (0, 1.0), (1, 1.0), (2, 1.0), (3, 1.0)]:
        rows.append([npoly.polyval(s, npoly.polyder(np.eye(8)[i], order)) for i in range(8)])
    return np.array(rows)


def snap_cost(coefficients: np.ndarray, duration_s: float) -> float:
    """``integral_0^T ||p''''(tau)||^2 dtau``, summed over axes, for (8, 3) ascending coefficients in tau.

    Gauss-Legendre quadrature (8 nodes, exact for the degree-6 integrand) in the scaled coefficients
    ``d_i = c_i T^i`` on s in [0, 1], where ``p''''(tau) = T^-4 d''''(s)``; units m^2/s^7.
    """
    d = coefficients * (duration_s ** np.arange(8, dtype=np.float64))[:, None]
    nodes, weights = np.polynomial.legendre.leggauss(8)
    s = 0.5 * (nodes + 1.0)
    snap = np.array([npoly.polyval(s, npoly.polyder(d[:, k], 4)) for k in range(3)])
    return 0.5 * float(np.sum(weights * np.sum(snap**2, axis=0))) / duration_s**7


@settings(max_examples=100, deadline=None)
@given(vec3, vel3, duration)
def test_min_snap_meets_all_six_boundary_conditions(
    p_e: tuple[float, float, float], v_e: tuple[float, float, float], t_e: float
) -> None:
    traj = min_snap_trajectory(np.array(p_e), np.array(v_e), t_e)
    c = traj.coefficients
    np.testing.assert_allclose(derivative_at(c, 0, 0.0), p_e, atol=1e-9)
    np.testing.assert_allclose(derivative_at(c, 1, 0.0), v_e, atol=1e-9)
    np.testing.assert_allclose(derivative_at(c, 0, t_e), p_e, atol=1e-9)
    np.testing.assert_allclose(derivative_at(c, 1, t_e), np.zeros(3), atol=1e-9)
    np.testing.assert_allclose(derivative_at(c, 2, t_e), np.zeros(3), atol=1e-9)
    np.testing.assert_allclose(derivative_at(c, 3, t_e), np.zeros(3), atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(
    vec3,
    vel3,
    duration,
    st.lists(st.floats(min_value=-1.0, max_value=1.0), min_size=6, max_size=6),
    st.floats(min_value=1e-3, max_value=10.0),
)
def test_no_feasible_perturbation_lowers_the_snap_cost(
    p_e: tuple[float, float, float],
    v_e: tuple[float, float, float],
    t_e: float,
    direction: list[float],
    size: float,
) -> None:
    # given the optimum and a perturbation that keeps every boundary condition (null space of the
    # constraints, in the scaled coefficients d_i = c_i T^i)
    z = np.array(direction).reshape(2, 3)
    if np.linalg.norm(z) < 1e-3:
        z = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    z *= size / np.linalg.norm(z)
    traj = min_snap_trajectory(np.array(p_e), np.array(v_e), t_e)
    scale = t_e ** np.arange(8, dtype=np.float64)
    basis = null_space(constraint_matrix_scaled())
    assert basis.shape == (8, 2)
    perturbed = traj.coefficients + (basis @ z) / scale[:, None]
    # when the costs are compared
    base, moved = snap_cost(traj.coefficients, t_e), snap_cost(perturbed, t_e)
    # then the cost strictly increases, by exactly the quadratic term (the first-order term vanishes)
    quadratic = snap_cost((basis @ z) / scale[:, None], t_e)
    assert quadratic > 0.0
    assert moved > base
    assert moved - base == pytest.approx(quadratic, rel=1e-6, abs=1e-12 * max(1.0, base))


def test_zero_velocity_at_detection_gives_the_hold_trajectory() -> None:
    traj = min_snap_trajectory(np.array([1.0, -2.0, 1.5]), np.zeros(3), 5.0)
    expected = np.zeros((8, 3))
    expected[0] = [1.0, -2.0, 1.5]
    np.testing.assert_allclose(traj.coefficients, expected, atol=1e-12)
    assert snap_cost(traj.coefficients, 5.0) == pytest.approx(0.0, abs=1e-20)


def test_evaluate_gives_position_velocity_acceleration_of_the_polynomial() -> None:
    traj = min_snap_trajectory(np.array([0.5, 0.0, 1.2]), np.array([0.4, -0.3, 0.2]), 5.0)
    for tau in [0.0, 0.7, 2.5, 4.9, 5.0]:
        p, v, a = traj.evaluate(tau)
        np.testing.assert_allclose(p, derivative_at(traj.coefficients, 0, tau), atol=1e-12)
        np.testing.assert_allclose(v, derivative_at(traj.coefficients, 1, tau), atol=1e-12)
        np.testing.assert_allclose(a, derivative_at(traj.coefficients, 2, tau), atol=1e-12)


def test_evaluate_clips_tau_to_the_trajectory() -> None:
    p_e, v_e = np.array([0.5, 0.0, 1.2]), np.array([0.4, -0.3, 0.2])
    traj = min_snap_trajectory(p_e, v_e, 5.0)
    table = [
        # tau, position, velocity
        (-1.0, p_e, v_e),  # before the start: the start state
        (5.0, p_e, np.zeros(3)),
        (12.0, p_e, np.zeros(3)),  # after the end: holds p_e at rest
        (math.inf, p_e, np.zeros(3)),
    ]
    for tau, p_expected, v_expected in table:
        p, v, _ = traj.evaluate(tau)
        np.testing.assert_allclose(p, p_expected, atol=1e-12)
        np.testing.assert_allclose(v, v_expected, atol=1e-12)
    np.testing.assert_allclose(traj.evaluate(12.0)[2], np.zeros(3), atol=1e-12)


def test_recovery_moves_against_the_velocity_at_detection_then_returns() -> None:
    # given the UAM moving away at 0.4 m/s in x when the extraction is detected
    traj = min_snap_trajectory(np.zeros(3), np.array([0.4, 0.0, 0.0]), 5.0)
    xs = np.array([traj.evaluate(tau)[0][0] for tau in np.linspace(0.0, 5.0, 501)])
    # then it overshoots forward, decelerates immediately, and comes back to p_e
    assert xs.max() > 0.0
    assert traj.evaluate(0.0)[2][0] < 0.0
    assert xs[-1] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize(
    ("p_e", "v_e", "t_e", "message"),
    [
        ([math.nan, 0.0, 0.0], [0.0, 0.0, 0.0], 5.0, "p_e_m"),
        ([0.0, 0.0, 0.0], [0.0, math.inf, 0.0], 5.0, "v_e_m_s"),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0, "duration_s"),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], -1.0, "duration_s"),
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], math.nan, "duration_s"),
        ([0.0, 0.0], [0.0, 0.0, 0.0], 5.0, "p_e_m"),
    ],
)
def test_min_snap_rejects_invalid_input(p_e: list[float], v_e: list[float], t_e: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        min_snap_trajectory(np.array(p_e), np.array(v_e), t_e)


def test_trajectory_rejects_bad_coefficients_and_evaluate_rejects_nan() -> None:
    with pytest.raises(ValueError, match="coefficients"):
        MinSnapTrajectory(np.zeros((7, 3)), 5.0)
    traj = min_snap_trajectory(np.zeros(3), np.ones(3), 5.0)
    with pytest.raises(ValueError, match="NaN"):
        traj.evaluate(math.nan)
