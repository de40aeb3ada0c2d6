"""The real ``ServoBus`` over dynamixel-sdk: one Protocol 2.0 bus, one worker thread (teleopd.ports.ServoBus).

Threading. Every SDK call runs on the bus's own worker thread (:class:`drivers.dynamixel.worker._Worker`); one
``threading.Lock`` per bus says who uses the port: the worker for each job and its upkeep, or the event
loop for a *direct exchange*. A healthy bus (``hot_cycle: loop``: port up, every servo answering, no
safe state) runs its hot cycle on the loop: :meth:`DynamixelBus.write_goals` builds the goal SYNC WRITE
(:mod:`drivers.dynamixel.wire`, byte-identical to the SDK's) and, with ``read_ahead``, sends the next
(FAST) SYNC READ in the same ``os.write``; the reply is collected with ``loop.add_reader`` until it is
complete or its reply timeout passes, then taken into the bus state (:meth:`DynamixelBus._absorb`, the
same as for worker cycles) and handed to the next :meth:`DynamixelBus.read`, which so never waits for a
round trip (without ``read_ahead``, read() starts the exchange and awaits it). A bus with a stale servo,
a failed port or in its safe state cycles on the worker instead: read() submits one read cycle and
awaits it for at most ``read_wait_timeout_s`` (then it returns the last reading marked invalid; a cycle
still running is joined by the next read, never queued twice), and write_goals() puts the goals in a
one-slot mailbox for the worker (a newer goal replaces one not yet sent, never a backlog). The goal
write is a broadcast SYNC WRITE with no status packet either way.

Start-up (:meth:`DynamixelBus.open`, on the worker): open the port; check the USB latency timer
(:mod:`drivers.dynamixel.latency`); ping every configured id (``startup_tries``) and check its model;
clear or refuse hardware errors (``reboot_on_hardware_error``); Operating Mode, Return Delay
Time, Current Limit and (single-turn position mode) the position limits, each read first and written
only when different (EEPROM wear), with torque off only then (a configured servo keeps holding: a restart
does not drop the device); Goal Current = the current limit in current-based position mode;
read the present pose and refuse a joint outside its limits by more than ``limit_tolerance_rad``; goal =
present, then torque on (no servo lurches toward an old goal); detect FAST SYNC READ (``fast_sync_read``).
A missing servo, a model mismatch, a refused register or a pose outside the limits fails start-up with a
:class:`DriverInitError` naming the port, the servo id, what was found and what to check.

Hot loop, per tick: one FAST SYNC READ (0x8A) or SYNC READ (0x82) of Present Current, Velocity and
Position (addresses 126-135) for every servo that is answering, converted to SI with each joint's sign,
offset and torque constant (:mod:`drivers.dynamixel.units`); then one SYNC WRITE of the goal positions,
after the software clamp to the joint limits and the per-tick rate limit (the servos ignore their
position limits in the multi-turn modes), a NaN goal replaced by the last good goal and counted.

Faults. A servo that does not answer (timeout), answers corrupt (CRC) or reports a hardware error (the
Alert bit) is stale: its values are held and its age grows, it leaves the group read (so the others keep
their rate) and it is probed alone with a short timeout every ``retry_period_s``, at most one probe per
cycle. While any servo is stale the bus is ``degraded``. When one has been stale for ``fault_after_s``
the bus is ``fault`` and the safe state applies once (``fault_action``: ``torque_off`` frees the
haptic device, ``hold`` keeps the arm on its last goal; no goals are sent in fault). A servo that answers
again is restored (torque back on at goal = present if it lost it, its rate limit restarted from its
present position); when every servo answers the bus leaves ``fault`` (``resume_after_fault``). A port
error marks every servo stale and the port is reopened every ``retry_period_s``; whatever the serial stack
raised for it (any errno, ``termios.error``, ``SerialException``: :data:`drivers.dynamixel.sdk.SERIAL_ERRORS`)
is named in the health text (operation, errno; the last reopen's failure too) and never escapes, faulted
or not (a hang-up on the loop's direct read, end of file, counts as one). A group read that
no servo answers at all (not one byte: the whole reply late, or the bus down) blames none: the reading
is invalid, the bus ``degraded``, the group is read again next cycle (``silent_cycles``), and a bus
that stays silent reaches ``fault`` by its readings' age (blaming all would probe them one at a time,
five probes taking longer than ``fault_after_s``).

Bus Watchdog (``bus_watchdog_s``; ROBOTIS e-Manual, X series control table, "Bus Watchdog (98)": with
torque on, a servo that receives no instruction packet for value x 20 ms stops, the register reads -1
and goal writes are refused with a data range error until it is written 0; torque stays on). Start-up
clears it on every servo before any goal item is written (a trip left by an earlier run would refuse
them) and arms it once torque is on. A daemon that stops sending (hang, SIGSTOP, a crash with torque on)
so leaves each servo holding where it was ``bus_watchdog_s`` after the last packet. The driver keeps the
send time of the last group read a servo answered (the last packet known to have reached the servos: a
goal write has no reply, a read nobody answered may have been lost on the way, as in a cable or adapter
hiccup); when read() or write_goals() finds it more than half the watchdog period old, the cycle goes to
the worker, which reads Bus Watchdog of every answering servo (one SYNC READ) and, for each that tripped,
writes it 0, reads its present position, writes that as Goal Position and arms it again: the goal stream
restarts from the present position (its rate limit too), and goals the layer above computed before the
stall are dropped. A stale servo's probe reads the register too (it lies in the probed block) and does
the same; torque on (set_torque, recovery from the safe state) clears it first and arms it after.
Servos with firmware older than v38 (no Bus Watchdog, e-Manual) fail start-up when it is to be armed and
are never written it when it is off. Each restart is counted in :attr:`DynamixelBus.goal_restarts` (what
the layer above watches to re-seed its own goal state from the reading) and the statistics
(``watchdog_checks``, ``watchdog_trips``, ``goal_restarts``), and logged (rate-limited).

Stop (:meth:`DynamixelBus.close`): the stop state (``stop_torque``: haptic ``off``, arm ``hold``), then
the port is closed and the worker ends; idempotent.

Readings. ``ServoReading.valid`` is False when any servo of the bus is stale or was not read in this
cycle; the arrays then hold each servo's last good values and ``stamp_s`` is the oldest servo's last good
stamp (so the reading's age is the worst servo's). Per-servo ages: :meth:`DynamixelBus.reading_ages_s`
and the ``health()`` error text. Stamps are the midpoint of the read exchange on the injected clock.

The parts, one file each: this module is the bus itself (its state, the ServoBus port on the loop,
torque and stop); :mod:`drivers.dynamixel.bus_startup` (start-up), :mod:`drivers.dynamixel.bus_cycle`
(the hot cycle, with the direct exchange) and :mod:`drivers.dynamixel.bus_faults` (failures, safe
state, watchdog, upkeep) are its base classes; :mod:`drivers.dynamixel.worker` is the worker thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import structlog

from drivers.dynamixel import wire
from drivers.dynamixel.bus_cycle import BusHotCycle, _Exchange
from drivers.dynamixel.bus_faults import BusFaultHandling
from drivers.dynamixel.bus_startup import BusStartup
from drivers.dynamixel.sdk import HOT_BLOCK, SdkLink
from drivers.dynamixel.settings import DynamixelBusSettings
from drivers.dynamixel.tables import (
    BUS_WATCHDOG,
    GOAL_POSITION,
    PRESENT_CURRENT,
    PRESENT_POSITION,
    PRESENT_VELOCITY,
    TORQUE_ENABLE,
    ModelTable,
    supported_table,
)
from drivers.dynamixel.units import JointUnits
from drivers.dynamixel.worker import _expire, _ReadExpiredError, _ReadJob, _Worker
from teleopd.errors import DriverError, DriverInitError, DriverIOError, DriverTimeoutError
from teleopd.messages import DeviceHealth, HealthState, ServoReading
from teleopd.ports import Clock
from teleopd.types import FloatArray

_log = structlog.get_logger("teleopd.dynamixel")

OPEN_TIMEOUT_S = 30.0
"""How long open() waits for the start-up sequence: pings with retries, a few dozen register round trips
and possibly reboots (about 1 s each) fit well inside it."""

CLOSE_TIMEOUT_S = 1.5
"""How long close() waits for the stop state and the port to close (the daemon allows 2 s per device)."""

FORCED_TORQUE_OFF_TRIES = 3
FORCED_TORQUE_OFF_GAP_S = 0.01
"""A close that times out writes the torque-off SYNC WRITE this many times, this far apart (well inside the
daemon's 2 s per device: CLOSE_TIMEOUT_S plus 20 ms)."""

TORQUE_TIMEOUT_S = 1.0
"""How long set_torque() waits: one write per servo plus a read of its position."""


LOG_INTERVAL_S = 1.0
"""At most one log line per second per kind of repeated event (the rest are counted)."""


_CLOSED = DeviceHealth(HealthState.LOST, "closed")
_NOT_OPEN = DeviceHealth(HealthState.LOST, "not open")


@dataclass(frozen=True)
class JointLimits:
    """Software limits of each joint's goal [rad] and the goal rate limit [rad/s], in joint order."""

    min_rad: tuple[float, ...]
    max_rad: tuple[float, ...]
    rate_max_rad_s: tuple[float, ...]


@dataclass
class DynamixelBusStatistics:
    """Counters since open (a copy: :meth:`DynamixelBus.statistics`)."""

    cycles: int = 0
    direct_cycles: int = 0
    """Read cycles run on the event loop (``hot_cycle: loop``, healthy bus); the rest ran on the worker."""
    fast_sync_reads: int = 0
    sync_reads: int = 0
    fast_read_fallbacks: int = 0
    incomplete_cycles: int = 0
    silent_cycles: int = 0
    """Group reads with no reply from any servo (no servo is blamed; the group is retried)."""
    read_wait_timeouts: int = 0
    goals_written: int = 0
    goals_held: int = 0
    nan_goals: int = 0
    clamped_goals: int = 0
    rate_limited_goals: int = 0
    probes: int = 0
    recoveries: int = 0
    port_errors: int = 0
    faults: int = 0
    watchdog_checks: int = 0
    """Bus Watchdog reads after a gap of more than half its period since the last packet (a stall)."""
    watchdog_trips: int = 0
    """Servos found with a tripped Bus Watchdog (stall checks and probes), each cleared and re-armed."""
    goal_restarts: int = 0
    """Times the goal stream restarted from the present position (see DynamixelBus.goal_restarts)."""
    failures_by_servo: dict[int, int] = field(default_factory=dict)


class _Servo:
    """One servo's state. Changed only by the port lock's holder (worker or a direct exchange on the loop)."""

    __slots__ = (
        "current_limit_raw",
        "effort_nm",
        "fault",
        "fault_since_s",
        "goal_rad",
        "hw_errors",
        "index",
        "label",
        "last_ok_s",
        "max_rad",
        "min_rad",
        "mode",
        "next_probe_s",
        "position_rad",
        "rate_step_rad",
        "raw_hi",
        "raw_lo",
        "rebooted_s",
        "sid",
        "table",
        "units",
        "velocity_rad_s",
    )

    def __init__(
        self, index: int, settings: DynamixelBusSettings, limits: JointLimits, period_s: float
    ) -> None:
        self.index = index
        self.sid = settings.ids[index]
        self.label = settings.joint_label(index)
        self.table: ModelTable = supported_table(settings.models[index])
        self.units = JointUnits.for_model(
            self.table,
            settings.sign[index],
            settings.offset_rad[index],
            settings.torque_constant_nm_a[settings.models[index]],
        )
        self.mode = settings.operating_modes[index]
        self.min_rad = limits.min_rad[index]
        self.max_rad = limits.max_rad[index]
        self.rate_step_rad = limits.rate_max_rad_s[index] * period_s
        self.current_limit_raw = self.units.current_raw(settings.current_limit_a[index])
        self.raw_lo = -(1 << 31)
        self.raw_hi = (1 << 31) - 1
        self.fault: str | None = None
        self.fault_since_s = 0.0
        self.last_ok_s = -math.inf
        self.next_probe_s = 0.0
        self.rebooted_s = -math.inf
        self.hw_errors: list[str] = []
        self.position_rad = 0.0
        self.velocity_rad_s = 0.0
        self.effort_nm = 0.0
        self.goal_rad = 0.0

    def store(self, current: int, velocity: int, position: int, stamp_s: float) -> None:
        u = self.units
        self.effort_nm = u.effort_nm(current)
        self.velocity_rad_s = u.velocity_rad_s(velocity)
        self.position_rad = u.position_rad(position)
        self.last_ok_s = stamp_s


class _LogLimiter:
    """At most one log line per interval per key; counts what it suppressed."""

    def __init__(self, clock: Clock, interval_s: float) -> None:
        self._clock = clock
        self._interval_s = interval_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}

    def allow(self, key: str) -> int | None:
        """None when suppressed; else how many were suppressed since the last allowed one."""
        now = self._clock.now()
        last = self._last.get(key)
        if last is not None and now - last < self._interval_s:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return None
        self._last[key] = now
        return self._suppressed.pop(key, 0)


