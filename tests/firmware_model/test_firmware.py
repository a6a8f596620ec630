"""Unit tests of the per-node firmware on plain sensor readings (no plant): state machine, watchdog, E2E,
every monitored fault, fault reset, setpoint handling, parameter access."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from firmware_model.firmware import Firmware, InvalidCommand, SensorCheck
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

LIM = ActuatorLimits()
HEALTHY = {
    "position": 0.05,
    "velocity": 0.0,
    "p_a": 2e5,
    "p_b": 0.5e5,
    "spool_position": 0.0,
    "eccentricity": 0.0,
    "coil_current": 0.0,
    "supply_pressure": LIM.p_supply_nominal,
}
SPOOL = {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": 1e-4}
COIL = {"Mode": 2.0, "FaultReset": 0.0, "CoilCurrentSetpoint": 0.5}
OFF = {"Mode": 0.0, "FaultReset": 0.0}
RESET = {"Mode": 0.0, "FaultReset": 1.0}


class Bench:
    """Drives one Firmware tick by tick with healthy readings unless told otherwise."""

    def __init__(self, params: FirmwareParams | None = None, boot_ticks: int = 0, **reading: float) -> None:
        params = params if params is not None else FirmwareParams()
        params.boot_ticks = boot_ticks
        self.fw = Firmware(3, params, LIM)
        self.reading = {**HEALTHY, **reading}
        self.emergencies: list[dict[str, float]] = []

    def tick(self, command=None, rejections=(), requests=(), **reading: float) -> Firmware:
        if reading:
            self.reading.update(reading)
        self.fw.step(command, rejections, requests, **self.reading)
        self.emergencies += self.fw.emergencies
        assert math.isfinite(self.fw.drive_setpoint)
        if self.fw.state != DeviceState.ENABLED:
            assert self.fw.drive_mode == DriveMode.NEUTRAL and self.fw.drive_setpoint == 0.0
        return self.fw

    def enabled(self, command=SPOOL) -> Bench:
        self.tick(command)
        assert self.fw.state == DeviceState.ENABLED
        return self

    def faulted(self, code: FaultCode) -> None:
        assert self.fw.state == DeviceState.FAULT
        assert self.fw.fault == code
        assert self.fw.drive_mode == DriveMode.NEUTRAL
        assert self.emergencies[-1]["FaultCode"] == int(code)


# ----------------------------------------------------------------------------------------- state machine
def test_boot_lasts_boot_ticks_and_ignores_commands():
    b = Bench(boot_ticks=5)
    for _ in range(5):
        assert b.tick(SPOOL).state == DeviceState.BOOT
        assert b.fw.drive_mode == DriveMode.NEUTRAL
    assert b.fw.ignored_commands == 5 and b.fw.valid_commands == 0
    assert b.tick(SPOOL).state == DeviceState.ENABLED  # the first tick after boot accepts commands
    assert b.fw.valid_commands == 1


def test_boot_without_commands_goes_to_disabled_and_stays():
    b = Bench(boot_ticks=3)
    states = [b.tick().state for _ in range(100)]
    assert states[:3] == [DeviceState.BOOT] * 3
    assert set(states[3:]) == {DeviceState.DISABLED}  # no watchdog while DISABLED
    assert b.emergencies == []


def test_enable_modes_switch_and_disable():
    b = Bench()
    assert b.tick(OFF).state == DeviceState.DISABLED
    fw = b.tick(SPOOL)
    assert (fw.state, fw.drive_mode) == (DeviceState.ENABLED, DriveMode.SPOOL_POSITION)
    assert fw.drive_setpoint == 1e-4
    fw = b.tick(COIL)
    assert (fw.state, fw.drive_mode, fw.drive_setpoint) == (DeviceState.ENABLED, DriveMode.COIL_CURRENT, 0.5)
    fw = b.tick()  # no command: the last setpoint holds
    assert (fw.drive_mode, fw.drive_setpoint) == (DriveMode.COIL_CURRENT, 0.5)
    fw = b.tick(OFF)
    assert (fw.state, fw.drive_mode, fw.drive_setpoint) == (DeviceState.DISABLED, DriveMode.NEUTRAL, 0.0)
    assert b.emergencies == []


def test_fault_state_does_not_enable_without_reset():
    b = Bench().enabled()
    b.tick(SPOOL, p_a=50e5)
    for _ in range(3):
        b.tick(SPOOL)
    b.faulted(FaultCode.OVER_PRESSURE)
    b.tick(SPOOL, p_a=1e5)  # cause gone, but no reset: stays FAULT whatever the mode
    b.faulted(FaultCode.OVER_PRESSURE)


# ----------------------------------------------------------------------------------------- watchdog
@pytest.mark.parametrize("timeout_ms", [20, 5, 1])
def test_watchdog_trips_exactly_at_timeout(timeout_ms):
    params = FirmwareParams(watchdog_timeout=timeout_ms * 1e-3)
    b = Bench(params).enabled()
    for k in range(1, timeout_ms):
        assert b.tick().state == DeviceState.ENABLED, f"tripped early, {k} ticks after the last command"
    b.tick()
    b.faulted(FaultCode.COMMAND_TIMEOUT)
    assert b.emergencies == [{"FaultCode": int(FaultCode.COMMAND_TIMEOUT), "FaultData": timeout_ms * TICK_S}]
    assert b.fw.watchdog_trips == 1


def test_watchdog_is_fed_only_by_valid_commands():
    b = Bench().enabled()
    for _ in range(19):
        b.tick(None, rejections=["crc"])  # rejected frames do not feed it (K=5 is not reached: 19 > 5!)
    assert b.fw.state == DeviceState.FAULT  # ... so E2E tripped first; use a large K to isolate the watchdog
    b = Bench(FirmwareParams(e2e_max_consecutive_errors=255)).enabled()
    for _ in range(19):
        assert b.tick(None, rejections=["counter"]).state == DeviceState.ENABLED
    b.tick(None, rejections=["counter"])
    b.faulted(FaultCode.COMMAND_TIMEOUT)


def test_watchdog_restarts_on_each_valid_command():
    b = Bench().enabled()
    for _ in range(10):
        for _ in range(19):
            b.tick()
        b.tick(SPOOL)
    assert b.fw.state == DeviceState.ENABLED and b.fw.watchdog_trips == 0


def test_timeout_reset_needs_only_a_fresh_valid_command():
    b = Bench().enabled()
    for _ in range(20):
        b.tick()
    b.faulted(FaultCode.COMMAND_TIMEOUT)
    assert b.tick(RESET).state == DeviceState.DISABLED
    assert b.emergencies[-1] == {"FaultCode": 0, "FaultData": float(FaultCode.COMMAND_TIMEOUT)}
    assert b.tick(SPOOL).state == DeviceState.ENABLED


# ----------------------------------------------------------------------------------------- E2E
def test_rejections_are_counted_by_reason():
    b = Bench(FirmwareParams(e2e_max_consecutive_errors=100))
    reasons = ["crc", "counter", "crc", "wrong_dlc", "out_of_range", "nan", "malformed", "crc"]
    for r in reasons:
        b.tick(None, rejections=[r])
    assert b.fw.rejections["crc"] == 3 and b.fw.rejections["counter"] == 1
    assert all(b.fw.rejections[r] == 1 for r in ("wrong_dlc", "out_of_range", "nan", "malformed"))
    assert b.fw.counters()["consecutive_rejections"] == len(reasons)


@pytest.mark.parametrize("k", [1, 3, 5])
def test_k_consecutive_rejections_fault(k):
    b = Bench(FirmwareParams(e2e_max_consecutive_errors=k)).enabled()
    for _ in range(3):  # k-1 rejections and a valid command: the run restarts
        for _ in range(k - 1):
            b.tick(None, rejections=["crc"])
        assert b.fw.state == DeviceState.ENABLED
        b.tick(SPOOL)
    for _ in range(k - 1):
        b.tick(SPOOL, rejections=["crc"])  # a valid command after the rejections in the same tick resets
    assert b.fw.state == DeviceState.ENABLED
    for _ in range(k - 1):
        b.tick(None, rejections=["counter"])
    assert b.fw.state == DeviceState.ENABLED
    b.tick(None, rejections=["counter"])
    b.faulted(FaultCode.E2E_ERRORS)
    assert b.emergencies[-1]["FaultData"] == float(k)


def test_several_rejections_in_one_tick_count_individually():
    b = Bench(FirmwareParams(e2e_max_consecutive_errors=4)).enabled()
    b.tick(None, rejections=["crc", "crc", "counter"])
    assert b.fw.state == DeviceState.ENABLED
    b.tick(None, rejections=["nan"])
    b.faulted(FaultCode.E2E_ERRORS)


def test_e2e_fault_also_while_disabled_and_reset():
    b = Bench()
    for _ in range(5):
        b.tick(None, rejections=["malformed"])
    b.faulted(FaultCode.E2E_ERRORS)
    assert b.tick(RESET).state == DeviceState.DISABLED


# ----------------------------------------------------------------------------------------- fault reset
def _over_pressure(b: Bench) -> None:
    for _ in range(3):
        b.tick(SPOOL, p_a=50e5)
    b.faulted(FaultCode.OVER_PRESSURE)


def test_reset_requires_rising_edge_mode_disabled_and_cause_gone():
    b = Bench().enabled()
    _over_pressure(b)
    # cause present: refused
    assert b.tick(RESET).state == DeviceState.FAULT
    assert b.fw.fault_resets_refused == 1
    # cause gone but FaultReset held high: no edge, no reset
    assert b.tick(RESET, p_a=1e5).state == DeviceState.FAULT
    # edge while Mode is SPOOL_POSITION: refused
    b.tick(OFF)
    assert b.tick({**SPOOL, "FaultReset": 1.0}).state == DeviceState.FAULT
    assert b.fw.fault_resets_refused == 2
    # edge in Mode DISABLED, cause gone: cleared
    b.tick(OFF)
    fw = b.tick(RESET)
    assert (fw.state, fw.fault) == (DeviceState.DISABLED, FaultCode.NONE)
    assert b.emergencies[-1] == {"FaultCode": 0, "FaultData": float(FaultCode.OVER_PRESSURE)}
    assert fw.fault_resets == 1
    assert b.tick(SPOOL).state == DeviceState.ENABLED


def test_over_pressure_cause_has_hysteresis():
    b = Bench().enabled()
    _over_pressure(b)
    b.tick(OFF, p_a=0.95 * 40e5)  # below the limit but above 90 % of it: cause still present
    assert b.tick(RESET).state == DeviceState.FAULT
    b.tick(OFF, p_a=0.85 * 40e5)
    assert b.tick(RESET).state == DeviceState.DISABLED


# ----------------------------------------------------------------------------------------- monitored faults
def test_over_pressure_debounce_and_either_chamber():
    for chamber in ("p_a", "p_b"):
        b = Bench().enabled()
        b.tick(SPOOL, **{chamber: 41e5})
        b.tick(SPOOL)
        assert b.fw.state == DeviceState.ENABLED
        b.tick(SPOOL, **{chamber: 1e5})  # a two-tick spike does not trip
        assert b.fw.state == DeviceState.ENABLED
        for _ in range(3):
            b.tick(SPOOL, **{chamber: 41e5})
        b.faulted(FaultCode.OVER_PRESSURE)
        assert b.emergencies[-1]["FaultData"] == 41e5


def test_over_pressure_while_disabled():
    b = Bench()
    for _ in range(3):
        b.tick(OFF, p_b=45e5)
    b.faulted(FaultCode.OVER_PRESSURE)


def test_supply_pressure_loss_debounced_and_reset():
    b = Bench().enabled()
    thr = 0.5 * LIM.p_supply_nominal
    for _ in range(9):
        b.tick(SPOOL, supply_pressure=0.99 * thr)
    assert b.fw.state == DeviceState.ENABLED
    b.tick(SPOOL)
    b.faulted(FaultCode.SUPPLY_PRESSURE_LOSS)
    assert b.emergencies[-1]["FaultData"] == 0.99 * thr
    b.tick(OFF)
    assert b.tick(RESET).state == DeviceState.FAULT  # still low
    b.tick(OFF, supply_pressure=LIM.p_supply_nominal)
    assert b.tick(RESET).state == DeviceState.DISABLED


def test_coil_i2t_trips_when_the_integral_exceeds_capacity():
    params = FirmwareParams(coil_current_limit=1.0, i2t_overload_time=0.1)
    b = Bench(params).enabled(COIL)
    cap = 3.0 * 1.0**2 * 0.1  # (2² − 1) I_lim² t
    i = 2.5
    n_expected = math.floor(cap / ((i * i - 1.0) * TICK_S)) + 1  # first tick whose integral exceeds cap
    n = 0
    while b.fw.state == DeviceState.ENABLED and n < 10 * n_expected:
        b.tick(COIL, coil_current=i)
        n += 1
    b.faulted(FaultCode.COIL_OVERCURRENT)
    assert abs(n - n_expected) <= 1  # float summation may move the crossing by one tick
    assert b.emergencies[-1]["FaultData"] == i
    # cools at I_lim² per second: cause gone once the integral fell below half the capacity
    b.tick(OFF, coil_current=0.0)
    assert b.tick(RESET).state == DeviceState.FAULT
    b.tick(OFF)
    for _ in range(math.ceil(0.5 * cap / (1.0 * TICK_S)) + 1):
        b.tick(OFF)
    assert b.tick(RESET).state == DeviceState.DISABLED


def test_coil_current_at_the_limit_never_trips():
    b = Bench(FirmwareParams(coil_current_limit=1.0, i2t_overload_time=0.01)).enabled(COIL)
    for _ in range(2000):
        b.tick(COIL, coil_current=1.0)
    assert b.fw.state == DeviceState.ENABLED


def test_end_stop_approach_at_speed():
    v = 1.6 * LIM.v_max
    b = Bench(position=0.003).enabled()
    b.tick(SPOOL, velocity=-v)  # in the zone, fast, towards y_min
    b.tick(SPOOL)
    assert b.fw.state == DeviceState.ENABLED
    b.tick(SPOOL)
    b.faulted(FaultCode.END_STOP_SPEED)
    assert b.emergencies[-1]["FaultData"] == -v
    # moving away from the stop at speed, or slowly towards it, is fine (soft limits moved out of the way)
    wide = {"position_soft_limit_min": 0.001, "position_soft_limit_max": 0.099}
    for reading in ({"position": 0.098, "velocity": -v}, {"position": 0.003, "velocity": -0.5 * LIM.v_max}):
        b = Bench(FirmwareParams(**wide), **reading).enabled()
        for _ in range(10):
            b.tick(SPOOL)
        assert b.fw.state == DeviceState.ENABLED, reading


def test_position_soft_limit_only_when_moving_outward():
    b = Bench(position=0.097).enabled()
    for _ in range(10):  # beyond the max soft limit, at rest, pump neutral: no fault
        b.tick(SPOOL, velocity=0.0, eccentricity=0.0)
    for _ in range(10):  # moving back inward: no fault
        b.tick(SPOOL, velocity=-0.005, eccentricity=-1e-4)
    assert b.fw.state == DeviceState.ENABLED
    for _ in range(3):  # pump delivering outward, load stalled: fault
        b.tick(SPOOL, velocity=0.0, eccentricity=1e-4)
    b.faulted(FaultCode.POSITION_LIMIT)
    assert b.emergencies[-1]["FaultData"] == 0.097
    b.tick(OFF)
    assert b.tick(RESET).state == DeviceState.FAULT  # still pumping outward
    b.tick(OFF, eccentricity=0.0)
    assert b.tick(RESET).state == DeviceState.DISABLED  # at rest: reset, then the controller may drive inward
    assert b.tick(SPOOL, velocity=-0.005, eccentricity=-1e-4).state == DeviceState.ENABLED


def test_position_soft_limit_min_side_and_not_while_disabled():
    b = Bench(position=0.001)
    for _ in range(10):
        b.tick(OFF, velocity=-0.01)
    assert b.fw.state == DeviceState.DISABLED
    b.tick(SPOOL, position=0.0011, velocity=-0.003)
    b.tick(SPOOL)
    b.tick(SPOOL)
    b.faulted(FaultCode.POSITION_LIMIT)


@pytest.mark.parametrize(
    "reading, check",
    [
        ({"position": -0.003}, SensorCheck.POSITION_RANGE),
        ({"position": 0.1031}, SensorCheck.POSITION_RANGE),
        ({"position": math.nan}, SensorCheck.POSITION_RANGE),
        ({"position": 0.0515}, SensorCheck.POSITION_JUMP),
        ({"velocity": 10.5}, SensorCheck.VELOCITY_RANGE),
        ({"velocity": math.inf}, SensorCheck.VELOCITY_RANGE),
        ({"p_a": -2e5}, SensorCheck.PRESSURE_A_RANGE),
        ({"p_b": 260e5}, SensorCheck.PRESSURE_B_RANGE),
        ({"p_b": LIM.p_sensor_max}, SensorCheck.PRESSURE_B_RANGE),  # saturated at full scale
        ({"p_b": math.nan}, SensorCheck.PRESSURE_B_RANGE),
        ({"supply_pressure": -3e5}, SensorCheck.SUPPLY_PRESSURE_RANGE),
        ({"eccentricity": 4e-4}, SensorCheck.ECCENTRICITY_RANGE),
        ({"spool_position": -7e-4}, SensorCheck.SPOOL_POSITION_RANGE),
        ({"coil_current": 5.0}, SensorCheck.COIL_CURRENT_RANGE),
        ({"coil_current": math.nan}, SensorCheck.COIL_CURRENT_RANGE),
    ],
)
def test_sensor_implausible(reading, check):
    b = Bench().enabled()
    b.tick(SPOOL)
    b.tick(SPOOL, **reading)
    b.faulted(FaultCode.SENSOR_IMPLAUSIBLE)
    assert b.emergencies[-1]["FaultData"] == float(check)
    assert b.fw.state == DeviceState.FAULT


def test_pressure_at_the_bottom_of_the_range_is_plausible():
    b = Bench(FirmwareParams(pressure_limit=LIM.p_sensor_max)).enabled()
    for _ in range(10):
        b.tick(SPOOL, p_a=LIM.p_sensor_min, p_b=LIM.p_sensor_max - 0.51e5)  # cavitation; just below the rail
    assert b.fw.state == DeviceState.ENABLED


def test_fast_but_smooth_motion_is_plausible_a_jump_is_not():
    a = 0.95 * FirmwareParams().max_position_accel
    b = Bench(position=0.01).enabled()
    for k in range(1, 9):  # constant acceleration to 7.6 m/s: a runaway, not a sensor fault
        b.tick(SPOOL, position=0.01 + 0.5 * a * (k * TICK_S) ** 2, velocity=a * k * TICK_S)
    assert b.fw.state == DeviceState.ENABLED
    b.tick(SPOOL, position=0.01 + 0.5 * a * (9 * TICK_S) ** 2 + 1.5e-3)  # a 1.5 mm step on top of it is
    b.faulted(FaultCode.SENSOR_IMPLAUSIBLE)
    assert b.emergencies[-1]["FaultData"] == float(SensorCheck.POSITION_JUMP)


def test_sensor_fault_reset_only_once_reading_is_plausible():
    b = Bench().enabled()
    b.tick(SPOOL, position=0.2)
    b.faulted(FaultCode.SENSOR_IMPLAUSIBLE)
    b.tick(OFF)
    assert b.tick(RESET).state == DeviceState.FAULT
    b.tick(OFF, position=0.05)
    b.tick(OFF)
    assert b.tick(RESET).state == DeviceState.DISABLED


def test_stuck_position_while_pumping():
    p = FirmwareParams(stuck_ticks=20)
    b = Bench(p).enabled()
    for _ in range(19):
        b.tick(SPOOL, eccentricity=2e-4)  # identical reading, pump at 80 % E_max
    assert b.fw.state == DeviceState.ENABLED
    b.tick(SPOOL)
    b.faulted(FaultCode.SENSOR_IMPLAUSIBLE)
    assert b.emergencies[-1]["FaultData"] == float(SensorCheck.POSITION_STUCK)
    b.tick(OFF, eccentricity=0.0)
    assert b.tick(RESET).state == DeviceState.FAULT  # same value still: the sensor is still stuck
    b.tick(OFF, position=0.050001)
    assert b.tick(RESET).state == DeviceState.DISABLED


def test_identical_position_with_pump_neutral_is_not_stuck():
    b = Bench(FirmwareParams(stuck_ticks=20)).enabled()
    for _ in range(100):
        b.tick(SPOOL, eccentricity=0.0)
    assert b.fw.state == DeviceState.ENABLED


def test_no_monitor_during_boot():
    b = Bench(boot_ticks=10)
    for _ in range(10):
        b.tick(None, rejections=["crc"] * 6, p_a=100e5, position=math.nan)
    assert b.fw.state == DeviceState.BOOT and b.emergencies == []


# ----------------------------------------------------------------------------------------- setpoints
def test_setpoints_are_clamped_to_the_actuator_range():
    b = Bench()
    assert b.tick({**SPOOL, "SpoolPositionSetpoint": 1e-3}).drive_setpoint == LIM.x_max
    assert b.tick({**SPOOL, "SpoolPositionSetpoint": -1e-3}).drive_setpoint == -LIM.x_max
    assert b.tick({**COIL, "CoilCurrentSetpoint": 9.0}).drive_setpoint == LIM.i_max
    assert b.tick({**COIL, "CoilCurrentSetpoint": -9.0}).drive_setpoint == -LIM.i_max
    assert b.tick({**COIL, "CoilCurrentSetpoint": 2.9}).drive_setpoint == 2.9
    assert b.fw.clamped_setpoints == 4 and b.emergencies == []


NOT_FINITE = InvalidCommand.SETPOINT_NOT_FINITE


@pytest.mark.parametrize(
    "command, detail, reason",
    [
        ({**SPOOL, "SpoolPositionSetpoint": math.nan}, NOT_FINITE, "invalid_setpoint"),
        ({**COIL, "CoilCurrentSetpoint": -math.inf}, NOT_FINITE, "invalid_setpoint"),
        ({"Mode": 1.0, "FaultReset": 0.0}, InvalidCommand.SETPOINT_MISSING, "invalid_setpoint"),
        ({**SPOOL, "Mode": 3.0}, InvalidCommand.MODE, "invalid_mode"),
        ({**SPOOL, "Mode": 1.5}, InvalidCommand.MODE, "invalid_mode"),
        ({**SPOOL, "Mode": math.nan}, InvalidCommand.MODE, "invalid_mode"),
        ({**SPOOL, "FaultReset": math.nan}, InvalidCommand.FAULT_RESET, "invalid_mode"),
    ],
)
def test_invalid_command_faults_and_never_reaches_the_drive(command, detail, reason):
    b = Bench().enabled()
    fw = b.tick(command)
    b.faulted(FaultCode.INVALID_SETPOINT)
    assert b.emergencies[-1]["FaultData"] == float(detail)
    assert fw.rejections[reason] == 1 and fw.valid_commands == 1
    assert b.tick(RESET).state == DeviceState.DISABLED


def test_invalid_command_while_disabled_does_not_enable():
    b = Bench()
    b.tick({**SPOOL, "SpoolPositionSetpoint": math.nan})
    b.faulted(FaultCode.INVALID_SETPOINT)


def test_disabled_mode_ignores_setpoint_fields():
    b = Bench().enabled()
    assert b.tick({**OFF, "SpoolPositionSetpoint": math.nan}).state == DeviceState.DISABLED
    assert b.emergencies == []


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(
            st.none(),
            st.fixed_dictionaries(
                {
                    "Mode": st.floats(allow_nan=True, allow_infinity=True),
                    "FaultReset": st.sampled_from([0.0, 1.0]),
                },
                optional={
                    "SpoolPositionSetpoint": st.floats(allow_nan=True, allow_infinity=True),
                    "CoilCurrentSetpoint": st.floats(allow_nan=True, allow_infinity=True),
                },
            ),
        ),
        max_size=40,
    )
)
def test_fuzzed_commands_never_drive_outside_the_actuator_range(commands):
    b = Bench()
    for cmd in commands:
        fw = b.tick(cmd, rejections=["crc"] if cmd is None else ())
        lim = LIM.x_max if fw.drive_mode == DriveMode.SPOOL_POSITION else LIM.i_max
        assert math.isfinite(fw.drive_setpoint) and abs(fw.drive_setpoint) <= lim
        assert fw.state in DeviceState


# ----------------------------------------------------------------------------------------- parameter access
def _req(b: Bench, index, access=ParamAccess.READ, value=0.0) -> dict[str, float]:
    b.tick(None, requests=[ParamRequest(index, access, value)])
    (resp,) = b.fw.param_responses
    return resp


def test_param_read_defaults():
    b = Bench()
    expect = {
        ParamIndex.WATCHDOG_TIMEOUT: 20.0,
        ParamIndex.POSITION_SOFT_LIMIT_MIN: 5.0,
        ParamIndex.POSITION_SOFT_LIMIT_MAX: 95.0,
        ParamIndex.PRESSURE_LIMIT: 40.0,
        ParamIndex.FEEDBACK_RATE_DIVIDER: 1.0,
        ParamIndex.E2E_MAX_COUNTER_DELTA: 3.0,
        ParamIndex.E2E_MAX_CONSECUTIVE_ERRORS: 5.0,
        ParamIndex.COIL_CURRENT_LIMIT: 0.5 * LIM.i_max,
        ParamIndex.FIRMWARE_VERSION: float(firmware_version_number()),
        ParamIndex.NODE_ID: 3.0,
    }
    assert set(expect) == set(PARAM_TABLE)
    for index, value in expect.items():
        r = _req(b, index)
        assert r == {"ParamIndex": int(index), "ParamAccess": 0, "ParamStatus": 0, "ParamValue": value}, index


@pytest.mark.parametrize(
    "index, value, attr, si",
    [
        (ParamIndex.WATCHDOG_TIMEOUT, 50.0, "watchdog_timeout", 0.05),
        (ParamIndex.POSITION_SOFT_LIMIT_MIN, 10.0, "position_soft_limit_min", 0.01),
        (ParamIndex.POSITION_SOFT_LIMIT_MAX, 80.5, "position_soft_limit_max", 0.0805),
        (ParamIndex.PRESSURE_LIMIT, 25.0, "pressure_limit", 25e5),
        (ParamIndex.FEEDBACK_RATE_DIVIDER, 10.0, "feedback_rate_divider", 10),
        (ParamIndex.E2E_MAX_COUNTER_DELTA, 1.0, "e2e_max_counter_delta", 1),
        (ParamIndex.E2E_MAX_CONSECUTIVE_ERRORS, 9.0, "e2e_max_consecutive_errors", 9),
        (ParamIndex.COIL_CURRENT_LIMIT, 0.75, "coil_current_limit", 0.75),
    ],
)
def test_param_write_ok_persists(index, value, attr, si):
    b = Bench()
    r = _req(b, index, ParamAccess.WRITE, value)
    assert (r["ParamStatus"], r["ParamValue"], r["ParamAccess"]) == (ParamStatus.OK, value, 1)
    assert getattr(b.fw.params, attr) == pytest.approx(si, rel=1e-12)
    for _ in range(5):
        b.tick()
    assert _req(b, index)["ParamValue"] == value


@pytest.mark.parametrize(
    "index, value",
    [
        (ParamIndex.WATCHDOG_TIMEOUT, 0.0),
        (ParamIndex.WATCHDOG_TIMEOUT, 1001.0),
        (ParamIndex.WATCHDOG_TIMEOUT, 20.5),
        (ParamIndex.WATCHDOG_TIMEOUT, math.nan),
        (ParamIndex.POSITION_SOFT_LIMIT_MIN, -1.0),
        (ParamIndex.POSITION_SOFT_LIMIT_MIN, 95.0),  # not below the max
        (ParamIndex.POSITION_SOFT_LIMIT_MAX, 100.5),
        (ParamIndex.POSITION_SOFT_LIMIT_MAX, 4.0),  # not above the min
        (ParamIndex.PRESSURE_LIMIT, 0.5),
        (ParamIndex.PRESSURE_LIMIT, math.inf),
        (ParamIndex.FEEDBACK_RATE_DIVIDER, 0.0),
        (ParamIndex.FEEDBACK_RATE_DIVIDER, 2.5),
        (ParamIndex.E2E_MAX_COUNTER_DELTA, 15.0),
        (ParamIndex.E2E_MAX_CONSECUTIVE_ERRORS, 0.0),
        (ParamIndex.COIL_CURRENT_LIMIT, LIM.i_max + 0.1),
        (ParamIndex.COIL_CURRENT_LIMIT, -1.0),
    ],
)
def test_param_write_out_of_range_changes_nothing(index, value):
    b = Bench()
    before = _req(b, index)["ParamValue"]
    r = _req(b, index, ParamAccess.WRITE, value)
    assert (r["ParamStatus"], r["ParamValue"]) == (ParamStatus.OUT_OF_RANGE, before)


@pytest.mark.parametrize("index", [ParamIndex.FIRMWARE_VERSION, ParamIndex.NODE_ID])
def test_param_read_only(index):
    b = Bench()
    before = _req(b, index)["ParamValue"]
    r = _req(b, index, ParamAccess.WRITE, 7.0)
    assert (r["ParamStatus"], r["ParamValue"]) == (ParamStatus.READ_ONLY, before)


@pytest.mark.parametrize("index", [0, 11, 255, -1, 2.5, math.nan])
def test_param_unknown_index(index):
    for access in (ParamAccess.READ, ParamAccess.WRITE):
        r = _req(Bench(), index, access, 1.0)
        assert r["ParamStatus"] == ParamStatus.UNKNOWN_INDEX and r["ParamValue"] == 0.0


@pytest.mark.parametrize("access", [2, -1, 7])
def test_param_wrong_access(access):
    b = Bench()
    r = _req(b, ParamIndex.WATCHDOG_TIMEOUT, access, 50.0)
    assert (r["ParamStatus"], r["ParamValue"]) == (ParamStatus.WRONG_ACCESS, 20.0)


def test_param_several_requests_in_one_tick_answered_in_order():
    b = Bench()
    b.tick(None, requests=[ParamRequest(1, 1, 7.0), ParamRequest(1, 0), ParamRequest(42, 0)])
    statuses = [(r["ParamIndex"], r["ParamStatus"], r["ParamValue"]) for r in b.fw.param_responses]
    assert statuses == [(1, 0, 7.0), (1, 0, 7.0), (42, 1, 0.0)]


def test_written_watchdog_timeout_takes_effect():
    b = Bench()
    b.tick(OFF, requests=[ParamRequest(ParamIndex.WATCHDOG_TIMEOUT, ParamAccess.WRITE, 3.0)])
    b.enabled()
    b.tick()
    b.tick()
    assert b.fw.state == DeviceState.ENABLED
    b.tick()
    b.faulted(FaultCode.COMMAND_TIMEOUT)


def test_written_pressure_limit_and_k_take_effect():
    b = Bench()
    b.tick(OFF, requests=[ParamRequest(ParamIndex.PRESSURE_LIMIT, ParamAccess.WRITE, 10.0)])
    b.enabled()
    for _ in range(3):
        b.tick(SPOOL, p_a=11e5)
    b.faulted(FaultCode.OVER_PRESSURE)
    b = Bench()
    b.tick(OFF, requests=[ParamRequest(ParamIndex.E2E_MAX_CONSECUTIVE_ERRORS, ParamAccess.WRITE, 2.0)])
    b.enabled()
    b.tick(None, rejections=["crc"])
    assert b.fw.state == DeviceState.ENABLED
    b.tick(None, rejections=["crc"])
    b.faulted(FaultCode.E2E_ERRORS)


def test_firmware_params_validation():
    with pytest.raises(ValueError):
        FirmwareParams(position_soft_limit_min=0.06, position_soft_limit_max=0.05).resolved(LIM)
    with pytest.raises(ValueError):
        FirmwareParams(watchdog_timeout=5.0).resolved(LIM)
    with pytest.raises(ValueError):
        ActuatorLimits(y_min=0.1, y_max=0.0)
    p = FirmwareParams()
    p.resolved(LIM)
    assert p.position_soft_limit_min is None  # resolved() copies, the template is untouched
    assert Mode.SPOOL_POSITION == DriveMode.SPOOL_POSITION and Mode.COIL_CURRENT == DriveMode.COIL_CURRENT


# ----------------------------------------------------------------------------------------- guarded parameters
GUARDED = [s for s in PARAM_TABLE.values() if s.guarded]


def test_every_writable_parameter_is_guarded():
    # protection parameters: watchdog, soft limits, pressure, divider, E2E limits, coil current
    assert {s.index for s in GUARDED} == {s.index for s in PARAM_TABLE.values() if s.writable}
    assert len(GUARDED) == 8


@pytest.mark.parametrize("spec", GUARDED, ids=lambda s: s.name)
def test_guarded_write_while_enabled_is_refused_and_allowed_when_disabled(spec):
    lo, hi = spec.wire_range(LIM)
    b = Bench().enabled()
    before = _req(b, spec.index)["ParamValue"]
    # a value valid on its own and different from the current one (soft limits: keep min < max)
    value = {ParamIndex.POSITION_SOFT_LIMIT_MIN: 10.0, ParamIndex.POSITION_SOFT_LIMIT_MAX: 90.0}.get(
        spec.index, hi if hi != before else lo
    )
    b.tick(SPOOL, requests=[ParamRequest(spec.index, ParamAccess.WRITE, value)])
    (r,) = b.fw.param_responses
    assert (r["ParamStatus"], r["ParamValue"]) == (ParamStatus.WRONG_STATE, before)
    assert b.fw.state == DeviceState.ENABLED
    assert b.fw.counters()["param_writes_refused_enabled"] == 1
    b.tick(OFF)  # DISABLED: the same write is accepted
    b.tick(OFF, requests=[ParamRequest(spec.index, ParamAccess.WRITE, value)])
    (r,) = b.fw.param_responses
    assert (r["ParamStatus"], r["ParamValue"]) == (ParamStatus.OK, value)


def test_guarded_write_in_fault_is_accepted_and_invalid_value_is_out_of_range_while_enabled():
    b = Bench().enabled()
    b.tick(SPOOL, requests=[ParamRequest(ParamIndex.WATCHDOG_TIMEOUT, ParamAccess.WRITE, math.nan)])
    assert b.fw.param_responses[0]["ParamStatus"] == ParamStatus.OUT_OF_RANGE
    for _ in range(25):  # no command: the watchdog trips
        b.tick()
    b.faulted(FaultCode.COMMAND_TIMEOUT)
    r = _req(b, ParamIndex.WATCHDOG_TIMEOUT, ParamAccess.WRITE, 100.0)
    assert (r["ParamStatus"], r["ParamValue"]) == (ParamStatus.OK, 100.0)


WIRE_FLOATS = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=32),
    st.integers(-5, 300).map(float),
)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.tuples(st.integers(0, 255), st.integers(0, 1), WIRE_FLOATS), min_size=1, max_size=40))
def test_random_param_requests_while_enabled_change_no_guarded_parameter(requests):
    b = Bench().enabled()
    snapshot = {s.attr: getattr(b.fw.params, s.attr) for s in GUARDED}
    for index, access, value in requests:
        b.tick(SPOOL, requests=[ParamRequest(index, access, value)])
        assert b.fw.state == DeviceState.ENABLED
        (r,) = b.fw.param_responses  # exactly one answer to every request
        assert r["ParamStatus"] in ParamStatus.__members__.values()
        if access == ParamAccess.WRITE and index in PARAM_TABLE and PARAM_TABLE[index].guarded:
            assert r["ParamStatus"] in (ParamStatus.WRONG_STATE, ParamStatus.OUT_OF_RANGE)
    assert {s.attr: getattr(b.fw.params, s.attr) for s in GUARDED} == snapshot
