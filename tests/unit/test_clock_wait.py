"""``Clock.wait_until``: wait for a future or a time, whichever comes first, on both clocks."""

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
            # and time goes on afterwards (the waiter was uncounted as a sleeper exactly once)
            await clock.sleep_until(2.0)
            seen.append((True, clock.now()))

    async def completer(fut: asyncio.Future[None]) -> None:
        with clock.participant():
            await clock.sleep_until(0.25)
            fut.set_result(None)

    async def main() -> None:
        fut = asyncio.get_running_loop().create_future()
        async with asyncio.TaskGroup() as tg:
            tg.create_task(waiter(fut))
            tg.create_task(completer(fut))

    asyncio.run(main())
    assert seen == [(True, 0.25), (True, 2.0)]


def test_on_virtual_time_a_future_nobody_completes_times_out_at_t_s() -> None:
    clock = VirtualClock()
    seen: list[tuple[bool, float]] = []

    async def main() -> None:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        async def other() -> None:
            with clock.participant():
                await clock.sleep_until(3.0)
                fut.set_result(None)  # after the timeout: changes nothing for the waiter
                seen.append((fut.done(), clock.now()))

        async with asyncio.TaskGroup() as tg:
            tg.create_task(other())
            with clock.participant():
                seen.append((await clock.wait_until(fut, 0.5), clock.now()))
                await clock.sleep_until(4.0)
                seen.append((False, clock.now()))

    asyncio.run(main())
    assert seen == [(False, 0.5), (True, 3.0), (False, 4.0)]


def test_on_virtual_time_a_cancelled_wait_leaves_the_clock_able_to_advance() -> None:
    clock = VirtualClock()
    times: list[float] = []

    async def main() -> None:
        fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()

        async def waiter() -> None:
            with clock.participant():
                await clock.wait_until(fut, 10.0)

        task = asyncio.create_task(waiter())

        async def canceller() -> None:
            with clock.participant():
                await clock.sleep_until(1.0)
                task.cancel()
                await clock.sleep_until(2.0)
                times.append(clock.now())

        await asyncio.gather(canceller(), return_exceptions=False)
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(main())
    assert times == [2.0]


def test_on_the_real_clock_the_wait_ends_when_the_future_completes_or_at_t_s() -> None:
    clock = MonotonicClock()

    async def main() -> tuple[bool, float, bool, float, bool]:
        loop = asyncio.get_running_loop()
        fut: asyncio.Future[None] = loop.create_future()
        t0 = clock.now()
        loop.call_later(0.02, fut.set_result, None)
        done = await clock.wait_until(fut, t0 + 5.0)
        woke_after_s = clock.now() - t0
        other: asyncio.Future[None] = loop.create_future()
        t1 = clock.now()
        timed_out = not await clock.wait_until(other, t1 + 0.05)
        waited_s = clock.now() - t1
        already = await clock.wait_until(fut, t1)  # done before: True at once
        return done, woke_after_s, timed_out, waited_s, already

    done, woke_after_s, timed_out, waited_s, already = asyncio.run(main())
    assert done and woke_after_s < 2.0  # the future's 20 ms, not the 5 s (bound loose: shared machine)
    assert timed_out and waited_s >= 0.05 - 1e-3
    assert already
