"""Figures of a study's results: each metric against each factor, mean ± std over the seeds.

    paths = plot_results(Path("out/results.parquet"), Path("out/figures"))

One PNG per (metric, factor), and per tip curve fixture one of its error by local curvature
(`plot_corners`, when the runs have `corner.*` columns). The factor on x (log-scaled when its
levels span ≥ 10×), the metric's mean over seeds with error bars of ± one standard deviation
(0 for a single seed), one line per combination of the other factors (the legend; at most
`MAX_LINES`, the rest left out).
Units come from the metric's name (`unit_of`): fixture errors in mm, times in µs, angles in
degrees, forces in N. Only runs with status "ok" are drawn; the title says how many failed.
"""

from __future__ import annotations

import itertools
import json
import math
import re
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow.parquet as pq

from .runner import FACTORS_METADATA, read_rows

#: Most legend lines per figure.
MAX_LINES = 8


def unit_of(metric: str) -> tuple[float, str]:
    """(scale, unit) that a metric's SI value is shown in, from its name."""
    if re.search(r"(^|\.)(error|violation_max|tolerance)(\.|$)", metric) and "rad" not in metric:
        return 1e3, "mm"
    if "_us" in metric:
        return 1.0, "µs"
    if "_rad" in metric:
        return 180 / math.pi, "°"
    if metric.startswith("force_n"):
        return 1.0, "N"
    if metric.endswith("_s") or metric.endswith("_s.p50"):
        return 1.0, "s"
    if metric.endswith("_m") or re.search(r"_m\.", metric):
        return 1e3, "mm"
    return 1.0, ""


def factor_columns(path: Path) -> list[str]:
    """The factor columns of a results file (from its metadata)."""
    metadata = pq.read_schema(path).metadata or {}
    return list(json.loads(metadata.get(FACTORS_METADATA.encode(), b"[]")))


def default_metrics(rows: Sequence[dict[str, Any]]) -> list[str]:
    """Every fixture's max error, the solve time's median and the real-time factor."""
    columns = sorted({k for row in rows for k in row})
    wanted = [c for c in columns if re.fullmatch(r"fixtures\.[^.]+\.error\.max", c)]
    return wanted + [c for c in ("solve_time_us.p50", "realtime_factor") if c in columns]


def _label(value: Any) -> str:
    if isinstance(value, list | tuple):
        return "[" + ",".join(_label(v) for v in value) + "]"
    return f"{value:g}" if isinstance(value, float) else str(value)


def _key(value: Any) -> Any:
    return tuple(value) if isinstance(value, list) else value


def _order(levels: tuple[Any, ...]) -> tuple[tuple[int, Any], ...]:
    """Sort key of a legend entry: numbers by value, anything else by its text."""
    return tuple(
        (0, v) if isinstance(v, int | float) and not isinstance(v, bool) else (1, str(v))
        for v in levels
    )


