"""Start our CLIs in the guest by forking the already-warm pytest process instead of a fresh interpreter.

Why: under QEMU TCG a fresh ``ieha-emu``/``ieha-ctl`` spends 40-80 s importing numpy/numba/scipy before it
touches the bus, and the guest suite starts about fifteen of them. The test process imports every module of
the project once (``tests/vm/warm.py``, kernels loaded from the numba cache the host prepared) and each CLI
becomes a ``fork()`` that runs the console script's entry point (looked up in the installed package's
metadata, so it is the same ``main`` the ``ieha-emu`` script calls) with its own argv, working directory,
stdin/stdout/stderr files, and the process state a fresh interpreter starts with: default signal handlers
(SIGINT raises KeyboardInterrupt, SIGPIPE ignored), no pytest logging/warning/exception hooks, and at exit
non-daemon threads joined, atexit handlers run, streams flushed. The CLIs still open their own SocketCAN
sockets; only the import is shared. ``IEHA_VM_FORK=0`` runs real processes instead (same tests).
"""

from __future__ import annotations

import atexit
import contextlib
import faulthandler
import functools
import importlib.metadata
import importlib.util
import io
import logging
import os
import runpy
import signal
import subprocess
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def enabled() -> bool:
    return os.environ.get("IEHA_VM_FORK", "1") != "0"


_warm_result: dict | None = None


def warm_up() -> dict:
    """Import the project and its kernels into this process, once (from the host-prepared numba cache)."""
    global _warm_result
    if _warm_result is None:
        spec = importlib.util.spec_from_file_location("ieha_vm_warm", ROOT / "tests" / "vm" / "warm.py")
        assert spec and spec.loader
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        _warm_result = mod.warm()
    return _warm_result


@functools.cache
def _entry(argv0: str) -> Callable[[], object] | None:
    """The callable that runs ``argv[0]``: a console script of an installed package (``ieha-emu``), or
    ``python -m MODULE``; None for anything else (can-utils, shell tools): those are exec'd as usual."""
    name = os.path.basename(argv0)
    for ep in importlib.metadata.entry_points(group="console_scripts"):
        if ep.name == name and ep.value.split(".")[0] in ("emulator", "host_tools", "dbc"):
            return ep.load()
    return None


def forkable(cmd: Sequence[str]) -> bool:
    """One of our CLIs, and this process can fork safely (one thread: not e.g. an xdist worker)."""
    if not enabled() or threading.active_count() > 1:
        return False
    if len(cmd) >= 3 and os.path.basename(cmd[0]) in ("python", "python3") and cmd[1] == "-m":
        return True
    return _entry(cmd[0]) is not None


_STARTUP_SIGNALS = {signal.SIGINT: signal.default_int_handler, signal.SIGPIPE: signal.SIG_IGN,
                    signal.SIGXFSZ: signal.SIG_IGN}


def _fresh_process_state(argv: Sequence[str]) -> None:
    """What differs between a forked pytest process and a fresh interpreter, reset to the fresh values."""
    for sig in signal.valid_signals():
        if sig in (signal.SIGKILL, signal.SIGSTOP):
            continue
        with contextlib.suppress(OSError, ValueError):
            signal.signal(sig, _STARTUP_SIGNALS.get(sig, signal.SIG_DFL))
    signal.pthread_sigmask(signal.SIG_SETMASK, [])
    sys.stdin = io.TextIOWrapper(io.FileIO(0, "r", closefd=False), encoding="utf-8")
    sys.stdout = io.TextIOWrapper(io.FileIO(1, "w", closefd=False), encoding="utf-8", write_through=True)
    sys.stderr = io.TextIOWrapper(io.FileIO(2, "w", closefd=False), encoding="utf-8",
                                  errors="backslashreplace", write_through=True)
    sys.__stdin__, sys.__stdout__, sys.__stderr__ = sys.stdin, sys.stdout, sys.stderr
    sys.argv = list(argv)
    if faulthandler.is_enabled():
        faulthandler.enable(file=sys.stderr)
    atexit._clear()
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    root.setLevel(logging.WARNING)
    logging.disable(logging.NOTSET)
    warnings.resetwarnings()  # the interpreter's default filters, in its order (pytest's are gone)
    warnings.filterwarnings("default", category=DeprecationWarning, module="__main__", append=True)
    for cat in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
        warnings.simplefilter("ignore", cat, append=True)
    sys.excepthook = sys.__excepthook__
    sys.unraisablehook = sys.__unraisablehook__
    threading.excepthook = threading.__excepthook__
    sys.settrace(None)
    sys.setprofile(None)


def _run_child(cmd: Sequence[str]) -> int:
    """Run the command in this (forked) process the way its script would; return the exit status."""
    try:
        if os.path.basename(cmd[0]) in ("python", "python3") and cmd[1] == "-m":
            sys.argv = [cmd[2], *cmd[3:]]
            runpy.run_module(cmd[2], run_name="__main__", alter_sys=True)
            rc: object = 0
        else:
            entry = _entry(cmd[0])
            assert entry is not None
            rc = entry()
    except SystemExit as e:
        rc = e.code
    except KeyboardInterrupt:
        traceback.print_exc()
        rc = -signal.SIGINT
    except BaseException:  # what the interpreter does with an uncaught exception
        traceback.print_exc()
        rc = 1
    for t in threading.enumerate():  # the interpreter waits for non-daemon threads at exit
        if t is not threading.main_thread() and not t.daemon:
            t.join()
    if rc is None:
        rc = 0
    elif not isinstance(rc, int):
        print(rc, file=sys.stderr)
        rc = 1
    atexit._run_exitfuncs()
    return rc


def _child(cmd: Sequence[str], stdin: int, stdout: int, stderr: int, cwd: Path) -> int:
    rc = 1
    try:
        os.dup2(stdin, 0)
        os.dup2(stdout, 1)
        os.dup2(stderr, 2)
        os.chdir(cwd)
        _fresh_process_state(cmd)
        rc = _run_child(cmd)
        for stream in (sys.stdout, sys.stderr):  # as the interpreter at exit: a closed stream is skipped
            if not stream.closed:
                stream.flush()
        if rc < 0:  # died of a signal the way the interpreter does: by that signal
            signal.signal(-rc, signal.SIG_DFL)
            os.kill(os.getpid(), -rc)
            rc = 1
    except BaseException:  # the harness itself failed: say so on the child's stderr
        with contextlib.suppress(BaseException):
            traceback.print_exc()
            sys.stderr.flush()
    return rc & 0xFF


class Forked:
    """The part of :class:`subprocess.Popen` the guest tests use, for a forked CLI."""

    def __init__(self, cmd: Sequence[str], stdin: int, stdout: int, stderr: int, cwd: Path) -> None:
        self.args = list(cmd)
        self.returncode: int | None = None
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child never returns into pytest
            os._exit(_child(cmd, stdin, stdout, stderr, cwd))
        self.pid = pid

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        t_end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if t_end is not None and time.monotonic() > t_end:
                raise subprocess.TimeoutExpired(self.args, timeout)
            time.sleep(0.05)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def popen(cmd: Sequence[str], stdin, stdout, stderr, cwd: Path):
    """A forked CLI if ``cmd`` is one of ours (or ``python -m``) and forking is on, else a real process."""
    if forkable(cmd):
        warm_up()
        return Forked(cmd, stdin.fileno(), stdout.fileno(), stderr.fileno(), cwd)
    return subprocess.Popen(list(cmd), stdout=stdout, stderr=stderr, stdin=stdin, cwd=cwd)
