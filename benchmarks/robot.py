"""A whole robot's buses at 1 kHz, and how a bus's cost grows with its nodes.

(a) Realtime robots over udp_multicast (private interface-local groups), ``ieha-emu run --workers auto``
    with one ``ieha-ctl track`` per bus (its joints on a 2 mm / 0.5 Hz sine) and, in the same run,
    ``cyclictest`` (one thread, 1 ms interval, SCHED_OTHER like the emulator): 8 classic buses × 2 joints
    and 4 CAN FD buses × 4 joints. Reported: overruns (skipped slots) per worker and in total, next to
    cyclictest's count of wake-ups later than one period (what a loop that did nothing would have missed).
(b) Compute per tick of the bus-free Engine with one Command per node per tick, for 1, 2, 4, 8, 16 nodes
    on one bus (thread CPU time, medians), next to the batched plant alone (``Plant.step`` of n
    actuators); the least-squares slope of each over n is the cost of one more node.

    .venv/bin/python benchmarks/robot.py [--seconds 10] [--skip-realtime] [--json]

``--json``: one object with ``overruns_total``, ``cyclictest_misses`` (of the classic robot),
``slope_us_per_node``, ``plant_us_per_actuator``, the load (``uptime``) and the details.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
PY = sys.executable
BIN = Path(PY).parent


def uptime() -> str:
    """The 1/5/15-minute load averages (the machine is shared: every figure comes with its load)."""
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def cyclictest_bin() -> str | None:
    path = shutil.which("cyclictest")
    if path is None:
        subprocess.run(["apt-get", "install", "-y", "-q", "rt-tests"], check=False, capture_output=True)
        path = shutil.which("cyclictest")
    return path


def robot(n_buses: int, per_bus: int, fd: bool, seconds: float) -> dict:
    tag = f"{os.getpid() & 0xFFFF:x}:{random.randrange(1, 0xFFFF):x}"
    buses = []
    for b in range(n_buses):
        group, port = f"ff01::1e4a:b{b:x}:{tag}", random.randrange(40000, 60000)
        nodes = list(range(b * per_bus + 1, (b + 1) * per_bus + 1))
        buses.append((group, port, nodes))
    args = [
        "-i",
        "udp_multicast",
        "-c",
        buses[0][0],
        "--bus-kwargs",
        f"port={buses[0][1]}",
        "--nodes",
        ",".join(map(str, buses[0][2])),
    ]
    for group, port, nodes in buses[1:]:
        spec = f"interface=udp_multicast,channel={group},port={port},nodes={';'.join(map(str, nodes))}"
        args += ["--bus", spec + (",fd=true" if fd else "")]
    if fd:
        args.append("--fd")
    with tempfile.TemporaryDirectory() as d:
        m, cj = Path(d) / "m.json", Path(d) / "cyc.json"
        emu = subprocess.Popen(
            [
                str(BIN / "ieha-emu"),
                "run",
                *args,
                "--workers",
                "auto",
                "--duration",
                str(seconds + 8),
                "--metrics",
                str(m),
            ],
            cwd=ROOT,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        while True:  # until slot 0 is agreed: the workers' start-up is not part of the figures
            line = emu.stderr.readline()
            if not line or "workers ready" in line or "ticks in" in line:
                break
        time.sleep(0.5)
        tracks = [
            subprocess.Popen(
                [
                    str(BIN / "ieha-ctl"),
                    "track",
                    "-i",
                    "udp_multicast",
                    "-c",
                    g,
                    "--bus-kwargs",
                    f"port={p}",
                    *(["--fd"] if fd else []),
                    "--nodes",
                    ",".join(map(str, nodes)),
                    "--trajectory",
                    "sine:0.002:0.5",
                    "--duration",
                    str(seconds),
                    "--json",
                ],
                cwd=ROOT,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for g, p, nodes in buses
        ]
        time.sleep(2.0)  # the controllers' start-up (imports, connect)
        cyc_path = cyclictest_bin()
        cyc = None
        if cyc_path:
            cyc = subprocess.Popen(
                [
                    cyc_path,
                    "-q",
                    "-t1",
                    "-i1000",
                    "-D",
                    str(int(seconds - 3)),
                    "-h",
                    "100000",
                    f"--json={cj}",
                ],
                stdout=subprocess.DEVNULL,
                stderr=subprocess.DEVNULL,
            )
        try:
            outs = [t.communicate(timeout=seconds + 180) for t in tracks]
            if cyc is not None:
                cyc.wait(timeout=seconds + 60)
            emu.communicate(timeout=seconds + 120)
        finally:
            for p in (emu, cyc, *tracks):
                if p is not None and p.poll() is None:
                    p.kill()
                    p.wait()
        s = json.loads(m.read_text())
        misses = cycles = None
        if cyc is not None and cj.exists():
            c = json.loads(cj.read_text())["thread"]["0"]
            misses = sum(v for k, v in c["histogram"].items() if int(k) >= 1000)
            cycles = c.get("cycles")
    controllers = []
    for (out, err), (_, _, nodes) in zip(outs, buses, strict=True):
        try:
            t = json.loads(out.strip().splitlines()[-1])
        except (json.JSONDecodeError, IndexError):
            t = {"error": (err or "").strip().splitlines()[-1:]}
        controllers.append(
            {
                "nodes": nodes,
                "rms_error_m": t.get("rms_error_m"),
                "missed_feedback": t.get("missed_feedback"),
                "ok": t.get("ok"),
                "error": t.get("error"),
            }
        )
    return {
        "layout": f"{n_buses} {'FD' if fd else 'classic'} buses x {per_bus} joints",
        "workers": [
            {
                "worker": w["worker"],
                "buses": len(w["buses"]),
                "overruns": w.get("overruns"),
                "slots": w.get("slots"),
                "compute_p99_us": (w.get("compute_us") or {}).get("p99"),
            }
            for w in s["workers"]
        ],
        "overruns_total": s["overruns"],
        "slots_per_worker": s["slots"],
        "cyclictest_misses": misses,
        "cyclictest_cycles": cycles,
        "controllers": controllers,
        "load": uptime(),
    }


def _median_tick_us(fn, ticks: int, repeats: int) -> float:
    out = []
    for _ in range(repeats):
        c0 = time.thread_time()
        fn(ticks)
        out.append((time.thread_time() - c0) / ticks * 1e6)
    return statistics.median(out)


def _cmd(j: int) -> dict:
    return {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 5e-5 * math.sin(j / 50)}


def scaling(counts: tuple[int, ...], ticks: int, repeats: int) -> dict:
    import numpy as np

    from dbc.codec import Codec, E2ESender
    from emulator.engine import Engine
    from firmware_model.plant import Plant
    from firmware_model.plant_params import IEHAParams
    from firmware_model.types import DriveMode

    codec, rows = Codec(), []
    for n in counts:
        nodes = list(range(1, n + 1))
        eng, tx = Engine(nodes), E2ESender()
        cmds = [[codec.encode_si("Command", k, _cmd(j), tx) for k in nodes] for j in range(256)]
        for j in range(60):
            eng.tick(cmds[j])
        state = {"j": 0}

        def run_engine(t: int, eng=eng, cmds=cmds, state=state) -> None:
            j = state["j"]
            for i in range(t):
                eng.tick(cmds[(j + i) & 255])
            state["j"] = j + t

        p = IEHAParams()
        plant = Plant(p, n)
        mode = np.full(n, int(DriveMode.SPOOL_POSITION), dtype=np.int64)
        sp, fx = np.full(n, 5e-5), np.zeros(n)
        plant.step(mode, sp, fx)

        def run_plant(t: int, plant=plant, mode=mode, sp=sp, fx=fx) -> None:
            for _ in range(t):
                plant.step(mode, sp, fx)

        rows.append(
            {
                "nodes": n,
                "engine_us": _median_tick_us(run_engine, ticks, repeats),
                "plant_us": _median_tick_us(run_plant, ticks, repeats),
            }
        )
    x = np.array([r["nodes"] for r in rows], dtype=float)
    slope = float(np.polyfit(x, [r["engine_us"] for r in rows], 1)[0])
    plant_slope = float(np.polyfit(x, [r["plant_us"] for r in rows], 1)[0])
    return {
        "rows": rows,
        "slope_us_per_node": slope,
        "plant_us_per_actuator": plant_slope,
        "ratio": slope / plant_slope if plant_slope > 0 else None,
        "load": uptime(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="controlled seconds of each robot run")
    ap.add_argument("--skip-realtime", action="store_true", help="only (b), the cost per node")
    ap.add_argument("--ticks", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    robots = [] if a.skip_realtime else [robot(8, 2, False, a.seconds), robot(4, 4, True, a.seconds)]
    sc = scaling((1, 2, 4, 8, 16), a.ticks, a.repeats)
    res = {
        "overruns_total": robots[0]["overruns_total"] if robots else None,
        "cyclictest_misses": robots[0]["cyclictest_misses"] if robots else None,
        "slope_us_per_node": sc["slope_us_per_node"],
        "plant_us_per_actuator": sc["plant_us_per_actuator"],
        "robots": robots,
        "scaling": sc,
        "load": uptime(),
    }
    if a.json:
        print(json.dumps(res))
        return 0
    for r in robots:
        per = ", ".join(f"w{w['worker']} ({w['buses']} buses) {w['overruns']}" for w in r["workers"])
        ok = sum(1 for c in r["controllers"] if c["ok"])
        print(
            f"{r['layout']}: overruns {r['overruns_total']} of {r['slots_per_worker']} slots per worker "
            f"[{per}]; cyclictest misses (> 1 period) {r['cyclictest_misses']} of "
            f"{r['cyclictest_cycles']}; controllers ok {ok}/{len(r['controllers'])}; load {r['load']}"
        )
    print(f"{'nodes':>5} {'Engine µs/tick':>15} {'plant µs/tick':>14}")
    for row in sc["rows"]:
        print(f"{row['nodes']:5d} {row['engine_us']:15.1f} {row['plant_us']:14.1f}")
    print(
        f"slope: Engine {sc['slope_us_per_node']:.1f} µs/node, plant {sc['plant_us_per_actuator']:.1f} "
        f"µs/actuator (ratio {sc['ratio']:.2f}); load {sc['load']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
