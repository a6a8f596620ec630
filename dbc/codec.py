"""The IEHA codec: signal dicts <-> ``can.Message`` by function name and node ID, with E2E and range checks.

One :class:`Codec` per bus profile (``Codec(fd=False)`` loads ``dbc/ieha.dbc``, ``Codec(fd=True)``
``dbc/ieha_fd.dbc``). Functions: ``Sync`` (node 0 or None: broadcast), ``Command``, ``Feedback``,
``Diagnostics`` (classic only: in the FD profile its signals ride in ``Feedback``), ``Heartbeat``,
``Emergency``, ``ParamRequest``, ``ParamResponse``; nodes 1..16; frame ID = function base + node.

Encoding (sender side) — raises, because a bad value there is the caller's bug:

- ``encode(function, node, signals, e2e=None, *, saturate=False) -> can.Message``, values in the DBC's units.
  For E2E-protected frames (Command, Feedback) ``e2e`` is an :class:`dbc.e2e.E2ESender` that supplies
  ``Counter``; without one, ``signals["Counter"]`` is used. ``CRC`` is always computed, unless ``signals``
  holds ``"CRC"`` *and* ``e2e`` is None (fault injection of a bad CRC). Signals of other multiplexer branches
  (e.g. ``CoilCurrentSetpoint`` in a SPOOL_POSITION command) and unknown names are ignored; a missing signal,
  NaN or a value outside the DBC range raises :class:`EncodeError` (``saturate=True`` clamps into the range).
- ``encode_si(...)``: the same with values in SI (m, m/s, Pa, A, s; °C stays °C), converted from each signal's
  DBC unit string; ``ParamValue`` is converted with the unit of the parameter named by ``ParamIndex``.

Decoding (receiver side) — never raises on any input; returns :class:`Decoded` or :class:`Rejection`:

- ``decode(msg, e2e=None, *, check_crc=True) -> Decoded | Rejection``. Checks, in order: the ID
  (``unknown_id``; also extended IDs), frame kind (``malformed``: remote/error frames, not a ``can.Message``,
  data length not matching ``dlc``), the length (``wrong_dlc``: the DBC's length exactly), the CRC of
  protected frames (``crc``), then — only when an :class:`dbc.e2e.E2EReceiver` is passed — the alive counter
  (``counter``), then the values (``nan``, ``out_of_range``; ``malformed`` for a multiplexer value with no
  layout). E2E is checked *inside* decode: pass the receiver that holds this node's state.
- ``decode_si(...)``: the same with values converted to SI.

``Rejection.reason`` is a :class:`Reason` (a ``str`` enum: compare with ``"crc"`` etc.), ``detail`` a
human-readable sentence, ``function``/``node``/``signal`` what could be identified.
"""

from __future__ import annotations

import math
import re
import threading
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from pathlib import Path
from typing import Any

import can
import cantools

from .e2e import COUNTER_MODULO, Crc8, E2EReceiver, E2ESender
from .fastcodec import EncodeError, FastMessage, compile_message
from .ids import NODES  # noqa: F401  (dbc.codec.NODES: the node range, defined in dbc.ids)

HERE = Path(__file__).resolve().parent
DBC_CLASSIC = HERE / "ieha.dbc"
DBC_FD = HERE / "ieha_fd.dbc"

FUNCTIONS = (
    "Sync",
    "Emergency",
    "Feedback",
    "Command",
    "Diagnostics",
    "ParamResponse",
    "ParamRequest",
    "Heartbeat",
)


#: Factor from the DBC's unit to SI: value_SI = value_wire * factor. "degC" stays °C (architecture.md).
UNIT_TO_SI: dict[str, float] = {
    "": 1.0,
    "-": 1.0,
    "mm": 1e-3,
    "mm/s": 1e-3,
    "bar": 1e5,
    "A": 1.0,
    "degC": 1.0,
    "ms": 1e-3,
}

#: E2E frames up to this length get the payload-integer CRC (4 lookups in 16-bit tables for 8 bytes); longer
#: ones the byte loop, which is faster there than shifting a wide integer.
INT_CRC_MAX_LENGTH = 8

_NAME_RE = re.compile(r"^(?P<function>[A-Za-z]+)_N(?P<node>\d\d)$")
_PARAM_RE = re.compile(r"(\d+) (\w+) \[([^\]]*)\] (rw|ro)")

__all__ = [
    "DBC_CLASSIC",
    "DBC_FD",
    "FUNCTIONS",
    "UNIT_TO_SI",
    "Codec",
    "Decoded",
    "E2EReceiver",
    "E2ESender",
    "EncodeError",
    "MessageInfo",
    "Parameter",
    "Reason",
    "Rejection",
    "shared_codec",
]


