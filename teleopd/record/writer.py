"""The MCAP recorder: a bounded queue, JSON encoding in batches, and an MCAP writer (by default in a process).

The hot loop calls :meth:`McapRecorder.offer_nowait`, which puts a reference in a bounded queue and never
blocks. Queued messages are encoded to JSON a batch at a time (one orjson call, about 2.5 us a message)
and handed to the MCAP writer (:class:`teleopd.record._writer_process.McapSink`), which registers the
channels, builds and compresses chunks and writes the file: about 20 us of Python a message, so by
default (``use_process=True``) it runs in a child process, on another core and outside this process's GIL,
fed through a pipe. With ``use_process=False`` the drain thread runs it (no child process).

Who encodes: a drain thread, every ``_DRAIN_PERIOD_S``; on the real clock it runs while the loop sleeps
between ticks. A loop that never sleeps (the virtual clock) releases the GIL briefly thousands of times a
second, and while another thread waits for the GIL each release costs a futex wake-up: there, with a
writer process, the offer that finds ``_INLINE_BATCH`` messages queued encodes and sends them itself
(non-blocking: what the pipe does not take waits, and offers are refused once the queue is full), and the
drain thread, seeing that, sleeps longer and longer (up to ``_DRAIN_PERIOD_MAX_S``) and stays off the GIL.

The file is a chunked, zstd-compressed MCAP with one JSON-Schema channel per topic (``jsonschema`` schema
encoding, ``json`` message encoding), so Foxglove opens and plots it directly.

Crash survival: after every finished chunk the file is flushed and fsync'ed, so a crash loses at most the
chunk being built (at most ``chunk_size_bytes`` of uncompressed messages); :func:`teleopd.record.reader.
read_run` reads such a file (no summary, truncated tail). :meth:`McapRecorder.close` writes the summary and
the indexes. The writer process finishes the file by itself if this process dies (the end of its input),
and ignores SIGINT, SIGTERM and SIGHUP (and leads its own session, out of reach of the terminal): the
recording process decides when the file ends.
"""

from __future__ import annotations

import collections
import contextlib
import json
import math
import os
import pickle
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from operator import itemgetter
from pathlib import Path
from typing import IO, Any, Protocol

import numpy as np
import orjson

from teleopd import __version__
from teleopd.errors import TeleopdError
from teleopd.record import _writer_process
from teleopd.record._writer_process import (
    BATCH,
    DONE,
    FINISH,
    PROGRESS,
    RECORDER_METADATA_NAME,
    START,
    Batch,
    Declaration,
    McapSink,
    Record,
    frame_bytes,
    take_frames,
)
from teleopd.record.topics import schema_for, schema_name

__all__ = ["RECORDER_METADATA_NAME", "McapRecorder", "RecorderStatistics"]

_Item = tuple[str, float, Mapping[str, object]]
"""What the queue holds: (topic, t_s, message) as offered."""

_DRAIN_PERIOD_S = 0.01
"""How often the idle drain thread looks for queued messages: it batches ~100 messages per wake at the
daemon's rates instead of waking per message."""

_DRAIN_PERIOD_MAX_S = 1.0
"""Longest the drain thread sleeps while offers flush inline (the loop is busy); close() wakes it."""

_INLINE_BATCH = 256
"""Queued messages at which an offer flushes inline (writer process only). Far above what the drain
thread lets gather when the loop sleeps between ticks (the real clock: ~20 per drain period)."""

_MAX_BATCH = 4096
"""Most messages encoded and handed to the writer at once (bounds a batch's memory after a backlog)."""

_MAX_INLINE_BATCH = 1024
"""Most messages an offer encodes (a few ms at most, after a backlog; the next offers take the rest)."""

_PIPE_BYTES = 1 << 20
"""Capacity asked for the pipe to the writer process (Linux; best effort): room for a few batches, so a
slow moment of the writer does not fill the queue."""

_GONE_WAIT_S = 5.0
"""How long the drain thread waits for the writer process's last words (or exit) once it stopped
reading."""


