"""verify aligns on the device's answers: SYNCs it never saw, frames the recorder lost, a cut trace and the
run identity in the header each get their own report line instead of a spurious MISMATCH."""

from __future__ import annotations

import can
import pytest

from dbc.codec import Codec, E2ESender
from host_tools import traces, verify


@pytest.fixture(scope="module")
def base(lockstep_factory, tmp_path_factory):
    path = lockstep_factory(tmp_path_factory.mktemp("al") / "base.log", n=200, enable_at=40)
    return traces.load(path).frames


def _run(frames, tmp_path, name="t.log", header=None, **kw):
    p = traces.write_frames(tmp_path / name, frames, header)
    r = verify.verify(traces.load(p), **kw)
    return r, verify.format_result(r)


def _syncs(frames):
    return [i for i, m in enumerate(frames) if m.arbitration_id == 0x080]


def test_baseline_matches(base, tmp_path):
    r, text = _run(base, tmp_path, seed=7)
    assert r["bit_exact"] and r["not_seen_by_device"]["syncs"] == 0 and not r["unanswered_syncs"]
    assert "MATCH (bit-exact)" in text


def test_syncs_before_the_device_answered_are_not_seen_not_a_mismatch(base, tmp_path):
    codec, tx = Codec(), E2ESender()
    early = []
    t0 = base[0].timestamp - 1.0
    for k in range(6):  # the time master started before the emulator: 6 unanswered ticks
        c = codec.encode_si("Command", 1, {"Mode": 0, "FaultReset": 0, "SpoolPositionSetpoint": 0.0}, tx)
        c.timestamp = t0 + k * 1e-3
        s = codec.encode("Sync", 0, {"SyncCounter": 900 + k})
        s.timestamp = t0 + k * 1e-3 + 5e-4
        early += [c, s]
    r, text = _run(early + base, tmp_path, seed=7)
    assert r["bit_exact"], text
    assert r["not_seen_by_device"] == {"syncs": 6, "robot_frames": 12}
    assert "not seen by the device: the first 6 SYNCs" in text
    # the old alignment (every SYNC a device tick) shifts every frame: prove the case is not trivial
    assert r["ticks"] == 200


def test_an_extra_sync_the_device_did_not_answer_does_not_misalign(base, tmp_path):
    frames = list(base)
    i = _syncs(frames)[120]
    extra = can.Message(arbitration_id=0x080, is_extended_id=False, data=b"\x07\x07")
    extra.timestamp = frames[i].timestamp + 3e-4  # after the device's answer to SYNC #121
    frames.insert(i + 2, extra)
    r, text = _run(frames, tmp_path, seed=7)
    assert r["bit_exact"], text
    assert r["unanswered_syncs"] == [122]
    assert "1 SYNCs the device did not answer (trace SYNC #122)" in text


def test_a_lost_feedback_and_a_lost_sync_cost_their_tick_only(base, tmp_path):
    frames = list(base)
    s = _syncs(frames)
    lost_fb = s[80] + 1
    assert frames[lost_fb].arbitration_id == 0x181
    lost_sync = s[150]
    frames = [m for j, m in enumerate(frames) if j not in (lost_fb, lost_sync)]
    r, text = _run(frames, tmp_path, seed=7)
    assert r["match"] and r["bit_exact"], text
    assert r["ticks_without_recorded_feedback"] == [81]
    assert r["ticks_without_recorded_sync"] == [151]
    assert "1 ticks whose SYNC has no recorded Feedback (ticks 81)" in text


def test_a_trace_cut_after_a_sync_is_reported_not_a_mismatch(base, tmp_path):
    frames = base[: _syncs(base)[150] + 1]  # SYNC #151 recorded, its answer not
    r, text = _run(frames, tmp_path, seed=7)
    assert r["match"], text
    assert r["last_recorded_tick"] == 150 and r["model_frames_after_trace_end"] >= 1
    assert "the trace ends at device tick 150" in text


def test_a_real_difference_is_still_a_mismatch_after_alignment(base, tmp_path):
    r, text = _run(base, tmp_path, seed=8)
    assert not r["match"] and "MISMATCH" in text


def test_seed_and_params_come_from_the_trace_header_and_options_override(base, tmp_path):
    from firmware_model.plant_params import IEHAParams

    ident = {
        "tool": "ieha-emu",
        "seed": 7,
        "mode": "lockstep",
        "rate_hz": 1000.0,
        "nodes": [1],
        "fd": False,
        "params": IEHAParams().to_dict(),
        "firmware_params": None,
        "faults": [],
        "pid": 1,
        "started_unix": 1.0,
    }
    hdr = traces.TraceHeader.new(bus={})
    hdr.emulators = [ident]
    r, text = _run(base, tmp_path, header=hdr)
    assert r["bit_exact"] and r["seed"] == 7 and r["used"]["seed"] == "trace header"
    assert r["used"]["params"] == "trace header"
    assert "seed 7 (trace header)" in text
    r2, text2 = _run(base, tmp_path, name="t2.log", header=hdr, seed=8)
    assert not r2["match"] and r2["used"]["seed"] == "--seed" and "seed 8 (--seed)" in text2
    # a header whose plant parameters differ is used too: the verdict follows them
    hdr.emulators = [{**ident, "params": IEHAParams().replace(beta=6e8).to_dict()}]
    r3, _ = _run(base, tmp_path, name="t3.log", header=hdr)
    assert not r3["match"]


def test_without_a_run_identity_verify_says_it_used_seed_0(base, tmp_path):
    r, text = _run(base, tmp_path)
    assert r["seed"] == 0 and "default" in r["used"]["seed"]
    assert "seed 0 (default (the trace records no emulator run))" in text
