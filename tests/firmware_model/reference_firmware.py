"""REFERENCE (test helper, not a package module): ``firmware_model/firmware.py`` as of 7cfebfd, the plain
Python implementation before the firmware became one compiled batch step (``_firmware_kernel.py``).
``test_firmware_reference.py`` checks the compiled firmware against it bit for bit; keep it unchanged.

Its logic is kept verbatim; the code tables it shares with the package (the rejection reasons and the
FaultData enums) are imported from ``firmware_model.firmware``: they are the contract, not the logic.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

from firmware_model.firmware import (
    INVALID_COMMAND_REASONS,
    REJECTION_REASONS,
    Direction,
    InvalidCommand,
    SensorCheck,
)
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

# Module-level aliases: the per-tick path avoids Enum attribute lookups and Enum construction.
_BOOT, _DISABLED = DeviceState.BOOT, DeviceState.DISABLED
_ENABLED, _FAULT = DeviceState.ENABLED, DeviceState.FAULT
_ACTIVE = (_DISABLED, _ENABLED)
_NEUTRAL = DriveMode.NEUTRAL
_MODE_OF = {int(m): m for m in Mode}  # a float key 1.0 hashes like 1; NaN, ±inf, 1.5 miss
_DRIVE_OF = {Mode.SPOOL_POSITION: DriveMode.SPOOL_POSITION, Mode.COIL_CURRENT: DriveMode.COIL_CURRENT}


class Firmware:
    """One node's firmware. ``limits``: the actuator's physical facts; ``params``: its configuration.

    Outputs of the last :meth:`step` (read them after each call): ``state``, ``fault``, ``fault_data``,
    ``drive_mode``/``drive_setpoint`` (for ``Plant.step``), ``emergencies`` (list of {FaultCode, FaultData}),
    ``param_responses`` (list of {ParamIndex, ParamAccess, ParamStatus, ParamValue}), ``tick`` (index of
    the last tick since power-on, from 0: its sensor sample is the one taken at t = tick · TICK_S).
    """

    def __init__(
        self, node_id: int, params: FirmwareParams | None = None, limits: ActuatorLimits | None = None
    ) -> None:
        self.node_id = int(node_id)
        self.limits = limits if limits is not None else ActuatorLimits()
        self.params = (params if params is not None else FirmwareParams()).resolved(self.limits)
        self.version = firmware_version_number()

        self.state = DeviceState.BOOT
        self.fault = FaultCode.NONE
        self.fault_data = 0.0
        self.tick = -1
        self.mode = Mode.DISABLED  # mode of the active setpoint (ENABLED only)
        self.setpoint = 0.0  # clamped setpoint of that mode, SI
        self.drive_mode = DriveMode.NEUTRAL
        self.drive_setpoint = 0.0
        self._en_drive = DriveMode.NEUTRAL  # drive mode while ENABLED, set with self.mode
        self.emergencies: list[dict[str, float]] = []
        self.param_responses: list[dict[str, float]] = []

        # command path
        self._ticks_since_valid = 0
        self._consecutive_rejections = 0
        self._prev_fault_reset = False

        # monitors (conditions of this tick; debounce runs; integrators)
        self._prev_pos = math.nan
        self._prev2_pos = math.nan
        self._vel = 0.0
        self._i = 0.0
        self._p_sup = 0.0
        self._stuck_run = 0
        self._stuck_value = math.nan
        self._sensor_cond = 0  # SensorCheck or 0
        self._op_run = 0
        self._op_cond = 0  # Direction or 0
        self._p_peak = 0.0
        self._supply_run = 0
        self._supply_cond = False
        self._supply_low = False
        self._i2t = 0.0
        self._es_run = 0
        self._es_now = 0
        self._sl_run = 0
        self._sl_now = 0

        # counters
        self.rejections: dict[str, int] = dict.fromkeys(REJECTION_REASONS + INVALID_COMMAND_REASONS, 0)
        self.valid_commands = 0
        self.ignored_commands = 0  # valid commands that arrived during BOOT
        self.clamped_setpoints = 0
        self.watchdog_trips = 0
        self.faults_raised: dict[FaultCode, int] = dict.fromkeys(FaultCode, 0)
        del self.faults_raised[FaultCode.NONE]
        self.fault_resets = 0
        self.fault_resets_refused = 0
        self.param_writes_refused_enabled = 0  # guarded writes answered WRONG_STATE

        self._apply_config()

    # ------------------------------------------------------------------ configuration
    def _apply_config(self) -> None:
        """Cache the per-tick thresholds derived from params and limits (after init and every write)."""
        p, lim = self.params, self.limits
        self._wd_ticks = max(1, round(p.watchdog_timeout / TICK_S))
        self._k = int(p.e2e_max_consecutive_errors)
        self._pos_lo = lim.y_min - p.position_range_margin
        self._pos_hi = lim.y_max + p.position_range_margin
        self._jump = p.max_position_accel * TICK_S * TICK_S
        self._vmax = p.max_velocity
        self._p_lo = lim.p_sensor_min - p.pressure_range_margin
        self._p_hi = lim.p_sensor_max - p.pressure_range_margin  # a saturated transducer reads its full scale
        self._e_hi = 1.5 * lim.e_max
        self._x_hi = 1.5 * lim.x_max
        self._i_hi = 1.5 * lim.i_max
        self._stuck_e = p.stuck_eccentricity_fraction * lim.e_max
        self._move_e = 0.05 * lim.e_max
        self._p_limit = p.pressure_limit
        self._p_reset = p.pressure_reset_fraction * p.pressure_limit
        self._supply_thr = p.supply_loss_fraction * lim.p_supply_nominal
        ilim2 = p.coil_current_limit**2
        self._ilim2_dt = ilim2 * TICK_S
        self._i2t_cap = 3.0 * ilim2 * p.i2t_overload_time
        self._i2t_reset = p.i2t_reset_fraction * self._i2t_cap
        self._es_lo = lim.y_min + p.end_stop_zone
        self._es_hi = lim.y_max - p.end_stop_zone
        self._es_v = p.end_stop_speed_max
        self._sl_lo = p.position_soft_limit_min
        self._sl_hi = p.position_soft_limit_max
        self._eps = p.limit_velocity_epsilon
        self._stuck_n = p.stuck_ticks
        self._op_n = p.pressure_debounce_ticks
        self._sup_n = p.supply_debounce_ticks
        self._lim_n = p.limit_debounce_ticks
        self._boot_n = p.boot_ticks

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
            elif spec.guarded and self.state is _ENABLED:
                status = ParamStatus.WRONG_STATE
                self.param_writes_refused_enabled += 1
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
        """Run one device tick on this tick's inputs and the sensor readings sampled at its start (SI)."""
        self.tick += 1
        self.emergencies = []
        self.param_responses = [self.serve_param(r) for r in param_requests] if param_requests else []
        self._monitor(
            position, velocity, p_a, p_b, spool_position, eccentricity, coil_current, supply_pressure
        )

        if self.state is _BOOT:
            if self.tick >= self._boot_n:
                self.state = _DISABLED
            else:
                self._count_rejections(rejections, arm=False)
                if command is not None:
                    self.ignored_commands += 1
                self.drive_mode = _NEUTRAL
                self.drive_setpoint = 0.0
                return

        if rejections:
            self._count_rejections(rejections, arm=True)
        if command is not None and self._apply_command(command):
            self._ticks_since_valid = 0
        else:
            self._ticks_since_valid += 1
            if self.state is _ENABLED and self._ticks_since_valid >= self._wd_ticks:
                self.watchdog_trips += 1
                self._raise(FaultCode.COMMAND_TIMEOUT, self._ticks_since_valid * TICK_S)

        if self.state is not _FAULT:
            self._raise_monitored()

        if self.state is _ENABLED:
            self.drive_mode = self._en_drive
            self.drive_setpoint = self.setpoint
        else:
            self.drive_mode = _NEUTRAL
            self.drive_setpoint = 0.0

    # ------------------------------------------------------------------ command path
    def _count_rejections(self, rejections: Sequence[str], arm: bool) -> None:
        counts = self.rejections
        for reason in rejections:
            counts[reason] = counts.get(reason, 0) + 1
        if not arm or not rejections:
            return
        self._consecutive_rejections += len(rejections)
        if self._consecutive_rejections >= self._k and self.state in _ACTIVE:
            self._raise(FaultCode.E2E_ERRORS, float(self._consecutive_rejections))

    def _apply_command(self, cmd: Mapping[str, float]) -> bool:
        """Apply a decoded Command; False if its content is unusable (then it does not feed the watchdog)."""
        mode = _MODE_OF.get(cmd.get("Mode"))
        if mode is None:
            return self._invalid("invalid_mode", InvalidCommand.MODE)
        raw_reset = cmd.get("FaultReset", 0.0)
        if not math.isfinite(raw_reset):
            return self._invalid("invalid_mode", InvalidCommand.FAULT_RESET)
        setpoint = 0.0
        if mode is not Mode.DISABLED:
            if mode is Mode.SPOOL_POSITION:
                sp, lim = cmd.get("SpoolPositionSetpoint"), self.limits.x_max
            else:
                sp, lim = cmd.get("CoilCurrentSetpoint"), self.limits.i_max
            if sp is None:
                return self._invalid("invalid_setpoint", InvalidCommand.SETPOINT_MISSING)
            if not math.isfinite(sp):
                return self._invalid("invalid_setpoint", InvalidCommand.SETPOINT_NOT_FINITE)
            if sp > lim:
                sp = lim
                self.clamped_setpoints += 1
            elif sp < -lim:
                sp = -lim
                self.clamped_setpoints += 1
            setpoint = float(sp)

        self.valid_commands += 1
        self._consecutive_rejections = 0
        reset = raw_reset >= 0.5
        edge = reset and not self._prev_fault_reset
        self._prev_fault_reset = reset

        if self.state is _FAULT:
            if edge:
                if mode is Mode.DISABLED and not self.cause_active():
                    self._clear_fault()
                else:
                    self.fault_resets_refused += 1
        elif mode is Mode.DISABLED:
            self.state = _DISABLED
            self.mode = mode
            self.setpoint = 0.0
        else:
            self.state = _ENABLED
            if mode is not self.mode:
                self.mode = mode
                self._en_drive = _DRIVE_OF[mode]
            self.setpoint = setpoint
        return True

    def _invalid(self, reason: str, detail: InvalidCommand) -> bool:
        self.rejections[reason] += 1
        if self.state in _ACTIVE:
            self._raise(FaultCode.INVALID_SETPOINT, float(detail))
        return False

    # ------------------------------------------------------------------ faults
    def _raise(self, code: FaultCode, data: float) -> None:
        self.state = _FAULT
        self.fault = code
        self.fault_data = data
        self.mode = Mode.DISABLED
        self._en_drive = _NEUTRAL
        self.setpoint = 0.0
        self.faults_raised[code] += 1
        self.emergencies.append({"FaultCode": int(code), "FaultData": data})

    def _clear_fault(self) -> None:
        cleared = self.fault
        self.state = _DISABLED
        self.fault = FaultCode.NONE
        self.fault_data = 0.0
        self.fault_resets += 1
        self.emergencies.append({"FaultCode": int(FaultCode.NONE), "FaultData": float(cleared)})

    def cause_active(self) -> bool:
        """Is the cause of the active fault still present (measured this tick)? Decides a fault reset."""
        code = self.fault
        if code == FaultCode.SENSOR_IMPLAUSIBLE:
            # a jump is an event: it is gone once the readings are consistent again; stuck needs a new value
            return self._sensor_cond != 0 or not math.isnan(self._stuck_value)
        if code == FaultCode.OVER_PRESSURE:
            return not self._p_peak < self._p_reset
        if code == FaultCode.SUPPLY_PRESSURE_LOSS:
            return self._supply_low
        if code == FaultCode.COIL_OVERCURRENT:
            return self._i2t > self._i2t_reset
        if code == FaultCode.END_STOP_SPEED:
            return self._es_now != 0
        if code == FaultCode.POSITION_LIMIT:
            return self._sl_now != 0
        # COMMAND_TIMEOUT, E2E_ERRORS, INVALID_SETPOINT: the reset command itself is valid and fresh
        return False

    def _raise_monitored(self) -> None:
        """Raise the first active monitored fault, most fundamental first (bad data invalidates the rest)."""
        state = self.state
        if self._sensor_cond:
            self._raise(FaultCode.SENSOR_IMPLAUSIBLE, float(self._sensor_cond))
        elif self._supply_cond:
            self._raise(FaultCode.SUPPLY_PRESSURE_LOSS, self._p_sup)
        elif self._op_cond:
            self._raise(FaultCode.OVER_PRESSURE, self._p_peak)
        elif self._i2t > self._i2t_cap:
            self._raise(FaultCode.COIL_OVERCURRENT, self._i)
        elif state is _ENABLED:
            if self._es_run >= self._lim_n:
                self._raise(FaultCode.END_STOP_SPEED, self._vel)
            elif self._sl_run >= self._lim_n:
                self._raise(FaultCode.POSITION_LIMIT, self._prev_pos)

    def _monitor(
        self, pos: float, vel: float, p_a: float, p_b: float, spool: float, ecc: float, i: float, p_sup: float
    ) -> None:
        """Evaluate every monitor on this tick's readings (conditions only; raising depends on the state)."""
        # sensor plausibility; comparisons are written so that NaN fails them
        prev, prev2 = self._prev_pos, self._prev2_pos
        self._prev_pos, self._prev2_pos = pos, prev
        self._vel = vel
        self._i = i
        self._p_sup = p_sup
        if pos == prev and abs(ecc) > self._stuck_e:
            self._stuck_run += 1
            if self._stuck_run >= self._stuck_n:
                self._stuck_value = pos
        else:
            self._stuck_run = 0
            if pos != self._stuck_value:
                self._stuck_value = math.nan
        if not self._pos_lo <= pos <= self._pos_hi:
            cond = SensorCheck.POSITION_RANGE
        elif abs(pos - 2.0 * prev + prev2) > self._jump:  # acceleration, not speed: runaways are real
            cond = SensorCheck.POSITION_JUMP
        elif self._stuck_run >= self._stuck_n:
            cond = SensorCheck.POSITION_STUCK
        elif not abs(vel) <= self._vmax:
            cond = SensorCheck.VELOCITY_RANGE
        elif not self._p_lo <= p_a < self._p_hi:
            cond = SensorCheck.PRESSURE_A_RANGE
        elif not self._p_lo <= p_b < self._p_hi:
            cond = SensorCheck.PRESSURE_B_RANGE
        elif not self._p_lo <= p_sup < self._p_hi:
            cond = SensorCheck.SUPPLY_PRESSURE_RANGE
        elif not abs(ecc) <= self._e_hi:
            cond = SensorCheck.ECCENTRICITY_RANGE
        elif not abs(spool) <= self._x_hi:
            cond = SensorCheck.SPOOL_POSITION_RANGE
        elif not abs(i) <= self._i_hi:
            cond = SensorCheck.COIL_CURRENT_RANGE
        else:
            cond = 0
        self._sensor_cond = cond

        # over-pressure on either chamber, debounced
        peak = p_a if p_a > p_b else p_b
        self._p_peak = peak
        if peak > self._p_limit:
            self._op_run += 1
            if self._op_run >= self._op_n:
                self._op_cond = Direction.A_OR_MIN if p_a >= p_b else Direction.B_OR_MAX
        else:
            self._op_run = 0
            self._op_cond = 0

        # supply-pressure loss, debounced
        self._supply_low = low = p_sup < self._supply_thr
        self._supply_run = self._supply_run + 1 if low else 0
        self._supply_cond = self._supply_run >= self._sup_n

        # coil I²t: ∫(i² − I_lim²) dt, floored at 0 (the coil cools at the rate it would heat at I_lim)
        if i == i:
            acc = self._i2t + i * i * TICK_S - self._ilim2_dt
            self._i2t = acc if acc > 0.0 else 0.0

        # end-stop approach at speed, and soft limits with outward motion (velocity or pump delivery)
        if pos < self._es_lo and vel < -self._es_v:
            self._es_now = Direction.A_OR_MIN
        elif pos > self._es_hi and vel > self._es_v:
            self._es_now = Direction.B_OR_MAX
        else:
            self._es_now = 0
        self._es_run = self._es_run + 1 if self._es_now else 0

        eps, move_e = self._eps, self._move_e
        if pos < self._sl_lo and (vel < -eps or ecc < -move_e):
            self._sl_now = Direction.A_OR_MIN
        elif pos > self._sl_hi and (vel > eps or ecc > move_e):
            self._sl_now = Direction.B_OR_MAX
        else:
            self._sl_now = 0
        self._sl_run = self._sl_run + 1 if self._sl_now else 0

    # ------------------------------------------------------------------ introspection
    def counters(self) -> dict[str, object]:
        """Snapshot of the event counters (copies)."""
        return {
            "rejections": dict(self.rejections),
            "valid_commands": self.valid_commands,
            "ignored_commands": self.ignored_commands,
            "clamped_setpoints": self.clamped_setpoints,
            "watchdog_trips": self.watchdog_trips,
            "faults_raised": {c.name: n for c, n in self.faults_raised.items()},
            "fault_resets": self.fault_resets,
            "fault_resets_refused": self.fault_resets_refused,
            "param_writes_refused_enabled": self.param_writes_refused_enabled,
            "consecutive_rejections": self._consecutive_rejections,
            "ticks_since_valid_command": self._ticks_since_valid,
            "i2t": self._i2t,
            "i2t_capacity": self._i2t_cap,
        }
