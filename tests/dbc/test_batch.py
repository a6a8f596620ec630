"""dbc.batch gives exactly the per-frame routes' verdicts and bytes (the Engine's ordinary path relies on it),
and its E2E state is the per-frame path's: frames may go either way in any mix."""

from __future__ import annotations

import math

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.batch import BatchSender, CommandBatch, FrameBatch, message_factory, messages_factory
from dbc.codec import Codec, E2EReceiver, E2ESender, EncodeError
from dbc.routes import rx_route, tx_route

REASONS = ("crc", "counter", "wrong_dlc", "out_of_range", "nan", "malformed")  # the firmware's order
NODES = [1, 2, 5]
TARGETS = ("Mode", "FaultReset", "SpoolPositionSetpoint", "CoilCurrentSetpoint")
CODECS = {fd: Codec(fd=fd) for fd in (False, True)}
SLOW = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


class Rx:
    """A CommandBatch over fresh arrays, as the Engine sets it up over the device's."""

    def __init__(self, codec: Codec, max_delta: list[int]) -> None:
        n = len(NODES)
        self.values = {name: np.zeros(n) for name in TARGETS}
        self.present = {name: np.zeros(n, dtype=np.int8) for name in TARGETS}
        self.cmd = np.zeros(n, dtype=np.int8)
        self.rej = np.zeros((n, len(REASONS)), dtype=np.int64)
        targets = {k: (self.values[k], self.present[k]) for k in TARGETS}
        self.batch = CommandBatch(codec, "Command", NODES, targets, self.cmd, self.rej, REASONS, max_delta)


# a frame: (node, payload, how): a valid Command with drawn values, then tampered with or not
values = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e-3, 1e-3), st.floats(-12, 12))
frame = st.tuples(
    st.sampled_from(NODES),
    st.sampled_from(["ok", "ok", "ok", "random", "flip", "mode", "skip", "repeat", "short", "remote",
                     "list"]),
    st.integers(0, 2), st.integers(0, 1), values, values,
    st.binary(min_size=8, max_size=8), st.integers(0, 63),
)  # fmt: skip


