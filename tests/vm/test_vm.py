"""Boot the QEMU guest once and run every guest test (tests/vm/guest) on real SocketCAN vcan0/vcan1.

Skips with the reason where the harness cannot prepare (not root and no qemu, no package registry); under
CI=true that is a failure instead, since CI must prove the SocketCAN path. The guest's pytest output and
serial console are kept in out/vm/ for the CI log, with the time split in out/vm/timing.json. While the
guest runs (minutes), its progress (boot, each guest test as it starts and ends) goes to the terminal past
pytest's capture, so ``./dev test`` shows it even with xdist workers.
"""

from __future__ import annotations

import importlib.util
import json
import os
import re
import sys
import time
from pathlib import Path

import pytest


def _load_harness():
    """tests/vm/harness.py by path: works however pytest was started (no package import needed)."""
    name = "ieha_vm_harness"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, Path(__file__).with_name("harness.py"))
        assert spec and spec.loader
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod  # dataclasses look their module up here
        spec.loader.exec_module(mod)
    return sys.modules[name]


harness = _load_harness()

OUT = harness.REPO_ROOT / "out" / "vm"


def _prepare() -> harness.Assets:
    try:
        return harness.prepare()
    except harness.HarnessUnavailable as e:
        if os.environ.get("CI") == "true":
            pytest.fail(f"CI=true but the VM harness cannot prepare: {e}")
        pytest.skip(f"VM harness unavailable here: {e}")


class Progress:
    """Console sink: the guest's milestones and test names/results, one line each, on the real terminal."""

    MILESTONES = (harness.MARK_STAGE1, harness.MARK_STAGE2, harness.MARK_PYTEST, harness.MARK_EXIT,
                  "collected ", "[zygote]", "[ieha-vm]", "[guest]", "IEHA-VM-ERROR")
    STARTED = re.compile(r"^(\S+::\S+)")
    #: a test's result line (pytest -v) or pytest's closing line
    RESULT = re.compile(r"::.*\b(PASSED|FAILED|ERROR|SKIPPED|XFAIL|XPASS)\b|^=+ .* in [\d.]+s")

    def __init__(self, config: pytest.Config | None) -> None:
        self.capman = config.pluginmanager.get_plugin("capturemanager") if config else None
        self.t0 = time.monotonic()
        self.buf = ""
        self.started = ""

    def say(self, text: str) -> None:
        line = f"[vm {time.monotonic() - self.t0:5.0f} s] {text}\n"
        if self.capman is not None:
            with self.capman.global_and_fixture_disabled():
                sys.stderr.write(line)
                sys.stderr.flush()
        else:
            sys.stderr.write(line)

    def __call__(self, chunk: str) -> None:
        self.buf += chunk.replace("\r", "")
        *lines, self.buf = self.buf.split("\n")
        for line in lines:
            if self.RESULT.search(line) or any(m in line for m in self.MILESTONES):
                self.say(line.strip())
        test = self.STARTED.match(self.buf)  # pytest -v names a test as it starts, its result follows
        if test and test[1] != self.started:
            self.started = test[1]
            self.say(f"running {test[1]}")


def split(res, wall_s: float) -> dict[str, float]:
    """Where the guest's time went: host cache preparation, boot, the guest's Python start, the tests."""
    m = res.marks
    up = m.get(harness.MARK_STAGE2, float("nan"))
    py = m.get(harness.MARK_PYTEST, float("nan"))
    end = m.get(harness.MARK_EXIT, res.wall_s)
    return {"host_caches_s": round(res.prep_s, 1), "boot_to_guest_root_s": round(up, 1),
            "guest_pytest_start_s": round(py - up, 1), "guest_session_s": round(end - py, 1),
            "qemu_wall_s": round(res.wall_s, 1), "total_s": round(wall_s, 1)}


@pytest.mark.slow
@pytest.mark.timeout(2700)
def test_guest_suite_on_real_vcan(request: pytest.FixtureRequest) -> None:
    if os.environ.get("IEHA_VM_GUEST"):
        pytest.skip("already inside the VM guest")
    t0 = time.monotonic()
    assets = _prepare()
    progress = Progress(request.config)
    progress.say(f"booting the QEMU guest (kernel {assets.kernel_version}) for {harness.GUEST_TESTS}")
    # one boot, every guest test in one pytest run; TCG is slow: generous per-test and whole-VM limits
    res = harness.run([harness.GUEST_TESTS, "-v", "-rfEs", "--durations=0", "--timeout=900"], assets=assets,
                      timeout=float(os.environ.get("IEHA_VM_TIMEOUT", "2400")), sink=progress,
                      log=progress.say)
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "guest-pytest.txt").write_text(res.output)
    (OUT / "console.txt").write_text(res.console)
    timing = split(res, time.monotonic() - t0)
    (OUT / "timing.json").write_text(json.dumps(timing, indent=1) + "\n")
    progress.say(f"time split: {timing}")
    print(res.output)
    summary = harness.summary_line(res.output)
    tail = "\n".join(res.console.splitlines()[-60:])
    assert not res.timed_out, f"guest timed out after {res.wall_s:.0f} s ({res.accel}); console tail:\n{tail}"
    assert res.returncode == 0, f"guest pytest exit {res.returncode}: {summary}\n{res.output[-6000:] or tail}"
    # vcan exists in the guest: nothing there may skip for want of it, and something must have run
    assert re.search(r"\b\d+ passed\b", summary), summary
    assert "needs real SocketCAN" not in res.output


def test_guest_tests_skip_cleanly_on_host() -> None:
    """On a host without vcan0 the guest directory is collected and skipped, never errors."""
    if Path("/sys/class/net/vcan0").exists():
        pytest.skip("this host has vcan0: the guest tests run here directly")
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                        str(harness.REPO_ROOT / harness.GUEST_TESTS / "test_socketcan.py")],
                       capture_output=True, text=True, cwd=harness.REPO_ROOT, timeout=300, check=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert re.search(r"\b\d+ skipped\b", r.stdout) and "passed" not in r.stdout, r.stdout


@pytest.mark.parametrize("ci", ["true", ""])
def test_unavailable_harness_skips_but_fails_under_ci(monkeypatch: pytest.MonkeyPatch, ci: str) -> None:
    def no_vm(*_a, **_k):
        raise harness.HarnessUnavailable("apt-get update failed (no package registry?)")

    monkeypatch.setattr(harness, "prepare", no_vm)
    monkeypatch.setenv("CI", ci)
    expected = pytest.fail.Exception if ci == "true" else pytest.skip.Exception
    with pytest.raises(expected, match="no package registry"):
        _prepare()
