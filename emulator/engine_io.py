"""Between the device's arrays (DEVICE_IO: ``dev.io``) and the frames of the Engine: which array each
transmitted signal comes from, and the per-node ``NodeOutput`` view of a tick for callers that read it.

Why a module of its own: the Engine's hot path reads the arrays directly (one matrix per tick, encoded in
one call by :class:`dbc.batch.FrameBatch`); the dict view is built only when someone asks for it.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from firmware_model.device import NodeOutput
from firmware_model.device_params import TICK_S
from firmware_model.sensors import CHANNELS
from firmware_model.types import DeviceState, FaultCode

# rows of the Engine's per-tick source matrix: the 9 sensor channels, then these
ROW_STATE, ROW_FAULT, ROW_TICK, ROW_UPTIME, ROW_VERSION = range(len(CHANNELS), len(CHANNELS) + 5)
N_ROWS = ROW_VERSION + 1
_CH = {c: i for i, c in enumerate(CHANNELS)}

FEEDBACK = {"Position": _CH["position"], "Velocity": _CH["velocity"], "PressureA": _CH["p_a"],
            "PressureB": _CH["p_b"], "State": ROW_STATE, "Tick": ROW_TICK}  # fmt: skip
DIAGNOSTICS = {"Eccentricity": _CH["eccentricity"], "SpoolPosition": _CH["spool_position"],
               "CoilCurrent": _CH["coil_current"], "SupplyPressure": _CH["supply_pressure"],
               "OilTemperature": _CH["oil_temperature"]}  # fmt: skip
HEARTBEAT = {
    "State": ROW_STATE,
    "FaultCode": ROW_FAULT,
    "UptimeMs": ROW_UPTIME,
    "FirmwareVersion": ROW_VERSION,
}


def sources(function: str, fd: bool) -> dict[str, int]:
    """Signal -> source row of a transmitted frame (FD: the diagnostics ride in Feedback; Feedback's own
    signals take precedence, as the dicts of ``DeviceBatch.tick`` merged them)."""
    if function == "Feedback":
        return {**DIAGNOSTICS, **FEEDBACK} if fd else dict(FEEDBACK)
    return dict({"Diagnostics": DIAGNOSTICS, "Heartbeat": HEARTBEAT}[function])


def fill(src: np.ndarray, io: Any, tick_mod: int) -> None:
    """This tick's source matrix from the device's output arrays (values as ``DeviceBatch.tick`` gives)."""
    src[: len(CHANNELS)] = io.meas
    src[ROW_STATE] = io.state
    src[ROW_FAULT] = io.fault
    tick = int(io.tick)
    src[ROW_TICK] = tick % tick_mod
    src[ROW_UPTIME] = tick * TICK_S
    src[ROW_VERSION] = io.version


def outputs(nodes: list[int], io: Any, src: np.ndarray, fd: bool) -> dict[int, NodeOutput]:
    """The ``NodeOutput`` of each node for the last tick, as the Engine's dicts were: Feedback's ``Tick`` on
    the wire's modulus and, in the FD profile, the diagnostics merged into Feedback."""
    out: dict[int, NodeOutput] = {}
    cols = src.T.tolist()
    for i, n in enumerate(nodes):
        v = cols[i]
        fb = {k: v[r] for k, r in sources("Feedback", fd).items()}
        for k in ("State", "Tick"):
            fb[k] = int(fb[k])
        diag = {k: v[r] for k, r in DIAGNOSTICS.items()}
        hb = {"State": int(v[ROW_STATE]), "FaultCode": int(v[ROW_FAULT]), "UptimeMs": v[ROW_UPTIME],
              "FirmwareVersion": int(v[ROW_VERSION])}  # fmt: skip
        em = [{"FaultCode": int(io.emerg[i, j, 0]), "FaultData": float(io.emerg[i, j, 1])}
              for j in range(int(io.n_emerg[i]))]  # fmt: skip
        pr = list(io.param_responses.get(n, ()))
        state, fault = DeviceState(int(v[ROW_STATE])), FaultCode(int(v[ROW_FAULT]))
        out[n] = NodeOutput(fb, diag, hb, em, pr, state, fault, int(io.tick))
    return out
