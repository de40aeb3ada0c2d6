"""The whole mission on the wire: `teleopd emulate` (Protocol 2.0 servos on ptys, a PX4-like autopilot
on UDP, a Motive-like NatNet server on UDP, all over one simulated world) and `teleopd run` with the
four real drivers pointed at them, as a user rehearses before a flight."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import warnings
from pathlib import Path

import yaml

from teleopd.record.reader import read_run
from teleopd.report import compute_report

DURATION_S = 24
"""Daemon seconds: the plug comes out ~16 s after the daemon's first setpoint (the world's person waits
for it), recovery lasts T_e = 5 s."""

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
                *(sys.executable, "-m", "teleopd", "run", *command[2:]),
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
    health = [m["devices"] for m in recording.messages["/diagnostics/devices"]]
    for name in ("autopilot", "mocap"):  # (a loaded machine may degrade a second here and there)
        assert sum(h[name]["state"] == "ok" for h in health) > len(health) / 2, name
    # (the Dynamixel buses are often `degraded` here: reads late under load, README "Rehearsing on the
    # wire"; they must never be lost)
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
