"""The bus runners: realtime, lockstep and fast loops around one Engine per bus.

One process can serve several buses (a :class:`Link` each: bus spec, open bus, Engine for the nodes on it);
all links tick together in realtime and fast mode, and each on its own SYNC in lockstep mode.

* realtime: absolute deadlines (``scheduler.Schedule``), sleep to a margin then spin, frames received while
  waiting, skipped slots counted; frames whose transmission the Engine scheduled later in the tick (fault
  delay/jitter, ``--bus-timing``) wait in a heap and leave at their time.
* lockstep: a tick per SYNC received, its frames sent right after (CANopen synchronous PDOs).
* fast: a simulated clock, one tick after another as fast as the CPU allows.

Robustness: nothing a bus delivers reaches the loop as an exception (the Engine never raises on input). A
bus that fails (receive or repeated send errors) is closed, reported, and reopened with exponential
backoff while the devices keep ticking (their watchdogs see the silence, as a real device would); if it is
not back within ``bus_timeout_s`` the run ends with :class:`BusLost`.
"""

from __future__ import annotations

import contextlib
import gc
import heapq
import itertools
import queue
import select
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO

import can

from dbc.ids import SYNC_ID, device_rx_ids, device_tx_ids
from dbc.rxfilter import RxPath
from dbc.transport import BusError, enlarge_receive_buffer, open_bus

from . import clock as clk
from .buses import BusSpec
from .metrics import Counters, TickMetrics
from .scheduler import Schedule, wait_until

try:
    from can.interfaces.virtual import VirtualBus
except ImportError:  # pragma: no cover - python-can always ships it
    VirtualBus = None

RCVBUF = 8 << 20  # ~1 s of a full classic bus (8 000 frames/s at ~1 KiB of socket memory each)
MAX_SEND_ERRORS = 20  # consecutive send failures that mean the bus is gone (a full queue is not)


def virtual_send(bus: Any, msg: can.Message, timeout: float | None) -> None:
    """``VirtualBus.send`` without its ``deepcopy`` of the frame (~10 µs each, more than a device tick).

    The same queues get the same copies (a new ``can.Message`` with its own ``bytearray``; ``timestamp``,
    ``channel`` and ``is_rx`` set as python-can's virtual bus sets them), and the same errors are raised.
    Only for a bus whose class is exactly python-can's ``VirtualBus`` (see :func:`_is_virtual`)."""
    if not bus._open:
        raise can.CanOperationError("Cannot operate on a closed bus")
    ts = msg.timestamp if bus.preserve_timestamps else time.time()
    own = bus.queue
    own_too = bus.receive_own_messages
    aid, ext, remote, err = msg.arbitration_id, msg.is_extended_id, msg.is_remote_frame, msg.is_error_frame
    dlc, data, fd, brs, esi = msg.dlc, msg.data, msg.is_fd, msg.bitrate_switch, msg.error_state_indicator
    all_sent = True
    for q in bus.channel:
        if q is own and not own_too:
            continue
        copy = can.Message(
            timestamp=ts, arbitration_id=aid, is_extended_id=ext, is_remote_frame=remote, is_error_frame=err,
            channel=bus.channel_id, dlc=dlc, data=bytearray(data), is_fd=fd, is_rx=q is not own,
            bitrate_switch=brs, error_state_indicator=esi,
        )  # fmt: skip
        try:
            q.put(copy, True, timeout)
        except queue.Full:
            all_sent = False
    if not all_sent:
        raise can.CanOperationError("Could not send message to one or more recipients")


def _is_virtual(bus: Any) -> bool:
    """python-can's own ``VirtualBus`` (not a subclass, which may send differently), open, unfiltered,
    with the attributes :func:`virtual_send` and the fast-mode drain rely on."""
    return (
        bus.__class__ is VirtualBus
        and getattr(bus, "_open", False)
        and getattr(bus, "_filters", None) is None
        and isinstance(getattr(bus, "queue", None), queue.Queue)
        and hasattr(bus.queue, "queue")
    )


def _is_bad_input(e: BaseException) -> bool:
    """A receive error caused by what arrived (python-can could not unpack it), not by the bus itself:
    anything whose cause chain holds no OSError (a socket error means the bus is gone)."""
    seen = 0
    while e is not None and seen < 5:
        if isinstance(e, OSError):
            return False
        e = e.__cause__ or e.__context__
        seen += 1
    return seen > 1


