"""Identifiability and uncertainty from the sensitivity matrix of the selected parameters on this trace.

J (residuals in noise units per unit θ = log-factor, see ``model``) says how well the trace pins each
parameter: its singular values give the rank and condition number, and the propagated sensor noise gives each
parameter's standard deviation with the correlations accounted for. The noise is not white (the velocity is a
filtered difference of the quantised position, the pressures are quantised twice), so instead of s²(JᵀJ)⁻¹
the noise is propagated by a *linearised parametric bootstrap*: K seeded realisations n_k of the sensors'
noise (``model.noise_realisations``) each give the Gauss-Newton shift δθ_k = −J⁺ W n_k the fit would make
for that noise; the sample covariance of δθ_k is the estimate's covariance. At the optimum it is scaled by
the ratio of the achieved residual to the bootstrap's expected one when that ratio exceeds 1 (model error or
a wrong noise seed makes the residual, and the estimate's error, larger than the sensor noise alone).

A parameter is *identifiable from this trace* when its relative standard deviation is at most
``max_rel_std`` (default 2 %, so the 95 % interval is about ±4 %) and it is not in J's numerical null space.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

#: what to add to a trajectory so that a parameter shows (the refusal message's advice)
HINTS = {
    "C_in": "hold a position against a pressure difference (a load, or a hold right after a fast move) for "
    "0.5 s or more, so that the leakage A↔B shows as drift",
    "C_ex": "hold at standstill with both chambers pressurised for 0.5 s or more",
    "beta": "excite fast pressure changes: short steps or a chirp up to 10-20 Hz",
    "F_c": "include slow motion and velocity reversals (a slow sine or triangle)",
    "F_s": "include starts from standstill (breakaway)",
    "C_d": "include fast moves that open the micro-valve fully (large steps)",
}
NULL_TOL = 1e-9  # singular values below this × the largest count as zero


def null_space_params(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int]:
    """(singular values, membership of each parameter in the null space, condition number, rank)."""
    s, vt = np.linalg.svd(jac, full_matrices=False)[1:]
    smax = float(s[0]) if s.size and s[0] > 0 else 0.0
    zero = s <= NULL_TOL * smax if smax > 0 else np.ones_like(s, dtype=bool)
    rank = int((~zero).sum())
    in_null = np.zeros(jac.shape[1], dtype=bool)
    for k in np.flatnonzero(zero):
        in_null |= np.abs(vt[k]) > 0.1
    cond = float(s[0] / s[-1]) if s.size and s[-1] > 0 else math.inf
    return s, in_null, cond, rank


def bootstrap_cov(jac: np.ndarray, noise_resid: np.ndarray) -> tuple[np.ndarray, float]:
    """Covariance of θ from noise realisations (columns of ``noise_resid``, weighted like the residual), and
    the mean squared residual those realisations leave after the fit (the expected 2·cost at the truth)."""
    u, s, vt = np.linalg.svd(jac, full_matrices=False)
    keep = s > NULL_TOL * (s[0] if s.size else 0.0)
    u, s, vt = u[:, keep], s[keep], vt[keep]
    proj = u.T @ noise_resid  # (r, K)
    dtheta = -(vt.T @ (proj / s[:, None]))  # (p, K)
    k = noise_resid.shape[1]
    cov = dtheta @ dtheta.T / k
    left = float(np.mean(np.sum(noise_resid**2, axis=0) - np.sum(proj**2, axis=0)))
    return cov, left


def analyse(
    jac: np.ndarray,
    noise_resid: np.ndarray,
    names: list[str],
    *,
    max_rel_std: float = 0.02,
    residual_scale: float = 1.0,
) -> dict[str, Any]:
    """Rank, condition number, correlations and per-parameter relative std; which are identifiable."""
    p = len(names)
    norms = np.linalg.norm(jac, axis=0)
    s, in_null, cond, rank = null_space_params(jac / np.where(norms > 0, norms, 1.0))
    cov, left = bootstrap_cov(jac, noise_resid)
    cov = cov * residual_scale
    sig = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sig = np.where(in_null | (norms == 0), math.inf, sig)
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(sig, sig)
    corr = np.where(np.isfinite(corr), corr, math.nan)
    ident = [bool(np.isfinite(sig[i]) and sig[i] <= max_rel_std) for i in range(p)]
    reasons = {}
    for i, n in enumerate(names):
        if ident[i]:
            continue
        partner = ""
        if p > 1 and np.isfinite(sig[i]):
            j = int(np.nanargmax(np.where(np.arange(p) == i, -1.0, np.abs(np.nan_to_num(corr[i])))))
            if abs(corr[i, j]) > 0.9:
                partner = f"; it is correlated with {names[j]} (ρ = {corr[i, j]:+.3f})"
        how = (
            "its effect on the Feedback is below the sensor noise"
            if np.isfinite(sig[i])
            else ("the trace does not depend on it independently of the others (null space of J)")
        )
        spread = f"±{sig[i] * 100:.3g} % (1σ)" if np.isfinite(sig[i]) else "unbounded"
        reasons[n] = (
            f"{n} is not identifiable from this trace ({spread}, limit ±{max_rel_std * 100:.3g} %): {how}"
            f"{partner}. To excite it: {HINTS.get(n, 'add motion that changes its effect')}, or write such a "
            f"trajectory with `ieha-ctl identify --design --params {','.join(names)} -o excite.csv`"
        )
    return {
        "rank": rank,
        "parameters": p,
        "condition_number": cond,
        "singular_values": [float(x) for x in s],
        "rel_std": {n: float(sig[i]) for i, n in enumerate(names)},
        "correlation": {
            names[i]: {names[j]: (None if math.isnan(corr[i, j]) else float(corr[i, j])) for j in range(p)}
            for i in range(p)
        },
        "identifiable": {n: ident[i] for i, n in enumerate(names)},
        "reasons": reasons,
        "cov": cov,
        "expected_ssr": left,
    }


def fisher_logdet(jac: np.ndarray) -> float:
    """log det(JᵀJ) in noise units and θ = log-factors: the D-optimality of a trace (−inf if singular)."""
    sign, val = np.linalg.slogdet(jac.T @ jac)
    return float(val) if sign > 0 else -math.inf


def t_quantile(k: int, level: float = 0.95) -> float:
    """Two-sided Student-t quantile with k − 1 degrees of freedom (the bootstrap's sample size)."""
    from scipy.stats import t

    return float(t.ppf(0.5 + level / 2, max(k - 1, 1)))
