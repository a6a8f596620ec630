"""The firmware of one IEHA node: state machine, watchdog, E2E accounting, limits, faults, parameter access.

One :meth:`Firmware.step` per device tick (1 ms). It sees only what a real controller board sees: the decoded
command of this tick (signal values in SI), the reasons why other Command frames were rejected, parameter
requests, and the sensor readings sampled at the start of the tick. It decides what the voice-coil inner loop
is asked to do (``drive_mode``, ``drive_setpoint``) for the plant step that follows.

Pure and deterministic: no I/O, no clock, no randomness. The tick itself is compiled
(``_firmware_kernel.firmware_step``) and runs over arrays: a :class:`FirmwareBatch` holds the state of n
nodes, one column each, and a :class:`Firmware` is a view onto its column (a standalone ``Firmware(...)`` is
a batch of one). Parameter access is served here in Python, before the compiled step of the tick.

State machine (docs/firmware.md has the diagram and the fault table)::

    BOOT --(boot_ticks elapsed)--> DISABLED --(valid command, Mode SPOOL_POSITION|COIL_CURRENT)--> ENABLED
    ENABLED --(valid command, Mode DISABLED)--> DISABLED
    DISABLED|ENABLED --(fault)--> FAULT --(FaultReset rising edge, Mode DISABLED, cause gone)--> DISABLED

Within one tick: parameter requests are served first, then the monitors evaluate the readings, then this
tick's rejections are counted (they are taken to precede the tick's valid command), then the valid command is
applied, then the watchdog and the monitors may raise a fault, last the drive request follows from the state.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from enum import IntEnum

import numpy as np

from firmware_model import _firmware_kernel as K
from firmware_model.firmware_params import (
    PARAM_TABLE,
    TICK_S,
    ActuatorLimits,
    FirmwareParams,
    ParamAccess,
    ParamIndex,
    ParamRequest,
    ParamStatus,
    firmware_version_number,
)
from firmware_model.types import DeviceState, DriveMode, FaultCode, Mode

#: Rejection reasons of Command frames the codec/E2E check reports (NodeInput.rejections).
REJECTION_REASONS = ("crc", "counter", "wrong_dlc", "out_of_range", "nan", "malformed")
#: Reasons the firmware adds itself for commands that passed E2E but cannot be used.
INVALID_COMMAND_REASONS = ("invalid_mode", "invalid_setpoint")


class InvalidCommand(IntEnum):
    """FaultData of INVALID_SETPOINT."""

    MODE = 1  # Mode missing, not finite, not integral or not a Mode value
    FAULT_RESET = 2  # FaultReset not finite
    SETPOINT_MISSING = 3  # no setpoint signal for the requested mode
    SETPOINT_NOT_FINITE = 4  # NaN or ±inf setpoint


class SensorCheck(IntEnum):
    """FaultData of SENSOR_IMPLAUSIBLE: which plausibility check failed (the first in this order)."""

    POSITION_RANGE = 1  # beyond the end stops by more than position_range_margin, or not finite
    POSITION_JUMP = 2  # second difference of three readings beyond max_position_accel · dt²
    POSITION_STUCK = 3  # bit-identical reading for stuck_ticks while the pump moves the load
    VELOCITY_RANGE = 4  # |v| > max_velocity, or not finite
    PRESSURE_A_RANGE = 5  # below range − margin, saturated (within margin of full scale), or not finite
    PRESSURE_B_RANGE = 6
    SUPPLY_PRESSURE_RANGE = 7
    ECCENTRICITY_RANGE = 8  # |E| > 1.5 E_max, or not finite
    SPOOL_POSITION_RANGE = 9  # |X| > 1.5 x_max, or not finite
    COIL_CURRENT_RANGE = 10  # |i| > 1.5 i_max, or not finite


class Direction(IntEnum):
    """Which chamber (OVER_PRESSURE) or which end (POSITION_LIMIT, END_STOP_SPEED) a monitor saw."""

    A_OR_MIN = 1  # chamber A / the y_min end
    B_OR_MAX = 2  # chamber B / the y_max end


# Enum members by value (tuple lookups on the per-tick path, no Enum construction).
_STATES = tuple(DeviceState)
_FAULTS = tuple(FaultCode)
_MODES = tuple(Mode)
_DRIVES = tuple(DriveMode)
_FAULT_CODES = _FAULTS[1:]
_REASONS = REJECTION_REASONS + INVALID_COMMAND_REASONS
_REJ_COL = {r: k for k, r in enumerate(REJECTION_REASONS)}
_REJ_X = {r: k for k, r in enumerate(INVALID_COMMAND_REASONS)}
_MODE_F = {int(m): float(m) for m in Mode}  # a float key 1.0 hashes like 1; NaN, ±inf, 1.5 miss (-> NaN)
_NAN = math.nan


class FirmwareBatch:
    """The firmware of n nodes: state, configuration and counters in arrays (column c = node c), one
    compiled call per tick (:meth:`step`). ``members``: the per-node :class:`Firmware` views.

    Inputs of a tick go into ``cf``/``ci``/``rej``/``rejx``/``meas`` (layout in ``_firmware_kernel``), either
    directly (``DeviceBatch.io``) or from dicts and reason strings (:meth:`load_command`,
    :meth:`load_rejections`); parameter requests are served per node (``Firmware.serve_param``) first.
    """

    def __init__(
        self,
        node_ids: Sequence[int],
        params: Sequence[FirmwareParams | None],
        limits: Sequence[ActuatorLimits | None],
        _members: Sequence[Firmware] | None = None,
    ) -> None:
        n = len(node_ids)
        self.n = n
        self.F = np.zeros((K.NF, n))
        self.I = np.zeros((K.NI, n), dtype=np.int64)
        self.meas = np.zeros((9, n))  # sensors.CHANNELS order
        self.cf = np.zeros((4, n))
        self.ci = np.zeros((3, n), dtype=np.int8)
        self.rej = np.zeros((n, K.NREJ), dtype=np.int64)
        self.rejx = np.zeros((n, 3), dtype=np.int64)
        self.emerg = np.zeros((n, K.MAX_EMERG, 2))
        self.responses: list[list[dict[str, float]]] = [[] for _ in range(n)]
        self.extra_rejections: list[dict[str, int]] = [{} for _ in range(n)]  # reasons nobody defined
        self.F[[K.F_PREV_POS, K.F_PREV2_POS, K.F_STUCK_VALUE]] = math.nan
        self.I[K.I_STATE] = int(DeviceState.BOOT)
        self.I[K.I_TICK] = -1
        members = list(_members) if _members is not None else [Firmware.__new__(Firmware) for _ in range(n)]
        for c, (fw, nid, p, lim) in enumerate(zip(members, node_ids, params, limits, strict=True)):
            fw._bind(self, c, nid, p, lim)
        self.members = members

    def step(self, lo: int = 0, hi: int | None = None) -> None:
        """One tick of nodes lo..hi-1 on the loaded inputs (clears the command latch and rejections)."""
        K.firmware_step(lo, self.n if hi is None else hi, self.meas, self.cf, self.ci, self.rej, self.rejx,
                        self.F, self.I, self.emerg)  # fmt: skip

    def load_command(self, c: int, cmd: Mapping[str, float]) -> None:
        """Latch a decoded Command dict for node ``c``: only the signals the firmware will read for its Mode
        (a missing or invalid Mode -> NaN, "invalid_mode"; a missing FaultReset -> 0; a missing setpoint ->
        has_* = 0)."""
        cf, ci = self.cf, self.ci
        ci[K.CI_CMD, c] = 1
        m = _MODE_F.get(cmd.get("Mode"), _NAN)
        cf[K.CF_MODE, c] = m
        if m != m:
            return
        cf[K.CF_RESET, c] = cmd.get("FaultReset", 0.0)
        if m == 1.0:
            sp = cmd.get("SpoolPositionSetpoint")
            row, has = K.CF_SPOOL, K.CI_HAS_SPOOL
        elif m == 2.0:
            sp = cmd.get("CoilCurrentSetpoint")
            row, has = K.CF_CURRENT, K.CI_HAS_CURRENT
        else:
            return
        if sp is None:
            ci[has, c] = 0
        else:
            ci[has, c] = 1
            cf[row, c] = sp

    def load_rejections(self, c: int, rejections: Sequence[str]) -> None:
        """Count this tick's rejection reasons for node ``c`` (an unknown reason is kept by name)."""
        for reason in rejections:
            k = _REJ_COL.get(reason)
            if k is not None:
                self.rej[c, k] += 1
                continue
            k = _REJ_X.get(reason, 2)
            self.rejx[c, k] += 1
            if k == 2:
                extra = self.extra_rejections[c]
                extra[reason] = extra.get(reason, 0) + 1


