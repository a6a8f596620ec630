"""The README's first command on a fresh install: ``ieha-emu demo`` with an empty numba cache.

Issue 15: the first two ``./dev demo`` runs of a fresh clone failed ("no feedback from node 1 … within
2 s") because numba compiled the kernels inside the realtime loop. Now the kernels are compiled before any
clock starts, and the controller waits for the device. Slow: the compile takes ~0.5–1 min.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from emulator import demo
from firmware_model import warmup

from .conftest import ROOT, new_bus

pytestmark = [pytest.mark.e2e, pytest.mark.slow]


def test_demo_succeeds_with_an_empty_numba_cache(tmp_path):
    cache = tmp_path / "numba-cache"
    cache.mkdir()
    out = tmp_path / "demo"
    env = {**os.environ, "NUMBA_CACHE_DIR": str(cache), "PYTHONUNBUFFERED": "1"}
    p = subprocess.run(
        [sys.executable, "-m", "emulator", "demo", *new_bus(), "--out", str(out), "--seconds", "1"],
        capture_output=True,
        text=True,
        timeout=1800,  # a hang guard only
        cwd=ROOT,
        env=env,
    )
    assert "compiling the model kernels" in p.stdout  # the cache really was cold
    index = [f.parent.name.split("_")[0] for f in cache.rglob("*.nbi")]
    # every compiled entry point of the model cached up front (inlined functions have no cache file)
    assert index.count("firmware") == len(warmup.kernels())
    assert index.count("dbc") == 3 and index.count("emulator") == 1  # the batch codec, the source fill
    # never an error (exit 1: "no feedback", a FAULT, a missing file) on the first run
    assert p.returncode in (0, demo.EXIT_NOT_REPRESENTATIVE), p.stderr[-2000:]
    s = json.loads((out / "summary.json").read_text())
    if p.returncode == demo.EXIT_NOT_REPRESENTATIVE:
        pytest.skip(f"first run without error, but judged not representative: {s['verdict']['reasons']}")
    assert s["verdict"]["passed"] and "PASSED" in p.stdout
