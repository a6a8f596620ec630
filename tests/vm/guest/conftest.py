"""Guest-only tests: they need real SocketCAN (vcan0, and vcan1 with MTU 72 for CAN FD).

On the host (no CAN in the kernel) they skip; ``tests/vm/test_vm.py`` boots the VM and runs them there.
The guest is slow (QEMU TCG: Python start-up alone takes tens of seconds), so every wait here is generous
and the tests assert behaviour, never timing.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import signal
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import pytest


def _load(name: str):
    """A sibling module by path (the guest directory is no package; pytest imports it in importlib mode)."""
    mod_name = f"ieha_vm_{name}"
    if mod_name not in sys.modules:
        spec = importlib.util.spec_from_file_location(mod_name, Path(__file__).with_name(f"{name}.py"))
        assert spec and spec.loader
        sys.modules[mod_name] = mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
    return sys.modules[mod_name]


zygote = _load("zygote")

VCAN = Path("/sys/class/net/vcan0")
ROOT = Path(__file__).resolve().parents[3]
DBC = ROOT / "dbc" / "ieha.dbc"
#: Start-up of one of our CLIs in the guest is 30-90 s (imports under TCG); a whole run a few minutes.
SLOW = float(os.environ.get("IEHA_VM_SLOW_S", "420"))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in Path(str(item.path)).parents:
            item.add_marker(pytest.mark.vm)


@pytest.fixture(scope="session", autouse=True)
def _warm_zygote(request: pytest.FixtureRequest) -> None:
    """Import the project and load its kernels once, before the first CLI is forked (zygote.py)."""
    if not VCAN.exists() or not zygote.enabled():
        return
    t0 = time.monotonic()
    res = zygote.warm_up()
    say(request.config, f"[zygote] project imported, kernels ready in {time.monotonic() - t0:.1f} s: {res}")


def say(config: pytest.Config, line: str) -> None:
    """One line on pytest's terminal (past the capture): the host test shows it as progress."""
    capman = config.pluginmanager.get_plugin("capturemanager")
    tr = config.pluginmanager.get_plugin("terminalreporter")
    if capman is None or tr is None:
        return
    with capman.global_and_fixture_disabled():
        tr.ensure_newline()
        tr.write_line(line)


@pytest.fixture
def report(pytestconfig: pytest.Config):
    """``report(text)``: a ``[guest]`` progress line on the terminal (e.g. how a race was resolved)."""
    return lambda text: say(pytestconfig, f"[guest] {text}")


@pytest.fixture(autouse=True)
def _require_vcan() -> None:
    if not VCAN.exists():
        pytest.skip("needs real SocketCAN vcan0: runs inside the VM (python -m tests.vm.harness)")


class Proc:
    """A background process with its stdout/stderr in files (never a pipe that could fill and block it)."""

    def __init__(self, cmd: Sequence[str | Path], name: str, workdir: Path, stdout: Path | None = None,
                 stdin: Path | None = None):
        self.cmd = [str(c) for c in cmd]
        self.name = name
        self.out = stdout or workdir / f"{name}.out"
        self.err = workdir / f"{name}.err"
        with self.out.open("wb") as o, self.err.open("wb") as e, \
                (stdin.open("rb") if stdin else open(os.devnull, "rb")) as i:
            self.popen = zygote.popen(self.cmd, stdin=i, stdout=o, stderr=e, cwd=workdir)

    @property
    def stderr(self) -> str:
        return self.err.read_text(errors="replace")

    @property
    def stdout(self) -> str:
        return self.out.read_text(errors="replace")

    def alive(self) -> bool:
        return self.popen.poll() is None

    def wait(self, timeout: float = SLOW) -> int:
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(timeout=30)
            pytest.fail(f"{self.name} did not finish within {timeout:.0f} s: {self.cmd}\n"
                        f"{self.stderr[-3000:]}")

    def stop(self, sig: int = signal.SIGINT, timeout: float = 120.0) -> int:
        """Ask it to end (SIGINT: our CLIs write their summary, candump flushes), kill if it will not."""
        if self.alive():
            self.popen.send_signal(sig)
        try:
            return self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.popen.kill()
            self.popen.wait(timeout=30)
            return -9

    def json(self) -> dict[str, Any]:
        text = self.stdout.strip()
        try:
            return json.loads(text.splitlines()[-1])
        except (json.JSONDecodeError, IndexError):
            pytest.fail(f"{self.name}: no JSON on stdout: {text[-2000:]!r}\nstderr: {self.stderr[-3000:]}")


