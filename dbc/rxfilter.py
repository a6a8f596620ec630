"""Acceptance filtering and receive accounting of one open python-can bus, as a CAN controller's filters.

Why: a bus carries frames for many nodes (and a udp_multicast socket gets its own sends back). A tool that
consumes a few IDs should not pay a full python-can receive and decode for each of the others, or a flood
of foreign traffic starves its own cycle. :class:`RxPath` installs, on an open bus, the cheapest filter the
interface allows:

* ``socketcan``: kernel receive filters (``CAN_RAW_FILTER`` via python-can's ``set_filters``): other IDs
  never wake the process.
* ``udp_multicast``: the bus's receive reads the raw datagram and drops, before any msgpack decoding,
  (a) the datagrams this bus itself sent (own echoes, recognised by their exact bytes: what was sent, not
  its ID) and (b) frames whose ID, read from the fixed msgpack prefix python-can writes, is not accepted.
  A datagram of another layout (or garbage) takes python-can's full decode, which names the problem.
* anything else (``virtual``, hardware): unfiltered; python-can's software filters would cost as much as
  the caller's own ID check.

Own echoes on other interfaces (``receive_own_messages=True``) are recognised by :meth:`RxPath.is_echo` from
the frames sent through :meth:`RxPath.send`. :meth:`RxPath.drops` reads the kernel's count of frames dropped
for the socket (a full receive buffer): ``SO_MEMINFO``'s ``SK_MEMINFO_DROPS``, the counter ``SO_RXQ_OVFL``
reports per frame, for UDP and CAN_RAW sockets alike.

This module may import python-can, never the emulator, firmware_model or host_tools.
"""

from __future__ import annotations

import collections
import select
import socket
import struct
import time
from collections.abc import Iterable
from typing import Any

import can

from .ids import can_filters

SO_MEMINFO = getattr(socket, "SO_MEMINFO", 55)  # Linux >= 4.12; index 8 of the u32 array: drops
SK_MEMINFO_DROPS = 8
ECHO_WINDOW_NS = 10_000_000_000  # an echo not read by then was dropped by the kernel (counted); forget it
ECHO_MAX_PENDING = 1 << 16

# python-can's pack_message writes an 11-entry map: timestamp (float64), then arbitration_id, then
# is_extended_id. The ID is read at fixed offsets from that layout; any other layout is decoded fully.
_P_HEAD = b"\x8b\xa9timestamp\xcb"
_P_AID = b"\xaearbitration_id"
_P_EXT = b"\xaeis_extended_id"
_AID_AT = len(_P_HEAD) + 8 + len(_P_AID)


def peek_udp_id(data: bytes) -> tuple[int, bool] | None:
    """(arbitration ID, extended) of a python-can udp_multicast datagram, None if not of that layout."""
    if not data.startswith(_P_HEAD) or data[len(_P_HEAD) + 8 : _AID_AT] != _P_AID:
        return None
    try:
        b = data[_AID_AT]
        if b < 0x80:
            aid, pos = b, _AID_AT + 1
        elif b == 0xCC:
            aid, pos = data[_AID_AT + 1], _AID_AT + 2
        elif b == 0xCD:
            aid, pos = int.from_bytes(data[_AID_AT + 1 : _AID_AT + 3], "big"), _AID_AT + 3
        elif b == 0xCE:
            aid, pos = int.from_bytes(data[_AID_AT + 1 : _AID_AT + 5], "big"), _AID_AT + 5
        else:
            return None
        if data[pos : pos + len(_P_EXT)] != _P_EXT:
            return None
        flag = data[pos + len(_P_EXT)]
    except IndexError:
        return None
    if flag not in (0xC2, 0xC3):
        return None
    return aid, flag == 0xC3


def socket_of(bus: Any) -> socket.socket | None:
    """The OS socket under a python-can bus (udp_multicast, socketcan), None if it has none."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None) or getattr(bus, "socket", None)
    return sock if isinstance(sock, socket.socket) else None


def socket_drops(bus: Any) -> int | None:
    """Frames the kernel dropped for this bus's socket since it was opened (receive buffer full)."""
    sock = socket_of(bus)
    if sock is None:
        return None
    try:
        raw = sock.getsockopt(socket.SOL_SOCKET, SO_MEMINFO, 4 * (SK_MEMINFO_DROPS + 1))
        return int(struct.unpack(f"{SK_MEMINFO_DROPS + 1}I", raw[: 4 * (SK_MEMINFO_DROPS + 1)])[-1])
    except (OSError, struct.error):
        return None


