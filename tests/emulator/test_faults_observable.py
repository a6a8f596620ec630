"""Every fault type has a visible effect on the wire or the device, and shows in the counters."""

from __future__ import annotations

import numpy as np
import pytest

from dbc.codec import Codec, Decoded, E2EReceiver
from emulator.engine import Engine
from emulator.faults import make_fault
from firmware_model.types import DeviceState, FaultCode

from .helpers import PositionLaw

FB = 0x181


def run(faults, ticks=250, nodes=(1,), seed=3, hold=True):
    """Closed loop holding position (lock-step, bus-free); returns (engine, [(tick, frames)], controller)."""
    eng = Engine(list(nodes), seed=seed, faults=[make_fault(f) for f in faults])
    ctl = PositionLaw(nodes=nodes)
    per_tick = []
    for k in range(ticks):
        frames = [ctl.command(n) for n in nodes] + [ctl.sync_frame()]
        sched = eng.tick_scheduled(frames)
        per_tick.append((k, sched))
        for _, m in sched:
            ctl.observe(m)
    return eng, per_tick, ctl


def fb_frames(per_tick, aid=FB):
    return [(k, off, m) for k, sched in per_tick for off, m in sched if m.arbitration_id == aid]


def test_drop_feedback():
    eng, pt, _ = run([{"type": "drop_feedback", "at_tick": 100, "duration_ticks": 100, "probability": 0.5}])
    n = len(fb_frames(pt))
    dropped = eng.counters["faults.drop_feedback.dropped"]
    assert 30 < dropped < 70 and n == 250 - dropped
    # only ticks inside the fault window lose their Feedback: every tick outside it has exactly one
    sent = np.bincount([k for k, _, _ in fb_frames(pt)], minlength=250)
    assert all(sent[k] == 1 for k in range(250) if not 100 <= k < 200)
    assert (sent[100:200] == 0).sum() == dropped
    assert eng.summary()["faults"]["drop_feedback"]["dropped"] == dropped


def test_delay_feedback_in_ticks_and_us():
    eng, pt, _ = run([{"type": "delay_feedback", "at_tick": 100, "duration_ticks": 10, "delay_ticks": 3}])
    counts = np.bincount([k for k, _, _ in fb_frames(pt)], minlength=250)
    # ticks 100..109 are each sent 3 ticks later: 100..102 send nothing, 110..112 send two
    assert list(counts[98:114]) == [1, 1, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 2, 2, 2, 1]
    codec = Codec()
    late = [codec.decode(m).signals["Tick"] for k, _, m in fb_frames(pt) if k == 103]
    assert late == [100 % 8]
    eng, pt, _ = run([{"type": "delay_feedback", "at_tick": 50, "duration_ticks": 5, "delay_us": 250}])
    offs = {k: off for k, off, _ in fb_frames(pt)}
    assert offs[50] == 250_000 and offs[49] == 0 and eng.counters["faults.delay_feedback.delayed"] == 5


def test_duplicate_feedback():
    eng, pt, _ = run([{"type": "duplicate_feedback", "at_tick": 10, "duration_ticks": 20}])
    frames = fb_frames(pt)
    assert len(frames) == 270 and eng.counters["faults.duplicate_feedback.duplicated"] == 20
    k15 = [m for k, _, m in frames if k == 15]
    assert len(k15) == 2 and bytes(k15[0].data) == bytes(k15[1].data)


def test_tx_jitter_is_seeded():
    f = {"type": "tx_jitter", "distribution": "uniform", "low_us": 10, "high_us": 300}
    _, pt1, _ = run([f], ticks=100)
    _, pt2, _ = run([f], ticks=100)
    o1 = [off for _, off, _ in fb_frames(pt1)]
    assert o1 == [off for _, off, _ in fb_frames(pt2)]
    assert min(o1) >= 10_000 and max(o1) <= 300_000 and len(set(o1)) > 50


@pytest.mark.parametrize("kind, reason", [("corrupt_crc", "crc"), ("corrupt_counter", "counter")])
def test_corruption_is_rejected_by_a_receiver(kind, reason):
    # two bad frames: then the counter has advanced by 3, which a receiver with N = 3 still accepts
    eng, pt, _ = run(
        [
            {"type": kind, "at_tick": 100, "duration_ticks": 2},
            {"type": kind, "at_tick": 200, "duration_ticks": 10},
        ]
    )
    codec = Codec()
    rx = E2EReceiver(3)
    reasons = []
    for k, _, m in fb_frames(pt):
        res = codec.decode(m, rx)
        if not isinstance(res, Decoded):
            reasons.append((k, str(res.reason)))
    # ten bad frames: the first good one after them jumped by 11 > N: one counter error more
    assert reasons == [(100, reason), (101, reason)] + [(k, reason) for k in range(200, 210)] + [
        (210, "counter")
    ]
    assert eng.counters[f"faults.{kind}.corrupted"] == 12


