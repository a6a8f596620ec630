"""The bus-free core: CAN frames in, one device tick, CAN frames out.

Every runner (realtime, lockstep, fast) and the in-process API call :meth:`Engine.tick` (or
:meth:`Engine.tick_scheduled`) once per device tick with the frames received since the previous tick, in
arrival order. Nothing here reads a clock or touches a bus, so a recorded frame sequence replays into a new
Engine bit-exactly (``emulator.replay.replay_commands``).

Receive side (``emulator.engine_rx``; never raises on any input): each frame is decoded by the DBC codec
with the E2E receiver state of its node (per-node receivers, so each device's ``E2EMaxCounterDelta`` is its
own N). The tick's
ordinary Commands are decoded together by ``dbc.batch.CommandBatch`` straight into the device's input
arrays (``DeviceBatch.io``); any frame it cannot take goes through the per-frame route, in arrival
order and on the same E2E state, so every verdict is the codec's.

* ``Command`` for a hosted node: the last valid one of the tick is latched and handed to the firmware
  (earlier ones of the same tick are counted as superseded); each rejection (crc, counter, wrong_dlc,
  out_of_range, nan, malformed) is counted and passed to the firmware, whose E2E monitor counts them.
* ``ParamRequest`` for a hosted node: passed to the firmware; answered by ``ParamResponse`` this tick.
* ``SYNC``: counted (the lockstep runner ticks on it; its arrival closes the tick's command window).
* Anything else is counted and ignored: other nodes' frames, unknown IDs, malformed frames, and frames on
  a hosted node's own transmit IDs (``rx.foreign_on_own_id``, per node in :meth:`Engine.summary`): the
  runner removes our own echoes by what it sent before they get here, so such a frame came from someone
  else — a second device with the same node ID or a spoofer.

Transmit side: the frames due this tick on the DBC's cycle times — Feedback every ``FeedbackRateDivider``
ticks (a device parameter, writable over the bus), Diagnostics every ``GenMsgCycleTime`` (10 ms) and
Heartbeat every 100 ms, staggered by node ID so that nodes do not all burst in one tick, Emergency and
ParamResponse on event. In the FD profile the diagnostics signals ride in the one Feedback frame. The cyclic
frames of all nodes are encoded in one call each (``dbc.batch.FrameBatch``) from the device's output arrays
(``emulator.engine_io``), the events per frame. Then the transmit-side faults (``emulator.engine_faults``)
and, with ``bus_timing``, pacing to the wire time in ID order.

Lock-step semantics (docs/architecture.md): the frames passed to tick k are those received between SYNC
k−1 and SYNC k; tick k runs on them and its Feedback carries ``Tick`` = k (mod the signal's range).
Ticks count from 0 (the device's own tick counter, = time × rate): the first SYNC runs tick 0, so a
controller whose ``SyncCounter`` starts at 0 sees Tick = SyncCounter. ``tick_count`` = ticks run so far.
"""

from __future__ import annotations

import heapq
import itertools
import math
from collections.abc import Iterable, Sequence
from typing import Any

import can
import numpy as np

from dbc.batch import BatchSender, CommandBatch, FrameBatch, message_factory, messages_factory
from dbc.codec import Codec, EncodeError, shared_codec
from dbc.routes import tx_route
from firmware_model.device import DeviceBatch, NodeOutput
from firmware_model.firmware import REJECTION_REASONS
from firmware_model.firmware_params import ParamRequest
from firmware_model.plant_params import IEHAParams

from . import bustiming, engine_faults, engine_io, engine_rx
from .faults import Fault
from .metrics import Counters

RX_FUNCTIONS = engine_rx.RX_FUNCTIONS
TX_FUNCTIONS = ("Emergency", "Feedback", "Diagnostics", "ParamResponse", "Heartbeat")

_TX_ORDER = ("Emergency", "ParamResponse", "Feedback", "Diagnostics", "Heartbeat")  # per node, as _encode


def _offset(frame: tuple[int, can.Message]) -> int:
    return frame[0]


def _col_batch(x: tuple[int, int, Any]) -> tuple[int, int]:
    return x[0], x[1]


