"""Plant API contract: batch shapes, per-actuator parameters, determinism, drive modes, fault modifiers."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_model.plant import Plant, PlantState, simulate
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode

P = IEHAParams()


def _run(plant: Plant, ticks: int, mode, sp, fx=0.0) -> None:
    for _ in range(ticks):
        plant.step(mode, sp, fx)


def test_state_shapes_and_time():
    plant = Plant(P, 3)
    _run(plant, 5, np.full(3, DriveMode.SPOOL_POSITION), np.full(3, 1e-4), np.zeros(3))
    s = plant.state
    assert plant.tick_count == 5
    assert np.all(s.t == pytest.approx(5 * P.dt))
    for name in (
        "Y",
        "Ydot",
        "P_A",
        "P_B",
        "E",
        "Edot",
        "X",
        "Xdot",
        "i_coil",
        "u_coil",
        "Q_pump",
        "P_supply",
        "T_oil",
    ):
        assert getattr(s, name).shape == (3,), name


def test_batch_columns_are_independent_and_identical_to_single():
    single = Plant(P)
    batch = Plant([P, P.replace(beta=4e8), P], None)
    for k in range(30):
        sp = 2e-4 if k < 15 else -1e-4
        single.step(DriveMode.SPOOL_POSITION, sp, 0.0)
        batch.step(np.full(3, DriveMode.SPOOL_POSITION), np.full(3, sp), np.zeros(3))
    assert batch.state.Y[0] == single.state.Y[0]  # bit-identical
    assert batch.state.P_A[2] == single.state.P_A[0]
    assert batch.state.P_A[1] != single.state.P_A[0]  # softer oil differs


def test_deterministic_bit_identical():
    a, b = Plant(P, 2), Plant(P, 2)
    for k in range(20):
        for pl in (a, b):
            pl.step(np.array([1, 2]), np.array([1e-4 * np.sin(k), 0.3]), np.array([5.0, -5.0]))
    for name in ("Y", "P_A", "P_B", "E", "X", "i_coil"):
        assert np.array_equal(getattr(a.state, name), getattr(b.state, name))


def test_reset_reproduces():
    plant = Plant(P)
    _run(plant, 10, DriveMode.SPOOL_POSITION, 2e-4)
    y1 = plant.state.Y.copy()
    plant.reset()
    assert plant.tick_count == 0 and plant.state.Y[0] == P.Y0
    _run(plant, 10, DriveMode.SPOOL_POSITION, 2e-4)
    assert np.array_equal(plant.state.Y, y1)


def test_spool_position_mode_tracks_setpoint():
    plant = Plant(P)
    _run(plant, 30, DriveMode.SPOOL_POSITION, 1.5e-4)
    assert plant.state.X[0] == pytest.approx(1.5e-4, rel=0.01)
    assert plant.state.E[0] == pytest.approx(1.5e-4, rel=0.02)


def test_coil_current_mode_balances_spring():
    plant = Plant(P)
    i_star = 0.1
    _run(plant, 30, DriveMode.COIL_CURRENT, i_star)
    assert plant.state.i_coil[0] == pytest.approx(i_star, rel=1e-3)
    assert plant.state.X[0] == pytest.approx(P.K_f * i_star / P.k_s, rel=0.01)  # K_f i = k_s X


def test_neutral_holds_position_against_force():
    plant = Plant(P)
    _run(plant, 50, DriveMode.SPOOL_POSITION, 2e-4)
    _run(plant, 100, DriveMode.NEUTRAL, np.nan, 20.0)  # setpoint ignored in NEUTRAL
    y = plant.state.Y[0]
    _run(plant, 200, DriveMode.NEUTRAL, np.nan, 20.0)
    assert abs(plant.state.E[0]) < 0.01 * P.E_max
    # only internal/external leakage lets it creep: bounded by the leak flow at the holding pressure
    dp = 20.0 / P.S_c
    creep_bound = 0.2 * (P.C_in + 2 * P.C_ex) * dp / P.S_c * 10
    assert abs(plant.state.Y[0] - y) < creep_bound


def test_bad_inputs_raise_clearly():
    plant = Plant(P, 2)
    with pytest.raises(ValueError, match="drive_mode"):
        plant.step(np.array([0, 7]), np.zeros(2), np.zeros(2))
    with pytest.raises(ValueError, match="setpoint"):
        plant.step(np.array([1, 1]), np.array([np.nan, 0.0]), np.zeros(2))
    with pytest.raises(ValueError, match="f_ext"):
        plant.step(np.array([1, 1]), np.zeros(2), np.array([np.inf, 0.0]))
    with pytest.raises(ValueError):
        plant.step(np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="n = 3"):
        Plant([P, P], 3)
    with pytest.raises(ValueError, match="dt"):
        Plant([P, P.replace(n_sub=2 * P.n_sub)])


def test_spool_stuck_freezes_spool():
    plant = Plant(P, 2)
    _run(plant, 20, DriveMode.SPOOL_POSITION, 1e-4)
    plant.spool_stuck[0] = True
    x0 = plant.state.X.copy()
    _run(plant, 20, DriveMode.SPOOL_POSITION, -1e-4)
    assert plant.state.X[0] == x0[0]
    assert plant.state.X[1] == pytest.approx(-1e-4, rel=0.02)


def test_supply_loss_is_seen_and_slows_follower():
    plant = Plant(P, 2)
    plant.supply_factor = np.array([1.0, 0.05])
    _run(plant, 3, DriveMode.SPOOL_POSITION, 2e-4)
    s = plant.state
    assert s.P_supply[1] == pytest.approx(0.05 * P.P_s)
    assert s.E[1] < 0.5 * s.E[0]


def test_leak_factor_increases_creep():
    ys = []
    for lf in (1.0, 50.0):
        plant = Plant(P)
        plant.leak_factor = lf
        _run(plant, 50, DriveMode.NEUTRAL, 0.0, 100.0)
        ys.append(plant.state.Y[0] - P.Y0)
    assert ys[1] < ys[0] < 0  # pushed towards A, faster with more leakage


def test_simulate_shapes():
    tr = simulate(P, 4, DriveMode.SPOOL_POSITION, 1e-4)
    m = 4 * P.n_sub + 1
    assert tr["t"].shape == (m,) and tr["Y"].shape == (m, 1)
    assert tr["t"][-1] == pytest.approx(4 * P.dt)


_modes = st.sampled_from([int(m) for m in DriveMode])
_setpoints = st.floats(-1e3, 1e3, allow_nan=False) | st.sampled_from([0.0, 2e-4, -2e-4, 3.0, -3.0, 1e9])
_forces = st.floats(-5e4, 5e4, allow_nan=False)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seq=st.lists(st.tuples(_modes, _setpoints, _forces, st.integers(1, 40)), min_size=1, max_size=6),
    leak=st.floats(0.0, 100.0),
    supply=st.floats(0.0, 1.0),
    stuck=st.booleans(),
)
def test_fuzz_any_command_sequence_stays_physical(seq, leak, supply, stuck):
    """Whatever the firmware asks and the load does: finite, no pressure below p_v, within the stops."""
    plant = Plant(P)
    plant.leak_factor = leak
    plant.supply_factor = supply
    plant.spool_stuck = stuck
    p_v = P.p_vap - P.p_atm
    for mode, sp, fx, ticks in seq:
        for _ in range(ticks):
            plant.step(mode, sp, fx)
            s = plant.state
            vals = np.concatenate([getattr(s, k) for k in PlantState.FIELDS])
            assert np.all(np.isfinite(vals))
            assert s.P_A[0] >= p_v and s.P_B[0] >= p_v
            assert abs(s.X[0]) <= P.X_lim + 1.1 * P.i_max * P.K_f / P.k_stop_s  # penalty stop
            assert abs(s.E[0]) <= P.E_max * 1.05
            assert -0.01 < s.Y[0] < P.stroke + 0.01
