"""Entry points that assemble and run the daemon: a simulated scenario, or the foreground service."""

from __future__ import annotations

import asyncio
import contextlib
import functools
import math
import os
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import structlog

from teleopd import __version__
from teleopd.clock import MonotonicClock, VirtualClock, realtime_event_loop
from teleopd.config import dump_yaml
from teleopd.console_script import run_console_script
from teleopd.daemon import Daemon, ServiceHooks
from teleopd.errors import TeleopdError
from teleopd.messages import COMMAND_TIMEOUT_S, CONTROL_COMMANDS
from teleopd.ports import Clock
from teleopd.record.live import FoxgloveLive
from teleopd.record.memory import MemoryRecorder
from teleopd.record.reader import Run
from teleopd.record.writer import McapRecorder
from teleopd.service import realtime
from teleopd.wiring import RuntimeParams, ServiceParams, build_devices, load_params

_log = structlog.get_logger("teleopd")

SIM_OUT_DIR = Path("runs")
"""Where ``teleopd sim`` writes its recording when ``--out`` is not given (relative to the working dir)."""


@dataclass(frozen=True)
class RunResult:
    path: Path
    sim_duration_s: float
    wall_s: float
    summary: dict[str, Any]
    run: Run | None = None
    """The run kept in memory when it was flown without a recording (``path`` is then ``<memory>``)."""


def _metadata(params: RuntimeParams, extra: dict[str, str]) -> dict[str, dict[str, str]]:
    return {
        "teleopd": {
            "version": __version__,
            "config_yaml": dump_yaml(params.raw),
            "mode": params.mode.value,
            "config_files": ", ".join(str(f) for f in params.raw.files),
            "host": socket.gethostname(),
            **extra,
        }
    }


def _start_live_view(params: RuntimeParams, clock: Clock) -> FoxgloveLive | None:
    """The Foxglove live view when ``service.foxglove.enabled`` and the clock is real (``run``, ``start``,
    ``sim --realtime``; a run on virtual time is faster than any viewer: None).

    A server that cannot be bound (the port in use) does not stop the flight: it is logged as an error
    naming ``service.foxglove.port`` and the fix, and ``status``'s ``foxglove.error`` shows it."""
    fox = params.service.foxglove
    if not fox.enabled or clock.is_virtual:
        return None
    live = FoxgloveLive(fox.host, fox.port, max_rate_hz=fox.max_rate_hz)
    try:
        live.start()
    except TeleopdError as exc:
        _log.error("foxglove_unavailable", error=str(exc))
    else:
        _log.info("foxglove", address=f"ws://{fox.host}:{live.port}")
    return live


def _run(
    params: RuntimeParams,
    clock: Clock,
    out: Path | None,
    seed: int,
    duration_s: float | None,
    extra_meta: dict[str, str],
    progress: Callable[[float], None] | None,
    install_signals: Callable[[Callable[[], None]], None] | None = None,
    service: _Service | None = None,
    console_script: bool = False,
    apply_realtime: bool = False,
) -> RunResult:
    rt = params.service.realtime
    if apply_realtime:
        realtime.reset()
    devices = build_devices(params, clock, seed)
    recorder: McapRecorder | MemoryRecorder = (
        MemoryRecorder() if out is None else McapRecorder(out, queue_size=params.recorder_queue_size)
    )
    recorder.start(_metadata(params, {"seed": str(seed), **extra_meta}))
    live = _start_live_view(params, clock)
    hooks = service.hooks if service is not None else None
    try:
        daemon = Daemon(
            params,
            devices,
            clock,
            recorder,
            on_progress=progress,
            hooks=hooks,
            before_ready=functools.partial(realtime.freeze_gc, rt) if apply_realtime else None,
            live=live,
        )
    except BaseException:
        if live is not None:
            live.close()
        raise
    _log.info(
        "starting",
        mode=params.mode.value,
        clock="virtual" if clock.is_virtual else "real",
        recording=str(recorder.path),
        devices={
            n: params.raw.values["devices"][n]["driver"]
            for n in ("haptic_bus", "arm_bus", "autopilot", "mocap")
        },
    )

    async def operator() -> None:
        # (duration_s counts from the tasks' start, which on the virtual clock is now: the script stops
        # there, or it would carry virtual time on past the run's end while the daemon shuts down)
        until_s = math.inf if duration_s is None or not clock.is_virtual else clock.now() + duration_s
        with clock.participant():
            await run_console_script(
                params.console_actions,
                clock,
                daemon.handle_command,
                daemon.status,
                daemon.record_event,
                until_s=until_s,
            )

    async def fly() -> None:
        if not (console_script and params.console_actions):
            await daemon.run(duration_s)
            return
        _log.info("console_script", actions=[a.describe() for a in params.console_actions])
        script = asyncio.create_task(operator(), name="console-script")
        try:
            await daemon.run(duration_s)
        finally:
            script.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await script

    async def main() -> None:
        if apply_realtime:
            # On the event loop's thread, before the devices open (their bus workers follow it), so
            # before READY; the recorder's drain thread and writer process started above stay normal.
            realtime.apply(rt)
            _log.info("realtime", **{k: v for k, v in realtime.status().items() if k != "threads"})
        if install_signals is not None:
            install_signals(daemon.request_stop)
        server = service.make_server(daemon) if service is not None else None
        if server is None:
            await fly()
            return
        await server.start()
        _log.info("control_socket", path=str(service.socket_path) if service else "")
        try:
            await fly()
        finally:
            await server.close()  # last: the socket answers until the recording is finished

    wall0 = time.perf_counter()
    try:
        loop_factory = None if clock.is_virtual else functools.partial(realtime_event_loop, params.loop_wait)
        with asyncio.Runner(loop_factory=loop_factory) as runner:
            runner.run(main())
    finally:
        try:
            recorder.close()
        except TeleopdError as exc:
            daemon.recording_error = daemon.recording_error or str(exc)
        finally:
            if live is not None:
                live.close()
    summary = daemon.summary()
    stats = recorder.statistics()
    _log.info(
        "stopped",
        ran_s=round(clock.now(), 3),
        setpoints_sent=summary["setpoints_sent"],
        messages_written=stats.messages_written,
        messages_dropped=stats.messages_dropped,
        recording=str(recorder.path),
        recording_error=daemon.recording_error,
    )
    if daemon.recording_error is not None:
        raise TeleopdError(daemon.recording_error)
    run = recorder.run() if isinstance(recorder, MemoryRecorder) else None
    return RunResult(recorder.path, clock.now(), time.perf_counter() - wall0, summary, run)


