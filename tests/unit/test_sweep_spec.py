"""The sweep spec (teleopd.study.spec): parsing, the errors naming file and key before any run, and the
--set options of a run."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from teleopd.config import parse_set_option
from teleopd.errors import ConfigError
from teleopd.study.spec import format_set_option, load_spec

GOOD: dict[str, Any] = {
    "scenario": "plug_pull",
    "duration_s": 22,
    "set": {"sim.autopilot.start": "air_offboard", "console.actions": []},
    "variants": {
        "baseline": {"mode": "baseline"},
        "proposed": {"mode": "proposed"},
        "rebase": {"mode": "proposed", "set": {"recovery.force_compensation": "rebase"}},
    },
    "parameters": {
        "sim.operator.reaction_time_s": {"range": [0.15, 0.6]},
        "sim.plug.withdrawal_force_n": {"range": [5.0, 25.0]},
        "sim.uam.mass_kg": {"values": [2.43, 2.7, 2.97]},
    },
    "design": {"kind": "sobol", "samples": 256, "seed": 0},
}


def write(tmp_path: Path, spec: dict[str, Any]) -> Path:
    path = tmp_path / "spec.yaml"
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def changed(**parts: Any) -> dict[str, Any]:
    spec = yaml.safe_load(yaml.safe_dump(GOOD, sort_keys=False))
    spec.update(parts)
    return spec


def problems_of(tmp_path: Path, spec: dict[str, Any]) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_spec(write(tmp_path, spec))
    return info.value.problems


def test_the_issue_spec_parses_with_its_variants_parameters_and_run_overrides(tmp_path: Path) -> None:
    spec = load_spec(write(tmp_path, GOOD))
    assert [v.name for v in spec.variants] == ["baseline", "proposed", "rebase"]
    assert spec.duration_s == 22.0
    assert spec.scenario_path.name == "plug_pull.yaml"
    point = {"sim.operator.reaction_time_s": 0.2, "sim.plug.withdrawal_force_n": 7.5, "sim.uam.mass_kg": 2.7}
    assert spec.overrides(spec.variant("rebase"), point) == [
        'sim.autopilot.start="air_offboard"',
        "console.actions=[]",
        'mode="proposed"',
        'recovery.force_compensation="rebase"',
        "sim.operator.reaction_time_s=0.2",
        "sim.plug.withdrawal_force_n=7.5",
        "sim.uam.mass_kg=2.7",
    ]


@pytest.mark.parametrize(
    ("spec", "key", "says"),
    [
        (changed(sweeps=3), "sweeps", "unknown key"),
        (
            changed(parameters={"sim.operator.reaction_time_s": {"range": [0.6, 0.15]}}),
            "parameters.sim.operator.reaction_time_s.range",
            "min 0.6 > max 0.15",
        ),
        (
            changed(parameters={"sim.uam.mass_kg": {"range": [2, 3], "step": 3}}),
            "parameters.sim.uam.mass_kg.step",
            "unknown key",
        ),
        (changed(design={"kind": "random"}), "design.samples", "no samples"),
        (changed(design={"kind": "sobol", "samples": 500}), "design.samples", "power of 2 (e.g. 256 or 512)"),
        (changed(design={"kind": "latin"}), "design.kind", "grid, random, sobol"),
        (changed(design={"kind": "grid"}), "parameters.sim.operator.reaction_time_s", "range with steps"),
        (changed(variants={"a b": {"mode": "baseline"}}), "variants.a b", "letters, digits"),
        (changed(variants={"x": {"mode": "fast"}}), "variants.x.mode", "baseline, proposed"),
        (
            changed(variants={"x": {"set": {"sim.uam.mass_kg": 2.5}}}),
            "variants.x.set.sim.uam.mass_kg",
            "also a swept parameter",
        ),
        (changed(duration_s=-1), "duration_s", "> 0"),
    ],
)
def test_a_bad_spec_is_an_error_naming_the_file_and_the_key(
    tmp_path: Path, spec: dict[str, Any], key: str, says: str
) -> None:
    problems = problems_of(tmp_path, spec)
    assert any(p.startswith(f"{tmp_path / 'spec.yaml'}: {key}: ") and says in p for p in problems), problems


@pytest.mark.parametrize(
    ("spec", "key", "says"),
    [
        (
            changed(variants={"rebase": {"set": {"recovery.force_compensaton": "rebase"}}}),
            "variants.rebase.set.recovery.force_compensaton",
            "unknown key",
        ),
        (
            changed(variants={"rebase": {"set": {"recovery.force_compensation": "rebased"}}}),
            "variants.rebase.set.recovery.force_compensation",
            "'keep', 'zero', 'rebase'",
        ),
        (
            changed(parameters={"sim.operator.reaction_s": {"range": [0.15, 0.6]}}),
            "parameters.sim.operator.reaction_s",
            "unknown key",
        ),
        (
            changed(parameters={"sim.uam.mass_kg": {"range": [-1.0, 2.7]}}),
            "parameters.sim.uam.mass_kg",
            "parameters at their min",
        ),
        (changed(set={"detector.treshold_n_s": 8}), "set.detector.treshold_n_s", "unknown key"),
    ],
)
def test_config_keys_are_checked_through_the_set_machinery_before_any_run(
    tmp_path: Path, spec: dict[str, Any], key: str, says: str
) -> None:
    problems = problems_of(tmp_path, spec)
    assert any(p.startswith(f"{tmp_path / 'spec.yaml'}: {key}: ") and says in p for p in problems), problems


def test_a_cross_field_problem_at_a_parameter_end_names_the_spec_and_the_variant(tmp_path: Path) -> None:
    # the thrust limit (48 N) is below the weight at the high end of this mass range
    problems = problems_of(tmp_path, changed(parameters={"sim.uam.mass_kg": {"range": [2.5, 6.0]}}))
    assert any("thrust_max_n" in p and "parameters at their max" in p for p in problems), problems


def test_a_relative_scenario_path_is_looked_up_beside_the_spec(tmp_path: Path, root: Path) -> None:
    (tmp_path / "my.yaml").write_text((root / "config/scenarios/plug_pull.yaml").read_text())
    spec = load_spec(write(tmp_path, changed(scenario="my.yaml")))
    assert spec.scenario_path == (tmp_path / "my.yaml").resolve()


settable = st.recursive(
    st.none()
    | st.booleans()
    | st.integers()
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(alphabet=st.characters(blacklist_categories=("Cs", "Cc")), max_size=8),
    lambda children: (
        st.lists(children, max_size=3)
        | st.dictionaries(st.text("abc_", min_size=1, max_size=3), children, max_size=3)
    ),
    max_leaves=8,
)


@given(value=settable)
def test_a_set_option_parses_back_to_the_same_value(value: Any) -> None:
    key, parsed = parse_set_option(format_set_option("a.b", value))
    assert key == "a.b"
    assert parsed == value
    if isinstance(value, float):
        assert type(parsed) is float and (math.copysign(1, parsed) == math.copysign(1, value))
