"""Shared runs for the plant tests: the paper's experiment (0.025 cm step of X) and its scipy reference."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware_model.plant import simulate
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode

sys.path.insert(0, str(Path(__file__).parent))  # reference_model is a test helper, not a package module

STEP_T = 0.5  # s, the paper's horizon for Figs. 6-10


@pytest.fixture(scope="session")
def run_without_jit():
    """``run_without_jit(script)``: a Python script run in a child with ``NUMBA_DISABLE_JIT=1`` (the model's
    kernels interpreted, the same source), the JSON it prints as the result."""

    def run(script: str):
        env = dict(os.environ, NUMBA_DISABLE_JIT="1")
        out = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                             check=True, timeout=300)  # fmt: skip
        return json.loads(out.stdout)

    return run


@pytest.fixture(scope="session")
def params() -> IEHAParams:
    return IEHAParams()


@pytest.fixture(scope="session")
def step_run(params: IEHAParams) -> dict[str, np.ndarray]:
    """The fixed-step model on the paper's step, X* = E_max = 0.025 cm, no load, at sub-step resolution."""
    return simulate(params, round(STEP_T / params.dt), DriveMode.SPOOL_POSITION, params.E_max)
