"""The fixed-step model against the independent full-order scipy reference (Radau, rtol 1e-8).

Tolerances are the issue's: Y within 1 % of the displacement, E within 2 % of E_max, peak ΔP within 5 %.
"""

from __future__ import annotations

import numpy as np
import pytest
import reference_model as ref_model

from firmware_model.plant import simulate
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode

pytestmark = pytest.mark.slow


def _compare(run: dict, ref: dict, p: IEHAParams) -> dict[str, float]:
    y, e = run["Y"][:, 0], run["E"][:, 0]
    dp = run["P_A"][:, 0] - run["P_B"][:, 0]
    dp_ref = ref["P_A"] - ref["P_B"]
    motion = np.ptp(ref["Y"])
    return {
        "Y": np.max(np.abs(y - ref["Y"])) / motion,
        "E": np.max(np.abs(e - ref["E"])) / p.E_max,
        "dP": abs(np.max(np.abs(dp)) - np.max(np.abs(dp_ref))) / np.max(np.abs(dp_ref)),
    }


def _check(err: dict[str, float]) -> None:
    assert err["Y"] < 0.01, err
    assert err["E"] < 0.02, err
    assert err["dP"] < 0.05, err


def test_step_matches_reference(params, step_run):
    t = step_run["t"]
    ref = ref_model.solve(params, t[-1], lambda _t: params.E_max, t_eval=t)
    err = _compare(step_run, ref, params)
    _check(err)
    # the comparison is meaningful: the piston really moved and the pressure really peaked
    assert np.ptp(ref["Y"]) > 0.5 * 0.5 * params.q_eq5 / params.S_c * t[-1]
    assert np.max(ref["P_A"] - ref["P_B"]) > 1e5


def test_sine_matches_reference(params):
    f, amp, T = 10.0, 0.8 * params.E_max, 0.1
    x_tick = lambda t: amp * np.sin(2 * np.pi * f * (np.floor(t / params.dt + 1e-9) * params.dt))  # noqa: E731
    run = simulate(params, round(T / params.dt), DriveMode.SPOOL_POSITION, lambda k, t: x_tick(t))
    ref = ref_model.solve(params, T, x_tick, t_eval=run["t"], zoh=True)
    _check(_compare(run, ref, params))
    assert np.min(ref["E"]) < -0.5 * amp  # E really reversed


def test_constant_external_force_matches_reference(params):
    F, T = 40.0, 0.3
    run = simulate(params, round(T / params.dt), DriveMode.SPOOL_POSITION, params.E_max, F)
    ref = ref_model.solve(params, T, lambda _t: params.E_max, lambda _t: F, t_eval=run["t"])
    _check(_compare(run, ref, params))
    # steady ΔP carries the load: S_c ΔP ≈ F + friction
    assert (ref["P_A"][-1] - ref["P_B"][-1]) * params.S_c > F
