"""The IEHA plant: a batch of n actuators advanced one 1 ms device tick per ``step`` call.

Per actuator: voice coil + spool with the device's inner spool-position loop, micro-valve -> carriage follower
(eqs. 7-11), 10-piston radial pump (eqs. 1-5, 14-15), passive distributor, two-chamber cylinder with leakage,
friction, end stops and cavitation (eqs. 6, 12-17). The numerics are in ``_kernel.py`` (module docstring).

Conventions: SI, gauge pressures (0 = reservoir), Y in [0, stroke] with chamber A growing as Y grows,
E > 0 routes the pump flow to chamber A. Pure and deterministic: no I/O, no clock, no randomness.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from firmware_model import _kernel as K
from firmware_model.coil import lti_matrices
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode

__all__ = ["Plant", "PlantState", "kernel_params", "simulate"]

_INT64, _FLOAT64 = np.dtype(np.int64), np.dtype(np.float64)


def kernel_params(params: IEHAParams) -> np.ndarray:
    """The kernel's parameter vector for one actuator (order: ``_kernel.KERNEL_PARAMS``)."""
    derived = {"stroke": params.stroke, "p_v": params.p_vap - params.p_atm}
    return np.array([derived[k] if k in derived else float(getattr(params, k)) for k in K.KERNEL_PARAMS])


_STATE_FIELDS = {
    "Y": (K.S_Y, "m, piston position, 0 .. stroke"),
    "Ydot": (K.S_YD, "m/s"),
    "P_A": (K.S_PA, "Pa (gauge), chamber A (fed when E > 0)"),
    "P_B": (K.S_PB, "Pa (gauge), chamber B"),
    "E": (K.S_E, "m, pump eccentricity (carriage position)"),
    "Edot": (K.S_ED, "m/s"),
    "X": (K.S_X, "m, micro-valve spool position"),
    "Xdot": (K.S_XD, "m/s"),
    "i_coil": (K.S_I, "A, voice-coil current"),
    "u_coil": (K.S_U, "V, voice-coil voltage"),
    "Q_pump": (K.S_QP, "m³/s, pump flow delivered to the cylinder, mean over the last tick; > 0 into A"),
    "P_supply": (K.S_PSUP, "Pa (gauge), valve supply pressure seen, P_s × supply_factor"),
    "P_e1": (K.S_PE1, "Pa (gauge), carriage jack CH_e1"),
    "P_e2": (K.S_PE2, "Pa (gauge), carriage jack CH_e2"),
    "void_A": (K.S_VOIDA, "m³, cavitation void in chamber A"),
    "void_B": (K.S_VOIDB, "m³, cavitation void in chamber B"),
    "W_A": (K.S_WA, "m³, oil in chamber A measured at reservoir pressure (mass/ρ)"),
    "W_B": (K.S_WB, "m³, oil in chamber B measured at reservoir pressure"),
    "vol_pumped_A": (K.S_VPA, "m³, cumulative pump volume delivered into A since reset"),
    "vol_pumped_B": (K.S_VPB, "m³, cumulative pump volume delivered into B since reset"),
    "theta": (K.S_TH, "rad, pump rotor angle in [0, 2π)"),
    "distributor": (K.S_DIST, "1, distributor position in [-1, 1] (> 0: B returns to the reservoir)"),
    "i_ref": (K.S_IREF, "A, current setpoint of the inner loop (last sub-step)"),
    "X_ref": (K.S_XREF, "m, spool setpoint applied (clipped); = X in COIL_CURRENT"),
}