class BusLost(BusError):
    """A bus that stayed unusable for longer than the configured time; one-line message (a RuntimeError)."""


@dataclass
class Link:
    """One bus and the Engine of the nodes on it."""

    spec: BusSpec
    engine: Any  # emulator.engine.Engine
    bus: can.BusABC | None = None
    opener: Callable[[BusSpec], can.BusABC] = open_bus
    rx: list[can.Message] = field(default_factory=list)
    counters: Counters = field(default_factory=Counters)
    lost_since_ns: int | None = None
    retry_at_ns: int = 0
    backoff_s: float = 0.05
    send_errors: int = 0
    attempts: int = 0  # failed reopen attempts since the bus was lost
    virtual: bool = False  # python-can's VirtualBus, open and unfiltered: cheap send and drain (fast mode)
    rxp: RxPath | None = None  # acceptance filter and echo bookkeeping of the open bus
    rx_counts: Counters = field(default_factory=Counters)  # of buses closed since (own_echo, filtered, ...)
    rcvbuf: int | None = None  # receive buffer granted [bytes]
    rx_method: str | None = None  # how the last open bus filtered ("kernel", "udp", None): kept after close

    def name(self) -> str:
        return self.spec.describe()

    def attach(self) -> None:
        """Receive filter and buffer on the just-opened bus: exactly the IDs the nodes consume, plus their
        own transmit IDs (a frame there that we did not send is a duplicate node or a spoofer)."""
        bus = self.bus
        self.virtual = _is_virtual(bus)
        nodes = self.engine.nodes
        extra = getattr(self.engine, "extra_rx_ids", frozenset())  # e.g. NMT for the CANopen profile
        self.rxp = RxPath(bus, device_rx_ids(nodes) | device_tx_ids(nodes) | extra)
        self.rx_method = self.rxp.method
        try:
            self.rcvbuf = enlarge_receive_buffer(bus, RCVBUF)
        except OSError:
            self.rcvbuf = None

    def detach(self) -> None:
        """Fold the closing bus's receive counts into the link's totals."""
        rxp, self.rxp = self.rxp, None
        if rxp is not None:
            self.rx_counts.update(self._rxp_counts(rxp))

    @staticmethod
    def _rxp_counts(rxp: RxPath) -> dict[str, int]:
        out = {"own_echo": rxp.own_echo, "filtered": rxp.discarded}
        drops = rxp.drops()
        if drops is not None:
            out["kernel_dropped"] = drops
        return out

    def rx_totals(self) -> dict[str, int]:
        """Frames handled before the Engine: own echoes, filtered out, dropped by the kernel (full buffer)."""
        tot = Counters(self.rx_counts)
        if self.rxp is not None:
            tot.update(self._rxp_counts(self.rxp))
        return dict(tot)


