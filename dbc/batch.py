"""Batched codec of one bus's 1 kHz frames: every hosted node's Command decoded, and every node's Feedback
(Diagnostics, Heartbeat) encoded, in one compiled call per tick (:mod:`dbc.batch_kernels`).

Why: the per-frame routes (:mod:`dbc.routes`) cost a few µs of Python per frame; at 16 nodes that is more than
the batched plant. The verdicts and bytes are exactly those of the per-frame routes (``dbc.codec``); the E2E
state is one array per bus that the per-frame path reads and writes too (:class:`BatchReceiver`,
:class:`BatchSender` are drop-in ``E2EReceiver`` / ``E2ESender``), so frames may go either way in any mix.

* :class:`CommandBatch`: ``add(i, data)`` queues a frame the batch can take (the caller checks the frame
  kind and length: :meth:`CommandBatch.takes`); ``flush()`` decodes the queue in arrival order into the
  caller's arrays. Frames it cannot take go through the per-frame route; call ``flush()`` before them and
  hand their verdicts to :meth:`CommandBatch.accept` / :meth:`CommandBatch.reject`, so order is kept.
* :class:`FrameBatch`: ``encode(vals, k, period, phase)`` → payload bytes of the frames due (``None``
  where a value cannot be encoded, with the codec's error in ``errors``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from . import batch_kernels as K
from .e2e import COUNTER_MODULO, E2EReceiver, E2ESender
from .fastcodec import EncodeError, _sig_info, _signal_groups

if TYPE_CHECKING:
    from .codec import Codec

__all__ = ["KERNEL_REASONS", "BatchReceiver", "BatchSender", "CommandBatch", "FrameBatch", "message_factory",
           "messages_factory"]  # fmt: skip

#: the decode kernel's verdict codes, as ``dbc.codec.Reason`` strings
KERNEL_REASONS = ("crc", "counter", "out_of_range", "nan", "malformed")


class BatchReceiver(E2EReceiver):
    """An ``E2EReceiver`` whose state for (``function``, node) lives in column ``col`` of shared arrays
    (``last``: -1 until a frame is accepted; ``max_delta``); other keys behave as in ``E2EReceiver``."""

    __slots__ = ("_arrays", "_col", "_function", "_node")

    def __init__(self, function: str, node: int, col: int, last: np.ndarray, max_delta: np.ndarray) -> None:
        self._function, self._node, self._col, self._arrays = function, node, col, (last, max_delta)
        super().__init__(int(max_delta[col]) if max_delta[col] else 1)

    @property  # type: ignore[override]
    def max_delta(self) -> int:
        return int(self._arrays[1][self._col])

    @max_delta.setter
    def max_delta(self, value: int) -> None:
        self._arrays[1][self._col] = value

    def _mine(self, function: str | None, node: int | None) -> bool:
        return function == self._function and node == self._node

    def check(self, function: str, node: int, counter: int) -> str | None:
        if not self._mine(function, node):
            return super().check(function, node, counter)
        last = self._arrays[0]
        prev = int(last[self._col])
        if prev < 0:
            last[self._col] = counter
            return None
        delta = (counter - prev) % COUNTER_MODULO
        n = self.max_delta
        if 1 <= delta <= n:
            last[self._col] = counter
            return None
        if delta == 0:
            return f"counter {counter} repeated"
        last[self._col] = counter
        return f"counter advanced by {delta} ({prev} -> {counter}), max {n}"

    def reset(self, function: str | None = None, node: int | None = None) -> None:
        if (function is None or function == self._function) and (node is None or node == self._node):
            self._arrays[0][self._col] = -1
        super().reset(function, node)

    def last(self, function: str, node: int) -> int | None:
        if not self._mine(function, node):
            return super().last(function, node)
        v = int(self._arrays[0][self._col])
        return None if v < 0 else v


class BatchSender(E2ESender):
    """An ``E2ESender`` whose counters of (``function``, node) for the given nodes live in ``counters``
    (column per node, -1 = nothing sent yet); the batch encoder advances the same array."""

    __slots__ = ("_cols", "_function", "counters")

    def __init__(self, function: str, nodes: Sequence[int], start: int = 0) -> None:
        super().__init__(start)
        self._function = function
        self._cols = {int(n): i for i, n in enumerate(nodes)}
        self.counters = np.full(len(self._cols), -1, dtype=np.int64)

    def next_counter(self, function: str, node: int) -> int:
        col = self._cols.get(node) if function == self._function else None
        if col is None:
            return super().next_counter(function, node)
        c = int(self.counters[col])
        c = self.start if c < 0 else (c + 1) % COUNTER_MODULO
        self.counters[col] = c
        return c

    def peek(self, function: str, node: int) -> int | None:
        col = self._cols.get(node) if function == self._function else None
        if col is None:
            return super().peek(function, node)
        c = int(self.counters[col])
        return None if c < 0 else c


def _layout(codec: Codec, function: str, nodes: Sequence[int]) -> tuple[Any, list[dict[str, Any]], Any]:
    """(MessageInfo of the first node, signal infos in DBC order, the cantools message); NotImplementedError
    if the nodes' frames differ in layout or hold what the kernels do not take (floats, > 62-bit fields)."""
    infos = [codec.message(function, n) for n in nodes]
    first = infos[0]
    shape = [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum, s.is_float)
             for s in first.cantools.signals]  # fmt: skip
    for info in infos[1:]:
        other = [(s.name, s.start, s.length, s.is_signed, s.scale, s.offset, s.minimum, s.maximum, s.is_float)
                 for s in info.cantools.signals]  # fmt: skip
        if other != shape or info.length != first.length or info.e2e != first.e2e:
            raise NotImplementedError(f"{function}: the nodes' frames differ in layout")
    sigs = [_sig_info(s) for s in first.cantools.signals]
    for s in sigs:
        if s["float"] or s["length"] > 62:
            raise NotImplementedError(f"{function}.{s['name']}: not a batched signal")
    if first.e2e:
        pos = {s["name"]: (s["start"], s["length"]) for s in sigs}
        if pos.get("CRC") != (0, 8) or pos.get("Counter") != (8, 4):
            raise NotImplementedError(
                f"{function}: E2E fields not at CRC byte 0, Counter low nibble of byte 1"
            )
    return first, sigs, first.cantools