class RxPath:
    """The receive filter and echo bookkeeping of one open bus (see the module docstring).

    Args:
        bus: an open python-can bus.
        accept: standard IDs to deliver (None: everything; then nothing is filtered).
        echoes: whether the bus loops this process's own sends back (None: udp_multicast does, others
            when opened with ``receive_own_messages``).
    """

    def __init__(self, bus: can.BusABC, accept: Iterable[int] | None, echoes: bool | None = None) -> None:
        self.bus = bus
        self.accept = frozenset(accept) if accept is not None else None
        self.discarded = 0  # frames not accepted, dropped before decoding
        self.own_echo = 0  # own sends looped back, dropped before decoding (udp) or recognised
        self._pending: dict[Any, int] = {}
        self._order: collections.deque[tuple[int, Any]] = collections.deque()
        self._udp = bus.__class__.__name__ == "UdpMulticastBus" and socket_of(bus) is not None
        if echoes is None:
            echoes = self._udp or bool(getattr(bus, "receive_own_messages", False))
        self.echoes = echoes
        self.method = "none"
        if self._udp:
            self._install_udp()
            self.method = "datagram"
        elif self.accept is not None and bus.__class__.__name__ == "SocketcanBus":
            bus.set_filters(can_filters(self.accept))
            self.method = "kernel"

    # ------------------------------------------------------------------ sending
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send, remembering what was sent where the bus will loop it back."""
        if self._udp:
            from can.interfaces.udp_multicast.utils import pack_message

            bus = self.bus
            if msg.is_fd and not bus.protocol == can.CanProtocol.CAN_FD:
                raise can.CanOperationError("cannot send FD message over bus with CAN FD disabled")
            data = pack_message(msg)
            bus._multicast.send(data, timeout)
            self._expect(data)
            return
        self.bus.send(msg, timeout=timeout)
        if self.echoes:
            self._expect((msg.arbitration_id, msg.is_extended_id, bytes(msg.data)))

    def _expect(self, key: Any) -> None:
        now = time.monotonic_ns()
        order, pending = self._order, self._pending
        while order and (order[0][0] < now or len(order) > ECHO_MAX_PENDING):
            _, old = order.popleft()
            n = pending.get(old, 0)
            if n > 1:
                pending[old] = n - 1
            elif n:
                del pending[old]
        pending[key] = pending.get(key, 0) + 1
        order.append((now + ECHO_WINDOW_NS, key))

    def _take(self, key: Any) -> bool:
        n = self._pending.get(key)
        if not n:
            return False
        if n > 1:
            self._pending[key] = n - 1
        else:
            del self._pending[key]
        self.own_echo += 1
        return True  # its entry in _order expires harmlessly (the count is already taken)

    def is_echo(self, msg: can.Message) -> bool:
        """A received frame that is one of our own sends looped back (not for udp: dropped already)."""
        if not self.echoes or self._udp or not self._pending:
            return False
        return self._take((msg.arbitration_id, msg.is_extended_id, bytes(msg.data)))

    def drops(self) -> int | None:
        return socket_drops(self.bus)

    # ------------------------------------------------------------------ udp_multicast receive
    def _install_udp(self) -> None:
        from can.interfaces.udp_multicast.utils import unpack_message

        bus = self.bus
        mc = bus._multicast
        sock: socket.socket = mc._socket
        accept = self.accept
        fd = bus.protocol == can.CanProtocol.CAN_FD
        ts_ns = bool(getattr(mc, "timestamp_nanosecond", False))
        anc_size = getattr(mc, "received_ancillary_buffer_size", 0) if ts_ns else 0
        ts_fmt = getattr(mc, "received_timestamp_struct", "@ll")
        max_buffer = mc.max_buffer
        pending = self._pending
        dontwait = socket.MSG_DONTWAIT

        def _recv_internal(timeout: float | None) -> tuple[can.Message | None, bool]:
            end = None if timeout is None else time.monotonic() + timeout
            if sock.gettimeout() is not None:  # python-can's send sets one; MSG_DONTWAIT must not wait
                sock.settimeout(None)
            while True:
                try:
                    data, anc, _, _ = sock.recvmsg(max_buffer, anc_size, dontwait)
                except BlockingIOError:
                    left = None if end is None else end - time.monotonic()
                    if left is not None and left <= 0:
                        return None, True
                    try:
                        select.select([sock], [], [], left)
                    except (OSError, ValueError) as exc:
                        raise can.CanOperationError(f"Failed to wait for IP/UDP socket: {exc}") from exc
                    continue
                except OSError as exc:
                    raise can.CanOperationError(f"failed to receive via socket: {exc}") from exc
                if pending and data in pending and self._take(data):
                    continue
                if accept is not None:
                    peek = peek_udp_id(data)
                    if peek is not None and (peek[1] or peek[0] not in accept):
                        self.discarded += 1
                        continue
                ts = time.time()
                if anc:
                    try:
                        sec, ns = struct.unpack(ts_fmt, anc[0][2])
                        ts = sec + ns * 1e-9
                    except (struct.error, IndexError):
                        pass
                try:
                    msg = unpack_message(data, replace={"timestamp": ts}, check=True)
                except Exception as exc:
                    raise can.CanOperationError("could not unpack received message") from exc
                if msg.is_fd and not fd:
                    continue
                if accept is not None and (msg.is_extended_id or msg.arbitration_id not in accept):
                    self.discarded += 1  # a layout the peek could not read
                    continue
                return msg, True

        bus._recv_internal = _recv_internal  # instance attribute: python-can's recv() calls it
