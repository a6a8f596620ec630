"""One definition of device time (host_tools.signals): the unwrapped Feedback Tick, counted against the SYNC
frames of a lockstep trace or the arrival times of a free-running one; what plot and the plugin draw."""

from __future__ import annotations

import can
import numpy as np
import pytest

from dbc.codec import E2ESender
from host_tools.signals import shared_codec, trace_signals, unwrap_tick

CODEC = shared_codec(False)


def _feedback(node: int, tick: int, tx: E2ESender, t: float, y: float = 0.05) -> can.Message:
    m = CODEC.encode_si("Feedback", node, {"State": 2, "Tick": tick % 8, "Position": y, "Velocity": 0.0,
                                           "PressureA": 1e5, "PressureB": 2e5}, tx)
    m.timestamp = t
    return m


def _command(node: int, tx: E2ESender, t: float, x: float = 1e-4) -> can.Message:
    m = CODEC.encode_si("Command", node, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": x}, tx)
    m.timestamp = t
    return m


def _sync(k: int, t: float) -> can.Message:
    m = CODEC.encode("Sync", 0, {"SyncCounter": k % 65536})
    m.timestamp = t
    return m


def lockstep_trace(n: int, lost: set[int] = frozenset(), wall: float = 7.3e-3) -> list[can.Message]:
    """SYNC k, Feedback of device tick k (Tick = k mod 8), then the command for the next tick, ``wall`` s of
    wall clock per tick (anything: the time master sets the pace)."""
    tx_d, tx_c = E2ESender(), E2ESender()
    frames = []
    for k in range(n):
        t = 3.0 + k * wall
        frames.append(_sync(k, t))
        if k not in lost:
            frames.append(_feedback(1, k, tx_d, t + 1e-4, y=0.05 + 1e-6 * k))
        frames.append(_command(1, tx_c, t + 2e-4))
    return frames


def test_unwrap_tick_takes_the_nearest_wrap_to_the_elapsed_count():
    assert unwrap_tick(14, 7, 8, 1.0) == 15  # the next tick
    assert unwrap_tick(14, 5, 8, 15.4) == 29  # 14 lost frames: more than one wrap
    assert unwrap_tick(14, 5, 8, 0.6) == 13  # a late frame of an older tick steps back
    assert unwrap_tick(14, 6, 8, 1.0) == 14  # a duplicate stays on its tick


def test_lockstep_device_time_survives_more_lost_feedback_than_the_tick_wraps():
    lost = set(range(40, 60))  # 20 Feedback frames in a row: more than the classic Tick's 8 values
    d = trace_signals(lockstep_trace(200, lost))
    assert d.device_time and d.period == 1e-3
    t, y = d.nodes[1]["Position"]
    ticks = [k for k in range(200) if k not in lost]
    assert np.allclose(t, np.array(ticks) * 1e-3)  # every Feedback at its own tick, also after the gap
    assert np.allclose(y, 0.05 + 1e-6 * np.array(ticks), atol=1e-6)
    # a Command is drawn at the tick that latches it: one after the Feedback before it, also in the gap
    tc, x = d.nodes[1]["SpoolPositionSetpoint"]
    assert np.allclose(tc[:40], (np.arange(40) + 1) * 1e-3)
    assert np.allclose(d.nodes[1]["CommandMode"][1], 1.0) and np.allclose(x, 1e-4)
    assert "Feedback Tick" in d.time_label


def test_free_running_device_time_follows_the_tick_not_the_arrival_jitter():
    rng = np.random.default_rng(3)
    tx = E2ESender()
    lost = set(range(500, 520))
    frames = [_feedback(1, k, tx, 10.0 + k * 1e-3 + rng.uniform(0, 3e-4))
              for k in range(1000) if k not in lost]
    d = trace_signals(frames)
    t, _ = d.nodes[1]["Position"]
    assert np.allclose(t, np.array([k for k in range(1000) if k not in lost]) * 1e-3)  # ticks, no jitter


def test_a_trace_without_feedback_keeps_its_timestamps():
    tx = E2ESender()
    frames = [_command(2, tx, 5.0 + 0.01 * k) for k in range(10)]
    d = trace_signals(frames)
    assert not d.device_time and d.time_label.startswith("time [s]")
    assert np.allclose(d.nodes[2]["SpoolPositionSetpoint"][0], 0.01 * np.arange(10))


def test_plot_series_uses_the_same_device_time(tmp_path):
    from host_tools import plot, traces

    p = traces.write_frames(tmp_path / "t.log", lockstep_trace(120, {30, 31}))
    node, data, label = plot.series(traces.load(p, check_header=False))
    assert node == 1 and label == trace_signals(lockstep_trace(1)).time_label
    ref = trace_signals(traces.load(p, check_header=False).frames).nodes[1]
    for s in ("Position", "SpoolPositionSetpoint", "CommandMode"):
        assert np.array_equal(data[s][0], ref[s][0])
    assert data["DeltaP"][1] == pytest.approx(np.full(118, -1e5), abs=200)
