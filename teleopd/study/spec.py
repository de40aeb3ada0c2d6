"""The sweep spec (``teleopd sweep SPEC.yaml``): what to fly, parsed and checked before any run.

A spec file (config/sweeps/ holds examples)::

    scenario: plug_pull            # a name in config/scenarios, or a path (relative: to the spec's folder)
    duration_s: 23                 # optional: simulated seconds of each run (default: the scenario's
                                   # sim.duration_s, after `set`)
    set:                           # optional: config overrides common to every run (keys as `--set` takes)
      sim.autopilot.start: air_offboard
    variants:                      # each sample is flown once per variant
      baseline: {mode: baseline}
      rebase: {mode: proposed, set: {recovery.force_compensation: rebase}}
    parameters:                    # config keys (any key `--set` accepts, sim.* included)
      sim.operator.reaction_time_s: {range: [0.15, 0.6]}          # a grid also needs `steps: N`
      sim.uam.mass_kg: {values: [2.43, 2.7, 2.97]}
    design: {kind: sobol, samples: 256, seed: 0}                  # grid | random | sobol

Every key of a run's config goes through the same machinery as ``--set`` (:func:`teleopd.wiring.
load_params`): :func:`load_spec` builds each variant's config at the low and at the high end of every
parameter, so an unknown key, a value out of a key's range or a variant setting an unknown key is an error
naming the spec file and the spec's key, before any run. The order of a run's overrides: ``set``, the
variant's ``mode``, the variant's ``set``, then the parameters (a parameter may not also be set by a
variant: its sampled value would be lost).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from teleopd import __version__
from teleopd.config import load_yaml_text, resolve_scenario
from teleopd.errors import ConfigError

DESIGN_KINDS = ("grid", "random", "sobol")
TOP_KEYS = ("scenario", "duration_s", "set", "variants", "parameters", "design")
VARIANT_KEYS = ("mode", "set")
PARAMETER_KEYS = ("range", "steps", "values")
DESIGN_KEYS = ("kind", "samples", "seed")
MODES = ("baseline", "proposed")
VARIANT_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")
"""Variant names go into file names and CSV cells: letters, digits, ``_ . -``."""


@dataclass(frozen=True)
class Parameter:
    """One swept config key: a ``range`` [low, high] (a grid of ``steps`` points when given) or ``values``."""

    key: str
    low: float | None = None
    high: float | None = None
    steps: int | None = None
    values: tuple[Any, ...] | None = None

    def grid_values(self) -> tuple[Any, ...]:
        """The points a grid takes: ``values``, or ``steps`` evenly spaced points of the range (ends
        included; one step: the low end)."""
        if self.values is not None:
            return self.values
        assert self.low is not None and self.high is not None and self.steps is not None
        if self.steps == 1:
            return (self.low,)
        span = self.high - self.low
        return tuple(self.low + span * i / (self.steps - 1) for i in range(self.steps))

    def resolved(self) -> dict[str, Any]:
        if self.values is not None:
            return {"values": list(self.values)}
        out: dict[str, Any] = {"range": [self.low, self.high]}
        if self.steps is not None:
            out["steps"] = self.steps
        return out


@dataclass(frozen=True)
class Variant:
    """How one variant differs: its ``mode`` (None: the scenario's) and config overrides."""

    name: str
    mode: str | None
    overrides: tuple[tuple[str, Any], ...]


@dataclass(frozen=True)
class Design:
    kind: str
    samples: int | None
    seed: int


@dataclass(frozen=True)
class SweepSpec:
    """A parsed and checked spec (see the module docstring). ``scenario_path`` is resolved."""

    path: Path
    scenario_path: Path
    duration_s: float | None
    common: tuple[tuple[str, Any], ...]
    variants: tuple[Variant, ...]
    parameters: tuple[Parameter, ...]
    design: Design

    def overrides(self, variant: Variant, point: Mapping[str, Any]) -> list[str]:
        """The ``--set`` options of one run: the common set, the variant's mode and set, the point."""
        options = [format_set_option(k, v) for k, v in self.common]
        if variant.mode is not None:
            options.append(format_set_option("mode", variant.mode))
        options += [format_set_option(k, v) for k, v in variant.overrides]
        options += [format_set_option(p.key, point[p.key]) for p in self.parameters]
        return options

    def resolved(self) -> dict[str, Any]:
        """The spec with every default filled in, as plain YAML values (``DIR/spec.yaml``; a resumed sweep
        must have the same)."""
        return {
            "scenario": str(self.scenario_path),
            "duration_s": self.duration_s,
            "set": dict(self.common),
            "variants": {v.name: {"mode": v.mode, "set": dict(v.overrides)} for v in self.variants},
            "parameters": {p.key: p.resolved() for p in self.parameters},
            "design": {"kind": self.design.kind, "samples": self.design.samples, "seed": self.design.seed},
        }

    def variant(self, name: str) -> Variant:
        for v in self.variants:
            if v.name == name:
                return v
        raise KeyError(name)


def format_set_option(key: str, value: Any) -> str:
    """``key=value`` for ``--set``, with ``value`` in YAML flow syntax that parses back to the same value
    (:func:`teleopd.config.parse_set_option`): floats keep every digit and always a ``.`` (YAML 1.1 reads
    ``1e-05`` as a string), strings are double-quoted. Raises ValueError for a non-finite float or a type
    YAML cannot carry."""
    return f"{key}={_flow(value)}"


def _flow(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if not math.isfinite(value):
            raise ValueError(f"cannot pass a non-finite number {value!r} to --set")
        text = repr(value)
        if "e" in text and "." not in text.split("e")[0]:
            mantissa, exponent = text.split("e")
            text = f"{mantissa}.0e{exponent if exponent[0] in '+-' else '+' + exponent}"
        elif "e" in text and text.split("e")[1][0] not in "+-":
            mantissa, exponent = text.split("e")
            text = f"{mantissa}e+{exponent}"
        return text
    if isinstance(value, str):
        escaped = value.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n").replace("\t", "\\t")
        return f'"{escaped}"'
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_flow(v) for v in value) + "]"
    if isinstance(value, Mapping):
        return "{" + ", ".join(f"{_flow(str(k))}: {_flow(v)}" for k, v in value.items()) + "}"
    raise ValueError(f"cannot pass a {type(value).__name__} to --set")


def load_spec(path: Path, *, check_config: bool = True) -> SweepSpec:
    """Read, parse and check the spec at ``path``.

    ``check_config``: also build every variant's config at both ends of the parameters (about 0.1 s each)
    through :func:`teleopd.wiring.load_params`. Raises ConfigError listing every problem, each naming the
    file and the spec key (``SPEC: parameters.sim.uam.mass_kg.range: ...``).
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([f"{path}: cannot read the sweep spec: {exc}"]) from exc
    data = load_yaml_text(text, str(path))
    spec = parse_spec(data, path)
    if check_config:
        check_spec_config(spec)
    return spec


def parse_spec(data: Any, path: Path) -> SweepSpec:
    """The spec's structure (keys, types, ranges, design) checked; not yet its config keys
    (:func:`check_spec_config`). Raises ConfigError listing every problem."""
    where = str(path)
    problems: list[str] = []

    def bad(key: str, message: str) -> None:
        problems.append(f"{where}: {key}: {message}")

    if not isinstance(data, Mapping):
        raise ConfigError(
            [f"{where}: found {type(data).__name__}, expected a mapping of {', '.join(TOP_KEYS)}"]
        )
    _unknown(data, TOP_KEYS, "", bad)

    scenario_path = Path()
    scenario = data.get("scenario", "plug_pull")
    if not isinstance(scenario, str) or not scenario:
        bad("scenario", f"found {scenario!r}, expected a scenario name (config/scenarios) or a path")
    else:
        local = path.parent / scenario
        try:
            scenario_path = (local if local.is_file() else resolve_scenario(scenario)).resolve()
        except ConfigError as exc:
            bad("scenario", "; ".join(exc.problems))
        else:
            if not scenario_path.is_file():
                bad("scenario", f"no such file {scenario_path}")

    duration_s: float | None = None
    if data.get("duration_s") is not None:
        d = data["duration_s"]
        if isinstance(d, bool) or not isinstance(d, int | float) or not (math.isfinite(d) and d > 0):
            bad("duration_s", f"found {d!r}, expected a number of seconds > 0 (or leave it out)")
        else:
            duration_s = float(d)

    common = _overrides(data.get("set"), "set", bad)

    variants: list[Variant] = []
    raw_variants = data.get("variants")
    if not isinstance(raw_variants, Mapping) or not raw_variants:
        bad("variants", f"found {raw_variants!r}, expected a mapping name -> {{mode: ..., set: {{...}}}}")
    else:
        for name, body in raw_variants.items():
            key = f"variants.{name}"
            if not isinstance(name, str) or not VARIANT_NAME.match(name):
                bad(key, "a variant name is letters, digits, '_', '.', '-' (it names files and CSV cells)")
                continue
            if body is None:
                body = {}
            if not isinstance(body, Mapping):
                bad(key, f"found {body!r}, expected a mapping with mode and/or set")
                continue
            _unknown(body, VARIANT_KEYS, key + ".", bad)
            mode = body.get("mode")
            if mode is not None and mode not in MODES:
                bad(f"{key}.mode", f"found {mode!r}, expected one of {', '.join(MODES)}")
                mode = None
            variants.append(Variant(name, mode, _overrides(body.get("set"), f"{key}.set", bad)))

    parameters: list[Parameter] = []
    raw_parameters = data.get("parameters", {})
    if raw_parameters is None:
        raw_parameters = {}
    if not isinstance(raw_parameters, Mapping):
        bad("parameters", f"found {raw_parameters!r}, expected a mapping config.key -> {{range: ...}}")
        raw_parameters = {}
    for pkey, body in raw_parameters.items():
        parameter = _parameter(pkey, body, bad)
        if parameter is not None:
            parameters.append(parameter)
            for v in variants:
                if any(k == pkey for k, _ in v.overrides):
                    bad(
                        f"variants.{v.name}.set.{pkey}",
                        "is also a swept parameter (its samples would be lost)",
                    )

    design = _design(data.get("design"), parameters, bad)
    if problems:
        raise ConfigError(problems)
    assert design is not None
    return SweepSpec(
        path=path,
        scenario_path=scenario_path,
        duration_s=duration_s,
        common=common,
        variants=tuple(variants),
        parameters=tuple(parameters),
        design=design,
    )


def _unknown(data: Mapping[Any, Any], known: Sequence[str], prefix: str, bad: Any) -> None:
    for key in data:
        if key not in known:
            bad(f"{prefix}{key}", f"unknown key; expected one of: {', '.join(known)}")


def _overrides(value: Any, key: str, bad: Any) -> tuple[tuple[str, Any], ...]:
    if value is None:
        return ()
    if not isinstance(value, Mapping):
        bad(key, f"found {value!r}, expected a mapping config.key -> value (the keys `--set` takes)")
        return ()
    out: list[tuple[str, Any]] = []
    for k, v in value.items():
        if not isinstance(k, str) or not k or any(not part for part in k.split(".")):
            bad(f"{key}.{k}", "expected a config key path like recovery.force_compensation")
            continue
        try:
            format_set_option(k, v)
        except ValueError as exc:
            bad(f"{key}.{k}", str(exc))
            continue
        out.append((k, v))
    return tuple(out)


def _number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _parameter(key: Any, body: Any, bad: Any) -> Parameter | None:
    where = f"parameters.{key}"
    if not isinstance(key, str) or not key or any(not part for part in key.split(".")):
        bad(where, "expected a config key path like sim.operator.reaction_time_s")
        return None
    if not isinstance(body, Mapping):
        bad(
            where,
            f"found {body!r}, expected {{range: [min, max]}} (steps: N for a grid) or {{values: [...]}}",
        )
        return None
    _unknown(body, PARAMETER_KEYS, where + ".", bad)
    if ("range" in body) == ("values" in body):
        bad(where, "give exactly one of range: [min, max] and values: [...]")
        return None
    if "values" in body:
        values = body["values"]
        if "steps" in body:
            bad(f"{where}.steps", "steps go with a range, not with values")
        if not isinstance(values, list) or not values:
            bad(f"{where}.values", f"found {values!r}, expected a non-empty list")
            return None
        for i, v in enumerate(values):
            try:
                format_set_option(key, v)
            except ValueError as exc:
                bad(f"{where}.values[{i}]", str(exc))
                return None
            if isinstance(v, list | Mapping):
                bad(f"{where}.values[{i}]", f"found {v!r}, expected a scalar (number, text, true/false)")
                return None
        return Parameter(key, values=tuple(values))
    span = body["range"]
    if not (isinstance(span, list) and len(span) == 2 and all(_number(v) for v in span)):
        bad(f"{where}.range", f"found {span!r}, expected [min, max], two finite numbers")
        return None
    low, high = float(span[0]), float(span[1])
    if low > high:
        bad(f"{where}.range", f"min {span[0]} > max {span[1]}; expected [min, max] with min <= max")
        return None
    steps = body.get("steps")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        bad(f"{where}.steps", f"found {steps!r}, expected a whole number >= 1")
        return None
    return Parameter(key, low=low, high=high, steps=steps)


def _design(body: Any, parameters: Sequence[Parameter], bad: Any) -> Design | None:
    if not isinstance(body, Mapping):
        bad("design", f"found {body!r}, expected {{kind: grid | random | sobol, samples: N, seed: S}}")
        return None
    _unknown(body, DESIGN_KEYS, "design.", bad)
    kind = body.get("kind")
    if kind not in DESIGN_KINDS:
        bad("design.kind", f"found {kind!r}, expected one of {', '.join(DESIGN_KINDS)}")
        return None
    seed = body.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        bad("design.seed", f"found {seed!r}, expected a whole number >= 0")
        return None
    samples = body.get("samples")
    if kind == "grid":
        if samples is not None:
            bad("design.samples", "a grid's points are its parameters' values: leave samples out")
            return None
        if not parameters:
            bad("parameters", "a grid needs at least one parameter")
            return None
        for p in parameters:
            if p.values is None and p.steps is None:
                bad(f"parameters.{p.key}", "a grid needs values: [...] or a range with steps: N")
                return None
        return Design(kind, None, seed)
    for p in parameters:
        if p.steps is not None:
            bad(f"parameters.{p.key}.steps", f"steps are for a grid; a {kind} design draws from the range")
            return None
    if samples is None:
        bad("design.samples", f"no samples: a {kind} design needs samples: N (N >= 1)")
        return None
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        bad("design.samples", f"found {samples!r}, expected a whole number >= 1")
        return None
    if kind == "sobol":
        if not parameters:
            bad("parameters", "a sobol design needs at least one parameter (random draws seeds only)")
            return None
        if samples & (samples - 1):
            below, above = 1 << (samples.bit_length() - 1), 1 << samples.bit_length()
            bad(
                "design.samples",
                f"found {samples}: a sobol design keeps its balance only with a power of 2 "
                f"(e.g. {below} or {above})",
            )
            return None
    return Design(kind, samples, seed)


def check_spec_config(spec: SweepSpec) -> None:
    """Build each variant's config at the low and at the high end of every parameter (first and last of
    ``values``) through :func:`teleopd.wiring.load_params`, the ``--set`` machinery. Raises ConfigError
    whose problems name the spec file and the spec key that set the offending config key."""
    from teleopd.wiring import load_params

    origin: dict[str, str] = {k: f"set.{k}" for k, _ in spec.common}
    ends: list[tuple[str, dict[str, Any]]] = []
    for label, pick in (("min", 0), ("max", -1)):
        point: dict[str, Any] = {}
        for p in spec.parameters:
            point[p.key] = p.values[pick] if p.values is not None else (p.low if pick == 0 else p.high)
        ends.append((label, point))
    problems: list[str] = []
    for variant in spec.variants:
        names = dict(origin)
        names["mode"] = f"variants.{variant.name}.mode"
        names.update({k: f"variants.{variant.name}.set.{k}" for k, _ in variant.overrides})
        names.update({p.key: f"parameters.{p.key}" for p in spec.parameters})
        for label, point in ends if spec.parameters else ends[:1]:
            try:
                load_params([spec.scenario_path], spec.overrides(variant, point))
            except ConfigError as exc:
                for problem in exc.problems:
                    line = _relabel(problem, names, spec.path)
                    context = (
                        f" (variant {variant.name}, parameters at their {label})" if spec.parameters else ""
                    )
                    if line + context not in problems:
                        problems.append(line + context)
    if problems:
        raise ConfigError(sorted(set(problems), key=problems.index))


def _relabel(problem: str, names: Mapping[str, str], spec_path: Path) -> str:
    """``--set KEY: ...`` -> ``SPEC: <spec key>: ...``; other problems (a cross-field check naming the
    scenario file) are prefixed with the spec file."""
    if problem.startswith("--set "):
        key, sep, rest = problem[len("--set ") :].partition(": ")
        if sep and key in names:
            return f"{spec_path}: {names[key]}: {rest}"
    return f"{spec_path}: {problem}"


def spec_header() -> dict[str, str]:
    """What ``DIR/spec.yaml`` notes beside the resolved spec (not compared on resume)."""
    return {"teleopd_version": __version__}
