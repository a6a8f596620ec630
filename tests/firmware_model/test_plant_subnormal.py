"""At rest the plant's decaying states must not sink into subnormal floats (10-100x slower arithmetic on x86).

Before the kernel's flush-to-zero (``_kernel._ftz``, FTZ = 1e-100) a spool set to exactly 0 after a move
reached X = -5e-324, i = -5e-321, u = -3e-319 within ~460 ticks, and the carriage velocity sat on a
subnormal rounding fixed point (Ė = -2.3e-322) with the spool held at 1e-9 m. Behaviour, not timing, is
checked here: no state value (and no piston radius) is ever subnormal.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model import _kernel as K
from firmware_model.plant import Plant
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode

TINY = np.finfo(np.float64).tiny
REST_TICKS = 1500  # > 3x the ~460 ticks the unflushed spool loop needed to go subnormal


def _subnormal(a: np.ndarray) -> np.ndarray:
    return (a != 0.0) & (np.abs(a) < TINY)


def _run_to_rest(p: IEHAParams, mode: DriveMode, setpoint: float, f_ext: float = 0.0) -> list[str]:
    """Move (1 µm spool, 200 ticks), then hold ``mode``/``setpoint``; names of states ever subnormal."""
    pl = Plant(p, 1)
    move = (np.array([int(DriveMode.SPOOL_POSITION)]), np.array([1e-6]), np.zeros(1))
    hold = (np.array([int(mode)]), np.array([setpoint]), np.array([f_ext]))
    names = {v: k for k, v in vars(K).items() if k.startswith("S_") and isinstance(v, int)}
    seen: set[str] = set()
    for k in range(200 + REST_TICKS):
        pl.step(*(move if k < 200 else hold))
        sub = _subnormal(pl._st[0])
        if sub.any():
            seen.update(names[c] for c in np.flatnonzero(sub))
        if _subnormal(pl._rp[0]).any():
            seen.add("piston_radius")
    assert np.all(np.isfinite(pl._st))
    return sorted(seen)


@pytest.mark.parametrize(
    ("mode", "setpoint"),
    [
        (DriveMode.SPOOL_POSITION, 0.0),  # the settled closed loop on quantised feedback sends exactly 0
        (DriveMode.NEUTRAL, 0.0),
        (DriveMode.SPOOL_POSITION, 1e-9),  # was: Ė stuck at -2.3e-322
        (DriveMode.COIL_CURRENT, 0.0),
    ],
)
def test_no_state_goes_subnormal_at_rest(params, mode, setpoint):
    assert _run_to_rest(params, mode, setpoint) == []


def test_no_state_goes_subnormal_at_rest_with_a_load(params):
    assert _run_to_rest(params, DriveMode.SPOOL_POSITION, 0.0, f_ext=20.0) == []


def test_subnormal_inputs_act_as_zero(params):
    """A setpoint or force of 1e-310 is physically 0: the same bits as exactly 0, nothing subnormal."""
    runs = []
    for sp, fx in ((0.0, 0.0), (1e-310, -1e-310)):
        pl = Plant(params, 1)
        mode = np.array([int(DriveMode.SPOOL_POSITION)])
        for k in range(300):
            pl.step(mode, np.array([2e-6 if k < 50 else sp]), np.array([fx]))
        runs.append(pl._st.copy())
        assert not _subnormal(pl._st).any()
    assert np.array_equal(runs[0].view(np.int64), runs[1].view(np.int64))


def test_flush_keeps_sign_nan_and_everything_at_or_above_the_threshold():
    assert K.FTZ == 1e-100
    for x in (1e-100, -1e-100, 2.5e-100, 1e-20, -3.0, math.inf, 0.0):
        assert K._ftz(x) == x
    for x in (5e-324, 1e-310, 9.9e-101):
        assert K._ftz(x) == 0.0 and math.copysign(1.0, K._ftz(x)) == 1.0
        assert K._ftz(-x) == 0.0 and math.copysign(1.0, K._ftz(-x)) == -1.0
    assert math.isnan(K._ftz(math.nan))


_NOJIT_SCRIPT = """
import json, numpy as np
from firmware_model.plant_params import IEHAParams
from firmware_model.plant import Plant
p = IEHAParams()
pl = Plant(p, 2)
tiny = np.finfo(float).tiny
sub = False
for k in range(N):
    pl.step(np.array([1, 0]), np.array([1e-6 if k < 100 else 0.0, 0.0]), np.zeros(2))
    sub |= bool(((pl._st != 0) & (np.abs(pl._st) < tiny)).any())
print(json.dumps({"subnormal": sub, "st": pl._st.tolist()}))
"""


def test_flush_also_without_jit(params, run_without_jit):
    """The flush is plain Python too: the interpreted kernel reaches rest without subnormals, as compiled."""
    n = 700
    res = run_without_jit(_NOJIT_SCRIPT.replace("range(N)", f"range({n})"))
    assert res["subnormal"] is False
    pl = Plant(params, 2)
    for k in range(n):
        pl.step(np.array([1, 0]), np.array([1e-6 if k < 100 else 0.0, 0.0]), np.zeros(2))
    assert np.allclose(pl._st, res["st"], rtol=1e-9, atol=1e-12)
    assert pl._st[0, K.S_X] == 0.0 and pl._st[0, K.S_I] == 0.0  # the spool loop did decay to (flushed) zero
