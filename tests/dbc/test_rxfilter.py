"""dbc.rxfilter on real udp_multicast sockets (interface-local groups of our own) and python-can's virtual."""

from __future__ import annotations

import os
import random
import socket
import time

import can
import pytest
from can.interfaces.udp_multicast.utils import pack_message
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.ids import device_rx_ids, device_tx_ids
from dbc.rxfilter import RxPath, peek_udp_id, socket_drops


def _udp():
    group = f"ff01::1e4a:11:{os.getpid() & 0xFFFF:x}:{random.randrange(1, 0xFFFF):x}"
    return group, random.randrange(40000, 60000)


def _bus(group, port):
    return can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)


def _drain(bus, wait=0.2):
    out = []
    end = time.monotonic() + wait
    while time.monotonic() < end:
        m = bus.recv(0.02)
        if m is not None:
            out.append(m)
    return out


@pytest.mark.parametrize("aid,ext", [(0, False), (0x7F, False), (0x80, False), (0xFF, False), (0x181, False),
                                     (0x7FF, False), (0x1FFFFFFF, True), (0x12345, True)])  # fmt: skip
def test_peek_reads_the_id_python_can_packed(aid, ext):
    data = pack_message(can.Message(arbitration_id=aid, is_extended_id=ext, data=b"\x01\x02", timestamp=12.5))
    assert peek_udp_id(data) == (aid, ext)


@pytest.mark.parametrize("data", [b"", b"\x8b", b"garbage" * 10, pack_message(can.Message())[:30]])
def test_peek_gives_up_on_other_layouts(data):
    assert peek_udp_id(data) is None


def test_udp_filter_drops_foreign_and_own_echo_before_decoding_keeps_spoof():
    group, port = _udp()
    me, other = _bus(group, port), _bus(group, port)
    try:
        rxp = RxPath(me, device_rx_ids([1]) | device_tx_ids([1]))
        assert rxp.method == "datagram" and rxp.echoes
        for i in range(50):
            other.send(can.Message(arbitration_id=0x300 + i, data=b"x", is_extended_id=False))
        other.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False))
        other.send(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=True))  # extended: foreign
        fb = can.Message(arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False)
        for _ in range(3):
            rxp.send(fb)  # ours: looped back by the kernel, recognised by its bytes
        other.send(can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False))  # a spoofer
        got = _drain(me)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x201, bytes(8)), (0x181, bytes(8))]
        assert rxp.discarded == 51 and rxp.own_echo == 3
        assert rxp.drops() == 0
        assert got[0].timestamp > 1e9  # the kernel's receive time, as python-can gives it
    finally:
        me.shutdown()
        other.shutdown()


def test_udp_garbage_is_still_a_receive_error():
    group, port = _udp()
    me = _bus(group, port)
    raw = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    try:
        RxPath(me, {0x201})
        raw.sendto(b"not msgpack at all", (group, port))
        with pytest.raises(can.CanOperationError):
            for _ in range(20):
                me.recv(0.05)
    finally:
        me.shutdown()
        raw.close()


def test_socket_drops_counts_what_the_kernel_dropped():
    group, port = _udp()
    me, other = _bus(group, port), _bus(group, port)
    try:
        sock = me._multicast._socket
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a few datagrams
        assert socket_drops(me) == 0
        msg = can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False)
        for _ in range(500):
            other.send(msg)
        time.sleep(0.1)
        n = len(_drain(me, 0.3))
        drops = socket_drops(me)
        assert drops is not None and drops > 0 and n + drops == 500
    finally:
        me.shutdown()
        other.shutdown()


def test_virtual_echo_only_with_receive_own_messages():
    ch = f"rxf-{random.randrange(1 << 30)}"
    a = can.Bus(interface="virtual", channel=ch, receive_own_messages=True)
    try:
        rxp = RxPath(a, {0x201})
        assert rxp.echoes and rxp.method == "none"
        m = can.Message(arbitration_id=0x181, data=b"\x01", is_extended_id=False)
        rxp.send(m)
        got = a.recv(1.0)
        assert got is not None and rxp.is_echo(got) and rxp.own_echo == 1
        assert not rxp.is_echo(got)  # one echo per send
    finally:
        a.shutdown()


@settings(max_examples=400, deadline=None)
@given(
    aid=st.integers(0, 0x1FFFFFFF),
    data=st.binary(max_size=8),
    cut=st.integers(0, 120),
    flip=st.integers(0, 119),
    xor=st.integers(0, 255),
)
def test_peek_never_raises_and_agrees_with_msgpack(aid, data, cut, flip, xor):
    """Any datagram (a valid one cut short or with a byte changed): the peek gives up or reads what msgpack
    reads, never something else, and never raises."""
    import msgpack

    raw = bytearray(pack_message(can.Message(arbitration_id=aid, is_extended_id=aid > 0x7FF, data=data)))
    if flip < len(raw):
        raw[flip] ^= xor
    raw = bytes(raw[: max(cut, 0)] if cut < len(raw) else raw)
    got = peek_udp_id(raw)
    if got is None:
        return
    try:
        d = msgpack.unpackb(raw, raw=False)
    except Exception:
        return  # the full decode rejects it; the peek's ID only decides whether to decode at all
    if isinstance(d, dict) and "arbitration_id" in d and "is_extended_id" in d:
        assert got == (d["arbitration_id"], d["is_extended_id"])
