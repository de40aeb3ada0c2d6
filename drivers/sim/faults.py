"""Faults to rehearse (``sim.faults``): one schedule, applied at the device edge in both worlds.

A scenario lists faults as mappings ``{at_s, kind, ...}``; :func:`parse_faults` turns the list into
frozen :class:`Fault` records (order free: they are kept sorted by ``at_s``) or one problem per bad
entry, each naming ``sim.faults[i].key`` and the fix. The in-process devices
(``drivers.mock.sim_devices``) and the wire emulators (``drivers.emulators``) read the same records
from ``world.params.faults`` and apply them where the device meets the daemon, so a fault means the
same thing in both worlds, and the world itself (its physics and its seeded noise streams) never
sees one: a faulted run differs from the undisturbed run of the same seed only through the fault.

Kinds (times [s] on the world clock, which is the daemon's clock in-process and the emulators' clock
on the wire):

- ``mocap_offset`` (``offset_m`` [x, y, z] in W, ``frames`` default 1): the next ``frames`` mocap
  poses captured at or after ``at_s`` are delivered moved by ``offset_m``.
- ``mocap_replay`` (``age_s`` > 0, ``frames`` default 1): the next ``frames`` poses captured at or
  after ``at_s`` are replaced by copies of the pose captured ``age_s`` earlier, with its old capture
  stamp (on the wire: its old NatNet frame number and Motive timestamp too).
- ``mocap_gap`` (``duration_s``): no pose captured in [at_s, at_s + duration_s) is delivered.
- ``stall`` (``duration_s``): the daemon stops for duration_s as under SIGSTOP (in-process: on the
  virtual clock, see ``teleopd.clock.VirtualClock.add_stall``; on the wire the emulators cannot stop
  another process: rehearse it with ``kill -STOP`` / ``kill -CONT`` on the daemon's pid, see
  ``tests/integration/test_faults_rehearsed.py``).
- ``servo_silent`` (``bus`` haptic_bus | arm_bus, ``ids`` a list of servo ids or ``all``,
  ``duration_s``): those servos neither receive nor answer in [at_s, at_s + duration_s).
- ``autopilot_link_loss`` (``duration_s``): no MAVLink traffic either way in [at_s, at_s + duration_s).
- ``imu_offset`` (``offset_m_s2`` [x, y, z] in body FLU, ``duration_s``): the accelerometer readings the
  autopilot reports in [at_s, at_s + duration_s) are moved by ``offset_m_s2`` (a vibration burst, a
  knocked IMU, a bad sample: an input that lies).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

FAULT_KINDS: dict[str, tuple[tuple[str, ...], tuple[str, ...]]] = {
    "mocap_offset": (("offset_m",), ("frames",)),
    "mocap_replay": (("age_s",), ("frames",)),
    "mocap_gap": (("duration_s",), ()),
    "stall": (("duration_s",), ()),
    "servo_silent": (("bus", "ids", "duration_s"), ()),
    "autopilot_link_loss": (("duration_s",), ()),
    "imu_offset": (("offset_m_s2", "duration_s"), ()),
}
"""kind -> (required keys, optional keys), besides ``at_s`` and ``kind``."""

SERVO_BUSES = ("haptic_bus", "arm_bus")
"""The buses a ``servo_silent`` fault may name."""

MAX_FRAMES = 100_000
"""Upper bound of ``frames`` (~14 min of mocap at 120 Hz): a bigger number is surely a typo."""


@dataclass(frozen=True)
class Fault:
    """One scheduled fault (see the module docstring for each kind's fields and meaning).

    ``at_s`` [s, world clock]; ``offset_m`` [m, W] (mocap_offset); ``offset_m_s2`` [m/s^2, body FLU]
    (imu_offset); ``frames`` (mocap_offset,
    mocap_replay); ``age_s`` [s] (mocap_replay); ``duration_s`` [s] (the others); ``bus`` and ``ids``
    (servo_silent; ``ids`` None: every servo of the bus).
    """

    at_s: float
    kind: str
    offset_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    offset_m_s2: tuple[float, float, float] = (0.0, 0.0, 0.0)
    frames: int = 1
    age_s: float = 0.0
    duration_s: float = 0.0
    bus: str = ""
    ids: tuple[int, ...] | None = None

    @property
    def end_s(self) -> float:
        """End [s] of a fault with a duration (``at_s + duration_s``)."""
        return self.at_s + self.duration_s


def _number(value: Any, *, positive: bool) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return None
    x = float(value)
    if not math.isfinite(x) or (x <= 0.0 if positive else x < 0.0):
        return None
    return x


def _finite(value: Any) -> float | None:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        return None
    return float(value)


def parse_faults(value: Any, path: str, source: str, problems: list[str]) -> tuple[Fault, ...] | None:
    """Parse the list under ``path`` (``sim.faults``): the faults sorted by ``at_s``, or None when
    there were problems (each appended to ``problems`` as ``"<source>: sim.faults[i].key: found ...,
    expected ..."``)."""
    if not isinstance(value, list | tuple):
        problems.append(
            f"{source}: {path}: found {value!r:.80}, expected a list of faults such as "
            "[{at_s: 12.0, kind: mocap_offset, offset_m: [0.05, 0.0, 0.0]}]"
        )
        return None
    before = len(problems)
    out: list[Fault] = []
    for i, item in enumerate(value):
        fault = _parse_one(item, f"{path}[{i}]", source, problems)
        if fault is not None:
            out.append(fault)
    if len(problems) > before:
        return None
    return tuple(sorted(out, key=lambda f: f.at_s))


def _parse_one(item: Any, at: str, source: str, problems: list[str]) -> Fault | None:
    kinds = ", ".join(FAULT_KINDS)
    if not isinstance(item, Mapping):
        problems.append(f"{source}: {at}: found {item!r:.80}, expected a mapping {{at_s, kind, ...}}")
        return None
    kind = item.get("kind")
    if kind not in FAULT_KINDS:
        problems.append(
            f"{source}: {at}.kind: found {kind!r:.80}, expected one of {kinds}"
            if "kind" in item
            else f"{source}: {at}.kind: missing, expected one of {kinds}"
        )
        return None
    required, optional = FAULT_KINDS[kind]
    allowed = ("at_s", "kind", *required, *optional)
    n = len(problems)
    for key in item:
        if key not in allowed:
            problems.append(
                f"{source}: {at}.{key}: found an unknown key for a {kind} fault, "
                f"expected only {', '.join(allowed)}"
            )
    for key in ("at_s", *required):
        if key not in item:
            problems.append(
                f"{source}: {at}.{key}: missing, a {kind} fault needs {', '.join(required)} and at_s"
            )
    if len(problems) > n:
        return None
    at_s = _number(item["at_s"], positive=False)
    if at_s is None:
        problems.append(f"{source}: {at}.at_s: found {item['at_s']!r:.80}, expected a finite number >= 0 [s]")
    kwargs: dict[str, Any] = {}
    for key in (*required, *optional):
        if key not in item:
            continue
        raw = item[key]
        where = f"{source}: {at}.{key}: found {raw!r:.80}, expected"
        if key in ("duration_s", "age_s"):
            x = _number(raw, positive=True)
            if x is None:
                problems.append(f"{where} a finite number > 0 [s]")
            kwargs[key] = x
        elif key == "frames":
            if isinstance(raw, bool) or not isinstance(raw, int) or not 1 <= raw <= MAX_FRAMES:
                problems.append(f"{where} a whole number from 1 to {MAX_FRAMES}")
            kwargs[key] = raw
        elif key in ("offset_m", "offset_m_s2"):
            xs = [_finite(v) for v in raw] if isinstance(raw, list | tuple) else []
            if len(xs) != 3 or any(x is None for x in xs):
                unit, example = "m, W", "[0.05, 0.0, 0.0]"
                if key == "offset_m_s2":
                    unit, example = "m/s^2, body FLU", "[5.0, 0.0, 0.0]"
                problems.append(f"{where} a list of 3 finite numbers [{unit}], e.g. {example}")
            else:
                kwargs[key] = (float(xs[0] or 0.0), float(xs[1] or 0.0), float(xs[2] or 0.0))
        elif key == "bus":
            if raw not in SERVO_BUSES:
                problems.append(f"{where} one of {', '.join(SERVO_BUSES)}")
            kwargs[key] = raw
        elif key == "ids":
            if raw == "all":
                kwargs[key] = None
            elif (
                isinstance(raw, list | tuple)
                and raw
                and all(isinstance(v, int) and not isinstance(v, bool) and 0 <= v <= 252 for v in raw)
            ):
                kwargs[key] = tuple(sorted(set(raw)))
            else:
                problems.append(f"{where} all or a non-empty list of servo ids (whole numbers 0-252)")
    if len(problems) > n or at_s is None:
        return None
    return Fault(at_s=at_s, kind=kind, **kwargs)


# ---------------------------------------------------------------------------------------------------
# Queries used by the devices.


def of_kind(faults: Iterable[Fault], kind: str) -> tuple[Fault, ...]:
    """The faults of ``kind``, in ``at_s`` order."""
    return tuple(f for f in faults if f.kind == kind)


def imu_offset_m_s2(windows: Sequence[Fault], t_s: float) -> tuple[float, float, float] | None:
    """The sum of the ``imu_offset`` faults of ``windows`` active at ``t_s`` [s] (m/s^2, body FLU), or None
    when none is."""
    on = [f.offset_m_s2 for f in windows if f.kind == "imu_offset" and f.at_s <= t_s < f.end_s]
    if not on:
        return None
    return (sum(o[0] for o in on), sum(o[1] for o in on), sum(o[2] for o in on))


def active(windows: Sequence[Fault], t_s: float) -> bool:
    """True when ``t_s`` [s] lies in [at_s, end_s) of one of ``windows`` (faults with a duration)."""
    return any(f.at_s <= t_s < f.end_s for f in windows)


def silent_servo_ids(faults: Iterable[Fault], bus: str, all_ids: Sequence[int], t_s: float) -> frozenset[int]:
    """The ids of ``bus`` (whose servos are ``all_ids``) that are silent at ``t_s`` [s]."""
    out: set[int] = set()
    for f in faults:
        if f.kind == "servo_silent" and f.bus == bus and f.at_s <= t_s < f.end_s:
            out.update(all_ids if f.ids is None else f.ids)
    return frozenset(out)


@dataclass(frozen=True)
class MocapFrame:
    """A mocap frame at the device edge: ``index`` (capture number, k in capture_s = k / rate),
    ``capture_s`` [s, world clock], ``position_m`` [m, W], ``quaternion_wxyz`` (body to W)."""

    index: int
    capture_s: float
    position_m: tuple[float, float, float]
    quaternion_wxyz: tuple[float, float, float, float]


class MocapFaults:
    """The mocap faults of a schedule applied to the stream of true frames, in capture order.

    :meth:`apply` takes each frame the world captured (the undisturbed stream) and returns what is
    delivered instead: None (a gap), the frame itself, a replayed old frame, or a moved one. It keeps
    the true frames of the last ``max(age_s)`` + 1 s for the replays. Pure (no clock, no I/O); cheap
    when the schedule has no mocap fault (hot-loop safe).
    """

    def __init__(self, faults: Iterable[Fault]) -> None:
        faults = tuple(faults)
        self._gaps = of_kind(faults, "mocap_gap")
        self._offsets = list(of_kind(faults, "mocap_offset"))
        self._replays = list(of_kind(faults, "mocap_replay"))
        self._left: dict[int, int] = {id(f): f.frames for f in (*self._offsets, *self._replays)}
        keep_s = max((f.age_s for f in self._replays), default=-1.0)
        self._keep_s = keep_s + 1.0 if keep_s >= 0.0 else None
        self._history: deque[MocapFrame] = deque()
        self.enabled = bool(self._gaps or self._offsets or self._replays)
        """False: :meth:`apply` returns every frame as it is."""

    def apply(self, frame: MocapFrame) -> MocapFrame | None:
        """What is delivered for the true ``frame`` (None: nothing)."""
        if not self.enabled:
            return frame
        t = frame.capture_s
        if self._keep_s is not None:
            history = self._history
            history.append(frame)
            while history and history[0].capture_s < t - self._keep_s:
                history.popleft()
        if active(self._gaps, t):
            return None
        out = frame
        for f in self._replays:
            if f.at_s <= t and self._left[id(f)] > 0:
                self._left[id(f)] -= 1
                out = self._old(t - f.age_s, frame)
        for f in self._offsets:
            if f.at_s <= t and self._left[id(f)] > 0:
                self._left[id(f)] -= 1
                dx, dy, dz = f.offset_m
                x, y, z = out.position_m
                out = MocapFrame(out.index, out.capture_s, (x + dx, y + dy, z + dz), out.quaternion_wxyz)
        return out

    def _old(self, t_s: float, current: MocapFrame) -> MocapFrame:
        """The kept true frame captured nearest ``t_s`` (the oldest kept one if none is that old)."""
        best = current
        for old in self._history:
            if abs(old.capture_s - t_s) < abs(best.capture_s - t_s):
                best = old
        return best
