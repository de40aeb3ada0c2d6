"""The process: fixed-rate tasks in one TaskGroup, mailboxes between them, ordered safe shutdown.

Tasks (rates from config; deadlines absolute, see teleopd.scheduler):

* ``haptic`` (500 Hz): haptic bus read -> HapticCore -> haptic goals write -> /haptic/state
* ``control`` (250 Hz): mocap estimate + autopilot attitude + latest haptic -> ControlCore ->
  autopilot setpoint (only when the tick ran on fresh inputs) -> /uam/*, /force/estimate, /phase
* ``arm_bus`` (50 Hz): the latest UAM arm goals -> arm bus; arm state read
* ``mocap`` (as poses arrive): pose -> mocap Kalman filter (at capture time)
* ``diagnostics`` (1 Hz): /diagnostics/timing, /diagnostics/devices (latched worst state), STATUS=
* ``status`` (10 Hz): /autopilot/status

The operator commands the daemon through :meth:`Daemon.handle_command` (the control socket of
teleopd.service.control calls it); the watchdog (systemd ``WATCHDOG=1``) is fed only by the control
task, so a stalled control loop is restarted by systemd.

Geofence (config ``safety.geofence``): the phase machine keeps the reference inside the box; the control
task watches the measured position and, when the vehicle is further than ``margin_m`` outside the box
*while teleopd steers it* (the autopilot armed in OFFBOARD under its setpoints), asks the autopilot for
hold (a task: the tick does not wait for the answer), at most once per excursion: an excursion starts when
the vehicle passes the margin and ends when it is back inside the box itself (the margin is the
hysteresis). Each breach is logged (``geofence_breach``, with the position and the box), put on
``/events`` and shown by ``teleopd status`` (``geofence``). Decision: while a pilot flies (POSCTL, a PX4
failsafe, hold, land), teleopd does not take the vehicle from them: nothing is commanded (PX4's own
geofence is the tool for a manual flight). OFFBOARD given to teleopd during an excursion that began under
a pilot gets the hold at once; OFFBOARD given again after the geofence's hold, the vehicle still outside,
is let be: the fenced reference flies the vehicle back to the wall.

Mocap poses are judged once, at the edge (design rule 15): ``mocap_filter.mocap_track_step``
rejects a pose inconsistent with the filter's prediction (innovation gate, speed and acceleration bounds;
``mocap_pose_rejected``), ignores one not newer than the last (``mocap_pose_old``), neither reaching the
filter nor the autopilot's EKF2, and re-initialises the filter on ``mocap_filter.reacquire_frames``
consistent poses after a sustained jump or a gap (``mocap_reacquired``). While it re-acquires, the state
counts as invalid (setpoints withheld); the next control tick on fresh inputs tells the core
(:meth:`ControlCore.restart_estimate`: observers re-initialised, the detector's quiet time restarted, the
reference put on the vehicle), so resuming is bumpless and never looks like an extraction. A control task
that did not tick for longer than ``observers.gap_reinit_after_s`` (a stalled daemon) is said
(``control_stalled``) and resumes the same way (the core also counts the ticks that never ran as a gap);
a recovery in progress then ends, as when not steering (the vehicle went unattended meanwhile).
What happens is said, each a structlog line and an /events entry, at most once per EVENT_MIN_INTERVAL_S
per kind where it can repeat: ``mocap_pose_rejected``, ``mocap_pose_old``, ``mocap_reacquired``,
``mocap_lost`` / ``mocap_regained``, ``setpoints_withheld`` / ``setpoints_resumed``, ``control_stalled``;
``recovery_entered`` / ``recovery_left`` each time.

Sensors land in latest-value mailboxes; no control work happens in a device callback. Every
exit goes through :meth:`Daemon._shutdown`: haptic bus closed (torque off, the person is free),
arm bus closed (holds), autopilot and mocap closed, the recording finished.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import structlog

from teleopd.control.uam import wrap_angle_rad
from teleopd.core import ControlCore, ControlInputs, ControlOutputs, HapticCore, HapticInputs
from teleopd.errors import TeleopdError
from teleopd.estimation.aided_velocity import (
    AidedState,
    accel_plausible,
    aided_init,
    aided_input,
    aided_predict,
    aided_start,
    aided_update,
    imu_acceleration_w,
)
from teleopd.estimation.mocap_filter import (
    MocapCheck,
    MocapTrack,
    MocapVerdict,
    mocap_filter_predict,
    mocap_track_init,
    mocap_track_step,
)
from teleopd.geofence import outside_distance_m
from teleopd.messages import (
    AUTOPILOT_COMMANDS,
    COMMAND_TIMEOUT_S,
    CONTROL_COMMANDS,
    AttitudeReading,
    AttitudeSetpoint,
    CommandOutcome,
    DeviceHealth,
    HealthState,
    MocapPose,
)
from teleopd.phase import Mode, Phase
from teleopd.ports import Clock, Recorder
from teleopd.record.live import FoxgloveLive, RecorderTee, disabled_status
from teleopd.safety import is_fresh
from teleopd.scheduler import Scheduler
from teleopd.service import realtime
from teleopd.types import FloatArray, all_finite
from teleopd.wiring import Devices, RuntimeParams

_log = structlog.get_logger("teleopd.daemon")

"""What the control socket accepts (issue: the service)."""

MAX_PERIODS_PER_TICK = 4
"""Longest time step [periods] the haptic laws take after skipped cycles (a longer stall restarts them
from a short step rather than integrating a jump)."""

STAGGER_HAPTIC_PERIODS = 0.5
"""The control, arm, status and diagnostics tasks' deadlines sit this many haptic periods after the
haptic task's (when the haptic task is the faster): on the real clock two tasks due at the same instant
run one after the other, so the later one would start late by the other's whole tick."""


EVENT_MIN_INTERVAL_S = 1.0
"""Events that can repeat (a rejected pose, mocap lost and regained, setpoints withheld and resumed) are
logged and put on /events at most once per this long each [s]; the next line says how many were not."""


class _RateLimiter:
    """At most one line per key per ``interval_s`` of the daemon clock; counts the ones held back."""

    def __init__(self, interval_s: float) -> None:
        self._interval_s = interval_s
        self._next: dict[str, float] = {}
        self._held: dict[str, int] = {}

    def allow(self, key: str, now: float) -> int | None:
        """The number held back since the last allowed line (0 or more) when one may go out now, else None."""
        if now < self._next.get(key, -math.inf):
            self._held[key] = self._held.get(key, 0) + 1
            return None
        self._next[key] = now + self._interval_s
        return self._held.pop(key, 0)


LEAVING_OFFBOARD_COMMANDS = frozenset({"hold", "land", "disarm", "kill", "takeoff"})
"""Operator commands after which the autopilot no longer flies teleopd's setpoints (when accepted)."""


class ServiceHooks(Protocol):
    """What the daemon tells its supervisor (systemd's notify protocol; no-ops without it)."""

    def ready(self, status: str = "") -> None: ...

    def status(self, text: str) -> None: ...

    def watchdog(self) -> None: ...

    def stopping(self) -> None: ...

    def watchdog_interval_s(self) -> float | None: ...


@dataclass
class _HapticMailbox:
    stamp_s: float | None = None
    p_h_m: FloatArray = field(default_factory=lambda: np.zeros(3))
    gripper_rad: float = 0.0


@dataclass
class _ControlMailbox:
    stamp_s: float | None = None
    phase: Phase = Phase.NOMINAL
    epoch: int = 0
    f_feedback_body_n: FloatArray = field(default_factory=lambda: np.zeros(3))
    arm_goal_rad: FloatArray | None = None


