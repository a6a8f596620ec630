"""The ieha pytest plugin, tested the way users meet it: inner pytest sessions (pytester) using its fixtures.

In-process runs share this interpreter, so threads, sockets and child processes left behind by the inner
session are visible here; the xdist isolation test runs a real ``-n 2`` session in a subprocess.
"""

from __future__ import annotations

import contextlib
import gc
import importlib
import os
import re
import subprocess
import sys
import threading
from pathlib import Path

import can
import pytest

# In-process inner sessions drop the modules they imported when they end (pytester's sys.modules
# snapshot), and numpy cannot be imported twice in one process: import what the fixtures use up front.
for _name in ("dbc.codec", "emulator.api", "emulator.engine", "firmware_model.device", "firmware_model.types",
              "matplotlib.backends.backend_agg", "matplotlib.figure"):
    importlib.import_module(_name)

pytest_plugins = ["pytester"]

# hypothesis' plugin costs seconds per inner session and none of them uses it
INNER_ARGS = ("-p", "no:cacheprovider", "-p", "no:hypothesispytest")
TRACE_RE = re.compile(r"IEHA trace: (\S+) \((\d+) frames\), plot: (\S+)")


def ieha_threads() -> set[threading.Thread]:
    return {t for t in threading.enumerate() if t.name.startswith("ieha") and t.is_alive()}


def sockets() -> set[str]:
    """This process's open sockets by inode ("socket:[123]")."""
    out = set()
    for fd in os.listdir("/proc/self/fd"):
        with contextlib.suppress(OSError):
            link = os.readlink(f"/proc/self/fd/{fd}")
            if link.startswith("socket:"):
                out.add(link)
    return out


def child_pids() -> set[int]:
    me = os.getpid()
    out = set()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            stat = Path(f"/proc/{d}/stat").read_text()
        except OSError:
            continue
        if int(stat.rsplit(")", 1)[1].split()[1]) == me:
            out.add(int(d))
    return out


def run_inner(pytester: pytest.Pytester, *args: str) -> pytest.RunResult:
    return pytester.runpytest_inprocess(*INNER_ARGS, *args)


# ------------------------------------------------------------------------------------------- options


