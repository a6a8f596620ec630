"""ieha-ctl identify: refuses what a trace cannot tell, stops for a stated reason, intervals that cover, and a
design that beats a plain step. Traces are built bus-free in lock-step (conftest / design.closed_loop)."""

from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from host_tools import identify, traces, trajectories
from host_tools.cli import main
from host_tools.identify import design


@pytest.fixture(scope="module")
def base():
    return identify.base_params()


@pytest.fixture(scope="module")
def hidden_trace(base, tmp_path_factory, lockstep_factory):
    truth = base.replace(beta=base.beta * 0.8, F_c=base.F_c * 1.2, F_s=base.F_s * 1.2)
    path = lockstep_factory(tmp_path_factory.mktemp("id") / "hidden.log", n=400, params=truth, seed=7)
    return traces.load(path), truth


def test_non_identifiable_parameter_is_refused(hidden_trace, tmp_path):
    tr, truth = hidden_trace
    out = tmp_path / "fitted.toml"
    # r_rp (the micro-pump's in-out radius) enters none of the model's equations: J has a zero column
    r = identify.identify(tr, names=["beta", "F_c", "r_rp"], seed=7, n_starts=2, out=out)
    p = r["parameters"]["r_rp"]
    assert p["identifiable"] is False and "estimate" not in p
    assert "r_rp is not identifiable from this trace" in p["reason"] and "--design" in p["reason"]
    assert "r_rp" in r["refused"] and "r_rp" not in r["identified"]
    assert r["identifiability_before_fit"]["rank"] == 2
    for name in ("beta", "F_c"):
        q = r["parameters"][name]
        assert q["identifiable"], q
        assert q["estimate"] == pytest.approx(getattr(truth, name), rel=0.05)
        lo, hi = q["ci95"]
        assert lo < q["estimate"] < hi
    assert "refused: r_rp is not identifiable" in identify.format_result(r)
    assert "bootstrap" in r["uncertainty_method"]
    fitted = tomllib.loads(out.read_text())
    assert fitted["beta"] == pytest.approx(r["parameters"]["beta"]["estimate"])
    assert fitted["r_rp"] == pytest.approx(truth.r_rp)  # refused: left at the start value


def test_stop_for_another_reason_is_reported(hidden_trace):
    tr, _ = hidden_trace
    r = identify.identify(tr, names=["beta"], n_starts=1, max_nfev=1, noise_seeds=16)
    assert r["stopped"] == "max_nfev" and not r["success"]
    assert "evaluation limit" in r["status"]


def test_intervals_cover_on_a_small_seeded_set(base, tmp_path, lockstep_factory):
    """6 noise seeds of one plant, fitted without knowing the seed: pooled 95 % intervals of β and F_c (with
    95 % coverage, 10 or more of 12 hold the truth with probability 0.98; the old Jacobian-only intervals,
    10-100× too small, held almost none)."""
    truth = base.replace(beta=base.beta * 1.3, F_c=base.F_c * 0.7, F_s=base.F_s * 0.7)
    covered, total, widths = 0, 0, []
    for k in range(6):
        path = lockstep_factory(tmp_path / f"s{k}.log", n=250, params=truth, seed=100 + k)
        r = identify.identify(traces.load(path), names=["beta", "F_c"], n_starts=1, noise_seeds=16)
        assert r["stopped"] == "optimum", r["status"]
        for name in ("beta", "F_c"):
            q = r["parameters"][name]
            assert q["identifiable"], q
            lo, hi = q["ci95"]
            covered += lo <= getattr(truth, name) <= hi
            total += 1
            widths.append(math.log(hi / lo))
    assert covered >= 10, f"{covered}/{total} intervals hold the truth"
    assert max(widths) < 0.2  # and they are not uselessly wide (±10 %)


def test_design_beats_a_plain_step_and_plays_as_a_trajectory(base, tmp_path):
    names = ["beta", "C_in", "F_c", "C_d"]
    r = design.design(names, base, duration=1.0, candidates=3, seed=1)
    assert math.isfinite(r["logdet_step"]) and r["logdet"] > r["logdet_step"]
    path = design.write_csv(tmp_path / "excite.csv", r["position"])
    traj = trajectories.parse(f"file:{path}")
    t = np.arange(0, 1.0, 1e-3)
    y, v = traj.sample(t)
    lim = r["limits"]
    assert np.max(np.abs(y)) <= lim["stroke_m"] + 1e-12
    assert np.max(np.abs(v)) <= 1.01 * lim["speed_m_s"]
    assert r["pressure_max_pa"] <= lim["pressure_pa"]


def test_cli_design_and_usage_errors(capsys, tmp_path):
    out = tmp_path / "x.csv"
    code = main(["identify", "--design", "--params", "beta", "--duration", "0.3", "--candidates", "1",
                 "-o", str(out), "--json"])  # fmt: skip
    cap = capsys.readouterr()
    assert code == 0 and out.exists() and '"logdet"' in cap.out
    trajectories.load_csv(out)
    for argv, msg in (
        (["identify"], "give a trace FILE"),
        (["identify", "--design", "--params", "beta"], "needs -o"),
        (["identify", "--design", "--params", "no_such", "-o", str(out)], "unknown model parameter"),
    ):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and msg in err, err


def test_identify_input_errors(lockstep_log):
    tr = traces.load(lockstep_log)
    with pytest.raises(identify.IdentifyInputError, match="unknown model parameter"):
        identify.identify(tr, names=["no_such"])
    with pytest.raises(identify.IdentifyInputError, match="no Command frames for node 5"):
        identify.identify(tr, node=5)
