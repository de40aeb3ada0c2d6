"""The Foxglove live view's queue and counters (teleopd.record.live), its config keys and its start-up rules.

The servers here bind 127.0.0.1 on a port the OS picks (0); no client connects (the integration test
tests/integration/test_foxglove_live.py does). A subscription is simulated by the report the server
process sends when a client subscribes.
"""

from __future__ import annotations

import socket
from collections.abc import Iterator, Mapping
from pathlib import Path

import pytest

from teleopd.clock import MonotonicClock, VirtualClock
from teleopd.errors import ConfigError, TeleopdError
from teleopd.record.live import FoxgloveLive, RecorderTee, disabled_status
from teleopd.runner import _start_live_view
from teleopd.wiring import load_params

NEVER_S = 3600.0
"""A drain period the tests never reach: the queue is drained only by the test calling drain()."""


@pytest.fixture
def live() -> Iterator[FoxgloveLive]:
    view = FoxgloveLive("127.0.0.1", 0, queue_size=3, drain_period_s=NEVER_S)
    view.start()
    try:
        yield view
    finally:
        view.close()


_PAIRS: dict[int, set[tuple[int, str]]] = {}
"""Per live view (by id): the (client, topic) pairs the tests subscribed, as the server would report them."""


def _report(view: FoxgloveLive) -> None:
    pairs = _PAIRS.setdefault(id(view), set())
    view._apply_state(len({c for c, _ in pairs}), len(pairs), {t for _, t in pairs})


def subscribe(view: FoxgloveLive, client: int, topic: str) -> None:
    """What the server process reports when ``client`` subscribes to ``topic``."""
    _PAIRS.setdefault(id(view), set()).add((client, topic))
    _report(view)


def unsubscribe(view: FoxgloveLive, client: int, topic: str) -> None:
    _PAIRS.setdefault(id(view), set()).discard((client, topic))
    _report(view)


def test_a_topic_nobody_subscribed_to_is_accepted_without_queueing(live: FoxgloveLive) -> None:
    # given a server with no subscriber, when the loop offers more messages than the queue holds
    for i in range(10):
        assert live.offer_nowait("/phase", float(i), {"phase": "nominal"})
    # then nothing was queued, sent or dropped
    assert len(live._queue) == 0
    stats = live.statistics()
    assert (stats.sent, stats.dropped, stats.clients) == (0, 0, 0)


def test_a_full_queue_refuses_offers_and_counts_them_dropped(live: FoxgloveLive) -> None:
    # given a client subscribed to /phase and a queue of 3 that is never drained
    subscribe(live, 1, "/phase")
    # when the loop offers 5 messages
    accepted = [live.offer_nowait("/phase", float(i), {"phase": "nominal"}) for i in range(5)]
    # then 3 are queued and 2 refused, counted as dropped
    assert accepted == [True, True, True, False, False]
    assert live.statistics().dropped == 2


def test_the_rate_cap_queues_at_most_one_message_per_interval_per_topic_but_every_event() -> None:
    # given a live view capped at 4 messages a second per topic, a client subscribed to /phase and /events
    view = FoxgloveLive("127.0.0.1", 0, max_rate_hz=4.0, drain_period_s=NEVER_S)
    view.start()
    try:
        subscribe(view, 1, "/phase")
        subscribe(view, 1, "/events")
        # when the loop offers /phase every 0.125 s for 2 s, and 5 events at one instant
        for i in range(17):
            assert view.offer_nowait("/phase", i * 0.125, {"phase": "nominal"})
        for _ in range(5):
            view.offer_nowait("/events", 1.0, {"event": "command"})
        # then /phase is queued every 0.25 s (0, 0.25, ..., 2.0) and every event is queued
        queued = [(topic, t_s) for topic, t_s, _ in view._queue]
        assert [t for topic, t in queued if topic == "/phase"] == [i * 0.25 for i in range(9)]
        assert sum(1 for topic, _ in queued if topic == "/events") == 5
        assert view.statistics().dropped == 0  # thinned messages are not drops (the recording has them)
    finally:
        view.close()


