"""The compiled firmware tick of a batch of nodes: state machine, monitors, command path, watchdog, E2E.

Why compiled: stepping one Python ``Firmware`` object per node cost as much as the compiled plant at 16
nodes. Here every node of a batch is one column of two arrays — ``FV`` (NF, n) float64 and ``IV`` (NI, n)
int64: state, configuration and counters — and :func:`firmware_step` runs one tick of nodes ``lo..hi-1``
in one call.

The operations, their order and every float expression are those of the former Python implementation (kept as
``tests/firmware_model/reference_firmware.py``; a hypothesis test checks both bit for bit): Python floats and
numba float64 are the same IEEE doubles, and without fastmath LLVM neither reorders nor fuses them.
Comparisons are written so that NaN fails them, as before. Parameter access stays in Python (``firmware.py``):
it is rare, and it writes the configuration rows before this step runs.

Layout: module-level ints (compile-time constants). Inputs of one tick, cleared here after reading (``cmd``
and the rejection counts; the signal values stay): ``meas`` (9, n) sensor readings in ``sensors.CHANNELS``
order; ``cf`` (4, n) Mode, FaultReset, spool and current setpoints; ``ci`` (3, n) int8 command latched, has
spool setpoint, has current setpoint; ``rej`` (n, 6) codec rejections by reason; ``rejx`` (n, 3) rejections
given as the firmware's own reasons (invalid_mode, invalid_setpoint) or unknown reasons (counted in Python).
Outputs: ``emerg`` (n, MAX_EMERG, 2) (FaultCode, FaultData) of this tick's events, their number in
``IV[I_N_EMERG]``; ``IV[I_DRIVE]``, ``FV[F_DRIVE_SP]`` for the plant step.
"""

from __future__ import annotations

import math

from numba import njit

from firmware_model.firmware_params import TICK_S

# Float rows: state, then configuration (derived from params and limits by ``firmware._config``).
(F_PREV_POS, F_PREV2_POS, F_VEL, F_I, F_P_SUP, F_STUCK_VALUE, F_P_PEAK, F_I2T, F_SETPOINT, F_DRIVE_SP,
 F_FAULT_DATA) = range(11)  # fmt: skip
(F_POS_LO, F_POS_HI, F_JUMP, F_VMAX, F_P_LO, F_P_HI, F_E_HI, F_X_HI, F_I_HI, F_STUCK_E, F_MOVE_E, F_P_LIMIT,
 F_P_RESET, F_SUPPLY_THR, F_ILIM2_DT, F_I2T_CAP, F_I2T_RESET, F_ES_LO, F_ES_HI, F_ES_V, F_SL_LO, F_SL_HI,
 F_EPS, F_X_MAX, F_I_MAX) = range(11, 36)  # fmt: skip
NF = 36
F_CONFIG = F_POS_LO  # first configuration row

# Int rows: state, configuration, counters.
(I_STATE, I_FAULT, I_TICK, I_MODE, I_DRIVE, I_EN_DRIVE, I_TSV, I_CONS, I_PREV_RESET, I_STUCK_RUN,
 I_SENSOR_COND, I_OP_RUN, I_OP_COND, I_SUPPLY_RUN, I_SUPPLY_COND, I_SUPPLY_LOW, I_ES_RUN, I_ES_NOW, I_SL_RUN,
 I_SL_NOW, I_N_EMERG) = range(21)  # fmt: skip
I_WD, I_K, I_STUCK_N, I_OP_N, I_SUP_N, I_LIM_N, I_BOOT_N = range(21, 28)
I_CONFIG = I_WD
I_REJ = 28  # 8 rows: firmware.REJECTION_REASONS + INVALID_COMMAND_REASONS
I_VALID, I_IGNORED, I_CLAMPED, I_WD_TRIPS = range(36, 40)
I_FAULTS = 40  # 9 rows: faults raised, FaultCode 1..9 at I_FAULTS + code - 1
I_RESETS, I_RESETS_REFUSED, I_PARAM_REFUSED = range(49, 52)
NI = 52

CF_MODE, CF_RESET, CF_SPOOL, CF_CURRENT = range(4)
CI_CMD, CI_HAS_SPOOL, CI_HAS_CURRENT = range(3)
NREJ = 6  # codec reasons in rej
MAX_EMERG = 4  # a tick raises at most 3 events: E2E_ERRORS, a reset (NONE), a monitored fault

