from __future__ import annotations

import threading
import time

import can
import numpy as np
import pytest

from dbc.codec import Codec, Decoded, E2EReceiver, E2ESender
from host_tools import record, replay, traces


def test_parse_filter():
    assert replay.parse_filter("0x181,0x200-0x202") == {0x181, 0x200, 0x201, 0x202}
    assert replay.parse_filter("SYNC,Feedback_N03") == {0x080, 0x183}
    assert replay.parse_filter("Command") == set(range(0x201, 0x211))
    for bad in ("0x300-0x200", "Bogus", ","):
        with pytest.raises(replay.FilterError):
            replay.parse_filter(bad)


def _msg(fid, t, data=b"\x00" * 8):
    return can.Message(arbitration_id=fid, data=data, timestamp=t, is_extended_id=False)


def test_select_only_commands():
    frames = [_msg(0x080, 0), _msg(0x201, 0), _msg(0x181, 0), _msg(0x601, 0), _msg(0x701, 0), _msg(0x123, 0)]
    assert [m.arbitration_id for m in replay.select(frames, only_commands=True)] == [0x080, 0x201, 0x601]
    assert [m.arbitration_id for m in replay.select(frames, {0x181, 0x123})] == [0x181, 0x123]


def test_schedule_is_absolute_with_speed_and_loops():
    frames = [_msg(0x181, 5.0 + i * 0.01) for i in range(5)]
    due = replay.schedule(frames, speed=2.0, loops=2)
    assert due[:5] == pytest.approx(np.arange(5) * 0.005)
    assert due[5:] == pytest.approx(0.025 + np.arange(5) * 0.005)  # next pass one period after the last frame
    with pytest.raises(ValueError):
        replay.schedule(frames, speed=0)


def test_replay_sends_every_frame_in_order_on_time(vchannel):
    rx = can.Bus(interface="virtual", channel=vchannel)
    tx = can.Bus(interface="virtual", channel=vchannel)
    frames = [_msg(0x100 + i % 7, 100.0 + i * 2e-3, bytes([i % 256])) for i in range(200)]
    try:
        r = replay.replay(tx, frames, loops=2)
        got = []
        while (m := rx.recv(0.2)) is not None:
            got.append(m)
    finally:
        rx.shutdown()
        tx.shutdown()
    assert r["frames_sent"] == 400 and r["send_errors"] == 0
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in frames
    ] * 2
    # the schedule spans 2 × 200 × 2 ms; the wall time cannot be shorter than that
    assert r["wall_s"] >= r["scheduled_s"]
    e = r["timing_error_s"]
    assert e["count"] == 400 and 0 <= e["p50"] <= e["p99"] <= e["max"]


def test_refresh_e2e_keeps_a_looped_trace_acceptable():
    codec = Codec()
    tx = E2ESender()
    frames = [
        codec.encode_si("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-5}, tx)
        for _ in range(5)
    ]  # counters 0..4: a loop jumps 4 -> 0
    looped = frames + frames

    def rejections(msgs):
        rx = E2EReceiver(max_delta=1)
        return sum(not isinstance(codec.decode(m, rx), Decoded) for m in msgs)

    assert rejections(looped) == 1
    ref = replay.E2ERefresher(fd=False)
    assert rejections([ref(m) for m in looped]) == 0


def test_record_captures_a_burst_and_closes_the_file(record_burst, tmp_path):
    record_burst(tmp_path / "rec.blf", 20000, duration=30)  # asserts every frame arrived, in order


def test_record_stops_on_event_and_idle(vchannel, tmp_path):
    bus = can.Bus(interface="virtual", channel=vchannel)
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    t0 = time.monotonic()
    try:
        r = record.record(bus, tmp_path / "e.asc", traces.TraceHeader.new(bus={}), stop=stop)
        assert time.monotonic() - t0 < 2.0 and r["frames"] == 0
        r = record.record(bus, tmp_path / "i.asc", traces.TraceHeader.new(bus={}), idle_timeout=0.1)
        assert r["frames"] == 0
    finally:
        bus.shutdown()
    header = traces.read_header(tmp_path / "e.asc")
    assert header.complete and header.frames == 0
