"""The run report: the paper's Table III metric and the numbers around it, computed from a recording.

Definitions (method.md item 17 and the recorder's topics, :mod:`teleopd.record.topics`):

- ``t_release_s``: the first non-null ``/sim/truth.t_release`` (``None`` without ``/sim/truth``, e.g. a
  real flight, or if the plug never came out).
- ``t_e_s``: the first non-null ``/phase.t_e``; ``p_e`` is ``/phase.p_e_m`` of that same message. In
  baseline runs these are the shadow detection's (method.md item 16), so both modes measure from the same
  instant. Later detections (after a return to nominal) are not used.
- ``detection_delay_s`` = ``t_e_s - t_release_s``.
- ``T_e``: the recovery duration, given, or read from the resolved config stored in the recording
  (``metadata["teleopd"]["config_yaml"]``, key ``recovery.duration_s``). It is needed only when there is a
  detection; a run with a detection and no T_e anywhere is an error (never a silent default).
- ``overshoot_m`` (Table III) = max over ``t_e <= t <= t_e + T_e`` of ``||p_m(t) - p_e||`` with ``p_m``
  from ``/uam/state``; over the samples present if the run ends inside the window (then
  ``recovery_final_error_m`` is None, which says the window is incomplete).
- ``recovery_final_error_m`` = ``||p_m(t) - p_e||`` at the first finite sample with ``t >= t_e + T_e``.
- ``max_tilt_rad`` = max over ``/uam/state`` of ``arccos(cos roll cos pitch)`` (the angle between body z
  and world z).
- ``nan_count``: numeric values (fields and array elements) that are null or non-finite, over all topics
  with a schema in :data:`teleopd.record.topics.TOPIC_SCHEMAS`, not counting fields the schema declares
  nullable (a null ``t_e`` before detection is data, not a loss). Topics without a known schema are not
  counted (their nulls may be meaningful).
- ``duration_s``: last minus first message time over all topics.
- The take-over (the first ``/phase`` message with ``took_over``: teleopd begins to steer after a tick it
  did not, e.g. OFFBOARD after a pilot's take-off): ``takeover_t_s``; ``takeover_thrust_deviation`` = max
  over the setpoints sent in ``[t, t + 1 s]`` of ``|thrust_n - m^ g^| / (m^ g^)`` (nominal mass and gravity
  from the recorded config); ``takeover_altitude_change_m`` = max over ``[t, t + 2 s]`` of ``|z - z(t)|``
  (``/sim/truth.p_m`` when recorded, else ``/uam/state.p_m``); ``takeovers`` counts every such tick.
  ``detections_before_release``: detections (distinct ``/phase.t_e``) before ``t_release_s`` (a run with
  no release counts none): false detections, e.g. one caused by the take-over.
- ``disarmed_s``: the first ``/autopilot/status`` with ``armed`` false after one with it true (the flight
  ended: a landing's auto-disarm or a disarm); ``landed_at_end``: the last ``landed_state`` is ``on_ground``.

Samples whose ``p_m`` is null are skipped by the maxima. Not for the hot loop.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import yaml

from teleopd.errors import ConfigError, TeleopdError
from teleopd.record.reader import Run, series
from teleopd.record.topics import TOPIC_SCHEMAS, JsonSchema, is_nullable
from teleopd.types import FloatArray

PAPER_OVERSHOOT_BASELINE_M = 0.8934
"""Table III, real flight, baseline: max ||p_c - p_e|| over the recovery window [m]."""
PAPER_OVERSHOOT_PROPOSED_M = 0.6422
"""Table III, real flight, proposed method [m]."""
PAPER_OVERSHOOT_RATIO = 0.719
"""Table III ratio proposed / baseline as the paper rounds it (0.6422 / 0.8934 = 0.7188)."""

RECOVERY_DURATION_KEY = ("recovery", "duration_s")
"""Where T_e sits in the resolved config YAML stored in the recording."""


@dataclass(frozen=True)
class RunReport:
    """The numbers of one run (units in the names; None where the run does not define them)."""

    mode: str
    t_release_s: float | None
    t_e_s: float | None
    detection_delay_s: float | None
    overshoot_m: float | None
    recovery_final_error_m: float | None
    max_tilt_rad: float
    nan_count: int
    duration_s: float
    takeover_t_s: float | None = None
    takeover_thrust_deviation: float | None = None
    takeover_altitude_change_m: float | None = None
    takeovers: int = 0
    detections_before_release: int = 0
    disarmed_s: float | None = None
    landed_at_end: bool | None = None
    force_compensation: str | None = None
    """``recovery.force_compensation`` of the recorded config (None: not recorded, a run from before it)."""
    detector_trigger: str | None = None
    """``detector.trigger`` of the recorded config (None: not recorded, a run from before it)."""


@functools.lru_cache(maxsize=8)
def _parsed_config(text: str) -> Any:
    """The resolved config YAML a recording stores, parsed once per text (a report reads several keys of
    it). Raises yaml.YAMLError; callers only read the result."""
    return yaml.safe_load(text)


def _recorded_value(run: Run, key: tuple[str, ...]) -> Any:
    """The value at ``key`` of the recording's stored config, or None (no config stored, not YAML, absent)."""
    text = run.metadata.get("teleopd", {}).get("config_yaml")
    try:
        value: Any = _parsed_config(text) if text else None
    except yaml.YAMLError:
        return None
    for part in key:
        value = value.get(part) if isinstance(value, dict) else None
    return value