class PlantState:
    """Snapshot of the true plant state at the end of a tick: one read-only (n,) float array per quantity.

    SI, gauge pressures. Fields: ``t`` (s), ``T_oil`` (°C), ``delta_P`` (= P_A − P_B) and the keys of
    ``_STATE_FIELDS`` (Y, Ydot, P_A, P_B, E, Edot, X, Xdot, i_coil, u_coil, Q_pump, P_supply, ...).
    The snapshot is a copy: later ``step`` calls do not change it. ``array`` is the copied (n, NS) state in
    the kernel's column layout (read-only); each field is a (strided) column view of it, built on access.
    """

    __slots__ = ("T_oil", "_t", "_t_arr", "array")
    FIELDS = (*_STATE_FIELDS, "t", "T_oil", "delta_P")

    def __init__(self, st: np.ndarray, t: float, T_oil: np.ndarray) -> None:
        arr = st.copy()  # one copy, C order like the plant's: the sensors' kernel reads it as it is
        arr.flags.writeable = False
        self.array = arr
        self._t = t
        self._t_arr: np.ndarray | None = None
        self.T_oil = T_oil

    @property
    def t(self) -> np.ndarray:
        """s, time of the snapshot, per actuator."""
        if self._t_arr is None:
            t = np.full(self.array.shape[0], self._t)
            t.flags.writeable = False
            self._t_arr = t
        return self._t_arr

    @property
    def delta_P(self) -> np.ndarray:
        return self.array[:, K.S_PA] - self.array[:, K.S_PB]

    def as_dict(self) -> dict[str, np.ndarray]:
        return {k: getattr(self, k) for k in self.FIELDS}

    def __repr__(self) -> str:
        return f"PlantState(t={self._t:.6f}, n={self.array.shape[0]})"


def _row_property(idx: int, doc: str) -> property:
    return property(lambda self: self.array[:, idx], doc=doc)


for _name, (_idx, _doc) in _STATE_FIELDS.items():
    setattr(PlantState, _name, _row_property(_idx, _doc))


def _as_param_list(params: IEHAParams | Sequence[IEHAParams], n: int | None) -> list[IEHAParams]:
    if isinstance(params, IEHAParams):
        plist = [params] * (1 if n is None else n)
    else:
        plist = list(params)
        if not all(isinstance(p, IEHAParams) for p in plist):
            raise TypeError("params must be an IEHAParams or a sequence of IEHAParams")
        if n is not None and n != len(plist):
            raise ValueError(f"n = {n} but {len(plist)} parameter sets were given")
    if not plist:
        raise ValueError("a Plant needs at least one actuator")
    for p in plist[1:]:
        if p.dt != plist[0].dt or p.n_sub != plist[0].n_sub:
            raise ValueError("all actuators of one Plant must share dt and n_sub (one common tick)")
    return plist


