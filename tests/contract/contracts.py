"""The contract of each port, as coroutines any implementation's test can run.

``test_ports.py`` runs them over the in-process devices on a virtual clock; the tests of the real
drivers run them over the wire-level emulators (and real hardware when an environment variable names
it) on the monotonic clock. Each takes a device that is not yet open.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np
import pytest

from teleopd.messages import AttitudeSetpoint, AutopilotStatus, CommandOutcome, HealthState


async def servo_bus_contract(bus: Any, n_joints: int, clock: Any, tolerance_rad: float = 0.02) -> None:
    """open -> ok; a read is valid, stamped, shaped and finite; goals 0.05 rad away are reached within
    0.4 s of 500 Hz writes; torque off; close twice; not ok after close."""
    await bus.open()
    assert bus.health().state is HealthState.OK
    r = await bus.read()
    assert r.valid and r.stamp_s <= clock.now()
    for a in (r.position_rad, r.velocity_rad_s, r.effort_nm):
        assert a.shape == (n_joints,) and np.all(np.isfinite(a))
    goal = r.position_rad + 0.05
    for _ in range(200):  # 0.4 s
        await bus.write_goals(goal)
        await clock.sleep_until(clock.now() + 0.002)
    r2 = await bus.read()
    assert np.all(np.abs(r2.position_rad - goal) < tolerance_rad), "the joints go to their goals"
    assert r2.stamp_s > r.stamp_s
    await bus.set_torque(False)
    await bus.close()
    await bus.close()  # idempotent
    assert bus.health().state is not HealthState.OK


ACCEL_RANGE_M_S2 = 16.0 * 9.80665
"""No accelerometer reading beyond 16 g on an axis (the full scale of the autopilot's accelerometer)."""


def _check_specific_force(a: Any) -> None:
    """``specific_force_m_s2`` is None (none recent) or three finite floats [m/s^2] within the range."""
    f = a.specific_force_m_s2
    if f is None:
        return
    assert isinstance(f, tuple) and len(f) == 3 and all(isinstance(c, float) for c in f), f
    assert all(math.isfinite(c) and abs(c) <= ACCEL_RANGE_M_S2 for c in f), f


async def autopilot_contract(ap: Any, clock: Any, expect_specific_force: bool = False) -> None:
    """open -> attitude readings that advance; setpoints accepted; status says connected; an unknown
    command is refused as unsupported without raising; close twice. Every reading's specific force is
    None or three finite floats within 16 g; with ``expect_specific_force`` (an autopilot that streams
    its accelerometer) one arrives within a second."""
    await ap.open()
    a = ap.latest_attitude()
    for _ in range(100):  # a wire link may need a moment for its first message
        if a is not None:
            break
        await clock.sleep_until(clock.now() + 0.01)
        a = ap.latest_attitude()
    assert a is not None and a.stamp_s <= clock.now()
    assert a.euler_rad.shape == (3,) and np.all(np.isfinite(a.euler_rad))
    assert a.body_rate_rad_s.shape == (3,) and np.all(np.isfinite(a.body_rate_rad_s))
    for _ in range(25):
        await ap.send_setpoint(AttitudeSetpoint(clock.now(), np.zeros(3), 2.5 * 9.81, 0.5))
        await clock.sleep_until(clock.now() + 0.004)
    await clock.sleep_until(clock.now() + 0.1)
    b = ap.latest_attitude()
    assert b is not None and b.stamp_s > a.stamp_s
    _check_specific_force(a)
    _check_specific_force(b)
    if expect_specific_force:
        for _ in range(100):
            if b.specific_force_m_s2 is not None:
                break
            await clock.sleep_until(clock.now() + 0.01)
            b = ap.latest_attitude()
        assert b.specific_force_m_s2 is not None, "no specific force within 1 s"
        _check_specific_force(b)
    assert ap.health().state is HealthState.OK
    status = ap.status()
    assert isinstance(status, AutopilotStatus) and status.connected
    assert status.heartbeat_age_s is not None and status.heartbeat_age_s >= 0.0
    refused = await ap.command("self-destruct")
    assert refused.outcome is CommandOutcome.UNSUPPORTED
    await ap.close()
    await ap.close()


async def mocap_contract(mocap: Any, clock: Any, rate_hz: float = 120.0, rate_rel_tol: float = 0.01) -> None:
    """60 poses, each once and in order, stamped no later than they arrived, finite, unit quaternion,
    at the stream's rate; close twice."""
    await mocap.open()
    poses = [await mocap.wait_pose() for _ in range(60)]
    stamps = [p.stamp_s for p in poses]
    assert all(b > a for a, b in itertools.pairwise(stamps)), "each pose once, in order"
    for p in poses:
        assert p.arrival_s >= p.stamp_s and p.arrival_s <= clock.now() + 1e-12
        assert p.position_m.shape == (3,) and np.all(np.isfinite(p.position_m))
        assert math.isclose(float(np.linalg.norm(p.quaternion_wxyz)), 1.0, rel_tol=1e-9)
    rate = (len(stamps) - 1) / (stamps[-1] - stamps[0])
    assert rate == pytest.approx(rate_hz, rel=rate_rel_tol)
    await mocap.close()
    await mocap.close()
