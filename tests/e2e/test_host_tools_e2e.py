"""ieha-ctl against ieha-emu across processes on udp_multicast (issue 4's "done when" list)."""

from __future__ import annotations

import json
import signal
import sys

import pytest

from host_tools import traces

pytestmark = pytest.mark.e2e

# The shared CI machine can stall a process (controller or emulator) for a long time: a watchdog of 1 s
# keeps a free-running test about tracking, not about the VM's scheduler.
LENIENT_FIRMWARE = "watchdog_timeout = 1.0\n"
# Lock-step: the device only ticks on our SYNC, so waiting longer never changes a result; a loaded machine
# can stall either process for seconds, which must not count as a missed feedback (a hang guard only).
LOCKSTEP_FEEDBACK_TIMEOUT = "60"
# A free-running (realtime) run is judged only if the machine held the 1 kHz loops on both sides.
MAX_SKIPPED_SHARE = 0.05


def realtime_or_skip(emu_metrics, track_result):
    """Skip with the measured reason when the run was not realtime; return nothing otherwise."""
    m = json.loads(emu_metrics.read_text())
    emu = m["overruns"] / max(1, m["slots"])
    lp = track_result["loop"]
    ctl = lp["skipped_ticks"] / max(1, track_result["ticks"] + lp["skipped_ticks"])
    got = track_result["feedback_frames"]
    missed = track_result["missed_feedback"] / max(1, got + track_result["missed_feedback"])
    if max(emu, ctl, missed) > MAX_SKIPPED_SHARE:
        pytest.skip(
            f"the machine could not hold 1 kHz: emulator skipped {m['overruns']} of {m['slots']} slots, "
            f"the controller {lp['skipped_ticks']} ticks, {track_result['missed_feedback']} feedback frames "
            f"missed (> {100 * MAX_SKIPPED_SHARE:.0f} %): tracking accuracy not meaningful"
        )


def _lockstep_run(
    procs, bus, tmp_path, run_ctl_json, name, *emu_args, duration="0.4", trajectory="step:0.002", record=True
):
    """Recorder, lockstep emulator and ``track --sync``; returns (track result, trace path)."""
    trace = tmp_path / f"{name}.blf"
    rec = procs.recorder(bus, trace, name=f"rec-{name}") if record else None
    emu = procs.emulator(bus, "--mode", "lockstep", *emu_args, name=f"emu-{name}")
    result = run_ctl_json(
        "track",
        *bus,
        "--sync",
        "--duration",
        duration,
        "--trajectory",
        trajectory,
        "--timeout",
        "60",
        "--feedback-timeout",
        LOCKSTEP_FEEDBACK_TIMEOUT,
        "-q",
    )
    procs.stop(emu)
    if rec is not None:
        assert procs.stop(rec, signal.SIGINT) == 0
    return result, trace


def test_track_free_running(procs, bus, tmp_path, run_ctl_json):
    fw = tmp_path / "fw.toml"
    fw.write_text(LENIENT_FIRMWARE)
    metrics = tmp_path / "emu.json"
    emu = procs.emulator(bus, "--nodes", "1-2", "--firmware-params", str(fw), "--metrics", str(metrics))
    r = run_ctl_json(
        "track",
        *bus,
        "--node",
        "1-2",
        "--duration",
        "3",
        "--trajectory",
        "1=step:0.002",
        "--trajectory",
        "2=sine:0.001:1",
        "--timeout",
        "60",
        "-q",
    )
    procs.stop(emu)
    # what holds at any load: every slot run or skipped (counted), clean E2E, devices left DISABLED
    assert r["ok"] and r["mode"] == "free-running" and r["nodes"] == [1, 2]
    assert r["ticks"] + r["loop"]["skipped_ticks"] == 3000
    assert r["e2e_rejections"]["total"] == 0
    assert all(p["final_state"] == "DISABLED" for p in r["per_node"].values())
    for key in ("rms_error_m", "max_error_m", "final_error_m", "missed_feedback"):
        assert key in r
    realtime_or_skip(metrics, r)
    # the 2 mm step settles in ~0.3 s of device time
    assert r["per_node"]["1"]["final_error_m"] < 50e-6
    # a sine of 1 mm amplitude: not moving at all would be 0.71 mm RMS
    assert r["per_node"]["2"]["rms_error_m"] < 0.2e-3


