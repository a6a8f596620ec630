"""``ieha-ctl replay``: send a trace's frames again on its own timing, on an absolute schedule.

Frame i is due at T0 + (t_i − t_0)/speed (+ one trace length per loop): each send waits for its own
deadline on the monotonic clock (sleep to a margin, then spin), so a late wake-up never shifts the frames
after it — timing errors do not accumulate as with sleep-per-gap. The achieved error (send time − due
time) is measured for every frame and summarised as p50/p99/max.

``--only-commands`` keeps what the robot side sends (SYNC, Command, ParamRequest) so a live emulator
answers them; ``--refresh-e2e`` re-encodes Command counters and CRCs so a looped trace stays acceptable
to the device's E2E check.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterable
from typing import Any

import can
import numpy as np

from dbc.errors import UsageError

from . import protocol
from .jitter import stats


class FilterError(UsageError):
    """A ``--filter`` that selects nothing or names no ID: one line, exit 2."""


_CMD = protocol.FUNCTION_BASE["Command"]
#: the ``--filter`` syntax by example (IDs from dbc.ids: node 1's Feedback, the Command range)
FILTER_EXAMPLE = f"{protocol.frame_id('Feedback', 1):#05x},{_CMD:#05x}-{_CMD + 0xF:#05x},Command,SYNC"


def parse_filter(text: str) -> set[int]:
    """IDs, ID ranges, function names and frame names (see :data:`FILTER_EXAMPLE`) -> set of frame IDs."""
    ids: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x, 0) for x in part.split("-", 1))
                if a > b:
                    raise ValueError
                ids.update(range(a, b + 1))
                continue
            ids.add(int(part, 0))
            continue
        except ValueError:
            pass
        if part.upper() == "SYNC":
            ids.add(protocol.SYNC_ID)
        elif part in protocol.FUNCTION_BASE:
            ids.update(protocol.frame_id(part, n) for n in range(1, protocol.MAX_NODE + 1))
        elif "_N" in part and part.split("_N")[0] in protocol.FUNCTION_BASE:
            fn, node = part.split("_N", 1)
            try:
                ids.add(protocol.frame_id(fn, int(node)))
            except ValueError:
                raise FilterError(f"bad filter entry {part!r}") from None
        else:
            raise FilterError(
                f"bad filter entry {part!r}: use IDs, ranges, functions or names, e.g. {FILTER_EXAMPLE}"
            )
    if not ids:
        raise FilterError(f"filter {text!r} selects no IDs")
    return ids


def select(
    frames: Iterable[can.Message], filter_ids: set[int] | None = None, only_commands: bool = False
) -> list[can.Message]:
    out = []
    for m in frames:
        if m.is_error_frame:
            continue
        if filter_ids is not None and m.arbitration_id not in filter_ids:
            continue
        if only_commands:
            c = protocol.classify(m.arbitration_id)
            if c is None or c[0] not in protocol.HOST_FUNCTIONS or m.is_extended_id:
                continue
        out.append(m)
    return out


def _fresh(m: can.Message) -> can.Message:
    return can.Message(
        arbitration_id=m.arbitration_id,
        data=bytes(m.data),
        is_extended_id=m.is_extended_id,
        is_fd=m.is_fd,
        bitrate_switch=m.bitrate_switch,
        is_remote_frame=m.is_remote_frame,
        dlc=m.dlc,
    )


class E2ERefresher:
    """Re-encode E2E-protected frames with a new alive-counter sequence (and so a new CRC)."""

    def __init__(self, fd: bool):
        from dbc.codec import Codec, Decoded, E2ESender

        self.codec = Codec(fd=fd)
        self.sender = E2ESender()
        self._decoded = Decoded

    def __call__(self, m: can.Message) -> can.Message:
        info = self.codec.by_id.get(m.arbitration_id)
        if info is None or not info.e2e:
            return m
        res = self.codec.decode(m, check_crc=False)
        if not isinstance(res, self._decoded):
            return m
        return self.codec.encode(res.function, res.node, res.signals, self.sender)


def schedule(frames: list[can.Message], speed: float = 1.0, loops: int = 1) -> np.ndarray:
    """Due offsets [s] from the start for ``loops`` passes; a pass starts one median period after the last."""
    if speed <= 0 or not math.isfinite(speed):
        raise ValueError("speed must be a positive number")
    ts = np.fromiter((m.timestamp for m in frames), dtype=float, count=len(frames))
    rel = ts - ts[0]
    if np.any(np.diff(rel) < 0):  # out-of-order timestamps in the file: keep the file order, never go back
        rel = np.maximum.accumulate(rel)
    d = np.diff(rel)
    gap = float(np.median(d[d > 0])) if np.any(d > 0) else 1e-3
    length = (rel[-1] if len(rel) else 0.0) + gap
    return np.concatenate([rel + i * length for i in range(loops)]) / speed


def replay(
    bus: can.BusABC,
    frames: list[can.Message],
    *,
    speed: float = 1.0,
    loops: int = 1,
    refresh_e2e: bool = False,
    fd: bool = False,
    margin: float = 200e-6,
    progress: bool = False,
) -> dict[str, Any]:
    """Send ``frames`` on their schedule; returns counts and the achieved timing error."""
    if not frames:
        raise ValueError("nothing to replay (the filter selected no frames)")
    due = schedule(frames, speed, loops)
    n = len(frames)
    refresher = E2ERefresher(fd) if refresh_e2e else None
    err = np.zeros(len(due))
    errors = 0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(due), unit="frame", leave=False, mininterval=0.5)
    t0 = time.monotonic() + 0.01
    for i, d in enumerate(due.tolist()):
        m = _fresh(frames[i % n])
        if refresher is not None:
            m = refresher(m)
        deadline = t0 + d
        delay = deadline - time.monotonic() - margin
        if delay > 0:
            time.sleep(delay)
        while True:
            now = time.monotonic()
            if now >= deadline:
                break
        err[i] = now - deadline
        try:
            bus.send(m, timeout=0.01)
        except (can.CanError, OSError, ValueError):
            errors += 1
        if bar is not None and i % 1000 == 999:
            bar.update(1000)
    if bar is not None:
        bar.close()
    wall = time.monotonic() - t0
    return {
        "frames_sent": len(due) - errors,
        "send_errors": errors,
        "loops": loops,
        "speed": speed,
        "scheduled_s": float(due[-1]),
        "wall_s": wall,
        "timing_error_s": stats(err),
    }


def format_result(r: dict[str, Any]) -> str:
    e = r["timing_error_s"]
    return (
        f"replayed {r['frames_sent']} frames ({r['loops']} loop{'s' if r['loops'] > 1 else ''}, "
        f"speed {r['speed']:g}) in {r['wall_s']:.3f} s; send errors {r['send_errors']}\n"
        f"  timing error vs absolute schedule: p50 {e['p50'] * 1e6:.0f} µs  p99 {e['p99'] * 1e6:.0f} µs  "
        f"max {e['max'] * 1e6:.0f} µs"
    )
