"""``DIR/results.csv``: one row per run and variant, appended as runs finish, read back on resume.

Columns: ``run``, ``variant``, ``seed``, each parameter under its config key, every field of
:class:`teleopd.report.RunReport` (what ``teleopd report --json`` prints) under its name, ``status`` (``ok``
/ ``failed``), ``error``, ``wall_s``. Cells: empty for None, ``True``/``False``, ``repr`` of floats (every
digit: the same run gives the same cell), text as is (an error on one line). ``pandas.read_csv`` reads it.

Durability: each row is one ``write`` of a whole line followed by a flush and an fsync, so a sweep killed
at any moment leaves every finished row intact and at most one partial last line, which :func:`open_results`
cuts off on resume. At the end the rows are rewritten in (run, variant) order through a temporary file
and a rename (:func:`sort_results`), so a complete sweep gives the same file whatever the order runs
finished in (except ``wall_s``).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

from teleopd.errors import TeleopdError
from teleopd.report import RunReport
from teleopd.study.spec import SweepSpec

RESULTS_FILE = "results.csv"
METRICS: tuple[str, ...] = tuple(f.name for f in dataclasses.fields(RunReport))
"""The report's fields, in its order: the metric columns."""
STATUS_OK = "ok"
STATUS_FAILED = "failed"


def columns(spec: SweepSpec) -> list[str]:
    """The header of the spec's results table."""
    return [
        "run",
        "variant",
        "seed",
        *(p.key for p in spec.parameters),
        *METRICS,
        "status",
        "error",
        "wall_s",
    ]


def cell(value: Any) -> str:
    """One value as its CSV cell (module docstring)."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "True" if value else "False"
    if isinstance(value, float):
        return repr(value)
    return " ".join(str(value).split()) if isinstance(value, str) else str(value)


def parse_cell(text: str) -> Any:
    """A cell back to a value: '' -> None, True/False, a whole number, a float (``nan`` too), else text."""
    if text == "":
        return None
    if text in ("True", "False"):
        return text == "True"
    try:
        return int(text)
    except ValueError:
        pass
    try:
        return float(text)
    except ValueError:
        return text


def _line(header: Sequence[str], row: Mapping[str, Any]) -> str:
    buffer = io.StringIO()
    csv.writer(buffer, lineterminator="\n").writerow([cell(row.get(c)) for c in header])
    return buffer.getvalue()


class ResultsWriter:
    """Appends rows to ``results.csv`` (one line, flushed and fsync'ed, per row). Used by one thread."""

    def __init__(self, path: Path, header: Sequence[str], file: IO[str]) -> None:
        self.path = path
        self.header = list(header)
        self._file = file

    def append(self, row: Mapping[str, Any]) -> None:
        self._file.write(_line(self.header, row))
        self._file.flush()
        os.fsync(self._file.fileno())

    def close(self) -> None:
        self._file.close()


def open_results(path: Path, header: Sequence[str]) -> tuple[ResultsWriter, list[dict[str, Any]]]:
    """Open ``path`` for appending: (the writer, the rows already there). A new file gets the header; an
    existing one must have the same header (else TeleopdError: another spec's table), and a partial last
    line (a kill mid-write) is cut off."""
    rows: list[dict[str, Any]] = []
    if path.exists() and path.stat().st_size > 0:
        data = path.read_bytes()
        complete = data[: data.rfind(b"\n") + 1]
        if len(complete) != len(data):
            with path.open("r+b") as fh:
                fh.truncate(len(complete))
        rows = read_rows(path, header)
        file = path.open("a", encoding="utf-8", newline="")
    else:
        file = path.open("w", encoding="utf-8", newline="")
        file.write(_line(header, dict(zip(header, header, strict=True))))
        file.flush()
        os.fsync(file.fileno())
    return ResultsWriter(path, header, file), rows


def read_rows(path: Path, header: Sequence[str] | None = None) -> list[dict[str, Any]]:
    """The rows of a results file as values (:func:`parse_cell`); ``header`` given: the file's must equal
    it. Raises TeleopdError naming the file."""
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise TeleopdError(f"{path}: cannot read the results: {exc}") from exc
    reader = csv.reader(io.StringIO(text))
    found = next(reader, None)
    if found is None:
        return []
    if header is not None and found != list(header):
        raise TeleopdError(
            f"{path}: its columns are not this spec's (another spec's table?); "
            "use another --out, or delete the folder"
        )
    rows = []
    for number, cells in enumerate(reader, start=2):
        if len(cells) != len(found):
            raise TeleopdError(f"{path}: line {number} has {len(cells)} cells, the header {len(found)}")
        rows.append({k: parse_cell(v) for k, v in zip(found, cells, strict=True)})
    return rows


def sort_results(path: Path, header: Sequence[str], variants: Sequence[str]) -> None:
    """Rewrite ``path`` with its rows in (run, variant) order (``variants``: the spec's order),
    atomically (a temporary file, fsync, rename). ``header`` must be the file's."""
    rows = read_rows(path, header)
    order = {name: i for i, name in enumerate(variants)}
    rows.sort(key=lambda r: (int(r["run"]), order.get(str(r["variant"]), len(order)), str(r["variant"])))
    write_rows(path, header, rows)


def write_rows(path: Path, header: Sequence[str], rows: Iterable[Mapping[str, Any]]) -> None:
    """Write a whole table atomically (temporary file, fsync, rename)."""
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", encoding="utf-8", newline="") as fh:
        fh.write(_line(header, dict(zip(header, header, strict=True))))
        for row in rows:
            fh.write(_line(header, row))
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def is_finite_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
