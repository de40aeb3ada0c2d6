"""teleopd sweep end to end: a row equals `teleopd sim` + `teleopd report --json` of the same run; the same
table whatever the workers, the backend (a local two-CPU Ray) or a kill and --resume; Ctrl-C keeps the
finished rows; K worst recordings kept."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pandas as pd
import pytest
import yaml

from teleopd.cli import main
from teleopd.study.design import design_points, world_seed
from teleopd.study.spec import load_spec

AIR = {"sim.autopilot.start": "air_offboard", "console.actions": []}


def write_spec(
    path: Path, *, samples: int, duration_s: float, variants: dict[str, Any] | None = None
) -> Path:
    spec = {
        "scenario": "plug_pull",
        "duration_s": duration_s,
        "set": AIR,
        "variants": variants
        or {
            "baseline": {"mode": "baseline"},
            "rebase": {"mode": "proposed", "set": {"recovery.force_compensation": "rebase"}},
        },
        "parameters": {
            "sim.operator.reaction_time_s": {"range": [0.15, 0.6]},
            "sim.uam.mass_kg": {"values": [2.43, 2.7, 2.97]},
        },
        "design": {"kind": "random", "samples": samples, "seed": 5},
    }
    path.write_text(yaml.safe_dump(spec, sort_keys=False))
    return path


def table(directory: Path) -> pd.DataFrame:
    return (
        pd.read_csv(directory / "results.csv")
        .drop(columns=["wall_s"])
        .sort_values(["run", "variant"])
        .reset_index(drop=True)
    )


def sweep_cli(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "teleopd", "sweep", *args, "--no-progress"],
        env={**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
    )


def rows_in(path: Path) -> int:
    return max(0, len(path.read_text().splitlines()) - 1) if path.exists() else 0


def wait_rows(path: Path, n: int, proc: subprocess.Popen[bytes], limit_s: float = 240.0) -> None:
    end = time.monotonic() + limit_s
    while rows_in(path) < n:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < end, f"{path}: fewer than {n} rows after {limit_s} s"
        time.sleep(0.2)


def test_a_sweep_row_equals_the_report_of_the_same_run_flown_by_teleopd_sim(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    # given a one-sample sweep long enough for the release (~17 s) and the detection, flown without a
    # recording, and again keeping its recording
    spec_path = write_spec(
        tmp_path / "one.yaml", samples=1, duration_s=18.5, variants={"p": {"mode": "proposed"}}
    )
    for name, extra in (("memory", []), ("recorded", ["--keep-recordings", "1"])):
        assert (
            main(
                [
                    "sweep",
                    str(spec_path),
                    "--out",
                    str(tmp_path / name),
                    "--workers",
                    "1",
                    "--no-progress",
                    *extra,
                ]
            )
            == 0
        )
    capsys.readouterr()
    # when the same run is flown by `teleopd sim` and reported by `teleopd report --json`
    spec = load_spec(spec_path)
    point = design_points(spec)[0]
    sets = [x for option in spec.overrides(spec.variant("p"), point) for x in ("--set", option)]
    mcap = tmp_path / "sim.mcap"
    argv = [
        "sim",
        "--out",
        str(mcap),
        "--seed",
        str(world_seed(5, 0)),
        "--duration",
        "18.5",
        "--no-progress",
        *sets,
    ]
    assert main(argv) == 0
    capsys.readouterr()
    assert main(["report", "--json", str(mcap)]) == 0
    report = json.loads(capsys.readouterr().out)
    # then every metric of the report is the sweep row's, with and without a recording
    assert report["t_e_s"] is not None and report["overshoot_m"] is not None  # a run with a recovery
    for name in ("memory", "recorded"):
        row = pd.read_csv(tmp_path / name / "results.csv", keep_default_na=False).iloc[0]
        assert row["status"] == "ok"
        for key, value in report.items():
            cell = row[key]
            if value is None:
                assert cell == "", (name, key)
            elif isinstance(value, bool):
                assert str(cell) == str(value), (name, key)
            else:
                assert cell == value, (name, key)
    assert [p.name for p in (tmp_path / "recorded" / "recordings").iterdir()] == ["run00000_p.mcap"]


def test_the_table_is_the_same_whatever_the_workers_the_backend_or_a_kill_and_resume(tmp_path: Path) -> None:
    spec_path = write_spec(tmp_path / "s.yaml", samples=4, duration_s=1.5)
    # given the sweep flown by two local workers
    assert (
        main(["sweep", str(spec_path), "--out", str(tmp_path / "two"), "--workers", "2", "--no-progress"])
        == 0
    )
    reference = table(tmp_path / "two")
    assert len(reference) == 8 and set(reference["status"]) == {"ok"}
    # when it is flown by one worker, killed (SIGKILL) after 3 rows, and resumed
    killed = tmp_path / "killed"
    proc = sweep_cli(str(spec_path), "--out", str(killed), "--workers", "1")
    wait_rows(killed / "results.csv", 3, proc)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    kept = rows_in(killed / "results.csv")
    assert 3 <= kept < 8
    resumed = sweep_cli(str(spec_path), "--out", str(killed), "--workers", "1", "--resume")
    _, err = resumed.communicate(timeout=300)
    assert resumed.returncode == 0, err.decode()
    # and by Ray on a local two-CPU instance
    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    try:
        code = main(
            [
                "sweep",
                str(spec_path),
                "--out",
                str(tmp_path / "ray"),
                "--backend",
                "ray",
                "--workers",
                "2",
                "--no-progress",
            ]
        )
    finally:
        ray.shutdown()
    assert code == 0
    # then the three tables are the same (wall_s aside), rows in the same order
    pd.testing.assert_frame_equal(table(killed), reference)
    pd.testing.assert_frame_equal(table(tmp_path / "ray"), reference)
    assert (killed / "results.csv").read_text().splitlines()[0] == (
        tmp_path / "two" / "results.csv"
    ).read_text().splitlines()[0]
    summary = json.loads((killed / "summary.json").read_text())
    assert summary["complete"] and summary["rows"] == 8


def test_ctrl_c_stops_cleanly_keeping_the_finished_rows_and_resume_needs_the_same_spec(
    tmp_path: Path,
) -> None:
    spec_path = write_spec(tmp_path / "s.yaml", samples=6, duration_s=1.5)
    out = tmp_path / "out"
    proc = sweep_cli(str(spec_path), "--out", str(out), "--workers", "1")
    wait_rows(out / "results.csv", 2, proc)
    os.killpg(proc.pid, signal.SIGINT)  # what a Ctrl-C sends: the whole process group
    stdout, _ = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signal.SIGINT
    assert b"--resume" in stdout
    frame = pd.read_csv(out / "results.csv")
    assert 2 <= len(frame) < 12 and set(frame["status"]) == {"ok"}
    assert not json.loads((out / "summary.json").read_text())["complete"]
    # a different spec cannot resume it, and without --resume the folder is refused
    other = write_spec(tmp_path / "other.yaml", samples=7, duration_s=1.5)
    assert main(["sweep", str(other), "--out", str(out), "--resume", "--no-progress"]) == 3
    assert main(["sweep", str(spec_path), "--out", str(out), "--no-progress"]) == 3
