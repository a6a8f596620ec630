"""Every received frame accounted for: own echoes by what was sent, foreign frames on a hosted node's own
transmit IDs (a duplicate node or a spoofer), the acceptance filter, and the kernel's drop counter."""

from __future__ import annotations

import uuid

import can

from emulator.api import Emulator
from emulator.run import Run

from .conftest import unique_udp
from .helpers import PositionLaw


def _spoof(node: int = 1) -> can.Message:
    return can.Message(arbitration_id=0x180 + node, data=bytes(8), is_extended_id=False)


def test_virtual_bus_has_no_echo_a_frame_on_our_id_is_foreign():
    ch = f"acc-{uuid.uuid4().hex}"
    with Emulator(interface="virtual", channel=ch, nodes=[1, 2], mode="fast") as emu:
        ctl = can.Bus(interface="virtual", channel=ch)
        try:
            emu.step(20)
            for _ in range(3):
                ctl.send(_spoof(2))
            emu.step(5)
        finally:
            ctl.shutdown()
        s = emu.metrics()
    b = s["buses"][0]
    assert b["foreign_on_own_id"] == {2: 3}
    assert b["rx"]["foreign_on_own_id"] == 3 and b["rx"]["own_echo"] == 0
    lines = "\n".join(Run.summary_lines(s))
    assert "node 2 (3)" in lines and "same node ID, or a spoofer" in lines


def test_two_devices_with_the_same_node_id_see_each_other():
    ch = f"dup-{uuid.uuid4().hex}"
    with (
        Emulator(interface="virtual", channel=ch, nodes=[1], mode="fast") as a,
        Emulator(interface="virtual", channel=ch, nodes=[1, 3], mode="fast", seed=1) as b,
    ):
        for _ in range(30):
            a.step(1)
            b.step(1)
        sa, sb = a.metrics()["buses"][0], b.metrics()["buses"][0]
    assert sa["foreign_on_own_id"].get(1, 0) >= 25  # b's Feedback_N01 (and more)
    assert sb["foreign_on_own_id"].get(1, 0) >= 25 and 3 not in sb["foreign_on_own_id"]


def test_udp_echoes_recognised_by_content_foreign_filtered_spoof_counted():
    group, port = unique_udp()
    ctl = PositionLaw(nodes=(1,))
    with Emulator(
        interface="udp_multicast", channel=group, bus_kwargs={"port": port}, nodes=[1], mode="fast"
    ) as emu:
        bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
        try:
            for k in range(200):
                while (m := bus.recv(0.0)) is not None:
                    ctl.observe(m)
                bus.send(ctl.command(1))
                bus.send(ctl.sync_frame())
                for i in range(5):  # foreign traffic: other nodes and unknown IDs
                    bus.send(can.Message(arbitration_id=0x205 + i if i < 3 else 0x3A0 + k % 16, data=b"\0",
                                         is_extended_id=False))  # fmt: skip
                if k == 150:
                    bus.send(_spoof(1))
                emu.step(1)
            emu.step(3)
        finally:
            bus.shutdown()
        s = emu.metrics()
    b = s["buses"][0]
    rx = b["rx"]
    assert b["rx_filter"] == "datagram"
    assert rx["filtered"] == 200 * 5  # dropped before decoding; the Engine never saw them
    assert rx.get("foreign", 0) == 0 and rx.get("other_node", 0) == 0
    assert rx["foreign_on_own_id"] == 1 and b["foreign_on_own_id"] == {1: 1}
    # every frame we sent came back once (loopback) and was recognised as ours, nothing else
    assert 0 < b["tx"]["frames"] - rx["own_echo"] <= 2  # the last tick's may still be in flight
    assert rx["command"] >= 195 and rx["kernel_dropped"] == 0
    assert b["rcvbuf_bytes"] and b["rcvbuf_bytes"] >= 1 << 20