@dataclass(frozen=True)
class RecorderStatistics:
    """Counters of one recording (a snapshot; taken under a lock, safe from any thread).

    ``messages_written`` counts messages in the durable part of the file, as of the writer's last report
    (after a chunk is made durable, at most every 0.25 s with a writer process, and at the end: after a
    clean close, every message written). ``messages_dropped`` counts messages refused by
    :meth:`McapRecorder.offer_nowait` (queue full, recorder not started, closed or failed), messages left
    unwritten when the writer failed, and messages with a non-finite or negative ``t``.
    ``nonfinite_values`` counts float values (scalars and array elements) that were NaN or infinite and
    were written as JSON ``null``. ``bytes_written`` is the durable size of the file. ``error`` is the
    writer's failure (``None`` while healthy); it is re-raised by :meth:`McapRecorder.close`.
    """

    path: Path
    messages_written: int
    messages_written_by_topic: Mapping[str, int]
    messages_dropped: int
    messages_dropped_by_topic: Mapping[str, int]
    nonfinite_values: int
    bytes_written: int
    error: str | None = None


@dataclass
class _Counters:
    written_by_topic: dict[str, int] = field(default_factory=dict)
    dropped_by_topic: dict[str, int] = field(default_factory=dict)
    nonfinite_values: int = 0
    bytes_written: int = 0


class _Encoder:
    """Numpy/Python values -> JSON-able values, non-finite floats -> ``None`` (counted)."""

    def __init__(self) -> None:
        self.nonfinite = 0

    def value(self, value: object, where: str) -> Any:
        if isinstance(value, np.ndarray):  # most fields: checked first
            return self.array(value, where)
        if isinstance(value, float):
            if math.isfinite(value):
                return value
            self.nonfinite += 1
            return None
        if isinstance(value, int | str) or value is None:  # int includes bool
            return value
        if isinstance(value, np.floating):
            return self.value(float(value), where)
        if isinstance(value, np.integer):
            return int(value)
        if isinstance(value, np.bool_):
            return bool(value)
        if isinstance(value, Mapping):
            return {str(k): self.value(v, f"{where}.{k}") for k, v in value.items()}
        if isinstance(value, list | tuple):
            return [self.value(v, f"{where}[{i}]") for i, v in enumerate(value)]
        raise TypeError(
            f"field {where}: cannot record a {type(value).__name__} (expected numbers, "
            "bool, str, None, numpy arrays, lists or mappings of these)"
        )

    def array(self, array: np.ndarray[Any, Any], where: str) -> Any:
        if array.dtype.kind == "f":
            if array.ndim == 1:  # the common case (vectors): a Python pass is cheaper than numpy reductions
                values = array.tolist()
                if all(map(math.isfinite, values)):
                    return values
                return [self.value(v, where) for v in values]
            finite = np.isfinite(array)
            if not finite.all():
                self.nonfinite += int(array.size - np.count_nonzero(finite))
                as_objects = array.astype(object)
                as_objects[~finite] = None
                return as_objects.tolist()
            return array.tolist()
        if array.dtype.kind in "biu":
            return array.tolist()
        return [self.value(v, f"{where}[{i}]") for i, v in enumerate(array.tolist())]


_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False)
"""Compact JSON; NaN is refused (the encoder has already replaced non-finite floats by None)."""

_NO_NONE = frozenset({float, int, bool, str, np.ndarray, np.float64})
"""Types that hold no None (checked by identity of type first: the common values of a message)."""


def _count_none(value: object) -> int:
    """Number of ``None`` values in ``value`` (nested mappings, lists and tuples)."""
    if value is None:
        return 1
    kind = type(value)
    if kind in _NO_NONE:
        return 0
    values: Iterable[object]
    if kind is dict or isinstance(value, Mapping):
        values = value.values()  # type: ignore[attr-defined]
    elif isinstance(value, list | tuple):
        values = value
    else:
        return 0
    count = 0
    for item in values:
        if item is None:
            count += 1
        elif type(item) not in _NO_NONE:
            count += _count_none(item)
    return count


_ORJSON_OPTIONS = orjson.OPT_SERIALIZE_NUMPY


def _encode_message(t_s: float, message: Mapping[str, object], where: str) -> tuple[bytes, int]:
    """One message -> (JSON bytes with ``t`` first, number of non-finite floats replaced by null).

    Runs on the recorder's drain thread. ``t`` is always ``t_s`` (a ``t`` key in ``message`` is ignored).
    Fast path: orjson (about 10x faster than the standard library here), which writes NaN and
    infinity as null by itself; when the output holds more nulls than the message has ``None``
    values, the exact encoder below re-encodes it to count the non-finite values. Anything orjson
    refuses (e.g. a non-contiguous array) also goes the exact way, which names a bad field.
    """
    body: dict[Any, Any] = {"t": t_s, **message}
    body["t"] = t_s  # first key, whatever message holds
    try:
        data = orjson.dumps(body, option=_ORJSON_OPTIONS)
    except (orjson.JSONEncodeError, TypeError):
        pass
    else:
        if b"null" not in data or data.count(b"null") == _count_none(body):
            return data, 0
    return _encode_exact(t_s, message, where)


