from __future__ import annotations

import pytest

from host_tools import plot, traces, verify


def test_verify_bit_exact(lockstep_log):
    r = verify.verify(traces.load(lockstep_log), seed=7)
    assert r["match"] and r["bit_exact"]
    assert r["ticks"] == 300 and r["identical_frames"] == r["recorded_device_frames"] > 300
    assert all(e == 0 for e in r["max_abs_error"].values())
    assert "MATCH (bit-exact)" in verify.format_result(r)


def test_verify_detects_a_model_change(lockstep_log, tmp_path):
    changed = tmp_path / "changed.toml"
    changed.write_text("beta = 600e6\n")
    r = verify.verify(traces.load(lockstep_log), params=str(changed), seed=7)
    assert not r["match"]
    fd = r["first_divergence"]
    assert fd["frame"] == "Feedback_N01" and fd["tick"] > 60  # nothing moves before the enable at tick 60
    assert r["max_abs_error"]["PressureA"] > 0
    text = verify.format_result(r)
    assert "MISMATCH" in text and "first divergence: tick" in text


def test_verify_other_seed_differs_and_tolerances(lockstep_log):
    r = verify.verify(traces.load(lockstep_log), seed=8)
    assert not r["match"]  # other sensor noise
    tol = {s: 1.0 for s in r["max_abs_error"]} | {"PressureA": 1e6, "PressureB": 1e6, "CRC": 255}
    r2 = verify.verify(traces.load(lockstep_log), seed=8, tolerances=tol)
    assert r2["match"] and not r2["bit_exact"]


def test_verify_needs_sync(tmp_path):
    import can

    p = tmp_path / "nosync.log"
    traces.write_frames(p, [can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=False)])
    with pytest.raises(verify.VerifyInputError, match="no SYNC frames"):
        verify.verify(traces.load(p))


def test_plot(lockstep_log, tmp_path):
    r = plot.plot_trace(traces.load(lockstep_log), tmp_path / "p.png")
    assert (tmp_path / "p.png").stat().st_size > 20_000
    assert {"Position", "Velocity", "PressureA", "DeltaP", "SpoolPositionSetpoint"} <= set(r["signals"])
    assert r["samples"]["Position"] == 300
    with pytest.raises(plot.PlotError, match="not in the trace"):
        plot.plot_trace(traces.load(lockstep_log), tmp_path / "q.png", signals=["Nope"])
    with pytest.raises(plot.PlotError, match="no frames of node 4"):
        plot.plot_trace(traces.load(lockstep_log), tmp_path / "q.png", node=4)