# DeviceState / FaultCode / SensorCheck / Direction / InvalidCommand values (types.py, firmware.py).
_BOOT, _DISABLED, _ENABLED, _FAULT = 0, 1, 2, 3
_TIMEOUT, _E2E, _OVER_P, _POS_LIMIT, _END_STOP, _OVERCURRENT, _SENSOR, _SUPPLY, _INVALID = range(1, 10)
_REJ_INVALID_MODE, _REJ_INVALID_SETPOINT = I_REJ + 6, I_REJ + 7


@njit(cache=True)
def _raise(FV, IV, emerg, a, code, data):
    IV[I_STATE, a] = _FAULT
    IV[I_FAULT, a] = code
    FV[F_FAULT_DATA, a] = data
    IV[I_MODE, a] = 0
    IV[I_EN_DRIVE, a] = 0
    FV[F_SETPOINT, a] = 0.0
    IV[I_FAULTS + code - 1, a] += 1
    k = IV[I_N_EMERG, a]
    if k < MAX_EMERG:
        emerg[a, k, 0] = code
        emerg[a, k, 1] = data
        IV[I_N_EMERG, a] = k + 1


@njit(cache=True)
def _clear_fault(FV, IV, emerg, a):
    cleared = IV[I_FAULT, a]
    IV[I_STATE, a] = _DISABLED
    IV[I_FAULT, a] = 0
    FV[F_FAULT_DATA, a] = 0.0
    IV[I_RESETS, a] += 1
    k = IV[I_N_EMERG, a]
    if k < MAX_EMERG:
        emerg[a, k, 0] = 0.0
        emerg[a, k, 1] = float(cleared)
        IV[I_N_EMERG, a] = k + 1


@njit(cache=True)
def cause_active(FV, IV, a):
    """Is the cause of node ``a``'s active fault still present (measured this tick)?"""
    code = IV[I_FAULT, a]
    if code == _SENSOR:
        return IV[I_SENSOR_COND, a] != 0 or not math.isnan(FV[F_STUCK_VALUE, a])
    if code == _OVER_P:
        return not FV[F_P_PEAK, a] < FV[F_P_RESET, a]
    if code == _SUPPLY:
        return IV[I_SUPPLY_LOW, a] != 0
    if code == _OVERCURRENT:
        return FV[F_I2T, a] > FV[F_I2T_RESET, a]
    if code == _END_STOP:
        return IV[I_ES_NOW, a] != 0
    if code == _POS_LIMIT:
        return IV[I_SL_NOW, a] != 0
    return False


@njit(cache=True)
def _invalid(FV, IV, emerg, a, row, detail):
    IV[row, a] += 1
    s = IV[I_STATE, a]
    if s in (_DISABLED, _ENABLED):
        _raise(FV, IV, emerg, a, _INVALID, detail)
    return False


@njit(cache=True)
def _apply_command(FV, IV, emerg, a, cf, ci):
    """Apply node ``a``'s decoded Command; False if its content is unusable (then it does not feed the
    watchdog)."""
    m = cf[CF_MODE, a]
    if not (m == 0.0 or m == 1.0 or m == 2.0):
        return _invalid(FV, IV, emerg, a, _REJ_INVALID_MODE, 1.0)
    raw_reset = cf[CF_RESET, a]
    if not math.isfinite(raw_reset):
        return _invalid(FV, IV, emerg, a, _REJ_INVALID_MODE, 2.0)
    mode = int(m)
    setpoint = 0.0
    if mode != 0:
        if mode == 1:
            has, sp, lim = ci[CI_HAS_SPOOL, a], cf[CF_SPOOL, a], FV[F_X_MAX, a]
        else:
            has, sp, lim = ci[CI_HAS_CURRENT, a], cf[CF_CURRENT, a], FV[F_I_MAX, a]
        if has == 0:
            return _invalid(FV, IV, emerg, a, _REJ_INVALID_SETPOINT, 3.0)
        if not math.isfinite(sp):
            return _invalid(FV, IV, emerg, a, _REJ_INVALID_SETPOINT, 4.0)
        if sp > lim:
            sp = lim
            IV[I_CLAMPED, a] += 1
        elif sp < -lim:
            sp = -lim
            IV[I_CLAMPED, a] += 1
        setpoint = sp

    IV[I_VALID, a] += 1
    IV[I_CONS, a] = 0
    reset = raw_reset >= 0.5
    edge = reset and IV[I_PREV_RESET, a] == 0
    IV[I_PREV_RESET, a] = 1 if reset else 0

    state = IV[I_STATE, a]
    if state == _FAULT:
        if edge:
            if mode == 0 and not cause_active(FV, IV, a):
                _clear_fault(FV, IV, emerg, a)
            else:
                IV[I_RESETS_REFUSED, a] += 1
    elif mode == 0:
        IV[I_STATE, a] = _DISABLED
        IV[I_MODE, a] = 0
        FV[F_SETPOINT, a] = 0.0
    else:
        IV[I_STATE, a] = _ENABLED
        if mode != IV[I_MODE, a]:
            IV[I_MODE, a] = mode
            IV[I_EN_DRIVE, a] = mode  # DriveMode SPOOL_POSITION / COIL_CURRENT have the Mode's numbers
        FV[F_SETPOINT, a] = setpoint
    return True


