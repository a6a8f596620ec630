"""A bus of its own for every test: a ``virtual`` channel name or an interface-local ``udp_multicast`` group
and free port, unique per pytest-xdist worker, process and test, so parallel tests never see each other's
frames. Standard library only at import time.
"""

from __future__ import annotations

import itertools
import os
import socket
from typing import TYPE_CHECKING, Any

from .options import IEHAOptions, OptionError

if TYPE_CHECKING:
    from emulator.buses import BusSpec

__all__ = ["UDP_PORT_RANGE", "bus_spec", "isolated_channel", "worker_id"]

UDP_PORT_RANGE = (20000, 32768)  # below Linux's ephemeral range (32768-60999): no race with outgoing sockets

_channel_seq = itertools.count(1)


def worker_id() -> str:
    """The pytest-xdist worker (``gw0``, ``gw1``, ...) or ``main``."""
    return os.environ.get("PYTEST_XDIST_WORKER", "main")


def _port_free(port: int) -> bool:
    """No socket holds this UDP port (python-can binds ``("", port)`` with SO_REUSEADDR/SO_REUSEPORT; a probe
    without them fails while any such socket exists)."""
    for family, addr in ((socket.AF_INET6, "::"), (socket.AF_INET, "0.0.0.0")):
        try:
            s = socket.socket(family, socket.SOCK_DGRAM)
        except OSError:
            continue
        try:
            s.bind((addr, port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def isolated_channel(interface: str) -> tuple[str, dict[str, Any]]:
    """(channel, extra ``can.Bus`` kwargs) that no other test, worker or process uses right now.

    ``virtual``: a channel name (virtual channels live inside one process). ``udp_multicast``: an
    interface-local group ``ff01::1e4a:<pid>:<n>`` and a free port. On Linux every socket bound to a port
    receives the datagrams of all groups joined on it (IP_MULTICAST_ALL), so the port, not the group, is
    what isolates; the group keeps traces apart in a capture of the loopback interface.
    """
    n = next(_channel_seq)
    pid = os.getpid()
    if interface == "virtual":
        return f"ieha-{worker_id()}-{pid}-{n}", {}
    if interface == "udp_multicast":
        group = f"ff01::1e4a:{(pid >> 16) & 0xFFFF:x}:{pid & 0xFFFF:x}:{n & 0xFFFF:x}"
        lo, hi = UDP_PORT_RANGE
        span = hi - lo
        start = (pid * 7919 + n * 104729) % span
        for i in range(span):
            port = lo + (start + i * 389) % span  # 389 is prime to the span: every port once
            if _port_free(port):
                return group, {"port": port}
        raise OSError(f"no free UDP port in {lo}..{hi - 1}")
    raise OptionError(f"bus {interface!r} has no isolated channel; give channel=... "
                      "(used as is, not isolated)")


def bus_spec(options: IEHAOptions) -> BusSpec:
    """The :class:`emulator.buses.BusSpec` of a test: the isolated channel unless one is given."""
    from dbc.transport import BusError
    from emulator.buses import resolve

    kwargs = dict(options.bus_kwargs)
    channel = options.channel
    if channel is None:
        channel, extra = isolated_channel(options.bus)
        kwargs = {**extra, **kwargs}
    try:
        spec = resolve(interface=options.bus, channel=channel, fd=options.fd, kwargs=kwargs,
                       nodes=list(options.nodes))
    except BusError as e:
        raise OptionError(str(e)) from None
    spec.reason = f"isolated by the ieha pytest plugin ({worker_id()})" if options.channel is None else (
        "channel given to the ieha pytest plugin (not isolated)")
    return spec