def _encode_exact(t_s: float, message: Mapping[str, object], where: str) -> tuple[bytes, int]:
    encoder = _Encoder()
    body: dict[str, Any] = {"t": t_s}
    for key, value in message.items():
        if key != "t":
            body[key] = encoder.value(value, f"{where}.{key}")
    return _JSON.encode(body).encode(), encoder.nonfinite


def encode_message(t_s: float, message: Mapping[str, object], where: str) -> tuple[bytes, int]:
    """One message -> (the JSON bytes the recording holds, number of non-finite floats written as null).

    The encoder of the recorder's messages, for the other sinks of the same records (the live view,
    :mod:`teleopd.record.live`): ``t_s`` must be a finite float >= 0; raises TypeError naming the field
    (``where`` and its path) for a value that cannot be recorded. Not for the hot loop (~2.5 us).
    """
    return _encode_message(t_s, message, where)


_topic_of = itemgetter(0)


def encode_batch(items: Sequence[tuple[str, float, Mapping[str, object]]]) -> bytes | None:
    """The recorder's batch encoder for the other sinks of the same records (the live view): the JSON array
    ``[[topic, t_s, message], ...]`` in one orjson call, or None when a message needs the per-message
    encoder (:func:`encode_message`). Every ``t_s`` must be a finite float >= 0. Not for the hot loop."""
    return _encode_batch(items)


def _encode_batch(items: Sequence[_Item]) -> bytes | None:
    """The JSON array ``[[topic, t_s, message], ...]`` of ``items`` in one orjson call, or None when
    orjson refuses a value or the output holds more ``null`` than the messages hold ``None`` (a
    non-finite float, or "null" in a string: the per-message encoder then counts exactly).

    Runs on the drain thread; every ``t_s`` must already be a finite float >= 0. The writer turns each
    element into the bytes :func:`_encode_message` would give (see ``McapSink.write_batch``).
    """
    try:
        data = orjson.dumps(items, option=_ORJSON_OPTIONS)
    except (orjson.JSONEncodeError, TypeError):
        return None
    if b"null" in data:
        nones = 0
        for item in items:
            for value in item[2].values():
                if value is None:
                    nones += 1
                elif type(value) not in _NO_NONE:
                    nones += _count_none(value)
        if data.count(b"null") != nones:
            return None
    return data


def declaration(topic: str) -> Declaration:
    """The channel of ``topic`` for a sink of the recorder's messages: (topic, the recorder's schema name,
    its JSON Schema as compact JSON bytes)."""
    return (topic, schema_name(topic), json.dumps(schema_for(topic), separators=(",", ":")).encode())


_Progress = Callable[[Mapping[str, int], int], None]
"""Called with (written_by_topic, bytes_written) as the writer reports them."""


class _Sink(Protocol):
    """Where encoded batches go: the MCAP writer, on the drain thread or in a child process.

    Used under the recorder's flush lock (one thread at a time). ``blocking=False`` (the inline flush of
    :meth:`McapRecorder.offer_nowait`) never waits: what the pipe does not take stays pending, and
    :meth:`ready` says whether it is gone.
    """

    def ready(self, blocking: bool) -> bool:
        """True when nothing is pending (after trying to send it; waits for it if ``blocking``)."""

    def write(
        self,
        declared: Sequence[Declaration],
        messages: Batch,
        nonfinite_values: int,
        dropped_by_topic: Mapping[str, int],
        blocking: bool,
    ) -> None:
        """Write ``messages`` (raises the writer's failure)."""

    def finish(self, dropped_by_topic: Mapping[str, int], nonfinite_values: int, error: str) -> None:
        """Send what is pending and finish the file with the recorder's metadata (raises the writer's
        failure)."""

    def failure(self) -> BaseException | None:
        """The writer's failure if it failed on its own (None while healthy)."""

    def written_by_topic(self) -> dict[str, int]:
        """Messages in the durable part of the file per topic, as last known."""