def recorded_config_text(run: Run, key: tuple[str, ...]) -> str | None:
    """The string at ``key`` (e.g. ``("recovery", "force_compensation")``) of the resolved config YAML stored
    in the recording, or None (no config stored, not YAML, key absent or not a string)."""
    value = _recorded_value(run, key)
    return value if isinstance(value, str) else None


def resolve_recovery_duration_s(run: Run, recovery_duration_s: float | None = None) -> float:
    """T_e [s]: ``recovery_duration_s`` if given, else ``recovery.duration_s`` of the config YAML stored in
    ``run.metadata["teleopd"]["config_yaml"]``. Raises ConfigError naming the file and the key when neither
    gives a finite positive number."""
    where = f"recording {run.path}"
    if recovery_duration_s is not None:
        if not (math.isfinite(recovery_duration_s) and recovery_duration_s > 0.0):
            raise ConfigError([f"{where}: recovery_duration_s must be > 0 s, got {recovery_duration_s}"])
        return float(recovery_duration_s)
    key = ".".join(RECOVERY_DURATION_KEY)
    config_yaml = run.metadata.get("teleopd", {}).get("config_yaml")
    if config_yaml is None:
        raise ConfigError(
            [
                f"{where}: T_e unknown: no metadata teleopd.config_yaml in the file and no recovery duration "
                f"given (pass recovery_duration_s, i.e. the config's {key})"
            ]
        )
    try:
        value: Any = _parsed_config(config_yaml)
    except yaml.YAMLError as exc:
        raise ConfigError([f"{where}: metadata teleopd.config_yaml is not valid YAML: {exc}"]) from exc
    for part in RECOVERY_DURATION_KEY:
        value = value.get(part) if isinstance(value, dict) else None
    if (
        isinstance(value, bool)
        or not isinstance(value, int | float)
        or not (math.isfinite(value) and value > 0)
    ):
        raise ConfigError(
            [f"{where}: config_yaml key {key}: found {value!r}, expected a number of seconds > 0"]
        )
    return float(value)


