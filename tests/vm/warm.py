"""Import the project and compile (or load) its numba kernels once, so that later processes find them ready.

Why: under QEMU TCG every Python start re-imports numpy/numba/scipy (tens of seconds) and, with a cold numba
cache, compiles the model's kernels again (minutes). The harness runs :func:`warm` on the host before the
boot (host speed) into a numba cache directory that the guest sees read-only through its root share; the
guest's zygote (``tests/vm/guest/zygote.py``) runs it once more to hold everything in memory and forks the
CLIs from there. ``NUMBA_CPU_NAME=generic`` on both sides makes the cached machine code independent of the
CPU model that QEMU or the host reports (numba keys its cache on that name).

``python -m tests.vm.warm`` prints one JSON line: import and warm-up seconds, kernels loaded/compiled.
"""

from __future__ import annotations

import importlib
import json
import pkgutil
import sys
import time

#: The project's packages: everything the guest's CLIs import, lazily or not.
PACKAGES = ("dbc", "firmware_model", "emulator", "host_tools")
#: Third-party modules the CLIs import lazily (on a command's first use) that a fork should find loaded.
EXTRA = ("can.interfaces.socketcan", "cantools", "numpy", "tqdm")


def preload() -> list[str]:
    """Import every module of the project's packages (not ``__main__``) and :data:`EXTRA`; return failures."""
    failed = []
    for name in EXTRA:
        try:
            importlib.import_module(name)
        except ImportError as e:
            failed.append(f"{name}: {e}")
    for pkg in PACKAGES:
        mod = importlib.import_module(pkg)
        for info in pkgutil.walk_packages(mod.__path__, pkg + "."):
            if info.name.rsplit(".", 1)[-1] == "__main__":
                continue
            try:
                importlib.import_module(info.name)
            except Exception as e:  # an optional dependency missing: the fork imports it itself, if ever
                failed.append(f"{info.name}: {type(e).__name__}: {e}")
    return failed


def warm_kernels() -> None:
    """Tick one device through boot, spool-position and coil-current control and idle ticks: the calls
    (with the argument types) the emulator and ``ieha-ctl verify`` make, so every kernel is compiled."""
    from firmware_model.device import DeviceBatch, NodeInput
    from firmware_model.plant_params import IEHAParams
    from firmware_model.types import Mode

    dev = DeviceBatch([1], IEHAParams(), seed=0)
    for k in range(300):
        mode = Mode.SPOOL_POSITION if k < 150 else Mode.COIL_CURRENT
        cmd = {"Mode": int(mode), "FaultReset": 0, "SpoolPositionSetpoint": 1e-4, "CoilCurrentSetpoint": 0.1}
        dev.tick({1: NodeInput(command=cmd)})
    for _ in range(20):
        dev.tick()
    # the Engine compiles the batch codec's kernels (dbc.batch) and its source fill (emulator.engine_io) when
    # it is built: build one per profile and drive it, so a CLI forked in the guest compiles nothing under TCG
    from dbc.codec import E2ESender, shared_codec
    from emulator.engine import Engine

    for fd in (False, True):
        eng, codec, tx = Engine([1, 2], fd=fd), shared_codec(fd), E2ESender()
        for k in range(80):
            sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-5 * (k % 7)}
            eng.tick([codec.encode_si("Command", n, sig, tx) for n in (1, 2)])


def kernel_stats() -> dict[str, int]:
    """numba dispatchers of the model, the batch codec and the Engine: how many signatures came from the
    cache and how many were compiled."""
    from numba.core.registry import CPUDispatcher

    hits = misses = 0
    for name, mod in list(sys.modules.items()):
        if not name.startswith(("firmware_model", "dbc", "emulator")):
            continue
        for obj in vars(mod).values():
            if isinstance(obj, CPUDispatcher) and obj.__module__ == name:
                st = obj.stats
                hits += sum(st.cache_hits.values())
                misses += sum(st.cache_misses.values())
    return {"kernels_from_cache": hits, "kernels_compiled": misses}


def warm() -> dict[str, object]:
    t0 = time.monotonic()
    failed = preload()
    t1 = time.monotonic()
    warm_kernels()
    t2 = time.monotonic()
    return {"import_s": round(t1 - t0, 2), "kernels_s": round(t2 - t1, 2), **kernel_stats(),
            "import_failures": failed}


if __name__ == "__main__":
    print(json.dumps(warm()))
