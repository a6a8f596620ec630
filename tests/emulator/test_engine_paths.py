"""The Engine's per-frame fast paths (a Command the batch takes; the usual tick's plain message list with
precomputed wire-cache keys; the sparse 10/100 ms frames) change no frame, counter or wire time.

Two checks over a few thousand ticks of a mixed bus (valid, corrupted, short, FD-flagged and superseded
Commands, parameter writes of the Feedback rate, foreign / extended / remote / non-frame objects, faults
of both families, a fault injected mid-run): the Engine against itself with the fast paths switched off
(every frame through the general per-frame route and wire accounting), and a digest of the frames and
the summary against the one the Engine of main at 5a55e90 (before these paths) produced for the same run.
"""

from __future__ import annotations

import hashlib
import json
import math
import random

import can
import pytest

from dbc.codec import Codec, E2ESender
from emulator.engine import Engine
from emulator.faults import make_fault

# sha256 of _digest_input() per case, recorded with the Engine of 5a55e90 (same machine class, same seed)
MAIN_DIGESTS = {
    "classic16_faults": "396a87de94a01835de86c947ea670e415a040da0c8c825a63b7307f738df3a53",
    "classic16": "5ed4f1afe6e8cecd01dfc17d763b54a1ebbe20bab9bfd72e16738249adae43cd",
    "fd4_faults_timing": "6eb2580f0260cc9aa7d508586a2bc9def06e3583e576ebfdf5e9ae7b18848f72",
    "fd16": "f01cc54aab20173ce137593071f2d7f335e0bb8b65c06d5371112b5d8eca79cc",
}
CASES = {
    "classic16_faults": (False, False, tuple(range(1, 17)), True),
    "classic16": (False, False, tuple(range(1, 17)), False),
    "fd4_faults_timing": (True, True, (1, 3, 4, 9), True),
    "fd16": (True, False, tuple(range(1, 17)), False),
}
TICKS = 2500