class Plant:
    """A batch of n actuators. ``params`` is one IEHAParams for all, or a sequence (one per actuator).

    Fault modifiers, (n,) arrays settable at any time (in place or by assignment):
    ``leak_factor`` (× internal/external leakage, default 1), ``supply_factor`` (× P_s and P_rp, < 1 = supply
    loss), ``spool_stuck`` (bool: spool frozen where it is; coil still driven).
    """

    def __init__(self, params: IEHAParams | Sequence[IEHAParams], n: int | None = None) -> None:
        self.params_list = _as_param_list(params, n)
        self.params = self.params_list[0]
        self.n = len(self.params_list)
        self.dt = self.params.dt
        self.n_sub = self.params.n_sub
        self._par = np.ascontiguousarray(np.stack([kernel_params(p) for p in self.params_list]))
        h = self.dt / self.n_sub
        self._lti = np.ascontiguousarray(np.stack([lti_matrices(p, h) for p in self.params_list]))
        self._st = np.zeros((self.n, K.NS))
        self._rp = np.zeros((self.n, max(p.N for p in self.params_list)))
        self._ph = np.zeros((self.n, 2, self._rp.shape[1]))  # piston phases (cos, sin), set by reset
        self._T_oil_ro = np.array([p.T_oil for p in self.params_list])
        self._T_oil_ro.flags.writeable = False
        self._leak = np.ones(self.n)
        self._supf = np.ones(self.n)
        self._stuck = np.zeros(self.n, dtype=np.bool_)
        self._norec = np.zeros((1, 1, K.NR))
        self._shape = (self.n,)
        self.reset()

    # --- fault modifiers ------------------------------------------------------------------------------
    def _set(self, arr: np.ndarray, value: object, name: str) -> None:
        v = np.broadcast_to(np.asarray(value, dtype=arr.dtype), (self.n,))
        if arr.dtype != np.bool_ and (not np.all(np.isfinite(v)) or np.any(v < 0)):
            raise ValueError(f"{name} must be finite and >= 0")
        arr[:] = v

    @property
    def leak_factor(self) -> np.ndarray:
        return self._leak

    @leak_factor.setter
    def leak_factor(self, value: object) -> None:
        self._set(self._leak, value, "leak_factor")

    @property
    def supply_factor(self) -> np.ndarray:
        return self._supf

    @supply_factor.setter
    def supply_factor(self, value: object) -> None:
        self._set(self._supf, value, "supply_factor")

    @property
    def spool_stuck(self) -> np.ndarray:
        return self._stuck

    @spool_stuck.setter
    def spool_stuck(self, value: object) -> None:
        self._set(self._stuck, value, "spool_stuck")

    # --- life cycle -----------------------------------------------------------------------------------
    def reset(self) -> None:
        """Back to t = 0: spool and carriage centred, cylinder at rest at Y0, zero gauge pressure.

        Fault modifiers are not reset (they belong to the scenario, not to the plant's state).
        """
        st = self._st
        st[:] = 0.0
        for a, p in enumerate(self.params_list):
            st[a, K.S_PE1] = st[a, K.S_PE2] = 0.5 * p.P_s  # null equilibrium of the symmetric follower
            st[a, K.S_TH] = p.theta0 % (2.0 * np.pi)
            st[a, K.S_Y] = p.Y0
            st[a, K.S_WA] = p.V_dA + p.S_c * p.Y0
            st[a, K.S_WB] = p.V_dB + p.S_c * (p.stroke - p.Y0)
            st[a, K.S_PSUP] = p.P_s
        K.init_pistons(self._par, st, self._rp, self._ph)
        self.tick_count = 0
        self._snapshot: PlantState | None = None

    def _vec(self, value: object, dtype: type, name: str) -> np.ndarray:
        if (
            type(value) is np.ndarray
            and value.dtype == dtype
            and value.shape == self._shape
            and value.flags.c_contiguous
        ):  # the common case (DeviceBatch, the benchmarks): no conversion
            return value
        arr = np.asarray(value, dtype=dtype)
        if arr.shape != (self.n,):
            if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] != self.n):
                raise ValueError(f"{name}: expected shape ({self.n},), got {arr.shape}")
            arr = np.full(self.n, arr, dtype=dtype)
        return np.ascontiguousarray(arr)

    def _inputs(self, drive_mode: object, setpoint: object, f_ext: object) -> tuple[np.ndarray, ...]:
        mode = self._vec(drive_mode, _INT64, "drive_mode")
        sp = self._vec(setpoint, _FLOAT64, "setpoint")
        fx = self._vec(f_ext, _FLOAT64, "f_ext")
        return self._check(mode, sp, fx)

    def _check(self, mode: np.ndarray, sp: np.ndarray, fx: np.ndarray) -> tuple[np.ndarray, ...]:
        bad = K.check_inputs(mode, sp, fx)  # compiled: numpy reductions cost µs on small arrays
        if bad == 1:
            raise ValueError(f"drive_mode must be DriveMode values (0, 1, 2), got {np.unique(mode).tolist()}")
        if bad == 2:
            raise ValueError("setpoint must be finite where drive_mode is not NEUTRAL")
        if bad == 3:
            raise ValueError("f_ext must be finite")
        return mode, sp, fx  # NaN setpoints of NEUTRAL actuators are never read by the kernel

    def step(
        self, drive_mode: np.ndarray, setpoint: np.ndarray, f_ext: np.ndarray, record: bool = False
    ) -> np.ndarray | None:
        """Advance exactly one tick (dt) for all actuators. Inputs: (n,) arrays (scalars broadcast).

        drive_mode: DriveMode per actuator; setpoint: X* [m] (SPOOL_POSITION) or i* [A] (COIL_CURRENT),
        ignored in NEUTRAL; f_ext: external force F_c [N] opposing positive Y (eq. 17).
        With ``record=True`` returns the sub-step samples, shape (n_sub, n, len(_kernel.REC_NAMES)).
        """
        mode, sp, fx = self._inputs(drive_mode, setpoint, f_ext)
        return self._advance(mode, sp, fx, record)

    def step_arrays(self, mode: np.ndarray, setpoint: np.ndarray, f_ext: np.ndarray) -> None:
        """``step`` for callers that already hold C-contiguous (n,) int64 / float64 / float64 arrays
        (``DeviceBatch``): no conversion, the same compiled validity check."""
        self._check(mode, setpoint, f_ext)
        self._advance(mode, setpoint, f_ext, False)

    def _advance(self, mode: np.ndarray, sp: np.ndarray, fx: np.ndarray, record: bool) -> np.ndarray | None:
        rec = np.zeros((self.n_sub, self.n, K.NR)) if record else self._norec
        K.step_kernel(
            self._par, self._lti, self._st, self._rp, self._ph, mode, sp, fx, self._leak, self._supf,
            self._stuck, self.n_sub, self.dt, rec, record,
        )  # fmt: skip
        self.tick_count += 1
        self._snapshot = None
        return rec if record else None

    @property
    def t(self) -> float:
        return self.tick_count * self.dt

    @property
    def state(self) -> PlantState:
        """A snapshot (read-only copy) of the state at the end of the last tick."""
        if self._snapshot is None:
            self._snapshot = PlantState(self._st, self.t, self._T_oil_ro)
        return self._snapshot


