"""A recorder that keeps the run in memory instead of a file: the sweep's runs without a recording.

:class:`MemoryRecorder` implements the Recorder port like :class:`teleopd.record.writer.McapRecorder` and,
at :meth:`MemoryRecorder.close`, gives the :class:`teleopd.record.reader.Run` that reading the MCAP file
back would have given (the same ``messages``: every message is encoded to JSON the same way, orjson with
non-finite floats as ``null`` and ``t`` first, then decoded, and each topic is ordered by its log time
``round(t_s * 1e9)``; the same ``"teleopd"`` metadata). So :func:`teleopd.report.compute_report` gives the
same figures from it as from the file (tests/unit/test_sweep_memory.py holds this), without the writer
process, the compression, the file and the reading back.

What it does not keep: the recorder's own ``teleopd.recorder`` metadata record (counters) and the channels'
schemas (nothing the report reads). Memory: about 300 bytes of JSON a message (a 23 s plug-pull run, ~46 k
messages: ~15 MB). Not for long real flights.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import orjson

from teleopd.errors import TeleopdError
from teleopd.record.reader import Run
from teleopd.record.writer import RecorderStatistics, _encode_message

MEMORY_PATH = Path("<memory>")
"""The ``path`` of a run kept in memory (it names no file)."""

_BATCH = 4096
"""Messages encoded at once (one orjson call): the offered objects are released batch by batch."""

_Item = tuple[str, float, Mapping[str, object]]


class MemoryRecorder:
    """Keeps every offered message (implements the Recorder port); :meth:`run` gives them as a Run.

    Lifecycle: :meth:`start` -> :meth:`offer_nowait` -> :meth:`close` (idempotent) -> :meth:`run`. Messages
    are accepted between ``start`` and ``close``; a message whose ``t_s`` is not a finite number >= 0 is
    dropped and counted (as the MCAP recorder does). ``offer_nowait`` appends a reference and, every
    ``_BATCH`` messages, encodes the batch (about 2.5 us a message): the caller must not mutate what it
    offered (the MCAP recorder's contract too). Safe in the hot loop; one thread offers.
    """

    def __init__(self) -> None:
        self._metadata: dict[str, dict[str, str]] = {}
        self._pending: list[_Item] = []
        self._encoded: list[bytes | list[tuple[str, bytes]]] = []
        self._error: BaseException | None = None
        self._dropped: dict[str, int] = {}
        self._offered = 0
        self._accepting = False
        self._started = False
        self._closed = False
        self._lock = threading.Lock()
        self._run: Run | None = None

    @property
    def path(self) -> Path:
        """:data:`MEMORY_PATH` (no file)."""
        return MEMORY_PATH

    def start(self, metadata: Mapping[str, Mapping[str, str]]) -> None:
        """Keep ``metadata`` (name -> {key: value}, all strings) and start accepting messages. Raises
        TeleopdError if called twice or if a metadata value is not a string."""
        if self._started:
            raise TeleopdError("memory recorder: start() called twice")
        for name, record in metadata.items():
            for key, value in record.items():
                if not isinstance(value, str):
                    raise TeleopdError(
                        f"memory recorder: metadata {name}.{key} must be a str, got {type(value).__name__}"
                    )
        self._started = True
        self._metadata = {name: dict(record) for name, record in metadata.items()}
        self._accepting = True

    def offer_nowait(self, topic: str, t_s: float, message: Mapping[str, object]) -> bool:
        """Keep ``message`` for ``topic`` at ``t_s`` [s]; False (counted) if not started, closed, or ``t_s``
        is not a finite number >= 0."""
        if not self._accepting or not (isinstance(t_s, float | int) and math.isfinite(t_s) and t_s >= 0.0):
            with self._lock:
                self._dropped[topic] = self._dropped.get(topic, 0) + 1
            return False
        self._pending.append((topic, float(t_s), message))
        self._offered += 1
        if len(self._pending) >= _BATCH:
            self._encode_pending()
        return True

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop accepting and build the run (idempotent). Raises TeleopdError naming the field's topic if a
        message held a value JSON cannot encode."""
        if self._closed:
            return
        self._closed = True
        self._accepting = False
        self._encode_pending()
        if self._error is not None:
            raise TeleopdError(f"memory recorder: cannot encode a message: {self._error!r}") from self._error
        raw: dict[str, list[tuple[int, dict[str, Any]]]] = {}
        for batch in self._encoded:
            if isinstance(batch, bytes):
                for topic, t_s, message in orjson.loads(batch):
                    body = {"t": t_s, **message}
                    body["t"] = t_s
                    raw.setdefault(topic, []).append((round(t_s * 1e9), body))
            else:
                for topic, data in batch:
                    body = orjson.loads(data)
                    raw.setdefault(topic, []).append((round(body["t"] * 1e9), body))
        self._encoded = []
        messages = {
            topic: [m for _, m in sorted(items, key=lambda item: item[0])] for topic, items in raw.items()
        }
        self._run = Run(path=MEMORY_PATH, metadata=self._metadata, messages=messages, truncated=False)

    def run(self) -> Run:
        """The recorded run (after :meth:`close`); raises TeleopdError before it."""
        if self._run is None:
            raise TeleopdError("memory recorder: run() before close()")
        return self._run

    def statistics(self) -> RecorderStatistics:
        """Counters like the MCAP recorder's: every accepted message counts as written (no file: 0 bytes)."""
        with self._lock:
            dropped = dict(self._dropped)
        written: dict[str, int] = {}
        if self._run is not None:
            written = {topic: len(items) for topic, items in self._run.messages.items()}
        return RecorderStatistics(
            path=MEMORY_PATH,
            messages_written=sum(written.values()) if self._run is not None else self._offered,
            messages_written_by_topic=written,
            messages_dropped=sum(dropped.values()),
            messages_dropped_by_topic=dropped,
            nonfinite_values=0,
            bytes_written=0,
        )

    def _encode_pending(self) -> None:
        if not self._pending:
            return
        items, self._pending = self._pending, []
        try:
            self._encoded.append(orjson.dumps(items, option=orjson.OPT_SERIALIZE_NUMPY))
            return
        except (orjson.JSONEncodeError, TypeError):
            pass
        # What orjson refuses (a non-contiguous array, ...): one message at a time, as the MCAP recorder
        # does (its exact encoder names a bad field; the error ends the recording, raised by close()).
        records: list[tuple[str, bytes]] = []
        try:
            for topic, t_s, message in items:
                records.append((topic, _encode_message(t_s, message, topic)[0]))
        except Exception as exc:
            self._error = exc
            self._accepting = False
        self._encoded.append(records)