class _GeneralPaths(Engine):
    """The same Engine with its fast paths off: no Command fast path in receive; the tick's frames as
    (offset, message) pairs, so the wire time is summed with keys taken from each message."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self._cmd_fast = {}

    def _encode(self, k):
        out = super()._encode(k)
        if self._tx_keys is not None:
            self._tx_keys = None
            out = [(0, m) for m in out]
        return out


def _frame(m: can.Message) -> tuple:
    return (m.arbitration_id, bytes(m.data).hex(), m.is_fd, m.bitrate_switch, m.dlc, m.is_extended_id,
            m.is_remote_frame, m.is_error_frame, m.is_rx, m.channel, m.timestamp, m.error_state_indicator,
            type(m).__name__, type(m.data).__name__)  # fmt: skip


def _faults(nodes):
    entries = [
        dict(type="tx_jitter", nodes=[nodes[0]], at_tick=100, duration_ticks=400, high_us=300.0),
        dict(type="drop_feedback", nodes=[nodes[-1]], at_tick=700, duration_ticks=200, probability=0.3),
        dict(type="delay_feedback", at_tick=1200, duration_ticks=100, probability=0.5, delay_ticks=3),
        dict(type="delay_feedback", at_tick=1300, duration_ticks=100, probability=0.5, delay_us=400.0),
        dict(type="duplicate_feedback", nodes=[nodes[1]], at_tick=1500, duration_ticks=100, probability=0.5),
        dict(type="corrupt_crc", at_tick=1700, duration_ticks=50, probability=0.5),
        dict(type="corrupt_counter", at_tick=1750, duration_ticks=50, probability=0.5),
        dict(type="heartbeat_stop", nodes=[nodes[0]], at_tick=1800, duration_ticks=300),
        dict(type="sensor_bias", nodes=[nodes[0]], at_tick=2000, duration_ticks=200, value=0.5),
    ]
    return [make_fault(e) for e in entries]


def _run(cls, fd, bus_timing, nodes, with_faults, seed=7):
    """(per tick [(offset, frame fields)], summary, counters in insertion order) of one mixed run."""
    nodes = list(nodes)
    rnd = random.Random(seed)
    eng = cls(nodes, fd=fd, bus_timing=bus_timing, seed=seed, faults=_faults(nodes) if with_faults else None)
    codec, tx = Codec(fd=fd), E2ESender()
    out = []
    for k in range(TICKS):
        fr: list = []
        for i, n in enumerate(nodes):
            if k > 2200 and n == nodes[-1] and k % 7:  # a node that stops commanding
                continue
            sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-4 * math.sin(k / 40 + i)}
            m = codec.encode_si("Command", n, sig, tx)
            r = rnd.random()
            if r < 0.01:
                m.data[0] ^= 0x5A
            elif r < 0.015:
                m.data = m.data[:-1]
                m.dlc = len(m.data)
            elif r < 0.02:
                m.is_fd = not m.is_fd
            elif r < 0.025:
                m.data = bytes(m.data)
            fr.append(m)
            if r > 0.995:  # superseded in the same tick
                fr.append(codec.encode_si("Command", n, dict(sig, SpoolPositionSetpoint=0.0), tx))
        if k % 97 == 5:  # FeedbackRateDivider writes: Feedback not due for every node on some ticks
            value = rnd.choice([1, 1, 2, 3])
            fr.append(codec.encode("ParamRequest", nodes[k % len(nodes)],
                                   {"ParamIndex": 5, "ParamAccess": 1, "ParamValue": value}))  # fmt: skip
        if k % 131 == 7:
            read = {"ParamIndex": 1, "ParamAccess": 0, "ParamValue": 0}
            fr.append(codec.encode("ParamRequest", nodes[0], read))
        if k % 3 == 0:
            for _ in range(rnd.randint(0, 4)):
                data = bytes(rnd.randrange(256) for _ in range(rnd.randint(0, 8)))
                foreign = can.Message(arbitration_id=rnd.randrange(0x800), data=data, is_extended_id=False)
                fr.insert(rnd.randint(0, len(fr)), foreign)
        if k % 11 == 0:
            ext = can.Message(arbitration_id=rnd.randrange(1 << 29), data=b"\x01\x02", is_extended_id=True)
            fr.append(ext)
        if k % 50 == 0:
            fr.append(can.Message(arbitration_id=0x180 + nodes[0], data=bytes(8)))  # on our own ID
            fr.append(can.Message(arbitration_id=0x000, data=bytes(2)))
            fr.append(object())
            fr.append(can.Message(arbitration_id=0x200 + nodes[0], is_remote_frame=True, dlc=8))
        if k == 1900:
            eng.set_external_force(nodes[0], 100.0)
        if k == 2000:
            drop = dict(type="drop_feedback", nodes=[nodes[-1]], at_tick=2000, duration_ticks=50)
            eng.inject(make_fault(drop))
        out.append([(off, _frame(m)) for off, m in eng.tick_scheduled(fr)])
    return out, eng.summary(), list(eng.counters.items())


def _digest_input(result) -> bytes:
    ticks, summary, counters = result
    return json.dumps([ticks, summary, counters], sort_keys=False, default=str).encode()


@pytest.mark.parametrize("case", list(CASES))
def test_fast_paths_change_no_frame_counter_or_wire_time(case):
    fast = _run(Engine, *CASES[case])
    general = _run(_GeneralPaths, *CASES[case])
    for k, (a, b) in enumerate(zip(fast[0], general[0], strict=True)):
        assert a == b, f"tick {k}"
    assert fast[1] == general[1]
    assert fast[2] == general[2]  # the same counters, first counted in the same order
    assert fast[1]["rx"]["command"] > 0 and fast[1]["rx"]["foreign"] > 0 and fast[1]["tx_wire_s"] > 0


@pytest.mark.parametrize("case", list(CASES))
def test_frames_and_summary_are_those_of_main_before_the_fast_paths(case):
    digest = hashlib.sha256(_digest_input(_run(Engine, *CASES[case]))).hexdigest()
    assert digest == MAIN_DIGESTS[case]