class HealthLatch:
    """The worst health each device reported since the last :meth:`take` (so no outage is missed)."""

    def __init__(self, names: list[str]) -> None:
        self._worst: dict[str, DeviceHealth] = {n: DeviceHealth(HealthState.OK) for n in names}

    def observe(self, name: str, health: DeviceHealth) -> None:
        # (OK, the best state, can never be worse than the latched one: skip the lookups.)
        if health.state is not HealthState.OK and health.state.severity > self._worst[name].state.severity:
            self._worst[name] = health

    def take(self, current: dict[str, DeviceHealth]) -> dict[str, DeviceHealth]:
        out = {}
        for name, worst in self._worst.items():
            now = current[name]
            out[name] = worst if worst.state.severity > now.state.severity else now
        self._worst = dict(current)
        return out


def sim_truth_record(sample: Any, t_s: float) -> dict[str, Any]:
    """The ``/sim/truth`` message of one world truth sample (``drivers.sim.world.TruthSample``) at
    ``t_s``: the daemon records it in simulation, ``teleopd emulate --truth-out`` beside the emulators."""
    return {
        "t": t_s,
        "p_m": sample.p_m,
        "f_ext_n": sample.f_ext_n,
        "attached": bool(sample.attached),
        "t_release": sample.t_release_s,
        "operator_phase": sample.operator_phase,
    }


