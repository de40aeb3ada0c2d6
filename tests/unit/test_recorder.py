"""The MCAP recorder, its reader and the logging set-up (teleopd.record)."""

from __future__ import annotations

import json
import logging
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import structlog
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader
from mcap.writer import Writer

from teleopd.errors import ConfigError, TeleopdError
from teleopd.record import _writer_process
from teleopd.record import writer as writer_module
from teleopd.record.logs import configure_logging
from teleopd.record.reader import read_run, series
from teleopd.record.topics import TOPIC_SCHEMAS, schema_for
from teleopd.record.writer import McapRecorder

METADATA = {"teleopd": {"config_yaml": "recovery:\n  duration_s: 5.0\n", "mode": "proposed", "seed": "7"}}


def sample_value(schema: Mapping[str, Any], i: int) -> Any:
    """A valid, non-null value of ``schema`` that depends on ``i`` (so messages differ)."""
    kinds = {schema["type"]}
    if "enum" in schema:
        return schema["enum"][i % len(schema["enum"])]
    if "number" in kinds:
        return i + 0.25
    if "integer" in kinds:
        return i
    if "boolean" in kinds:
        return i % 2 == 0
    if "string" in kinds:
        return f"text {i}"
    if "array" in kinds:
        return [i + 0.5 * k for k in range(schema["minItems"])]
    if "additionalProperties" in schema:
        return {"first": sample_value(schema["additionalProperties"], i)}
    return {k: sample_value(v, i) for k, v in schema["properties"].items() if k != "t"}


def sample_messages(n_per_topic: int) -> list[tuple[str, float, dict[str, Any]]]:
    """Messages on every known topic, interleaved, with strictly increasing t (the topics of one round
    share its 10 ms: with a fixed 1 ms step, 11 topics put the last of a round on the next round's
    first instant, and float rounding then ordered them either way)."""
    out = []
    step = 0.01 / (len(TOPIC_SCHEMAS) + 1)
    for i in range(n_per_topic):
        for k, topic in enumerate(TOPIC_SCHEMAS):
            out.append((topic, 0.01 * i + step * k, sample_value(TOPIC_SCHEMAS[topic], i)))
    return out


@pytest.fixture
def recorder_path(tmp_path: Path) -> Path:
    return tmp_path / "runs" / "nested" / "run.mcap"


@pytest.fixture(params=[True, False], ids=["writer-process", "writer-thread"])
def use_process(request: pytest.FixtureRequest) -> bool:
    """Both ways of running the MCAP writer: in a child process (the default) or on the drain thread."""
    return bool(request.param)


def writer_pid(recorder: McapRecorder) -> int:
    sink = recorder._sink
    assert isinstance(sink, writer_module._ProcessSink)
    return sink.pid


