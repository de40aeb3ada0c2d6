"""YAML -> frozen, typed, validated configuration (design.md: config.py).

The defaults (``config/default.yaml``) are loaded first; each site file overlays them key by key
and ``--set key.path=value`` overlays both. Every key of the result must be known: the schema
below mirrors the YAML. One load collects every problem and raises one :class:`ConfigError`
whose lines name the file, the key path, what was found and what is expected.

The loader only builds plain values; :func:`load_config` then turns them into the law params
records (each law gets only its own params, design rule 8).
"""

from __future__ import annotations

import contextlib
import copy
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import yaml

from teleopd.errors import ConfigError
from teleopd.types import FloatArray

DEFAULT_CONFIG_DIR = Path(__file__).resolve().parent.parent / "config"
DEFAULT_CONFIG_PATH = DEFAULT_CONFIG_DIR / "default.yaml"
SCENARIO_DIR = DEFAULT_CONFIG_DIR / "scenarios"

MODES = ("proposed", "baseline")
FORCE_COMPENSATIONS = ("keep", "zero", "rebase")
"""recovery.force_compensation: what the control observer compensates from the detection instant on."""
DETECTOR_TRIGGERS = ("norm", "decrease")
"""detector.trigger: eq. (16)'s rate norm, or only the rate component that reduces the force's norm."""
VELOCITY_SOURCES = ("imu_aided", "mocap")
"""detection_velocity.source: the accelerometer-aided velocity or the mocap filter's (aided_velocity)."""
CONTROL_SYNC_SOURCES = ("none", "mocap")
"""What the control task's deadlines may be phase-locked to (rates.control_sync)."""
DRIVERS = {
    "haptic_bus": ("sim", "mock", "dynamixel"),
    "arm_bus": ("sim", "mock", "dynamixel"),
    "autopilot": ("sim", "mock", "mavlink"),
    "mocap": ("sim", "mock", "natnet"),
}
IMPLEMENTED_DRIVERS = ("sim", "mock", "dynamixel", "mavlink", "natnet")


# --------------------------------------------------------------------------------------------
# Leaf validators: each takes the raw YAML value and returns the parsed value or raises _BadValueError.
# --------------------------------------------------------------------------------------------
class _BadValueError(Exception):
    """A leaf value is wrong; the message says what is expected."""


Leaf = Callable[[Any], Any]


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


_BOUNDED: dict[Leaf, str] = {}
"""Every numeric leaf the schema holds -> its bound as text ("" when it has none); a test walks the
schema and fails for a numeric leaf without a bound (issue 13 item 9)."""


def _finite(v: Any) -> float | None:
    """``v`` as a finite float, or None (not a number, NaN/inf, or an integer too large for a float)."""
    if not _is_number(v):
        return None
    try:
        x = float(v)
    except OverflowError:  # a 400-digit integer
        return None
    return x if math.isfinite(x) else None


def _interval(lo: float | None, hi: float | None, lo_open: bool, unit: str) -> str:
    left = "(" if lo_open else "["
    text = f"{left}{lo:g}, {hi:g}]" if lo is not None else f"<= {hi:g}"
    return f"{text} {unit}".rstrip()


def _register(parse: Leaf, bound: str) -> Leaf:
    _BOUNDED[parse] = bound
    return parse


def number(
    *,
    positive: bool = False,
    nonneg: bool = False,
    open01: bool = False,
    min: float | None = None,
    max: float | None = None,
    unit: str = "",
) -> Leaf:
    """A finite real number, optionally > 0, >= 0 or in the open interval (0, 1), and within
    ``[min, max]`` (the key's physical bounds, ``unit`` for the message)."""
    lo: float | None = 0.0 if positive or nonneg else min
    bound = ""
    if open01:
        bound = f"(0, 1) {unit}".rstrip()
    elif max is not None:
        bound = _interval(lo, max, positive, unit)

    def parse(v: Any) -> float:
        x = _finite(v)
        if x is None:
            raise _BadValueError(f"a finite number in {bound}" if bound else "a finite number")
        if open01 and not 0.0 < x < 1.0:
            raise _BadValueError("a number in the open interval (0, 1)")
        if positive and x <= 0 and max is None:
            raise _BadValueError("a number > 0")
        if nonneg and x < 0 and max is None:
            raise _BadValueError("a number >= 0")
        if (
            (positive and x <= 0)
            or (nonneg and x < 0)
            or (lo is not None and x < lo)
            or (max is not None and x > max)
        ):
            raise _BadValueError(f"a number in {bound}")
        return x

    return _register(parse, bound)


def integer(*, positive: bool = False, max: int | None = None, unit: str = "") -> Leaf:
    """An integer, optionally > 0, and at most ``max``."""
    bound = _interval(1 if positive else None, max, False, unit) if max is not None else ""

    def parse(v: Any) -> int:
        if not isinstance(v, int) or isinstance(v, bool):
            raise _BadValueError(f"an integer in {bound}" if bound else "an integer")
        if positive and v <= 0 and max is None:
            raise _BadValueError("an integer > 0")
        if (positive and v <= 0) or (max is not None and v > max):
            raise _BadValueError(f"an integer in {bound}")
        return v

    return _register(parse, bound)


def _array(v: Any, shape: str) -> FloatArray:
    """A list (of lists) of numbers as floats; a 400-digit integer is refused, not an OverflowError."""
    try:
        return np.asarray(v, dtype=np.float64)
    except OverflowError:
        raise _BadValueError(f"{shape} of finite numbers (one is too large for a float)") from None