class Reason(StrEnum):
    """Why a frame was rejected (the value is the reason string of docs/architecture.md)."""

    UNKNOWN_ID = "unknown_id"
    WRONG_DLC = "wrong_dlc"
    CRC = "crc"
    COUNTER = "counter"
    OUT_OF_RANGE = "out_of_range"
    NAN = "nan"
    MALFORMED = "malformed"


@dataclass(slots=True)  # not frozen: a frozen dataclass costs 0.7 µs more per frame
class Decoded:
    """A frame accepted by the codec. ``signals`` hold wire units (``decode``) or SI (``decode_si``)."""

    function: str
    node: int  # 1..16; 0 for the broadcast Sync
    signals: dict[str, Any]
    arbitration_id: int
    timestamp: float = 0.0


@dataclass(slots=True)  # not frozen: a frozen dataclass costs 0.7 µs more per frame
class Rejection:
    """A frame refused by the codec; nothing of it should be used."""

    reason: Reason
    arbitration_id: int
    detail: str
    function: str | None = None
    node: int | None = None
    signal: str | None = None
    timestamp: float = 0.0


@dataclass(frozen=True, slots=True)
class Parameter:
    """One device parameter reachable by ParamRequest (index, name, wire unit, ``rw`` or ``ro``)."""

    index: int
    name: str
    unit: str
    access: str

    @property
    def to_si(self) -> float:
        return UNIT_TO_SI[self.unit]


@dataclass(slots=True)
class MessageInfo:
    """What the codec knows about one frame of the DBC."""

    function: str
    node: int
    frame_id: int
    name: str
    length: int
    cycle_ms: int  # GenMsgCycleTime; 0 for event messages
    send_type: str  # GenMsgSendType: "Cyclic" or "Event"
    e2e: bool
    is_fd: bool
    brs: bool
    senders: list[str]
    signals: list[str]
    units: dict[str, str]
    cantools: Any = field(repr=False)
    fast: FastMessage | None = field(repr=False, default=None)
    si_factors: tuple[tuple[str, float], ...] = ()
    crc_reg: int = 0  # CRC register after the data ID (E2E frames)
    crc_const: int = 0  # constant term of the payload-integer CRC (E2E frames, ``Crc8.int_crc``)
    crc_int: Any = field(repr=False, default=None)  # Crc8.int_crc(length) for E2E frames up to 8 bytes
    fast_si: bool = False  # ``fast.encode_si_int`` / ``fast.decode_si`` give the SI values directly


