"""The Dynamixel bus's hot cycle: one read of Present Current, Velocity and Position for every answering
servo and one goal write per tick, on the worker or as a direct exchange on the event loop.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import math
import os
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from drivers.dynamixel import wire
from drivers.dynamixel.sdk import HOT_BLOCK, ServoStatus
from drivers.dynamixel.tables import (
    STATUS_ALERT_BIT,
)
from drivers.dynamixel.worker import _fail_all, _ReadJob, _settle_all
from teleopd.messages import HealthState, ServoReading

if TYPE_CHECKING:
    from drivers.dynamixel.bus import DynamixelBus, _Servo


DIRECT_READ_CHUNK_BYTES = 4096
"""Bytes asked of the port per readable event in a direct cycle (a 5-servo reply is ~80 bytes)."""


def _drain(fd: int) -> None:
    """Discard what the port holds before a direct cycle (a late reply to an earlier one)."""
    with contextlib.suppress(OSError):
        while os.read(fd, DIRECT_READ_CHUNK_BYTES):
            pass


def status_port_failed(statuses: Sequence[ServoStatus]) -> bool:
    """True when a group read failed at the port (not at a servo)."""
    return any(s.failure == "port" for s in statuses)


class _Exchange:
    """One direct read exchange on the event loop (see :meth:`DynamixelBus._start_exchange`).

    Lives from the request's write to its settling (reply complete, reply timeout, port error or
    :meth:`abandon`); the bus's port lock is held for all of it and released when it settles."""

    __slots__ = ("answers", "bus", "corrupt", "fast", "fd", "handle", "loop", "reader", "result", "t0")

    def __init__(self, bus: DynamixelBus, loop: asyncio.AbstractEventLoop, fd: int, fast: bool) -> None:
        self.bus = bus
        self.loop = loop
        self.fd = fd
        self.fast = fast
        self.reader = bus._direct_reader[fast]
        self.reader.clear()
        self.answers: dict[int, wire.Status] = {}
        self.corrupt: set[int] = set()
        self.t0 = 0.0
        self.handle: asyncio.TimerHandle | None = None
        self.result: asyncio.Future[ServoReading] = loop.create_future()

    def on_readable(self) -> None:
        try:
            chunk = os.read(self.fd, DIRECT_READ_CHUNK_BYTES)
        except BlockingIOError:
            return
        except OSError as exc:
            self.bus._direct_port_error("direct read", exc)
            self.finish(port_ok=False)
            return
        if not chunk:
            # Readable with nothing to read: end of file, the port hung up (an adapter unplugged, a pty's
            # master closed). It stays readable: without this the loop would spin until the reply timeout.
            self.bus._direct_port_error("direct read", OSError(errno.EIO, "end of file: the port hung up"))
            self.finish(port_ok=False)
            return
        known = self.bus._index_by_id
        length = self.bus._hot_length
        for st in self.reader.feed(chunk):
            if st.data is None:
                self.corrupt.add(st.servo_id)
            elif st.servo_id in known and st.servo_id not in self.answers and len(st.data) == length:
                # (a whole reply of another length is a late answer to an earlier exchange - a probe,
                # the Bus Watchdog check - not this read's: it is passed over and the read keeps waiting)
                self.answers[st.servo_id] = st
        if len(self.answers) >= len(known) or (self.fast and self.corrupt):
            self.finish(port_ok=True)

    def on_timeout(self) -> None:
        self.handle = None
        self.finish(port_ok=True)

    def finish(self, port_ok: bool) -> None:
        if self.result.done():
            return
        self._stop_io()
        bus = self.bus
        try:
            reading = bus._finish_exchange(self, port_ok)
        except BaseException as exc:
            bus._port_lock.release()
            self.result.set_exception(exc)
            return
        bus._port_lock.release()
        if bus._inflight is self:
            bus._inflight = None
        self.result.set_result(reading)

    def abandon(self) -> None:
        """Settle at once with the last reading (the bus is closing); releases the port lock."""
        if self.result.done():
            return
        self._stop_io()
        self.bus._port_lock.release()
        if self.bus._inflight is self:
            self.bus._inflight = None
        self.result.set_result(self.bus._latest)

    def _stop_io(self) -> None:
        if self.handle is not None:
            self.handle.cancel()
            self.handle = None
        with contextlib.suppress(ValueError, OSError):
            self.loop.remove_reader(self.fd)