class DynamixelBus(BusStartup, BusHotCycle, BusFaultHandling):
    """A Dynamixel Protocol 2.0 bus as a :class:`teleopd.ports.ServoBus` (see the module docstring).

    ``settings``: the validated bus settings; ``limits``: software goal limits and rate limits per joint;
    ``period_s``: the task period the per-tick rate limit is applied over (1 / the bus task's rate).
    ``clock`` must be a real clock: reply timeouts are measured on it while the worker waits.
    """

    def __init__(
        self, settings: DynamixelBusSettings, clock: Clock, limits: JointLimits, period_s: float
    ) -> None:
        if clock.is_virtual:
            raise DriverInitError(
                f"{settings.device}: the dynamixel driver needs the real clock (its reply timeouts are "
                "measured while it waits); run it with `teleopd run`, not on virtual time"
            )
        self.name = settings.device
        self._settings = settings
        self._clock = clock
        self._limits = limits
        self._period_s = period_s
        self._servos = [_Servo(i, settings, limits, period_s) for i in range(settings.n_joints)]
        self._ids = [s.sid for s in self._servos]
        self._index_by_id = {s.sid: k for k, s in enumerate(self._servos)}
        table = self._servos[0].table
        cur, vel, pos = (table.item(n) for n in (PRESENT_CURRENT, PRESENT_VELOCITY, PRESENT_POSITION))
        for s in self._servos:
            t = s.table
            if (t.item(PRESENT_CURRENT), t.item(PRESENT_VELOCITY), t.item(PRESENT_POSITION)) != (
                cur,
                vel,
                pos,
            ):
                raise DriverInitError(
                    f"{self.name}: {s.label}: its present items differ from the first servo's"
                )
        if (vel.address, pos.address) != (cur.address + cur.size, vel.address + vel.size) or (
            cur.size + vel.size + pos.size != HOT_BLOCK.size
        ):
            raise DriverInitError(
                f"{self.name}: Present Current/Velocity/Position are not one contiguous block"
            )
        self._hot_address = cur.address
        self._hot_length = HOT_BLOCK.size
        torque = table.item(TORQUE_ENABLE)
        self._probe_address = torque.address
        self._probe_length = pos.address + pos.size - torque.address
        self._goal_item = table.item(GOAL_POSITION)
        self._torque_item = torque
        self._watchdog_item = table.item(BUS_WATCHDOG)
        self._watchdog_units = settings.bus_watchdog_units
        self._stall_check_s = 0.5 * settings.bus_watchdog_s
        """A gap since the last packet longer than this may have tripped a servo's watchdog: check. Half
        the period, so that a packet held back by the USB adapter (up to its latency timer) still counts
        as a gap the servo may have seen as longer than the whole period."""
        self._link: SdkLink | None = None
        self._worker: _Worker | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._opened = False
        self._closed = False
        self._stats = DynamixelBusStatistics(failures_by_servo=dict.fromkeys(self._ids, 0))
        self._logs = _LogLimiter(clock, LOG_INTERVAL_S)
        # Shared with the loop (single attribute reads/writes under the GIL):
        self._latest = self._reading(False, -math.inf)
        self._health: DeviceHealth = _NOT_OPEN
        self._goal_slot: list[float] | None = None
        self._write_posted = False
        self._read_job: _ReadJob | None = None
        self._port_lock = threading.Lock()
        """Held by whoever uses the port: the worker for each job and its upkeep, the loop for a direct
        cycle. Every piece of bus state below is changed only by the holder."""
        self._exchange: _Exchange | None = None
        """A direct read exchange started behind the last goal write (``read_ahead``), not yet consumed."""
        self._inflight: _Exchange | None = None
        """The direct exchange holding the port lock now, whoever awaits it (close() abandons it)."""
        self._drain_before_exchange = True
        """The last exchange or worker cycle may have left a late reply on the port: drain it first."""
        self._last_tx_s = -math.inf
        """When the last group read that a servo answered was sent: the last packet known to have reached
        the servos (a goal write has no reply; a read nobody answered may never have reached them)."""
        self._watchdog_check = False
        """Set by the loop when that was more than _stall_check_s ago; the worker checks and clears it."""
        self._goal_restarts = 0
        self._watchdog_writable = True
        """Every servo's firmware has Bus Watchdog (v38+): the driver may clear it (checked at open)."""
        self._direct = settings.hot_cycle == "loop"
        self._direct_read_packet = {
            fast: wire.sync_read_packet(self._ids, cur.address, HOT_BLOCK.size, fast)
            for fast in (False, True)
        }
        self._direct_reader = {
            False: wire.StatusReader(None),
            True: wire.StatusReader(HOT_BLOCK.size),
        }
        self._direct_reply_bytes = {
            False: len(self._ids) * wire.status_reply_bytes(HOT_BLOCK.size),
            True: wire.fast_reply_bytes(len(self._ids), HOT_BLOCK.size),
        }
        self._torque_off_packet = wire.sync_write_packet(
            torque.address, torque.size, [(sid, 0) for sid in self._ids]
        )
        """Torque Enable = 0 for every servo in one SYNC WRITE (the same bytes as _broadcast_torque_off
        sends through the SDK: tests/unit/test_dynamixel_wire.py): what a close that the worker does not
        finish sends from the loop itself."""
        # Worker-only state:
        self._use_fast = False
        self._fast_ok_last = True
        self._torque_wanted = True
        self._safe_state = False
        self._state = HealthState.OK
        self._port_failed = False
        self._port_error: str | None = None
        """While the port is failed: what failed (device, port, operation, errno); _reopen_error: why the
        last reopen did not succeed."""
        self._reopen_error: str | None = None
        self._next_reopen_s = 0.0
        self._last_cycle_complete = True
        self._last_cycle_silent = False
        self.firmware_versions: dict[int, int] = {}
        """Firmware Version per servo id, read at start-up."""

    # ---------------------------------------------------------------------------------------------
    # The port (loop side)
    # ---------------------------------------------------------------------------------------------
    @property
    def settings(self) -> DynamixelBusSettings:
        return self._settings

    @property
    def limits(self) -> JointLimits:
        return self._limits

    @property
    def home_rad(self) -> tuple[float, ...] | None:
        """The calibrated home pose [rad] (``calibration.home_rad``), or None: the pose at start-up."""
        return self._settings.calibration.home_rad

    @property
    def goal_restarts(self) -> int:
        """How many times the goal stream restarted from the present position since open: a servo's Bus
        Watchdog had tripped (a stall) and was cleared and re-armed, or torque came back on (set_torque,
        recovery from the safe state, a servo that lost it). Each time, the servo's Goal Position was
        written its present position and the per-tick rate limit restarted there, so the goals the layer
        above keeps are stale: it should re-seed them from the next reading's positions when this
        changes (a counter, not a flag: a change is never missed, whichever reading it comes with)."""
        return self._goal_restarts

    @property
    def uses_fast_sync_read(self) -> bool:
        """True when the hot loop uses FAST SYNC READ (decided at open)."""
        return self._use_fast

    async def open(self) -> None:
        """Run the start-up sequence on the bus's worker thread (see the module docstring).

        Raises:
            DriverInitError: the port, a servo, a register or the start pose is wrong (the message says
                what to check). DriverTimeoutError: start-up did not finish within OPEN_TIMEOUT_S.
        """
        if self._closed:
            raise DriverInitError(f"{self.name}: this bus was closed; build a new one")
        if self._opened:
            return
        self._loop = asyncio.get_running_loop()
        worker = _Worker(self.name, self._loop, self._upkeep, self._port_lock)
        self._worker = worker
        worker.start()
        try:
            await self._wait(worker.submit(self._open_blocking), OPEN_TIMEOUT_S, "start-up")
        except BaseException:
            await self._shutdown_worker(stop_state=False)
            raise
        self._opened = True

    async def read(self) -> ServoReading:
        """The newest reading of every joint (see the module docstring for ``valid`` and ``stamp_s``).

        Never raises for bus faults: a read the worker does not finish within ``read_wait_timeout_s``
        returns the last reading with ``valid=False``. Re-raises an unexpected exception of the worker.
        Loop cost: a few microseconds plus one wake-up.
        """
        worker = self._worker
        if not self._opened or worker is None:
            latest = self._latest  # before open / after close: the last values, never valid
            return ServoReading(
                latest.stamp_s, latest.position_rad, latest.velocity_rad_s, latest.effort_nm, False
            )
        if worker.failure is not None:
            raise worker.failure
        loop = self._loop
        assert loop is not None
        if self._stalled():
            self._exchange = None  # requested before the stall: its reading is not news
        ahead = self._exchange
        if ahead is not None:
            # Requested behind the last goal write (read_ahead): usually complete already.
            self._exchange = None
            return await ahead.result
        if self._read_job is None and self._direct_ok() and self._port_lock.acquire(blocking=False):
            if self._direct_ok():  # still, now that the worker cannot change it
                return await self._start_exchange(loop, b"").result  # the exchange releases the lock
            self._port_lock.release()
        fut: asyncio.Future[ServoReading] = loop.create_future()
        job = self._read_job
        if job is None:
            # No cycle in flight: start one. Otherwise join the running one (never queue two).
            job = self._read_job = _ReadJob(fut, self._clock.now())
            worker.post(self._run_read_job, job)
        else:
            job.waiters.append(fut)
        handle = loop.call_later(self._settings.read_wait_timeout_s, _expire, fut)
        try:
            return await fut
        except _ReadExpiredError:
            self._stats.read_wait_timeouts += 1
            latest = self._latest
            return ServoReading(
                latest.stamp_s, latest.position_rad, latest.velocity_rad_s, latest.effort_nm, False
            )
        finally:
            handle.cancel()

    async def write_goals(self, goal_rad: FloatArray) -> None:
        """Hand the goal positions [rad, joint order] to the worker, which clamps them to the joint
        limits, rate-limits them per tick, replaces NaN by the last good goal and sends one SYNC WRITE.

        Returns at once (nothing on the wire to wait for: the write has no status packet); a newer goal
        replaces one not yet sent. Ignored before open and after close.
        """
        if not self._opened or self._closed or self._worker is None:
            return
        goals = goal_rad.tolist() if isinstance(goal_rad, np.ndarray) else [float(g) for g in goal_rad]
        if len(goals) != len(self._servos):
            raise ValueError(
                f"{self.name}.write_goals: found {len(goals)} goals, expected {len(self._servos)}"
            )
        self._goal_slot = goals
        self._stalled()
        if not self._write_posted:
            # A read-ahead nobody consumed is superseded: this write asks for a newer reading. (One still in
            # flight settles by itself and releases the port lock; this write then goes to the worker.)
            self._exchange = None
            if self._direct_ok() and self._port_lock.acquire(blocking=False):
                if self._direct_ok():
                    packet = self._goal_packet()
                    loop = self._loop
                    if self._settings.read_ahead and loop is not None:
                        # The next read goes out with the goals; the exchange releases the lock.
                        self._exchange = self._start_exchange(loop, packet or b"")
                        return
                    try:
                        self._send_goals(packet)
                    finally:
                        self._port_lock.release()
                    return
                self._port_lock.release()
            self._write_posted = True
            self._worker.post(self._write_cycle)

    async def set_torque(self, enabled: bool) -> None:
        """Torque on (each answering servo's goal set to its present position first) or off, for every
        servo of the bus; waits for the worker up to TORQUE_TIMEOUT_S.

        Raises:
            DriverIOError / DriverTimeoutError: a servo did not confirm (torque off is still sent to all).
        """
        if not self._opened or self._worker is None:
            return
        await self._wait(
            self._worker.submit(self._set_torque_blocking, enabled), TORQUE_TIMEOUT_S, "set_torque"
        )

    def health(self) -> DeviceHealth:
        """ok | degraded (some servo stale: the error names each with its age and reason) | fault
        (a servo stale for ``fault_after_s``, or the worker not finishing a read for that long; the safe
        state applies) | lost (not open, closed). Cheap (the worker keeps it current)."""
        if self._closed:
            return _CLOSED
        if not self._opened:
            return _NOT_OPEN
        job = self._read_job
        if job is not None:
            waited = self._clock.now() - job.started_s
            if waited > self._settings.fault_after_s:
                return DeviceHealth(
                    HealthState.FAULT,
                    f"{self.name}: a read has not finished for {waited:.2f} s on {self._settings.port}",
                )
        return self._health

    def reading_ages_s(self) -> tuple[float, ...]:
        """Per servo, in joint order: seconds since its last good reading (inf before the first)."""
        now = self._clock.now()
        return tuple(now - s.last_ok_s for s in self._servos)

    def statistics(self) -> DynamixelBusStatistics:
        """A copy of the counters (safe to call from the loop at any time)."""
        s = self._stats
        return DynamixelBusStatistics(**{**s.__dict__, "failures_by_servo": dict(s.failures_by_servo)})

    async def close(self) -> None:
        """Apply the stop state (``stop_torque``), close the port, end the worker; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._exchange = None
        inflight = self._inflight  # (also one a read() has taken: the worker needs the port lock now)
        if inflight is not None:
            inflight.abandon()
        await self._shutdown_worker(stop_state=self._opened)
        self._opened = False

    # ---------------------------------------------------------------------------------------------
    # Loop-side helpers
    # ---------------------------------------------------------------------------------------------
    def _stalled(self) -> bool:
        """True when the servos' Bus Watchdog may have tripped since the last packet (more than
        _stall_check_s without one): the next cycle then runs on the worker, which checks it first."""
        if not self._watchdog_units:
            return False
        if not self._watchdog_check and self._clock.now() - self._last_tx_s > self._stall_check_s:
            self._watchdog_check = True
        return self._watchdog_check

    async def _wait(self, fut: asyncio.Future[Any], timeout_s: float, what: str) -> Any:
        """The result of a worker future, waiting at most ``timeout_s`` (the future itself is left
        running, so a late result still lands). Raises DriverTimeoutError on timeout."""
        if not fut.done():
            loop = self._loop
            assert loop is not None
            waiter: asyncio.Future[None] = loop.create_future()

            def wake(_: object = None) -> None:
                if not waiter.done():
                    waiter.set_result(None)

            fut.add_done_callback(wake)
            handle = loop.call_later(timeout_s, wake)
            try:
                await waiter
            finally:
                handle.cancel()
                fut.remove_done_callback(wake)
            if not fut.done():
                raise DriverTimeoutError(
                    f"{self.name}: {what} on {self._settings.port} took longer than {timeout_s:g} s"
                )
        return fut.result()

    async def _shutdown_worker(self, stop_state: bool) -> None:
        worker = self._worker
        if worker is None:
            return
        try:
            await self._wait(worker.submit(self._close_blocking, stop_state), CLOSE_TIMEOUT_S, "close")
        except DriverError as exc:
            forced = None
            if stop_state and self._settings.stop_torque == "off":
                forced = self._force_torque_off()
            _log.error(
                "dynamixel_close_failed",
                device=self.name,
                port=self._settings.port,
                error=str(exc),
                port_lock_held=self._port_lock.locked(),
                exchange_in_flight=self._inflight is not None,
                worker_alive=worker.alive,
                torque_off_sent_from_loop=forced,
            )
        finally:
            worker.stop()
            self._worker = None
            self._health = _CLOSED

    def _force_torque_off(self) -> int:
        """The stop state when the worker did not apply it in time (stuck in a job, or behind the port
        lock): the torque-off SYNC WRITE written from the loop, past the lock, FORCED_TORQUE_OFF_TRIES
        times FORCED_TORQUE_OFF_GAP_S apart (a write that collides with a reply on the half-duplex bus
        is lost; a servo that hears any copy lets go). On a descriptor of its own, opened on the port's
        path (the tty keeps its baud rate; the link's descriptor could be closed by a worker finishing
        late, and its number reused by another file meanwhile). Blocks the loop for the gaps (20 ms, once,
        while stopping: nothing to cancel it half way). Returns how many copies reached the port (0:
        none, the port is gone). Never raises."""
        try:
            fd = os.open(self._settings.port, os.O_WRONLY | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return 0
        sent = 0
        try:
            for k in range(FORCED_TORQUE_OFF_TRIES):
                if k:
                    time.sleep(FORCED_TORQUE_OFF_GAP_S)
                with contextlib.suppress(OSError):
                    if os.write(fd, self._torque_off_packet) == len(self._torque_off_packet):
                        sent += 1
        finally:
            with contextlib.suppress(OSError):
                os.close(fd)
        return sent

    def _reading(self, valid: bool, stamp_s: float) -> ServoReading:
        servos = self._servos
        return ServoReading(
            stamp_s,
            np.array([s.position_rad for s in servos]),
            np.array([s.velocity_rad_s for s in servos]),
            np.array([s.effort_nm for s in servos]),
            valid,
        )

    # ---------------------------------------------------------------------------------------------
    # Worker: torque, stop
    # ---------------------------------------------------------------------------------------------
    def _set_torque_blocking(self, enabled: bool) -> None:
        link = self._link
        if link is None:
            return
        self._torque_wanted = enabled
        if not enabled:
            sent = self._broadcast_torque_off(link)
            failures = []
            for s in self._servos:
                if s.fault is not None:
                    continue
                try:
                    link.write(s.sid, self._torque_item, 0)
                except DriverError as exc:
                    failures.append(str(exc))
            if failures or not sent:
                why = f" ({link.last_port_error})" if link.last_port_error is not None else ""
                unsent = f"{self.name}: {self._settings.port}: torque off could not be sent{why}"
                raise DriverIOError("; ".join(failures) or unsent)
            return
        if self._safe_state:
            return  # torque comes back with the bus's recovery
        self._torque_on_at_present(link)

    def _close_blocking(self, stop_state: bool) -> None:
        link = self._link
        if link is None:
            return
        try:
            if stop_state and self._settings.stop_torque == "off" and not self._port_failed:
                self._broadcast_torque_off(link)
                for s in self._servos:
                    if s.fault is None:
                        try:
                            link.write(s.sid, self._torque_item, 0)
                        except DriverError as exc:
                            _log.warning(
                                "dynamixel_stop_torque_unconfirmed", device=self.name, error=str(exc)
                            )
        finally:
            link.close()
            self._link = None
            _log.info(
                "dynamixel_closed",
                device=self.name,
                port=self._settings.port,
                stop=self._settings.stop_torque,
            )
