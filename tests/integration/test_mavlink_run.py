"""teleopd with the autopilot on the MAVLink driver against the PX4-like emulator (issue 5, Done-when).

Two runs on the real clock over UDP loopback:

* in-process: the daemon (simulated haptic arm, UAM arm and mocap) with its autopilot on the driver,
  the emulator flying the daemon's own simulated world, so the mocap sees what PX4 flies. Setpoints
  stream at the control rate from start-up; the operator's ``offboard`` (the control socket's
  ``Daemon.handle_command``) is accepted; a scripted link loss is survived (the driver reports it and
  PX4's offboard-loss failsafe takes over; heartbeats return, the stream resumes and the operator can
  take over again); the stop commands hold because teleopd was steering.
* a subprocess ``teleopd run --set devices.autopilot.driver=mavlink --set devices.autopilot.url=...``
  stopped by SIGTERM: exit code 0, a finished recording with ``/autopilot/status``, and hold commanded
  on the way out (the emulator starts armed in OFFBOARD).

Rates are checked with generous bounds only (a shared machine); ``bench/autopilot_link.py`` measures.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import sys
from collections.abc import Callable
from pathlib import Path

from recorders import MemoryRecorder

from drivers.emulators.px4 import Px4Emulator
from drivers.mavlink.autopilot import MavlinkAutopilot
from teleopd.clock import MonotonicClock
from teleopd.daemon import Daemon
from teleopd.messages import HealthState
from teleopd.record.reader import read_run
from teleopd.wiring import build_devices, load_params

RATE_SANITY_FRACTION = 0.4
"""The stream must reach at least 40 % of the control rate: a sanity bound only (on a shared 2-core
machine under load the scheduler skips late ticks). The strict property is one setpoint per tick:
what the emulator receives equals what the control task sent."""
FAST_HEARTBEAT_HZ = 10.0
"""The emulator's heartbeat rate here (PX4: 1 Hz), with a 0.5 s driver timeout, to keep the test short."""


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def until(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    loop = asyncio.get_running_loop()
    end = loop.time() + timeout_s
    while not cond():
        if loop.time() > end:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(0.01)


async def stream_window(
    emu: Px4Emulator, daemon: Daemon, clock: MonotonicClock, window_s: float
) -> tuple[float, int, int]:
    """Over ``window_s``: the rate the emulator received setpoints at [Hz], how many it received, and how
    many the daemon's control ticks sent."""
    n0, s0, t0 = emu.setpoints_received, daemon.setpoints_sent, clock.now()
    await asyncio.sleep(window_s)
    n1, s1, t1 = emu.setpoints_received, daemon.setpoints_sent, clock.now()
    return (n1 - n0) / (t1 - t0), n1 - n0, s1 - s0


def test_daemon_on_the_emulator_streams_takes_offboard_survives_a_link_loss_and_holds_on_stop() -> None:
    async def body() -> None:
        port = free_udp_port()
        params = load_params(
            [],
            [
                "devices.autopilot.driver=mavlink",
                f"devices.autopilot.url=udpin:127.0.0.1:{port}",
                "devices.autopilot.heartbeat_timeout_s=0.5",
            ],
        )
        clock = MonotonicClock()
        devices = build_devices(params, clock, seed=0)
        ap = devices.autopilot
        assert isinstance(ap, MavlinkAutopilot)
        # the emulator flies the daemon's world (so the simulated mocap sees what PX4 does)
        emu = Px4Emulator(
            clock,
            devices.world,
            target=("127.0.0.1", port),
            heartbeat_rate_hz=FAST_HEARTBEAT_HZ,
            start_armed=True,
        )
        await emu.start()
        rec = MemoryRecorder()
        daemon = Daemon(params, devices, clock, rec)
        run = asyncio.create_task(daemon.run())
        try:
            # given the daemon running: setpoints stream at the control rate from start-up, before
            # anyone asked for OFFBOARD (PX4 armed in POSCTL ignores them but sees the proof of life)
            await until(lambda: emu.setpoints_received > 50, 30.0, "the setpoint stream")
            assert emu.mode == "POSCTL"
            rate, received, sent = await stream_window(emu, daemon, clock, 1.0)
            assert abs(received - sent) <= 2, "one setpoint per control tick reaches PX4 (+-2 in flight)"
            assert rate > RATE_SANITY_FRACTION * params.control_hz
            last = emu.last_setpoint
            assert last is not None and last.kind == "body_rate" and last.thrust_normalized is not None
            # and PX4's accelerometer (HIGHRES_IMU, asked at 250 Hz) reaches the daemon's attitude reading
            # (the world's sim.imu is on: hovering, about g up in body FLU)
            att = ap.latest_attitude()
            assert ap.imu_received > 100 and att is not None and att.specific_force_m_s2 is not None
            assert 7.0 < att.specific_force_m_s2[2] < 13.0

            # when the operator asks for OFFBOARD, PX4 accepts it (the stream is alive)
            reply = await daemon.handle_command("offboard", {})
            assert reply["outcome"] == "accepted" and emu.mode == "OFFBOARD"
            await until(lambda: ap.status().offboard_under_control, 2.0, "teleopd steering")

            # when the link is cut for 1.5 s (longer than the heartbeat timeout and COM_OF_LOSS_T)
            emu.set_link_loss(True)
            await until(lambda: not ap.status().connected, 3.0, "the link reported lost")
            assert ap.health().state is HealthState.LOST
            await asyncio.sleep(1.5)
            assert not run.done(), "the daemon runs on through the loss"
            emu.set_link_loss(False)
            # then PX4's own offboard-loss failsafe took over during the cut (nothing re-sent a setpoint);
            # heartbeats return and the stream resumes
            assert any(t.text == "Failsafe activated" for t in emu.statustexts)
            await until(lambda: ap.status().connected, 3.0, "the link back")
            n = emu.setpoints_received
            await until(lambda: emu.setpoints_received > n + 50, 5.0, "the stream resumed")
            assert ap.link_losses == 1
            # (PX4 >= 1.14 returns to OFFBOARD by itself once setpoints are fresh again; when the driver
            # saw the fallback mode's heartbeat first, it reported a mode loss meanwhile)
            assert ap.mode_losses <= 1
            statuses = rec.messages["/autopilot/status"]
            assert any(not s["connected"] for s in statuses) and statuses[-1]["connected"]

            # the operator takes over again
            reply = await daemon.handle_command("offboard", {})
            assert reply["outcome"] == "accepted"
            await until(lambda: ap.status().offboard_under_control, 2.0, "teleopd steering again")
        finally:
            # when the daemon stops, it commands hold because it was steering
            daemon.request_stop()
            await asyncio.wait_for(run, 10.0)
            mode_after = emu.mode
            await emu.stop()
        assert mode_after == "LOITER"

    asyncio.run(body())


def test_teleopd_run_subprocess_on_the_emulator_stops_cleanly_on_sigterm_and_holds(tmp_path: Path) -> None:
    async def body() -> None:
        port = free_udp_port()
        out = tmp_path / "run.mcap"
        clock = MonotonicClock()
        # given PX4 armed in OFFBOARD (waiting for setpoints, as on a rehearsal start)
        emu = Px4Emulator(
            clock,
            None,
            target=("127.0.0.1", port),
            start_mode="OFFBOARD",
            start_armed=True,
            start_position_m=(0.0, 0.0, 1.0),
        )
        await emu.start()
        proc = await asyncio.create_subprocess_exec(
            sys.executable,
            "-m",
            "teleopd.cli",
            "run",
            "--out",
            str(out),
            "--set",
            "devices.autopilot.driver=mavlink",
            "--set",
            f"devices.autopilot.url=udpin:127.0.0.1:{port}",
            stdout=asyncio.subprocess.PIPE,
            stderr=asyncio.subprocess.PIPE,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        try:
            # when teleopd run has streamed setpoints for a while (imports take seconds on a loaded box)
            await until(lambda: emu.setpoints_received > 0 or proc.returncode is not None, 120.0, "setpoints")
            assert proc.returncode is None
            n0, t0 = emu.setpoints_received, clock.now()
            await asyncio.sleep(2.0)
            rate = (emu.setpoints_received - n0) / (clock.now() - t0)
            proc.send_signal(signal.SIGTERM)
            _, err = await asyncio.wait_for(proc.communicate(), 60.0)
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
            mode_after = emu.mode
            await emu.stop()
        # then it exits 0 with a finished recording, having streamed at about the control rate, and
        # commanded hold on the way out (it was steering: armed, OFFBOARD, streaming)
        assert proc.returncode == 0, err.decode()
        assert rate > RATE_SANITY_FRACTION * 250.0
        assert mode_after == "LOITER", err.decode()[-3000:]
        recording = read_run(out)
        assert not recording.truncated
        statuses = recording.messages["/autopilot/status"]
        assert statuses and any(s["connected"] and s["mode"] == "OFFBOARD" for s in statuses)

    asyncio.run(body())
