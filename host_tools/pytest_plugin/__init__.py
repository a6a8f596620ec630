"""pytest plugin (entry point ``ieha``): a fresh virtual IEHA per test, on a bus of its own.

Installed with the package, it is active in every pytest run; nothing happens unless a test asks for one of
its fixtures (importing this package imports only pytest and the standard library)::

    @pytest.mark.ieha(nodes=[1], mode="lockstep", seed=3)
    def test_enable(ieha_client):
        ieha_client.wait_booted()
        ieha_client.spool(1, 0.0)            # E2E-correct Command (counter + CRC)
        fb = ieha_client.step()[1]           # SYNC, one device tick, its Feedback (SI)
        assert fb["State"] == ENABLED

One job per module: :mod:`.options` (marker > command line > ini > defaults), :mod:`.isolation` (a bus of
its own per test and xdist worker), :mod:`.capture` (the trace-writing thread), :mod:`.plot` (the failure
plot), :mod:`.client` (the robot side), :mod:`.fixtures`; this module holds the pytest hooks. On a failing
test the plugin writes the plot of the trace and names both files in the failure report ("IEHA trace:
.../trace.log (N frames), plot: .../plot.png") and in the junit-xml properties. docs/pytest_plugin.md is
the user's guide.
"""

from __future__ import annotations

import contextlib
from typing import Any

import pytest

from .capture import TraceCapture
from .fixtures import RUN, IEHARun, ieha_bus, ieha_client, ieha_emulator, ieha_options, ieha_robot, ieha_trace

# the fixtures are found on the registered plugin, this module: the private ones too
from .fixtures import _ieha_run, _ieha_spec  # noqa: F401  # isort: skip
from .isolation import bus_spec, isolated_channel, worker_id
from .options import INI, MODES, TRACE_POLICIES, IEHAOptions, OptionError, resolve_options, with_options
from .plot import write_plot

__all__ = ["IEHAClient", "IEHAOptions", "OptionError", "TraceCapture", "bus_spec", "ieha_bus", "ieha_client",
           "ieha_emulator", "ieha_options", "ieha_robot", "ieha_trace", "isolated_channel", "resolve_options",
           "with_options", "worker_id", "write_plot"]


def __getattr__(name: str) -> Any:
    if name == "IEHAClient":  # lazily: the client imports python-can and the codec
        from host_tools.client import IEHAClient

        return IEHAClient
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def pytest_addoption(parser: pytest.Parser) -> None:
    for name, (kind, help_) in INI.items():
        parser.addini(name, help_, type=kind, default=None if kind == "string" else name == "ieha_plot")
    group = parser.getgroup("ieha", "virtual IEHA fixtures (host_tools.pytest_plugin)")
    group.addoption("--ieha-mode", dest="ieha_mode", default=None, choices=MODES,
                    help="emulator mode for every ieha test (overrides the ini; a marker overrides this)")
    group.addoption("--ieha-interface", dest="ieha_interface", default=None,
                    help="bus of the ieha fixtures: virtual or udp_multicast")
    group.addoption("--ieha-nodes", dest="ieha_nodes", default=None, help="node IDs, e.g. 1-4")
    group.addoption("--ieha-seed", dest="ieha_seed", default=None, help="seed for every ieha test")
    group.addoption("--ieha-trace", dest="ieha_trace", default=None, choices=TRACE_POLICIES,
                    help="keep CAN traces: failed (default), always, never")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "ieha(nodes=[1], mode='lockstep', seed=0, bus='virtual', params=None, firmware_params=None, "
        "faults=None, rate=1000, fd=False, trace='failed', plot=True, channel=None, bus_kwargs={}, "
        "emulator={}): options of the ieha_emulator / ieha_bus / ieha_client fixtures "
        "(host_tools.pytest_plugin)",
    )


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    report = yield
    run = item.stash.get(RUN, None)
    if run is None:
        return report
    if not report.failed:
        if report.when == "call" and run.options.trace == "always" and run.capture is not None:
            report.sections.append(("IEHA", f"IEHA trace: {run.capture.path}"))  # shown with -rP
            item.user_properties.append(("ieha_trace", str(run.capture.path)))
        return report
    run.failed = True
    first = run.attached is None
    text = _failure_note(item, run)
    if text is None:
        return report
    if first and run.capture is not None:  # junit-xml takes the properties from the teardown report
        item.user_properties.append(("ieha_trace", str(run.capture.path)))
        if run.plot_path is not None:
            item.user_properties.append(("ieha_plot", str(run.plot_path)))
    longrepr = report.longrepr
    if hasattr(longrepr, "addsection"):
        longrepr.addsection("IEHA", text)
    elif isinstance(longrepr, str):
        report.longrepr = f"{longrepr}\n\n{text}"
    else:
        report.sections.append(("IEHA", text))
    return report


def _failure_note(item: pytest.Item, run: IEHARun) -> str | None:
    """Flush the trace, draw the plot (once per test) and say where both are."""
    cap = run.capture
    if cap is None:
        return None
    if run.attached is not None:
        return run.attached
    notes = []
    try:
        cap.flush()
    except Exception as e:
        notes.append(f"trace flush failed: {e}")
    plot = "not drawn (plot=False)"
    if run.options.plot:
        try:
            title = item.nodeid if cap.count == len(cap.frames) else (
                f"{item.nodeid} (last {len(cap.frames)} of {cap.count} frames)")
            run.plot_path = write_plot(list(cap.frames), cap.path.with_name("plot.png"), title=title,
                                       fd=run.options.fd, rate=run.options.rate)
            plot = str(run.plot_path)
        except Exception as e:
            plot = f"failed ({type(e).__name__}: {e})"
    text = f"IEHA trace: {cap.path} ({cap.count} frames), plot: {plot}"
    if run.emulator is not None:
        with contextlib.suppress(Exception):
            states = []
            for n in run.emulator.nodes:
                st = run.emulator.state(n)
                states.append(f"node {n} {getattr(st['state'], 'name', st['state'])} "
                              f"fault {getattr(st['fault'], 'name', st['fault'])} Y {st['Y'] * 1e3:.3f} mm")
            text += f"\nIEHA at tick {run.emulator.tick}: " + "; ".join(states)
    if notes:
        text += "\n" + "\n".join(notes)
    run.attached = text
    return text
