"""service.realtime (issue 15): the loops' threads get the configured policy, priority and CPUs (read back
from the kernel), refusals are errors naming the key and the fix, gc: freeze holds off full collections.

Settings are applied on threads of the test's own (never the test runner's main thread)."""

from __future__ import annotations

import asyncio
import errno
import gc
import os
import threading
from collections.abc import Callable, Iterator
from typing import Any

import pytest

from teleopd.config import load_raw
from teleopd.errors import ConfigError
from teleopd.service import realtime
from teleopd.wiring import RealtimeParams


def params(**kw: Any) -> RealtimeParams:
    base: dict[str, Any] = {
        "policy": "none",
        "priority": 50,
        "cpus": (),
        "lock_memory": False,
        "gc": "default",
    }
    return RealtimeParams(**{**base, **kw})


def on_thread(fn: Callable[[], Any]) -> Any:
    """Run ``fn`` on a new thread; its result or its exception."""
    box: dict[str, Any] = {}

    def body() -> None:
        try:
            box["result"] = fn()
        except BaseException as exc:
            box["error"] = exc

    t = threading.Thread(target=body, name="test-loop")
    t.start()
    t.join(10.0)
    if "error" in box:
        raise box["error"]
    return box["result"]


def fifo_permitted() -> bool:
    def probe() -> bool:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        except PermissionError:
            return False
        return True

    return bool(on_thread(probe))


needs_fifo = pytest.mark.skipif(not fifo_permitted(), reason="SCHED_FIFO not permitted here")


@pytest.fixture(autouse=True)
def _clean() -> Iterator[None]:
    realtime.reset()
    yield
    realtime.reset()


@needs_fifo
def test_fifo_priority_and_cpus_are_applied_to_the_calling_thread_and_read_back() -> None:
    cpu = min(os.sched_getaffinity(0))

    def body() -> tuple[int, int, set[int], dict[str, Any]]:
        realtime.apply(params(policy="fifo", priority=42, cpus=(cpu,)))
        return (
            os.sched_getscheduler(0),
            os.sched_getparam(0).sched_priority,
            os.sched_getaffinity(0),
            realtime.status(),
        )

    policy, priority, cpus, status = on_thread(body)
    assert (policy, priority, cpus) == (os.SCHED_FIFO, 42, {cpu})
    assert (status["policy"], status["priority"], status["cpus"]) == ("fifo", 42, [cpu])
    # and this (the runner's) thread is untouched
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


