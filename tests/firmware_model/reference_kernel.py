"""Frozen copy of the plant kernel as released in bc97102 (firmware_model/_kernel.py and the component
functions it inlines: friction, coil, carriage, pump, distributor, cylinder), in one file, compiled the same way.

Why: tests/firmware_model/test_kernel_bit_identity.py steps the current kernel and this one side by side and
asserts bit-equal states; benchmarks/model_step.py times both in one run. Do not edit (regenerate from
``git show bc97102:firmware_model/...`` if ever needed). Parameter indices are frozen here too (LP_*).
"""

# ruff: noqa: E501

from __future__ import annotations

import math

import numpy as np
from numba import njit

GAMMA = 1.0 + 1.0 / math.sqrt(2.0)

LP_P_S = 0
LP_R_V = 1
LP_S_E = 2
LP_M_E = 3
LP_E_MAX = 4
LP_V_E = 5
LP_BETA = 6
LP_C_D = 7
LP_RHO = 8
LP_P_RP = 9
LP_OMEGA = 10
LP_N_P = 11
LP_S_P = 12
LP_R_B = 13
LP_M = 14
LP_S_C = 15
LP_STROKE = 16
LP_NU = 17
LP_RE_CR = 18
LP_P_V = 19
LP_K_F = 20
LP_R_COIL = 21
LP_L_COIL = 22
LP_M_S = 23
LP_K_S = 24
LP_B_S = 25
LP_X_LIM = 26
LP_K_STOP_S = 27
LP_U_MAX = 28
LP_I_MAX = 29
LP_K_PX = 30
LP_K_DX = 31
LP_K_IX = 32
LP_K_PI = 33
LP_K_II = 34
LP_X_LK = 35
LP_B_E = 36
LP_K_STOP_E = 37
LP_C_STOP_E = 38
LP_P_FILL = 39
LP_C_LP = 40
LP_E_DIST = 41
LP_G_D = 42
LP_TAU_D = 43
LP_V_DA = 44
LP_V_DB = 45
LP_C_IN = 46
LP_C_EX = 47
LP_F_C = 48
LP_F_S = 49
LP_V_S = 50
LP_V_T = 51
LP_B_V = 52
LP_K_STOP = 53
LP_C_STOP = 54
LP_P_RELIEF = 55
LP_G_RELIEF = 56
S_I, S_ZI, S_ZX, S_X, S_XD, S_U, S_PE1, S_PE2, S_E, S_ED = range(10)
S_TH, S_DIST, S_Y, S_YD, S_WA, S_WB, S_PA, S_PB, S_QP, S_PSUP = range(10, 20)
S_VOIDA, S_VOIDB, S_VPA, S_VPB, S_IREF, S_XREF = range(20, 26)
NS = 26
NR = 13  # recorded columns per sub-step (_kernel.REC_NAMES)
NEUTRAL, SPOOL_POSITION, COIL_CURRENT = 0, 1, 2
FTZ = 1e-100


@njit(cache=True)
def friction(v, F_c, F_s, v_s, v_t, b_v):
    """Friction force opposing v, and dF/dv.

    Fast paths that change nothing at float64 precision: tanh(x) is exactly ±1.0 for |x| > 20, and the
    Stribeck term exp(−x²) < 2e-22 for x² > 50 is far below one ulp of F_c.
    """
    x = v / v_t
    if x > 20.0:
        tv, sech2 = 1.0, 0.0
    elif x < -20.0:
        tv, sech2 = -1.0, 0.0
    else:
        tv = math.tanh(x)
        sech2 = 1.0 - tv * tv
    z = (v / v_s) ** 2
    ev = math.exp(-z) if z < 50.0 else 0.0
    f_sl = F_c + (F_s - F_c) * ev
    f = f_sl * tv + b_v * v
    df = f_sl * sech2 / v_t - (F_s - F_c) * ev * 2.0 * v / (v_s * v_s) * tv + b_v
    return f, df


