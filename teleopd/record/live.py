"""The live view: every recorded topic served over the Foxglove WebSocket protocol, off the hot path.

A second sink beside the MCAP recorder (design.md "Where new parts go"): the daemon offers each message to
both through one :class:`RecorderTee`. The messages are the recorder's, encoded by the recorder's encoder
(:func:`teleopd.record.writer.encode_message`: the same JSON bytes as in the MCAP, ``t`` first, NaN as
``null``), on channels with the recorder's topic names, schema names and JSON Schemas
(:mod:`teleopd.record.topics`). The server is Foxglove's own SDK (``foxglove-sdk``), which runs it on its
own (Rust) threads and speaks the ``foxglove.sdk.v1`` WebSocket subprotocol.

Never blocking the loops: :meth:`FoxgloveLive.offer_nowait` only appends a reference to a bounded deque
(refused and counted when full) and returns at once for a topic that no client subscribed to.
``service.foxglove.max_rate_hz`` caps the messages a topic sends a second (decided in the offer, before
anything is queued). A drain thread, every ``_DRAIN_PERIOD_S``, encodes what is queued and hands it to the
SDK (``Channel.log``; about 8 us of CPU a message for both, measured by bench/foxglove_live.py; a call into
the SDK can take milliseconds when its threads contend for the GIL or its locks, which is why the loops
never make one), releasing the GIL every ``_YIELD_EVERY`` messages. The SDK queues each client's messages
(``message_backlog_size``, ``_CLIENT_BACKLOG``): a client too slow to read them loses the oldest ones
inside the SDK (it logs "outbox ... full" once in a while; the SDK has no counter of those, so teleopd
cannot count them), and a client whose control queue fills is disconnected.
``dropped`` counts what teleopd itself refused or could not encode.

The SDK's Rust log records go through Python's ``logging`` (taking the GIL on the SDK's threads): the SDK's
log level is set to WARNING at start so that a client's connect, subscribe and clean disconnect log
nothing (a dropped connection logs one ERROR line, "Error receiving from client ...").
"""

from __future__ import annotations

import collections
import json
import math
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, cast

import structlog

from teleopd.errors import TeleopdError
from teleopd.ports import Recorder
from teleopd.record.topics import TOPIC_SCHEMAS, schema_for, schema_name
from teleopd.record.writer import encode_message

if TYPE_CHECKING:
    import foxglove
    from foxglove.websocket import ChannelView, Client, ServerListener, WebSocketServer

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

_YIELD_EVERY = 8
"""Messages the drain thread hands over between two releases of the GIL (``time.sleep(0)``): at ~10-20 us
a message, the loop thread waking meanwhile waits at most ~0.2 ms for the GIL instead of the interpreter's
5 ms switch interval."""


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


class _Subscriptions:
    """Which client subscribed to which topic, from the SDK's listener callbacks (on the SDK's thread)."""

    def __init__(self, on_change: Any) -> None:
        self._lock = threading.Lock()
        self._pairs: set[tuple[int, str]] = set()
        self._on_change = on_change

    def on_subscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self._pairs.add((client.id, channel.topic))
        self._on_change()

    def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
        with self._lock:
            self._pairs.discard((client.id, channel.topic))
        self._on_change()

    def topics(self) -> frozenset[str]:
        with self._lock:
            return frozenset(topic for _, topic in self._pairs)

    def counts(self) -> tuple[int, int]:
        """(clients, subscriptions)."""
        with self._lock:
            return len({client for client, _ in self._pairs}), len(self._pairs)


