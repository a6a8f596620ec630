"""Linear cylinder + load (eqs. 6, 12-17): compressible chambers, leakage, friction, end stops, cavitation.

Chamber A (volume V_dA + S_c Y) receives the pump flow when E > 0, chamber B (V_dB + S_c (L − Y)) when E < 0;
the other side returns through the distributor (conductance G_d × opening). Laminar leakage: internal
C_in (P_A − P_B), external C_ex P (per chamber), both × leak_factor. A relief valve per chamber (cracking at
P_relief, conductance G_relief; not in the paper) bounds the pressure when the piston sits on an end stop with
the pump still delivering. Load: m Ÿ = S_c (P_A − P_B) − F_f(Ẏ) − F_ext + F_stop (eq. 17 with friction and
stops; eq. 16 ΔP_v = ΔP_p, no line losses). Penalty end stops (k_stop, c_stop) at Y = 0 and Y = L = V_c/S_c
replace the paper's saturation, so impacts produce forces and pressure spikes.

Cavitation, mass-conserving: each chamber's state is W, the oil it holds measured at reservoir pressure
(mass/ρ). The pressure is algebraic: P = β (W − V)/V (eq. 6's compressibility, η = 1/β) while that is above
the cavitation pressure p_v; below, P = p_v and the missing oil V(1 + p_v/β) − W is a void that the flows must
refill before the pressure can rise again. No oil is created by clamping: ∫Q dt = S_c ΔY + compressed
volume − void holds exactly.

Numerics: (W_A, W_B, Y, Ẏ) by ROS2 (as ``carriage.py``), the (I − γhJ) solve eliminated in closed form.
The L-stable step handles the stiff parts: return conductance (τ ~ 40 µs), the friction slope near v = 0
(F_s/v_t = 8e4 N s/m on 8 kg), the end-stop penalty. The pump flow enters as its exact volume over the step.
"""

from __future__ import annotations

from numba import njit

from firmware_model import _layout as I
from firmware_model.carriage import GAMMA
from firmware_model.friction import friction


@njit(cache=True, inline="always")
def chamber_pressure(w, v, beta, p_v):
    """(P, 1 if liquid else 0, void volume) of a chamber of volume v holding oil w."""
    p = beta * (w - v) / v
    if p < p_v:
        return p_v, 0.0, v * (1.0 + p_v / beta) - w
    return p, 1.0, 0.0


@njit(cache=True, inline="always")
def volumes(Y, p):
    """Chamber volumes (A, B), kept positive even deep in an end-stop penalty."""
    return (
        max(p[I.V_DA] + p[I.S_C] * Y, 0.01 * p[I.V_DA]),
        max(p[I.V_DB] + p[I.S_C] * (p[I.STROKE] - Y), 0.01 * p[I.V_DB]),
    )


@njit(cache=True, inline="always")
def chambers(WA, WB, Y, p):
    """Both chambers at (W_A, W_B, Y): (V_A, V_B, P_A, liquid_A, void_A, P_B, liquid_B, void_B).

    Computed once per sub-step: the end of one sub-step is the start of the next (``cylinder_step``'s ``ch``).
    """
    beta, p_v = p[I.BETA], p[I.P_V]
    VA, VB = volumes(Y, p)
    PA, kA, voidA = chamber_pressure(WA, VA, beta, p_v)
    PB, kB, voidB = chamber_pressure(WB, VB, beta, p_v)
    return VA, VB, PA, kA, voidA, PB, kB, voidB


@njit(cache=True, inline="always")
def cylinder_rhs(WA, WB, Y, Yd, qA, qB, fx, phiA, phiB, lf, p, ch):
    """Derivatives of (W_A, W_B, Y, Ẏ) and the Jacobian entries J11 J12 J13 J21 J22 J23 J41 J42 J43 J44.

    ``ch`` = ``chambers(W_A, W_B, Y, p)``.
    """
    beta, S_c, L, m, k_st, c_st = p[I.BETA], p[I.S_C], p[I.STROKE], p[I.M], p[I.K_STOP], p[I.C_STOP]
    VA, VB, PA, kA, _, PB, kB, _ = ch
    sA = kA * beta / VA  # ∂P_A/∂W_A
    sB = kB * beta / VB
    pAY = -kA * beta * WA * S_c / (VA * VA)  # ∂P_A/∂Y
    pBY = kB * beta * WB * S_c / (VB * VB)
    leak = lf * (p[I.C_IN] + p[I.C_EX])
    gAA = -(p[I.G_D] * phiA + leak)
    gBB = -(p[I.G_D] * phiB + leak)
    gX = lf * p[I.C_IN]
    F1 = qA + gAA * PA + gX * PB
    F2 = qB + gX * PA + gBB * PB
    if p[I.P_RELIEF] < PA:
        F1 -= p[I.G_RELIEF] * (PA - p[I.P_RELIEF])
        gAA -= p[I.G_RELIEF]
    if p[I.P_RELIEF] < PB:
        F2 -= p[I.G_RELIEF] * (PB - p[I.P_RELIEF])
        gBB -= p[I.G_RELIEF]
    ff, dff = friction(Yd, p[I.F_C], p[I.F_S], p[I.V_S], p[I.V_T], p[I.B_V])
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


@njit(cache=True, inline="always")
def _solve(F1, F2, F3, F4, J11, J12, J13, J21, J22, J23, J41, J42, J43, J44, g):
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


@njit(cache=True, inline="always")
def cylinder_step(WA, WB, Y, Yd, qA, qB, fx, phiA0, phiB0, phiA1, phiB1, lf, h, p, ch):
    """One ROS2 step; qA, qB: mean pump flows over the step; φ: return openings at its start and end.

    ``ch`` = ``chambers(WA, WB, Y, p)`` at the start of the step (the caller has it from the previous one).
    """
    F1, F2, F3, F4, J11, J12, J13, J21, J22, J23, J41, J42, J43, J44 = cylinder_rhs(
        WA, WB, Y, Yd, qA, qB, fx, phiA0, phiB0, lf, p, ch
    )
    g = GAMMA * h
    a, b, c, d = _solve(F1, F2, F3, F4, J11, J12, J13, J21, J22, J23, J41, J42, J43, J44, g)
    W1, W2, Y1 = WA + h * a, WB + h * b, Y + h * c
    r = cylinder_rhs(W1, W2, Y1, Yd + h * d, qA, qB, fx, phiA1, phiB1, lf, p, chambers(W1, W2, Y1, p))
    a2, b2, c2, d2 = _solve(
        r[0] - 2.0 * a, r[1] - 2.0 * b, r[2] - 2.0 * c, r[3] - 2.0 * d,
        J11, J12, J13, J21, J22, J23, J41, J42, J43, J44, g,
    )  # fmt: skip
    return (
        WA + h * (1.5 * a + 0.5 * a2),
        WB + h * (1.5 * b + 0.5 * b2),
        Y + h * (1.5 * c + 0.5 * c2),
        Yd + h * (1.5 * d + 0.5 * d2),
    )
