"""Our CLIs over real SocketCAN, together with can-utils and cantools.

One lock-step scenario runs once for the module (``ieha-emu run`` on the default bus + ``ieha-ctl track
--sync`` + two ``ieha-ctl record`` + ``candump -L``) and the tests inspect it: the default bus is vcan0, the
loop tracks, every recorder holds every frame, ``ieha-ctl verify`` finds the recorded traces bit-exact,
``cantools decode`` reads candump's log with our DBC, and ``canplayer`` replaying the log's robot-side frames
into a fresh emulator reproduces its feedback bit for bit. Realtime mode and the CAN FD profile run on their
own. TCG makes the guest ~20-50x slower than the host: assertions are about behaviour, never timing.
"""

from __future__ import annotations

import json
import signal
import time
from pathlib import Path
from types import SimpleNamespace

import can
import pytest

ROOT = Path(__file__).resolve().parents[3]
DBC = ROOT / "dbc" / "ieha.dbc"
SYNC, FEEDBACK_1, COMMAND_1, PARAMREQ_1, PARAMRESP_1, HEARTBEAT_1 = 0x080, 0x181, 0x201, 0x601, 0x581, 0x701
ROBOT_SIDE = {SYNC, COMMAND_1, PARAMREQ_1}
STEP_M = 0.005  # ieha-ctl track's default trajectory: step:0.005
#: start-up under TCG; a lock-step feedback is waited for long enough that only a lost frame can miss it
TRACK_WAIT = ["--timeout", "240", "--feedback-timeout", "120", "--no-progress"]


def _track(guest, name: str, *args: str, log: Path | None = None):
    cmd = ["ieha-ctl", "track", *args, *TRACK_WAIT, "--json"]
    if log is not None:
        cmd += ["--log", str(log)]
    return guest.run(cmd, name)


@pytest.fixture(scope="module")
def lockstep(module_guest) -> SimpleNamespace:
    g = module_guest
    d = g.dir
    cd = g.listen("vcan0", d / "candump.log")
    before = g.receivers("vcan0")
    emu = g.spawn(["ieha-emu", "run", "--mode", "lockstep", "--seed", "0", "--metrics", d / "emu.json"],
                  "emu")
    recs = [g.spawn(["ieha-ctl", "record", "-o", d / f"rec.{ext}", "--no-progress"], f"record-{ext}")
            for ext in ("log", "blf")]
    # every process has its socket open before the first SYNC: otherwise a recorder could miss frames
    g.wait_until("emulator and recorders on vcan0", lambda: g.receivers("vcan0") >= before + 3
                 and all("recording to" in r.stderr for r in recs), watch=[emu, *recs])
    track = _track(g, "track", "--sync", "--duration", "0.5", log=d / "track.log")
    time.sleep(2.0)  # recorders and candump drain what is still queued in their sockets
    rec_rc = [r.stop(signal.SIGINT) for r in recs]
    emu_rc = emu.stop(signal.SIGINT)
    cd.stop(signal.SIGINT)
    metrics = json.loads((d / "emu.json").read_text()) if (d / "emu.json").exists() else None
    return SimpleNamespace(dir=d, guest=g, track=track, emu=emu, emu_rc=emu_rc, recs=recs, rec_rc=rec_rc,
                           metrics=metrics, frames=g.candump_frames(d / "candump.log"))


def _by_id(frames) -> dict[int, list[str]]:
    out: dict[int, list[str]] = {}
    for i, data in frames:
        out.setdefault(i, []).append(data)
    return out


def _count(frames, can_id: int) -> int:
    return sum(1 for f in frames if f[0] == can_id)


def test_lockstep_loop_on_the_default_bus_vcan0(lockstep) -> None:
    assert "socketcan channel vcan0" in lockstep.emu.stderr and "/sys/class/net/vcan0 exists" in \
        lockstep.emu.stderr, lockstep.emu.stderr
    t = lockstep.track
    assert t.popen.returncode == 0, t.stderr[-3000:]
    res = t.json()
    assert res["ok"] and res["mode"] == "sync" and res["nodes"] == [1]
    assert "socketcan channel vcan0" in res["bus"]
    assert res["ticks"] == 500 and res["missed_feedback"] == 0
    assert res["e2e_rejections"]["total"] == 0
    # the 5 mm step is tracked: deterministic in lock-step, so this bound does not depend on the machine
    assert res["max_error_m"] == pytest.approx(STEP_M, rel=1e-6)
    assert res["final_error_m"] < 0.1 * STEP_M


