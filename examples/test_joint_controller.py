"""Example suite: a joint controller tested against a virtual IEHA — copy this file to start your own.

Each test gets a fresh emulated actuator on a CAN bus of its own (fixtures of the ``ieha`` pytest plugin,
installed with virtual-ieha). ``ieha_client`` sends E2E-correct Command frames and reads the device's
frames; in lockstep and fast mode ``ieha_client.step()`` advances the device by exactly one 1 ms tick, so the
closed loop is deterministic and does not depend on the speed of the machine. When a test fails, the report
names the CAN trace (candump .log) and a plot of it.

Run: ``pytest examples/`` (``-n 2`` with pytest-xdist works too).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from firmware_model.firmware_params import FirmwareParams
from firmware_model.types import DeviceState, FaultCode
from host_tools.traces import load
from host_tools.verify import verify

K_Q = 55.7  # [1/s] piston speed per metre of pump eccentricity (flow gain 2·N·S_p·n / S_c, Appendix I)
E_MAX = 0.25e-3  # [m] largest eccentricity: the spool set-point the controller may ask for
PRESSURE_A_RANGE = 5  # FaultData of SENSOR_IMPLAUSIBLE: chamber-A pressure reading out of its range


class JointController:
    """The code under test — here a stand-in: a proportional position loop.

    The IEHA is a flow source (piston speed ≈ K_q · spool set-point), so X* = k_p · (Y* − Y) / K_q makes the
    position loop first order with bandwidth k_p [1/s], saturated at E_max.
    """

    def __init__(self, kp: float = 30.0) -> None:
        self.kp = kp

    def update(self, y_ref: float, y: float) -> float:
        return float(np.clip(self.kp * (y_ref - y) / K_Q, -E_MAX, E_MAX))


def step_response(t: np.ndarray, y: np.ndarray, y0: float, y_ref: float, band: float = 0.02
                  ) -> tuple[float, float]:
    """(settling time [s] into ±band of the step — inf if not settled by the end —, overshoot as a fraction
    of the step)."""
    amp = y_ref - y0
    outside = np.nonzero(np.abs(y - y_ref) > band * abs(amp))[0]
    if not len(outside):
        settling = float(t[0])
    elif outside[-1] == len(t) - 1:
        settling = math.inf
    else:
        settling = float(t[outside[-1] + 1])
    overshoot = max(0.0, float(np.max((y - y_ref) * np.sign(amp)))) / abs(amp)
    return settling, overshoot


@pytest.mark.ieha(nodes=[1, 2], mode="lockstep", seed=1)
def test_position_step_meets_settling_time_and_overshoot(ieha_client):
    """Spec: a 2 mm step settles into ±2 % within 250 ms, with at most 5 % overshoot, on every joint."""
    client, ctl = ieha_client, JointController()
    client.enable()  # wait out BOOT, then command SPOOL_POSITION: DISABLED -> ENABLED
    y0 = {n: client.feedback[n]["Position"] for n in client.nodes}
    y_ref = {n: y0[n] + 2e-3 for n in client.nodes}
    ys = {n: [] for n in client.nodes}
    for _ in range(400):  # 400 ms of device time
        for n in client.nodes:
            client.spool(n, ctl.update(y_ref[n], client.feedback[n]["Position"]))
        fb = client.step()
        for n in client.nodes:
            ys[n].append(fb[n]["Position"])
    t = np.arange(1, 401) * 1e-3
    for n in client.nodes:
        settling, overshoot = step_response(t, np.array(ys[n]), y0[n], y_ref[n])
        assert settling <= 0.250, f"node {n}: settled after {settling * 1e3:.0f} ms"
        assert overshoot <= 0.05, f"node {n}: {overshoot:.1%} overshoot"
        assert client.state(n) == DeviceState.ENABLED


@pytest.mark.ieha(mode="lockstep", firmware_params=FirmwareParams(watchdog_timeout=0.030))
def test_watchdog_trips_when_the_controller_stops_sending(ieha_client, ieha_emulator):
    """Spec: 30 ms without a valid Command -> FAULT with COMMAND_TIMEOUT, announced by an Emergency frame."""
    client = ieha_client
    client.enable()
    last_command_tick = client.ticks
    for _ in range(50):  # the SYNC master keeps going; the controller task has died
        client.step()
    assert client.state(1) == DeviceState.FAULT
    assert client.fault_code(1) == FaultCode.COMMAND_TIMEOUT
    (emergency,) = [e for e in client.emergencies if e["FaultCode"] == FaultCode.COMMAND_TIMEOUT]
    assert emergency["tick"] - last_command_tick == 30  # the 30th tick without a command trips it
    assert ieha_emulator.state(1)["fault"] == FaultCode.COMMAND_TIMEOUT  # the device's own view agrees


@pytest.mark.ieha(mode="fast", seed=2)
def test_pressure_sensor_fault_is_detected(ieha_client, ieha_emulator):
    """Spec: a chamber-A pressure transducer that fails to full scale (an open circuit: +300 bar on a 250 bar
    sensor) faults the joint in the first tick it is read, and the controller is told by an Emergency."""
    client, ctl = ieha_client, JointController()
    client.enable()
    y_ref = client.feedback[1]["Position"]
    for _ in range(20):
        client.spool(1, ctl.update(y_ref, client.feedback[1]["Position"]))
        client.step()
    assert client.state(1) == DeviceState.ENABLED
    injected_at = client.ticks
    ieha_emulator.inject("sensor_bias", node=1, sensor="p_a", value=300e5)  # from the next tick on
    for _ in range(5):
        client.spool(1, ctl.update(y_ref, client.feedback[1]["Position"]))
        client.step()
    (emergency,) = client.emergencies
    assert emergency["FaultCode"] == FaultCode.SENSOR_IMPLAUSIBLE
    assert emergency["FaultData"] == PRESSURE_A_RANGE
    assert emergency["tick"] == injected_at + 1  # detected in the first tick with the faulty reading
    assert client.state(1) == DeviceState.FAULT


@pytest.mark.ieha(mode="lockstep", seed=4, trace="always")
def test_recorded_trace_replays_and_verifies(ieha_client, ieha_trace):
    """A lockstep run recorded on the bus replays bit-exactly into the model (``ieha-ctl verify``); the same
    trace against another sensor-noise seed does not."""
    client, ctl = ieha_client, JointController()
    client.enable()
    y_ref = client.feedback[1]["Position"] + 1e-3
    for _ in range(200):
        client.spool(1, ctl.update(y_ref, client.feedback[1]["Position"]))
        client.step()
    trace = load(ieha_trace.flush())  # everything the bus carried so far, as a candump .log
    result = verify(trace, seed=4)
    assert result["match"] and result["bit_exact"], result["first_divergence"]
    assert result["ticks"] == client.ticks
    assert not verify(trace, seed=5)["match"]
