"""Sensors: seeded determinism, resolution, offsets, range, fault modifiers."""

from __future__ import annotations

import numpy as np
import pytest

from firmware_model.plant import Plant
from firmware_model.plant_params import IEHAParams
from firmware_model.sensors import CHANNELS, Sensors
from firmware_model.types import DriveMode

P = IEHAParams()


def _series(seed: int, ticks: int = 30, fault=None):
    plant = Plant(P, 2)
    sens = Sensors(P, 2, seed)
    if fault:
        fault(sens)
    out = []
    plant.true = []
    for _ in range(ticks):
        plant.step(np.array([1, 1]), np.array([2e-4, -1e-4]), np.zeros(2))
        plant.true.append(plant.state)
        out.append(sens.measure(plant.state))
    return plant, sens, out


def test_same_seed_bit_identical_other_seed_differs():
    _, _, a = _series(7)
    _, _, b = _series(7)
    _, _, c = _series(8)
    for ch in CHANNELS:
        assert all(np.array_equal(getattr(x, ch), getattr(y, ch)) for x, y in zip(a, b, strict=True))
    assert not np.array_equal(a[-1].p_a, c[-1].p_a)


def test_position_quantised_and_velocity_follows():
    plant, _, m = _series(1, ticks=200)
    pos = m[-1].position
    assert np.allclose(pos / P.enc_res, np.round(pos / P.enc_res))
    assert np.all(np.abs(pos - plant.state.Y) <= 0.5 * P.enc_res + 1e-15)
    assert m[-1].velocity == pytest.approx(plant.state.Ydot, abs=2e-3)


def test_pressure_noise_offset_and_range():
    plant, sens, m = _series(3, ticks=100)
    err = np.array([x.p_a[0] - s.P_A[0] for x, s in zip(m, plant.true, strict=True)])
    assert abs(np.mean(err) - sens.p_offset["p_a"][0]) < 5 * P.p_noise / np.sqrt(50) + P.p_res
    assert np.std(err) < 3 * (P.p_noise + P.p_res)
    _, _, m2 = _series(3, ticks=5, fault=lambda s: s.bias["p_b"].__setitem__(0, 1e9))
    assert m2[-1].p_b[0] == P.p_max


def test_fault_on_one_channel_does_not_shift_others():
    _, _, a = _series(5)
    _, _, b = _series(5, fault=lambda s: s.noise["coil_current"].__setitem__(1, 0.5))
    assert np.array_equal(a[-1].p_a, b[-1].p_a)
    assert not np.array_equal(a[-1].coil_current, b[-1].coil_current)


def test_bias_and_stuck():
    plant = Plant(P)
    sens = Sensors(P, 1, 0)
    sens.bias["p_a"][0] = 2e5
    plant.step(DriveMode.SPOOL_POSITION, 2e-4, 0.0)
    m1 = sens.measure(plant.state)
    y1 = float(plant.state.Y[0])
    assert m1.p_a[0] == pytest.approx(plant.state.P_A[0] + sens.p_offset["p_a"][0] + 2e5, abs=5 * P.p_noise)
    sens.stuck["spool_position"][0] = True
    for _ in range(5):
        plant.step(DriveMode.SPOOL_POSITION, -2e-4, 0.0)
        m2 = sens.measure(plant.state)
    assert m2.spool_position[0] == m1.spool_position[0]
    # the other channels are not stuck: the encoder still reads the moving piston (within one count of
    # quantisation plus offset-free noise) and the piston did move
    assert abs(plant.state.Y[0] - y1) > 10 * P.enc_res
    assert m2.position[0] == pytest.approx(plant.state.Y[0], abs=2 * P.enc_res)


def _numpy_reference(p: IEHAParams, n: int, seed: int):
    """The per-channel numpy sensor model (one draw of z and zx per tick) the compiled kernel must match."""
    rng = np.random.Generator(np.random.PCG64(seed))
    off = {"p_a": rng.standard_normal(n) * p.p_offset_std, "p_b": rng.standard_normal(n) * p.p_offset_std}
    std = {"p_a": p.p_noise, "p_b": p.p_noise, "spool_position": p.x_noise, "eccentricity": p.e_noise,
           "coil_current": p.i_noise, "supply_pressure": p.ps_noise,
           "oil_temperature": p.T_noise}  # fmt: skip
    alpha = 1.0 - np.exp(-2.0 * np.pi * p.vel_fc * p.dt)
    st = {"last": None, "vel": np.zeros(n)}

    def measure(s, bias, noise, stuck):
        z = dict(zip(CHANNELS, rng.standard_normal((len(CHANNELS), n)), strict=True))
        zx = dict(zip(CHANNELS, rng.standard_normal((len(CHANNELS), n)), strict=True))
        true = {"p_a": s.P_A, "p_b": s.P_B, "spool_position": s.X, "eccentricity": s.E,
                "coil_current": s.i_coil, "supply_pressure": s.P_supply,
                "oil_temperature": s.T_oil}  # fmt: skip
        out = {"position": np.round(s.Y / p.enc_res) * p.enc_res + bias["position"]
               + noise["position"] * zx["position"]}  # fmt: skip
        for ch in ("p_a", "p_b"):
            v = true[ch] + off[ch] + std[ch] * z[ch] + bias[ch] + noise[ch] * zx[ch]
            out[ch] = np.round(np.clip(v, p.p_min, p.p_max) / p.p_res) * p.p_res
        for ch in CHANNELS[4:]:
            out[ch] = true[ch] + std[ch] * z[ch] + bias[ch] + noise[ch] * zx[ch]
        last = st["last"]
        if last is not None:
            for ch in out:
                out[ch] = np.where(stuck[ch], last[ch], out[ch])
        prev = last["position"] if last is not None else out["position"]
        st["vel"] = st["vel"] + alpha * ((out["position"] - prev) / p.dt - st["vel"])
        v = st["vel"] + bias["velocity"] + noise["velocity"] * zx["velocity"]
        out["velocity"] = np.where(stuck["velocity"], last["velocity"], v) if last is not None else v
        st["last"] = {ch: out[ch].copy() for ch in CHANNELS}
        return out

    return measure


def test_compiled_kernel_matches_numpy_model_bit_for_bit_across_noise_blocks():
    """Block-drawn noise (BLOCK_TICKS per generator call) gives the same bits as one draw per tick."""
    from firmware_model.sensors import BLOCK_TICKS

    n, seed = 2, 4
    plant, sens = Plant(P, n), Sensors(P, n, seed)
    ref = _numpy_reference(P, n, seed)
    for k in range(BLOCK_TICKS * 2 + 7):
        if k == 30:
            sens.bias["p_a"] = [3e5, 0.0]  # channel assignment is copied into the kernel's array
            sens.noise["velocity"][1] = 2e-3
            sens.stuck["position"][0] = True
        if k == 90:
            sens.stuck["position"][0] = False
            sens.stuck["velocity"][1] = True
        plant.step(np.array([1, 2]), np.array([2e-4, 0.3]), np.array([0.0, 20.0]))
        m = sens.measure(plant.state)
        r = ref(plant.state, sens.bias, sens.noise, sens.stuck)
        for ch in CHANNELS:
            assert np.array_equal(getattr(m, ch), r[ch]), (k, ch)


def test_measurements_are_snapshots():
    plant, sens = Plant(P), Sensors(P, 1, 0)
    plant.step(1, 2e-4, 0.0)
    m1 = sens.measure(plant.state)
    first = m1.position.copy()
    for _ in range(5):
        plant.step(1, 2e-4, 0.0)
        sens.measure(plant.state)
    assert np.array_equal(m1.position, first)
