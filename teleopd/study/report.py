"""``teleopd sweep-report DIR``: each variant's figures over a sweep, as a table, ``summary.md`` and PNGs.

Per variant, over its runs with status ``ok`` (a failed run's figures are not used; failed runs are
counted):

- ``overshoot_m`` and ``detection_delay_s``: median, 90th percentile (numpy's linear interpolation) and
  worst (the largest), over the runs that have one;
- ``ratio``: the variant's overshoot divided by the baseline's, sample by sample (the same run: the same
  parameters and world seed), over the runs where both are ok and have an overshoot: median and 90th
  percentile. The baseline: the variant named ``baseline``, else the first of mode ``baseline``;
- ``detections_before_release``: runs with at least one detection before the release (the report's
  field), ``missed_detections``: runs with a release and no detection, ``no_release``: runs where the
  plug never came out (no release within the run: nothing to detect);
- ``failed``: rows with status ``failed``.

Sensitivity (:func:`sensitivity`, the study's question: what moves the overshoot?): per variant, over its
ok runs with an overshoot, and for the ratio over its sample-by-sample pairs, against each numeric
parameter: Spearman's rank correlation rho with its two-sided p-value (scipy), and the slope of a joint
ordinary least-squares fit ``y = a + sum_k b_k x_k`` over all the parameters, with its standard error
(residual variance times ``(X^T X)^-1``), and that fit's R^2. Left out (None) with fewer runs than parameters
+ 3, or parameters that the runs cannot tell apart (a constant or collinear column).

Plots: ``overshoot_vs_reaction.png`` (overshoot over the operator's reaction time, each variant, with the
median of each fifth of the reaction-time range), ``ratio_map.png`` (each non-baseline variant's ratio
over reaction time x withdrawal force). They need the parameters whose keys end in ``reaction_time_s``
and ``withdrawal_force_n``; without them that plot is left out (said in the output). Not for the hot loop.
"""

from __future__ import annotations

import itertools
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from teleopd.errors import TeleopdError
from teleopd.study.results import RESULTS_FILE, STATUS_FAILED, STATUS_OK, read_rows

REACTION_SUFFIX = "reaction_time_s"
FORCE_SUFFIX = "withdrawal_force_n"
FIGURE_KEYS = ("overshoot_m", "detection_delay_s")
REACTION_BINS = 5
"""The overshoot plot's median line: medians over this many equal bins of the reaction-time range."""


@dataclass(frozen=True)
class Sweep:
    """A sweep's folder read back: its resolved spec (``spec.yaml``) and its rows."""

    path: Path
    spec: Mapping[str, Any]
    rows: list[dict[str, Any]]

    @property
    def variants(self) -> list[str]:
        names = list(self.spec.get("variants", {}))
        return names + sorted({str(r["variant"]) for r in self.rows} - set(names))

    @property
    def baseline(self) -> str | None:
        variants = self.spec.get("variants", {})
        if "baseline" in variants:
            return "baseline"
        for name, body in variants.items():
            if isinstance(body, Mapping) and body.get("mode") == "baseline":
                return str(name)
        return None

    def parameter(self, suffix: str) -> str | None:
        """The parameter key ending in ``suffix`` (None: not swept)."""
        for key in self.spec.get("parameters", {}):
            if str(key).endswith(suffix):
                return str(key)
        return None


def load_sweep(directory: Path) -> Sweep:
    """Read ``DIR/spec.yaml`` and ``DIR/results.csv``. Raises TeleopdError naming what is missing."""
    directory = Path(directory)
    spec_path = directory / "spec.yaml"
    results = directory / RESULTS_FILE
    if not results.is_file():
        raise TeleopdError(
            f"{directory}: no {RESULTS_FILE} (not a sweep folder? `teleopd sweep SPEC --out DIR`)"
        )
    spec: Any = {}
    if spec_path.is_file():
        try:
            spec = yaml.safe_load(spec_path.read_text(encoding="utf-8")) or {}
        except yaml.YAMLError as exc:
            raise TeleopdError(f"{spec_path}: not readable YAML: {exc}") from exc
    if not isinstance(spec, Mapping):
        raise TeleopdError(f"{spec_path}: expected a mapping")
    return Sweep(directory, spec, read_rows(results))


def _number(value: Any) -> float | None:
    if isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return None


def _stats(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"n": 0, "median": None, "p90": None, "worst": None}
    array = np.asarray(values, dtype=np.float64)
    return {
        "n": len(values),
        "median": float(np.median(array)),
        "p90": float(np.percentile(array, 90)),
        "worst": float(array.max()),
    }


