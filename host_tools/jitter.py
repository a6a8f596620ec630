"""Timing-jitter study of a trace: periods, lateness against the ideal schedule, latency, gaps, bus load.

Works on any trace python-can reads (``candump -l`` logs included): only timestamps and IDs are needed,
plus the Feedback ``Tick`` and SYNC ``SyncCounter`` (read straight from the payload bits the DBC defines,
without the E2E check, so corrupted frames are still timed).

Definitions (T = the DBC's cycle time of the ID, or the median interval for a foreign ID):

  In a lockstep trace (SYNC present) the time master sets the pace, so T is the median for every ID.
- *period*: the interval between consecutive frames of one ID; statistics and max |interval − T|.
- *slot*: the index k of the ideal schedule a frame belongs to. For Feedback it is the device tick
  (unwrapped from the 3-bit classic Tick by the arrival time; exact with the FD profile's 32 bits); for
  other IDs it follows from the arrival times. The ideal time of slot k is tracked as the lower envelope
  of arrival − k·T (frames can be late, never early), following slow clock drift.
- *lateness*: arrival − ideal time of its slot. An injected transmit delay shows up here directly.
  *local lateness*: the same against the lowest of the next 100 frames, robust to a sender whose tick
  clock re-anchors (an emulator that skipped slots under overload).
- *deadline miss*: lateness > ``deadline`` (default T/2). *gap*: missing slots (lost frames).
- *command → feedback latency*, matched by node and tick: lockstep traces (SYNC present): a Command sent
  between SYNC k−1 and SYNC k is latched at SYNC k, its feedback is that node's Feedback of tick k.
  Free-running traces: the command is latched at the device's next tick after its arrival (the tick's
  on-time instant from the local envelope), its feedback is the Feedback of that tick.
  Latency = feedback arrival − command arrival.
- *bus load*: exact frame bit lengths with stuffing (``dbc.bits``) summed per window over the bitrate.
"""

from __future__ import annotations

import itertools
import math
from collections import defaultdict
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import can
import numpy as np

from . import protocol
from .signals import unwrap_tick

PERCENTILES = (50.0, 99.0, 99.9)


def stats(x: np.ndarray) -> dict[str, float | int]:
    """count, mean, std, min, p50, p99, p99.9, max (SI, seconds)."""
    x = np.asarray(x, dtype=float)
    if x.size == 0:
        return {"count": 0}
    p = np.percentile(x, PERCENTILES)
    return {
        "count": int(x.size),
        "mean": float(x.mean()),
        "std": float(x.std()),
        "min": float(x.min()),
        "p50": float(p[0]),
        "p99": float(p[1]),
        "p99_9": float(p[2]),
        "max": float(x.max()),
    }


@cache
def _signal_layout(fd: bool, frame_id: int, signal: str) -> tuple[int, int] | None:
    """(start bit, length) of a little-endian unsigned signal in the DBC, for reading it from raw bytes."""
    try:
        import cantools

        import dbc as dbc_pkg
    except ImportError:
        return None
    path = Path(dbc_pkg.__file__).parent / ("ieha_fd.dbc" if fd else "ieha.dbc")
    db = _load_db(str(path))
    try:
        sig = db.get_message_by_frame_id(frame_id).get_signal_by_name(signal)
    except KeyError:
        return None
    if sig.byte_order != "little_endian" or sig.is_signed:
        return None
    del cantools
    return sig.start, sig.length


@cache
def _load_db(path: str):
    import cantools

    return cantools.database.load_file(path, strict=False)


def raw_field(msg: can.Message, signal: str) -> int | None:
    """An unsigned signal's raw value read from the payload (no E2E or range check), or None."""
    fd = bool(msg.is_fd or len(msg.data) > 8)
    layout = _signal_layout(fd, msg.arbitration_id, signal)
    if layout is None:
        return None
    start, length = layout
    if (start + length + 7) // 8 > len(msg.data):
        return None
    return (int.from_bytes(bytes(msg.data), "little") >> start) & ((1 << length) - 1)


