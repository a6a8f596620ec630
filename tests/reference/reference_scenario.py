"""Deterministic reference scenarios whose output was recorded with bc97102 (the files beside this one).

Why: the device path is optimised (batched, compiled) under the promise that no output byte changes.
These scenarios drive the Engine the way a controller does — several nodes, commands with E2E, a
parameter write and read, a bad-CRC command, faults of both families — and the checked-in files hold
what bc97102 produced. ``tests/reference/test_reference.py`` reruns them and compares bit for bit.

* :func:`lockstep_frames`: a lock-step trace (controller frames, SYNC closing each tick, the device frames
  of that tick), written as a candump ``.log`` that ``ieha-ctl verify`` accepts.
* :func:`fast_frames`: the frame sequence of a fast-mode run on a python-can ``virtual`` bus through the
  runner (classic and FD profile), controller-side: what it sent and what it received, per tick.

Regenerate (only when an output change is intended): ``python tests/reference/reference_scenario.py``.
"""

from __future__ import annotations

import math
import uuid
from pathlib import Path

import can

from dbc.codec import Codec, Decoded, E2EReceiver, E2ESender

HERE = Path(__file__).resolve().parent
LOCKSTEP_FILE = HERE / "lockstep_bc97102.log"
FAST_FILE = HERE / "fast_bc97102.txt"
FAST_FD_FILE = HERE / "fast_fd_bc97102.txt"

LOCKSTEP_NODES = (1, 2, 5)
LOCKSTEP_TICKS = 300
LOCKSTEP_SEED = 0  # what verify assumes without a header
FAST_NODES = (1, 2, 3, 7)
FAST_TICKS = 400
FAST_SEED = 11


class _Controller:
    """Enables every node (SPOOL_POSITION), P-loop on a per-node sine, resets a FAULT; a few extras."""

    def __init__(self, nodes: tuple[int, ...], fd: bool) -> None:
        self.codec = Codec(fd=fd)
        self.tx = E2ESender()
        self.rx = E2EReceiver(15)
        self.nodes = nodes
        self.pos: dict[int, float] = {}
        self.state: dict[int, int] = {}
        self.reset_phase = dict.fromkeys(nodes, 0)
        self.sync = 0

    def observe(self, msg: can.Message) -> None:
        res = self.codec.decode_si(msg, self.rx)
        if isinstance(res, Decoded) and res.function == "Feedback":
            self.pos[res.node] = res.signals["Position"]
            self.state[res.node] = int(res.signals["State"])

    def frames(self, k: int) -> list[can.Message]:
        out: list[can.Message] = []
        if k == 1:  # a write while DISABLED (not guarded), then reads while ENABLED
            out.append(self._param(self.nodes[1], 5, 1, 2.0))  # FeedbackRateDivider = 2
        if k in (120, 121):
            out.append(self._param(self.nodes[0], 1, 0, 0.0))  # read WatchdogTimeout
            out.append(self._param(self.nodes[-1], 9, 0, 0.0))  # read FirmwareVersion
        for i, n in enumerate(self.nodes):
            if k < 3:
                continue
            if self.state.get(n) == 3:
                self.reset_phase[n] ^= 1
                sig = {"Mode": 0, "FaultReset": self.reset_phase[n], "SpoolPositionSetpoint": 0.0}
            else:
                target = 1e-3 * math.sin(2 * math.pi * (0.5 + i) * k / 1000.0)
                x = max(-2.5e-4, min(2.5e-4, 0.25 * (target - self.pos.get(n, 0.0))))
                sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": x}
            msg = self.codec.encode_si("Command", n, sig, self.tx)
            if k == 150 and i == 0:  # a bad CRC (rejected, counted by the E2E monitor)
                msg.data[0] ^= 0x5A
            out.append(msg)
            if k == 200 and i == 1:  # a superseded command in the same tick
                out.append(self.codec.encode_si("Command", n, sig, self.tx))
        return out

    def _param(self, node: int, index: int, access: int, value: float) -> can.Message:
        return self.codec.encode(
            "ParamRequest", node, {"ParamIndex": index, "ParamAccess": access, "ParamValue": value}
        )

    def sync_frame(self) -> can.Message:
        m = self.codec.encode("Sync", 0, {"SyncCounter": self.sync % 65536})
        self.sync += 1
        return m


