"""A realtime closed loop under a flood of foreign frames, side by side with the same loop in quiet.

For each case one run of ``--seconds`` (default 10): ``ieha-emu run`` (realtime 1 kHz, nodes 1-2,
udp_multicast on a private interface-local group) and ``ieha-ctl track`` on node 1 (2 mm / 0.5 Hz sine,
free-running at 1 kHz), while another process sends foreign frames (random standard IDs that neither the
hosted nodes nor the controller consume: what other devices on a shared bus send) at 4 000 frames/s, and
as fast as that process can. Reported per case: the emulator's compute p99 and overruns, the frames its
filter dropped before decoding and the kernel dropped for its socket, and the controller's rms error,
missed feedback and node 1's state at the end.

    .venv/bin/python benchmarks/flood.py [--seconds 10] [--rate 4000] [--json]

``--json``: one object with ``compute_p99_us_quiet``, ``compute_p99_us_flood`` (at ``--rate``),
``compute_p99_us_flood_max``, ``state_end``, ``rms_error_m``, ``missed_feedback`` (of the ``--rate`` flood
case), the load (``uptime``) and every case under ``cases``.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
BIN = Path(PY).parent

FLOODER = r"""
import random, sys, time, can
from dbc.ids import controller_rx_ids, device_rx_ids, device_tx_ids
group, port, rate, seconds = sys.argv[1], int(sys.argv[2]), float(sys.argv[3]), float(sys.argv[4])
bus = can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
taken = device_rx_ids([1, 2]) | device_tx_ids([1, 2]) | controller_rx_ids([1, 2])
ids = [i for i in range(0x800) if i not in taken]
rng = random.Random(7)
msgs = [can.Message(arbitration_id=rng.choice(ids), data=bytes(rng.randrange(256) for _ in range(8)),
                    is_extended_id=False) for _ in range(4096)]
n = 0
t0 = time.monotonic()
end = t0 + seconds
while True:
    now = time.monotonic()
    if now >= end:
        break
    if rate > 0:
        due = int((now - t0) * rate)
        if n >= due:
            time.sleep(min(0.001, (n + 1) / rate - (now - t0)))
            continue
        burst = due - n
    else:
        burst = 64
    for _ in range(burst):
        bus.send(msgs[n & 4095])
        n += 1
print(n / (time.monotonic() - t0), flush=True)
bus.shutdown()
"""


def uptime() -> str:
    """The 1/5/15-minute load averages (the machine is shared: every figure comes with its load)."""
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def case(flood_rate: float | None, seconds: float) -> dict:
    """flood_rate None: quiet; 0: as fast as the sender can; else frames/s."""
    group = f"ff01::1e4a:f1:{os.getpid() & 0xFFFF:x}:{random.randrange(1, 0xFFFF):x}"
    port = random.randrange(40000, 60000)
    bus = ["-i", "udp_multicast", "-c", group, "--bus-kwargs", f"port={port}"]
    with tempfile.TemporaryDirectory() as d:
        m = Path(d) / "m.json"
        emu = subprocess.Popen(
            [str(BIN / "ieha-emu"), "run", *bus, "--nodes", "1-2", "--duration", str(seconds + 6),
             "--metrics", str(m), "-q"],
            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        )  # fmt: skip
        time.sleep(3.0)  # start-up
        trk = subprocess.Popen(
            [str(BIN / "ieha-ctl"), "track", *bus, "--node", "1", "--trajectory", "sine:0.002:0.5",
             "--duration", str(seconds), "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
            text=True,
        )  # fmt: skip
        fl = None
        if flood_rate is not None:
            time.sleep(1.0)  # the controller's connect; then the flood for the whole controlled time
            fl = subprocess.Popen(
                [PY, "-c", FLOODER, group, str(port), str(flood_rate), str(seconds)],
                cwd=ROOT, stdout=subprocess.PIPE, text=True,
            )  # fmt: skip
        try:
            out, err = trk.communicate(timeout=seconds + 120)
            sent_rate = float(fl.communicate(timeout=60)[0].strip() or "nan") if fl is not None else 0.0
            emu.communicate(timeout=seconds + 60)
        finally:
            for p in (emu, trk, fl):
                if p is not None and p.poll() is None:
                    p.kill()
                    p.wait()
        s = json.loads(m.read_text())
    try:
        t = json.loads(out.strip().splitlines()[-1])
    except (json.JSONDecodeError, IndexError):
        t = {"error": (err or "").strip().splitlines()[-1:] or ["no output"]}
    b = s["buses"][0]
    per = (t.get("per_node") or {}).get("1", {}) if isinstance(t.get("per_node"), dict) else {}
    return {
        "flood": "quiet" if flood_rate is None else ("max" if flood_rate == 0 else f"{flood_rate:g}/s"),
        "flood_sent_per_s": sent_rate,
        "compute_us": s["compute_us"],
        "overruns": s["overruns"],
        "slots": s["slots"],
        "emu_rx": b["rx"],
        "commands_received": b["rx"].get("command", 0),
        "rms_error_m": t.get("rms_error_m"),
        "missed_feedback": t.get("missed_feedback"),
        # track disables the node when it ends: DISABLED there means it stayed ENABLED (no fault) until then
        "state_end": f"FAULT {t['fault'].get('name', '')}".strip()
        if t.get("fault")
        else (per.get("final_state") or t.get("error")),
        "track_filtered": t.get("filtered_frames"),
        "track_skipped": (t.get("loop") or {}).get("skipped_ticks"),
        "track_error": t.get("error"),
        "load": uptime(),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--rate", type=float, default=4000.0, help="flood frames/s of the paced case")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    cases = [case(None, a.seconds), case(a.rate, a.seconds), case(0.0, a.seconds)]
    q, f, fm = cases
    res = {
        "compute_p99_us_quiet": q["compute_us"]["p99"],
        "compute_p99_us_flood": f["compute_us"]["p99"],
        "compute_p99_us_flood_max": fm["compute_us"]["p99"],
        "state_end": f["state_end"],
        "rms_error_m": f["rms_error_m"],
        "missed_feedback": f["missed_feedback"],
        "load": uptime(),
        "cases": cases,
    }
    if a.json:
        print(json.dumps(res))
        return 0
    print(f"{'case':>10} {'sent/s':>8} {'compute p50/p99/p99.9 µs':>26} {'overruns':>9} {'filtered':>9} "
          f"{'k.drop':>7} {'cmds':>6} {'rms µm':>7} {'missed':>6} {'state':>8}  load")  # fmt: skip
    for c in cases:
        cu, rx = c["compute_us"], c["emu_rx"]
        rms = c["rms_error_m"]
        print(
            f"{c['flood']:>10} {c['flood_sent_per_s']:8.0f} "
            f"{cu['p50']:8.0f}/{cu['p99']:.0f}/{cu['p99.9']:.0f}".ljust(46)
            + f" {c['overruns']:9d} {rx.get('filtered', 0):9d} {rx.get('kernel_dropped', 0):7d} "
            f"{c['commands_received']:6d} {(rms * 1e6 if rms is not None else float('nan')):7.1f} "
            f"{c['missed_feedback'] if c['missed_feedback'] is not None else '-':>6} "
            f"{c['state_end'] or '-':>8}  {c['load']}"
        )
    ratio = f["compute_us"]["p99"] / q["compute_us"]["p99"]
    print(f"compute p99 under the {a.rate:g}/s flood / quiet: {ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
