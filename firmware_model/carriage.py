"""Micro-valve -> carriage: the hydro-mechanical follower that makes the eccentricity E follow X (eqs. 7-11).

The spool (position X) and the carriage (position E) form a four-edge valve of opening s = X − E and annular
width 2πR s (eq. 8): for s > 0 jack CH_e1 is fed from P_s and CH_e2 drained, and vice versa, so the carriage
moves until s = 0. Each edge also has a leakage opening x_lk, which centres both jack pressures at P_s/2 at
null — the P_s/2 of eq. 11, where ξ is half the jacks' load pressure. Edge flow: the smooth laminar–turbulent
orifice ``orifice`` (eqs. 9-10 in the turbulent limit). Jack chambers (volume v_e each) are compressible:
v_e/β dP_e1/dt = Q_1 − S_e Ė, v_e/β dP_e2/dt = Q_2 + S_e Ė; carriage m_e Ë = S_e (P_e1 − P_e2) − b_e Ė
(+ penalty stops at ±E_max).

Numerics: the chamber capacitance v_e/β ≈ 1e-16 m³/Pa gives µs time constants, the carriage on its oil
springs rings at ~12 kHz near null. ``follower_step`` advances (P_e1, P_e2, E, Ė) with ROS2 (Verwer's
second-order, L-stable Rosenbrock-W method, γ = 1 + 1/√2): two linear solves with (I − γhJ), eliminated in
closed form. L-stability puts the µs chamber transients on their quasi-static values; second order keeps the
~0.7 ms follower motion accurate at the 25 µs sub-step.
"""

from __future__ import annotations

import math

from numba import njit

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)


@njit(cache=True, inline="always")
def orifice(w, pcr, dp, k_geo):
    """Annular orifice of opening w (area 2πR w), smooth through Δp = 0 (Simscape-like).

    q = C_d A √(2/ρ) Δp / (Δp² + p_cr²)^¼: turbulent (eq. 9-10) for |Δp| >> p_cr, laminar (∝ Δp) below.
    p_cr = (ρ/2)(Re_cr ν / (C_d D_h))² with D_h = 2w, i.e. ``pcr`` = c_pcr / w² (``transition_pressure``),
    c_pcr = (ρ/2)(Re_cr ν/(2C_d))². ``k_geo`` = C_d 2πR √(2/ρ). Returns q, ∂q/∂Δp (> 0), ∂q/∂w.
    """
    pcr2 = pcr * pcr
    s = dp * dp + pcr2
    s14 = math.sqrt(math.sqrt(s))
    q = k_geo * w * dp / s14
    dq_dp = k_geo * w * (0.5 * dp * dp + pcr2) / (s * s14)
    dq_dw = (q / w) * (s + pcr2) / s
    return q, dq_dp, dq_dw


@njit(cache=True, inline="always")
def transition_pressure(w, c_pcr):
    """p_cr = c_pcr / w² of an opening w (see ``orifice``)."""
    return c_pcr / (w * w)


@njit(cache=True, inline="always")
def follower_consts(S_e, m_e, x_lk, b_e, k_se, c_se, c_pcr):
    """The follower's per-tick constants, computed once instead of in every sub-step (same expressions, so
    the same bits): (J41 = S_e/m_e, J43 off / on the stops, J44 off / on the stops, p_cr of the leakage
    opening x_lk — one edge of each pair always sits at exactly x_lk)."""
    return (
        S_e / m_e,
        -0.0 / m_e,
        -k_se / m_e,
        -(b_e + 0.0) / m_e,
        -(b_e + c_se) / m_e,
        transition_pressure(x_lk, c_pcr),
    )