def compute_report(run: Run, recovery_duration_s: float | None = None) -> RunReport:
    """The :class:`RunReport` of ``run`` (definitions in the module docstring).

    ``recovery_duration_s``: T_e [s], overriding the recorded config. Raises TeleopdError if the run has
    no ``/uam/state`` or a detection without ``p_e_m``, ConfigError if T_e is needed and unknown.
    """
    t_state_s, p_m = series(run, "/uam/state", "p_m")
    _, euler_rad = series(run, "/uam/state", "euler_rad")
    t_release_s = true_release_s(run)
    detection = first_detection(run)
    t_e_s = None if detection is None else detection[0]

    overshoot_m: float | None = None
    final_error_m: float | None = None
    if detection is not None:
        t_e_s, p_e_m = detection
        window_end_s = t_e_s + resolve_recovery_duration_s(run, recovery_duration_s)
        error_m = np.linalg.norm(p_m - p_e_m, axis=1)
        finite = np.isfinite(error_m)
        in_window = finite & (t_state_s >= t_e_s) & (t_state_s <= window_end_s)
        if in_window.any():
            overshoot_m = float(error_m[in_window].max())
        after = np.flatnonzero(finite & (t_state_s >= window_end_s))
        if after.size:
            final_error_m = float(error_m[after[0]])

    tilt_rad = np.arccos(np.clip(np.cos(euler_rad[:, 0]) * np.cos(euler_rad[:, 1]), -1.0, 1.0))
    finite_tilt = tilt_rad[np.isfinite(tilt_rad)]
    max_tilt_rad = float(finite_tilt.max()) if finite_tilt.size else math.nan

    times_s = [float(m["t"]) for messages in run.messages.values() for m in (messages[0], messages[-1])]
    takeovers = takeover_times(run)
    takeover = (None, None) if not takeovers else takeover_figures(run, takeovers[0])
    return RunReport(
        mode=run_mode(run),
        t_release_s=t_release_s,
        t_e_s=t_e_s,
        detection_delay_s=None if t_release_s is None or t_e_s is None else t_e_s - t_release_s,
        overshoot_m=overshoot_m,
        recovery_final_error_m=final_error_m,
        max_tilt_rad=max_tilt_rad,
        nan_count=count_lost_values(run),
        duration_s=max(times_s) - min(times_s),
        takeover_t_s=takeovers[0] if takeovers else None,
        takeover_thrust_deviation=takeover[0],
        takeover_altitude_change_m=takeover[1],
        takeovers=len(takeovers),
        detections_before_release=detections_before(run, t_release_s),
        disarmed_s=disarmed_s(run),
        landed_at_end=landed_at_end(run),
        force_compensation=recorded_config_text(run, ("recovery", "force_compensation")),
        detector_trigger=recorded_config_text(run, ("detector", "trigger")),
    )


TAKEOVER_THRUST_WINDOW_S = 1.0
"""The take-over's thrust is judged over this long after it [s] (issue 12's goal: within 15 % of m^ g)."""
TAKEOVER_ALTITUDE_WINDOW_S = 2.0
"""The take-over's altitude change is judged over this long after it [s] (goal: at most 5 cm)."""


def _nominal_weight_n(run: Run) -> float | None:
    """m^ g^ [N] from the recording's stored config (None when it does not give both as numbers)."""
    mass, gravity = (
        _recorded_value(run, ("uam", "nominal_mass_kg")),
        _recorded_value(run, ("uam", "gravity_m_s2")),
    )
    if not (_is_finite_number(mass) and _is_finite_number(gravity)):
        return None
    weight = float(mass) * float(gravity)
    return weight if math.isfinite(weight) and weight > 0.0 else None


def takeover_times(run: Run) -> list[float]:
    """The times [s] of every take-over tick (``/phase.took_over``), in order."""
    return [float(m["t"]) for m in run.messages.get("/phase", []) if m.get("took_over")]


