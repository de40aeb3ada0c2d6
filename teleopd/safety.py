"""The last filter on every command leaving the core: clamps, staleness and NaN guards.

Nothing the core computes reaches a device without passing here. Each function returns the safe
command and whether it had to intervene, so interventions are recorded rather than silent.
Pure and safe in the hot loop: the clamps run on plain floats (a few microseconds per call; numpy's
``clip``/``all``/``any`` wrappers cost several microseconds each on vectors this small).

Clamp semantics: each element is limited as ``min(max(x, lo), hi)`` (numpy's ``clip``): with lo > hi the
result is hi. The limits are the params' finite values. One difference from a numpy ``clip`` on purpose:
a NaN *limit* (only possible through a corrupt previous goal in the rate limit of
:func:`safe_haptic_goal`) leaves that bound inactive instead of turning the goal into NaN, so the output
still lies within the joint limits.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from teleopd.types import FloatArray, float_list


def _floats(value: object) -> tuple[float, ...]:
    """The elements of an array-like as a tuple of Python floats (construction time only)."""
    return tuple(np.asarray(value, dtype=np.float64).ravel().tolist())


@dataclass(frozen=True)
class SafetyParams:
    thrust_min_n: float
    thrust_max_n: float
    body_rate_max_rad_s: FloatArray
    """(3,) per-axis clamp of the body-rate setpoint."""
    arm_joint_min_rad: FloatArray
    arm_joint_max_rad: FloatArray
    haptic_joint_min_rad: FloatArray
    """(4,) the haptic arm's joint limits (from the URDF)."""
    haptic_joint_max_rad: FloatArray
    haptic_gripper_min_rad: float
    haptic_gripper_max_rad: float
    haptic_goal_rate_max_rad_s: float
    mocap_timeout_s: float
    attitude_timeout_s: float
    haptic_timeout_s: float
    # The vector limits as plain-float tuples, derived once here for the per-tick clamps (the arrays
    # above are the params; they are not expected to be mutated after construction).
    _rate_lo: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _rate_hi: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _arm_lo: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _arm_hi: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _haptic_lo: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _haptic_hi: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        rate_max = _floats(self.body_rate_max_rad_s)
        object.__setattr__(self, "_rate_lo", tuple(-r for r in rate_max))
        object.__setattr__(self, "_rate_hi", rate_max)
        object.__setattr__(self, "_arm_lo", _floats(self.arm_joint_min_rad))
        object.__setattr__(self, "_arm_hi", _floats(self.arm_joint_max_rad))
        object.__setattr__(self, "_haptic_lo", _floats(self.haptic_joint_min_rad))
        object.__setattr__(self, "_haptic_hi", _floats(self.haptic_joint_max_rad))


def _clip(x: float, lo: float, hi: float) -> float:
    """``min(max(x, lo), hi)`` on floats, as numpy's clip (NaN x stays NaN; lo > hi gives hi).

    Exactly the builtins' ``min(max(x, lo), hi)``, NaN cases included, at a fifth of their cost.
    """
    y = lo if x < lo else x
    return hi if y > hi else y


def is_fresh(stamp_s: float | None, now_s: float, timeout_s: float) -> bool:
    """True when a reading exists, is finite and is younger than ``timeout_s``."""
    return stamp_s is not None and math.isfinite(stamp_s) and 0.0 <= now_s - stamp_s <= timeout_s


def safe_setpoint(
    body_rate_rad_s: FloatArray, thrust_n: float, params: SafetyParams
) -> tuple[FloatArray, float, bool] | None:
    """Clamp a body-rate + thrust setpoint; ``None`` when it is not finite (then nothing is sent).

    Returns (rates, thrust, clamped): rates a new array clamped per axis to +-body_rate_max_rad_s,
    thrust clamped to [thrust_min_n, thrust_max_n]. A non-finite setpoint is never "repaired" into a
    guess: sending nothing lets the autopilot's offboard-loss failsafe act. Safe in the hot loop.
    """
    # Unrolled over the three body axes (a size other than 3 raises ValueError).
    r0, r1, r2 = float_list(body_rate_rad_s)
    out = safe_setpoint_floats(r0, r1, r2, thrust_n, params)
    if out is None:
        return None
    c0, c1, c2, thrust, clamped = out
    return np.array([c0, c1, c2]), thrust, clamped


def safe_setpoint_floats(
    r0: float, r1: float, r2: float, thrust_n: float, params: SafetyParams
) -> tuple[float, float, float, float, bool] | None:
    """:func:`safe_setpoint` on the three body rates (rad/s) and the thrust (N) as floats: returns
    ``(rate_x, rate_y, rate_z, thrust_n, clamped)`` or None when not finite. Hot-loop form."""
    if not (math.isfinite(thrust_n) and math.isfinite(r0) and math.isfinite(r1) and math.isfinite(r2)):
        return None
    (lo0, lo1, lo2), (hi0, hi1, hi2) = params._rate_lo, params._rate_hi
    c0, c1, c2 = _clip(r0, lo0, hi0), _clip(r1, lo1, hi1), _clip(r2, lo2, hi2)
    thrust = _clip(thrust_n, params.thrust_min_n, params.thrust_max_n)
    clamped = thrust != thrust_n or c0 != r0 or c1 != r1 or c2 != r2
    return c0, c1, c2, thrust, clamped


