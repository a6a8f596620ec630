"""Reproduce the paper's experiment (Figs. 6-10): a 0.025 cm step of the micro-valve X, Appendix I, no load.

    python -m firmware_model.reproduce --out DIR [--params FILE.toml]

Writes DIR/fig6_X_E.png ... DIR/fig10_position.png, DIR/reproduction.json (``series``: t, X, E, Q_pump,
P_A, P_B, Y, Ydot in SI at the 20 kHz sub-step rate; ``table``: paper vs model) and prints the table, each
difference explained with the arithmetic from the equations. This module is the reproduction's CLI: the only
place in ``firmware_model`` besides the TOML helpers that touches files.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from firmware_model.friction import friction
from firmware_model.plant import simulate
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode

T_END = 0.5  # s, the paper's time axis
SERIES = ("t", "X", "E", "Q_pump", "P_A", "P_B", "Y", "Ydot")
STEADY = (0.4, 0.5)  # s, window for steady-state values
RIPPLE = (0.1, 0.4)  # s, window for the flow ripple (E settled, 10 revolutions)


def run(p: IEHAParams) -> dict[str, np.ndarray]:
    """The paper's experiment, SPOOL_POSITION mode: X* = E_max from t = 0 (the inner loop moves X)."""
    tr = simulate(p, round(T_END / p.dt), DriveMode.SPOOL_POSITION, p.E_max)
    return {k: (tr[k] if k == "t" else tr[k][:, 0]) for k in SERIES}


def startup_peaks(p: IEHAParams, n_angles: int = 12) -> np.ndarray:
    """Start-up flow peak / eq. 5 mean for rotor angles at the step spread over one piston pitch 2π/N."""
    thetas = p.theta0 + (2 * math.pi / p.N) * np.arange(n_angles) / n_angles
    plist = [p.replace(theta0=float(th)) for th in thetas]
    tr = simulate(plist, 20, DriveMode.SPOOL_POSITION, p.E_max)
    return np.max(tr["Q_pump"], axis=0) / (2 * p.N * p.E_max * p.S_p * p.rev_per_s)


def _mask(t: np.ndarray, window: tuple[float, float]) -> np.ndarray:
    return (t >= window[0]) & (t < window[1])


