"""The kernel acceptance filter on real vcan0 (issue 11): a ``cangen`` flood of random IDs while a lock-step
closed loop runs; the emulator's socket gets only the IDs its nodes consume (SYNC, Command and ParamRequest
of node 1) and its own transmit IDs (anyone else's frame there is counted as a duplicate node / spoofer),
so its receive counters show no foreign frame at all, and the loop keeps tracking.

Written for the VM (tests/vm runs it inside the guest); not run on a host without vcan.
"""

from __future__ import annotations

import json
import signal

STEP_M = 0.005
FEEDBACK_1 = "181#"
CONSUMED = {0x080, 0x201, 0x601}


def test_kernel_filter_keeps_a_cangen_flood_out_of_the_emulator(guest) -> None:
    cd = guest.listen("vcan0", guest.dir / "candump-filter.log")
    emu = guest.emulator(["--mode", "lockstep", "--metrics", guest.dir / "emu-filter.json"])
    track = guest.spawn(["ieha-ctl", "track", "--sync", "--duration", "1.0", "--timeout", "240",
                         "--feedback-timeout", "3", "--no-progress", "--json"], "track-filter")  # fmt: skip

    def feedbacks() -> int:
        return (guest.dir / "candump-filter.log").read_text().count(FEEDBACK_1)

    guest.wait_until("the loop to run (50 feedback frames)", lambda: feedbacks() >= 50, watch=[track, emu])
    # random IDs only (-I r), a burst at full rate; -i: keep going when a queue is full (ENOBUFS)
    flood = guest.run(["cangen", "vcan0", "-g", "0", "-I", "r", "-L", "8", "-D", "r", "-i", "-n", "20000"],
                      "cangen-filter", timeout=300)  # fmt: skip
    assert flood.popen.returncode == 0, flood.stderr
    track.wait()
    assert track.popen.returncode == 0, track.stderr[-3000:]
    res = track.json()
    assert emu.stop() == 0, emu.stderr[-3000:]
    cd.stop(signal.SIGINT)
    on_wire: dict[int, int] = {}
    for line in (guest.dir / "candump-filter.log").read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3 and "#" in parts[2]:
            aid = int(parts[2].split("#")[0], 16)
            on_wire[aid] = on_wire.get(aid, 0) + 1
    assert len(set(on_wire) - CONSUMED) > 100  # the bus did carry the flood
    assert res["ok"] and res["rx_filter"] == "kernel"
    # the controller's kernel filter passes only node 1's device frames; of those track ignores only
    # ParamResponse_N01 (0x581): random frames there are all the foreign frames it may have seen
    assert res["foreign_frames"] <= on_wire.get(0x581, 0)
    m = json.loads((guest.dir / "emu-filter.json").read_text())
    b = m["buses"][0]
    rx = b["rx"]
    assert b["rx_filter"] == "kernel"
    # what reached the emulator: SYNC and Commands (and a random frame that hit one of its IDs)
    ignored = {k: v for k, v in rx.items() if k in ("foreign", "other_node", "other_device")}
    assert sum(ignored.values()) == 0, rx
    assert rx.get("sync", 0) > 0 and rx.get("command", 0) > 0
