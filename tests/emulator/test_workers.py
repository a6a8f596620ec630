"""``ieha-emu run --workers``: buses in several processes on one schedule, one merged summary, one stop."""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path

import pytest

from emulator.workers import groups, resolve_workers

from .conftest import PY, unique_udp

pytestmark = pytest.mark.e2e


def _bus_args(n_buses: int, nodes_per_bus: int = 1) -> list[str]:
    args: list[str] = []
    for b in range(n_buses):
        group, port = unique_udp()
        nodes = ";".join(str(b * nodes_per_bus + i + 1) for i in range(nodes_per_bus))
        if b == 0:
            args += ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}",
                     "--nodes", nodes.replace(";", ",")]  # fmt: skip
        else:
            args += ["--bus", f"interface=udp_multicast,channel={group},port={port},nodes={nodes}"]
    return args


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        text = (task / "children").read_text().split()
        out += [int(x) for x in text]
    return out


def _worker_pids(parent: int, n: int, timeout: float = 120.0) -> list[int]:
    """The spawned workers (not multiprocessing's resource tracker), once they exist."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        pids = []
        for c in _children(parent):
            try:
                cmd = Path(f"/proc/{c}/cmdline").read_bytes().replace(b"\0", b" ")
            except OSError:
                continue
            if b"spawn_main" in cmd and b"resource_tracker" not in cmd:
                pids.append(c)
        if len(pids) == n:
            return sorted(pids)
        time.sleep(0.1)
    raise AssertionError("workers did not start")


def _wait_ticking(proc, timeout: float = 180.0) -> None:
    """Until the workers tick: the parent's "ready; slot 0 at" line, then a little of the run."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc.stderr.readline()
        if not line or "workers ready; slot 0 at" in line:
            break
    time.sleep(1.0)


def test_resolve_and_groups():
    assert resolve_workers(None, 4) == 1 and resolve_workers(8, 3) == 3
    assert 1 <= resolve_workers("auto", 8) <= 8
    assert groups(5, 2) == [[0, 1, 2], [3, 4]] and groups(3, 3) == [[0], [1], [2]]
    with pytest.raises(ValueError):
        resolve_workers(0, 2)


def test_fast_mode_two_workers_merged_metrics(procs, tmp_path):
    m = tmp_path / "m.json"
    p = procs([PY, "-m", "emulator", "run", *_bus_args(3, 2), "--mode", "fast", "--duration", "0.4",
               "--workers", "2", "--metrics", str(m), "-q"])  # fmt: skip
    _, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    s = json.loads(m.read_text())
    assert [w["worker"] for w in s["workers"]] == [0, 1]
    assert [b["worker"] for b in s["buses"]] == [0, 0, 1]
    assert s["nodes"] == [1, 2, 3, 4, 5, 6]
    assert all(b["ticks"] == 400 for b in s["buses"]) and s["ticks"] == 400
    assert s["frames_out"] == sum(b["tx"]["frames"] for b in s["buses"]) > 0
    assert len({w["pid"] for w in s["workers"]}) == 2 and s["pid"] not in {w["pid"] for w in s["workers"]}
    assert "worker 1 (pid" in err


def test_realtime_workers_share_slot_zero_and_stop_together_on_sigterm(procs, tmp_path):
    m = tmp_path / "m.json"
    csv = tmp_path / "t.csv"
    p = procs([PY, "-m", "emulator", "run", *_bus_args(2), "--workers", "2", "--metrics", str(m),
               "--csv", str(csv)])  # fmt: skip
    _wait_ticking(p)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 0, err
    s = json.loads(m.read_text())
    assert len(s["workers"]) == 2 and all(w["ticks"] > 0 for w in s["workers"]), s["workers"]
    # one agreed CLOCK_MONOTONIC slot 0 for every worker: their deadlines are the same grid
    assert s["start_monotonic_ns"] > 0
    firsts = {b["worker"]: b for b in s["buses"]}
    assert len(firsts) == 2
    assert s["overruns"] == sum(w["overruns"] for w in s["workers"])
    for i in (0, 1):
        assert (tmp_path / f"t.worker{i}.csv").stat().st_size > 0
    assert s["died_workers"] == []


def test_workers_first_deadline_is_the_agreed_start(procs, tmp_path):
    m = tmp_path / "m.json"
    p = procs([PY, "-m", "emulator", "run", *_bus_args(2), "--workers", "2", "--duration", "0.3",
               "--metrics", str(m), "--json", "-q"])  # fmt: skip
    out, err = p.communicate(timeout=300)
    assert p.returncode == 0, err
    s = json.loads(out)
    assert s == json.loads(m.read_text())
    # every worker's Schedule started at the same instant (its slot k is due at start + k periods)
    assert {w.get("first_deadline_ns") for w in s["workers"]} == {s["start_monotonic_ns"]}


def test_killed_worker_is_reported_by_bus_the_others_stop_exit_1(procs, tmp_path):
    m = tmp_path / "m.json"
    args = _bus_args(2)
    p = procs([PY, "-m", "emulator", "run", *args, "--workers", "2", "--metrics", str(m)])
    pids = _worker_pids(p.pid, 2)
    _wait_ticking(p)
    import os

    os.kill(pids[1], signal.SIGKILL)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 1, err
    died = [ln for ln in err.splitlines() if "died" in ln and "error" in ln]
    assert len(died) == 1 and "worker 1" in died[0] and args[-1].split(",")[1].split("=")[1] in died[0]
    s = json.loads(m.read_text())
    assert s["died_workers"] == [1] and s["workers"][0]["ticks"] > 0 and s["workers"][1]["died"]
    assert "Traceback" not in err


def test_a_bus_that_does_not_open_is_one_line_exit_2_before_any_tick(procs, tmp_path):
    m = tmp_path / "m.json"
    args = [*_bus_args(1), "--bus", "interface=socketcan,channel=ieha-no-such-can,nodes=2"]
    p = procs([PY, "-m", "emulator", "run", *args, "--workers", "2", "--metrics", str(m), "-q"])
    _, err = p.communicate(timeout=300)
    assert p.returncode == 2, err
    errors = [ln for ln in err.splitlines() if "error" in ln]
    assert len(errors) == 1 and "ieha-no-such-can" in errors[0], err
    assert "Traceback" not in err and not m.exists()