class BusHotCycle:
    """The hot cycle of :class:`~drivers.dynamixel.bus.DynamixelBus`: the worker's read cycle, the loop's
    direct exchange (goal SYNC WRITE with the next (FAST) SYNC READ in one write, the reply collected
    with ``loop.add_reader``), taking a reply into the bus state, and the goal packet (module docstring
    of :mod:`drivers.dynamixel.bus`, *Threading* and *Hot loop*).

    A part of ``DynamixelBus`` (its base class): it uses the bus's state set up in
    ``DynamixelBus.__init__``; not usable alone.
    """

    # ---------------------------------------------------------------------------------------------
    # Worker: hot loop
    # ---------------------------------------------------------------------------------------------
    def _read_cycle(self) -> ServoReading:
        """One read cycle on the worker, through the SDK (the path of a bus with stale servos)."""
        self._drain_before_exchange = True  # the next direct exchange starts from a clean port
        link = self._link
        clock = self._clock
        t0 = clock.now()
        t1 = t0
        active: list[_Servo] = []
        statuses: list[ServoStatus] | None = None
        fast = False
        if link is not None and not self._port_failed:
            if self._watchdog_check:
                self._check_watchdog(link)
                t0 = t1 = clock.now()
            active = [s for s in self._servos if s.fault is None]
            if active:
                ids = [s.sid for s in active]
                fast = self._use_fast and self._fast_ok_last
                if fast:
                    statuses = link.fast_sync_read(ids, self._hot_address, self._hot_length)
                else:
                    statuses = link.sync_read(ids, self._hot_address, self._hot_length)
                t1 = clock.now()
        return self._absorb(active, statuses, fast, t0, t1)

    def _absorb(
        self, active: list[_Servo], statuses: list[ServoStatus] | None, fast: bool, t0: float, t1: float
    ) -> ServoReading:
        """Take one read exchange's outcome (``statuses`` per ``active`` servo, None: a FAST SYNC READ
        that failed as a whole; ``t0``/``t1``: the exchange's start and end) into the bus state, the
        health and ``_latest``; the same for worker and direct cycles. Called by the port lock's holder."""
        servos = self._servos
        stats = self._stats
        stats.cycles += 1
        complete = False
        stamp = t0
        self._last_cycle_silent = False
        if active:
            if fast:
                stats.fast_sync_reads += 1
                if statuses is None:
                    # Cannot blame one servo: the next cycle uses SYNC READ, which can.
                    self._fast_ok_last = False
                    stats.fast_read_fallbacks += 1
            else:
                stats.sync_reads += 1
            stamp = 0.5 * (t0 + t1)
            silent = (
                statuses is not None and len(active) > 1 and all(st.failure == "timeout" for st in statuses)
            )
            if silent:
                self._last_cycle_silent = True
                # Not one byte from any servo: the whole reply is missing (late, or the bus is down), which
                # blames no servo in particular. Taking every servo out of the group would make each wait
                # its turn for a lone probe - five probes outlast fault_after_s. The next cycle retries
                # the group; a bus that stays silent goes to fault by the readings' age.
                stats.silent_cycles += 1
                statuses = None
            if statuses is not None:
                if any(st.data is not None for st in statuses):
                    self._last_tx_s = t0  # it reached the servos (the Bus Watchdog's reference)
                all_answered = True
                unpack = HOT_BLOCK.unpack
                for s, status in zip(active, statuses, strict=True):
                    data = status.data
                    if (
                        status.failure is None
                        and data is not None
                        and len(data) == HOT_BLOCK.size
                        and not status.error & STATUS_ALERT_BIT
                    ):
                        current, velocity, position = unpack(data)
                        s.store(current, velocity, position, stamp)
                    else:
                        all_answered = False
                        self._servo_failed(s, status.failure or "hardware error", t1)
                complete = all_answered and len(active) == len(servos)
                if status_port_failed(statuses):
                    self._on_port_error(t1)
                elif all_answered and not fast and self._use_fast:
                    self._fast_ok_last = True  # the culprit is out of the group: fast again
        if not complete:
            stats.incomplete_cycles += 1
        self._last_cycle_complete = complete
        now = self._clock.now()
        self._update_state(now)
        if complete:
            reading = self._reading(True, stamp)
        else:
            reading = self._reading(False, min(s.last_ok_s for s in servos))
        self._latest = reading
        return reading

    # ---------------------------------------------------------------------------------------------
    # Direct cycles (loop side, port lock held)
    # ---------------------------------------------------------------------------------------------
    def _direct_ok(self) -> bool:
        """A cycle may run on the loop: ``hot_cycle: loop``, open, the port up, every servo answering,
        no safe state, no Bus Watchdog check pending (so absorbing its outcome never needs a blocking SDK
        call)."""
        if not self._direct or self._closed or self._port_failed or self._safe_state or self._watchdog_check:
            return False
        link = self._link
        if link is None or link.fd is None:
            return False
        return all(s.fault is None for s in self._servos)

    def _start_exchange(self, loop: asyncio.AbstractEventLoop, prefix: bytes) -> _Exchange:
        """Send ``prefix`` (the goal SYNC WRITE, or nothing) and the prepared (FAST) SYNC READ in one write
        and collect the reply on the loop (``loop.add_reader``) until it is complete or its reply timeout
        passes; the exchange then takes its outcome into the bus state (:meth:`_absorb`), releases the
        port lock (which the caller holds) and settles ``result``.

        Loop cost: one ``os.write``, one ``os.read`` per chunk that arrives and the parse (tens of us for 5
        servos); no thread hand-off. A port error marks the port failed (the worker reopens it)."""
        link = self._link
        assert link is not None
        fd = link.fd
        assert fd is not None
        fast = self._use_fast and self._fast_ok_last
        ex = _Exchange(self, loop, fd, fast)
        if self._drain_before_exchange:
            # The last exchange (or a worker cycle) ended without its whole reply: a late one may follow.
            self._drain_before_exchange = False
            _drain(fd)
        self._stats.direct_cycles += 1
        self._inflight = ex
        ex.t0 = self._clock.now()
        try:
            os.write(fd, prefix + self._direct_read_packet[fast])
        except OSError as exc:
            self._direct_port_error("direct write", exc)
            ex.finish(port_ok=False)
            return ex
        if prefix:
            self._stats.goals_written += 1
        try:
            loop.add_reader(fd, ex.on_readable)
        except (OSError, ValueError) as exc:  # the descriptor is no longer one the loop can watch
            self._direct_port_error("direct read", exc)
            ex.finish(port_ok=False)
            return ex
        ex.handle = loop.call_later(link.reply_timeout_s(self._direct_reply_bytes[fast]), ex.on_timeout)
        return ex

    def _finish_exchange(self, ex: _Exchange, port_ok: bool) -> ServoReading:
        """The outcome of a direct exchange into the bus state (the port lock is still held)."""
        servos = self._servos
        t1 = self._clock.now()
        statuses: list[ServoStatus] | None
        answers, corrupt = ex.answers, ex.corrupt
        if not port_ok or corrupt or len(answers) < len(servos):
            self._drain_before_exchange = True
        if not port_ok:
            statuses = [ServoStatus(s.sid, None, 0, "port") for s in servos]
        elif ex.fast and (corrupt or len(answers) < len(servos)):
            statuses = None
        else:
            statuses = []
            for s in servos:
                a = answers.get(s.sid)
                if a is not None:
                    statuses.append(ServoStatus(s.sid, a.data, a.error, None))
                else:
                    statuses.append(ServoStatus(s.sid, None, 0, "crc" if s.sid in corrupt else "timeout"))
        return self._absorb(list(servos), statuses, ex.fast, ex.t0, t1)

    def _run_read_job(self, job: _ReadJob) -> None:
        try:
            reading = self._read_cycle()
        except BaseException as exc:
            self._read_job = None
            self._post(_fail_all, job.waiters, exc)
            raise
        self._read_job = None  # before the waiters wake, so the next read starts a new cycle
        self._post(_settle_all, job.waiters, reading)

    def _post(self, fn: Callable[..., None], *args: Any) -> None:
        loop = self._loop
        if loop is not None:
            with contextlib.suppress(RuntimeError):  # a closed loop: nobody waits any more
                loop.call_soon_threadsafe(fn, *args)

    def _write_cycle(self) -> None:
        """The worker's goal write (a newer goal replaces one not yet sent). After a stall that tripped
        a servo's Bus Watchdog, the goals in the mailbox were computed before it: they are dropped (the
        goal stream restarted from the present position, :meth:`_check_watchdog`)."""
        self._write_posted = False
        link = self._link
        if self._watchdog_check and link is not None and not self._port_failed and self._check_watchdog(link):
            return
        self._send_goals(self._goal_packet())

    def _goal_packet(self) -> bytes | None:
        """The SYNC WRITE of the mailbox's goals after the software clamp to the joint limits, the per-tick
        rate limit and NaN replacement (counted), or None when nothing is to be sent (no goal yet, port
        down, safe state or fault: the goals are held). Called by the port lock's holder."""
        goals = self._goal_slot
        if goals is None or self._link is None or self._port_failed:
            return None
        stats = self._stats
        if self._safe_state or self._state is HealthState.FAULT:
            stats.goals_held += 1
            return None
        values: list[tuple[int, int]] = []
        for s, g in zip(self._servos, goals, strict=True):
            if not math.isfinite(g):
                g = s.goal_rad
                stats.nan_goals += 1
            if g < s.min_rad:
                g = s.min_rad
                stats.clamped_goals += 1
            elif g > s.max_rad:
                g = s.max_rad
                stats.clamped_goals += 1
            last = s.goal_rad
            step = s.rate_step_rad
            if g > last + step:
                g = last + step
                stats.rate_limited_goals += 1
            elif g < last - step:
                g = last - step
                stats.rate_limited_goals += 1
            s.goal_rad = g
            if s.fault is not None:
                continue
            raw = s.units.position_raw(g)
            raw = s.raw_lo if raw < s.raw_lo else s.raw_hi if raw > s.raw_hi else raw
            values.append((s.sid, raw))
        if not values:
            return None
        return wire.sync_write_packet(self._goal_item.address, self._goal_item.size, values)

    def _send_goals(self, packet: bytes | None) -> None:
        link = self._link
        if packet is None or link is None:
            return
        if link.write_raw(packet):
            self._stats.goals_written += 1
        else:
            self._on_port_error(self._clock.now())