Schedule = float | np.ndarray | Callable[[int, float], object]


def _at(value: Schedule, k: int, t: float) -> object:
    if callable(value):
        return value(k, t)
    arr = np.asarray(value)
    return arr[k] if arr.ndim == 2 else arr


def simulate(
    params: IEHAParams | Sequence[IEHAParams],
    ticks: int,
    drive_mode: Schedule = DriveMode.SPOOL_POSITION,
    setpoint: Schedule = 0.0,
    f_ext: Schedule = 0.0,
    n: int | None = None,
    plant: Plant | None = None,
) -> dict[str, np.ndarray]:
    """Run ``ticks`` ticks and return the time series at sub-step resolution (plus the initial sample).

    Each schedule is a constant (scalar or (n,)), a (ticks, n) array, or a callable ``f(k, t) -> value``
    evaluated at the start of tick k (t = k·dt). Returns ``t`` (m,) and each of ``_kernel.REC_NAMES`` as
    (m, n) arrays, m = ticks·n_sub + 1.
    """
    plant = plant or Plant(params, n)
    s0 = plant.state
    first = np.stack(
        [s0.X, s0.E, np.zeros(plant.n), s0.P_A, s0.P_B, s0.Y, s0.Ydot, s0.i_coil, s0.u_coil, s0.P_e1, s0.P_e2,
         s0.Xdot, s0.Edot], axis=-1,
    )[None]  # fmt: skip
    chunks = [first]
    t0 = plant.t
    for k in range(ticks):
        t = plant.t
        rec = plant.step(_at(drive_mode, k, t), _at(setpoint, k, t), _at(f_ext, k, t), record=True)
        chunks.append(rec)
    data = np.concatenate(chunks, axis=0)
    h = plant.dt / plant.n_sub
    out = {"t": t0 + h * np.arange(data.shape[0])}
    for c, name in enumerate(K.REC_NAMES):
        out[name] = data[:, :, c]
    return out