def table(
    s: dict[str, np.ndarray], p: IEHAParams, peaks: np.ndarray | None = None
) -> list[dict[str, object]]:
    """Paper vs model; every model value is measured on the series ``s``, every note is arithmetic.

    ``peaks``: start-up flow peaks over the rotor angle at the step (``startup_peaks``), for the note.
    """
    t, E, Q, Ydot = (np.asarray(s[k]) for k in ("t", "E", "Q_pump", "Ydot"))
    dP = np.asarray(s["P_A"]) - np.asarray(s["P_B"])
    st, rp = _mask(t, STEADY), _mask(t, RIPPLE)
    E_fin = float(np.mean(E[st]))
    t90 = float(t[np.argmax(0.9 * E_fin <= E)])
    outside = np.abs(E - E_fin) > 0.02 * E_fin
    t98 = float(t[np.nonzero(outside)[0][-1] + 1])  # settled within 2 % from then on
    x_t90 = float(t[np.argmax(np.asarray(s["X"]) >= 0.9 * p.E_max)])
    tau = p.S_e / (p.C_d * 2 * math.pi * p.r_v * math.sqrt(2 * (p.P_s / 2) / p.rho))
    n_rev = p.rev_per_s
    q5 = 2 * p.N * E_fin * p.S_p * n_rev
    q5_rad = 2 * p.N * E_fin * p.S_p * p.omega
    q_mean = float(np.mean(Q[rp]))
    q_peak = float(np.max(Q[t < 0.02]))
    q_rip = float(np.ptp(Q[rp]))
    spec = np.abs(np.fft.rfft(Q[rp] - q_mean))
    f_rip = float(np.fft.rfftfreq(int(rp.sum()), t[1] - t[0])[np.argmax(spec)])
    v_ss = float(np.mean(Ydot[st]))
    dP_peak = float(np.max(dP))
    t_peak = float(t[np.argmax(dP)])
    dP_ss = float(np.mean(dP[st]))
    f_ss, _ = friction(v_ss, p.F_c, p.F_s, p.v_s, p.v_t, p.b_v)
    V_A0 = p.V_dA + p.S_c * p.Y0
    dP_est = (q5 / p.S_c) * math.sqrt(p.beta * p.m / V_A0) + p.F_s / p.S_c
    leak = (q5 - v_ss * p.S_c) * 1e6
    rows = [
        {
            "quantity": "E response time (90 % of the step)",
            "paper": 0.008,
            "model": t90,
            "unit": "s",
            "note": f"follower τ = S_e/(C_d·2πR·√(2(P_s/2)/ρ)) = {tau * 1e3:.2f} ms (eq. 11), 90 % of a "
            f"first order = 2.3τ = {2.3 * tau * 1e3:.2f} ms, after the spool loop (X at 90 % at "
            f"{x_t90 * 1e3:.2f} ms); within 2 % from {t98 * 1e3:.1f} ms. "
            "8 ms needs a slower carriage than Appendix I gives (load on the ring, smaller opening).",
        },
        {
            "quantity": "pump flow, mean (E settled)",
            "paper": None,
            "model": q_mean * 1e6,
            "unit": "cm³/s",
            "note": f"eq. 5 with Ω in rev/s: 2·{p.N}·{E_fin * 100:.4f} cm·{p.S_p * 1e4:.3f} cm²·"
            f"{n_rev:.2f}/s = "
            f"{q5 * 1e6:.3f} cm³/s (with Ω in rad/s: {q5_rad * 1e6:.1f} cm³/s). Fig. 7 has no readable unit.",
        },
        {
            "quantity": "pump flow peak / mean (start-up)",
            "paper": 1.4,
            "model": q_peak / q_mean,
            "unit": "1",
            "note": "paper: rises to 1.4 then oscillates around 1. Model: the ∂r/∂E·dE/dt displacement term "
            f"while E moves, S_p·Ė·Σcos θ_k over the discharging pistons, whose sign and size depend on the "
            f"rotor angle at the step (θ0 = {p.theta0:g} rad)"
            + (
                f"; over all angles of one piston pitch: {peaks.min():.2f} to {peaks.max():.2f}."
                if peaks is not None
                else "."
            ),
        },
        {
            "quantity": "pump flow ripple, peak-to-peak / mean",
            "paper": None,
            "model": q_rip / q_mean,
            "unit": "1",
            "note": f"{p.N} pistons, ports split at the dead centres; fundamental measured at "
            f"{f_rip:.1f} Hz, "
            f"N·n = {p.N}·{n_rev:.2f} = {p.N * n_rev:.1f} Hz.",
        },
        {
            "quantity": "pump flow ripple frequency",
            "paper": None,
            "model": f_rip,
            "unit": "Hz",
            "note": f"N·n = {p.N * n_rev:.1f} Hz (spectrum resolution {1 / (RIPPLE[1] - RIPPLE[0]):.1f} Hz).",
        },
        {
            "quantity": "peak ΔP = P_A − P_B",
            "paper": 5.5,
            "model": dP_peak / 1e5,
            "unit": "bar",
            "note": f"at t = {t_peak * 1e3:.1f} ms. A flow step into one compliant chamber (B returns) "
            f"rings the 8 kg on k = β S_c²/V_A: ΔP ≈ (Q/S_c)·√(β·m/V_A) + F_s/S_c = "
            f"{q5 / p.S_c * 100:.3f} cm/s·√({p.beta:.0e} Pa·{p.m:g} kg/{V_A0 * 1e6:.2f} cm³) + "
            f"{p.F_s:g} N/S_c = {dP_est / 1e5:.2f} bar (E ramps in ~2 ms, so a little less). "
            f"5.5 bar needs {(5.5e5 - p.F_s / p.S_c) / (dP_est - p.F_s / p.S_c):.2f}x this flow "
            "(or mass/stiffness).",
        },
        {
            "quantity": "ΔP at the end (0.4-0.5 s), decays to",
            "paper": 0.0,
            "model": dP_ss / 1e5,
            "unit": "bar",
            "note": f"only friction remains: F_f({v_ss * 100:.3f} cm/s) / S_c = {f_ss:.2f} N / "
            f"{p.S_c * 1e4:.3f} cm² = {f_ss / p.S_c / 1e5:.3f} bar (the paper's model has no friction).",
        },
        {
            "quantity": "steady piston velocity",
            "paper": 2.0,
            "model": v_ss * 100,
            "unit": "cm/s",
            "note": f"eq. 5 / S_c = {q5 * 1e6:.3f} cm³/s / {p.S_c * 1e4:.3f} cm² = "
            f"{q5 / p.S_c * 100:.3f} cm/s, "
            f"less {leak:.4f} cm³/s leakage. 2.0 cm/s would need {2.0 * p.S_c * 1e4:.2f} cm³/s, i.e. "
            f"{2.0e-2 * p.S_c / q5:.2f}x eq. 5 (neither Ω in rev/s nor in rad/s: "
            f"{q5_rad / p.S_c * 100:.1f} cm/s).",
        },
    ]
    return rows