class _ThreadSink:
    """The MCAP writer run by the drain thread itself (``use_process=False``)."""

    def __init__(self, mcap: McapSink, on_progress: _Progress) -> None:
        self._mcap = mcap
        self._on_progress = on_progress

    def ready(self, blocking: bool) -> bool:
        return True

    def write(
        self,
        declared: Sequence[Declaration],
        messages: Batch,
        nonfinite_values: int,
        dropped_by_topic: Mapping[str, int],
        blocking: bool,
    ) -> None:
        mcap = self._mcap
        mcap.declare(declared)
        try:
            mcap.write_batch(messages)
        finally:
            self._on_progress(mcap.durable_by_topic, mcap.bytes_written)

    def finish(self, dropped_by_topic: Mapping[str, int], nonfinite_values: int, error: str) -> None:
        mcap = self._mcap
        try:
            mcap.finish(dropped_by_topic, nonfinite_values, error)
        except BaseException:
            mcap.abandon()
            raise
        finally:
            self._on_progress(mcap.durable_by_topic, mcap.bytes_written)

    def failure(self) -> BaseException | None:
        return None

    def written_by_topic(self) -> dict[str, int]:
        return dict(self._mcap.durable_by_topic)


class _ProcessSink:
    """The MCAP writer in a child process (:mod:`teleopd.record._writer_process`), fed through a pipe.

    Used by one thread at a time (the recorder's flush lock), and without a thread of its own: a thread
    waiting for the GIL makes every short GIL release of a busy loop cost a futex wake-up, so the child's
    reports (progress, then its last word) are read, without waiting, whenever a batch is sent or the
    drain thread looks (:meth:`failure`), and waited for only at :meth:`finish`. Both pipes are
    non-blocking: a frame the pipe did not take whole stays pending, in order, until :meth:`ready` or the
    next write pushes it. The child's failure, or its death (end of its reports without a last word), is
    raised by the next call.
    """

    def __init__(
        self,
        file: IO[bytes],
        chunk_size_bytes: int,
        library: str,
        metadata: Mapping[str, Mapping[str, str]],
        on_progress: _Progress,
    ) -> None:
        fd = file.fileno()
        self._proc = subprocess.Popen(
            [sys.executable, "-P", str(Path(_writer_process.__file__)), str(fd)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            pass_fds=(fd,),
            start_new_session=True,  # no terminal signals: the file ends when this process says so
        )
        assert self._proc.stdin is not None and self._proc.stdout is not None
        self._stdin: IO[bytes] = self._proc.stdin
        self._stdout: IO[bytes] = self._proc.stdout
        # Both used with os.read/os.write only (never through the buffered objects).
        self._fd_in, self._fd_out = self._stdin.fileno(), self._stdout.fileno()
        enlarge_pipe(self._fd_in)
        os.set_blocking(self._fd_in, False)
        os.set_blocking(self._fd_out, False)
        self._pending = memoryview(b"")
        self._replies = bytearray()
        self._on_progress = on_progress
        self._written: dict[str, int] = {}
        self._error: BaseException | None = None
        self._done = False  # the child's last word (or the end of its reports) has been read
        self._finished = False
        with contextlib.suppress(Exception):  # a child dead at birth is reported by the next call
            self._send((START, library, chunk_size_bytes, {k: dict(v) for k, v in metadata.items()}), True)

    @property
    def pid(self) -> int:
        """The writer process's id."""
        return self._proc.pid

    def ready(self, blocking: bool) -> bool:
        self._check(blocking)
        return self._push(blocking)

    def write(
        self,
        declared: Sequence[Declaration],
        messages: Batch,
        nonfinite_values: int,
        dropped_by_topic: Mapping[str, int],
        blocking: bool,
    ) -> None:
        self._check(blocking)
        self._send((BATCH, declared, messages, nonfinite_values, dict(dropped_by_topic)), blocking)

    def finish(self, dropped_by_topic: Mapping[str, int], nonfinite_values: int, error: str) -> None:
        if not self._finished:
            self._finished = True
            if not self._done:
                with contextlib.suppress(Exception):  # a child that failed or died is reported below
                    self._send((FINISH, nonfinite_values, dict(dropped_by_topic), error), True)
            with contextlib.suppress(OSError):
                self._stdin.close()
            self._wait_done(None)  # bounded by close(timeout_s), which joins the drain thread
            with contextlib.suppress(Exception):
                self._stdout.close()
                self._proc.wait(_GONE_WAIT_S)  # reap: the child exits right after its last word
        if self._error is not None:
            raise self._error

    def failure(self) -> BaseException | None:
        if not self._done:
            self._poll(True)
        return self._error if self._done else None

    def written_by_topic(self) -> dict[str, int]:
        return dict(self._written)

    def _check(self, blocking: bool) -> None:
        if not self._done:
            self._poll(blocking)
        if self._done and self._error is not None:
            raise self._error

    def _send(self, message: object, blocking: bool) -> None:
        """Queue one frame behind what is pending and push (a non-blocking push may leave it pending)."""
        frame = frame_bytes(message)
        self._pending = memoryview(bytes(self._pending) + frame) if self._pending else memoryview(frame)
        self._push(blocking)

    def _push(self, blocking: bool) -> bool:
        while self._pending:
            try:
                sent = os.write(self._fd_in, self._pending)
            except BlockingIOError:
                if not blocking:
                    return False
                readable, _, _ = select.select([self._fd_out], [self._fd_in], [], _GONE_WAIT_S)
                if readable:  # read its reports too: a child blocked on a full reply pipe reads nothing
                    self._check(True)
                continue
            except OSError:  # the child stopped reading: it failed or died; its last words say which
                self._pending = memoryview(b"")
                if blocking:
                    self._wait_done(_GONE_WAIT_S)
                else:
                    self._poll(False)
                raise self._error or RuntimeError(
                    f"the writer process {self._proc.pid} stopped reading its input"
                ) from None
            self._pending = self._pending[sent:]
        return True

    def _wait_done(self, timeout_s: float | None) -> None:
        """Read the child's reports until its last word (or the end of them), at most ``timeout_s``."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._done:
            wait_s = None if deadline is None else max(0.0, deadline - time.monotonic())
            readable, _, _ = select.select([self._fd_out], [], [], wait_s)
            if not readable and wait_s is not None:
                return
            self._poll(True)

    def _poll(self, blocking: bool) -> None:
        """Read what the child has reported so far, without waiting for more (if it died, wait for its exit
        status only if ``blocking``)."""
        while not self._done:
            try:
                data = os.read(self._fd_out, 65536)
            except BlockingIOError:
                break
            except OSError as exc:
                data, self._error = b"", exc
            if not data:  # end of the reports without a last word: the child died
                self._done = True
                if self._error is None:
                    if blocking:
                        with contextlib.suppress(subprocess.TimeoutExpired):
                            self._proc.wait(_GONE_WAIT_S)
                    self._error = RuntimeError(
                        f"the writer process {self._proc.pid} exited (code {self._proc.poll()}) "
                        "before finishing the file"
                    )
                break
            self._replies += data
            for frame in take_frames(self._replies):
                if frame[0] == PROGRESS:
                    _, self._written, bytes_written = frame
                    self._on_progress(self._written, bytes_written)
                elif frame[0] == DONE:
                    _, self._written, bytes_written, error = frame
                    self._on_progress(self._written, bytes_written)
                    if error is not None:
                        self._error = _unpickle_error(error)
                    self._done = True


def _unpickle_error(blob: bytes) -> BaseException:
    try:
        error = pickle.loads(blob)
    except Exception as exc:
        return RuntimeError(f"the writer process failed (its error could not be read: {exc!r})")
    return error if isinstance(error, BaseException) else RuntimeError(repr(error))


def enlarge_pipe(fd: int) -> None:
    """Ask for a larger pipe buffer on ``fd`` (Linux; elsewhere, or refused, it stays as it is)."""
    with contextlib.suppress(ImportError, AttributeError, OSError):
        import fcntl

        fcntl.fcntl(fd, fcntl.F_SETPIPE_SZ, _PIPE_BYTES)


class McapRecorder:
    """Records topics to one MCAP file off the hot path (implements the Recorder port).

    Lifecycle: ``McapRecorder(path)`` -> :meth:`start` -> :meth:`offer_nowait` from the hot loop ->
    :meth:`close` (idempotent). Messages are accepted only between ``start`` and ``close``.

    Who encodes: the drain thread or, when the loop never sleeps and a writer process is used, the offers
    themselves, a batch at a time (see the module docstring).

    Ownership of offered data: the recorder keeps a reference to ``message`` (and to the arrays in it) until
    it is encoded, some time later (up to the drain period plus the time to drain what is queued before
    it). The caller must pass data it will not mutate (frozen records, fresh arrays); copying an array that
    the caller reuses in place is the caller's duty.
    """

    def __init__(
        self,
        path: Path,
        *,
        queue_size: int = 65536,
        chunk_size_bytes: int = 256 * 1024,
        use_process: bool = True,
    ) -> None:
        """``path``: the MCAP file to create (overwritten if present); ``queue_size``: messages that may wait
        to be encoded before offers are refused; ``chunk_size_bytes``: uncompressed bytes per chunk, which
        is also the most a crash can lose; ``use_process``: run the MCAP writer in a child process (the
        default: off this process's GIL) or on the drain thread (no child process, no inline encoding;
        what tests use to reach into the writer)."""
        if queue_size < 1:
            raise TeleopdError(f"recorder {path}: queue_size must be >= 1, got {queue_size}")
        if chunk_size_bytes < 1:
            raise TeleopdError(f"recorder {path}: chunk_size_bytes must be >= 1, got {chunk_size_bytes}")
        self._path = Path(path)
        self._chunk_size_bytes = chunk_size_bytes
        self._use_process = use_process
        # A deque, not a queue.Queue: append/popleft are atomic under the GIL, so the hot loop takes no
        # lock and never wakes the drain thread per message (it drains in batches, see _run).
        self._queue: collections.deque[_Item] = collections.deque()
        self._queue_size = queue_size
        self._inline_batch = min(_INLINE_BATCH, queue_size) if use_process else sys.maxsize
        self._flush_at = sys.maxsize  # queue length at which an offer flushes inline (set by start)
        self._inline_flushes = 0
        self._lock = threading.Lock()  # the counters
        self._flush_lock = threading.Lock()  # encoding and sending: one thread at a time, in order
        self._counters = _Counters()
        self._declared: set[str] = set()
        self._sent_by_topic: collections.Counter[str] = collections.Counter()
        self._accepting = False
        self._started = False
        self._closed = False
        self._error: BaseException | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sink: _Sink | None = None

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    def start(self, metadata: Mapping[str, Mapping[str, str]]) -> None:
        """Create the file (and its parent directories), write the MCAP header and one metadata record per
        entry of ``metadata`` (name -> {key: value}, all strings, e.g. ``{"teleopd": {"config_yaml": ...,
        "mode": ..., "scenario": ..., "seed": ..., "version": ...}}``), flush them to disk, and start the
        drain thread (and the writer process, which starts in about 0.1 s on its own; messages sent
        meanwhile wait in its pipe). Not for the hot loop (file I/O, about 10 ms with a process). Raises
        TeleopdError if the file cannot be created or written, if the writer process cannot be launched,
        or if called twice."""
        if self._started:
            raise TeleopdError(f"recorder {self._path}: start() called twice")
        self._started = True
        for name, record in metadata.items():
            for key, value in record.items():
                if not isinstance(value, str):
                    found = type(value).__name__
                    raise TeleopdError(
                        f"recorder {self._path}: metadata {name}.{key} must be a str, got {found}"
                    )
        library = f"teleopd/{__version__}"
        try:
            self._path.parent.mkdir(parents=True, exist_ok=True)
            file = open(self._path, "wb")  # noqa: SIM115 - handed to the sink (or the child) below
        except OSError as exc:
            raise TeleopdError(f"recorder {self._path}: cannot create the recording: {exc}") from exc
        mcap = McapSink(file, self._chunk_size_bytes)
        try:
            mcap.start(library, metadata)  # durable before start() returns, in both modes
        except OSError as exc:
            mcap.abandon()
            raise TeleopdError(f"recorder {self._path}: cannot create the recording: {exc}") from exc
        self._progress(mcap.durable_by_topic, mcap.bytes_written)
        if self._use_process:
            try:
                self._sink = _ProcessSink(file, self._chunk_size_bytes, library, metadata, self._progress)
            except OSError as exc:
                raise TeleopdError(f"recorder {self._path}: cannot start the writer process: {exc}") from exc
            finally:
                file.close()  # the child has its own descriptor
        else:
            self._sink = _ThreadSink(mcap, self._progress)
        self._thread = threading.Thread(target=self._run, name=f"mcap-writer:{self._path.name}", daemon=True)
        self._flush_at = self._inline_batch
        self._accepting = True
        self._thread.start()

    def offer_nowait(self, topic: str, t_s: float, message: Mapping[str, object]) -> bool:
        """Queue ``message`` for ``topic`` at ``t_s`` (daemon clock [s]; the MCAP log time is t_s * 1e9).

        Returns True if queued, False if refused (queue full, not started, closed, or the writer failed);
        a refusal is counted per topic. Never blocks: safe in the hot loop. Usually only queues; with a
        writer process, an offer that finds ``_INLINE_BATCH`` messages queued (the drain thread is not
        keeping up: the loop is busy) encodes and sends them (about 2.5 us a message, non-blocking; see
        the class docstring). The written JSON object is ``{"t": t_s, **message}`` (a ``t`` key in
        ``message`` is ignored). NaN or infinite floats in it are written as ``null`` and counted; a
        non-finite or negative ``t_s`` drops the message (counted). Values may be numbers, bool, str, None,
        numpy arrays/scalars, and lists, tuples or mappings of these; anything else fails the writer
        (re-raised by :meth:`close`; the offer that met it still returns True).
        """
        queue = self._queue
        if self._accepting and len(queue) < self._queue_size:
            queue.append((topic, t_s, message))
            if len(queue) >= self._flush_at:
                self._flush_inline()
            return True
        self._count_drop(topic)
        return False

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop accepting, write what is queued, finish the MCAP (summary and indexes), join the drain
        thread (and the writer process). Idempotent: later calls do nothing. Not for the hot loop (waits up
        to ``timeout_s``).

        Raises TeleopdError naming the file if the writer failed (chained to its exception; a writer
        process's exception is carried back, or a RuntimeError saying how it died) or did not finish within
        ``timeout_s`` (then the file has no summary yet; the reader still reads it; a writer process left
        running finishes it when it gets to it, or when this process exits).
        """
        if self._closed:
            return
        self._closed = True
        self._accepting = False
        thread = self._thread
        if thread is None:
            return
        self._stop.set()  # also wakes the drain thread if it waits
        thread.join(max(0.0, timeout_s))
        if thread.is_alive():
            raise TeleopdError(
                f"recorder {self._path}: the writer did not finish within {timeout_s} s; "
                "the file has no summary (teleopd's reader still reads it)"
            )
        self._drop_queued()
        if self._error is not None:
            raise TeleopdError(f"recorder {self._path}: the writer failed: {self._error!r}") from self._error

    def statistics(self) -> RecorderStatistics:
        """A snapshot of the counters (safe from any thread; takes a short lock)."""
        with self._lock:
            c = self._counters
            return RecorderStatistics(
                path=self._path,
                messages_written=sum(c.written_by_topic.values()),
                messages_written_by_topic=dict(c.written_by_topic),
                messages_dropped=sum(c.dropped_by_topic.values()),
                messages_dropped_by_topic=dict(c.dropped_by_topic),
                nonfinite_values=c.nonfinite_values,
                bytes_written=c.bytes_written,
                error=None if self._error is None else repr(self._error),
            )

    # --- encoding and sending ------------------------------------------------------------------------

    def _flush_inline(self) -> None:
        """From an offer: encode and send what is queued without waiting (see the module docstring)."""
        self._inline_flushes += 1  # tried: the drain thread backs off
        if not self._flush_lock.acquire(blocking=False):  # the drain thread is at it
            self._flush_at = len(self._queue) + self._inline_batch
            return
        try:
            sink = self._sink
            assert sink is not None
            done = self._pump(sink, blocking=False, max_batch=_MAX_INLINE_BATCH)
            # The pipe is full: try again after another batch rather than at every offer.
            self._flush_at = self._inline_batch if done else len(self._queue) + self._inline_batch
        except Exception as exc:
            self._fail(exc)
        finally:
            self._flush_lock.release()

    def _run(self) -> None:
        sink = self._sink
        assert sink is not None
        period = _DRAIN_PERIOD_S
        inline_flushes = self._inline_flushes
        try:
            while self._error is None:
                stopping = self._stop.is_set()  # before draining: close() set it after its last offer
                if stopping or self._inline_flushes == inline_flushes:
                    period = _DRAIN_PERIOD_S
                    with self._flush_lock:
                        self._pump(sink, blocking=True)
                        failure = sink.failure()
                    if failure is not None:
                        raise failure
                    if stopping:
                        break
                else:  # the loop is busy and flushes itself: keep out of its way (and off the GIL)
                    inline_flushes = self._inline_flushes
                    period = min(2.0 * period, _DRAIN_PERIOD_MAX_S)
                self._stop.wait(period)
        except BaseException as exc:
            self._fail(exc)
        with self._flush_lock:
            self._finish(sink)

    def _finish(self, sink: _Sink) -> None:
        with self._lock:
            c = self._counters
            dropped, nonfinite = dict(c.dropped_by_topic), c.nonfinite_values
            error = "" if self._error is None else repr(self._error)
        try:  # also after a failure: keep what was written (after an encoding error the writer is intact)
            sink.finish(dropped, nonfinite, error)
        except BaseException as exc:
            self._fail(exc)
        finally:
            written = sink.written_by_topic()
            with self._lock:
                c = self._counters
                c.written_by_topic = written
                for topic, sent in self._sent_by_topic.items():  # handed to a writer that failed
                    lost = sent - written.get(topic, 0)
                    if lost > 0:
                        c.dropped_by_topic[topic] = c.dropped_by_topic.get(topic, 0) + lost

    def _pump(self, sink: _Sink, blocking: bool, max_batch: int = _MAX_BATCH) -> bool:
        """Encode and send what is queued (under the flush lock): everything, in batches of ``max_batch``
        at most, or (non-blocking) one batch. Returns False if a non-blocking send left data pending (the
        rest stays queued). Raises the first failure."""
        while self._queue:
            if not sink.ready(blocking):
                return False
            self._drain(sink, blocking, max_batch)
            if not blocking:
                break
        return sink.ready(blocking)

    def _drain(self, sink: _Sink, blocking: bool, max_batch: int) -> None:
        """Encode up to ``max_batch`` queued messages and write them; raises the first failure, after writing
        the messages encoded before it.

        Fast path: the whole batch in one orjson call (:func:`_encode_batch`; the writer splits it). When
        that refuses the batch (a value orjson cannot encode, a non-finite float to count), each message
        goes through :func:`_encode_message`, which counts non-finite values and names a bad field.
        """
        queue = self._queue
        items = [queue.popleft() for _ in range(min(len(queue), max_batch))]
        for item in items:
            t_s = item[1]
            if type(t_s) is not float or not 0.0 <= t_s < math.inf:
                items = self._valid_times(items)
                break
        if not items:
            return
        topics = list(map(_topic_of, items))
        declarations = self._declare(topics)
        batch = _encode_batch(items)
        if batch is not None:
            self._sent_by_topic.update(topics)
            with self._lock:
                c = self._counters
                nonfinite_total, dropped = c.nonfinite_values, dict(c.dropped_by_topic)
            sink.write(declarations, batch, nonfinite_total, dropped, blocking)
            return
        encode = _encode_message  # looked up per batch (tests replace it)
        records: list[Record] = []
        nonfinite = 0
        failure: BaseException | None = None
        try:
            for topic, t_s, message in items:
                data, count = encode(t_s, message, topic)
                nonfinite += count
                records.append((topic, round(t_s * 1e9), data))
        except BaseException as exc:
            failure = exc
            for topic, _, _ in items[len(records) + 1 :]:  # after the bad one: dropped, as if still queued
                self._count_drop(topic)
        self._sent_by_topic.update(map(_topic_of, records))
        with self._lock:
            c = self._counters
            c.nonfinite_values += nonfinite
            nonfinite_total, dropped = c.nonfinite_values, dict(c.dropped_by_topic)
        if records:
            sink.write(declarations, records, nonfinite_total, dropped, blocking)
        if failure is not None:
            raise failure

    def _declare(self, topics: list[str]) -> list[Declaration]:
        """The channels of the topics in ``topics`` not seen before, in order of first appearance."""
        if self._declared.issuperset(topics):
            return []
        declarations: list[Declaration] = []
        for topic in dict.fromkeys(topics):
            if topic not in self._declared:
                self._declared.add(topic)
                declarations.append(declaration(topic))
        return declarations

    def _valid_times(self, items: list[_Item]) -> list[_Item]:
        """``items`` without those whose ``t`` is not a finite number >= 0 (counted as dropped), with every
        ``t`` as a float."""
        valid: list[_Item] = []
        for topic, t_s, message in items:
            if isinstance(t_s, float | int) and math.isfinite(t_s) and t_s >= 0.0:
                valid.append((topic, float(t_s), message))
            else:
                self._count_drop(topic)
        return valid

    def _progress(self, written_by_topic: Mapping[str, int], bytes_written: int) -> None:
        with self._lock:
            self._counters.written_by_topic = dict(written_by_topic)
            self._counters.bytes_written = bytes_written

    def _fail(self, exc: BaseException) -> None:
        with self._lock:
            if self._error is None:
                self._error = exc
        self._accepting = False
        self._drop_queued()
        self._stop.set()

    # --- shared --------------------------------------------------------------------------------------

    def _count_drop(self, topic: str) -> None:
        with self._lock:
            dropped = self._counters.dropped_by_topic
            dropped[topic] = dropped.get(topic, 0) + 1

    def _drop_queued(self) -> None:
        while self._queue:
            self._count_drop(self._queue.popleft()[0])
