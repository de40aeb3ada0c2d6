"""The live view: every recorded topic served over the Foxglove WebSocket protocol, off the hot path.

A second sink beside the MCAP recorder (design.md "Where new parts go"): the daemon offers each message to
both through one :class:`RecorderTee`. The messages are the recorder's, encoded by the recorder's encoder
(the same JSON bytes as in the MCAP, ``t`` first, NaN as ``null``), on channels with the recorder's topic
names, schema names and JSON Schemas (:mod:`teleopd.record.topics`). The server is Foxglove's own SDK
(``foxglove-sdk``), which speaks the ``foxglove.sdk.v1`` WebSocket subprotocol, run in a process of its own
(:mod:`teleopd.record._live_process`): the SDK's threads call into Python (its subscription listener, its
log records, every ``Channel.log``), and in the daemon's process each call took the GIL from the loops
(bench/foxglove_live.py measured the haptic loop's lateness p99 x1.3-1.9 with one client served in process).

Never blocking the loops: :meth:`FoxgloveLive.offer_nowait` only appends a reference to a bounded deque
(refused and counted when full) and returns at once for a topic that no client subscribed to.
``service.foxglove.max_rate_hz`` caps the messages a topic sends a second (decided in the offer, before
anything is queued). A drain thread, every ``_DRAIN_PERIOD_S``, encodes what is queued for subscribed
topics in one orjson call (the recorder's batch encoder; a batch orjson refuses is encoded message by
message so that only the bad message is dropped) and writes it to the server process's pipe without
blocking (what the pipe cannot take waits, in order, for the next drain; a batch behind more than
``_MAX_PENDING_BYTES`` is dropped and counted). The same thread reads the server's reports of who
subscribed to what. The SDK queues each client's messages (``message_backlog_size``, ``_CLIENT_BACKLOG``):
a client too slow to read them loses the oldest ones inside the SDK (the SDK has no counter of those, so
teleopd cannot count them), and a client whose control queue fills is disconnected. ``dropped`` counts
what teleopd itself refused or could not encode or send.
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import select
import subprocess
import sys
import threading
import time
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import structlog

from teleopd.errors import TeleopdError
from teleopd.ports import Recorder
from teleopd.record import _live_process
from teleopd.record._live_process import BATCH, FAILED, FINISH, SERVING, START, STATE
from teleopd.record._writer_process import Declaration, Record, frame_bytes, take_frames
from teleopd.record.topics import TOPIC_SCHEMAS
from teleopd.record.writer import declaration, encode_batch, encode_message, enlarge_pipe

__all__ = ["FoxgloveLive", "LiveStatistics", "RecorderTee", "disabled_status"]

_log = structlog.get_logger("teleopd.live")

_QUEUE_SIZE = 8192
"""Messages the daemon may queue for the live view: a few seconds of every subscribed topic at the
default rates (~1,500 messages/s), far more than a drain period lets gather; beyond it offers are refused
(counted)."""

_DRAIN_PERIOD_S = 0.02
"""How often the drain thread hands queued messages to the server: 50 Hz, above what a plot redraws at,
and ~30 messages a wake at the default rates."""

_MAX_BATCH = 2048
"""Most messages handed over in one wake (after a backlog; the next wake takes the rest)."""

_CLIENT_BACKLOG = 1024
"""The SDK's per-client queue (``message_backlog_size``): about 0.7 s of every topic; a client that falls
further behind loses its oldest messages in the SDK."""

_SERVER_NAME = "teleopd"

_NEVER_THINNED = frozenset({"/events"})
"""Topics the rate cap never thins: rare messages, each of which matters (commands, faults, breaches)."""

_START_TIMEOUT_S = 10.0
"""Longest wait for the server process to bind (it starts in ~0.2 s: Python, orjson, the SDK)."""

_STOP_TIMEOUT_S = 2.0
"""Longest wait for the server process to exit after FINISH before it is killed."""

_MAX_PENDING_BYTES = 4 << 20
"""Bytes the pipe may owe the server process (a server that stopped reading): a batch behind more is
dropped and counted, so the daemon's memory stays bounded."""


@dataclass(frozen=True)
class LiveStatistics:
    """A snapshot of the live view (safe from any thread).

    ``clients``: clients subscribed to at least one topic (the SDK reports subscriptions, not bare
    connections). ``sent``: messages handed to the server (each reaches every client subscribed to its
    topic, unless the SDK drops it for a slow one). ``dropped``: messages refused because teleopd's queue
    was full, or that could not be encoded. ``error``: why the server is not serving (``None`` while it
    serves).
    """

    enabled: bool
    address: str
    clients: int
    subscriptions: int
    sent: int
    dropped: int
    error: str | None

    def as_status(self) -> dict[str, Any]:
        """The ``foxglove`` block of ``teleopd status``."""
        return {
            "enabled": self.enabled,
            "address": self.address,
            "clients": self.clients,
            "subscriptions": self.subscriptions,
            "sent": self.sent,
            "dropped": self.dropped,
            "error": self.error,
        }


