"""What a study's table says: median and 5–95 % band per axis value, the cliff, the summary lines.

Statistics are over the runs that finished (status ok) and whose metric is finite (a settling time of NaN
means "not settled by the end"; it is counted in ``n_unsettled``, not averaged). A grid axis is grouped by
its values, separately for each combination of the other axes; a Latin-hypercube axis is cut into at most
``BINS`` quantile bins, the other axes pooled.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Any

import numpy as np

from .sim import METRICS
from .spec import Study

if TYPE_CHECKING:
    import pandas as pd

NUMERIC = tuple(m for m in METRICS if m not in ("final_state", "final_fault"))
UNITS = {
    "rms_error_m": "m", "max_error_m": "m", "final_error_m": "m", "settling_time_s": "s",
    "overshoot_pct": "%", "missed_feedback": "frames", "stale_samples": "activations",
    "e2e_rejections_host": "frames", "e2e_rejections_device": "frames", "commands_superseded": "frames",
    "faults_raised": "Emergency frames",
}  # fmt: skip
BINS = 10


def ok_rows(df: pd.DataFrame) -> pd.DataFrame:
    return df[df["status"] == "ok"]


def groups(df: pd.DataFrame, study: Study, axis: str) -> list[tuple[dict[str, float], pd.DataFrame]]:
    """(values of the other axes, rows) per combination of the other axes (grid); all rows pooled (LHS)."""
    others = [k for k in study.axis_keys if k != axis]
    if study.design != "grid" or not others:
        return [({}, df)]
    out = []
    for vals, sub in df.groupby(others, sort=True):
        vals = vals if isinstance(vals, tuple) else (vals,)
        out.append((dict(zip(others, (float(v) for v in vals), strict=True)), sub))
    return out


def band(sub: pd.DataFrame, study: Study, axis: str, metric: str) -> pd.DataFrame:
    """Per axis value (grid) or bin (LHS): x, median, p5, p95, n (finite values), n_unsettled."""
    import pandas as pd

    sub = ok_rows(sub)
    x = sub[axis].astype(float)
    if study.design != "grid":
        edges = np.unique(np.quantile(x, np.linspace(0, 1, BINS + 1))) if len(x) else np.array([])
        if len(edges) > 1:
            key = pd.Series(np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(edges) - 2),
                            index=sub.index)  # fmt: skip
        else:
            key = pd.Series(np.zeros(len(x), dtype=int), index=sub.index)
    else:
        key = x
    rows = []
    for k, g in sub.groupby(key, sort=True):
        v = g[metric].astype(float).to_numpy()
        fin = v[np.isfinite(v)]
        xv = float(k) if study.design == "grid" else float(np.median(g[axis].astype(float)))
        rows.append({
            "x": xv,
            "median": float(np.median(fin)) if fin.size else math.nan,
            "p5": float(np.percentile(fin, 5)) if fin.size else math.nan,
            "p95": float(np.percentile(fin, 95)) if fin.size else math.nan,
            "n": int(fin.size),
            "n_unsettled": int(np.isnan(v).sum()),
        })  # fmt: skip
    return pd.DataFrame(rows, columns=["x", "median", "p5", "p95", "n", "n_unsettled"])


def cliffs(df: pd.DataFrame, study: Study) -> list[dict[str, Any]]:
    """The first axis value where the metric's median exceeds the study's threshold (or ``ratio`` × its
    median at the axis' first value), per axis and per combination of the other axes."""
    c = study.cliff
    if c is None or not study.axes:
        return []
    metric = c["metric"]
    out = []
    for axis in [c["axis"]] if c["axis"] else study.axis_keys:
        for others, sub in groups(df, study, axis):
            b = band(sub, study, axis, metric).dropna(subset=["median"])
            if b.empty:
                continue
            ref = float(b["median"].iloc[0])
            limit = c["threshold"] if "threshold" in c else c["ratio"] * ref
            over = b[b["median"] > limit]
            hit = over.iloc[0] if len(over) else None
            out.append({
                "axis": axis,
                "others": others,
                "metric": metric,
                "threshold": float(limit),
                "reference": ref if "ratio" in c else None,
                "reference_x": float(b["x"].iloc[0]),
                "cliff_x": None if hit is None else float(hit["x"]),
                "cliff_median": None if hit is None else float(hit["median"]),
                "last_x": float(b["x"].iloc[-1]),
            })  # fmt: skip
    return out


def format_cliff(cl: dict[str, Any], study: Study) -> str:
    at = "".join(f", {k} = {v:g}" for k, v in cl["others"].items())
    if cl["reference"] is not None:
        ratio = study.cliff["ratio"] if study.cliff else math.nan
        what = (f"{ratio:g} × its value at {cl['axis']} = {cl['reference_x']:g} "
                f"({cl['reference']:.4g}), i.e. {cl['threshold']:.4g}")  # fmt: skip
    else:
        what = f"{cl['threshold']:.4g}"
    unit = UNITS.get(cl["metric"], "")
    if cl["cliff_x"] is None:
        return (f"cliff: median {cl['metric']} stays <= {what} {unit} up to {cl['axis']} = "
                f"{cl['last_x']:g}{at}")  # fmt: skip
    return (f"cliff: median {cl['metric']} exceeds {what} {unit} first at {cl['axis']} = {cl['cliff_x']:g} "
            f"({cl['cliff_median']:.4g} {unit}){at}")  # fmt: skip


def summary(df: pd.DataFrame, study: Study, plots: list[Any] | None = None, tables: list[Any] | None = None
            ) -> dict[str, Any]:  # fmt: skip
    """The JSON summary of a study (what ``--json`` prints)."""
    n_ok = int((df["status"] == "ok").sum())
    failed = df[df["status"] != "ok"]
    run_s = df["run_time_s"].astype(float)
    return {
        "study": study.name,
        "runs": len(df),
        "ok": n_ok,
        "failed": len(failed),
        "resumed": int(df.attrs.get("resumed", 0)),
        "executed": int(df.attrs.get("executed", 0)),
        "wall_s": float(df.attrs.get("wall_s", math.nan)),
        "run_time_s_total": float(np.nansum(run_s)),
        "axes": study.axis_keys,
        "seeds": len(study.seeds),
        "first_errors": [f"run {int(r.run_index)}: {r.error}" for r in failed.head(3).itertuples()],
        "cliffs": cliffs(df, study),
        "tables": [str(p) for p in tables or []],
        "plots": [str(p) for p in plots or []],
    }


def format_summary(s: dict[str, Any], study: Study) -> str:
    lines = [
        f"study {s['study']}: {s['runs']} runs ({len(study.points())} points × {s['seeds']} seeds), "
        f"{s['ok']} ok, {s['failed']} failed; {s['executed']} run now, {s['resumed']} already done; "
        f"{s['wall_s']:.1f} s wall for {s['run_time_s_total']:.1f} s of run time"
    ]
    lines += [f"  failed {e}" for e in s["first_errors"]]
    lines += [format_cliff(c, study) for c in s["cliffs"]]
    if s["tables"]:
        lines.append("table: " + ", ".join(s["tables"]))
    if s["plots"]:
        lines.append(f"plots: {len(s['plots'])} PNG files in {_common_dir(s['plots'])}")
    return "\n".join(lines)


def _common_dir(paths: list[str]) -> str:
    import os

    return os.path.commonpath([os.path.dirname(p) or "." for p in paths])
