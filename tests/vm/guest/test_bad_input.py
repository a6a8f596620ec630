"""Bad input on the real socket while a lock-step closed loop runs: can-utils' malformed frames, then a
burst of 20 000 foreign frames (random standard IDs, lengths and payloads; ``canplayer``, 1 ms apart) on
vcan0. The loop keeps tracking; the emulator counts what it rejected, and its kernel acceptance filter (issue
11) keeps every foreign frame out of the process, as candump shows them on the wire.

Which ends first, the burst or the 1000-tick loop, depends on the speeds of the machine and of TCG. So the
test does not race them: if the loop gets to tick ~300 while the burst is still on, the controller is held
(SIGSTOP, as a loaded machine would hold it; lock-step waits) until the burst is over, then resumed. The burst
always falls inside the loop, and the loop always has hundreds of ticks left after it.
"""

from __future__ import annotations

import json
import os
import random
import signal
import time

STEP_M = 0.005
FEEDBACK_1 = "181#"
#: what the emulator hosting node 1 consumes (SYNC, Command_N01, ParamRequest_N01): its kernel filter admits
#: these and node 1's own transmit IDs, nothing else
CONSUMED = {0x080, 0x201, 0x601}
DEVICE_1 = {0x081, 0x181, 0x281, 0x581, 0x701}  # what node 1 sends: track's kernel filter admits these
#: of the loop's 1000 ticks: hold the controller here if the burst is still on (see the module docstring);
#: env IEHA_VM_HOLD_AT lowers it to exercise the hold on a machine where the burst ends first
HOLD_AT_FEEDBACK = int(os.environ.get("IEHA_VM_HOLD_AT", "300"))


def test_cangen_burst_while_the_loop_tracks(guest, report) -> None:
    cd = guest.listen("vcan0", guest.dir / "candump.log")
    emu = guest.emulator(["--mode", "lockstep", "--metrics", guest.dir / "emu.json"])
    # deterministic bad frames first: a Command of the wrong length, a Command with a bad CRC, a foreign ID
    for frame in ("201#0011", "201#FFFFFFFFFFFFFFFF", "7FF#DEADBEEF"):
        r = guest.run(["cansend", "vcan0", frame], f"cansend-{frame[:3]}", timeout=60)
        assert r.popen.returncode == 0, r.stderr
    # --timeout: a held controller (below) sees no feedback while held, for as long as the burst lasts
    track = guest.spawn(["ieha-ctl", "track", "--sync", "--duration", "1.0", "--timeout", "1800",
                         "--feedback-timeout", "3", "--no-progress", "--json"], "track")

    def feedbacks() -> int:
        return (guest.dir / "candump.log").read_text().count(FEEDBACK_1)

    guest.wait_until("the loop to run (50 feedback frames)", lambda: feedbacks() >= 50, watch=[track, emu])
    # 20 000 frames of random standard IDs, lengths and payloads, 1 ms apart: foreign traffic, i.e. none on
    # the IDs node 1 consumes. (cangen -I r also hits SYNC / Command_N01 / ParamRequest_N01, where random
    # payloads are real E2E errors and spoofed SYNCs the firmware rightly reacts to: with the kernel filter
    # every one of them reaches the device, and five bad Commands in a row trip E2E_ERRORS, as they should.
    # Those paths are tested with the deterministic frames above and in tests/emulator.)
    burst = guest.dir / "burst.log"
    burst.write_text(_foreign_burst(20_000))
    flood = guest.spawn(["canplayer", "-t", "-g", "1", "-I", burst], "canplayer")
    held = []

    def burst_over() -> bool:
        if not held and flood.alive() and feedbacks() >= HOLD_AT_FEEDBACK:
            track.popen.send_signal(signal.SIGSTOP)
            held.append(feedbacks())
        return not flood.alive()

    guest.wait_until("the end of the burst", burst_over, watch=[emu, track])
    if held:
        track.popen.send_signal(signal.SIGCONT)
    assert flood.popen.returncode == 0, flood.stderr
    n_fb = feedbacks()
    report(f"burst over at {n_fb} feedback frames; controller "
           + (f"held from {held[0]} until then" if held else "not held"))
    track.wait()
    assert track.popen.returncode == 0, track.stderr[-3000:]
    res = track.json()
    assert res["ok"] and res["ticks"] == 1000
    assert feedbacks() > n_fb + 100, f"held at {held}"  # the loop went on after the burst
    # the closed loop still tracks the 5 mm step
    assert res["final_error_m"] < 0.1 * STEP_M, res
    time.sleep(1.0)
    assert emu.stop() == 0, emu.stderr[-3000:]
    cd.stop(signal.SIGINT)
    on_wire: dict[int, int] = {}
    for line in (guest.dir / "candump.log").read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3 and "#" in parts[2]:
            aid = int(parts[2].split("#")[0], 16)
            on_wire[aid] = on_wire.get(aid, 0) + 1
    assert len(set(on_wire) - CONSUMED) > 100  # the bus did carry the burst
    # the controller's kernel filter passes only node 1's device frames: the burst's frames on those IDs are
    # all the foreign frames it may have seen
    hits = sum(1 for line in burst.read_text().splitlines() if int(line.split()[2][:3], 16) in DEVICE_1)
    assert res["rx_filter"] == "kernel" and res["foreign_frames"] <= hits, (hits, res)
    m = json.loads((guest.dir / "emu.json").read_text())
    bus = m["buses"][0]
    rx = bus["rx"]
    assert bus["rx_filter"] == "kernel", bus
    # the deterministic bad Commands reached the device and were rejected; the foreign 7FF and cangen's
    # random IDs never reached the process at all
    assert rx.get("rejected.wrong_dlc", 0) >= 1 and rx.get("rejected.crc", 0) >= 1, rx
    ignored = {k: v for k, v in rx.items() if k in ("foreign", "other_node", "other_device")}
    assert sum(ignored.values()) == 0, rx
    assert rx.get("command", 0) > 0 and rx.get("sync", 0) > 0


def _foreign_burst(n: int, seed: int = 11) -> str:
    """A candump log of ``n`` frames with random standard IDs outside ``CONSUMED``, random DLC and data."""
    rng = random.Random(seed)
    ids = [i for i in range(0x800) if i not in CONSUMED]
    lines = []
    for k in range(n):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(9))).hex().upper()
        lines.append(f"({k / 1000:.6f}) vcan0 {rng.choice(ids):03X}#{data}")
    return "\n".join(lines) + "\n"
