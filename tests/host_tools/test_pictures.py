"""What signals.png and jitter.png show: breaks where there is no data, Y* and step metrics, per-function
panels on their own cycle time with long gaps counted (issue 15)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from host_tools import jitter, plot
from host_tools.response import step_metrics

from .test_jitter import free_running_trace


def test_break_gaps_inserts_a_nan_where_the_data_pauses():
    t = np.concatenate([np.arange(100) * 1e-3, 1.4 + np.arange(100) * 1e-3])  # 1.3 s without commands
    tg, vg = plot.break_gaps(t, np.ones_like(t))
    assert len(tg) == 201 and np.isnan(tg[100]) and np.isnan(vg[100])
    assert np.isfinite(vg).sum() == 200
    tg, _ = plot.break_gaps(np.arange(50) * 1e-3, np.zeros(50))
    assert not np.isnan(tg).any()  # regular data: one unbroken line


def test_step_metrics_of_a_first_order_response():
    t = np.arange(0, 2.0, 1e-3)
    tau = 0.1
    y = 0.05 + 0.005 * (1 - np.exp(-t / tau))
    m = step_metrics(t, y, 0.055, 0.005)
    assert m["settling_time_s"] == pytest.approx(tau * math.log(50), abs=2e-3)  # 2 % band: 4 τ
    assert m["overshoot_pct"] == 0.0 and m["final_error_m"] < 1e-9
    y2 = 0.055 + 0.001 * np.exp(-t / tau) * np.sin(20 * t) * (t > 0.02)  # overshoots by up to ~0.7 mm
    assert step_metrics(t, y2, 0.055, 0.005)["overshoot_pct"] > 5
    assert math.isnan(step_metrics(t, y * 0 + 0.05, 0.055, 0.005)["settling_time_s"])  # never moved


def test_reference_follows_each_run_of_spool_commands():
    t = np.arange(3000) * 1e-3
    mode = np.where((t >= 0.5) & (t < 1.0) | (t >= 2.0) & (t < 2.5), 1.0, 0.0)
    y = np.where(t <= 0.5, 0.05, 0.052)
    data = {"CommandMode": (t, mode), "Position": (t, y)}
    tr, yr, notes = plot.reference(data, ["step:0.002", "sine:0.001:1"])
    run1 = (tr >= 0.5) & (tr < 1.0)
    assert np.allclose(yr[run1], 0.052)  # origin 50 mm (the position at the run's first command) + 2 mm
    run2 = (tr >= 2.0) & (tr < 2.5)
    assert yr[run2][0] == pytest.approx(0.052) and np.nanmax(yr[run2]) == pytest.approx(0.053, abs=1e-5)
    assert np.isnan(yr).sum() == 2  # no line between the runs
    assert len(notes) == 1 and notes[0].startswith("step:0.002: settling (2 %) ")


def test_jitter_plot_counts_long_gaps_instead_of_drawing_them(tmp_path):
    frames = free_running_trace(n=1500, delayed=(), lost=())
    t_last = max(m.timestamp for m in frames)
    later = free_running_trace(n=500, delayed=(), lost=())
    for m in later:  # a second run 1.3 s later: one pause of ~1300 cycles per ID
        m.timestamp += t_last + 1.3
    r = jitter.analyse(frames + later)
    out = jitter.plot(r, frames + later, tmp_path / "j.png")
    assert out.stat().st_size > 10_000
    import matplotlib.pyplot as plt

    from host_tools import jitter_plot

    fig, ax = plt.subplots()
    ids = np.array([m.arbitration_id for m in frames + later])
    ts = np.array([m.timestamp for m in frames + later])
    jitter_plot._period_panel(ax, r, ts, ids, "Feedback")
    assert ax.get_xlim() == (0.0, jitter_plot.GAP_CYCLES)  # the axis stays on the scale of T
    assert "1 gap > 10 T" in ax.texts[-1].get_text()
    plt.close(fig)
