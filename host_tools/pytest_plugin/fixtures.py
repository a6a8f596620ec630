"""The fixtures: a fresh virtual IEHA per test on a bus of its own, its trace, and the robot side.

``ieha_options`` -> ``_ieha_run`` (what the report hook reads) -> ``_ieha_spec`` (the isolated bus) ->
``ieha_trace`` -> ``ieha_emulator`` -> ``ieha_bus`` -> ``ieha_client``; teardown runs the other way, also
when the test failed. The emulator is started here, in a test: the one reason host_tools imports emulator.
"""

from __future__ import annotations

import contextlib
import re
import threading
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from .capture import TraceCapture
from .isolation import bus_spec
from .options import IEHAOptions, OptionError, resolve_options

if TYPE_CHECKING:
    import can

    from emulator.api import Emulator
    from emulator.buses import BusSpec
    from host_tools.client import IEHAClient

__all__ = ["RUN", "IEHARun", "ieha_bus", "ieha_client", "ieha_emulator", "ieha_options", "ieha_trace"]


@dataclass
class IEHARun:
    """What the fixtures of one test leave for the report hook."""

    options: IEHAOptions
    capture: TraceCapture | None = None
    emulator: Any = None
    failed: bool = False
    attached: str | None = None
    plot_path: Path | None = None


RUN = pytest.StashKey[IEHARun]()


def _safe_name(nodeid: str) -> str:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", nodeid.split("::", 1)[-1])[:60]
    return name or "test"


# ---------------------------------------------------------------------------------------------- fixtures


@pytest.fixture
def ieha_options(request: pytest.FixtureRequest) -> IEHAOptions:
    """The resolved options of this test (marker > command line > ini > defaults)."""
    try:
        return resolve_options(request.node)
    except OptionError as e:
        pytest.fail(str(e), pytrace=False)


@pytest.fixture
def _ieha_run(request: pytest.FixtureRequest, ieha_options: IEHAOptions):
    run = IEHARun(ieha_options)
    request.node.stash[RUN] = run
    yield run


@pytest.fixture
def _ieha_spec(ieha_options: IEHAOptions) -> BusSpec:
    try:
        return bus_spec(ieha_options)
    except OptionError as e:
        pytest.fail(str(e), pytrace=False)


@pytest.fixture
def ieha_trace(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
               _ieha_run: IEHARun, _ieha_spec: BusSpec):
    """The :class:`TraceCapture` of this test's bus (None with ``trace="never"``). Its file is
    ``<basetemp>/ieha-<test>N/trace.log``; it is deleted after a passing test unless ``trace="always"``."""
    opts = _ieha_run.options
    if opts.trace == "never":
        yield None
        return
    directory = tmp_path_factory.mktemp(f"ieha-{_safe_name(request.node.nodeid)}", numbered=True)
    cap = TraceCapture(_ieha_spec, directory / "trace.log")
    _ieha_run.capture = cap
    cap.start()
    try:
        yield cap
    finally:
        cap.stop()
        if not _ieha_run.failed and opts.trace == "failed":
            with contextlib.suppress(OSError):
                cap.path.unlink()
                directory.rmdir()


@pytest.fixture
def ieha_emulator(_ieha_run: IEHARun, _ieha_spec: BusSpec, ieha_trace: TraceCapture | None):
    """A started :class:`emulator.api.Emulator` on this test's isolated bus; stopped at teardown."""
    from emulator.api import Emulator

    o = _ieha_run.options
    before = set(threading.enumerate())
    faults = o.faults
    if isinstance(faults, Path):
        faults = str(faults)
    emu = Emulator(bus=_ieha_spec, nodes=list(o.nodes), mode=o.mode, params=o.params,
                   firmware_params=o.firmware_params, seed=o.seed, faults=faults, rate=o.rate, fd=o.fd,
                   **dict(o.emulator))
    try:
        emu.start()
        _ieha_run.emulator = emu
        yield emu
    finally:
        emu.stop()
        _ieha_run.emulator = None
        left = [t for t in threading.enumerate() if t not in before and t.name.startswith("ieha-emu")
                and t.is_alive()]
        if left:
            raise RuntimeError(f"IEHA emulator thread(s) still running after stop: {[t.name for t in left]}")


@pytest.fixture
def ieha_robot(_ieha_run: IEHARun):
    """A robot layout: ``buses`` buses, each on its own isolated ``udp_multicast`` group and port, each
    hosting ``len(nodes)`` joints (bus i: nodes i·k+1 … i·k+k), served by ``workers`` processes — the
    ``ieha-emu run --bus … --workers`` layout, started through :class:`emulator.api.Emulator` with
    ``buses=``. Yields ``(emulator, [BusSpec per bus])``; ``emulator.metrics()`` after the test's
    ``stop()`` (or at teardown) is the merged summary. Realtime or lockstep only (one process per group of
    buses cannot share a ``virtual`` bus with the test); no trace capture (one trace per bus is the
    test's to record)."""
    from emulator.api import Emulator

    o = _ieha_run.options
    if o.mode not in ("realtime", "lockstep"):
        pytest.fail(f"ieha_robot: mode must be realtime or lockstep, got {o.mode!r}", pytrace=False)
    if o.bus != "udp_multicast" or o.channel is not None:
        pytest.fail("ieha_robot: bus must be udp_multicast with isolated channels (no channel=)",
                    pytrace=False)
    k = len(o.nodes)
    specs = []
    for i in range(o.buses):
        nodes = [i * k + j + 1 for j in range(k)]
        try:
            specs.append(bus_spec(replace(o, nodes=tuple(nodes))))
        except OptionError as e:
            pytest.fail(str(e), pytrace=False)
    texts = [f"interface=udp_multicast,channel={s.channel},port={s.kwargs['port']},"
             f"nodes={';'.join(str(n) for n in s.nodes)}" for s in specs]
    given = (("params", o.params), ("firmware_params", o.firmware_params), ("faults", o.faults))
    paths = {key: (str(v) if isinstance(v, Path) else v) for key, v in given}
    emu = Emulator(buses=texts, workers=o.workers, process=True, mode=o.mode, seed=o.seed, rate=o.rate,
                   fd=o.fd, **paths, **dict(o.emulator))
    try:
        emu.start()
        _ieha_run.emulator = emu
        yield emu, specs
    finally:
        emu.stop()
        _ieha_run.emulator = None


@pytest.fixture
def ieha_bus(ieha_emulator: Emulator, _ieha_spec: BusSpec):
    """A python-can bus on the emulator's channel, for the test's own controller; shut down at teardown."""
    from dbc.transport import open_bus

    bus = open_bus(_ieha_spec)
    try:
        yield bus
    finally:
        bus.shutdown()


@pytest.fixture
def ieha_client(ieha_bus: can.BusABC, ieha_emulator: Emulator, ieha_options: IEHAOptions) -> IEHAClient:
    """An :class:`IEHAClient` on ``ieha_bus`` for every node of the test."""
    from host_tools.client import IEHAClient  # the one robot-side client (also ieha-ctl track's)

    return IEHAClient(ieha_bus, ieha_options.nodes, emulator=ieha_emulator, fd=ieha_options.fd)

