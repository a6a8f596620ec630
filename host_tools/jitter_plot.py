"""``ieha-ctl jitter --plot``: the timing study as one PNG that reads at a glance.

Why this layout: one histogram over every ID on one axis is unreadable (Heartbeat's 100 ms and a pause
between two runs swamp Feedback's 1 ms). So each function (Feedback, Command, Diagnostics, Heartbeat) gets
its own panel on the scale of its own cycle time T, in units of T; intervals longer than ``GAP_CYCLES`` · T
are pauses or lost frames, counted and written in the panel instead of stretching its axis. Then the
command → feedback latency CDF with p50/p99 and the deadline, the Feedback lateness histogram (an
injected delay is a peak), and the bus load over time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import can
import numpy as np

from . import protocol

FUNCTIONS = ("Feedback", "Command", "Diagnostics", "Heartbeat")
GAP_CYCLES = 10  # an interval longer than this many cycles is a gap: counted, not drawn


def _intervals(t_all: np.ndarray, ids_arr: np.ndarray, fid: int) -> np.ndarray:
    return np.diff(np.sort(t_all[ids_arr == fid]))


def _period_panel(ax, r: dict[str, Any], t_all: np.ndarray, ids_arr: np.ndarray, function: str) -> None:
    blocks = [
        (name, b)
        for name, b in r["ids"].items()
        if "nominal_period_s" in b and (c := protocol.classify(int(b["id"], 16))) and c[0] == function
    ]
    ax.set_title(f"{function}: interval between frames")
    ax.set_xlabel("interval / T")
    if not blocks:
        ax.text(0.5, 0.5, f"no {function} frames", ha="center", va="center", transform=ax.transAxes)
        ax.set_yticks([])
        return
    period = blocks[0][1]["nominal_period_s"]
    notes = []
    shown = sorted(blocks, key=lambda nb: nb[0])[:4]
    bins = np.linspace(0.0, GAP_CYCLES, 20 * GAP_CYCLES + 1)
    for name, b in shown:
        d = _intervals(t_all, ids_arr, int(b["id"], 16)) / period
        gaps = d[d > GAP_CYCLES]
        ax.hist(d[d <= GAP_CYCLES], bins=bins, histtype="step", log=True, label=name.split("_")[-1])
        if gaps.size:
            notes.append(
                f"{name.split('_')[-1]}: {gaps.size} gap{'s' if gaps.size > 1 else ''} > {GAP_CYCLES} T "
                f"(longest {gaps.max() * period:.3g} s)"
            )
    ax.axvline(1.0, color="k", ls="--", lw=0.8)
    ax.set_ylabel("intervals")
    ax.set_xlim(0, GAP_CYCLES)
    unit = f"{period * 1e3:g} ms"
    ax.set_title(f"{function}: interval between frames (T = {unit}, {blocks[0][1]['nominal_from']})")
    ax.text(
        0.98,
        0.95,
        "\n".join(notes) if notes else f"no gaps > {GAP_CYCLES} T",
        ha="right",
        va="top",
        fontsize=8,
        transform=ax.transAxes,
        bbox={"boxstyle": "round", "fc": "white", "alpha": 0.8},
    )
    if not notes:
        notes.append(f"no gaps > {GAP_CYCLES} T")
    if len(shown) > 1:
        ax.legend(fontsize=7, loc="center right")
    else:
        notes.insert(0, f"node {shown[0][0].split('_N')[-1]}")
    ax.texts[-1].set_text("\n".join(notes))
    ax.grid(True, alpha=0.3)


def _latency_panel(ax, r: dict[str, Any]) -> None:
    lat_info = r["latency"]
    lat = np.sort(np.asarray(lat_info.get("_samples", np.zeros(0)), dtype=float)) * 1e3
    ax.set_title(f"command → feedback latency CDF ({lat_info['mode']})")
    ax.set_xlabel("latency [ms]")
    ax.set_ylabel("fraction of commands")
    if lat.size:
        ax.plot(lat, np.arange(1, lat.size + 1) / lat.size)
        p50, p99 = np.percentile(lat, [50, 99])
        for p, name, c in ((p50, "p50", "tab:green"), (p99, "p99", "tab:orange")):
            ax.axvline(p, color=c, ls=":", label=f"{name} {p:.2f} ms")
        ax.set_xlim(0, max(np.percentile(lat, 99.9) * 1.2, 1e-3))
    else:
        ax.text(
            0.5, 0.5, "no command matched to a feedback", ha="center", va="center", transform=ax.transAxes
        )
    deadline = lat_info.get("latency_deadline_s")
    fb = [b for n, b in r["ids"].items() if n.startswith("Feedback") and "nominal_period_s" in b]
    if deadline is None and fb:
        deadline, what = fb[0]["nominal_period_s"], "one Feedback cycle"
    else:
        what = "--latency-deadline"
    if deadline is not None:
        misses = int(np.sum(lat > deadline * 1e3))
        ax.axvline(
            deadline * 1e3, color="tab:red", label=f"deadline {deadline * 1e3:g} ms ({what}): {misses} over"
        )
        if lat.size:
            ax.set_xlim(0, max(ax.get_xlim()[1], deadline * 1e3 * 1.2))
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(True, alpha=0.3)


def _lateness_panel(ax, r: dict[str, Any]) -> None:
    fb = sorted((n, b) for n, b in r["ids"].items() if n.startswith("Feedback") and "lateness_histogram" in b)
    ax.set_title("Feedback lateness against the device's tick schedule")
    ax.set_xlabel("lateness [ms]")
    ax.set_ylabel("frames")
    if not fb:
        ax.text(0.5, 0.5, "no Feedback with a Tick", ha="center", va="center", transform=ax.transAxes)
        return
    hi = 0.0
    clipped = 0
    for name, b in fb[:4]:
        for key, style in (("lateness_histogram", "-"), ("local_lateness_histogram", "--")):
            h = b[key]
            counts = np.asarray(h["counts"], dtype=float)
            edges = np.arange(counts.size + 1) * h["bin_s"] * 1e3
            label = f"{name.split('_')[-1]} {'local ' if key.startswith('local') else ''}lateness"
            ax.stairs(counts, edges, ls=style, label=label)
            nz = np.flatnonzero(counts)
            if nz.size:
                hi = max(hi, edges[nz[-1] + 1])
            if key == "lateness_histogram":
                clipped += int(counts[-1])
                top = edges[-2]
    deadline = fb[0][1].get("deadline_s")
    if deadline is not None:
        misses = sum(b.get("deadline_misses", 0) for _, b in fb)
        ax.axvline(deadline * 1e3, color="tab:red", label=f"deadline {deadline * 1e3:g} ms: {misses} late")
        hi = max(hi, deadline * 1e3 * 1.5)
    ax.set_yscale("log")
    ax.set_xlim(0, hi or 1.0)
    if clipped:
        ax.text(0.98, 0.6, f"last bin: {clipped} frames ≥ {top:g} ms late", ha="right", fontsize=8,
                transform=ax.transAxes)  # fmt: skip
    ax.legend(fontsize=7)
    ax.grid(True, alpha=0.3)


def plot(r: dict[str, Any], frames: list[can.Message], out: str | Path) -> Path:
    """Write the PNG (matplotlib Agg, headless); ``r`` is :func:`host_tools.jitter.analyse`'s result."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_all = np.fromiter((m.timestamp for m in frames), dtype=float, count=len(frames))
    ids_arr = np.fromiter((m.arbitration_id for m in frames), dtype=np.int64, count=len(frames))
    fig = plt.figure(figsize=(12, 14))
    grid = fig.add_gridspec(4, 2, height_ratios=(1, 1, 1.1, 0.7))
    for i, function in enumerate(FUNCTIONS):
        _period_panel(fig.add_subplot(grid[i // 2, i % 2]), r, t_all, ids_arr, function)
    _latency_panel(fig.add_subplot(grid[2, 0]), r)
    _lateness_panel(fig.add_subplot(grid[2, 1]), r)
    ax = fig.add_subplot(grid[3, :])
    bl = r["bus_load"]
    tl = np.asarray(bl["_timeline"]) * 100
    ax.plot(np.arange(tl.size) * bl["window_s"], tl)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("bus load [%]")
    ax.set_title(f"bus load at {bl['bitrate'] / 1e3:.0f} kbit/s, {bl['window_s'] * 1e3:.0f} ms windows")
    ax.grid(True, alpha=0.3)
    fig.suptitle(
        f"timing of {r['frames']} frames over {r['duration_s']:.2f} s"
        f"{' (lockstep: T = median interval)' if r.get('lockstep') else ''}"
    )
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
