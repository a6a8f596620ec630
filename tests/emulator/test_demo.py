"""``ieha-emu demo`` end to end (its own bus), its verdict, and its error when a host command is missing."""

from __future__ import annotations

import copy
import json
import subprocess

import pytest

from emulator import demo

from .conftest import PY, ROOT


@pytest.mark.e2e
def test_demo_writes_trace_plots_and_summary(tmp_path, udp_bus_args):
    args, _, _ = udp_bus_args
    out = tmp_path / "demo"
    p = subprocess.run(
        [PY, "-m", "emulator", "demo", *args, "--out", str(out), "--seconds", "1"],
        capture_output=True,
        text=True,
        timeout=900,  # a hang guard only: the demo itself waits for readiness, never on a fixed time
        cwd=ROOT,
    )
    assert "Verdict" in p.stdout or "NOT MEANINGFUL" in p.stderr, p.stderr[-2000:]
    if p.returncode == demo.EXIT_NOT_REPRESENTATIVE:
        # a realtime run judged by its own figures: on a machine too busy for 1 kHz it says so and why
        reason = p.stderr.strip().splitlines()[-1]
        assert "NOT MEANINGFUL" in reason and "results not meaningful" in reason
        pytest.skip(f"the demo judged its run not representative: {reason}")
    assert p.returncode == 0, p.stderr[-2000:]
    assert "tracking error" in p.stdout and "emulator loop" in p.stdout and "PASSED" in p.stdout
    for name in ("trace.log", "signals.png", "jitter.png", "summary.json", "emulator-metrics.json"):
        assert (out / name).stat().st_size > 0, name
    s = json.loads((out / "summary.json").read_text())
    assert set(s["tracking"]) == {"step", "sine"}
    assert s["emulator"]["ticks"] > 1000
    assert s["verdict"]["representative"] and s["verdict"]["passed"]
    assert s["tracking"]["step"]["final_error_m"] < 1e-3  # a 5 mm step, settled well within 1 mm


def _summary(**emu):
    return {
        "emulator": {"ticks": 5000, "slots": 5000, "overruns": 0, **emu},
        "tracking": {
            "step": {
                "rms_error_m": 1.3e-3,
                "max_error_m": 5e-3,
                "final_error_m": 5e-6,
                "missed_feedback": 0,
                "ticks": 2000,
                "skipped_ticks": 0,
                "step": {"settling_time_s": 0.69, "overshoot_pct": 0.0, "final_error_m": 5e-6},
            },
            "sine": {
                "rms_error_m": 1e-5,
                "max_error_m": 4e-5,
                "final_error_m": 1e-5,
                "missed_feedback": 0,
                "ticks": 2000,
                "skipped_ticks": 0,
                "step": None,
            },
        },
    }


def test_verdict_passes_a_representative_run_that_meets_the_expectations():
    s = _summary()
    code, lines = demo.verdict(s)
    assert code == 0 and "PASSED" in lines[-1] and s["verdict"]["passed"]


def test_verdict_says_not_meaningful_when_the_machine_could_not_hold_1khz():
    s = _summary(slots=10000, overruns=5500)
    code, lines = demo.verdict(s)
    assert code == demo.EXIT_NOT_REPRESENTATIVE
    assert "could not hold 1 kHz: 55 % of the emulator's slots skipped" in lines[-1]
    assert lines[-1].endswith("results not meaningful") and not s["verdict"]["representative"]
    s = _summary()
    s["tracking"]["sine"]["missed_feedback"] = 1512
    assert demo.verdict(s)[0] == demo.EXIT_NOT_REPRESENTATIVE  # the garbage run of issue 15


def test_verdict_fails_a_representative_run_outside_the_expectations():
    base = _summary()
    for path, value, what in (
        (("step", "step", "settling_time_s"), 1.5, "step settling time"),
        (("step", "step", "overshoot_pct"), 12.0, "step overshoot"),
        (("step", "final_error_m"), 1e-3, "step final error"),
        (("sine", "rms_error_m"), 3.7e-3, "sine RMS error"),
        (("step", "step", "settling_time_s"), float("nan"), "step settling time"),  # never settled
    ):
        s = copy.deepcopy(base)
        d = s["tracking"]
        for k in path[:-1]:
            d = d[k]
        d[path[-1]] = value
        code, lines = demo.verdict(s)
        assert code == demo.EXIT_RUNTIME and what in lines[-1], (path, lines[-1])


def test_missing_host_command_is_one_clear_error():
    with pytest.raises(demo.DemoError, match="cannot start"):
        demo._run(["/nonexistent/ieha-ctl", "track"], "ieha-ctl track", 5)
