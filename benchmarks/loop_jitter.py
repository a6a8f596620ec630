"""Realtime loop timing of the emulator, side by side with cyclictest and python-can's send_periodic.

For each node count (1, 4, 16) one run of ``--seconds`` (default 60) starts, all at the same time on the
same machine: ``ieha-emu run`` (realtime, udp_multicast on a private interface-local group), ``cyclictest``
(Debian rt-tests; one thread, same 1 ms interval, SCHED_OTHER like the emulator unless ``--rt``), a process
sending one frame every 1 ms with python-can's ``bus.send_periodic`` on the same bus, and a receiver process
that takes kernel receive timestamps (SO_TIMESTAMPNS, python-can's udp_multicast) of node 1's Feedback and
of the periodic frame and reports their period error |Δt − 1 ms|.

Lateness = wake time − deadline (emulator: its own metrics; cyclictest: its latency histogram).

    .venv/bin/python benchmarks/loop_jitter.py [--seconds 60] [--nodes 1,4,16] [--rt] [--json]

With ``--json`` one JSON object: ``emulator_p99_late_us``, ``cyclictest_p99_late_us``,
``emulator_p99_period_err_us``, ``send_periodic_p99_period_err_us`` (the 1-node run), ``overruns_16_nodes``,
ratios, and every run under ``runs``. cyclictest is installed with ``apt-get install rt-tests`` if missing.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from _common import PY, emu_run_cmd, group_port, wait_cpu

ROOT = Path(__file__).resolve().parents[1]

RECEIVER = r"""
import json, sys, time, can, numpy as np
from dbc.ids import frame_id
group, port, seconds, out = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), sys.argv[4]
periodic_id = int(sys.argv[5])
bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
FEEDBACK_1 = frame_id("Feedback", 1)
ts = {FEEDBACK_1: [], periodic_id: []}
print("ready", flush=True)
end = time.monotonic() + seconds
while time.monotonic() < end:
    m = bus.recv(0.2)
    if m is not None and m.arbitration_id in ts:
        ts[m.arbitration_id].append(m.timestamp)
bus.shutdown()
def stats(t):
    d = np.abs(np.diff(np.asarray(t)) - 1e-3) * 1e6
    if d.size == 0:
        return None
    return {"n": int(d.size + 1), "p50": float(np.percentile(d, 50)), "p99": float(np.percentile(d, 99)),
            "p99.9": float(np.percentile(d, 99.9)), "max": float(d.max())}
