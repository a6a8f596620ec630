"""One study run in simulated time: what each fault and timing knob does to the metrics, determinism, the
failed row, and resume (the Dask path in-process; test_study_dask.py has the local and remote clusters)."""

from __future__ import annotations

import json
import math
import textwrap

import pandas as pd
import pytest

from host_tools.study import execute
from host_tools.study.sim import run_one
from host_tools.study.spec import from_dict

SINE = {"duration_s": 0.5, "trajectory": "sine:0.003:0.5"}


def one(extra=None, point=None, **top):
    """The run spec of a one-point study (the first seed)."""
    d = {**SINE, **top}
    if extra:
        d.update(extra)
    if point:
        d["axis"] = [{"key": k, "values": [v]} for k, v in point.items()]
    return from_dict(d).runs()[0]


def metrics(row):
    return {k: v for k, v in row.items() if k != "run_time_s"}


def test_ideal_loop_misses_nothing_and_tracks():
    r = run_one(one())
    assert r["status"] == "ok", r["error"]
    assert r["missed_feedback"] == r["stale_samples"] == 0
    assert r["e2e_rejections_host"] == r["e2e_rejections_device"] == r["commands_superseded"] == 0
    assert (r["final_state"], r["final_fault"], r["faults_raised"]) == ("ENABLED", "NONE", 0)
    assert r["rms_error_m"] < 20e-6  # 3 mm sine at 0.5 Hz, 1 kHz PID with velocity feed-forward


def test_feedback_jitter_beyond_the_controller_phase_makes_stale_samples_and_reorders():
    base = run_one(one())
    r = run_one(one(point={"tx_jitter.std_us": 2000.0}))
    assert r["stale_samples"] > 50  # Feedback arrived after the controller had run (phase 500 µs)
    # jitter of more than a period reorders Feedback: the alive counter goes back, E2E rejects the older
    assert r["e2e_rejections_host"] > 0 and r["missed_feedback"] >= r["e2e_rejections_host"]
    assert r["rms_error_m"] > base["rms_error_m"]


def test_same_spec_same_row_other_seed_other_draws():
    spec = one(point={"tx_jitter.std_us": 800.0})
    a, b = run_one(spec), run_one(spec)
    assert metrics(a) == metrics(b)
    other = from_dict({**SINE, "seeds": [5], "axis": [{"key": "tx_jitter.std_us", "values": [800.0]}]})
    c = run_one(other.runs()[0])
    assert c["stale_samples"] != a["stale_samples"] or c["rms_error_m"] != a["rms_error_m"]


def test_lockstep_mode_adds_sync_frames_and_changes_no_metric():
    fast = run_one(one(point={"tx_jitter.std_us": 600.0}))
    lock = run_one(one(point={"tx_jitter.std_us": 600.0}, mode="lockstep"))
    assert metrics({**fast, "run_id": ""}) == metrics({**lock, "run_id": ""})


def test_command_latency_and_period_jitter_are_modelled():
    base = run_one(one())
    late = run_one(one(point={"controller.latency_us": 20000.0}))
    assert late["rms_error_m"] > 3 * base["rms_error_m"]  # 20 ms of dead time in a 30 rad/s loop
    wobbly = run_one(one({"controller": {"period_jitter_distribution": "uniform"}},
                         point={"controller.period_jitter_us": 700.0}))  # fmt: skip
    # ±700 µs around a 500 µs phase: two activations can fall into one device period; the device
    # latches the last Command and counts the other as superseded, and some activations see no new Feedback
    assert wobbly["commands_superseded"] > 0 and wobbly["stale_samples"] > 0


def test_dropped_feedback_is_missed_feedback():
    r = run_one(one(point={"drop_feedback.probability": 0.5}))
    assert 0.4 * 500 < r["missed_feedback"] < 0.6 * 500


def test_step_metrics_settling_and_overshoot():
    r = run_one(one(trajectory="step:0.002"))
    assert 0.1 < r["settling_time_s"] < 0.5 and r["overshoot_pct"] < 5.0
    gentle = run_one(one({"controller": {"kp": 5.0, "ki": 0.0}}, trajectory="step:0.002"))
    assert math.isnan(gentle["settling_time_s"])  # kp = 5 1/s: 2 % takes 4/kp = 0.8 s > 0.5 s


