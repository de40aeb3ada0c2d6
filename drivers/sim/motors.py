"""The simulated vehicle's motors: PX4's normalised collective thrust command -> thrust [N].

The vehicle's own physics, written apart from teleopd's thrust model (``teleopd.control``) so that a
simulated or emulated flight checks that model instead of copying it (design rule 14).

Chain, per motor (every motor makes the same share when only collective thrust is asked for):

1. PX4's mixer turns the normalised thrust setpoint ``u`` in [0, 1] into a motor command ``m`` in
   [0, 1] through its thrust model factor ``THR_MDL_FAC`` = ``f``: it solves
   ``f m^2 + (1 - f) m = u`` (PX4's parameter reference: "rel_thrust = factor * rel_signal^2 +
   (1 - factor) * rel_signal"). ``f`` = 0 (PX4's default) passes ``u`` through.
2. The command saturates to [0, 1] (the ESC's range: no motor spins faster than full command).
3. The motor and propeller make ``T = T_full (a m^2 + (1 - a) m)``: ``a`` the quadratic fraction of the
   physical thrust curve (1: thrust grows with the square of the command, as a propeller's with its
   speed when the speed follows the command linearly), ``T_full`` the static thrust at full command.

The collective thrust is ``count`` x ``T``. The world's plant applies its own collective limit
(``sim.uam.thrust_max_n``) and its thrust lag on top of this. Not modelled: idle spin when armed,
battery sag, per-motor differences, the attitude share of the mix (the plant is a point mass with
body-rate lags).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.sim.params import MotorParams

__all__ = ["MotorModel"]


def _mix_root(quadratic_fraction: float, y: float) -> float:
    """The x in [0, 1] with ``k x^2 + (1 - k) x = y`` for y in [0, 1] and k = ``quadratic_fraction`` in
    [0, 1] (the left side rises monotonically from 0 to 1 on [0, 1])."""
    if y <= 0.0:
        return 0.0
    k = quadratic_fraction
    b = 1.0 - k
    return 2.0 * y / (b + math.sqrt(b * b + 4.0 * k * y))  # the positive root, without cancellation


def _clamp01(x: float) -> float:
    """``x`` limited to [0, 1]; NaN gives 0 (no thrust)."""
    if not x > 0.0:
        return 0.0
    return min(x, 1.0)


@dataclass(frozen=True)
class MotorModel:
    """The vehicle's motors (``sim.motors``), from PX4's normalised thrust to newtons and back.

    ``count``: motors sharing the collective thrust. ``thrust_full_command_n``: static thrust of one
    motor at full command [N]. ``curve_quadratic_fraction``: ``a`` of the physical thrust curve.
    ``thr_mdl_fac``: PX4's ``THR_MDL_FAC`` the mixer compensates with. Pure; hot-loop safe.
    """

    count: int
    thrust_full_command_n: float
    curve_quadratic_fraction: float
    thr_mdl_fac: float

    @staticmethod
    def from_params(params: MotorParams) -> MotorModel:
        return MotorModel(
            count=params.count,
            thrust_full_command_n=params.thrust_full_command_n,
            curve_quadratic_fraction=params.curve_quadratic_fraction,
            thr_mdl_fac=params.thr_mdl_fac,
        )

    @property
    def thrust_max_n(self) -> float:
        """Collective thrust at full command [N] (every motor saturated)."""
        return self.count * self.thrust_full_command_n

    def thrust_n(self, thrust_normalized: float) -> float:
        """Collective thrust [N] the motors make for PX4's normalised thrust setpoint in [0, 1] (clamped
        to it; NaN: 0)."""
        command = _clamp01(_mix_root(self.thr_mdl_fac, _clamp01(thrust_normalized)))
        a = self.curve_quadratic_fraction
        return self.thrust_max_n * (a * command * command + (1.0 - a) * command)

    def thrust_normalized(self, thrust_n: float) -> float:
        """The normalised thrust setpoint in [0, 1] that makes ``thrust_n`` [N] (what PX4 reports it
        flies): the inverse of :meth:`thrust_n`, 1 beyond full command, 0 for thrust <= 0 or NaN."""
        command = _mix_root(self.curve_quadratic_fraction, _clamp01(thrust_n / self.thrust_max_n))
        f = self.thr_mdl_fac
        return f * command * command + (1.0 - f) * command

    def hover_thrust_normalized(self, weight_n: float) -> float:
        """The normalised thrust that holds ``weight_n`` [N] in hover (1 if the motors cannot)."""
        return self.thrust_normalized(weight_n)
