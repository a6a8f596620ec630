"""PNG plots of a study: each metric against each axis (median line, 5–95 % band across seeds), and a
heat map of each metric's median over the first two axes.

matplotlib's object API on an Agg canvas (no pyplot state, no display). Metrics with no finite value (e.g.
overshoot without a step trajectory) and metrics that are zero in every run are left out, so the figures
show what varies.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .report import NUMERIC, UNITS, band, groups, ok_rows
from .spec import Study

if TYPE_CHECKING:
    import pandas as pd

MAX_CURVES = 6  # more combinations of the other axes than this: pooled into one curve


def _figure(n: int, width: float = 4.2, height: float = 3.0):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    cols = min(3, n)
    rows = math.ceil(n / cols)
    fig = Figure(figsize=(width * cols, height * rows), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax in axes[n:]:
        ax.set_visible(False)
    return fig, axes[:n]


def shown_metrics(df: pd.DataFrame) -> list[str]:
    ok = ok_rows(df)
    out = []
    for m in NUMERIC:
        v = ok[m].astype(float).to_numpy()
        fin = v[np.isfinite(v)]
        if fin.size and (np.any(fin != 0) or m in ("rms_error_m", "max_error_m")):
            out.append(m)
    return out


def _label(metric: str) -> str:
    return f"{metric} [{UNITS.get(metric, '')}]"


def _safe(key: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", key)


def _log_x(study: Study, axis: str, xs: np.ndarray) -> bool:
    a = next(a for a in study.axes if a.key == axis)
    return a.log and bool(np.all(xs > 0))


def plot_axis(df: pd.DataFrame, study: Study, axis: str, path: Path) -> Path | None:
    """One figure: a panel per metric, its median and 5–95 % band against ``axis``."""
    metrics = shown_metrics(df)
    if not metrics:
        return None
    gs = groups(df, study, axis)
    if len(gs) > MAX_CURVES:
        gs = [({}, df)]
    fig, axes = _figure(len(metrics))
    for ax, metric in zip(axes, metrics, strict=True):
        for others, sub in gs:
            b = band(sub, study, axis, metric)
            if b.empty:
                continue
            label = ", ".join(f"{k} = {v:g}" for k, v in others.items()) or "median"
            line = ax.plot(b["x"], b["median"], marker="o", ms=3, label=label)[0]
            ax.fill_between(b["x"], b["p5"], b["p95"], color=line.get_color(), alpha=0.2, lw=0)
        if _log_x(study, axis, df[axis].astype(float).to_numpy()):
            ax.set_xscale("log")
        ax.set_xlabel(axis)
        ax.set_ylabel(_label(metric))
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, title="band: 5–95 % of seeds", title_fontsize=7)
    fig.suptitle(f"{study.name}: metrics vs {axis} ({len(study.seeds)} seeds per point)", fontsize=10)
    fig.savefig(path, dpi=80)
    return path


def plot_heatmap(df: pd.DataFrame, study: Study, path: Path) -> Path | None:
    """Median of each metric over the first two axes (grid values, or LHS bins); other axes pooled."""
    if len(study.axes) < 2:
        return None
    metrics = shown_metrics(df)
    if not metrics:
        return None
    ax_x, ax_y = study.axis_keys[:2]
    ok = ok_rows(df)
    xs, xi = _cells(ok[ax_x].astype(float).to_numpy(), study.design == "grid")
    ys, yi = _cells(ok[ax_y].astype(float).to_numpy(), study.design == "grid")
    fig, axes = _figure(len(metrics), 4.6, 3.6)
    for ax, metric in zip(axes, metrics, strict=True):
        v = ok[metric].astype(float).to_numpy()
        grid = np.full((len(ys), len(xs)), np.nan)
        for j in range(len(ys)):
            for i in range(len(xs)):
                cell = v[(xi == i) & (yi == j)]
                cell = cell[np.isfinite(cell)]
                if cell.size:
                    grid[j, i] = np.median(cell)
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        ax.set_xticks(range(len(xs)), [f"{x:.3g}" for x in xs], fontsize=7, rotation=45)
        ax.set_yticks(range(len(ys)), [f"{y:.3g}" for y in ys], fontsize=7)
        ax.set_xlabel(ax_x)
        ax.set_ylabel(ax_y)
        ax.set_title(f"median {_label(metric)}", fontsize=8)
        fig.colorbar(im, ax=ax)
    fig.suptitle(f"{study.name}: medians over {ax_x} × {ax_y}", fontsize=10)
    fig.savefig(path, dpi=80)
    return path


def _cells(v: np.ndarray, grid: bool, bins: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """(cell centres, cell index of each value): the distinct grid values, or quantile bins."""
    if grid:
        xs = np.unique(v)
        return xs, np.searchsorted(xs, v)
    edges = np.unique(np.quantile(v, np.linspace(0, 1, bins + 1))) if len(v) else np.array([0.0, 1.0])
    if len(edges) < 2:
        edges = np.array([edges[0], edges[0] + 1.0])
    idx = np.clip(np.searchsorted(edges, v, side="right") - 1, 0, len(edges) - 2)
    centres = np.array(
        [np.median(v[idx == i]) if np.any(idx == i) else np.nan for i in range(len(edges) - 1)]
    )
    return centres, idx


def plot_study(df: pd.DataFrame, study: Study, out: str | Path) -> list[Path]:
    """Every plot of the study into ``out``; returns the files written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for axis in study.axis_keys:
        p = plot_axis(df, study, axis, out / f"metrics_vs_{_safe(axis)}.png")
        if p is not None:
            paths.append(p)
    p = plot_heatmap(df, study, out / "heatmap.png")
    if p is not None:
        paths.append(p)
    return paths
