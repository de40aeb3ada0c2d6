"""The recording-free path of a sweep run: MemoryRecorder gives the Run that reading the MCAP gives, and the
report's fast lost-value count equals its exact walk."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleopd.errors import TeleopdError
from teleopd.record.memory import MemoryRecorder
from teleopd.record.reader import read_run
from teleopd.record.topics import TOPIC_SCHEMAS
from teleopd.record.writer import McapRecorder
from teleopd.report import _count_lost, count_lost_values

METADATA = {"teleopd": {"config_yaml": "recovery:\n  duration_s: 5.0\n", "mode": "proposed", "seed": "7"}}


def offers() -> list[tuple[str, float, dict[str, Any]]]:
    """Messages like the daemon's: numpy arrays, NaN, None, a non-contiguous array, nested mappings, a
    topic offered out of time order, a ``t`` key to be replaced."""
    strided = np.arange(8.0)[::2]
    items: list[tuple[str, float, dict[str, Any]]] = []
    for k in range(3000):
        t = k * 0.004
        items.append(("/uam/state", t, {"p_m": np.array([t, 1.0, math.nan if k == 5 else 2.0]), "ok": True}))
        if k % 10 == 0:
            items.append(("/phase", t, {"t_e": None, "mode": "proposed", "n": np.int64(k), "t": 99.0}))
    items.append(("/diagnostics/timing", 0.5, {"tasks": {"control": {"rate_hz": 250.0}}, "x": strided}))
    items.append(("/diagnostics/timing", 0.25, {"tasks": {"control": {"rate_hz": math.inf}}, "x": strided}))
    return items


def test_a_memory_run_holds_what_the_mcap_file_reads_back(tmp_path: Path) -> None:
    # given the same offers to both recorders
    mcap = McapRecorder(tmp_path / "run.mcap")
    memory = MemoryRecorder()
    for recorder in (mcap, memory):
        recorder.start(METADATA)
        for topic, t, message in offers():
            assert recorder.offer_nowait(topic, t, message)
        recorder.offer_nowait("/uam/state", math.nan, {"p_m": [0.0, 0.0, 0.0]})  # dropped by both
        recorder.close()
    # when both are read back
    from_file, in_memory = read_run(tmp_path / "run.mcap"), memory.run()
    # then the messages and the run's metadata are the same
    assert in_memory.messages == from_file.messages
    assert in_memory.metadata["teleopd"] == from_file.metadata["teleopd"]
    assert memory.statistics().messages_dropped == mcap.statistics().messages_dropped == 1


def test_a_memory_run_is_not_there_before_close() -> None:
    recorder = MemoryRecorder()
    recorder.start({})
    with pytest.raises(TeleopdError, match="before close"):
        recorder.run()


def test_a_value_json_cannot_hold_fails_the_memory_recording_at_close() -> None:
    recorder = MemoryRecorder()
    recorder.start({})
    recorder.offer_nowait("/uam/state", 0.0, {"p_m": object()})
    with pytest.raises(TeleopdError, match="cannot encode"):
        recorder.close()


json_leaf = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-5, 5),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=3),
)
json_value = st.recursive(
    json_leaf,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.sampled_from(list("abpt")), children, max_size=4)
    ),
    max_leaves=12,
)


@settings(max_examples=300, deadline=None)
@given(
    topic=st.sampled_from(sorted(TOPIC_SCHEMAS)),
    message=st.dictionaries(st.text(max_size=12), json_value, max_size=6)
    | st.builds(lambda t: {"p_m": t}, st.lists(st.floats() | st.none(), max_size=4)),
)
def test_the_fast_lost_value_count_equals_the_schema_walk(topic: str, message: dict[str, Any]) -> None:
    from teleopd.record.reader import Run

    run = Run(path=Path("x.mcap"), metadata={}, messages={topic: [message]})
    assert count_lost_values(run) == _count_lost(TOPIC_SCHEMAS[topic], message)
