"""The simulated motion-capture system: the true UAM pose sampled at a fixed rate, late and noisy.

Capture instants are k / rate_hz (k = 0, 1, ...), exact: the world captures at the physics step at or
after each instant and moves the pose back to the instant along the current velocity and Euler rates
(first order; the error is below 1e-6 m at 1 ms steps). Each sample arrives ``latency_s`` after its capture.
Noise: seeded white noise on the position (``position_noise_m`` per axis) and on the Euler angles
(``attitude_noise_rad`` per angle) before the conversion to a quaternion. The mocap body frame is the
UAM body frame (origin at the centre of mass, x forward, z up); positions are in W.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from drivers.sim.params import MocapParams
from teleopd.types import FloatArray, fast_frozen_init


@fast_frozen_init
@dataclass(frozen=True, eq=False)
class MocapSample:
    """One mocap frame: capture and arrival times [s, world clock], position [m, W], attitude (w, x, y, z).

    The arrays are read-only.
    """

    capture_t_s: float
    arrival_t_s: float
    position_m: FloatArray
    quaternion_wxyz: FloatArray


def quaternion_wxyz_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> FloatArray:
    """Unit quaternion (w, x, y, z) of R = Rz(yaw) Ry(pitch) Rx(roll) (body to W), w >= 0."""
    return np.array(_quaternion_tuple(roll_rad, pitch_rad, yaw_rad))


def _quaternion_tuple(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    cr = math.cos(0.5 * roll)
    sr = math.sin(0.5 * roll)
    cp = math.cos(0.5 * pitch)
    sp = math.sin(0.5 * pitch)
    cy = math.cos(0.5 * yaw)
    sy = math.sin(0.5 * yaw)
    w = cr * cp * cy + sr * sp * sy
    x = sr * cp * cy - cr * sp * sy
    y = cr * sp * cy + sr * cp * sy
    z = cr * cp * sy - sr * sp * cy
    if w < 0.0:
        return -w, -x, -y, -z
    return w, x, y, z


class Mocap:
    """Sample generator and arrival queue."""

    def __init__(self, params: MocapParams, rng: np.random.Generator):
        self.period_s = 1.0 / params.rate_hz
        self.latency_s = params.latency_s
        self.position_noise_m = params.position_noise_m
        self.attitude_noise_rad = params.attitude_noise_rad
        self._rng = rng
        self._k = 0
        self.next_capture_s = 0.0
        self._pending: deque[MocapSample] = deque()
        self._noise: list[list[float]] = []
        self._noise_i = 0

    def capture(self, px: float, py: float, pz: float, roll: float, pitch: float, yaw: float) -> None:
        """Record the sample of the pending capture instant ``next_capture_s`` from the pose there."""
        tc = self.next_capture_s
        if self._noise_i >= len(self._noise):
            self._noise = self._rng.standard_normal((256, 6)).tolist()
            self._noise_i = 0
        n0, n1, n2, n3, n4, n5 = self._noise[self._noise_i]
        self._noise_i += 1
        sp = self.position_noise_m
        sa = self.attitude_noise_rad
        pos = np.array((px + n0 * sp, py + n1 * sp, pz + n2 * sp))
        quat = np.array(_quaternion_tuple(roll + n3 * sa, pitch + n4 * sa, yaw + n5 * sa))
        pos.flags.writeable = False
        quat.flags.writeable = False
        self._pending.append(MocapSample(tc, tc + self.latency_s, pos, quat))
        self._k += 1
        self.next_capture_s = self._k * self.period_s

    def pop(self, t_s: float) -> list[MocapSample]:
        """Every not yet popped sample with arrival_t_s <= t_s, oldest first."""
        out: list[MocapSample] = []
        pending = self._pending
        while pending and pending[0].arrival_t_s <= t_s:
            out.append(pending.popleft())
        return out

    def next_arrival_s(self) -> float:
        """Arrival time [s] of the next sample not yet popped (captured or not)."""
        if self._pending:
            return self._pending[0].arrival_t_s
        return self.next_capture_s + self.latency_s