@njit(cache=True)
def fallback_step(i, zi, zx, X, Xd, md, ref, h, stuck, p):
    """One sub-step with limits: explicit position loop, implicit current loop + coil, implicit spool.

    ``ref`` is X* (position modes) or i* (COIL_CURRENT, md = 2), already clipped; ``p`` the parameter row.
    Returns (i, zi, zx, X, Ẋ, u, i*).
    """
    K_f, R_c, L_c, m_s, k_s, b_s = p[LP_K_F], p[LP_R_COIL], p[LP_L_COIL], p[LP_M_S], p[LP_K_S], p[LP_B_S]
    X_lim, k_ss, u_max, i_max = p[LP_X_LIM], p[LP_K_STOP_S], p[LP_U_MAX], p[LP_I_MAX]
    K_ix, K_pi, K_ii = p[LP_K_IX], p[LP_K_PI], p[LP_K_II]
    if md == 2:
        istar = ref
        zx = 0.0
    else:
        ex = ref - X
        if K_ix > 0.0:
            zx += h * ex
            zlim = i_max / K_ix
            zx = min(zlim, max(-zlim, zx))
        istar = k_s * ref / K_f + p[LP_K_PX] * ex + K_ix * zx - p[LP_K_DX] * Xd
        istar = min(i_max, max(-i_max, istar))
    den_i = L_c / h + K_pi + K_ii * h + R_c
    i1 = (L_c * i / h + K_pi * istar + K_ii * (zi + h * istar) - K_f * Xd) / den_i
    u = K_pi * (istar - i1) + K_ii * (zi + h * (istar - i1))
    if u > u_max or u < -u_max:
        u = u_max if u > 0.0 else -u_max
        i1 = (L_c * i / h + u - K_f * Xd) / (L_c / h + R_c)
    else:
        zi += h * (istar - i1)
    if stuck:
        Xd = 0.0
    else:
        fs = K_f * i1 - k_s * X
        kk = k_s
        if X_lim < X:
            fs -= k_ss * (X - X_lim)
            kk += k_ss
        elif -X_lim > X:
            fs -= k_ss * (X + X_lim)
            kk += k_ss
        Xd = (m_s * Xd + h * fs) / (m_s + h * b_s + h * h * kk)
        X += h * Xd
    return i1, zi, zx, X, Xd, u, istar


@njit(cache=True)
def orifice(w, dp, k_geo, c_pcr):
    """Annular orifice of opening w (area 2πR w), smooth through Δp = 0 (Simscape-like).

    q = C_d A √(2/ρ) Δp / (Δp² + p_cr²)^¼: turbulent (eq. 9-10) for |Δp| >> p_cr, laminar (∝ Δp) below.
    p_cr = (ρ/2)(Re_cr ν / (C_d D_h))² with D_h = 2w, i.e. p_cr = c_pcr / w², c_pcr = (ρ/2)(Re_cr ν/(2C_d))².
    ``k_geo`` = C_d 2πR √(2/ρ). Returns q, ∂q/∂Δp (> 0), ∂q/∂w.
    """
    pcr = c_pcr / (w * w)
    pcr2 = pcr * pcr
    s = dp * dp + pcr2
    s14 = math.sqrt(math.sqrt(s))
    q = k_geo * w * dp / s14
    dq_dp = k_geo * w * (0.5 * dp * dp + pcr2) / (s * s14)
    dq_dw = (q / w) * (s + pcr2) / s
    return q, dq_dp, dq_dw