class FoxgloveLive:
    """The Foxglove WebSocket server of the live view, fed through a bounded queue by a drain thread.

    ``start()`` binds ``host:port`` and advertises one channel per topic of
    :data:`teleopd.record.topics.TOPIC_SCHEMAS` (other topics get theirs when first offered);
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
        self._lock = threading.Lock()  # the counters and the channel table
        self._sent = 0
        self._dropped = 0
        """Messages the drain thread could not encode (under the lock)."""
        self._refused = 0
        """Offers refused with the queue full (written by the offering thread alone: no lock, so an offer
        never waits for the drain thread)."""
        self._error: str | None = None
        self._serving = False
        self._closed = False
        self._accepting = False
        self._context: foxglove.Context | None = None
        self._server: WebSocketServer | None = None
        self._channels: dict[str, foxglove.Channel] = {}
        self._subscriptions = _Subscriptions(self._recompute_idle)
        self._idle: frozenset[str] = frozenset()
        """Topics with a channel and no subscriber: offers of these return at once (nothing to do)."""
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def port(self) -> int:
        """The port served (the configured one; the bound one once started)."""
        return self._port

    def start(self) -> None:
        """Bind the server and start the drain thread. Not for the hot loop (~10 ms).

        Raises TeleopdError naming ``service.foxglove.port`` (and host) when the server cannot be bound (the
        port in use, the address not local); the error is also kept in :meth:`statistics`. The caller
        decides whether that stops the run (the daemon goes on without the live view).
        """
        if self._server is not None or self._closed:
            raise TeleopdError("live view: start() called twice or after close()")
        import foxglove

        # First call wins (see the module docstring); it runs logging.basicConfig when the root logger has
        # no handler yet (the CLI configures logging before, so only a bare run_daemon() gets one).
        foxglove.set_log_level("WARNING")
        context = foxglove.Context()
        try:
            server = foxglove.start_server(
                name=_SERVER_NAME,
                host=self._host,
                port=self._port,
                context=context,
                # (the SDK calls only the callbacks the listener has: these two)
                server_listener=cast("ServerListener", self._subscriptions),
                message_backlog_size=_CLIENT_BACKLOG,
            )
        except (RuntimeError, OSError, OverflowError, ValueError) as exc:
            self._error = (
                f"service.foxglove.port: cannot serve the live view on {self._host}:{self._port} ({exc}); "
                "set service.foxglove.port to a free port (or service.foxglove.host to a local address), "
                "or service.foxglove.enabled: false; the flight goes on without the live view"
            )
            raise TeleopdError(self._error) from exc
        self._context = context
        self._server = server
        self._port = server.port
        for topic in TOPIC_SCHEMAS:
            self._channel(topic)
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

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop the drain thread and the server (the clients see the connection close). Idempotent. Not
        for the hot loop (joins the thread, up to ``timeout_s``; the SDK's server stops on its own)."""
        if self._closed:
            return
        self._closed = True
        self._accepting = False
        self._stop.set()
        if self._thread is not None:
            self._thread.join(max(0.0, timeout_s))
        server, self._server = self._server, None
        self._serving = False
        self._queue.clear()
        if server is not None:
            try:
                server.stop()
            except RuntimeError as exc:  # stopping never stops the shutdown
                _log.warning("foxglove_stop_failed", error=repr(exc))

    def statistics(self) -> LiveStatistics:
        """A snapshot of the counters."""
        clients, subscriptions = self._subscriptions.counts()
        with self._lock:
            return LiveStatistics(
                enabled=True,
                address=f"ws://{self._host}:{self._port}" if self._serving else "",
                clients=clients if self._serving else 0,
                subscriptions=subscriptions if self._serving else 0,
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
        """Encode and hand to the server up to ``max_batch`` queued messages; returns how many were sent.
        Called by the drain thread (tests call it directly)."""
        queue = self._queue
        sent = dropped = 0
        for _ in range(min(len(queue), max_batch)):
            topic, t_s, message = queue.popleft()
            channel = self._channels.get(topic)
            if channel is None:
                channel = self._channel(topic)
            if topic in self._idle or not channel.has_sinks():
                continue  # unsubscribed while queued
            try:
                if not (isinstance(t_s, float | int) and math.isfinite(t_s) and t_s >= 0.0):
                    raise ValueError(f"t_s {t_s!r} is not a finite number >= 0")
                data, _ = encode_message(float(t_s), message, topic)
            except (TypeError, ValueError) as exc:
                dropped += 1
                _log.warning("foxglove_message_dropped", topic=topic, error=str(exc))
                continue
            channel.log(data, log_time=round(t_s * 1e9))
            sent += 1
            if sent % _YIELD_EVERY == 0:
                time.sleep(0)  # let the loop thread have the GIL (see _YIELD_EVERY)
        if sent or dropped:
            with self._lock:
                self._sent += sent
                self._dropped += dropped
        return sent

    def _channel(self, topic: str) -> foxglove.Channel:
        """The channel of ``topic`` (created on first use: the recorder's schema name and JSON Schema)."""
        import foxglove

        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                schema = foxglove.Schema(
                    name=schema_name(topic),
                    encoding="jsonschema",
                    data=json.dumps(schema_for(topic), separators=(",", ":")).encode(),
                )
                channel = foxglove.Channel(
                    topic, schema=schema, message_encoding="json", context=self._context
                )
                self._channels[topic] = channel
        self._recompute_idle()
        return channel

    def _recompute_idle(self) -> None:
        """Called after every (un)subscription (the SDK's thread) and channel creation (the drain thread):
        the subscriptions are read under the lock so that the last call always sets the newest state."""
        with self._lock:
            wanted = self._subscriptions.topics()
            self._idle = frozenset(t for t in self._channels if t not in wanted)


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
