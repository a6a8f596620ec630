"""The CiA 301 profile (``ieha-emu run --profile canopen``) on real vcan0, in raw bytes with can-utils.

Boot-up, heartbeat states, an SDO upload of 0x1000, an SDO abort for a write to a read-only object, and NMT
start/stop, as ``cansend`` sends and ``candump`` sees them. Realtime mode: the device ticks by itself (TCG
skips most 1 kHz slots; heartbeats come every 100 device ticks), so every wait is on what candump saw."""

from __future__ import annotations

import signal

HB, SDO_RX, SDO_TX, NMT = 0x701, 0x601, 0x581, 0x000


def test_canopen_profile_in_raw_bytes(guest, report) -> None:
    log = guest.dir / "candump-canopen.log"
    cd = guest.listen("vcan0", log)
    emu = guest.emulator(["--profile", "canopen"], "emu-canopen")

    def frames(aid: int) -> list[str]:
        return [data for i, _sep, data in guest.candump_frames(log) if i == aid]

    guest.wait_until("the boot-up message 701#00", lambda: "00" in frames(HB), watch=[emu])
    guest.wait_until("a PRE-OPERATIONAL heartbeat 701#7F", lambda: "7F" in frames(HB), watch=[emu])

    def send(frame: str) -> None:
        r = guest.run(["cansend", "vcan0", frame], f"cansend-{frame.replace('#', '-')}", timeout=60)
        assert r.popen.returncode == 0, r.stderr

    send(f"{SDO_RX:03X}#4000100000000000")  # SDO upload of 0x1000:00 (device type)
    guest.wait_until("the SDO answer on 581", lambda: len(frames(SDO_TX)) >= 1, watch=[emu])
    assert frames(SDO_TX)[0] == "4300100000000000"  # expedited, 4 bytes, 0x1000:00 = 0
    send(f"{SDO_RX:03X}#2300100001000000")  # download to the read-only 0x1000
    guest.wait_until("the SDO abort on 581", lambda: len(frames(SDO_TX)) >= 2, watch=[emu])
    assert frames(SDO_TX)[1] == "8000100002000106"  # abort 0x06010002: attempt to write a read-only object
    send(f"{NMT:03X}#0101")  # NMT start node 1
    guest.wait_until("an OPERATIONAL heartbeat 701#05", lambda: "05" in frames(HB), watch=[emu])
    send(f"{NMT:03X}#0201")  # NMT stop node 1
    guest.wait_until("a STOPPED heartbeat 701#04", lambda: "04" in frames(HB), watch=[emu])
    report(f"canopen on vcan0: {len(frames(HB))} heartbeats, SDO answers {frames(SDO_TX)}")
    assert emu.stop(signal.SIGINT) == 0, emu.stderr[-3000:]
    cd.stop(signal.SIGINT)
    # the heartbeat states came in the order NMT drove them
    states = [s for s in frames(HB) if s in ("00", "7F", "05", "04")]
    firsts = [states.index(s) for s in ("00", "7F", "05", "04")]
    assert firsts == sorted(firsts), states