def format_table(rows: list[dict[str, object]]) -> str:
    def fmt(v: object) -> str:
        return "—" if v is None else f"{v:.4g}"

    lines = ["| quantity | paper | model | unit | why (arithmetic) |", "|---|---|---|---|---|"]
    lines += [
        f"| {r['quantity']} | {fmt(r['paper'])} | {fmt(r['model'])} | {r['unit']} | {r['note']} |"
        for r in rows
    ]
    return "\n".join(lines)


def plot(s: dict[str, np.ndarray], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = s["t"]
    figs = [
        ("fig6_X_E.png", "Fig. 6: micro-valve X and eccentricity E", 0.03,
         [(s["X"] * 100, "X"), (s["E"] * 100, "E")], "cm"),
        ("fig7_pump_flow.png", "Fig. 7: pump flow", 0.1, [(s["Q_pump"] * 1e6, "Q_pump")], "cm³/s"),
        ("fig8_delta_p.png", "Fig. 8: ΔP = P_A − P_B", T_END, [((s["P_A"] - s["P_B"]) / 1e5, "ΔP")], "bar"),
        ("fig9_velocity.png", "Fig. 9: piston velocity", T_END, [(s["Ydot"] * 100, "Ẏ")], "cm/s"),
        ("fig10_position.png", "Fig. 10: piston position", T_END, [(s["Y"] * 100, "Y")], "cm"),
    ]  # fmt: skip
    paths = []
    for name, title, t_max, curves, unit in figs:
        fig, ax = plt.subplots(figsize=(7, 4))
        m = t <= t_max
        for y, label in curves:
            ax.plot(t[m], y[m], label=label, lw=1)
        ax.set(title=title, xlabel="t [s]", ylabel=f"[{unit}]")
        ax.grid(True, alpha=0.3)
        ax.legend()
        fig.tight_layout()
        path = out / name
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", required=True, type=Path, help="output directory")
    ap.add_argument("--params", type=Path, help="TOML parameter file (default: Appendix I + assumptions)")
    ap.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    args = ap.parse_args(argv)
    p = IEHAParams.from_toml(args.params) if args.params else IEHAParams()
    args.out.mkdir(parents=True, exist_ok=True)
    s = run(p)
    rows = table(s, p, startup_peaks(p))
    doc = {
        "description": "0.025 cm step of X (Appendix I, no load); SI units; pressures gauge",
        "sample_rate_hz": 1.0 / (s["t"][1] - s["t"][0]),
        "params": p.to_dict(),
        "series": {k: s[k].tolist() for k in SERIES},
        "table": rows,
    }
    (args.out / "reproduction.json").write_text(json.dumps(doc), encoding="utf-8")
    if not args.no_plots:
        plot(s, args.out)
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