def test_track_sync_is_deterministic(procs, bus, tmp_path, run_ctl_json):
    r1, t1 = _lockstep_run(procs, bus, tmp_path, run_ctl_json, "a", trajectory="sine:0.001:2")
    r2, t2 = _lockstep_run(procs, bus, tmp_path, run_ctl_json, "b", trajectory="sine:0.001:2")
    assert r1["mode"] == "sync" and r1["missed_feedback"] == 0 == r2["missed_feedback"]
    for key in ("rms_error_m", "max_error_m", "final_error_m"):
        assert r1[key] == r2[key]
    fb1 = [bytes(m.data) for m in traces.load(t1).frames if m.arbitration_id == 0x181]
    fb2 = [bytes(m.data) for m in traces.load(t2).frames if m.arbitration_id == 0x181]
    assert len(fb1) > 400 and fb1 == fb2  # bit-identical feedback of two independent closed-loop runs


def test_track_waits_for_a_device_that_starts_later(procs, bus, tmp_path):
    """A controller started first waits, saying so, and runs once the device answers (no fixed delay)."""
    ctl = procs.start(
        "ctl",
        [sys.executable, "-m", "host_tools.cli", "track", *bus, "--sync", "--duration", "0.2",
         "--timeout", "300", "--feedback-timeout", LOCKSTEP_FEEDBACK_TIMEOUT, "--json"],
        ready="waiting for node 1 on udp_multicast",
    )  # fmt: skip
    procs.emulator(bus, "--mode", "lockstep")
    assert ctl.wait(300) == 0, (tmp_path / "ctl.err").read_text()[-2000:]
    r = json.loads((tmp_path / "ctl.out").read_text())
    assert r["ok"] and r["ticks"] == 200 and r["missed_feedback"] == 0
    assert "giving up after 300 s" in (tmp_path / "ctl.err").read_text()


def test_track_says_no_feedback_for_an_absent_device(bus, run_ctl):
    r = run_ctl("track", *bus, "--duration", "0.1", "--timeout", "4", check=1)
    err = r.stderr.strip().splitlines()
    assert "waiting for node 1 on" in r.stderr
    assert "no feedback from node 1 on udp_multicast" in err[-1] and "within 4 s" in err[-1]


def test_record_verify_bit_exact_and_model_change(procs, bus, tmp_path, run_ctl, run_ctl_json):
    _, trace = _lockstep_run(procs, bus, tmp_path, run_ctl_json, "v")
    tr = traces.load(trace)  # complete and readable after SIGINT
    assert tr.header.complete and tr.header.frames == len(tr.frames) and tr.header.dbc_sha256
    v = run_ctl_json("verify", str(trace))
    assert v["match"] and v["bit_exact"] and v["identical_frames"] == v["recorded_device_frames"] > 400
    changed = tmp_path / "leaky.toml"
    changed.write_text("C_in = 1e-12\n")  # a deliberate model change: ten times the internal leakage
    r = run_ctl("verify", str(trace), "--params", str(changed), check=1)
    assert "MISMATCH" in r.stdout and "first divergence: tick" in r.stdout
    assert "max |error| per signal" in r.stdout


def test_record_replay(procs, bus, bus_factory, tmp_path, run_ctl_json):
    _, trace = _lockstep_run(procs, bus, tmp_path, run_ctl_json, "r")
    original = traces.load(trace).frames
    # replay the robot side onto a fresh bus where a second recorder listens
    bus2 = bus_factory()
    out = tmp_path / "replayed.log"
    rec = procs.recorder(bus2, out, name="rec2")
    r = run_ctl_json("replay", str(trace), *bus2, "--only-commands", "--speed", "2", "-q")
    assert procs.stop(rec, signal.SIGTERM) == 0
    robot = [m for m in original if m.arbitration_id in (0x080, 0x201)]
    got = traces.load(out).frames
    assert r["frames_sent"] == len(robot) and r["send_errors"] == 0
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
        (m.arbitration_id, bytes(m.data)) for m in robot
    ]
    e = r["timing_error_s"]
    assert e["count"] == len(robot) and 0 <= e["p50"] <= e["p99"] <= e["max"]