def receivers(iface: str) -> int:
    """Receive-list entries of CAN raw sockets bound to ``iface``, over the kernel's lists.

    An unfiltered socket (candump, a recorder) adds one entry to ``rcvlist_all``; a socket with acceptance
    filters (the emulator, ``track``: issue 11) adds one per filter to ``rcvlist_sff`` / ``rcvlist_fil``
    instead. python-can's error-frame filter (``rcvlist_err``) is not counted, so every process that opens a
    socket adds at least one."""
    n = 0
    for name in ("rcvlist_all", "rcvlist_fil", "rcvlist_inv", "rcvlist_sff", "rcvlist_eff"):
        path = Path("/proc/net/can") / name
        if path.exists():
            text = path.read_text()
            n += sum(1 for line in text.splitlines() if re.match(rf"^\s+{re.escape(iface)}\s", line))
    return n


def candump_frames(path: Path) -> list[tuple[int, str, str]]:
    """(arbitration_id, separator '#' or '##', data hex) of every line of a ``candump -L`` file."""
    out = []
    for line in path.read_text().splitlines():
        m = re.match(r"^\(\d+\.\d+\)\s+\S+\s+([0-9A-Fa-f]+)(##?)(\S*)", line)
        if m:
            out.append((int(m[1], 16), m[2], m[3].upper()))
    return out


class Guest:
    """Spawn our CLIs and can-utils in a scratch directory, and wait for them generously."""

    def __init__(self, workdir: Path) -> None:
        self.dir = workdir
        self.procs: list[Proc] = []

    receivers = staticmethod(receivers)
    candump_frames = staticmethod(candump_frames)

    def spawn(self, cmd: Sequence[str | Path], name: str, stdout: Path | None = None,
              stdin: Path | None = None) -> Proc:
        p = Proc(cmd, name, self.dir, stdout, stdin)
        self.procs.append(p)
        return p

    def run(self, cmd: Sequence[str | Path], name: str, timeout: float = SLOW,
            stdin: Path | None = None) -> Proc:
        p = self.spawn(cmd, name, stdin=stdin)
        p.wait(timeout)
        return p

    def wait_until(self, what: str, cond, timeout: float = SLOW, watch: Sequence[Proc] = ()) -> None:
        """Poll ``cond()``; fail at once with its stderr if a watched process dies first."""
        t_end = time.monotonic() + timeout
        while not cond():
            for p in watch:
                if not p.alive():
                    pytest.fail(f"{p.name} exited ({p.popen.returncode}) before {what}:\n{p.stderr[-3000:]}")
            if time.monotonic() > t_end:
                pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
            time.sleep(0.2)

    def listen(self, iface: str, stdout: Path, name: str = "candump") -> Proc:
        """``candump -L`` on ``iface`` into ``stdout``, returned once its socket is registered."""
        before = receivers(iface)
        p = self.spawn(["candump", "-L", iface], name, stdout=stdout)
        self.wait_until(f"{name} on {iface}", lambda: receivers(iface) > before, 60, [p])
        return p

    def emulator(self, args: Sequence[str | Path], name: str = "emu") -> Proc:
        """``ieha-emu run ARGS``, returned once its CAN socket is open (its receive filter registered)."""
        iface = _channel(args)
        before = receivers(iface)
        p = self.spawn(["ieha-emu", "run", *args], name)
        self.wait_until(f"{name}'s socket on {iface}", lambda: receivers(iface) > before, SLOW, [p])
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.alive():
                p.stop(signal.SIGKILL, 30)


def _channel(args: Sequence[str | Path]) -> str:
    a = [str(x) for x in args]
    for flag in ("-c", "--channel"):
        if flag in a:
            return a[a.index(flag) + 1]
    return "vcan0"  # the default bus detection picks it: asserted from the banner by the tests


@pytest.fixture
def guest(tmp_path: Path) -> Iterator[Guest]:
    g = Guest(tmp_path)
    try:
        yield g
    finally:
        g.close()


@pytest.fixture(scope="module")
def module_guest(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Guest]:
    """For a scenario that runs once per module and that several tests inspect."""
    if not VCAN.exists():
        pytest.skip("needs real SocketCAN vcan0: runs inside the VM (python -m tests.vm.harness)")
    g = Guest(tmp_path_factory.mktemp(request.module.__name__.rsplit(".", 1)[-1]))
    try:
        yield g
    finally:
        g.close()
