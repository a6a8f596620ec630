"""The ``ieha_robot`` fixture: the workers layout of ``ieha-emu run --bus … --workers`` inside a test."""

from __future__ import annotations

import pytest

from tests.plugin.test_pytest_plugin import INNER_ARGS, child_pids

pytest_plugins = ["pytester"]

ROBOT_TEST = '''
import pytest
from dbc.transport import open_bus
from host_tools.client import IEHAClient


@pytest.mark.ieha(mode="lockstep", bus="udp_multicast", nodes=[1, 2], buses=2, workers=2)
def test_two_buses_two_workers(ieha_robot):
    emu, specs = ieha_robot
    assert [s.nodes for s in specs] == [[1, 2], [3, 4]]
    assert len({(s.channel, s.kwargs["port"]) for s in specs}) == 2  # each bus isolated
    ticks = (9, 5)  # a different count per bus: each worker ticks on its own bus's SYNC only
    for spec, n in zip(specs, ticks):
        bus = open_bus(spec)
        try:
            client = IEHAClient(bus, spec.nodes, mode="lockstep")
            for k in range(n):
                fb = client.step()
                assert sorted(fb) == spec.nodes, (spec.nodes, k, fb)
        finally:
            bus.shutdown()
    emu.stop()
    m = emu.metrics()
    assert [b["ticks"] for b in m["buses"]] == list(ticks), m["buses"]
    assert m["exit_code"] == 0


@pytest.mark.ieha(mode="fast", bus="udp_multicast", buses=2)
def test_fast_is_refused(ieha_robot):
    pass


@pytest.mark.ieha(bus="udp_multicast", buses=0)
def test_bad_bus_count(ieha_robot):
    pass
'''


def test_robot_fixture_runs_the_workers_layout(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_robot=ROBOT_TEST)
    before = child_pids()
    res = pytester.runpytest_inprocess(*INNER_ARGS, "-q")
    res.assert_outcomes(passed=1, errors=2)  # both refusals fail the setup, with one line
    out = res.stdout.str()
    assert "ieha_robot: mode must be realtime or lockstep, got 'fast'" in out
    assert "buses must be an integer 1..16, got 0" in out
    assert child_pids() <= before, "emulator processes left behind"