class Runner:
    """Runs links in one mode until the duration, ``stop`` or a lost bus ends it."""

    def __init__(
        self,
        links: list[Link],
        mode: str = "realtime",
        rate: float = 1000.0,
        duration_s: float | None = None,
        margin_us: float = 200.0,
        spin: bool = True,
        bus_timeout_s: float = 10.0,
        metrics_capacity: int = 1 << 17,
        log: TextIO | None = None,
        stop: threading.Event | None = None,
        on_tick: Callable[[int], None] | None = None,
        tx_phase_us: float = 0.0,
    ) -> None:
        if mode not in ("realtime", "lockstep", "fast"):
            raise ValueError(f"unknown mode {mode!r}")
        if rate <= 0:
            raise ValueError("rate must be > 0")
        self.links = links
        self.mode = mode
        self.rate = rate
        self.period_ns = round(1e9 / rate)
        self.duration_s = duration_s
        self.margin_ns = int(margin_us * 1000)
        self.tx_phase_ns = int(tx_phase_us * 1000)
        if not 0 <= self.tx_phase_ns < self.period_ns:
            raise ValueError(f"tx phase {tx_phase_us:g} µs must be >= 0 and shorter than the period")
        self.spin = spin
        self.bus_timeout_ns = int(bus_timeout_s * 1e9)
        self.metrics = TickMetrics(self.period_ns, metrics_capacity)
        self.log = log if log is not None else sys.stderr
        self.stop = stop or threading.Event()
        self.on_tick = on_tick
        self.schedule: Schedule | None = None
        self.start_at_ns: int | None = None  # realtime: CLOCK_MONOTONIC time of slot 0 (workers agree on it)
        self._tx: list[tuple[int, int, Link, can.Message]] = []
        self._seq = itertools.count()
        self.started_ns = 0
        self.ended_ns = 0
        self.slots = 0
        self.rt_throttled = 0
        self.stop_requested_ns: int | None = None
        self.tx_phase_missed = 0

    # --- bus I/O -----------------------------------------------------------------------------
    def open(self) -> None:
        for link in self.links:
            if link.bus is None:
                link.bus = link.opener(link.spec)
            link.attach()

    def close(self) -> None:
        for link in self.links:
            if link.bus is not None:
                link.detach()
                with contextlib.suppress(Exception):
                    link.bus.shutdown()
                link.bus = None

    def _lost(self, link: Link, why: str) -> None:
        now = time.monotonic_ns()
        if link.lost_since_ns is None:
            link.lost_since_ns = now
            link.counters["bus.lost"] += 1
            print(f"ieha-emu: bus {link.name()} failed ({why}); retrying", file=self.log, flush=True)
        try:
            if link.bus is not None:
                link.detach()
                link.bus.shutdown()
        except Exception:
            pass
        link.bus = None
        link.virtual = False
        link.retry_at_ns = now + int(link.backoff_s * 1e9)

    def _maybe_reconnect(self, link: Link, now: int) -> None:
        if link.bus is not None or now < link.retry_at_ns:
            return
        assert link.lost_since_ns is not None
        try:
            link.bus = link.opener(link.spec)
        except (BusError, can.CanError, OSError) as e:
            link.counters["bus.reconnect_failed"] += 1
            link.attempts += 1
            if now - link.lost_since_ns > self.bus_timeout_ns and link.attempts >= 2:
                raise BusLost(
                    f"bus {link.name()} did not come back within {self.bus_timeout_ns / 1e9:g} s: {e}"
                ) from None
            link.backoff_s = min(link.backoff_s * 2, 1.0)
            link.retry_at_ns = now + int(link.backoff_s * 1e9)
            return
        link.attach()
        down = (now - link.lost_since_ns) / 1e9
        print(f"ieha-emu: bus {link.name()} back after {down:.2f} s", file=self.log, flush=True)
        link.counters["bus.recovered"] += 1
        link.lost_since_ns = None
        link.backoff_s = 0.05
        link.send_errors = 0
        link.attempts = 0

    def _recv(self, link: Link, timeout: float) -> can.Message | None:
        if link.bus is None:
            if timeout > 0:
                time.sleep(min(timeout, 0.001))
            return None
        try:
            msg = link.bus.recv(timeout)
        except (can.CanError, OSError, ValueError, TypeError) as e:
            if _is_bad_input(e):
                link.counters["rx.undecodable"] += 1  # e.g. a datagram on the port that is no CAN frame
                return None
            self._lost(link, f"receive: {e}")
            return None
        if msg is not None:
            rxp = link.rxp
            if rxp is not None and rxp.echoes and rxp.is_echo(msg):
                return msg  # our own send looped back (counted by rxp)
            link.rx.append(msg)
            if (
                self.mode == "lockstep"
                and msg.arbitration_id == SYNC_ID
                and not msg.is_extended_id
                and not self._done(self.metrics.n)
            ):
                self._tick_lockstep(link)
        return msg

    def _send(self, link: Link, msg: can.Message) -> None:
        if link.bus is None:
            link.counters["tx.bus_down"] += 1
            return
        bus = link.bus
        try:
            rxp = link.rxp
            if bus.__class__ is VirtualBus and link.virtual and not (rxp is not None and rxp.echoes):
                virtual_send(bus, msg, 0.005)
            elif rxp is not None:
                rxp.send(msg, 0.005)
            else:
                bus.send(msg, timeout=0.005)
            link.send_errors = 0
            link.counters["tx.frames"] += 1
        except (can.CanError, OSError, ValueError) as e:
            link.counters["tx.errors"] += 1
            link.send_errors += 1
            if link.send_errors >= MAX_SEND_ERRORS:
                self._lost(link, f"send: {e}")

    def _poll(self, timeout: float) -> None:
        """Receive (blocking up to ``timeout``) and send the frames that are due."""
        self._flush_due()
        if self._tx:
            timeout = max(0.0, min(timeout, (self._tx[0][0] - time.monotonic_ns()) * 1e-9))
        if len(self.links) == 1:
            link = self.links[0]
            if self._recv(link, timeout) is not None:
                while self._recv(link, 0.0) is not None:
                    pass
        else:
            self._poll_many(timeout)
        self._flush_due()

    def poll_fast(self) -> None:
        """Fast mode: take every frame each bus holds now (nothing is scheduled for later in fast mode).

        python-can's ``VirtualBus`` is drained straight from its queue (its ``recv`` costs ~2 µs a frame
        plus one for the final empty poll; the frames are the same objects ``recv`` would return)."""
        if self._tx:
            self._flush_due()
        for link in self.links:
            bus = link.bus
            if (
                link.virtual
                and bus.__class__ is VirtualBus
                and bus._open
                and bus._filters is None
                and not (link.rxp is not None and link.rxp.echoes)
            ):
                q = bus.queue
                pending, get, rx = q.queue, q.get_nowait, link.rx
                while pending:
                    try:
                        rx.append(get())
                    except queue.Empty:  # pragma: no cover - only this thread reads the queue
                        break
            elif self._recv(link, 0.0) is not None:
                while self._recv(link, 0.0) is not None:
                    pass

    def _poll_many(self, timeout: float) -> None:
        """Several buses: wait on all their sockets at once where every open bus has one (select), else
        in short sleeps; then drain every bus."""
        fds = []
        open_links = [ln for ln in self.links if ln.bus is not None]
        for link in open_links:
            try:
                fd = link.bus.fileno()
            except (NotImplementedError, OSError, AttributeError):
                fd = -1
            if fd >= 0:
                fds.append(fd)
        if fds and len(fds) == len(open_links):
            with contextlib.suppress(OSError, ValueError):  # a broken socket shows in the receive below
                select.select(fds, [], [], timeout)
        elif timeout > 0:
            time.sleep(min(timeout, 0.0002))
        for link in self.links:
            while self._recv(link, 0.0) is not None:
                pass

    def _flush_due(self) -> None:
        now = time.monotonic_ns()
        while self._tx and self._tx[0][0] <= now:
            _, _, link, msg = heapq.heappop(self._tx)
            self._send(link, msg)

    def _emit(self, link: Link, scheduled: list[tuple[int, can.Message]], base_ns: int) -> int:
        """Send now what is due, queue the rest (realtime: at ``base_ns`` + each frame's offset)."""
        now = time.monotonic_ns()
        for offset, msg in scheduled:
            if self.mode != "realtime" or base_ns + offset <= now:
                self._send(link, msg)
            else:
                heapq.heappush(self._tx, (base_ns + offset, next(self._seq), link, msg))
        return len(scheduled)

    # --- modes -------------------------------------------------------------------------------
    def run(self) -> None:
        self.started_ns = time.monotonic_ns()
        try:
            {"realtime": self._run_realtime, "lockstep": self._run_lockstep, "fast": self._run_fast}[
                self.mode
            ]()
        finally:
            self.ended_ns = time.monotonic_ns()
            while self._tx:  # frames already scheduled still leave
                _, _, link, msg = heapq.heappop(self._tx)
                self._send(link, msg)

    def _tick_links(self, wake: int, deadline: int, timed: bool) -> None:
        t0 = time.monotonic_ns()
        n_in = n_out = 0
        outs = []
        for link in self.links:
            frames, link.rx = link.rx, []
            n_in += len(frames)
            outs.append((link, link.engine.tick_scheduled(frames)))
        t1 = time.monotonic_ns()
        base = t0
        if self.tx_phase_ns and timed:
            # frames leave at a fixed phase of the slot, like a device's TX timer: the compute time's
            # jitter stays off the wire (if the tick took longer, they leave at once, counted)
            base = deadline + self.tx_phase_ns
            if t1 > base:
                self.tx_phase_missed += 1
                base = t1
        for link, sched in outs:
            n_out += self._emit(link, sched, base)
        self.metrics.record(self.slots, wake, deadline, t1 - t0, n_in, n_out, timed=timed)
        if self.on_tick is not None:
            self.on_tick(self.metrics.n)

    def _done(self, ticks: int) -> bool:
        """Stop requested, or the duration reached: device ticks in lockstep/fast mode, wall-clock slots
        (executed + skipped) in realtime mode."""
        if self.stop.is_set():
            return True
        if self.duration_s is None:
            return False
        if self.mode == "realtime" and self.schedule is not None:
            return self.schedule.slot >= round(self.duration_s * self.rate)
        return ticks >= round(self.duration_s * self.rate)

    def request_stop(self) -> None:
        """Signal-handler safe: the loop notices within one wait (≤ one period, 20 ms in lockstep)."""
        if self.stop_requested_ns is None:
            self.stop_requested_ns = time.monotonic_ns()
        self.stop.set()

    def _run_realtime(self) -> None:
        from .rt import is_fifo

        clk.set_timer_slack(1)
        gc.collect()
        gc.freeze()  # start-up objects (model, codec, numba) never again scanned by a collection in the loop
        fifo = is_fifo()
        first = self.start_at_ns if self.start_at_ns is not None else time.monotonic_ns() + self.period_ns
        sched = self.schedule = Schedule(self.period_ns, first)
        last_sleep_ns = time.monotonic_ns()
        while not self._done(self.metrics.n):
            deadline = sched.deadline_ns
            before = time.monotonic_ns()
            wake = wait_until(deadline, self.margin_ns, self._poll, spin=self.spin, stop=self.stop.is_set)
            if self.stop.is_set():
                break
            if deadline - before > self.margin_ns:
                last_sleep_ns = wake
            elif fifo and wake - last_sleep_ns > 100 * self.period_ns:
                # Under SCHED_FIFO an overloaded loop would never sleep and starve the machine: yield 1 ms.
                time.sleep(0.001)
                self.rt_throttled += 1
                last_sleep_ns = time.monotonic_ns()
            while True:  # drain what arrived during the spin
                n = sum(len(link.rx) for link in self.links)
                self._poll(0.0)
                if sum(len(link.rx) for link in self.links) == n:
                    break
            self.slots = sched.slot
            self._tick_links(wake, deadline, timed=True)
            if self.tx_phase_ns and self._tx and self._tx[0][0] > time.monotonic_ns():
                tx_due = self._tx[0][0]
                sent = wait_until(tx_due, self.margin_ns, self._poll, spin=self.spin, stop=self.stop.is_set)
                self._flush_due()
                self.metrics.tx_lateness.add(sent - tx_due)
            now = time.monotonic_ns()
            for link in self.links:
                self._maybe_reconnect(link, now)
            sched.advance(now)
            if self.duration_s is not None:
                end = round(self.duration_s * self.rate)
                if sched.slot > end:  # slots skipped past the end of the run were not missed
                    sched.overruns -= sched.slot - end
                    sched.slot = end
        self.slots = sched.slot

    def _tick_lockstep(self, link: Link) -> None:
        frames, link.rx = link.rx, []
        t0 = time.monotonic_ns()
        n_out = self._emit(link, link.engine.tick_scheduled(frames), t0)
        t1 = time.monotonic_ns()
        self.slots += 1
        self.metrics.record(self.slots, t0, t0, t1 - t0, len(frames), n_out, timed=False)
        if self.on_tick is not None:
            self.on_tick(self.metrics.n)

    def _run_lockstep(self) -> None:
        while not self._done(self.metrics.n):
            self._poll(0.02)
            now = time.monotonic_ns()
            for link in self.links:
                self._maybe_reconnect(link, now)

    def _run_fast(self) -> None:
        sim = clk.SimClock(0)
        while not self._done(self.metrics.n):
            self.poll_fast()
            deadline = sim.now_ns()
            self.slots = self.metrics.n
            self._tick_links(deadline, deadline, timed=False)
            sim.advance(self.period_ns)
            for link in self.links:
                if link.bus is None:
                    self._maybe_reconnect(link, time.monotonic_ns())

    # --- results -----------------------------------------------------------------------------
    def elapsed_s(self) -> float:
        end = self.ended_ns or time.monotonic_ns()
        return max(0.0, (end - self.started_ns) / 1e9)
