"""Cost of one device tick (``DeviceBatch.tick``) for 1 and 16 nodes, split into plant / sensors / firmware,
plus the codec work of that tick's frames — the figure behind "a Python controller at >= 100x real time"
(<= 10 µs per tick for one node, all included).

    .venv/bin/python benchmarks/device_tick.py [--json] [--nodes 1 16] [--ticks 500] [--repeat 7]
    .venv/bin/python benchmarks/device_tick.py --baseline <git rev>   # before/after, side by side

Every node gets a valid SPOOL_POSITION command every tick (a slow sine within ±0.05 mm, after the 50 boot
ticks), so the firmware runs its full path and the plant moves. Figures are medians over ``--repeat`` runs of
``--ticks`` ticks, in this thread's CPU time (``time.thread_time``: other processes' turns on the shared
machine do not count; only ratios from one run are comparable across runs):

- ``tick_us``: ``DeviceBatch.tick`` as the emulator calls it (inputs -> outputs, plant advanced);
- ``plant_us``: ``Plant.step`` with the arrays the device passes; ``sensors_us``: ``Sensors.measure`` of a
  fresh ``plant.state`` (snapshot included); ``firmware_us``: the firmware of every node on fixed readings
  (a tree with ``DeviceBatch.io``: one compiled batch step after latching the command; an older tree:
  ``Firmware.step`` of every node); ``glue_us`` = tick − plant − sensors − firmware (input checks, output
  dicts, conversions); ``tick_io_us``: ``DeviceBatch.tick_io`` with the command latched in ``io`` (the
  emulator's array path; NaN for a tree without it);
- ``codec_device_us``: what the device side of the emulator does with the codec per tick — ``decode_si`` of
  each node's Command (CRC + alive counter) and ``encode_si`` of its Feedback (every tick), Diagnostics
  (1 in 10) and Heartbeat (1 in 100), amortised; ``codec_host_us``: the controller's side (``encode_si``
  Command, ``decode_si`` Feedback), reported apart;
- ``total_us`` = tick + codec_device (the device side of one emulator tick without bus I/O).

``--baseline REV`` extracts ``firmware_model/`` and ``dbc/`` of that revision (``git archive``) into
``/tmp/ieha-bench-<rev>`` and runs the same measurement on it in worker processes that alternate with
workers on the working tree (``--rounds`` each), so both see the same machine load; it prints the medians side
by side with the ratio before/after. The first run compiles the baseline's numba kernels into its copy.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
from _common import baseline_tree, iehaparams  # noqa: E402  (the script's own folder is on sys.path)

FIGURES = ("tick_us", "plant_us", "sensors_us", "firmware_us", "glue_us", "tick_io_us", "codec_device_us",
           "codec_host_us", "total_us")  # fmt: skip


def _timed(fn, ticks: int, repeat: int) -> float:
    """Median µs per call of ``fn`` over ``repeat`` runs of ``ticks`` calls (thread CPU time)."""
    runs = []
    for _ in range(repeat):
        t0 = time.thread_time()
        for _ in range(ticks):
            fn()
        runs.append((time.thread_time() - t0) / ticks * 1e6)
    return statistics.median(runs)


def measure(n: int, ticks: int, repeat: int) -> dict[str, float]:
    """All figures for a batch of ``n`` nodes (ids 1..n), in this process."""
    import numpy as np

    from dbc import Codec, E2EReceiver, E2ESender
    from firmware_model.device import DeviceBatch, NodeInput
    IEHAParams = iehaparams()

    nodes = list(range(1, n + 1))
    dev = DeviceBatch(nodes, IEHAParams(), seed=1)
    k = [0]

    def inputs() -> dict:
        sp = 5e-5 * math.sin(2 * math.pi * k[0] / 1000.0)
        k[0] += 1
        cmd = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": sp}
        return {nid: NodeInput(command=cmd) for nid in nodes}

    for _ in range(60):  # boot (50 ticks) and enable
        dev.tick(inputs())
    assert all(int(fw.state) == 2 for fw in dev.firmware), "nodes not ENABLED: the benchmark is wrong"
    pre = [inputs() for _ in range(ticks)]
    it = iter(())

    def tick() -> None:
        nonlocal it
        try:
            inp = next(it)
        except StopIteration:
            it = iter(pre)
            inp = next(it)
        dev.tick(inp)

    out: dict[str, float] = {}
    out["tick_us"] = _timed(tick, ticks, repeat)

    plant, sensors = dev.plant, dev.sensors
    mode = np.full(n, 1, dtype=np.int64)
    setp = np.full(n, 2e-5)
    fx = np.zeros(n)
    out["plant_us"] = _timed(lambda: plant.step(mode, setp, fx), ticks, repeat)

    def sample() -> None:
        plant._snapshot = None  # a fresh snapshot, as after each step (both versions cache it here)
        sensors.measure(plant.state)

    out["sensors_us"] = _timed(sample, ticks, repeat)
    fws = dev.firmware
    cmd = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 2e-5}
    rd = (0.05, 1e-3, 2e5, 1e5, 2e-5, 2e-5, 0.01, 5e5)

    if hasattr(dev, "io"):  # the compiled batch: what tick_io runs for the firmware
        fwb = dev._fwb
        fwb.meas[:8] = np.array(rd)[:, None]
        latch = dev.io.cmd

        def firmware() -> None:
            latch[:] = 1
            fwb.step()
    else:

        def firmware() -> None:
            for fw in fws:
                fw.step(cmd, (), (), *rd)

    out["firmware_us"] = _timed(firmware, ticks, repeat)
    out["glue_us"] = out["tick_us"] - out["plant_us"] - out["sensors_us"] - out["firmware_us"]
    out["tick_io_us"] = math.nan
    if hasattr(dev, "io"):
        io = dev.io
        io.mode[:], io.reset[:], io.spool[:], io.has_spool[:] = 1.0, 0.0, 2e-5, 1

        def tick_io() -> None:
            io.cmd[:] = 1
            dev.tick_io()

        out["tick_io_us"] = _timed(tick_io, ticks, repeat)

    # codec: the frames of one tick, device side (emulator) and host side (controller)
    codec = Codec()
    host_tx, dev_tx = E2ESender(), E2ESender()
    rx = {nid: E2EReceiver(max_delta=3) for nid in nodes}
    host_rx = E2EReceiver(max_delta=3)
    cmds = [[codec.encode_si("Command", nid, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-5 * j},
                             e2e=host_tx) for nid in nodes] for j in range(16)]  # fmt: skip
    o = dev.tick(pre[0])
    fb = {nid: {**o[nid].feedback, "Tick": o[nid].tick % 8} for nid in nodes}
    diag = {nid: o[nid].diagnostics for nid in nodes}
    hb = {nid: o[nid].heartbeat for nid in nodes}
    kk = [0]

    def device_codec() -> None:
        j = kk[0]
        kk[0] = j + 1
        row = cmds[j % 16]
        for i, nid in enumerate(nodes):
            codec.decode_si(row[i], rx[nid])
            codec.encode_si("Feedback", nid, fb[nid], dev_tx, saturate=True)
            if (j + nid) % 10 == 0:
                codec.encode_si("Diagnostics", nid, diag[nid], saturate=True)
            if (j + nid) % 100 == 0:
                codec.encode_si("Heartbeat", nid, hb[nid], saturate=True)

    fbs = [[codec.encode_si("Feedback", nid, fb[nid], dev_tx, saturate=True) for nid in nodes]
           for _ in range(16)]  # fmt: skip
    sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 1e-5}

    def host_codec() -> None:
        j = kk[0]
        kk[0] = j + 1
        row = fbs[j % 16]
        for i, nid in enumerate(nodes):
            codec.encode_si("Command", nid, sig, host_tx)
            codec.decode_si(row[i], host_rx)

    out["codec_device_us"] = _timed(device_codec, ticks, repeat)
    res = codec.decode_si(cmds[0][0], None)
    assert type(res).__name__ == "Decoded", res
    out["codec_host_us"] = _timed(host_codec, ticks, repeat)
    out["total_us"] = out["tick_us"] + out["codec_device_us"]
    return out


def run_all(nodes: list[int], ticks: int, repeat: int) -> dict[str, dict[str, float]]:
    return {str(n): measure(n, ticks, repeat) for n in nodes}


def _worker(root: Path, args: argparse.Namespace) -> dict:
    cmd = [sys.executable, str(Path(__file__).resolve()), "--worker", str(root), "--json",
           "--ticks", str(args.ticks), "--repeat", str(args.repeat),
           "--nodes", *map(str, args.nodes)]  # fmt: skip
    res = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise SystemExit(f"worker on {root} failed:\n{res.stderr}")
    return json.loads(res.stdout)


def _baseline_tree(rev: str) -> Path:
    return baseline_tree(rev, ("firmware_model", "dbc"), "ieha-bench")


def _median_of(results: list[dict]) -> dict:
    return {n: {f: statistics.median(r[n][f] for r in results) for f in FIGURES} for n in results[0]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--ticks", type=int, default=500)
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--baseline", metavar="REV", help="git revision to compare against (before/after)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating worker runs per side (--baseline)")
    ap.add_argument("--worker", metavar="ROOT", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    load = os.getloadavg()

    if args.worker:
        sys.path.insert(0, args.worker)
        import firmware_model

        assert Path(firmware_model.__file__).resolve().is_relative_to(Path(args.worker).resolve())
        print(json.dumps(run_all(args.nodes, args.ticks, args.repeat)))
        return 0

    if not args.baseline:
        sys.path.insert(0, str(ROOT))
        res = run_all(args.nodes, args.ticks, args.repeat)
        if args.json:
            print(json.dumps({"loadavg": load, "results": res}, indent=2))
            return 0
        print(f"median CPU µs per tick ({args.repeat} x {args.ticks} ticks); load average {load[0]:.2f}")
        print(f"{'figure':<16}" + "".join(f"{n + ' node' + ('s' if n != '1' else ''):>12}" for n in res))
        for f in FIGURES:
            print(f"{f:<16}" + "".join(f"{res[n][f]:12.1f}" for n in res))
        return 0

    base = _baseline_tree(args.baseline)
    before, after = [], []
    for _ in range(args.rounds):
        before.append(_worker(base, args))
        after.append(_worker(ROOT, args))
    b, a = _median_of(before), _median_of(after)
    load_end = os.getloadavg()
    if args.json:
        print(json.dumps({"baseline": args.baseline, "loadavg_start": load, "loadavg_end": load_end,
                          "before": b, "after": a}, indent=2))  # fmt: skip
        return 0
    print(f"median CPU µs per tick; before = {args.baseline}, after = working tree; {args.rounds} "
          f"alternating rounds x {args.repeat} x {args.ticks} ticks; "
          f"load average {load[0]:.2f} -> {load_end[0]:.2f}")
    for n in b:
        print(f"\n{n} node{'s' if n != '1' else ''}:")
        print(f"  {'figure':<16} {'before':>9} {'after':>9} {'before/after':>13}")
        for f in FIGURES:
            ratio = b[n][f] / a[n][f] if a[n][f] > 0 else math.inf
            print(f"  {f:<16} {b[n][f]:9.1f} {a[n][f]:9.1f} {ratio:12.1f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
