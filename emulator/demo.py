"""``ieha-emu demo``: the whole loop in one command — the README's first command (``./dev demo``).

An emulator (realtime, node 1) runs in this process on the default bus; the robot side runs as separate
processes with the host tools, as a user would start them: ``ieha-ctl record`` captures the bus while
``ieha-ctl track`` plays the joint controller through a 5 mm step and then a 3 mm / 0.5 Hz sine (peak
9.4 mm/s, within the pump-limited 13.9 mm/s of eq. 5 over S_c); then ``ieha-ctl plot`` and
``ieha-ctl jitter`` analyse the trace. The emulator does not import host_tools (dependency direction:
host_tools sits on top); a missing host command is a clear error, not a traceback.

Order, so that no clock waits on anything: the model kernels are compiled (or loaded from numba's cache)
first; the controller starts only once the emulator ticks and the recorder says it records. At the end the
demo judges itself (:func:`verdict`): a run the machine could not hold (skipped slots, missed feedback, a
controller stall that tripped the watchdog) exits 3 "not meaningful" with the figures; a representative
run that misses the stated expectations (``EXPECT``) exits 1.

Output in ``--out`` (default ``out/demo``): ``trace.log`` (candump format), ``signals.png``,
``jitter.png``, ``emulator-metrics.json``, ``summary.json`` (with the verdict), and a printed summary.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from dbc.errors import IEHAError, UsageError, one_line
from dbc.transport import BusError

from .buses import resolve_args

EXIT_RUNTIME = 1  # an error, or a representative run that missed the expectations
EXIT_USAGE = 2
EXIT_NOT_REPRESENTATIVE = 3  # the machine could not hold the 1 kHz loops: results not meaningful
READY_TIMEOUT = 120.0  # s for the emulator's first tick / the recorder's start line (a loaded machine)

# What a representative run must show (5 mm step, 3 mm / 0.5 Hz sine; default gains). The model itself, in
# lock-step (`track --sync`, no timing noise), settles the step in 0.69 s with no overshoot and tracks the
# sine within 0.3 % RMS of its amplitude; the limits leave room for a realtime run's timing.
EXPECT = {
    "step_settling_s": 1.0,  # 2 % band of the step
    "step_overshoot_pct": 5.0,
    "step_final_error_m": 0.05e-3,
    "sine_rms_of_amplitude": 0.05,  # RMS error / sine amplitude
}
TRAJECTORIES = (("step", "step:0.005"), ("sine", "sine:0.003:0.5"))
SINE_AMPLITUDE = 0.003
# Beyond these the run says more about the machine than about the model. Measured on the shared 2-core
# machine: with 16 % of the emulator's slots skipped (the count includes the start-up of the host tools)
# and 7 % of the controller's ticks skipped / feedback missed, every expectation held with a wide margin;
# with 58 % / 46 % the step took 1.27 s to settle.
MAX_SKIPPED_SHARE = 0.20  # emulator slots skipped over the whole run (overruns / slots)
MAX_CONTROLLER_SHARE = 0.10  # controller ticks skipped, or feedback frames missed, during a trajectory


class DemoError(IEHAError, RuntimeError):
    """One line for the user."""


def host_command() -> list[str]:
    """How to run ``ieha-ctl``: the console script next to this Python, else on PATH."""
    here = Path(sys.executable).parent / "ieha-ctl"
    if here.exists():
        return [str(here)]
    found = shutil.which("ieha-ctl")
    if found:
        return [found]
    raise DemoError("ieha-ctl (the host tools) is not installed: run ./dev demo, or pip install -e . first")


def _run(cmd: list[str], what: str, timeout: float) -> subprocess.CompletedProcess:
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise DemoError(f"{what} did not finish within {timeout:g} s") from None
    except OSError as e:
        raise DemoError(f"{what}: cannot start {cmd[0]}: {e}") from None
    if p.returncode != 0:
        last = (p.stderr.strip().splitlines() or ["(no message)"])[-1]
        if "invalid choice" in last:
            raise DemoError(f"{what}: this ieha-ctl has no such command yet ({last})")
        raise DemoError(f"{what} failed (exit {p.returncode}): {last}")
    return p


def _json(p: subprocess.CompletedProcess, what: str) -> dict[str, Any]:
    for line in reversed(p.stdout.strip().splitlines()):
        if line.startswith("{"):
            try:
                return json.loads(line)
            except ValueError:
                break
    raise DemoError(f"{what} printed no JSON result")


def run_demo(args: argparse.Namespace) -> int:
    """The demo; errors are the family's, reported by ``ieha-emu``'s main (a bus option: exit 2; a step
    that fails, :class:`DemoError` or a :class:`BusError` once running: exit 1)."""
    try:
        spec = resolve_args(args)
    except BusError as e:  # a bus option that cannot be used: a usage error, before anything runs
        raise UsageError(one_line(e)) from None
    return _demo(args, spec)


def _demo(args: argparse.Namespace, spec: Any) -> int:
    from .api import Emulator

    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise DemoError(f"cannot create {out}: {e}") from None
    if spec.network_warning:
        print(f"ieha-emu demo: {spec.network_warning}", flush=True)
    print(f"ieha-emu demo: bus {spec.describe()} ({spec.reason})", flush=True)
    ctl = host_command()
    bargs = spec.cli_args()
    secs = args.seconds
    trace = out / "trace.log"
    # Sanity check before anything runs: the host tools answer --help for every command we need.
    for sub in ("record", "track", "plot", "jitter"):
        _run([*ctl, sub, "--help"], f"ieha-ctl {sub}", 60)
    from firmware_model.firmware_params import FirmwareParams
    from firmware_model.warmup import warmup

    warmup(lambda: print("ieha-emu demo: compiling the model kernels (once, about a minute)…", flush=True))

    # A shared or slow machine can stall the controller process for tens of ms; with the default 20 ms
    # watchdog such a stall is a COMMAND_TIMEOUT and the demo would end in FAULT. 100 ms keeps the demo
    # about tracking; tests of the watchdog itself use the default.
    fw = FirmwareParams(watchdog_timeout=0.1)
    print("ieha-emu demo: emulator node 1, realtime 1 kHz, watchdog 100 ms (default 20 ms)", flush=True)
    emu_log = io.StringIO()
    results: dict[str, Any] = {}
    stalled: str | None = None
    with Emulator(spec, nodes=[1], mode="realtime", seed=args.seed, firmware_params=fw, log=emu_log) as emu:
        t_end = time.monotonic() + READY_TIMEOUT
        while emu.tick == 0:
            if time.monotonic() > t_end:
                raise DemoError(f"the emulator did not tick within {READY_TIMEOUT:g} s (READY_TIMEOUT)")
            time.sleep(0.01)
        print(f"ieha-emu demo: emulator running (tick {emu.tick})", flush=True)
        rec = subprocess.Popen(
            [*ctl, "record", *bargs, "-o", str(trace)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        rec_err: list[str] = []
        try:
            _await_line(rec, rec_err, "recording to", "ieha-ctl record")
            for name, traj in TRAJECTORIES:
                print(f"ieha-emu demo: ieha-ctl track --trajectory {traj} --duration {secs:g}", flush=True)
                cmd = [*ctl, "track", *bargs, "--node", "1", "--trajectory", traj, "--duration", str(secs)]
                what = f"ieha-ctl track ({name})"
                try:
                    p = _run([*cmd, "--json"], what, 120 + 4 * secs)
                except DemoError as e:
                    if "COMMAND_TIMEOUT" not in str(e):
                        raise
                    # the controller went silent for longer than the watchdog: the machine stalled it
                    stalled = f"{what} ended in FAULT COMMAND_TIMEOUT"
                    break
                results[name] = _json(p, what)
            time.sleep(0.2)
        finally:
            for line in emu_log.getvalue().splitlines():
                print(line, file=sys.stderr)
            if rec.poll() is None:
                rec.send_signal(signal.SIGINT)
            try:
                rec.wait(timeout=20)
            except subprocess.TimeoutExpired:
                rec.kill()
                rec.wait()
    emu_metrics = emu.metrics()
    (out / "emulator-metrics.json").write_text(json.dumps(emu_metrics, indent=2, default=str) + "\n")
    if stalled is not None:
        skipped = _share(emu_metrics.get("overruns"), emu_metrics.get("slots"))
        reason = f"{_stall_reason(stalled)} (emulator slots skipped meanwhile: {100 * skipped:.0f} %)"
        summary = {"verdict": {"representative": False, "reasons": [reason]}}
        (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        print(f"ieha-emu demo: NOT MEANINGFUL: {reason}", file=sys.stderr)
        return EXIT_NOT_REPRESENTATIVE
    if not trace.exists():
        raise DemoError(f"ieha-ctl record wrote no {trace}")
    refs = [a for _, traj in TRAJECTORIES for a in ("--reference", traj)]
    _run(
        [*ctl, "plot", str(trace), "-o", str(out / "signals.png"), "--node", "1", *refs], "ieha-ctl plot", 300
    )
    pj = _run(
        [*ctl, "jitter", str(trace), "--plot", str(out / "jitter.png"), "--json"], "ieha-ctl jitter", 300
    )
    jitter = _json(pj, "ieha-ctl jitter")
    summary = _summary(results, emu_metrics, jitter)
    code, verdict_lines = verdict(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    for line in _lines(summary, out) + verdict_lines:
        print(line)
    if code:
        print(f"ieha-emu demo: {verdict_lines[-1].strip()}", file=sys.stderr)
    return code


def _await_line(p: subprocess.Popen, lines: list[str], marker: str, what: str) -> None:
    """Wait until ``p`` prints a stderr line containing ``marker`` (its readiness line), at most
    READY_TIMEOUT; the rest of its stderr keeps being read into ``lines`` (never a full pipe)."""
    seen = threading.Event()

    def pump() -> None:
        assert p.stderr is not None
        for line in p.stderr:
            lines.append(line.rstrip("\n"))
            if marker in line:
                seen.set()

    threading.Thread(target=pump, name=f"{what} stderr", daemon=True).start()
    t_end = time.monotonic() + READY_TIMEOUT
    while not seen.wait(0.05):
        if p.poll() is not None:
            time.sleep(0.1)  # the last lines
            raise DemoError(f"{what} exited: {(lines or ['(no message)'])[-1]}")
        if time.monotonic() > t_end:
            raise DemoError(f"{what} did not start within {READY_TIMEOUT:g} s (READY_TIMEOUT)")


def _stall_reason(what: str) -> str:
    return (
        f"{what}: the controller was stalled longer than the 100 ms watchdog; the machine is too busy "
        "to hold a 1 kHz loop — results not meaningful"
    )


def _share(part: Any, whole: Any) -> float:
    return float(part) / float(whole) if isinstance(part, int | float) and whole else 0.0


def verdict(s: dict[str, Any]) -> tuple[int, list[str]]:
    """(exit code, printed lines) of a summary: first whether the machine held the loops, then ``EXPECT``.

    Adds ``s["verdict"]`` = {representative, passed, reasons, checks}.
    """
    e, tr = s["emulator"], s["tracking"]
    reasons = []
    skipped = _share(e.get("overruns"), e.get("slots"))
    if skipped > MAX_SKIPPED_SHARE:
        reasons.append(
            f"the machine could not hold 1 kHz: {100 * skipped:.0f} % of the emulator's slots skipped "
            f"({e['overruns']} of {e['slots']})"
        )
    for name, r in tr.items():
        ctl = _share(r.get("skipped_ticks"), (r.get("ticks") or 0) + (r.get("skipped_ticks") or 0))
        if ctl > MAX_CONTROLLER_SHARE:
            reasons.append(f"the controller ({name}) skipped {100 * ctl:.0f} % of its 1 ms ticks")
        got = r.get("feedback_frames")
        missed = _share(
            r.get("missed_feedback"), (r.get("missed_feedback") or 0) + got if got else r.get("ticks")
        )
        if missed > MAX_CONTROLLER_SHARE:
            reasons.append(f"the controller ({name}) missed {100 * missed:.0f} % of the feedback frames")
    step, sine = tr.get("step", {}), tr.get("sine", {})
    st = step.get("step") or {}
    checks = [  # (what, measured, limit, shown as)
        ("step settling time (2 %)", st.get("settling_time_s"), EXPECT["step_settling_s"], "s"),
        ("step overshoot", st.get("overshoot_pct"), EXPECT["step_overshoot_pct"], "%"),
        ("step final error", step.get("final_error_m"), EXPECT["step_final_error_m"], "m"),
        (
            "sine RMS error / amplitude",
            _share(sine.get("rms_error_m"), SINE_AMPLITUDE) if "rms_error_m" in sine else None,
            EXPECT["sine_rms_of_amplitude"],
            "",
        ),
    ]

    def fmt(v: Any, unit: str) -> str:
        if not isinstance(v, int | float) or not math.isfinite(v):
            return "n/a"
        return {"s": f"{v * 1e3:.0f} ms", "%": f"{v:.1f} %", "m": f"{v * 1e3:.3f} mm"}.get(unit, f"{v:.3f}")

    lines = ["", "Verdict (expectations of a representative run on this model):"]
    failed = []
    for what, v, limit, unit in checks:
        ok = isinstance(v, int | float) and math.isfinite(v) and v <= limit
        lines.append(f"  {'ok  ' if ok else 'FAIL'} {what}: {fmt(v, unit)} (expected ≤ {fmt(limit, unit)})")
        if not ok:
            failed.append(what)
    lines.append(
        f"  emulator slots skipped {100 * skipped:.1f} % (≤ {100 * MAX_SKIPPED_SHARE:.0f} % for a "
        "representative run)"
    )
    s["verdict"] = {
        "representative": not reasons,
        "passed": not reasons and not failed,
        "reasons": reasons,
        "failed": failed,
        "checks": {w: {"value": v, "limit": lim} for w, v, lim, _ in checks},
    }
    if reasons:
        lines.append("  NOT MEANINGFUL: " + "; ".join(reasons) + " — results not meaningful")
        return EXIT_NOT_REPRESENTATIVE, lines
    if failed:
        lines.append("  FAILED: " + ", ".join(failed) + " outside the expectations")
        return EXIT_RUNTIME, lines
    lines.append("  PASSED: the run was representative and met every expectation")
    return 0, lines


def _summary(results: dict[str, Any], m: dict[str, Any], jitter: dict[str, Any]) -> dict[str, Any]:
    bus = m["buses"][0] if m.get("buses") else {}
    return {
        "tracking": {
            k: {
                **{f: r.get(f) for f in ("rms_error_m", "max_error_m", "final_error_m", "missed_feedback")},
                "ticks": r.get("ticks"),
                "feedback_frames": r.get("feedback_frames"),
                "skipped_ticks": (r.get("loop") or {}).get("skipped_ticks"),
                "step": (r.get("per_node") or {}).get("1", {}).get("step"),
            }
            for k, r in results.items()
        },
        "emulator": {
            "ticks": m.get("ticks"),
            "slots": m.get("slots"),
            "overruns": m.get("overruns"),
            "lateness_us": m.get("lateness_us"),
            "period_error_us": m.get("period_error_us"),
            "bus_load_pct": bus.get("bus_load_pct"),
            "e2e_rejections": m.get("e2e_rejections"),
        },
        "trace": {k: jitter.get(k) for k in ("bus_load", "frames", "duration_s") if k in jitter},
    }


def _lines(s: dict[str, Any], out: Path) -> list[str]:
    def mm(v: Any) -> str:
        return f"{v * 1e3:.3f} mm" if isinstance(v, int | float) and math.isfinite(v) else "n/a"

    def us(d: Any, k: str) -> str:
        v = (d or {}).get(k)
        return f"{v:.0f} µs" if isinstance(v, int | float) else "n/a"

    e = s["emulator"]
    lines = ["", "Virtual IEHA demo — summary"]
    for name, r in s["tracking"].items():
        lines.append(
            f"  {name:5s} tracking error: RMS {mm(r['rms_error_m'])}, max {mm(r['max_error_m'])}, "
            f"final {mm(r['final_error_m'])}, missed feedback {r['missed_feedback']}"
        )
    lat, per = e["lateness_us"], e["period_error_us"]
    lines.append(
        f"  emulator loop: {e['ticks']} ticks, {e['overruns']} of {e['slots']} slots skipped; wake lateness "
        f"p50 {us(lat, 'p50')}"
        f" p99 {us(lat, 'p99')} max {us(lat, 'max')}; period error p99 {us(per, 'p99')}"
    )
    load = e["bus_load_pct"]
    lines.append(
        f"  bus load (emulator's count, exact stuffing at 1 Mbit/s): {load:.1f} %"
        if isinstance(load, int | float)
        else "  bus load: n/a"
    )
    lines.append(
        f"  written: {out / 'trace.log'}, {out / 'signals.png'}, {out / 'jitter.png'}, "
        f"{out / 'summary.json'}, {out / 'emulator-metrics.json'}"
    )
    return lines