def test_marker_options_reach_the_emulator(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("""
        import pytest

        @pytest.mark.ieha(nodes=[2, 3], mode="fast", seed=7, rate=500, bus="udp_multicast")
        def test_marker(ieha_emulator, ieha_options, ieha_client):
            assert ieha_emulator.nodes == [2, 3]
            assert ieha_emulator.mode == "fast" and ieha_emulator.seed == 7 and ieha_emulator.rate == 500
            assert ieha_emulator.spec.interface == "udp_multicast"
            assert ieha_emulator.spec.channel.startswith("ff01::")
            assert 20000 <= ieha_emulator.spec.kwargs["port"] < 32768
            assert ieha_options.nodes == (2, 3)
            ieha_client.step()  # the bus works: Feedback from both nodes
            assert set(ieha_client.feedback) == {2, 3}

        def test_defaults(ieha_emulator):
            assert ieha_emulator.nodes == [1] and ieha_emulator.mode == "lockstep" and ieha_emulator.seed == 0
            assert ieha_emulator.spec.interface == "virtual"
    """)
    run_inner(pytester).assert_outcomes(passed=2)


def test_ini_then_command_line_then_marker(pytester: pytest.Pytester) -> None:
    pytester.makeini("""
        [pytest]
        ieha_mode = fast
        ieha_nodes = 1-3
        ieha_seed = 5
        ieha_rate = 250
    """)
    pytester.makepyfile("""
        import pytest

        def test_ini(ieha_emulator):
            assert ieha_emulator.mode == "fast" and ieha_emulator.nodes == [1, 2, 3]
            assert ieha_emulator.rate == 250
            assert ieha_emulator.seed == 9  # --ieha-seed beats the ini

        @pytest.mark.ieha(seed=11, nodes=4)
        class TestClass:
            @pytest.mark.ieha(mode="lockstep")
            def test_closest_marker_wins(self, ieha_emulator):
                assert ieha_emulator.seed == 11 and ieha_emulator.nodes == [4]
                assert ieha_emulator.mode == "lockstep"
    """)
    run_inner(pytester, "--ieha-seed", "9").assert_outcomes(passed=2)


def test_paths_and_fault_scenario_from_marker(pytester: pytest.Pytester) -> None:
    pytester.makefile(".toml", faults="""
        [[fault]]
        type = "drop_feedback"
        node = 1
    """)
    pytester.makepyfile("""
        import pytest

        @pytest.mark.ieha(mode="fast", faults="faults.toml")
        def test_scenario(ieha_emulator, ieha_client):
            ieha_client.step(5, feedback=False)
            assert ieha_client.feedback == {}
            assert ieha_emulator.counters["faults.drop_feedback.dropped"] == 5
    """)
    run_inner(pytester).assert_outcomes(passed=1)


def test_bad_options_fail_only_their_test_with_one_clear_line(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("""
        import pytest

        @pytest.mark.ieha(mode="warp")
        def test_bad_mode(ieha_emulator):
            pass

        @pytest.mark.ieha(node=1)
        def test_unknown_key(ieha_emulator):
            pass

        @pytest.mark.ieha(faults="missing.toml")
        def test_missing_file(ieha_emulator):
            pass

        def test_plain():
            assert True
    """)
    res = run_inner(pytester)
    res.assert_outcomes(passed=1, errors=3)
    res.stdout.fnmatch_lines([
        "*@pytest.mark.ieha(mode=...): mode must be one of realtime, lockstep, fast, got 'warp'*",
        "*@pytest.mark.ieha: unknown option 'node' (known: nodes, mode,*",
        "*@pytest.mark.ieha(faults=...): faults: no such file*missing.toml*",
    ])


def test_marker_is_registered(pytester: pytest.Pytester) -> None:
    res = run_inner(pytester, "--markers")
    res.stdout.fnmatch_lines(["@pytest.mark.ieha(nodes=*"])
    pytester.makepyfile("""
        import pytest

        @pytest.mark.ieha(mode="fast")
        def test_strict(ieha_emulator):
            pass
    """)
    run_inner(pytester, "--strict-markers").assert_outcomes(passed=1)


# ------------------------------------------------------------------------------------------- failure report


def test_failure_report_names_an_existing_trace_and_plot(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("""
        import pytest

        @pytest.mark.ieha(mode="lockstep")
        def test_fails(ieha_client):
            ieha_client.enable()
            ieha_client.spool(1, 1e-4)
            ieha_client.step(20)
            assert ieha_client.feedback[1]["Position"] < 0.0, "deliberate failure"

        @pytest.mark.ieha(mode="fast")
        def test_passes(ieha_client):
            ieha_client.step(3)
    """)
    xml = pytester.path / "junit.xml"
    res = run_inner(pytester, f"--junitxml={xml}")
    res.assert_outcomes(passed=1, failed=1)
    out = res.stdout.str()
    found = TRACE_RE.findall(out)
    assert len(found) == 1, out
    trace, n, plot = Path(found[0][0]), int(found[0][1]), Path(found[0][2])
    assert trace.name == "trace.log" and plot.name == "plot.png"
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    frames = list(can.LogReader(str(trace)))
    assert len(frames) >= n > 0
    ids = {m.arbitration_id for m in frames}
    assert {0x080, 0x181, 0x201} <= ids  # SYNC, Feedback and Command of node 1: both sides recorded
    assert "IEHA at tick" in out and "node 1 ENABLED" in out
    assert f'name="ieha_trace" value="{trace}"' in xml.read_text()
    # the passing test kept nothing (trace="failed")
    dirs = [p for p in trace.parent.parent.iterdir() if p.name.startswith("ieha-test_passes")]
    assert all(not (d / "trace.log").exists() for d in dirs)


def test_trace_always_and_never(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("""
        import pytest

        @pytest.mark.ieha(mode="fast", trace="always")
        def test_always(ieha_client, ieha_trace):
            ieha_client.step(10)
            path = ieha_trace.flush()
            assert path.stat().st_size > 0
            print("TRACE", path)

        @pytest.mark.ieha(mode="fast", trace="never")
        def test_never(ieha_client, ieha_trace):
            assert ieha_trace is None
            ieha_client.step(2)
            assert False
    """)
    res = run_inner(pytester, "-s", "-rP")
    res.assert_outcomes(passed=1, failed=1)
    path = Path(re.search(r"TRACE (\S+)", res.stdout.str())[1])
    assert path.exists() and len(list(can.LogReader(str(path)))) >= 20  # 10 x (SYNC + Feedback) at least
    assert res.stdout.str().count("IEHA trace:") == 1  # the passing test's, in its -rP section
    assert f"IEHA trace: {path}" in res.stdout.str()


# ------------------------------------------------------------------------------------------- cleanup


def test_nothing_left_behind_after_failing_tests(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("""
        import pytest

        CASES = [pytest.param(m, b, marks=pytest.mark.ieha(mode=m, bus=b, plot=False), id=f"{m}-{b}")
                 for m in ("lockstep", "fast", "realtime") for b in ("virtual", "udp_multicast")]

        @pytest.mark.parametrize("mode, bus", CASES)
        def test_fails(ieha_client, mode, bus):
            ieha_client.step(3)
            raise AssertionError("deliberate failure with the emulator running")

        @pytest.mark.ieha(mode="realtime", bus="udp_multicast", emulator={"process": True})
        def test_subprocess_emulator_fails(ieha_emulator, ieha_bus):
            assert ieha_bus.recv(20.0) is not None  # the emulator process is up and talking
            raise RuntimeError("deliberate")
    """)
    gc.collect()  # compare sets, so that another test's leftovers closing meanwhile cannot interfere
    threads, socks, children = ieha_threads(), sockets(), child_pids()
    res = run_inner(pytester)
    res.assert_outcomes(failed=7)
    assert len(TRACE_RE.findall(res.stdout.str())) == 7
    assert res.stdout.str().count("deliberate failure with the emulator running") >= 6
    assert ieha_threads() - threads == set()
    assert sockets() - socks == set()  # no gc.collect() here: a socket closed only by GC is a leak
    assert child_pids() - children == set()


# ------------------------------------------------------------------------------------------- isolation


def test_isolated_channels_are_unique_and_silent_to_each_other() -> None:
    from emulator.api import Emulator
    from host_tools.pytest_plugin import IEHAClient, IEHAOptions, bus_spec, isolated_channel

    assert isolated_channel("virtual")[0] != isolated_channel("virtual")[0]
    a, b = isolated_channel("udp_multicast"), isolated_channel("udp_multicast")
    assert a[0] != b[0] and a[1]["port"] != b[1]["port"]
    specs = [bus_spec(IEHAOptions(bus="udp_multicast")) for _ in range(2)]
    with Emulator(bus=specs[0], mode="lockstep") as e1, Emulator(bus=specs[1], mode="lockstep") as e2:
        from dbc.transport import open_bus

        b1, b2 = open_bus(specs[0]), open_bus(specs[1])
        try:
            c1 = IEHAClient(b1, emulator=e1)
            c1.step(30)  # node 1 on bus 1 only: the same IDs as on bus 2
            assert e1.tick == 30 and e2.tick == 0
            assert b2.recv(0.2) is None
        finally:
            b1.shutdown()
            b2.shutdown()


XDIST_TEST = """
import json, os, time
from pathlib import Path

import pytest

BARRIER = Path({barrier!r})


def _meet(name):
    (BARRIER / name).write_text(os.environ.get("PYTEST_XDIST_WORKER", "?"))
    end = time.monotonic() + 60
    while len(list(BARRIER.iterdir())) < 2:
        assert time.monotonic() < end, "the other test never started: not run in parallel"
        time.sleep(0.01)


@pytest.mark.parametrize("name", ["a", "b"])
@pytest.mark.ieha(mode="lockstep", bus="udp_multicast")
def test_parallel(name, ieha_client, ieha_emulator, ieha_trace):
    _meet(name)
    ieha_client.enable()
    for _ in range(300):  # both tests drive node 1 with the same IDs at the same time
        ieha_client.spool(1, 5e-5)
        ieha_client.step()
    ieha_trace.flush()
    c = ieha_emulator.counters
    assert c["rx.sync"] == ieha_client.sync_counter, c
    assert c["rx.command"] == ieha_client.sent, c
    assert not ieha_client.rejections  # another device's Feedback would break the E2E counter sequence
    assert len(ieha_client.history[1]) == ieha_client.ticks
    syncs = sum(1 for m in ieha_trace.frames if m.arbitration_id == 0x080)
    assert syncs == ieha_client.sync_counter
    spec = ieha_emulator.spec
    (BARRIER.parent / f"bus-{{name}}.json").write_text(json.dumps([spec.channel, spec.kwargs["port"],
                                                                  os.environ.get("PYTEST_XDIST_WORKER")]))
"""


def test_xdist_workers_never_see_each_others_frames(pytester: pytest.Pytester) -> None:
    barrier = pytester.path / "barrier"
    barrier.mkdir()
    pytester.makepyfile(test_par=XDIST_TEST.format(barrier=str(barrier)))
    res = pytester.runpytest_subprocess(*INNER_ARGS, "-n", "2", timeout=300)
    res.assert_outcomes(passed=2)
    import json

    a = json.loads((pytester.path / "bus-a.json").read_text())
    b = json.loads((pytester.path / "bus-b.json").read_text())
    assert a[2] != b[2]  # two workers
    assert a[0] != b[0] and a[1] != b[1]  # group and port of their own


# ------------------------------------------------------------------------------------------- cheap import


def test_plugin_import_is_cheap_and_side_effect_free() -> None:
    code = ("import sys, threading; import host_tools.pytest_plugin; "
            "heavy = [m for m in ('can', 'numpy', 'numba', 'matplotlib', 'cantools', 'emulator.api') "
            "if m in sys.modules]; print(heavy, threading.active_count())")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[] 1"


def test_tests_without_the_fixtures_are_untouched(pytester: pytest.Pytester) -> None:
    pytester.makepyfile("""
        import threading

        def test_plain():
            assert not [t for t in threading.enumerate() if t.name.startswith("ieha")]

        def test_fails():
            assert 1 == 2
    """)
    res = run_inner(pytester)
    res.assert_outcomes(passed=1, failed=1)
    assert "IEHA" not in res.stdout.str()


# ------------------------------------------------------------------------------------------- the trace itself

TRACE_CASES = [pytest.param(mode, bus, marks=pytest.mark.ieha(mode=mode, bus=bus, seed=6), id=f"{mode}-{bus}")
               for mode in ("lockstep", "fast") for bus in ("virtual", "udp_multicast")]


@pytest.mark.parametrize("mode, bus", TRACE_CASES)
def test_trace_holds_every_frame_of_both_sides_and_verifies(ieha_client, ieha_emulator, ieha_trace,
                                                            mode, bus):
    from host_tools.traces import load
    from host_tools.verify import verify

    client = ieha_client
    client.enable()
    for k in range(150):
        client.spool(1, 2e-5 * (k % 7 - 3))
        client.step()
    frames = list(can.LogReader(str(ieha_trace.flush())))
    ids = [m.arbitration_id for m in frames]
    assert ids.count(0x080) == client.sync_counter == ieha_emulator.tick
    assert ids.count(0x201) == client.sent
    device = [i for i in ids if i not in (0x080, 0x201)]
    assert len(device) == ieha_emulator.counters["tx.frames"]
    assert len(frames) == ieha_trace.count
    result = verify(load(ieha_trace.path), seed=6)
    assert result["bit_exact"], result["first_divergence"]


# ------------------------------------------------------------------------------------------- old module name


def test_old_module_warns_and_re_exports_the_plugins_names() -> None:
    code = ("import warnings\n"
            "with warnings.catch_warnings(record=True) as w:\n"
            "    warnings.simplefilter('always')\n"
            "    import emulator.pytest_plugin as old\n"
            "import host_tools.pytest_plugin as new\n"
            "print([(x.category.__name__, str(x.message)) for x in w])\n"
            "names = ('IEHAClient', 'IEHAOptions', 'TraceCapture', 'OptionError', 'bus_spec', 'write_plot')\n"
            "print(all(getattr(old, n) is getattr(new, n) for n in names))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    warned, same = out.strip().splitlines()
    assert "DeprecationWarning" in warned and "use host_tools.pytest_plugin" in warned
    assert same == "True"


OLD_NAME_TEST = """
def test_old_name(ieha_client, ieha_emulator):
    ieha_client.step(3)
    assert ieha_emulator.tick == 3 and set(ieha_client.feedback) == {1}
"""


@pytest.mark.parametrize("how", ["conftest", "-p", "conftest, -p no:ieha"])
def test_old_module_name_still_loads_the_plugin_once(pytester: pytest.Pytester, how: str) -> None:
    """``pytest_plugins = ["emulator.pytest_plugin"]`` or ``-p emulator.pytest_plugin`` beside the entry point
    (or instead of it): the fixtures and options exist once, no 'already registered' error."""
    args = ["-W", "ignore::DeprecationWarning"]
    if "conftest" in how:
        pytester.makeconftest('pytest_plugins = ["emulator.pytest_plugin"]')
    else:
        args += ["-p", "emulator.pytest_plugin"]
    if "no:ieha" in how:
        args += ["-p", "no:ieha"]
    pytester.makepyfile(test_old=OLD_NAME_TEST)
    res = run_inner(pytester, *args, "--ieha-seed", "4")
    res.assert_outcomes(passed=1)