def test_lockstep_emulator_counted_exactly_what_was_on_the_wire(lockstep) -> None:
    assert lockstep.emu_rc == 0, lockstep.emu.stderr[-3000:]
    m = lockstep.metrics
    assert m is not None and m["mode"] == "lockstep"
    bus = m["buses"][0]
    assert bus["bus"]["interface"] == "socketcan" and bus["bus"]["channel"] == "vcan0"
    frames = lockstep.frames
    assert bus["rx"].get("sync", 0) == _count(frames, SYNC) == m["ticks"]
    # lock-step latches a Command at the next SYNC: one sent after the last SYNC is still pending at exit
    last_sync = max(k for k, f in enumerate(frames) if f[0] == SYNC)
    pending = sum(1 for f in frames[last_sync:] if f[0] == COMMAND_1)
    assert bus["rx"].get("command", 0) == _count(frames, COMMAND_1) - pending > 0
    assert bus["tx"].get("Feedback", 0) == _count(frames, FEEDBACK_1) > 0
    assert m["e2e_rejections"] == {} or sum(m["e2e_rejections"].values()) == 0
    # SocketCAN does not loop our own frames back to our socket (udp_multicast does)
    assert bus["rx"].get("own_echo", 0) == 0


def test_record_log_and_blf_hold_every_frame(lockstep) -> None:
    assert lockstep.rec_rc == [0, 0], [r.stderr[-2000:] for r in lockstep.recs]
    ref = _by_id([(i, data) for i, _, data in lockstep.frames])
    assert sum(map(len, ref.values())) > 1000
    for ext in ("log", "blf"):
        with can.LogReader(str(lockstep.dir / f"rec.{ext}")) as reader:
            got = _by_id([(m.arbitration_id, bytes(m.data).hex().upper()) for m in reader
                          if not m.is_error_frame])
        # per ID in the same order; across IDs of different senders the order may differ between two
        # receivers on an SMP kernel (vcan delivers from each sender's CPU), so it is not compared
        assert got == ref, f"rec.{ext}: " + ", ".join(
            f"0x{i:03X}: {len(got.get(i, []))} vs candump {len(ref.get(i, []))}" for i in sorted(ref))


TRACES = ("rec.blf", "rec.log", "track.log")


@pytest.fixture(scope="module")
def inspections(lockstep) -> dict:
    """``ieha-ctl verify`` of the three traces and ``cantools decode`` of candump's log, all started at
    once (each is minutes of CPU under TCG; the guest has two)."""
    g = lockstep.guest
    procs = {t: g.spawn(["ieha-ctl", "verify", lockstep.dir / t, "--json", "--no-progress"], f"verify-{t}")
             for t in TRACES}
    procs["decode"] = g.spawn(["python", "-m", "cantools", "decode", DBC], "cantools-decode",
                              stdin=lockstep.dir / "candump.log")
    for p in procs.values():
        p.wait()
    return procs


@pytest.mark.parametrize("trace", TRACES)
def test_verify_traces_recorded_on_vcan0_are_bit_exact(lockstep, inspections, trace: str) -> None:
    v = inspections[trace]
    assert v.popen.returncode == 0, v.stderr[-3000:]
    res = v.json()
    assert res["match"] and res["bit_exact"] and res["differing_frames"] == 0
    assert res["identical_frames"] >= _count(lockstep.frames, FEEDBACK_1)


def test_cantools_decodes_the_candump_log_with_our_dbc(lockstep, inspections) -> None:
    dec = inspections["decode"]
    assert dec.popen.returncode == 0, dec.stderr[-2000:]
    out = dec.stdout
    assert out.count("Feedback_N01(") == _count(lockstep.frames, FEEDBACK_1)
    assert out.count("Command_N01(") == _count(lockstep.frames, COMMAND_1)
    assert out.count("SYNC(") == _count(lockstep.frames, SYNC)
    for sig in ("Position:", "PressureA:", "SpoolPositionSetpoint:", "Mode: SPOOL_POSITION",
                "State: ENABLED"):
        assert sig in out, sig
    assert "Unknown frame" not in out


def test_canplayer_replay_reproduces_the_feedback(lockstep, guest) -> None:
    """Only the robot side's frames (SYNC, Command, ParamRequest) replayed by canplayer into a fresh
    lock-step emulator with the same seed: the device answers with the same Feedback, bit for bit."""
    src = (lockstep.dir / "candump.log").read_text().splitlines()
    robot = [ln for ln in src if ln.startswith("(") and int(ln.split()[2].split("#")[0], 16) in ROBOT_SIDE]
    replay = guest.dir / "robot-side.log"
    replay.write_text("\n".join(robot) + "\n")
    expected = [f for f in lockstep.frames if f[0] == FEEDBACK_1]
    cd = guest.listen("vcan0", guest.dir / "replay-candump.log")
    emu = guest.emulator(["--mode", "lockstep", "--seed", "0", "--metrics", guest.dir / "emu.json"])
    play = guest.run(["canplayer", "-I", replay], "canplayer")
    assert play.popen.returncode == 0, play.stderr
    guest.wait_until("the replayed feedback",
                     lambda: _count(guest.candump_frames(guest.dir / "replay-candump.log"), FEEDBACK_1)
                     >= len(expected), watch=[emu])
    time.sleep(1.0)
    assert emu.stop() == 0, emu.stderr[-2000:]
    cd.stop()
    got = [f for f in guest.candump_frames(guest.dir / "replay-candump.log") if f[0] == FEEDBACK_1]
    assert got == expected