class Daemon:
    """One run of teleopd over a set of devices, a clock and a recorder."""

    def __init__(
        self,
        params: RuntimeParams,
        devices: Devices,
        clock: Clock,
        recorder: Recorder,
        *,
        on_progress: Callable[[float], None] | None = None,
        hooks: ServiceHooks | None = None,
        before_ready: Callable[[], None] | None = None,
        live: FoxgloveLive | None = None,
    ) -> None:
        """``before_ready``: called once the devices are open, just before READY (the service's
        start-up settings that need the start-up done, e.g. ``service.realtime.gc``). ``live``: the
        Foxglove live view (``service.foxglove``), offered every record after the recorder, closed
        after it; its statistics are ``status()``'s ``foxglove``."""
        self.p = params
        self.dev = devices
        self.clock = clock
        self._recorder = recorder
        self._live = live
        self.rec: Recorder = recorder if live is None else RecorderTee(recorder, live)
        self.on_progress = on_progress
        self.hooks = hooks
        self._before_ready = before_ready
        self.ready = False
        self._started_s: float | None = None
        self._mode = params.mode
        self._yaw_rate_cmd_rad_s = 0.0
        interval = hooks.watchdog_interval_s() if hooks is not None else None
        self._watchdog_period_s = interval / 3.0 if interval else None
        self._next_watchdog_s = -math.inf
        self.watchdog_feeds = 0
        self._recorder_error_reported = False
        self._last_haptic_deadline_s: float | None = None
        self.recording_error: str | None = None
        self.scheduler = Scheduler(clock, params.base_hz)
        self._stop = asyncio.Event()
        self._haptic_box = _HapticMailbox()
        self._control_box = _ControlMailbox()
        self._track: MocapTrack = mocap_track_init()
        self._aided: AidedState = aided_init()
        """The detection observer's accelerometer-aided velocity (``detection_velocity``)."""
        self.detection_velocity_resets = 0
        """Restarts of the aided velocity on a position far from its prediction (not counting starts)."""
        self.accel_readings_refused = 0
        """Accelerometer readings beyond ``detection_velocity.max_accel_m_s2``, not integrated."""
        self._aided_fallen_back = False
        """The detection observer gave up the aided velocity for the mocap one (see _watch_arming)."""
        self._unarmed_since_s: float | None = None
        """Since when teleopd has steered in nominal with the detector unarmed (None: armed, or not so)."""
        self._unarmed_warn_at_s = math.inf
        self._unarmed_peak_n_s = 0.0
        """The largest force-rate norm [N/s] while unarmed (what kept the detector from arming)."""
        self._mocap_rejected = 0
        """Poses not applied to the filter: invalid (tracking lost, non-finite), old, or implausible."""
        self.mocap_poses_implausible = 0
        """Of those, the ones the plausibility tests rejected (``mocap_pose_rejected``)."""
        self.mocap_reacquisitions = 0
        self._estimate_restarted = False
        """The mocap filter was re-initialised since the last control tick that told the core."""
        self._limiter = _RateLimiter(EVENT_MIN_INTERVAL_S)
        self._mocap_was_ok = False
        """The control task's view of mocap at its previous tick (mocap_lost / mocap_regained)."""
        self._mocap_lost_s: float | None = None
        """When the control task last found mocap lost (None while it is usable, and before the first)."""
        self._withheld_since_s: float | None = None
        """Since when no setpoint was sent, after one was (setpoints_withheld / setpoints_resumed)."""
        self._last_phase = Phase.NOMINAL
        self._last_control_s: float | None = None
        self._mocap_arrival_s: float | None = None
        """When the newest valid pose reached the daemon (its clock): the control task's phase reference
        with rates.control_sync mocap."""
        self._haptic_core: HapticCore | None = None
        self._haptic_goal_restarts = 0
        self._haptic_restart_pending = False
        """The haptic bus's goal_restarts last seen, and whether the core must still restart its goals
        (the restart may come with a stale reading: it waits for a fresh one)."""
        self._homing_since_s: float | None = None
        """When homing began, for the ``haptic_homed`` log line (whether it homes: the core's ``homing``)."""
        self._homing_warn_at_s = math.inf
        """When a homing still going on is next logged (``haptic_homing_slow``)."""
        self._control_core: ControlCore | None = None
        if hasattr(devices.autopilot, "event_sink"):
            # A driver that reports its own safety events (the MAVLink driver: a spoofed source, the
            # autopilot's address moving) puts them in /events.
            devices.autopilot.event_sink = self.record_event
        self._leaving_offboard = False
        """An operator command that leaves OFFBOARD (LEAVING_OFFBOARD_COMMANDS) is in flight: teleopd no
        longer counts as steering, whatever the last heartbeat said."""
        self._steering: bool | None = None
        """Whether the autopilot flew teleopd's setpoints at the last control tick (``takeover`` and
        ``released`` events on a change; None before the first tick, whose state is no change)."""
        self._latch = HealthLatch(["haptic_bus", "arm_bus", "autopilot", "mocap"])
        self._yaw_cmd_rad: float | None = None
        self.nan_setpoints_blocked = 0
        self.setpoints_sent = 0
        self.ticks_without_setpoint = 0
        self.last_control: ControlOutputs | None = None
        self._fence = params.control.phase.geofence
        self._fence_outside_m: float | None = None
        """The measured vehicle's distance outside the box [m] at the last fresh control tick (0 inside)."""
        self._fence_excursion = False
        """Beyond the margin since the vehicle was last inside the box (an excursion in progress)."""
        self._fence_hold_requested = False
        """Hold already requested in this excursion (once per excursion)."""
        self._fence_last_breach: dict[str, Any] | None = None
        self._fence_task: asyncio.Task[None] | None = None
        self.geofence_holds_requested = 0

    # -- public control -----------------------------------------------------------------------
    def request_stop(self) -> None:
        """Ask the daemon to stop (signal handlers, the control socket, the sim's end)."""
        self._stop.set()

    def set_yaw_command(self, yaw_rad: float) -> None:
        """The operator's yaw (rate limited by the core); ignored when not finite."""
        if math.isfinite(yaw_rad):
            self._yaw_cmd_rad = yaw_rad

    def set_yaw_rate(self, yaw_rate_rad_s: float) -> float:
        """The operator's yaw rate (the ground station's keys), clamped to ``yaw_rate_max_rad_s``;
        integrated into the yaw command by each control tick. Returns the rate in force [rad/s]."""
        if not math.isfinite(yaw_rate_rad_s):
            raise TeleopdError(
                f"set_yaw_rate: yaw_rate_rad_s must be a finite number, found {yaw_rate_rad_s!r}"
            )
        limit = self.p.control.yaw_rate_max_rad_s
        self._yaw_rate_cmd_rad_s = max(-limit, min(limit, yaw_rate_rad_s))
        return self._yaw_rate_cmd_rad_s

    @property
    def mode(self) -> Mode:
        return self._mode

    def set_mode(self, mode: Mode) -> None:
        """Baseline or proposed from the next control tick on (a recovery in progress finishes)."""
        self._mode = mode
        if self._control_core is not None:
            self._control_core.set_mode(mode)

    def status(self) -> dict[str, Any]:
        """A JSON-ready snapshot for ``teleopd status`` and the console (never blocks; not hot-loop)."""
        now = self.clock.now()
        out = self.last_control
        ap = self.dev.autopilot.status()
        stats = _recorder_statistics(self._recorder)
        force = out.f_control_n if out is not None else None
        return {
            "ready": self.ready,
            "pid": os.getpid(),
            "uptime_s": None if self._started_s is None else now - self._started_s,
            "mode": self._mode.value,
            "phase": (out.phase.value if out is not None else Phase.NOMINAL.value),
            "haptic_homing": self._haptic_core is not None and self._haptic_core.homing,
            "armed": ap.armed,
            "autopilot_mode": ap.mode,
            "autopilot_connected": ap.connected,
            "offboard_under_control": ap.offboard_under_control,
            "landed_state": ap.landed_state.value,
            "takeovers": self._control_core.takeovers if self._control_core is not None else 0,
            "devices": _health_json(self.device_health()),
            "tasks": {
                st.name: {
                    "rate_hz": st.rate_hz,
                    "lateness_p50_s": st.lateness_p50_s,
                    "lateness_p99_s": st.lateness_p99_s,
                    "overruns": st.overruns,
                    "max_gap_s": st.max_gap_s,
                }
                for st in self.scheduler.statistics()
            },
            "realtime": {**realtime.status(), "haptic_max_gap_s": self._haptic_max_gap_s()},
            "force_n": None if force is None else [float(x) for x in force],
            "force_rate_n_s": None if out is None else float(out.detector.rate_norm_n_s),
            "threshold_n_s": self.p.control.detector.threshold_n_s,
            "yaw_rate_cmd_rad_s": self._yaw_rate_cmd_rad_s,
            "setpoints_sent": self.setpoints_sent,
            "mocap": {
                "reacquiring": self._track.reacquiring,
                "poses_refused": self._mocap_rejected,
                "poses_implausible": self.mocap_poses_implausible,
                "reacquisitions": self.mocap_reacquisitions,
            },
            "geofence": self._geofence_status(),
            "recording": stats,
            "foxglove": disabled_status() if self._live is None else self._live.statistics().as_status(),
        }

    def _haptic_max_gap_s(self) -> float | None:
        """The longest gap between two haptic ticks since start [s]; None before the tasks run."""
        for st in self.scheduler.statistics():
            if st.name == "haptic":
                return st.max_gap_s
        return None

    def _geofence_status(self) -> dict[str, Any]:
        """``teleopd status``'s ``geofence``: ``state`` off (no box) | unknown (no fresh position yet) |
        inside | outside (an excursion beyond the margin, until the vehicle is back inside the box), the
        current ``outside_m``, the box and the ``last_breach`` (None before the first)."""
        fence = self._fence
        if fence is None:
            return {"state": "off"}
        if self._fence_outside_m is None:
            state = "unknown"
        else:
            state = "outside" if self._fence_excursion else "inside"
        return {
            "state": state,
            "outside_m": self._fence_outside_m,
            "min_m": [float(x) for x in fence.min_m],
            "max_m": [float(x) for x in fence.max_m],
            "margin_m": fence.margin_m,
            "holds_requested": self.geofence_holds_requested,
            "last_breach": None if self._fence_last_breach is None else dict(self._fence_last_breach),
        }

    async def handle_command(self, command: str, args: Mapping[str, Any]) -> dict[str, Any]:
        """One control-socket request. Returns the reply's fields; raises TeleopdError (one line for the
        operator) when it is refused. Never touches the loops' state beyond the setters above."""
        if command == "status":
            return self.status()
        if command in AUTOPILOT_COMMANDS:
            if command == "kill" and args.get("confirm") is not True:
                raise TeleopdError('kill stops the motors in flight: send it with {"confirm": true}')
            leaving = command in LEAVING_OFFBOARD_COMMANDS
            self._leaving_offboard = self._leaving_offboard or leaving
            try:
                result = await asyncio.wait_for(self.dev.autopilot.command(command), COMMAND_TIMEOUT_S)
            finally:
                if leaving:
                    self._leaving_offboard = False
            ok = result.outcome is CommandOutcome.ACCEPTED
            self._event("command", f"{command}: {result.outcome.value} {result.detail}".strip(), ok)
            if not ok:
                raise TeleopdError(
                    f"{command}: {result.outcome.value}" + (f" ({result.detail})" if result.detail else "")
                )
            return {"command": command, "outcome": result.outcome.value, "detail": result.detail}
        if command == "set_yaw_rate":
            value = args.get("yaw_rate_rad_s")
            if not isinstance(value, int | float) or isinstance(value, bool):
                raise TeleopdError(f'set_yaw_rate needs {{"yaw_rate_rad_s": <number>}}, found {value!r}')
            rate = self.set_yaw_rate(float(value))
            return {"yaw_rate_rad_s": rate}
        if command == "set_mode":
            value = args.get("mode")
            if value not in ("baseline", "proposed"):
                raise TeleopdError(f'set_mode needs {{"mode": "baseline" | "proposed"}}, found {value!r}')
            self.set_mode(Mode(value))
            self._event("set_mode", value, True)
            return {"mode": value}
        if command == "stop":
            self._event("stop", "requested on the control socket", True)
            self.request_stop()
            return {"stopping": True}
        raise TeleopdError(f"unknown command {command!r}; expected one of {', '.join(CONTROL_COMMANDS)}")

    def record_event(self, event: str, detail: str, ok: bool) -> None:
        """Log and record one ``/events`` entry (a scripted console's steps; the daemon's own use it too)."""
        self._event(event, detail, ok)

    def _event(self, event: str, detail: str, ok: bool) -> None:
        now = self.clock.now()
        _log.info(event, detail=detail, ok=ok)
        self.rec.offer_nowait("/events", now, {"t": now, "event": event, "detail": detail, "ok": ok})

    def _limited_event(self, event: str, detail: str, ok: bool, **fields: Any) -> None:
        """One structlog line (warning when not ``ok``) with ``fields`` and one /events entry, at most once
        per EVENT_MIN_INTERVAL_S for this ``event`` (the next says how many were held back)."""
        now = self.clock.now()
        held = self._limiter.allow(event, now)
        if held is None:
            return
        if held:
            fields["not_logged_before"] = held
            detail = f"{detail} ({held} more since the last line)"
        (_log.info if ok else _log.warning)(event, detail=detail, **fields)
        self.rec.offer_nowait("/events", now, {"t": now, "event": event, "detail": detail, "ok": ok})

    def device_health(self) -> dict[str, DeviceHealth]:
        d = self.dev
        return {
            "haptic_bus": d.haptic_bus.health(),
            "arm_bus": d.arm_bus.health(),
            "autopilot": d.autopilot.health(),
            "mocap": d.mocap.health(),
        }

    # -- the run ------------------------------------------------------------------------------
    async def run(self, duration_s: float | None = None) -> None:
        """Open the devices, run the tasks until stopped (or for ``duration_s``), shut down safely.

        ``duration_s`` counts from the moment the tasks start, so the time opening the devices takes (a
        real bus's scan, a slow machine) does not eat into it; on the virtual clock opening takes no
        time and a scenario's duration is its simulated time."""
        try:
            for dev in (self.dev.haptic_bus, self.dev.arm_bus, self.dev.autopilot, self.dev.mocap):
                await dev.open()
            p = self.p
            # The slower tasks tick half a haptic period after the haptic ones (STAGGER_HAPTIC_PERIODS),
            # so a control tick never delays the haptic tick due at the same instant.
            stagger = STAGGER_HAPTIC_PERIODS / p.haptic_hz if p.haptic_hz > p.control_hz else 0.0
            self.scheduler.add("haptic", p.haptic_hz, self._tick_haptic, priority=0)
            self.scheduler.add(
                "control",
                p.control_hz,
                self._tick_control,
                priority=1,
                phase_ref=self._mocap_phase_ref if p.control_sync == "mocap" else None,
                max_slew=p.control_sync_slew,
                phase_s=stagger,
                ref_wait_s=p.control_sync_wait_s,  # (used only with phase_ref)
            )
            self.scheduler.add("arm_bus", p.arm_bus_hz, self._tick_arm, priority=2, phase_s=stagger)
            self.scheduler.add("status", p.status_hz, self._tick_status, priority=3, phase_s=stagger)
            self.scheduler.add(
                "diagnostics", p.diagnostics_hz, self._tick_diagnostics, priority=4, phase_s=stagger
            )
            if self._before_ready is not None:
                self._before_ready()
            self.ready = True
            self._started_s = self.clock.now()
            if self.hooks is not None:
                self.hooks.ready(f"running, mode {self._mode.value}")
            async with asyncio.TaskGroup() as tg:
                tasks = [tg.create_task(self._mocap_loop(), name="task:mocap")]
                if duration_s is not None:
                    tasks.append(tg.create_task(self._stop_at(self._started_s + duration_s), name="stop-at"))
                tasks += self.scheduler.start(tg)
                await self._stop.wait()
                for t in tasks:
                    t.cancel()
        finally:
            await self._shutdown()

    async def _stop_at(self, t_end_s: float) -> None:
        with self.clock.participant():
            step = 0.5
            t = self.clock.now()
            while t < t_end_s:
                t = min(t + step, t_end_s)
                await self.clock.sleep_until(t, priority=10)
                if self.on_progress is not None:
                    self.on_progress(t)
        self.request_stop()

    async def _shutdown(self) -> None:
        # Order matters: free the person first, then hold the arm, then the links, then the file.
        self.ready = False
        if self.hooks is not None:
            self.hooks.stopping()
        if self._fence_task is not None and not self._fence_task.done():
            # A geofence hold still on its way: let it finish before the autopilot link closes.
            with contextlib.suppress(Exception):
                await asyncio.wait_for(asyncio.shield(self._fence_task), timeout=2.0)
        for dev in (self.dev.haptic_bus, self.dev.arm_bus, self.dev.autopilot, self.dev.mocap):
            with contextlib.suppress(Exception):
                await asyncio.wait_for(dev.close(), timeout=2.0)
        try:
            self.rec.close()
        except TeleopdError as exc:  # (a full disk): reported by the runner after the safe stop
            self.recording_error = str(exc)

    # -- tasks --------------------------------------------------------------------------------
    async def _mocap_loop(self) -> None:
        with self.clock.participant():
            send_to_autopilot = self.dev.autopilot.send_mocap_pose
            synced = self.p.control_sync == "mocap"
            while True:
                pose: MocapPose = await self.dev.mocap.wait_pose()
                if not (pose.tracking_valid and all_finite(pose.position_m)):
                    send_to_autopilot(pose)  # (the driver drops invalid poses)
                    self._mocap_rejected += 1
                    continue
                self._track, check = mocap_track_step(
                    self._track, pose.stamp_s, pose.position_m, self.p.mocap_filter
                )
                verdict = check.verdict
                if verdict is MocapVerdict.REJECTED or verdict is MocapVerdict.OLD:
                    self._mocap_rejected += 1
                    self._pose_refused(pose, check)
                    continue  # judged once here: EKF2 never sees it either
                send_to_autopilot(pose)  # EKF2's external vision
                if verdict is MocapVerdict.ACCEPTED or verdict is MocapVerdict.REACQUIRED:
                    self._aid_pose(pose, verdict is MocapVerdict.REACQUIRED)
                    self._mocap_arrival_s = self.clock.now()
                    if verdict is MocapVerdict.REACQUIRED:
                        self._mocap_reacquired(pose, check)
                    if synced:
                        self.scheduler.reference_arrived("control")  # a control tick may wait for it

    def _aid_pose(self, pose: MocapPose, reacquired: bool) -> None:
        """A pose the mocap track took, for the aided velocity: applied; or the aided filter (re)started on
        the track's estimate (at the start, after a re-acquisition, on a position far from its own
        prediction: ``detection_velocity_reset`` on /events, rate-limited)."""
        params = self.p.detection_velocity
        if params is None or self._aided_fallen_back:
            return
        why = "start"
        if not reacquired:
            self._aided, why = aided_update(self._aided, pose.stamp_s, pose.position_m, params)
        if not why or why == "old":
            return
        f = self._track.filter
        if f.stamp_s is None:
            return
        if why in ("innovation", "inconsistent"):
            self.detection_velocity_resets += 1
            if self._control_core is not None:
                self._control_core.restart_detection()
            limit = (
                f"{params.reset_innovation_m} m"
                if why == "innovation"
                else f"{params.reset_sigma} sigma of its prediction"
            )
            self._limited_event(
                "detection_velocity_reset",
                f"the accelerometer-aided velocity disagreed with a mocap pose by more than {limit}: "
                "restarted from the mocap estimate; the detection observer restarts and the detector is "
                "disarmed for its quiet time",
                False,
                reason=why,
                resets=self.detection_velocity_resets,
                hint=(
                    "an accelerometer reading far off (vibration, a knock, a bad IMU stream) or a bias the "
                    "filter cannot follow; detection_velocity.accel_noise_m_s2 / bias_drift_m_s2, or source: "
                    "mocap"
                ),
            )
        self._aided = aided_start(self._aided, f.stamp_s, f.p_m, f.v_m_s, f.p00, f.p11, params)

    def _detection_velocity(self, att: AttitudeReading | None, now: float) -> FloatArray | None:
        """The aided velocity at ``now`` after holding this tick's accelerometer reading (None: not
        configured or not started yet; the core then uses the mocap velocity)."""
        params = self.p.detection_velocity
        if params is None or self._aided_fallen_back:
            return None
        accel = None
        if att is not None and now - att.stamp_s <= params.max_reading_age_s:
            accel = imu_acceleration_w(att.specific_force_m_s2, att.euler_rad, params.gravity_m_s2)
            if accel is not None and not accel_plausible(accel, params):
                self.accel_readings_refused += 1
                self._limited_event(
                    "accel_reading_refused",
                    f"an accelerometer reading implying {math.sqrt(sum(a * a for a in accel)):.1f} m/s^2 "
                    f"(over detection_velocity.max_accel_m_s2 = {params.max_accel_m_s2}) was not used",
                    False,
                    refused=self.accel_readings_refused,
                    hint="a shock or a bad IMU sample; many: check the autopilot's mounting and vibration",
                )
                accel = None
        self._aided = aided_input(self._aided, now, accel, params)
        predicted = aided_predict(self._aided, now)
        return None if predicted is None else predicted[1]

    def _pose_refused(self, pose: MocapPose, check: MocapCheck) -> None:
        """A pose the filter did not take: counted, logged and put on /events (rate-limited)."""
        p = [round(float(x), 4) for x in pose.position_m]
        if check.verdict is MocapVerdict.OLD:
            last = self._track.filter.stamp_s
            self._limited_event(
                "mocap_pose_old",
                f"pose captured at {pose.stamp_s:.4f} s, not after the last accepted one ({last} s): ignored",
                False,
                stamp_s=pose.stamp_s,
                last_stamp_s=last,
                hint="a replayed or reordered pose (or a restarted mocap server whose clock went back)",
            )
            return
        self.mocap_poses_implausible += 1
        self._limited_event(
            "mocap_pose_rejected",
            f"pose [{_xyz(pose.position_m)}] m inconsistent with the estimate ({check.reason}): innovation "
            f"{check.innovation_m:.4f} m, allowed {check.gate_m:.4f} m; the filter holds its prediction",
            False,
            reason=check.reason,
            innovation_m=round(check.innovation_m, 4),
            allowed_m=round(check.gate_m, 4),
            position_m=p,
            rejected=self.mocap_poses_implausible,
            hint=(
                "a bad mocap frame (reflections, a mislabelled marker); many in a row that agree with each "
                f"other re-acquire the body after mocap_filter.reacquire_frames "
                f"({self.p.mocap_filter.reacquire_frames})"
            ),
        )

    def _mocap_reacquired(self, pose: MocapPose, check: MocapCheck) -> None:
        """The filter was (re-)initialised on consistent poses: the core is told at the next control tick."""
        if check.reason == "start":
            _log.info("mocap_acquired", position_m=[round(float(x), 4) for x in pose.position_m])
            return
        self._estimate_restarted = True
        self.mocap_reacquisitions += 1
        why = (
            "after a gap in the poses"
            if check.reason == "gap"
            else f"on {self.p.mocap_filter.reacquire_frames} consistent poses away from the estimate (a jump)"
        )
        self._limited_event(
            "mocap_reacquired",
            f"mocap filter re-initialised {why} at [{_xyz(pose.position_m)}] m; the reference is put on the "
            "vehicle and the observers restart",
            True,
            reason=check.reason,
            position_m=[round(float(x), 4) for x in pose.position_m],
        )

    def _mocap_phase_ref(self) -> float | None:
        """Where control ticks should fall: the newest pose's arrival plus rates.control_sync_delay_s."""
        arrival = self._mocap_arrival_s
        return None if arrival is None else arrival + self.p.control_sync_delay_s

    async def _tick_haptic(self, deadline_s: float) -> None:
        p = self.p
        # The period this tick covers: whole periods since the last tick's deadline (more than one after
        # skipped, overrun cycles; at most MAX_PERIODS_PER_TICK), so the haptic laws integrate real time.
        periods = 1
        if self._last_haptic_deadline_s is not None:
            periods = round((deadline_s - self._last_haptic_deadline_s) * p.haptic_hz)
            periods = min(max(periods, 1), MAX_PERIODS_PER_TICK)
        self._last_haptic_deadline_s = deadline_s
        r = await self.dev.haptic_bus.read()
        now = self.clock.now()  # after the read: a reading's age is never negative
        fresh = r.valid and is_fresh(r.stamp_s, now, p.haptic.safety.haptic_timeout_s)
        pos, vel, eff = r.position_rad, r.velocity_rad_s, r.effort_nm
        gripper_rad = float(pos[4])
        theta = pos[:4]
        restarts = self.dev.haptic_bus.goal_restarts
        if restarts != self._haptic_goal_restarts:
            self._haptic_goal_restarts = restarts
            self._haptic_restart_pending = self._haptic_core is not None
        if self._haptic_core is None:
            if not fresh:
                return
            self._haptic_core = self._start_haptic_core(now, theta, vel[:4], gripper_rad)
        elif self._haptic_restart_pending and fresh:
            # The bus restarted its goals from the present pose (a stall tripped the servos' watchdog): the
            # core's goals were computed before it; they restart from this reading (no lurch).
            self._haptic_restart_pending = False
            self._haptic_core.restart_goals(theta, vel[:4], gripper_rad)
            _log.warning(
                "haptic_goals_restarted",
                device="haptic_bus",
                restarts=restarts,
                theta_rad=[round(float(x), 4) for x in theta],
                hint="the haptic servos stopped (their Bus Watchdog: the daemon stalled); they resume here",
            )
        box = self._control_box
        fb_fresh = box.stamp_s is not None and is_fresh(box.stamp_s, now, 4.0 / p.control_hz)
        out = self._haptic_core.step(
            HapticInputs(
                t_s=now,
                theta_rad=theta,
                theta_dot_rad_s=vel[:4],
                tau_h_nm=eff[:4],
                gripper_rad=gripper_rad,
                gripper_tau_nm=float(eff[4]),
                valid=fresh,
                phase=box.phase,
                phase_epoch=box.epoch,
                f_feedback_body_n=box.f_feedback_body_n,
                feedback_valid=fb_fresh,
            ),
            periods / p.haptic_hz,
        )
        goals = np.empty(5)
        goals[:4] = out.theta_d_rad
        goals[4] = out.gripper_d_rad
        await self.dev.haptic_bus.write_goals(goals)
        if out.valid:
            if out.homing:
                # Driven home: the UAM hovers (p_H = 0 commands no velocity) until the device is there.
                self._haptic_box = _HapticMailbox(r.stamp_s, np.zeros(3), gripper_rad)
                if now >= self._homing_warn_at_s:
                    self._homing_slow(now, theta)
            else:
                self._haptic_box = _HapticMailbox(r.stamp_s, out.p_h_m, gripper_rad)
                if self._homing_since_s is not None:
                    core = self._haptic_core
                    took_s = round(now - self._homing_since_s, 3)
                    if core.homing_ended_by == "home":
                        _log.info("haptic_homed", took_s=took_s)
                    else:  # a phase transition ended it (recovery drives the device home by itself)
                        error = float(np.max(np.abs(theta - core.theta0_rad)))
                        _log.info(
                            "haptic_homing_ended",
                            took_s=took_s,
                            reason=core.homing_ended_by,
                            joint_error_max_rad=round(error, 4),
                        )
                    self._homing_since_s = None
                    self._homing_warn_at_s = math.inf
        self.rec.offer_nowait(
            "/haptic/state",
            now,
            {
                "t": now,
                "theta_rad": theta,
                "theta_d_rad": out.theta_d_rad,
                "p_H_m": out.p_h_m,
                "tau_ext_hat_nm": out.tau_ext_hat_nm,
                "gripper_rad": gripper_rad,
                "gripper_d_rad": float(out.gripper_d_rad),
                "homing": out.homing,
            },
        )

    def _homing_slow(self, now: float, theta: FloatArray) -> None:
        """Homing has not ended after ``haptic.homing_warn_after_s`` (and again as often): say how far each
        joint still is from home. The UAM keeps hovering; nothing else changes."""
        core = self._haptic_core
        assert core is not None
        self._homing_warn_at_s = now + self.p.homing_warn_after_s
        since = self._homing_since_s if self._homing_since_s is not None else now
        _log.warning(
            "haptic_homing_slow",
            device="haptic_bus",
            homing_for_s=round(now - since, 3),
            joint_error_rad=[round(float(a - b), 4) for a, b in zip(theta, core.theta0_rad, strict=True)],
            tolerance_rad=self.p.haptic.homing_tolerance_rad,
            hint=(
                "the haptic device has not reached its calibrated home pose and the UAM hovers meanwhile: "
                "let the device move (a hand holding it keeps it homing), or check its calibration "
                "(teleopd calibrate haptic)"
            ),
        )

    def _start_haptic_core(
        self, now: float, theta: FloatArray, theta_dot: FloatArray, gripper_rad: float
    ) -> HapticCore:
        """The haptic core from the first fresh reading. theta_H,0 is the bus's calibrated home pose if it
        has one (the device is then driven there first: :class:`HapticCore`), else this pose."""
        p = self.p
        home = self.dev.haptic_bus.home_rad
        if home is None:
            return HapticCore(p.model, p.haptic, theta, theta_dot, gripper_rad)
        core = HapticCore(p.model, p.haptic, np.array(home[:4]), theta_dot, gripper_rad, start_rad=theta)
        if core.homing:
            self._homing_since_s = now
            self._homing_warn_at_s = now + p.homing_warn_after_s
            _log.warning(
                "haptic_homing",
                device="haptic_bus",
                home_rad=[round(float(x), 4) for x in home[:4]],
                start_rad=[round(float(x), 4) for x in theta],
                tolerance_rad=p.haptic.homing_tolerance_rad,
                hint="the device is driven to its calibrated home pose; the UAM hovers until it is there",
            )
        return core

    async def _tick_control(self, deadline_s: float) -> None:
        dt = 1.0 / self.p.control_hz
        sp = self.p.control.safety
        d = self.dev
        latch = self._latch
        latch.observe("haptic_bus", d.haptic_bus.health())
        latch.observe("arm_bus", d.arm_bus.health())
        latch.observe("autopilot", d.autopilot.health())
        latch.observe("mocap", d.mocap.health())
        att = self.dev.autopilot.latest_attitude()
        now = self.clock.now()  # after the reads: an input's age is never negative
        att_ok = att is not None and is_fresh(att.stamp_s, now, sp.attitude_timeout_s)
        track = self._track
        mocap_ok = is_fresh(track.filter.stamp_s, now, sp.mocap_timeout_s) and not track.reacquiring
        p_m, v_m_s = mocap_filter_predict(track.filter, now)
        v_detect = self._detection_velocity(att, now)
        euler = att.euler_rad if att is not None else np.zeros(3)
        hb = self._haptic_box
        haptic_ok = is_fresh(hb.stamp_s, now, sp.haptic_timeout_s)
        if self._control_core is None:
            if not (att_ok and mocap_ok):
                self.ticks_without_setpoint += 1
                return
            self._control_core = ControlCore(self.p.control, p_m, v_m_s, float(euler[2]), dt)
            if self._mode is not self.p.mode:
                self._control_core.set_mode(self._mode)
            if self._yaw_cmd_rad is None:
                self._yaw_cmd_rad = float(euler[2])
        core = self._control_core
        self._watch_inputs(now, mocap_ok, track)
        if self._estimate_restarted and mocap_ok and att_ok:
            # The filter was re-initialised (re-acquired, a gap, a stall): resume bumplessly from here.
            self._estimate_restarted = False
            core.restart_estimate(p_m, float(euler[2]))
            self._yaw_cmd_rad = float(euler[2])
        # Not steering from the moment an operator's command to leave OFFBOARD goes out: the autopilot
        # may fly its new mode before its next heartbeat says so (PX4: 1 Hz).
        steering = d.autopilot.status().offboard_under_control and not self._leaving_offboard
        following = mocap_ok and att_ok and not steering
        if mocap_ok and self._fence is not None:
            self._watch_geofence(now, p_m, steering)
        if following:
            # Not steering: the core puts the reference on the vehicle; the yaw command follows it too, so
            # OFFBOARD starts where the vehicle is and heads where it heads.
            self._yaw_cmd_rad = float(euler[2])
        if self._yaw_rate_cmd_rad_s != 0.0 and self._yaw_cmd_rad is not None:
            self._yaw_cmd_rad = wrap_angle_rad(self._yaw_cmd_rad + self._yaw_rate_cmd_rad_s * dt)
        restarts = core.detection_restarts
        out = core.step(
            ControlInputs(
                t_s=now,
                p_m=p_m,
                v_m_s=v_m_s,
                state_valid=mocap_ok,
                euler_rad=euler,
                attitude_valid=att_ok,
                p_h_m=hb.p_h_m,
                haptic_gripper_rad=hb.gripper_rad,
                haptic_valid=haptic_ok,
                yaw_cmd_rad=self._yaw_cmd_rad if self._yaw_cmd_rad is not None else float(euler[2]),
                steering=steering,
                thrust_flown_normalized=att.thrust_normalized if att is not None else math.nan,
                v_detect_m_s=v_detect,
            ),
            dt,
        )
        self.last_control = out
        if steering != self._steering:
            first, self._steering = self._steering is None, steering
            if first:
                pass
            elif steering:
                self._event("takeover", f"teleopd steers the vehicle (take-over {core.takeovers})", True)
            else:
                ap = d.autopilot.status()
                self._event(
                    "released",
                    f"teleopd no longer steers: autopilot {'armed' if ap.armed else 'disarmed'} in "
                    f"{ap.mode or 'unknown mode'}; the reference follows the vehicle",
                    True,
                )
        self._watch_outputs(now, out, mocap_ok, att_ok)
        self._watch_arming(now, out, steering)
        if out.send_setpoint:
            await self.dev.autopilot.send_setpoint(
                AttitudeSetpoint(now, out.body_rate_d_rad_s, out.thrust_n, out.thrust_normalized)
            )
            self.setpoints_sent += 1
        else:
            self.ticks_without_setpoint += 1
        ps = out.phase_state
        self._control_box = _ControlMailbox(
            now, out.phase, ps.epoch, out.f_feedback_body_n, out.arm_joint_d_rad
        )
        self._record_control(
            now,
            p_m,
            v_m_s,
            euler,
            out,
            following,
            mocap_ok,
            att_ok,
            att.thrust_normalized if att is not None else math.nan,
            v_detect,
            att.specific_force_m_s2 if att is not None else None,
            core.detection_restarts != restarts,
        )
        if self._watchdog_period_s is not None and now >= self._next_watchdog_s:
            # Fed only here: a control loop that stops ticking stops feeding it (systemd restarts us).
            self._next_watchdog_s = now + self._watchdog_period_s
            self.watchdog_feeds += 1
            assert self.hooks is not None
            self.hooks.watchdog()

    def _watch_inputs(self, now: float, mocap_ok: bool, track: MocapTrack) -> None:
        """Say when the control task stalled (its ticks stopped longer than the observers' gap bound), and
        when mocap is lost and regained (rate-limited)."""
        last, self._last_control_s = self._last_control_s, now
        bound = self.p.control.observer_gap_reinit_after_s
        if last is not None and now - last > bound:
            # The vehicle went unattended (the autopilot's failsafe may have flown it): resume where it is.
            self._estimate_restarted = True
            self._limited_event(
                "control_stalled",
                f"no control tick for {now - last:.3f} s (the daemon stalled or overran): the observers and "
                "the detector restart and the reference is put on the vehicle on fresh inputs",
                False,
                stalled_s=round(now - last, 3),
            )
        if mocap_ok != self._mocap_was_ok:
            self._mocap_was_ok = mocap_ok
            stamp = track.filter.stamp_s
            lost, self._mocap_lost_s = self._mocap_lost_s, None
            if mocap_ok:
                if lost is not None:
                    self._limited_event(
                        "mocap_regained",
                        f"fresh plausible poses again after {now - lost:.3f} s",
                        True,
                        lost_s=round(now - lost, 3),
                    )
            elif stamp is not None:
                self._mocap_lost_s = now
                why = (
                    "re-acquiring the body (consistent poses away from the estimate)"
                    if track.reacquiring
                    else f"the newest accepted pose is {now - stamp:.3f} s old"
                )
                self._limited_event(
                    "mocap_lost",
                    f"no usable mocap: {why}; setpoints are withheld",
                    False,
                    timeout_s=self.p.control.safety.mocap_timeout_s,
                )

    def _watch_outputs(self, now: float, out: ControlOutputs, mocap_ok: bool, att_ok: bool) -> None:
        """Say when setpoints are withheld and resumed (rate-limited), and when a recovery begins and ends."""
        if out.send_setpoint:
            since, self._withheld_since_s = self._withheld_since_s, None
            if since is not None:
                self._limited_event(
                    "setpoints_resumed",
                    f"setpoints sent again after {now - since:.3f} s on fresh inputs",
                    True,
                    withheld_s=round(now - since, 3),
                )
        elif self._withheld_since_s is None and self.setpoints_sent > 0:
            self._withheld_since_s = now
            stale = [n for n, ok in (("mocap", mocap_ok), ("attitude", att_ok)) if not ok]
            why = f"stale or implausible: {', '.join(stale)}" if stale else "no valid setpoint (eq. (9))"
            self._limited_event("setpoints_withheld", f"no setpoint sent: {why}", False, inputs=stale)
        phase = out.phase
        if phase is not self._last_phase:
            self._last_phase = phase
            d = out.phase_state.detection
            if phase is Phase.RECOVERY and d is not None:
                self._event(
                    "recovery_entered",
                    f"extraction detected at t_e {d.t_e_s:.3f} s: recovery flight back to p_e "
                    f"[{_xyz(d.p_e_m)}] m from v_e [{_xyz(d.v_e_m_s)}] m/s",
                    True,
                )
            else:
                self._event("recovery_left", "nominal again: the operator steers", True)

    def _watch_arming(self, now: float, out: ControlOutputs, steering: bool) -> None:
        """A detector that cannot arm protects nothing: while teleopd steers in nominal with the detector
        unarmed for ``detector.unarmed_warn_after_s``, ``detector_unarmed`` is logged (again every that
        long), with the largest force-rate norm that kept it from arming; with the accelerometer-aided
        velocity (its noise is the likely cause: a vibrating vehicle) the detection observer falls back
        to the mocap velocity after ``detection_velocity.fallback_after_s`` for the rest of the run
        (``detection_velocity_fallback``; the detection chain restarts on it)."""
        if not steering or out.phase is not Phase.NOMINAL or out.phase_state.armed or not out.send_setpoint:
            self._unarmed_since_s = None
            return
        ph = self.p.control.phase
        if self._unarmed_since_s is None:
            self._unarmed_since_s = now
            self._unarmed_warn_at_s = now + self.p.detector_unarmed_warn_after_s
            self._unarmed_peak_n_s = 0.0
            return
        self._unarmed_peak_n_s = max(self._unarmed_peak_n_s, out.detector.rate_norm_n_s)
        unarmed_s = now - self._unarmed_since_s
        dv = self.p.detection_velocity
        core = self._control_core
        if dv is not None and not self._aided_fallen_back and unarmed_s >= dv.fallback_after_s and core:
            self._aided_fallen_back = True
            core.restart_detection()
            self._unarmed_since_s = None
            self._limited_event(
                "detection_velocity_fallback",
                f"the detector stayed unarmed for {unarmed_s:.1f} s with the accelerometer-aided velocity "
                f"(force rate up to {self._unarmed_peak_n_s:.2f} N/s, arms below {ph.rearm_below_n_s} N/s): "
                "the detection observer uses the mocap velocity from now on",
                False,
                hint=(
                    "the accelerometer is noisier than detection_velocity.accel_noise_m_s2 assumes "
                    "(vibration): measure it (/uam/state.specific_force_m_s2 in hover), fix the mount, or "
                    "fly detection_velocity.source: mocap with detector.rate_process_noise_n2_s3: 20"
                ),
            )
            return
        if now >= self._unarmed_warn_at_s:
            self._unarmed_warn_at_s = now + self.p.detector_unarmed_warn_after_s
            self._limited_event(
                "detector_unarmed",
                f"the extraction detector has not armed for {unarmed_s:.1f} s of nominal flight: the force "
                f"rate reached {self._unarmed_peak_n_s:.2f} N/s, it arms after {ph.arm_after_quiet_s} s "
                f"below {ph.rearm_below_n_s} N/s (threshold {self.p.control.detector.threshold_n_s} N/s); no "
                "recovery will fly until it does",
                False,
                hint=(
                    "noisy force estimate: a vibrating accelerometer (detection_velocity), noisy mocap, or "
                    "detector.rate_process_noise_n2_s3 too high for this vehicle"
                ),
            )

    def _watch_geofence(self, now: float, p_m: FloatArray, steering: bool) -> None:
        """The measured position against the box (see the module docstring): a new excursion beyond the
        margin is logged and put on /events; while steering, hold is requested once per excursion (a task:
        the control tick does not wait for the autopilot); back inside the box re-arms it."""
        fence = self._fence
        assert fence is not None
        outside = outside_distance_m(p_m, fence)
        if not math.isfinite(outside):
            return
        self._fence_outside_m = outside
        if outside == 0.0:
            if self._fence_excursion:
                self._fence_excursion = False
                self._fence_hold_requested = False
                self._event("geofence_inside", f"back inside the box at {_xyz(p_m)} m", True)
            return
        if outside <= fence.margin_m:
            return
        box = f"[{_xyz(fence.min_m)}] .. [{_xyz(fence.max_m)}] m"
        if not self._fence_excursion:
            self._fence_excursion = True
            self._fence_last_breach = {
                "t": now,
                "p_m": [float(x) for x in p_m],
                "outside_m": outside,
                "steering": steering,
                "hold": None,
            }
            _log.warning(
                "geofence_breach",
                p_m=[round(float(x), 3) for x in p_m],
                outside_m=round(outside, 3),
                box_min_m=[float(x) for x in fence.min_m],
                box_max_m=[float(x) for x in fence.max_m],
                margin_m=fence.margin_m,
                steering=steering,
                hint=(
                    "teleopd asks the autopilot for hold"
                    if steering
                    else "teleopd is not steering (a pilot or PX4 flies): nothing is commanded"
                ),
            )
            self._event(
                "geofence_breach",
                f"{outside:.3f} m outside the box {box} at [{_xyz(p_m)}] m"
                + ("" if steering else " (not steering: no hold)"),
                False,
            )
        if steering and not self._fence_hold_requested:
            self._fence_hold_requested = True
            self.geofence_holds_requested += 1
            if self._fence_last_breach is not None:
                self._fence_last_breach["hold"] = "requested"
            self._fence_task = asyncio.get_running_loop().create_task(
                self._geofence_hold(), name="geofence-hold"
            )

    async def _geofence_hold(self) -> None:
        """The geofence's hold request (a task of its own); its outcome goes to the log, /events and the
        status's ``last_breach.hold``. A driver that fails or does not answer is reported, never raised."""
        try:
            result = await asyncio.wait_for(self.dev.autopilot.command("hold"), COMMAND_TIMEOUT_S)
        except Exception as exc:  # any driver failure: report it, the control loop goes on
            outcome, detail, ok = "failed", f"{type(exc).__name__}: {exc}", False
        else:
            outcome, detail = result.outcome.value, result.detail
            ok = result.outcome is CommandOutcome.ACCEPTED
        if self._fence_last_breach is not None:
            self._fence_last_breach["hold"] = outcome
        if not ok:
            _log.error(
                "geofence_hold_failed",
                outcome=outcome,
                detail=detail,
                hint="the vehicle is outside the geofence and did not switch to hold: take over (RC) or land",
            )
        self._event("geofence_hold", f"hold: {outcome} {detail}".strip(), ok)

    def _record_control(
        self,
        now: float,
        p_m: FloatArray,
        v_m_s: FloatArray,
        euler: FloatArray,
        out: ControlOutputs,
        following: bool,
        state_valid: bool,
        attitude_valid: bool,
        thrust_flown: float,
        v_detect_m_s: FloatArray | None,
        specific_force_m_s2: tuple[float, float, float] | None,
        detection_restarted: bool,
    ) -> None:
        rec = self.rec
        rec.offer_nowait(
            "/uam/state",
            now,
            {
                "t": now,
                "p_m": p_m,
                "v_m_s": v_m_s,
                "euler_rad": euler,
                "state_valid": state_valid,
                "attitude_valid": attitude_valid,
                "thrust_flown_normalized": thrust_flown,
                "v_detect_m_s": v_detect_m_s,
                "specific_force_m_s2": specific_force_m_s2,
                "detection_restarted": detection_restarted,
            },
        )
        rec.offer_nowait(
            "/uam/reference",
            now,
            {
                "t": now,
                "p_d_m": out.p_d_m,
                "v_d_m_s": out.v_d_m_s,
                "yaw_d_rad": out.yaw_d_rad,
                "following_vehicle": following,
            },
        )
        rec.offer_nowait(
            "/uam/command",
            now,
            {
                "t": now,
                "thrust_n": out.thrust_n,
                "thrust_normalized": out.thrust_normalized,
                "euler_d_rad": out.euler_d_rad,
                "body_rate_d_rad_s": out.body_rate_d_rad_s,
                "arm_joint_d_rad": out.arm_joint_d_rad,
                "sent": out.send_setpoint,
                "clamped": out.clamped,
            },
        )
        det = out.detector
        rec.offer_nowait(
            "/force/estimate",
            now,
            {
                "t": now,
                "control_n": out.f_control_n,
                "detection_n": out.f_detection_n,
                "rate_n_s": det.rate_n_s,
                "rate_norm_n_s": float(det.rate_norm_n_s),
                "threshold_n_s": self.p.control.detector.threshold_n_s,
            },
        )
        d = out.phase_state.detection
        rec.offer_nowait(
            "/phase",
            now,
            {
                "t": now,
                "mode": self._mode.value,
                "phase": out.phase.value,
                "t_e": d.t_e_s if d is not None else None,
                "p_e_m": d.p_e_m if d is not None else None,
                "v_e_m_s": d.v_e_m_s if d is not None else None,
                "steering": bool(self._steering),
                "took_over": out.took_over,
                "detector_armed": out.phase_state.armed,
            },
        )
        world = self.dev.world
        if world is not None:
            rec.offer_nowait("/sim/truth", now, sim_truth_record(world.truth_sample(), now))

    async def _tick_arm(self, deadline_s: float) -> None:
        goal = self._control_box.arm_goal_rad
        if goal is not None:
            await self.dev.arm_bus.write_goals(goal)
        await self.dev.arm_bus.read()

    async def _tick_status(self, deadline_s: float) -> None:
        now = self.clock.now()
        st = self.dev.autopilot.status()
        self.rec.offer_nowait(
            "/autopilot/status",
            now,
            {
                "t": now,
                "connected": st.connected,
                "armed": st.armed,
                "mode": st.mode,
                "heartbeat_age_s": st.heartbeat_age_s,
                "offboard_under_control": st.offboard_under_control,
                "landed_state": st.landed_state.value,
            },
        )

    async def _tick_diagnostics(self, deadline_s: float) -> None:
        now = self.clock.now()
        self._check_recorder()
        stats = self.scheduler.statistics()
        self.rec.offer_nowait(
            "/diagnostics/timing",
            now,
            {
                "t": now,
                "tasks": {
                    s.name: {
                        "rate_hz": s.rate_hz,
                        "lateness_p50_s": s.lateness_p50_s,
                        "lateness_p99_s": s.lateness_p99_s,
                        "lateness_max_s": s.lateness_max_s,
                        "overruns": s.overruns,
                        "phase_error_s": s.phase_error_s,
                        "ref_waits": s.ref_waits,
                        "ref_wait_timeouts": s.ref_wait_timeouts,
                        "max_gap_s": s.max_gap_s,
                    }
                    for s in stats
                },
                "realtime": realtime.in_effect(),
            },
        )
        health = self._latch.take(self.device_health())
        self.rec.offer_nowait(
            "/diagnostics/devices",
            now,
            {"t": now, "devices": _health_json(health)},
        )
        if self.hooks is not None:
            out = self.last_control
            worst = max(health.values(), key=lambda h: h.state.severity).state.value
            phase = out.phase.value if out is not None else "starting"
            self.hooks.status(f"{phase}, mode {self._mode.value}, devices {worst}")

    def _check_recorder(self) -> None:
        """A recorder that failed (a full disk) is reported once; the loops go on without it."""
        stats = _recorder_statistics(self._recorder)
        error = stats.get("error") if stats else None
        if error and not self._recorder_error_reported:
            self._recorder_error_reported = True
            _log.error(
                "recording_error",
                error=error,
                setpoints_sent=self.setpoints_sent,
                hint="free disk space; the control loops go on",
            )

    def summary(self) -> dict[str, Any]:
        return {
            "setpoints_sent": self.setpoints_sent,
            "ticks_without_setpoint": self.ticks_without_setpoint,
            "mocap_rejected": self._mocap_rejected,
            "mocap_poses_implausible": self.mocap_poses_implausible,
            "mocap_reacquisitions": self.mocap_reacquisitions,
            "tasks": {s.name: s.__dict__ for s in self.scheduler.statistics()},
        }


def _xyz(v: FloatArray) -> str:
    """A 3-vector for a log line or an event: ``x, y, z`` with 3 decimals."""
    return ", ".join(f"{float(x):.3f}" for x in v)


def _health_json(health: Mapping[str, DeviceHealth]) -> dict[str, dict[str, str | None]]:
    """Device name -> {state, error}, as /diagnostics/devices and the status reply carry it."""
    return {n: {"state": h.state.value, "error": h.error} for n, h in health.items()}


def _recorder_statistics(recorder: Recorder) -> dict[str, Any]:
    """path / bytes / written / dropped / error of a recorder that keeps statistics (else empty)."""
    stats_fn = getattr(recorder, "statistics", None)
    if stats_fn is None:
        return {}
    st = stats_fn()
    return {
        "path": str(st.path),
        "bytes": st.bytes_written,
        "messages_written": st.messages_written,
        "messages_dropped": st.messages_dropped,
        "error": st.error,
    }
