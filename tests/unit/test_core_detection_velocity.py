"""The control core's two velocities: the detection observer's own (accelerometer-aided) and the restart
of the detection chain when that velocity proved false."""

from __future__ import annotations

import numpy as np
import pytest

from teleopd.config import load_raw
from teleopd.core import ControlCore, ControlInputs
from teleopd.wiring import RuntimeParams, build_params

DT_C = 1 / 250
P0 = np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def params() -> RuntimeParams:
    return build_params(load_raw())


def tick(t: float, v_m_s: np.ndarray, v_detect: np.ndarray | None) -> ControlInputs:
    return ControlInputs(
        t_s=t,
        p_m=P0,
        v_m_s=v_m_s,
        state_valid=True,
        euler_rad=np.zeros(3),
        attitude_valid=True,
        p_h_m=np.zeros(3),
        haptic_gripper_rad=0.0,
        haptic_valid=True,
        yaw_cmd_rad=0.0,
        v_detect_m_s=v_detect,
    )


def test_the_detection_observer_uses_its_own_velocity_and_the_control_observer_the_mocap_one(
    params: RuntimeParams,
) -> None:
    # Given two cores in hover, one told a detection velocity 0.1 m/s off along x, the other not
    plain = ControlCore(params.control, P0, np.zeros(3), 0.0, DT_C)
    aided = ControlCore(params.control, P0, np.zeros(3), 0.0, DT_C)
    off = np.array([0.1, 0.0, 0.0])
    for k in range(5):
        a = plain.step(tick(k * DT_C, np.zeros(3), None), DT_C)
        b = aided.step(tick(k * DT_C, np.zeros(3), off), DT_C)
    # Then only the detection observer's force differs (m^/nu per m/s, through its first-order lag)
    np.testing.assert_array_equal(a.f_control_n, b.f_control_n)
    assert a.thrust_n == b.thrust_n
    assert abs(b.f_detection_n[0] - a.f_detection_n[0]) > 0.5
    np.testing.assert_allclose(b.f_detection_n[1:], a.f_detection_n[1:], atol=1e-12)


def test_a_non_finite_detection_velocity_falls_back_to_the_mocap_one(params: RuntimeParams) -> None:
    plain = ControlCore(params.control, P0, np.zeros(3), 0.0, DT_C)
    bad = ControlCore(params.control, P0, np.zeros(3), 0.0, DT_C)
    v = np.array([0.02, 0.0, -0.01])
    for k in range(5):
        a = plain.step(tick(k * DT_C, v, None), DT_C)
        b = bad.step(tick(k * DT_C, v, np.array([np.nan, 0.0, 0.0])), DT_C)
    np.testing.assert_array_equal(a.f_detection_n, b.f_detection_n)
    assert b.send_setpoint


def test_restart_detection_disarms_the_detector_and_restarts_only_the_detection_observer(
    params: RuntimeParams,
) -> None:
    # Given a core hovering long enough for the detector to arm
    core = ControlCore(params.control, P0, np.zeros(3), 0.0, DT_C)
    quiet_ticks = round(params.control.phase.arm_after_quiet_s / DT_C) + 10
    t = 0.0
    for _ in range(quiet_ticks):
        out = core.step(tick(t, np.zeros(3), np.zeros(3)), DT_C)
        t += DT_C
    assert out.phase_state.armed
    # and a detection velocity that jumped (what a lying accelerometer gave)
    jumped = np.array([0.3, 0.0, 0.0])
    # When the detection chain is restarted before the tick that brings the jumped velocity
    core.restart_detection()
    after = core.step(tick(t, np.zeros(3), jumped), DT_C)
    # Then the detector is disarmed, the detection observer took the new velocity as its start (its
    # force did not jump), and the control side is the hover's
    assert not after.phase_state.armed
    assert core.detection_restarts == 1
    assert np.linalg.norm(after.f_detection_n - out.f_detection_n) < 0.05
    np.testing.assert_allclose(after.f_control_n, out.f_control_n, atol=1e-6)
    # And without the restart the same jump moves the detection force by m^/nu x 0.3 m/s, ~3.7 N at once
    other = ControlCore(params.control, P0, np.zeros(3), 0.0, DT_C)
    t = 0.0
    for _ in range(quiet_ticks):
        base = other.step(tick(t, np.zeros(3), np.zeros(3)), DT_C)
        t += DT_C
    jolt = other.step(tick(t, np.zeros(3), jumped), DT_C)
    assert np.linalg.norm(jolt.f_detection_n - base.f_detection_n) > 3.0
    assert jolt.phase_state.armed
