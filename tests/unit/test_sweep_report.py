"""teleopd sweep-report (teleopd.study.report): each variant's figures over a small sweep, the ratio sample
by sample, the counts, and the files."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml

from teleopd.cli import main
from teleopd.study.report import load_sweep, sensitivity, summarize
from teleopd.study.results import METRICS, write_rows

R, F = "sim.operator.reaction_time_s", "sim.plug.withdrawal_force_n"
HEADER = ["run", "variant", "seed", R, F, *METRICS, "status", "error", "wall_s"]
BASE_OVERSHOOT = [1.0, 2.0, 4.0, 0.5, 1.0]
MINE_OVERSHOOT = [0.5, 1.5, 1.0, None, 2.0]  # run 3: released, never detected; run 4: failed


def row(run: int, variant: str, overshoot: float | None, **more: Any) -> dict[str, Any]:
    out: dict[str, Any] = dict.fromkeys(HEADER)
    out.update(
        run=run,
        variant=variant,
        seed=run,
        status="ok",
        wall_s=1.0,
        detections_before_release=0,
        t_release_s=17.0,
        t_e_s=None if overshoot is None else 17.05,
        detection_delay_s=None if overshoot is None else 0.05 * (run + 1),
        overshoot_m=overshoot,
    )
    out[R] = 0.15 + 0.1 * run
    out[F] = 5.0 + 4.0 * run
    out.update(more)
    return out


@pytest.fixture
def sweep_dir(tmp_path: Path) -> Path:
    spec = {
        "variants": {"baseline": {"mode": "baseline", "set": {}}, "mine": {"mode": "proposed", "set": {}}},
        "parameters": {R: {"range": [0.15, 0.6]}, F: {"range": [5.0, 25.0]}},
    }
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    rows = [row(i, "baseline", v) for i, v in enumerate(BASE_OVERSHOOT)]
    rows[1]["detections_before_release"] = 2
    rows += [row(i, "mine", v) for i, v in enumerate(MINE_OVERSHOOT)]
    rows[-1].update(status="failed", error="RuntimeError: boom")
    rows.append(row(5, "mine", None, t_release_s=None))  # the plug never came out
    write_rows(tmp_path / "results.csv", HEADER, rows)
    return tmp_path


def test_each_variant_has_median_p90_and_worst_of_overshoot_and_delay(sweep_dir: Path) -> None:
    figures = summarize(load_sweep(sweep_dir))
    base = figures["baseline"]["overshoot_m"]
    assert base == {
        "n": 5,
        "median": 1.0,
        "p90": pytest.approx(float(np.percentile(BASE_OVERSHOOT, 90))),
        "worst": 4.0,
    }
    mine = figures["mine"]["overshoot_m"]  # the failed run's 2.0 is not used; run 3 has none
    assert mine["n"] == 3 and mine["worst"] == 1.5 and mine["median"] == 1.0
    assert figures["baseline"]["detection_delay_s"]["worst"] == pytest.approx(0.25)


def test_the_ratio_is_taken_sample_by_sample_against_the_baseline(sweep_dir: Path) -> None:
    ratio = summarize(load_sweep(sweep_dir))["mine"]["ratio_to_baseline"]
    pairs = [0.5 / 1.0, 1.5 / 2.0, 1.0 / 4.0]  # runs 0-2 (run 3: no overshoot; run 4: failed)
    assert ratio == {"n": 3, "median": 0.5, "p90": pytest.approx(float(np.percentile(pairs, 90)))}
    assert "ratio_to_baseline" not in summarize(load_sweep(sweep_dir))["baseline"]


def test_missed_and_early_detections_and_failed_runs_are_counted(sweep_dir: Path) -> None:
    figures = summarize(load_sweep(sweep_dir))
    assert figures["mine"]["missed_detections"] == 1
    assert figures["mine"]["no_release"] == 1 and figures["baseline"]["no_release"] == 0
    assert figures["mine"]["failed"] == 1
    assert figures["baseline"]["detections_before_release"] == 1
    assert figures["baseline"]["failed"] == 0


def test_the_cli_prints_the_table_and_writes_summary_md_and_both_plots(
    sweep_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "report"
    assert main(["sweep-report", str(sweep_dir), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "overshoot / baseline, median" in printed and "0.5000" in printed
    for name in ("summary.md", "overshoot_vs_reaction.png", "ratio_map.png"):
        assert (out / name).stat().st_size > 0
    assert "![ratio_map.png](ratio_map.png)" in (out / "summary.md").read_text()


def test_the_sensitivity_finds_what_moves_the_overshoot_and_what_does_not(tmp_path: Path) -> None:
    # given 60 samples whose baseline overshoot grows 0.05 m per newton of withdrawal force and does not
    # depend on the reaction time (plus noise), and a variant at half the baseline's overshoot plus 0.1 R
    rng = np.random.default_rng(0)
    spec = {
        "variants": {"baseline": {"mode": "baseline", "set": {}}, "mine": {"mode": "proposed", "set": {}}},
        "parameters": {R: {"range": [0.15, 0.6]}, F: {"range": [5.0, 25.0]}},
    }
    (tmp_path / "spec.yaml").write_text(yaml.safe_dump(spec, sort_keys=False))
    rows = []
    for i in range(60):
        reaction, force = rng.uniform(0.15, 0.6), rng.uniform(5.0, 25.0)
        base = 0.05 * force + rng.normal(0.0, 0.02)
        for variant, overshoot in (("baseline", base), ("mine", 0.5 * base + 0.1 * reaction)):
            rows.append(row(i, variant, overshoot, **{R: reaction, F: force}))
    write_rows(tmp_path / "results.csv", HEADER, rows)
    fits = sensitivity(load_sweep(tmp_path))
    base_fit = fits["baseline"]["overshoot_m"]
    # then the force is found with its slope, the reaction time is not
    assert base_fit["n"] == 60 and base_fit["r2"] > 0.95
    assert base_fit[F]["rho"] > 0.95 and base_fit[F]["p"] < 1e-10
    assert abs(base_fit[F]["slope"] - 0.05) < 3 * base_fit[F]["slope_se"]
    assert abs(base_fit[R]["slope"]) < 3 * base_fit[R]["slope_se"] and base_fit[R]["p"] > 0.01
    # and the ratio's dependence on the reaction time is seen where the variant put one
    ratio_fit = fits["mine"]["ratio_to_baseline"]
    assert ratio_fit is not None and ratio_fit[F]["rho"] < 0 and ratio_fit[R]["rho"] > 0
    assert "ratio_to_baseline" not in fits["baseline"]


def test_the_sensitivity_is_left_out_with_too_few_runs_or_parameters_that_cannot_be_told_apart(
    sweep_dir: Path,
) -> None:
    fits = sensitivity(load_sweep(sweep_dir))
    assert fits["mine"]["overshoot_m"] is None  # 3 ok runs with an overshoot: too few for 2 parameters
    assert fits["baseline"]["overshoot_m"] is None  # 5 runs, but R and F rise together (collinear)