def test_a_topic_unsubscribed_while_queued_is_discarded_at_drain_not_sent(live: FoxgloveLive) -> None:
    subscribe(live, 1, "/phase")
    live.offer_nowait("/phase", 1.0, {"phase": "nominal"})
    unsubscribe(live, 1, "/phase")
    assert live.drain() == 0
    stats = live.statistics()
    assert (stats.sent, stats.dropped, len(live._queue)) == (0, 0, 0)


def test_clients_counts_distinct_subscribed_clients(live: FoxgloveLive) -> None:
    subscribe(live, 1, "/phase")
    subscribe(live, 1, "/force/estimate")
    subscribe(live, 2, "/phase")
    assert (live.statistics().clients, live.statistics().subscriptions) == (2, 3)
    unsubscribe(live, 1, "/phase")
    unsubscribe(live, 1, "/force/estimate")  # (the SDK calls this for each topic when a client leaves)
    assert (live.statistics().clients, live.statistics().subscriptions) == (1, 1)


def test_every_recorded_topic_is_declared_to_the_server_at_start(live: FoxgloveLive) -> None:
    from teleopd.record.topics import TOPIC_SCHEMAS

    # (the wire's advertise of each, with its schema name, is tests/integration/test_foxglove_live.py's)
    assert live._declared == set(TOPIC_SCHEMAS)
    assert live._idle == frozenset(TOPIC_SCHEMAS)  # nobody subscribed yet
    assert live._proc is not None and live._proc.poll() is None  # the server process serves


def test_the_server_process_ends_with_close() -> None:
    view = FoxgloveLive("127.0.0.1", 0, drain_period_s=NEVER_S)
    view.start()
    proc = view._proc
    assert proc is not None and proc.poll() is None
    view.close()
    assert proc.poll() == 0  # it finished cleanly (FINISH), not killed


def test_a_topic_outside_the_schema_table_gets_its_channel_when_first_drained(live: FoxgloveLive) -> None:
    # given a topic with no schema of its own: it is queued (it has no channel yet, so it is not idle)
    assert live.offer_nowait("/extra/thing", 1.0, {"x": 1.0})
    # when drained: its channel is declared (the recorder's permissive schema), nothing sent without a client
    assert live.drain() == 0
    assert "/extra/thing" in live._declared
    # and from then on it is idle like the others
    live.offer_nowait("/extra/thing", 2.0, {"x": 1.0})
    assert len(live._queue) == 0


def test_close_is_idempotent_and_later_offers_are_refused_uncounted(live: FoxgloveLive) -> None:
    subscribe(live, 1, "/phase")
    live.close()
    live.close()
    assert not live.offer_nowait("/phase", 1.0, {"phase": "nominal"})
    stats = live.statistics()
    assert (stats.dropped, stats.address, stats.clients) == (0, "", 0)


def test_a_port_in_use_is_an_error_naming_the_key_and_the_fix() -> None:
    # given a port some other process listens on
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        view = FoxgloveLive("127.0.0.1", port)
        # when the live view starts on it
        with pytest.raises(TeleopdError) as info:
            view.start()
    # then the error names the key, the address and the fix, and status shows it
    message = str(info.value)
    assert "service.foxglove.port" in message and f"127.0.0.1:{port}" in message
    assert "service.foxglove.enabled: false" in message
    stats = view.statistics()
    assert stats.error == message and stats.enabled and stats.address == ""
    assert not view.offer_nowait("/phase", 1.0, {})
    view.close()


class _Recorder:
    def __init__(self, fail_close: bool = False) -> None:
        self.offers: list[str] = []
        self.closed = False
        self.fail_close = fail_close

    def offer_nowait(self, topic: str, t_s: float, message: Mapping[str, object]) -> bool:
        self.offers.append(topic)
        return False

    def close(self, timeout_s: float = 10.0) -> None:
        self.closed = True
        if self.fail_close:
            raise TeleopdError("disk full")


