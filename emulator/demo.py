"""``ieha-emu demo``: the whole loop in one command — the README's first command (``./dev demo``).

An emulator (realtime, node 1) runs in this process on the default bus; the robot side runs as separate
processes with the host tools, as a user would start them: ``ieha-ctl record`` captures the bus while
``ieha-ctl track`` plays the joint controller through a 5 mm step and then a 3 mm / 0.5 Hz sine (peak
9.4 mm/s, within the pump-limited 13.9 mm/s of eq. 5 over S_c); then ``ieha-ctl plot`` and
``ieha-ctl jitter`` analyse the trace. The emulator does not import host_tools (dependency direction:
host_tools sits on top); a missing host command is a clear error, not a traceback.

Output in ``--out`` (default ``out/demo``): ``trace.log`` (candump format), ``signals.png``,
``jitter.png``, ``emulator-metrics.json``, ``summary.json``, and a printed summary.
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
import time
from pathlib import Path
from typing import Any

from .buses import BusError, resolve_args

EXIT_RUNTIME = 1
EXIT_USAGE = 2


class DemoError(RuntimeError):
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
    try:
        spec = resolve_args(args)
    except BusError as e:  # a bus option that cannot be used: a usage error, before anything runs
        print(f"ieha-emu demo: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    try:
        return _demo(args, spec)
    except (DemoError, BusError) as e:
        print(f"ieha-emu demo: error: {e}", file=sys.stderr)
        return EXIT_RUNTIME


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
    from firmware_model.device_params import FirmwareParams

    # A shared or slow machine can stall the controller process for tens of ms; with the default 20 ms
    # watchdog such a stall is a COMMAND_TIMEOUT and the demo would end in FAULT. 100 ms keeps the demo
    # about tracking; tests of the watchdog itself use the default.
    fw = FirmwareParams(watchdog_timeout=0.1)
    print("ieha-emu demo: emulator node 1, realtime 1 kHz, watchdog 100 ms (default 20 ms)", flush=True)
    emu_log = io.StringIO()
    with Emulator(spec, nodes=[1], mode="realtime", seed=args.seed, firmware_params=fw, log=emu_log) as emu:
        rec = subprocess.Popen(
            [*ctl, "record", *bargs, "-o", str(trace)],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        try:
            time.sleep(1.0)  # the recorder is listening before the first command
            if rec.poll() is not None:
                raise DemoError(
                    f"ieha-ctl record exited: {(rec.stderr.read().strip().splitlines() or ['?'])[-1]}"
                )
            results = {}
            for name, traj in (("step", "step:0.005"), ("sine", "sine:0.003:0.5")):
                print(f"ieha-emu demo: ieha-ctl track --trajectory {traj} --duration {secs:g}", flush=True)
                p = _run(
                    [
                        *ctl,
                        "track",
                        *bargs,
                        "--node",
                        "1",
                        "--trajectory",
                        traj,
                        "--duration",
                        str(secs),
                        "--json",
                    ],
                    f"ieha-ctl track ({name})",
                    120 + 4 * secs,
                )
                results[name] = _json(p, f"ieha-ctl track ({name})")
            time.sleep(0.2)
        finally:
            for line in emu_log.getvalue().splitlines():
                print(line, file=sys.stderr)
            if rec.poll() is None:
                rec.send_signal(signal.SIGINT)
            try:
                rec.communicate(timeout=20)
            except subprocess.TimeoutExpired:
                rec.kill()
                rec.communicate()
    emu_metrics = emu.metrics()
    (out / "emulator-metrics.json").write_text(json.dumps(emu_metrics, indent=2, default=str) + "\n")
    if not trace.exists():
        raise DemoError(f"ieha-ctl record wrote no {trace}")
    _run([*ctl, "plot", str(trace), "-o", str(out / "signals.png"), "--node", "1"], "ieha-ctl plot", 300)
    pj = _run(
        [*ctl, "jitter", str(trace), "--plot", str(out / "jitter.png"), "--json"], "ieha-ctl jitter", 300
    )
    jitter = _json(pj, "ieha-ctl jitter")
    summary = _summary(results, emu_metrics, jitter)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
    for line in _lines(summary, out):
        print(line)
    return 0


def _summary(results: dict[str, Any], m: dict[str, Any], jitter: dict[str, Any]) -> dict[str, Any]:
    bus = m["buses"][0] if m.get("buses") else {}
    return {
        "tracking": {
            k: {f: r.get(f) for f in ("rms_error_m", "max_error_m", "final_error_m", "missed_feedback")}
            for k, r in results.items()
        },
        "emulator": {
            "ticks": m.get("ticks"),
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
        f"  emulator loop: {e['ticks']} ticks, {e['overruns']} overruns; wake lateness p50 {us(lat, 'p50')}"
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
