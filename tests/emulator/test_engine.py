"""The bus-free Engine: lock-step semantics, determinism, schedule, robustness against any input frame."""

from __future__ import annotations

import itertools
import random

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc.codec import Codec, Decoded
from emulator.engine import Engine
from emulator.replay import replay_commands

from .helpers import PositionLaw


def closed_loop(
    engine: Engine,
    ctl: PositionLaw,
    ticks: int,
    step_at: int = 100,
    step: float = 3e-3,
    extra=lambda k: [],
):
    """Lock-step closed loop: SYNC k, then the command computed from feedback k-1, then tick k."""
    sent: list[can.Message] = []
    out_all: list[can.Message] = []
    for k in range(ticks):
        if k == step_at:
            for n in ctl.target:
                ctl.target[n] = (ctl.target[n] or 0.05) + step
        frames = [ctl.command(n) for n in ctl.target] + extra(k) + [ctl.sync_frame()]
        sent += frames
        out = engine.tick(frames)
        out_all += out
        for m in out:
            ctl.observe(m)
    return sent, out_all


def test_closed_loop_tracks_a_step_and_feedback_carries_the_tick():
    eng = Engine([1, 2], seed=1)
    ctl = PositionLaw(nodes=(1, 2))
    _, out = closed_loop(eng, ctl, 900)
    for n in (1, 2):
        assert abs(ctl.position[n] - ctl.target[n]) < 2e-4, (n, ctl.position[n], ctl.target[n])
        assert abs(eng.state(n)["Y"] - ctl.target[n]) < 3e-4
    ticks = [f["Tick"] for f in ctl.client.history[1]]
    assert ticks[:10] == [k % 8 for k in range(10)]  # Feedback of tick k carries Tick = k (3-bit signal)
    assert eng.counters["rx.sync"] == 900 and eng.counters["rx.command"] == 1800
    fb = [m for m in out if m.arbitration_id == 0x181]
    diag = [m for m in out if m.arbitration_id == 0x281]
    hb = [m for m in out if m.arbitration_id == 0x701]
    assert len(fb) == 900 and len(diag) == 90 and len(hb) == 9  # 1 kHz, 10 ms, 100 ms


def test_lockstep_is_deterministic_and_replays_bit_exactly():
    runs = []
    for _ in range(2):
        eng = Engine([1], seed=7)
        sent, out = closed_loop(eng, PositionLaw(), 400)
        runs.append((sent, [bytes(m.data) for m in out if m.arbitration_id == 0x181]))
    assert runs[0][1] == runs[1][1]
    # the recorded inputs, replayed bus-free, give the same payloads (what ieha-ctl verify relies on)
    res = replay_commands(runs[0][0], seed=7)
    assert [bytes(m.data) for m in res.of(0x180)] == runs[0][1]
    assert res.n_ticks == 400
    # and a different seed does change them (the comparison can fail)
    other = replay_commands(runs[0][0], seed=8)
    assert [bytes(m.data) for m in other.of(0x180)] != runs[0][1]


def test_commands_are_latched_per_tick_last_valid_wins():
    codec = Codec()
    eng = Engine([1])
    ctl = PositionLaw()
    for _ in range(60):  # through BOOT
        eng.tick([ctl.command(1), ctl.sync_frame()])
    tx = ctl.client.sender  # the same alive counter as the loop's Commands
    a = codec.encode_si("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-4}, tx)
    b = codec.encode_si("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": -1e-4}, tx)
    eng.tick([a, b])
    assert eng.counters["rx.command_superseded"] == 1
    assert eng.state(1)["drive_setpoint"] == pytest.approx(-1e-4)


def test_rejections_are_counted_and_passed_to_the_firmware():
    codec = Codec()
    eng = Engine([1])
    ctl = PositionLaw()
    good = ctl.command(1)
    bad_crc = can.Message(
        arbitration_id=good.arbitration_id,
        data=bytes([good.data[0] ^ 0xFF]) + bytes(good.data[1:]),
        is_extended_id=False,
    )
    eng.tick([good, good, bad_crc])  # the repeat has a stale counter
    assert eng.counters["rx.rejected.counter"] == 1 and eng.counters["rx.rejected.crc"] == 1
    assert eng.state(1)["counters"]["rejections"]["crc"] == 1
    assert eng.state(1)["counters"]["rejections"]["counter"] == 1
    del codec


frame = st.builds(
    lambda aid, ext, data, remote, err: can.Message(
        arbitration_id=aid if ext else aid & 0x7FF,
        is_extended_id=ext,
        data=data,
        is_remote_frame=remote and not err,
        is_error_frame=err,
        dlc=len(data),
        check=False,
    ),
    st.one_of(st.integers(0, 0x7FF), st.sampled_from([0x80, 0x181, 0x201, 0x202, 0x601, 0x701])),
    st.booleans(),
    st.binary(max_size=8),
    st.booleans(),
    st.booleans(),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(frame, max_size=12))
def test_any_frames_never_raise(frames):
    eng = _ENGINE
    out = eng.tick(frames)
    assert all(isinstance(m, can.Message) for m in out)


_ENGINE = Engine([1])


