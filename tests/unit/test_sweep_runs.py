"""A sweep's runs (teleopd.study.task.fly, teleopd.study.local): failed runs are rows, the local pool's rows
do not depend on its workers, a dead or stuck worker costs one row, a stop keeps what finished."""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Any

import pytest

from teleopd.config import resolve_scenario
from teleopd.record.reader import Run
from teleopd.runner import RunResult
from teleopd.study import local
from teleopd.study.task import RunTask, fly

AIR = ("sim.autopilot.start=air_offboard", "console.actions=[]")


def task(run: int, **more: Any) -> RunTask:
    fields: dict[str, Any] = {
        "run": run,
        "variant": "v",
        "seed": 100 + run,
        "scenario": str(resolve_scenario("plug_pull")),
        "overrides": AIR,
        "duration_s": 1.0,
        "parameters": (("sim.uam.mass_kg", 2.7),),
    }
    fields.update(more)
    return RunTask(**fields)


def test_an_exception_in_a_run_is_a_failed_row_with_its_error() -> None:
    row = fly(task(0, overrides=(*AIR, "sim.uam.mass_kg=-1")))
    assert row["status"] == "failed"
    assert row["error"].startswith("ConfigError:") and "sim.uam.mass_kg" in row["error"]
    assert row["run"] == 0 and row["seed"] == 100 and row["sim.uam.mass_kg"] == 2.7
    assert row["overshoot_m"] is None


def test_a_run_past_its_timeout_is_a_failed_row() -> None:
    row = fly(task(0, timeout_s=1e-6))
    assert row["status"] == "failed"
    assert row["error"].startswith("RunTimeoutError: timeout:")


def test_a_run_with_lost_values_is_a_failed_row_that_keeps_its_metrics(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    import teleopd.runner

    state = [
        {"t": 0.1 * k, "p_m": [0.0, 0.0, 1.0], "euler_rad": [0.0, 0.0, None if k == 3 else 0.0]}
        for k in range(10)
    ]
    run = Run(
        path=Path("<memory>"), metadata={"teleopd": {"mode": "baseline"}}, messages={"/uam/state": state}
    )
    monkeypatch.setattr(
        teleopd.runner, "run_simulation", lambda **_: RunResult(Path("<memory>"), 1.0, 0.1, {}, run)
    )
    row = fly(task(0))
    assert row["status"] == "failed" and "nan_count" in row["error"]
    assert row["nan_count"] == 1 and row["mode"] == "baseline"


def fake_fly(t: RunTask) -> dict[str, Any]:
    """A run without a simulation: its row from the task alone; run 13 kills its worker, run 14 hangs."""
    if t.run == 13:
        os._exit(3)
    if t.run == 14:
        time.sleep(60.0)
    return {
        "run": t.run,
        "variant": t.variant,
        "seed": t.seed,
        "status": "ok",
        "wall_s": 0.0,
        "pid": os.getpid(),
    }


def fly_all(
    tasks: list[RunTask], workers: int, stop_after: int | None = None
) -> tuple[bool, list[dict[str, Any]]]:
    rows: list[dict[str, Any]] = []
    complete = local.run_local(
        tasks, workers, rows.append, lambda: stop_after is not None and len(rows) >= stop_after
    )
    return complete, rows


def test_the_pool_s_rows_do_not_depend_on_its_workers(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(local, "fly", fake_fly)  # the forked workers inherit it
    tasks = [task(i) for i in range(9)]
    results = {}
    for workers in (1, 3):
        complete, rows = fly_all(tasks, workers)
        assert complete
        results[workers] = sorted((r["run"], r["variant"], r["seed"]) for r in rows)
        assert len({r["pid"] for r in rows}) == workers  # every worker flew some
    assert results[1] == results[3] == [(i, "v", 100 + i) for i in range(9)]


def test_a_worker_that_dies_costs_its_run_a_failed_row_and_is_replaced(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(local, "fly", fake_fly)
    complete, rows = fly_all([task(12), task(13), task(15), task(16)], 1)
    assert complete
    by_run = {r["run"]: r for r in rows}
    assert by_run[13]["status"] == "failed" and "exit code 3" in by_run[13]["error"]
    assert all(by_run[i]["status"] == "ok" for i in (12, 15, 16))


def test_a_worker_stuck_past_the_timeout_grace_is_killed_and_its_run_failed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(local, "fly", fake_fly)
    monkeypatch.setattr(local, "HARD_TIMEOUT_GRACE_S", 0.0)
    complete, rows = fly_all([task(14, timeout_s=0.5), task(15, timeout_s=0.5)], 1)
    assert complete
    by_run = {r["run"]: r for r in rows}
    assert by_run[14]["status"] == "failed" and "killed" in by_run[14]["error"]
    assert by_run[15]["status"] == "ok"


def test_a_stop_returns_with_the_rows_finished_so_far(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(local, "fly", fake_fly)
    complete, rows = fly_all([task(i) for i in range(6)], 1, stop_after=2)
    assert not complete
    assert [r["run"] for r in rows] == [0, 1]


def test_only_the_k_worst_recordings_of_each_variant_are_kept(tmp_path: Path) -> None:
    from teleopd.study.sweep import _KeptRecordings

    kept = _KeptRecordings(2, tmp_path)
    rows = [
        {"run": 0, "variant": "a", "status": "ok", "overshoot_m": 0.5},
        {"run": 1, "variant": "a", "status": "ok", "overshoot_m": 0.9},
        {"run": 2, "variant": "a", "status": "ok", "overshoot_m": 0.1},
        {"run": 3, "variant": "a", "status": "ok", "overshoot_m": None},  # missed detection: worse
        {"run": 4, "variant": "b", "status": "failed", "overshoot_m": None},
        {"run": 5, "variant": "b", "status": "ok", "overshoot_m": 0.2},
        {"run": 6, "variant": "b", "status": "ok", "overshoot_m": 0.1},
    ]
    for r in rows:
        kept.path(r).write_bytes(b"mcap")
        kept.offer(r)
    (tmp_path / "run00007_a.mcap").write_bytes(b"cut short by a stop")
    kept.tidy(rows)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "run00001_a.mcap",
        "run00003_a.mcap",
        "run00004_b.mcap",
        "run00005_b.mcap",
    ]
