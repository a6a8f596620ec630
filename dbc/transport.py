"""The IEHA bus's transport profile: bit rates of the DBC profiles and how a tool reaches the bus.

``ieha-emu`` and ``ieha-ctl`` both resolve their bus here, so the two sides meet without options.
Precedence: command line (python-can's own flags ``-i -c -b --fd --data-bitrate --bus-kwargs``) > python-can
configuration (``~/.canrc``, ``/etc/can.conf``, ``CAN_INTERFACE``/``CAN_CHANNEL``/``CAN_BITRATE``) > project
default: SocketCAN ``vcan0`` where ``/sys/class/net/vcan0`` exists, else ``udp_multicast`` on
:data:`UDP_DEFAULT_GROUP`, port :data:`UDP_DEFAULT_PORT` (needs neither root nor kernel CAN support).

The default group is interface-local (scope 1): Linux loops its datagrams back to the sockets of this host
and never puts them on a link. python-can's own default group (``ff15:7079:…``) is site-scoped and goes out
on the default interface's link; a demo must not spray a site network. The ``1`` in ``ff11`` is the T flag
(RFC 4291: a group not assigned by IANA). Tests isolate themselves with groups and ports of their own.

This module may import python-can, never the emulator, firmware_model or host_tools.
"""

from __future__ import annotations

import argparse
import inspect
import ipaddress
import os
import re
import socket
from dataclasses import dataclass, field
from typing import Any

import can
from can.util import cast_from_string

from .codec import NODES
from .errors import BusError  # the family's bus error (dbc.errors); importable from here as before

__all__ = [
    "BIT_RATE_RANGE",
    "DATA_BIT_RATE_RANGE",
    "DEFAULT_BITRATE",
    "DEFAULT_CHANNELS",
    "DEFAULT_DATA_BITRATE",
    "UDP_DEFAULT_GROUP",
    "UDP_DEFAULT_PORT",
    "VCAN_SYSFS",
    "BusError",
    "BusSpec",
    "add_bus_arguments",
    "check_bus_kwargs",
    "default_interface",
    "enlarge_receive_buffer",
    "leaves_host",
    "open_bus",
    "parse_kwarg",
    "parse_nodes",
    "python_can_config",
    "resolve",
    "resolve_args",
]

DEFAULT_BITRATE = 1_000_000  # "Baudrate" of both DBC profiles
#: bit rates CAN runs at (ISO 11898: 1 Mbit/s tops the nominal phase; FD data phases reach ~8-12 Mbit/s)
BIT_RATE_RANGE = (1_000, 1_000_000)
DATA_BIT_RATE_RANGE = (1_000, 16_000_000)
DEFAULT_DATA_BITRATE = 5_000_000  # "BaudrateCANFD" of the FD profile (ieha_fd.dbc)
VCAN_SYSFS = "/sys/class/net/vcan0"
UDP_DEFAULT_GROUP = "ff11::1e4a:1"  # interface-local: never leaves the host ("1e4a": IEHA)
UDP_DEFAULT_PORT = 43113  # python-can's UdpMulticastBus default port, so can.viewer -c ff11::1e4a:1 sees it
DEFAULT_CHANNELS: dict[str, Any] = {
    "udp_multicast": UDP_DEFAULT_GROUP,
    "socketcan": "vcan0",
    "virtual": "ieha",
}
_NO_BITRATE = ("virtual", "udp_multicast", "socketcan")  # the bitrate is the interface's, not ours to set