def _f64(values: Sequence[Any]) -> np.ndarray:
    return np.array([float(v) for v in values], dtype=np.float64)


class CommandBatch:
    """Batched receive of one frame kind (Command) for the nodes of a bus (module docstring).

    Args:
        codec: the bus profile's codec; ``function``: the frame kind; ``nodes``: column i is ``nodes[i]``.
        targets: {signal name: (values float64[n], present int8[n] or None)} the decoded signals go to.
        cmd: int8[n], set for a node when a valid frame was latched; rej: int64[n, len(reasons)] counts.
        reasons: the order of ``rej``'s columns (reason strings; the kernel's reasons must all be in it).
        max_delta: E2EMaxCounterDelta per node (the initial values; :attr:`max_delta` is the live array).
    """

    def __init__(self, codec: Codec, function: str, nodes: Sequence[int],
                 targets: Mapping[str, tuple[np.ndarray, np.ndarray | None]], cmd: np.ndarray,
                 rej: np.ndarray, reasons: Sequence[str], max_delta: Sequence[int]) -> None:  # fmt: skip
        first, sigs, msg = _layout(codec, function, nodes)
        if not first.e2e:
            raise NotImplementedError(f"{function}: the batch decodes E2E-protected frames")
        _, muxer, branches = _signal_groups(msg)
        self.function, self.nodes, self.length = function, [int(n) for n in nodes], first.length
        self.col = {n: i for i, n in enumerate(self.nodes)}
        n = len(self.nodes)
        factor = dict(first.si_factors)
        names = [s["name"] for s in sigs]
        group = np.full(len(sigs), -1, dtype=np.int64)
        for mid, bs in branches.items():
            for s in bs:
                if len(s.multiplexer_ids) != 1:
                    raise NotImplementedError(f"{s.name}: in more than one multiplexer branch")
                group[names.index(s.name)] = mid
        self.mux = -1 if muxer is None else names.index(muxer.name)
        branch_of = np.full(0, -2, dtype=np.int64)
        if muxer is not None:
            mi = sigs[self.mux]
            if mi["length"] > 16:
                raise NotImplementedError("multiplexer wider than 16 bits")
            branch_of = np.full(1 << mi["length"], -2, dtype=np.int64)
            lo, hi = mi["rmin"], mi["rmax"]
            if hi - lo < 4096:  # fastcodec: values of the range without signals carry the root signals only
                branch_of[max(lo, 0) : hi + 1] = -1
            for mid in branches:
                branch_of[mid] = mid
        self.targets = dict(targets)
        tnames = list(self.targets)
        target = [tnames.index(nm) if nm in self.targets else -1 for nm in names]
        self._isig = np.array([[s["start"] for s in sigs], [s["length"] for s in sigs],
                               [int(s["signed"]) for s in sigs], [int(s["check_raw"]) for s in sigs],
                               [s["rmin"] for s in sigs], [s["rmax"] for s in sigs], list(group), target],
                              dtype=np.int64)  # fmt: skip
        self._fsig = np.array([[float(s["scale"]) for s in sigs], [float(s["offset"]) for s in sigs],
                               [float(factor.get(s["name"], 1.0)) for s in sigs]])  # fmt: skip
        scratch = np.zeros(n, dtype=np.int8)
        values = tuple(self.targets[nm][0] for nm in tnames)
        present = tuple(self.targets[nm][1] if self.targets[nm][1] is not None else scratch.copy()
                        for nm in tnames)  # fmt: skip
        crc = codec.crc
        self.cmd, self.rej = cmd, rej
        self.reasons = tuple(reasons)
        cols = [self.reasons.index(r) for r in KERNEL_REASONS]
        cfg = np.array([int(crc.xor_out), self.mux, *cols, self.length], dtype=np.int64)
        # rows: data-ID CRC register, last accepted counter (-1: none), E2EMaxCounterDelta
        self._e2e = np.array([[codec.message(function, nd).crc_reg for nd in self.nodes], [-1] * n,
                              [int(v) for v in max_delta]], dtype=np.int64)  # fmt: skip
        self.last, self.max_delta = self._e2e[1], self._e2e[2]
        self.receivers = {nd: BatchReceiver(function, nd, i, self.last, self.max_delta)
                          for i, nd in enumerate(self.nodes)}  # fmt: skip
        self.totals = np.zeros(7, dtype=np.int64)
        self._data: list[bytes | bytearray] = []
        self._idx: list[int] = []
        self._ran = False
        table = np.array(crc.table, dtype=np.int64)
        self._consts = (table, self._e2e, self._isig, self._fsig, branch_of, values, present, cmd, rej, cfg,
                        self.totals)  # fmt: skip
        if n > 255:  # pragma: no cover - a bus has at most 16 nodes
            raise NotImplementedError("node columns are passed as bytes")
        self._kernel = K.compiled(K.decode_commands, b"", b"", *self._consts)

    def take(self, msg: Any) -> bytes | bytearray | None:
        """The payload if the kernel can take this frame (a data frame of bytes/bytearray, DBC length =
        dlc), else None. May raise on an object that is not a frame (then it is the per-frame route's)."""
        msg.timestamp  # noqa: B018 - the codec reads it first: an object without it is malformed
        data = msg.data
        cls = data.__class__
        if (not (msg.is_remote_frame or msg.is_error_frame) and (cls is bytearray or cls is bytes)
                and len(data) == self.length and msg.dlc == self.length):  # fmt: skip
            return data
        return None

    def add(self, col: int, data: bytes | bytearray) -> None:
        """Queue a payload that :meth:`take` gave for node column ``col`` (also: ``queue`` lists)."""
        self._data.append(data)
        self._idx.append(col)

    @property
    def queue(self) -> tuple[list, list]:
        """(payloads, node columns) waiting for :meth:`flush`; appending to both is :meth:`add`."""
        return self._data, self._idx

    def flush(self) -> None:
        """Decode the queued frames (arrival order) into the targets, ``cmd``, ``rej`` and :attr:`totals`."""
        if not self._idx:
            return
        data, idx = b"".join(self._data), bytes(self._idx)  # the kernel reads bytes as uint8 buffers
        self._data.clear()
        self._idx.clear()
        self._kernel(data, idx, *self._consts)
        self._ran = True

    def accept(self, col: int, signals: Mapping[str, Any]) -> bool:
        """Latch a frame the per-frame route accepted (as the kernel does); True if it replaced one."""
        superseded = bool(self.cmd[col])
        self.cmd[col] = 1
        for name, (values, present) in self.targets.items():
            v = signals.get(name)
            if v is not None:
                values[col] = v
            if present is not None:
                present[col] = v is not None
        return superseded

    def reject(self, col: int, reason: str) -> None:
        """Count a rejection the per-frame route gave."""
        self.rej[col, self.reasons.index(reason)] += 1

    def take_totals(self) -> tuple[dict[str, int], int, int]:
        """({reason: count}, valid, superseded) of the kernel since the last call; resets them."""
        if not self._ran:
            return {}, 0, 0
        self._ran = False
        t = self.totals.tolist()
        self.totals[:] = 0
        return {r: t[i] for i, r in enumerate(KERNEL_REASONS) if t[i]}, t[K.T_VALID], t[K.T_SUPERSEDED]


