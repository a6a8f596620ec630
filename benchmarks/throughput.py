"""How many frames one emulator process moves, and what a node costs.

1. bus-free Engine (``Engine.tick`` in a loop, no bus): device ticks per second for 1, 4, 16 nodes, as a
   multiple of real time (1 kHz), and frames produced per second;
2. the in-process fast path: ``Emulator(mode="fast")`` on a python-can ``virtual`` bus with a proportional
   position controller in the same process (frames really go through python-can); and the same closed loop
   bus-free (``Emulator(bus=None, mode="fast")``, the controller's Command passed to ``step``, the device's
   frames returned by it): what the loop costs without python-can;
3. lock-step across processes over udp_multicast: a driver process sends SYNC + one Command per node and
   waits for every node's Feedback; the highest tick rate the emulator sustains with no loss (every
   Feedback of every tick arrives, checked) and the frames per second that makes at the emulator (rx + tx);
4. realtime, 1 kHz, 1 and 16 nodes over udp_multicast, with and without the spin: the CPU the loop costs
   (user + system time from wait4, minus a 1 ms run's start-up cost) per node, and the overruns.

    .venv/bin/python benchmarks/throughput.py [--seconds 5] [--json]
    .venv/bin/python benchmarks/throughput.py --baseline <git rev> [--rounds 3]   # before/after, side by side

``--baseline REV`` extracts ``emulator/``, ``dbc/`` and ``firmware_model/`` of that revision (``git archive``)
into ``/tmp/ieha-tp-<rev>`` and runs the in-process figures (1 and 2, plus the bus-free Engine with one
Command per node per tick) and realtime 16 nodes (4) in worker processes that alternate with workers on the
working tree, so both see the same machine load; it prints the medians side by side with the ratio
after/before (speed) or before/after (cost). In-process figures there are CPU time of the thread
(``time.thread_time``), so other processes' turns on the shared machine do not count.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if "--worker" in sys.argv:  # the tree under test goes first on the path (--baseline)
    sys.path.insert(0, sys.argv[sys.argv.index("--worker") + 1])
else:
    sys.path.insert(0, str(ROOT))
CLOCK = time.perf_counter  # wall clock; --baseline workers use thread CPU time

from _common import PY, baseline_tree, emu_run_cmd, iehaparams, wait_cpu  # noqa: E402  (after the path set-up above)
from _common import group_port as _group_port  # noqa: E402


def group_port() -> tuple[str, int]:
    return _group_port(0x7E)


DRIVER = r"""
import json, sys, time, can
from dbc.codec import Codec, E2ESender
group, port, nodes, seconds = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
codec = Codec(); tx = E2ESender()
bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
fb_ids = {0x180 + n for n in range(1, nodes + 1)}
def one(k, timeout):
    for n in range(1, nodes + 1):
        sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 0.0}
        bus.send(codec.encode_si("Command", n, sig, tx))
    bus.send(codec.encode("Sync", 0, {"SyncCounter": k % 65536}))
    seen = set(); end = time.monotonic() + timeout
    while seen != fb_ids:
        m = bus.recv(max(0.0, end - time.monotonic()))
        if m is None:
            return False
        if m.arbitration_id in fb_ids:
            seen.add(m.arbitration_id)
    return True
k = 0
while not one(k, 0.5):  # until the emulator answers
    k += 1
ticks = lost = 0
t0 = time.monotonic()
while time.monotonic() - t0 < seconds:
    k += 1
    if one(k, 1.0):
        ticks += 1
    else:
        lost += 1
wall = time.monotonic() - t0
bus.shutdown()
print(json.dumps({"ticks": ticks, "lost": lost, "wall_s": wall}))
"""


def bus_free(n: int, seconds: float) -> dict:
    from emulator.engine import Engine

    eng = Engine(list(range(1, n + 1)))
    eng.tick([])
    frames = ticks = 0
    t0 = CLOCK()
    while CLOCK() - t0 < seconds:
        frames += len(eng.tick([]))
        ticks += 1
    wall = CLOCK() - t0
    return {
        "nodes": n,
        "ticks_per_s": ticks / wall,
        "x_realtime": ticks / wall / 1000.0,
        "frames_per_s": frames / wall,
        "us_per_tick": 1e6 * wall / ticks,
    }


def bus_free_commanded(n: int, seconds: float) -> dict:
    """``Engine.tick`` with one valid Command per node per tick (encoded beforehand, a slow sine within
    ±0.05 mm after the 50 boot ticks): the receive path (decode, CRC, alive counter, latch) as a controller
    drives it; the controller's own cost is not included."""
    from dbc.codec import Codec, E2ESender
    from emulator.engine import Engine

    nodes = list(range(1, n + 1))
    eng = Engine(nodes)
    codec, tx = Codec(), E2ESender()
    cmds = [
        [codec.encode_si("Command", nid, {"Mode": 1, "FaultReset": 0,
                                          "SpoolPositionSetpoint": 5e-5 * math.sin(j / 50)}, tx)
         for nid in nodes]
        for j in range(256)
    ]  # fmt: skip
    for j in range(60):
        eng.tick(cmds[j])
    assert all(eng.state(nid)["state"] == 2 for nid in nodes), "nodes not ENABLED: the benchmark is wrong"
    ticks = 0
    t0 = CLOCK()
    while CLOCK() - t0 < seconds:
        for j in range(100):
            eng.tick(cmds[(ticks + j) & 255])
        ticks += 100
    wall = CLOCK() - t0
    return {"nodes": n, "us_per_tick": 1e6 * wall / ticks, "x_realtime": ticks / wall / 1000.0}


