"""Fixtures for host_tools unit tests: a minimal protocol-level IEHA on python-can's ``virtual`` bus.

The fake device speaks the real DBC protocol (dbc.codec, E2E) around a deliberately simple plant (an
integrator Ẏ = K_q·E with E following X* through a first-order lag), so the controller, the state machine
handling and the timing modes can be tested in-process, without the emulator.
"""

from __future__ import annotations

import itertools
import threading
import time

import can
import pytest

from dbc.codec import Codec, Decoded, E2EReceiver, E2ESender

_channels = itertools.count()


class FakeDevice:
    """One or more nodes behind one bus. ``lockstep``: one tick per SYNC; else a 1 kHz thread clock."""

    def __init__(
        self,
        channel: str,
        nodes=(1,),
        lockstep=True,
        boot_ticks=5,
        start_fault: int = 0,
        fault_sticky=False,
        drop_every: int = 0,
        k_q: float = 55.7,
        tau: float = 0.003,
        y0: float = 0.05,
        fault_at_tick: int | None = None,
        ignore_syncs: tuple[int, ...] = (),
    ):
        self.bus = can.Bus(interface="virtual", channel=channel)
        self.codec = Codec()
        self.tx = E2ESender()
        self.rx = E2EReceiver(max_delta=3)
        self.nodes = list(nodes)
        self.lockstep = lockstep
        self.boot_ticks = boot_ticks
        self.k_q, self.tau = k_q, tau
        self.y = dict.fromkeys(self.nodes, y0)
        self.e = dict.fromkeys(self.nodes, 0.0)
        self.v = dict.fromkeys(self.nodes, 0.0)
        self.state = dict.fromkeys(self.nodes, 3 if start_fault else 0)
        self.fault = dict.fromkeys(self.nodes, start_fault)
        self.fault_sticky = fault_sticky
        self.fault_at_tick = fault_at_tick
        self.cmd: dict[int, dict] = {}
        self.prev_reset = dict.fromkeys(self.nodes, 0)
        self.latched: dict[int, dict] = {}
        self.tick = 0
        self.drop_every = drop_every
        self.ignore_syncs = set(ignore_syncs)  # SYNC numbers (1-based) this device never sees, as a full
        self.syncs = 0  # receive buffer would drop them
        self.rejections = 0
        self.commands = 0
        self.skipped = 0
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        self.thread.join(2)
        self.bus.shutdown()

    def _run(self):
        next_t = time.monotonic()
        while not self.stop.is_set():
            if self.lockstep:
                msg = self.bus.recv(0.02)
                if msg is None:
                    continue
                if msg.arbitration_id == 0x080:
                    self.syncs += 1
                    if self.syncs not in self.ignore_syncs:
                        self._tick()
                else:
                    self._rx(msg)
            else:
                msg = self.bus.recv(max(0.0, next_t - time.monotonic()))
                if msg is not None:
                    self._rx(msg)
                now = time.monotonic()
                if now >= next_t:
                    # overrun policy of a real device: late slots are skipped, the tick stays the slot number
                    late = int((now - next_t) / 0.001)
                    self.tick += late
                    self.skipped += late
                    next_t += (late + 1) * 0.001
                    self._tick()

    def _rx(self, msg):
        res = self.codec.decode_si(msg, self.rx)
        if isinstance(res, Decoded):
            if res.function == "Command" and res.node in self.nodes:
                self.cmd[res.node] = res.signals
                self.commands += 1
        elif res.function == "Command":
            self.rejections += 1

    def _tick(self):
        self.tick += 1
        dt = 0.001
        for n in self.nodes:
            c = self.cmd.pop(n, None)
            st = self.state[n]
            if st == 0 and self.tick > self.boot_ticks:
                st = 1
            if c is not None and st != 0:
                reset = int(c["FaultReset"])
                edge = reset and not self.prev_reset[n]
                self.prev_reset[n] = reset
                mode = int(c["Mode"])
                if st == 3:
                    if edge and mode == 0 and not self.fault_sticky:
                        st, self.fault[n] = 1, 0
                elif mode == 0:
                    st = 1
                else:
                    st = 2
                    self.latched[n] = c
            if self.fault_at_tick is not None and self.tick == self.fault_at_tick and st == 2:
                st, self.fault[n] = 3, 4
            x = self.latched[n].get("SpoolPositionSetpoint", 0.0) if st == 2 else 0.0
            self.e[n] += (x - self.e[n]) * dt / self.tau
            self.v[n] = self.k_q * self.e[n]
            self.y[n] += self.v[n] * dt
            self.state[n] = st
            if self.drop_every and self.tick % self.drop_every == 0:
                continue
            fb = {
                "State": st,
                "Tick": self.tick % 8,
                "Position": self.y[n],
                "Velocity": self.v[n],
                "PressureA": 2e5,
                "PressureB": 1e5,
            }
            self.bus.send(self.codec.encode_si("Feedback", n, fb, self.tx, saturate=True))
            if self.tick % 100 == n:
                self.bus.send(
                    self.codec.encode_si(
                        "Heartbeat",
                        n,
                        {
                            "State": st,
                            "FaultCode": self.fault[n],
                            "UptimeMs": self.tick,
                            "FirmwareVersion": 1,
                        },
                    )
                )