class Codec:
    """Encoder/decoder of one profile's DBC; see the module docstring for the contract."""

    def __init__(
        self, fd: bool = False, *, crc: str = "autosar", dbc_path: str | Path | None = None, fast: bool = True
    ) -> None:
        self.fd = fd
        self.path = Path(dbc_path) if dbc_path else (DBC_FD if fd else DBC_CLASSIC)
        self.db = cantools.database.load_file(str(self.path), strict=True)
        self.crc = Crc8(crc)
        self.use_fast = fast
        self._by_key: dict[tuple[str, int], MessageInfo] = {}
        self.by_id: dict[int, MessageInfo] = {}
        self.parameters: dict[int, Parameter] = {}
        for msg in self.db.messages:
            info = self._info(msg)
            self._by_key[(info.function, info.node)] = info
            self.by_id[info.frame_id] = info
        self.functions = tuple(f for f in FUNCTIONS if any(k[0] == f for k in self._by_key))

    # ------------------------------------------------------------------------------------------ metadata

    def _info(self, msg: Any) -> MessageInfo:
        if msg.name == "SYNC":
            function, node = "Sync", 0
        else:
            m = _NAME_RE.match(msg.name)
            if not m:
                raise ValueError(f"{self.path.name}: message name {msg.name!r} is not <Function>_N<nn>")
            function, node = m["function"], int(m["node"])
        attrs = msg.dbc.attributes if msg.dbc else {}
        cycle = int(attrs["GenMsgCycleTime"].value) if "GenMsgCycleTime" in attrs else 0
        send = attrs["GenMsgSendType"].value if "GenMsgSendType" in attrs else "Event"
        if isinstance(send, int):
            send = attrs["GenMsgSendType"].definition.choices[send]
        e2e = bool(attrs["E2EProtected"].value) if "E2EProtected" in attrs else False
        brs = bool(int(attrs["CANFD_BRS"].value)) if "CANFD_BRS" in attrs else msg.is_fd
        units = {}
        for sig in msg.signals:
            unit = sig.unit or ""
            if unit not in UNIT_TO_SI:
                raise ValueError(f"{msg.name}.{sig.name}: unit {unit!r} has no SI conversion")
            units[sig.name] = unit
            if sig.name == "ParamIndex" and sig.comment and not self.parameters:
                for idx, name, unit_, access in _PARAM_RE.findall(sig.comment):
                    self.parameters[int(idx)] = Parameter(int(idx), name, unit_, access)
        if e2e and not {"CRC", "Counter"} <= set(units):
            raise ValueError(f"{msg.name}: E2E-protected without CRC/Counter signals")
        factors = tuple((n, UNIT_TO_SI[u]) for n, u in units.items() if UNIT_TO_SI[u] != 1.0)
        fast = None
        if self.use_fast:
            try:
                fast = compile_message(msg, si=dict(factors), e2e=e2e)
            except NotImplementedError:
                fast = None
        return MessageInfo(
            function=function,
            node=node,
            frame_id=msg.frame_id,
            name=msg.name,
            length=msg.length,
            cycle_ms=cycle,
            send_type=send,
            e2e=e2e,
            is_fd=msg.is_fd,
            brs=brs,
            senders=list(msg.senders),
            signals=[s.name for s in msg.signals],
            units=units,
            cantools=msg,
            fast=fast,
            si_factors=factors,
            crc_reg=self.crc.data_id_register(msg.frame_id) if e2e else 0,
            crc_const=self.crc.int_crc_const(msg.frame_id, msg.length) if e2e else 0,
            crc_int=self.crc.int_crc(msg.length) if e2e and msg.length <= INT_CRC_MAX_LENGTH else None,
            # ParamValue's unit depends on ParamIndex: converted by to_wire / to_si, not compiled
            fast_si=fast is not None and fast.decode_si is not None and "ParamValue" not in units,
        )

    def message(self, function: str, node: int | None = 0) -> MessageInfo:
        """The frame of ``function`` for ``node`` (Sync: node 0 or None). Raises KeyError if there is none."""
        key = (function, node or 0)
        try:
            return self._by_key[key]
        except KeyError:
            if function not in FUNCTIONS:
                raise KeyError(f"unknown function {function!r}; expected one of {FUNCTIONS}") from None
            raise KeyError(f"{self.path.name} has no {function} frame for node {node}") from None

    def frame_id(self, function: str, node: int | None = 0) -> int:
        return self.message(function, node).frame_id

    def messages(self) -> list[MessageInfo]:
        """Every frame of the profile, by frame ID."""
        return sorted(self.by_id.values(), key=lambda i: i.frame_id)

    def cycle_ms(self, function: str) -> int:
        """GenMsgCycleTime of a function (0 = event-driven); the same for every node."""
        return self.message(function, 0 if function == "Sync" else 1).cycle_ms

    def tick_modulo(self) -> int:
        """M: the values of Feedback's ``Tick`` in this profile (the wire carries the device tick mod M:
        8 classic, 2³² FD); the same for every node."""
        return 1 << int(self.message("Feedback", 1).cantools.get_signal_by_name("Tick").length)

    # ------------------------------------------------------------------------------------------ encoding

    def encode_data(
        self,
        function: str,
        node: int | None,
        signals: Mapping[str, Any],
        e2e: E2ESender | None = None,
        *,
        saturate: bool = False,
        si: bool = False,
    ) -> tuple[MessageInfo, bytes]:
        """The payload bytes of a frame (``encode`` without building a ``can.Message``; ``si``: SI values)."""
        info = self._by_key.get((function, node or 0)) or self.message(function, node)
        fast = info.fast
        if fast is not None and (e2e is not None or not info.e2e):
            # compiled path: one call packs every signal (SI conversion included), the CRC from the integer
            if si and not info.fast_si:
                signals, si = self.to_wire(function, node, signals), False
            enc = fast.encode_si_int if si else fast.encode_int
            if not info.e2e:
                return info, enc(signals, saturate).to_bytes(info.length, "little")
            if fast.e2e:
                x = enc(signals, saturate, e2e.next_counter(info.function, info.node))
                if info.crc_int is not None:
                    return info, (x | info.crc_int(x, info.crc_const)).to_bytes(info.length, "little")
                data = x.to_bytes(info.length, "little")
                return info, bytes((self.crc.frame_crc(info.frame_id, data, info.crc_reg),)) + data[1:]
        if si:
            signals = self.to_wire(function, node, signals)
        if not info.e2e:
            return info, self._pack(info, signals, saturate)
        if e2e is not None:
            sig = {**signals, "Counter": e2e.next_counter(info.function, info.node), "CRC": 0}
        elif "Counter" not in signals:
            raise EncodeError("missing", "Counter", info.name, "no E2ESender and no Counter given")
        elif "CRC" in signals:  # fault injection: the caller's CRC goes out as given
            return info, self._pack(info, {**signals, "Counter": int(signals["Counter"]) % COUNTER_MODULO},
                                    saturate)  # fmt: skip
        else:
            sig = {**signals, "Counter": int(signals["Counter"]) % COUNTER_MODULO, "CRC": 0}
        data = self._pack(info, sig, saturate)
        return info, bytes((self.crc.frame_crc(info.frame_id, data, info.crc_reg),)) + data[1:]

    def _pack(self, info: MessageInfo, signals: Mapping[str, Any], saturate: bool) -> bytes:
        if info.fast is not None:
            return info.fast.encode(signals, saturate)
        return self._pack_cantools(info, signals, saturate)

    @staticmethod
    def _pack_cantools(info: MessageInfo, signals: Mapping[str, Any], saturate: bool) -> bytes:
        msg = info.cantools
        sig = {}
        for s in msg.signals:
            if s.name in signals:
                v = signals[s.name]
                if isinstance(v, float) and math.isnan(v):
                    raise EncodeError("nan", s.name, msg.name, "NaN")
                if saturate and s.minimum is not None and s.maximum is not None:
                    v = min(max(v, s.minimum), s.maximum)
                sig[s.name] = v
        try:
            return bytes(msg.encode(sig, strict=True))
        except Exception as exc:
            raise EncodeError("out_of_range", "?", msg.name, str(exc)) from exc

    def encode(
        self,
        function: str,
        node: int | None,
        signals: Mapping[str, Any],
        e2e: E2ESender | None = None,
        *,
        saturate: bool = False,
        si: bool = False,
    ) -> can.Message:
        """A ready-to-send frame of ``function`` for ``node``, values in the DBC's units (see the module)."""
        info, data = self.encode_data(function, node, signals, e2e, saturate=saturate, si=si)
        return can.Message(
            arbitration_id=info.frame_id,
            data=data,
            is_extended_id=False,
            is_fd=info.is_fd,
            bitrate_switch=info.brs and info.is_fd,
        )

    def to_wire(self, function: str, node: int | None, signals: Mapping[str, Any]) -> dict[str, Any]:
        """SI values -> the DBC's units for one frame (``ParamValue`` by its ``ParamIndex``'s unit)."""
        info = self.message(function, node)
        out = dict(signals)
        for name, factor in info.si_factors:
            if name in out:
                out[name] = out[name] / factor
        if "ParamValue" in out and "ParamIndex" in out:
            p = self.parameters.get(int(out["ParamIndex"]))
            if p is not None and p.to_si != 1.0:
                out["ParamValue"] = out["ParamValue"] / p.to_si
        return out

    def to_si(self, info: MessageInfo, signals: dict[str, Any]) -> dict[str, Any]:
        """Wire values (a decoded dict of ``info``'s frame) -> SI, in place; returns ``signals``."""
        for name, factor in info.si_factors:
            if name in signals:
                signals[name] = signals[name] * factor
        if "ParamValue" in signals:
            p = self.parameters.get(int(signals.get("ParamIndex", 0)))
            if p is not None and p.to_si != 1.0:
                signals["ParamValue"] = signals["ParamValue"] * p.to_si
        return signals

    def encode_si(
        self,
        function: str,
        node: int | None,
        signals: Mapping[str, Any],
        e2e: E2ESender | None = None,
        *,
        saturate: bool = False,
    ) -> can.Message:
        """``encode`` with values in SI (m, m/s, Pa, A, s, °C)."""
        return self.encode(function, node, signals, e2e, saturate=saturate, si=True)

    # ------------------------------------------------------------------------------------------ decoding

    def decode(
        self, msg: Any, e2e: E2EReceiver | None = None, *, check_crc: bool = True
    ) -> Decoded | Rejection:
        """Decoded or Rejection for any input; never raises (module docstring)."""
        return self._decode_guarded(msg, e2e, check_crc, False)

    def _decode_guarded(
        self, msg: Any, e2e: E2EReceiver | None, check_crc: bool, si: bool
    ) -> Decoded | Rejection:
        try:
            return self._decode(msg, e2e, check_crc, si)
        except Exception as exc:  # the contract: nothing escapes to the caller
            try:
                aid = int(msg.arbitration_id)
            except Exception:
                aid = -1
            return Rejection(Reason.MALFORMED, aid, f"undecodable frame: {type(exc).__name__}: {exc}")

    def _decode(self, msg: Any, e2e: E2EReceiver | None, check_crc: bool, si: bool) -> Decoded | Rejection:
        aid = msg.arbitration_id
        ts = msg.timestamp
        if msg.is_extended_id:
            return Rejection(
                Reason.UNKNOWN_ID, aid, f"extended ID {aid:#x}: the protocol uses 11-bit IDs", timestamp=ts
            )
        info = self.by_id.get(aid)
        if info is None:
            return Rejection(
                Reason.UNKNOWN_ID, aid, f"no message with ID {aid:#x} in {self.path.name}", timestamp=ts
            )
        fn, node = info.function, info.node
        if msg.is_remote_frame or msg.is_error_frame:
            kind = "remote" if msg.is_remote_frame else "error"
            return Rejection(Reason.MALFORMED, aid, f"{kind} frame", fn, node, timestamp=ts)
        data = msg.data
        n = len(data)
        if n != info.length:
            return Rejection(
                Reason.WRONG_DLC,
                aid,
                f"{info.name}: {n} data bytes, expected {info.length}",
                fn,
                node,
                timestamp=ts,
            )
        if msg.dlc != n:
            return Rejection(
                Reason.MALFORMED,
                aid,
                f"{info.name}: dlc {msg.dlc} but {n} data bytes",
                fn,
                node,
                timestamp=ts,
            )
        if data.__class__ is not bytearray and data.__class__ is not bytes:
            data = bytes(data)
        if info.e2e:
            if check_crc:
                if info.crc_int is not None:
                    crc = info.crc_int(int.from_bytes(data, "little"), info.crc_const)
                else:
                    crc = self.crc.frame_crc(aid, data, info.crc_reg)
                if crc != data[0]:
                    return Rejection(
                        Reason.CRC,
                        aid,
                        f"{info.name}: CRC {data[0]:#04x}, computed {crc:#04x}",
                        fn,
                        node,
                        "CRC",
                        ts,
                    )
            if e2e is not None:
                why = e2e.check(fn, node, data[1] & 0x0F)
                if why is not None:
                    return Rejection(Reason.COUNTER, aid, f"{info.name}: {why}", fn, node, "Counter", ts)
        if info.fast is not None:
            direct = si and info.fast_si
            res = info.fast.decode_si(data) if direct else info.fast.decode(data)
            if res.__class__ is tuple:
                reason, signal, detail = res
                return Rejection(Reason(reason), aid, f"{info.name}.{signal}: {detail}", fn, node, signal, ts)
            if si and not direct:
                self.to_si(info, res)
            return Decoded(fn, node, res, aid, ts)
        res = self._decode_cantools(info, bytes(data), ts)
        if si and isinstance(res, Decoded):
            self.to_si(info, res.signals)
        return res

    def _decode_cantools(self, info: MessageInfo, data: bytes, ts: float) -> Decoded | Rejection:
        aid, fn, node = info.frame_id, info.function, info.node
        try:
            sig = info.cantools.decode(data, decode_choices=False, scaling=True)
        except Exception as exc:
            return Rejection(Reason.MALFORMED, aid, f"{info.name}: {exc}", fn, node, timestamp=ts)
        for s in info.cantools.signals:
            if s.name not in sig:
                continue
            v = sig[s.name]
            if isinstance(v, float) and math.isnan(v):
                return Rejection(Reason.NAN, aid, f"{info.name}.{s.name}: NaN", fn, node, s.name, ts)
            tol = abs(s.conversion.scale) * 1e-6
            if (s.minimum is not None and v < s.minimum - tol) or (
                s.maximum is not None and v > s.maximum + tol
            ):
                return Rejection(
                    Reason.OUT_OF_RANGE,
                    aid,
                    f"{info.name}.{s.name}: {v!r} outside range",
                    fn,
                    node,
                    s.name,
                    ts,
                )
        return Decoded(fn, node, dict(sig), aid, ts)

    def decode_si(
        self, msg: Any, e2e: E2EReceiver | None = None, *, check_crc: bool = True
    ) -> Decoded | Rejection:
        """``decode`` with the values converted to SI."""
        return self._decode_guarded(msg, e2e, check_crc, True)


_codecs: dict[bool, Codec] = {}
_codecs_lock = threading.Lock()


def shared_codec(fd: bool = False) -> Codec:
    """One :class:`Codec` per profile and process: loading a DBC takes about a second, and a Codec
    holds no per-bus state (E2E state lives in the senders and receivers), so a process's users share it."""
    with _codecs_lock:
        if fd not in _codecs:
            _codecs[fd] = Codec(fd=fd)
        return _codecs[fd]