@dataclass
class BusSpec:
    """Everything ``can.Bus`` gets, the bit rates of the wire-time and bus-load figures, and why this bus."""

    interface: str
    channel: Any
    bitrate: int = DEFAULT_BITRATE
    fd: bool = False
    data_bitrate: int = DEFAULT_DATA_BITRATE
    kwargs: dict[str, Any] = field(default_factory=dict)
    reason: str = ""
    #: set when ``--allow-network`` let a group that leaves the host through: the tools print it first
    network_warning: str = ""

    def describe(self) -> str:
        extra = "".join(f" {k}={v}" for k, v in sorted(self.kwargs.items()))
        rate = (
            f" CAN FD {self.bitrate // 1000}/{self.data_bitrate // 1000} kbit/s"
            if self.fd
            else f" {self.bitrate // 1000} kbit/s"
        )
        return f"{self.interface} channel {self.channel}{extra}{rate}"

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (metrics, trace headers)."""
        return {
            "interface": self.interface,
            "channel": str(self.channel),
            "bitrate": self.bitrate,
            "fd": self.fd,
            "data_bitrate": self.data_bitrate if self.fd else None,
            "kwargs": {
                k: (v if isinstance(v, int | float | bool) else str(v)) for k, v in self.kwargs.items()
            },
            "reason": self.reason,
        }

    def cli_args(self) -> list[str]:
        """The options of :func:`add_bus_arguments` that reach this bus from another tool's command line."""
        args = ["-i", self.interface, "-c", str(self.channel), "-b", str(self.bitrate)]
        if self.fd:
            args += ["--fd", "--data-bitrate", str(self.data_bitrate)]
        if self.network_warning:
            args.append("--allow-network")
        if self.kwargs:
            args += ["--bus-kwargs", *(f"{k}={v}" for k, v in self.kwargs.items())]
        return args

    def bus_config(self) -> dict[str, Any]:
        """The keyword arguments of ``can.Bus``. udp_multicast and socketcan are told ``fd`` explicitly
        (udp_multicast defaults to FD); hardware interfaces get the bit rates."""
        config: dict[str, Any] = dict(self.kwargs)
        config.update(interface=self.interface, channel=self.channel)
        if self.interface not in _NO_BITRATE:
            config.setdefault("bitrate", self.bitrate)
        if self.fd:
            config["fd"] = True
            if self.interface not in _NO_BITRATE:
                config.setdefault("data_bitrate", self.data_bitrate)
        elif self.interface in ("udp_multicast", "socketcan"):
            config["fd"] = False
        return config


def parse_kwarg(text: str) -> tuple[str, Any]:
    """``NAME=VALUE`` of ``--bus-kwargs`` -> (name, value cast as python-can casts config values)."""
    m = re.match(r"^([_a-zA-Z][_a-zA-Z0-9-]*)=(\S*)$", text)
    if not m:
        raise argparse.ArgumentTypeError(f"bus kwarg {text!r} is not NAME=VALUE (e.g. port=43114)")
    return m[1].replace("-", "_"), cast_from_string(m[2])


def add_bus_arguments(parser: argparse.ArgumentParser) -> Any:
    """The bus options of ``python -m can.logger``; returns the argument group (a tool may add to it)."""
    g = parser.add_argument_group(
        f"bus (python-can conventions; default: vcan0 if present, else udp_multicast {UDP_DEFAULT_GROUP})"
    )
    g.add_argument(
        "-i", "--interface", help="python-can interface: socketcan, udp_multicast, virtual, pcan, ..."
    )
    g.add_argument("-c", "--channel", help="channel: vcan0, can0, a multicast group (udp_multicast), ...")
    g.add_argument(
        "-b",
        "--bitrate",
        type=int,
        help=f"nominal bitrate in bit/s (default {DEFAULT_BITRATE}; also sets the wire-time and bus-load "
        "figures)",
    )
    g.add_argument("--fd", action="store_true", default=None, help="CAN FD, with the DBC's FD profile")
    g.add_argument(
        "--data-bitrate",
        type=int,
        help=f"CAN FD data-phase bitrate in bit/s (default {DEFAULT_DATA_BITRATE})",
    )
    g.add_argument(
        "--allow-network",
        action="store_true",
        help="allow a udp_multicast group that leaves this host (IPv4, or IPv6 scope above "
        "interface-local ff01::/16, ff11::/16): 1 kHz traffic on the LAN, anyone on it can inject frames",
    )
    g.add_argument(
        "--bus-kwargs",
        nargs="+",
        type=parse_kwarg,
        default=[],
        metavar="NAME=VALUE",
        help="extra can.Bus keyword arguments, e.g. port=43114 for udp_multicast",
    )
    return g


def python_can_config() -> dict[str, Any] | None:
    """python-can's config files and environment, or None if they name no interface.

    A configuration python-can cannot use (an unknown interface, a port that is no number) is a
    :class:`BusError`, not a silent fall-back to the default."""
    try:
        cfg = dict(can.util.load_config())
    except can.CanInterfaceNotImplementedError as e:  # python-can raises this for "no interface" too
        if _configured_interface() is None:
            return None
        raise BusError(f"python-can configuration (file or CAN_* env) unusable: {e}") from None
    except (ValueError, TypeError, KeyError) as e:
        raise BusError(f"python-can configuration (file or CAN_* env) unusable: {e}") from None
    return cfg if cfg.get("interface") else None


def _configured_interface() -> Any:
    """The interface python-can's sources name (can.rc, CAN_* env, config files), if any."""
    try:
        sources = [can.rc, can.util.load_environment_config(), can.util.load_file_config()]
    except Exception:  # an unreadable file: python-can names the problem when it loads it
        return "?"
    for src in sources:
        if src.get("interface") or src.get("bustype"):
            return src.get("interface") or src.get("bustype")
    return None


