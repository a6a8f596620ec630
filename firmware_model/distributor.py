"""Passive distributor: routes the pump flow to chamber A (E > 0) or B (E < 0); the other side returns.

The paper neglects its dynamics (ideal switching) and names them as future work. Here the return side of the
cylinder opens with the pump's own delivery: the opening fraction is clip(E/E_dist, −1, 1) (> 0: B returns to
the reservoir, < 0: A returns), so at E = 0 both chambers are closed and the cylinder holds — which is what
NEUTRAL relies on. Optional first-order switching: τ_d dd/dt = d* − d (tau_d = 0: ideal, as the paper).
"""

from __future__ import annotations

from numba import njit


@njit(cache=True, inline="always")
def distributor_step(d, E, E_dist, tau_d, h):
    """New distributor position in [−1, 1] after a sub-step h (implicit Euler for the optional lag)."""
    target = min(1.0, max(-1.0, E / E_dist))
    if tau_d > 0.0:
        return d + h / (tau_d + h) * (target - d)
    return target


@njit(cache=True, inline="always")
def return_openings(d):
    """(φ_A, φ_B): fraction of the return-path conductance G_d open from chamber A / B to the reservoir."""
    return max(-d, 0.0), max(d, 0.0)
