"""dbc.transport, the bus options of both sides: precedence, interface-local default, bit rates, errors."""

from __future__ import annotations

import argparse
import inspect
import ipaddress
import socket

import can
import cantools
import pytest

from dbc import DBC_CLASSIC, DBC_FD
from dbc import transport as B


@pytest.fixture
def clean(no_can_config, monkeypatch, tmp_path):
    """No python-can configuration (env, files, can.rc) and no vcan0; returns a config file to fill in."""
    monkeypatch.setattr(B, "VCAN_SYSFS", str(tmp_path / "no-vcan0"))
    return no_can_config


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    B.add_bus_arguments(p)
    return p.parse_args(list(argv))


def _vcan0_exists(monkeypatch, tmp_path) -> None:
    monkeypatch.setattr(B, "VCAN_SYSFS", str(tmp_path))  # any existing path stands for the interface


def test_precedence_ladder(clean, monkeypatch, tmp_path):
    """udp_multicast < vcan0 < python-can config file < CAN_* env < command line, each with its reason."""
    s = B.resolve_args(_args())
    assert (s.interface, s.channel) == ("udp_multicast", B.UDP_DEFAULT_GROUP)
    assert s.reason.startswith("default: no vcan0")

    _vcan0_exists(monkeypatch, tmp_path)
    s = B.resolve_args(_args())
    assert (s.interface, s.channel) == ("socketcan", "vcan0") and "exists" in s.reason

    clean.write_text("[default]\ninterface = virtual\nchannel = from-file\nbitrate = 500000\n")
    s = B.resolve_args(_args())
    assert (s.interface, s.channel, s.bitrate) == ("virtual", "from-file", 500_000)
    assert "python-can configuration" in s.reason

    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    monkeypatch.setenv("CAN_CHANNEL", "ff11::1e4a:99")
    s = B.resolve_args(_args())
    assert (s.interface, s.channel) == ("udp_multicast", "ff11::1e4a:99")

    s = B.resolve_args(_args("-i", "virtual", "-c", "cli", "-b", "250000"))
    assert (s.interface, s.channel, s.bitrate) == ("virtual", "cli", 250_000)
    assert s.reason == "given on the command line" and s.kwargs == {}


def test_command_line_values_win_over_the_configuration_they_override(clean):
    """-c/-b with a configured interface: the given values, and the configured ones do not leak into
    can.Bus's keyword arguments (where they would beat the given ones)."""
    clean.write_text(
        "[default]\ninterface = pcan\nchannel = PCAN_USBBUS1\nbitrate = 500000\nreceive_own_messages = True\n"
    )
    s = B.resolve_args(_args("-c", "PCAN_USBBUS2", "-b", "250000"))
    assert (s.interface, s.channel, s.bitrate) == ("pcan", "PCAN_USBBUS2", 250_000)
    assert s.kwargs == {"receive_own_messages": True}
    assert s.bus_config()["bitrate"] == 250_000


def test_default_group_is_interface_local_not_python_cans_site_group(clean):
    group = ipaddress.IPv6Address(B.UDP_DEFAULT_GROUP)
    assert group.is_multicast and B.UDP_DEFAULT_GROUP.startswith(("ff01", "ff11"))
    assert (int(group) >> 112) & 0xF == 1  # scope nibble: interface-local (RFC 4291)
    from can.interfaces.udp_multicast import UdpMulticastBus

    assert UdpMulticastBus.DEFAULT_GROUP_IPv6 != B.UDP_DEFAULT_GROUP
    # ... on python-can's default port, which is why the default spec needs no port kwarg
    assert inspect.signature(UdpMulticastBus).parameters["port"].default == B.UDP_DEFAULT_PORT
    assert "port" not in B.resolve().kwargs
    # -i udp_multicast without -c gets the project group too, not python-can's
    assert B.resolve(interface="udp_multicast").channel == B.UDP_DEFAULT_GROUP


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return s.getsockname()[1]


def test_default_group_carries_frames_between_two_buses(clean):
    spec = B.resolve(kwargs={"port": _free_udp_port()})  # the default bus, on a port of this test's own
    assert spec.channel == B.UDP_DEFAULT_GROUP
    a, b = B.open_bus(spec), B.open_bus(spec)
    try:
        a.send(can.Message(arbitration_id=0x201, data=b"\x01\x02", is_extended_id=False))
        got = b.recv(2.0)
        assert got is not None and (got.arbitration_id, bytes(got.data)) == (0x201, b"\x01\x02")
    finally:
        a.shutdown()
        b.shutdown()


def test_receive_buffer_is_enlarged_where_there_is_a_socket(clean):
    spec = B.resolve(kwargs={"port": _free_udp_port()})
    bus = B.open_bus(spec)
    try:
        sock = bus._multicast._socket  # python-can has no public handle on it
        before = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)
        got = B.enlarge_receive_buffer(bus, 4 * before)
        assert got == sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) >= before
    finally:
        bus.shutdown()
    virtual = B.open_bus(B.resolve(interface="virtual", channel="rcvbuf-test"), rcvbuf=1 << 20)
    try:
        assert B.enlarge_receive_buffer(virtual, 1 << 20) is None  # no socket: nothing to do, no error
    finally:
        virtual.shutdown()


