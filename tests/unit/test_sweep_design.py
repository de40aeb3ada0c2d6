"""The sweep's designs (teleopd.study.design): grid, random and sobol points, and the runs' world seeds."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from teleopd.study.design import design_points, world_seed
from teleopd.study.spec import parse_spec


def spec_with(parameters: dict[str, Any], design: dict[str, Any]) -> Any:
    return parse_spec(
        {"variants": {"baseline": {"mode": "baseline"}}, "parameters": parameters, "design": design},
        Path("s.yaml"),
    )


def test_a_grid_is_the_product_of_the_values_and_stepped_ranges_first_parameter_slowest() -> None:
    spec = spec_with({"a": {"range": [0.0, 1.0], "steps": 3}, "b": {"values": ["x", "y"]}}, {"kind": "grid"})
    assert design_points(spec) == [
        {"a": 0.0, "b": "x"},
        {"a": 0.0, "b": "y"},
        {"a": 0.5, "b": "x"},
        {"a": 0.5, "b": "y"},
        {"a": 1.0, "b": "x"},
        {"a": 1.0, "b": "y"},
    ]


@pytest.mark.parametrize("kind", ["random", "sobol"])
def test_drawn_points_lie_in_their_ranges_take_listed_values_and_repeat_with_the_seed(kind: str) -> None:
    params = {"r": {"range": [0.15, 0.6]}, "m": {"values": [2.43, 2.7, 2.97]}}
    points = design_points(spec_with(params, {"kind": kind, "samples": 64, "seed": 3}))
    assert len(points) == 64
    r = np.array([p["r"] for p in points])
    assert r.min() >= 0.15 and r.max() <= 0.6
    assert {p["m"] for p in points} == {2.43, 2.7, 2.97}
    assert points == design_points(spec_with(params, {"kind": kind, "samples": 64, "seed": 3}))
    assert points != design_points(spec_with(params, {"kind": kind, "samples": 64, "seed": 4}))


def test_sobol_points_fill_the_range_more_evenly_than_random_ones() -> None:
    params = {"r": {"range": [0.0, 1.0]}}
    for kind, most in (("sobol", 1), ("random", 8)):
        points = design_points(spec_with(params, {"kind": kind, "samples": 64, "seed": 0}))
        counts = np.histogram([p["r"] for p in points], bins=64, range=(0.0, 1.0))[0]
        if kind == "sobol":
            assert counts.max() <= most  # one point in each 1/64th: a scrambled Sobol' net
        else:
            assert counts.max() > 1  # random points cluster (this seed: some bin holds two or more)


def test_a_run_s_world_seed_depends_on_the_design_seed_and_its_index_only() -> None:
    seeds = [world_seed(0, i) for i in range(100)]
    assert len(set(seeds)) == 100
    assert seeds[:10] == [world_seed(0, i) for i in range(10)]
    assert world_seed(1, 0) != world_seed(0, 0)
    assert all(0 <= s < 2**32 for s in seeds)