def _build(codec: Codec, tx: E2ESender, spec: tuple) -> can.Message:
    node, how, mode, reset, sp, cur, raw, bit = spec
    sig = {"Mode": mode, "FaultReset": reset, "SpoolPositionSetpoint": sp, "CoilCurrentSetpoint": cur}
    sig = {k: (0.0 if isinstance(v, float) and math.isnan(v) else v) for k, v in sig.items()}
    if how == "skip":
        tx.next_counter("Command", node)  # a counter jump
    m = codec.encode_si("Command", node, sig, tx, saturate=True)
    data = bytearray(m.data)
    if how == "random":
        data = bytearray(raw)
    elif how == "flip":
        data[bit // 8] ^= 1 << (bit % 8)
    elif how == "mode":  # any Mode raw value with a valid CRC and counter (out_of_range / malformed checks)
        data[1] = (data[1] & 0x0F) | (raw[0] & 0xF0)
        data[0] = codec.crc.frame_crc(m.arbitration_id, bytes(data))
    elif how == "repeat":  # the same counter again (E2ESender has no rewind: its state is set back)
        tx._counters[("Command", node)] = (tx.peek("Command", node) - 1) % 16
        data = bytearray(codec.encode_si("Command", node, sig, tx, saturate=True).data)
    m.data = data
    if how == "short":
        m.data = data[: bit % 8]
        m.dlc = len(m.data)
    elif how == "remote":
        m.is_remote_frame = True
    elif how == "list":
        m.data = list(data)
    return m


def _latched(rx: Rx, col: int) -> dict:
    return {k: rx.values[k][col] for k in TARGETS if rx.present[k][col]}


@SLOW
@given(st.lists(frame, max_size=40), st.lists(st.integers(1, 15), min_size=3, max_size=3), st.booleans(),
       st.lists(st.booleans(), min_size=40, max_size=40))  # fmt: skip
def test_decode_verdicts_and_values_are_the_routes(specs, max_delta, fd, per_frame):
    """Frame by frame (each flushed alone, or through the per-frame route with the batch's receivers, in a
    drawn mix), the batch latches exactly what the per-frame route with its own receiver accepts, with the
    same values, and counts its rejection reason otherwise; the E2E state stays equal."""
    codec = CODECS[fd]
    rx = Rx(codec, max_delta)
    ref_rx = {n: E2EReceiver(d) for n, d in zip(NODES, max_delta, strict=True)}
    ref = {n: rx_route(codec, "Command", n, ref_rx[n]) for n in NODES}
    mine = {n: rx_route(codec, "Command", n, rx.batch.receivers[n]) for n in NODES}
    tx = E2ESender()
    for j, spec in enumerate(specs):
        m = _build(codec, tx, spec)
        node = spec[0]
        col = NODES.index(node)
        want = ref[node](m)
        rx.cmd[:] = 0
        rx.rej[:] = 0
        try:
            data = rx.batch.take(m)
        except Exception:
            data = None
        if data is not None and not per_frame[j]:
            rx.batch.add(col, data)
            rx.batch.flush()
            totals, valid, _ = rx.batch.take_totals()
            assert valid == (1 if isinstance(want, dict) else 0)
            assert totals == ({} if isinstance(want, dict) else {want: 1})
        else:
            got = mine[node](m)
            assert got == want
            if isinstance(got, dict):
                rx.batch.accept(col, got)
            else:
                rx.batch.reject(col, got)
        if isinstance(want, dict):
            assert rx.cmd.tolist() == [int(c == col) for c in range(3)]
            assert not rx.rej.any()
            assert _latched(rx, col) == {k: v for k, v in want.items() if k in TARGETS}
        else:
            assert not rx.cmd.any()
            assert rx.rej[col].tolist() == [int(r == want) for r in REASONS]
        for n in NODES:
            assert rx.batch.receivers[n].last("Command", n) == ref_rx[n].last("Command", n)


@SLOW
@given(st.lists(frame, max_size=40))
def test_a_tick_queued_at_once_latches_the_last_valid_frame(specs):
    """All of a tick's frames queued and decoded in one call: per node the last valid frame's values, every
    rejection counted, superseded frames counted, exactly as frame-by-frame per-frame decoding gives."""
    codec = CODECS[False]
    rx = Rx(codec, [1, 3, 15])
    ref_rx = {n: E2EReceiver(d) for n, d in zip(NODES, [1, 3, 15], strict=True)}
    tx = E2ESender()
    want_cmd: dict[int, dict] = {}
    want_rej = np.zeros((3, len(REASONS)), dtype=np.int64)
    superseded = 0
    for spec in specs:
        m = _build(codec, tx, spec)
        col = NODES.index(spec[0])
        res = rx_route(codec, "Command", spec[0], ref_rx[spec[0]])(m)
        if isinstance(res, dict):
            superseded += col in want_cmd
            want_cmd[col] = res
        else:
            want_rej[col, REASONS.index(res)] += 1
        data = rx.batch.take(m) if not isinstance(m.data, list) and not m.is_remote_frame else None
        if data is None:  # as the Engine: the queue first, then the per-frame route
            rx.batch.flush()
            got = rx_route(codec, "Command", spec[0], rx.batch.receivers[spec[0]])(m)
            if isinstance(got, dict):
                superseded -= rx.batch.accept(col, got)  # counted by the caller, not in totals
            else:
                rx.batch.reject(col, got)
        else:
            rx.batch.add(col, data)
    rx.batch.flush()
    _, _, sup = rx.batch.take_totals()
    assert sup == superseded
    assert rx.rej.tolist() == want_rej.tolist()
    assert rx.cmd.tolist() == [int(c in want_cmd) for c in range(3)]
    for col, sig in want_cmd.items():
        assert _latched(rx, col) == {k: v for k, v in sig.items() if k in TARGETS}


# transmitted frames: every signal drawn from SI values incl. NaN, ±inf and far outside the range
wild = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.floats(-1e3, 1e3), st.floats(-2.0, 2.0),
                 st.floats(-1e6, 1e7), st.integers(-10, 2**33).map(float))  # fmt: skip