@needs_fifo
def test_a_bus_worker_started_later_from_a_normal_thread_gets_the_loop_threads_settings() -> None:
    from drivers.dynamixel.worker import _Worker

    # given the settings applied on the loop's thread
    on_thread(lambda: realtime.apply(params(policy="rr", priority=7)))

    # when a Dynamixel worker is started from this (normal) thread, as a factory or a late open might
    async def main() -> tuple[int, int]:
        worker = _Worker("t", asyncio.get_running_loop(), lambda: None, threading.Lock())
        worker.start()
        try:
            return await worker.submit(
                lambda: (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            )  # type: ignore[no-any-return]
        finally:
            worker.stop()

    got = asyncio.run(main())

    # then the worker's thread runs with them (not inherited: this thread is SCHED_OTHER)
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert got == (os.SCHED_RR, 7)


def test_nothing_applied_leaves_a_new_thread_as_it_was() -> None:
    realtime.apply_to_current_thread()  # no-op before apply()
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    assert realtime.status()["threads"] == {}


def test_a_refused_policy_names_the_key_and_the_unit_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_: Any) -> None:
        raise PermissionError(errno.EPERM, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with pytest.raises(realtime.RealtimeError) as info:
        on_thread(lambda: realtime.apply(params(policy="fifo", priority=60)))
    text = str(info.value)
    assert "service.realtime.policy: fifo" in text and "not permitted" in text
    assert "LimitRTPRIO=60" in text and "CAP_SYS_NICE" in text and "rtprio" in text
    assert isinstance(info.value, ConfigError)  # the CLI's exit 1
    # and nothing was recorded as applied
    assert realtime.status()["threads"] == {}


def test_a_refused_memory_lock_names_the_key_and_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(flags: int) -> None:
        assert flags == realtime.MCL_CURRENT | realtime.MCL_FUTURE
        raise OSError(errno.ENOMEM, "Cannot allocate memory")

    monkeypatch.setattr(realtime, "mlockall", refuse)
    with pytest.raises(
        realtime.RealtimeError, match=r"service.realtime.lock_memory: .*LimitMEMLOCK=infinity"
    ):
        on_thread(lambda: realtime.apply(params(lock_memory=True)))


def test_memory_is_locked_with_both_flags_when_asked(monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []
    monkeypatch.setattr(realtime, "mlockall", calls.append)
    on_thread(lambda: realtime.apply(params(lock_memory=True)))
    assert calls == [realtime.MCL_CURRENT | realtime.MCL_FUTURE]
    assert realtime.status()["memory_locked"] is True


def test_cpus_the_machine_lacks_are_an_error_naming_the_key() -> None:
    with pytest.raises(realtime.RealtimeError, match=r"service.realtime.cpus: \[4095\] refused"):
        on_thread(lambda: realtime.apply(params(cpus=(4095,))))


def test_gc_freeze_moves_the_live_objects_out_and_no_full_collection_runs_afterwards() -> None:
    before = gc.get_threshold()
    full: list[int] = []

    def watch(phase: str, info: dict[str, Any]) -> None:
        if phase == "start" and info["generation"] == 2:
            full.append(1)

    try:
        realtime.freeze_gc(params(gc="freeze"))
        assert gc.get_freeze_count() > 1000
        assert gc.get_threshold()[2] == realtime.GC_FREEZE_THRESHOLD2
        assert realtime.status()["gc_frozen"] is True
        gc.callbacks.append(watch)
        # when a loop's worth of cyclic garbage is made (many generation-1 collections' worth)
        for _ in range(200_000):
            a: list[Any] = []
            a.append(a)
        # then the young generations collected it, and no full collection started
        assert full == []
    finally:
        if watch in gc.callbacks:
            gc.callbacks.remove(watch)
        gc.unfreeze()
        gc.set_threshold(*before)


def test_gc_default_changes_nothing() -> None:
    before = (gc.get_threshold(), gc.get_freeze_count())
    realtime.freeze_gc(params(gc="default"))
    assert (gc.get_threshold(), gc.get_freeze_count()) == before


# --- config ----------------------------------------------------------------------------------------


def problems_of(overrides: list[str]) -> list[str]:
    try:
        load_raw([], overrides)
    except ConfigError as exc:
        return exc.problems
    return []


def test_the_defaults_apply_nothing() -> None:
    rt = load_raw().values["service"]["realtime"]
    assert dict(rt) == {"policy": "none", "priority": 50, "cpus": (), "lock_memory": False, "gc": "default"}


@pytest.mark.parametrize("policy", ["fifo", "rr"])
def test_a_realtime_policy_with_a_spinning_loop_is_a_config_error(policy: str) -> None:
    problems = problems_of([f"service.realtime.policy={policy}", "rates.loop_wait=spin"])
    assert any(
        "service.realtime.policy" in p and "rates.loop_wait" in p and "starves" in p for p in problems
    ), problems
    assert problems_of([f"service.realtime.policy={policy}"]) == []


@pytest.mark.parametrize(
    ("option", "expected"),
    [
        ("service.realtime.priority=0", "an integer in [1, 99]"),
        ("service.realtime.priority=100", "an integer in [1, 99]"),
        ("service.realtime.policy=deadline", "one of 'none', 'fifo', 'rr'"),
        ("service.realtime.cpus=[-1]", "each in [0, 4095]"),
        ("service.realtime.cpus=[1, 1]", "distinct"),
        ("service.realtime.cpus=3", "a list of CPU numbers"),
        ("service.realtime.lock_memory=1", "true or false"),
        ("service.realtime.gc=off", "one of 'default', 'freeze'"),
    ],
)
def test_bad_realtime_values_are_refused_naming_the_key(option: str, expected: str) -> None:
    key = option.split("=")[0]
    problems = problems_of([option])
    assert any(f" {key}:" in p and expected in p for p in problems), problems
