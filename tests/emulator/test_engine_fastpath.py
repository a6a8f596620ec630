"""The Engine's precomputed hot path says and sends exactly what the codec would, and the fast-mode
virtual-bus I/O delivers exactly what python-can's VirtualBus delivers."""

from __future__ import annotations

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.codec import Codec, Decoded, E2EReceiver, E2ESender
from emulator.engine import Engine
from emulator.runner import virtual_send

FUNCS = {
    0x080: "Emergency",
    0x180: "Feedback",
    0x280: "Diagnostics",
    0x580: "ParamResponse",
    0x700: "Heartbeat",
}


def _fields(m: can.Message) -> tuple:
    return (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.is_error_frame, m.dlc, bytes(m.data),
            type(m.data), m.is_fd, m.bitrate_switch, m.error_state_indicator, m.channel, m.is_rx)  # fmt: skip


@pytest.mark.parametrize("fd", [False, True])
def test_frames_sent_are_the_codecs_bytes(fd):
    codec = Codec(fd=fd)
    eng = Engine([1, 3], fd=fd)
    shadow = E2ESender()  # counts the Feedback frames as the Engine's sender does
    seen = set()
    for _ in range(120):  # Diagnostics every 10, Heartbeat every 100 ticks, an Emergency at boot end
        for m in eng.tick([]):
            base = m.arbitration_id & ~0x7F if m.arbitration_id >= 0x100 else 0x080
            function, node = FUNCS[base], m.arbitration_id - base
            out = eng.outputs[node]
            if function == "Emergency":
                continue  # event frames: checked through the codec path below
            signals = {"Feedback": out.feedback, "Diagnostics": out.diagnostics, "Heartbeat": out.heartbeat}[
                function
            ]
            ref = codec.encode_si(function, node, signals, shadow if function == "Feedback" else None,
                                  saturate=True)  # fmt: skip
            assert _fields(m) == _fields(ref), function
            seen.add(function)
    assert seen == ({"Feedback", "Heartbeat"} if fd else {"Feedback", "Diagnostics", "Heartbeat"})


def _command_frames(draw_ops, codec, tx):
    out = []
    for node, op, byte, value in draw_ops:
        m = codec.encode_si("Command", node, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-5}, tx)
        if op == "flip":
            m.data[byte % 8] ^= value or 1
        elif op == "short":
            m.data = m.data[: byte % 8]
            m.dlc = len(m.data)
        elif op == "dlc":
            m.dlc = value % 16
        elif op == "remote":
            m.is_remote_frame = True
        elif op == "bytes":
            m.data = bytes(m.data)
        elif op == "list":
            m.data = list(m.data)
        elif op == "repeat" and out:
            m = can.Message(
                arbitration_id=out[-1].arbitration_id, data=bytes(out[-1].data), is_extended_id=False
            )
        out.append(m)
    return out


ops = st.lists(
    st.tuples(
        st.sampled_from([1, 2]),
        st.sampled_from(["ok", "ok", "flip", "short", "dlc", "remote", "bytes", "list", "repeat"]),
        st.integers(0, 7),
        st.integers(0, 255),
    ),
    max_size=25,
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops)
def test_receive_verdicts_are_the_codecs(draw_ops):
    """Frame by frame, the Engine latches a command exactly when ``codec.decode_si`` with a receiver in the
    same state accepts it, and counts the codec's rejection reason otherwise."""
    codec = Codec()
    eng = Engine([1, 2])
    ref_rx = {n: E2EReceiver(eng.receivers[n].max_delta) for n in (1, 2)}
    for m in _command_frames(draw_ops, codec, E2ESender()):
        node = m.arbitration_id - 0x200
        ref = codec.decode_si(m, ref_rx[node])
        before = dict(eng.counters)
        eng.tick([m])
        diff = {k: v - before.get(k, 0) for k, v in eng.counters.items() if v != before.get(k, 0)}
        diff.pop("tx.frames", None)
        for k in [k for k in diff if k.startswith("tx.")]:
            diff.pop(k)
        if isinstance(ref, Decoded):
            assert diff == {"rx.frames": 1, "rx.command": 1}
        else:
            assert diff == {"rx.frames": 1, f"rx.rejected.{ref.reason}": 1, f"e2e.Command.{ref.reason}": 1}


def test_last_valid_command_of_a_tick_is_latched_with_its_values():
    codec, tx = Codec(), E2ESender()
    eng = Engine([1])
    zero = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 0.0}
    for _ in range(60):
        eng.tick([codec.encode_si("Command", 1, zero, tx)])
    frames = [codec.encode_si("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": sp}, tx)
              for sp in (1e-5, 2e-5)]  # fmt: skip
    eng.tick(frames)
    assert eng.state(1)["drive_setpoint"] == pytest.approx(2e-5, abs=1e-9)
    assert eng.counters["rx.command_superseded"] == 1


