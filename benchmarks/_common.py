"""What the process-level benchmarks share: a private udp_multicast bus, the command line of an
``ieha-emu run`` on it, and a child's CPU time from wait4.

Imported by the scripts as ``_common`` (a script's own folder is first on ``sys.path``).
"""

from __future__ import annotations

import os
import random
import subprocess
import sys
import time

PY = sys.executable


def group_port(tag: int, *parts: int) -> tuple[str, int]:
    """An interface-local group (ff01::/16 never leaves the host) of this script (``tag``), this process
    and ``parts``, with a random last group word, and a random port: a bus no other run shares."""
    words = [tag, os.getpid() & 0xFFFF, *parts, random.randrange(1, 0xFFFF)]
    return "ff01::" + ":".join(f"{w:x}" for w in words), random.randrange(20000, 50000)


def udp_args(group: str, port: int) -> list[str]:
    """The bus options of ``ieha-emu`` / ``ieha-ctl`` for that group and port."""
    return ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]


def emu_run_cmd(group: str, port: int, nodes: int, *extra: str) -> list[str]:
    """``python -m emulator run -q`` of nodes 1..``nodes`` on that bus, then ``extra`` options."""
    return [PY, "-m", "emulator", "run", "-q", *udp_args(group, port), "--nodes", f"1-{nodes}", *extra]


def wait_cpu(p: subprocess.Popen, timeout: float | None = None) -> float:
    """Wait for a child (killed after ``timeout`` s if given); its user+system CPU seconds (wait4's
    rusage, so the child's whole life counts, not a sample)."""
    if timeout is not None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            pid, status, ru = os.wait4(p.pid, os.WNOHANG)
            if pid:
                p.returncode = os.waitstatus_to_exitcode(status)
                return ru.ru_utime + ru.ru_stime
            time.sleep(0.05)
        p.kill()
    _, status, ru = os.wait4(p.pid, 0)
    p.returncode = os.waitstatus_to_exitcode(status)
    return ru.ru_utime + ru.ru_stime
