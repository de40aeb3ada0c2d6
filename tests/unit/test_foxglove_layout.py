"""The shipped Foxglove layout (docs/foxglove/teleopd.json) plots fields that the recorder records: every
message path names a topic of :data:`teleopd.record.topics.TOPIC_SCHEMAS`, a field of its schema and, for
an array, an index inside it; the layout tree shows every configured panel; the paper's plots are there."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from teleopd.record.topics import TOPIC_SCHEMAS

LAYOUT = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "teleopd.json"
PATH = re.compile(r"^(?P<topic>(/[a-z_]+)+)\.(?P<field>[A-Za-z_]+)(\[(?P<index>\d+)\])?$")
"""A Foxglove message path into a teleopd message: ``/topic.field`` or ``/topic.field[i]``."""


def layout() -> dict[str, Any]:
    return dict(json.loads(LAYOUT.read_text()))


def panels_in(tree: Any) -> Iterator[str]:
    if isinstance(tree, str):
        yield tree
        return
    assert tree["direction"] in ("row", "column") and 0 < tree["splitPercentage"] < 100, tree
    yield from panels_in(tree["first"])
    yield from panels_in(tree["second"])


def all_paths() -> list[str]:
    return [p["value"] for config in layout()["configById"].values() for p in config["paths"]]


def test_the_layout_tree_shows_every_configured_panel_once() -> None:
    shown = list(panels_in(layout()["layout"]))
    assert sorted(shown) == sorted(layout()["configById"])
    assert all(re.fullmatch(r"(Plot|StateTransitions)![A-Za-z]+", panel) for panel in shown)


@pytest.mark.parametrize("path", all_paths())
def test_every_plotted_path_is_a_recorded_field(path: str) -> None:
    match = PATH.match(path)
    assert match, f"{path}: not a /topic.field[index] path"
    topic, field, index = match["topic"], match["field"], match["index"]
    assert topic in TOPIC_SCHEMAS, f"{path}: {topic} is not a recorded topic"
    properties = TOPIC_SCHEMAS[topic]["properties"]
    assert field in properties, f"{path}: {topic} has no field {field}"
    schema = properties[field]
    if index is None:
        assert schema["type"] in ("number", "integer", "string", "boolean"), path
    else:
        assert schema["type"] == "array" and int(index) < schema["maxItems"], path


def test_the_papers_plots_are_in_the_layout() -> None:
    paths = set(all_paths())
    for i in range(3):
        assert {f"/uam/state.p_m[{i}]", f"/uam/reference.p_d_m[{i}]"} <= paths  # p_c against p_c,d
        assert {f"/force/estimate.control_n[{i}]", f"/force/estimate.detection_n[{i}]"} <= paths
        assert f"/haptic/state.p_H_m[{i}]" in paths
    assert {"/force/estimate.rate_norm_n_s", "/force/estimate.threshold_n_s", "/phase.phase"} <= paths
    # p_c and p_c,d of one axis share a plot
    for config in layout()["configById"].values():
        values = {p["value"] for p in config["paths"]}
        for i in range(3):
            assert (f"/uam/state.p_m[{i}]" in values) == (f"/uam/reference.p_d_m[{i}]" in values)
