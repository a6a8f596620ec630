"""A batch of IEHA devices: one Plant (n actuators), one Sensors, the firmware of n nodes; one tick per call.

Tick order, the same for every node (CANopen-style synchronous sampling): the sensors sample the plant state
at the start of tick k (t = k·1 ms), each node's firmware runs on those readings and on the inputs of this
tick, then the plant advances one tick with the firmware's drive requests. The Feedback of tick k therefore
carries the sample taken at t = k ms and ``Tick = k``; a command latched in tick k acts on the plant during
[k, k+1) ms and shows in the Feedback of tick k+1 at the earliest — the one-tick latency of a real device.

Two interfaces to the same tick: :meth:`DeviceBatch.tick` (dicts of :class:`NodeInput` ->
:class:`NodeOutput`, for the API and tests) and :meth:`DeviceBatch.tick_io` over the arrays of
``DeviceBatch.io`` (:class:`DeviceIO`, for the emulator's loop: no per-node Python on the tick's path except
parameter access). Both give the same bits; the firmware of all nodes is one compiled call
(``_firmware_kernel``), like the plant and the sensors.

Pure and deterministic: with the same node ids, parameters, seed and the same sequence of inputs, every
output is bit-identical (the only randomness is the Sensors' seeded generator).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from firmware_model import _firmware_kernel as K
from firmware_model.firmware import Firmware, FirmwareBatch
from firmware_model.firmware_params import TICK_S, ActuatorLimits, FirmwareParams, ParamRequest
from firmware_model.plant import Plant
from firmware_model.plant_params import IEHAParams
from firmware_model.sensors import Sensors
from firmware_model.types import DeviceState, FaultCode

__all__ = ["DeviceBatch", "DeviceIO", "NodeInput", "NodeOutput"]


@dataclass(slots=True)
class NodeInput:
    """What reached one node in one tick.

    ``command``: the latest valid decoded Command of this tick (SI: Mode, FaultReset,
    SpoolPositionSetpoint [m] or CoilCurrentSetpoint [A]; other keys, e.g. Counter/CRC, are ignored), or None.
    ``rejections``: reasons the codec/E2E check rejected Command frames for this node this tick ("crc",
    "counter", "wrong_dlc", "out_of_range", "nan", "malformed"); they count as preceding ``command``.
    ``param_requests``: answered in order, in this tick.
    ``f_ext``: external force F_c on the load [N], opposing positive Y (eq. 17); None keeps the last value
    (0 N at start), so a force set once persists like a weight hung on the joint.
    """

    command: Mapping[str, float] | None = None
    rejections: Sequence[str] = ()
    param_requests: Sequence[ParamRequest] = ()
    f_ext: float | None = None


@dataclass(slots=True)
class NodeOutput:
    """One node's outputs of one tick, signal dicts in SI keyed by DBC signal name.

    The emulator decides which frames are due (cycle times, ``DeviceBatch.feedback_divider``); the dicts are
    filled every tick. Feedback.Tick is the device tick k (unwrapped; the wire keeps it modulo the signal
    width); Heartbeat.UptimeMs is SI like everything else: seconds since power-on at the sample, k · 1 ms.
    ``emergencies``: one {FaultCode, FaultData} per fault raised this tick, and one with FaultCode NONE
    (FaultData = the cleared code) per fault reset. ``param_responses``: one
    {ParamIndex, ParamAccess, ParamStatus, ParamValue} per request, ParamValue in the parameter's wire unit.
    """

    feedback: dict[str, float]
    diagnostics: dict[str, float]
    heartbeat: dict[str, float]
    emergencies: list[dict[str, float]]
    param_responses: list[dict[str, float]]
    state: DeviceState
    fault: FaultCode
    tick: int = 0


_NO_PARAMS: Mapping[int, Sequence[ParamRequest]] = {}


class DeviceIO:
    """The per-tick arrays of a :class:`DeviceBatch` (docs: ``DeviceBatch.tick_io``); column i = node_ids[i].

    Inputs, written by the caller before :meth:`DeviceBatch.tick_io` (``cmd`` and ``rej`` are cleared by it):
    ``cmd`` int8 (a valid decoded Command was latched), ``mode``, ``reset`` (FaultReset), ``spool`` [m] with
    ``has_spool``, ``current`` [A] with ``has_current``, ``rej`` (n, 6) rejection counts in
    ``firmware.REJECTION_REASONS`` order, ``f_ext`` [N] (persistent). Outputs, valid until the next tick:
    ``meas`` (9, n) readings in ``sensors.CHANNELS`` order, ``state``, ``fault``, ``fault_data``, ``tick``,
    ``n_emerg`` and ``emerg`` (n, MAX_EMERG, 2) (FaultCode, FaultData), ``param_responses`` (node -> list of
    response dicts, only nodes with requests), ``version``. The arrays are views of the firmware's and are
    reused every tick: write into them, never rebind them.
    """

    __slots__ = (
        "MAX_EMERG",
        "cmd",
        "current",
        "emerg",
        "f_ext",
        "fault",
        "fault_data",
        "has_current",
        "has_spool",
        "meas",
        "mode",
        "n_emerg",
        "param_responses",
        "rej",
        "reset",
        "spool",
        "state",
        "tick",
        "version",
    )  # fmt: skip

    def __init__(self, fwb: FirmwareBatch) -> None:
        self.cmd, self.has_spool = fwb.ci[K.CI_CMD], fwb.ci[K.CI_HAS_SPOOL]
        self.has_current = fwb.ci[K.CI_HAS_CURRENT]
        self.mode, self.reset = fwb.cf[K.CF_MODE], fwb.cf[K.CF_RESET]
        self.spool, self.current = fwb.cf[K.CF_SPOOL], fwb.cf[K.CF_CURRENT]
        self.rej = fwb.rej
        self.f_ext = np.zeros(fwb.n)
        self.meas = fwb.meas
        self.state, self.fault = fwb.I[K.I_STATE], fwb.I[K.I_FAULT]
        self.fault_data = fwb.F[K.F_FAULT_DATA]
        self.tick = -1
        self.n_emerg, self.emerg = fwb.I[K.I_N_EMERG], fwb.emerg
        self.MAX_EMERG = K.MAX_EMERG
        self.param_responses: dict[int, list[dict[str, float]]] = {}
        self.version = np.array([fw.version for fw in fwb.members], dtype=np.int64)


_NO_INPUT = NodeInput()
_STATES = tuple(DeviceState)
_FAULTS = tuple(FaultCode)


class DeviceBatch:
    """n IEHA nodes on one bus, simulated together (plant, sensors and firmware are batched numba kernels).

    ``node_ids``: CAN node ids (1..16), column i of the plant is ``node_ids[i]``. ``params``: one IEHAParams
    for all or one per node. ``firmware_params``: one FirmwareParams for all (each node gets its own copy,
    so a parameter write reaches only that node) or one per node.

    Fault injection: ``plant.leak_factor / supply_factor / spool_stuck`` and ``sensors.bias / noise / stuck``
    are (n,) arrays indexed by ``index(node)``; the external force comes with each ``NodeInput.f_ext``,
    ``io.f_ext`` or :meth:`set_external_force`.
    """

    def __init__(
        self,
        node_ids: Sequence[int],
        params: IEHAParams | Sequence[IEHAParams],
        seed: int = 0,
        firmware_params: FirmwareParams | Sequence[FirmwareParams] | None = None,
    ) -> None:
        self.node_ids = [int(n) for n in node_ids]
        n = len(self.node_ids)
        if n == 0 or len(set(self.node_ids)) != n:
            raise ValueError(f"node_ids must be non-empty and unique, got {list(node_ids)}")
        if any(not 1 <= nid <= 16 for nid in self.node_ids):
            raise ValueError(f"node ids must be in 1..16, got {self.node_ids}")
        plist = [params] * n if isinstance(params, IEHAParams) else list(params)
        if len(plist) != n:
            raise ValueError(f"{n} nodes but {len(plist)} parameter sets")
        if firmware_params is None or isinstance(firmware_params, FirmwareParams):
            fwp = [firmware_params] * n
        else:
            fwp = list(firmware_params)
            if len(fwp) != n:
                raise ValueError(f"{n} nodes but {len(fwp)} firmware parameter sets")
        if any(p.dt != TICK_S for p in plist):
            raise ValueError(f"the firmware runs once per plant step: IEHAParams.dt must be {TICK_S} s")
        self.seed = int(seed)
        self.plant = Plant(plist, n)
        self.sensors = Sensors(plist, n, seed=self.seed)
        limits = [ActuatorLimits.from_plant_params(p) for p in plist]
        self._fwb = fwb = FirmwareBatch(self.node_ids, fwp, limits)
        self.firmware: list[Firmware] = fwb.members
        self.io = DeviceIO(fwb)
        self._index = {nid: i for i, nid in enumerate(self.node_ids)}
        self._drive = fwb.I[K.I_DRIVE]  # the firmware's drive requests: the plant's inputs, no copy
        self._drive_sp = fwb.F[K.F_DRIVE_SP]
        self._meas = self.io.meas
        self._served: list[int] = []  # columns that answered parameter requests in the last tick
        self._version = self.io.version.tolist()
        self.n = n
        self.tick_count = 0

    # ------------------------------------------------------------------ lookup and hooks
    def index(self, node: int) -> int:
        """Column of ``node`` in the plant and sensor arrays (KeyError if it is not in the batch)."""
        return self._index[node]

    def node(self, node: int) -> Firmware:
        return self.firmware[self._index[node]]

    def set_external_force(self, node: int, force: float) -> None:
        """Set the persistent external force F_c [N] on ``node`` (same as ``NodeInput(f_ext=force)``)."""
        if not math.isfinite(force):
            raise ValueError(f"external force must be finite, got {force}")
        self.io.f_ext[self._index[node]] = force

    def feedback_divider(self, node: int) -> int:
        """Parameter 5: Feedback is due every n-th tick of this node (the emulator schedules it)."""
        return int(self.node(node).params.feedback_rate_divider)

    def e2e_max_counter_delta(self, node: int) -> int:
        """Parameter 6: N for the emulator's E2E receiver of this node's Command frames."""
        return int(self.node(node).params.e2e_max_counter_delta)

    def counters(self, node: int) -> dict[str, object]:
        """Rejections by reason, valid commands, watchdog trips, faults raised by code, resets (copies)."""
        return self.node(node).counters()

    def true_state(self, node: int) -> dict[str, object]:
        """The plant's true state (SI) and the firmware's state for ``node`` — what no sensor shows."""
        i = self._index[node]
        s = self.plant.state
        fw = self.firmware[i]
        return {
            "Y": float(s.Y[i]),
            "Ydot": float(s.Ydot[i]),
            "P_A": float(s.P_A[i]),
            "P_B": float(s.P_B[i]),
            "E": float(s.E[i]),
            "X": float(s.X[i]),
            "i_coil": float(s.i_coil[i]),
            "Q_pump": float(s.Q_pump[i]),
            "P_supply": float(s.P_supply[i]),
            "f_ext": float(self.io.f_ext[i]),
            "t": float(s.t[i]),
            "state": fw.state,
            "fault": fw.fault,
            "fault_data": fw.fault_data,
            "drive_mode": fw.drive_mode,
            "drive_setpoint": fw.drive_setpoint,
            "tick": fw.tick,
            "counters": fw.counters(),
        }

    # ------------------------------------------------------------------ the tick
    def tick_io(self, param_requests: Mapping[int, Sequence[ParamRequest]] | None = None) -> None:
        """Run one device tick for every node on the inputs in ``io``; the outputs are in ``io`` afterwards.

        ``param_requests``: node -> requests, answered in order before the firmware step
        (``io.param_responses``).
        Raises ValueError (before anything advances) for a node id not in the batch.
        """
        fwb, io = self._fwb, self.io
        if param_requests:
            index = self._index
            for nid in param_requests:
                if nid not in index:
                    raise ValueError(f"parameter requests for node {nid}, not in this batch {self.node_ids}")
        responses = fwb.responses
        if self._served:
            for c in self._served:
                responses[c] = []
            self._served = []
        if param_requests:
            served = {}
            for nid, reqs in param_requests.items():
                if reqs:
                    c = self._index[nid]
                    serve = fwb.members[c].serve_param
                    served[nid] = responses[c] = [serve(r) for r in reqs]
                    self._served.append(c)
            io.param_responses = served
        elif io.param_responses:
            io.param_responses = {}
        plant = self.plant
        # sensors read the plant's own state array: no snapshot, one compiled call
        meas = self.sensors.measure_into(plant._st, plant._T_oil_ro, fwb.meas)
        K.firmware_step(0, fwb.n, meas, fwb.cf, fwb.ci, fwb.rej, fwb.rejx, fwb.F, fwb.I, fwb.emerg)
        plant.step_arrays(self._drive, self._drive_sp, io.f_ext)
        io.tick = self.tick_count
        self.tick_count += 1

    def tick(self, inputs: Mapping[int, NodeInput] | None = None) -> dict[int, NodeOutput]:
        """Run one device tick for every node; nodes absent from ``inputs`` received nothing this tick.

        Raises ValueError (before anything advances) for a node id not in the batch or a non-finite f_ext;
        bus content never raises (bad commands are handled by the firmware). Built on :meth:`tick_io`.
        """
        preq = None
        if inputs:
            index = self._index
            for nid, inp in inputs.items():
                if nid not in index:
                    raise ValueError(f"input for node {nid}, which is not in this batch {self.node_ids}")
                if inp.f_ext is not None and not math.isfinite(inp.f_ext):
                    raise ValueError(f"node {nid}: f_ext must be finite, got {inp.f_ext}")
            fwb, f_ext = self._fwb, self.io.f_ext
            for nid, inp in inputs.items():
                c = index[nid]
                if inp.f_ext is not None:
                    f_ext[c] = inp.f_ext
                if inp.command is not None:
                    fwb.load_command(c, inp.command)
                if inp.rejections:
                    fwb.load_rejections(c, inp.rejections)
                if inp.param_requests:
                    if preq is None:
                        preq = {}
                    preq[nid] = inp.param_requests
        self.tick_io(preq)
        return self.outputs()

    def outputs(self) -> dict[int, NodeOutput]:
        """Each node's outputs of the last tick (:meth:`tick` or :meth:`tick_io`), as fresh dicts."""
        io = self.io
        pos, vel, p_a, p_b, spool, ecc, i_coil, p_sup, temp = io.meas.tolist()
        states, faults, n_emerg = io.state.tolist(), io.fault.tolist(), io.n_emerg.tolist()
        ticks = self._fwb.I[K.I_TICK].tolist()
        responses, version, emerg = io.param_responses, self._version, io.emerg
        out: dict[int, NodeOutput] = {}
        for i, nid in enumerate(self.node_ids):
            st, tick, fault = states[i], ticks[i], faults[i]
            k = n_emerg[i]
            em = [{"FaultCode": int(c), "FaultData": d} for c, d in emerg[i, :k].tolist()] if k else []
            out[nid] = NodeOutput(
                {"Position": pos[i], "Velocity": vel[i], "PressureA": p_a[i], "PressureB": p_b[i],
                 "State": st, "Tick": tick},
                {"Eccentricity": ecc[i], "SpoolPosition": spool[i], "CoilCurrent": i_coil[i],
                 "SupplyPressure": p_sup[i], "OilTemperature": temp[i]},
                {"State": st, "FaultCode": fault, "UptimeMs": tick * TICK_S, "FirmwareVersion": version[i]},
                em, (responses.get(nid) or []) if responses else [], _STATES[st], _FAULTS[fault], tick,
            )  # fmt: skip
        return out