def lockstep_frames() -> list[can.Message]:
    """Controller frames and SYNC, then that tick's device frames, for LOCKSTEP_TICKS ticks."""
    from emulator.engine import Engine

    ctl = _Controller(LOCKSTEP_NODES, fd=False)
    eng = Engine(list(LOCKSTEP_NODES), seed=LOCKSTEP_SEED)
    out: list[can.Message] = []
    for k in range(LOCKSTEP_TICKS):
        sent = [*ctl.frames(k), ctl.sync_frame()]
        for m in sent:
            m.timestamp = k * 1e-3
        out += sent
        for m in eng.tick(sent):
            m.timestamp = k * 1e-3 + 5e-4
            ctl.observe(m)
            out.append(m)
    return out


def fast_faults(rate: float = 1000.0) -> list[dict]:
    """Faults of both families, overlapping, on different nodes."""
    return [
        {"type": "sensor_noise", "node": 1, "sensor": "position", "std": 2e-6, "at_tick": 40,
         "duration_ticks": 100},
        {"type": "sensor_bias", "node": 2, "sensor": "p_a", "value": 3e5, "at_tick": 60,
         "duration_ticks": 80},
        {"type": "sensor_stuck", "node": 3, "sensor": "velocity", "at_tick": 70, "duration_ticks": 50},
        {"type": "external_force", "node": 2, "profile": "sine", "amplitude": 300.0, "freq_hz": 5.0,
         "at_tick": 20},
        {"type": "leakage", "node": 3, "factor": 20.0, "at_tick": 150, "duration_ticks": 100},
        {"type": "supply_loss", "node": 7, "factor": 0.5, "at_tick": 100, "duration_ticks": 60},
        {"type": "stuck_spool", "node": 7, "at_tick": 330, "duration_ticks": 30},
        {"type": "drop_feedback", "node": 1, "probability": 0.3, "at_tick": 200, "duration_ticks": 60},
        {"type": "duplicate_feedback", "node": 2, "copies": 2, "probability": 0.5, "at_tick": 220,
         "duration_ticks": 30},
        {"type": "delay_feedback", "node": 3, "delay_ticks": 2, "probability": 0.5, "at_tick": 240,
         "duration_ticks": 40},
        {"type": "delay_feedback", "node": 1, "delay_us": 1500.0, "at_tick": 280, "duration_ticks": 10},
        {"type": "corrupt_crc", "node": 7, "probability": 0.2, "at_tick": 50, "duration_ticks": 100},
        {"type": "corrupt_counter", "node": 1, "at_tick": 300, "duration_ticks": 20},
        {"type": "heartbeat_stop", "node": 2, "at_tick": 100, "duration_ticks": 150},
        {"type": "tx_jitter", "node": 3, "distribution": "uniform", "low_us": 0.0, "high_us": 1800.0,
         "at_tick": 360, "duration_ticks": 20},
    ]  # fmt: skip


def fast_frames(fd: bool = False) -> list[tuple[int, str, can.Message]]:
    """(tick, '>' sent by the controller / '<' received by it, frame) of a fast-mode run on ``virtual``."""
    from emulator.api import Emulator

    nodes = FAST_NODES if not fd else (1, 4)
    ticks = FAST_TICKS if not fd else 150
    channel = f"ref-{uuid.uuid4().hex}"
    ctl = _Controller(nodes, fd=fd)
    seq: list[tuple[int, str, can.Message]] = []
    with Emulator(
        interface="virtual", channel=channel, nodes=nodes, mode="fast", seed=FAST_SEED, fd=fd,
        faults=fast_faults(),
    ) as emu:  # fmt: skip
        bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
        try:
            for k in range(ticks):
                while (m := bus.recv(0.0)) is not None:
                    ctl.observe(m)
                    seq.append((k, "<", m))
                for m in [*ctl.frames(k), ctl.sync_frame()]:
                    bus.send(m)
                    seq.append((k, ">", m))
                emu.step(1)
            while (m := bus.recv(0.0)) is not None:
                seq.append((ticks, "<", m))
        finally:
            bus.shutdown()
    return seq


def format_fast(seq: list[tuple[int, str, can.Message]]) -> str:
    return "".join(
        f"{k} {d} {m.arbitration_id:03X}{'F' if m.is_fd else ''} {bytes(m.data).hex()}\n" for k, d, m in seq
    )


def write_all() -> None:
    from host_tools.traces import TraceHeader, write_frames

    write_frames(LOCKSTEP_FILE, lockstep_frames(), TraceHeader.new(bus={}, tool="tests/reference bc97102"))
    FAST_FILE.write_text(format_fast(fast_frames(False)))
    FAST_FD_FILE.write_text(format_fast(fast_frames(True)))


if __name__ == "__main__":
    write_all()