def ratios(sweep: Sweep, variant: str) -> list[tuple[dict[str, Any], float]]:
    """(the variant's row, its overshoot / the baseline's of the same run) where both are ok with an
    overshoot (the baseline's > 0)."""
    base_name = sweep.baseline
    if base_name is None:
        return []
    base = {
        int(r["run"]): _number(r.get("overshoot_m"))
        for r in sweep.rows
        if r["variant"] == base_name and r.get("status") == STATUS_OK
    }
    out = []
    for r in sweep.rows:
        if r["variant"] != variant or r.get("status") != STATUS_OK:
            continue
        mine, theirs = _number(r.get("overshoot_m")), base.get(int(r["run"]))
        if mine is not None and theirs is not None and theirs > 0.0:
            out.append((r, mine / theirs))
    return out


def summarize(sweep: Sweep) -> dict[str, Any]:
    """Each variant's figures (module docstring), as JSON-able values (None where undefined)."""
    figures: dict[str, Any] = {}
    for name in sweep.variants:
        rows = [r for r in sweep.rows if r["variant"] == name]
        ok = [r for r in rows if r.get("status") == STATUS_OK]
        entry: dict[str, Any] = {"rows": len(rows), "ok": len(ok)}
        for key in FIGURE_KEYS:
            entry[key] = _stats([v for r in ok if (v := _number(r.get(key))) is not None])
        if name != sweep.baseline and sweep.baseline is not None:
            pairs = [ratio for _, ratio in ratios(sweep, name)]
            s = _stats(pairs)
            entry["ratio_to_baseline"] = {"n": s["n"], "median": s["median"], "p90": s["p90"]}
        entry["detections_before_release"] = sum(
            1 for r in ok if (r.get("detections_before_release") or 0) > 0
        )
        entry["no_release"] = sum(1 for r in ok if r.get("t_release_s") is None)
        entry["missed_detections"] = sum(
            1 for r in ok if r.get("t_release_s") is not None and r.get("t_e_s") is None
        )
        entry["failed"] = sum(1 for r in rows if r.get("status") == STATUS_FAILED)
        figures[name] = entry
    return figures


def _fit(xs: np.ndarray, y: np.ndarray) -> dict[str, Any] | None:
    """``{n, r2, columns}``: per column of ``xs``, Spearman's rho (and p) of ``y`` against it and its slope
    in the joint OLS fit (with its standard error); the fit's R^2. None with too few rows to fit, or a
    column constant over them or collinear with others."""
    from scipy.stats import spearmanr

    n, k = xs.shape
    if n < k + 3:
        return None
    design = np.column_stack([np.ones(n), xs])
    coef, _, rank, _ = np.linalg.lstsq(design, y, rcond=None)
    if rank < k + 1:  # a parameter constant or collinear over these runs: no slope to tell
        return None
    residual = y - design @ coef
    dof = n - (k + 1)
    sigma2 = float(residual @ residual) / dof
    cov = sigma2 * np.linalg.inv(design.T @ design)
    total = float(((y - y.mean()) ** 2).sum())
    columns = []
    for j in range(k):
        rho, pvalue = spearmanr(xs[:, j], y)
        columns.append(
            {
                "rho": float(rho),
                "p": float(pvalue),
                "slope": float(coef[j + 1]),
                "slope_se": float(math.sqrt(max(0.0, cov[j + 1, j + 1]))),
            }
        )
    r2 = 1.0 - float(residual @ residual) / total if total > 0 else None
    return {"n": n, "r2": r2, "columns": columns}


def sensitivity(sweep: Sweep) -> dict[str, Any]:
    """Per variant: ``{"overshoot_m": fit, "ratio_to_baseline": fit}`` (module docstring); each fit maps
    every numeric parameter key to ``{rho, p, slope, slope_se}`` and has ``n`` and ``r2``, or is None."""
    keys = [str(k) for k in sweep.spec.get("parameters", {})]

    def numeric(row: Mapping[str, Any]) -> list[float] | None:
        values = [_number(row.get(k)) for k in keys]
        return None if any(v is None for v in values) else [float(v) for v in values if v is not None]

    def fit(points: list[tuple[list[float], float]]) -> dict[str, Any] | None:
        if not keys or not points:
            return None
        raw = _fit(np.array([p for p, _ in points]), np.array([y for _, y in points]))
        if raw is None:
            return None
        return {"n": raw["n"], "r2": raw["r2"], **dict(zip(keys, raw["columns"], strict=True))}

    out: dict[str, Any] = {}
    for name in sweep.variants:
        overshoots = [
            (x, y)
            for r in sweep.rows
            if r["variant"] == name and r.get("status") == STATUS_OK
            if (y := _number(r.get("overshoot_m"))) is not None and (x := numeric(r)) is not None
        ]
        entry: dict[str, Any] = {"overshoot_m": fit(overshoots)}
        if name != sweep.baseline and sweep.baseline is not None:
            entry["ratio_to_baseline"] = fit([(x, q) for r, q in ratios(sweep, name) if (x := numeric(r))])
        out[name] = entry
    return out


