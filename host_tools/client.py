"""The robot side of the IEHA protocol, in one place: the client every controller, tool and test uses.

Why one: the joint controller's half of the protocol — E2E-protected Commands, SYNC as time master,
decoding and E2E-checking the devices' frames, the device state machine (BOOT → DISABLED → ENABLED, a
FAULT cleared by a FaultReset rising edge in Mode DISABLED), the acceptance filter — is subtle enough that
three copies drift. ``ieha-ctl track``, the pytest plugin's ``ieha_client`` and the emulator's tests all
use :class:`IEHAClient`; their control laws stay their own.

Timing modes (``mode``):

* ``lockstep``: :meth:`IEHAClient.step` sends SYNC k (SyncCounter k mod 65536), then waits for the
  Feedback of every node whose ``Tick`` answers SYNC k (docs/architecture.md: the Commands sent before
  SYNC k are latched at SYNC k, tick k runs on them and Feedback k carries Tick = k mod the signal's
  range). The offset Tick − SyncCounter is taken from the emulator when the client has it, else from the
  first Feedback after a SYNC (re-taken after a miss: a device that lost a SYNC lags for good). Wall clock
  only bounds the wait (``timeout``), and the error says what it waited for.
* ``fast`` (an in-process :class:`emulator.api.Emulator` given): SYNC (so the trace replays like a
  lock-step one), ``emulator.step(1)``, then the Feedback of that tick.
* ``realtime``: the device ticks by itself; ``step`` waits for the next Feedback of every node, and the
  Tick sequence is unwrapped by receive time to count missed and stale (older than seen) Feedback.

Acceptance filter (``accept_filter``, on by default with a bus): :class:`dbc.rxfilter.RxPath` for
:func:`dbc.ids.controller_rx_ids` of the client's nodes — kernel filters on SocketCAN, the datagram
dropped before any decoding on udp_multicast (own echoes included) — so a flood of foreign frames cannot
make the client miss its own cycle. Frames that still reach it and are not its nodes' are counted in
``foreign``, never decoded.

Without a bus (``bus=None``) the client only builds and reads frames (:meth:`command_frame`,
:meth:`sync_frame`, :meth:`observe`), e.g. against a bus-free ``Engine`` or ``Emulator``.
Values are SI (m, m/s, Pa, A); the wire's engineering units are the codec's business.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import can

from dbc.codec import Decoded, E2EReceiver, E2ESender, Rejection, shared_codec
from dbc.ids import HOST_FUNCTIONS, NODES, classify, controller_rx_ids
from dbc.rxfilter import ECHO_WINDOW_NS, RxPath

if TYPE_CHECKING:
    from emulator.api import Emulator

__all__ = [
    "BOOT",
    "DISABLED",
    "ENABLED",
    "FAULT",
    "MODES",
    "MODE_CURRENT",
    "MODE_DISABLED",
    "MODE_SPOOL",
    "IEHAClient",
    "NodeView",
    "shared_codec",
]

MODES = ("realtime", "lockstep", "fast")
BOOT, DISABLED, ENABLED, FAULT = 0, 1, 2, 3  # Feedback/Heartbeat State (the DBC's value table)
MODE_DISABLED, MODE_SPOOL, MODE_CURRENT = 0, 1, 2  # Command Mode (the DBC's value table)

@dataclass
class NodeView:
    """What the client knows about one node, from its frames (SI)."""

    node: int
    y: float = math.nan  # Position Y of the newest Feedback [m]
    v: float = math.nan  # Velocity [m/s]
    state: int | None = None  # State of the newest Feedback (or Heartbeat before any Feedback)
    tick: int | None = None  # raw Tick of the newest Feedback
    t_rx: float = 0.0  # its receive timestamp (bus clock)
    t_fb: float = 0.0  # monotonic time it was processed
    fb_count: int = 0
    missed: int = 0  # realtime: gaps in the Tick sequence
    stale: int = 0  # realtime: Feedback of an older tick than one already received (ignored)
    fault_code: int | None = None  # FaultCode of the newest Heartbeat or Emergency
    fault_data: float | None = None  # FaultData of the newest Emergency
    rejections: Counter = field(default_factory=Counter)  # E2E/decoding rejections by reason
    tick_offset: int | None = None  # lockstep/fast: device Tick − SyncCounter (mod the Tick range)
    got_tick: bool = False  # lockstep/fast: the Feedback answering the newest SYNC arrived
    diag: dict[str, float] = field(default_factory=dict)  # newest Diagnostics signals


class IEHAClient:
    """The robot side of one bus for ``nodes`` (see the module docstring).

    Args:
        bus: an open python-can bus, or None (frames only).
        nodes: the node IDs this controller drives (1..16).
        emulator: the in-process emulator, if any (fast mode steps it; lockstep reads its tick).
        mode: ``realtime``, ``lockstep`` or ``fast`` (default: the emulator's, else lockstep).
        fd: the CAN FD profile's DBC.
        e2e_max_delta: the E2E receiver's N (largest accepted alive-counter step).
        timeout: s the blocking calls wait before TimeoutError (a device gone, never a slow one).
        accept_filter: install the acceptance filter on ``bus`` (off: see every frame, e.g. to log them).
        rate: the device tick rate [Hz] (realtime Tick unwrapping).
        saturate: clip Command setpoints to the DBC's range instead of raising EncodeError.
        keep_history: append every Feedback to ``history`` (off for long runs).
        tap: called with every frame sent and every frame received that is not a robot-side frame (SYNC,
            Command, ParamRequest) — the controller's view of the bus, e.g. for a trace.
        bus_name: how errors name the bus.
        send_timeout: python-can send timeout [s] (None: block).

    State (as the pytest plugin's client had it): ``feedback[node]`` latest Feedback signals plus ``tick``
    (the client's step count when it arrived), ``history[node]``, ``heartbeat[node]``,
    ``diagnostics[node]``, ``emergencies`` (node, FaultCode, FaultData, tick), ``rejections`` (by reason,
    all nodes), ``sent`` (Commands), ``ticks`` (steps), ``sync_counter`` (next SyncCounter), ``links``
    (a :class:`NodeView` per node), ``foreign``, ``rx`` (the :class:`dbc.rxfilter.RxPath` or None).
    """

    def __init__(
        self,
        bus: can.BusABC | None = None,
        nodes: Sequence[int] = (1,),
        *,
        emulator: Emulator | None = None,
        mode: str | None = None,
        fd: bool = False,
        e2e_max_delta: int = 3,
        timeout: float = 5.0,
        accept_filter: bool = True,
        rate: float = 1000.0,
        saturate: bool = False,
        keep_history: bool = True,
        tap: Callable[[can.Message], None] | None = None,
        bus_name: str | None = None,
        send_timeout: float | None = None,
    ) -> None:
        self.bus = bus
        self.nodes = sorted(int(n) for n in nodes)
        bad = [n for n in self.nodes if n not in NODES]
        if not self.nodes or bad:
            raise ValueError(f"nodes must be {NODES.start}..{NODES.stop - 1}, got {list(nodes)}")
        self.emulator = emulator
        self.mode = mode or (emulator.mode if emulator is not None else "lockstep")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.mode == "fast" and emulator is None:
            raise ValueError("fast mode: pass the emulator (the client advances it with emulator.step)")
        self.codec = shared_codec(fd)
        self.sender = E2ESender()
        self.receiver = E2EReceiver(max_delta=e2e_max_delta)
        self.timeout = timeout
        self.period = 1.0 / rate
        self.saturate = saturate
        self.keep_history = keep_history
        self.tap = tap
        where = "no bus" if bus is None else f"{type(bus).__name__} {getattr(bus, 'channel_info', '')}"
        self.bus_name = bus_name or where.strip()
        self.send_timeout = send_timeout
        self.ticks = 0
        self.sync_counter = 0
        self.last_sync: int | None = None  # SyncCounter of the newest SYNC sent
        self.feedback: dict[int, dict[str, Any]] = {}
        self.history: dict[int, list[dict[str, Any]]] = {n: [] for n in self.nodes}
        self.heartbeat: dict[int, dict[str, Any]] = {}
        self.diagnostics: dict[int, dict[str, Any]] = {}
        self.emergencies: list[dict[str, Any]] = []
        self.rejections: Counter[str] = Counter()
        self.sent = 0
        self.foreign = 0
        self.links = {n: NodeView(n) for n in self.nodes}
        self.tick_modulo = self.codec.tick_modulo()
        accepted = controller_rx_ids(self.nodes)
        self._want = {i: self.codec.by_id[i] for i in accepted if i in self.codec.by_id}
        self.rx = RxPath(bus, accepted) if bus is not None and accept_filter else None
        self._unechoed: list[int] = []  # fast mode, looping bus: monotonic_ns of sends since the last wait
        self._sync_msg: can.Message | None = None  # the newest SYNC sent
        self._echo_base = 0  # rx.own_echo when that wait ended (every earlier send was back by then)

    # ------------------------------------------------------------------ frames (no bus needed)
    def command_frame(self, node: int, mode: int, setpoint: float = 0.0, fault_reset: bool = False
                      ) -> can.Message:
        """An E2E-signed Command: ``mode`` 0 DISABLED, 1 SPOOL_POSITION (``setpoint`` X* [m]),
        2 COIL_CURRENT (``setpoint`` i* [A]). EncodeError for a value the DBC cannot carry (unless
        ``saturate``)."""
        signals = {
            "Mode": int(mode),
            "FaultReset": 1 if fault_reset else 0,
            "SpoolPositionSetpoint": setpoint if mode == MODE_SPOOL else 0.0,
            "CoilCurrentSetpoint": setpoint if mode == MODE_CURRENT else 0.0,
        }
        return self.codec.encode_si("Command", node, signals, self.sender, saturate=self.saturate)

    def sync_frame(self) -> can.Message:
        """The next SYNC (SyncCounter = ``sync_counter`` mod 65536, then counted): one lock-step tick."""
        counter = self.sync_counter % 65536
        self.sync_counter += 1
        self.last_sync = counter
        emu = self.emulator
        for link in self.links.values():
            link.got_tick = False
            if emu is not None and link.tick_offset is None:  # the tick this SYNC runs is the emulator's
                link.tick_offset = (emu.tick - counter) % self.tick_modulo
        return self.codec.encode("Sync", 0, {"SyncCounter": counter})

    def observe(self, msg: can.Message) -> Decoded | Rejection | None:
        """Take one received frame: decoded (and E2E-checked) if it is one of our nodes' device frames,
        the Rejection if it failed (counted), None if it is not ours (foreign: counted; own echo)."""
        key = None if msg.is_extended_id else self._want.get(msg.arbitration_id)
        if key is None:
            if self.rx is not None and self.rx.is_echo(msg):
                return None
            cls = None if msg.is_extended_id else classify(msg.arbitration_id)
            if cls is None or cls[0] not in HOST_FUNCTIONS:
                self.foreign += 1
                if self.tap is not None:
                    self.tap(msg)
            return None
        if self.tap is not None:
            self.tap(msg)
        link = self.links[key.node]
        res = self.codec.decode_si(msg, self.receiver)
        if not isinstance(res, Decoded):
            reason = str(res.reason)
            link.rejections[reason] += 1
            self.rejections[reason] += 1
            return res
        s = res.signals
        fn = key.function
        if fn == "Feedback":
            if not self._feedback(link, s, msg.timestamp):
                return res
        elif fn == "Heartbeat":
            link.fault_code = int(s.get("FaultCode", 0))
            if link.state is None:
                link.state = int(s.get("State", 0))
            self.heartbeat[key.node] = {**s, "tick": self.ticks}
        elif fn == "Emergency":
            link.fault_code = int(s.get("FaultCode", 0))
            link.fault_data = float(s.get("FaultData", math.nan))
            self.emergencies.append({"node": key.node, "FaultCode": link.fault_code,
                                     "FaultData": s.get("FaultData"), "tick": self.ticks})
        elif fn == "Diagnostics":
            link.diag.update(s)
            self.diagnostics[key.node] = {**s, "tick": self.ticks}
        return res

    def _feedback(self, link: NodeView, s: dict[str, Any], t_rx: float) -> bool:
        tick = int(s["Tick"])
        m = self.tick_modulo
        if link.tick is not None and self.mode == "realtime":
            # unwrap around the newest Tick by the receive timestamps (not by our processing time: frames
            # may wait while we compute): of step + j·M the one nearest to the elapsed time
            elapsed = (t_rx - link.t_rx) / self.period
            step = (tick - link.tick) % m
            step += round((elapsed - step) / m) * m
            if step <= 0:  # an older tick arriving late (or a repeat): never let it overwrite newer data
                link.stale += 1
                return False
            if step > 1:
                link.missed += step - 1
        link.tick = tick
        link.t_fb = time.monotonic()
        link.t_rx = t_rx
        link.y = float(s["Position"])
        link.v = float(s["Velocity"])
        link.state = int(s["State"])
        link.fb_count += 1
        if "Eccentricity" in s:  # FD: the diagnostics ride in the Feedback
            link.diag.update({k: s[k] for k in ("Eccentricity", "SpoolPosition", "CoilCurrent") if k in s})
        if self.last_sync is not None and self.mode != "realtime":
            if link.tick_offset is None:
                link.tick_offset = (tick - self.last_sync) % m
            if (self.last_sync + link.tick_offset - tick) % m == 0:
                link.got_tick = True
        fb = {**s, "tick": self.ticks}
        self.feedback[link.node] = fb
        if self.keep_history:
            self.history[link.node].append(fb)
        return True

    # ------------------------------------------------------------------ bus I/O
    def _bus(self) -> can.BusABC:
        if self.bus is None:
            raise RuntimeError("this client has no bus (bus=None): use command_frame/sync_frame/observe")
        return self.bus

    def send(self, msg: can.Message) -> can.Message:
        """Send one frame (stamped now: an answer can never carry an earlier receive timestamp)."""
        bus = self._bus()
        msg.timestamp = time.time()
        try:
            if self.rx is not None:
                self.rx.send(msg, self.send_timeout)
            else:
                bus.send(msg, timeout=self.send_timeout)
        except (can.CanError, OSError, ValueError) as exc:
            raise ConnectionError(f"cannot send on {self.bus_name}: {exc}") from exc
        if self.rx is not None and self.rx.echoes and self.mode == "fast":
            self._unechoed.append(time.monotonic_ns())
        if self.tap is not None:
            self.tap(msg)
        return msg

    def recv(self, timeout: float) -> can.Message | None:
        """One frame from the bus (after the acceptance filter), None after ``timeout`` s."""
        try:
            return self._bus().recv(timeout)
        except (can.CanError, OSError, ValueError) as exc:
            raise ConnectionError(f"receive failed on {self.bus_name}: {exc}") from exc

    def command(self, node: int, mode: int, setpoint: float = 0.0, fault_reset: bool = False) -> can.Message:
        """Send :meth:`command_frame` (this tick's Command of ``node``)."""
        msg = self.send(self.command_frame(node, mode, setpoint, fault_reset))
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
        """Send :meth:`sync_frame`."""
        self._sync_msg = self.send(self.sync_frame())
        return self._sync_msg

    def poll(self, timeout: float = 0.0) -> list[Decoded]:
        """Read what the bus holds (waiting up to ``timeout`` s for the first frame); returns it decoded."""
        out: list[Decoded] = []
        msg = self.recv(timeout)
        while msg is not None:
            res = self.observe(msg)
            if isinstance(res, Decoded):
                out.append(res)
            msg = self.recv(0.0)
        return out

    def drain(self, timeout: float) -> int:
        """Process frames until ``timeout`` s pass with nothing new (0: what is queued); returns the count."""
        n = 0
        deadline = time.monotonic() + timeout
        while True:
            msg = self.recv(max(0.0, deadline - time.monotonic()))
            if msg is None:
                return n
            n += 1
            self.observe(msg)

    def wait_feedback(self, nodes: Iterable[int] | None = None, timeout: float | None = None
                      ) -> dict[int, dict[str, Any]]:
        """Wait until a new Feedback of each node arrived; TimeoutError naming the silent nodes."""
        want = set(self.nodes if nodes is None else nodes)
        limit = self.timeout if timeout is None else timeout
        end = time.monotonic() + limit
        before = {n: self.links[n].fb_count for n in want}
        while True:
            silent = {n for n in want if self.links[n].fb_count == before[n]}
            if not silent:
                break
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no Feedback from node {', '.join(map(str, sorted(silent)))} on "
                                   f"{self.bus_name} within {limit:g} s (tick {self.ticks})")
            msg = self.recv(left)
            if msg is not None:
                self.observe(msg)
        self.poll(0.0)
        return {n: self.feedback[n] for n in sorted(want)}

    def wait_tick(self, timeout: float | None = None) -> list[int]:
        """Lockstep/fast: process frames until every node's Feedback answering the newest SYNC is in;
        returns the nodes that missed it within ``timeout`` s (their Tick offset is then re-taken)."""
        links = self.links.values()
        deadline = time.monotonic() + (self.timeout if timeout is None else timeout)
        while not all(link.got_tick for link in links):
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            msg = self.recv(remaining)
            if msg is not None:
                self.observe(msg)
        # the deadline can pass while *this* process was stalled, the answer queued: read it before "missed"
        while not all(link.got_tick for link in links):
            msg = self.recv(0.0)
            if msg is None:
                break
            self.observe(msg)
        missing = [link.node for link in links if not link.got_tick]
        for n in missing:  # the device may have missed our SYNC: its tick then lags ours for good
            self.links[n].tick_offset = None
        return missing

    # ------------------------------------------------------------------ closed loop
    def step(self, n: int = 1, *, feedback: bool = True) -> dict[int, dict[str, Any]]:
        """Advance ``n`` device ticks (module docstring); returns the newest Feedback per node.

        Send this tick's Commands before calling it. ``feedback=False`` (lockstep/fast) does not wait for
        Feedback, e.g. with a ``drop_feedback`` fault or a FeedbackRateDivider > 1. TimeoutError when a
        node's Feedback of the tick does not come within ``timeout``.
        """
        for _ in range(n):
            self.ticks += 1
            if self.mode == "realtime":
                self.wait_feedback()
                continue
            emu = self.emulator
            target = emu.tick + 1 if emu is not None else 0
            self.sync()
            if self.mode == "fast":
                assert emu is not None
                self._wait_echoes()
                emu.step(1)
            elif emu is not None and emu.spec is not None and not emu.process:
                self._wait_sent(emu, target)
            if feedback:
                missing = self.wait_tick()
                if missing:
                    raise TimeoutError(
                        f"no Feedback answering SYNC {self.last_sync} from node "
                        f"{', '.join(map(str, missing))} on {self.bus_name} within {self.timeout:g} s "
                        f"(tick {self.ticks})")
            self.poll(0.0)
        return {k: self.feedback[k] for k in self.nodes if k in self.feedback}

    def _wait_echoes(self) -> None:
        """A bus that loops our sends back (udp_multicast): once they are all back in our socket, the kernel
        has put them into the emulator's socket too, so the tick it runs next takes them."""
        rx = self.rx
        if rx is None:  # unfiltered: our SYNC comes back as a frame (after the Commands sent before it)
            if type(self.bus).__name__ == "UdpMulticastBus" and self._sync_msg is not None:
                self._wait_frame(self._sync_msg)
            return
        if not rx.echoes or not self._unechoed:
            return
        # RxPath forgets a send it has not seen back within ECHO_WINDOW_NS (the kernel dropped it): expect
        # only those it still remembered when the last frame (our SYNC) went out
        last = self._unechoed[-1]
        want = self._echo_base + sum(1 for t in self._unechoed if t + ECHO_WINDOW_NS >= last)
        self._unechoed.clear()
        end = time.monotonic() + self.timeout
        while rx.own_echo < want:
            left = end - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"{self.bus_name} did not loop {want - rx.own_echo} of our frames back "
                                   f"within {self.timeout:g} s")
            msg = self.recv(min(left, 1e-3))  # echoes are dropped inside recv: look at the count often
            if msg is not None:
                self.observe(msg)
        self._echo_base = max(want, rx.own_echo)

    def _wait_frame(self, sent: can.Message) -> None:
        end = time.monotonic() + self.timeout
        key = (sent.arbitration_id, bytes(sent.data))
        while True:
            msg = self.recv(max(0.0, end - time.monotonic()))
            if msg is None:
                raise TimeoutError(f"{self.bus_name} did not loop our SYNC back within {self.timeout:g} s")
            if not msg.is_extended_id and (msg.arbitration_id, bytes(msg.data)) == key:
                return
            self.observe(msg)

    def _wait_sent(self, emu: Emulator, target: int) -> None:
        """Lockstep: wait until the emulator ran tick ``target`` and sent all of its frames, so that the
        next SYNC never overtakes a Diagnostics or Heartbeat frame of this tick on the bus (the trace then
        assigns every device frame to the SYNC it answers, as ``ieha-ctl verify`` expects)."""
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

    # ------------------------------------------------------------------ device state machine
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
        raise TimeoutError(f"nodes not ENABLED after {timeout_ticks} ticks: {self._why()}")

    def reset_fault(self, nodes: Iterable[int] | None = None, timeout_ticks: int = 1000) -> int:
        """Clear FAULT: Mode DISABLED with FaultReset 0, then 1 (the rising edge) until no node is in FAULT,
        then 0 again. Returns the ticks it took; TimeoutError (naming the fault) if one stays in FAULT."""
        todo = list(self.nodes if nodes is None else nodes)
        for n in todo:
            self.disable(n, fault_reset=False)
        self.step()
        for k in range(1, timeout_ticks + 1):
            for n in todo:
                self.disable(n, fault_reset=True)
            self.step()
            if all(self.state(n) != FAULT for n in todo):
                for n in todo:
                    self.disable(n, fault_reset=False)
                self.step()
                return k + 2
        raise TimeoutError(f"still in FAULT after {timeout_ticks} ticks of FaultReset: {self._why(todo)}")

    def _why(self, nodes: Iterable[int] | None = None) -> str:
        return ", ".join(f"{n}: state {self.state(n)} fault {self.fault_code(n)}"
                         for n in (self.nodes if nodes is None else nodes))