def wait_until(condition: Any, what: str, timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def record(
    path: Path, messages: Sequence[tuple[str, float, Mapping[str, object]]], **kwargs: Any
) -> McapRecorder:
    recorder = McapRecorder(path, **kwargs)
    recorder.start(METADATA)
    for topic, t_s, message in messages:
        assert recorder.offer_nowait(topic, t_s, message)
    recorder.close()
    return recorder


def test_every_topic_round_trips_metadata_fields_order_and_log_time(
    recorder_path: Path, use_process: bool
) -> None:
    # given messages on every public topic
    messages = sample_messages(20)
    # when they are recorded and read back
    recorder = record(recorder_path, messages, use_process=use_process)
    run = read_run(recorder_path)
    # then the metadata, every field and the order come back, and t is the log time
    assert run.metadata["teleopd"] == METADATA["teleopd"]
    assert not run.truncated
    assert set(run.messages) == set(TOPIC_SCHEMAS)
    for topic in TOPIC_SCHEMAS:
        expected = [{"t": t_s, **m} for name, t_s, m in messages if name == topic]
        assert run.messages[topic] == expected
    with recorder_path.open("rb") as stream:
        for _, _channel, message in make_reader(stream).iter_messages(log_time_order=False):
            assert message.log_time == round(json.loads(message.data)["t"] * 1e9)
            assert message.publish_time == message.log_time
    stats = recorder.statistics()
    assert stats.messages_written == len(messages)
    assert stats.messages_dropped == 0
    assert stats.bytes_written == recorder_path.stat().st_size


def test_file_has_a_summary_with_one_jsonschema_channel_per_topic(
    recorder_path: Path, use_process: bool
) -> None:
    record(recorder_path, [*sample_messages(3), ("/log", 1.0, {"text": "hello"})], use_process=use_process)
    with recorder_path.open("rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    topics = sorted(channel.topic for channel in summary.channels.values())
    assert topics == sorted([*TOPIC_SCHEMAS, "/log"])
    for channel in summary.channels.values():
        schema = summary.schemas[channel.schema_id]
        assert channel.message_encoding == "json"
        assert schema.encoding == "jsonschema"
        assert json.loads(schema.data) == schema_for(channel.topic)
    assert summary.statistics is not None
    assert summary.statistics.message_count == len(TOPIC_SCHEMAS) * 3 + 1


def test_unknown_topic_gets_a_permissive_schema_and_round_trips(recorder_path: Path) -> None:
    record(recorder_path, [("/diagnostics/recorder", 2.5, {"anything": {"nested": [1, "a", None]}})])
    run = read_run(recorder_path)
    assert run.messages["/diagnostics/recorder"] == [{"t": 2.5, "anything": {"nested": [1, "a", None]}}]
    assert schema_for("/diagnostics/recorder")["additionalProperties"] is True


FOXGLOVE_FIELD_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def assert_foxglove_readable(schema: Mapping[str, Any], where: str) -> None:
    """Foxglove's JSON Schema reader: an object with ``properties``; every field one type name from
    FOXGLOVE_FIELD_TYPES (no type lists, no "null", no anyOf); array items likewise; nested objects alike."""
    assert schema.get("type") == "object", where
    assert isinstance(schema.get("properties"), dict), where
    for name, field in schema["properties"].items():
        assert field.get("type") in FOXGLOVE_FIELD_TYPES, f"{where}.{name}"
        if field["type"] == "array":
            assert field["items"].get("type") in FOXGLOVE_FIELD_TYPES - {"array"}, f"{where}.{name}[]"
            if field["items"]["type"] == "object":
                assert_foxglove_readable(field["items"], f"{where}.{name}[]")
        if field["type"] == "object":
            assert_foxglove_readable(field, f"{where}.{name}")
            if isinstance(field.get("additionalProperties"), dict):
                assert_foxglove_readable(field["additionalProperties"], f"{where}.{name}.*")


@pytest.mark.parametrize("topic", [*TOPIC_SCHEMAS, "/some/new/topic"])
def test_every_schema_has_the_shape_foxglove_reads_with_t_first_and_nullables_as_listed(topic: str) -> None:
    schema = schema_for(topic)
    assert_foxglove_readable(schema, topic)
    assert next(iter(schema["properties"])) == "t"
    json.dumps(schema)  # plain data


def test_the_nullable_fields_are_exactly_the_listed_ones() -> None:
    nullable = {
        (topic, name)
        for topic, schema in TOPIC_SCHEMAS.items()
        for name, field in schema["properties"].items()
        if field.get("nullable") is True
    }
    assert nullable == {
        ("/phase", "t_e"),
        ("/phase", "p_e_m"),
        ("/phase", "v_e_m_s"),
        ("/sim/truth", "t_release"),
        ("/autopilot/status", "heartbeat_age_s"),
        ("/uam/state", "v_detect_m_s"),
        ("/uam/state", "specific_force_m_s2"),
        ("/uam/state", "thrust_flown_normalized"),
    }
    error = TOPIC_SCHEMAS["/diagnostics/devices"]["properties"]["devices"]["additionalProperties"]
    assert error["properties"]["error"]["nullable"] is True
    assert error["properties"]["state"].get("nullable") is None


def test_numpy_arrays_and_scalars_are_encoded_as_json_numbers(recorder_path: Path, use_process: bool) -> None:
    message = {
        "p_m": np.array([1.5, -2.0, 3.25]),
        "v_m_s": np.zeros(3, dtype=np.float32),
        "euler_rad": [np.float64(0.1), np.float32(0.5), 0.0],
        "count": np.int64(4),
        "flag": np.bool_(True),
        "matrix": np.arange(4).reshape(2, 2),
    }
    record(recorder_path, [("/uam/state", 1.0, message)], use_process=use_process)
    (got,) = read_run(recorder_path).messages["/uam/state"]
    assert got == {
        "t": 1.0,
        "p_m": [1.5, -2.0, 3.25],
        "v_m_s": [0.0, 0.0, 0.0],
        "euler_rad": [0.1, 0.5, 0.0],
        "count": 4,
        "flag": True,
        "matrix": [[0, 1], [2, 3]],
    }


def test_nonfinite_values_are_written_as_null_and_counted(recorder_path: Path, use_process: bool) -> None:
    message = {
        "p_m": np.array([np.nan, 1.0, np.inf]),
        "v_m_s": [0.0, -math.inf, 0.0],
        "euler_rad": np.zeros(3),
    }
    other = {"v": np.float64("nan"), "m": np.array([[np.nan, 1.0], [2.0, -np.inf]]), "f": np.float32("inf")}
    recorder = record(
        recorder_path, [("/uam/state", 1.0, message), ("/x", 2.0, other)], use_process=use_process
    )
    run = read_run(recorder_path)
    assert run.messages["/uam/state"][0]["p_m"] == [None, 1.0, None]
    assert run.messages["/uam/state"][0]["v_m_s"] == [0.0, None, 0.0]
    assert run.messages["/x"][0] == {"t": 2.0, "v": None, "m": [[None, 1.0], [2.0, None]], "f": None}
    assert recorder.statistics().nonfinite_values == 7
    assert run.metadata["teleopd.recorder"]["nonfinite_values"] == "7"


@pytest.fixture
def stalled_writer(monkeypatch: pytest.MonkeyPatch) -> Iterator[tuple[threading.Event, threading.Event]]:
    """Make the drain thread stop inside its first encode (of a batch) until ``release`` is set."""
    entered, release = threading.Event(), threading.Event()
    real_encode = writer_module._encode_batch

    def stalling_encode(items: Sequence[tuple[str, float, Mapping[str, object]]]) -> bytes | None:
        entered.set()
        assert release.wait(timeout=10.0), "test never released the writer"
        return real_encode(items)

    monkeypatch.setattr(writer_module, "_encode_batch", stalling_encode)
    yield entered, release
    release.set()


def test_offer_refuses_without_blocking_and_counts_drops_when_queue_is_full(
    recorder_path: Path, stalled_writer: tuple[threading.Event, threading.Event], use_process: bool
) -> None:
    entered, release = stalled_writer
    recorder = McapRecorder(recorder_path, queue_size=3, use_process=use_process)
    recorder.start(METADATA)
    # given a writer stalled on a first message and a queue of 3 that then fills
    assert recorder.offer_nowait("/a", 0.0, {"i": 0})
    assert entered.wait(timeout=5.0)
    results: list[bool] = []

    def offer_many() -> None:
        results.extend(recorder.offer_nowait("/a" if i % 2 else "/b", 1.0 + i, {"i": i}) for i in range(7))

    # when 7 more are offered (in a thread, so a blocking offer would show as a hung thread)
    producer = threading.Thread(target=offer_many)
    producer.start()
    producer.join(timeout=5.0)
    # then the first 3 are queued, the other 4 refused and counted per topic, and nothing blocked
    assert not producer.is_alive()
    assert results == [True, True, True, False, False, False, False]
    stats = recorder.statistics()
    assert stats.messages_dropped == 4
    assert stats.messages_dropped_by_topic == {"/b": 2, "/a": 2}
    release.set()
    recorder.close()
    stats = recorder.statistics()
    assert stats.messages_written == 4
    assert [m["i"] for m in read_run(recorder_path).messages["/a"]] == [0, 1]


def test_close_is_idempotent_and_offers_after_close_are_refused(
    recorder_path: Path, use_process: bool
) -> None:
    recorder = record(recorder_path, sample_messages(2), use_process=use_process)
    size = recorder_path.stat().st_size
    recorder.close()
    recorder.close(timeout_s=0.0)
    assert recorder.offer_nowait("/uam/state", 9.0, {"p_m": [0.0, 0.0, 0.0]}) is False
    assert recorder.statistics().messages_dropped_by_topic == {"/uam/state": 1}
    assert recorder_path.stat().st_size == size


def test_offer_before_start_is_refused_and_close_without_start_does_nothing(recorder_path: Path) -> None:
    recorder = McapRecorder(recorder_path)
    assert recorder.offer_nowait("/uam/state", 0.0, {}) is False
    recorder.close()
    assert recorder.statistics().messages_dropped == 1
    assert not recorder_path.exists()


def test_encoding_failure_is_reraised_from_close_naming_the_file_and_what_preceded_it_is_kept(
    recorder_path: Path, use_process: bool
) -> None:
    # given a recording with many small chunks, then a message the writer cannot encode, then more messages
    recorder = McapRecorder(recorder_path, chunk_size_bytes=2048, use_process=use_process)
    recorder.start(METADATA)
    good = sample_messages(100)
    for topic, t_s, message in good:
        assert recorder.offer_nowait(topic, t_s, message)
    recorder.offer_nowait("/uam/state", 99.0, {"p_m": object()})
    for i in range(5):
        recorder.offer_nowait("/after", 100.0 + i, {})
    # when the recorder is closed, then the writer's failure is raised with the path
    with pytest.raises(TeleopdError, match=re.escape(str(recorder_path))) as raised:
        recorder.close()
    assert isinstance(raised.value.__cause__, TypeError)
    stats = recorder.statistics()
    assert stats.error is not None and "object" in stats.error
    assert stats.messages_dropped_by_topic == {"/after": 5}
    assert recorder.offer_nowait("/uam/state", 100.0, {}) is False
    recorder.close()  # idempotent after a failure too
    # and the file is finished with every message before the bad one and the error in its metadata
    run = read_run(recorder_path)
    assert not run.truncated
    assert sum(len(ms) for ms in run.messages.values()) == len(good)
    assert "object" in run.metadata["teleopd.recorder"]["error"]


def test_file_of_a_writer_that_died_before_finish_reads_up_to_its_last_complete_chunk(
    recorder_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # given a writer whose finish fails (the disk went away at the end): no summary, last chunk lost
    def failing_finish(self: object) -> None:
        raise OSError("disk gone")

    monkeypatch.setattr(Writer, "finish", failing_finish)
    recorder = McapRecorder(recorder_path, chunk_size_bytes=2048, use_process=False)
    recorder.start(METADATA)
    good = sample_messages(100)
    for topic, t_s, message in good:
        assert recorder.offer_nowait(topic, t_s, message)
    with pytest.raises(TeleopdError, match="disk gone"):
        recorder.close()
    # when the file is read, then it is flagged truncated and holds the first messages, in order
    run = read_run(recorder_path)
    assert run.truncated
    assert run.metadata["teleopd"] == METADATA["teleopd"]
    read_back = sorted((m["t"], topic) for topic, ms in run.messages.items() for m in ms)
    written = sorted((t_s, topic) for topic, t_s, _ in good)
    assert len(written) // 2 < len(read_back) < len(written)
    assert read_back == written[: len(read_back)]


def test_time_is_always_the_offered_float_first_whatever_the_message_holds(
    recorder_path: Path, use_process: bool
) -> None:
    # given an integer t_s and a message that carries its own (different) "t" after another key
    messages = [("/a", 2, {"x": 1, "t": 99.0}), ("/a", 2.5, {"t": "not a time", "y": [1, 2]})]
    # when recorded, then "t" is the offered time as a float, first, and the message's own "t" is gone
    record(recorder_path, messages, use_process=use_process)
    with recorder_path.open("rb") as stream:
        data = [m.data for _, _, m in make_reader(stream).iter_messages()]
    assert data == [b'{"t":2.0,"x":1}', b'{"t":2.5,"y":[1,2]}']


finite_floats = st.floats(allow_nan=False, allow_infinity=False)
json_leaves = st.one_of(
    st.none(), st.booleans(), st.integers(-(2**63), 2**63 - 1), finite_floats, st.text(max_size=8)
)
json_values = st.recursive(
    json_leaves,
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=4), inner, max_size=4),
    max_leaves=12,
)
numpy_values = st.one_of(
    st.lists(finite_floats, max_size=6).map(lambda v: np.array(v, dtype=np.float64)),
    st.lists(st.floats(width=32, allow_nan=False, allow_infinity=False), max_size=6).map(
        lambda v: np.array(v, dtype=np.float32)
    ),
    st.lists(st.integers(-1000, 1000), max_size=6).map(lambda v: np.array(v, dtype=np.int64)),
    finite_floats.map(np.float64),
)
offered_messages = st.lists(
    st.tuples(
        st.sampled_from(["/uam/state", "/phase", "/x"]),
        st.floats(min_value=0.0, max_value=1e6),
        st.dictionaries(st.text(max_size=6), json_values | numpy_values, max_size=5),
    ),
    min_size=1,
    max_size=6,
)


@settings(max_examples=200, deadline=None)
@given(items=offered_messages)
def test_a_batch_encoded_at_once_splits_into_the_bytes_of_each_message_encoded_alone(
    items: list[tuple[str, float, dict[str, Any]]],
) -> None:
    # given messages as offered; when the whole batch is encoded in one go (the hot path)
    batch = writer_module._encode_batch(items)
    # then it is refused only for a "null" that is not a None (here: in a string), and otherwise the
    # writer's split gives, message by message, exactly what the per-message encoder gives
    per_message = [writer_module._encode_message(t_s, m, topic) for topic, t_s, m in items]
    if batch is None:
        assert any("null" in json.dumps(m, default=str) for _, _, m in items)
        return
    records = _writer_process.split_batch(batch)
    # (the same bytes but for float32 values, written with float64 digits: the same numbers once read)
    assert [json.loads(data) for _, _, data in records] == [json.loads(data) for data, _ in per_message]
    assert [(topic, log_time) for topic, log_time, _ in records] == [
        (topic, round(t_s * 1e9)) for topic, t_s, _ in items
    ]
    assert all(nonfinite == 0 for _, nonfinite in per_message)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_a_batch_with_a_nonfinite_value_goes_the_counting_way(bad: float) -> None:
    items = [("/a", 1.0, {"v": [1.0, None]}), ("/a", 2.0, {"p_m": np.array([0.0, bad]), "e": None})]
    assert writer_module._encode_batch(items) is None
    assert writer_module._encode_message(2.0, items[1][2], "/a") == (
        b'{"t":2.0,"p_m":[0.0,null],"e":null}',
        1,
    )


def test_a_busy_producer_encodes_batches_itself_and_everything_round_trips_in_order(
    recorder_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # given a producer that offers far faster than the drain thread wakes (the virtual clock)
    encoded_by: list[bool] = []
    real_encode = writer_module._encode_batch

    def spying_encode(items: Sequence[tuple[str, float, Mapping[str, object]]]) -> bytes | None:
        encoded_by.append(threading.current_thread() is threading.main_thread())
        return real_encode(items)

    monkeypatch.setattr(writer_module, "_encode_batch", spying_encode)
    # (the drain thread sleeps long after its first look, so the offers cannot race it: close() wakes it)
    monkeypatch.setattr(writer_module, "_DRAIN_PERIOD_S", 60.0)
    first_look = threading.Event()
    real_pump = McapRecorder._pump

    def spying_pump(self: McapRecorder, *args: Any, **kwargs: Any) -> bool:
        try:
            return real_pump(self, *args, **kwargs)
        finally:
            if threading.current_thread() is not threading.main_thread():
                first_look.set()

    monkeypatch.setattr(McapRecorder, "_pump", spying_pump)
    messages = sample_messages(250)
    recorder = McapRecorder(recorder_path)
    recorder.start(METADATA)
    assert first_look.wait(30.0), "the drain thread looked once"
    with recorder._flush_lock:  # ... and has left its critical section (it now sleeps for 60 s)
        pass
    # when it records them, then some batches were encoded by the offers themselves
    for message in messages:
        assert recorder.offer_nowait(*message)
    recorder.close()
    assert any(encoded_by), encoded_by
    # and the file holds every message, in order, as offered
    run = read_run(recorder_path)
    for topic in TOPIC_SCHEMAS:
        assert run.messages[topic] == [{"t": t_s, **m} for name, t_s, m in messages if name == topic]
    assert recorder.statistics().messages_written == len(messages)


def test_offers_never_block_while_the_writer_process_stops_reading(recorder_path: Path) -> None:
    # given a writer process that stops (SIGSTOP), and messages that fill its pipe and the queue
    recorder = McapRecorder(recorder_path, queue_size=64)
    recorder.start(METADATA)
    pid = writer_pid(recorder)
    os.kill(pid, signal.SIGSTOP)
    results: list[bool] = []
    try:
        big = "x" * 20_000
        producer = threading.Thread(
            target=lambda: results.extend(
                recorder.offer_nowait("/big", 0.001 * i, {"i": i, "text": big}) for i in range(300)
            )
        )
        # when 300 are offered (~6 MB, the pipe holds 1 MiB)
        producer.start()
        producer.join(timeout=10.0)
        # then no offer blocked: the first ones were taken, then the rest refused
        assert not producer.is_alive()
    finally:
        os.kill(pid, signal.SIGCONT)
    accepted = results.count(True)
    assert 0 < accepted < 300
    assert results == [True] * accepted + [False] * (300 - accepted)
    # and once the writer goes on, every accepted message is written, in order; refusals are counted
    recorder.close()
    stats = recorder.statistics()
    assert (stats.messages_written, stats.messages_dropped) == (accepted, 300 - accepted)
    assert [m["i"] for m in read_run(recorder_path).messages["/big"]] == list(range(accepted))


def test_an_error_in_the_writer_process_comes_back_from_close_and_the_file_is_finished_with_it(
    recorder_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # given a writer process that receives a batch it cannot read, after a first one it wrote
    real_encode = writer_module._encode_batch

    def poisoning_encode(items: Sequence[tuple[str, float, Mapping[str, object]]]) -> bytes | None:
        return b"not json" if any(topic == "/poison" for topic, _, _ in items) else real_encode(items)

    monkeypatch.setattr(writer_module, "_encode_batch", poisoning_encode)
    recorder = McapRecorder(recorder_path, chunk_size_bytes=2048)
    recorder.start(METADATA)
    good = sample_messages(50)
    for topic, t_s, message in good:
        assert recorder.offer_nowait(topic, t_s, message)
    wait_until(lambda: not recorder._queue, "the drain thread to take the good messages")
    with recorder._flush_lock:  # ... and to have sent them
        pass
    recorder.offer_nowait("/poison", 10.0, {})
    # when the recorder is closed, then the child's exception is raised from it, naming the file
    with pytest.raises(TeleopdError, match=re.escape(str(recorder_path))) as raised:
        recorder.close()
    assert isinstance(raised.value.__cause__, ValueError)
    assert recorder.statistics().messages_dropped_by_topic == {"/poison": 1}
    # and the file is finished, with every message before it and the error in its metadata
    run = read_run(recorder_path)
    assert not run.truncated
    assert sum(len(ms) for ms in run.messages.values()) == len(good)
    assert "JSONDecodeError" in run.metadata["teleopd.recorder"]["error"]


def test_a_killed_writer_process_is_reported_and_its_file_reads_up_to_its_last_chunk(
    recorder_path: Path,
) -> None:
    # given a writer process killed after it made some chunks durable
    recorder = McapRecorder(recorder_path, chunk_size_bytes=2048)
    recorder.start(METADATA)
    header_bytes = recorder.statistics().bytes_written
    good = sample_messages(100)
    for topic, t_s, message in good:
        assert recorder.offer_nowait(topic, t_s, message)
    wait_until(lambda: recorder.statistics().bytes_written > header_bytes, "a durable chunk")
    os.kill(writer_pid(recorder), signal.SIGKILL)
    # when the recorder is closed, then the death is raised, naming the file and how it ended
    with pytest.raises(TeleopdError, match=re.escape(str(recorder_path)) + ".*exited"):
        recorder.close()
    stats = recorder.statistics()
    assert stats.messages_written + stats.messages_dropped == len(good)
    # and the file reads as truncated, holding the first messages in order, with the metadata
    run = read_run(recorder_path)
    assert run.truncated
    assert run.metadata["teleopd"] == METADATA["teleopd"]
    read_back = sorted((m["t"], topic) for topic, ms in run.messages.items() for m in ms)
    written = sorted((t_s, topic) for topic, t_s, _ in good)
    assert stats.messages_written <= len(read_back) <= len(written)
    assert read_back == written[: len(read_back)]


def signals_ignored(pid: int) -> set[int]:
    with open(f"/proc/{pid}/status") as status:
        (mask,) = [line.split()[1] for line in status if line.startswith("SigIgn:")]
    return {sig for sig in range(1, 64) if int(mask, 16) >> (sig - 1) & 1}


def test_the_writer_process_is_out_of_reach_of_terminal_and_group_signals(recorder_path: Path) -> None:
    # given a recording with its writer process started
    recorder = McapRecorder(recorder_path)
    recorder.start(METADATA)
    pid = writer_pid(recorder)
    # then it leads its own session (no Ctrl-C from the terminal) and ignores INT, TERM and HUP
    assert os.getsid(pid) == pid != os.getsid(0)
    wanted = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP}
    wait_until(lambda: wanted <= signals_ignored(pid), "the writer process to ignore the signals")
    # when they are sent to it mid-recording, then the recording still finishes normally on close
    for sig in wanted:
        os.kill(pid, sig)
    messages = sample_messages(5)
    for topic, t_s, message in messages:
        assert recorder.offer_nowait(topic, t_s, message)
    recorder.close()
    run = read_run(recorder_path)
    assert not run.truncated
    assert sum(len(ms) for ms in run.messages.values()) == len(messages)


DYING_RECORDER = """
import os, signal, sys, time
from pathlib import Path
from teleopd.record.writer import McapRecorder

recorder = McapRecorder(Path(sys.argv[1]))
recorder.start({"teleopd": {"seed": "1"}})
for i in range(300):
    recorder.offer_nowait("/a", 0.01 * i, {"i": i})
deadline = time.monotonic() + 10.0
while recorder._queue and time.monotonic() < deadline:
    time.sleep(0.01)
with recorder._flush_lock:  # everything sent
    pass
os.kill(os.getpid(), signal.SIGKILL)
"""


def test_the_writer_process_finishes_the_file_when_the_recording_process_dies(recorder_path: Path) -> None:
    # given a recording process killed (SIGKILL) without closing its recorder
    recorder_path.parent.mkdir(parents=True)
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    done = subprocess.run(
        [sys.executable, "-c", DYING_RECORDER, str(recorder_path)], env=env, timeout=60, capture_output=True
    )
    assert done.returncode == -signal.SIGKILL, done.stderr.decode()
    # when its writer process sees the end of its input, then it finishes the file by itself
    wait_until(lambda: not read_run(recorder_path).truncated, "the orphaned writer to finish the file")
    run = read_run(recorder_path)
    assert [m["i"] for m in run.messages["/a"]] == list(range(300))
    assert "without closing the recorder" in run.metadata["teleopd.recorder"]["error"]


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_start_on_a_full_disk_raises_naming_the_file(use_process: bool) -> None:
    recorder = McapRecorder(Path("/dev/full"), use_process=use_process)
    with pytest.raises(TeleopdError, match=r"/dev/full.*cannot create"):
        recorder.start(METADATA)
    assert recorder.offer_nowait("/a", 0.0, {}) is False
    recorder.close()


@pytest.fixture(scope="module")
def finished_recording(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, list[tuple[float, str]]]:
    path = tmp_path_factory.mktemp("trunc") / "full.mcap"
    messages = sample_messages(60)
    record(path, messages, chunk_size_bytes=1024)
    return path.read_bytes(), sorted((t_s, topic) for topic, t_s, _ in messages)


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(fraction=st.floats(min_value=0.05, max_value=0.97))
def test_truncated_file_reads_a_prefix_of_the_messages_up_to_the_cut(
    tmp_path: Path, finished_recording: tuple[bytes, list[tuple[float, str]]], fraction: float
) -> None:
    # given a finished recording cut at an arbitrary byte (a crash mid-write)
    data, written = finished_recording
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * fraction)])
    # when it is read
    run = read_run(path)
    # then it is flagged truncated and holds exactly the first messages, in order, with the metadata
    assert run.truncated
    assert run.metadata["teleopd"] == METADATA["teleopd"]
    read_back = sorted((m["t"], topic) for topic, ms in run.messages.items() for m in ms)
    assert read_back == written[: len(read_back)]
    for ms in run.messages.values():
        assert [m["t"] for m in ms] == sorted(m["t"] for m in ms)


