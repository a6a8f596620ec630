"""DeviceBatch with the real Plant and Sensors: each fault triggered physically, the reactions seen in the
true plant state, parameter access through the batch, node isolation and determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model.device import DeviceBatch, NodeInput
from firmware_model.firmware import SensorCheck
from firmware_model.firmware_params import FirmwareParams, ParamAccess, ParamIndex, ParamRequest, ParamStatus
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DeviceState, DriveMode, FaultCode


def spool(x: float) -> dict[str, float]:
    return {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": x}


def coil(i: float) -> dict[str, float]:
    return {"Mode": 2.0, "FaultReset": 0.0, "CoilCurrentSetpoint": i}


OFF = {"Mode": 0.0, "FaultReset": 0.0}
RESET = {"Mode": 0.0, "FaultReset": 1.0}


def batch(nodes=(1,), boot_ticks=0, params=None, **fw) -> DeviceBatch:
    return DeviceBatch(list(nodes), params or IEHAParams(), seed=7,
                       firmware_params=FirmwareParams(boot_ticks=boot_ticks, **fw))


def run_until_fault(d: DeviceBatch, command, max_ticks: int, node: int = 1, f_ext=None):
    """Tick with ``command`` until ``node`` faults; returns (tick index, that tick's output)."""
    for k in range(max_ticks):
        out = d.tick({node: NodeInput(command=command, f_ext=f_ext)})[node]
        if out.state == DeviceState.FAULT:
            return k, out
    raise AssertionError(f"no fault within {max_ticks} ticks; true state {d.true_state(node)}")


def assert_holds(d: DeviceBatch, node: int = 1, settle: int = 30, window: int = 100, dy: float = 20e-6):
    """Safe state: the drive is NEUTRAL, E decays to ~0 and the piston stops (the cylinder holds)."""
    for _ in range(settle):
        out = d.tick()[node]
    y0 = d.true_state(node)["Y"]
    for _ in range(window):
        out = d.tick()[node]
    s = d.true_state(node)
    assert s["drive_mode"] == DriveMode.NEUTRAL and out.state == DeviceState.FAULT
    assert abs(s["E"]) < 0.01 * IEHAParams().E_max
    assert abs(s["Y"] - y0) < dy


# ----------------------------------------------------------------------------------------- basics
def test_boot_enable_and_motion_follows_the_spool_setpoint():
    d = batch(boot_ticks=20)
    outs = [d.tick({1: NodeInput(command=spool(1e-4))})[1] for _ in range(200)]
    assert [o.state for o in outs[:20]] == [DeviceState.BOOT] * 20
    assert all(o.state == DeviceState.ENABLED for o in outs[20:])
    assert [o.feedback["Tick"] for o in outs] == list(range(200))
    assert [o.heartbeat["UptimeMs"] for o in outs] == [k * 1e-3 for k in range(200)]  # SI: seconds
    assert outs[-1].heartbeat["FirmwareVersion"] == 256
    # E > 0 pumps into chamber A: Y grows; at 40 % E_max the speed is near 40 % of eq. 5's (±30 %)
    p = IEHAParams()
    v_expect = 0.4 * p.q_eq5 / p.S_c
    assert outs[-1].feedback["Position"] > outs[20].feedback["Position"]
    assert 0.7 * v_expect < d.true_state(1)["Ydot"] < 1.3 * v_expect
    assert set(outs[-1].feedback) == {"Position", "Velocity", "PressureA", "PressureB", "State", "Tick"}
    assert set(outs[-1].diagnostics) == {
        "Eccentricity", "SpoolPosition", "CoilCurrent", "SupplyPressure", "OilTemperature"
    }
    assert set(outs[-1].heartbeat) == {"State", "FaultCode", "UptimeMs", "FirmwareVersion"}


def test_feedback_is_sampled_before_the_plant_step():
    d = batch()
    d.tick({1: NodeInput(command=spool(2e-4))})
    for _ in range(50):
        d.tick({1: NodeInput(command=spool(2e-4))})
    y_before = d.true_state(1)["Y"]
    out = d.tick({1: NodeInput(command=spool(2e-4))})[1]
    assert abs(out.feedback["Position"] - y_before) <= IEHAParams().enc_res  # the sample of this tick's start
    assert d.true_state(1)["Y"] > y_before


def test_inputs_validation():
    d = batch(nodes=(1, 2))
    with pytest.raises(ValueError):
        d.tick({3: NodeInput()})
    with pytest.raises(ValueError):
        d.tick({1: NodeInput(f_ext=math.nan)})
    with pytest.raises(ValueError):
        DeviceBatch([1, 1], IEHAParams())
    with pytest.raises(ValueError):
        DeviceBatch([0], IEHAParams())
    with pytest.raises(ValueError):
        DeviceBatch([1, 2], [IEHAParams()])
    assert d.true_state(1)["t"] == 0.0  # nothing advanced


# ----------------------------------------------------------------------------------------- watchdog
def test_watchdog_trip_then_cylinder_holds():
    d = batch()
    for _ in range(30):
        d.tick({1: NodeInput(command=spool(2e-4))})
    assert d.true_state(1)["Ydot"] > 0.005
    outs = [d.tick()[1] for _ in range(20)]
    assert all(o.state == DeviceState.ENABLED for o in outs[:19])
    assert outs[19].fault == FaultCode.COMMAND_TIMEOUT
    assert outs[19].emergencies == [{"FaultCode": 1, "FaultData": 0.02}]
    assert d.counters(1)["watchdog_trips"] == 1
    assert_holds(d)


def test_absent_node_trips_alone():
    d = batch(nodes=(1, 2))
    for _ in range(5):
        d.tick({1: NodeInput(command=spool(0.0)), 2: NodeInput(command=spool(0.0))})
    for _ in range(25):
        out = d.tick({1: NodeInput(command=spool(0.0))})
    assert out[1].state == DeviceState.ENABLED and out[2].fault == FaultCode.COMMAND_TIMEOUT


# ----------------------------------------------------------------------------------------- E2E
def test_e2e_rejections_through_the_batch():
    d = batch(e2e_max_consecutive_errors=4)
    d.tick({1: NodeInput(command=spool(0.0))})
    for r in ("crc", "counter", "crc"):
        assert d.tick({1: NodeInput(rejections=[r])})[1].state == DeviceState.ENABLED
    out = d.tick({1: NodeInput(rejections=["wrong_dlc"])})[1]
    assert out.fault == FaultCode.E2E_ERRORS and out.emergencies == [{"FaultCode": 2, "FaultData": 4.0}]
    c = d.counters(1)
    assert (c["rejections"]["crc"], c["rejections"]["counter"], c["rejections"]["wrong_dlc"]) == (2, 1, 1)
    assert c["faults_raised"]["E2E_ERRORS"] == 1
    assert_holds(d)


# ----------------------------------------------------------------------------------------- limits
def test_over_pressure_from_an_external_load_while_holding():
    d = batch()
    # 1100 N on S_c = 2.356 cm² is 47 bar in chamber A, above the 40 bar limit
    _, out = run_until_fault(d, OFF, 100, f_ext=1100.0)
    assert out.fault == FaultCode.OVER_PRESSURE and out.emergencies[0]["FaultData"] > 40e5
    d.tick({1: NodeInput(command=OFF)})
    assert d.tick({1: NodeInput(command=RESET)})[1].state == DeviceState.FAULT  # load still there
    for _ in range(200):
        d.tick({1: NodeInput(command=OFF, f_ext=0.0)})
    out = d.tick({1: NodeInput(command=RESET)})[1]
    assert out.state == DeviceState.DISABLED
    assert out.emergencies == [{"FaultCode": 0, "FaultData": float(FaultCode.OVER_PRESSURE)}]


def test_supply_pressure_loss():
    d = batch(nodes=(1, 2))
    for _ in range(5):
        d.tick({1: NodeInput(command=spool(1e-4)), 2: NodeInput(command=spool(1e-4))})
    d.plant.supply_factor = np.array([0.0, 1.0])
    n = 0
    while n < 30:
        n += 1
        out = d.tick({1: NodeInput(command=spool(1e-4)), 2: NodeInput(command=spool(1e-4))})
        if out[1].state == DeviceState.FAULT:
            break
    assert out[1].fault == FaultCode.SUPPLY_PRESSURE_LOSS and out[1].emergencies[0]["FaultData"] < 2.5e5
    assert n >= 10  # debounced over supply_debounce_ticks readings
    assert out[2].state == DeviceState.ENABLED
    d.tick({1: NodeInput(command=OFF)})
    assert d.tick({1: NodeInput(command=RESET)})[1].state == DeviceState.FAULT
    d.plant.supply_factor = 1.0
    for _ in range(5):
        d.tick({1: NodeInput(command=OFF)})
    assert d.tick({1: NodeInput(command=RESET)})[1].state == DeviceState.DISABLED


@pytest.mark.parametrize("end", ["max", "min"])
def test_end_stop_approach_at_speed_under_an_aiding_load(end):
    # a load pulling the way the pump pushes makes the fed chamber cavitate: the piston runs away
    y0, x, f = (0.085, 1e-4, -40.0) if end == "max" else (0.015, -1e-4, 40.0)
    d = batch(params=IEHAParams(Y0=y0))
    _, out = run_until_fault(d, spool(x), 400, f_ext=f)
    assert out.fault == FaultCode.END_STOP_SPEED
    v = out.emergencies[0]["FaultData"]
    assert abs(v) > d.node(1).params.end_stop_speed_max and math.copysign(1.0, v) == math.copysign(1.0, x)
    y = d.true_state(1)["Y"]
    assert (y > 0.09) if end == "max" else (y < 0.01)
    assert_holds(d, dy=50e-6)


def test_fast_runaway_is_motion_not_a_sensor_fault():
    # 1000 N aiding the pump: > 2 m/s through mid-stroke (the fed chamber cavitates); the position readings
    # stay consistent (bounded acceleration), so the fault is the end-stop approach, not implausibility
    d = batch()
    _, out = run_until_fault(d, spool(1e-4), 100, f_ext=-1000.0)
    assert out.fault == FaultCode.END_STOP_SPEED and out.emergencies[0]["FaultData"] > 1.0
    assert d.counters(1)["faults_raised"]["SENSOR_IMPLAUSIBLE"] == 0


def test_position_soft_limit_then_recovery_inward():
    d = batch()
    req = ParamRequest(ParamIndex.POSITION_SOFT_LIMIT_MAX, ParamAccess.WRITE, 50.6)
    d.tick({1: NodeInput(command=OFF, param_requests=[req])})
    _, out = run_until_fault(d, spool(2e-4), 500)
    assert out.fault == FaultCode.POSITION_LIMIT and 0.0506 < out.emergencies[0]["FaultData"] < 0.0508
    assert_holds(d)
    d.tick({1: NodeInput(command=OFF)})
    assert d.tick({1: NodeInput(command=RESET)})[1].state == DeviceState.DISABLED  # at rest: cause gone
    for _ in range(100):
        out = d.tick({1: NodeInput(command=spool(-2e-4))})[1]
    assert out.state == DeviceState.ENABLED and out.feedback["Position"] < 0.0506


def test_coil_i2t_overcurrent_in_current_mode():
    d = batch(nodes=(1,), i2t_overload_time=0.1)
    req = ParamRequest(ParamIndex.COIL_CURRENT_LIMIT, ParamAccess.WRITE, 1.0)
    out = d.tick({1: NodeInput(command=OFF, param_requests=[req])})[1]
    assert out.param_responses[0]["ParamStatus"] == ParamStatus.OK
    k, out = run_until_fault(d, coil(2.0), 1000)
    assert out.fault == FaultCode.COIL_OVERCURRENT
    # capacity 3 I_lim² t = 0.3 A²s at (2² − 1) A² per s: 100 ticks, plus the coil's rise and sensor noise
    assert 95 <= k <= 110, k
    assert abs(out.emergencies[0]["FaultData"] - 2.0) < 0.05
    for _ in range(20):
        out = d.tick()[1]
    assert abs(d.true_state(1)["i_coil"]) < 0.5  # neutral needs little current


# ----------------------------------------------------------------------------------------- sensors
def test_position_sensor_bias_jump_is_implausible():
    d = batch()
    for _ in range(10):
        d.tick({1: NodeInput(command=spool(0.0))})
    d.sensors.bias["position"][d.index(1)] = 5e-3
    out = d.tick({1: NodeInput(command=spool(0.0))})[1]
    assert out.fault == FaultCode.SENSOR_IMPLAUSIBLE
    assert out.emergencies[0]["FaultData"] == float(SensorCheck.POSITION_JUMP)
    assert_holds(d)


def test_saturated_pressure_sensor_blocks_reset_until_removed():
    d = batch()
    d.tick({1: NodeInput(command=spool(0.0))})
    d.sensors.bias["p_b"][0] = 300e5  # the transducer saturates at its 250 bar full scale
    out = d.tick({1: NodeInput(command=spool(0.0))})[1]
    assert out.fault == FaultCode.SENSOR_IMPLAUSIBLE
    assert out.emergencies[0]["FaultData"] == float(SensorCheck.PRESSURE_B_RANGE)
    d.tick({1: NodeInput(command=OFF)})
    assert d.tick({1: NodeInput(command=RESET)})[1].state == DeviceState.FAULT
    d.sensors.bias["p_b"][0] = 0.0
    d.tick({1: NodeInput(command=OFF)})
    assert d.tick({1: NodeInput(command=RESET)})[1].state == DeviceState.DISABLED


def test_stuck_position_sensor_while_pumping():
    d = batch(stuck_ticks=50)
    for _ in range(20):
        d.tick({1: NodeInput(command=spool(2e-4))})
    d.sensors.stuck["position"][0] = True
    k, out = run_until_fault(d, spool(2e-4), 200)
    assert out.fault == FaultCode.SENSOR_IMPLAUSIBLE
    assert out.emergencies[0]["FaultData"] == float(SensorCheck.POSITION_STUCK)
    assert 48 <= k <= 50  # 50 identical readings (the first one held may still count as a change)


def test_stuck_position_sensor_at_rest_is_not_a_fault():
    d = batch(stuck_ticks=50)
    d.sensors.stuck["position"][0] = True
    for _ in range(200):
        out = d.tick({1: NodeInput(command=spool(0.0))})[1]
    assert out.state == DeviceState.ENABLED


# ----------------------------------------------------------------------------------------- setpoints
def test_nan_setpoint_never_reaches_the_plant():
    d = batch()
    for _ in range(10):
        d.tick({1: NodeInput(command=spool(1e-4))})
    out = d.tick({1: NodeInput(command=spool(math.nan))})[1]  # Plant.step raises on NaN: it must not see it
    assert out.fault == FaultCode.INVALID_SETPOINT
    assert_holds(d)


def test_clamped_coil_current_setpoint():
    d = batch()
    for _ in range(5):
        d.tick({1: NodeInput(command=coil(-8.0))})
    s = d.true_state(1)
    assert s["drive_setpoint"] == -IEHAParams().i_max and d.counters(1)["clamped_setpoints"] == 5


# ----------------------------------------------------------------------------------------- parameters
def test_parameter_access_is_per_node_and_persists():
    d = batch(nodes=(4, 9))
    reqs = [
        ParamRequest(ParamIndex.FEEDBACK_RATE_DIVIDER, ParamAccess.WRITE, 4.0),
        ParamRequest(ParamIndex.E2E_MAX_COUNTER_DELTA, ParamAccess.WRITE, 2.0),
        ParamRequest(ParamIndex.NODE_ID, ParamAccess.READ),
        ParamRequest(ParamIndex.NODE_ID, ParamAccess.WRITE, 5.0),
        ParamRequest(77, ParamAccess.READ),
        ParamRequest(ParamIndex.PRESSURE_LIMIT, ParamAccess.WRITE, 300.0),
        ParamRequest(ParamIndex.PRESSURE_LIMIT, 3, 10.0),
    ]
    out = d.tick({9: NodeInput(param_requests=reqs)})
    got = [(r["ParamIndex"], r["ParamStatus"], r["ParamValue"]) for r in out[9].param_responses]
    assert got == [
        (5, 0, 4.0), (6, 0, 2.0), (10, 0, 9.0), (10, 2, 9.0), (77, 1, 0.0), (4, 3, 40.0), (4, 4, 40.0)
    ]  # fmt: skip
    assert out[4].param_responses == []
    for _ in range(10):
        d.tick()
    assert (d.feedback_divider(9), d.e2e_max_counter_delta(9)) == (4, 2)
    assert (d.feedback_divider(4), d.e2e_max_counter_delta(4)) == (1, 3)


# ----------------------------------------------------------------------------------------- determinism
def _scenario(seed: int) -> list:
    d = DeviceBatch([1, 2, 3], IEHAParams(), seed=seed, firmware_params=FirmwareParams(boot_ticks=5))
    log = []
    for k in range(300):
        inputs = {
            1: NodeInput(command=spool(1e-4 * math.sin(k / 20))),
            2: NodeInput(command=coil(0.3) if k % 7 else None, rejections=["crc"] if k % 50 == 3 else ()),
        }
        if k == 100:
            inputs[3] = NodeInput(f_ext=300.0, param_requests=[ParamRequest(1, 1, 30.0)])
        if k == 150:
            d.sensors.noise["p_a"][1] = 1e4
        out = d.tick(inputs)
        log.append(
            [(o.feedback, o.diagnostics, o.heartbeat, o.emergencies, o.param_responses) for o in out.values()]
        )
    log.append([d.true_state(n) for n in (1, 2, 3)])
    return log


def test_deterministic_same_seed_bit_identical():
    a, b = _scenario(11), _scenario(11)
    assert a == b  # float equality: bit-identical values
    c = _scenario(12)
    assert a != c  # the seed matters (sensor noise), so the comparison above is not vacuous
