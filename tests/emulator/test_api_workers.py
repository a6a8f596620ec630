"""``Emulator(buses=[...], workers=N, process=True)``: the layout of ``ieha-emu run --bus … --workers`` from
the Python API — checked up front, one subprocess, merged metrics per bus, one stop, a dead worker named."""

from __future__ import annotations

import os
import signal
import time

import can
import pytest

from dbc.errors import IEHAError, UsageError
from dbc.ids import SYNC_ID, frame_id
from dbc.transport import BusError
from emulator.api import Emulator
from emulator.buses import parse_bus_spec
from emulator.workers import WorkerError

from .conftest import unique_udp
from .test_workers import _worker_pids

pytestmark = pytest.mark.e2e


def _layout(n_buses: int, nodes_per_bus: int = 1) -> tuple[list[str], list[tuple[str, int]]]:
    """``--bus`` texts of n isolated udp_multicast buses (bus b: nodes b·k+1 … b·k+k) and their groups."""
    texts, where = [], []
    for b in range(n_buses):
        group, port = unique_udp()
        nodes = ";".join(str(b * nodes_per_bus + i + 1) for i in range(nodes_per_bus))
        texts.append(f"interface=udp_multicast,channel={group},port={port},nodes={nodes}")
        where.append((group, port))
    return texts, where


def _listen(group: str, port: int) -> can.BusABC:
    return can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)


def _wait_for(bus: can.BusABC, arbitration_id: int, timeout: float = 60.0) -> can.Message | None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.5)
        if m is not None and m.arbitration_id == arbitration_id:
            return m
    return None


def test_two_buses_two_workers_tick_merged_metrics_per_bus_and_stop():
    texts, where = _layout(2, 2)
    listeners = [_listen(*w) for w in where]
    try:
        with Emulator(buses=texts, workers=2, process=True) as emu:
            assert emu.nodes == [1, 2, 3, 4] and emu.pid is not None
            # start() returned once both buses were open: each bus now carries its own nodes' Feedback
            assert _wait_for(listeners[0], frame_id("Feedback", 1)) is not None
            assert _wait_for(listeners[1], frame_id("Feedback", 3)) is not None
            emu.check()  # running, nothing failed
            with pytest.raises(RuntimeError, match="process=True"):
                emu.metrics()
        s = emu.metrics()
    finally:
        for b in listeners:
            b.shutdown()
    assert s["exit_code"] == 0 and s["died_workers"] == []
    assert [w["worker"] for w in s["workers"]] == [0, 1]
    assert [(b["worker"], b["nodes"]) for b in s["buses"]] == [(0, [1, 2]), (1, [3, 4])]
    assert [b["bus"]["channel"] for b in s["buses"]] == [g for g, _ in where]
    assert all(b["ticks"] > 0 for b in s["buses"]) and all(w["ticks"] > 0 for w in s["workers"])
    assert s["overruns"] == sum(w["overruns"] for w in s["workers"])
    assert s["frames_out"] == sum(b["tx"]["frames"] for b in s["buses"]) > 0
    assert len({w["pid"] for w in s["workers"]}) == 2  # two processes, one per bus
    emu.stop()  # idempotent


def test_lockstep_per_bus_one_tick_per_sync_on_each_bus():
    texts, where = _layout(2)
    listeners = [_listen(*w) for w in where]
    n_sync = (12, 7)  # a different count per bus: each worker ticks on its own bus's SYNC only
    try:
        with Emulator(buses=texts, workers=2, process=True, mode="lockstep") as emu:
            for b, (bus, node) in enumerate(zip(listeners, (1, 2), strict=True)):
                for k in range(n_sync[b]):
                    bus.send(
                        can.Message(
                            arbitration_id=SYNC_ID, data=k.to_bytes(2, "little"), is_extended_id=False
                        )
                    )
                    # the next SYNC only once this one's tick answered, so none is lost to a busy receiver
                    assert _wait_for(bus, frame_id("Feedback", node)) is not None, (b, k)
        s = emu.metrics()
    finally:
        for bus in listeners:
            bus.shutdown()
    assert s["exit_code"] == 0
    assert [b["ticks"] for b in s["buses"]] == list(n_sync), s["buses"]


