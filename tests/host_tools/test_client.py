"""host_tools.client.IEHAClient against an in-process Emulator: lock-step stepping (Feedback Tick = k),
enable, fault and FaultReset, E2E rejections counted, and the acceptance filter under foreign traffic."""

from __future__ import annotations

import contextlib
import itertools
import os
import random
import time

import can
import pytest

from dbc.ids import HOST_FUNCTIONS, SYNC_ID, classify, controller_rx_ids, device_rx_ids
from dbc.rxfilter import socket_drops
from emulator.api import Emulator
from host_tools.client import DISABLED, ENABLED, FAULT, MODE_SPOOL, IEHAClient

_n = itertools.count(1)


def _virtual() -> dict:
    return {"interface": "virtual", "channel": f"client-{os.getpid()}-{next(_n)}-{time.monotonic_ns()}"}


def _udp() -> dict:
    """An interface-local group (ff01::/16 never leaves the host) and a port of this test's own."""
    rnd = random.SystemRandom()
    group = f"ff01::1e4a:14:{os.getpid() & 0xFFFF:x}:{next(_n):x}:{rnd.randrange(1, 0xFFFF):x}"
    port = rnd.randrange(40000, 60000)
    return {"interface": "udp_multicast", "channel": group, "bus_kwargs": {"port": port}}


def _open(where: dict) -> can.BusABC:
    return can.Bus(interface=where["interface"], channel=where["channel"], **where.get("bus_kwargs", {}))


@contextlib.contextmanager
def _running(where: dict, *, buses: int = 1, **kw):
    """An Emulator(**kw) on ``where`` and ``buses`` robot-side buses on it, shut down afterwards."""
    with Emulator(**kw, **where) as emu:
        opened = [_open(where) for _ in range(buses)]
        try:
            yield emu, *opened
        finally:
            for b in opened:
                b.shutdown()


def test_lockstep_enable_and_feedback_tick_is_k():
    where = _virtual()
    with _running(where, mode="lockstep", nodes=[1, 2], seed=3) as (emu, bus):
        cli = IEHAClient(bus, (1, 2), emulator=emu)
        cli.enable()
        assert all(cli.state(n) == ENABLED for n in (1, 2))
        for _ in range(20):
            for n in (1, 2):
                cli.spool(n, 1e-5)
            k = cli.sync_counter  # the SyncCounter this step sends = the device tick it runs
            fb = cli.step()
            for n in (1, 2):
                assert fb[n]["Tick"] == k % cli.tick_modulo and fb[n]["State"] == ENABLED
        assert emu.tick == cli.sync_counter
        assert cli.rejections == {} and cli.foreign == 0
        assert emu.counters["rx.command"] == cli.sent  # every Command arrived and passed the device's E2E


def test_fault_and_reset_with_a_rising_edge():
    where = _virtual()
    with _running(where, mode="lockstep", seed=1) as (emu, bus):
        cli = IEHAClient(bus, (1,), emulator=emu)
        cli.enable()
        for _ in range(300):  # no Commands: the device's watchdog trips
            cli.step()
            if cli.state(1) == FAULT:
                break
        assert cli.state(1) == FAULT
        cli.step(150)  # the Heartbeat that names the fault
        assert cli.fault_code(1) == 1 and cli.links[1].fault_code == 1  # COMMAND_TIMEOUT
        for _ in range(5):  # FaultReset held high without a rising edge clears nothing
            cli.disable(1, fault_reset=False)
            cli.step()
        assert cli.state(1) == FAULT
        ticks = cli.reset_fault()
        assert cli.state(1) == DISABLED and ticks >= 3
        cli.enable()
        assert cli.state(1) == ENABLED


def test_e2e_rejections_are_counted_by_reason():
    where = _virtual()
    with _running(where, mode="lockstep", seed=2) as (emu, bus):
        cli = IEHAClient(bus, (1,), emulator=emu)
        cli.wait_booted()
        emu.inject("corrupt_crc", node=1, at_tick=emu.tick, duration_ticks=2, function="Feedback")
        cli.step(2, feedback=False)
        n_fb = cli.links[1].fb_count
        fb = cli.step()[1]  # the next one passes (counter step 3 <= max_delta)
        assert fb["Tick"] == (cli.sync_counter - 1) % cli.tick_modulo
        assert cli.rejections == {"crc": 2} and cli.links[1].rejections == {"crc": 2}
        assert cli.links[1].fb_count == n_fb + 1


def test_frames_only_client_drives_a_bus_free_emulator():
    cli = IEHAClient(None, (1,))
    with Emulator(bus=None, mode="fast", seed=4) as emu:
        for _ in range(400):
            for m in emu.step(1, [cli.command_frame(1, MODE_SPOOL, 0.0), cli.sync_frame()]):
                cli.observe(m)
        assert cli.state(1) == ENABLED and len(cli.history[1]) == 400 and cli.links[1].got_tick
        assert [f["Tick"] for f in cli.history[1][-3:]] == [(k % cli.tick_modulo) for k in (397, 398, 399)]
    with pytest.raises(RuntimeError, match="no bus"):
        cli.sync()


