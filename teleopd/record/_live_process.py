"""The Foxglove server of the live view in a process of its own: :func:`main`, run by
:class:`teleopd.record.live.FoxgloveLive` as ``python -P .../_live_process.py``.

The SDK (``foxglove-sdk``) runs its server on Rust threads that call back into Python (the subscription
listener, its log records) and every ``Channel.log`` is a call into it: in the daemon's process each of
those takes the GIL from the loops. Here they take this process's GIL instead; the daemon only encodes a
batch of messages in one orjson call every drain period and writes it to a pipe.

This file imports only the standard library, ``orjson``, ``foxglove`` and the recorder's framing helpers
(:mod:`teleopd.record._writer_process`, loaded by its path: standard library, ``orjson`` and ``mcap``), so
it never imports teleopd or numpy. Protocol (frames of :func:`_writer_process.frame_bytes`: a 4-byte
length, then a pickle):

- parent -> child, on stdin: ``(START, host, port, name, backlog, declared)`` once (``declared``: the
  :data:`_writer_process.Declaration` of every channel to advertise), then ``(BATCH, declared,
  messages)`` (channels first seen in this batch, and a :data:`_writer_process.Batch`), and ``(FINISH,)``.
  The end of input (the parent died) finishes too.
- child -> parent, on stdout: ``(SERVING, port)`` once bound, or ``(FAILED, text)`` and exit; then
  ``(STATE, clients, subscriptions, topics)`` whenever a client subscribes or unsubscribes (``topics``: the
  sorted topics at least one client subscribed to).
"""

from __future__ import annotations

import importlib.util
import signal
import sys
import threading
from collections.abc import Iterable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any, cast

START, BATCH, FINISH = "start", "batch", "finish"
SERVING, FAILED, STATE = "serving", "failed", "state"


def _framing() -> ModuleType:
    """The recorder's framing module, loaded from its file (this script runs outside the package)."""
    path = Path(__file__).with_name("_writer_process.py")
    spec = importlib.util.spec_from_file_location("_teleopd_writer_process", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


class _Replies:
    """The reply stream, shared by the main thread and the SDK's listener thread."""

    def __init__(self, framing: ModuleType) -> None:
        self._lock = threading.Lock()
        self._framing = framing
        self._gone = False

    def send(self, message: object) -> None:
        with self._lock:
            if self._gone:
                return
            try:
                self._framing.write_frame(sys.stdout.buffer, message)
            except OSError:  # the parent has gone: nothing more to tell
                self._gone = True


class _Listener:
    """Which client subscribed to which topic (the SDK's callbacks, on its thread), told to the parent."""

    def __init__(self, replies: _Replies) -> None:
        self._lock = threading.Lock()
        self._pairs: set[tuple[int, str]] = set()
        self._replies = replies

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._pairs.add((client.id, channel.topic))
            self._tell()

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self._lock:
            self._pairs.discard((client.id, channel.topic))
            self._tell()

    def _tell(self) -> None:
        clients = len({client for client, _ in self._pairs})
        topics = tuple(sorted({topic for _, topic in self._pairs}))
        self._replies.send((STATE, clients, len(self._pairs), topics))


def _declare(foxglove: Any, context: Any, channels: dict[str, Any], declared: Iterable[Any]) -> None:
    for topic, schema_name, schema_json in declared:
        if topic not in channels:
            schema = foxglove.Schema(name=schema_name, encoding="jsonschema", data=schema_json)
            channels[topic] = foxglove.Channel(topic, schema=schema, message_encoding="json", context=context)


def main(argv: Sequence[str]) -> int:
    """Child entry point. Returns the exit status."""
    # Stopping is the parent's call (FINISH, or the end of input if it died).
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    framing = _framing()
    requests = sys.stdin.buffer
    replies = _Replies(framing)
    start = framing.read_frame(requests)
    if start is None or start[0] != START:
        return 1
    _, host, port, name, backlog, declared = start
    import foxglove

    foxglove.set_log_level("WARNING")  # a client's connect, subscribe and clean disconnect log nothing
    context = foxglove.Context()
    listener = _Listener(replies)
    try:
        server = foxglove.start_server(
            name=name,
            host=host,
            port=port,
            context=context,
            server_listener=cast(Any, listener),  # (the SDK calls only the callbacks it has)
            message_backlog_size=backlog,
        )
    except (RuntimeError, OSError, OverflowError, ValueError) as exc:
        replies.send((FAILED, str(exc)))
        return 1
    channels: dict[str, Any] = {}
    _declare(foxglove, context, channels, declared)
    replies.send((SERVING, server.port))
    try:
        while (frame := framing.read_frame(requests)) is not None and frame[0] == BATCH:
            _, declared, messages = frame
            _declare(foxglove, context, channels, declared)
            for topic, log_time_ns, data in framing.split_batch(messages):
                channel = channels.get(topic)
                if channel is not None and channel.has_sinks():
                    channel.log(data, log_time=log_time_ns)
    finally:
        server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
