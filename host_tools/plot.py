"""``ieha-ctl plot``: decoded signals of one node against time, in the layout of the paper's Figs. 6–10.

Default panels: X* (command), spool position X and eccentricity E (Fig. 6); chamber pressures and
P_A − P_B (Figs. 8/14); piston velocity Ẏ (Fig. 9); piston position Y (Fig. 10). The pump flow of Fig. 7
is not on the bus (left out rather than guessed from Ẏ, which would hide compressibility and leakage).

Time axis: device time, the unwrapped Feedback Tick × its period (1 ms), the one definition of
:mod:`host_tools.signals` (a lockstep trace's wall-clock timestamps only say how fast the two processes
exchanged frames); a Command is drawn at the tick that latches it. A trace without Feedback uses its
timestamps. Values are decoded to SI and shown in engineering units (mm, mm/s, bar, A).

Lines break where a signal has no data (an interval over ``GAP_FACTOR`` × its median interval: a pause
between runs, lost frames) instead of drawing a straight line across. The reference Y* is not on the bus:
with ``references`` (trajectory specs, one per run of SPOOL_POSITION commands in the trace, in order; by
default the ``trajectories`` a ``track --log`` trace header records) it is rebuilt as ``track`` made it —
relative to the position at the run's first command — and drawn beside Y, with the step metrics of a step
(settling time, overshoot; :mod:`host_tools.response`) in its legend.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from dbc.errors import UsageError

from . import protocol
from .response import step_metrics
from .signals import trace_signals
from .traces import Trace

GAP_FACTOR = 10.0
MODE_SPOOL = 1

DISPLAY = {  # signal -> (factor SI->display, unit)
    "Position": (1e3, "mm"), "Velocity": (1e3, "mm/s"),
    "PressureA": (1e-5, "bar"), "PressureB": (1e-5, "bar"),
    "DeltaP": (1e-5, "bar"), "Eccentricity": (1e3, "mm"), "SpoolPosition": (1e3, "mm"),
    "SpoolPositionSetpoint": (1e3, "mm"), "CoilCurrent": (1.0, "A"), "CoilCurrentSetpoint": (1.0, "A"),
    "SupplyPressure": (1e-5, "bar"), "OilTemperature": (1.0, "°C"), "State": (1.0, ""), "Mode": (1.0, ""),
}  # fmt: skip
DEFAULT_PANELS: list[tuple[str, list[str]]] = [
    ("Fig. 6: spool X* / X and eccentricity E", ["SpoolPositionSetpoint", "SpoolPosition", "Eccentricity"]),
    ("Figs. 8/14: chamber pressures", ["PressureA", "PressureB", "DeltaP"]),
    ("Fig. 9: piston velocity Ẏ", ["Velocity"]),
    ("Fig. 10: piston position Y", ["Position"]),
]
LABELS = {
    "SpoolPositionSetpoint": "X* (command)",
    "SpoolPosition": "X",
    "Eccentricity": "E",
    "DeltaP": "P_A − P_B",
    "PressureA": "P_A",
    "PressureB": "P_B",
}


class PlotError(UsageError):
    """A plot that cannot be drawn from this trace or these options: one line, exit 2."""


def series(
    trace: Trace, node: int | None = None
) -> tuple[int, dict[str, tuple[np.ndarray, np.ndarray]], str]:
    """(node, {signal: (t [s], values SI)}, time-axis label) for one node of a trace
    (:func:`host_tools.signals.trace_signals`, plus ``DeltaP``)."""
    frames = trace.frames
    nodes = sorted({c[1] for m in frames if (c := protocol.classify(m.arbitration_id)) and c[1] > 0})
    if not nodes:
        raise PlotError(f"{trace.path}: no IEHA frames in this trace")
    if node is None:
        node = nodes[0]
    elif node not in nodes:
        raise PlotError(f"{trace.path}: no frames of node {node} (nodes in the trace: {nodes})")
    decoded = trace_signals(frames)
    out = dict(decoded.nodes.get(node, {}))
    if "PressureA" in out and "PressureB" in out and len(out["PressureA"][0]) == len(out["PressureB"][0]):
        ta, pa = out["PressureA"]
        out["DeltaP"] = (ta, pa - out["PressureB"][1])
    return node, out, decoded.time_label


def break_gaps(t: np.ndarray, v: np.ndarray, factor: float = GAP_FACTOR) -> tuple[np.ndarray, np.ndarray]:
    """(t, v) with a NaN inserted wherever the interval exceeds ``factor`` × the median interval."""
    if len(t) < 3:
        return t, v
    d = np.diff(t)
    med = float(np.median(d))
    at = np.flatnonzero(d > factor * med) + 1 if med > 0 else np.zeros(0, dtype=np.int64)
    if at.size == 0:
        return t, v
    return np.insert(t, at, np.nan), np.insert(v.astype(float), at, np.nan)


def reference(
    data: dict[str, tuple[np.ndarray, np.ndarray]], specs: list[str]
) -> tuple[np.ndarray, np.ndarray, list[str]] | None:
    """Y* (t, m, NaN between runs) from the runs of SPOOL_POSITION commands, and one legend note per step."""
    from .trajectories import Step, TrajectoryError, parse

    if "CommandMode" not in data or "Position" not in data or not specs:
        return None
    tm, mode = data["CommandMode"]
    on = mode == MODE_SPOOL
    starts = np.flatnonzero(on & ~np.concatenate([[False], on[:-1]]))
    ends = np.flatnonzero(on & ~np.concatenate([on[1:], [False]]))
    ty, y = data["Position"]
    t_out: list[np.ndarray] = []
    y_out: list[np.ndarray] = []
    notes: list[str] = []
    for i0, i1, spec in zip(starts, ends, specs, strict=False):
        try:
            traj = parse(spec, duration=float(tm[i1] - tm[i0]))
        except TrajectoryError as e:
            raise PlotError(f"--reference: {e}") from None
        t0, t1 = float(tm[i0]), float(tm[i1])
        before = np.flatnonzero(ty < t0)
        origin = float(y[before[-1]] if before.size else y[0])
        sel = (ty >= t0) & (ty <= t1)
        t_seg = ty[sel]
        ref = origin + traj.position(t_seg - t0)
        t_out += [t_seg, np.array([np.nan])]
        y_out += [ref, np.array([np.nan])]
        if isinstance(traj, Step):
            m = step_metrics(t_seg, y[sel], origin + traj.amplitude, traj.amplitude, t0 + traj.t0)
            settle = m["settling_time_s"]
            notes.append(
                f"{spec}: settling (2 %) "
                + (f"{settle * 1e3:.0f} ms" if np.isfinite(settle) else "not within the run")
                + f", overshoot {m['overshoot_pct']:.1f} %, final error {m['final_error_m'] * 1e6:.0f} µm"
            )
    if not t_out:
        return None
    return np.concatenate(t_out), np.concatenate(y_out), notes


def plot_trace(
    trace: Trace,
    output: str | Path,
    node: int | None = None,
    signals: list[str] | None = None,
    start: float | None = None,
    end: float | None = None,
    references: list[str] | None = None,
) -> dict[str, Any]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    node, data, xlabel = series(trace, node)
    if references is None:
        recorded = (getattr(trace.header, "extra", None) or {}).get("trajectories") or {}
        references = [recorded[str(node)]] if str(node) in recorded else []
    ref = reference(data, references)
    data.pop("CommandMode", None)
    if signals:
        unknown = [s for s in signals if s not in data]
        if unknown:
            raise PlotError(
                f"signal(s) {unknown} not in the trace for node {node}; available: {sorted(data)}"
            )
        panels = [(s, [s]) for s in signals]
    else:
        panels = [(title, [s for s in sig if s in data]) for title, sig in DEFAULT_PANELS]
        panels = [p for p in panels if p[1]]
    if not panels:
        raise PlotError(f"nothing to plot for node {node}")
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, 2.3 * len(panels) + 0.6), sharex=True, squeeze=False)
    for ax, (title, sigs) in zip(axes[:, 0], panels, strict=True):
        units = set()
        for s in sigs:
            t, v = data[s]
            sel = np.ones(len(t), dtype=bool)
            if start is not None:
                sel &= t >= start
            if end is not None:
                sel &= t <= end
            f, unit = DISPLAY.get(s, (1.0, ""))
            units.add(unit)
            tg, vg = break_gaps(t[sel], v[sel])
            ax.plot(tg, vg * f, label=LABELS.get(s, s), drawstyle="steps-post" if s == "Mode" else None)
        if "Position" in sigs and ref is not None:
            tr_, yr, notes = ref
            keep = np.ones(len(tr_), dtype=bool)  # NaN separators compare False: kept
            if start is not None:
                keep &= ~(tr_ < start)
            if end is not None:
                keep &= ~(tr_ > end)
            ax.plot(tr_[keep], yr[keep] * 1e3, "--", color="k", lw=1, label="Y* (reference)")
            for note in notes:
                ax.plot([], [], " ", label=note)
        ax.set_title(title, fontsize=9)
        ax.set_ylabel(", ".join(sorted(u for u in units if u)) or "-")
        ax.grid(True, alpha=0.3)
        if len(ax.get_legend_handles_labels()[0]) > 1:
            ax.legend(fontsize=8, loc="best")
    axes[-1, 0].set_xlabel(xlabel)
    fig.suptitle(f"{trace.path.name}: node {node}", fontsize=10)
    fig.tight_layout()
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=100)
    plt.close(fig)
    return {
        "output": str(output),
        "node": node,
        "signals": [s for _, sig in panels for s in sig],
        "samples": {s: len(data[s][0]) for _, sig in panels for s in sig},
        "reference": references if ref is not None else [],
        "step": ref[2] if ref is not None else [],
    }
