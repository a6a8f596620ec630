"""Across processes over udp_multicast (each test on its own interface-local group and port): the emulator
as a user starts it (``python -m emulator run``) and a minimal controller in the test process."""

from __future__ import annotations

import json
import signal
import time

import can
import pytest

from emulator.replay import replay_commands

from .conftest import ROOT, emu_run
from .helpers import PositionLaw

pytestmark = pytest.mark.e2e


def open_bus(group, port):
    return can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)


def wait_for_feedback(bus, ctl, node=1, timeout=30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = bus.recv(0.2)
        if m is not None and ctl.observe(m) is not None and ctl.client.history[node]:
            return
    raise AssertionError("no feedback from the emulator")


def test_realtime_closed_loop_tracks_a_step_then_sigterm(procs, udp_bus_args, tmp_path):
    args, group, port = udp_bus_args
    metrics = tmp_path / "m.json"
    bus = open_bus(group, port)
    try:
        emu = procs(emu_run(*args, "--nodes", "1", "--metrics", str(metrics)))
        ctl = PositionLaw()
        wait_for_feedback(bus, ctl)
        first_line = emu.stderr.readline()
        assert first_line.startswith("ieha-emu: bus udp_multicast channel " + group)
        t_end = time.monotonic() + 2.5
        stepped = False
        n_fb = 0
        while time.monotonic() < t_end:
            m = bus.recv(0.05)
            if m is None or ctl.observe(m) is None:
                continue
            n_fb += 1
            if n_fb == 200 and not stepped:
                ctl.target[1] += 3e-3
                stepped = True
            bus.send(ctl.command(1))
        assert stepped
        err = abs(ctl.position[1] - ctl.target[1])
        assert err < 3e-4, f"tracking error {err * 1e3:.3f} mm after the step"
        t0 = time.monotonic()
        emu.send_signal(signal.SIGTERM)
        emu.wait(timeout=10)
        exit_s = time.monotonic() - t0
    finally:
        bus.shutdown()
    assert emu.returncode == 0
    s = json.loads(metrics.read_text())
    assert s["stop_latency_ms"] is not None and s["stop_latency_ms"] < 100  # measured inside the process
    assert exit_s < 5  # interpreter teardown included; generous for a loaded machine
    b = s["buses"][0]
    assert b["rx"]["command"] > 500 and b["tx"]["Feedback"] > 1000
    assert s["lateness_us"]["n"] == s["ticks"] and s["ticks"] + s["overruns"] == s["slots"]


def test_realtime_tick_count_and_drift(procs, udp_bus_args, tmp_path):
    """3 s of wall time = 3000 slots (executed + skipped), whatever the load, and no drift: the wake time
    minus the slot's nominal time stays put from the start of the run to its end (medians, so that a loaded
    machine's tails do not decide); the receiver sees every tick's Feedback on the same grid."""
    import numpy as np

    args, group, port = udp_bus_args
    metrics, csv = tmp_path / "m.json", tmp_path / "t.csv"
    bus = open_bus(group, port)
    try:
        emu = procs(emu_run(*args, "--duration", "3", "--metrics", str(metrics), "--csv", str(csv)))
        stamps = []
        end = time.monotonic() + 40
        while emu.poll() is None and time.monotonic() < end:
            m = bus.recv(0.1)
            if m is not None and m.arbitration_id == 0x181:
                stamps.append(m.timestamp)
        while (m := bus.recv(0.2)) is not None:
            if m.arbitration_id == 0x181:
                stamps.append(m.timestamp)
    finally:
        bus.shutdown()
    assert emu.returncode == 0, emu.stderr.read()
    s = json.loads(metrics.read_text())
    assert s["slots"] == 3000 and s["ticks"] + s["overruns"] == 3000
    rows = np.loadtxt(csv, delimiter=",", skiprows=1, dtype=np.int64)
    assert len(rows) == s["ticks"]
    slot, wake = rows[:, 0], rows[:, 2]
    off = wake - slot * 1_000_000  # ns; constant up to lateness when deadlines are absolute
    q = len(off) // 5
    # relative scheduling would drift by the lateness of every tick (≥ 50 µs × 3000 = 150 ms here);
    # absolute deadlines keep the offset within what the load does to the median lateness
    assert abs(np.median(off[-q:]) - np.median(off[:q])) < 5_000_000
    assert len(stamps) >= 0.95 * s["ticks"]  # loopback may lose a few datagrams under load, not more
    if len(stamps) == s["ticks"]:  # one Feedback per tick, in order: the receiver's view of the same grid
        roff = np.asarray(stamps) - slot * 1e-3
        assert abs(np.median(roff[-q:]) - np.median(roff[:q])) < 5e-3


def test_lockstep_across_processes_replays_bit_exactly_in_process(procs, udp_bus_args):
    """The controller is the time master (SYNC k, command, wait for feedback k): the trace it saw,
    replayed bus-free into an Engine, gives the same feedback payloads bit for bit."""
    args, group, port = udp_bus_args
    bus = open_bus(group, port)
    sent, fb = [], []
    try:
        procs(emu_run(*args, "--mode", "lockstep", "--seed", "11"))
        ctl = PositionLaw()
        # Handshake: SYNCs until one is answered. The emulator was not listening for the first few (lost);
        # every SYNC it did see produced exactly one Feedback, so after a quiet moment the number of
        # Feedback frames received says how many of the last handshake SYNCs it processed.
        end = time.monotonic() + 60
        hand = []
        while not fb and time.monotonic() < end:
            s = ctl.sync_frame()
            bus.send(s)
            hand.append(s)
            t = time.monotonic() + 0.2
            while time.monotonic() < t:
                m = bus.recv(0.05)
                if m is not None and m.arbitration_id == 0x181:
                    fb.append(bytes(m.data))
                    ctl.observe(m)
        assert fb, "emulator did not answer SYNC"
        while (m := bus.recv(1.0)) is not None:  # late answers to earlier handshake SYNCs
            if m.arbitration_id == 0x181:
                fb.append(bytes(m.data))
                ctl.observe(m)
        sent = hand[len(hand) - len(fb) :]
        for k in range(300):
            if k == 100:
                ctl.target[1] += 2e-3
            for m in (ctl.command(1), ctl.sync_frame()):
                bus.send(m)
                sent.append(m)
            deadline = time.monotonic() + 5
            while True:
                m = bus.recv(max(0.0, deadline - time.monotonic()))
                assert m is not None, f"no feedback for tick {k + 1}"
                if m.arbitration_id == 0x181:
                    fb.append(bytes(m.data))
                    ctl.observe(m)
                    break
    finally:
        bus.shutdown()
    res = replay_commands(sent, nodes=[1], seed=11)
    assert res.n_ticks == len(fb)
    assert [bytes(m.data) for m in res.of(0x180)] == fb
    assert abs(ctl.position[1] - ctl.target[1]) < 3e-4


def test_garbage_on_the_bus_does_not_disturb_a_closed_loop(procs, udp_bus_args, tmp_path):
    """Random CAN frames (all IDs, DLCs, remote/extended) and datagrams that are no CAN frame at all, on the
    emulator's socket, while a closed loop runs: it keeps tracking and the emulator counts what it dropped."""
    import random
    import socket
    import threading

    args, group, port = udp_bus_args
    metrics = tmp_path / "m.json"
    bus = open_bus(group, port)
    junk = open_bus(group, port)
    raw = socket.socket(socket.AF_INET6, socket.SOCK_DGRAM)
    stop = threading.Event()
    rnd = random.Random(3)
    sent = [0]

    def fuzz():
        while not stop.is_set():
            if rnd.random() < 0.2:
                raw.sendto(bytes(rnd.randrange(256) for _ in range(rnd.randrange(1, 40))), (group, port))
            else:
                ext = rnd.random() < 0.1
                aid = rnd.choice([rnd.randrange(0x800), 0x080, 0x201, 0x601, 0x181])
                n = rnd.randrange(0, 9)
                junk.send(
                    can.Message(
                        arbitration_id=aid | (0x1000 if ext else 0),
                        is_extended_id=ext,
                        data=bytes(rnd.randrange(256) for _ in range(n)),
                        is_remote_frame=rnd.random() < 0.05,
                        check=False,
                    )
                )
            sent[0] += 1
            time.sleep(0.002)

    fuzzer = threading.Thread(target=fuzz, daemon=True)
    try:
        emu = procs(emu_run(*args, "--metrics", str(metrics)))
        ctl = PositionLaw()
        wait_for_feedback(bus, ctl)
        fuzzer.start()
        n_fb = 0
        t_end = time.monotonic() + 2.5
        # run for 2.5 s *and* until enough happened (a loaded machine slows the fuzzer and the device's
        # clock): 400 junk frames, 1 s of device feedback after the step; the guard only catches a hang
        t_guard = time.monotonic() + 300
        while (time.monotonic() < t_end or sent[0] < 400 or n_fb < 1200) and time.monotonic() < t_guard:
            try:
                m = bus.recv(0.05)
            except can.CanOperationError:  # the controller's socket gets the garbage datagrams too
                continue
            if m is None or ctl.observe(m) is None:
                continue
            n_fb += 1
            if n_fb == 200:
                ctl.target[1] += 3e-3
            bus.send(ctl.command(1))
        stop.set()
        fuzzer.join(2)
        emu.send_signal(signal.SIGTERM)
        emu.wait(timeout=10)
    finally:
        stop.set()
        bus.shutdown()
        junk.shutdown()
        raw.close()
    assert n_fb > 200 and abs(ctl.position[1] - ctl.target[1]) < 3e-4
    assert emu.returncode == 0
    s = json.loads(metrics.read_text())
    b = s["buses"][0]
    dropped = b["bus_events"].get("rx.undecodable", 0)
    ignored = sum(v for k, v in b["rx"].items() if k.startswith("rejected") or k in ("foreign", "other_node"))
    assert dropped > 10 and ignored > 50 and sent[0] > 300
    assert b["bus_events"].get("bus.lost", 0) == 0  # garbage is not a lost bus


def test_two_buses_in_one_process_and_per_tick_csv(procs, tmp_path):
    """--bus adds a second bus with its own nodes; --csv writes one row per tick."""
    from .conftest import udp_args, unique_udp

    (g1, p1), (g2, p2) = unique_udp(), unique_udp()
    csv = tmp_path / "ticks.csv"
    metrics = tmp_path / "m.json"
    a, b = open_bus(g1, p1), open_bus(g2, p2)
    try:
        second = f"interface=udp_multicast,channel={g2},port={p2},nodes=2;3"
        emu = procs(
            emu_run(*udp_args(g1, p1), "--nodes", "1", "--bus", second, "--duration", "1.5",
                    "--csv", str(csv), "--metrics", str(metrics))
        )  # fmt: skip
        seen = {g1: set(), g2: set()}
        end = time.monotonic() + 40
        while emu.poll() is None and time.monotonic() < end:
            for g, bus in ((g1, a), (g2, b)):
                m = bus.recv(0.01)
                if m is not None:
                    seen[g].add(m.arbitration_id)
        emu.wait(10)
    finally:
        a.shutdown()
        b.shutdown()
    assert emu.returncode == 0, emu.stderr.read()
    assert {0x181} <= seen[g1] and not seen[g1] & {0x182, 0x183}
    assert {0x182, 0x183} <= seen[g2] and 0x181 not in seen[g2]
    rows = csv.read_text().splitlines()
    assert rows[0] == "slot,tick,wake_ns,late_ns,compute_ns,frames_in,frames_out"
    s = json.loads(metrics.read_text())
    assert len(rows) - 1 == s["ticks"] and s["ticks"] + s["overruns"] == s["slots"] == 1500
    assert [r["nodes"] for r in s["buses"]] == [[1], [2, 3]]


def test_rt_reports_what_was_granted_and_refused(procs, udp_bus_args):
    import subprocess

    args, _, _ = udp_bus_args
    p = subprocess.run(
        emu_run(*args, "--rt", "--duration", "0.5", "--json"),
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
    )
    assert p.returncode == 0, p.stderr
    s = json.loads(p.stdout.strip().splitlines()[-1])
    assert set(s["rt"]) == {"affinity", "mlockall", "sched_fifo", "gc"}
    assert all(v.startswith(("ok", "refused: ")) for v in s["rt"].values())
    assert "--rt: " in p.stderr and "sched_fifo" in p.stderr  # said clearly, not only in the JSON
    assert s["slots"] == 500
