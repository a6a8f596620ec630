"""The least-squares fit: log-scaled parameters, physical bounds, coarse-to-fine continuation with
multi-start, and a stopping rule in units of the sensor noise.

Why: on a full trace the cost surface of β, C_in, F_c, C_d has long flat valleys (C_in barely acts while the
piston moves), and a trust-region method from one start stops where the gradient is small, not where the
cost is. So: (1) several starts (the given one and a scrambled Sobol set over ×[¼, 4]) are fitted on the
first quarter of the trace, where a model run is cheap; (2) the best is continued on half, then on the whole
trace. Stopping: the cost is a χ² in noise units (see ``model``), so a cost change below ``COST_TOL`` (≪ the
0.5 that one standard deviation of a parameter is worth) means further steps move the estimate by a small
fraction of its own uncertainty: that is "at the optimum", whatever the relative change.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .model import Problem, declared_range

#: physical bounds [SI] of the default parameters; others get ×[0.1, 10] of the start value
BOUNDS = {
    "beta": (5e7, 3e9),  # oil with much entrained air .. stiff mineral oil in a rigid cylinder [Pa]
    "C_in": (1e-16, 1e-10),  # a lapped piston seal .. a torn one [m³/(s Pa)]
    "C_ex": (1e-17, 1e-11),
    "F_c": (0.01, 500.0),  # Coulomb friction of a 17 mm piston's seals [N]
    "C_d": (0.1, 1.0),  # discharge coefficient (eq. 9): a vena contracta ratio, ≤ 1
}
COST_TOL = 1e-3  # stop when an iteration lowers the χ²/2 cost by less than this (noise units)


@dataclass
class FitResult:
    theta: np.ndarray
    cost: float
    nfev: int
    status: int
    message: str
    stopped: str  # "optimum" | "max_nfev" | "step_tolerance" | "bound"
    stages: list[dict[str, Any]] = field(default_factory=list)
    cost_start: float = math.nan


def bounds_theta(names: list[str], p0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Bounds in θ = log(value / start), within what IEHAParams accepts."""
    lo, hi = [], []
    for n, v in zip(names, p0, strict=True):
        a, b = BOUNDS.get(n, (0.1 * v, 10.0 * v))
        a, b = min(a, 0.5 * v), max(b, 2.0 * v)  # a start outside the physical range still gets room
        r_lo, r_hi = declared_range(n)
        a, b = max(a, r_lo, 1e-300), min(b, r_hi)
        lo.append(math.log(a / v))
        hi.append(math.log(b / v))
    return np.array(lo), np.array(hi)


def _lsq(prob: Problem, theta: np.ndarray, n: int, lo, hi, max_nfev: int):
    from scipy.optimize import least_squares

    theta = np.clip(theta, lo + 1e-9, hi - 1e-9)
    c0 = 0.5 * float(prob.evaluate(theta, n)[0] @ prob.evaluate(theta, n)[0])
    # ftol is relative in scipy: convert the absolute noise-unit tolerance at this cost level
    ftol = max(COST_TOL / max(c0, 1e-12), 1e-15)
    sol = least_squares(
        lambda t: prob.evaluate(t, n)[0],
        theta,
        jac=lambda t: prob.evaluate(t, n)[1],
        bounds=(lo, hi),
        x_scale=1.0,
        max_nfev=max_nfev,
        ftol=ftol,
        xtol=1e-10,
        gtol=1e-12,
        method="trf",
    )
    return sol, c0


def _stopped(sol, lo, hi) -> str:
    if sol.status == 0:
        return "max_nfev"
    if np.any(sol.active_mask != 0):
        return "bound"
    # ftol (cost change below COST_TOL), xtol (a step below 1e-10 in θ, far below any σ) or gtol (no slope)
    return "optimum" if sol.status in (1, 2, 3, 4) else "stopped"


def starts(p: int, count: int, seed: int = 0) -> list[np.ndarray]:
    """The given start (θ = 0) and ``count - 1`` scrambled-Sobol points in θ ∈ [log ¼, log 4]^p."""
    from scipy.stats import qmc

    out = [np.zeros(p)]
    if count > 1:
        pts = qmc.Sobol(p, scramble=True, seed=seed).random(max(2, 1 << math.ceil(math.log2(count - 1))))
        out += [math.log(0.25) + pts[i] * math.log(16.0) for i in range(count - 1)]
    return out


def fit(
    prob: Problem,
    *,
    n_starts: int = 4,
    max_nfev: int = 60,
    continuation: tuple[float, ...] = (0.25, 0.5, 1.0),
    theta0: np.ndarray | None = None,
) -> FitResult:
    """Fit from ``n_starts`` starts on the first stage's fraction of the trace; continue the best to all."""
    p = len(prob.names)
    lo, hi = bounds_theta(prob.names, prob.p0)
    stages: list[dict[str, Any]] = []
    base = np.zeros(p) if theta0 is None else np.asarray(theta0, float)
    cands = [base + s for s in starts(p, n_starts)]
    r_full = prob.evaluate(base)[0]
    cost_start = 0.5 * float(r_full @ r_full)
    n0 = max(50, round(continuation[0] * prob.n))
    best = None
    for k, th in enumerate(cands):
        sol, c0 = _lsq(prob, th, n0, lo, hi, max(6, max_nfev // 6))
        stages.append(
            {"stage": "start", "start": k, "ticks": n0, "cost_from": c0, "cost": float(sol.cost),
             "nfev": int(sol.nfev)}
        )  # fmt: skip
        if best is None or sol.cost < best.cost:
            best = sol
    theta = best.x
    sol = best
    total = sum(s["nfev"] for s in stages)
    for frac in continuation[1:]:
        n = prob.n if frac >= 1.0 else max(50, round(frac * prob.n))
        sol, c0 = _lsq(prob, theta, n, lo, hi, max_nfev)
        theta = sol.x
        total += int(sol.nfev)
        stages.append({"stage": "continue", "ticks": n, "cost_from": c0, "cost": float(sol.cost),
                       "nfev": int(sol.nfev), "status": sol.message})  # fmt: skip
    if len(continuation) == 1 or continuation[-1] < 1.0:
        sol, c0 = _lsq(prob, theta, prob.n, lo, hi, max_nfev)
        theta = sol.x
        total += int(sol.nfev)
    return FitResult(
        theta=np.asarray(theta, float),
        cost=float(sol.cost),
        nfev=total,
        status=int(sol.status),
        message=str(sol.message),
        stopped=_stopped(sol, lo, hi),
        stages=stages,
        cost_start=cost_start,
    )


def at_bound(theta: np.ndarray, names: list[str], p0: np.ndarray) -> list[bool]:
    lo, hi = bounds_theta(names, p0)
    return [bool(t - a < 1e-6 or b - t < 1e-6) for t, a, b in zip(theta, lo, hi, strict=True)]