def default_interface() -> tuple[str, Any, str]:
    """(interface, channel, why) of the project default."""
    if os.path.exists(VCAN_SYSFS):
        return "socketcan", "vcan0", f"{VCAN_SYSFS} exists"
    return (
        "udp_multicast",
        UDP_DEFAULT_GROUP,
        f"no vcan0 ({VCAN_SYSFS} missing); udp_multicast needs no set-up",
    )


def leaves_host(interface: str, channel: Any) -> str | None:
    """Why a udp_multicast group's datagrams leave this host (None: they do not, or not udp_multicast).

    Linux keeps only interface-local IPv6 groups (scope 1: ff01::/16, ff11::/16 and the other flag
    combinations ffX1::/16) on the host; every IPv4 group and every wider IPv6 scope goes out on a link.
    A channel that is no IP address is left to python-can to refuse."""
    if interface != "udp_multicast":
        return None
    try:
        addr = ipaddress.ip_address(str(channel).split("%", 1)[0])
    except ValueError:
        return None
    if addr.version == 4:
        return f"IPv4 group {channel} is sent on the network"
    scope = addr.packed[1] & 0x0F
    if addr.is_multicast and scope == 1:
        return None
    return f"IPv6 group {channel} (scope {scope:x}, not interface-local) is sent on the network"


def check_bus_kwargs(interface: str, kwargs: dict[str, Any]) -> None:
    """:class:`BusError` for a ``--bus-kwargs`` name the interface's ``can.Bus`` does not take.

    python-can passes unknown keywords through to ``BusABC`` and ignores them, so a typo (``prot=43114``)
    would silently run on the default port. Checked for interfaces whose constructor names all it takes
    (no ``**kwargs`` passed on to a vendor library)."""
    if not kwargs:
        return
    try:
        module, cls_name = can.interfaces.BACKENDS[interface]
        cls = getattr(__import__(module, fromlist=[cls_name]), cls_name)
    except Exception:  # an interface that cannot even be imported: python-can names it when opening
        return
    if interface not in _KNOWN_KWARGS_INTERFACES:
        return
    known: dict[str, Any] = {"can_filters": None}  # name -> default (its type is the expected one)
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        try:
            params = inspect.signature(init).parameters.values()
        except (TypeError, ValueError):
            continue
        for p in params:
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY):
                known.setdefault(p.name, p.default)
    for name in ("self", "channel", "interface", "bustype"):
        known.pop(name, None)
    unknown = sorted(set(kwargs) - set(known))
    if unknown:
        raise BusError(
            f"--bus-kwargs {unknown[0]}: not an option of the {interface} bus "
            f"(it takes: {', '.join(sorted(known))})"
        )
    for name, value in kwargs.items():
        default = known[name]
        if isinstance(default, bool) and not isinstance(value, bool):
            raise BusError(f"--bus-kwargs {name}={value!r}: expected True or False")
        int_wanted = isinstance(default, int) and not isinstance(default, bool)
        if int_wanted and (isinstance(value, bool) or not isinstance(value, int)):
            raise BusError(f"--bus-kwargs {name}={value!r}: expected an integer")


_KNOWN_KWARGS_INTERFACES = ("virtual", "udp_multicast", "socketcan")


def resolve(
    interface: str | None = None,
    channel: Any = None,
    bitrate: int | None = None,
    fd: bool | None = None,
    data_bitrate: int | None = None,
    kwargs: dict[str, Any] | None = None,
    allow_network: bool = False,
) -> BusSpec:
    """Command line > python-can configuration > project default; :class:`BusError` if unusable.

    A udp_multicast group that leaves the host (:func:`leaves_host`) is refused unless ``allow_network``;
    then the spec's ``network_warning`` says so."""
    kwargs = dict(kwargs or {})
    given_kwargs = dict(kwargs)  # the python-can configuration's own keys are python-can's business
    reason = "given on the command line"
    configured: set[str] = set()  # which values came from the python-can configuration
    if interface is None:
        cfg = python_can_config()
        if cfg is not None:
            interface, reason = cfg.pop("interface"), "from the python-can configuration (file or CAN_* env)"
            # what the command line gives wins; the rest of the configuration goes to can.Bus
            given = {"channel": channel, "bitrate": bitrate, "fd": fd, "data_bitrate": data_bitrate}
            for k, v in given.items():
                value = cfg.pop(k, None)
                if v is None and value is not None:
                    given[k] = value
                    configured.add(k)
            channel, bitrate, fd, data_bitrate = given.values()
            for k, v in cfg.items():
                if v is not None and k != "timing":
                    kwargs.setdefault(k, v)
        else:
            interface, default_channel, why = default_interface()
            reason = f"default: {why}"
            channel = channel if channel is not None else default_channel
    if interface not in can.VALID_INTERFACES:
        raise BusError(
            f"unknown python-can interface {interface!r} (known: {', '.join(sorted(can.VALID_INTERFACES))})"
        )
    if channel is None:
        channel = DEFAULT_CHANNELS.get(interface)
    check_bus_kwargs(str(interface), given_kwargs)
    why = leaves_host(str(interface), channel)
    warning = ""
    if why is not None:
        if not allow_network:
            raise BusError(
                f"udp_multicast: {why} (1 kHz CAN traffic on the LAN, and anyone on it can inject frames); "
                f"use an interface-local group such as {UDP_DEFAULT_GROUP}, or pass --allow-network"
            )
        warning = f"warning: --allow-network: {why}; anyone on that network can inject frames"
    return BusSpec(
        interface=str(interface),
        channel=channel,
        bitrate=_bit_rate("bitrate", bitrate, DEFAULT_BITRATE, "bitrate" in configured, BIT_RATE_RANGE),
        fd=bool(fd),
        data_bitrate=_bit_rate(
            "data bitrate", data_bitrate, DEFAULT_DATA_BITRATE, "data_bitrate" in configured,
            DATA_BIT_RATE_RANGE,
        ),
        kwargs=kwargs,
        reason=reason,
        network_warning=warning,
    )