def vector(
    n: int,
    *,
    positive: bool = False,
    sign: bool = False,
    max_abs: float | None = None,
    unit: str = "",
) -> Leaf:
    """A list of ``n`` finite numbers (optionally all > 0, or all +1/-1), each within ``max_abs``
    (in (0, max_abs] when positive, else in [-max_abs, max_abs])."""
    bound = ""
    if sign:
        bound = "+1 or -1"
    elif max_abs is not None:
        bound = _interval(0.0 if positive else -max_abs, max_abs, positive, unit)

    def parse(v: Any) -> FloatArray:
        if not isinstance(v, list) or len(v) != n or not all(_is_number(x) for x in v):
            raise _BadValueError(f"a list of {n} numbers")
        a = _array(v, f"a list of {n}")
        if not np.all(np.isfinite(a)):
            raise _BadValueError(f"a list of {n} finite numbers")
        if positive and np.any(a <= 0):
            raise _BadValueError(f"a list of {n} numbers > 0" + (f", each in {bound}" if bound else ""))
        if sign and not np.all(np.abs(a) == 1.0):
            raise _BadValueError(f"a list of {n} values each +1 or -1")
        if max_abs is not None and np.any(np.abs(a) > max_abs):
            raise _BadValueError(f"a list of {n} numbers each in {bound}")
        return a

    return _register(parse, bound)


def gain(n: int, *, max: float | None = None, unit: str = "") -> Leaf:
    """A positive-definite n x n gain: a list of n positive numbers (diagonal) or a full SPD matrix;
    with ``max``, each diagonal entry / the largest eigenvalue at most ``max``."""
    bound = _interval(0.0, max, True, unit) if max is not None else ""

    def parse(v: Any) -> FloatArray:
        if isinstance(v, list) and len(v) == n and all(_is_number(x) for x in v):
            d = _array(v, f"{n} diagonal entries")
            if not np.all(np.isfinite(d)) or np.any(d <= 0):
                raise _BadValueError(f"a positive-definite gain: {n} diagonal entries all > 0")
            if max is not None and np.any(d > max):
                raise _BadValueError(f"a gain with {n} diagonal entries each in {bound}")
            return np.diag(d)
        if (
            isinstance(v, list)
            and len(v) == n
            and all(isinstance(r, list) and len(r) == n and all(_is_number(x) for x in r) for r in v)
        ):
            m = _array(v, f"an {n}x{n} matrix")
            if not np.all(np.isfinite(m)) or not np.allclose(m, m.T, rtol=0.0, atol=1e-12):
                raise _BadValueError(
                    f"a symmetric positive-definite {n}x{n} matrix (this one is not symmetric)"
                )
            eig = np.linalg.eigvalsh(m)
            if np.min(eig) <= 0:
                raise _BadValueError(f"a positive-definite {n}x{n} matrix (an eigenvalue is <= 0)")
            if max is not None and np.max(eig) > max:
                raise _BadValueError(f"a positive-definite {n}x{n} matrix with eigenvalues in {bound}")
            return m
        raise _BadValueError(
            f"a positive-definite gain: a list of {n} numbers > 0 (diagonal) or an {n}x{n} matrix"
        )

    return _register(parse, bound)


def permutation(n: int) -> Leaf:
    def parse(v: Any) -> tuple[int, ...]:
        if (
            not isinstance(v, list)
            or sorted(v) != list(range(n))
            or not all(isinstance(x, int) and not isinstance(x, bool) for x in v)
        ):
            raise _BadValueError(f"a permutation of {list(range(n))}")
        return tuple(v)

    return parse


def choice(options: Sequence[str]) -> Leaf:
    def parse(v: Any) -> str:
        if v not in options:
            raise _BadValueError("one of " + ", ".join(repr(o) for o in options))
        return str(v)

    return parse


def cpu_list(*, max: int) -> Leaf:
    """A list of distinct CPU numbers in [0, ``max``] (empty or null: not set), as a sorted tuple."""
    bound = f"[0, {max}]"

    def parse(v: Any) -> tuple[int, ...]:
        if v is None:
            return ()
        if not isinstance(v, list) or not all(isinstance(x, int) and not isinstance(x, bool) for x in v):
            raise _BadValueError(f"a list of CPU numbers, each in {bound} (empty: every CPU)")
        if any(not 0 <= x <= max for x in v):
            raise _BadValueError(f"a list of CPU numbers, each in {bound}")
        if len(set(v)) != len(v):
            raise _BadValueError("a list of distinct CPU numbers (one is listed twice)")
        return tuple(sorted(v))

    return _register(parse, bound)


def boolean() -> Leaf:
    def parse(v: Any) -> bool:
        if not isinstance(v, bool):
            raise _BadValueError("true or false")
        return v

    return parse


def text() -> Leaf:
    def parse(v: Any) -> str:
        if not isinstance(v, str) or not v:
            raise _BadValueError("a non-empty string")
        return v

    return parse


def optional_text() -> Leaf:
    """A string; empty means "not set" (the documented fallback applies)."""

    def parse(v: Any) -> str:
        if v is None:
            return ""
        if not isinstance(v, str):
            raise _BadValueError("a string (empty for the default)")
        return v

    return parse


def names(n: int) -> Leaf:
    def parse(v: Any) -> tuple[str, ...]:
        if not isinstance(v, list) or len(v) != n or not all(isinstance(x, str) and x for x in v):
            raise _BadValueError(f"a list of {n} names")
        return tuple(v)

    return parse


@dataclass(frozen=True)
class Section:
    """A mapping whose keys are all known (``open_keys`` lets a section hold free driver options)."""

    fields: Mapping[str, Leaf | Section]
    open_keys: bool = False


def _device() -> Section:
    return Section({"driver": text()}, open_keys=True)