def test_default_bit_rates_are_the_dbc_profiles():
    fd = cantools.database.load_file(DBC_FD).dbc.attributes
    classic = cantools.database.load_file(DBC_CLASSIC).dbc.attributes
    assert B.DEFAULT_DATA_BITRATE == fd["BaudrateCANFD"].value == 5_000_000
    assert B.DEFAULT_BITRATE == fd["Baudrate"].value == classic["Baudrate"].value == 1_000_000
    s = B.resolve(interface="virtual", fd=True)
    assert (s.bitrate, s.data_bitrate) == (B.DEFAULT_BITRATE, B.DEFAULT_DATA_BITRATE)
    assert B.BusSpec("virtual", "x").data_bitrate == B.DEFAULT_DATA_BITRATE


def test_bad_bus_kwargs_is_a_clear_usage_error(capsys):
    for bad in ("port", "=3", "9port=1", "port = 3"):
        with pytest.raises(SystemExit):
            _args("--bus-kwargs", bad)
        err = capsys.readouterr().err
        assert "is not NAME=VALUE" in err and "Traceback" not in err
    assert B.parse_kwarg("receive-own-messages=True") == ("receive_own_messages", True)
    assert _args("--bus-kwargs", "port=4000", "hop_limit=1").bus_kwargs == [("port", 4000), ("hop_limit", 1)]


def test_unusable_input_is_a_bus_error_naming_it(clean, monkeypatch):
    with pytest.raises(B.BusError, match="unknown python-can interface 'carrier-pigeon'"):
        B.resolve(interface="carrier-pigeon")
    for bad in (0, -5):
        with pytest.raises(B.BusError, match="bitrate"):
            B.resolve(interface="virtual", bitrate=bad)
    monkeypatch.setenv("CAN_INTERFACE", "nosuch")  # python-can rejects it: an error, not the default
    with pytest.raises(B.BusError, match="python-can configuration"):
        B.resolve()
    monkeypatch.setenv("CAN_INTERFACE", "virtual")
    monkeypatch.setenv("CAN_BITRATE", "fast")
    with pytest.raises(B.BusError, match=r"bitrate 'fast' \(from the python-can configuration\) is not"):
        B.resolve()


def test_open_failure_is_one_line_naming_the_bus():
    with pytest.raises(B.BusError) as e:
        B.open_bus(B.BusSpec(interface="socketcan", channel="definitely-not-an-interface0"))
    assert "definitely-not-an-interface0" in str(e.value) and "\n" not in str(e.value)


def test_bus_config_sets_bit_rates_only_where_the_interface_takes_them():
    assert B.BusSpec("udp_multicast", "ff11::1").bus_config() == {
        "interface": "udp_multicast",
        "channel": "ff11::1",
        "fd": False,  # python-can's udp_multicast defaults to FD
    }
    cfg = B.BusSpec("pcan", "PCAN_USBBUS1", bitrate=500_000, fd=True).bus_config()
    assert cfg["bitrate"] == 500_000 and cfg["data_bitrate"] == B.DEFAULT_DATA_BITRATE and cfg["fd"]
    assert "bitrate" not in B.BusSpec("virtual", "x", fd=True).bus_config()


def test_cli_args_reach_the_same_bus(clean):
    spec = B.resolve(interface="udp_multicast", channel="ff11::1e4a:7", bitrate=500_000, fd=True,
                     data_bitrate=2_000_000, kwargs={"port": 45000})  # fmt: skip
    again = B.resolve_args(_args(*spec.cli_args()))
    assert again == spec
    assert B.resolve_args(_args(*B.resolve(interface="virtual").cli_args())).fd is False


def test_parse_nodes():
    assert B.parse_nodes("1-3,7") == [1, 2, 3, 7]
    assert B.parse_nodes(" 16, 1 ") == [1, 16]
    for bad, msg in (("0", "1..16"), ("17", "1..16"), ("a", "bad node list"), ("4-2", "bad node list"),
                     ("", "no nodes")):  # fmt: skip
        with pytest.raises(ValueError, match=msg):
            B.parse_nodes(bad)


# ------------------------------------------------------------------------- groups that leave the host
@pytest.mark.parametrize(
    "group, local",
    [
        ("ff11::1e4a:1", True),
        ("ff01::1", True),
        ("ff31::1", True),  # flags P and T, scope 1
        ("ff15:7079:7468:6f6e:6465:6d6f:6d63:6173", False),  # python-can's default: site-local
        ("ff02::1", False),
        ("ff12::1e4a:1", False),
        ("ff0e::1", False),
        ("239.74.163.2", False),
        ("224.0.0.1", False),
    ],
)
def test_udp_multicast_groups_that_leave_the_host_need_allow_network(group, local):
    from dbc.transport import BusError, leaves_host, resolve

    assert (leaves_host("udp_multicast", group) is None) == local
    if local:
        assert resolve("udp_multicast", group).network_warning == ""
        return
    with pytest.raises(BusError, match="--allow-network"):
        resolve("udp_multicast", group)
    spec = resolve("udp_multicast", group, allow_network=True)
    assert "--allow-network" in spec.network_warning
    assert "--allow-network" in spec.cli_args()


def test_unknown_bus_kwargs_are_refused():
    from dbc.transport import BusError, resolve

    with pytest.raises(BusError, match="prot"):
        resolve("udp_multicast", "ff11::1e4a:1", kwargs={"prot": 43114})
    with pytest.raises(BusError, match="rx_queue"):
        resolve("virtual", "x", kwargs={"rx_queue": 3})
    assert resolve("udp_multicast", "ff11::1e4a:1", kwargs={"port": 43114, "hop_limit": 1}).kwargs
