"""A bus that goes away, and the command line's handling of bad input (one line, exit 2, no traceback)."""

from __future__ import annotations

import io
import subprocess
import threading

import can
import pytest

from dbc.transport import BusError
from emulator.buses import resolve
from emulator.engine import Engine
from emulator.runner import BusLost, Link, Runner

from .conftest import PY, ROOT


class FlakyBus(can.BusABC):
    """A bus whose receive fails after ``fail_after`` calls (as a socket whose interface went down)."""

    def __init__(self, fail_after: int) -> None:
        super().__init__(channel="flaky")
        self.calls = 0
        self.fail_after = fail_after
        self.sent = 0

    def _recv_internal(self, timeout):
        self.calls += 1
        if self.calls > self.fail_after:
            raise can.CanOperationError("Network is down")
        return None, False

    def send(self, msg, timeout=None):
        self.sent += 1


def make_runner(opener, timeout_s=5.0, duration_s=0.6, mode="fast"):
    log = io.StringIO()
    engine = Engine([1])
    engine.tick([])  # the model's first tick loads its compiled kernel: not part of what is tested here
    link = Link(spec=resolve(interface="virtual", channel="x"), engine=engine, opener=opener)
    r = Runner([link], mode=mode, duration_s=duration_s, bus_timeout_s=timeout_s, log=log)
    return r, link, log


def test_lost_bus_is_reported_and_reopened_with_backoff():
    attempts = []

    def opener(spec):
        attempts.append(spec)
        if len(attempts) == 1:
            return FlakyBus(fail_after=50)  # works for a while, then the interface goes down
        if len(attempts) < 4:
            raise BusError("cannot open bus virtual channel x: No such device")
        return FlakyBus(fail_after=10**9)

    r, link, log = make_runner(opener, mode="realtime", duration_s=2.0)
    r.open()
    try:
        r.run()
    finally:
        r.close()
    text = log.getvalue()
    assert "failed (receive: Network is down); retrying" in text and "back after" in text
    assert link.counters["bus.lost"] == 1 and link.counters["bus.recovered"] == 1
    assert link.counters["bus.reconnect_failed"] == 2 and len(attempts) == 4
    assert r.metrics.n > 200  # the devices kept ticking while the bus was away (a loaded machine skips some)


def test_bus_that_never_comes_back_ends_the_run():
    calls = []

    def opener(spec):
        calls.append(1)
        if len(calls) == 1:
            return FlakyBus(fail_after=5)
        raise BusError("cannot open bus virtual channel x: No such device")

    r, _, _ = make_runner(opener, timeout_s=0.3, mode="realtime", duration_s=None)
    r.open()
    stopper = threading.Timer(10.0, r.stop.set)  # safety net: the test must not hang if this breaks
    stopper.start()
    try:
        with pytest.raises(BusLost, match=r"did not come back within 0.3 s"):
            r.run()
    finally:
        stopper.cancel()
        r.close()


def run_cli(*args, timeout=60):
    return subprocess.run(
        [PY, "-m", "emulator", *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT
    )


@pytest.mark.parametrize(
    "args, needle",
    [
        (["run", "--nodes", "0"], "node IDs must be 1..16"),
        (["run", "--nodes", "3-1"], "bad node list"),
        (["run", "--rate", "-5"], "must be a positive"),
        (["run", "--mode", "warp"], "invalid choice"),
        (["run", "--faults", "/nonexistent/f.toml"], "no such file"),
        (["run", "--params", "/nonexistent/p.toml"], "not found"),
        (["run", "--fault", "explode:node=1"], "unknown fault type"),
        (["run", "-i", "nonsense"], "unknown python-can interface"),
        (["run", "--bus", "interface=virtual,channel=b"], "needs nodes="),
        (["run", "--bus-kwargs", "port"], "NAME=VALUE"),
        (["run", "--seed", "x"], "not an integer"),
        (["run", "--mode", "lockstep", "--rt"], "--rt only"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_bad_arguments_give_one_line_and_exit_2(args, needle):
    p = run_cli(*args)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0], p.stderr
    assert "Traceback" not in p.stderr


def test_bad_files_give_one_line(tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text("beta = 'soft'\n")
    p = run_cli("run", "--params", str(bad))
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "beta" in p.stderr, p.stderr
    f = tmp_path / "f.toml"
    f.write_text('[[fault]]\ntype = "drop_feedback"\nprobability = "often"\n')
    p = run_cli("run", "--faults", str(f))
    assert p.returncode == 2 and "probability" in p.stderr and "Traceback" not in p.stderr


def test_bus_that_cannot_be_opened_exits_1_with_one_line():
    p = run_cli("run", "-i", "socketcan", "-c", "ieha-nope0", "--duration", "0.1")
    assert p.returncode == 1, p.stderr
    err = [ln for ln in p.stderr.splitlines() if "error" in ln]
    assert len(err) == 1 and "cannot open bus socketcan channel ieha-nope0" in err[0]
    assert "Traceback" not in p.stderr
