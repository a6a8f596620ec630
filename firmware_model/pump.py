"""Radial micro-pump with N pistons, per-piston kinematics (eqs. 1-5, 14-15).

A piston's foot rides on the ring of radius R_b whose centre is offset by the eccentricity E; at rotor angle θ
its radial position is r = −E cos θ + √(R_b² − E² sin² θ) (the derivative of which is eq. 14). Over one
revolution r swings between R_b − E and R_b + E, so each piston displaces S_p·2E per revolution (eqs. 3-4)
and the mean flow is eq. 5, Q_p = 2 N E S_p Ω **with Ω in revolutions per second** (33.3 rev/s at 2000 rpm:
3.28 cm³/s at E_max). With Ω in rad/s eq. 5 would count each stroke 2π times per revolution (20.6 cm³/s).

The ports are split at the dead centres (θ = 0, π along the eccentricity axis): pistons in θ ∈ (π, 2π)
discharge for E > 0 (port 2, routed to chamber A), those in (0, π) for E < 0 (port 1, routed to B).
Each sub-step the exact change of every piston's chamber volume S_p Δr is summed per port (port of the piston
at mid-step): volume-exact, so the mean equals eq. 5 by construction of the geometry, the ripple at N·n
(333 Hz) appears by itself, and when E moves the ∂r/∂E·dE/dt displacement term is included — with the
~1 ms follower it briefly dominates E·ω (the paper's "faster eccentricity, bigger flow peak").
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def piston_radius(c, s, e, rb):
    """r(θ, E) for cos θ = c, sin θ = s (eqs. 1-2; its time derivative is eq. 14)."""
    return -e * c + math.sqrt(rb * rb - e * e * s * s)


@njit(cache=True, inline="always")
def pump_volumes(th, omega, h, E1, R_b, S_p, n_p, ph_row, c_half, s_half, rp_row):
    """Volumes discharged through port 1 and port 2 while the rotor turns from th to th + ωh and E -> E1.

    ``rp_row`` holds each piston's r at the start and is updated in place. ``ph_row``: (2, >= n_p), cos and
    sin of the piston phases 2πk/N (``piston_phases``); ``c_half, s_half``: cos/sin of ωh/2.
    """
    cmid = math.cos(th + 0.5 * omega * h)
    smid = math.sin(th + 0.5 * omega * h)
    c1 = cmid * c_half - smid * s_half
    s1 = smid * c_half + cmid * s_half
    vol1 = 0.0
    vol2 = 0.0
    for k in range(n_p):
        ck, sk = ph_row[0, k], ph_row[1, k]
        r1 = piston_radius(c1 * ck - s1 * sk, s1 * ck + c1 * sk, E1, R_b)
        dv = S_p * (r1 - rp_row[k])
        rp_row[k] = r1
        if smid * ck + cmid * sk < 0.0:  # mid-step angle in (π, 2π)
            vol2 -= dv
        else:
            vol1 -= dv
    return vol1, vol2


@njit(cache=True, inline="always")
def piston_phases(n_p, ph_row):
    """cos and sin of the piston phases 2πk/N into ph_row[0, :N], ph_row[1, :N] (once per reset)."""
    two_pi = 2.0 * math.pi
    for k in range(n_p):
        ph_row[0, k] = math.cos(two_pi * k / n_p)
        ph_row[1, k] = math.sin(two_pi * k / n_p)


def mean_flow_eq5(N: int, E: float, S_p: float, omega_rad_s: float) -> float:
    """Eq. 5, Q_p = 2 N E S_p Ω, with Ω converted from rad/s to rev/s (see the module docstring)."""
    return 2.0 * N * E * S_p * omega_rad_s / (2.0 * math.pi)