# Physical bounds (issue 13 item 9): generous enough for any real airframe, haptic device and PC, but
# excluding values that are typos or attacks (a 1e308 kg mass drove the observers to NaN). The less
# obvious ones:
#   rates <= 10 kHz: one asyncio loop on a Linux PC does not schedule tasks faster (base 500 Hz).
#   mass <= 200 kg, thrust <= 10 kN: heavy-lift multirotors (agricultural: ~100 kg take-off) with 4 g of
#     margin; gravity in [1, 30] m/s^2 leaves room for a simulated other body, not for 0 or 1e30.
#   gains <= 1000 (1e4 for the haptic k_i, k_fb_g, k_tau): Table I/II are <= 30; a gain times the
#     1-4 ms tick must stay well under 1 for the explicit laws to be stable (k_i 1e4 x 2 ms = 20 already
#     diverges, but the cross-check on observer_reinit_after_s catches that one).
#   angles within +-2 pi rad: Dynamixel single-turn position mode spans one turn.
#   durations/timeouts: tens of ms to minutes; nothing a flight waits for is longer than an hour.
#   geofence corners within +-1000 m of the mocap origin: far beyond any mocap room.
_RATE_MAX_HZ = 10_000
_GAIN_MAX = 1000.0
_ANGLE_MAX_RAD = 2.0 * math.pi