def test_truncation_far_into_the_file_keeps_most_messages(
    tmp_path: Path, finished_recording: tuple[bytes, list[tuple[float, str]]]
) -> None:
    data, written = finished_recording
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: int(len(data) * 0.9)])
    assert len([m for ms in read_run(path).messages.values() for m in ms]) > len(written) // 2


def test_read_run_rejects_a_file_that_is_not_mcap_naming_it(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("this is not an mcap file at all")
    with pytest.raises(TeleopdError, match=r"notes\.mcap"):
        read_run(path)
    with pytest.raises(TeleopdError, match=r"missing\.mcap"):
        read_run(tmp_path / "missing.mcap")


def test_series_stacks_arrays_and_turns_null_into_nan(recorder_path: Path) -> None:
    record(
        recorder_path,
        [
            ("/phase", 1.0, {"t_e": None, "p_e_m": None, "tasks": {"c": {"rate_hz": 5.0}}}),
            ("/phase", 2.0, {"t_e": 1.5, "p_e_m": [1.0, None, 3.0], "tasks": {"c": {"rate_hz": 6.0}}}),
        ],
    )
    run = read_run(recorder_path)
    t_s, t_e = series(run, "/phase", "t_e")
    _, p_e = series(run, "/phase", "p_e_m")
    _, rate = series(run, "/phase", "tasks.c.rate_hz")
    np.testing.assert_array_equal(t_s, [1.0, 2.0])
    np.testing.assert_array_equal(t_e, [np.nan, 1.5])
    np.testing.assert_array_equal(p_e, [[np.nan] * 3, [1.0, np.nan, 3.0]])
    np.testing.assert_array_equal(rate, [5.0, 6.0])
    with pytest.raises(TeleopdError, match="no field 'p_m'"):
        series(run, "/phase", "p_m")
    with pytest.raises(TeleopdError, match="no messages on /uam/state"):
        series(run, "/uam/state", "p_m")


def test_messages_with_a_negative_or_nonfinite_t_are_dropped_not_fatal(
    recorder_path: Path, use_process: bool
) -> None:
    recorder = record(
        recorder_path, [("/a", -1.0, {}), ("/a", math.nan, {}), ("/a", 1.0, {})], use_process=use_process
    )
    assert recorder.statistics().messages_dropped_by_topic == {"/a": 2}
    assert read_run(recorder_path).messages["/a"] == [{"t": 1.0}]


@pytest.fixture
def restore_logging() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    structlog.reset_defaults()
    root.handlers[:] = handlers
    root.setLevel(level)


@pytest.mark.usefixtures("restore_logging")
def test_json_logging_writes_one_object_per_line_with_iso_timestamp_and_level(
    capsys: pytest.CaptureFixture[str],
) -> None:
    configure_logging("info", json_output=True)
    structlog.get_logger("t").info("recorder started", path="/x.mcap")
    structlog.get_logger("t").debug("filtered out")
    logging.getLogger("thirdparty").warning("from stdlib")
    lines = [json.loads(line) for line in capsys.readouterr().err.splitlines()]
    assert [(line["event"], line["level"]) for line in lines] == [
        ("recorder started", "info"),
        ("from stdlib", "warning"),
    ]
    assert lines[0]["path"] == "/x.mcap"
    assert lines[0]["timestamp"].endswith("Z") and "T" in lines[0]["timestamp"]


@pytest.mark.usefixtures("restore_logging")
def test_unknown_log_level_is_a_config_error_naming_it() -> None:
    with pytest.raises(ConfigError, match="'verbose'"):
        configure_logging("verbose")