def test_layout_from_dicts_specs_and_nodes_per_bus_is_the_clis_bus_syntax():
    (g0, p0), (g1, p1) = unique_udp(), unique_udp()
    first = {"interface": "udp_multicast", "channel": g0, "port": p0}
    emu = Emulator(
        buses=[first, f"interface=udp_multicast,channel={g1},port={p1}"],
        nodes_per_bus=2,
        workers="auto",
        process=True,
    )
    assert emu.nodes == [1, 2, 3, 4] and [s.nodes for s in emu.specs] == [[1, 2], [3, 4]]
    args = emu._args
    assert args[args.index("-c") + 1] == g0 and args[args.index("--nodes") + 1] == "1,2"
    assert args[args.index("--workers") + 1] == "auto"
    extra = parse_bus_spec(args[args.index("--bus") + 1])  # what ieha-emu run will read back
    assert extra["channel"] == g1 and extra["nodes"] == [3, 4] and extra["kwargs"] == {"port": p1}

    # dbc.transport's BusSpec (no nodes of its own) and emulator.buses' with nodes
    from dbc.transport import resolve as resolve_shared
    from emulator.buses import resolve

    shared = resolve_shared("udp_multicast", g0, kwargs={"port": p0})
    own = resolve("udp_multicast", g1, kwargs={"port": p1}, nodes=[9])
    emu = Emulator(buses=[shared, own], nodes_per_bus=3, process=True)
    assert [s.nodes for s in emu.specs] == [[1, 2, 3], [9]] and "--workers" not in emu._args


def _second(change):
    """Options whose second bus is ``change(text of a good second bus on node 2)``."""
    return lambda t: {"buses": [t[0], change(t[1])]}


UDP_LAN = "interface=udp_multicast,channel=239.1.2.3,nodes=2"


@pytest.mark.parametrize(
    "make, match",
    [
        (_second(lambda b: b.replace("udp_multicast", "nope")), r"buses\[1\] .*'nope'"),
        (_second(lambda b: b.replace("nodes=2", "nodes=1")), r"buses\[1\] .*node 1 is also on buses\[0\]"),
        (_second(lambda b: b.split(",nodes")[0]), r"buses\[1\] .*needs nodes"),
        (_second(lambda b: UDP_LAN), r"buses\[1\] .*--allow-network"),
        (_second(lambda b: b + ",prot=1"), r"buses\[1\] .*prot"),
        (_second(lambda b: b.replace("nodes=2", "nodes=17")), r"buses\[1\] .*1\.\.16"),
        (_second(lambda b: {"interface": "virtual", "channel": "x", "nodes": [0]}), r"buses\[1\] .*1\.\.16"),
        (lambda t: {"buses": t, "workers": 0}, "workers"),
        (lambda t: {"buses": t, "workers": "many"}, "workers"),
        (lambda t: {"buses": t, "process": False}, "process=True"),
        (lambda t: {"buses": t, "mode": "fast"}, "lockstep"),
        (lambda t: {"buses": t, "nodes": [1, 2]}, "each bus names its nodes"),
        (lambda t: {"buses": t, "interface": "virtual"}, "not both"),
        (lambda t: {"buses": t, "faults": [{"type": "drop_feedback"}]}, "--faults as a file path"),
        (lambda t: {"buses": t[0]}, "list"),
    ],
)
def test_a_bad_layout_fails_at_construction_naming_the_bus(make, match):
    texts, _ = _layout(2)
    kw = {"process": True, **make(texts)}
    with pytest.raises(UsageError, match=match) as info:  # nothing started: no process to clean up
        Emulator(**kw)
    assert isinstance(info.value, ValueError) and "\n" not in str(info.value)


def test_a_bus_that_does_not_open_is_a_bus_error_before_any_tick():
    texts, _ = _layout(1)
    emu = Emulator(
        buses=[texts[0], "interface=socketcan,channel=ieha-no-such-can,nodes=2"], workers=2, process=True
    )
    with pytest.raises(BusError, match="ieha-no-such-can") as info:
        emu.start()
    assert isinstance(info.value, IEHAError) and "\n" not in str(info.value)
    assert emu.pid is None  # nothing left running


def test_a_killed_worker_is_an_error_naming_its_bus_and_the_others_stop():
    texts, where = _layout(2)
    emu = Emulator(buses=texts, workers=2, process=True)
    listeners = [_listen(*w) for w in where]
    emu.start()
    try:
        for bus, node in zip(listeners, (1, 2), strict=True):  # both workers tick
            assert _wait_for(bus, frame_id("Feedback", node)) is not None
        pids = _worker_pids(emu.pid, 2)
        os.kill(pids[1], signal.SIGKILL)
        end = time.monotonic() + 60
        with pytest.raises(WorkerError) as info:
            while time.monotonic() < end:  # the parent sees the death, stops worker 0, exits 1
                emu.check()
                time.sleep(0.1)
        assert "worker 1" in str(info.value) and where[1][0] in str(info.value), info.value
        assert where[0][0] not in str(info.value)
    finally:
        with pytest.raises(WorkerError, match="worker 1"):
            emu.stop()  # the run failed by itself: stop says so too, after keeping its metrics
        for bus in listeners:
            bus.shutdown()
    s = emu.metrics()
    assert s["exit_code"] == 1 and s["died_workers"] == [1]
    assert s["workers"][0]["ticks"] > 0 and s["workers"][1]["died"]
