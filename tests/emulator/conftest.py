"""Shared helpers of the emulator tests: isolated udp_multicast buses, subprocesses that always die."""

from __future__ import annotations

import contextlib
import itertools
import os
import random
import signal
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
_counter = itertools.count(1)


def unique_udp() -> tuple[str, int]:
    """An interface-local IPv6 multicast group (ff01::/16 never leaves the host) and port of our own, so
    tests in parallel (pytest -n 2) never see each other's frames."""
    n = next(_counter)
    pid = os.getpid() & 0xFFFF
    rnd = random.SystemRandom().randrange(1, 0xFFFF)
    port = 20000 + random.SystemRandom().randrange(0, 30000)
    return f"ff01::1e:{pid:x}:{rnd:x}:{n:x}", port


def udp_args(group: str, port: int) -> list[str]:
    """``ieha-emu``'s bus options for a udp_multicast group and port."""
    return ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]


def emu_run(*args: str) -> list[str]:
    """The command line of ``ieha-emu run`` with ``args`` (this interpreter, ``-m emulator``)."""
    return [PY, "-m", "emulator", "run", *args]


@pytest.fixture
def udp_bus_args():
    group, port = unique_udp()
    return udp_args(group, port), group, port


@pytest.fixture
def procs():
    """Start subprocesses through this list; every one is killed at teardown, pass or fail."""
    started: list[subprocess.Popen] = []

    def start(args, **kw):
        kw.setdefault("stdout", subprocess.PIPE)
        kw.setdefault("stderr", subprocess.PIPE)
        kw.setdefault("text", True)
        kw.setdefault("cwd", ROOT)
        p = subprocess.Popen(args, start_new_session=True, **kw)
        started.append(p)
        return p

    yield start
    for p in started:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
        with contextlib.suppress(subprocess.TimeoutExpired):
            p.communicate(timeout=5)
