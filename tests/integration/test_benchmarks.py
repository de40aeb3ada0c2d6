"""The benchmark scripts of ``bench/`` still run and print their figures (short runs; no timing is asserted:
figures belong to the benchmarks themselves, design rule on benchmarks)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

BENCH = Path(__file__).resolve().parents[2] / "bench"

CASES = {
    "haptic_loop.py": (["--seconds", "2"], r"haptic task: target 500 Hz, achieved [\d.]+ Hz"),
    "natnet_parse.py": (
        ["--calls", "200", "--latency-samples", "50"],
        r"datagram-to-mailbox latency on loopback \(50 frames\): sendto -> receive callback median \d+ us",
    ),
    "control_step.py": (["--ticks", "150"], r"full step \(control \+ 1 haptic ticks\)\s+median\s+[\d.]+ us"),
    "sim_speed.py": (["--duration", "0.5"], r"0\.5 s simulated in [\d.]+ s wall .*x[\d.]+ real time"),
    "under_load.py": (
        ["--duration", "1", "--worlds", "embedded", "--cases", "quiet-none"],
        r"embedded quiet-none  \[none 0\] haptic [\d.]+ Hz p50 [\d.]+ p99 [\d.]+ max [\d.]+ ms, overruns \d+",
    ),
    "foxglove_live.py": (
        ["--duration", "1.5", "--cases", "off,churn", "--repeat", "1"],
        r"churn\s+haptic [\d.]+ Hz p50 [\d.]+ p99 [\d.]+ max [\d.]+ ms, overruns \d+.*\n"
        r"\s+daemon process [\d.]+ s CPU .*; live view sent \d+ dropped \d+; client: \d+ sessions",
    ),
    "servo_bus.py": (["--seconds", "0.3"], r"event-loop busy time per tick .* median [\d.]+ us"),
    "autopilot_link.py": (
        ["--duration-s", "0.3", "--rates", "250", "--micro-n", "200"],
        r"\[peers process, loop sleep\] control\s+250 Hz, sync mocap, mocap\s+250 Hz: "
        r"arrival -> wire p50 [\d.]+ ms, p99 [\d.]+ ms",
    ),
}


@pytest.mark.parametrize("script", sorted(CASES))
def test_the_benchmark_runs_and_prints_its_figures_and_the_host_speed(script: str) -> None:
    args, figure = CASES[script]
    done = subprocess.run(
        [sys.executable, str(BENCH / script), *args], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert re.search(figure, done.stdout), done.stdout[-2000:]
    speeds = re.findall(
        r"host speed \((before|after)\): 1 M-iteration Python loop in \d+ ms; a 1 ms sleep", done.stdout
    )
    assert speeds == ["before", "after"], done.stdout[-2000:]


def test_a_benchmark_given_too_few_ticks_says_which_argument_and_the_least_it_takes() -> None:
    done = subprocess.run(
        [sys.executable, str(BENCH / "control_step.py"), "--ticks", "5"], capture_output=True, text=True
    )
    assert done.returncode == 2
    assert "--ticks: found 5, expected at least 102" in done.stderr


def test_run_all_writes_one_row_per_figure_with_its_goal_verdict_host_line_and_commit(tmp_path: Path) -> None:
    out = tmp_path / "benchmarks.md"
    done = subprocess.run(
        [sys.executable, str(BENCH / "run_all.py"), "--quick", "--only", "control_step", "--out", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    rows = [ln for ln in out.read_text().splitlines() if ln.startswith("| `control_step.py`")]
    assert len(rows) == 2, out.read_text()
    full = next(r for r in rows if "full step median" in r)
    cells = [c.strip() for c in full.strip("|").split("|")]
    assert cells[2] == "<= 100 us"
    value = float(cells[3].removesuffix(" us"))
    assert cells[4] == ("met" if value <= 100 else "**not met**")
    assert re.fullmatch(r"loop \d+ -> \d+ ms, sleep late p99 [\d.]+ ms", cells[5])
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC, [0-9a-f]+(\+changes)?, quick", cells[6])
    stored = json.loads(out.with_suffix(".json").read_text())
    assert [r["script"] for r in stored] == ["control_step.py"]
    assert {f["name"] for f in stored[0]["figures"]} == {
        "control tick median",
        "full step median (control + 1 haptic)",
    }


def test_run_all_refuses_an_unknown_benchmark_name_and_lists_the_known_ones(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, str(BENCH / "run_all.py"), "--only", "nope", "--out", str(tmp_path / "b.md")],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2
    assert "--only: unknown nope; expected some of control_step" in done.stderr
    assert not (tmp_path / "b.md").exists()


def test_the_live_view_benchmark_runs_its_client_in_a_niced_child_process() -> None:
    args, pattern = CASES["foxglove_live.py"]
    done = subprocess.run(
        [sys.executable, str(BENCH / "foxglove_live.py"), *args, "--client-nice", "5"],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert re.search(pattern, done.stdout), done.stdout[-2000:]
    assert "live view churn (client at nice 5): haptic lateness p99 / off's" in done.stdout


def test_the_live_view_benchmark_refuses_a_niceness_outside_0_to_19() -> None:
    done = subprocess.run(
        [sys.executable, str(BENCH / "foxglove_live.py"), "--client-nice", "25"],
        capture_output=True,
        text=True,
    )
    assert done.returncode == 2
    assert "--client-nice: found 25, expected 0..19" in done.stderr
