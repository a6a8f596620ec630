"""TEMPORARY: the array interface of helpers/DEVICE_IO.md (``dev.io``, ``dev.tick_io``) on top of today's
``DeviceBatch.tick``, so the Engine can use it before firmware_model's own implementation is merged.

The lead deletes this module at the merge: the Engine takes ``device.io`` / ``device.tick_io`` when the
DeviceBatch has them (:func:`device_io`). It converts the arrays to ``NodeInput`` s and the ``NodeOutput`` s
back to arrays, so it costs more than it saves; it exists for correctness, not speed.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from firmware_model.device import DeviceBatch, NodeInput
from firmware_model.device_params import ParamRequest
from firmware_model.firmware import REJECTION_REASONS

MAX_EMERG = 8


class DeviceIO:
    """The arrays of DEVICE_IO.md (column i = node ``node_ids[i]``)."""

    def __init__(self, n: int) -> None:
        self.cmd = np.zeros(n, dtype=np.int8)
        self.mode = np.zeros(n)
        self.reset = np.zeros(n)
        self.spool = np.zeros(n)
        self.has_spool = np.zeros(n, dtype=np.int8)
        self.current = np.zeros(n)
        self.has_current = np.zeros(n, dtype=np.int8)
        self.rej = np.zeros((n, len(REJECTION_REASONS)), dtype=np.int64)
        self.f_ext = np.zeros(n)
        self.meas = np.zeros((9, n))
        self.state = np.zeros(n, dtype=np.int64)
        self.fault = np.zeros(n, dtype=np.int64)
        self.fault_data = np.zeros(n)
        self.tick = 0
        self.n_emerg = np.zeros(n, dtype=np.int64)
        self.emerg = np.zeros((n, MAX_EMERG, 2))
        self.param_responses: dict[int, list[dict]] = {}
        self.version = np.zeros(n, dtype=np.int64)


class DeviceIOAdapter:
    """``io`` and ``tick_io`` for a DeviceBatch that has neither (module docstring)."""

    def __init__(self, dev: DeviceBatch) -> None:
        self.dev = dev
        self.io = DeviceIO(dev.n)
        self._inputs = [NodeInput() for _ in dev.node_ids]
        self._f_sent = np.zeros(dev.n)
        self._had_emerg = False
        self._state: list[int] = []
        self._fault: list[int] = []
        self._version: list[int] = []

    def tick_io(self, param_requests: Mapping[int, Sequence[ParamRequest]] | None = None) -> None:
        io, dev = self.io, self.dev
        ids = dev.node_ids
        tin: dict[int, NodeInput] = {}
        for i in [i for i, c in enumerate(io.cmd.tolist()) if c]:
            inp = tin[ids[i]] = self._inputs[i]
            c = {"Mode": float(io.mode[i]), "FaultReset": float(io.reset[i])}
            if io.has_spool[i]:
                c["SpoolPositionSetpoint"] = float(io.spool[i])
            if io.has_current[i]:
                c["CoilCurrentSetpoint"] = float(io.current[i])
            inp.command = c
        if np.count_nonzero(io.rej):
            for i in np.flatnonzero(io.rej.any(axis=1)).tolist():
                inp = tin.setdefault(ids[i], self._inputs[i])
                inp.rejections = [r for r, k in zip(REJECTION_REASONS, io.rej[i].tolist(), strict=True)
                                  for _ in range(k)]  # fmt: skip
        if param_requests:
            for nid, reqs in param_requests.items():
                tin.setdefault(nid, self._inputs[dev.index(nid)]).param_requests = list(reqs)
        changed = io.f_ext != self._f_sent
        if np.count_nonzero(changed):
            for i in np.flatnonzero(changed).tolist():
                tin.setdefault(ids[i], self._inputs[i]).f_ext = float(io.f_ext[i])
            self._f_sent[:] = io.f_ext
        io.cmd.fill(0)
        io.rej.fill(0)
        outs = dev.tick(tin)
        for inp in tin.values():
            inp.command, inp.rejections, inp.param_requests, inp.f_ext = None, (), (), None
        io.param_responses = {}
        np.copyto(io.meas, dev._meas)  # the readings tick() sampled (its reused array, CHANNELS order)
        n_emerg = io.n_emerg
        if self._had_emerg:
            n_emerg.fill(0)
            self._had_emerg = False
        o = None
        state = [o.heartbeat["State"] for o in outs.values()]
        if state != self._state:
            io.state[:] = self._state = state
        fault = [o.heartbeat["FaultCode"] for o in outs.values()]
        fault_changed = fault != self._fault
        if fault_changed:
            io.fault[:] = self._fault = fault
        version = [o.heartbeat["FirmwareVersion"] for o in outs.values()]
        if version != self._version:
            io.version[:] = self._version = version
        for i, nid in enumerate(ids):
            o = outs[nid]
            if o.emergencies:
                self._had_emerg = True
                if len(o.emergencies) > MAX_EMERG:
                    raise RuntimeError(f"more than {MAX_EMERG} Emergency events in one tick")
                n_emerg[i] = len(o.emergencies)
                for j, e in enumerate(o.emergencies):
                    io.emerg[i, j] = (e["FaultCode"], e["FaultData"])
            if o.param_responses:
                io.param_responses[nid] = list(o.param_responses)
        io.tick = int(o.tick) if o is not None else io.tick
        if fault_changed or any(fault):
            io.fault_data[:] = [fw.fault_data for fw in dev.firmware]


def device_io(dev: Any) -> tuple[Any, Any]:
    """(io, tick_io) of a DeviceBatch: its own when it has them, else this adapter's."""
    if hasattr(dev, "tick_io") and hasattr(dev, "io"):
        return dev.io, dev.tick_io
    a = DeviceIOAdapter(dev)
    return a.io, a.tick_io