def _foreign_ids(n: int, seed: int) -> list[int]:
    """Standard IDs node 1's controller and device both ignore (other nodes' frames, unknown IDs)."""
    ours = controller_rx_ids([1]) | device_rx_ids([1]) | {SYNC_ID}
    rnd = random.Random(seed)
    pool = [i for i in range(0x800) if i not in ours]
    return [rnd.choice(pool) for _ in range(n)]


@pytest.mark.parametrize("accept_filter", [True, False])
def test_foreign_flood_on_udp_multicast(accept_filter):
    """50 foreign frames before every tick: with the filter the client keeps stepping in lock-step and
    nothing foreign reaches its decoding (all dropped as datagrams); without it every one is counted."""
    where = _udp()
    ticks, burst = 200, 50
    ids = _foreign_ids(ticks * burst, seed=11)
    with _running(where, mode="lockstep", seed=5, buses=2) as (emu, bus, flood):
        cli = IEHAClient(bus, (1,), emulator=emu, accept_filter=accept_filter)
        assert (cli.rx.method if cli.rx else None) == ("datagram" if accept_filter else None)
        cli.enable()
        start = cli.links[1].fb_count
        for k in range(ticks):
            for aid in ids[k * burst:(k + 1) * burst]:
                flood.send(can.Message(arbitration_id=aid, data=bytes(8), is_extended_id=False))
            cli.spool(1, 0.0)
            expect = cli.sync_counter % cli.tick_modulo
            assert cli.step()[1]["Tick"] == expect
        cli.poll(0.5)  # the last burst's frames, wherever they are
        assert cli.links[1].fb_count - start == ticks and cli.state(1) == ENABLED
        assert cli.rejections == {}
        dropped = socket_drops(bus) or 0  # a full receive buffer (a loaded machine)
        if accept_filter:  # every foreign datagram dropped before decoding, our own echoes recognised
            assert cli.foreign == 0
            assert len(ids) - dropped <= cli.rx.discarded <= len(ids)
            assert cli.rx.own_echo >= cli.sent + cli.sync_counter - dropped
        else:  # all reached the client; counted foreign unless robot-side (another node's Command)
            robot = sum(1 for i in ids if (c := classify(i)) and c[0] in HOST_FUNCTIONS)
            assert 0 < robot < len(ids)
            assert len(ids) - robot - dropped <= cli.foreign <= len(ids) - robot


def test_track_on_udp_multicast_filters_a_foreign_flood():
    """``track --sync`` builds its client with the filter: foreign frames sent all through the run are
    dropped as datagrams, none is counted as foreign or missed, and the loop tracks as without them."""
    import threading

    from host_tools import track, trajectories

    where = _udp()
    ids = _foreign_ids(4000, seed=12)
    stop = threading.Event()
    sent = [0]

    def flood_thread(bus: can.BusABC) -> None:
        while not stop.is_set() and sent[0] < len(ids):
            for aid in ids[sent[0]:sent[0] + 20]:
                bus.send(can.Message(arbitration_id=aid, data=bytes(8), is_extended_id=False))
            sent[0] += 20
            time.sleep(0.002)

    cfg = track.TrackConfig(nodes=[1], trajectories={1: trajectories.parse("sine:0.001:2")}, duration=0.5,
                            sync=True, connect_timeout=60.0)
    with Emulator(mode="lockstep", seed=6, **where) as emu:
        bus, flood = _open(where), _open(where)
        t = threading.Thread(target=flood_thread, args=(flood,), daemon=True)
        try:
            t.start()
            r = track.run(bus, cfg, "udp")
        finally:
            stop.set()
            t.join(10)
            bus.shutdown()
            flood.shutdown()
        assert emu.tick >= 500
    assert r["ok"] and r["ticks"] == 500 and r["missed_feedback"] == 0
    assert r["rx_filter"] == "datagram" and r["foreign_frames"] == 0 and r["e2e_rejections"]["total"] == 0
    assert r["filtered_frames"] > 0  # the flood was there while the loop ran
    assert r["rms_error_m"] < 0.1e-3


@pytest.mark.parametrize("accept_filter", [True, False])
def test_fast_mode_on_udp_multicast_latches_each_command_in_its_tick(accept_filter):
    """Fast mode steps the emulator itself: the Command sent before step k drives tick k, and with the filter
    every own frame udp_multicast loops back is recognised as ours (none decoded, none counted foreign)."""
    where = _udp()
    with _running(where, mode="fast", seed=7) as (emu, bus):
        cli = IEHAClient(bus, (1,), emulator=emu, accept_filter=accept_filter)
        cli.enable()
        for k in range(60):
            x = (k % 7 - 3) * 1e-5
            cli.spool(1, x)
            fb = cli.step()[1]
            assert fb["Tick"] == (emu.tick - 1) % cli.tick_modulo
            assert emu.state(1)["drive_setpoint"] == pytest.approx(x, abs=1e-8)
        cli.poll(0.2)
        assert cli.foreign == 0 and cli.rejections == {}
        if accept_filter:
            assert cli.rx.own_echo == cli.sent + cli.sync_counter - (socket_drops(bus) or 0)