def format_sensitivity_markdown(fits: Mapping[str, Any]) -> str:
    """The sensitivity as a Markdown table: one row per variant, figure and parameter."""
    lines = [
        "| variant | figure | parameter | Spearman rho (p) | slope +- s.e. (joint fit) | fit R^2 (n) |",
        "|---|---|---|---|---|---|",
    ]
    for name, entry in fits.items():
        for figure, fit in entry.items():
            if fit is None:
                continue
            for key, value in fit.items():
                if key in ("n", "r2"):
                    continue
                r2 = "n/a" if fit["r2"] is None else f"{fit['r2']:.2f}"
                lines.append(
                    f"| {name} | {figure} | {key} | {value['rho']:+.2f} ({value['p']:.2g}) "
                    f"| {value['slope']:+.4g} +- {value['slope_se']:.2g} | {r2} ({fit['n']}) |"
                )
    return "\n".join(lines)


_TABLE_ROWS: tuple[tuple[str, str], ...] = (
    ("rows", "runs (rows)"),
    ("overshoot_m.median", "overshoot median [m]"),
    ("overshoot_m.p90", "overshoot p90 [m]"),
    ("overshoot_m.worst", "overshoot worst [m]"),
    ("detection_delay_s.median", "detection delay median [s]"),
    ("detection_delay_s.p90", "detection delay p90 [s]"),
    ("detection_delay_s.worst", "detection delay worst [s]"),
    ("ratio_to_baseline.median", "overshoot / baseline, median"),
    ("ratio_to_baseline.p90", "overshoot / baseline, p90"),
    ("ratio_to_baseline.n", "samples in the ratio"),
    ("detections_before_release", "runs with a detection before the release"),
    ("missed_detections", "missed detections (release, no detection)"),
    ("no_release", "runs where the plug never came out"),
    ("failed", "failed runs"),
)


def _lookup(entry: Mapping[str, Any], dotted: str) -> Any:
    value: Any = entry
    for part in dotted.split("."):
        value = value.get(part) if isinstance(value, Mapping) else None
    return value


def _cell(value: Any) -> str:
    if value is None:
        return "n/a"
    if isinstance(value, float):
        return f"{value:.4f}"
    return str(value)


def table_rows(figures: Mapping[str, Any]) -> tuple[list[str], list[list[str]]]:
    names = list(figures)
    return ["figure", *names], [
        [label, *(_cell(_lookup(figures[n], key)) for n in names)] for key, label in _TABLE_ROWS
    ]