@njit(cache=True)
def follower_rhs(Pe1, Pe2, E, Ed, X, P_s, S_e, m_e, E_max, stiff, x_lk, b_e, k_se, c_se, k_geo, c_pcr):
    """Time derivatives of (P_e1, P_e2, E, Ė) and the Jacobian entries the ROS2 solve needs.

    ``stiff`` = β / v_e. Returns (F1, F2, F3, F4, J11, J13, J14, J22, J23, J24, J43, J44); the remaining
    entries are J41 = S_e/m_e, J42 = −S_e/m_e, J34 = 1.
    """
    s_op = X - E
    if s_op > 0.0:
        w_p, w_n, dwp, dwn = s_op + x_lk, x_lk, 1.0, 0.0
    else:
        w_p, w_n, dwp, dwn = x_lk, x_lk - s_op, 0.0, -1.0
    q1s, g1s, d1s = orifice(w_p, P_s - Pe1, k_geo, c_pcr)
    q1t, g1t, d1t = orifice(w_n, Pe1, k_geo, c_pcr)
    q2s, g2s, d2s = orifice(w_n, P_s - Pe2, k_geo, c_pcr)
    q2t, g2t, d2t = orifice(w_p, Pe2, k_geo, c_pcr)
    a1 = d1s * dwp - d1t * dwn  # ∂Q1/∂s
    a2 = d2s * dwn - d2t * dwp
    kE = 0.0
    cE = 0.0
    fE = 0.0
    if E_max < E:
        kE, cE = k_se, c_se
        fE = -k_se * (E - E_max) - c_se * Ed
    elif -E_max > E:
        kE, cE = k_se, c_se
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
        -kE / m_e,
        -(b_e + cE) / m_e,
    )


@njit(cache=True)
def _follower_solve(F1, F2, F3, F4, J11, J13, J14, J22, J23, J24, J41, J42, J43, J44, g):
    """(I − gJ) k = F for the follower's sparsity pattern, in closed form."""
    A1 = (F1 + g * J13 * F3) / (1.0 - g * J11)
    B1 = g * (J13 * g + J14) / (1.0 - g * J11)
    A2 = (F2 + g * J23 * F3) / (1.0 - g * J22)
    B2 = g * (J23 * g + J24) / (1.0 - g * J22)
    k4 = (F4 + g * (J41 * A1 + J42 * A2 + J43 * F3)) / (
        1.0 - g * J44 - g * (J41 * B1 + J42 * B2) - g * g * J43
    )
    return A1 + B1 * k4, A2 + B2 * k4, F3 + g * k4, k4