def _row(k: int, doc: str, conv: type = int) -> property:
    return property(lambda self: conv(self._I[k, self._c]), doc=doc)


class Firmware:
    """One node's firmware. ``limits``: the actuator's physical facts; ``params``: its configuration.

    Outputs of the last :meth:`step` (read them after each call): ``state``, ``fault``, ``fault_data``,
    ``drive_mode``/``drive_setpoint`` (for ``Plant.step``), ``emergencies`` (list of {FaultCode, FaultData}),
    ``param_responses`` (list of {ParamIndex, ParamAccess, ParamStatus, ParamValue}), ``tick`` (index of
    the last tick since power-on, from 0: its sensor sample is the one taken at t = tick · TICK_S).

    A view onto column ``c`` of a :class:`FirmwareBatch` (``DeviceBatch`` steps all its nodes in one call);
    ``Firmware(node_id, params, limits)`` makes a batch of one. The outputs and counters are read-only.
    """

    __slots__ = ("_F", "_I", "_b", "_c", "limits", "node_id", "params", "version")

    def __init__(
        self, node_id: int, params: FirmwareParams | None = None, limits: ActuatorLimits | None = None
    ) -> None:
        FirmwareBatch([node_id], [params], [limits], _members=[self])

    def _bind(
        self, batch: FirmwareBatch, c: int, node_id: int, params: FirmwareParams | None,
        limits: ActuatorLimits | None,
    ) -> None:  # fmt: skip
        self.node_id = int(node_id)
        self.limits = limits if limits is not None else ActuatorLimits()
        self.params = (params if params is not None else FirmwareParams()).resolved(self.limits)
        self.version = firmware_version_number()
        self._b, self._c, self._F, self._I = batch, c, batch.F, batch.I
        self._apply_config()

    # ------------------------------------------------------------------ outputs of the last tick
    @property
    def state(self) -> DeviceState:
        return _STATES[self._I[K.I_STATE, self._c]]

    @property
    def fault(self) -> FaultCode:
        return _FAULTS[self._I[K.I_FAULT, self._c]]

    @property
    def mode(self) -> Mode:
        """Mode of the active setpoint (ENABLED only)."""
        return _MODES[self._I[K.I_MODE, self._c]]

    @property
    def drive_mode(self) -> DriveMode:
        return _DRIVES[self._I[K.I_DRIVE, self._c]]

    @property
    def fault_data(self) -> float:
        return float(self._F[K.F_FAULT_DATA, self._c])

    @property
    def setpoint(self) -> float:
        """Clamped setpoint of ``mode``, SI."""
        return float(self._F[K.F_SETPOINT, self._c])

    @property
    def drive_setpoint(self) -> float:
        return float(self._F[K.F_DRIVE_SP, self._c])

    @property
    def emergencies(self) -> list[dict[str, float]]:
        c = self._c
        k = self._I[K.I_N_EMERG, c]
        return [{"FaultCode": int(code), "FaultData": data} for code, data in self._b.emerg[c, :k].tolist()]

    @property
    def param_responses(self) -> list[dict[str, float]]:
        return self._b.responses[self._c]

    @property
    def rejections(self) -> dict[str, int]:
        """Rejected commands by reason (a copy)."""
        rows = self._I[K.I_REJ : K.I_REJ + len(_REASONS), self._c].tolist()
        counts = dict(zip(_REASONS, rows, strict=True))
        extra = self._b.extra_rejections[self._c]
        if extra:
            for reason, n in extra.items():
                counts[reason] = counts.get(reason, 0) + n
        return counts

    @property
    def faults_raised(self) -> dict[FaultCode, int]:
        """Faults raised by code (a copy)."""
        rows = self._I[K.I_FAULTS : K.I_FAULTS + len(_FAULT_CODES), self._c].tolist()
        return dict(zip(_FAULT_CODES, rows, strict=True))

    tick = _row(K.I_TICK, "index of the last tick since power-on (-1 before the first)")
    valid_commands = _row(K.I_VALID, "valid commands applied")
    ignored_commands = _row(K.I_IGNORED, "valid commands that arrived during BOOT")
    clamped_setpoints = _row(K.I_CLAMPED, "setpoints clamped to ±x_max / ±i_max")
    watchdog_trips = _row(K.I_WD_TRIPS, "COMMAND_TIMEOUT faults")
    fault_resets = _row(K.I_RESETS, "faults cleared by a reset")
    fault_resets_refused = _row(K.I_RESETS_REFUSED, "reset edges refused (cause active or Mode not DISABLED)")
    param_writes_refused_enabled = _row(K.I_PARAM_REFUSED, "guarded writes answered WRONG_STATE")

    # ------------------------------------------------------------------ configuration
    def _apply_config(self) -> None:
        """Write the per-tick thresholds derived from params and limits (after init and every write)."""
        p, lim = self.params, self.limits
        FV, IV, c = self._F, self._I, self._c
        IV[K.I_WD, c] = max(1, round(p.watchdog_timeout / TICK_S))
        IV[K.I_K, c] = int(p.e2e_max_consecutive_errors)
        FV[K.F_POS_LO, c] = lim.y_min - p.position_range_margin
        FV[K.F_POS_HI, c] = lim.y_max + p.position_range_margin
        FV[K.F_JUMP, c] = p.max_position_accel * TICK_S * TICK_S
        FV[K.F_VMAX, c] = p.max_velocity
        FV[K.F_P_LO, c] = lim.p_sensor_min - p.pressure_range_margin
        FV[K.F_P_HI, c] = lim.p_sensor_max - p.pressure_range_margin  # saturated: full scale
        FV[K.F_E_HI, c] = 1.5 * lim.e_max
        FV[K.F_X_HI, c] = 1.5 * lim.x_max
        FV[K.F_I_HI, c] = 1.5 * lim.i_max
        FV[K.F_STUCK_E, c] = p.stuck_eccentricity_fraction * lim.e_max
        FV[K.F_MOVE_E, c] = 0.05 * lim.e_max
        FV[K.F_P_LIMIT, c] = p.pressure_limit
        FV[K.F_P_RESET, c] = p.pressure_reset_fraction * p.pressure_limit
        FV[K.F_SUPPLY_THR, c] = p.supply_loss_fraction * lim.p_supply_nominal
        ilim2 = p.coil_current_limit**2
        i2t_cap = 3.0 * ilim2 * p.i2t_overload_time
        FV[K.F_ILIM2_DT, c] = ilim2 * TICK_S
        FV[K.F_I2T_CAP, c] = i2t_cap
        FV[K.F_I2T_RESET, c] = p.i2t_reset_fraction * i2t_cap
        FV[K.F_ES_LO, c] = lim.y_min + p.end_stop_zone
        FV[K.F_ES_HI, c] = lim.y_max - p.end_stop_zone
        FV[K.F_ES_V, c] = p.end_stop_speed_max
        FV[K.F_SL_LO, c] = p.position_soft_limit_min
        FV[K.F_SL_HI, c] = p.position_soft_limit_max
        FV[K.F_EPS, c] = p.limit_velocity_epsilon
        FV[K.F_X_MAX, c] = lim.x_max
        FV[K.F_I_MAX, c] = lim.i_max
        IV[K.I_STUCK_N, c] = p.stuck_ticks
        IV[K.I_OP_N, c] = p.pressure_debounce_ticks
        IV[K.I_SUP_N, c] = p.supply_debounce_ticks
        IV[K.I_LIM_N, c] = p.limit_debounce_ticks
        IV[K.I_BOOT_N, c] = p.boot_ticks

    def param_value(self, index: int) -> float:
        """Current value of a parameter in its wire unit (KeyError for an unknown index)."""
        spec = PARAM_TABLE[index]
        if spec.index == ParamIndex.FIRMWARE_VERSION:
            return float(self.version)
        if spec.index == ParamIndex.NODE_ID:
            return float(self.node_id)
        return spec.to_wire(getattr(self.params, spec.attr))

    def serve_param(self, req: ParamRequest) -> dict[str, float]:
        """Answer one request: {ParamIndex, ParamAccess, ParamStatus, ParamValue}, value in force afterwards.

        Unknown index -> UNKNOWN_INDEX (value 0); access neither READ nor WRITE -> WRONG_ACCESS; write to
        FirmwareVersion/NodeId -> READ_ONLY; write not finite, not integral (integer parameters), outside the
        range, or soft limits that would break min < max -> OUT_OF_RANGE; an acceptable write to a guarded
        (protection) parameter while ENABLED -> WRONG_STATE, so a controller (or a noisy bus) cannot lengthen
        the watchdog or lift a limit while the actuator moves. A refused write changes nothing. Every request
        gets exactly one answer.
        """
        index = int(req.index) if math.isfinite(req.index) and req.index == int(req.index) else -1
        valid_access = req.access in (ParamAccess.READ, ParamAccess.WRITE)
        access = int(req.access) if valid_access else int(ParamAccess.READ)
        spec = PARAM_TABLE.get(index)
        if spec is None:
            return {"ParamIndex": max(index, 0), "ParamAccess": access,
                    "ParamStatus": int(ParamStatus.UNKNOWN_INDEX), "ParamValue": 0.0}
        status = ParamStatus.OK
        if req.access == ParamAccess.WRITE:
            if not spec.writable:
                status = ParamStatus.READ_ONLY
            elif not spec.check(req.value, self.limits) or not self._consistent(spec.index, req.value):
                status = ParamStatus.OUT_OF_RANGE
            elif spec.guarded and self._I[K.I_STATE, self._c] == DeviceState.ENABLED:
                status = ParamStatus.WRONG_STATE
                self._I[K.I_PARAM_REFUSED, self._c] += 1
            else:
                setattr(self.params, spec.attr, spec.to_si(req.value))
                self._apply_config()
        elif req.access != ParamAccess.READ:
            status = ParamStatus.WRONG_ACCESS
        return {"ParamIndex": index, "ParamAccess": access, "ParamStatus": int(status),
                "ParamValue": self.param_value(index)}

    def _consistent(self, index: ParamIndex, wire: float) -> bool:
        si = wire * 1e-3
        if index == ParamIndex.POSITION_SOFT_LIMIT_MIN:
            return si < self.params.position_soft_limit_max
        if index == ParamIndex.POSITION_SOFT_LIMIT_MAX:
            return si > self.params.position_soft_limit_min
        return True

    # ------------------------------------------------------------------ the tick
    def step(
        self,
        command: Mapping[str, float] | None,
        rejections: Sequence[str],
        param_requests: Sequence[ParamRequest],
        position: float,
        velocity: float,
        p_a: float,
        p_b: float,
        spool_position: float,
        eccentricity: float,
        coil_current: float,
        supply_pressure: float,
    ) -> None:
        """Run one device tick of this node alone on this tick's inputs and the sensor readings sampled at
        its start (SI). Parameter requests first, then the compiled step (``_firmware_kernel``)."""
        b, c = self._b, self._c
        b.responses[c] = [self.serve_param(r) for r in param_requests] if param_requests else []
        m = b.meas
        m[0, c], m[1, c], m[2, c], m[3, c] = position, velocity, p_a, p_b
        m[4, c], m[5, c], m[6, c], m[7, c] = spool_position, eccentricity, coil_current, supply_pressure
        if command is not None:
            b.load_command(c, command)
        if rejections:
            b.load_rejections(c, rejections)
        b.step(c, c + 1)

    def cause_active(self) -> bool:
        """Is the cause of the active fault still present (measured this tick)? Decides a fault reset."""
        return bool(K.cause_active(self._F, self._I, self._c))

    # ------------------------------------------------------------------ introspection
    def counters(self) -> dict[str, object]:
        """Snapshot of the event counters (copies)."""
        IV, FV, c = self._I, self._F, self._c
        return {
            "rejections": self.rejections,
            "valid_commands": int(IV[K.I_VALID, c]),
            "ignored_commands": int(IV[K.I_IGNORED, c]),
            "clamped_setpoints": int(IV[K.I_CLAMPED, c]),
            "watchdog_trips": int(IV[K.I_WD_TRIPS, c]),
            "faults_raised": {code.name: n for code, n in self.faults_raised.items()},
            "fault_resets": int(IV[K.I_RESETS, c]),
            "fault_resets_refused": int(IV[K.I_RESETS_REFUSED, c]),
            "param_writes_refused_enabled": int(IV[K.I_PARAM_REFUSED, c]),
            "consecutive_rejections": int(IV[K.I_CONS, c]),
            "ticks_since_valid_command": int(IV[K.I_TSV, c]),
            "i2t": float(FV[K.F_I2T, c]),
            "i2t_capacity": float(FV[K.F_I2T_CAP, c]),
        }