json.dump({"emulator": stats(ts[FEEDBACK_1]), "send_periodic": stats(ts[periodic_id])}, open(out, "w"))
"""

#: the send_periodic reference frame: an ID outside the protocol (dbc.ids.classify gives None)
PERIODIC_ID = 0x7F0

PERIODIC = r"""
import sys, time, can
group, port, seconds, periodic_id = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
task = bus.send_periodic(can.Message(arbitration_id=periodic_id, data=bytes(8), is_extended_id=False), 0.001)
time.sleep(seconds)
task.stop()
bus.shutdown()
"""


def cyclictest_bin() -> str:
    path = shutil.which("cyclictest")
    if path:
        return path
    print("cyclictest missing: apt-get install -y rt-tests", file=sys.stderr)
    subprocess.run(["apt-get", "install", "-y", "-q", "rt-tests"], check=False, capture_output=True)
    path = shutil.which("cyclictest")
    if not path:
        raise SystemExit("cyclictest (Debian rt-tests) is not available")
    return path


def hist_percentile(hist: dict[str, int], q: float) -> float:
    items = sorted((int(k), v) for k, v in hist.items())
    total = sum(v for _, v in items)
    rank = q / 100 * total
    acc = 0
    for k, v in items:
        acc += v
        if acc >= rank:
            return float(k)
    return float(items[-1][0]) if items else float("nan")


def proc_cpu(pid: int) -> float:
    """User + system CPU seconds of a running process so far (/proc/PID/stat fields 14, 15)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return float("nan")
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one_run(n: int, seconds: float, rt: bool, tmp: Path, extra: list[str] | None = None) -> dict:
    group, port = group_port(0x1B, n)
    out_rx, out_emu, out_cyc = tmp / f"rx{n}.json", tmp / f"emu{n}.json", tmp / f"cyc{n}.json"
    rx = subprocess.Popen(
        [PY, "-c", RECEIVER, group, str(port), str(seconds + 12), str(out_rx), str(PERIODIC_ID)],
        stdout=subprocess.PIPE,
        text=True,
    )
    assert rx.stdout is not None and rx.stdout.readline().strip() == "ready"
    emu_cmd = emu_run_cmd(group, port, n, "--duration", str(seconds), "--metrics", str(out_emu))
    if rt:
        emu_cmd.append("--rt")
    emu_cmd += extra or []
    emu = subprocess.Popen(emu_cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    time.sleep(4.0)  # the emulator's start-up (imports, model compile cache) before the timed part
    cyc_cmd = [
        cyclictest_bin(),
        "-q",
        "-t1",
        "-i1000",
        "-D",
        str(int(seconds - 4)),
        "-h",
        "100000",
        f"--json={out_cyc}",
    ]
    if rt:
        cyc_cmd += ["-p", "80", "-m"]
    cyc = subprocess.Popen(cyc_cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    per = subprocess.Popen([PY, "-c", PERIODIC, group, str(port), str(seconds - 4), str(PERIODIC_ID)])
    try:
        cpu0, t0 = proc_cpu(emu.pid), time.monotonic()
        wait_cpu(cyc, 60)  # cyclictest ends a moment before the emulator: the CPU window is the loop's
        cpu1, t1 = proc_cpu(emu.pid), time.monotonic()
        wait_cpu(emu, seconds + 120)
        wait_cpu(per, 60)
        rx.wait(timeout=seconds + 60)
    finally:
        for p in (emu, cyc, per, rx):
            if p.poll() is None:
                p.kill()
                p.wait()
    m = json.loads(out_emu.read_text())
    c = json.loads(out_cyc.read_text())
    hist = c["thread"]["0"]["histogram"]
    r = json.loads(out_rx.read_text())
    return {
        "nodes": n,
        "seconds": seconds,
        "emulator": {
            "late_us": m["lateness_us"],
            "period_error_us_own": m["period_error_us"],
            "compute_us": m["compute_us"],
            "overruns": m["overruns"],
            "ticks": m["ticks"],
            "slots": m["slots"],
            "rt": m.get("rt"),
            "loop_cpu_pct": 100 * (cpu1 - cpu0) / (t1 - t0),
        },
        "cyclictest": {
            "p50_us": hist_percentile(hist, 50),
            "p99_us": hist_percentile(hist, 99),
            "p99.9_us": hist_percentile(hist, 99.9),
            "max_us": c["thread"]["0"].get("max"),
            "cycles": c["thread"]["0"].get("cycles"),
        },
        "receiver_period_error_us": r,
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--nodes", default="1,4,16")
    ap.add_argument("--rt", action="store_true", help="emulator --rt and cyclictest -p 80 -m")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--emu-args", default="", help="extra ieha-emu run options, e.g. '--tx-phase-us 0'")
    a = ap.parse_args()
    if a.seconds < 6:
        ap.error("--seconds must be >= 6 (4 s of start-up are not timed)")
    runs = {}
    with tempfile.TemporaryDirectory() as d:
        for n in (int(x) for x in a.nodes.split(",")):
            runs[str(n)] = one_run(n, a.seconds, a.rt, Path(d), a.emu_args.split())
            if not a.json:
                _print(runs[str(n)])
    first = runs[min(runs, key=int)]
    e, c, rx = first["emulator"], first["cyclictest"], first["receiver_period_error_us"]
    out = {
        "emulator_p99_late_us": e["late_us"]["p99"],
        "cyclictest_p99_late_us": c["p99_us"],
        "emulator_p99_period_err_us": (rx["emulator"] or {}).get("p99"),
        "send_periodic_p99_period_err_us": (rx["send_periodic"] or {}).get("p99"),
        "overruns_16_nodes": runs["16"]["emulator"]["overruns"] if "16" in runs else None,
        "late_ratio_emulator_vs_cyclictest": e["late_us"]["p99"] / c["p99_us"] if c["p99_us"] else None,
        "period_err_ratio_emulator_vs_send_periodic": ((rx["emulator"] or {}).get("p99") or float("nan"))
        / ((rx["send_periodic"] or {}).get("p99") or float("nan")),
        "seconds": a.seconds,
        "rt": a.rt,
        "emu_args": a.emu_args,
        "runs": runs,
    }
    if a.json:
        print(json.dumps(out))
    else:
        print(json.dumps({k: v for k, v in out.items() if k != "runs"}, indent=2))
    return 0


def _print(r: dict) -> None:
    e, c, rx = r["emulator"], r["cyclictest"], r["receiver_period_error_us"]
    pe = rx["emulator"] or {}
    ps = rx["send_periodic"] or {}
    print(
        f"{r['nodes']:2d} nodes, {r['seconds']:g} s: lateness p50/p99/max  emulator "
        f"{e['late_us']['p50']:.0f}/{e['late_us']['p99']:.0f}/{e['late_us']['max']:.0f} µs  cyclictest "
        f"{c['p50_us']:.0f}/{c['p99_us']:.0f}/{c['max_us']} µs | receiver period error p99: emulator "
        f"{pe.get('p99', float('nan')):.0f} µs, send_periodic {ps.get('p99', float('nan')):.0f} µs | "
        f"overruns {e['overruns']} of {e['slots']} slots | emulator loop CPU "
        f"{e['loop_cpu_pct']:.0f} % of a core",
        flush=True,
    )


if __name__ == "__main__":
    sys.exit(main())