@njit(cache=True)
def _raise_monitored(FV, IV, emerg, a):
    """Raise the first active monitored fault, most fundamental first (bad data invalidates the rest)."""
    state = IV[I_STATE, a]
    if IV[I_SENSOR_COND, a] != 0:
        _raise(FV, IV, emerg, a, _SENSOR, float(IV[I_SENSOR_COND, a]))
    elif IV[I_SUPPLY_COND, a] != 0:
        _raise(FV, IV, emerg, a, _SUPPLY, FV[F_P_SUP, a])
    elif IV[I_OP_COND, a] != 0:
        _raise(FV, IV, emerg, a, _OVER_P, FV[F_P_PEAK, a])
    elif FV[F_I2T, a] > FV[F_I2T_CAP, a]:
        _raise(FV, IV, emerg, a, _OVERCURRENT, FV[F_I, a])
    elif state == _ENABLED:
        if IV[I_ES_RUN, a] >= IV[I_LIM_N, a]:
            _raise(FV, IV, emerg, a, _END_STOP, FV[F_VEL, a])
        elif IV[I_SL_RUN, a] >= IV[I_LIM_N, a]:
            _raise(FV, IV, emerg, a, _POS_LIMIT, FV[F_PREV_POS, a])


@njit(cache=True)
def _monitor(FV, IV, a, pos, vel, p_a, p_b, spool, ecc, i, p_sup):
    """Evaluate every monitor on this tick's readings (conditions only; raising depends on the state)."""
    prev, prev2 = FV[F_PREV_POS, a], FV[F_PREV2_POS, a]
    FV[F_PREV_POS, a] = pos
    FV[F_PREV2_POS, a] = prev
    FV[F_VEL, a] = vel
    FV[F_I, a] = i
    FV[F_P_SUP, a] = p_sup
    stuck_n = IV[I_STUCK_N, a]
    if pos == prev and abs(ecc) > FV[F_STUCK_E, a]:
        IV[I_STUCK_RUN, a] += 1
        if IV[I_STUCK_RUN, a] >= stuck_n:
            FV[F_STUCK_VALUE, a] = pos
    else:
        IV[I_STUCK_RUN, a] = 0
        if pos != FV[F_STUCK_VALUE, a]:
            FV[F_STUCK_VALUE, a] = math.nan
    p_lo, p_hi = FV[F_P_LO, a], FV[F_P_HI, a]
    if not FV[F_POS_LO, a] <= pos <= FV[F_POS_HI, a]:
        cond = 1  # SensorCheck.POSITION_RANGE ... COIL_CURRENT_RANGE = 10, in firmware.SensorCheck order
    elif abs(pos - 2.0 * prev + prev2) > FV[F_JUMP, a]:
        cond = 2
    elif IV[I_STUCK_RUN, a] >= stuck_n:
        cond = 3
    elif not abs(vel) <= FV[F_VMAX, a]:
        cond = 4
    elif not p_lo <= p_a < p_hi:
        cond = 5
    elif not p_lo <= p_b < p_hi:
        cond = 6
    elif not p_lo <= p_sup < p_hi:
        cond = 7
    elif not abs(ecc) <= FV[F_E_HI, a]:
        cond = 8
    elif not abs(spool) <= FV[F_X_HI, a]:
        cond = 9
    elif not abs(i) <= FV[F_I_HI, a]:
        cond = 10
    else:
        cond = 0
    IV[I_SENSOR_COND, a] = cond

    # over-pressure on either chamber, debounced
    peak = p_a if p_a > p_b else p_b
    FV[F_P_PEAK, a] = peak
    if peak > FV[F_P_LIMIT, a]:
        IV[I_OP_RUN, a] += 1
        if IV[I_OP_RUN, a] >= IV[I_OP_N, a]:
            IV[I_OP_COND, a] = 1 if p_a >= p_b else 2
    else:
        IV[I_OP_RUN, a] = 0
        IV[I_OP_COND, a] = 0

    # supply-pressure loss, debounced
    low = p_sup < FV[F_SUPPLY_THR, a]
    IV[I_SUPPLY_LOW, a] = 1 if low else 0
    IV[I_SUPPLY_RUN, a] = IV[I_SUPPLY_RUN, a] + 1 if low else 0
    IV[I_SUPPLY_COND, a] = 1 if IV[I_SUPPLY_RUN, a] >= IV[I_SUP_N, a] else 0

    # coil I²t: ∫(i² − I_lim²) dt, floored at 0
    if i == i:
        acc = FV[F_I2T, a] + i * i * TICK_S - FV[F_ILIM2_DT, a]
        FV[F_I2T, a] = acc if acc > 0.0 else 0.0

    # end-stop approach at speed, and soft limits with outward motion (velocity or pump delivery)
    es_v = FV[F_ES_V, a]
    if pos < FV[F_ES_LO, a] and vel < -es_v:
        es_now = 1
    elif pos > FV[F_ES_HI, a] and vel > es_v:
        es_now = 2
    else:
        es_now = 0
    IV[I_ES_NOW, a] = es_now
    IV[I_ES_RUN, a] = IV[I_ES_RUN, a] + 1 if es_now else 0

    eps, move_e = FV[F_EPS, a], FV[F_MOVE_E, a]
    if pos < FV[F_SL_LO, a] and (vel < -eps or ecc < -move_e):
        sl_now = 1
    elif pos > FV[F_SL_HI, a] and (vel > eps or ecc > move_e):
        sl_now = 2
    else:
        sl_now = 0
    IV[I_SL_NOW, a] = sl_now
    IV[I_SL_RUN, a] = IV[I_SL_RUN, a] + 1 if sl_now else 0