def safe_arm_goal(
    goal_rad: FloatArray, last_goal_rad: FloatArray, params: SafetyParams
) -> tuple[FloatArray, bool]:
    """Clamp the UAM arm goal to its joint limits; a non-finite entry keeps that joint's last goal.

    Returns (goal, intervened): a new array within [arm_joint_min_rad, arm_joint_max_rad], and whether
    an entry was non-finite or clamped. Safe in the hot loop.
    """
    # Unrolled over the three joints (a size other than 3 raises ValueError).
    g0, g1, g2 = float_list(goal_rad)
    c0, c1, c2, intervened = safe_arm_goal_floats(g0, g1, g2, last_goal_rad, params)
    return np.array([c0, c1, c2]), intervened


def safe_arm_goal_floats(
    g0: float, g1: float, g2: float, last_goal_rad: FloatArray, params: SafetyParams
) -> tuple[float, float, float, bool]:
    """:func:`safe_arm_goal` on the three goals as floats (rad; ``last_goal_rad`` (3,) as there), returning
    ``(goal_1, goal_2, goal_gripper, intervened)``. Hot-loop form."""
    finite = math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2)
    if not finite:
        l0, l1, l2 = float_list(last_goal_rad)
        g0, g1, g2 = (
            g0 if math.isfinite(g0) else l0,
            g1 if math.isfinite(g1) else l1,
            g2 if math.isfinite(g2) else l2,
        )
    (lo0, lo1, lo2), (hi0, hi1, hi2) = params._arm_lo, params._arm_hi
    c0, c1, c2 = _clip(g0, lo0, hi0), _clip(g1, lo1, hi1), _clip(g2, lo2, hi2)
    # (When every entry is finite, g is the goal itself.)
    return c0, c1, c2, not finite or c0 != g0 or c1 != g1 or c2 != g2


def safe_haptic_goal(
    goal_rad: FloatArray,
    gripper_goal_rad: float,
    last_goal_rad: FloatArray,
    last_gripper_goal_rad: float,
    params: SafetyParams,
    dt_s: float,
) -> tuple[FloatArray, float, bool]:
    """Clamp the haptic goals to the joint limits and rate-limit them per tick.

    The servos ignore their own position limits in current-based position mode, so this is the
    only limit. A non-finite entry keeps that joint's last goal. Each joint is first limited to
    ``last +- haptic_goal_rate_max_rad_s * dt_s``, then to the joint limits (which win). Returns
    (goal (4,), gripper goal, intervened). Safe in the hot loop.
    """
    # Unrolled over the four joints (a size other than 4 raises ValueError).
    x0, x1, x2, x3, gg, changed = safe_haptic_goal_floats(
        float_list(goal_rad), gripper_goal_rad, float_list(last_goal_rad), last_gripper_goal_rad, params, dt_s
    )
    return np.array([x0, x1, x2, x3]), gg, changed


def safe_haptic_goal_floats(
    goal_rad: Sequence[float],
    gripper_goal_rad: float,
    last_goal_rad: Sequence[float],
    last_gripper_goal_rad: float,
    params: SafetyParams,
    dt_s: float,
) -> tuple[float, float, float, float, float, bool]:
    """:func:`safe_haptic_goal` on 4-lists of floats (rad), returning ``(goal_1..goal_4, gripper_goal,
    intervened)``. Hot-loop form."""
    step = params.haptic_goal_rate_max_rad_s * dt_s
    g0, g1, g2, g3 = goal_rad
    l0, l1, l2, l3 = last_goal_rad
    finite = math.isfinite(g0) and math.isfinite(g1) and math.isfinite(g2) and math.isfinite(g3)
    if finite:
        x0, x1, x2, x3 = g0, g1, g2, g3
    else:
        x0 = g0 if math.isfinite(g0) else l0
        x1 = g1 if math.isfinite(g1) else l1
        x2 = g2 if math.isfinite(g2) else l2
        x3 = g3 if math.isfinite(g3) else l3
    (lo0, lo1, lo2, lo3), (hi0, hi1, hi2, hi3) = params._haptic_lo, params._haptic_hi
    # Rate limit around the last goal, then the joint limits (which win).
    x0 = _clip(_clip(x0, l0 - step, l0 + step), lo0, hi0)
    x1 = _clip(_clip(x1, l1 - step, l1 + step), lo1, hi1)
    x2 = _clip(_clip(x2, l2 - step, l2 + step), lo2, hi2)
    x3 = _clip(_clip(x3, l3 - step, l3 + step), lo3, hi3)
    changed = not finite or x0 != g0 or x1 != g1 or x2 != g2 or x3 != g3
    gg = gripper_goal_rad if math.isfinite(gripper_goal_rad) else last_gripper_goal_rad
    gg = _clip(gg, last_gripper_goal_rad - step, last_gripper_goal_rad + step)
    gg = _clip(gg, params.haptic_gripper_min_rad, params.haptic_gripper_max_rad)
    changed = changed or gg != gripper_goal_rad
    return x0, x1, x2, x3, gg, changed
