"""`teleopd emulate --truth-out`: the emulators' world records its own /sim/truth beside a rehearsal."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from teleopd.record.reader import read_run

RUN_S = 1.5
"""How long the emulators serve before the interrupt (wall time)."""


def test_emulate_records_the_worlds_truth_at_its_rate_and_finishes_the_file(tmp_path: Path) -> None:
    # given the mocap emulator with a truth recording at 50 Hz
    out = tmp_path / "truth.mcap"
    env = {k: v for k, v in os.environ.items() if k != "NOTIFY_SOCKET"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "teleopd", "emulate", "mocap", "--ephemeral-ports", "--truth-out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=env,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().startswith("emulating mocap")
        # when it serves for a while and is interrupted (Ctrl-C)
        t0 = time.monotonic()
        while time.monotonic() - t0 < RUN_S:
            time.sleep(0.05)  # the child runs on its own clock; this only lets wall time pass
        proc.send_signal(signal.SIGINT)
        assert proc.wait(20) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    # then the file is finished and holds the world's truth at ~50 Hz, in the /sim/truth schema
    run = read_run(out)
    truth = run.messages["/sim/truth"]
    span = truth[-1]["t"] - truth[0]["t"]
    assert span > 1.0
    assert len(truth) / span == pytest.approx(50.0, rel=0.2)
    assert set(truth[0]) >= {"t", "p_m", "f_ext_n", "attached", "t_release", "operator_phase"}
    assert truth[-1]["operator_phase"] in ("hover", "approach")
    assert "config_yaml" in run.metadata["teleopd"]


def test_emulate_refuses_a_non_positive_truth_rate(tmp_path: Path) -> None:
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleopd",
            "emulate",
            "mocap",
            "--truth-out",
            str(tmp_path / "t.mcap"),
            "--truth-hz",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "--truth-hz" in result.stderr and "expected a rate > 0" in result.stderr