def test_the_tee_answers_for_the_recorder_and_closes_the_live_view_even_when_the_recorder_fails(
    live: FoxgloveLive,
) -> None:
    subscribe(live, 1, "/phase")
    recorder = _Recorder(fail_close=True)
    tee = RecorderTee(recorder, live)
    assert tee.offer_nowait("/phase", 1.0, {"phase": "nominal"}) is False  # the recorder's answer
    assert recorder.offers == ["/phase"] and len(live._queue) == 1
    with pytest.raises(TeleopdError, match="disk full"):
        tee.close()
    assert recorder.closed and live.statistics().address == ""


def test_the_disabled_status_block_has_the_fields_of_the_enabled_one(live: FoxgloveLive) -> None:
    assert disabled_status()["enabled"] is False
    assert set(disabled_status()) == set(live.statistics().as_status())


def test_the_live_view_starts_only_when_enabled_and_on_the_real_clock() -> None:
    disabled = load_params([], [])
    assert not disabled.service.foxglove.enabled
    assert (disabled.service.foxglove.host, disabled.service.foxglove.port) == ("127.0.0.1", 8765)
    assert disabled.service.foxglove.max_rate_hz == 50.0
    assert _start_live_view(disabled, MonotonicClock()) is None
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    enabled = load_params([], ["service.foxglove.enabled=true", f"service.foxglove.port={port}"])
    assert _start_live_view(enabled, VirtualClock()) is None
    view = _start_live_view(enabled, MonotonicClock())
    assert view is not None
    try:
        assert view.statistics().address == f"ws://127.0.0.1:{port}"
    finally:
        view.close()


def test_a_port_in_use_at_start_up_leaves_a_degraded_live_view_and_no_exception() -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        params = load_params([], ["service.foxglove.enabled=true", f"service.foxglove.port={port}"])
        view = _start_live_view(params, MonotonicClock())
    assert view is not None
    error = view.statistics().error
    assert error is not None and "service.foxglove.port" in error
    view.close()


@pytest.mark.parametrize(
    ("key", "value", "expected"),
    [
        ("port", "0", "an integer in"),
        ("port", "65536", "an integer in"),
        ("port", "'8765'", "an integer"),
        ("host", "''", "a non-empty string"),
        ("enabled", "yes please", "true or false"),
        ("max_rate_hz", "0.5", "number in [1, 10000] Hz"),
        ("max_rate_hz", "inf", "a finite number"),
    ],
)
def test_bad_foxglove_settings_are_errors_naming_the_key(
    tmp_path: Path, key: str, value: str, expected: str
) -> None:
    with pytest.raises(ConfigError) as info:
        load_params([], [f"service.foxglove.{key}={value}"])
    assert any(f"service.foxglove.{key}" in p and expected in p for p in info.value.problems), (
        info.value.problems
    )


def test_a_server_process_that_dies_is_an_error_in_status_and_the_offers_are_refused() -> None:
    view = FoxgloveLive("127.0.0.1", 0, drain_period_s=NEVER_S)
    view.start()
    try:
        subscribe(view, 1, "/phase")
        proc = view._proc
        assert proc is not None
        # given a served view, when its server process is killed (the OOM killer, a crash in the SDK)
        proc.kill()
        proc.wait(5.0)
        view.offer_nowait("/phase", 1.0, {"phase": "nominal"})
        view.drain()  # (a bounded number of drains: the first one reads the end of the reports)
        # then status says so, nothing is served, and the loop's next offers are refused
        stats = view.statistics()
        assert stats.error is not None and "exited" in stats.error
        assert stats.address == "" and stats.clients == 0
        assert not view.offer_nowait("/phase", 2.0, {"phase": "nominal"})
    finally:
        view.close()
    assert view.statistics().error is not None
