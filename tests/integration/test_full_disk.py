"""A disk that fills up mid-run stops the recording with an error event, not the control loops."""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
from pathlib import Path


def test_a_full_disk_mid_run_is_reported_and_the_loops_fly_on_to_the_end(tmp_path: Path) -> None:
    def small_disk() -> None:  # (in the child) files may grow to 200 kB, then writes fail
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, 200_000))

    out = tmp_path / "run.mcap"
    run = subprocess.run(
        [
            *(sys.executable, "-m", "teleopd", "run", "--duration", "6", "--out", str(out)),
            *("--set", f"service.control_socket={tmp_path / 'ctl.sock'}"),
        ],
        preexec_fn=small_disk,
        capture_output=True,
        text=True,
        timeout=60,
    )
    events = []
    for line in run.stderr.splitlines():
        if line.startswith("{"):
            events.append(json.loads(line))
    names = [e["event"] for e in events]
    # then the failure is an error event while running, the run still ends at its duration after the
    # safe stop, and the exit says the recording failed
    assert "recording_error" in names
    error = next(e for e in events if e["event"] == "recording_error")
    stopped = next(e for e in events if e["event"] == "stopped")
    assert error["timestamp"] < stopped["timestamp"]
    assert stopped["ran_s"] >= 6.0
    # and the control loop went on sending setpoints after the failure: at least a second's worth more
    # (a rate is not asserted here: a loaded CI host runs the 250 Hz loop slower)
    assert error["setpoints_sent"] < 3 * 250, "the disk filled early in the run"
    assert stopped["setpoints_sent"] > error["setpoints_sent"] + 250
    assert "File too large" in stopped["recording_error"]
    assert run.returncode == 3
    assert "the writer failed" in run.stderr and "File too large" in run.stderr
    assert out.stat().st_size <= 200_000