class FrameBatch:
    """Batched transmit of one frame kind for the nodes of a bus (module docstring).

    ``sources``: {signal name: row of the ``vals`` matrix that :meth:`encode` gets} — every signal of the
    frame except the CRC/Counter of an E2E frame. ``sender``: a :class:`BatchSender` for this function and
    these nodes (E2E frames). ``saturate``: clamp values into the DBC range (as the per-frame path's flag).
    """

    def __init__(self, codec: Codec, function: str, nodes: Sequence[int], sources: Mapping[str, int],
                 sender: BatchSender | None = None, saturate: bool = True) -> None:  # fmt: skip
        first, sigs, _ = _layout(codec, function, nodes)
        if _signal_groups(first.cantools)[1] is not None:
            raise NotImplementedError(f"{function}: multiplexed frames are encoded per frame")
        if first.e2e and sender is None:
            raise NotImplementedError(f"{function}: an E2E frame needs a BatchSender")
        if any(s["emin"] is None for s in sigs):
            raise NotImplementedError(f"{function}: a signal without a range")
        self.function, self.nodes, self.length, self.e2e = (
            function,
            [int(n) for n in nodes],
            first.length,
            first.e2e,
        )
        self.frame_ids = [codec.message(function, nd).frame_id for nd in self.nodes]
        self.is_fd, self.brs = first.is_fd, first.brs and first.is_fd
        skip = {"CRC", "Counter"} if self.e2e else set()
        missing = [s["name"] for s in sigs if s["name"] not in skip and s["name"] not in sources]
        if missing:
            raise ValueError(f"{function}: no source for {missing}")
        factor = dict(first.si_factors)
        self._names = [s["name"] for s in sigs]
        self._msgs = [codec.message(function, nd).name for nd in self.nodes]
        self._sigs = sigs
        self._factor = _f64(factor.get(s["name"], 1.0) for s in sigs)
        self._rows = np.array(
            [-1 if s["name"] in skip else int(sources[s["name"]]) for s in sigs], dtype=np.int64
        )
        isig = np.array([self._rows, [s["start"] for s in sigs], [s["length"] for s in sigs]], dtype=np.int64)
        keys = ("emin", "emax", "min", "max", "scale", "offset")
        fsig = np.array([[float(s[key]) for s in sigs] for key in keys] + [self._factor])
        if self.e2e and sender is not None and list(sender._cols) != self.nodes:
            raise ValueError("the sender's nodes are not the batch's")
        self.sender = sender
        n = len(self.nodes)
        counters = sender.counters if sender is not None else np.zeros(n, dtype=np.int64)
        crc = codec.crc
        table = np.array(crc.table, dtype=np.int64)
        crc_reg = np.array([codec.message(function, nd).crc_reg for nd in self.nodes], dtype=np.int64)
        self.saturate = saturate
        self._cfg = np.array([0, int(self.e2e), sender.start if sender is not None else 0, int(crc.xor_out),
                              int(saturate)], dtype=np.int64)  # fmt: skip
        self.out = np.zeros((n, self.length), dtype=np.uint8)
        self.status = np.zeros(n, dtype=np.int64)
        self._slices = [(i * self.length, (i + 1) * self.length) for i in range(n)]
        self._isig, self._fsig, self._counters, self._crc, self._table = isig, fsig, counters, crc_reg, table
        self.any_failed = False
        self._kernel: Callable | None = None  # compiled for the caller's array types on the first call

    def encode(self, vals: np.ndarray, k: int, period: np.ndarray, phase: np.ndarray) -> list[bytes | None]:
        """Payloads of node columns due at tick ``k`` (``(k + phase) % period == 0``); ``[]`` when none is
        due, else one entry per node: bytes, or None (not due, or not encodable: see :meth:`error`)."""
        return self.payloads(self.run(vals, k, period, phase))

    def run(self, vals: np.ndarray, k: int, period: np.ndarray, phase: np.ndarray) -> int:
        """The kernel of :meth:`encode` alone: the number of frames encoded into :attr:`out` (all due and
        encoded: ``len(nodes)``); :meth:`payloads` of that number gives what :meth:`encode` returns."""
        kernel = self._kernel
        if kernel is None:
            kernel = self._kernel = self._compile(vals, period, phase)
        self._cfg[0] = k
        return kernel(vals, self._isig, self._fsig, period, phase, self._counters, self._crc, self._table,
                      self._cfg, self.out, self.status)  # fmt: skip

    def payloads(self, done: int) -> list[bytes | None]:
        """:meth:`encode`'s result after :meth:`run` returned ``done``."""
        if done == len(self._slices):
            self.any_failed = False
            blob = self.out.tobytes()
            return [blob[a:b] for a, b in self._slices]
        st = self.status.tolist()
        self.any_failed = max(st) > 0
        if done == 0 and not self.any_failed:
            return []
        blob = self.out.tobytes()
        return [blob[a:b] if s == 0 else None for (a, b), s in zip(self._slices, st, strict=True)]

    def encode_some(self, vals: np.ndarray, k: int, period: np.ndarray, phase: np.ndarray,
                    cols: Sequence[int]) -> list[tuple[int, bytes | None]]:  # fmt: skip
        """Like :meth:`encode` when the caller knows the columns due at ``k`` (``cols``, ascending: a fixed
        period): ``[(col, payload or None)]`` for those only (why: a 10 ms frame of 16 nodes has 1–2 due a
        tick, and a list of 16 per tick is most of its cost)."""
        kernel = self._kernel
        if kernel is None:
            kernel = self._kernel = self._compile(vals, period, phase)
        self._cfg[0] = k
        kernel(vals, self._isig, self._fsig, period, phase, self._counters, self._crc, self._table, self._cfg,
               self.out, self.status)  # fmt: skip
        st, out = self.status, self.out
        res = [(i, out[i].tobytes() if st[i] == 0 else None) for i in cols]
        self.any_failed = any(d is None for _, d in res)
        return res

    def prepare(self, vals: np.ndarray, period: np.ndarray, phase: np.ndarray) -> None:
        """Compile (or load from numba's cache) the kernel for the arrays :meth:`encode` will get, so that
        the first tick of a realtime loop does not wait for the compiler."""
        if self._kernel is None:
            self._kernel = self._compile(vals, period, phase)

    def _compile(self, vals: np.ndarray, period: np.ndarray, phase: np.ndarray) -> Callable:
        """The kernel for these argument types, warmed with nothing due (no counter drawn)."""
        return K.compiled(K.encode_frames, vals, self._isig, self._fsig, np.zeros_like(period), phase,
                          self._counters.copy(), self._crc, self._table, self._cfg.copy(), self.out.copy(),
                          self.status.copy())  # fmt: skip

    def failed(self) -> list[int]:
        """Node columns whose frame was due but not encodable in the last :meth:`encode`."""
        return np.flatnonzero(self.status > 0).tolist() if self.any_failed else []

    def error(self, col: int, vals: np.ndarray) -> EncodeError | None:
        """The codec's EncodeError for node column ``col`` after :meth:`encode` (None if it encoded)."""
        st = int(self.status[col])
        if st <= 0:
            return None
        s, kind = divmod(st - 1, 2)
        name = self._names[s]
        if kind == 0:
            return EncodeError("nan", name, self._msgs[col], "NaN")
        info = self._sigs[s]
        v = float(vals[self._rows[s], col])
        if self._factor[s] != 1.0:
            v = v / float(self._factor[s])
        return EncodeError(
            "out_of_range", name, self._msgs[col], f"{v!r} outside [{info['min']}, {info['max']}]"
        )