def disabled_status() -> dict[str, Any]:
    """The ``foxglove`` block of ``teleopd status`` when no live view runs (disabled, or virtual time)."""
    return LiveStatistics(False, "", 0, 0, 0, 0, None).as_status()


class FoxgloveLive:
    """The live view's Foxglove WebSocket server, in a process of its own, fed through a bounded queue by a
    drain thread.

    ``start()`` starts the server process, which binds ``host:port`` and advertises one channel per topic
    of :data:`teleopd.record.topics.TOPIC_SCHEMAS` (other topics get theirs when first drained);
    ``offer_nowait()`` is for the hot loop; ``close()`` stops the thread and the server (idempotent).
    Implements the :class:`teleopd.ports.Recorder` protocol.
    """

    def __init__(
        self,
        host: str,
        port: int,
        *,
        max_rate_hz: float = math.inf,
        queue_size: int = _QUEUE_SIZE,
        drain_period_s: float = _DRAIN_PERIOD_S,
    ) -> None:
        """``max_rate_hz``: most messages a second per topic (``service.foxglove.max_rate_hz``; the
        recording keeps every one); ``/events`` is never thinned."""
        if queue_size < 1:
            raise TeleopdError(f"live view: queue_size must be >= 1, found {queue_size}")
        if not max_rate_hz > 0.0:
            raise TeleopdError(f"live view: max_rate_hz must be > 0, found {max_rate_hz}")
        self._host = host
        self._port = port
        self._queue: collections.deque[tuple[str, float, Mapping[str, object]]] = collections.deque()
        self._queue_size = queue_size
        self._drain_period_s = drain_period_s
        self._min_interval_s = 1.0 / max_rate_hz
        self._next_s: dict[str, float] = {}
        """Per topic: the daemon time before which a new message is not sent (the rate cap)."""
        self._lock = threading.Lock()  # the counters, the subscriptions and the channel table
        self._sent = 0
        self._dropped = 0
        """Messages the drain thread could not encode or send (under the lock)."""
        self._refused = 0
        """Offers refused with the queue full (written by the offering thread alone: no lock, so an offer
        never waits for the drain thread)."""
        self._error: str | None = None
        self._serving = False
        self._closed = False
        self._accepting = False
        self._proc: subprocess.Popen[bytes] | None = None
        self._fd_in = self._fd_out = -1
        self._pending = b""
        """Frame bytes the server's pipe has not taken yet (sent first by the next drain)."""
        self._replies = bytearray()
        self._declared: set[str] = set()
        """Topics whose channel the server has been told of."""
        self._wanted: frozenset[str] = frozenset()
        """Topics at least one client subscribed to (the server's latest report)."""
        self._clients = self._subscriptions = 0
        self._idle: frozenset[str] = frozenset()
        """Topics with a channel and no subscriber: offers of these return at once (nothing to do)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The port served (the configured one; the bound one once started)."""
        return self._port

    def start(self) -> None:
        """Start the server process, wait until it has bound, and start the drain thread. Not for the hot
        loop (~0.2 s: the server process starts).

        Raises TeleopdError naming ``service.foxglove.port`` (and host) when the server cannot be bound (the
        port in use, the address not local); the error is also kept in :meth:`statistics`. The caller
        decides whether that stops the run (the daemon goes on without the live view).
        """
        if self._proc is not None or self._closed:
            raise TeleopdError("live view: start() called twice or after close()")
        self._proc = subprocess.Popen(
            [sys.executable, "-P", str(Path(_live_process.__file__))],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            start_new_session=True,  # no terminal signals: it stops when the daemon says so
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._fd_in, self._fd_out = self._proc.stdin.fileno(), self._proc.stdout.fileno()
        enlarge_pipe(self._fd_in)
        declared = [declaration(topic) for topic in TOPIC_SCHEMAS]
        try:
            os.write(
                self._fd_in,
                frame_bytes((START, self._host, self._port, _SERVER_NAME, _CLIENT_BACKLOG, declared)),
            )
            answer = self._await_answer()
        except OSError as exc:
            answer = (FAILED, f"the server process did not start ({exc!r})")
        if answer[0] != SERVING:
            self._error = (
                f"service.foxglove.port: cannot serve the live view on {self._host}:{self._port} "
                f"({answer[1]}); "
                "set service.foxglove.port to a free port (or service.foxglove.host to a local address), "
                "or service.foxglove.enabled: false; the flight goes on without the live view"
            )
            self._stop_process()
            raise TeleopdError(self._error)
        self._port = int(answer[1])
        os.set_blocking(self._fd_in, False)
        os.set_blocking(self._fd_out, False)
        self._declared = set(TOPIC_SCHEMAS)
        self._recompute_idle()
        self._serving = True
        self._accepting = True
        self._thread = threading.Thread(target=self._run, name="foxglove-live", daemon=True)
        self._thread.start()

    def offer_nowait(self, topic: str, t_s: float, message: Mapping[str, object]) -> bool:
        """Queue ``message`` for the live view. Never blocks: safe in the hot loop.

        Returns at once (True, nothing queued) when no client subscribed to ``topic`` or when the topic's
        last message was sent less than ``1 / max_rate_hz`` ago (daemon time); False when refused (not
        serving, or the queue full: counted in ``dropped``).
        """
        if topic in self._idle:
            return True
        next_s = self._next_s.get(topic, -math.inf)
        if t_s < next_s:  # within the rate cap's interval: not sent (the recording has it)
            return True
        queue = self._queue
        if self._accepting and len(queue) < self._queue_size:
            queue.append((topic, t_s, message))
            if topic not in _NEVER_THINNED:  # (a NaN t_s sets no cap; the drain refuses it)
                self._next_s[topic] = t_s + self._min_interval_s
            return True
        if self._accepting:
            self._refused += 1  # no lock: the loop's thread is the only one that offers
        return False

    def close(self, timeout_s: float = _STOP_TIMEOUT_S) -> None:
        """Stop the drain thread and the server (the clients see the connection close). Idempotent. Not
        for the hot loop (joins the thread and waits for the server process, up to ``timeout_s`` each)."""
        if self._closed:
            return
        self._closed = True
        self._accepting = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(max(0.0, timeout_s))
        self._serving = False
        self._queue.clear()
        self._stop_process(timeout_s)

    def statistics(self) -> LiveStatistics:
        """A snapshot of the counters."""
        with self._lock:
            return LiveStatistics(
                enabled=True,
                address=f"ws://{self._host}:{self._port}" if self._serving else "",
                clients=self._clients if self._serving else 0,
                subscriptions=self._subscriptions if self._serving else 0,
                sent=self._sent,
                dropped=self._dropped + self._refused,
                error=self._error,
            )

    # --- the drain thread ----------------------------------------------------------------------------

    def _run(self) -> None:
        while not self._stop.wait(self._drain_period_s):
            try:
                self.drain()
            except Exception as exc:  # a bug here must not end the live view silently, nor the flight
                _log.error("foxglove_drain_failed", error=repr(exc))
                with self._lock:
                    self._error = f"live view drain failed: {exc!r}"

    def drain(self, max_batch: int = _MAX_BATCH) -> int:
        """Read the server's reports, then encode and hand to it up to ``max_batch`` queued messages of
        subscribed topics; returns how many were handed over. Called by the drain thread (tests call it
        directly)."""
        self._read_reports()
        queue = self._queue
        declared: list[Declaration] = []
        items: list[tuple[str, float, Mapping[str, object]]] = []
        dropped = 0
        for _ in range(min(len(queue), max_batch)):
            topic, t_s, message = queue.popleft()
            if topic not in self._declared:
                declared.append(declaration(topic))
                with self._lock:
                    self._declared.add(topic)
                self._recompute_idle()
            if topic not in self._wanted:
                continue  # nobody subscribed, or unsubscribed while queued
            if not (isinstance(t_s, float | int) and math.isfinite(t_s) and t_s >= 0.0):
                dropped += 1
                _log.warning(
                    "foxglove_message_dropped", topic=topic, error=f"t_s {t_s!r} is not a finite number >= 0"
                )
                continue
            items.append((topic, float(t_s), message))
        sent = 0
        if items or declared:
            batch, bad = _encode(items)
            dropped += bad
            if self._send((BATCH, declared, batch)):
                sent = len(items) - bad
            else:
                dropped += len(items) - bad
        elif self._pending:
            self._send(None)
        if sent or dropped:
            with self._lock:
                self._sent += sent
                self._dropped += dropped
        return sent

    def _send(self, frame: object | None) -> bool:
        """Write ``frame`` (None: nothing new) behind what the pipe owes the server, without blocking; False
        (``frame`` not queued) when the server is not serving or is owed more than ``_MAX_PENDING_BYTES``."""
        if not self._serving or self._fd_in < 0:
            return False
        if frame is not None and len(self._pending) > _MAX_PENDING_BYTES:
            frame = None
            queued = False
        else:
            queued = True
        data = self._pending + frame_bytes(frame) if frame is not None else self._pending
        try:
            written = os.write(self._fd_in, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:  # the server stopped reading: it died (its end of reports says so)
            self._lost(f"live view server stopped reading ({exc!r})")
            return False
        self._pending = data[written:]
        return queued

    def _read_reports(self) -> None:
        """Apply what the server reported (subscriptions), without waiting."""
        if self._fd_out < 0 or not self._serving:
            return
        while True:
            try:
                data = os.read(self._fd_out, 65536)
            except BlockingIOError:
                return
            except OSError as exc:
                self._lost(f"live view server unreadable ({exc!r})")
                return
            if not data:
                code = None if self._proc is None else self._proc.poll()
                self._lost(f"live view server process exited (code {code})")
                return
            self._replies += data
            for frame in take_frames(self._replies):
                if frame[0] == STATE:
                    _, clients, subscriptions, topics = frame
                    self._apply_state(clients, subscriptions, topics)

    def _apply_state(self, clients: int, subscriptions: int, topics: Iterable[str]) -> None:
        """The server's report: ``clients`` subscribed to ``subscriptions`` (client, topic) pairs over
        ``topics``."""
        with self._lock:
            self._clients, self._subscriptions = int(clients), int(subscriptions)
            self._wanted = frozenset(topics)
        self._recompute_idle()

    def _lost(self, why: str) -> None:
        _log.error("foxglove_server_lost", error=why)
        with self._lock:
            self._error = why
            self._serving = False
        self._accepting = False

    def _await_answer(self) -> tuple[Any, ...]:
        """The server's first report (SERVING or FAILED), waiting up to ``_START_TIMEOUT_S``."""
        deadline = time.monotonic() + _START_TIMEOUT_S
        while (wait_s := deadline - time.monotonic()) > 0.0:
            readable, _, _ = select.select([self._fd_out], [], [], wait_s)
            if not readable:
                break
            data = os.read(self._fd_out, 65536)
            if not data:
                return (FAILED, "the server process exited at start")
            self._replies += data
            frames = take_frames(self._replies)
            if frames:
                for later in frames[1:]:
                    if later[0] == STATE:
                        self._apply_state(*later[1:])
                return tuple(frames[0])
        return (FAILED, f"the server process did not answer within {_START_TIMEOUT_S:g} s")

    def _stop_process(self, timeout_s: float = _STOP_TIMEOUT_S) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        assert proc.stdin is not None and proc.stdout is not None
        with contextlib.suppress(OSError):
            os.set_blocking(self._fd_in, True)
            os.write(self._fd_in, self._pending + frame_bytes((FINISH,)))
        with contextlib.suppress(OSError):
            proc.stdin.close()
        try:
            proc.wait(max(0.0, timeout_s))
        except subprocess.TimeoutExpired:
            proc.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(_STOP_TIMEOUT_S)
        with contextlib.suppress(OSError):
            proc.stdout.close()
        self._fd_in = self._fd_out = -1

    def _recompute_idle(self) -> None:
        """After every report and channel declaration: the declared topics nobody subscribed to."""
        with self._lock:
            self._idle = frozenset(t for t in self._declared if t not in self._wanted)


def _encode(items: list[tuple[str, float, Mapping[str, object]]]) -> tuple[bytes | list[Record], int]:
    """(the batch, messages dropped): one orjson call, or, when orjson refuses a value, message by message
    with the recorder's encoder, each message it refuses dropped and logged."""
    if not items:
        return [], 0
    batch = encode_batch(items)
    if batch is not None:
        return batch, 0
    records: list[Record] = []
    bad = 0
    for topic, t_s, message in items:
        try:
            data, _ = encode_message(t_s, message, topic)
        except (TypeError, ValueError) as exc:
            bad += 1
            _log.warning("foxglove_message_dropped", topic=topic, error=str(exc))
            continue
        records.append((topic, round(t_s * 1e9), data))
    return records, bad


class RecorderTee:
    """The daemon's one recorder: every offer goes to the MCAP recorder, then to the live view.

    ``close()`` finishes the recording first, then stops the live view (the live view's failure never
    hides the recorder's).
    """

    def __init__(self, recorder: Recorder, live: FoxgloveLive) -> None:
        self.recorder = recorder
        self.live = live

    def offer_nowait(self, topic: str, t_s: float, message: Mapping[str, object]) -> bool:
        """The recorder's answer (the live view's refusals are counted by it)."""
        queued = self.recorder.offer_nowait(topic, t_s, message)
        self.live.offer_nowait(topic, t_s, message)
        return queued

    def close(self, timeout_s: float = 10.0) -> None:
        """Close the recorder, then the live view (idempotent, as both are)."""
        try:
            self.recorder.close(timeout_s)
        finally:
            self.live.close()
