"""results.csv (teleopd.study.results): cells that read back, a partial last line cut on resume, another
spec's table refused, the final sort."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from teleopd.errors import TeleopdError
from teleopd.study.results import cell, open_results, parse_cell, read_rows, sort_results

HEADER = ["run", "variant", "x", "ok", "error", "wall_s"]


@pytest.mark.parametrize("value", [None, True, False, 3, 0.1 + 0.2, 1e-7, -2.5e300, "proposed"])
def test_a_cell_reads_back_to_its_value(value: object) -> None:
    assert parse_cell(cell(value)) == value


def test_an_error_cell_is_one_line() -> None:
    assert cell("a\nb  c") == "a b c"


def test_a_partial_last_line_is_cut_when_the_table_is_reopened(tmp_path: Path) -> None:
    path = tmp_path / "results.csv"
    writer, rows = open_results(path, HEADER)
    writer.append({"run": 0, "variant": "b", "x": 0.5, "ok": True, "error": 'x, "quoted"', "wall_s": 1.0})
    writer.close()
    with path.open("a") as fh:
        fh.write("1,b,0.7")  # a kill mid-write
    writer, rows = open_results(path, HEADER)
    writer.append({"run": 1, "variant": "b", "x": 0.7, "ok": False, "wall_s": 2.0})
    writer.close()
    assert [r["run"] for r in rows] == [0]
    assert rows[0]["error"] == 'x, "quoted"'
    frame = pd.read_csv(path)
    assert list(frame["run"]) == [0, 1] and list(frame["x"]) == [0.5, 0.7]


def test_another_spec_s_table_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "results.csv"
    open_results(path, HEADER)[0].close()
    with pytest.raises(TeleopdError, match="another spec"):
        open_results(path, [*HEADER, "y"])


def test_the_final_sort_orders_rows_by_run_then_the_spec_s_variant_order(tmp_path: Path) -> None:
    path = tmp_path / "results.csv"
    writer, _ = open_results(path, HEADER)
    for run, variant in ((1, "b"), (0, "a"), (0, "b"), (1, "a")):
        writer.append({"run": run, "variant": variant})
    writer.close()
    sort_results(path, HEADER, ["b", "a"])
    assert [(r["run"], r["variant"]) for r in read_rows(path)] == [(0, "b"), (0, "a"), (1, "b"), (1, "a")]
