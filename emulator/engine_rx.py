"""The receive side of the Engine (see :mod:`emulator.engine`): what each received standard ID is to this
Engine, precomputed (one dict lookup per frame), and the per-tick decode of the received frames into the
device's input arrays. Functions of the Engine (``eng``), bound as its methods.

Why a module of its own: engine.py keeps the tick and the transmit side within one screenful each.
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from typing import Any

import can

from dbc.codec import Decoded
from dbc.routes import rx_route
from firmware_model.firmware_params import ParamRequest

RX_FUNCTIONS = ("Command", "ParamRequest", "Sync")
# What a received standard ID is to this Engine (precomputed per ID: one dict lookup per frame).
_RX_OWN, _RX_DEVICE, _RX_NODE, _RX_COMMAND, _RX_PARAM, _RX_SYNC = range(6)
_RX_CODE = {"Command": _RX_COMMAND, "ParamRequest": _RX_PARAM, "Sync": _RX_SYNC}


def routes(eng: Any) -> dict[int, tuple]:
    """Standard ID -> (kind, node[, the codec's compiled route: ``decode(msg) -> SI dict | reason``])."""
    hosted = set(eng.nodes)
    route: dict[int, tuple] = {}
    for info in eng.codec.messages():
        fid, fn, node = info.frame_id, info.function, info.node
        if fid in eng._own_ids:
            route[fid] = (_RX_OWN, node)
        elif fn not in RX_FUNCTIONS:
            route[fid] = (_RX_DEVICE, node)
        elif fn != "Sync" and node not in hosted:
            route[fid] = (_RX_NODE, node)
        elif fn == "ParamRequest":
            route[fid] = (_RX_PARAM, node)
        else:
            r = rx_route(eng.codec, fn, node, eng.receivers.get(node))
            route[fid] = (_RX_CODE[fn], node, r, eng._col.get(node, -1))
    # Command IDs of hosted nodes: (node column, wire-cache key classic, FD) for _receive's fast path
    eng._cmd_fast = {
        fid: (r[3], (fid, False, eng._cmd.length), (fid, True, eng._cmd.length))
        for fid, r in route.items() if r[0] == _RX_COMMAND
    }  # fmt: skip
    return route


def receive(eng: Any, frames_in: Sequence[can.Message]) -> None:
    """Decode the tick's frames into the device's input arrays (never raises): Commands the batch
    takes are queued and decoded together; any other Command first decodes the queue (arrival order),
    then goes through the per-frame route, whose verdict lands in the same arrays."""
    # the hot path of every tick: plain local counts, folded into the counters once at the end
    c = eng.counters
    route, cache, batch = eng._route, eng._wire_cache, eng._cmd
    take = batch.take
    q_data, q_col = batch.queue
    add_data, add_col = q_data.append, q_col.append
    refresh = eng.WIRE_REFRESH
    fast_get, exact = eng._cmd_fast.get, eng._wire_exact
    n_frames = n_own = n_foreign = n_other = n_cmd = 0
    wire = 0
    for msg in frames_in:
        try:  # the usual frame: a Command of a hosted node the batch takes (take() has no side effect)
            f = fast_get(msg.arbitration_id) if msg.is_extended_id is False else None
            if f is not None:
                fd = msg.is_fd
                data = take(msg) if (fd is False or fd is True) else None
                if data is None:
                    f = None
        except Exception:
            f = None
        if f is not None:
            n_frames += 1
            key = f[2] if fd else f[1]
            entry = cache.get(key)
            if entry is None or entry[1] >= refresh:
                try:  # noqa: SIM105 - a with-block costs more in the per-frame loop
                    wire += exact(msg, key)
                except Exception:
                    pass
            else:
                entry[1] += 1
                wire += entry[0]
            add_data(data)
            add_col(f[0])
            continue
        try:
            aid = int(msg.arbitration_id)
            ext = bool(msg.is_extended_id)
        except Exception:
            c["rx.malformed"] += 1
            continue
        n_frames += 1
        r = None if ext else route.get(aid)
        if r is not None and r[0] == _RX_OWN:
            n_own += 1  # not our echo (the runner drops those): a duplicate node or a spoofer
            eng.foreign_on_own_id[r[1]] += 1
        with contextlib.suppress(Exception):  # a frame python-can cannot even describe has no wire time
            wire += eng.wire_ns(msg)
        if r is None:
            n_foreign += 1
            continue
        kind = r[0]
        if kind == _RX_OWN:
            continue
        if kind == _RX_COMMAND:
            try:
                data = take(msg)
            except Exception:
                data = None
            if data is not None:
                add_data(data)
                add_col(r[3])
                continue
            batch.flush()
            res = r[2](msg)
            if res.__class__ is dict:
                if batch.accept(r[3], res):
                    c["rx.command_superseded"] += 1
                n_cmd += 1
            else:
                c["rx.rejected." + res] += 1
                c["e2e.Command." + res] += 1
                batch.reject(r[3], res)
        elif kind == _RX_NODE:
            n_other += 1
        elif kind == _RX_DEVICE:
            c["rx.other_device"] += 1
        elif kind == _RX_SYNC:
            res = r[2](msg)
            if res.__class__ is dict:
                eng._on_sync(res)
            else:
                c["rx.rejected." + res] += 1
                c["e2e.Sync." + res] += 1
        else:
            eng._param_request(msg, r[1])
    batch.flush()
    rejected, valid, superseded = batch.take_totals()
    if valid or rejected:
        n_cmd += valid
        if superseded:
            c["rx.command_superseded"] += superseded
        for reason, v in rejected.items():
            c["rx.rejected." + reason] += v
            c["e2e.Command." + reason] += v
    if n_frames:
        c["rx.frames"] += n_frames
        eng.rx_wire_ns += wire
        if n_own:
            c["rx.foreign_on_own_id"] += n_own
        if n_foreign:
            c["rx.foreign"] += n_foreign
        if n_other:
            c["rx.other_node"] += n_other
        if n_cmd:
            c["rx.command"] += n_cmd


def param_request(eng: Any, msg: Any, node: int) -> None:
    c = eng.counters
    res = eng.codec.decode(msg)
    if res.__class__ is not Decoded:
        reason = str(getattr(res, "reason", "malformed"))
        c["rx.rejected." + reason] += 1
        c["e2e.ParamRequest." + reason] += 1
        if getattr(res, "signal", None) != "ParamValue":
            return
        # a NaN/±inf value: index and access are intact, so the firmware answers (READ OK, WRITE
        # OUT_OF_RANGE) as a real drive does, instead of leaving the request unanswered
        try:
            s = eng.codec.message("ParamRequest", node).cantools.decode(bytes(msg.data), decode_choices=False)
        except Exception:
            return
    else:
        s = res.signals
    req = ParamRequest(
        index=int(s.get("ParamIndex", 0)),
        access=int(s.get("ParamAccess", 0)),
        value=float(s.get("ParamValue", 0.0)),
    )
    eng._preq.setdefault(node, []).append(req)
    c["rx.param_request"] += 1


def on_sync(eng: Any, signals: dict[str, Any]) -> None:
    eng.sync_count += 1
    eng.counters["rx.sync"] += 1
    sc = signals.get("SyncCounter")
    if sc is not None:
        sc = int(sc)
        if eng.last_sync_counter is not None and sc != (eng.last_sync_counter + 1) % 65536:
            eng.counters["sync.gaps"] += 1
        eng.last_sync_counter = sc