def plot_results(path: Path, out_dir: Path, *, metrics: Sequence[str] | None = None) -> list[Path]:
    """Draw every (metric, factor) figure of a results file into `out_dir`; return the paths.

    Raises:
        FileNotFoundError: No results file.
        ValueError: No factor columns, no successful run, or an unknown metric (named).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not path.is_file():
        raise FileNotFoundError(f"{path}: no results file")
    factors = factor_columns(path)
    rows = read_rows(path)
    ok = [row for row in rows if row.get("status") == "ok"]
    if not factors:
        raise ValueError(f"{path}: no factor columns in its metadata (not a study's results?)")
    if not ok:
        raise ValueError(f"{path}: no successful run to plot ({len(rows)} failed)")
    chosen = list(metrics) if metrics else default_metrics(ok)
    known = {k for row in ok for k in row}
    for metric in chosen:
        if metric not in known:
            raise ValueError(f"unknown metric {metric!r}; known: {sorted(known)}")
    failed = len(rows) - len(ok)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for metric, factor in itertools.product(chosen, factors):
        scale, unit = unit_of(metric)
        others = [f for f in factors if f != factor]
        # groups[the other factors' levels][this factor's level] = the seeds' values
        groups: dict[tuple[Any, ...], dict[Any, list[float]]] = defaultdict(
            lambda: defaultdict(list)
        )
        for row in ok:
            value = row.get(metric)
            if isinstance(value, int | float) and math.isfinite(value):
                group = tuple(_key(row.get(o)) for o in others)
                groups[group][_key(row.get(factor))].append(float(value) * scale)
        if not groups:
            continue
        levels = sorted({x for g in groups.values() for x in g}, key=lambda v: (str(type(v)), v))
        numeric = all(isinstance(v, int | float) and not isinstance(v, bool) for v in levels)
        position = {v: (float(v) if numeric else i) for i, v in enumerate(levels)}
        fig, ax = plt.subplots(figsize=(6.4, 4.2), dpi=100)
        ordered = sorted(groups.items(), key=lambda g: _order(g[0]))
        for count, (group, by_level) in enumerate(ordered):
            if count == MAX_LINES:
                break
            xs = sorted(by_level, key=lambda v: position[v])
            mean = [float(np.mean(by_level[x])) for x in xs]
            std = [float(np.std(by_level[x], ddof=1)) if len(by_level[x]) > 1 else 0.0 for x in xs]
            name = ", ".join(f"{o} = {_label(v)}" for o, v in zip(others, group, strict=True))
            ax.errorbar(
                [position[x] for x in xs],
                mean,
                yerr=std,
                marker="o",
                capsize=3,
                label=name or "all runs",
            )
        if numeric and min(levels) > 0 and max(levels) / min(levels) >= 10:
            ax.set_xscale("log")
        if not numeric:
            ax.set_xticks(range(len(levels)), [_label(v) for v in levels], fontsize=7)
            ax.tick_params(axis="x", labelrotation=20)
        seeds = max(len(v) for g in groups.values() for v in g.values())
        ax.set_xlabel(factor)
        ax.set_ylabel(f"{metric} [{unit}]" if unit else metric)
        note = f", {failed} failed runs not shown" if failed else ""
        ax.set_title(f"{metric} vs {factor} (mean ± std over {seeds} seeds{note})", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
        fig.tight_layout()
        file = out_dir / re.sub(r"[^A-Za-z0-9_.=-]+", "_", f"{metric}__vs__{factor}.png")
        fig.savefig(file)
        plt.close(fig)
        paths.append(file)
    return paths + plot_corners(path, out_dir)


_BIN_LABELS = {
    "kappa_0_10": "R > 100 mm",
    "kappa_10_100": "10–100 mm",
    "kappa_100_1000": "1–10 mm",
    "kappa_1000_up": "R < 1 mm",
}


def plot_corners(
    path: Path, out_dir: Path, statistics: Sequence[str] = ("error_mean", "error_max")
) -> list[Path]:
    """Each tip curve's error against the local radius of curvature (the `corner.*` bins).

    One figure per curve fixture and statistic ("error_mean" and "error_max" of each bin): x the
    curvature bins, mean ± std over seeds; one panel per level of the last factor, one line per
    combination of the others. [] without corner columns.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    factors = factor_columns(path)
    ok = [row for row in read_rows(path) if row.get("status") == "ok"]
    columns = sorted({k for row in ok for k in row if k.startswith("corner.")})
    fixtures = sorted({c.split(".")[1] for c in columns})
    paths: list[Path] = []
    for statistic, fixture in itertools.product(statistics, fixtures):
        bins = [b for b in _BIN_LABELS if f"corner.{fixture}.{b}.{statistic}" in columns]
        panel_factor, line_factors = (factors[-1], factors[:-1]) if factors else (None, [])
        panels: list[Any] = [None]
        if panel_factor is not None:
            panels = sorted({_key(row.get(panel_factor)) for row in ok}, key=str)
        fig, axes = plt.subplots(
            1, len(panels), figsize=(5.2 * len(panels), 4.2), dpi=100, sharey=True, squeeze=False
        )
        for ax, panel in zip(axes[0], panels, strict=True):
            rows = [r for r in ok if panel_factor is None or _key(r.get(panel_factor)) == panel]
            lines: dict[tuple[Any, ...], list[dict[str, Any]]] = defaultdict(list)
            for row in rows:
                lines[tuple(_key(row.get(f)) for f in line_factors)].append(row)
            for combo, members in sorted(lines.items(), key=lambda item: _order(item[0])):
                xs, mean, std = [], [], []
                for i, b in enumerate(bins):
                    values = [1e3 * float(r[f"corner.{fixture}.{b}.{statistic}"]) for r in members]
                    values = [v for v in values if math.isfinite(v)]
                    if values:
                        xs.append(i)
                        mean.append(float(np.mean(values)))
                        std.append(float(np.std(values, ddof=1)) if len(values) > 1 else 0.0)
                pairs = zip(line_factors, combo, strict=True)
                name = ", ".join(f"{f} = {_label(v)}" for f, v in pairs)
                ax.errorbar(xs, mean, yerr=std, marker="o", capsize=3, label=name or "all runs")
            ax.set_xticks(range(len(bins)), [_BIN_LABELS[b] for b in bins])
            ax.set_xlabel("local radius of curvature at the closest point")
            title = f"{panel_factor} = {_label(panel)}" if panel_factor else fixture
            ax.set_title(title, fontsize=9)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
        what = "mean" if statistic == "error_mean" else "max"
        axes[0][0].set_ylabel(f"{fixture} {what} error [mm] (mean ± std over seeds)")
        fig.tight_layout()
        file = out_dir / f"corners__{fixture}__{statistic}.png"
        out_dir.mkdir(parents=True, exist_ok=True)
        fig.savefig(file)
        plt.close(fig)
        paths.append(file)
    return paths