def frame_bits(msg: can.Message) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of one frame on the wire, exact with stuffing."""
    from dbc import bits

    return bits.frame_bits_split(msg)


def wire_time(msg: can.Message, bitrate: float, data_bitrate: float) -> float:
    nominal, data = frame_bits(msg)
    return nominal / bitrate + data / data_bitrate


@dataclass
class SlotTrack:
    """Slot indices and lateness of one periodic frame stream (arrays in arrival order)."""

    k: np.ndarray  # slot index per frame
    lateness: np.ndarray  # arrival − ideal time of the frame's slot [s]
    a: float  # ideal time of slot k: a + b·k
    b: float
    local: np.ndarray | None = None  # lateness against the local envelope (see local_lateness)

    def ideal(self, k: np.ndarray | int) -> np.ndarray:
        return self.a + self.b * np.asarray(k, dtype=float)


def lower_support_line(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """(a, b) of the line y = a + b·x below every point that touches their lower convex hull at the median x.

    Frames are late, never early, so the on-time frames form the lower hull of (slot, arrival); this line
    is the ideal schedule, including a constant clock-rate difference between sender and receiver.
    """
    order = np.lexsort((y, x))
    xs, ys = x[order], y[order]
    keep = np.ones(len(xs), dtype=bool)
    keep[1:] = xs[1:] != xs[:-1]  # lowest y per x
    xs, ys = xs[keep].astype(float), ys[keep]
    if len(xs) == 1:
        return float(ys[0]), 0.0
    hull: list[tuple[float, float]] = []
    x0, y0 = xs[0], ys[0]  # work relative to the first point: keeps the cross products well conditioned
    for xi, yi in zip((xs - x0).tolist(), (ys - y0).tolist(), strict=True):
        while len(hull) >= 2:
            (x1, y1), (x2, y2) = hull[-2], hull[-1]
            if (x2 - x1) * (yi - y1) - (y2 - y1) * (xi - x1) <= 0:
                hull.pop()
            else:
                break
        hull.append((xi, yi))
    xm = float(np.median(xs - x0))
    for (x1, y1), (x2, y2) in itertools.pairwise(hull):
        if x1 <= xm <= x2:
            b = (y2 - y1) / (x2 - x1)
            return float(y0 + y1 - b * (x1 + x0)), float(b)
    (x1, y1), (x2, y2) = hull[-2], hull[-1]
    b = (y2 - y1) / (x2 - x1)
    return float(y0 + y1 - b * (x1 + x0)), float(b)


def track_slots(
    t: np.ndarray,
    period: float,
    ticks: np.ndarray | None = None,
    modulo: int | None = None,
    follow: float = 0.05,
) -> SlotTrack:
    """Assign each arrival (in arrival order) to a schedule slot and measure how late it is.

    Pass 1 assigns slots. With ``ticks`` (mod ``modulo``) the slot is the sender's own tick, unwrapped
    around the newest one seen by the time elapsed since it arrived, so a delayed or reordered frame keeps
    its true slot (up to about ``modulo``/2 ticks of delay). Without ticks a reference
    r (ideal time of the newest slot) follows the arrivals as their lower envelope (it drops to an early
    arrival and rises by ``follow`` of the residual per frame), and an arrival belongs to the slot its
    distance from r rounds to. Pass 2 measures lateness against the
    lower supporting line of (slot, arrival).
    """
    n = len(t)
    k = np.zeros(n, dtype=np.int64)
    if n == 0:
        return SlotTrack(k, np.zeros(0), 0.0, period)
    r = float(t[0])
    t_newest = float(t[0])
    k_prev = int(ticks[0]) if ticks is not None else 0
    k[0] = k_prev
    for i in range(1, n):
        if ticks is not None and modulo:
            # the sender's own tick, unwrapped around the newest one by the time since that one arrived
            # (not by an absolute clock: a lagging sender's ticks drift from wall time), as
            # host_tools.signals defines device time for a plot
            ki = unwrap_tick(k_prev, int(ticks[i]), modulo, (t[i] - t_newest) / period)
        else:
            ki = k_prev + max(1, round((t[i] - r) / period))
        k[i] = ki
        if ki > k_prev:  # a newer slot: move the reference; a late frame of an older slot leaves it
            r_k = min(r + (ki - k_prev) * period, float(t[i]))
            r = r_k + follow * (t[i] - r_k)
            k_prev = ki
            t_newest = float(t[i])
    a, b = lower_support_line(k, t)
    res = t - (a + b * k)
    late = np.maximum(res, 0.0)  # the line is below every point; clip rounding residue
    # the local envelope runs on the nominal schedule (a fitted slope would be bent by a re-anchoring)
    local = local_lateness((t - t[0]) - period * (k - k[0]))
    return SlotTrack(k=k, lateness=late, a=a, b=b, local=local)


LOCAL_WINDOW = 100  # frames ahead


def local_lateness(res: np.ndarray, window: int = LOCAL_WINDOW) -> np.ndarray:
    """Lateness against the lowest residual among this frame and the ``window`` frames that follow it.

    The global line assumes the sender's tick clock never jumps. A device that skips slots under overload
    re-anchors its clock later and later (its tick lags wall time), which the global line turns into a
    growing lateness. Those jumps only ever move the residual up, so the minimum over the frames *after*
    a frame is still an on-time reference for it: a delayed frame is measured against the on-time frames
    that follow. The price: an episode in which every frame is late for longer than the window is
    absorbed — the global figure shows those.
    """
    if res.size == 0:
        return res
    padded = np.concatenate([res, np.full(window, res[-1])])
    ahead = np.lib.stride_tricks.sliding_window_view(padded, window + 1).min(axis=1)
    return np.maximum(res - ahead, 0.0)


def _period_block(
    t: np.ndarray,
    period: float | None,
    nominal_from_dbc: bool,
    deadline_frac: float,
    ticks: np.ndarray | None,
    modulo: int | None,
) -> tuple[dict[str, Any], SlotTrack | None]:
    d = np.diff(t)
    out: dict[str, Any] = {"count": len(t)}
    if len(t) < 3:
        return out, None
    if period is None:
        period = float(np.median(d))
        if period <= 0:
            return out, None
    out["nominal_period_s"] = period
    out["nominal_from"] = "dbc" if nominal_from_dbc else "median"
    out["period"] = stats(d)
    out["period"]["max_abs_dev"] = float(np.max(np.abs(d - period)))
    order = np.argsort(t, kind="stable")
    tr = track_slots(t[order], period, ticks[order] if ticks is not None else None, modulo)
    out["lateness"] = stats(tr.lateness)
    out["local_lateness"] = stats(tr.local)
    deadline = deadline_frac * period
    # where the late frames are: an injected delay shows as a peak here, scheduling jitter as a tail
    late = tr.lateness[tr.lateness > deadline]
    out["late_frames"] = stats(late)
    bin_s = period / 4
    hist = np.bincount(np.minimum((tr.lateness / bin_s).astype(np.int64), 400))
    out["lateness_histogram"] = {"bin_s": bin_s, "counts": hist.tolist()}
    hist_l = np.bincount(np.minimum((tr.local / bin_s).astype(np.int64), 400))
    out["local_lateness_histogram"] = {"bin_s": bin_s, "counts": hist_l.tolist()}
    out["deadline_s"] = deadline
    out["deadline_misses"] = int(np.sum(tr.lateness > deadline))
    ks = np.unique(tr.k)
    dk = np.diff(ks)
    gaps_at = np.nonzero(dk > 1)[0]
    out["gaps"] = int(gaps_at.size)
    out["lost_frames"] = int(np.sum(dk[gaps_at] - 1))
    out["duplicates"] = int(len(tr.k) - len(ks))
    largest = gaps_at[np.argsort(dk[gaps_at])[::-1][:5]]
    out["largest_gaps"] = [
        {"at_s": float(tr.ideal(ks[j]) - t[0]), "missing": int(dk[j] - 1)} for j in largest
    ]
    return out, tr


def analyse(
    frames: list[can.Message],
    *,
    bitrate: float = 1e6,
    data_bitrate: float = 5e6,
    deadline_frac: float = 0.5,
    latency_deadline: float | None = None,
    window: float = 0.01,
) -> dict[str, Any]:
    """The whole study as one JSON-able dict (SI: seconds, fractions)."""
    if not frames:
        raise ValueError("no frames")
    t_all = np.fromiter((m.timestamp for m in frames), dtype=float, count=len(frames))
    t0 = float(t_all.min())
    fd_trace = any(m.is_fd or len(m.data) > 8 for m in frames)
    by_id: dict[int, list[int]] = defaultdict(list)
    for i, m in enumerate(frames):
        by_id[m.arbitration_id].append(i)

    # in a lockstep trace the time master sets the pace (faster or slower than the DBC's cycle times)
    lockstep = protocol.SYNC_ID in by_id
    ids: dict[str, Any] = {}
    fb_tracks: dict[int, tuple[np.ndarray, SlotTrack, float]] = {}  # node -> (arrival, track, T)
    for fid in sorted(by_id):
        idx = np.asarray(by_id[fid])
        t = t_all[idx]
        cls = protocol.classify(fid)
        period = protocol.cycle_time(fid, fd_trace) if cls and not lockstep else None
        ticks = modulo = None
        if cls and cls[0] == "Feedback":
            raw = [raw_field(frames[i], "Tick") for i in idx]
            if all(r is not None for r in raw):
                ticks = np.asarray(raw, dtype=np.int64)
                layout = _signal_layout(fd_trace, fid, "Tick")
                modulo = 1 << layout[1] if layout else None
        if cls and cls[0] in ("Emergency", "ParamResponse", "ParamRequest"):
            ids[protocol.id_name(fid)] = {"id": f"0x{fid:03X}", "count": len(idx), "event_driven": True}
            continue
        block, tr = _period_block(t, period, period is not None, deadline_frac, ticks, modulo)
        block["id"] = f"0x{fid:03X}"
        ids[protocol.id_name(fid)] = block
        if tr is not None and cls and cls[0] == "Feedback" and ticks is not None:
            order = np.argsort(t, kind="stable")
            fb_tracks[cls[1]] = (t[order], tr, block["nominal_period_s"])

    result: dict[str, Any] = {
        "frames": len(frames),
        "duration_s": float(t_all.max() - t0),
        "fd": fd_trace,
        "lockstep": lockstep,
        "ids": ids,
    }
    result["feedback_lateness"] = {
        f"N{n:02d}": stats(tr.lateness) for n, (_, tr, _) in sorted(fb_tracks.items())
    }
    result["feedback_local_lateness"] = {
        f"N{n:02d}": stats(tr.local) for n, (_, tr, _) in sorted(fb_tracks.items())
    }
    result["latency"] = _latency(frames, t_all, by_id, fb_tracks, latency_deadline)
    result["bus_load"] = _bus_load(frames, t_all, t0, bitrate, data_bitrate, window)
    return result


def _latency(frames, t_all, by_id, fb_tracks, latency_deadline) -> dict[str, Any]:
    sync_idx = np.asarray(by_id.get(protocol.SYNC_ID, []), dtype=np.int64)
    lockstep = sync_idx.size > 0
    out: dict[str, Any] = {"mode": "lockstep (SYNC)" if lockstep else "free-running (device tick clock)"}
    per_node: dict[str, Any] = {}
    all_lat: list[np.ndarray] = []
    sync_lat: list[np.ndarray] = []
    unmatched = 0
    t_sync = np.sort(t_all[sync_idx]) if lockstep else None
    for node, (t_fb, tr, period) in sorted(fb_tracks.items()):
        cmd_idx = by_id.get(protocol.frame_id("Command", node), [])
        t_cmd = np.sort(t_all[np.asarray(cmd_idx, dtype=np.int64)]) if cmd_idx else np.zeros(0)
        # first arrival of each slot's feedback
        fb_by_k: dict[int, float] = {}
        for kk, tt in zip(tr.k.tolist(), t_fb.tolist(), strict=True):
            fb_by_k.setdefault(kk, tt)
        lat = []
        if lockstep:
            # slot of each SYNC: the tick of the first feedback after it (lockstep answers SYNC k with tick k)
            ks_sorted = np.array(sorted(fb_by_k))
            t_first = np.array([fb_by_k[k] for k in ks_sorted])
            pos = np.searchsorted(t_sync, t_cmd, side="right")  # next SYNC after the command
            for tc, p in zip(t_cmd, pos, strict=True):
                if p >= len(t_sync):
                    unmatched += 1
                    continue
                j = np.searchsorted(t_first, t_sync[p], side="right")
                if j >= len(t_first) or (p + 1 < len(t_sync) and t_first[j] > t_sync[p + 1]):
                    unmatched += 1
                    continue
                lat.append(t_first[j] - tc)
            j = np.searchsorted(t_first, t_sync, side="right")
            ok = j < len(t_first)
            nxt = np.append(t_sync[1:], np.inf)
            ok &= np.where(ok, t_first[np.minimum(j, len(t_first) - 1)] <= nxt, False)
            sl = t_first[j[ok]] - t_sync[ok]
            sync_lat.append(sl)
            per_node.setdefault(f"N{node:02d}", {})["sync_to_feedback"] = stats(sl)
        else:
            # the device latches a command at its next tick. The tick's on-time instant comes from the
            # local envelope (arrival − local lateness), which stays right when the device's tick clock
            # re-anchors; slots without a frame are placed by the nominal period from the previous one.
            on_time: dict[int, float] = {}
            for kk, tt, lo in zip(tr.k.tolist(), t_fb.tolist(), tr.local.tolist(), strict=True):
                on_time[kk] = min(on_time.get(kk, math.inf), tt - lo)
            ks = np.array(sorted(on_time))
            ideal = np.maximum.accumulate(np.array([on_time[k] for k in ks]))
            for tc in t_cmd:
                j = int(np.searchsorted(ideal, tc, side="left"))
                if j >= len(ks):
                    unmatched += 1
                    continue
                kc = int(ks[j])
                if j > 0 and ks[j] - ks[j - 1] > 1:  # missing slots before ks[j]: the next tick may be one
                    kc = int(ks[j - 1]) + max(1, math.ceil((tc - ideal[j - 1]) / period))
                tf = fb_by_k.get(kc)
                if tf is None:
                    unmatched += 1
                    continue
                lat.append(tf - tc)
        lat_arr = np.asarray(lat)
        all_lat.append(lat_arr)
        node_out = per_node.setdefault(f"N{node:02d}", {})
        node_out["command_to_feedback"] = stats(lat_arr)
        if latency_deadline is not None:
            node_out["latency_deadline_misses"] = int(np.sum(lat_arr > latency_deadline))
    joined = np.concatenate(all_lat) if all_lat else np.zeros(0)
    out["command_to_feedback"] = stats(joined)
    if latency_deadline is not None:
        out["latency_deadline_s"] = latency_deadline
        out["latency_deadline_misses"] = int(np.sum(joined > latency_deadline))
    if sync_lat:
        out["sync_to_feedback"] = stats(np.concatenate(sync_lat))
    out["unmatched_commands"] = unmatched
    out["per_node"] = per_node
    out["_samples"] = joined  # for the plot; dropped from JSON
    return out


def _bus_load(frames, t_all, t0, bitrate, data_bitrate, window) -> dict[str, Any]:
    wt = np.fromiter((wire_time(m, bitrate, data_bitrate) for m in frames), dtype=float, count=len(frames))
    span = float(t_all.max() - t0)
    nbins = max(1, math.ceil(span / window)) if span > 0 else 1
    b = np.minimum(((t_all - t0) / window).astype(np.int64), nbins - 1)
    busy = np.bincount(b, weights=wt, minlength=nbins)
    load = busy / window
    if nbins > 1 and span % window:  # the last window is partial
        load[-1] = busy[-1] / max(span - (nbins - 1) * window, 1e-9)
    return {
        "bitrate": bitrate,
        "data_bitrate": data_bitrate,
        "window_s": window,
        "mean": float(wt.sum() / span) if span > 0 else float("nan"),
        "max": float(load.max()),
        "p99": float(np.percentile(load, 99)),
        "wire_time_total_s": float(wt.sum()),
        "_timeline": load,
    }


def strip_private(obj: Any) -> Any:
    """Drop the plot-only arrays (keys starting with ``_``) for JSON."""
    if isinstance(obj, dict):
        return {k: strip_private(v) for k, v in obj.items() if not str(k).startswith("_")}
    if isinstance(obj, list):
        return [strip_private(v) for v in obj]
    return obj


def _us(x: float | None) -> str:
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x * 1e6:.0f}"


def format_report(r: dict[str, Any]) -> str:
    """The human-readable table."""
    lines = [f"{r['frames']} frames over {r['duration_s']:.3f} s{' (CAN FD)' if r['fd'] else ''}"]
    if r.get("lockstep"):
        lines.append("lockstep trace (SYNC): the time master sets the pace; nominal periods are the medians")
    lines.append("")
    hdr = (
        f"{'ID':<18}{'count':>7}{'T_us':>7}{'mean':>8}{'std':>7}{'p50':>7}{'p99':>7}{'p99.9':>7}"
        f"{'maxdev':>8}{'late99':>8}{'lateMax':>8}{'loc99':>8}{'miss':>6}{'gaps':>6}{'lost':>6}"
    )
    lines += [
        "period and lateness per ID [µs] (late: against the whole trace's tick clock; loc: against the "
        "local envelope)",
        hdr,
    ]
    for name, b in r["ids"].items():
        if "period" not in b:
            lines.append(f"{name:<18}{b['count']:>7}" + ("  (event-driven)" if b.get("event_driven") else ""))
            continue
        p, lt, lo = b["period"], b["lateness"], b["local_lateness"]
        lines.append(
            f"{name:<18}{b['count']:>7}{_us(b['nominal_period_s']):>7}{_us(p['mean']):>8}{_us(p['std']):>7}"
            f"{_us(p['p50']):>7}{_us(p['p99']):>7}{_us(p['p99_9']):>7}{_us(p['max_abs_dev']):>8}"
            f"{_us(lt['p99']):>8}{_us(lt['max']):>8}{_us(lo['p99']):>8}{b['deadline_misses']:>6}{b['gaps']:>6}"
            f"{b['lost_frames']:>6}"
        )
    lat = r["latency"]
    c = lat["command_to_feedback"]
    lines += ["", f"command -> feedback latency ({lat['mode']}), matched by node and tick [µs]"]
    if c.get("count"):
        lines.append(
            f"  all nodes: n={c['count']} p50={_us(c['p50'])} p99={_us(c['p99'])} "
            f"p99.9={_us(c['p99_9'])} max={_us(c['max'])} unmatched={lat['unmatched_commands']}"
            + (f" over-deadline={lat['latency_deadline_misses']}" if "latency_deadline_misses" in lat else "")
        )
    else:
        lines.append("  no Command/Feedback pairs in this trace")
    if "sync_to_feedback" in lat:
        s = lat["sync_to_feedback"]
        lines.append(f"  SYNC -> feedback: p50={_us(s['p50'])} p99={_us(s['p99'])} max={_us(s['max'])}")
    for node, fl in r["feedback_lateness"].items():
        lo = r["feedback_local_lateness"][node]
        if fl.get("count"):
            lines.append(
                f"  feedback lateness {node}: p50={_us(fl['p50'])} p99={_us(fl['p99'])} max={_us(fl['max'])}"
                f"  (local: p50={_us(lo['p50'])} p99={_us(lo['p99'])} max={_us(lo['max'])})"
            )
    bl = r["bus_load"]
    lines += [
        "",
        f"bus load at {bl['bitrate'] / 1e3:.0f} kbit/s: mean {bl['mean'] * 100:.1f} %, "
        f"max {bl['max'] * 100:.1f} % (window {bl['window_s'] * 1e3:.0f} ms)",
    ]
    return "\n".join(lines)


def plot(r: dict[str, Any], frames: list[can.Message], out: str | Path) -> Path:
    """One panel per function on its own cycle time, latency CDF, Feedback lateness, bus load
    (:mod:`host_tools.jitter_plot`)."""
    from .jitter_plot import plot as _plot

    return _plot(r, frames, out)
