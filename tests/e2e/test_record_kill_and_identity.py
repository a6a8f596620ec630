"""``ieha-ctl record`` survives SIGKILL in every format it writes, and its header carries the emulator's run
identity, so that ``verify`` needs no ``--seed``."""

from __future__ import annotations

import json
import signal
import time

import can
import pytest

from host_tools import traces

pytestmark = pytest.mark.e2e

FORMATS = [".log", ".asc", ".blf", ".csv", ".trc", ".db"]
FLUSH_WAIT_S = 60.0  # generous: only a hang hits it; the recorder's budget is traces.CHECKPOINT_S


def _sender(bus: list[str]) -> can.BusABC:
    group, port = bus[bus.index("-c") + 1], int(bus[-1].split("=")[1])
    return can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)


@pytest.mark.parametrize("suffix", FORMATS)
def test_sigkill_keeps_every_flushed_frame(procs, bus, tmp_path, suffix):
    path = tmp_path / f"killed{suffix}"
    rec = procs.recorder(bus, path)
    n = 300
    with _sender(bus) as tx:
        for k in range(n):
            tx.send(can.Message(arbitration_id=0x181, is_extended_id=False, data=k.to_bytes(2, "big") * 4))
            time.sleep(0.001)
    t_sent = time.monotonic()
    meta = traces.meta_path(path)
    deadline = t_sent + FLUSH_WAIT_S
    flushed = 0
    while time.monotonic() < deadline:  # the recorder's own claim of what is on disk
        try:
            flushed = json.loads(meta.read_text()).get("frames") or 0
        except (OSError, ValueError):
            flushed = 0
        if flushed >= n:
            break
        time.sleep(0.01)
    waited = time.monotonic() - t_sent
    rec.send_signal(signal.SIGKILL)
    rec.wait(10)
    assert flushed >= n, f"the sidecar recorded {flushed} flushed frames after {waited:.1f} s"
    tr = traces.load(path)  # readable: BLF header and sidecar rewritten at each checkpoint
    got = [int.from_bytes(bytes(m.data[:2]), "big") for m in tr.frames if m.arbitration_id == 0x181]
    assert got == list(range(n)), f"{len(got)} of {n} frames back"
    assert not tr.header.complete and tr.header.frames == n
    assert any("not closed" in w for w in tr.warnings)
    print(f"{suffix}: all {n} frames durable {waited * 1e3:.0f} ms after the last send")


def test_sigint_closes_complete_and_the_header_names_the_emulator_run(
    procs, bus, tmp_path, run_ctl, run_ctl_json, monkeypatch
):
    monkeypatch.setenv("IEHA_RUN_DIR", str(tmp_path / "run"))
    trace = tmp_path / "run.blf"
    rec = procs.recorder(bus, trace)
    emu = procs.emulator(bus, "--mode", "lockstep", "--seed", "3")
    run_ctl_json(
        "track", *bus, "--sync", "--duration", "0.4", "--trajectory", "step:0.002", "--timeout", "60", "-q"
    )
    assert procs.stop(rec, signal.SIGINT) == 0
    procs.stop(emu)
    tr = traces.load(trace)
    assert tr.header.complete and tr.header.frames == len(tr.frames) and not tr.warnings
    (ident,) = tr.header.emulators
    assert ident["seed"] == 3 and ident["mode"] == "lockstep" and ident["nodes"] == [1]
    r = run_ctl("verify", str(trace))  # no --seed: the header's
    assert "MATCH (bit-exact)" in r.stdout and "seed 3 (trace header)" in r.stdout, r.stdout
    r = run_ctl("verify", str(trace), "--seed", "0", check=1)
    assert "MISMATCH" in r.stdout and "seed 0 (--seed)" in r.stdout
