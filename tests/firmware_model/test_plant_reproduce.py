"""``python -m firmware_model.reproduce``: files, JSON structure, a table that agrees with its series."""

from __future__ import annotations

import json

import numpy as np
import pytest

from firmware_model import reproduce
from firmware_model.plant_params import IEHAParams


def test_reproduction_cli(tmp_path):
    """One run (it takes seconds): the files, the JSON structure, then the table against the series."""
    assert reproduce.main(["--out", str(tmp_path)]) == 0
    _check_files_and_structure(tmp_path)
    _check_table_consistent_with_series(tmp_path)


def _check_files_and_structure(out):
    for n in (6, 7, 8, 9, 10):
        assert len(list(out.glob(f"fig{n}_*.png"))) == 1
        assert (next(out.glob(f"fig{n}_*.png"))).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    doc = json.loads((out / "reproduction.json").read_text())
    s = doc["series"]
    assert set(s) == {"t", "X", "E", "Q_pump", "P_A", "P_B", "Y", "Ydot"}
    n = len(s["t"])
    assert all(len(v) == n for v in s.values())
    t = np.array(s["t"])
    assert np.all(np.diff(t) > 0) and t[-1] == pytest.approx(reproduce.T_END)
    assert 1.0 / np.median(np.diff(t)) >= 10e3
    assert doc["sample_rate_hz"] >= 10e3
    for row in doc["table"]:
        assert {"quantity", "paper", "model", "unit", "note"} <= set(row)


def _check_table_consistent_with_series(out):
    doc = json.loads((out / "reproduction.json").read_text())
    p = IEHAParams.from_dict(doc["params"])
    s = {k: np.array(v) for k, v in doc["series"].items()}
    rows = {r["quantity"]: r for r in doc["table"]}
    # recomputing from the stored series gives the stored numbers
    for r in reproduce.table(s, p):
        assert r["model"] == pytest.approx(rows[r["quantity"]]["model"], rel=1e-9)
    # and a few directly from the series, without the module's helpers
    st = (s["t"] >= 0.4) & (s["t"] < 0.5)
    assert rows["steady piston velocity"]["model"] == pytest.approx(100 * s["Ydot"][st].mean())
    assert rows["peak ΔP = P_A − P_B"]["model"] == pytest.approx((s["P_A"] - s["P_B"]).max() / 1e5)
    t90 = rows["E response time (90 % of the step)"]["model"]
    e_fin = s["E"][st].mean()
    assert s["E"][s["t"] < t90].max() < 0.9 * e_fin <= s["E"][s["t"] == t90][0]
    # the arithmetic of the notes: eq. 5 with Ω in rev/s over S_c
    q5 = 2 * p.N * e_fin * p.S_p * p.omega / (2 * np.pi)
    assert f"{q5 * 1e6:.3f} cm³/s" in rows["steady piston velocity"]["note"]