class _Controller:
    """The in-process proportional position controller of the fast-mode figures: X* = 0.25 (Y* − Y)
    clipped to ±0.25 mm, Y* = the first Feedback's Position + 2 mm."""

    def __init__(self) -> None:
        from dbc.codec import Codec, Decoded, E2EReceiver, E2ESender

        self.codec, self.tx, self.rx, self._decoded = Codec(), E2ESender(), E2EReceiver(3), Decoded
        self.y = self.tgt = None

    def observe(self, m) -> None:
        d = self.codec.decode_si(m, self.rx)
        if isinstance(d, self._decoded) and d.function == "Feedback":
            self.y = d.signals["Position"]
            self.tgt = self.y + 2e-3 if self.tgt is None else self.tgt

    def command(self):
        x = 0.0 if self.y is None else max(-2.5e-4, min(2.5e-4, 0.25 * (self.tgt - self.y)))
        return self.codec.encode_si("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": x},
                                    self.tx)  # fmt: skip

    def result(self, emu, ticks: int, wall: float) -> dict:
        err = abs(emu.state(1)["Y"] - self.tgt) if self.tgt is not None else None
        return {"ticks_per_s": ticks / wall, "x_realtime": ticks / wall / 1000.0, "final_error_m": err,
                "us_per_tick": 1e6 * wall / ticks}  # fmt: skip


def fast_bus_free(seconds: float) -> dict:
    """The closed loop of :func:`fast_virtual` without a bus: ``Emulator(bus=None, mode="fast")``, the
    controller's Command handed to ``step`` and the device's frames taken from its return value."""
    from emulator.api import Emulator

    ctl = _Controller()
    with Emulator(bus=None, mode="fast") as emu:
        cmd: list = []
        emu.step(1)
        ticks = 0
        t0 = CLOCK()
        while CLOCK() - t0 < seconds:
            for m in emu.step(1, cmd):
                ctl.observe(m)
            ticks += 1
            cmd = [ctl.command()]
        wall = CLOCK() - t0
        return ctl.result(emu, ticks, wall)


def fast_virtual(seconds: float) -> dict:
    import can

    from emulator.api import Emulator

    ch = f"tp-{os.getpid()}-{time.monotonic_ns()}"
    ctl = _Controller()
    with Emulator(interface="virtual", channel=ch, mode="fast") as emu:
        bus = can.Bus(interface="virtual", channel=ch)
        emu.step(1)
        ticks = 0
        t0 = CLOCK()
        while CLOCK() - t0 < seconds:
            emu.step(1)
            ticks += 1
            while (m := bus.recv(0)) is not None:
                ctl.observe(m)
            bus.send(ctl.command())
        wall = CLOCK() - t0
        bus.shutdown()
        return ctl.result(emu, ticks, wall)


