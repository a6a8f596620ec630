"""Compile (or load from numba's cache) every model kernel before a clock starts.

Why: the kernels are ``@njit(cache=True)`` and numba compiles lazily, per function and per argument type
signature, on first call. A realtime loop that makes the first call waits seconds to a minute (on a cold
cache, a loaded machine) inside its first tick; the controller on the other end sees no answer. So every
process that runs the model calls :func:`warmup` before its loop: it runs the code paths the loops use —
``DeviceBatch.tick`` (plant step + sensors + firmware), ``Plant.step(record=True)``, ``Sensors.measure``
of a read-only snapshot and of a plain state object — on a throw-away single actuator, which makes numba
compile or load every signature they need (one cache index file per compiled entry point,
:func:`kernels`: ``step_kernel``, ``init_pistons``, ``check_inputs``, ``sensors._measure_kernel``,
``_firmware_kernel.firmware_step`` and its helpers). The plant's component functions are
``inline="always"``: numba inlines their code into the kernel that calls them, so they have no compiled
code or cache file of their own. A warm cache makes this a load of ~1 s; nothing here touches the caller's
devices.

Pure apart from numba's own cache files: no wall clock, no I/O of ours, fixed inputs.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

_MODULES = (
    "firmware_model._firmware_kernel",
    "firmware_model._kernel",
    "firmware_model.carriage",
    "firmware_model.coil",
    "firmware_model.cylinder",
    "firmware_model.distributor",
    "firmware_model.friction",
    "firmware_model.pump",
    "firmware_model.sensors",
)

_done = False


def dispatchers() -> dict[str, Any]:
    """Every compiled function of the model, by ``module.name``."""
    from numba.core.registry import CPUDispatcher

    out: dict[str, Any] = {}
    for name in _MODULES:
        mod = importlib.import_module(name)
        for attr, obj in vars(mod).items():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == name:
                out[f"{name.rsplit('.', 1)[-1]}.{attr}"] = obj
    return out


def kernels() -> dict[str, Any]:
    """The compiled entry points among ``dispatchers()``: those not inlined into a caller."""
    return {k: d for k, d in dispatchers().items() if d.targetoptions.get("inline", "never") == "never"}


def cache_is_warm() -> bool:
    """True if numba's on-disk cache holds a fresh entry for every model kernel (so no compile is due).

    Reads numba's cache index (stamp = the source file's mtime and size); any doubt counts as cold.
    """
    try:
        for d in kernels().values():
            cache = getattr(d, "_cache", None)
            index = cache._cache_file._load_index() if cache is not None else {}
            if not index:
                return False
    except Exception:  # numba internals may change: then we just say "compiling"
        return False
    return True


def warmup(notify: Callable[[], None] | None = None) -> bool:
    """Run one tick on every kernel code path so that all compiled signatures exist in this process.

    ``notify`` is called first if the cache is cold (the caller prints "compiling the model kernels…").
    Idempotent and cheap after the first call in a process. Returns True if a compile was due.
    """
    global _done
    if _done:
        return False
    cold = not cache_is_warm()
    if cold and notify is not None:
        notify()
    _exercise()
    _done = True
    return cold


def _exercise() -> None:
    import numpy as np

    from firmware_model.device import DeviceBatch, NodeInput
    from firmware_model.plant_params import IEHAParams
    from firmware_model.sensors import Sensors

    p = IEHAParams()
    dev = DeviceBatch([1], p, seed=0)
    for _ in range(2):  # the first measure has no last value (has_last False), the second has
        dev.tick()
    dev.tick({1: NodeInput(f_ext=0.0)})
    plant = dev.plant
    plant.step(np.array([1]), np.array([1e-5]), np.array([0.0]), record=True)  # spool mode, recorded
    plant.step(np.array([2]), np.array([0.1]), np.array([0.0]))  # coil-current mode
    sens = Sensors(p, 1, seed=0)
    state = plant.state  # read-only snapshot arrays
    sens.measure(state)

    class _Plain:  # a state object that is not a PlantState: writable arrays on the sensors' other path
        pass

    plain = _Plain()
    for name in ("Y", "P_A", "P_B", "X", "E", "i_coil", "P_supply"):
        setattr(plain, name, np.array(getattr(state, name)))
    plain.T_oil = np.array(state.T_oil)
    sens.measure(plain)
    out = np.empty_like(dev._meas)
    sens.measure_into(plant._st, np.array(state.T_oil), out)  # writable temperature array