def test_jitter_recovers_an_injected_delay(procs, bus, tmp_path, run_ctl_json):
    # CAN FD: its 32-bit Tick names every frame's slot, so a delay of several ticks is unambiguous
    fd_bus = [*bus, "--fd"]
    fw = tmp_path / "fw.toml"
    fw.write_text(LENIENT_FIRMWARE)
    trace = tmp_path / "delayed.log"
    metrics = tmp_path / "emu.json"
    rec = procs.recorder(fd_bus, trace)
    emu = procs.emulator(
        fd_bus,
        "--firmware-params",
        str(fw),
        "--fault",
        "delay_feedback:delay_us=6000,probability=0.25",
        "--seed",
        "3",
        "--metrics",
        str(metrics),
    )
    run_ctl_json(
        "track", *fd_bus, "--duration", "1.5", "--trajectory", "sine:0.001:1", "--timeout", "60", "-q"
    )
    procs.stop(emu)
    assert procs.stop(rec, signal.SIGINT) == 0
    summary = json.loads(metrics.read_text())
    if summary["overruns"] > 0.6 * max(summary["slots"], 1):
        pytest.skip(
            f"the emulator could not hold 1 kHz on this machine ({summary['overruns']} of "
            f"{summary['slots']} slots skipped): no tick clock to measure a delay against"
        )
    r = run_ctl_json("jitter", str(trace), "--plot", str(tmp_path / "jitter.png"))
    fb = r["ids"]["Feedback_N01"]
    hist = fb["local_lateness_histogram"]
    counts, bin_s = hist["counts"], hist["bin_s"]
    lo = int(3e-3 / bin_s)  # above the scheduling jitter of an undelayed frame
    peak = max(range(lo, len(counts) - 1), key=lambda i: counts[i])
    delay = (peak + 0.5) * bin_s
    assert delay == pytest.approx(6e-3, abs=1e-3)
    # about a quarter of the frames sit in that peak
    in_peak = sum(counts[max(lo, peak - 4) : peak + 5])
    assert 0.12 < in_peak / fb["count"] < 0.38
    assert (tmp_path / "jitter.png").stat().st_size > 10_000


def test_identify_from_a_closed_loop_trace(procs, bus, tmp_path, run_ctl_json):
    hidden = tmp_path / "hidden.toml"
    hidden.write_text("beta = 640e6\nC_in = 1.5e-13\nF_c = 6.0\nF_s = 9.6\nC_d = 0.558\n")
    _, trace = _lockstep_run(
        procs,
        bus,
        tmp_path,
        run_ctl_json,
        "id",
        "--params",
        str(hidden),
        "--seed",
        "5",
        duration="0.35",
        trajectory="trapezoid:0.002:0.012:0.5:0.05",
    )
    r = run_ctl_json("identify", str(trace), "--max-ticks", "350", "--seed", "5", "--starts", "2")
    assert r["success"] and r["stopped"] == "optimum" and r["cost"] < 0.2 * r["cost_start"]
    want = {"beta": 640e6, "C_in": 1.5e-13, "F_c": 6.0, "C_d": 0.558}
    for name in ("beta", "F_c", "C_d"):
        assert r["parameters"][name]["estimate"] == pytest.approx(want[name], rel=0.05), name
    # a short closed-loop move says little about leakage: the fit must refuse it, or be right within it
    p = r["parameters"]["C_in"]
    if p["identifiable"]:
        assert p["ci95"][0] <= want["C_in"] <= p["ci95"][1]
    else:
        assert "estimate" not in p and "C_in is not identifiable" in p["reason"]


def test_record_loses_nothing_at_full_bus_load(procs, bus, tmp_path, run_ctl_json):
    """Frames back to back at their exact 1 Mbit/s wire time (100 % bus load), sent by ``replay`` from
    one process and recorded by another: every frame arrives, in order."""
    import can

    from dbc import bits

    n = 6000
    frames, t = [], 0.0
    for i in range(n):
        m = can.Message(
            arbitration_id=0x181 + i % 4,
            data=i.to_bytes(4, "little") + b"\xa5\x5a\x00\xff",
            is_extended_id=False,
            timestamp=t,
        )
        t += bits.frame_bits(m) / 1e6
        frames.append(m)
    src = tmp_path / "full-load.log"
    traces.write_frames(src, frames)
    out = tmp_path / "recorded.blf"
    rec = procs.recorder(bus, out)
    r = run_ctl_json("replay", str(src), *bus, "-q")
    assert r["frames_sent"] == n
    assert procs.stop(rec, signal.SIGINT) == 0
    got = traces.load(out).frames
    assert [int.from_bytes(bytes(m.data[:4]), "little") for m in got] == list(range(n))