def takeover_figures(run: Run, t_to: float) -> tuple[float | None, float | None]:
    """(thrust deviation, altitude change [m]) of the take-over at ``t_to`` [s] (module docstring), each
    None when the run lacks what it needs."""
    weight = _nominal_weight_n(run)
    deviation = None
    if weight is not None:
        thrusts = [
            float(m["thrust_n"])
            for m in run.messages.get("/uam/command", [])
            if m.get("sent")
            and t_to <= float(m["t"]) <= t_to + TAKEOVER_THRUST_WINDOW_S
            and _is_finite_number(m.get("thrust_n"))
        ]
        deviation = max(abs(f - weight) / weight for f in thrusts) if thrusts else None
    topic = "/sim/truth" if run.messages.get("/sim/truth") else "/uam/state"
    zs = [
        (float(m["t"]), float(m["p_m"][2]))
        for m in run.messages.get(topic, [])
        if t_to <= float(m["t"]) <= t_to + TAKEOVER_ALTITUDE_WINDOW_S
        and isinstance(m.get("p_m"), list)
        and _is_finite_number(m["p_m"][2])
    ]
    change = max(abs(z - zs[0][1]) for _, z in zs) if zs else None
    return deviation, change


def detection_instants(run: Run) -> list[float]:
    """The distinct detection instants (``/phase.t_e``) of the run, in order [s]."""
    return sorted({float(m["t_e"]) for m in run.messages.get("/phase", []) if m.get("t_e") is not None})


def detections_before(run: Run, t_release_s: float | None) -> int:
    """Distinct detection instants (``/phase.t_e``) before ``t_release_s``; 0 when it is None."""
    if t_release_s is None:
        return 0
    return sum(1 for t in detection_instants(run) if t < t_release_s)


def delay_after(run: Run, t_release_s: float | None) -> float | None:
    """``t_e - t_release`` of the first detection at or after ``t_release_s`` [s]; None when there is no
    release or no detection after it (unlike ``detection_delay_s``, an earlier false detection is skipped)."""
    if t_release_s is None:
        return None
    later = [t for t in detection_instants(run) if t >= t_release_s]
    return later[0] - t_release_s if later else None


def disarmed_s(run: Run) -> float | None:
    """The first ``/autopilot/status`` time with ``armed`` false after one with it true (None: never)."""
    was_armed = False
    for m in run.messages.get("/autopilot/status", []):
        if m.get("armed"):
            was_armed = True
        elif was_armed:
            return float(m["t"])
    return None


def landed_at_end(run: Run) -> bool | None:
    """The last recorded ``landed_state`` is ``on_ground`` (None: the autopilot never reported one)."""
    states = [
        m.get("landed_state") for m in run.messages.get("/autopilot/status", []) if m.get("landed_state")
    ]
    return None if not states else states[-1] == "on_ground"


def count_lost_values(run: Run) -> int:
    """Numeric values that are null or non-finite where their topic's schema does not allow null.

    A message that holds no null and no non-finite float loses nothing whatever its schema
    (:func:`_has_no_loss`, a walk without the schema: ~10x cheaper); only the others are walked with it."""
    total = 0
    for topic, messages in run.messages.items():
        schema = TOPIC_SCHEMAS.get(topic)
        if schema is not None:
            total += sum(_count_lost(schema, message) for message in messages if not _has_no_loss(message))
    return total


def _has_no_loss(value: Any) -> bool:
    """True when ``value`` holds no None and no non-finite float at any depth (then :func:`_count_lost` is
    0 for any schema); False also when unsure (the exact walk decides)."""
    kind = type(value)
    if kind is float:
        return math.isfinite(value)
    if kind is int or kind is str or kind is bool:
        return True
    if kind is dict:
        return all(map(_has_no_loss, value.values()))
    if kind is list:
        try:
            return math.isfinite(sum(value))  # numbers only: finite sum <=> every element finite
        except (TypeError, OverflowError):
            return all(map(_has_no_loss, value))
    return False


