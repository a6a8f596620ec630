from __future__ import annotations

import argparse

import can
import pytest

from dbc import transport as buses
from dbc import transport as shared


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    buses.add_bus_arguments(p)
    return p.parse_args(list(argv))


@pytest.fixture
def no_config(no_can_config):
    """No python-can configuration: no env vars, no config files, no can.rc."""


def test_default_is_udp_multicast_without_vcan0(no_config, monkeypatch):
    monkeypatch.setattr(shared, "VCAN_SYSFS", "/nonexistent/vcan0")
    spec = buses.resolve_args(_args())
    assert spec.interface == "udp_multicast" and spec.channel == buses.UDP_DEFAULT_GROUP
    assert "default" in spec.reason and spec.bitrate == 1_000_000


def test_default_is_vcan0_when_it_exists(no_config, monkeypatch, tmp_path):
    monkeypatch.setattr(shared, "VCAN_SYSFS", str(tmp_path))
    spec = buses.resolve_args(_args())
    assert (spec.interface, spec.channel) == ("socketcan", "vcan0")


def test_python_can_environment_config(no_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "envbus")
    spec = buses.resolve_args(_args())
    assert (spec.interface, spec.channel) == ("virtual", "envbus")
    assert "python-can" in spec.reason


def test_command_line_wins(no_config, monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "socketcan")
    spec = buses.resolve_args(
        _args("-i", "virtual", "-c", "x", "-b", "500000", "--fd", "--bus-kwargs", "rx_queue_size=1234")
    )
    assert (spec.interface, spec.channel, spec.bitrate, spec.fd) == ("virtual", "x", 500000, True)
    assert spec.kwargs == {"rx_queue_size": 1234}
    assert "500/5000 kbit/s" in spec.describe()


def test_same_bus_as_the_emulator_without_options(no_config, monkeypatch):
    """ieha-ctl and ieha-emu resolve one bus from the same (absent) options: the shared dbc.transport."""
    from emulator import buses as emu_buses
    from emulator.cli import build_parser

    monkeypatch.setattr(shared, "VCAN_SYSFS", "/nonexistent/vcan0")
    host = buses.resolve_args(_args())
    emu = emu_buses.resolve_args(build_parser().parse_args(["run"]))
    assert (host.interface, host.channel, host.bitrate, host.fd, host.data_bitrate, host.kwargs) == (
        emu.interface, emu.channel, emu.bitrate, emu.fd, emu.data_bitrate, emu.kwargs)  # fmt: skip
    assert host.channel == shared.UDP_DEFAULT_GROUP and host.data_bitrate == 5_000_000


def test_bad_interface_and_bad_kwarg(no_config):
    with pytest.raises(buses.BusError, match="unknown python-can interface"):
        buses.resolve_args(_args("-i", "nosuchbus"))
    with pytest.raises(SystemExit):
        _args("--bus-kwargs", "not-a-kwarg")


def test_open_bus_virtual_roundtrip(no_config):
    spec = buses.resolve_args(_args("-i", "virtual", "-c", "buses-test"))
    a, b = buses.open_bus(spec), buses.open_bus(spec)
    try:
        a.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
        assert b.recv(1.0).arbitration_id == 0x123
    finally:
        a.shutdown()
        b.shutdown()


def test_open_bus_failure_is_one_line(no_config):
    spec = buses.BusSpec(interface="socketcan", channel="definitely-not-an-interface0")
    with pytest.raises(buses.BusError) as e:
        buses.open_bus(spec)
    assert "definitely-not-an-interface0" in str(e.value) and "\n" not in str(e.value)