def _bit_rate(what: str, value: Any, default: int, configured: bool, span: tuple[int, int]) -> int:
    if value is None:
        return default
    try:
        rate = int(value)
    except (TypeError, ValueError):
        rate = 0
    where = " (from the python-can configuration)" if configured else ""
    if rate <= 0 or (rate != value and not isinstance(value, str)):
        raise BusError(f"{what} {value!r}{where} is not a positive whole number of bit/s")
    if not span[0] <= rate <= span[1]:
        raise BusError(f"{what} {value!r}{where}: a CAN bus runs at {span[0]}..{span[1]} bit/s")
    return rate


def resolve_args(args: argparse.Namespace) -> BusSpec:
    """:func:`resolve` of the options :func:`add_bus_arguments` added (missing ones count as not given)."""
    return resolve(
        interface=getattr(args, "interface", None),
        channel=getattr(args, "channel", None),
        bitrate=getattr(args, "bitrate", None),
        fd=getattr(args, "fd", None),
        data_bitrate=getattr(args, "data_bitrate", None),
        kwargs=dict(getattr(args, "bus_kwargs", None) or []),
        allow_network=bool(getattr(args, "allow_network", False)),
    )


def open_bus(spec: BusSpec, *, rcvbuf: int | None = None) -> can.BusABC:
    """Open the bus or raise :class:`BusError` with one line naming it.

    ``rcvbuf``: enlarge the socket receive buffer to this many bytes (:func:`enlarge_receive_buffer`), so
    a recorder or a listener starved of CPU for a while absorbs bursts at full bus load.
    """
    try:
        bus = can.Bus(**spec.bus_config())
    except Exception as exc:  # python-can raises many types; the user needs one line
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if "msgpack" in msg:
            msg += " (pip install msgpack: python-can's udp_multicast needs it)"
        raise BusError(f"cannot open bus {spec.describe()}: {msg}") from None
    if rcvbuf:
        enlarge_receive_buffer(bus, rcvbuf)
    return bus


def enlarge_receive_buffer(bus: can.BusABC, size: int) -> int | None:
    """Best effort: raise SO_RCVBUF (SO_RCVBUFFORCE as root, else capped by rmem_max) of the bus's socket
    (udp_multicast, socketcan); returns the size granted, None without a socket. python-can has no public
    handle on the udp_multicast socket."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None) or getattr(bus, "socket", None)
    if not isinstance(sock, socket.socket):
        return None
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            break
        except OSError:
            continue
    return sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)


def parse_nodes(text: str) -> list[int]:
    """``1-4`` / ``1,3`` / ``1-3,7`` -> sorted node IDs of the protocol (1..16); ValueError otherwise."""
    nodes: set[int] = set()
    for part in (p.strip() for p in str(text).split(",")):
        if not part:
            continue
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                if a > b:
                    raise ValueError
                nodes.update(range(a, b + 1))
            else:
                nodes.add(int(part))
        except ValueError:
            raise ValueError(f"bad node list {text!r} (use e.g. 1-4 or 1,3)") from None
    if not nodes:
        raise ValueError(f"bad node list {text!r}: no nodes")
    bad = sorted(n for n in nodes if n not in NODES)
    if bad:
        raise ValueError(f"node IDs must be {NODES.start}..{NODES.stop - 1}, got {bad[0]}")
    return sorted(nodes)
