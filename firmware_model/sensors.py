"""What the device measures: true plant state -> sensor readings, with resolution, noise, offsets and faults.

All randomness comes from one ``numpy.random.Generator(PCG64(seed))``; every ``measure`` call uses the same
number of normals (two per channel and actuator: the channel's noise, then a unit normal for injected extra
noise) whatever the fault settings, so injecting a fault on one channel never shifts the noise of another:
identical seed + identical calls = bit-identical readings. The normals are drawn ahead in blocks of
``BLOCK_TICKS`` ticks (one generator call per block instead of per tick); a block holds exactly the numbers
the per-tick draws would give, in the same order (tick k: the channel noise z[channel, actuator], then the
extra noise zx[channel, actuator]), so the readings are the same bits as with one draw per tick.

Channels (SI, gauge pressures): ``position`` (encoder, quantised to ``enc_res``), ``velocity`` (as the device
firmware derives it: difference of the measured position over one tick, first-order low-pass at ``vel_fc``),
``p_a``, ``p_b`` (per-sensor offset drawn once from N(0, p_offset_std), noise ``p_noise``, clipped to the
transducer range [p_min, p_max], quantised to ``p_res``), ``spool_position``, ``eccentricity``,
``coil_current``, ``supply_pressure``, ``oil_temperature`` (noise only).

Fault modifiers, (n,) arrays per channel, settable at any time: ``bias[ch]`` (added, SI), ``noise[ch]``
(extra noise std, SI), ``stuck[ch]`` (bool: the output holds its last value). Each is a row of one (9, n)
array the compiled kernel reads; writing in place (``bias["p_a"][i] = 2e5``) or assigning a channel
(``bias["p_a"] = values``, copied into the row) both work.
Example: ``sensors.bias["p_a"][i] = 2e5`` adds 2 bar to actuator i's chamber-A pressure reading.

Cost: one compiled call per tick (``_measure_kernel``); numpy calls on (n,) arrays cost ~1 µs each, which is
what the per-channel numpy version spent (~30 calls per tick).
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence

import numpy as np
from numba import njit

from firmware_model import _kernel as K
from firmware_model.plant import PlantState
from firmware_model.plant_params import IEHAParams

__all__ = ["BLOCK_TICKS", "CHANNELS", "Measurements", "Sensors"]

CHANNELS = (
    "position", "velocity", "p_a", "p_b", "spool_position", "eccentricity", "coil_current",
    "supply_pressure", "oil_temperature",
)  # fmt: skip
_CH_INDEX = {ch: k for k, ch in enumerate(CHANNELS)}
NCH = len(CHANNELS)
BLOCK_TICKS = 64  # ticks of normals drawn per generator call

# Row indices (module-level ints: compile-time constants in the kernel).
C_POS, C_VEL, C_PA, C_PB, C_X, C_E, C_I, C_PSUP, C_T = range(NCH)
_S_Y, _S_PA, _S_PB, _S_X, _S_E, _S_I, _S_PSUP = K.S_Y, K.S_PA, K.S_PB, K.S_X, K.S_E, K.S_I, K.S_PSUP


class Measurements:
    """One tick of sensor readings, (n,) float arrays, SI (m, m/s, Pa gauge, A, °C).

    Fields: the names of ``CHANNELS`` (``position``, ``velocity``, ``p_a``, ...), views of one (9, n) array
    ``rows`` (row order = ``CHANNELS``) that no later ``measure`` call changes.
    """

    __slots__ = ("rows",)

    def __init__(self, rows: np.ndarray) -> None:
        self.rows = rows

    def as_dict(self) -> dict[str, np.ndarray]:
        return {ch: self.rows[k] for k, ch in enumerate(CHANNELS)}

    def __repr__(self) -> str:
        return f"Measurements(n={self.rows.shape[1]})"


for _k, _ch in enumerate(CHANNELS):
    setattr(Measurements, _ch, property(lambda self, _k=_k: self.rows[_k], doc=f"{_ch} reading (SI)"))


class _Rows(Mapping[str, np.ndarray]):
    """Channel name -> row view of a (len(names), n) array; item assignment copies into the row."""

    __slots__ = ("_arr", "_idx", "_views")

    def __init__(self, arr: np.ndarray, names: Sequence[str]) -> None:
        self._arr = arr
        self._idx = {name: k for k, name in enumerate(names)}
        self._views = {name: arr[k] for name, k in self._idx.items()}

    def __getitem__(self, name: str) -> np.ndarray:
        return self._views[name]

    def __setitem__(self, name: str, value: object) -> None:
        self._arr[self._idx[name]] = value  # KeyError for an unknown channel, broadcast like numpy

    def __iter__(self) -> Iterator[str]:
        return iter(self._views)

    def __len__(self) -> int:
        return len(self._views)

    def __repr__(self) -> str:
        return f"{{{', '.join(f'{k!r}: {v!r}' for k, v in self._views.items())}}}"


# Rows of the per-actuator configuration array ``cfg`` (one kernel argument instead of eight: each argument
# of a compiled call costs ~70 ns of dispatch).
R_RES, R_ALPHA, R_DT, R_PMIN, R_PMAX, R_PRES, R_OFF_A, R_OFF_B = range(8)
R_STD = 8  # R_STD + channel: noise std of that channel
NCFG = R_STD + NCH


@njit(cache=True)
def _measure_kernel(st, t_oil, zz, cfg, mod, stuck, mem, has_last, out):
    """Readings of plant state ``st`` (n, NS) into ``out`` (9, n).

    ``zz`` (2, 9, n): this tick's unit normals, channel noise z then extra noise zx; ``cfg`` (NCFG, n):
    resolution, filter, range, offsets, noise std; ``mod`` (2, 9, n): bias, extra-noise std; ``stuck``
    (9, n); ``mem`` (10, n): the last outputs (rows 0..8) and the velocity filter state (row 9), updated in
    place. Element by element the same expressions, in the same order, as the former per-channel numpy code
    (hence the same bits): faults enter before the transducer range and the ADC (a biased sensor still
    saturates); a stuck channel repeats its last output; velocity differentiates the (possibly faulty)
    position reading.
    """
    n = st.shape[0]
    z, zx = zz[0], zz[1]
    bias, noise = mod[0], mod[1]
    for a in range(n):
        # position: encoder quantisation, then bias / extra noise
        r = cfg[R_RES, a]
        v = np.rint(st[a, _S_Y] / r) * r
        out[C_POS, a] = v + bias[C_POS, a] + noise[C_POS, a] * zx[C_POS, a]
        # pressures: offset + noise + faults, transducer range, ADC
        for c, s, o in ((C_PA, _S_PA, R_OFF_A), (C_PB, _S_PB, R_OFF_B)):
            v = st[a, s] + cfg[o, a] + cfg[R_STD + c, a] * z[c, a] + bias[c, a] + noise[c, a] * zx[c, a]
            if v < cfg[R_PMIN, a]:
                v = cfg[R_PMIN, a]
            elif v > cfg[R_PMAX, a]:
                v = cfg[R_PMAX, a]
            q = cfg[R_PRES, a]
            if q > 0.0:
                v = np.rint(v / q) * q
            out[c, a] = v
        # noise-only channels
        for c, s in ((C_X, _S_X), (C_E, _S_E), (C_I, _S_I), (C_PSUP, _S_PSUP)):
            v = st[a, s] + cfg[R_STD + c, a] * z[c, a]
            out[c, a] = v + bias[c, a] + noise[c, a] * zx[c, a]
        v = t_oil[a] + cfg[R_STD + C_T, a] * z[C_T, a]
        out[C_T, a] = v + bias[C_T, a] + noise[C_T, a] * zx[C_T, a]
        if has_last:
            for c in range(NCH):
                if c != C_VEL and stuck[c, a]:
                    out[c, a] = mem[c, a]
        # velocity: the firmware's tick difference of its own position reading, first-order low-pass
        prev = mem[C_POS, a] if has_last else out[C_POS, a]
        vel = mem[NCH, a]
        vel = vel + cfg[R_ALPHA, a] * ((out[C_POS, a] - prev) / cfg[R_DT, a] - vel)
        mem[NCH, a] = vel
        v = vel + bias[C_VEL, a] + noise[C_VEL, a] * zx[C_VEL, a]
        out[C_VEL, a] = mem[C_VEL, a] if (has_last and stuck[C_VEL, a]) else v
        for c in range(NCH):
            mem[c, a] = out[c, a]


class Sensors:
    def __init__(
        self, params: IEHAParams | Sequence[IEHAParams], n: int | None = None, seed: int = 0
    ) -> None:
        plist = [params] * (1 if n is None else n) if isinstance(params, IEHAParams) else list(params)
        if n is not None and len(plist) != n:
            raise ValueError(f"n = {n} but {len(plist)} parameter sets were given")
        self.n = len(plist)
        self.seed = int(seed)
        col = lambda name: np.array([float(getattr(p, name)) for p in plist])  # noqa: E731
        self.dt = plist[0].dt
        cfg = np.zeros((NCFG, self.n))
        cfg[R_RES] = col("enc_res")
        cfg[R_ALPHA] = 1.0 - np.exp(-2.0 * np.pi * col("vel_fc") * self.dt)  # exact 1st-order discretisation
        cfg[R_DT] = self.dt
        cfg[R_PMIN], cfg[R_PMAX], cfg[R_PRES] = col("p_min"), col("p_max"), col("p_res")
        for ch, name in (("p_a", "p_noise"), ("p_b", "p_noise"), ("spool_position", "x_noise"),
                         ("eccentricity", "e_noise"), ("coil_current", "i_noise"),
                         ("supply_pressure", "ps_noise"), ("oil_temperature", "T_noise")):  # fmt: skip
            cfg[R_STD + _CH_INDEX[ch]] = col(name)
        self._cfg = cfg
        self._std = _Rows(cfg[R_STD:], CHANNELS)
        self._p_offset_std = col("p_offset_std")
        self._mod = np.zeros((2, NCH, self.n))
        self._stuck = np.zeros((NCH, self.n), dtype=np.bool_)
        self.bias = _Rows(self._mod[0], CHANNELS)
        self.noise = _Rows(self._mod[1], CHANNELS)
        self.stuck = _Rows(self._stuck, CHANNELS)
        self.p_offset = _Rows(cfg[R_OFF_A : R_OFF_B + 1], ("p_a", "p_b"))
        self._mem = np.zeros((NCH + 1, self.n))  # last outputs, velocity filter state
        self._block = np.empty((BLOCK_TICKS, 2, NCH, self.n))
        self.reset()

    def reset(self) -> None:
        """Re-seed, redraw the pressure offsets, clear the velocity filter and held values (faults stay)."""
        self._rng = np.random.Generator(np.random.PCG64(self.seed))
        self._cfg[R_OFF_A] = self._rng.standard_normal(self.n) * self._p_offset_std
        self._cfg[R_OFF_B] = self._rng.standard_normal(self.n) * self._p_offset_std
        self._has_last = False
        self._mem[:] = 0.0
        self._next = BLOCK_TICKS  # the block is empty: the next tick draws one

    def measure_into(self, st: np.ndarray, t_oil: np.ndarray, out: np.ndarray) -> np.ndarray:
        """Readings of the plant state array ``st`` ((n, NS), ``Plant``'s layout) into ``out`` (9, n).

        The allocation-free path of :meth:`measure` (``DeviceBatch`` passes the plant's own state array).
        This tick's unit normals are ``_block[k]`` (2, 9, n): channel noise z, then extra-noise normals zx.
        """
        k = self._next
        if k == BLOCK_TICKS:
            self._rng.standard_normal(out=self._block)
            k = 0
        self._next = k + 1
        _measure_kernel(
            st, t_oil, self._block[k], self._cfg, self._mod, self._stuck, self._mem, self._has_last, out
        )
        self._has_last = True
        return out

    def measure(self, state: PlantState) -> Measurements:
        """Readings of the state at the end of a tick; call once per tick (the velocity filter assumes dt)."""
        st = state.array if isinstance(state, PlantState) else _state_array(state, self.n)
        out = np.empty((NCH, self.n))
        self.measure_into(st, np.ascontiguousarray(state.T_oil, dtype=float), out)
        return Measurements(out)


def _state_array(state: object, n: int) -> np.ndarray:
    """An (n, NS) state array from any object with the PlantState attributes the sensors read."""
    st = np.full((n, K.NS), math.nan)
    for col, name in ((_S_Y, "Y"), (_S_PA, "P_A"), (_S_PB, "P_B"), (_S_X, "X"), (_S_E, "E"),
                      (_S_I, "i_coil"), (_S_PSUP, "P_supply")):  # fmt: skip
        st[:, col] = getattr(state, name)
    return st