@njit(cache=True)
def follower_step(
    Pe1, Pe2, E, Ed, X0, X1, h, P_s, S_e, m_e, E_max, stiff, x_lk, b_e, k_se, c_se, k_geo, c_pcr
):
    """One ROS2 step of (P_e1, P_e2, E, Ė) with the spool at X0 (start) and X1 (end of the step)."""
    F1, F2, F3, F4, J11, J13, J14, J22, J23, J24, J43, J44 = follower_rhs(
        Pe1, Pe2, E, Ed, X0, P_s, S_e, m_e, E_max, stiff, x_lk, b_e, k_se, c_se, k_geo, c_pcr
    )
    J41 = S_e / m_e
    g = GAMMA * h
    k1a, k1b, k1c, k1d = _follower_solve(F1, F2, F3, F4, J11, J13, J14, J22, J23, J24, J41, -J41, J43, J44, g)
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
    )
    k2a, k2b, k2c, k2d = _follower_solve(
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


@njit(cache=True)
def piston_radius(c, s, e, rb):
    """r(θ, E) for cos θ = c, sin θ = s (eqs. 1-2; its time derivative is eq. 14)."""
    return -e * c + math.sqrt(rb * rb - e * e * s * s)


@njit(cache=True)
def pump_volumes(th, omega, h, E1, R_b, S_p, cph, sph, c_half, s_half, rp_row):
    """Volumes discharged through port 1 and port 2 while the rotor turns from th to th + ωh and E -> E1.

    ``rp_row`` holds each piston's r at the start and is updated in place. ``cph, sph``: cos/sin of the
    piston phases 2πk/N; ``c_half, s_half``: cos/sin of ωh/2.
    """
    cmid = math.cos(th + 0.5 * omega * h)
    smid = math.sin(th + 0.5 * omega * h)
    c1 = cmid * c_half - smid * s_half
    s1 = smid * c_half + cmid * s_half
    vol1 = 0.0
    vol2 = 0.0
    for k in range(cph.shape[0]):
        r1 = piston_radius(c1 * cph[k] - s1 * sph[k], s1 * cph[k] + c1 * sph[k], E1, R_b)
        dv = S_p * (r1 - rp_row[k])
        rp_row[k] = r1
        if smid * cph[k] + cmid * sph[k] < 0.0:  # mid-step angle in (π, 2π)
            vol2 -= dv
        else:
            vol1 -= dv
    return vol1, vol2


@njit(cache=True)
def distributor_step(d, E, E_dist, tau_d, h):
    """New distributor position in [−1, 1] after a sub-step h (implicit Euler for the optional lag)."""
    target = min(1.0, max(-1.0, E / E_dist))
    if tau_d > 0.0:
        return d + h / (tau_d + h) * (target - d)
    return target


@njit(cache=True)
def return_openings(d):
    """(φ_A, φ_B): fraction of the return-path conductance G_d open from chamber A / B to the reservoir."""
    return max(-d, 0.0), max(d, 0.0)


@njit(cache=True)
def chamber_pressure(w, v, beta, p_v):
    """(P, 1 if liquid else 0, void volume) of a chamber of volume v holding oil w."""
    p = beta * (w - v) / v
    if p < p_v:
        return p_v, 0.0, v * (1.0 + p_v / beta) - w
    return p, 1.0, 0.0


@njit(cache=True)
def volumes(Y, p):
    """Chamber volumes (A, B), kept positive even deep in an end-stop penalty."""
    return (
        max(p[LP_V_DA] + p[LP_S_C] * Y, 0.01 * p[LP_V_DA]),
        max(p[LP_V_DB] + p[LP_S_C] * (p[LP_STROKE] - Y), 0.01 * p[LP_V_DB]),
    )


@njit(cache=True)
def cylinder_rhs(WA, WB, Y, Yd, qA, qB, fx, phiA, phiB, lf, p):
    """Derivatives of (W_A, W_B, Y, Ẏ) and the Jacobian entries J11 J12 J13 J21 J22 J23 J41 J42 J43 J44."""
    beta, S_c, L, m, k_st, c_st = p[LP_BETA], p[LP_S_C], p[LP_STROKE], p[LP_M], p[LP_K_STOP], p[LP_C_STOP]
    VA, VB = volumes(Y, p)
    PA, kA, _ = chamber_pressure(WA, VA, beta, p[LP_P_V])
    PB, kB, _ = chamber_pressure(WB, VB, beta, p[LP_P_V])
    sA = kA * beta / VA  # ∂P_A/∂W_A
    sB = kB * beta / VB
    pAY = -kA * beta * WA * S_c / (VA * VA)  # ∂P_A/∂Y
    pBY = kB * beta * WB * S_c / (VB * VB)
    leak = lf * (p[LP_C_IN] + p[LP_C_EX])
    gAA = -(p[LP_G_D] * phiA + leak)
    gBB = -(p[LP_G_D] * phiB + leak)
    gX = lf * p[LP_C_IN]
    F1 = qA + gAA * PA + gX * PB
    F2 = qB + gX * PA + gBB * PB
    if p[LP_P_RELIEF] < PA:
        F1 -= p[LP_G_RELIEF] * (PA - p[LP_P_RELIEF])
        gAA -= p[LP_G_RELIEF]
    if p[LP_P_RELIEF] < PB:
        F2 -= p[LP_G_RELIEF] * (PB - p[LP_P_RELIEF])
        gBB -= p[LP_G_RELIEF]
    ff, dff = friction(Yd, p[LP_F_C], p[LP_F_S], p[LP_V_S], p[LP_V_T], p[LP_B_V])
    kY = 0.0
    cY = 0.0
    fY = 0.0
    if Y > L:
        kY, cY = k_st, c_st
        fY = -k_st * (Y - L) - c_st * Yd
    elif Y < 0.0:
        kY, cY = k_st, c_st
        fY = -k_st * Y - c_st * Yd
    F4 = (S_c * (PA - PB) - ff + fY - fx) / m
    return (
        F1, F2, Yd, F4,
        gAA * sA, gX * sB, gAA * pAY + gX * pBY,
        gX * sA, gBB * sB, gX * pAY + gBB * pBY,
        S_c * sA / m, -S_c * sB / m, (S_c * (pAY - pBY) - kY) / m, -(dff + cY) / m,
    )  # fmt: skip


@njit(cache=True)
def _cylinder_solve(F1, F2, F3, F4, J11, J12, J13, J21, J22, J23, J41, J42, J43, J44, g):
    """(I − gJ) k = F for the cylinder's pattern (J34 = 1), in closed form."""
    m11 = 1.0 - g * J11
    m12 = -g * J12
    m21 = -g * J21
    m22 = 1.0 - g * J22
    det = m11 * m22 - m12 * m21
    r1, r2 = F1 + g * J13 * F3, F2 + g * J23 * F3
    s1, s2 = g * g * J13, g * g * J23
    a1 = (m22 * r1 - m12 * r2) / det
    a2 = (m11 * r2 - m21 * r1) / det
    b1 = (m22 * s1 - m12 * s2) / det
    b2 = (m11 * s2 - m21 * s1) / det
    k4 = (F4 + g * (J41 * a1 + J42 * a2 + J43 * F3)) / (
        1.0 - g * J44 - g * (J41 * b1 + J42 * b2) - g * g * J43
    )
    return a1 + b1 * k4, a2 + b2 * k4, F3 + g * k4, k4


@njit(cache=True)
def cylinder_step(WA, WB, Y, Yd, qA, qB, fx, phiA0, phiB0, phiA1, phiB1, lf, h, p):
    """One ROS2 step; qA, qB: mean pump flows over the step; φ: return openings at its start and end."""
    F1, F2, F3, F4, J11, J12, J13, J21, J22, J23, J41, J42, J43, J44 = cylinder_rhs(
        WA, WB, Y, Yd, qA, qB, fx, phiA0, phiB0, lf, p
    )
    g = GAMMA * h
    a, b, c, d = _cylinder_solve(F1, F2, F3, F4, J11, J12, J13, J21, J22, J23, J41, J42, J43, J44, g)
    r = cylinder_rhs(WA + h * a, WB + h * b, Y + h * c, Yd + h * d, qA, qB, fx, phiA1, phiB1, lf, p)
    a2, b2, c2, d2 = _cylinder_solve(
        r[0] - 2.0 * a, r[1] - 2.0 * b, r[2] - 2.0 * c, r[3] - 2.0 * d,
        J11, J12, J13, J21, J22, J23, J41, J42, J43, J44, g,
    )  # fmt: skip
    return (
        WA + h * (1.5 * a + 0.5 * a2),
        WB + h * (1.5 * b + 0.5 * b2),
        Y + h * (1.5 * c + 0.5 * c2),
        Yd + h * (1.5 * d + 0.5 * d2),
    )


@njit(cache=True)
def _ftz(x):
    """x, or a zero of x's sign if |x| < FTZ: keeps the kernel out of subnormal arithmetic (NaN passes)."""
    if abs(x) < FTZ:
        return math.copysign(0.0, x)
    return x


@njit(cache=True)
def init_pistons(par, st, rp):
    """Piston foot radii at the current rotor angle and eccentricity (after any external state change)."""
    for a in range(st.shape[0]):
        n_p = int(par[a, 11])
        for k in range(n_p):
            ang = st[a, S_TH] + 2.0 * math.pi * k / n_p
            rp[a, k] = piston_radius(math.cos(ang), math.sin(ang), st[a, S_E], par[a, 13])


@njit(cache=True)
def check_inputs(mode, setp, fext):
    """0 if the tick's inputs are valid; 1 bad mode, 2 non-finite setpoint outside NEUTRAL, 3 bad f_ext."""
    for a in range(mode.shape[0]):
        if mode[a] < 0 or mode[a] > 2:
            return 1
        if mode[a] != NEUTRAL and not math.isfinite(setp[a]):
            return 2
        if not math.isfinite(fext[a]):
            return 3
    return 0


@njit(cache=True)
def _row(phi, r, i, zi, zx, X, Xd, ref):
    """Row r of the exact LTI step [Φ | Γ] applied to (i, zi, zx, X, Ẋ; ref)."""
    return phi[r, 0] * i + phi[r, 1] * zi + phi[r, 2] * zx + phi[r, 3] * X + phi[r, 4] * Xd + phi[r, 5] * ref


@njit(cache=True)
def step_kernel(par, lti, st, rp, mode, setp, fext, leak, supf, stuck, n_sub, dt, rec, do_rec):
    """Advance every actuator by one tick dt = n_sub sub-steps; ``st`` and ``rp`` are updated in place."""
    n = st.shape[0]
    h = dt / n_sub
    two_pi = 2.0 * math.pi
    for a in range(n):
        p = par[a]
        P_s = p[LP_P_S] * supf[a]
        C_d, rho, omega, n_p = p[LP_C_D], p[LP_RHO], p[LP_OMEGA], int(p[LP_N_P])
        K_f, k_s, X_lim, i_max, u_max = p[LP_K_F], p[LP_K_S], p[LP_X_LIM], p[LP_I_MAX], p[LP_U_MAX]
        K_px, K_dx, K_ix, K_pi, K_ii = p[LP_K_PX], p[LP_K_DX], p[LP_K_IX], p[LP_K_PI], p[LP_K_II]
        beta, p_v, C_lp = p[LP_BETA], p[LP_P_V], p[LP_C_LP]
        k_geo = C_d * two_pi * p[LP_R_V] * math.sqrt(2.0 / rho)
        c_pcr = 0.5 * rho * (p[LP_RE_CR] * p[LP_NU] / (2.0 * C_d)) ** 2
        stiff_e = beta / p[LP_V_E]
        fill = min(1.0, max(0.0, p[LP_P_RP] * supf[a] / p[LP_P_FILL]))  # pistons fill with charge pressure
        lf = leak[a]
        md = mode[a]
        fx = _ftz(fext[a])
        is_stuck = stuck[a]
        if md == COIL_CURRENT:
            ref = _ftz(min(i_max, max(-i_max, setp[a])))
            phi = lti[a, 1]
        else:
            ref = 0.0 if md == NEUTRAL else _ftz(min(X_lim, max(-X_lim, setp[a])))
            phi = lti[a, 0]
        cph = np.empty(n_p)
        sph = np.empty(n_p)
        for k in range(n_p):
            cph[k] = math.cos(two_pi * k / n_p)
            sph[k] = math.sin(two_pi * k / n_p)
        c_half = math.cos(0.5 * omega * h)
        s_half = math.sin(0.5 * omega * h)

        i, zi, zx, X, Xd = st[a, S_I], st[a, S_ZI], st[a, S_ZX], st[a, S_X], st[a, S_XD]
        u = st[a, S_U]
        Pe1, Pe2, E, Ed = st[a, S_PE1], st[a, S_PE2], st[a, S_E], st[a, S_ED]
        th, dist, Y, Yd = st[a, S_TH], st[a, S_DIST], st[a, S_Y], st[a, S_YD]
        WA, WB = st[a, S_WA], st[a, S_WB]
        vpa, vpb = st[a, S_VPA], st[a, S_VPB]
        PA, PB = st[a, S_PA], st[a, S_PB]
        voidA, voidB = st[a, S_VOIDA], st[a, S_VOIDB]
        qacc = 0.0
        istar = 0.0

        for j in range(n_sub):
            # 1. inner loop + coil + spool: exact LTI step unless a limit is active
            X0 = X
            istar = ref if md == COIL_CURRENT else k_s * ref / K_f + K_px * (ref - X) + K_ix * zx - K_dx * Xd
            u_now = K_pi * (istar - i) + K_ii * zi
            if (
                not is_stuck
                and abs(X) <= X_lim
                and abs(istar) <= i_max
                and abs(u_now) <= u_max
                and abs(K_ix * zx) <= i_max
            ):
                i1 = _row(phi, 0, i, zi, zx, X, Xd, ref)
                zi1 = _row(phi, 1, i, zi, zx, X, Xd, ref)
                zx1 = _row(phi, 2, i, zi, zx, X, Xd, ref)
                X1 = _row(phi, 3, i, zi, zx, X, Xd, ref)
                Xd1 = _row(phi, 4, i, zi, zx, X, Xd, ref)
                i, zi, X, Xd = i1, zi1, X1, Xd1
                zx = zx1 if (K_ix > 0.0 and md != COIL_CURRENT) else 0.0
                if md != COIL_CURRENT:
                    istar = k_s * ref / K_f + K_px * (ref - X) + K_ix * zx - K_dx * Xd
                u = K_pi * (istar - i) + K_ii * zi
            else:
                i, zi, zx, X, Xd, u, istar = fallback_step(i, zi, zx, X, Xd, md, ref, h, is_stuck, p)
            i, zi, zx, X, Xd = _ftz(i), _ftz(zi), _ftz(zx), _ftz(X), _ftz(Xd)
            u, istar = _ftz(u), _ftz(istar)
            # 2. micro-valve -> carriage follower
            E0 = E
            Pe1, Pe2, E, Ed = follower_step(
                Pe1, Pe2, E, Ed, X0, X, h, P_s, p[LP_S_E], p[LP_M_E], p[LP_E_MAX], stiff_e, p[LP_X_LK],
                p[LP_B_E], p[LP_K_STOP_E], p[LP_C_STOP_E], k_geo, c_pcr,
            )  # fmt: skip
            E, Ed = _ftz(E), _ftz(Ed)
            # 3. pump
            vol1, vol2 = pump_volumes(th, omega, h, E, p[LP_R_B], p[LP_S_P], cph, sph, c_half, s_half, rp[a])
            th += omega * h
            if th >= two_pi:
                th -= two_pi
            if E0 + E >= 0.0:
                qA = fill * vol2 / h - C_lp * PA
                qB = 0.0
            else:
                qA = 0.0
                qB = fill * vol1 / h - C_lp * PB
            # 4. distributor
            phiA0, phiB0 = return_openings(dist)
            dist = _ftz(distributor_step(dist, E, p[LP_E_DIST], p[LP_TAU_D], h))
            phiA1, phiB1 = return_openings(dist)
            # 5. cylinder
            WA, WB, Y, Yd = cylinder_step(WA, WB, Y, Yd, qA, qB, fx, phiA0, phiB0, phiA1, phiB1, lf, h, p)
            Y, Yd = _ftz(Y), _ftz(Yd)
            VA, VB = volumes(Y, p)
            PA, _, voidA = chamber_pressure(WA, VA, beta, p_v)
            PB, _, voidB = chamber_pressure(WB, VB, beta, p_v)
            vpa += h * qA
            vpb += h * qB
            qacc += h * (qA - qB)
            if do_rec:
                r = rec[j, a]
                r[0], r[1], r[2], r[3], r[4], r[5], r[6] = X, E, qA - qB, PA, PB, Y, Yd
                r[7], r[8], r[9], r[10], r[11], r[12] = i, u, Pe1, Pe2, Xd, Ed

        st[a, S_I], st[a, S_ZI], st[a, S_ZX], st[a, S_X], st[a, S_XD], st[a, S_U] = i, zi, zx, X, Xd, u
        st[a, S_PE1], st[a, S_PE2], st[a, S_E], st[a, S_ED] = Pe1, Pe2, E, Ed
        st[a, S_TH], st[a, S_DIST], st[a, S_Y], st[a, S_YD] = th, dist, Y, Yd
        st[a, S_WA], st[a, S_WB], st[a, S_PA], st[a, S_PB] = WA, WB, PA, PB
        st[a, S_QP] = qacc / dt
        st[a, S_PSUP] = P_s
        st[a, S_VOIDA], st[a, S_VOIDB], st[a, S_VPA], st[a, S_VPB] = voidA, voidB, vpa, vpb
        st[a, S_IREF], st[a, S_XREF] = istar, (X if md == COIL_CURRENT else ref)