@pytest.mark.parametrize("preserve", [False, True])
def test_virtual_send_delivers_what_virtualbus_send_delivers(preserve):
    ch = f"fastpath-{preserve}"
    kw = {"interface": "virtual", "channel": ch, "preserve_timestamps": preserve}
    sender = can.Bus(receive_own_messages=True, **kw)
    a, b = can.Bus(**kw), can.Bus(**kw)
    try:
        msg = can.Message(timestamp=12.5, arbitration_id=0x181, data=bytes(range(8)), is_extended_id=False,
                          is_fd=False, channel="x")  # fmt: skip
        sender.send(msg)
        ref = [bus.recv(0) for bus in (sender, a, b)]
        virtual_send(sender, msg, 0.005)
        got = [bus.recv(0) for bus in (sender, a, b)]
        for r, g in zip(ref, got, strict=True):
            assert _fields(r) == _fields(g)
            assert g.data is not msg.data and g is not msg  # a copy, as python-can's deepcopy makes
            assert (g.timestamp == 12.5) if preserve else (g.timestamp == pytest.approx(r.timestamp, abs=5.0))
        assert [m.is_rx for m in got] == [False, True, True]
        assert all(bus.recv(0) is None for bus in (sender, a, b))
    finally:
        for bus in (a, b):
            bus.shutdown()
    sender.shutdown()
    with pytest.raises(can.CanOperationError):
        virtual_send(sender, msg, 0.005)


def test_fast_mode_drains_the_virtual_bus_in_arrival_order():
    from emulator.api import Emulator

    codec, tx = Codec(), E2ESender()
    with Emulator(interface="virtual", channel="fastpath-drain", mode="fast", nodes=[1, 2]) as emu:
        ctl = can.Bus(interface="virtual", channel="fastpath-drain")
        try:
            for k in range(80):
                for node in (1, 2):
                    sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-5 * node}
                    ctl.send(codec.encode_si("Command", node, sig, tx))
                ctl.send(codec.encode("Sync", 0, {"SyncCounter": k}))
                emu.step(1)
            fb = list(iter(lambda: ctl.recv(0), None))
        finally:
            ctl.shutdown()
        c = emu.counters
        assert c["rx.command"] == 160 and c["rx.sync"] == 80 and c.get("sync.gaps", 0) == 0
        assert emu.state(2)["drive_setpoint"] == pytest.approx(2e-5, abs=1e-9)
    assert [m.arbitration_id for m in fb if m.arbitration_id in (0x181, 0x182)] == [0x181, 0x182] * 80


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(ops, st.lists(st.integers(1, 6), min_size=25, max_size=25))
def test_a_ticks_mixed_frames_get_the_codecs_verdicts_in_arrival_order(draw_ops, sizes):
    """Several Commands per tick, some the batch takes and some only the per-frame route does (lists,
    remote frames, odd lengths): the counts per reason, the accepted and superseded ones and the E2E state
    are those of ``codec.decode_si`` frame by frame with one receiver per node."""
    codec = Codec()
    eng = Engine([1, 2])
    ref_rx = {n: E2EReceiver(eng.receivers[n].max_delta) for n in (1, 2)}
    frames = _command_frames(draw_ops, codec, E2ESender())
    want: dict[str, int] = {}
    start = 0
    for size in sizes:
        tick, start = frames[start : start + size], start + size
        if not tick:
            break
        latched: set[int] = set()
        for m in tick:
            node = m.arbitration_id - 0x200
            ref = codec.decode_si(m, ref_rx[node])
            if isinstance(ref, Decoded):
                key = "rx.command_superseded" if node in latched else None
                if key:
                    want[key] = want.get(key, 0) + 1
                latched.add(node)
                want["rx.command"] = want.get("rx.command", 0) + 1
            else:
                for key in (f"rx.rejected.{ref.reason}", f"e2e.Command.{ref.reason}"):
                    want[key] = want.get(key, 0) + 1
        eng.tick(tick)
        got = {k: v for k, v in eng.counters.items() if k.startswith(("rx.command", "rx.rejected", "e2e."))}
        assert got == want
        for n in (1, 2):
            assert eng.receivers[n].last("Command", n) == ref_rx[n].last("Command", n)


def test_outputs_are_built_from_the_device_arrays():
    eng = Engine([2, 4])
    assert eng.outputs == {}
    for _ in range(3):
        frames = eng.tick([])
    out = eng.outputs
    assert set(out) == {2, 4} and out[2].tick == eng.io.tick
    fb = next(m for m in frames if m.arbitration_id == 0x182)
    ref = Codec().encode_si("Feedback", 2, out[2].feedback, E2ESender(start=2), saturate=True)  # 3rd frame
    assert bytes(ref.data) == bytes(fb.data)
    assert out[4].heartbeat["State"] == int(out[4].state)
