"""Identification you can trust, measured: recover random plants, refuse what a trace cannot tell, cover.

20 plants (seeded) with β, C_in, F_c, C_d drawn log-uniformly in [0.5×, 2×] of the model's defaults (F_s
follows F_c; C_d capped at 1, the physical limit of a discharge coefficient). Excitation: ``ieha-ctl
identify --design`` for those four on the default parameters (2 s, design seed 0), written once and
played on every plant in lock-step exactly as ``track --sync`` plays it
(``host_tools.identify.design.closed_loop``), with sensor-noise seed 1000 + plant. Each trace is fitted
(a) with the trace's noise seed and (b) with a different seed (as on hardware, where the noise is unknown).

Figures: worst |error| over (a)'s identified parameters (target ≤ 5 %); the fraction of (b)'s 95 % intervals
that hold the truth (target ≥ 90 %); parameters reported identified with an error that their own interval
(a: > 5 %, b: outside 3× the 95 % half-width) does not explain ("false identifications", target 0); how often
each parameter was refused; the median fit wall time (target ≤ 60 s for a 2 s trace).

    python benchmarks/identify.py [--plants 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

NAMES = ["beta", "C_in", "F_c", "C_d"]


def plant(base, rng):
    f = {n: float(np.exp(rng.uniform(math.log(0.5), math.log(2.0)))) for n in NAMES}
    kw = {n: getattr(base, n) * f[n] for n in NAMES}
    # C_d is a vena contracta ratio (eq. 9): IEHAParams accepts 0.1..1, so 2x the default 0.62 is cut at 1
    kw["C_d"] = min(kw["C_d"], 1.0)
    f["C_d"] = kw["C_d"] / base.C_d
    kw["F_s"] = base.F_s * f["F_c"]
    return base.replace(**kw), f


def summary(rows, design_info, loads):
    """The figures over all plants' rows (see the module docstring)."""
    ident_a = [v for r in rows for v in r["a"]["params"].values() if v["identified"]]
    ident_b = [v for r in rows for v in r["b"]["params"].values() if v["identified"]]
    walls = [r[c]["wall_s"] for r in rows for c in ("a", "b")]
    out = {
        "plants": len(rows),
        "worst_error_pct": max((abs(v["error_pct"]) for v in ident_a), default=math.nan),
        "coverage_95": (sum(v["covered"] for v in ident_b) / len(ident_b)) if ident_b else math.nan,
        "coverage_95_a": (sum(v["covered"] for v in ident_a) / len(ident_a)) if ident_a else math.nan,
        "intervals_b": len(ident_b),
        "false_identifications": sum(v["false"] for v in ident_a + ident_b),
        "refused": {
            c: {n: sum(not r[c]["params"][n]["identified"] for r in rows) for n in NAMES} for c in ("a", "b")
        },
        "fits_at_optimum": sum(r[c]["stopped"] == "optimum" for r in rows for c in ("a", "b")),
        "median_fit_wall_s": statistics.median(walls),
        "median_fit_cpu_s": statistics.median(r[c]["cpu_s"] for r in rows for c in ("a", "b")),
        "max_fit_wall_s": max(walls),
        "design": design_info,
        "trace_s": 2.0,
        "load_average": loads,
        "rows": rows,
    }
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=20)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--candidates", type=int, default=12)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--range", metavar="A:B", help="only plants A..B-1 (same draws; for parallel halves)")
    ap.add_argument("--merge", nargs="+", metavar="JSON", help="summarise the rows of earlier --json runs")
    ap.add_argument("--partial", metavar="JSON", help="rewrite this file after each plant")
    a = ap.parse_args(argv)
    if a.merge:
        parts = [json.loads(Path(f).read_text()) for f in a.merge]
        rows = sorted((r for p in parts for r in p["rows"]), key=lambda r: r["plant"])
        out = summary(rows, parts[0]["design"], [la for p in parts for la in p["load_average"]])
        print(json.dumps(out) if a.json else "\n".join(f"{k}: {v}" for k, v in out.items() if k != "rows"))
        return 0
    from firmware_model.plant_params import IEHAParams
    from host_tools.identify import core, design

    base = IEHAParams()
    t0 = time.perf_counter()
    d = design.design(NAMES, base, duration=2.0, candidates=a.candidates, seed=0)
    traj = design.tabulate(d["position"])
    design_s = time.perf_counter() - t0
    rng = np.random.default_rng(a.seed)
    rows = []
    k0, k1 = (int(x) for x in a.range.split(":")) if a.range else (0, a.plants)
    for k in range(a.plants):
        truth, f = plant(base, rng)
        if not k0 <= k < k1:
            continue
        tr = design.closed_loop(traj, truth, seed=1000 + k, duration=2.0).trace(f"plant{k}")
        row = {"plant": k, "factors": f}
        for case, seed in (("a", 1000 + k), ("b", 5000 + k)):
            r = core.identify(tr, names=NAMES, base=base, seed=seed)
            per = {}
            for n in NAMES:
                p = r["parameters"][n]
                tv = float(getattr(truth, n))
                if p["identifiable"]:
                    lo, hi = p["ci95"]
                    err = 100.0 * (p["estimate"] / tv - 1.0)
                    half = math.log(hi / p["estimate"])
                    per[n] = {"identified": True, "error_pct": err, "covered": bool(lo <= tv <= hi),
                              "false": bool(abs(err) > 5.0) if case == "a"
                              else bool(abs(math.log(p["estimate"] / tv)) > 3 * half)}  # fmt: skip
                else:
                    per[n] = {"identified": False}
            keep = ("success", "stopped", "chi2_ratio", "wall_s", "cpu_s")
            row[case] = {"params": per, **{key: r[key] for key in keep}}
        rows.append(row)
        if a.partial:
            info = {"design_logdet": d["logdet"], "step_logdet": d["logdet_step"]}
            Path(a.partial).write_text(json.dumps(summary(rows, info, [os.getloadavg()])))
        log = sys.stderr if a.json else sys.stdout  # per-plant lines: to stderr with --json
        print(f"plant {k:2d} " + " ".join(f"{n}×{f[n]:.2f}" for n in NAMES), end="", file=log)
        for c in ("a", "b"):
            cells = [
                f"{n} {v['error_pct']:+.2f}%{'' if v['covered'] else '!'}" if v["identified"] else f"{n} -"
                for n, v in row[c]["params"].items()
            ]
            tail = f"({row[c]['wall_s']:.0f} s, χ²r {row[c]['chi2_ratio']:.2f})"
            print(f" | {c}: {' '.join(cells)} {tail}", end="", file=log)
        print(file=log, flush=True)
    info = {"design_wall_s": design_s, "design_logdet": d["logdet"], "step_logdet": d["logdet_step"]}
    out = summary(rows, info, [os.getloadavg()])
    if a.json:
        print(json.dumps(out))
    else:
        for k, v in out.items():
            if k != "rows":
                print(f"{k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