def lockstep_udp(n: int, seconds: float) -> dict:
    group, port = group_port()
    emu = subprocess.Popen(
        emu_run_cmd(group, port, n, "--mode", "lockstep"),
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        d = subprocess.run(
            [PY, "-c", DRIVER, group, str(port), str(n), str(seconds)],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=seconds + 120,
        )
        lines = d.stdout.strip().splitlines()
        if d.returncode != 0 or not lines:
            return {"nodes": n, "error": (d.stderr.strip().splitlines() or ["driver printed nothing"])[-1]}
        r = json.loads(lines[-1])
    finally:
        emu.terminate()
        emu.wait(10)
    rate = r["ticks"] / r["wall_s"]
    # per tick at the emulator: rx n commands + 1 SYNC; tx n Feedback (+ diagnostics/heartbeat on schedule)
    frames_per_tick = (n + 1) + n * (1 + 0.1 + 0.01)
    return {"nodes": n, "ticks_per_s": rate, "frames_per_s": rate * frames_per_tick, "lost_ticks": r["lost"]}


def realtime_cpu(n: int, seconds: float, spin: bool = True, root: Path = ROOT) -> dict:
    """CPU of the realtime loop alone: the process's user+system time minus that of a run of 1 ms (the
    start-up: imports, model and codec set-up), per second of loop and per node."""

    def run(duration: float) -> tuple[float, float, dict]:
        group, port = group_port()
        mfile = Path(f"/tmp/ieha-tp-{os.getpid()}-{n}-{random.randrange(1 << 30)}.json")
        cmd = emu_run_cmd(group, port, n, "--duration", str(duration), "--metrics", str(mfile))
        if not spin:
            cmd.append("--no-spin")
        p = subprocess.Popen(cmd, cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            cpu = wait_cpu(p)
        finally:
            if p.poll() is None:
                p.kill()
        m = json.loads(mfile.read_text())
        mfile.unlink()
        return cpu, m["elapsed_s"], m

    startup, _, _ = run(0.001)
    cpu, elapsed, m = run(seconds)
    loop_pct = 100 * max(0.0, cpu - startup) / elapsed
    return {
        "nodes": n,
        "spin": spin,
        "loop_cpu_pct_of_core": loop_pct,
        "loop_cpu_pct_per_node": loop_pct / n,
        "startup_cpu_s": startup,
        "overruns": m["overruns"],
        "slots": m["slots"],
        "compute_us_p50": m["compute_us"]["p50"],
        "frames_out_per_s": m["frames_out"] / m["elapsed_s"],
    }


def plant_batch(n: int, seconds: float) -> dict:
    """The batched plant alone (``Plant.step`` of n actuators, spool setpoints moving), what the Engine's
    tick at n nodes is compared with (issue 11: the glue around the plant should cost little)."""
    import numpy as np

    from firmware_model.plant import Plant
    IEHAParams = iehaparams()
    from firmware_model.types import DriveMode

    plant = Plant(IEHAParams(), n)
    mode = np.full(n, int(DriveMode.SPOOL_POSITION), dtype=np.int64)
    fx = np.zeros(n)
    sps = [np.full(n, 5e-5 * math.sin(j / 50)) for j in range(256)]
    plant.step(mode, sps[0], fx)
    ticks = 0
    t0 = CLOCK()
    while CLOCK() - t0 < seconds:
        for j in range(100):
            plant.step(mode, sps[(ticks + j) & 255], fx)
        ticks += 100
    return {"actuators": n, "us_per_tick": 1e6 * (CLOCK() - t0) / ticks}


def inproc(seconds: float) -> dict:
    """The in-process figures (no other process involved)."""
    return {
        "plant16": plant_batch(16, seconds / 2),
        "bus_free": [bus_free(n, seconds / 2) for n in (1, 4, 16)],
        "bus_free_commanded": [bus_free_commanded(n, seconds / 2) for n in (1, 16)],
        "fast_bus_free_1_node": fast_bus_free(seconds / 2),
        "fast_virtual_1_node": fast_virtual(seconds / 2),
    }


def _baseline_tree(rev: str) -> Path:
    return baseline_tree(rev, ("emulator", "firmware_model", "dbc"), "ieha-tp")


def _worker(root: Path, seconds: float) -> dict:
    cmd = [PY, str(Path(__file__).resolve()), "--worker", str(root), "--seconds", str(seconds)]
    res = subprocess.run(cmd, capture_output=True, text=True, check=False, cwd=root)
    if res.returncode != 0:
        raise SystemExit(f"worker on {root} failed:\n{res.stderr}")
    return json.loads(res.stdout.strip().splitlines()[-1])


# (label, key path, unit, True if higher is better)
_ROWS = [
    ("bus-free Engine, 1 node, no input", ("bus_free", 0, "us_per_tick"), "µs/tick", False),
    ("bus-free Engine, 16 nodes, no input", ("bus_free", 2, "us_per_tick"), "µs/tick", False),
    ("bus-free Engine, 1 node, 1 Command/tick", ("bus_free_commanded", 0, "us_per_tick"), "µs/tick", False),
    ("bus-free Engine, 16 nodes, 16 Commands/tick", ("bus_free_commanded", 1, "us_per_tick"), "µs/tick",
     False),
    ("fast mode bus-free + controller, 1 node", ("fast_bus_free_1_node", "x_realtime"), "x real time", True),
    ("fast mode virtual bus + controller, 1 node", ("fast_virtual_1_node", "x_realtime"), "x real time",
     True),
    ("batched plant alone, 16 actuators", ("plant16", "us_per_tick"), "µs/tick", False),
    ("realtime 16 nodes: compute p50", ("realtime16", "compute_us_p50"), "µs/tick", False),
    ("realtime 16 nodes: loop CPU", ("realtime16", "loop_cpu_pct_of_core"), "% of a core", False),
    ("realtime 16 nodes: overruns", ("realtime16", "overruns"), "slots", False),
]  # fmt: skip


def _get(d: dict, path: tuple) -> float:
    for k in path:
        d = d[k]
    return float(d)


def baseline(rev: str, seconds: float, rounds: int, as_json: bool) -> int:
    base = _baseline_tree(rev)
    load = os.getloadavg()
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    for _ in range(rounds):
        for side, root in (("before", base), ("after", ROOT)):
            r = _worker(root, seconds)
            r["realtime16"] = realtime_cpu(16, seconds, True, root)
            runs[side].append(r)
    load_end = os.getloadavg()
    table = []
    for label, path, unit, higher in _ROWS:
        b = statistics.median(_get(r, path) for r in runs["before"])
        a = statistics.median(_get(r, path) for r in runs["after"])
        gain = (a / b if higher else b / a) if (a and b) else math.nan
        table.append({"figure": label, "unit": unit, "before": b, "after": a, "gain": gain})
    if as_json:
        print(json.dumps({"baseline": rev, "rounds": rounds, "loadavg_start": load, "loadavg_end": load_end,
                          "table": table, "runs": runs}))  # fmt: skip
        return 0
    print(f"before = {rev}, after = working tree; medians of {rounds} alternating rounds; in-process "
          f"figures in thread CPU time; load average {load[0]:.2f} -> {load_end[0]:.2f}")  # fmt: skip
    print(f"{'figure':<46} {'unit':<12} {'before':>9} {'after':>9} {'gain':>7}")
    for t in table:
        print(f"{t['figure']:<46} {t['unit']:<12} {t['before']:9.1f} {t['after']:9.1f} {t['gain']:6.2f}x")
    by = {t["figure"]: t for t in table}
    eng, plant = by["bus-free Engine, 16 nodes, 16 Commands/tick"], by["batched plant alone, 16 actuators"]
    print(f"Engine tick at 16 nodes / batched plant alone: before {eng['before'] / plant['before']:.2f}, "
          f"after {eng['after'] / plant['after']:.2f}")  # fmt: skip
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--baseline", metavar="REV", help="git revision to compare against (before/after)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating worker runs per side (--baseline)")
    ap.add_argument("--worker", metavar="ROOT", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.worker:
        global CLOCK
        CLOCK = time.thread_time
        print(json.dumps(inproc(a.seconds)))
        return 0
    if a.baseline:
        return baseline(a.baseline, a.seconds, a.rounds, a.json)
    out = {
        **inproc(a.seconds),
        "lockstep_udp": [lockstep_udp(n, a.seconds) for n in (1, 16)],
        "realtime": [realtime_cpu(n, a.seconds, spin) for n in (1, 16) for spin in (True, False)],
    }
    if a.json:
        print(json.dumps(out))
        return 0
    for r in out["bus_free"]:
        print(
            f"bus-free Engine, {r['nodes']:2d} nodes: {r['us_per_tick']:.0f} µs/tick = "
            f"{r['x_realtime']:.1f}x "
            f"real time, {r['frames_per_s']:.0f} frames/s"
        )
    for r in out["bus_free_commanded"]:
        print(
            f"bus-free Engine, {r['nodes']:2d} nodes, one Command per node per tick: {r['us_per_tick']:.0f} "
            f"µs/tick = {r['x_realtime']:.1f}x real time"
        )
    f = out["fast_bus_free_1_node"]
    print(f"fast mode bus-free with an in-process controller, 1 node: {f['x_realtime']:.1f}x real time")
    f = out["fast_virtual_1_node"]
    print(
        f"fast mode on a virtual bus with an in-process controller, 1 node: {f['x_realtime']:.1f}x real time"
    )
    for r in out["lockstep_udp"]:
        if "error" in r:
            print(f"lockstep over udp_multicast, {r['nodes']:2d} nodes: failed: {r['error']}")
            continue
        print(
            f"lockstep over udp_multicast, {r['nodes']:2d} nodes: {r['ticks_per_s']:.0f} ticks/s, "
            f"{r['frames_per_s']:.0f} frames/s at the emulator, {r['lost_ticks']} ticks with a feedback lost"
        )
    for r in out["realtime"]:
        print(
            f"realtime 1 kHz, {r['nodes']:2d} nodes, {'sleep+spin' if r['spin'] else 'sleep only'}: loop "
            f"{r['loop_cpu_pct_of_core']:.0f} % of a core = {r['loop_cpu_pct_per_node']:.1f} % per node, "
            f"compute p50 {r['compute_us_p50']:.0f} µs/tick, {r['overruns']} overruns of {r['slots']} slots, "
            f"{r['frames_out_per_s']:.0f} frames/s sent"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