SCHEMA = Section(
    {
        "mode": choice(MODES),
        "rates": Section(
            {
                "base_hz": integer(positive=True, max=_RATE_MAX_HZ, unit="Hz"),
                "haptic_hz": integer(positive=True, max=_RATE_MAX_HZ, unit="Hz"),
                "control_hz": integer(positive=True, max=_RATE_MAX_HZ, unit="Hz"),
                "arm_bus_hz": integer(positive=True, max=_RATE_MAX_HZ, unit="Hz"),
                "diagnostics_hz": integer(positive=True, max=100, unit="Hz"),
                "status_hz": integer(positive=True, max=1000, unit="Hz"),
                "control_sync": choice(CONTROL_SYNC_SOURCES),
                "control_sync_delay_s": number(nonneg=True, max=1.0, unit="s"),
                "control_sync_slew": number(open01=True),
                "control_sync_wait_s": number(nonneg=True, max=1.0, unit="s"),
                "loop_wait": choice(("sleep", "spin")),
            }
        ),
        "uam": Section(
            {
                "nominal_mass_kg": number(positive=True, max=200.0, unit="kg"),
                "gravity_m_s2": number(min=1.0, max=30.0, unit="m/s^2"),
                "teleop": Section(
                    {
                        "v_max_m_s": vector(3, positive=True, max_abs=20.0, unit="m/s"),
                        # the haptic device's workspace: a desktop device moves its tip ~0.2 m
                        "p_h_max_m": vector(3, positive=True, max_abs=2.0, unit="m"),
                        "axis_map": permutation(3),
                        "axis_sign": vector(3, sign=True),
                        "yaw_rate_max_rad_s": number(positive=True, max=10.0, unit="rad/s"),
                    }
                ),
                "position_control": Section(
                    {"k_p": gain(3, max=_GAIN_MAX, unit="1/s^2"), "k_d": gain(3, max=_GAIN_MAX, unit="1/s")}
                ),
                "takeover_brake_accel_m_s2": number(positive=True, max=100.0, unit="m/s^2"),
                "thrust": Section(
                    {
                        "min_n": number(positive=True, max=10_000.0, unit="N"),
                        "max_n": number(positive=True, max=10_000.0, unit="N"),
                        "tilt_max_rad": number(positive=True, max=math.pi / 2, unit="rad"),
                    }
                ),
                "attitude": Section(
                    {
                        "k_r": gain(3, max=_GAIN_MAX, unit="1/s"),
                        # PX4's MC_ACRO_*_MAX tops out at 1800 deg/s = 31.4 rad/s
                        "body_rate_max_rad_s": vector(3, positive=True, max_abs=35.0, unit="rad/s"),
                    }
                ),
                "thrust_model": Section({"hover_thrust_normalized": number(open01=True)}),
                "arm": Section(
                    {
                        "haptic_gripper_open_rad": number(
                            min=-_ANGLE_MAX_RAD, max=_ANGLE_MAX_RAD, unit="rad"
                        ),
                        "haptic_gripper_closed_rad": number(
                            min=-_ANGLE_MAX_RAD, max=_ANGLE_MAX_RAD, unit="rad"
                        ),
                        "uam_gripper_open_rad": number(min=-_ANGLE_MAX_RAD, max=_ANGLE_MAX_RAD, unit="rad"),
                        "uam_gripper_closed_rad": number(min=-_ANGLE_MAX_RAD, max=_ANGLE_MAX_RAD, unit="rad"),
                        "joint_min_rad": vector(3, max_abs=_ANGLE_MAX_RAD, unit="rad"),
                        "joint_max_rad": vector(3, max_abs=_ANGLE_MAX_RAD, unit="rad"),
                    }
                ),
            }
        ),
        "observers": Section(
            {
                **{
                    name: Section(
                        {
                            "nu": number(open01=True),
                            "gamma_zeta": gain(3, max=_GAIN_MAX),
                            "gamma_chi": gain(3, max=_GAIN_MAX),
                        }
                    )
                    for name in ("control", "detection")
                },
                "gap_reinit_after_s": number(positive=True, max=10.0, unit="s"),
            }
        ),
        "detector": Section(
            {
                # force rates and forces: a 200 kg vehicle's weight is ~2 kN
                "threshold_n_s": number(positive=True, max=10_000.0, unit="N/s"),
                "trigger": choice(DETECTOR_TRIGGERS),
                "measurement_noise_n": number(positive=True, max=1000.0, unit="N"),
                "rate_process_noise_n2_s3": number(positive=True, max=1e6, unit="N^2/s^3"),
                "rearm_below_n_s": number(positive=True, max=10_000.0, unit="N/s"),
                "arm_after_quiet_s": number(nonneg=True, max=600.0, unit="s"),
                "unarmed_warn_after_s": number(positive=True, max=3600.0, unit="s"),
            }
        ),
        # T_e is 5 s in the paper; a recovery flight of more than a minute is not a recovery
        "recovery": Section(
            {
                "duration_s": number(positive=True, max=60.0, unit="s"),
                # the paper's operator flies at most 0.4 m/s (v_max); 20 m/s is beyond any UAM's manipulation
                "max_entry_speed_m_s": number(positive=True, max=20.0, unit="m/s"),
                "force_compensation": choice(FORCE_COMPENSATIONS),
                # the bias of hover and approach; averaging it longer than a minute is not a flight's
                "rebase_average_s": number(positive=True, max=60.0, unit="s"),
                "rebase_grip_open_fraction": number(open01=True),
            }
        ),
        "haptic": Section(
            {
                "urdf": text(),
                "arm_joints": names(4),
                "gripper_joint": text(),
                "tip_frame": text(),
                "m_d": gain(4, max=100.0, unit="kg m^2"),
                "d_d": gain(4, max=_GAIN_MAX, unit="N m s/rad"),
                "k_i": gain(4, max=10_000.0, unit="1/s"),
                "k_fb": gain(4, max=_GAIN_MAX, unit="N m/rad"),
                "k_recovery": gain(4, max=_GAIN_MAX, unit="1/s"),
                "recovery_max_lead_rad": number(positive=True, max=math.pi, unit="rad"),
                "observer_reinit_after_s": number(positive=True, max=1.0, unit="s"),
                "force_feedback_gain": number(nonneg=True, max=100.0),
                "gripper": Section(
                    {
                        "k_d_g": number(positive=True, max=_GAIN_MAX, unit="1/s"),
                        "k_fb_g": number(positive=True, max=10_000.0, unit="1/s^2"),
                        "k_tau": number(positive=True, max=10_000.0, unit="rad/(N m s^2)"),
                    }
                ),
                "goal_rate_max_rad_s": number(positive=True, max=100.0, unit="rad/s"),
                "homing_tolerance_rad": number(positive=True, max=math.pi, unit="rad"),
                "homing_warn_after_s": number(positive=True, max=3600.0, unit="s"),
            }
        ),
        "mocap_filter": Section(
            {
                "position_noise_m": number(positive=True, max=1.0, unit="m"),
                "acceleration_psd_m2_s3": number(positive=True, max=10_000.0, unit="m^2/s^3"),
                "gate_sigma": number(positive=True, max=1000.0, unit="sigma"),
                "max_speed_m_s": number(positive=True, max=100.0, unit="m/s"),
                "max_velocity_step_m_s": number(positive=True, max=100.0, unit="m/s"),
                "max_accel_m_s2": number(positive=True, max=1000.0, unit="m/s^2"),
                "reacquire_frames": integer(positive=True, max=1000, unit="frames"),
                "reinit_after_s": number(positive=True, max=60.0, unit="s"),
            }
        ),
        "detection_velocity": Section(
            {
                "source": choice(VELOCITY_SOURCES),
                # a vehicle whose filtered accelerometer is noisier than ~5 g needs its mount fixed first
                "accel_noise_m_s2": number(positive=True, max=50.0, unit="m/s^2"),
                "accel_noise_corner_hz": number(positive=True, max=10_000.0, unit="Hz"),
                "bias_drift_m_s2": number(positive=True, max=10.0, unit="m/s^2"),
                "initial_bias_m_s2": number(positive=True, max=20.0, unit="m/s^2"),
                "reset_innovation_m": number(positive=True, max=10.0, unit="m"),
                "max_inputs": integer(positive=True, max=100_000, unit="inputs"),
                "max_reading_age_s": number(positive=True, max=10.0, unit="s"),
                "max_accel_m_s2": number(positive=True, max=1000.0, unit="m/s^2"),
                "reset_sigma": number(positive=True, max=1000.0, unit="sigma"),
                "fallback_after_s": number(positive=True, max=3600.0, unit="s"),
            }
        ),
        "safety": Section(
            {
                "mocap_timeout_s": number(positive=True, max=10.0, unit="s"),
                "attitude_timeout_s": number(positive=True, max=10.0, unit="s"),
                "haptic_timeout_s": number(positive=True, max=10.0, unit="s"),
                "geofence": Section(
                    {
                        "min_m": vector(3, max_abs=1000.0, unit="m"),
                        "max_m": vector(3, max_abs=1000.0, unit="m"),
                        "margin_m": number(nonneg=True, max=100.0, unit="m"),
                    }
                ),
            }
        ),
        # The driver options (devices.*.*) are validated, with their own bounds, by
        # drivers/*/settings.py when the driver is chosen.
        "devices": Section({name: _device() for name in DRIVERS}),
        "recorder": Section({"queue_size": integer(positive=True, max=10_000_000, unit="messages")}),
        "service": Section(
            {
                "control_socket": optional_text(),
                "socket_group": optional_text(),
                "max_request_bytes": integer(positive=True, max=1_048_576, unit="bytes"),
                "request_timeout_s": number(positive=True, max=300.0, unit="s"),
                "max_clients": integer(positive=True, max=256),
                "max_clients_per_peer": integer(positive=True, max=256),
                "max_connections_per_s": number(positive=True, max=10_000.0, unit="/s"),
                "max_connections_per_peer_per_s": number(positive=True, max=10_000.0, unit="/s"),
                "recording_dir": optional_text(),
                "recording_max_total_bytes": integer(positive=True, max=10**15, unit="bytes"),
                "start_timeout_s": number(positive=True, max=3600.0, unit="s"),
                "stop_timeout_s": number(positive=True, max=3600.0, unit="s"),
                # Issue 15: the loops' threads' scheduling, applied by teleopd.service.realtime at start.
                "realtime": Section(
                    {
                        "policy": choice(("none", "fifo", "rr")),
                        "priority": integer(positive=True, max=99),
                        "cpus": cpu_list(max=4095),
                        "lock_memory": boolean(),
                        "gc": choice(("default", "freeze")),
                    }
                ),
                # Issue 17: the live view over the Foxglove WebSocket protocol (teleopd.record.live).
                "foxglove": Section(
                    {
                        "enabled": boolean(),
                        "host": text(),
                        "port": integer(positive=True, max=65535, unit="TCP port"),
                        "max_rate_hz": number(min=1.0, max=10_000.0, unit="Hz"),
                    }
                ),
            }
        ),
        # The simulated world's parameters: validated by drivers.sim (through teleopd.wiring).
        "sim": Section({}, open_keys=True),
        # A rehearsal's scripted operator console: validated by teleopd.console_script (through wiring).
        "console": Section({}, open_keys=True),
    }
)


