"""Between the device's arrays (``DeviceBatch.io``) and the frames of the Engine: which array each
transmitted signal comes from, and the per-tick source matrix the batched encoders read.

Why a module of its own: the Engine's hot path reads the arrays directly (one matrix per tick, encoded in
one call by :class:`dbc.batch.FrameBatch`); the dict view (``Engine.outputs``) is the device's own,
built only when someone asks for it.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit

from dbc.batch_kernels import compiled
from firmware_model.firmware_params import TICK_S
from firmware_model.sensors import CHANNELS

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