@pytest.fixture
def vchannel():
    return f"ht-{next(_channels)}-{time.monotonic_ns()}"


@pytest.fixture
def fake_device(vchannel):
    made = []

    def make(**kw):
        d = FakeDevice(vchannel, **kw)
        made.append(d)
        return d.__enter__()

    yield make
    for d in made:
        d.__exit__()


@pytest.fixture
def ctl_bus(vchannel):
    bus = can.Bus(interface="virtual", channel=vchannel)
    yield bus
    bus.shutdown()


def _record_burst(channel: str, path, n: int, duration: float):
    """``host_tools.record.record`` of a burst of ``n`` frames (node 1's Feedback ID, payload = the frame's
    number, 4 bytes little-endian) sent on a ``virtual`` bus once the recorder has started: the recorder
    counted ``n``, and the trace read back holds frames 0..n-1 in order under a complete header of ``n``.
    Returns the trace."""
    from host_tools import record, traces

    bus = can.Bus(interface="virtual", channel=channel)
    sender = can.Bus(interface="virtual", channel=channel)
    started = threading.Event()

    def send():
        started.wait(2)
        for i in range(n):
            sender.send(can.Message(arbitration_id=0x181, data=i.to_bytes(4, "little"), is_extended_id=False))

    th = threading.Thread(target=send)
    th.start()
    try:
        r = record.record(bus, path, traces.TraceHeader.new(bus={"interface": "virtual"}), max_frames=n,
                          on_start=started.set, duration=duration)  # fmt: skip
    finally:
        th.join()
        bus.shutdown()
        sender.shutdown()
    assert r["frames"] == n
    tr = traces.load(path)
    assert [int.from_bytes(m.data, "little") for m in tr.frames] == list(range(n))
    assert tr.header.complete and tr.header.frames == n
    return tr


@pytest.fixture
def record_burst(vchannel):
    """:func:`_record_burst` on this test's own ``virtual`` channel: ``record_burst(path, n, duration)``."""
    return lambda path, n, duration: _record_burst(vchannel, path, n, duration)


def make_lockstep_trace(path, n: int = 300, params=None, seed: int = 7, enable_at: int = 60, faults=None):
    """A lockstep trace as ``ieha-emu --mode lockstep`` + a time master would record it, built bus-free:
    Command then SYNC each tick, the Engine's answer to each SYNC right after it. The spool command is a
    square wave with holds (±0.2 mm, 50 ms each), which excites the pressures, friction and leakage."""
    import numpy as np

    from emulator import replay
    from host_tools import traces

    codec = Codec()
    tx = E2ESender()
    robot = []
    for t in range(n):
        tt = (t - enable_at) / 1000
        mode, x = (0, 0.0) if t < enable_at else (1, 0.0)
        if t >= enable_at:
            ph = tt % 0.2
            x = 0.2e-3 if ph < 0.05 else (0.0 if ph < 0.1 else (-0.2e-3 if ph < 0.15 else 0.0))
        robot.append(
            codec.encode_si(
                "Command", 1, {"Mode": mode, "FaultReset": 0, "SpoolPositionSetpoint": float(x)}, tx
            )
        )
        robot.append(codec.encode("Sync", 0, {"SyncCounter": (t + 1) % 65536}))
    res = replay.replay_commands(robot, [1], params=params, seed=seed, faults=faults)
    by_tick = res.by_tick()
    frames = []
    k = 0
    for m in robot:
        if m.arbitration_id == 0x080:
            k += 1
            m.timestamp = 100.0 + k * 1e-3
            frames.append(m)
            for f in by_tick.get(k, []):
                f.timestamp = 100.0 + k * 1e-3 + 2e-4
                frames.append(f)
        else:
            m.timestamp = 100.0 + k * 1e-3 + 5e-4
            frames.append(m)
    del np
    traces.write_frames(path, frames, traces.TraceHeader.new(bus={"interface": "in-process"}, tool="test"))
    return path


@pytest.fixture(scope="session")
def lockstep_log(tmp_path_factory):
    return make_lockstep_trace(tmp_path_factory.mktemp("ls") / "lockstep.log")


@pytest.fixture(scope="session")
def lockstep_factory():
    return make_lockstep_trace