CONTROLLERS = '''
import math


def make(nodes, dt, kp=30.0, stop_at=math.inf, boom_at=math.inf):
    """A proportional position loop through the IEHAClient API; it can fall silent or raise."""
    def step(client, t, ref):
        if t >= boom_at:
            raise ZeroDivisionError("controller bug at t = %.3f" % t)
        if t >= stop_at:
            return
        for n in nodes:
            e = ref[n][0] - client.feedback[n]["Position"]
            client.spool(n, max(-2.5e-4, min(2.5e-4, kp * e / 55.7)))
    return step
'''


@pytest.fixture
def ctl_dir(tmp_path):
    (tmp_path / "study_ctl.py").write_text(textwrap.dedent(CONTROLLERS))
    return tmp_path


def python_study(ctl_dir, params, **top):
    ctl = {"type": "python", "callable": "study_ctl:make", "params": params}
    return from_dict({**SINE, "controller": ctl, **top}, base_dir=ctl_dir)


def test_python_controller_through_the_client(ctl_dir):
    r = run_one(python_study(ctl_dir, {"kp": 30.0}, trajectory="step:0.001").runs()[0])
    assert r["status"] == "ok" and r["final_error_m"] < 50e-6
    silent = run_one(python_study(ctl_dir, {"stop_at": 0.1}).runs()[0])
    # the device's watchdog (20 ms without a Command) faults it and says so in an Emergency
    assert (silent["final_state"], silent["final_fault"]) == ("FAULT", "COMMAND_TIMEOUT")
    assert silent["faults_raised"] >= 1


def test_a_run_that_raises_is_a_failed_row_and_the_study_goes_on(ctl_dir, tmp_path):
    from distributed import Client

    s = python_study(ctl_dir, {}, axis=[{"key": "controller.boom_at", "values": [1e9, 0.2]}], seeds=2)
    out = tmp_path / "out"
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        df = execute.run(s, client=c, out=out)
    assert list(df["status"]) == ["ok", "ok", "failed", "failed"]
    assert df["error"].iloc[2] == "ZeroDivisionError: controller bug at t = 0.201"  # 500 µs phase
    assert df["rms_error_m"].iloc[:2].notna().all() and df["rms_error_m"].iloc[2:].isna().all()
    table = pd.read_csv(out / "results.csv", keep_default_na=False)
    assert list(table["status"]) == ["ok", "ok", "failed", "failed"]


def test_resume_runs_only_what_is_missing_and_gives_the_same_table(tmp_path):
    from distributed import Client

    s = from_dict({**SINE, "duration_s": 0.3, "seeds": 2,
                   "axis": [{"key": "tx_jitter.std_us", "values": [0.0, 1500.0]}]})  # fmt: skip
    full, part = tmp_path / "full", tmp_path / "part"
    with Client(processes=False, n_workers=1, threads_per_worker=1, dashboard_address=None) as c:
        df_full = execute.run(s, client=c, out=full)
        lines = (full / execute.JOURNAL).read_text().splitlines()
        part.mkdir()
        # an interrupted study: two runs finished, the third was being written when it was killed
        (part / execute.JOURNAL).write_text("\n".join(lines[:2]) + "\n" + lines[2][:25])
        df_part = execute.run(s, client=c, out=part)
        again = execute.run(s, client=c, out=part)
    assert (df_part.attrs["resumed"], df_part.attrs["executed"]) == (2, 2)
    assert (again.attrs["resumed"], again.attrs["executed"]) == (4, 0)
    cols = [c for c in df_full.columns if c != "run_time_s"]
    pd.testing.assert_frame_equal(df_full[cols], df_part[cols])
    pd.testing.assert_frame_equal(df_full[cols], again[cols])
    assert json.loads(lines[0])["run_id"] in set(df_full["run_id"])


def test_parquet_next_to_the_csv_when_pyarrow_is_installed(tmp_path):
    pytest.importorskip("pyarrow")
    s = from_dict({**SINE, "duration_s": 0.2, "axis": [{"key": "tx_jitter.std_us", "values": [0.0, 900.0]}]})
    rows = execute.run_serial(s.runs())
    df = execute.table(s, {r["run_id"]: r for r in rows})
    paths = execute.write_table(df, tmp_path)
    assert [p.name for p in paths] == ["results.csv", "results.parquet"]
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "results.parquet"), df)
    back = pd.read_csv(tmp_path / "results.csv", keep_default_na=False, na_values=[""])
    assert back["rms_error_m"].tolist() == df["rms_error_m"].tolist()  # CSV floats round-trip exactly
