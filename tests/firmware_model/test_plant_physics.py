"""Physics checks of the plant; every expectation is computed from the equations and the parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model.friction import friction
from firmware_model.plant import Plant, simulate
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode


def _window(run: dict, t0: float, t1: float) -> np.ndarray:
    t = run["t"]
    return (t >= t0) & (t < t1)


def test_convergence_halving_the_internal_step(params):
    T = 0.3
    runs = [
        simulate(params.replace(n_sub=ns), round(T / params.dt), DriveMode.SPOOL_POSITION, params.E_max)
        for ns in (params.n_sub, 2 * params.n_sub)
    ]
    coarse, fine = runs[0], {k: v[::2] for k, v in runs[1].items()}  # common time grid
    assert np.allclose(coarse["t"], fine["t"])
    motion = np.ptp(fine["Y"])
    dY = np.max(np.abs(coarse["Y"] - fine["Y"]))
    peak = [np.max(r["P_A"] - r["P_B"]) for r in (coarse, fine)]
    assert dY < 1e-3 * motion
    assert abs(peak[0] - peak[1]) < 0.01 * peak[1]


def test_mean_pump_flow_is_eq5_with_rev_per_s(params, step_run):
    rev = 2 * math.pi / params.omega
    m = _window(step_run, 0.1, 0.1 + 10 * rev)  # whole revolutions once E has settled
    E = np.mean(step_run["E"][m, 0])
    q_eq5 = 2 * params.N * E * params.S_p * params.omega / (2 * math.pi)
    assert np.mean(step_run["Q_pump"][m, 0]) == pytest.approx(q_eq5, rel=0.01)
    # and not the rad/s reading of eq. 5, which is 2π larger
    assert np.mean(step_run["Q_pump"][m, 0]) < 0.2 * 2 * params.N * E * params.S_p * params.omega


def test_flow_ripple_fundamental_is_N_times_rotation(params, step_run):
    m = _window(step_run, 0.1, 0.4)
    q = step_run["Q_pump"][m, 0]
    h = params.dt / params.n_sub
    spec = np.abs(np.fft.rfft(q - q.mean()))
    freqs = np.fft.rfftfreq(q.size, h)
    f_expected = params.N * params.omega / (2 * math.pi)
    assert abs(freqs[np.argmax(spec)] - f_expected) <= freqs[1]
    ripple = np.ptp(q) / q.mean()
    assert 0.001 < ripple < 0.2  # present, and a ripple rather than pulsation


def test_mass_conservation_with_cavitation():
    p = IEHAParams(C_in=0.0, C_ex=0.0)  # leak-free: chamber A only exchanges oil with the pump
    plant = Plant(p)
    Y0 = plant.state.Y[0]
    pumped = 0.0
    saw_void = False
    worst = 0.0
    for _ in range(300):
        plant.step(DriveMode.SPOOL_POSITION, p.E_max, 0.0)
        s = plant.state
        pumped += s.Q_pump[0] * p.dt
        V_A = p.V_dA + p.S_c * s.Y[0]
        stored = p.S_c * (s.Y[0] - Y0) + V_A * max(s.P_A[0], 0.0) / p.beta - s.void_A[0]
        stored += V_A * min(s.P_A[0], 0.0) / p.beta  # the oil expanded below reservoir pressure
        worst = max(worst, abs(pumped - stored))
        saw_void |= s.void_A[0] > 0.0
    assert saw_void, "the step should cavitate chamber A (the physics-notes trap); the test covers it"
    assert worst < 0.005 * pumped


def test_pressure_never_below_cavitation_pressure(params, step_run):
    p_v = params.p_vap - params.p_atm
    assert step_run["P_A"].min() >= p_v
    assert step_run["P_B"].min() >= p_v


@pytest.mark.parametrize("frac", [0.5, -0.7, 0.3, 1.0])
def test_E_settles_on_X(params, frac):
    run = simulate(params, 60, DriveMode.SPOOL_POSITION, frac * params.E_max)
    X, E = run["X"][-1, 0], run["E"][-1, 0]
    assert pytest.approx(frac * params.E_max, rel=1e-3) == X
    assert abs(E - X) < 0.01 * abs(X)


def test_delta_p_returns_to_friction_and_velocity_to_eq5(params, step_run):
    dP = step_run["P_A"][:, 0] - step_run["P_B"][:, 0]
    m = _window(step_run, 0.4, 0.5)
    v = np.mean(step_run["Ydot"][m, 0])
    dP_ss = np.mean(dP[m])
    f_fric, _ = friction(v, params.F_c, params.F_s, params.v_s, params.v_t, params.b_v)
    assert dP_ss * params.S_c == pytest.approx(f_fric, rel=0.02)  # only friction remains
    assert dP_ss < 0.15 * dP.max()
    # steady velocity: eq. 5 flow minus the leakage at the steady pressures, over S_c
    E = np.mean(step_run["E"][m, 0])
    q = 2 * params.N * E * params.S_p * params.omega / (2 * math.pi)
    PA, PB = np.mean(step_run["P_A"][m, 0]), np.mean(step_run["P_B"][m, 0])
    leak = params.C_in * (PA - PB) + params.C_ex * PA
    assert v == pytest.approx((q - leak) / params.S_c, rel=0.01)


def test_end_stop_holds_and_relief_bounds_pressure(params):
    p = params.replace(Y0=params.stroke - 2e-3)
    plant = Plant(p)
    peak_y = 0.0
    peak_p = 0.0
    for _ in range(400):
        plant.step(DriveMode.SPOOL_POSITION, p.E_max, 0.0)
        peak_y = max(peak_y, plant.state.Y[0])
        peak_p = max(peak_p, plant.state.P_A[0])
    s = plant.state
    assert s.Y[0] > p.stroke and peak_y - p.stroke < 1e-3  # on the stop, penalty penetration small
    # static balance on the stop: S_c ΔP = k_stop × penetration (+ friction at rest ≈ 0)
    assert p.S_c * (s.P_A[0] - s.P_B[0]) == pytest.approx(p.k_stop * (s.Y[0] - p.stroke), rel=0.02)
    # the relief valve carries the pump flow: P_A − P_relief ≈ Q / G_relief
    assert s.P_A[0] == pytest.approx(p.P_relief + s.Q_pump[0] / p.G_relief, rel=0.01)
    assert peak_p < p.P_relief * 1.05


def test_distributor_lag_delays_the_reversal(params):
    tau = 5e-3

    def reversal(p: IEHAParams) -> dict:
        sched = np.array([[p.E_max]] * 100 + [[-p.E_max]] * 100)
        return simulate(p, 200, DriveMode.SPOOL_POSITION, sched)

    runs = [reversal(params), reversal(params.replace(tau_d=tau))]
    after = runs[0]["t"] > 0.1
    t_cross = [r["t"][np.argmax(after & (r["Ydot"][:, 0] < 0))] for r in runs]
    assert t_cross[1] > t_cross[0] + 0.5e-3  # the motion reverses later
    # while B's return is still open part of the pump flow goes to the reservoir: less volume reversed,
    # at most the pump flow over the switching time
    lost = (runs[1]["Y"][-1, 0] - runs[0]["Y"][-1, 0]) * params.S_c
    assert 0 < lost < params.q_eq5 * tau


_NOJIT_SCRIPT = """
import json
from firmware_model.plant_params import IEHAParams
from firmware_model.plant import Plant
from firmware_model.types import DriveMode
p = IEHAParams()
pl = Plant([p, p.replace(C_in=1e-12)])
for k in range(25):
    pl.step([DriveMode.SPOOL_POSITION, DriveMode.COIL_CURRENT], [p.E_max, 0.2], [0.0, 10.0])
s = pl.state
print(json.dumps({k: getattr(s, k).tolist() for k in ("Y", "E", "P_A", "P_B", "X", "i_coil", "Q_pump")}))
"""


def test_same_code_runs_without_jit(params, run_without_jit):
    nojit = run_without_jit(_NOJIT_SCRIPT)
    pl = Plant([params, params.replace(C_in=1e-12)])
    for _ in range(25):
        pl.step([DriveMode.SPOOL_POSITION, DriveMode.COIL_CURRENT], [params.E_max, 0.2], [0.0, 10.0])
    for k, v in nojit.items():
        assert np.allclose(getattr(pl.state, k), v, rtol=1e-9, atol=1e-12), k
