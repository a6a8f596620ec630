"""Timing-jitter studies: sweeps of faults, controller timing, gains and plant parameters, many seeded
runs in simulated time, one table, plots with spread, and where the cliff is (``ieha-ctl study``).

    from host_tools import study
    df = study.run("examples/jitter_study.toml")               # a local Dask cluster, one worker per core
    df = study.run(s, client=distributed.Client("tcp://..."))  # or any existing cluster

Modules, one job each: ``spec`` (the TOML study file -> validated run specs), ``sim`` (one run: emulator
and controller on a simulated-time network), ``execute`` (Dask, resume, the table), ``report`` (medians,
bands, the cliff, the summary), ``plots`` (PNG files), ``cli`` (the subcommand). docs/study.md is the guide.
Attributes are imported on first use, so ``ieha-ctl`` does not load Dask for its other commands.
"""

from __future__ import annotations

from typing import Any

_EXPORTS = {
    "run": "execute",
    "ClusterError": "execute",
    "Study": "spec",
    "StudyError": "spec",
    "load": "spec",
    "from_dict": "spec",
}
__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