@njit(cache=True)
def firmware_step(lo, hi, meas, cf, ci, rej, rejx, FV, IV, emerg):
    """One device tick of nodes ``lo..hi-1`` (see the module docstring for the arrays)."""
    for a in range(lo, hi):
        IV[I_TICK, a] += 1
        IV[I_N_EMERG, a] = 0
        _monitor(FV, IV, a, meas[0, a], meas[1, a], meas[2, a], meas[3, a], meas[4, a], meas[5, a],
                 meas[6, a], meas[7, a])  # fmt: skip

        # this tick's rejections are counted (they precede the tick's valid command), then cleared
        total = 0
        for r in range(NREJ):
            v = rej[a, r]
            if v != 0:
                IV[I_REJ + r, a] += v
                total += v
                rej[a, r] = 0
        for r in range(2):
            v = rejx[a, r]
            if v != 0:
                IV[_REJ_INVALID_MODE + r, a] += v
                total += v
                rejx[a, r] = 0
        total += rejx[a, 2]
        rejx[a, 2] = 0
        has_cmd = ci[CI_CMD, a] != 0
        ci[CI_CMD, a] = 0

        if IV[I_STATE, a] == _BOOT:
            if IV[I_TICK, a] >= IV[I_BOOT_N, a]:
                IV[I_STATE, a] = _DISABLED
            else:
                if has_cmd:
                    IV[I_IGNORED, a] += 1
                IV[I_DRIVE, a] = 0
                FV[F_DRIVE_SP, a] = 0.0
                continue

        if total > 0:
            cons = IV[I_CONS, a] + total
            IV[I_CONS, a] = cons
            s = IV[I_STATE, a]
            if cons >= IV[I_K, a] and (s in (_DISABLED, _ENABLED)):
                _raise(FV, IV, emerg, a, _E2E, float(cons))
        if has_cmd and _apply_command(FV, IV, emerg, a, cf, ci):
            IV[I_TSV, a] = 0
        else:
            t = IV[I_TSV, a] + 1
            IV[I_TSV, a] = t
            if IV[I_STATE, a] == _ENABLED and t >= IV[I_WD, a]:
                IV[I_WD_TRIPS, a] += 1
                _raise(FV, IV, emerg, a, _TIMEOUT, t * TICK_S)

        if IV[I_STATE, a] != _FAULT:
            _raise_monitored(FV, IV, emerg, a)

        if IV[I_STATE, a] == _ENABLED:
            IV[I_DRIVE, a] = IV[I_EN_DRIVE, a]
            FV[F_DRIVE_SP, a] = FV[F_SETPOINT, a]
        else:
            IV[I_DRIVE, a] = 0
            FV[F_DRIVE_SP, a] = 0.0
