"""The Dynamixel bus's worker thread: one thread per bus that runs every blocking SDK call, and the
asyncio futures its jobs settle on the event loop (thread-safe hand-back, expiry of a read no one
waits for any more).
"""

from __future__ import annotations

import asyncio
import contextlib
import queue
import threading
from collections.abc import Callable
from typing import Any

from teleopd.service.realtime import apply_to_current_thread


def _settle(fut: asyncio.Future[Any], result: Any, exc: BaseException | None) -> None:
    if fut.done():
        return
    if exc is not None:
        fut.set_exception(exc)
    else:
        fut.set_result(result)


class _ReadExpiredError(Exception):
    """A read() waited ``read_wait_timeout_s`` for its cycle (internal: read() returns a stale reading)."""


def _expire(fut: asyncio.Future[Any]) -> None:
    if not fut.done():
        fut.set_exception(_ReadExpiredError())


def _settle_all(waiters: list[asyncio.Future[Any]], result: Any) -> None:
    for fut in waiters:
        if not fut.done():
            fut.set_result(result)


def _fail_all(waiters: list[asyncio.Future[Any]], exc: BaseException) -> None:
    for fut in waiters:
        if not fut.done():
            fut.set_exception(exc)


class _ReadJob:
    """One read cycle in flight and the read() calls waiting for it (loop futures)."""

    __slots__ = ("started_s", "waiters")

    def __init__(self, first: asyncio.Future[Any], started_s: float) -> None:
        self.waiters = [first]
        self.started_s = started_s


class _Worker:
    """One thread that runs a bus's jobs in order and, when it has nothing queued, its upkeep."""

    def __init__(
        self,
        name: str,
        loop: asyncio.AbstractEventLoop,
        idle: Callable[[], None],
        port_lock: threading.Lock,
    ) -> None:
        self._loop = loop
        self._idle = idle
        self._port_lock = port_lock
        self._jobs: queue.SimpleQueue[
            tuple[Callable[..., Any], tuple[Any, ...], asyncio.Future[Any] | None] | None
        ]
        self._jobs = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name=f"dynamixel-{name}", daemon=True)
        self.failure: BaseException | None = None
        """An unexpected exception of a job nobody awaited (re-raised by the next read)."""

    def start(self) -> None:
        self._thread.start()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def submit(self, fn: Callable[..., Any], *args: Any) -> asyncio.Future[Any]:
        """Queue ``fn(*args)``; its result (or exception) settles the returned loop future."""
        fut: asyncio.Future[Any] = self._loop.create_future()
        self._jobs.put((fn, args, fut))
        return fut

    def post(self, fn: Callable[..., Any], *args: Any) -> None:
        """Queue ``fn(*args)`` without a result (fire and forget)."""
        self._jobs.put((fn, args, None))

    def stop(self) -> None:
        self._jobs.put(None)

    def _run(self) -> None:
        try:  # a loop thread: the daemon's service.realtime settings (a no-op when none were applied)
            apply_to_current_thread()
        except Exception as exc:  # (refused: re-raised by the next read)
            self.failure = exc
        jobs = self._jobs
        loop = self._loop
        while True:
            job = jobs.get()
            if job is None:
                return
            fn, args, fut = job
            result: Any = None
            exc: BaseException | None = None
            try:
                with self._port_lock:
                    result = fn(*args)
            except BaseException as e:  # handed to whoever awaits it (or kept for the next read)
                exc = e
            if fut is not None:
                with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
                    loop.call_soon_threadsafe(_settle, fut, result, exc)
            elif exc is not None and self.failure is None:
                self.failure = exc
            if jobs.empty():
                try:
                    with self._port_lock:
                        self._idle()
                except BaseException as e:
                    if self.failure is None:
                        self.failure = e