def test_heartbeat_stop():
    eng, pt, _ = run([{"type": "heartbeat_stop", "at_tick": 200}], ticks=400)
    hb = [k for k, _, _ in fb_frames(pt, 0x701)]
    assert hb == [99, 199] and eng.counters["faults.heartbeat_stop.suppressed"] == 2


def _positions(pt):
    codec = Codec()
    return np.array([codec.decode_si(m).signals["Position"] for _, _, m in fb_frames(pt)])


def test_sensor_bias_noise_stuck():
    _, base, _ = run([], ticks=250, hold=True)
    y0 = _positions(base)
    _, pt, _ = run(
        [{"type": "sensor_bias", "sensor": "position", "value": 1e-3, "at_tick": 100, "duration_ticks": 5}],
        ticks=250,
    )
    y = _positions(pt)
    assert y[100:105] - y0[100:105] == pytest.approx(np.full(5, 1e-3), abs=3e-6)
    eng, pt, _ = run([{"type": "sensor_noise", "sensor": "p_a", "std": 1e5, "at_tick": 100}], ticks=250)
    codec = Codec()
    pa = np.array([codec.decode_si(m).signals["PressureA"] for _, _, m in fb_frames(pt)])
    assert pa[150:].std() > 10 * pa[60:100].std() + 1e4
    eng, pt, _ = run(
        [{"type": "sensor_stuck", "sensor": "p_a", "at_tick": 100, "duration_ticks": 50}], ticks=200
    )
    pa = [bytes(m.data)[5:8] for _, _, m in fb_frames(pt)]
    pa = np.array([codec.decode_si(m).signals["PressureA"] for _, _, m in fb_frames(pt)])
    assert np.all(pa[100:150] == pa[100]) and eng.counters["faults.sensor_stuck.active_ticks"] == 50


def _spool_after_a_step(eng: Engine) -> list[float]:
    """X over 300 ticks of a closed loop whose target steps by 5 mm at tick 100."""
    ctl = PositionLaw()
    xs = []
    for k in range(300):
        if k == 100:
            ctl.target[1] += 5e-3
        for m in eng.tick([ctl.command(1), ctl.sync_frame()]):
            ctl.observe(m)
        xs.append(eng.state(1)["X"])
    return xs


def test_leakage_supply_loss_stuck_spool_external_force():
    # external force: the held piston is pushed, chamber pressure rises to carry it
    eng, _, _ = run(
        [{"type": "external_force", "profile": "constant", "newtons": 200.0, "at_tick": 100}], ticks=250
    )
    base, _, _ = run([], ticks=250)
    dp = lambda e: e.state(1)["P_A"] - e.state(1)["P_B"]  # noqa: E731
    assert abs(dp(eng) - dp(base)) > 0.5 * 200.0 / 2.356e-4  # ΔP ≈ F / S_c
    assert eng.state(1)["f_ext"] == 200.0
    # supply loss: the valve's supply pressure drops; the firmware detects it
    eng, _, _ = run([{"type": "supply_loss", "factor": 0.0, "at_tick": 100}], ticks=250)
    st = eng.state(1)
    assert st["P_supply"] == 0.0
    assert st["state"] == DeviceState.FAULT and st["fault"] == FaultCode.SUPPLY_PRESSURE_LOSS
    # stuck spool: X stays where it was while the controller moves its setpoint
    eng = Engine([1], seed=3, faults=[make_fault({"type": "stuck_spool", "at_tick": 100})])
    xs = _spool_after_a_step(eng)
    # the same command sequence without the fault moves the spool: the stuck run's flat X is the fault's doing
    xs_free = _spool_after_a_step(Engine([1], seed=3))
    assert max(xs[101:]) - min(xs[101:]) < 1e-9
    assert max(abs(x - xs_free[99]) for x in xs_free[101:]) > 1e-4  # opened by > 0.1 mm after the step
    assert eng.state(1)["drive_setpoint"] > 1e-4  # commanded away, spool did not follow
    # leakage: with a load held against leakage, more leakage means more spool opening needed
    forces = [{"type": "external_force", "profile": "constant", "newtons": 300.0}]
    e1, _, _ = run(forces, ticks=250)
    e2, _, _ = run([*forces, {"type": "leakage", "factor": 20.0}], ticks=250)
    assert abs(e2.state(1)["X"]) > 5 * abs(e1.state(1)["X"])
    assert e2.counters["faults.leakage.active_ticks"] == 250
