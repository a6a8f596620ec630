"""The plant kernel is bit-identical to the one released in bc97102 (frozen in ``reference_kernel.py``).

Why: the kernel is tuned for speed (hoisted invariants, no per-tick allocation, ...), and the rule is that no
output bit moves — lock-step traces are checked against references recorded with bc97102. Here both kernels
step the same batch side by side with varied, seeded inputs (all three drive modes, setpoints beyond the spool
and current limits, external forces up to end stops and cavitation, leak / supply / stuck-spool faults,
parameter variants: pump leakage C_lp, distributor lag τ_d, N pistons, no spool integrator, 40 sub-steps),
and every state column, piston radius and recorded sub-step sample must be equal as bit patterns. Each
scenario also asserts that it reached the branches it is meant to cover, so a test that silently stopped
exercising them would fail.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference_kernel as R

from firmware_model import _kernel as K
from firmware_model.plant import Plant
from firmware_model.plant_params import IEHAParams

TICKS = 400


def _params() -> list[IEHAParams]:
    p = IEHAParams()
    return [
        p,
        p,
        p.replace(C_lp=2e-13),
        p.replace(tau_d=2e-4),
        p.replace(N=7),
        p.replace(K_ix=0.0),
        p.replace(C_lp=1e-13, tau_d=1e-4, N=9),
        p,
        p,
        p.replace(m=0.5),
        p,
        p.replace(theta0=1.0),
    ]


def _inputs(n: int, p: IEHAParams, seed: int) -> list[tuple[np.ndarray, ...]]:
    """Per tick (mode, setpoint, f_ext, leak, supply, stuck): piecewise-constant segments of random length."""
    rng = np.random.default_rng(seed)
    out = []
    mode = np.ones(n, dtype=np.int64)
    sp = np.full(n, p.E_max)
    fx = np.zeros(n)
    leak = np.ones(n)
    supf = np.ones(n)
    stuck = np.zeros(n, dtype=np.bool_)
    for _ in range(TICKS):
        for a in range(n):
            if rng.random() < 0.03:
                mode[a] = rng.integers(0, 3)
                if mode[a] == 2:
                    sp[a] = rng.choice([rng.uniform(-0.5, 0.5), rng.uniform(-6.0, 6.0)])  # A, > i_max too
                else:
                    sp[a] = rng.choice([rng.uniform(-1.2, 1.2) * p.E_max, rng.uniform(-3, 3) * p.X_lim, 0.0])
            if rng.random() < 0.02:
                fx[a] = rng.choice([0.0, rng.uniform(-500, 500), rng.uniform(-2e4, 2e4)])
            if rng.random() < 0.01:
                leak[a] = rng.choice([1.0, 0.0, rng.uniform(0, 50)])
            if rng.random() < 0.01:
                supf[a] = rng.choice([1.0, 0.5, 0.05, 0.0])
            if rng.random() < 0.01:
                stuck[a] = not stuck[a]
        out.append((mode.copy(), sp.copy(), fx.copy(), leak.copy(), supf.copy(), stuck.copy()))
    return out


def _bits(x: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(x).view(np.int64)


def _run_side_by_side(params: list[IEHAParams], seed: int, record_every: int) -> dict[str, np.ndarray]:
    """Step the new kernel (through Plant) and the frozen one on a copy of its arrays; assert bit equality."""
    pl = Plant(params)
    st, rp = pl._st.copy(), pl._rp.copy()
    ref_hist = []
    for k, (mode, sp, fx, leak, supf, stuck) in enumerate(_inputs(pl.n, params[0], seed)):
        pl.leak_factor, pl.supply_factor, pl.spool_stuck = leak, supf, stuck
        record = k % record_every == 0
        rec_new = pl.step(mode, sp, fx, record=record)
        rec_ref = np.zeros((pl.n_sub, pl.n, R.NR)) if record else np.zeros((1, 1, R.NR))
        R.step_kernel(
            pl._par, pl._lti, st, rp, mode, sp, fx, leak, supf, stuck, pl.n_sub, pl.dt, rec_ref, record
        )  # fmt: skip
        diff = np.flatnonzero((_bits(pl._st) != _bits(st)).any(axis=0))
        assert diff.size == 0, f"tick {k}: state columns {diff.tolist()} differ from bc97102's kernel"
        assert np.array_equal(_bits(pl._rp), _bits(rp)), f"tick {k}: piston radii differ"
        if record:
            assert np.array_equal(_bits(rec_new), _bits(rec_ref)), f"tick {k}: recorded sub-steps differ"
        ref_hist.append(st.copy())
    return {"st": np.stack(ref_hist), "par": pl._par}


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_kernel_matches_bc97102_bit_for_bit_on_varied_inputs(seed):
    res = _run_side_by_side(_params(), seed, record_every=7)
    st, par = res["st"], res["par"]
    # coverage: the scenario reached the branches it is there for (on the frozen kernel's states)
    assert np.any(st[:, :, K.S_VOIDA] > 0) or np.any(st[:, :, K.S_VOIDB] > 0), "no cavitation"
    stroke = par[:, R.LP_STROKE]
    assert np.any(st[:, :, K.S_Y] < 0) or np.any(st[:, :, K.S_Y] > stroke), "no cylinder end stop"
    assert np.any(np.abs(st[:, :, K.S_U]) >= par[:, R.LP_U_MAX]), "no coil voltage limit"
    assert np.any(np.abs(st[:, :, K.S_E]) > par[:, R.LP_E_MAX]), "no carriage stop"
    assert np.any(np.abs(st[:, :, K.S_X]) > par[:, R.LP_X_LIM]), "no spool stop"
    relief = par[:, R.LP_P_RELIEF]
    assert np.any(st[:, :, K.S_PA] > relief) or np.any(st[:, :, K.S_PB] > relief), "no relief valve"


def test_kernel_matches_bc97102_bit_for_bit_at_40_substeps():
    p = IEHAParams().replace(n_sub=40)
    _run_side_by_side([p] * 4, seed=7, record_every=3)


def test_kernel_matches_bc97102_bit_for_bit_at_rest():
    """Setpoint exactly 0 and NEUTRAL after a move: the flush-to-zero path of decaying states."""
    p = IEHAParams()
    pl = Plant([p, p, p])
    st, rp = pl._st.copy(), pl._rp.copy()
    fx = np.zeros(3)
    for k in range(1200):
        mode = np.array([1, 1, 1] if k < 200 else [1, 0, 2], dtype=np.int64)
        sp = np.full(3, 1e-6) if k < 200 else np.zeros(3)
        pl.step(mode, sp, fx)
        R.step_kernel(pl._par, pl._lti, st, rp, mode, sp, fx, pl._leak, pl._supf, pl._stuck, pl.n_sub, pl.dt,
                      np.zeros((1, 1, R.NR)), False)  # fmt: skip
        assert np.array_equal(_bits(pl._st), _bits(st)), f"tick {k}"
    assert np.any(st[:, [K.S_X, K.S_XD, K.S_I]] == 0.0)  # flushed to zero
