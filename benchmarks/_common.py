"""What the benchmarks share: a private udp_multicast bus, the command line of an ``ieha-emu run`` on it,
a child's CPU time from wait4, and the source tree of a baseline revision (``--baseline``).

Imported by the scripts as ``_common`` (a script's own folder is first on ``sys.path``).
"""

from __future__ import annotations

import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

PY = sys.executable
ROOT = Path(__file__).resolve().parents[1]


def baseline_tree(rev: str, dirs: tuple[str, ...], prefix: str) -> Path:
    """``dirs`` of revision ``rev`` (``git archive``) under ``/tmp/<prefix>-<sha>``, extracted once: the
    "before" side of a before/after run, imported by worker processes instead of the working tree."""
    sha = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short=12", rev], capture_output=True,
                         text=True, check=True).stdout.strip()  # fmt: skip
    dest = Path(tempfile.gettempdir()) / f"{prefix}-{sha}"
    if not all((dest / d).is_dir() for d in dirs):
        dest.mkdir(parents=True, exist_ok=True)
        arch = subprocess.run(["git", "-C", str(ROOT), "archive", sha, *dirs], capture_output=True,
                              check=True).stdout  # fmt: skip
        subprocess.run(["tar", "-x", "-C", str(dest)], input=arch, check=True)
    return dest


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


def iehaparams() -> type:
    """``IEHAParams`` of the tree on ``sys.path``: a ``--baseline`` tree may predate the module's rename
    (``firmware_model.params`` -> ``plant_params``). Decided by the files of the imported package, not by
    trying the import: the editable install's finder would find the new name in the working tree."""
    import importlib

    import firmware_model

    new = (Path(firmware_model.__file__).parent / "plant_params.py").is_file()
    module = "firmware_model.plant_params" if new else "firmware_model.params"
    return importlib.import_module(module).IEHAParams
