"""The whole mission on the wire: `teleopd emulate` (Protocol 2.0 servos on ptys, a PX4-like autopilot
on UDP, a Motive-like NatNet server on UDP, all over one simulated world) and `teleopd run` with the
four real drivers pointed at them, as a user rehearses before a flight: the whole flight arc, from the
ground (the scenario's console script arms, takes off with the emulated PX4, takes over in OFFBOARD and
lands), with the take-over's goals checked on the emulators' own truth."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import yaml

from teleopd.config import resolve_scenario
from teleopd.record.reader import read_run
from teleopd.report import TAKEOVER_ALTITUDE_WINDOW_S, compute_report

DURATION_S = 44
"""Daemon seconds: take-off from 1.5 s, the take-over near 8 s, the plug comes out ~17 s later (the
world's person starts at the take-over), recovery lasts T_e = 5 s, the landing from ~34 s."""

KEPT_UP = 0.9
"""The host kept real time when the daemon's control task ran at >= this fraction of its rate (median
of its 1 s diagnostics). A rehearsal that fails on a host that did not keep up is tried once more (a
shared CI machine with a busy neighbour); one that fails on a host that kept up fails at once, and a
second failure fails whatever the host did."""


def rehearse(tmp_path: Path) -> None:
    """One rehearsal in ``tmp_path``: ``teleopd emulate`` and ``teleopd run`` pointed at it, then the
    assertions on the daemon's recording and the emulators' truth."""
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    emulate = subprocess.Popen(
        [
            *(sys.executable, "-m", "teleopd", "emulate", "--ephemeral-ports"),
            *("--truth-out", str(tmp_path / "truth.mcap")),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    try:
        assert emulate.stdout is not None
        banner = emulate.stdout.readline()
        assert banner.startswith("emulating haptic_bus, arm_bus, autopilot, mocap"), banner
        command = emulate.stdout.readline().split()
        assert command[:2] == ["teleopd", "run"]
        out = tmp_path / "wire.mcap"
        # when the daemon flies the scenario (the plug comes out ~16 s after its first setpoint)
        run = subprocess.run(
            [
                *(sys.executable, "-m", "teleopd", "run", "--console-script"),
                *("--config", str(resolve_scenario("plug_pull")), *command[2:]),
                *("--set", f"service.control_socket={tmp_path / 'ctl.sock'}"),
                *("--out", str(out), "--duration", str(DURATION_S)),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            env=env,
        )
    finally:
        emulate.send_signal(signal.SIGTERM)
        emulate.wait(timeout=20)
    assert run.returncode == 0, run.stderr[-3000:]
    assert emulate.returncode == 0
    recording = read_run(out)
    assert not recording.truncated
    # then every device was on its real driver and setpoints, haptic goals and mocap flowed
    devices = yaml.safe_load(recording.metadata["teleopd"]["config_yaml"])["devices"]
    assert {n: d["driver"] for n, d in devices.items()} == {
        "haptic_bus": "dynamixel",
        "arm_bus": "dynamixel",
        "autopilot": "mavlink",
        "mocap": "natnet",
    }
    sent = [m for m in recording.messages["/uam/command"] if m["sent"]]
    assert len(sent) > 2000, "setpoints streamed"
    assert len(recording.messages["/haptic/state"]) > 2000, "the haptic loop ran on the wire"
    assert "/sim/truth" not in recording.messages, "no simulated device in the daemon"
    # and nothing non-finite anywhere, every device healthy most of the time
    assert compute_report(recording).nan_count == 0
    # and the mission happened: in the emulators' world (its own truth recording) the person waited for
    # the daemon, flew the UAM to the socket, grasped and pulled the plug out; the daemon detected the
    # extraction and flew one recovery
    truth = read_run(tmp_path / "truth.mcap").messages["/sim/truth"]
    phases = [m["operator_phase"] for m in truth]
    assert phases[0] == "hover" and {"approach", "grasp", "pull"} <= set(phases), sorted(set(phases))
    assert any(m["t_release"] is not None for m in truth), "the plug came out"
    recovery = [m for m in recording.messages["/phase"] if m["phase"] == "recovery"]
    assert recovery, "the daemon detected the extraction"
    assert len({m["t_e"] for m in recovery}) == 1, "one detection, one recovery"
    # and the flight arc: off the ground by the emulated PX4's take-off, one take-over, landed and disarmed
    report = compute_report(recording)
    modes = [m["mode"] for m in recording.messages["/autopilot/status"]]
    assert modes[0] == "POSCTL" and "TAKEOFF" in modes and "LAND" in modes, sorted(set(modes))
    assert report.takeovers == 1 and report.detections_before_release == 0
    assert report.landed_at_end is True and report.disarmed_s is not None
    # and the take-over was bumpless (issue 12's goals): teleopd's thrust over the first second within
    # 15 % of m^ g, and on the emulators' truth an altitude change of at most 5 cm over the first 2 s (the
    # person there starts at the emulated PX4's OFFBOARD start and approaches hover_duration_s later)
    assert report.takeover_thrust_deviation is not None and report.takeover_thrust_deviation <= 0.15
    hover_s = yaml.safe_load(resolve_scenario("plug_pull").read_text())["sim"]["operator"]["hover_duration_s"]
    t_to = next(float(m["t"]) for m in truth if m["operator_phase"] == "approach") - hover_s
    zs = [m["p_m"][2] for m in truth if t_to <= float(m["t"]) <= t_to + TAKEOVER_ALTITUDE_WINDOW_S]
    assert len(zs) > 10 and max(abs(z - zs[0]) for z in zs) <= 0.05, (min(zs), max(zs))
    health = [m["devices"] for m in recording.messages["/diagnostics/devices"]]
    for name in ("autopilot", "mocap"):  # (a loaded machine may degrade a second here and there)
        assert sum(h[name]["state"] == "ok" for h in health) > len(health) / 2, name
    # (the Dynamixel buses are often `degraded` here: reads late under load, docs/hardware.md
    # "Rehearsing on the wire"; they must never be lost)
    for name in ("haptic_bus", "arm_bus"):
        states = [h[name]["state"] for h in health]
        assert "ok" in states and "lost" not in states, name


def host_kept_up(tmp_path: Path) -> tuple[bool, str]:
    """Whether the daemon's control task kept its rate in the rehearsal of ``tmp_path``, and its rate."""
    try:
        recording = read_run(tmp_path / "wire.mcap")
        timing = recording.messages["/diagnostics/timing"][2:]  # (the first seconds: start-up)
        config = yaml.safe_load(recording.metadata["teleopd"]["config_yaml"])
    except Exception as exc:  # no recording at all: the run itself failed, not the host
        return True, f"no recording to judge the host by ({exc!r})"
    target = float(config["rates"]["control_hz"])
    rates = sorted(m["tasks"]["control"]["rate_hz"] for m in timing)
    median = rates[len(rates) // 2] if rates else 0.0
    return median >= KEPT_UP * target, f"control task at {median:.0f} of {target:.0f} Hz (median)"


def test_the_plug_pull_mission_flies_over_the_four_real_drivers(tmp_path: Path) -> None:
    first = tmp_path / "first"
    first.mkdir()
    try:
        rehearse(first)
        return
    except AssertionError as exc:
        kept_up, how = host_kept_up(first)
        if kept_up:
            raise
        warnings.warn(f"wire rehearsal retried: the host did not keep real time ({how}): {exc}", stacklevel=1)
    second = tmp_path / "second"
    second.mkdir()
    rehearse(second)
