"""IEHAParams: Appendix I in SI, assumptions marked, TOML round trip, errors that name the culprit."""

from __future__ import annotations

import math
from dataclasses import fields
from pathlib import Path

import pytest

import firmware_model
from firmware_model.plant_params import IEHAParams, ParamError


def test_appendix_values_in_si():
    p = IEHAParams()
    assert p.P_s == pytest.approx(5 * 1e5)
    assert p.omega == pytest.approx(2000 * 2 * math.pi / 60)
    assert p.S_p == pytest.approx(0.197 * 1e-4)
    assert p.stroke == pytest.approx(23.562e-6 / 2.356e-4)
    # eq. 5 with Ω in rev/s, computed here from the primary fields
    assert p.q_eq5 == pytest.approx(2 * p.N * p.E_max * p.S_p * (2000 / 60))


def test_every_assumed_parameter_is_justified():
    for f in fields(IEHAParams):
        assert f.metadata["source"] in {"Appendix I", "assumed"}, f.name
        assert f.metadata["unit"], f.name
        if f.metadata["source"] == "assumed":
            assert f.metadata["why"], f"{f.name} is assumed without a justification"
        else:
            assert f.metadata["symbol"], f.name
    assert {r["name"] for r in IEHAParams.describe()} == {f.name for f in fields(IEHAParams)}


def test_toml_round_trip(tmp_path):
    p = IEHAParams().replace(beta=1.2e9, N=9, C_in=3e-13)
    path = tmp_path / "p.toml"
    p.to_toml(path)
    assert IEHAParams.from_toml(path) == p


def test_partial_toml_keeps_defaults(tmp_path):
    path = tmp_path / "p.toml"
    path.write_text("m = 4.0\n")
    p = IEHAParams.from_toml(path)
    assert p.m == 4.0 and p.beta == IEHAParams().beta


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("m = -8.0\n", "'m'"),
        ('beta = "stiff"\n', "'beta'"),
        ("betta = 8e8\n", "betta"),
        ("N = 2.5\n", "'N'"),
        ("m = nan\n", "'m'"),
        ("m = true\n", "'m'"),
        ("[pump]\nN = 10\n", "section"),
        ("m = \n", "TOML"),
    ],
)
def test_bad_file_names_parameter_and_file(tmp_path, text, fragment):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ParamError) as ei:
        IEHAParams.from_toml(path)
    assert fragment in str(ei.value)
    assert str(path) in str(ei.value)


def test_missing_file(tmp_path):
    with pytest.raises(ParamError, match="not found"):
        IEHAParams.from_toml(tmp_path / "nope.toml")


def test_replace_rejects_unknown_and_invalid():
    with pytest.raises(ParamError, match="unknown"):
        IEHAParams().replace(mass=3.0)
    with pytest.raises(ParamError, match="'m_e'"):
        IEHAParams().replace(m_e=0.0)
    with pytest.raises(ParamError, match="Y0"):
        IEHAParams().replace(Y0=0.2)


def test_packaged_defaults_file_equals_code_defaults():
    path = Path(firmware_model.__file__).parent / "defaults.toml"
    assert IEHAParams.from_toml(path) == IEHAParams()
