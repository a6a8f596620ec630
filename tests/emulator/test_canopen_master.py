"""The CANopen profile driven by a real CANopen master: the ``canopen`` library (not our client).

``ieha-emu``'s own Run (lock-step mode, ``--profile canopen``) serves nodes 1 and 2 on a python-can
``virtual`` bus; the master loads the generated EDS and sees the boot-up and heartbeats, moves the nodes
through NMT states (node-addressed and broadcast), reads and writes objects by SDO (expedited and segmented,
an abort for a bad write), receives EMCY on an injected fault and its reset, and closes the loop through
the PDOs one SYNC at a time. The device ticks only on SYNC, so nothing here depends on the machine's speed:
the waits are liveness bounds, never timing judgments.
"""

from __future__ import annotations

import itertools
import os
import threading
import time

import can
import pytest

canopen = pytest.importorskip("canopen")

from dbc import Codec, E2ESender  # noqa: E402
from dbc import canopen as co  # noqa: E402
from dbc.generate import HERE, load_template  # noqa: E402
from emulator.buses import BusSpec  # noqa: E402
from emulator.faults import Fault  # noqa: E402
from emulator.run import Run, RunConfig  # noqa: E402

EDS = HERE / load_template()["canopen"]["eds_file"]
LIVE = 60.0  # liveness bound [s] of a wait (a loaded machine), never a timing check
_chan = itertools.count()


class Device:
    """An in-process ``ieha-emu run --profile canopen --mode lockstep`` on a virtual channel."""

    def __init__(self, channel: str, nodes: list[int]) -> None:
        cfg = RunConfig(buses=[BusSpec("virtual", channel)], nodes=nodes, mode="lockstep", profile="canopen")
        self.run = Run(cfg)
        self.run.start()
        self.thread = threading.Thread(target=self.run.runner.run, daemon=True)
        self.thread.start()

    @property
    def engine(self):
        return self.run.links[0].engine

    def stop(self) -> None:
        self.run.runner.request_stop()
        self.thread.join(timeout=LIVE)
        self.run.finish()


@pytest.fixture
def rig():
    channel = f"i13-canopen-{os.getpid()}-{next(_chan)}"
    dev = Device(channel, [1, 2])
    net = canopen.Network()
    net.connect(interface="virtual", channel=channel)
    nodes = {}
    for n in (1, 2):
        node = canopen.RemoteNode(n, str(EDS))
        node.sdo.RESPONSE_TIMEOUT = LIVE
        net.add_node(node)
        nodes[n] = node
    try:
        yield dev, net, nodes
    finally:
        net.sync.stop()
        net.disconnect()
        dev.stop()


def _wait(cond, what: str) -> None:
    end = time.monotonic() + LIVE
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"not within {LIVE} s: {what}")
        time.sleep(0.002)


def test_eds_loads_and_lists_every_parameter():
    od = canopen.import_od(str(EDS), 3)
    tpl = load_template()
    for p in tpl["parameter"]:
        var = od[0x2000 + p["index"]]
        assert var.name.split(" [")[0] == p["name"]
        assert var.writable == (p["access"] == "rw")
    assert od[0x1014].default == 0x83 and od[0x1800][1].default == 0x183 and od[0x1400][1].default == 0x203
    assert od[0x1017].default == tpl["canopen"]["heartbeat_ms"]


