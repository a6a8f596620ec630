"""Independent full-order reference of the IEHA equations, solved with scipy's implicit Radau/BDF.

Written separately from ``firmware_model/_kernel.py`` on purpose: continuous time everywhere, the carriage
jack chambers compressible (dP/dt = β/v_e (Q − S_e Ė), the ~1 µs mode resolved, not assumed quasi-static),
the inner loop as a continuous PD + PI, the pump as the sum of the instantaneous piston velocities of eq. 14
plus the ∂r/∂E·Ė term (not as displaced volumes per step), time-varying inputs evaluated exactly.
Shares with the model only the physics choices written in the paper / parameter file: the orifice law,
the cavitation-as-void chamber law (P = β(W − V)/V, floor p_v) and the friction law.
Only the ideal distributor (tau_d = 0) and a constant leak/supply factor of 1 are supported.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from scipy.integrate import solve_ivp

from firmware_model.plant_params import IEHAParams

NAMES = ("i", "zi", "X", "Xd", "Pe1", "Pe2", "E", "Ed", "Y", "Yd", "WA", "WB")
IDX = {k: j for j, k in enumerate(NAMES)}


def _q(w: float, dp: float, p: IEHAParams) -> float:
    """Annular orifice, area 2π r_v w, smooth laminar–turbulent law, p_cr from Re_cr and D_h = 2w."""
    area = 2.0 * math.pi * p.r_v * w
    p_cr = 0.5 * p.rho * (p.Re_cr * p.nu / (p.C_d * 2.0 * w)) ** 2
    return p.C_d * area * math.sqrt(2.0 / p.rho) * dp / (dp * dp + p_cr * p_cr) ** 0.25


def _pressure(w: float, v: float, p: IEHAParams) -> float:
    p_v = p.p_vap - p.p_atm
    return max(p.beta * (w - v) / v, p_v)


def initial_state(p: IEHAParams) -> np.ndarray:
    y = np.zeros(len(NAMES))
    y[IDX["Pe1"]] = y[IDX["Pe2"]] = 0.5 * p.P_s
    y[IDX["Y"]] = p.Y0
    y[IDX["WA"]] = p.V_dA + p.S_c * p.Y0
    y[IDX["WB"]] = p.V_dB + p.S_c * (p.stroke - p.Y0)
    return y


def make_rhs(p: IEHAParams, x_ref: Callable[[float], float], f_ext: Callable[[float], float]):
    if p.tau_d != 0.0:
        raise ValueError("reference supports the ideal distributor only")
    L = p.stroke
    phis = [2.0 * math.pi * k / p.N for k in range(p.N)]
    fill = min(1.0, max(0.0, p.P_rp / p.p_fill))

    def rhs(t: float, y: np.ndarray) -> np.ndarray:
        i, zi, X, Xd, Pe1, Pe2, E, Ed, Y, Yd, WA, WB = y
        dy = np.empty_like(y)
        # inner loop (continuous PD on X with spring feed-forward, PI on the current)
        xr = min(p.X_lim, max(-p.X_lim, x_ref(t)))
        i_star = p.k_s * xr / p.K_f + p.K_px * (xr - X) - p.K_dx * Xd
        i_star = min(p.i_max, max(-p.i_max, i_star))
        u = p.K_pi * (i_star - i) + p.K_ii * zi
        sat = abs(u) > p.u_max
        u = min(p.u_max, max(-p.u_max, u))
        dy[1] = 0.0 if sat else i_star - i
        dy[0] = (u - p.R_coil * i - p.K_f * Xd) / p.L_coil
        f_stop_s = 0.0
        if p.X_lim < X:
            f_stop_s = -p.k_stop_s * (X - p.X_lim)
        elif -p.X_lim > X:
            f_stop_s = -p.k_stop_s * (X + p.X_lim)
        dy[2] = Xd
        dy[3] = (p.K_f * i - p.k_s * X - p.b_s * Xd + f_stop_s) / p.m_s
        # four-edge follower valve, compressible jack chambers (eqs. 8-11)
        s = X - E
        w_a = max(s, 0.0) + p.x_lk  # supply->CH_e1 and CH_e2->tank
        w_b = max(-s, 0.0) + p.x_lk  # CH_e1->tank and supply->CH_e2
        Q1 = _q(w_a, p.P_s - Pe1, p) - _q(w_b, Pe1, p)
        Q2 = _q(w_b, p.P_s - Pe2, p) - _q(w_a, Pe2, p)
        dy[4] = p.beta / p.v_e * (Q1 - p.S_e * Ed)
        dy[5] = p.beta / p.v_e * (Q2 + p.S_e * Ed)
        f_stop_e = 0.0
        if p.E_max < E:
            f_stop_e = -p.k_stop_e * (E - p.E_max) - p.c_stop_e * Ed
        elif -p.E_max > E:
            f_stop_e = -p.k_stop_e * (E + p.E_max) - p.c_stop_e * Ed
        dy[6] = Ed
        dy[7] = (p.S_e * (Pe1 - Pe2) - p.b_e * Ed + f_stop_e) / p.m_e
        # pump: instantaneous piston velocities (eq. 14 and the ∂r/∂E term), ports split at the dead centres
        th = p.theta0 + p.omega * t
        q_port1 = q_port2 = 0.0
        for ph in phis:
            c, sn = math.cos(th + ph), math.sin(th + ph)
            root = math.sqrt(p.R_b**2 - E * E * sn * sn)
            r_dot = p.omega * (E * sn - E * E * sn * c / root) + Ed * (-c - E * sn * sn / root)
            if sn < 0.0:
                q_port2 -= p.S_p * r_dot
            else:
                q_port1 -= p.S_p * r_dot
        qA = fill * q_port2 if E >= 0.0 else 0.0
        qB = fill * q_port1 if E < 0.0 else 0.0
        d = min(1.0, max(-1.0, E / p.E_dist))
        VA = p.V_dA + p.S_c * Y
        VB = p.V_dB + p.S_c * (L - Y)
        PA = _pressure(WA, VA, p)
        PB = _pressure(WB, VB, p)
        relief_A = p.G_relief * max(PA - p.P_relief, 0.0)
        relief_B = p.G_relief * max(PB - p.P_relief, 0.0)
        dy[10] = qA - p.G_d * max(-d, 0.0) * PA - p.C_in * (PA - PB) - p.C_ex * PA - relief_A
        dy[11] = qB - p.G_d * max(d, 0.0) * PB + p.C_in * (PA - PB) - p.C_ex * PB - relief_B
        ff = (p.F_c + (p.F_s - p.F_c) * math.exp(-((Yd / p.v_s) ** 2))) * math.tanh(Yd / p.v_t) + p.b_v * Yd
        f_stop = 0.0
        if Y > L:
            f_stop = -p.k_stop * (Y - L) - p.c_stop * Yd
        elif Y < 0.0:
            f_stop = -p.k_stop * Y - p.c_stop * Yd
        dy[8] = Yd
        dy[9] = (p.S_c * (PA - PB) - ff + f_stop - f_ext(t)) / p.m
        return dy

    return rhs


def solve(
    p: IEHAParams,
    t_end: float,
    x_ref: Callable[[float], float],
    f_ext: Callable[[float], float] = lambda t: 0.0,
    t_eval: np.ndarray | None = None,
    rtol: float = 1e-8,
    method: str = "Radau",
    zoh: bool = False,
) -> dict[str, np.ndarray]:
    """Integrate from the model's initial state; returns t, every state, P_A and P_B at ``t_eval``.

    ``zoh=True``: the inputs are held over each device tick (as ``Plant.step`` holds its setpoint), and the
    solve restarts at every tick boundary instead of making the step-size control hunt the discontinuities.
    """
    atol = np.array([1e-9, 1e-13, 1e-13, 1e-10, 1e-3, 1e-3, 1e-13, 1e-10, 1e-13, 1e-11, 1e-18, 1e-18])
    t_eval = np.asarray(t_eval) if t_eval is not None else np.linspace(0.0, t_end, 1001)
    if zoh:
        n_ticks = round(t_end / p.dt)
        edges = p.dt * np.arange(n_ticks + 1)
    else:
        edges = np.array([0.0, t_end])
    y0 = initial_state(p)
    ts, ys, nfev = [], [], 0
    for k in range(len(edges) - 1):
        t0, t1 = edges[k], edges[k + 1]
        if zoh:
            xr, fe = x_ref(t0), f_ext(t0)
            rhs = make_rhs(p, lambda t, xr=xr: xr, lambda t, fe=fe: fe)
        else:
            rhs = make_rhs(p, x_ref, f_ext)
        last = k == len(edges) - 2
        sel = t_eval[(t_eval >= t0) & ((t_eval < t1) | (last & (t_eval <= t1)))]
        sol = solve_ivp(rhs, (t0, t1), y0, method=method, rtol=rtol, atol=atol, dense_output=True)
        if not sol.success:
            raise RuntimeError(f"reference solve failed at t = {t0}: {sol.message}")
        nfev += sol.nfev
        ts.append(sel)
        ys.append(sol.sol(sel) if len(sel) else np.zeros((len(y0), 0)))
        y0 = sol.y[:, -1]
    t = np.concatenate(ts)
    y = np.concatenate(ys, axis=1)
    out = {"t": t, "nfev": np.array(nfev)}
    for name, j in IDX.items():
        out[name] = y[j]
    L = p.stroke
    out["P_A"] = np.array([_pressure(w, p.V_dA + p.S_c * yy, p) for w, yy in zip(y[10], y[8], strict=True)])
    out["P_B"] = np.array(
        [_pressure(w, p.V_dB + p.S_c * (L - yy), p) for w, yy in zip(y[11], y[8], strict=True)]
    )
    return out