KINDS = [(False, "Feedback"), (False, "Diagnostics"), (False, "Heartbeat"), (True, "Feedback"),
         (True, "Heartbeat")]  # fmt: skip


def _sources(codec: Codec, function: str) -> dict[str, int]:
    names = [s for s in codec.message(function, 1).signals if s not in ("CRC", "Counter")]
    return {s: i for i, s in enumerate(names)}


@pytest.mark.parametrize("fd,function", KINDS, ids=[f"{'fd' if fd else 'classic'}-{f}" for fd, f in KINDS])
@SLOW
@given(data=st.data())
def test_encoded_bytes_and_errors_are_the_routes(fd, function, data):
    """Payloads byte for byte, encode errors with the codec's message, and the E2E counters in step with a
    per-frame sender, with per-frame encodes through the same BatchSender mixed in; saturating or not."""
    codec = CODECS[fd]
    src = _sources(codec, function)
    saturate = data.draw(st.booleans())
    e2e = codec.message(function, 1).e2e
    sender = BatchSender(function, NODES) if e2e else None
    batch = FrameBatch(codec, function, NODES, src, sender, saturate=saturate)
    ref_tx = E2ESender()
    routes = {n: tx_route(codec, function, n, sender, saturate=saturate) for n in NODES}
    period = np.array(data.draw(st.lists(st.integers(0, 3), min_size=3, max_size=3)), dtype=np.int64)
    phase = np.array(NODES, dtype=np.int64)
    for k in range(data.draw(st.integers(1, 6))):
        vals = np.array([data.draw(st.lists(wild, min_size=3, max_size=3)) for _ in src])
        if data.draw(st.booleans()):  # a per-frame encode of one node through the shared sender
            n = data.draw(st.sampled_from(NODES))
            sig = {s: float(vals[r, 0]) for s, r in src.items()}  # Python floats, as the old Engine had
            try:
                got: object = routes[n].encode(sig)
            except (EncodeError, OverflowError, ValueError) as e:
                got = str(e)
            try:
                want: object = codec.encode_data(function, n, sig, ref_tx if e2e else None, saturate=saturate,
                                                 si=True)[1]  # fmt: skip
            except (EncodeError, OverflowError, ValueError) as e:
                want = str(e)
            assert got == want
        payloads = batch.encode(vals, k, period, phase)
        for col, n in enumerate(NODES):
            due = period[col] > 0 and (k + n) % period[col] == 0
            got = payloads[col] if payloads else None
            if not due:
                assert got is None and batch.error(col, vals) is None
                continue
            sig = {s: float(vals[r, col]) for s, r in src.items()}
            try:
                want = codec.encode_data(function, n, sig, ref_tx if e2e else None, saturate=saturate,
                                         si=True)[1]  # fmt: skip
            except EncodeError as e:
                assert got is None
                assert str(batch.error(col, vals)) == str(e)
                assert batch.error(col, vals).reason == e.reason
                continue
            assert got == want
        if e2e:
            for n in NODES:
                assert sender.peek(function, n) == ref_tx.peek(function, n)


