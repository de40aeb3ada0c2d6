"""The local backend: a pool of worker processes on this machine, one run at a time each.

Each worker is a forked process (it starts with the parent's imports: no start-up per run) that reads a
:class:`~teleopd.study.task.RunTask` from its pipe, calls :func:`teleopd.study.task.fly` and sends the row
back. The parent hands out the next task when a row arrives, so a slow run never holds others. Workers
ignore SIGINT (a Ctrl-C in the terminal reaches the whole process group): the parent decides when they
stop. A run past its ``timeout_s`` ends itself (the check in :func:`fly`); a worker still busy
``HARD_TIMEOUT_GRACE_S`` later (stuck where the check is never reached) is killed and replaced, and its
run is a failed row, as is the run of a worker that died.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import signal
import time
from collections import deque
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any

from teleopd.study.task import RunTask, failed_row, fly

HARD_TIMEOUT_GRACE_S = 30.0
"""How long past its timeout a run may keep its worker before the worker is killed [s]."""

POLL_S = 0.2
"""How often the parent looks at the stop request and the timeouts while waiting for rows [s]."""

OnRow = Callable[[dict[str, Any]], None]
ShouldStop = Callable[[], bool]


def _worker_main(conn: Connection) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    from teleopd.record.logs import configure_logging

    configure_logging("warning")
    while True:
        try:
            task = conn.recv()
        except EOFError:
            return
        if task is None:
            return
        conn.send(fly(task))


class _Worker:
    def __init__(self, ctx: Any) -> None:
        parent, child = ctx.Pipe()
        self.conn: Connection = parent
        self.process: BaseProcess = ctx.Process(target=_worker_main, args=(child,), daemon=True)
        self.process.start()
        child.close()
        self.task: RunTask | None = None
        self.started_s = 0.0

    def give(self, task: RunTask) -> None:
        self.task, self.started_s = task, time.perf_counter()
        self.conn.send(task)

    def kill(self) -> None:
        if self.process.is_alive():
            self.process.kill()
        self.process.join(5.0)
        self.conn.close()

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.send(None)
        self.process.join(5.0)
        if self.process.is_alive():
            self.process.kill()
            self.process.join(5.0)
        self.conn.close()


def run_local(tasks: Sequence[RunTask], workers: int, on_row: OnRow, should_stop: ShouldStop) -> bool:
    """Fly ``tasks`` on ``workers`` processes, calling ``on_row`` (in this thread) with each row as it
    arrives. Returns False if stopped by ``should_stop`` (the runs in flight are dropped, their rows not
    written), True when every task has a row."""
    ctx = multiprocessing.get_context("fork")
    queue = deque(tasks)
    pool = [_Worker(ctx) for _ in range(max(1, min(workers, len(tasks))))] if tasks else []
    try:
        while queue or any(w.task is not None for w in pool):
            if should_stop():
                return False
            for w in pool:
                if w.task is None and queue:
                    w.give(queue.popleft())
            watched: dict[Any, _Worker] = {}
            for w in pool:
                if w.task is not None:
                    watched[w.conn] = w
                    watched[w.process.sentinel] = w
            ready = wait(list(watched), timeout=POLL_S)
            replaced: set[int] = set()
            for item in ready:
                w = watched[item]
                task = w.task
                if task is None or id(w) in replaced:
                    continue
                try:
                    row = w.conn.recv() if w.conn.poll() else None
                except (EOFError, OSError):
                    row = None
                if row is not None:
                    w.task = None
                    on_row(row)
                    continue
                if not w.process.is_alive():
                    code = w.process.exitcode
                    on_row(failed_row(task, f"the worker process died (exit code {code})", _age(w)))
                    replaced.add(id(w))
                    _replace(pool, w, ctx)
            for w in list(pool):
                running = w.task
                if running is None or id(w) in replaced:
                    continue
                if running.timeout_s is not None and _age(w) > running.timeout_s + HARD_TIMEOUT_GRACE_S:
                    on_row(failed_row(running, f"timeout: killed after {_age(w):.1f} s wall", _age(w)))
                    _replace(pool, w, ctx)
        return True
    finally:
        for w in pool:
            if w.task is not None:
                w.kill()
            else:
                w.stop()


def _age(w: _Worker) -> float:
    return time.perf_counter() - w.started_s


def _replace(pool: list[_Worker], w: _Worker, ctx: Any) -> None:
    w.kill()
    pool[pool.index(w)] = _Worker(ctx)
