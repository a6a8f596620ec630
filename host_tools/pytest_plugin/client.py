"""The robot side of a test (:class:`IEHAClient`), as the plugin has had it.

To be replaced by the one robot-side client of ``host_tools`` (issue 14); :mod:`.fixtures` imports it in
one place only.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

from .options import MODES

if TYPE_CHECKING:
    import can

    from dbc.codec import Decoded
    from emulator.api import Emulator

__all__ = ["BOOT", "DISABLED", "ENABLED", "FAULT", "MODE_CURRENT", "MODE_DISABLED", "MODE_SPOOL",
           "IEHAClient"]

#: Device states and fault codes (the DBC value tables; firmware_model.types holds the same numbers).
BOOT, DISABLED, ENABLED, FAULT = 0, 1, 2, 3
MODE_DISABLED, MODE_SPOOL, MODE_CURRENT = 0, 1, 2


class IEHAClient:
    """The robot side of a test: E2E-correct Command frames out, decoded device frames in (SI units).

    Commands are encoded by the DBC codec with one :class:`dbc.e2e.E2ESender` (alive counter + CRC8), the
    device's frames decoded with an :class:`dbc.e2e.E2EReceiver` (rejections are counted in
    ``rejections``). ``step()`` advances the closed loop by one device tick:

    * lockstep: send SYNC, then wait for every node's Feedback of that tick (docs/architecture.md: the
      commands sent before SYNC k are latched at SYNC k and Feedback k answers it);
    * fast (``emulator`` given): send SYNC (so that the trace has tick boundaries and replays like a
      lockstep one), ``emulator.step(1)``, then read the Feedback;
    * realtime: wait for the next Feedback of every node.

    State seen on the bus: ``feedback[node]`` (latest Feedback signals, SI, plus ``tick``: the client's tick
    count when it arrived), ``history[node]`` (every Feedback), ``emergencies`` (node, FaultCode, FaultData,
    tick), ``heartbeat[node]``, ``fault_code(node)``.
    """

    def __init__(self, bus: can.BusABC, nodes: Sequence[int] = (1,), *, emulator: Emulator | None = None,
                 mode: str | None = None, fd: bool = False, e2e_max_delta: int = 3,
                 timeout: float = 5.0) -> None:
        from dbc.e2e import E2EReceiver, E2ESender

        self.bus = bus
        self.nodes = sorted(int(n) for n in nodes)
        self.emulator = emulator
        self.mode = mode or (emulator.mode if emulator is not None else "lockstep")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.mode == "fast" and emulator is None:
            raise ValueError("fast mode: pass the emulator (the client advances it with emulator.step)")
        from host_tools.signals import shared_codec

        self.codec = shared_codec(fd)
        self.sender = E2ESender()
        self.receiver = E2EReceiver(max_delta=e2e_max_delta)
        self.timeout = timeout
        self.ticks = 0  # ticks advanced by step()
        self.sync_counter = 0
        self.feedback: dict[int, dict[str, Any]] = {}
        self.history: dict[int, list[dict[str, Any]]] = {n: [] for n in self.nodes}
        self.heartbeat: dict[int, dict[str, Any]] = {}
        self.emergencies: list[dict[str, Any]] = []
        self.rejections: Counter[str] = Counter()
        self.sent = 0
        self._fb_ids = {self.codec.frame_id("Feedback", n): n for n in self.nodes}
        self._loops_back = type(bus).__name__ == "UdpMulticastBus"

    # ------------------------------------------------------------------ commands
    def command(self, node: int, mode: int, setpoint: float = 0.0, fault_reset: bool = False) -> can.Message:
        """Send one Command: ``mode`` 0 DISABLED, 1 SPOOL_POSITION (``setpoint`` X* [m]), 2 COIL_CURRENT
        (``setpoint`` i* [A]). Raises :class:`dbc.codec.EncodeError` for a value the DBC cannot carry."""
        signals = {"Mode": int(mode), "FaultReset": 1 if fault_reset else 0,
                   "SpoolPositionSetpoint": setpoint if mode == MODE_SPOOL else 0.0,
                   "CoilCurrentSetpoint": setpoint if mode == MODE_CURRENT else 0.0}
        msg = self.codec.encode_si("Command", node, signals, self.sender)
        self.bus.send(msg)
        self.sent += 1
        return msg

    def spool(self, node: int, x: float) -> can.Message:
        """Mode SPOOL_POSITION with X* = ``x`` [m] (enables a DISABLED device)."""
        return self.command(node, MODE_SPOOL, x)

    def current(self, node: int, i: float) -> can.Message:
        """Mode COIL_CURRENT with i* = ``i`` [A]."""
        return self.command(node, MODE_CURRENT, i)

    def disable(self, node: int, fault_reset: bool = False) -> can.Message:
        """Mode DISABLED; ``fault_reset=True`` after a False one is the rising edge that clears a fault."""
        return self.command(node, MODE_DISABLED, 0.0, fault_reset)

    def sync(self) -> can.Message:
        """Send SYNC (SyncCounter = ticks sent so far, mod 65536): one lockstep tick."""
        msg = self.codec.encode("Sync", 0, {"SyncCounter": self.sync_counter % 65536})
        self.sync_counter += 1
        self.bus.send(msg)
        return msg

    # ------------------------------------------------------------------ receiving
    def poll(self, timeout: float = 0.0) -> list[Decoded]:
        """Read what the bus holds (waiting up to ``timeout`` s for the first frame); returns it decoded."""
        from dbc.codec import Decoded

        out: list[Decoded] = []
        msg = self.bus.recv(timeout)
        while msg is not None:
            res = self._take(msg)
            if isinstance(res, Decoded):
                out.append(res)
            msg = self.bus.recv(0.0)
        return out

    def _take(self, msg: can.Message) -> Any:
        from dbc.codec import Decoded

        info = self.codec.by_id.get(msg.arbitration_id) if not msg.is_extended_id else None
        if info is None or info.function in ("Command", "Sync", "ParamRequest"):
            return None  # foreign, or our own frame looped back (udp_multicast)
        if info.node not in self.history:
            return None
        res = self.codec.decode_si(msg, self.receiver)
        if not isinstance(res, Decoded):
            self.rejections[str(res.reason)] += 1
            return res
        s = dict(res.signals)
        s["tick"] = self.ticks
        if res.function == "Feedback":
            self.feedback[res.node] = s
            self.history[res.node].append(s)
        elif res.function == "Heartbeat":
            self.heartbeat[res.node] = s
        elif res.function == "Emergency":
            self.emergencies.append({"node": res.node, "FaultCode": int(s["FaultCode"]),
                                     "FaultData": s["FaultData"], "tick": self.ticks})
        return res

    def wait_feedback(self, nodes: Iterable[int] | None = None, timeout: float | None = None
                      ) -> dict[int, dict[str, Any]]:
        """Wait until a new Feedback of each node arrived; TimeoutError naming the silent nodes."""
        want = set(self.nodes if nodes is None else nodes)
        end = time.monotonic() + (self.timeout if timeout is None else timeout)
        got: dict[int, dict[str, Any]] = {}
        while want - set(got):
            left = end - time.monotonic()
            if left <= 0:
                missing = ", ".join(map(str, sorted(want - set(got))))
                raise TimeoutError(f"no Feedback from node {missing} within "
                                   f"{self.timeout if timeout is None else timeout:g} s (tick {self.ticks})")
            msg = self.bus.recv(left)
            if msg is None:
                continue
            res = self._take(msg)
            node = self._fb_ids.get(msg.arbitration_id)
            if node is not None and getattr(res, "function", None) == "Feedback":
                got[node] = self.feedback[node]
        self.poll(0.0)
        return got

    # ------------------------------------------------------------------ closed loop
    def step(self, n: int = 1, *, feedback: bool = True) -> dict[int, dict[str, Any]]:
        """Advance ``n`` device ticks (see the class docstring); returns the last Feedback per node.

        Send this tick's commands before calling it. ``feedback=False`` (lockstep/fast) does not wait for
        Feedback, e.g. with a ``drop_feedback`` fault or a FeedbackRateDivider > 1.
        """
        for _ in range(n):
            self.ticks += 1
            if self.mode == "realtime":
                self.wait_feedback()
                continue
            emu = self.emulator
            target = emu.tick + 1 if emu is not None else 0
            sync = self.sync()
            if self.mode == "fast":
                assert emu is not None
                if self._loops_back:
                    self._wait_echo(sync)
                emu.step(1)
            elif emu is not None and emu.spec is not None and not emu.process:
                self._wait_sent(emu, target)
            if feedback:
                self.wait_feedback()
            else:
                self.poll(0.0)
        return {k: self.feedback[k] for k in self.nodes if k in self.feedback}

    def _wait_echo(self, sync: can.Message) -> None:
        """udp_multicast loops our own frames back: once our SYNC is in our socket, the kernel has put it
        (and the commands sent before it) into the emulator's socket too, so its next tick takes them."""
        from dbc.ids import SYNC_ID

        end = time.monotonic() + self.timeout
        data = bytes(sync.data)
        while True:
            msg = self.bus.recv(max(0.0, end - time.monotonic()))
            if msg is None:
                raise TimeoutError(f"udp_multicast did not loop our SYNC back within {self.timeout:g} s")
            if msg.arbitration_id == SYNC_ID and not msg.is_extended_id and bytes(msg.data) == data:
                return
            self._take(msg)

    def _wait_sent(self, emu: Emulator, target: int) -> None:
        """Lockstep: wait until the emulator ran tick ``target`` and sent all of its frames, so that the
        next SYNC never overtakes a Diagnostics or Heartbeat frame of this tick on the bus (the trace then
        assigns every device frame to the SYNC it answers, as ``ieha-ctl verify`` expects). Sent frames
        are the runner's bus counters; the Engine's ``tx.frames`` counts the frames a tick produced."""
        end = time.monotonic() + self.timeout
        while True:
            c = emu.counters
            done = c.get("bus.tx.frames", 0) + c.get("bus.tx.errors", 0) + c.get("bus.tx.bus_down", 0)
            if emu.tick >= target and done >= c.get("tx.frames", 0):
                return
            if time.monotonic() > end:
                raise TimeoutError(f"the emulator did not run tick {target} within {self.timeout:g} s "
                                   f"of SYNC (at tick {emu.tick})")
            time.sleep(5e-5)

    def state(self, node: int) -> int | None:
        """Device state of the latest Feedback (0 BOOT, 1 DISABLED, 2 ENABLED, 3 FAULT), None before any."""
        fb = self.feedback.get(node)
        return None if fb is None else int(fb["State"])

    def fault_code(self, node: int) -> int | None:
        """FaultCode of the node's latest Emergency, else of its latest Heartbeat, else None."""
        for e in reversed(self.emergencies):
            if e["node"] == node:
                return e["FaultCode"]
        hb = self.heartbeat.get(node)
        return None if hb is None or "FaultCode" not in hb else int(hb["FaultCode"])

    def wait_booted(self, timeout_ticks: int = 1000) -> int:
        """Step until every node reports a state other than BOOT; returns the ticks it took."""
        for k in range(1, timeout_ticks + 1):
            self.step()
            if all(self.state(n) not in (None, BOOT) for n in self.nodes):
                return k
        raise TimeoutError(f"nodes still in BOOT after {timeout_ticks} ticks")

    def enable(self, x: float = 0.0, timeout_ticks: int = 1000) -> None:
        """Boot, then command SPOOL_POSITION X* = ``x`` to every node until all report ENABLED."""
        self.wait_booted(timeout_ticks)
        for _ in range(timeout_ticks):
            for n in self.nodes:
                self.spool(n, x)
            self.step()
            if all(self.state(n) == ENABLED for n in self.nodes):
                return
        why = ", ".join(f"{n}: state {self.state(n)} fault {self.fault_code(n)}" for n in self.nodes)
        raise TimeoutError(f"nodes not ENABLED after {timeout_ticks} ticks: {why}")