def run_simulation(
    *,
    scenario: Path,
    config_files: Sequence[Path] = (),
    overrides: Sequence[str] = (),
    out: Path | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    realtime: bool = False,
    progress: Callable[[float], Callable[[float], None]] | None = None,
    recording: bool = True,
) -> RunResult:
    """Fly ``scenario`` (a config overlay with a ``sim`` section) and record it to ``out``.

    ``recording=False``: no file (``out`` is ignored); the run is kept in memory
    (:class:`teleopd.record.memory.MemoryRecorder`) and returned as ``RunResult.run``, the same data
    :func:`teleopd.record.reader.read_run` would read from the file (the sweep's runs without a recording).
    """
    params = load_params([scenario, *config_files], list(overrides))
    if duration_s is None:
        duration_s = float(params.sim.duration_s)
    if not recording:
        out = None
    elif out is None:
        out = SIM_OUT_DIR / f"{scenario.stem}_{params.mode.value}.mcap"
    clock: Clock = MonotonicClock() if realtime else VirtualClock()
    return _run(
        params,
        clock,
        out,
        seed,
        duration_s,
        {"scenario": scenario.stem, "clock": "real" if realtime else "virtual"},
        progress(duration_s) if progress is not None else None,
        console_script=True,
    )


@dataclass
class _Service:
    """The daemon's service side: systemd hooks and the control socket (built by :func:`run_daemon`)."""

    hooks: ServiceHooks
    socket_path: Path
    socket_group: str | None
    params: ServiceParams

    def make_server(self, daemon: Daemon) -> Any:
        from teleopd.service.control import ControlServer

        p = self.params
        return ControlServer(
            self.socket_path,
            daemon.handle_command,
            group=self.socket_group,
            max_request_bytes=p.max_request_bytes,
            commands=CONTROL_COMMANDS,
            reply_timeout_s=COMMAND_TIMEOUT_S + 2.0,
            request_timeout_s=p.request_timeout_s,
            max_clients=p.max_clients,
            max_clients_per_peer=p.max_clients_per_peer,
            max_connections_per_s=p.max_connections_per_s,
            max_connections_per_peer_per_s=p.max_connections_per_peer_per_s,
        )


def run_daemon(
    *,
    config_files: Sequence[Path] = (),
    overrides: Sequence[str] = (),
    out: Path | None = None,
    seed: int = 0,
    duration_s: float | None = None,
    install_signals: Callable[[Callable[[], None]], None] | None = None,
    env: Mapping[str, str] | None = None,
    control_socket: bool = True,
    console_script: bool = False,
) -> RunResult:
    """The foreground daemon on the real clock until stopped (the embedded sim world by default).

    The recording goes to ``out`` or, by default, a new ``teleopd-<UTC start>.mcap`` in the service's
    recording directory (older ones rotated by ``service.recording_max_total_bytes``); the control socket
    (``control_socket``) and systemd's notify protocol (when ``NOTIFY_SOCKET`` is set) are served.
    ``env`` defaults to the process environment.
    """
    from teleopd.service.client import default_socket_path
    from teleopd.service.notify import SystemdNotifier
    from teleopd.service.paths import recording_dir, rotate_recordings, unique_recording_path

    params = load_params(list(config_files), list(overrides))
    environ: Mapping[str, str] = os.environ if env is None else env
    sp = params.service
    if out is None:
        directory = recording_dir(environ, sp.recording_dir or None)
        directory.mkdir(parents=True, exist_ok=True)
        out = unique_recording_path(directory, datetime.now(UTC))
        deleted = rotate_recordings(directory, sp.recording_max_total_bytes, keep=[out])
        if deleted:
            _log.info("recordings_rotated", deleted=[str(p) for p in deleted], directory=str(directory))
    service = _Service(
        hooks=SystemdNotifier(environ),
        socket_path=default_socket_path(environ, sp.control_socket or None),
        socket_group=sp.socket_group or None,
        params=sp,
    )
    return _run(
        params,
        MonotonicClock(),
        out,
        seed,
        duration_s,
        {"clock": "real"},
        None,
        install_signals,
        service if control_socket else None,
        console_script=console_script,
        apply_realtime=True,
    )
