"""``identify()``: identifiability check → multi-start fit → honest intervals, as one result dict."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..traces import Trace
from . import fit as fitmod
from . import identifiability as ida
from . import model

DEFAULT_NAMES = ("beta", "C_in", "F_c", "C_d")
DROP_REL_STD = 1.0  # before the fit: parameters this weak (±100 %) or in J's null space are held, not fitted


def _check_names(base, names: list[str]) -> None:
    if not names:
        raise model.IdentifyInputError("no parameters to fit (--params)")
    unknown = [n for n in names if not hasattr(base, n) or isinstance(getattr(base, n), bool | int)]
    if unknown:
        raise model.IdentifyInputError(
            f"unknown model parameter(s) {unknown} (IEHAParams names, e.g. beta,C_in,F_c,C_d)"
        )
    zero = [n for n in names if not float(getattr(base, n)) > 0]
    if zero:
        raise model.IdentifyInputError(
            f"parameter(s) {zero} start at 0: give a positive start value (--start TOML)"
        )
    if len(set(names)) != len(names):
        raise model.IdentifyInputError(f"--params lists a parameter twice: {names}")


def identify(
    trace: Trace,
    *,
    node: int | None = None,
    names: list[str] | tuple[str, ...] = DEFAULT_NAMES,
    start: str | Path | None = None,
    base=None,
    seed: int | None = None,
    max_ticks: int | None = None,
    max_nfev: int = 60,
    n_starts: int = 4,
    noise_seeds: int = 32,
    max_rel_std: float = 0.02,
    out: str | Path | None = None,
    progress: bool = False,
    f_ext: float = 0.0,
) -> dict[str, Any]:
    """Fit ``names`` to the trace. ``seed``: the trace's sensor-noise seed if known (a lock-step emulator
    trace); None (hardware) fits the noise-free model. ``base`` (IEHAParams) overrides ``start``.
    Identifiable parameters get an estimate and a 95 % interval; the others are refused with a reason."""
    wall0, cpu0 = time.perf_counter(), time.process_time()
    names = list(names)
    base = base if base is not None else model.base_params(start)
    _check_names(base, names)
    cmds, meas, node, fd, lockstep, n_nodes = model.load(trace, node, max_ticks)
    if seed is not None and n_nodes > 1:
        raise model.IdentifyInputError(
            f"{trace.path}: --seed reproduces the sensor noise of a one-node device; this trace drives "
            f"{n_nodes} nodes: omit --seed"
        )
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(unit="eval", leave=False, desc="identify")

    def on_eval(cost: float) -> None:
        if bar is not None:
            bar.update(1)
            bar.set_postfix(cost=f"{cost:.4g}")

    try:
        noise = model.noise_realisations(cmds, base, count=noise_seeds, seed=10_000 + (seed or 0), fd=fd)
        sigma = model.noise_sigma(noise, meas)
        offset = model.seed_noise(cmds, base, seed, fd) if seed is not None else None
        prob_all = model.Problem(cmds, meas, base, names, sigma, fd=fd, f_ext=f_ext, offset=offset)
        noise_r = prob_all.weigh(noise, prob_all.n)
        j0 = prob_all.evaluate(np.zeros(len(names)))[1]
        pre = ida.analyse(j0, noise_r, names, max_rel_std=max_rel_std)
        fitted = [n for n in names if math.isfinite(pre["rel_std"][n]) and pre["rel_std"][n] <= DROP_REL_STD]
        held = [n for n in names if n not in fitted]
        res: fitmod.FitResult | None = None
        post: dict[str, Any] | None = None
        scale = 1.0
        chi2_ratio = math.nan
        if fitted:
            prob = model.Problem(
                cmds, meas, base, fitted, sigma, fd=fd, f_ext=f_ext, offset=offset, on_eval=on_eval
            )
            res = fitmod.fit(prob, n_starts=n_starts, max_nfev=max_nfev)
            r_hat, j_hat = prob.evaluate(res.theta)
            ssr = float(r_hat @ r_hat)
            _, expected = ida.bootstrap_cov(j_hat, noise_r)
            chi2_ratio = ssr / expected if expected > 0 else math.inf
            scale = max(1.0, chi2_ratio)
            post = ida.analyse(j_hat, noise_r, fitted, max_rel_std=max_rel_std, residual_scale=scale)
            model_ticks = prob.model_ticks + prob_all.model_ticks
            evaluations = prob.evaluations + prob_all.evaluations
        else:
            model_ticks, evaluations = prob_all.model_ticks, prob_all.evaluations
    finally:
        if bar is not None:
            bar.close()

    tq = ida.t_quantile(noise_seeds)
    p0 = {n: float(getattr(base, n)) for n in names}
    bounds = dict(zip(fitted, fitmod.at_bound(res.theta, fitted, prob.p0), strict=True)) if res else {}
    params_out: dict[str, Any] = {}
    estimates: dict[str, float] = {}
    for n in names:
        entry: dict[str, Any] = {"start": p0[n], "prefit_rel_std": pre["rel_std"][n]}
        if n in held:
            entry.update(identifiable=False, fitted=False, reason=pre["reasons"].get(n, ""))
        else:
            i = fitted.index(n)
            sig = post["rel_std"][n]
            est = p0[n] * math.exp(res.theta[i])
            ok = post["identifiable"][n] and not bounds[n]
            entry.update(identifiable=bool(ok), fitted=True, at_bound=bounds[n])
            if ok:
                estimates[n] = est
                entry.update(
                    estimate=est,
                    rel_std=sig,
                    std=est * sig,
                    ci95=[est * math.exp(-tq * sig), est * math.exp(tq * sig)],
                    ratio_to_start=est / p0[n],
                )
            else:
                reason = post["reasons"].get(n) or (
                    f"{n} ended at its bound {fitmod.BOUNDS.get(n, '(×0.1 / ×10 of the start)')}: the trace "
                    "pulls it out of the physical range (model mismatch, or a wrong fixed parameter)"
                )
                entry["reason"] = reason
        params_out[n] = entry
    stopped = res.stopped if res else "nothing_to_fit"
    at_floor = bool(chi2_ratio <= 2.0) if res else False
    if not res:
        status = "no parameter can be fitted from this trace (see the reasons)"
    elif stopped == "optimum":
        status = (
            f"at the optimum: the last step lowered the cost by < {fitmod.COST_TOL} (noise units), i.e. "
            "far less than one standard deviation of any parameter is worth"
        )
    else:
        status = {
            "max_nfev": f"stopped at the evaluation limit ({max_nfev} per stage) before the optimum: "
            "raise --max-nfev",
            "bound": "stopped at a parameter bound",
            "stopped": f"stopped for another reason ({res.message})",
        }[stopped]
    if res and not at_floor:
        status += (
            f"; the residual is {chi2_ratio:.3g}× what the sensor noise explains: unmodelled dynamics, "
            "wrong fixed parameters (--start) or a local minimum"
        )
    if out:
        import tomli_w

        fitted_set = base
        if estimates:
            keys = list(estimates)
            theta = np.log([estimates[n] / p0[n] for n in keys])
            fitted_set = model.params_at(base, keys, np.array([p0[n] for n in keys]), theta)
        Path(out).write_text(tomli_w.dumps(fitted_set.to_dict()))
    strip = lambda a: {k: v for k, v in a.items() if k not in ("cov",)}  # noqa: E731
    return {
        "success": bool(res is not None and stopped == "optimum" and at_floor),
        "stopped": stopped,
        "status": status,
        "trace": str(trace.path),
        "node": node,
        "ticks": prob_all.n,
        "lockstep": lockstep,
        "seed": seed,
        "parameters": params_out,
        "identified": estimates,
        "refused": [n for n in names if not params_out[n]["identifiable"]],
        "identifiability_before_fit": strip(pre),
        "identifiability_at_estimate": strip(post) if post else None,
        "uncertainty_method": (
            f"linearised parametric bootstrap over {noise_seeds} sensor-noise seeds at the estimate "
            "(sensor noise, ADC and wire quantisation of the start parameter set), scaled by the residual's "
            f"χ² ratio {scale:.3g}; 95 % intervals with Student-t({noise_seeds - 1}) quantile {tq:.3f}, "
            "in log space"
        ),
        "noise_sigma": sigma,
        "cost_start": res.cost_start if res else None,
        "cost": res.cost if res else None,
        "chi2_ratio": chi2_ratio,
        "at_noise_floor": at_floor,
        "stages": res.stages if res else [],
        "evaluations": evaluations,
        "model_ticks": model_ticks,
        "wall_s": time.perf_counter() - wall0,
        "cpu_s": time.process_time() - cpu0,  # this process's CPU time: the figure a loaded machine keeps
        "output": str(out) if out else None,
    }


def format_result(r: dict[str, Any]) -> str:
    lines = [
        f"identify {r['trace']} node {r['node']}: {r['ticks']} ticks, {r['evaluations']} batched model runs, "
        f"{r['wall_s']:.1f} s — {'OK' if r['success'] else 'NOT OK'}: {r['status']}",
    ]
    pre = r["identifiability_before_fit"]
    lines.append(
        f"  identifiability before the fit: rank {pre['rank']}/{pre['parameters']}, condition number "
        f"{pre['condition_number']:.3g}; predicted ±1σ "
        + ", ".join(f"{n} {v * 100:.3g} %" for n, v in pre["rel_std"].items())
    )
    lines.append(f"  {'parameter':<10}{'start':>12}{'estimate':>13}{'95 % interval':>27}{'±1σ':>9}")
    for name, p in r["parameters"].items():
        if p["identifiable"]:
            lo, hi = p["ci95"]
            lines.append(
                f"  {name:<10}{p['start']:>12.4g}{p['estimate']:>13.5g}   [{lo:>10.5g}, {hi:>10.5g}]"
                f"{p['rel_std'] * 100:>8.2f}%"
            )
        else:
            lines.append(f"  {name:<10}{p['start']:>12.4g}{'—':>13}   refused: {p['reason']}")
    post = r["identifiability_at_estimate"]
    if post:
        corr = post["correlation"]
        big = [
            f"{a}/{b} {c:+.2f}"
            for i, a in enumerate(corr)
            for j, (b, c) in enumerate(corr[a].items())
            if j > i and c is not None and abs(c) > 0.8
        ]
        lines.append(
            f"  at the estimate: condition number {post['condition_number']:.3g}"
            + (f"; strong correlations {', '.join(big)}" if big else "")
        )
    if r["cost"] is not None:
        lines.append(
            f"  cost {r['cost_start']:.5g} -> {r['cost']:.5g} (noise units); residual / noise floor "
            f"{r['chi2_ratio']:.3g}"
        )
    lines.append(f"  uncertainty: {r['uncertainty_method']}")
    return "\n".join(lines)
