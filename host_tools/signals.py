"""A trace's decoded signals per node against device time: the one trace → signals of the robot side.

``ieha-ctl plot`` and the pytest plugin's failure plot draw from :func:`trace_signals`; ``ieha-ctl jitter``
unwraps the Feedback ``Tick`` with :func:`unwrap_tick`. One definition of device time, so a plot and a
study of the same trace agree on when things happened:

*Device time* is the device's own tick count × the tick period T: each node's Feedback ``Tick``,
unwrapped (the classic frame carries it modulo 8, the FD profile's 32 bits rarely wrap). Of the values
``Tick + j·M`` the unwrapped tick is the one nearest to the newest tick plus the ticks elapsed since, as
the time master counts them: SYNC frames in a lockstep trace (one SYNC, one tick), else the arrival time
over T. So lost or late Feedback frames keep their tick (up to about M/2 ticks of error in that count),
and wall-clock speed never enters a lockstep trace's time axis. A Command is placed at the tick that
latches it (one after its node's newest Feedback); the node's other frames (Heartbeat, Diagnostics,
Emergency) at the tick they were sent in (its newest Feedback's). Frames before a node's first Feedback
take that first tick; a node without any Feedback follows the trace's newest tick. A trace without any
Feedback has no device time: its frames are placed at their timestamps since the first frame.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from . import protocol

if TYPE_CHECKING:
    import can

    from dbc.codec import Codec

__all__ = ["TraceSignals", "shared_codec", "trace_signals", "unwrap_tick"]

#: never plotted: E2E protection, the tick itself, a command's edge flag
SKIPPED = ("CRC", "Counter", "Tick", "FaultReset")
#: what a Command contributes: the set-points, and its Mode as ``CommandMode``
COMMAND_SIGNALS = ("SpoolPositionSetpoint", "CoilCurrentSetpoint")


def shared_codec(fd: bool = False) -> Codec:
    """:func:`dbc.codec.shared_codec`, imported on first use (importing this module stays cheap)."""
    from dbc.codec import shared_codec

    return shared_codec(fd)


def unwrap_tick(newest: int, raw: int, modulo: int, elapsed: float) -> int:
    """The tick a frame carrying ``raw`` (its tick mod ``modulo``) belongs to: of ``raw + j·modulo`` the one
    nearest to ``newest + elapsed`` (``newest``: the newest unwrapped tick; ``elapsed``: ticks since it,
    as counted by another clock). A late frame of an older tick is a small step back, a loss a step
    forward, a long silence whole wraps."""
    d = (int(raw) - newest) % modulo
    d += round((elapsed - d) / modulo) * modulo
    return newest + d


@dataclass
class TraceSignals:
    """What :func:`trace_signals` found: ``nodes[node][signal] = (t [s], values SI)`` (a Command's Mode is
    also ``CommandMode``; a Heartbeat's State is left out beside the Feedback's), ``events``: one
    ``(node, t, FaultCode)`` per Emergency, and whether ``t`` is device time (else timestamps)."""

    nodes: dict[int, dict[str, tuple[np.ndarray, np.ndarray]]] = field(default_factory=dict)
    events: list[tuple[int, float, int]] = field(default_factory=list)
    device_time: bool = False
    period: float = 1e-3

    @property
    def time_label(self) -> str:
        if self.device_time:
            return f"device time [s] (Feedback Tick × {self.period * 1e3:g} ms)"
        return "time [s] (since the first frame)"


def _is_fd(frames: Iterable[can.Message]) -> bool:
    return any(m.is_fd or len(m.data) > 8 for m in frames)


def trace_signals(frames: Sequence[can.Message], *, fd: bool | None = None, period: float | None = None
                  ) -> TraceSignals:
    """Decode every IEHA frame of a trace (no E2E check: a corrupted frame is still shown) and place it in
    device time (module docstring). ``fd``: the DBC profile (default: CAN FD if any frame is);
    ``period``: T [s] (default: the DBC's SYNC cycle time)."""
    from dbc.codec import Decoded

    if fd is None:
        fd = _is_fd(frames)
    if period is None:
        period = protocol.cycle_time(protocol.SYNC_ID, fd) or 1e-3
    codec = shared_codec(fd)
    modulo = codec.tick_modulo()
    fb_nodes = {c[1] for m in frames if not m.is_extended_id
                and (c := protocol.classify(m.arbitration_id)) is not None and c[0] == "Feedback"}
    have_fb = bool(fb_nodes)
    t0 = min((m.timestamp for m in frames), default=0.0)
    lockstep = any(m.arbitration_id == protocol.SYNC_ID and not m.is_extended_id for m in frames)

    syncs = 0  # SYNC frames so far
    newest: dict[int, tuple[int, int, float]] = {}  # node -> (newest tick, SYNC count then, its arrival)
    first: dict[int, int] = {}  # node -> tick of its first Feedback
    # (node, signal, tick (None: before any Feedback of the node), latch offset, timestamp, value SI)
    records: list[tuple[int, str, int | None, int, float, float]] = []
    events: list[tuple[int, int | None, int, float]] = []  # (node, tick, FaultCode, timestamp)
    newest_any: int | None = None
    for m in frames:
        if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
            continue
        if m.arbitration_id == protocol.SYNC_ID:
            syncs += 1
            continue
        res = codec.decode_si(m, check_crc=False)
        if not isinstance(res, Decoded) or res.node <= 0:
            continue
        n, sig, fn = res.node, res.signals, res.function
        tick: int | None = None
        if fn == "Feedback":
            raw = int(sig.get("Tick", 0))
            if n in newest:
                k, k_syncs, k_t = newest[n]
                elapsed = syncs - k_syncs if lockstep else (m.timestamp - k_t) / period
                tick = unwrap_tick(k, raw, modulo, elapsed)
                if tick > k:  # a late frame of an older tick leaves the newest where it is
                    newest[n] = (tick, syncs, m.timestamp)
            else:
                tick = first[n] = raw
                newest[n] = (raw, syncs, m.timestamp)
            newest_any = tick if newest_any is None else max(newest_any, tick)
        elif n in newest:
            tick = newest[n][0]
        elif n not in fb_nodes:  # a node that never sends Feedback: the trace's newest tick
            tick = newest_any
        latch = 1 if fn == "Command" and tick is not None else 0
        if fn == "Emergency":
            events.append((n, tick, int(sig["FaultCode"]), m.timestamp))
        for name, v in sig.items():
            if name in SKIPPED or (fn == "Heartbeat" and name == "State"):
                continue
            if fn == "Command":
                if name == "Mode":  # as CommandMode too: Mode alone mixes in the device's own
                    records.append((n, "CommandMode", tick, latch, m.timestamp, float(v)))
                elif name not in COMMAND_SIGNALS:
                    continue
            records.append((n, name, tick, latch, m.timestamp, float(v)))

    first_any = min(first.values(), default=0)

    def when(node: int, tick: int | None, latch: int, stamp: float) -> float:
        if not have_fb:
            return stamp - t0
        if tick is None:
            tick = first.get(node, first_any)
        return (tick + latch) * period

    data: dict[int, dict[str, list[tuple[float, float]]]] = defaultdict(lambda: defaultdict(list))
    for n, name, tick, latch, stamp, v in records:
        data[n][name].append((when(n, tick, latch, stamp), v))
    out = TraceSignals(device_time=have_fb, period=period)
    for n in sorted(data):
        out.nodes[n] = {name: (np.array([p[0] for p in pts], dtype=float), np.array([p[1] for p in pts]))
                        for name, pts in data[n].items()}
    out.events = [(n, when(n, tick, 0, stamp), code) for n, tick, code, stamp in events]
    return out
