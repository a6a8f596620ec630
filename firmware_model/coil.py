"""Voice coil, micro-valve spool and the device's inner spool-position loop (the paper's input X).

Continuous-time model (the device's servo amplifier, modelled as analog):
    i* = k_s X*/K_f + K_px (X* − X) + K_ix ∫(X* − X) − K_dx Ẋ     (SPOOL_POSITION, NEUTRAL with X* = 0)
    i* = setpoint                                                   (COIL_CURRENT)
    u  = K_pi (i* − i) + K_ii ∫(i* − i),  |u| <= u_max,  |i*| <= i_max
    L di/dt = u − R i − K_f Ẋ;   m_s Ẍ = K_f i − k_s X − b_s Ẋ (+ end stops at ±X_lim)
While no limit is active the loop is linear time-invariant and the setpoint is constant over a tick, so each
sub-step is advanced exactly with the matrix exponential (``lti_matrices``): no step-size error at all for
the 5 kHz current loop and the 300 Hz position loop. When a limit is active (saturation, stop, stuck spool)
``fallback_step`` takes over: implicit Euler in i and Ẋ, explicit position loop.
"""

from __future__ import annotations

import numpy as np
from numba import njit
from scipy.linalg import expm

from firmware_model import _layout as L_
from firmware_model.plant_params import IEHAParams

# state order of the LTI sub-system
LTI_STATES = ("i", "zi", "zx", "X", "Xd")


def lti_matrices(p: IEHAParams, h: float) -> np.ndarray:
    """(2, 5, 6): for [position mode, current mode] the exact step x' = Φ x + Γ r as [Φ | Γ]."""
    out = np.zeros((2, 5, 6))
    for mode in (0, 1):
        A = np.zeros((5, 5))
        B = np.zeros(5)
        # i* = ci·x + ri·r
        ci = np.zeros(5)
        if mode == 0:
            ci[2], ci[3], ci[4] = p.K_ix, -p.K_px, -p.K_dx
            ri = p.k_s / p.K_f + p.K_px
            A[2, 3], B[2] = -1.0, 1.0  # dzx = r − X
        else:
            ri = 1.0
        # u = K_pi (i* − i) + K_ii zi
        cu = p.K_pi * ci
        cu[0] -= p.K_pi
        cu[1] += p.K_ii
        ru = p.K_pi * ri
        A[0] = cu / p.L_coil
        A[0, 0] -= p.R_coil / p.L_coil
        A[0, 4] -= p.K_f / p.L_coil
        B[0] = ru / p.L_coil
        A[1] = ci
        A[1, 0] -= 1.0
        B[1] = ri
        A[3, 4] = 1.0
        A[4, 0], A[4, 3], A[4, 4] = p.K_f / p.m_s, -p.k_s / p.m_s, -p.b_s / p.m_s
        M = np.zeros((6, 6))
        M[:5, :5] = A * h
        M[:5, 5] = B * h
        out[mode] = expm(M)[:5, :]
    return out


@njit(cache=True, inline="always")
def fallback_step(i, zi, zx, X, Xd, md, ref, h, stuck, p):
    """One sub-step with limits: explicit position loop, implicit current loop + coil, implicit spool.

    ``ref`` is X* (position modes) or i* (COIL_CURRENT, md = 2), already clipped; ``p`` the parameter row.
    Returns (i, zi, zx, X, Ẋ, u, i*).
    """
    K_f, R_c, L_c, m_s, k_s, b_s = p[L_.K_F], p[L_.R_COIL], p[L_.L_COIL], p[L_.M_S], p[L_.K_S], p[L_.B_S]
    X_lim, k_ss, u_max, i_max = p[L_.X_LIM], p[L_.K_STOP_S], p[L_.U_MAX], p[L_.I_MAX]
    K_ix, K_pi, K_ii = p[L_.K_IX], p[L_.K_PI], p[L_.K_II]
    if md == 2:
        istar = ref
        zx = 0.0
    else:
        ex = ref - X
        if K_ix > 0.0:
            zx += h * ex
            zlim = i_max / K_ix
            zx = min(zlim, max(-zlim, zx))
        istar = k_s * ref / K_f + p[L_.K_PX] * ex + K_ix * zx - p[L_.K_DX] * Xd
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