def _count_lost(schema: Mapping[str, Any], value: Any) -> int:
    kind = schema.get("type")
    if is_nullable(schema) and (value is None or kind in ("number", "integer")):
        return 0
    if kind in ("number", "integer"):
        return 0 if _is_finite_number(value) else int(value is None or isinstance(value, float))
    if kind == "array":
        items: Mapping[str, Any] = schema.get("items", {})
        if value is None:
            return int(schema.get("minItems", 1)) if items.get("type") in ("number", "integer") else 0
        if isinstance(value, list):
            return sum(_count_lost(items, element) for element in value)
        return 0
    if kind == "object" and isinstance(value, dict):
        properties: Mapping[str, JsonSchema] = schema.get("properties", {})
        lost = sum(_count_lost(properties[k], v) for k, v in value.items() if k in properties)
        extra = schema.get("additionalProperties")
        if isinstance(extra, dict):
            lost += sum(_count_lost(extra, v) for k, v in value.items() if k not in properties)
        return lost
    return 0


def _is_finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _first_not_null(messages: list[dict[str, Any]], field: str) -> float | None:
    for message in messages:
        value = message.get(field)
        if value is not None:
            return float(value)
    return None


def first_detection(run: Run) -> tuple[float, FloatArray] | None:
    """``(t_e [s], p_e [m] (3,))`` from the first ``/phase`` message with a non-null ``t_e``, or None if the
    run has no detection. Raises TeleopdError if that message has no ``p_e_m``."""
    for message in run.messages.get("/phase", []):
        if message.get("t_e") is not None:
            if message.get("p_e_m") is None:
                raise TeleopdError(f"recording {run.path}: /phase at t={message['t']} has t_e but no p_e_m")
            return float(message["t_e"]), np.asarray(message["p_e_m"], dtype=np.float64)
    return None


def true_release_s(run: Run) -> float | None:
    """The first non-null ``/sim/truth.t_release`` [s], None without one."""
    return _first_not_null(run.messages.get("/sim/truth", []), "t_release")


def run_mode(run: Run) -> str:
    """The run's mode: ``/phase.mode`` of its first message, else the metadata's, else ``"unknown"``."""
    for message in run.messages.get("/phase", []):
        mode = message.get("mode")
        if isinstance(mode, str):
            return mode
    return run.metadata.get("teleopd", {}).get("mode", "unknown")


def report_to_dict(r: RunReport) -> dict[str, Any]:
    """The report as a JSON-able dict (field name -> value; None stays None)."""
    return asdict(r)


_ROWS: tuple[tuple[str, str, str], ...] = (
    ("mode", "mode", ""),
    ("force_compensation", "recovery.force_compensation", ""),
    ("detector_trigger", "detector.trigger", ""),
    ("t_release_s", "true release t_release", "s"),
    ("t_e_s", "detection instant t_e", "s"),
    ("detection_delay_s", "detection delay t_e - t_release", "s"),
    ("overshoot_m", "overshoot max||p - p_e|| (Table III)", "m"),
    ("recovery_final_error_m", "error ||p - p_e|| at t_e + T_e", "m"),
    ("max_tilt_rad", "max tilt", "rad"),
    ("nan_count", "null / non-finite values", ""),
    ("duration_s", "duration", "s"),
    ("takeover_t_s", "take-over at", "s"),
    ("takeover_thrust_deviation", "take-over: max |thrust - m^g| / m^g, 1 s", ""),
    ("takeover_altitude_change_m", "take-over: max altitude change, 2 s", "m"),
    ("takeovers", "take-overs", ""),
    ("detections_before_release", "detections before the release", ""),
    ("disarmed_s", "disarmed at", "s"),
    ("landed_at_end", "on the ground at the end", ""),
)
"""(field, label, unit) of the text tables, in display order."""


def _cell(value: Any, unit: str) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, str | int):  # (a bool too)
        return str(value).lower() if isinstance(value, bool) else str(value)
    text = f"{value:.4f} {unit}".rstrip()
    if unit == "rad" and math.isfinite(value):
        text += f" ({math.degrees(value):.2f} deg)"
    return text


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]
    lines = [
        "  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip()
        for row in [header, *rows]
    ]
    lines.insert(1, "  ".join("-" * width for width in widths))
    return "\n".join(lines)