class Engine:
    """One bus's worth of devices (up to 16 nodes, one ``DeviceBatch``) behind the DBC protocol.

    Args:
        nodes: node IDs 1..16 hosted here.
        params: plant parameters, an ``IEHAParams`` (one for all nodes) or a sequence of them (one per node).
        seed: seeds the sensor noise (in the model) and the fault draws (here, a separate stream).
        fd: the CAN FD profile (``dbc/ieha_fd.dbc``).
        faults: :class:`emulator.faults.Fault` windows; more can be added with :meth:`inject`.
        firmware_params: ``FirmwareParams`` (one or a sequence).
        rate: tick rate [Hz]; converts cycle times (ms) to ticks and µs delays to ticks.
        bus_timing: pace the tick's frames to their wire time at ``bitrate`` (ID-priority order).
        bitrate, data_bitrate: bit/s, for wire times and bus load.

    The per-frame work is precomputed at construction (why: at 1 kHz × 16 nodes every µs of bookkeeping
    per frame is 1.6 % of a core): each received standard ID maps to what it is for this Engine and, for
    Command and SYNC, to the codec's compiled route with that node's E2E receiver; each transmitted
    (function, node) to its compiled route with the E2E sender (:mod:`dbc.routes`: frames the compiled path
    cannot take go through ``dbc.codec`` itself, so every verdict and every byte is the codec's). The
    usual frame and tick take shorter paths with the same results (tests/emulator/test_engine_paths.py): a
    Command the batch takes is queued after one lookup (:mod:`emulator.engine_rx`), and a tick with every
    Feedback, no event, no transmit fault and no pacing returns its messages with wire-cache keys known.
    """

    def __init__(
        self,
        nodes: Sequence[int],
        params: Any = None,
        seed: int = 0,
        fd: bool = False,
        faults: Iterable[Fault] | None = None,
        firmware_params: Any = None,
        rate: float = 1000.0,
        bus_timing: bool = False,
        bitrate: int = 1_000_000,
        data_bitrate: int = 5_000_000,
        codec: Codec | None = None,
    ) -> None:
        nodes = [int(n) for n in nodes]
        if not nodes or len(set(nodes)) != len(nodes) or any(not 1 <= n <= 16 for n in nodes):
            raise ValueError(f"nodes must be distinct IDs 1..16, got {nodes}")
        self.nodes = sorted(nodes)
        self.fd = fd
        self.rate = float(rate)
        self.period_ns = round(1e9 / self.rate)
        self.seed = int(seed)
        self.codec = codec if codec is not None else shared_codec(fd)
        self.device = DeviceBatch(
            self.nodes, params if params is not None else IEHAParams(), self.seed, firmware_params
        )
        self.bus_timing = bus_timing
        self.bitrate = bitrate
        self.data_bitrate = data_bitrate
        # the device's arrays (DeviceBatch.io) and its tick on them
        self.io, self._tick_io = self.device.io, self.device.tick_io
        io = self.io
        self._col = {n: self.device.index(n) for n in self.nodes}
        targets = {"Mode": (io.mode, None), "FaultReset": (io.reset, None),
                   "SpoolPositionSetpoint": (io.spool, io.has_spool),
                   "CoilCurrentSetpoint": (io.current, io.has_current)}  # fmt: skip
        deltas = [self._max_delta(n) for n in self.nodes]
        self._cmd = CommandBatch(
            self.codec, "Command", self.nodes, targets, io.cmd, io.rej, REJECTION_REASONS, deltas
        )
        self.receivers = self._cmd.receivers  # per node; the batch and the per-frame route share their state
        self.sender = BatchSender("Feedback", self.nodes)
        self.f_ext = dict.fromkeys(self.nodes, 0.0)
        self.faults: list[Fault] = list(faults or [])
        self.rng = np.random.default_rng([self.seed, 0xFA17])
        self.counters = Counters()
        self.foreign_on_own_id: Counters = Counters()  # per hosted node: frames on its TX IDs not ours
        self.tick_count = 0  # ticks run so far; the device tick of the last one is tick_count - 1
        self.sync_count = 0
        self.last_sync_counter: int | None = None
        self._outputs: dict[int, NodeOutput] | None = {}
        self._src = np.zeros((engine_io.N_ROWS, len(self.nodes)))
        self._held: list[tuple[int, int, int, can.Message]] = []  # (due tick, seq, offset ns, msg)
        self._seq = itertools.count()
        self._own_ids = {
            self.codec.frame_id(f, n) for f in TX_FUNCTIONS for n in self.nodes if self._has(f, n)
        }
        self._node_of: dict[int, tuple[str, int]] = {}
        for info in self.codec.messages():
            self._node_of[info.frame_id] = (info.function, info.node)
        self._every = {f: self._cycle_ticks(f) for f in ("Diagnostics", "Heartbeat")}
        self.tx_wire_ns = 0  # wire time of everything sent / received (bus load)
        self.rx_wire_ns = 0
        self._wire_cache: dict[tuple[int, bool, int], list[int]] = {}
        self._tick_mod = self.codec.tick_modulo()
        self._wire_counter: dict[int, int] = {}  # last alive counter on the wire per Feedback ID (faults)
        self._tx_key = {f: "tx." + f for f in TX_FUNCTIONS}
        self._dividers = np.array(
            [self._divider(n) for n in self.nodes], dtype=np.int64
        )  # FeedbackRateDivider
        self._device_faults_seen = False
        self._f_ext_pending: set[int] = set()
        self._preq: dict[int, list[ParamRequest]] = {}
        self._route = engine_rx.routes(self)
        self._tx_specs = {n: tuple(self._tx_spec(f, n) for f in _TX_ORDER) for n in self.nodes}
        self._tx_batches()
        self._fill = engine_io.filler(self._src, self.io, self._tick_mod)
        self._fault_split()

    # ------------------------------------------------------------------ helpers
    def _has(self, function: str, node: int) -> bool:
        try:
            self.codec.message(function, node)
            return True
        except KeyError:
            return False

    def _cycle_ticks(self, function: str) -> int:
        if not self._has(function, self.nodes[0]):
            return 0
        ms = self.codec.cycle_ms(function)
        return max(1, round(ms * self.rate / 1000.0)) if ms > 0 else 0

    def _max_delta(self, node: int) -> int:
        return int(self.device.e2e_max_counter_delta(node))

    def _divider(self, node: int) -> int:
        return max(1, int(self.device.feedback_divider(node)))

    def _tx_spec(self, function: str, node: int) -> tuple:
        """(the codec's compiled route or None if the profile has no such frame, function, node, counter
        key) of one transmitted frame. Only Feedback carries E2E; ParamValue is in the parameter's unit."""
        try:
            r = tx_route(
                self.codec, function, node, self.sender if function == "Feedback" else None,
                si=function != "ParamResponse", saturate=True,
            )  # fmt: skip
        except KeyError:
            r = None
        return (r, function, node, self._tx_key[function])

    def _tx_batches(self) -> None:
        """The batched encoders of the cyclic frames (:class:`dbc.batch.FrameBatch`), with the tick phase
        and period of each node: Feedback every FeedbackRateDivider ticks, Diagnostics / Heartbeat on their
        cycle, staggered by node ID."""
        nodes = np.array(self.nodes, dtype=np.int64)
        self._batches: list[tuple[str, FrameBatch, np.ndarray, np.ndarray, Any, Any]] = []
        self._keys: list[list[tuple[int, bool, int]]] = []
        self._many: list[Any] = []
        self._tx_keys: list[tuple[int, bool, int]] | None = None
        for f in ("Feedback", "Diagnostics", "Heartbeat"):
            if not self._has(f, self.nodes[0]):
                continue
            every = 0 if f == "Feedback" else self._every[f]
            if f != "Feedback" and not every:
                continue
            b = FrameBatch(self.codec, f, self.nodes, engine_io.sources(f, self.fd),
                           self.sender if f == "Feedback" else None, saturate=True)  # fmt: skip
            period = self._dividers if f == "Feedback" else np.full(len(self.nodes), every, dtype=np.int64)
            phase = np.zeros(len(self.nodes), dtype=np.int64) if f == "Feedback" else nodes
            # Diagnostics / Heartbeat: the node columns due at k % every (none: no kernel call that tick)
            due = None if f == "Feedback" else [
                [i for i, n in enumerate(self.nodes) if (t + n) % every == 0] for t in range(every)
            ]  # fmt: skip
            b.prepare(self._src, period, phase)  # compiled now, not in the first tick of a loop
            self._batches.append((f, b, period, phase, due, message_factory(b.is_fd, b.brs)))
            self._keys.append([(fid, b.is_fd, b.length) for fid in b.frame_ids])  # as wire_ns keys them
            self._many.append(messages_factory(b.is_fd, b.brs))

    @property
    def outputs(self) -> dict[int, NodeOutput]:
        """Each node's outputs of the last tick as ``NodeOutput`` (built on first access after a tick)."""
        if self._outputs is None:
            self._outputs = outs = self.device.outputs()
            for out in outs.values():  # as on the wire: Tick on its modulus, FD: the diagnostics in Feedback
                fb = out.feedback
                if self.fd:
                    for key, v in out.diagnostics.items():
                        fb.setdefault(key, v)
                fb["Tick"] = int(out.tick) % self._tick_mod
        return self._outputs

    WIRE_REFRESH = 32  # exact stuffing recomputed every 32nd frame of an ID (it costs ~20 µs a frame)

    def wire_ns(self, msg: can.Message) -> int:
        """Wire time of a frame at this bus's bitrates [ns]: exact (stuffing included) for the first and
        every ``WIRE_REFRESH``-th frame of an ID, the last exact value of that ID in between. Stuffing
        changes a frame by a few bits (< 3 % of its length), so the bus-load figure stays within that."""
        key = (msg.arbitration_id, msg.is_fd, len(msg.data))
        entry = self._wire_cache.get(key)
        if entry is None or entry[1] >= self.WIRE_REFRESH:
            return self._wire_exact(msg, key)
        entry[1] += 1
        return entry[0]

    def _wire_exact(self, msg: can.Message, key: tuple[int, bool, int]) -> int:
        w = bustiming.wire_ns(msg, self.bitrate, self.data_bitrate)
        if len(self._wire_cache) > 10_000:
            self._wire_cache.clear()
        self._wire_cache[key] = [w, 1]
        return w

    # ------------------------------------------------------------------ API
    def inject(self, fault: Fault) -> None:
        """Add a fault window (its ticks are device ticks of this engine)."""
        self.faults.append(fault)
        self._fault_split()

    def set_external_force(self, node: int, newtons: float) -> None:
        """External load force F_c on the cylinder [N] (eq. 17), from the next tick on."""
        if node not in self.f_ext:
            raise KeyError(f"node {node} is not hosted here (nodes {self.nodes})")
        if not math.isfinite(newtons):
            raise ValueError("force must be finite")
        self.f_ext[node] = float(newtons)
        self._f_ext_pending.add(node)

    def state(self, node: int) -> dict[str, Any]:
        """True state of a node: Y, Ydot, P_A, P_B, E, X, i_coil (SI) + firmware state and fault code."""
        if node not in self.f_ext:
            raise KeyError(f"node {node} is not hosted here (nodes {self.nodes})")
        return dict(self.device.true_state(node))

    def tick(self, frames_in: Sequence[can.Message] = ()) -> list[can.Message]:
        """One device tick: decode ``frames_in``, run the devices, return the frames to send, in order."""
        frames, plain = self._step(frames_in)
        return frames if plain else [m for _, m in frames]

    def tick_scheduled(self, frames_in: Sequence[can.Message] = ()) -> list[tuple[int, can.Message]]:
        """Like :meth:`tick`, with each frame's send offset [ns] after the start of the tick (0 = now).

        Offsets come from transmit faults (sub-tick delay, jitter) and ``bus_timing``; frames delayed past
        the tick are held and come out of a later tick.
        """
        frames, plain = self._step(frames_in)
        return [(0, m) for m in frames] if plain else frames

    def _step(self, frames_in: Sequence[can.Message]) -> tuple[list[Any], bool]:
        """The tick: (its messages, True) when all go now (the usual tick: no transmit fault, no pacing),
        else ((offset, message) list, False)."""
        k = self.tick_count  # the device tick about to run (0-based, = time in ticks)
        io = self.io
        self._receive(frames_in)
        if self._f_ext_pending:
            for n in self._f_ext_pending:
                io.f_ext[self._col[n]] = self.f_ext[n]
            self._f_ext_pending.clear()
        if len(self.faults) != self._n_faults:  # the list was changed behind inject()
            self._fault_split()
        if self._dev_faults or self._device_faults_seen:
            self._apply_device_faults(k)
        preq = self._preq
        if preq:
            self._preq = {}
            self._tick_io(preq)
        else:
            self._tick_io()
        self._outputs = None
        self.tick_count += 1
        if preq:
            for i, n in enumerate(self.nodes):  # E2EMaxCounterDelta may have been written
                self.receivers[n].max_delta = self._max_delta(n)
                self._dividers[i] = self._divider(n)  # FeedbackRateDivider may have been written
        frames = self._encode(k)
        keys = self._tx_keys  # the wire-cache keys of a plain message list, from _encode
        if keys is not None and not self.faults and not self.bus_timing:
            self.tx_wire_ns += self._wire_sum(zip(keys, frames, strict=True))
            self.counters["tx.frames"] += len(frames)
            return frames, True
        if keys is not None:
            frames = [(0, m) for m in frames]
        if self.faults:
            frames = engine_faults.apply_tx(self, k, frames)
            held = self._held
            while held and held[0][0] <= k:
                _, _, off, msg = heapq.heappop(held)
                frames.append((off, msg))
            frames.sort(key=_offset)  # stable: with no offsets (all 0) the order stays
        if self.bus_timing:
            frames = bustiming.pace(frames, self.wire_ns)
        self.tx_wire_ns += self._wire_sum(((m.arbitration_id, m.is_fd, len(m.data)), m) for _, m in frames)
        self.counters["tx.frames"] += len(frames)
        return frames, False

    def _wire_sum(self, keyed: Iterable[tuple[tuple[int, bool, int], can.Message]]) -> int:
        """Wire time of the (cache key, frame) pairs of one tick, as :meth:`wire_ns` per frame [ns]."""
        wire, cache, refresh = 0, self._wire_cache, self.WIRE_REFRESH
        for key, msg in keyed:
            entry = cache.get(key)
            if entry is None or entry[1] >= refresh:
                wire += self._wire_exact(msg, key)
            else:
                entry[1] += 1
                wire += entry[0]
        return wire

    # ------------------------------------------------------------------ receive
    _receive = engine_rx.receive
    _param_request = engine_rx.param_request
    _on_sync = engine_rx.on_sync

    # ------------------------------------------------------------------ transmit
    def _encode(self, k: int) -> list[Any]:
        """The tick's frames, per node in ``_TX_ORDER`` (nodes ascending): Emergency and ParamResponse
        per frame (events), the cyclic ones from the batched encoders. (offset 0, message) pairs; on the
        usual tick (every Feedback, no event) the messages only, their wire-cache keys in ``_tx_keys``."""
        io, src = self.io, self._src
        self._fill()
        due: list[list[Any]] = []  # per batch due this tick: a message (or None) per node column
        extra: list[tuple[int, int, can.Message]] = []  # (column, batch, message) of the sparse batches
        for j, (f, b, period, phase, cols_at, make) in enumerate(self._batches):
            if cols_at is None:
                done = b.run(src, k, period, phase)
                if done == len(b.nodes):  # every node due and encoded (the usual Feedback)
                    b.any_failed = False
                    self.counters[self._tx_key[f]] += done
                    due.append(self._many[j](b.frame_ids, bytearray(b.out.tobytes()), b.length))
                    continue
                payloads = b.payloads(done)
                if payloads:
                    due.append(self._messages(f, b, payloads, make))
                continue
            cols = cols_at[k % len(cols_at)]
            if not cols:
                continue
            some = b.encode_some(src, k, period, phase, cols)
            ok = [(i, j, make(b.frame_ids[i], data)) for i, data in some if data is not None]
            if ok:
                self.counters[self._tx_key[f]] += len(ok)
            if b.any_failed:
                self._failed(f, b)
            extra += ok
        events = io.param_responses or np.count_nonzero(io.n_emerg)
        if not events and len(due) == 1 and (not self._batches[0][4]) and None not in due[0]:
            frames, keys = due[0], self._keys[0].copy()  # every node's Feedback; the sparse frames after
            if extra:  # their node's
                extra.sort(key=_col_batch)
                for x, (i, j, m) in enumerate(extra):
                    frames.insert(i + 1 + x, m)
                    keys.insert(i + 1 + x, self._keys[j][i])
            self._tx_keys = keys
            return frames
        self._tx_keys = None
        per_batch = due if not extra else due + self._columns(extra)
        if not events:  # Feedback, Diagnostics, Heartbeat per node
            return [(0, m) for ms in zip(*per_batch, strict=True) for m in ms if m is not None]
        frames: list[tuple[int, can.Message]] = []
        enc = self._enc
        n_emerg, emerg, presp = io.n_emerg.tolist(), io.emerg, io.param_responses
        for i, (n, (em_s, pr_s, _, _, _)) in enumerate(self._tx_specs.items()):
            for j in range(n_emerg[i]):
                enc(frames, em_s, {"FaultCode": int(emerg[i, j, 0]), "FaultData": float(emerg[i, j, 1])})
            for pr in presp.get(n, ()):
                enc(frames, pr_s, pr)
            for msgs in per_batch:
                m = msgs[i]
                if m is not None:
                    frames.append((0, m))
        return frames

    def _columns(self, extra: list[tuple[int, int, can.Message]]) -> list[list[Any]]:
        """The sparse batches' messages as one list per batch (in batch order), None where none."""
        by: dict[int, list[Any]] = {}
        for i, j, m in extra:
            by.setdefault(j, [None] * len(self.nodes))[i] = m
        return [by[j] for j in sorted(by)]

    def _messages(self, function: str, b: FrameBatch, payloads: list, make: Any) -> list[Any]:
        """can.Messages of a batch's payloads (None where not due or not encodable, counted as the
        per-frame path counts an encode error)."""
        fids = b.frame_ids
        if None not in payloads:  # every node due and encoded (the usual Feedback)
            self.counters[self._tx_key[function]] += len(payloads)
            return [make(fid, data) for fid, data in zip(fids, payloads, strict=True)]
        out = [None if data is None else make(fid, data) for fid, data in zip(fids, payloads, strict=True)]
        ok = len(out) - out.count(None)
        if ok:
            self.counters[self._tx_key[function]] += ok
        self._failed(function, b)
        return out

    def _failed(self, function: str, b: FrameBatch) -> None:
        for i in b.failed():  # as the per-frame path counts an encode error
            self.counters["tx.encode_error." + function] += 1
            self.last_encode_error = f"{function} node {b.nodes[i]}: {b.error(i, self._src)}"

    def _enc(self, frames: list, spec: tuple, signals: dict[str, Any]) -> None:
        r, function, node, key = spec
        try:
            if r is None:
                self.codec.message(function, node)  # raises the KeyError that names the missing frame
            data = r.encode(signals)
            aid, is_fd, brs = r.frame_id, r.is_fd, r.brs
        except (EncodeError, KeyError, ValueError, TypeError, OverflowError) as e:
            self.counters["tx.encode_error." + function] += 1
            self.last_encode_error = f"{function} node {node}: {e}"
            return
        msg = can.Message(
            arbitration_id=aid, data=data, is_extended_id=False, is_fd=is_fd, bitrate_switch=brs
        )
        frames.append((0, msg))
        self.counters[key] += 1

    # ------------------------------------------------------------------ faults
    def _fault_split(self) -> None:
        engine_faults.split(self)

    def _apply_device_faults(self, k: int) -> None:
        engine_faults.apply_device(self, k)

    # ------------------------------------------------------------------ results
    def summary(self) -> dict[str, Any]:
        c = self.counters
        return {
            "nodes": self.nodes,
            "ticks": self.tick_count,
            "sync": self.sync_count,
            "rx": c.sub("rx"),
            "tx": c.sub("tx"),
            "e2e_rejections": {k: v for k, v in c.sub("rx.rejected").items()},
            "faults": self._fault_summary(),
            "foreign_on_own_id": dict(sorted(self.foreign_on_own_id.items())),
            "tx_wire_s": self.tx_wire_ns / 1e9,
            "rx_wire_s": self.rx_wire_ns / 1e9,
        }

    def _fault_summary(self) -> dict[str, Any]:
        out: dict[str, Any] = {}
        for key, v in sorted(self.counters.items()):
            if key.startswith("faults."):
                _, t, what = key.split(".", 2)
                out.setdefault(t, {})[what] = v
        return out
