"""``Clock.wait_until``: wait for one's own future until a time at most, on both clocks."""

from __future__ import annotations

import asyncio

import pytest

from teleopd.clock import MonotonicClock, VirtualClock


def test_on_virtual_time_a_future_completed_by_another_participant_ends_the_wait_at_that_time() -> None:
    clock = VirtualClock()
    seen: list[tuple[bool, float]] = []

    async def waiter(fut: asyncio.Future[None]) -> None:
        with clock.participant():
            seen.append((await clock.wait_until(fut, 1.0), clock.now()))
            await clock.sleep_until(2.0)
            seen.append((True, clock.now()))

    async def completer(fut: asyncio.Future[None]) -> None:
        with clock.participant():
            await clock.sleep_until(0.25)
            fut.set_result(None)
            # an awake participant: time must not move past 0.25 while the waiter has been woken
            await clock.sleep_until(0.75)
            seen.append((False, clock.now()))

    async def main() -> None:
        fut = asyncio.get_running_loop().create_future()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(waiter(fut))
            tg.create_task(completer(fut))

    asyncio.run(main())
    assert seen == [(True, 0.25), (False, 0.75), (True, 2.0)]
    assert clock._sleeping == 0 and not clock._waits, "every sleeper uncounted exactly once"


def test_on_virtual_time_a_future_nobody_completes_is_completed_by_the_clock_at_t_s() -> None:
    clock = VirtualClock()
    seen: list[tuple[str, bool, float]] = []

    async def main() -> None:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        async def other() -> None:
            with clock.participant():
                await clock.sleep_until(3.0)
                seen.append(("other", fut.done(), clock.now()))

        async with asyncio.TaskGroup() as tg:
            tg.create_task(other())
            with clock.participant():
                seen.append(("waiter", await clock.wait_until(fut, 0.5), clock.now()))
                await clock.sleep_until(4.0)
                seen.append(("waiter", False, clock.now()))

    asyncio.run(main())
    assert seen == [("waiter", False, 0.5), ("other", True, 3.0), ("waiter", False, 4.0)]
    assert clock._sleeping == 0 and not clock._waits


def test_on_virtual_time_a_wait_completed_just_before_a_pending_time_check_is_not_jumped_past() -> None:
    # given a waiter, and a participant that completes its future at 1.0 while a time check is already
    # queued (another participant went to sleep with a runnable task about to register)
    clock = VirtualClock()
    log: list[tuple[str, float]] = []

    async def main() -> None:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        async def waiter() -> None:
            with clock.participant():
                await clock.sleep_until(0.5)
                assert await clock.wait_until(fut, 2.0)
                log.append(("waiter woken", clock.now()))

        async def completer() -> None:
            with clock.participant():
                fut.set_result(None)
                log.append(("completed", clock.now()))
                await clock.sleep_until(5.0, priority=1)

        async def starter(tg: asyncio.TaskGroup) -> None:
            with clock.participant():
                await clock.sleep_until(1.0)
                tg.create_task(completer())
                await clock.sleep_until(5.0)

        async with asyncio.TaskGroup() as tg:
            tg.create_task(waiter())
            tg.create_task(starter(tg))

    asyncio.run(main())
    # then the waiter resumes at the completion's time, not at its timeout (2.0) or later
    assert log == [("completed", 1.0), ("waiter woken", 1.0)]


def test_on_virtual_time_a_cancelled_wait_is_uncounted_so_time_moves_for_the_others() -> None:
    clock = VirtualClock()
    times: list[float] = []

    async def main() -> None:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        async def waiter() -> None:
            with clock.participant():
                await clock.wait_until(fut, 10.0)
                await clock.sleep_until(20.0)

        task = asyncio.create_task(waiter())
        with clock.participant():
            await clock.sleep_until(1.0)
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            assert clock._sleeping == 0 and not clock._waits
            await clock.sleep_until(2.0)
            times.append(clock.now())

    asyncio.run(main())
    assert times == [2.0]


def test_on_the_real_clock_the_wait_ends_when_the_future_completes_or_at_t_s() -> None:
    clock = MonotonicClock()

    async def main() -> tuple[bool, float, bool, bool, float, bool]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        t0 = clock.now()
        loop.call_later(0.02, fut.set_result, None)
        done = await clock.wait_until(fut, t0 + 5.0)
        woke_after_s = clock.now() - t0
        other: asyncio.Future[None] = loop.create_future()
        t1 = clock.now()
        completed_by_someone = await clock.wait_until(other, t1 + 0.05)
        waited_s = clock.now() - t1
        already = await clock.wait_until(fut, t1)  # done before: True at once
        return done, woke_after_s, completed_by_someone, other.done(), waited_s, already

    done, woke_after_s, by_someone, other_done, waited_s, already = asyncio.run(main())
    assert done and woke_after_s < 2.0  # the future's 20 ms, not the 5 s (bound loose: shared machine)
    assert not by_someone and other_done and waited_s >= 0.05 - 1e-3  # the clock completed it at t_s
    assert already
