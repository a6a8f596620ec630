"""The fault windows of an Engine (:mod:`emulator.faults`) applied through their effect objects
(:mod:`emulator.fault_effects`): device-side modifiers before the device tick, transmit-side effects on the
tick's frames after it. Functions of the Engine (``eng``) so that engine.py keeps the ordinary path.
"""

from __future__ import annotations

import heapq
from typing import Any

import can

from dbc.ids import is_function
from firmware_model.device import NodeInput

from .fault_effects import TxFrame, effect


def split(eng: Any) -> None:
    """The effects of the fault windows (:mod:`emulator.fault_effects`), device-side and transmit-side
    (in scenario order), so that a tick with no fault in a family does not look at the others."""
    effects = [effect(f) for f in eng.faults]
    eng._dev_faults = [e for e in effects if e.device]
    eng._txf = [e for e in effects if not e.device]
    eng._corrupt_counter = any(f.type == "corrupt_counter" for f in eng.faults)
    eng._n_faults = len(eng.faults)


def apply_device(eng: Any, k: int) -> None:
    """Write this tick's plant/sensor fault modifiers and external forces (reset when inactive)."""
    active = [f for f in eng._dev_faults if f.active(k)]
    if not active and not eng._device_faults_seen:
        return
    eng._device_faults_seen = bool(active)
    # the force of each node from its base value (a fault's force ends with it); the effects add to it
    tin = {n: NodeInput(f_ext=eng.f_ext[n]) for n in eng.nodes}
    dev = eng.device
    plant, sensors = dev.plant, dev.sensors
    plant.leak_factor[:] = 1.0
    plant.supply_factor[:] = 1.0
    plant.spool_stuck[:] = False
    for ch in sensors.bias:
        sensors.bias[ch][:] = 0.0
        sensors.noise[ch][:] = 0.0
        sensors.stuck[ch][:] = False
    c = eng.counters
    for f in active:
        key = f"faults.{f.type}.active_ticks"
        for n in eng.nodes:
            if f.applies(n):
                f.apply_device(eng, k, n, dev.index(n), tin)
                c[key] += 1
    for n, inp in tin.items():
        eng.io.f_ext[eng._col[n]] = inp.f_ext


def apply_tx(eng: Any, k: int, frames: list[tuple[int, can.Message]]) -> list[tuple[int, can.Message]]:
    active = [f for f in eng._txf if f.active(k)]
    if not active:
        if eng._corrupt_counter:
            for _, msg in frames:
                if is_function(msg.arbitration_id, "Feedback") and msg.data:
                    eng._wire_counter[msg.arbitration_id] = msg.data[1] & 0x0F
        return frames
    first = [f for f in active if not f.late]
    late = [f for f in active if f.late]
    out: list[tuple[int, can.Message]] = []
    for off, msg in frames:
        function, node = eng._node_of[msg.arbitration_id]
        fr = TxFrame(function, node, off, msg)
        for f in first:
            if f.applies(node):
                f.apply_frame(eng, k, fr)
        for f in late:
            if f.applies(node):
                f.apply_frame(eng, k, fr)
        if not fr.keep:
            continue
        msg = fr.msg
        if function == "Feedback" and msg.data:
            eng._wire_counter.setdefault(msg.arbitration_id, msg.data[1] & 0x0F)
            if not fr.corrupted_counter:
                eng._wire_counter[msg.arbitration_id] = msg.data[1] & 0x0F
        _place(eng, out, k, fr.off, msg)
        for _ in range(fr.copies):
            _place(
                eng,
                out,
                k,
                fr.off,
                can.Message(
                    arbitration_id=msg.arbitration_id,
                    data=bytes(msg.data),
                    is_extended_id=False,
                    is_fd=msg.is_fd,
                    bitrate_switch=msg.bitrate_switch,
                ),
            )
    return out


def _place(eng: Any, out: list, k: int, off: int, msg: can.Message) -> None:
    if off >= eng.period_ns:
        ticks, rest = divmod(off, eng.period_ns)
        heapq.heappush(eng._held, (k + ticks, next(eng._seq), rest, msg))
    else:
        out.append((off, msg))
