"""Bad input on the real socket while a lock-step closed loop runs: can-utils' malformed frames, then a
``cangen`` burst of random frames at full rate on vcan0. The loop keeps tracking; the emulator counts what it
rejected and ignored.

Under QEMU TCG a Python reader drains a few hundred frames a second while ``cangen -g 0`` writes tens of
thousands: a flood that never stops starves every Python socket (the kernel drops most frames, SYNCs
included) and no loop can run. So the flood is a burst (``-n``) at full rate in the middle of the loop; frames
the kernel drops for lack of buffer show as missed feedback, never as a crash or a lost loop.

Which ends first, the burst or the 1000-tick loop, depends on the speeds of the machine and of TCG. So the
test does not race them: if the loop gets to tick ~300 while the burst is still on, the controller is held
(SIGSTOP, as a loaded machine would hold it; lock-step waits) until the burst is over, then resumed. The burst
always falls inside the loop, and the loop always has hundreds of ticks left after it.
"""

from __future__ import annotations

import json
import os
import signal
import time

STEP_M = 0.005
FEEDBACK_1 = "181#"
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
    # random IDs, lengths and payloads, no gap; -i: keep going when a queue is full (ENOBUFS)
    flood = guest.spawn(["cangen", "vcan0", "-g", "0", "-I", "r", "-L", "r", "-D", "r", "-i", "-n", "20000"],
                        "cangen")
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
    report(f"cangen burst over at {n_fb} feedback frames; controller "
           + (f"held from {held[0]} until then" if held else "not held"))
    track.wait()
    assert track.popen.returncode == 0, track.stderr[-3000:]
    res = track.json()
    assert res["ok"] and res["ticks"] == 1000
    assert feedbacks() > n_fb + 100, f"held at {held}"  # the loop went on after the burst
    assert res["foreign_frames"] > 0  # the controller saw the burst too, and ignored it
    # the closed loop still tracks the 5 mm step
    assert res["final_error_m"] < 0.1 * STEP_M, res
    time.sleep(1.0)
    assert emu.stop() == 0, emu.stderr[-3000:]
    cd.stop(signal.SIGINT)
    m = json.loads((guest.dir / "emu.json").read_text())
    rx = m["buses"][0]["rx"]
    assert rx.get("rejected.wrong_dlc", 0) >= 1 and rx.get("rejected.crc", 0) >= 1, rx
    assert rx.get("foreign", 0) > 100, rx  # cangen's random IDs, counted and ignored
    assert rx["frames"] > rx.get("command", 0) + rx.get("sync", 0) + 100, rx
    assert rx.get("command", 0) > 0 and rx.get("sync", 0) > 0
