"""Piston friction, smooth Coulomb + Stribeck + viscous:

    F(v) = (F_c + (F_s − F_c) exp(−(v/v_s)²)) tanh(v/v_t) + b_v v

tanh instead of sign keeps the force and its derivative (used by the implicit cylinder step) smooth through
v = 0; the price is a creep of order v_t under a force below breakaway (0.1 mm/s by default).
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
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