def format_report(r: RunReport) -> str:
    """An aligned two-column text table of the report (for the CLI)."""
    values = report_to_dict(r)
    return _table(["metric", "value"], [[label, _cell(values[f], unit)] for f, label, unit in _ROWS])


def run_label(r: RunReport) -> str:
    """A run's column label: its mode, with the recovery options when recorded (``proposed (rebase,
    decrease)``); the options are left out of a baseline's label (no recovery flies)."""
    options = [o for o in (r.force_compensation, r.detector_trigger) if o is not None]
    return f"{r.mode} ({', '.join(options)})" if options and r.mode != "baseline" else r.mode


def format_comparisons(reports: Sequence[RunReport]) -> str:
    """Any number of reports (at least two) side by side, each column labelled with :func:`run_label`
    (and its position, ``1: ...``), with one more row: each run's overshoot divided by the reference's,
    the reference being the first baseline run (else the first run), and the paper's Table III figures.
    Two reports: :func:`format_comparison` (the paper's layout)."""
    if len(reports) < 2:
        raise ValueError("format_comparisons: needs at least two reports")
    if len(reports) == 2:
        return format_comparison(reports[0], reports[1])
    ref_i = next((i for i, r in enumerate(reports) if r.mode == "baseline"), 0)
    ref = reports[ref_i]
    values = [report_to_dict(r) for r in reports]
    rows = [[label, *(_cell(v[f], unit) for v in values)] for f, label, unit in _ROWS]
    ratios = []
    for r in reports:
        if r.overshoot_m is None or ref.overshoot_m is None or ref.overshoot_m <= 0.0:
            ratios.append("n/a")
        else:
            ratios.append(f"{r.overshoot_m / ref.overshoot_m:.3f}")
    rows.append([f"overshoot / run {ref_i + 1}'s", *ratios])
    rows.append(
        [
            "paper, real flight (Table III): baseline "
            f"{PAPER_OVERSHOOT_BASELINE_M:.4f} m, proposed {PAPER_OVERSHOOT_PROPOSED_M:.4f} m, "
            f"ratio {PAPER_OVERSHOOT_RATIO:.3f}",
            *["" for _ in reports],
        ]
    )
    header = ["metric", *(f"{i + 1}: {run_label(r)}" for i, r in enumerate(reports))]
    return _table(header, rows)


def format_comparison(a: RunReport, b: RunReport) -> str:
    """Two reports side by side with the paper's real-flight Table III figures.

    If the two modes are ``baseline`` and ``proposed`` (in either order) the columns are baseline then
    proposed and the ratio is proposed / baseline; otherwise the columns keep the order given and the
    ratio is b / a.
    """
    if {a.mode, b.mode} == {"baseline", "proposed"}:
        first, second = (a, b) if a.mode == "baseline" else (b, a)
        names, ratio_label = ["baseline", "proposed"], "proposed / baseline"
    else:
        first, second = a, b
        names, ratio_label = [f"a: {a.mode}", f"b: {b.mode}"], "b / a"
    left, right = report_to_dict(first), report_to_dict(second)
    rows = [[label, _cell(left[f], unit), _cell(right[f], unit), ""] for f, label, unit in _ROWS]
    ratio = (
        None
        if first.overshoot_m is None or second.overshoot_m is None or first.overshoot_m <= 0.0
        else second.overshoot_m / first.overshoot_m
    )
    rows[[f for f, _, _ in _ROWS].index("overshoot_m")][3] = "n/a" if ratio is None else f"{ratio:.3f}"
    rows.append(
        [
            "paper, real flight (Table III)",
            _cell(PAPER_OVERSHOOT_BASELINE_M, "m"),
            _cell(PAPER_OVERSHOOT_PROPOSED_M, "m"),
            f"{PAPER_OVERSHOOT_RATIO:.3f}",
        ]
    )
    return _table(["metric", *names, f"ratio {ratio_label}"], rows)
