"""End-to-end fixtures: ``ieha-emu`` and ``ieha-ctl`` as separate processes on udp_multicast.

Every test gets its own bus — an interface-local IPv6 group (``ff01::…``, never leaves the host) and a
free UDP port — so parallel runs (pytest -n) never see each other's frames. Every process a test starts
is terminated (then killed) in teardown, by its own Popen handle.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

_groups = itertools.count(1)
ROOT = Path(__file__).resolve().parents[2]
# A hang guard for a process's readiness line, not a performance limit: a cold numba cache compiles the
# model kernels before the emulator's banner (~0.5-1 min, longer on a loaded machine).
READY_TIMEOUT = 600.0


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return s.getsockname()[1]


def new_bus() -> list[str]:
    """Bus options for both sides: -i udp_multicast -c ff01::<pid>:<n> --bus-kwargs port=<free>."""
    group = f"ff01::{os.getpid() & 0xFFFF:x}:{next(_groups):x}"
    return ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={_free_udp_port()}"]


@pytest.fixture
def bus():
    return new_bus()


@pytest.fixture
def bus_factory():
    return new_bus


class Procs:
    def __init__(self, tmp: Path):
        self.tmp = tmp
        self.started: list[tuple[subprocess.Popen, Path]] = []

    def start(self, name: str, argv: list[str], ready: str | None = None, timeout: float = READY_TIMEOUT):
        """Start a process; with ``ready``, wait until that text appears on its stderr."""
        err = self.tmp / f"{name}.err"
        out = self.tmp / f"{name}.out"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        p = subprocess.Popen(argv, stdout=out.open("w"), stderr=err.open("w"), cwd=ROOT, env=env)
        self.started.append((p, err))
        if ready is not None:
            t_end = time.monotonic() + timeout
            while ready not in err.read_text():
                if p.poll() is not None:
                    raise AssertionError(f"{name} exited {p.returncode}: {err.read_text()[-2000:]}")
                if time.monotonic() > t_end:
                    raise AssertionError(f"{name} not ready after {timeout} s: {err.read_text()[-2000:]}")
                time.sleep(0.05)
        return p

    def emulator(self, bus: list[str], *args: str, name: str = "emu"):
        return self.start(
            name, [sys.executable, "-m", "emulator", "run", *bus, *args], ready="ieha-emu: nodes"
        )

    def recorder(self, bus: list[str], path: Path, *args: str, name: str = "rec"):
        return self.start(
            name,
            [sys.executable, "-m", "host_tools.cli", "record", *bus, "-o", str(path), *args],
            ready="recording to",
        )

    def stop(self, p: subprocess.Popen, sig=signal.SIGTERM, timeout: float = 20.0) -> int:
        if p.poll() is None:
            p.send_signal(sig)
        return p.wait(timeout)

    def close(self) -> None:
        for p, _ in self.started:
            if p.poll() is None:
                p.terminate()
        for p, _ in self.started:
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)


@pytest.fixture
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.close()


def ctl(*args: str, timeout: float = 180.0, check: int | None = 0) -> subprocess.CompletedProcess:
    """Run ``ieha-ctl`` to completion in its own process."""
    r = subprocess.run(
        [sys.executable, "-m", "host_tools.cli", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=ROOT,
    )
    if check is not None and r.returncode != check:
        raise AssertionError(
            f"ieha-ctl {' '.join(args)} -> {r.returncode} (expected {check})\n"
            f"stdout: {r.stdout[-3000:]}\nstderr: {r.stderr[-3000:]}"
        )
    return r


def ctl_json(*args: str, **kw) -> dict:
    r = ctl(*args, "--json", **kw)
    return json.loads(r.stdout)


@pytest.fixture
def run_ctl():
    return ctl


@pytest.fixture
def run_ctl_json():
    return ctl_json
