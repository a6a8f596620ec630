"""The Python API checks its inputs at construction (or at the call), with the same one-line reasons as
the CLI: nothing reaches a run it cannot honour."""

from __future__ import annotations

import pytest

from dbc.transport import BusError
from emulator.api import Emulator
from emulator.faults import FaultError
from firmware_model.firmware_params import FirmwareParams
from firmware_model.plant_params import IEHAParams, ParamError


@pytest.mark.parametrize(
    "kw, match",
    [
        ({"rate": 1e9}, "--rate"),
        ({"rate": 1e-9}, "--rate"),
        ({"margin_us": 1e9}, "--margin-us"),
        ({"tx_phase_us": 1e9}, "--tx-phase-us"),
        ({"nodes": [1, 1]}, "distinct"),
        ({"nodes": [0]}, "1..16"),
        ({"seed": -1}, "seed"),
        ({"duration": float("nan")}, "--duration"),
        ({"firmware_params": FirmwareParams(coil_current_limit=10.0)}, "CoilCurrentLimit"),
        ({"faults": [{"type": "external_force", "newtons": 1e30}]}, "newtons"),
        ({"outbox_limit": -1}, "outbox_limit"),
        ({"bus": {"interface": "udp_multicast", "channel": "239.1.2.3"}}, "--allow-network"),
        ({"interface": "virtual", "channel": "x", "bus_kwargs": {"prot": 1}}, "prot"),
    ],
)
def test_bad_options_fail_at_construction(kw, match):
    kw = {"bus": None, "mode": "fast", **kw}
    with pytest.raises((ValueError, BusError), match=match):  # BusError: a bus that cannot be used
        Emulator(**kw)


def test_bad_values_at_the_call():
    with pytest.raises(ParamError, match=r"bulk modulus must be 1e7\.\.1e11 Pa"):
        IEHAParams(beta=1e300)
    with pytest.raises(ValueError, match="expected a number"):
        FirmwareParams(watchdog_timeout="fast")
    with Emulator(None, mode="fast") as emu:
        with pytest.raises(FaultError, match="force"):
            emu.set_external_force(1, 1e30)
        with pytest.raises(FaultError, match="value"):
            emu.inject("sensor_bias", node=1, sensor="p_a", value=1e30)
        with pytest.raises(ValueError, match="integer"):
            emu.step(1.5)
        emu.set_external_force(1, 100.0)  # a real load is fine
        emu.step(5)
