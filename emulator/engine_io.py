"""Between the device's arrays (``DeviceBatch.io``) and the frames of the Engine: which array each
transmitted signal comes from, and the per-node ``NodeOutput`` view of a tick for callers that read it.

Why a module of its own: the Engine's hot path reads the arrays directly (one matrix per tick, encoded in
one call by :class:`dbc.batch.FrameBatch`); the dict view is built only when someone asks for it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from dbc.batch_kernels import compiled
from firmware_model.device import NodeOutput
from firmware_model.firmware_params import TICK_S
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


@njit(cache=True)
def _fill(src, meas, state, fault, version, tick, uptime):  # one compiled call: 6 numpy row copies cost ~2 µs
    nch, n = meas.shape
    for i in range(n):
        for c in range(nch):
            src[c, i] = meas[c, i]
        src[nch, i] = state[i]
        src[nch + 1, i] = fault[i]
        src[nch + 2, i] = tick
        src[nch + 3, i] = uptime
        src[nch + 4, i] = version[i]


def filler(src: np.ndarray, io: Any, tick_mod: int) -> Any:
    """``fill()``: this tick's source matrix from the device's output arrays (values exactly as
    ``DeviceBatch.tick`` puts them in its dicts: Tick on the wire's modulus, UptimeMs = k · TICK_S)."""
    args = (src, io.meas, io.state, io.fault, io.version, 0.0, 0.0)
    kernel = compiled(_fill, *args)
    meas, state, fault, version = io.meas, io.state, io.fault, io.version

    def fill() -> None:
        tick = int(io.tick)
        kernel(src, meas, state, fault, version, float(tick % tick_mod), tick * TICK_S)

    return fill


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
