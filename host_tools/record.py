"""``ieha-ctl record``: every frame on the bus into a trace file, losing none at full bus load.

The receive loop does nothing but ``bus.recv`` and a queue append; formatting and disk I/O run on the
writer thread (:class:`host_tools.traces.BackgroundWriter`), so the socket is drained as fast as frames
arrive. On udp_multicast the socket receive buffer is enlarged (8 MiB) to ride out scheduling hiccups of
a shared machine. SIGINT/SIGTERM (or ``stop``) end the loop within one receive timeout (50 ms); the frames
the socket already holds (a recorder that fell behind on a loaded machine) are then read too, the writer
drains its queue and closes the file: the trace is complete and readable. Killed (SIGKILL), the trace keeps
everything up to the writer's last checkpoint, at most :data:`host_tools.traces.CHECKPOINT_S` old.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

import can

from . import protocol
from .traces import BackgroundWriter, TraceHeader, TraceWriter

RECV_TIMEOUT = 0.05
RCVBUF = 8 << 20
DRAIN_MAX = 1_000_000  # frames read from the socket after a stop; a bus that never pauses still ends


def record(
    bus: can.BusABC,
    path: str | Path,
    header: TraceHeader,
    *,
    duration: float | None = None,
    max_frames: int | None = None,
    stop: threading.Event | None = None,
    idle_timeout: float | None = None,
    progress: bool = False,
    on_start=None,
) -> dict[str, Any]:
    """Record until ``duration`` s, ``max_frames``, ``stop`` is set, or ``idle_timeout`` s without a frame."""
    stop = stop or threading.Event()
    writer = BackgroundWriter(TraceWriter(path, header))
    counts: Counter = Counter()
    n = 0
    t_first = t_last = None
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(unit="frame", leave=False, mininterval=0.5)
    t0 = time.monotonic()
    last_rx = t0
    recv, put = bus.recv, writer.put
    if on_start is not None:
        on_start()
    reason = "stopped"
    try:
        while True:
            if stop.is_set():
                # what the kernel already received before the stop belongs to the recording
                for _ in range(DRAIN_MAX if max_frames is None else max(0, max_frames - n)):
                    msg = recv(0)
                    if msg is None:
                        break
                    put(msg)
                    n += 1
                    counts[msg.arbitration_id] += 1
                    t_last = msg.timestamp
                    if t_first is None:
                        t_first = msg.timestamp
                break
            msg = recv(RECV_TIMEOUT)
            now = time.monotonic()
            if msg is not None:
                put(msg)
                n += 1
                counts[msg.arbitration_id] += 1
                last_rx = now
                if t_first is None:
                    t_first = msg.timestamp
                t_last = msg.timestamp
                if bar is not None and n % 1000 == 0:
                    bar.update(1000)
                if max_frames is not None and n >= max_frames:
                    reason = "max_frames"
                    break
            if duration is not None and now - t0 >= duration:
                reason = "duration"
                break
            if idle_timeout is not None and now - last_rx >= idle_timeout:
                reason = "idle_timeout"
                break
    finally:
        header.extra["stop_reason"] = reason
        written = writer.close()
        if bar is not None:
            bar.close()
    wall = time.monotonic() - t0
    span = (t_last - t_first) if (t_first is not None and t_last is not None) else 0.0
    by_name = {protocol.id_name(fid): c for fid, c in sorted(counts.items())}
    return {
        "path": str(path),
        "frames": written,
        "received": n,
        "wall_s": wall,
        "trace_span_s": span,
        "mean_rate_fps": n / span if span > 0 else 0.0,
        "ids": by_name,
        "stop_reason": reason,
        "header": {"dbc_sha256": header.dbc_sha256, "bus": header.bus, "start_time": header.start_time_iso},
        "emulators": [_identity(e) for e in header.emulators],
    }


def _identity(e: dict[str, Any]) -> str:
    params = "custom params" if e.get("params") else "default params"
    return (
        f"ieha-emu pid {e.get('pid')} nodes {e.get('nodes')} mode {e.get('mode')} "
        f"seed {e.get('seed')}, {params}"
    )


def format_result(r: dict[str, Any]) -> str:
    ids = ", ".join(f"{k} {v}" for k, v in list(r["ids"].items())[:8])
    more = f" (+{len(r['ids']) - 8} more IDs)" if len(r["ids"]) > 8 else ""
    return (
        f"recorded {r['frames']} frames in {r['wall_s']:.2f} s ({r['mean_rate_fps']:.0f} frames/s) to "
        f"{r['path']}\n  {ids}{more}\n  header: DBC sha256 {str(r['header']['dbc_sha256'])[:16]}…, "
        f"started {r['header']['start_time']}"
        + "".join(f"\n  emulator on the bus: {e}" for e in r.get("emulators", []))
        + ("" if r.get("emulators") else "\n  no emulator run announced here: verify needs --seed, --params")
    )