def test_realtime_loop_answers_can_utils_and_ieha_ctl(guest) -> None:
    with can.Bus(interface="socketcan", channel="vcan0") as bus:
        emu = guest.emulator(["--metrics", guest.dir / "emu.json"])  # realtime is the default mode
        # realtime: the device publishes on its own; the first frame means the loop runs
        t_end = time.monotonic() + 300
        while True:
            msg = bus.recv(timeout=1.0)
            if msg is not None and msg.arbitration_id in (FEEDBACK_1, HEARTBEAT_1):
                break
            assert emu.alive() and time.monotonic() < t_end, f"no frame from the emulator\n{emu.stderr}"
        # cansend from can-utils: WRITE WatchdogTimeout = 1000 ms (ParamIndex 1, float32 LE) -> one
        # ParamResponse. Under TCG the controller's command stream stutters for longer than the default
        # 20 ms watchdog (COMMAND_TIMEOUT is then the right answer); 1 s keeps this about behaviour.
        send = guest.run(["cansend", "vcan0", f"{PARAMREQ_1:03X}#0101000000007A44"], "cansend", timeout=60)
        assert send.popen.returncode == 0, send.stderr
        t_end = time.monotonic() + 120
        resp = None
        while resp is None and time.monotonic() < t_end:
            msg = bus.recv(timeout=1.0)
            if msg is not None and msg.arbitration_id == PARAMRESP_1:
                resp = msg
        assert resp is not None, "no ParamResponse to cansend's ParamRequest"
        # dbc/ieha.dbc: ParamIndex 0|8, ParamAccess 8|1, ParamStatus 16|8 (0 OK), ParamValue 32|32 float LE
        assert bytes(resp.data).hex().upper() == "0101000000007A44", resp
    track = _track(guest, "track", "--duration", "3")
    assert track.popen.returncode == 0, track.stderr[-3000:]
    res = track.json()
    assert res["mode"] == "free-running" and res["ok"]
    node = res["per_node"]["1"]
    assert node["feedback_frames"] > 0
    # the loop is closed: the joint moved towards the 5 mm step (how far depends on the machine's speed)
    assert res["final_error_m"] < res["max_error_m"]
    assert emu.stop() == 0, emu.stderr[-3000:]
    m = json.loads((guest.dir / "emu.json").read_text())
    assert m["mode"] == "realtime"
    bus_m = m["buses"][0]
    assert bus_m["bus"]["channel"] == "vcan0"
    assert bus_m["rx"].get("command", 0) > 0 and bus_m["rx"].get("param_request", 0) == 1
    assert bus_m["tx"].get("ParamResponse", 0) == 1 and bus_m["tx"].get("Feedback", 0) > 0
    # a slow machine shows as skipped, counted slots, never as drift: slots = executed + skipped
    assert m["slots"] == m["ticks"] + m["overruns"]


def test_canfd_profile_on_vcan1(guest) -> None:
    fd_bus = ["-i", "socketcan", "-c", "vcan1", "--fd"]
    cd = guest.listen("vcan1", guest.dir / "candump-fd.log")
    emu = guest.emulator([*fd_bus, "--mode", "lockstep", "--metrics", guest.dir / "emu.json"])
    track = _track(guest, "track-fd", *fd_bus, "--sync", "--duration", "0.2")
    assert track.popen.returncode == 0, track.stderr[-3000:]
    res = track.json()
    assert res["ok"] and res["missed_feedback"] == 0 and res["ticks"] == 200
    time.sleep(1.0)
    assert emu.stop() == 0, emu.stderr[-3000:]
    cd.stop()
    m = json.loads((guest.dir / "emu.json").read_text())
    assert m["buses"][0]["bus"]["fd"] is True and m["buses"][0]["bus"]["channel"] == "vcan1"
    frames = guest.candump_frames(guest.dir / "candump-fd.log")
    fb = [f for f in frames if f[0] == FEEDBACK_1]
    assert len(fb) == m["buses"][0]["tx"]["Feedback"] > 0
    # candump -L writes FD frames as ID##<flags><data>; the FD Feedback is longer than a classic frame
    assert all(sep == "##" and len(data) - 1 > 16 for _, sep, data in fb), fb[:3]