def test_garbage_does_not_disturb_a_closed_loop():
    rnd = random.Random(5)
    codec = Codec()

    def garbage(k):
        out = []
        for _ in range(3):
            aid = rnd.choice([rnd.randrange(0x800), 0x201, 0x202, 0x601, 0x080, 0x181])
            n = rnd.randrange(0, 9)
            out.append(
                can.Message(
                    arbitration_id=aid,
                    data=bytes(rnd.randrange(256) for _ in range(n)),
                    is_extended_id=rnd.random() < 0.1,
                )
            )
        return out

    clean = Engine([1], seed=2)
    ctl0 = PositionLaw()
    closed_loop(clean, ctl0, 700)
    noisy = Engine([1], seed=2)
    ctl1 = PositionLaw()
    # garbage after the real command of each tick: a frame that slipped through would be the one latched
    _, out = closed_loop(noisy, ctl1, 700, extra=garbage)
    assert abs(ctl1.position[1] - ctl1.target[1]) < 2e-4
    assert noisy.state(1)["state"] == clean.state(1)["state"] == 2  # still ENABLED, no fault
    c = noisy.counters
    assert c["rx.foreign"] + sum(v for k, v in c.items() if k.startswith("rx.rejected")) > 500
    assert all(isinstance(codec.decode(m), Decoded) for m in out)  # everything we sent is valid


def test_simulate_batch_matches_single_runs_and_spans_more_than_16_sets():
    from emulator.replay import commands_from_frames, simulate_batch
    from firmware_model.plant_params import IEHAParams

    eng = Engine([1], seed=7)
    sent, _ = closed_loop(eng, PositionLaw(), 200)
    cmds = commands_from_frames(sent, 1)
    assert len(cmds) == 200 and sum(c is not None for c in cmds.commands) == 200
    base = IEHAParams()
    sets = [base] * 17 + [base.replace(beta=base.beta / 4)]
    out = simulate_batch(cmds, sets, seed=7, true_state=("Y",))
    assert out["Position"].shape == (200, 18) and out["Y"].shape == (200, 18)
    # the same parameters give the same true motion in every column, also across the 16-set chunks
    assert (out["Y"][:, :17] == out["Y"][:, :1]).all()
    assert abs(out["Y"][-1, 17] - out["Y"][-1, 0]) > 0  # a softer oil moves differently
    # and the batch reproduces what the Engine's own device did
    assert out["Y"][-1, 0] == pytest.approx(eng.state(1)["Y"], abs=1e-12)


def test_bus_timing_paces_frames_by_id_at_wire_speed():
    eng = Engine([1, 2, 3], bus_timing=True, bitrate=125_000)
    ctl = PositionLaw(nodes=(1, 2, 3))
    for _ in range(9):  # the last, tick 8, is due for Diagnostics of node 2 ((k + n) % 10 == 0)
        sched = eng.tick_scheduled([ctl.sync_frame()])
    ids = [m.arbitration_id for _, m in sched]
    assert ids == sorted(ids) and ids == [0x181, 0x182, 0x183, 0x282]
    for (t0, m0), (t1, _) in itertools.pairwise(sched):
        assert t1 - t0 == eng.wire_ns(m0) >= 111 * 8000  # one frame after the other at 125 kbit/s
    assert sched[0][0] == 0


def test_fd_profile_carries_diagnostics_in_feedback():
    codec = Codec(fd=True)
    eng = Engine([1], fd=True)
    out = []
    for _ in range(30):
        out += eng.tick([])
    fb = [codec.decode_si(m) for m in out if m.arbitration_id == 0x181]
    assert len(fb) == 30 and all(m.is_fd for m in out if m.arbitration_id == 0x181)
    assert "SupplyPressure" in fb[-1].signals and "Eccentricity" in fb[-1].signals
    assert not [m for m in out if 0x281 <= m.arbitration_id <= 0x290]


def test_parameter_access_changes_the_feedback_rate():
    codec = Codec()
    eng = Engine([1])
    req = codec.encode("ParamRequest", 1, {"ParamIndex": 5, "ParamAccess": 1, "ParamValue": 4})
    out = eng.tick([req])
    resp = [codec.decode(m) for m in out if m.arbitration_id == 0x581]
    assert len(resp) == 1 and resp[0].signals["ParamStatus"] == 0 and resp[0].signals["ParamValue"] == 4
    n_fb = sum(m.arbitration_id == 0x181 for _ in range(40) for m in eng.tick([]))
    assert n_fb == 10  # every 4th tick
    bad = codec.encode("ParamRequest", 1, {"ParamIndex": 200, "ParamAccess": 0, "ParamValue": 0})
    resp = [codec.decode(m) for m in eng.tick([bad]) if m.arbitration_id == 0x581]
    assert resp[0].signals["ParamStatus"] == 1  # unknown index


def test_watchdog_trip_sends_an_emergency():
    codec = Codec()
    eng = Engine([1])
    ctl = PositionLaw()
    out = []
    for k in range(120):
        frames = [ctl.command(1)] if k < 80 else []
        out += eng.tick(frames)
    em = [codec.decode(m).signals for m in out if m.arbitration_id == 0x081]
    assert em and em[0]["FaultCode"] == 1  # COMMAND_TIMEOUT
    assert eng.state(1)["state"] == 3