def test_boot_heartbeat_nmt_sdo_emcy_with_the_canopen_library(rig):
    dev, net, nodes = rig
    n1, n2 = nodes[1], nodes[2]
    beats: dict[int, list[int]] = {1: [], 2: []}
    for n in (1, 2):
        net.subscribe(0x700 + n, lambda cob, data, ts, n=n: beats[n].append(data[0]))
    net.sync.start(0.001)  # the device runs one tick per SYNC

    # (not nmt.wait_for_bootup: it waits for a boot-up after the call, and this one may already be out)
    _wait(lambda: beats[1] and beats[2], "boot-up of both nodes")
    assert beats[1][0] == 0 and beats[2][0] == 0  # the boot-up message is state 0
    assert n1.nmt.wait_for_heartbeat(LIVE) == "PRE-OPERATIONAL"

    # identity and communication objects, expedited and segmented uploads
    assert n1.sdo["Device type"].raw == 0
    assert n1.sdo[0x1008].raw == "Virtual IEHA"  # 12 bytes: segmented upload
    assert n1.sdo[0x100A].raw == "1.0"
    assert n1.sdo[0x1018][4].raw == 1 and n2.sdo[0x1018][4].raw == 2
    assert n2.sdo[0x1014].raw == 0x82
    assert n1.sdo[0x2009].raw == 256  # FirmwareVersion 1.0
    assert n2.sdo[0x200A].raw == 2  # NodeId

    # a device parameter: read, write, read back (the firmware's own value)
    assert n1.sdo[0x2001].raw == 20  # WatchdogTimeout [ms]
    n1.sdo[0x2004].raw = 32.5  # PressureLimit [bar]
    assert n1.sdo[0x2004].raw == pytest.approx(32.5)
    assert n2.sdo[0x2004].raw == pytest.approx(40.0)  # the other node's is its own
    assert dev.engine.engine.device.node(1).params.pressure_limit == pytest.approx(32.5e5)
    n1.sdo.download(0x2001, 0, (50).to_bytes(2, "little"), force_segment=True)  # segmented download
    assert n1.sdo[0x2001].raw == 50

    # aborts: out of range, read-only, no such object, wrong length; nothing changes
    with pytest.raises(canopen.SdoAbortedError) as e:
        n1.sdo[0x2001].raw = 0  # WatchdogTimeout 1..1000 ms
    assert e.value.code == 0x06090030
    with pytest.raises(canopen.SdoAbortedError) as e:
        n1.sdo[0x200A].raw = 5
    assert e.value.code == 0x06010002
    with pytest.raises(canopen.SdoAbortedError) as e:
        n1.sdo.upload(0x3000, 0)
    assert e.value.code == 0x06020000
    with pytest.raises(canopen.SdoAbortedError) as e:
        n1.sdo.download(0x2001, 0, b"\x01\x02\x03\x04")  # 4 bytes into an UNSIGNED16
    assert e.value.code == 0x06070012
    assert n1.sdo[0x2001].raw == 50 and n1.sdo[0x200A].raw == 1

    # NMT: node-addressed and broadcast; PDOs only in OPERATIONAL
    seen_fb: list[int] = []
    net.subscribe(0x181, lambda cob, data, ts: seen_fb.append(ts))
    n1.nmt.state = "OPERATIONAL"
    _wait(lambda: dev.engine.nmt_state(1) == co.STATE_OPERATIONAL, "node 1 OPERATIONAL")
    assert dev.engine.nmt_state(2) == co.STATE_PRE_OPERATIONAL
    _wait(lambda: len(seen_fb) > 5, "Feedback PDOs of node 1")
    _wait(lambda: beats[1][-1] == 5, "a heartbeat of node 1 saying OPERATIONAL (5)")
    net.nmt.state = "STOPPED"  # broadcast (node 0)
    _wait(lambda: dev.engine.nmt_state(2) == co.STATE_STOPPED, "node 2 STOPPED")
    assert dev.engine.nmt_state(1) == co.STATE_STOPPED
    _wait(lambda: n2.nmt.state == "STOPPED", "the master sees node 2 STOPPED")
    n_fb = len(seen_fb)
    ticks = dev.engine.tick_count
    _wait(lambda: dev.engine.tick_count > ticks + 20, "20 ticks")
    assert len(seen_fb) <= n_fb + 1  # at most one in flight when the stop arrived
    net.nmt.state = "PRE-OPERATIONAL"
    _wait(lambda: n1.nmt.state == n2.nmt.state == "PRE-OPERATIONAL", "both PRE-OPERATIONAL")

    # producer heartbeat time 0x1017: 10 ms -> a heartbeat every 10 device ticks
    n2.sdo[0x1017].raw = 10
    assert n2.sdo[0x1017].raw == 10
    b0, t0 = len(beats[2]), dev.engine.tick_count
    _wait(lambda: dev.engine.tick_count > t0 + 200, "200 ticks")
    b1, t1 = len(beats[2]), dev.engine.tick_count
    assert abs((b1 - b0) - (t1 - t0) / 10) <= 2

    # reset communication: boot-up again, 0x1017 back to its default, parameters kept
    boot_before = beats[2].count(0)
    n2.nmt.state = "RESET COMMUNICATION"
    _wait(lambda: beats[2].count(0) > boot_before, "boot-up after reset communication")
    assert n2.sdo[0x1017].raw == 100

    # EMCY on an injected fault (supply lost for 200 ticks -> SUPPLY_PRESSURE_LOSS), reset on clearing
    k = dev.engine.tick_count + 5
    lost = Fault("supply_loss", nodes=[1], start_tick=k, duration_ticks=200, params={"factor": 0.0})
    dev.engine.inject(lost)
    _wait(lambda: n1.emcy.log, "an EMCY")  # (emcy.wait would miss one sent before the call)
    err = n1.emcy.log[0]
    assert err.code == 0xFF08 and err.register & 0x81 == 0x81 and n1.emcy.active == [err]
    assert err.data[0] == 8  # manufacturer bytes: FaultCode SUPPLY_PRESSURE_LOSS
    assert n1.sdo[0x1001].raw == err.register
    _wait(lambda: dev.engine.tick_count > k + 260, "supply back")
    n1.nmt.state = "OPERATIONAL"  # the FaultReset edge rides in a Command PDO
    _wait(lambda: dev.engine.nmt_state(1) == co.STATE_OPERATIONAL, "node 1 OPERATIONAL")
    codec, sender = Codec(), E2ESender()
    for reset in (0, 1, 1):
        msg = codec.encode("Command", 1, {"Mode": 0, "FaultReset": reset}, sender)
        net.send_message(msg.arbitration_id, msg.data)
    _wait(lambda: len(n1.emcy.log) > 1, "the error reset EMCY")
    reset_emcy = n1.emcy.log[1]
    assert reset_emcy.code == 0 and reset_emcy.register == 0 and not n1.emcy.active
    assert n1.sdo[0x1001].raw == 0


