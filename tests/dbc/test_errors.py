"""One exception family (dbc.errors): every error class of the project is an IEHAError, keeps the built-in
base it had (a ValueError stays one), and the CLIs' UsageError is the family's."""

from __future__ import annotations

import importlib
import inspect
import pkgutil

import pytest

from dbc.errors import BusError, IEHAError, UsageError, one_line

PACKAGES = ("dbc", "emulator", "host_tools", "firmware_model")
#: outside the family on purpose: firmware_model imports nothing of the project (pure)
OUTSIDE = {"firmware_model.plant_params.ParamError"}
#: defined in modules other work is changing at the same time; re-parented when those land
PENDING: set[str] = set()  # classes still to re-parent (none)


def _project_exceptions() -> dict[str, type]:
    found: dict[str, type] = {}
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        for info in pkgutil.walk_packages(pkg.__path__, f"{pkg_name}."):
            if info.name.endswith("__main__"):
                continue
            mod = importlib.import_module(info.name)
            for name, obj in vars(mod).items():
                if inspect.isclass(obj) and issubclass(obj, Exception) and obj.__module__ == info.name:
                    found[f"{info.name}.{name}"] = obj
    return found


def test_every_project_exception_is_in_the_family():
    found = _project_exceptions()
    assert len(found) >= 15, sorted(found)  # the walk sees the classes (17 in the count)
    outside = {name for name, cls in found.items() if not issubclass(cls, IEHAError)}
    assert outside == (OUTSIDE | PENDING) & set(found), outside


@pytest.mark.parametrize(
    "path, builtin",
    [
        ("emulator.faults.FaultError", ValueError),
        ("host_tools.traces.TraceError", ValueError),
        ("host_tools.replay.FilterError", ValueError),
        ("host_tools.plot.PlotError", ValueError),
        ("host_tools.verify.VerifyInputError", ValueError),
        ("host_tools.trajectories.TrajectoryError", ValueError),
        ("host_tools.identify.model.IdentifyInputError", ValueError),
        ("host_tools.study.spec.StudyError", ValueError),
        ("dbc.transport.BusError", RuntimeError),
        ("emulator.runner.BusLost", RuntimeError),
        ("emulator.workers.WorkerError", RuntimeError),
        ("emulator.demo.DemoError", RuntimeError),
        ("host_tools.study.execute.ClusterError", RuntimeError),
        ("host_tools.study.sim.RunError", RuntimeError),
        ("firmware_model.plant_params.ParamError", ValueError),
    ],
)
def test_each_class_keeps_its_builtin_base(path, builtin):
    mod, name = path.rsplit(".", 1)
    assert issubclass(getattr(importlib.import_module(mod), name), builtin)


def test_input_errors_are_usage_errors_and_bus_errors_are_bus_errors():
    from emulator.faults import FaultError
    from emulator.runner import BusLost
    from host_tools.traces import TraceError

    assert issubclass(TraceError, UsageError) and issubclass(FaultError, UsageError)
    assert issubclass(BusLost, BusError) and not issubclass(BusError, UsageError)


def test_one_usage_error_and_one_bus_error_wherever_they_are_imported_from():
    import dbc.transport
    import emulator.cli
    import host_tools.cli

    assert emulator.cli.UsageError is host_tools.cli.UsageError is UsageError
    assert dbc.transport.BusError is BusError


def test_one_line():
    assert one_line(UsageError("first\nsecond")) == "first"
    assert one_line(BusError()) == "BusError"