# --------------------------------------------------------------------------------------------
# Merging with provenance
# --------------------------------------------------------------------------------------------
@dataclass
class _Tree:
    """A plain nested mapping plus, per dotted key path, the source that set it."""

    data: dict[str, Any] = field(default_factory=dict)
    sources: dict[str, str] = field(default_factory=dict)


MAX_FILE_BYTES = 1_048_576
"""A config file (or one ``--set`` value) larger than this is refused before it is parsed."""
MAX_NESTING = 32
"""Mappings/lists nested deeper than this are refused while composing (the schema is 4 deep)."""
_EXPONENT_FLOAT = re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$")
"""Exponent forms YAML 1.1 (PyYAML) reads as strings: ``1e-3``, ``2E5``, ``1.5e3``, ``.5e-2``."""


class _RefusedYamlError(Exception):
    """The YAML is well-formed but not allowed in a teleopd config; the message names the line."""


class _ConfigLoader(yaml.SafeLoader):
    """SafeLoader for teleopd config: YAML 1.2 exponent floats; aliases and anchors refused, nesting
    bounded, all while composing (before anything is expanded or built); duplicate keys refused."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node | None:
        event: Any = self.peek_event()  # type: ignore[no-untyped-call]
        where = f"line {event.start_mark.line + 1}" if event.start_mark is not None else "somewhere"
        if isinstance(event, yaml.AliasEvent) or getattr(event, "anchor", None) is not None:
            raise _RefusedYamlError(f"{where}: aliases/anchors are not allowed in teleopd config")
        if not isinstance(event, yaml.MappingStartEvent | yaml.SequenceStartEvent):
            return super().compose_node(parent, index)
        self._depth += 1
        try:
            if self._depth > MAX_NESTING:
                raise _RefusedYamlError(
                    f"{where}: nested deeper than {MAX_NESTING} levels of mappings/lists; "
                    "teleopd config is a few levels deep"
                )
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


# The resolver table is copied per class, but its per-character lists are shared with SafeLoader's:
# copy them so yaml.safe_load elsewhere keeps its own behaviour.
_ConfigLoader.yaml_implicit_resolvers = {
    k: list(v) for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
}
_ConfigLoader.add_implicit_resolver("tag:yaml.org,2002:float", _EXPONENT_FLOAT, list("-+.0123456789"))


MAX_INT_DIGITS = 300
"""Longest integer accepted (a float holds up to ~1.8e308): longer ones are refused at load, so no
validator (here or a driver's) meets an integer it cannot turn into a float."""


def _check_nodes(node: yaml.Node, prefix: str) -> None:
    """Refuse duplicate keys and integers of more than MAX_INT_DIGITS digits (line and key path)."""
    if isinstance(node, yaml.ScalarNode):
        if node.tag == "tag:yaml.org,2002:int":
            digits = sum(c.isdigit() for c in node.value)
            if digits > MAX_INT_DIGITS:
                raise _RefusedYamlError(
                    f"line {node.start_mark.line + 1}: {prefix.rstrip('.') or '(value)'}: an integer of "
                    f"{digits} digits; numbers in teleopd config have at most {MAX_INT_DIGITS}"
                )
    elif isinstance(node, yaml.MappingNode):
        seen: dict[Any, int] = {}
        for key_node, value_node in node.value:
            label = str(key_node.value) if isinstance(key_node, yaml.ScalarNode) else "?"
            path = f"{prefix}{label}"
            if isinstance(key_node, yaml.ScalarNode):
                ident = (key_node.tag, key_node.value)
                line = key_node.start_mark.line + 1
                if ident in seen:
                    raise _RefusedYamlError(
                        f"line {line}: {path}: duplicate key (first set on line {seen[ident]}); "
                        "keep one of them"
                    )
                seen[ident] = line
            _check_nodes(value_node, path + ".")
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            _check_nodes(item, f"{prefix.rstrip('.')}[{i}].")


def load_yaml_text(text: str, source: str) -> Any:
    """One YAML document in teleopd's config dialect -> plain values (None when empty).

    Raises:
        ConfigError: naming ``source`` and the line: malformed YAML, more than MAX_FILE_BYTES, an
            alias or anchor, nesting deeper than MAX_NESTING, a duplicate key, a value Python cannot
            build (an integer of more than 4300 digits, an impossible date).
    """
    if len(text) > MAX_FILE_BYTES:
        raise ConfigError(
            [f"{source}: {len(text)} characters, more than the {MAX_FILE_BYTES} accepted in teleopd config"]
        )
    loader = _ConfigLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_nodes(node, "")
        return loader.construct_document(node)
    except _RefusedYamlError as exc:
        raise ConfigError([f"{source}: {exc}"]) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError([f"{source}:{where}: malformed YAML: {problem}"]) from None
    except (ValueError, OverflowError) as exc:
        raise ConfigError([f"{source}: a value cannot be read: {_clip(str(exc))}"]) from None
    finally:
        loader.dispose()


def _clip(text: str, limit: int = 200) -> str:
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


def _read_yaml(path: Path) -> dict[str, Any]:
    if not path.is_file():
        raise ConfigError([f"{path}: file not found (check the path given to --config or --scenario)"])
    try:
        size = path.stat().st_size
        if size > MAX_FILE_BYTES:
            raise ConfigError(
                [f"{path}: {size} bytes, more than the {MAX_FILE_BYTES} (1 MB) accepted in teleopd config"]
            )
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError([f"{path}: cannot be read: {exc}"]) from exc
    data = load_yaml_text(text, str(path))
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError([f"{path}: the top level must be a mapping of keys, found {type(data).__name__}"])
    return data


def _overlay(
    tree: _Tree, data: Mapping[str, Any], schema: Section, source: str, prefix: str, problems: list[str]
) -> None:
    for key, value in data.items():
        path = f"{prefix}{key}"
        if not isinstance(key, str):
            problems.append(f"{source}: {path}: keys must be strings, found {key!r}")
            continue
        sub = schema.fields.get(key)
        if sub is None and not schema.open_keys:
            known = ", ".join(sorted(schema.fields)) or "(none)"
            problems.append(f"{source}: {path}: unknown key; expected one of: {known}")
            continue
        node = tree.data
        for part in prefix.rstrip(".").split(".") if prefix else []:
            node = node.setdefault(part, {})
        if sub is None and isinstance(value, dict):
            sub = Section({}, open_keys=True)  # free options of an open section merge key by key
        if isinstance(sub, Section):
            if not isinstance(value, dict):
                problems.append(f"{source}: {path}: found {_clip(repr(value))}, expected a mapping of keys")
                continue
            if not isinstance(node.get(key), dict):
                node[key] = {}
            _overlay(tree, value, sub, source, path + ".", problems)
        else:
            # A leaf (or a free option in an open section): replaced whole.
            node[key] = copy.deepcopy(value)
            tree.sources[path] = source


def parse_set_option(option: str) -> tuple[str, Any]:
    """Parse one ``--set key.path=value`` (value in YAML syntax: ``0.3``, ``[1, 2, 3]``, ``baseline``)."""
    if "=" not in option:
        raise ConfigError([f"--set {option!r}: expected key.path=value, e.g. --set detector.threshold_n_s=8"])
    key, _, raw = option.partition("=")
    key = key.strip()
    if not key or any(not part for part in key.split(".")):
        raise ConfigError([f"--set {option!r}: the key path {key!r} is empty or has an empty part"])
    value = load_yaml_text(raw, f"--set {_clip(key)}") if raw.strip() else ""
    return key, value


def _nest(key: str, value: Any) -> dict[str, Any]:
    parts = key.split(".")
    out: dict[str, Any] = {parts[-1]: value}
    for p in reversed(parts[:-1]):
        out = {p: out}
    return out


def _validate(
    tree: _Tree, schema: Section, prefix: str, node: Mapping[str, Any], problems: list[str]
) -> dict[str, Any]:
    parsed: dict[str, Any] = {}
    for key, sub in schema.fields.items():
        path = f"{prefix}{key}"
        if key not in node:
            if isinstance(sub, Section) and sub.open_keys and not sub.fields:
                parsed[key] = {}
                continue
            problems.append(f"{path}: missing; it must be set (the defaults file sets every key)")
            continue
        value = node[key]
        source = tree.sources.get(path, "config")
        if isinstance(sub, Section):
            if not isinstance(value, dict):
                problems.append(f"{source}: {path}: found {_clip(repr(value))}, expected a mapping")
                continue
            parsed[key] = _validate(tree, sub, path + ".", value, problems)
            if sub.open_keys:
                for extra, ev in value.items():
                    if extra not in sub.fields:
                        parsed[key][extra] = copy.deepcopy(ev)
        else:
            try:
                parsed[key] = sub(value)
            except _BadValueError as bad:
                problems.append(f"{source}: {path}: found {_clip(repr(value))}, expected {bad}")
    return parsed


# --------------------------------------------------------------------------------------------
# Typed records
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Rates:
    """Task rates in Hz; each divides ``base_hz`` (validated)."""

    base_hz: int
    haptic_hz: int
    control_hz: int
    arm_bus_hz: int
    diagnostics_hz: int


@dataclass(frozen=True)
class DeviceConfig:
    """Which driver a device uses and its driver-specific options (validated by that driver)."""

    driver: str
    options: Mapping[str, Any]


@dataclass(frozen=True)
class RawConfig:
    """The merged, leaf-validated configuration as plain values, with where each key came from.

    ``values`` holds numpy arrays for vectors and gains (diagonal lists expanded to matrices);
    ``plain`` is the same tree as YAML-ready builtins, for printing and for recordings.
    """

    values: Mapping[str, Any]
    plain: Mapping[str, Any]
    sources: Mapping[str, str]
    files: tuple[Path, ...]
    base_dir_of: Mapping[str, Path]


def load_raw(
    files: Sequence[Path] = (),
    overrides: Sequence[str] = (),
    *,
    defaults: Path = DEFAULT_CONFIG_PATH,
) -> RawConfig:
    """Load the defaults, overlay ``files`` in order, then ``overrides`` (``key.path=value``).

    Raises:
        ConfigError: listing every problem (file, key path, found, expected).
    """
    problems: list[str] = []
    tree = _Tree()
    all_files = (defaults, *files)
    for path in all_files:
        data = _read_yaml(Path(path))
        _overlay(tree, data, SCHEMA, str(path), "", problems)
    for option in overrides:
        key, value = parse_set_option(option)
        _overlay(tree, _nest(key, value), SCHEMA, f"--set {key}", "", problems)
    values = _validate(tree, SCHEMA, "", tree.data, problems)
    _check_cross_fields(values, tree, problems)
    if problems:
        raise ConfigError(problems)
    base_dirs: dict[str, Path] = {}
    urdf_source = tree.sources.get("haptic.urdf", str(defaults))
    base_dirs["haptic.urdf"] = Path(urdf_source).parent if not urdf_source.startswith("--set") else Path.cwd()
    return RawConfig(
        values=MappingProxyType(values),
        plain=MappingProxyType(_plain(tree.data)),
        sources=MappingProxyType(dict(tree.sources)),
        files=tuple(Path(p) for p in all_files),
        base_dir_of=MappingProxyType(base_dirs),
    )


def _plain(d: Any) -> Any:
    if isinstance(d, dict):
        return {k: _plain(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_plain(v) for v in d]
    return d


def _check_cross_fields(v: Mapping[str, Any], tree: _Tree, problems: list[str]) -> None:
    def src(path: str) -> str:
        return tree.sources.get(path, "config")

    # Each group runs only when the keys it reads parsed (their own problems are already listed).
    with contextlib.suppress(KeyError):
        _check_rates(v, src, problems)
    with contextlib.suppress(KeyError):
        _check_sync(v, src, problems)
    with contextlib.suppress(KeyError):
        _check_limits(v, src, problems)
    with contextlib.suppress(KeyError):
        _check_devices(v, src, problems)
    with contextlib.suppress(KeyError):
        _check_recording_dir(v, src, problems)
    with contextlib.suppress(KeyError):
        _check_haptic(v, src, problems)
        _check_geofence(v, src, problems)
    with contextlib.suppress(KeyError):
        _check_service(v, src, problems)
    with contextlib.suppress(KeyError):
        _check_realtime(v, src, problems)


SERVICE_BOUNDS = {
    "request_timeout_s": (0.1, 300.0),
    "max_clients": (2, 256),
    "max_clients_per_peer": (1, 256),
    "max_connections_per_s": (1.0, 10000.0),
    "max_connections_per_peer_per_s": (1.0, 10000.0),
}
"""Bounds of the control socket's limits (issue 13 item 5): at least two clients (the operator's and
one more), at most 256 (the real-clock loop's select() takes descriptors below 1024); a request timeout
long enough for a human typing into ``nc`` is not needed (clients send their request at once)."""


def _check_service(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    service = v["service"]
    for key, (low, high) in SERVICE_BOUNDS.items():
        value = service[key]
        if not low <= value <= high:
            problems.append(
                f"{src('service.' + key)}: service.{key}: found {value}, expected {low} to {high}"
            )
    if service["max_clients_per_peer"] >= service["max_clients"]:
        problems.append(
            f"{src('service.max_clients_per_peer')}: service.max_clients_per_peer: found "
            f"{service['max_clients_per_peer']}, expected fewer than service.max_clients "
            f"({service['max_clients']}), to leave room for the operator"
        )
    if service["max_connections_per_peer_per_s"] >= service["max_connections_per_s"]:
        problems.append(
            f"{src('service.max_connections_per_peer_per_s')}: service.max_connections_per_peer_per_s: "
            f"found {service['max_connections_per_peer_per_s']}, expected less than "
            f"service.max_connections_per_s ({service['max_connections_per_s']}), to leave room for the "
            "operator"
        )


def _check_realtime(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    """A real-time policy with a spinning loop (rates.loop_wait: spin) would never yield its core: a
    SCHED_FIFO/RR thread that does not sleep starves every normal thread on it (issue 15)."""
    policy = v["service"]["realtime"]["policy"]
    if policy != "none" and v["rates"]["loop_wait"] == "spin":
        problems.append(
            f"{src('service.realtime.policy')}: service.realtime.policy: found {policy!r} with "
            f"rates.loop_wait 'spin' ({src('rates.loop_wait')}): a spinning real-time thread starves the "
            "machine; set rates.loop_wait: sleep, or service.realtime.policy: none"
        )


def _check_rates(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    rates = v["rates"]
    base = rates["base_hz"]
    for key in ("haptic_hz", "control_hz", "arm_bus_hz", "diagnostics_hz"):
        r = rates[key]
        if base % r != 0:
            problems.append(
                f"{src('rates.' + key)}: rates.{key}: found {r}, expected a rate that divides "
                f"rates.base_hz = {base} exactly (e.g. {', '.join(str(d) for d in _divisors(base))})"
            )


def _check_sync(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    rates = v["rates"]
    period_s = 1.0 / rates["control_hz"]
    if rates["control_sync_delay_s"] >= period_s:
        problems.append(
            f"{src('rates.control_sync_delay_s')}: rates.control_sync_delay_s: found "
            f"{rates['control_sync_delay_s']}, expected less than one control period ({period_s:g} s)"
        )
    if rates["control_sync_wait_s"] >= period_s:
        problems.append(
            f"{src('rates.control_sync_wait_s')}: rates.control_sync_wait_s: found "
            f"{rates['control_sync_wait_s']}, expected less than one control period ({period_s:g} s)"
        )


def _check_limits(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    thrust = v["uam"]["thrust"]
    if thrust["min_n"] >= thrust["max_n"]:
        problems.append(
            f"{src('uam.thrust.max_n')}: uam.thrust.max_n: found {thrust['max_n']}, "
            f"expected more than uam.thrust.min_n = {thrust['min_n']}"
        )
    if thrust["tilt_max_rad"] >= math.pi / 2:
        problems.append(
            f"{src('uam.thrust.tilt_max_rad')}: uam.thrust.tilt_max_rad: found {thrust['tilt_max_rad']}, "
            "expected less than pi/2"
        )
    arm = v["uam"]["arm"]
    if np.any(arm["joint_min_rad"] >= arm["joint_max_rad"]):
        problems.append(
            f"{src('uam.arm.joint_max_rad')}: uam.arm.joint_max_rad: found {list(arm['joint_max_rad'])}, "
            f"expected each above uam.arm.joint_min_rad = {list(arm['joint_min_rad'])}"
        )
    if arm["haptic_gripper_open_rad"] == arm["haptic_gripper_closed_rad"]:
        problems.append(
            f"{src('uam.arm.haptic_gripper_closed_rad')}: uam.arm.haptic_gripper_closed_rad: "
            "expected a value different from uam.arm.haptic_gripper_open_rad"
        )
    det = v["detector"]
    if det["rearm_below_n_s"] >= det["threshold_n_s"]:
        problems.append(
            f"{src('detector.rearm_below_n_s')}: detector.rearm_below_n_s: found {det['rearm_below_n_s']}, "
            f"expected less than detector.threshold_n_s = {det['threshold_n_s']}"
        )


def _check_devices(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    for name, allowed in DRIVERS.items():
        driver = v["devices"][name]["driver"]
        path = f"devices.{name}.driver"
        if driver not in allowed:
            problems.append(f"{src(path)}: {path}: found {driver!r}, expected one of {', '.join(allowed)}")
        elif driver not in IMPLEMENTED_DRIVERS:
            problems.append(
                f"{src(path)}: {path}: the {driver!r} driver is not implemented in this version; "
                f"use one of {', '.join(IMPLEMENTED_DRIVERS)}"
            )


def _check_recording_dir(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    """A configured recording dir must be a directory or creatable: neither it nor a parent a file
    (the run would otherwise fail only when it opens its recording)."""
    configured = v["service"]["recording_dir"]
    if not configured:
        return
    key = "service.recording_dir"
    path = Path(configured).expanduser()
    for candidate in (path, *path.parents):
        try:
            exists, is_dir = candidate.exists(), candidate.is_dir()
        except OSError as exc:
            problems.append(f"{src(key)}: {key}: {_clip(configured)!r} cannot be checked: {exc}")
            return
        if exists and not is_dir:
            what = "is" if candidate == path else f"lies under {str(candidate)!r}, which is"
            problems.append(
                f"{src(key)}: {key}: {_clip(configured)!r} {what} a file, not a directory; "
                "set a directory (it is created when missing) or empty for the default"
            )
            return
        if exists:
            return


def _check_haptic(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    hap = v["haptic"]
    key = "haptic.observer_reinit_after_s"
    reinit = hap["observer_reinit_after_s"]
    period_s = 1.0 / v["rates"]["haptic_hz"]
    if reinit <= period_s:
        problems.append(
            f"{src(key)}: {key}: found {reinit}, expected more than one haptic period ({period_s:g} s at "
            "rates.haptic_hz), or every tick re-initialises the torque observer"
        )
    k_i_max = float(np.linalg.eigvalsh(hap["k_i"])[-1])
    if reinit * k_i_max > 1.0:
        problems.append(
            f"{src(key)}: {key}: found {reinit}, expected at most 1 / max eig(haptic.k_i) = "
            f"{1.0 / k_i_max:.4g} s: a gap bridged in one longer step makes the torque observer overshoot"
        )


def _check_geofence(v: Mapping[str, Any], src: Callable[[str], str], problems: list[str]) -> None:
    """The box must be non-empty on every axis. The line names the corner a file or --set changed (the
    defaults set both), max_m when both or neither were."""
    fence = v["safety"]["geofence"]
    lo, hi = fence["min_m"], fence["max_m"]
    empty = [f"{axis} ({a:g} >= {b:g})" for axis, a, b in zip("xyz", lo, hi, strict=True) if a >= b]
    if not empty:
        return
    key = "safety.geofence.max_m"
    if src(key) == str(DEFAULT_CONFIG_PATH) and src("safety.geofence.min_m") != str(DEFAULT_CONFIG_PATH):
        key = "safety.geofence.min_m"
    problems.append(
        f"{src(key)}: {key}: the box is empty or inverted on axis {', '.join(empty)}: expected each of "
        f"safety.geofence.max_m = {list(hi)} above safety.geofence.min_m = {list(lo)} [m, W]"
    )


def _divisors(n: int) -> list[int]:
    return [d for d in range(1, n + 1) if n % d == 0][-6:]


def dump_yaml(raw: RawConfig) -> str:
    """The resolved configuration as YAML (what ``check-config`` prints and recordings store)."""
    return yaml.safe_dump(dict(raw.plain), sort_keys=False, default_flow_style=None, width=100)


def resolve_scenario(name_or_path: str) -> Path:
    """A scenario name (``plug_pull``) or a path to a scenario file."""
    p = Path(name_or_path)
    if p.suffix in (".yaml", ".yml") or p.exists():
        return p
    candidate = SCENARIO_DIR / f"{name_or_path}.yaml"
    if not candidate.is_file():
        known = ", ".join(sorted(f.stem for f in SCENARIO_DIR.glob("*.yaml"))) or "(none)"
        raise ConfigError([f"--scenario {name_or_path!r}: no such scenario; known: {known}, or give a path"])
    return candidate