@pytest.mark.parametrize("fd", [False, True])
def test_messages_have_exactly_the_constructors_fields(fd):
    info = CODECS[fd].message("Feedback", 3)
    make = message_factory(info.is_fd, info.brs and info.is_fd)
    data = bytes(range(info.length))
    a = make(info.frame_id, data)
    b = can.Message(arbitration_id=info.frame_id, data=data, is_extended_id=False, is_fd=info.is_fd,
                    bitrate_switch=info.brs and info.is_fd)  # fmt: skip
    for name in can.Message.__slots__:
        if name != "__weakref__":
            assert getattr(a, name) == getattr(b, name), name
            assert type(getattr(a, name)) is type(getattr(b, name)), name
    assert a.data is not data


@pytest.mark.parametrize("fd", [False, True])
def test_messages_of_a_blob_are_the_factorys_one_by_one(fd):
    info = CODECS[fd].message("Feedback", 3)
    is_fd, brs = info.is_fd, info.brs and info.is_fd
    make, many = message_factory(is_fd, brs), messages_factory(is_fd, brs)
    blob = bytearray(range(3 * info.length))
    ids = [0x181, 0x183, 0x190]
    got = many(ids, blob, info.length)
    for i, (a, fid) in enumerate(zip(got, ids, strict=True)):
        b = make(fid, bytes(blob[i * info.length : (i + 1) * info.length]))
        for name in can.Message.__slots__:
            if name != "__weakref__":
                assert getattr(a, name) == getattr(b, name), name
                assert type(getattr(a, name)) is type(getattr(b, name)), name
    got[0].data[0] ^= 0xFF  # each frame owns its bytes
    assert blob[0] == 0 and got[1].data[0] == info.length


@pytest.mark.parametrize("fd,function", KINDS, ids=[f"{'fd' if fd else 'classic'}-{f}" for fd, f in KINDS])
@SLOW
@given(data=st.data())
def test_encode_some_is_encode_of_the_due_columns(fd, function, data):
    """``encode_some`` with the due columns of a fixed period gives encode's payloads (and E2E counters)
    for those columns, None where encode has None, and the same errors."""
    codec = CODECS[fd]
    src = _sources(codec, function)
    e2e = codec.message(function, 1).e2e
    senders = [BatchSender(function, NODES) if e2e else None for _ in range(2)]
    a, b = (FrameBatch(codec, function, NODES, src, s) for s in senders)
    every = data.draw(st.integers(1, 4))
    period = np.full(len(NODES), every, dtype=np.int64)
    phase = np.array(NODES, dtype=np.int64)
    for k in range(data.draw(st.integers(1, 8))):
        vals = np.array([data.draw(st.lists(wild, min_size=3, max_size=3)) for _ in src])
        cols = [i for i, n in enumerate(NODES) if (k + n) % every == 0]
        full = a.encode(vals, k, period, phase)
        some = b.encode_some(vals, k, period, phase, cols)
        assert [c for c, _ in some] == cols
        assert all(d == full[c] for c, d in some)
        assert b.failed() == a.failed() and b.any_failed == a.any_failed
        assert [str(b.error(c, vals)) for c in cols] == [str(a.error(c, vals)) for c in cols]
        if e2e:
            assert senders[0].counters.tolist() == senders[1].counters.tolist()


def test_receiver_arrays_are_the_batchs_and_other_keys_are_kept_apart():
    rx = Rx(CODECS[False], [2, 2, 2])
    r = rx.batch.receivers[2]
    assert r.check("Command", 2, 7) is None and rx.batch.last.tolist() == [-1, 7, -1]
    r.max_delta = 5
    assert rx.batch.max_delta.tolist() == [2, 5, 2]
    assert r.check("Command", 2, 12) is None
    assert r.check("Command", 2, 12) == "counter 12 repeated"
    assert r.check("Sync", 0, 3) is None and r.last("Sync", 0) == 3 and rx.batch.last.tolist() == [-1, 12, -1]
    r.reset()
    assert r.last("Command", 2) is None and r.last("Sync", 0) is None
    with pytest.raises(NotImplementedError):
        CommandBatch(CODECS[False], "Sync", [0], {}, rx.cmd, rx.rej, REASONS, [1])