@njit(cache=True, inline="always")
def follower_rhs(Pe1, Pe2, E, Ed, X, P_s, S_e, m_e, E_max, stiff, x_lk, b_e, k_se, c_se, k_geo, c_pcr, fc):
    """Time derivatives of (P_e1, P_e2, E, Ė) and the Jacobian entries the ROS2 solve needs.

    ``stiff`` = β / v_e, ``fc`` = ``follower_consts(...)``. Returns (F1, F2, F3, F4, J11, J13, J14, J22,
    J23, J24, J43, J44); the remaining entries are J41 = S_e/m_e, J42 = −S_e/m_e, J34 = 1.
    """
    s_op = X - E
    if s_op > 0.0:
        w_p, w_n, dwp, dwn = s_op + x_lk, x_lk, 1.0, 0.0
        pcr_p, pcr_n = transition_pressure(w_p, c_pcr), fc[5]
    else:
        w_p, w_n, dwp, dwn = x_lk, x_lk - s_op, 0.0, -1.0
        pcr_p, pcr_n = fc[5], transition_pressure(w_n, c_pcr)
    q1s, g1s, d1s = orifice(w_p, pcr_p, P_s - Pe1, k_geo)
    q1t, g1t, d1t = orifice(w_n, pcr_n, Pe1, k_geo)
    q2s, g2s, d2s = orifice(w_n, pcr_n, P_s - Pe2, k_geo)
    q2t, g2t, d2t = orifice(w_p, pcr_p, Pe2, k_geo)
    a1 = d1s * dwp - d1t * dwn  # ∂Q1/∂s
    a2 = d2s * dwn - d2t * dwp
    J43 = fc[1]
    J44 = fc[3]
    fE = 0.0
    if E_max < E:
        J43, J44 = fc[2], fc[4]
        fE = -k_se * (E - E_max) - c_se * Ed
    elif -E_max > E:
        J43, J44 = fc[2], fc[4]
        fE = -k_se * (E + E_max) - c_se * Ed
    F1 = stiff * (q1s - q1t - S_e * Ed)
    F2 = stiff * (q2s - q2t + S_e * Ed)
    F4 = (S_e * (Pe1 - Pe2) - b_e * Ed + fE) / m_e
    return (
        F1,
        F2,
        Ed,
        F4,
        -stiff * (g1s + g1t),
        -stiff * a1,
        -stiff * S_e,
        -stiff * (g2s + g2t),
        -stiff * a2,
        stiff * S_e,
        J43,
        J44,
    )


@njit(cache=True, inline="always")
def _solve(F1, F2, F3, F4, J11, J13, J14, J22, J23, J24, J41, J42, J43, J44, g):
    """(I − gJ) k = F for the follower's sparsity pattern, in closed form."""
    A1 = (F1 + g * J13 * F3) / (1.0 - g * J11)
    B1 = g * (J13 * g + J14) / (1.0 - g * J11)
    A2 = (F2 + g * J23 * F3) / (1.0 - g * J22)
    B2 = g * (J23 * g + J24) / (1.0 - g * J22)
    k4 = (F4 + g * (J41 * A1 + J42 * A2 + J43 * F3)) / (
        1.0 - g * J44 - g * (J41 * B1 + J42 * B2) - g * g * J43
    )
    return A1 + B1 * k4, A2 + B2 * k4, F3 + g * k4, k4


@njit(cache=True, inline="always")
def follower_step(
    Pe1, Pe2, E, Ed, X0, X1, h, P_s, S_e, m_e, E_max, stiff, x_lk, b_e, k_se, c_se, k_geo, c_pcr, fc
):
    """One ROS2 step of (P_e1, P_e2, E, Ė) with the spool at X0 (start) and X1 (end of the step).

    ``fc`` = ``follower_consts(S_e, m_e, x_lk, b_e, k_se, c_se, c_pcr)``, once per tick.
    """
    F1, F2, F3, F4, J11, J13, J14, J22, J23, J24, J43, J44 = follower_rhs(
        Pe1, Pe2, E, Ed, X0, P_s, S_e, m_e, E_max, stiff, x_lk, b_e, k_se, c_se, k_geo, c_pcr, fc
    )
    J41 = fc[0]
    g = GAMMA * h
    k1a, k1b, k1c, k1d = _solve(F1, F2, F3, F4, J11, J13, J14, J22, J23, J24, J41, -J41, J43, J44, g)
    G1, G2, G3, G4, _, _, _, _, _, _, _, _ = follower_rhs(
        Pe1 + h * k1a,
        Pe2 + h * k1b,
        E + h * k1c,
        Ed + h * k1d,
        X1,
        P_s,
        S_e,
        m_e,
        E_max,
        stiff,
        x_lk,
        b_e,
        k_se,
        c_se,
        k_geo,
        c_pcr,
        fc,
    )
    k2a, k2b, k2c, k2d = _solve(
        G1 - 2.0 * k1a,
        G2 - 2.0 * k1b,
        G3 - 2.0 * k1c,
        G4 - 2.0 * k1d,
        J11,
        J13,
        J14,
        J22,
        J23,
        J24,
        J41,
        -J41,
        J43,
        J44,
        g,
    )
    return (
        Pe1 + h * (1.5 * k1a + 0.5 * k2a),
        Pe2 + h * (1.5 * k1b + 0.5 * k2b),
        E + h * (1.5 * k1c + 0.5 * k2c),
        Ed + h * (1.5 * k1d + 0.5 * k2d),
    )
