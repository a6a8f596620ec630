"""What SIGKILL costs a recording, per format: frames sent at 1 kHz, `ieha-ctl record` killed mid-run.

Prints, per format, the frames sent before the kill, the frames read back, and the loss in ms of traffic
(the budget is host_tools.traces.CHECKPOINT_S = 50 ms plus scheduling). Uses an interface-local
udp_multicast group and a random port.

    python benchmarks/record_kill.py [--formats .log,.blf] [--seconds 1.5] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import tempfile
import time
from pathlib import Path

import can
from _common import PY, group_port, udp_args

from dbc.ids import frame_id
from host_tools import traces

FEEDBACK_1 = frame_id("Feedback", 1)  # the frames sent: node 1's Feedback ID, a counter as payload


def one(fmt: str, seconds: float, tmp: Path) -> dict:
    group, port = group_port(0x15B)
    path = tmp / f"k{fmt}"
    err = tmp / f"k{fmt}.err"
    rec = subprocess.Popen(
        [PY, "-m", "host_tools.cli", "record", *udp_args(group, port), "-o", str(path)],
        stderr=err.open("w"),
        stdout=subprocess.DEVNULL,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    while "recording to" not in err.read_text():
        time.sleep(0.02)
    sent = 0
    with can.Bus(interface="udp_multicast", channel=group, port=port, fd=False) as tx:
        t0 = time.monotonic()
        while time.monotonic() - t0 < seconds:
            data = sent.to_bytes(4, "big") * 2
            tx.send(can.Message(arbitration_id=FEEDBACK_1, is_extended_id=False, data=data))
            sent += 1
            time.sleep(0.001)
        rec.send_signal(signal.SIGKILL)
        rate = sent / (time.monotonic() - t0)
    rec.wait()
    try:
        got = len(traces.load(path).frames)
        error = None
    except traces.TraceError as e:
        got, error = 0, str(e)
    return {
        "format": fmt,
        "sent": sent,
        "read_back": got,
        "lost_ms": (sent - got) / rate * 1e3,
        "error": error,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--formats", default=".log,.asc,.blf,.csv,.trc,.db")
    ap.add_argument("--seconds", type=float, default=1.5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        rows = [one(f, a.seconds, Path(d)) for f in a.formats.split(",")]
    if a.json:
        print(json.dumps(rows))
        return
    budget = getattr(traces, "CHECKPOINT_S", float("nan")) * 1e3
    print(f"{'format':<7} {'sent':>6} {'read':>6} {'lost':>9}  (budget {budget:.0f} ms)")
    for r in rows:
        print(
            f"{r['format']:<7} {r['sent']:>6} {r['read_back']:>6} {r['lost_ms']:>7.0f} ms  {r['error'] or ''}"
        )


if __name__ == "__main__":
    main()
