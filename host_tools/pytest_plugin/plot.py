"""The failure plot of a test: Position, chamber pressures and the commanded set-point per node against
device time, a red line at each Emergency.

The signals and their device time are :func:`host_tools.signals.trace_signals`' (the unwrapped Feedback
Tick, as ``ieha-ctl plot`` draws them). matplotlib's object API on an Agg canvas: no pyplot state, no
display, safe in any thread.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import can

__all__ = ["write_plot"]

MODE_SPOOL, MODE_CURRENT = 1, 2  # the DBC's Command Mode values


def write_plot(frames: Sequence[can.Message], path: str | Path, title: str = "", fd: bool = False,
               rate: float = 1000.0) -> Path:
    """PNG of a trace: Position, chamber pressures and the commanded set-point per node vs device time
    (tick period 1/``rate``)."""
    import numpy as np
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from firmware_model.types import FaultCode
    from host_tools.signals import trace_signals

    path = Path(path)
    data = trace_signals(frames, fd=fd, period=1.0 / rate)
    fig = Figure(figsize=(10, 8), layout="constrained")
    FigureCanvasAgg(fig)
    ax_y, ax_p, ax_c = fig.subplots(3, 1, sharex=True)
    for node, d in sorted(data.nodes.items()):
        if "Position" in d:
            ax_y.plot(d["Position"][0], d["Position"][1] * 1e3, label=f"node {node}")
        if "PressureA" in d:
            ax_p.plot(d["PressureA"][0], d["PressureA"][1] / 1e5, label=f"P_A node {node}")
        if "PressureB" in d:
            ax_p.plot(d["PressureB"][0], d["PressureB"][1] / 1e5, "--", label=f"P_B node {node}")
        if "CommandMode" not in d:
            continue
        t_cmd, mode = d["CommandMode"]
        setpoints = (("SpoolPositionSetpoint", MODE_SPOOL, 1e3, f"X* node {node} [mm]"),
                     ("CoilCurrentSetpoint", MODE_CURRENT, 1.0, f"i* node {node} [A]"))
        for signal, want, factor, label in setpoints:
            if signal in d and np.any(mode == want):
                ax_c.step(t_cmd, np.where(mode == want, d[signal][1] * factor, np.nan), where="post",
                          label=label)
    for node, t, code in data.events:
        name = FaultCode(code).name if code in FaultCode._value2member_map_ else str(code)
        for ax in (ax_y, ax_p, ax_c):
            ax.axvline(t, color="red", alpha=0.5, lw=0.8)
        ax_y.annotate(f"node {node}: {name}", (t, 1.0), xycoords=("data", "axes fraction"), fontsize=8,
                      color="red", rotation=90, va="top", ha="right")
    ax_y.set_ylabel("Position Y [mm]")
    ax_p.set_ylabel("pressure (gauge) [bar]")
    ax_c.set_ylabel("command set-point")
    ax_c.set_xlabel(data.time_label)
    for ax in (ax_y, ax_p, ax_c):
        ax.grid(True, alpha=0.3)
        if ax.lines:
            ax.legend(loc="best", fontsize=7)
    if not frames:
        ax_y.text(0.5, 0.5, "no frames on the bus", transform=ax_y.transAxes, ha="center")
    fig.suptitle(title or "IEHA trace", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    return path