def test_closed_loop_through_pdos_in_lockstep(rig):
    """One SYNC, one device tick: the master reads each Feedback through the EDS's TPDO mapping, checks it
    against the DBC decode of the same frame, and answers with a spool-position Command PDO (E2E) that
    drives the piston to a target."""
    dev, net, nodes = rig
    n1 = nodes[1]
    booted: list[int] = []
    net.subscribe(0x701, lambda cob, data, ts: booted.append(data[0]))
    net.sync.start(0.001)
    _wait(lambda: 0 in booted, "boot-up of node 1")
    net.sync.stop()
    time.sleep(0.05)
    n1.tpdo.read(from_od=True)
    fb_pdo = n1.tpdo[1]
    assert fb_pdo.cob_id == 0x181
    codec, sender = Codec(), E2ESender()
    frames: list[can.Message] = []
    lock = threading.Condition()

    def on_fb(cob, data, ts):
        with lock:
            frames.append(can.Message(arbitration_id=cob, data=bytes(data), is_extended_id=False))
            lock.notify_all()

    net.subscribe(0x181, on_fb)
    n1.nmt.state = "OPERATIONAL"
    target = 0.055  # m (5 mm from the middle of the stroke)
    counter = itertools.count()
    positions = []
    for k in range(1000):
        before = len(frames)
        net.send_message(0x080, int(next(counter) % 65536).to_bytes(2, "little"))
        with lock:
            ok = lock.wait_for(lambda b=before: len(frames) > b, timeout=LIVE)
        assert ok or k == 0, f"no Feedback after SYNC {k}"
        if not ok:
            continue
        msg = frames[-1]
        dec = codec.decode_si(msg)
        fb_pdo.data = bytearray(msg.data)  # the canopen library's view of the same bytes, by the EDS map
        assert fb_pdo["Feedback PDO data.Position"].raw == round(dec.signals["Position"] / 2e-6)
        assert fb_pdo["Feedback PDO data.Tick"].raw == dec.signals["Tick"]
        y = dec.signals["Position"]
        positions.append(y)
        x = max(-3e-4, min(3e-4, 0.1 * (target - y)))  # P control of the pump through the spool X*
        cmd = codec.encode(
            "Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": x}, sender, si=True
        )
        net.send_message(cmd.arbitration_id, cmd.data)
    assert len(positions) > 900
    assert abs(positions[-1] - target) < 1e-3 < abs(positions[0] - target)
    assert dev.engine.engine.state(1)["state"] == 2  # ENABLED throughout: no watchdog, no E2E fault


@pytest.mark.e2e
def test_cli_profile_canopen_over_udp_multicast(procs, udp_bus_args):
    """``ieha-emu run --profile canopen`` as a user starts it, the canopen library as master in this process
    over an interface-local udp_multicast group: heartbeat, identity by SDO, a parameter write, NMT reset."""
    from .conftest import PY

    args, group, port = udp_bus_args
    emu = procs([PY, "-m", "emulator", "run", *args, "--nodes", "3", "--profile", "canopen"])
    net = canopen.Network()
    net.connect(interface="udp_multicast", channel=group, port=port, fd=False)
    try:
        node = canopen.RemoteNode(3, str(EDS))
        node.sdo.RESPONSE_TIMEOUT = 5.0
        net.add_node(node)
        assert node.nmt.wait_for_heartbeat(LIVE) == "PRE-OPERATIONAL"
        assert node.sdo[0x1018][4].raw == 3 and node.sdo[0x1008].raw == "Virtual IEHA"
        node.sdo[0x2003].raw = 90.0  # PositionSoftLimitMax [mm]
        assert node.sdo[0x2003].raw == pytest.approx(90.0)
        with pytest.raises(canopen.SdoAbortedError) as e:
            node.sdo[0x2003].raw = 1.0  # below PositionSoftLimitMin (5 mm)
        assert e.value.code == 0x06090030
        beats: list[int] = []
        net.subscribe(0x703, lambda cob, data, ts: beats.append(data[0]))
        node.nmt.state = "RESET COMMUNICATION"
        _wait(lambda: 0 in beats, "boot-up after reset communication")
        node.nmt.state = "OPERATIONAL"
        node.tpdo.read(from_od=True)
        node.tpdo[1].wait_for_reception(LIVE)
        assert node.tpdo[1]["Feedback PDO data.State"].raw in (1, 2, 3)
    finally:
        net.disconnect()
    assert emu.poll() is None, emu.stderr.read()
