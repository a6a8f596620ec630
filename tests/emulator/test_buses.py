"""Bus selection: command line > python-can configuration > vcan0 > udp_multicast, with the reason."""

from __future__ import annotations

import pytest

from dbc import transport as shared
from dbc.transport import BusError, parse_nodes
from emulator import buses
from emulator.buses import parse_bus_spec, resolve


def test_default_is_udp_multicast_without_vcan0(monkeypatch):
    monkeypatch.setattr(shared, "python_can_config", lambda: None)
    monkeypatch.setattr(shared, "VCAN_SYSFS", "/nonexistent/vcan0")
    s = resolve(nodes=[2, 3])
    assert s.interface == "udp_multicast" and s.channel == shared.UDP_DEFAULT_GROUP
    assert "no vcan0" in s.reason and s.nodes == [2, 3]
    assert isinstance(s, buses.BusSpec) and isinstance(s, shared.BusSpec)


def test_default_is_vcan0_where_it_exists(monkeypatch, tmp_path):
    monkeypatch.setattr(shared, "python_can_config", lambda: None)
    monkeypatch.setattr(shared, "VCAN_SYSFS", str(tmp_path))  # any existing path stands for the interface
    s = resolve()
    assert (s.interface, s.channel) == ("socketcan", "vcan0") and "exists" in s.reason


def test_python_can_environment_is_used(monkeypatch):
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_CHANNEL", "from-env")
    monkeypatch.setenv("CAN_BITRATE", "500000")
    s = resolve()
    assert (s.interface, s.channel, s.bitrate) == ("virtual", "from-env", 500000)
    assert "python-can configuration" in s.reason
    s = resolve(interface="udp_multicast", channel="ff01::1")  # the command line wins
    assert s.interface == "udp_multicast" and s.reason == "given on the command line"


def test_bad_interface_and_specs():
    with pytest.raises(BusError, match="unknown python-can interface"):
        resolve(interface="carrier-pigeon")
    assert parse_nodes("1-3,7") == [1, 2, 3, 7]
    for bad in ("0", "17", "a", "4-2", ""):
        with pytest.raises(ValueError):
            parse_nodes(bad)
    spec = parse_bus_spec("interface=udp_multicast,channel=ff01::2,port=4000,nodes=5;6,bitrate=500000")
    assert spec == {
        "interface": "udp_multicast",
        "channel": "ff01::2",
        "bitrate": 500000,
        "nodes": [5, 6],
        "kwargs": {"port": 4000},
    }
    with pytest.raises(ValueError, match="not KEY=VALUE"):
        parse_bus_spec("udp_multicast")
    with pytest.raises(ValueError, match="bitrate='fast' is not an integer"):
        parse_bus_spec("interface=virtual,nodes=2,bitrate=fast")


def test_run_options_resolve_to_per_bus_nodes(monkeypatch):
    """``ieha-emu run``: the shared bus options, ``--bus`` for more buses, each BusSpec with its nodes."""
    from emulator.cli import build_parser
    from emulator.run import config_from_args

    monkeypatch.setattr(shared, "python_can_config", lambda: None)
    monkeypatch.setattr(shared, "VCAN_SYSFS", "/nonexistent/vcan0")
    args = build_parser().parse_args(
        ["run", "--nodes", "1-2", "--fd", "--bus-kwargs", "port=45001",
         "--bus", "interface=udp_multicast,channel=ff11::1e4a:2,nodes=5;6,port=45002"]
    )  # fmt: skip
    first, extra = config_from_args(args).buses
    assert (first.channel, first.nodes, first.kwargs) == (shared.UDP_DEFAULT_GROUP, [1, 2], {"port": 45001})
    assert first.data_bitrate == shared.DEFAULT_DATA_BITRATE and "default" in first.reason
    assert (extra.channel, extra.nodes, extra.kwargs) == ("ff11::1e4a:2", [5, 6], {"port": 45002})
    assert first.fd and extra.fd  # --fd applies to the --bus buses too
    assert extra.reason == "given with --bus"