def messages_factory(is_fd: bool, brs: bool) -> Callable[[Sequence[int], bytearray, int], list[Any]]:
    """``many(arbitration_ids, blob, length) -> [can.Message]``: frame i carries bytes ``i·length`` to
    ``(i+1)·length`` of ``blob`` (a fresh bytearray), attributes as :func:`message_factory`'s (why: one
    loop and no bytes copy per frame, for the frames of every node of a batch)."""
    import can

    new = can.Message.__new__
    cls = can.Message

    def many(aids: Sequence[int], blob: bytearray, length: int) -> list[Any]:
        out = []
        a = 0
        for aid in aids:
            m = new(cls)
            m.timestamp = 0.0
            m.arbitration_id = aid
            m.is_extended_id = False
            m.is_remote_frame = False
            m.is_error_frame = False
            m.channel = None
            m.is_fd = is_fd
            m.is_rx = True
            m.bitrate_switch = brs
            m.error_state_indicator = False
            m.data = blob[a : a + length]
            m.dlc = length
            a += length
            out.append(m)
        return out

    return many


def message_factory(is_fd: bool, brs: bool) -> Callable[[int, bytes], Any]:
    """``make(arbitration_id, data) -> can.Message`` with exactly the attributes ``can.Message(
    arbitration_id=…, data=…, is_extended_id=False, is_fd=…, bitrate_switch=…)`` sets, without its keyword
    handling (≈ 3× cheaper; the Engine builds one per transmitted frame): a batch of one of
    :func:`messages_factory`, on a copy of ``data``."""
    many = messages_factory(is_fd, brs)

    def make(aid: int, data: bytes) -> Any:
        return many((aid,), bytearray(data), len(data))[0]

    return make
