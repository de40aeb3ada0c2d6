"""The Ray backend (``--backend ray``, the optional extra ``pip install .[ray]``): the same runs, on a Ray
cluster when one machine is outgrown.

Each run is one Ray task (one CPU, no retries: a run that fails is a row, not a retry) calling
:func:`teleopd.study.task.fly`, the function the local backend calls; at most ``workers`` are in flight,
the next submitted as a row arrives. ``address``: None starts a local Ray instance (or joins the one
``RAY_ADDRESS`` or ``ray start`` on this machine names, as :func:`ray.init` does), else the cluster's
address (``auto``, ``ray://host:10001``); the SIGTERM handler ray.init replaces is put back (the
sweep's clean stop); a Ray already initialised in this process (a test's) is used as
it is. Every node needs teleopd importable (the same code: the rows are then the same as the local
backend's). A task Ray reports failed (a crashed worker) and a run still in flight
``HARD_TIMEOUT_GRACE_S`` past its timeout (cancelled) are failed rows.
"""

from __future__ import annotations

import signal
import threading
import time
from collections.abc import Sequence
from typing import Any

from teleopd.errors import TeleopdError
from teleopd.study.local import HARD_TIMEOUT_GRACE_S, POLL_S, OnRow, ShouldStop
from teleopd.study.task import RunTask, failed_row, fly


def _fly_in_ray(task: RunTask) -> dict[str, Any]:
    from teleopd.record.logs import configure_logging

    configure_logging("warning")
    return fly(task)


def run_ray(
    tasks: Sequence[RunTask], workers: int, address: str | None, on_row: OnRow, should_stop: ShouldStop
) -> bool:
    """Fly ``tasks`` as Ray tasks (see the module docstring); the contract of
    :func:`teleopd.study.local.run_local`."""
    try:
        import ray
    except ImportError as exc:
        raise TeleopdError(
            "--backend ray needs Ray: pip install '.[ray]' (or use the default --backend local)"
        ) from exc
    started = False
    if not ray.is_initialized():
        sigterm = signal.getsignal(signal.SIGTERM)
        ray.init(address=address, include_dashboard=False, log_to_driver=False)
        if sigterm is not None and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, sigterm)  # ray.init replaces it; the sweep's stop needs it
        started = True
    remote = ray.remote(num_cpus=1, max_retries=0)(_fly_in_ray)
    pending = list(tasks)
    pending.reverse()
    in_flight: dict[Any, tuple[RunTask, float]] = {}
    try:
        while pending or in_flight:
            if should_stop():
                return False
            while pending and len(in_flight) < max(1, workers):
                task = pending.pop()
                in_flight[remote.remote(task)] = (task, time.perf_counter())
            ready, _ = ray.wait(list(in_flight), num_returns=1, timeout=POLL_S)
            for ref in ready:
                task, started_s = in_flight.pop(ref)
                try:
                    row = ray.get(ref)
                except Exception as exc:
                    row = failed_row(
                        task, f"ray: {type(exc).__name__}: {exc}", time.perf_counter() - started_s
                    )
                on_row(row)
            now = time.perf_counter()
            for ref, (task, started_s) in list(in_flight.items()):
                if task.timeout_s is not None and now - started_s > task.timeout_s + HARD_TIMEOUT_GRACE_S:
                    ray.cancel(ref, force=True)
                    del in_flight[ref]
                    on_row(
                        failed_row(
                            task, f"timeout: cancelled after {now - started_s:.1f} s wall", now - started_s
                        )
                    )
        return True
    finally:
        for ref in in_flight:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