def format_table(figures: Mapping[str, Any]) -> str:
    """The figures as an aligned text table (variants as columns)."""
    header, rows = table_rows(figures)
    widths = [max(len(r[i]) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in [header, *rows]]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_markdown(figures: Mapping[str, Any]) -> str:
    header, rows = table_rows(figures)
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(out)


def plot_overshoot_vs_reaction(sweep: Sweep, path: Path) -> Path | None:
    """Overshoot over reaction time, one colour per variant, with binned medians; None without a
    reaction-time parameter."""
    key = sweep.parameter(REACTION_SUFFIX)
    if key is None:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7.5, 4.5))
    all_x = [v for r in sweep.rows if (v := _number(r.get(key))) is not None]
    if not all_x:
        plt.close(fig)
        return None  # (no run with the parameter)
    edges = np.linspace(min(all_x), max(all_x), REACTION_BINS + 1)
    plotted = 0
    for i, name in enumerate(sweep.variants):
        pts = [
            (x, y)
            for r in sweep.rows
            if r["variant"] == name
            and r.get("status") == STATUS_OK
            and (x := _number(r.get(key))) is not None
            and (y := _number(r.get("overshoot_m"))) is not None
        ]
        if not pts:
            continue
        xs, ys = np.array(pts).T
        plotted += 1
        colour = f"C{i}"
        ax.scatter(xs, ys, s=6, alpha=0.35, color=colour, label=f"{name} (n={len(pts)})")
        centres, medians = [], []
        for lo, hi in itertools.pairwise(edges):
            inside = ys[(xs >= lo) & (xs <= hi)]
            if inside.size:
                centres.append(0.5 * (lo + hi))
                medians.append(float(np.median(inside)))
        ax.plot(centres, medians, "-o", color=colour, lw=2, ms=4)
    if not plotted:
        plt.close(fig)
        return None
    ax.set_xlabel(f"{key} [s]")
    ax.set_ylabel("overshoot max||p - p_e|| [m]")
    ax.set_title("Overshoot against the operator's reaction time (lines: binned medians)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def plot_ratio_map(sweep: Sweep, path: Path) -> Path | None:
    """Each non-baseline variant's overshoot ratio over reaction time x withdrawal force; None without
    those parameters or a baseline."""
    rkey, fkey = sweep.parameter(REACTION_SUFFIX), sweep.parameter(FORCE_SUFFIX)
    others = [n for n in sweep.variants if n != sweep.baseline]
    if rkey is None or fkey is None or sweep.baseline is None or not others:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import TwoSlopeNorm

    data = {}
    for name in others:
        pts = [
            (x, y, ratio)
            for r, ratio in ratios(sweep, name)
            if (x := _number(r.get(rkey))) is not None and (y := _number(r.get(fkey))) is not None
        ]
        if pts:
            data[name] = np.array(pts)
    if not data:
        return None
    all_ratios = np.concatenate([d[:, 2] for d in data.values()])
    lo, hi = float(all_ratios.min()), float(all_ratios.max())
    norm = TwoSlopeNorm(vcenter=1.0, vmin=min(lo, 0.999), vmax=max(hi, 1.001))
    fig, axes = plt.subplots(1, len(data), figsize=(5.5 * len(data), 4.5), squeeze=False)
    scatter = None
    for ax, (name, d) in zip(axes[0], data.items(), strict=True):
        scatter = ax.scatter(d[:, 0], d[:, 1], c=d[:, 2], cmap="coolwarm", norm=norm, s=14)
        ax.set_title(f"{name} / {sweep.baseline}: median {np.median(d[:, 2]):.3f} (n={len(d)})")
        ax.set_xlabel(f"{rkey} [s]")
        ax.set_ylabel(f"{fkey} [N]")
        ax.grid(alpha=0.3)
    assert scatter is not None
    fig.colorbar(scatter, ax=axes[0].tolist(), label="overshoot / baseline's (same sample)")
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(sweep: Sweep, out_dir: Path) -> tuple[dict[str, Any], dict[str, Any], list[Path], list[str]]:
    """Write ``summary.md``, ``sensitivity.json`` and the PNGs into ``out_dir``: (the figures, the
    sensitivity, the files written, notes on what was left out)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    figures = summarize(sweep)
    written: list[Path] = []
    notes: list[str] = []
    images = []
    for name, plot, needs in (
        (
            "overshoot_vs_reaction.png",
            plot_overshoot_vs_reaction,
            f"a parameter *{REACTION_SUFFIX} and ok runs with an overshoot",
        ),
        (
            "ratio_map.png",
            plot_ratio_map,
            f"parameters *{REACTION_SUFFIX} and *{FORCE_SUFFIX}, a baseline and another variant with ratios",
        ),
    ):
        path = plot(sweep, out_dir / name)
        if path is None:
            notes.append(f"{name} left out: it needs {needs}")
        else:
            written.append(path)
            images.append(f"![{name}]({name})")
    failed = sum(1 for r in sweep.rows if r.get("status") == STATUS_FAILED)
    fits = sensitivity(sweep)
    fits_path = out_dir / "sensitivity.json"
    fits_path.write_text(json.dumps(fits, indent=2) + "\n", encoding="utf-8")
    written.append(fits_path)
    md = [
        f"# Sweep {sweep.path.name}",
        "",
        f"{len(sweep.rows)} rows ({failed} failed), variants {', '.join(sweep.variants)}; "
        f"baseline: {sweep.baseline or 'none'}.",
        "",
        format_markdown(figures),
        "",
        "What moves each figure (Spearman's rho against each parameter; slopes of one joint linear fit):",
        "",
        format_sensitivity_markdown(fits),
        "",
        *images,
        *(f"_{n}_" for n in notes),
        "",
    ]
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(md), encoding="utf-8")
    written.insert(0, summary)
    return figures, fits, written, notes
