"""Per-frame encoders/decoders compiled from the DBC: one generated Python function per message and direction.

Why: ``cantools`` interprets its signal tree on every call (10–20 µs a frame); at 1 kHz times 16 nodes times
both directions that is most of a core. Here each message's layout becomes straight-line integer code — the
payload as one little-endian ``int``, each signal a shift and a mask — generated once from the ``cantools``
message, so the DBC stays the single source of truth. The scaling and rounding are the same expressions
``cantools`` evaluates (``round((v - offset) / scale)``, ``raw * scale + offset``), which is what makes the
output bit-identical (tests/dbc/test_dbc_fastcodec.py checks it with hypothesis for every message).

Supported: little-endian (Intel) integer signals, IEEE float32/float64 signals, one level of multiplexing.
:func:`compile_message` raises ``NotImplementedError`` for anything else; the caller falls back to cantools.

Range handling: ``encode`` rejects NaN and values outside [minimum, maximum] (``cantools``'s tolerance of
1e-6 LSB), or clamps them into the range with ``saturate=True`` (NaN is never clamped). ``decode`` checks each
raw value against the raw range the physical range maps to, so rounding in ``raw * scale`` cannot make a legal
maximum fail.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from .errors import UsageError

_F32 = struct.Struct("<f")
_F64 = struct.Struct("<d")


class EncodeError(UsageError):
    """A signal value cannot be put on the wire; ``reason`` is ``missing``, ``nan`` or ``out_of_range``."""

    def __init__(self, reason: str, signal: str, message: str, detail: str) -> None:
        super().__init__(f"{message}.{signal}: {detail}")
        self.reason = reason
        self.signal = signal


@dataclass(frozen=True, slots=True)
class FastMessage:
    """The compiled codec of one message.

    ``encode(signals, saturate=False) -> bytes`` (raises :class:`EncodeError`);
    ``decode(data) -> dict | (reason, signal, detail)``: a dict of every signal of the frame's layout, or a
    tuple naming the first bad signal (reason ``nan``, ``out_of_range`` or ``malformed`` for an unknown
    multiplexer value). ``decode`` expects ``len(data) == length`` and ``bytes``/``bytearray``; the caller
    checks that. ``encode_int(signals, saturate=False[, counter])`` returns the payload as a little-endian
    integer; ``encode_si_int`` / ``decode_si`` take / give SI values (compiled when ``si`` factors are given).
    """

    name: str
    frame_id: int
    length: int
    encode: Callable[..., bytes]
    decode: Callable[[bytes], Any]
    source: str
    encode_int: Callable[..., int] | None = None
    encode_si_int: Callable[..., int] | None = None
    decode_si: Callable[[bytes], Any] | None = None
    e2e: bool = False


def _err(reason: str, signal: str, message: str, detail: str) -> EncodeError:
    return EncodeError(reason, signal, message, detail)


def _sig_info(sig: Any) -> dict[str, Any]:
    conv = sig.conversion
    scale, offset = conv.scale, conv.offset
    identity = scale == 1 and offset == 0 and type(scale) is int and type(offset) is int
    if sig.byte_order != "little_endian":
        raise NotImplementedError(f"{sig.name}: big-endian signals are not compiled")
    if sig.is_float and sig.length not in (32, 64):
        raise NotImplementedError(f"{sig.name}: float of {sig.length} bits")
    if not sig.is_float and conv.is_float:  # pragma: no cover - defensive
        raise NotImplementedError(f"{sig.name}: float conversion on an integer signal")
    lo_raw = -(1 << (sig.length - 1)) if sig.is_signed else 0
    hi_raw = (1 << (sig.length - 1)) - 1 if sig.is_signed else (1 << sig.length) - 1
    rmin, rmax = lo_raw, hi_raw
    if not sig.is_float:
        if sig.minimum is not None:
            rmin = max(lo_raw, math.ceil((sig.minimum - offset) / scale - 1e-6))
        if sig.maximum is not None:
            rmax = min(hi_raw, math.floor((sig.maximum - offset) / scale + 1e-6))
        if scale < 0:  # pragma: no cover - no negative scales in this protocol
            raise NotImplementedError(f"{sig.name}: negative scale")
    tol = abs(scale) * 1e-6
    return {
        "name": sig.name,
        "start": sig.start,
        "length": sig.length,
        "mask": (1 << sig.length) - 1,
        "signed": sig.is_signed,
        "float": sig.is_float,
        "scale": scale,
        "offset": offset,
        "identity": identity,
        "min": sig.minimum,
        "max": sig.maximum,
        "emin": None if sig.minimum is None else sig.minimum - tol,
        "emax": None if sig.maximum is None else sig.maximum + tol,
        "rmin": rmin,
        "rmax": rmax,
        "check_raw": (rmin, rmax) != (lo_raw, hi_raw),
    }


def _signal_groups(msg: Any) -> tuple[list[Any], Any, dict[int, list[Any]]]:
    """(root signals, multiplexer signal or None, {mux value: signals})."""
    muxers = [sig for sig in msg.signals if sig.is_multiplexer]
    if len(muxers) > 1:
        raise NotImplementedError("more than one multiplexer")
    muxer = muxers[0] if muxers else None
    if muxer is not None and (muxer.is_float or muxer.multiplexer_ids):
        raise NotImplementedError("float or nested multiplexer")
    root, branches = [], {}
    for sig in msg.signals:
        if sig.multiplexer_ids and not sig.is_multiplexer:
            if muxer is None or sig.multiplexer_signal != muxer.name:
                raise NotImplementedError("nested multiplexing")
            for mid in sig.multiplexer_ids:
                branches.setdefault(mid, []).append(sig)
        else:
            root.append(sig)
    return root, muxer, branches


class _Gen:
    """Source of one message's functions; values the code needs go to ``ns`` and are bound as positional
    defaults after the real parameters: local loads, the fastest in CPython (keyword-only defaults would be
    looked up in a dict on every call). The 16 nodes' copies of a layout share one source, hence one code
    object. Callers pass only the documented parameters."""

    def __init__(self, ns: dict[str, Any], prefix: str) -> None:
        self.ns = ns
        self.prefix = prefix  # one per function: the wire and SI decoders' tables differ under one name
        self.bound: list[str] = []
        self.uses_x = False  # the payload integer is needed
        self.nbits = 0  # payload bits (decoders: a field ending there needs no mask)
        self.struct_bits: dict[int, str] = {}  # signal index -> local holding its raw bits (struct runs)

    def const(self, name: str, value: Any) -> str:
        name = f"{self.prefix}{name}"
        self.ns[name] = value
        if name not in self.bound:
            self.bound.append(name)
        return name

    def signature(self, head: str) -> str:
        names = ", ".join(f"{n}={n}" for n in self.bound)
        return f"{head[:-2]}, {names}):" if names else head


def _enc_lines(s: dict[str, Any], idx: int, g: _Gen, ind: str, factor: float | None) -> list[str]:
    """Code that reads signal s from dict ``sig`` (``/ factor``: SI -> wire) and ORs its raw bits into x."""
    n = s["name"]
    v = f"v{idx}"
    out = [
        f"{ind}try:",
        f"{ind}    {v} = sig[{n!r}]",
        f"{ind}except KeyError:",
        f"{ind}    raise _err('missing', {n!r}, MSG, 'signal missing') from None",
    ]
    if factor is not None:
        out.append(f"{ind}{v} = {v} / {g.const(f'_SI{idx}', factor)}")  # as Codec.to_wire: value / factor
    if s["emin"] is not None:
        lo, hi = g.const(f"_LO{idx}", s["emin"]), g.const(f"_HI{idx}", s["emax"])
        mn, mx = g.const(f"_MN{idx}", s["min"]), g.const(f"_MX{idx}", s["max"])
        out += [
            f"{ind}if not ({lo} <= {v} <= {hi}):",
            f"{ind}    if {v} != {v}:",
            f"{ind}        raise _err('nan', {n!r}, MSG, 'NaN')",
            f"{ind}    if not saturate:",
            f"{ind}        raise _err('out_of_range', {n!r}, MSG, f'{{{v}!r}} outside [{{{mn}}}, {{{mx}}}]')",
            f"{ind}    {v} = {mn} if {v} < {mn} else {mx}",
        ]
    if s["float"]:
        pk = "_F32" if s["length"] == 32 else "_F64"
        raw = f"int.from_bytes({g.const(pk, _F32 if pk == '_F32' else _F64)}.pack({v}), 'little')"
    elif s["identity"]:
        raw = f"round({v})"
    else:
        raw = f"round(({v} - {g.const(f'_OF{idx}', s['offset'])}) / {g.const(f'_SC{idx}', s['scale'])})"
    if s["signed"] and not s["float"]:
        raw = f"({raw} & {s['mask']:#x})"
    shift = f" << {s['start']}" if s["start"] else ""
    out.append(f"{ind}x |= {raw}{shift}")
    return out


TABLE_BITS = 16  # integer signals up to this width decode through a lookup table
_TABLES: dict[tuple, tuple] = {}


def _table(s: dict[str, Any], factor: float | None) -> tuple:
    """raw bits -> physical value (``raw * scale + offset`` as cantools computes it, then ``* factor`` as
    ``Codec.to_si`` does), None if out of range. Shared between messages with the same signal definition."""
    key = (s["length"], s["signed"], s["scale"], type(s["scale"]), s["offset"], type(s["offset"]),
           s["rmin"], s["rmax"], s["identity"], factor)  # fmt: skip
    t = _TABLES.get(key)
    if t is None:
        n, sc, of, lo, hi = s["length"], s["scale"], s["offset"], s["rmin"], s["rmax"]
        full = 1 << n

        def phys(a: int, b: int) -> list:  # raw values a..b-1 (signed), None outside [lo, hi]
            inside = range(max(a, lo), min(b, hi + 1))
            vals = list(inside) if s["identity"] else [r * sc + of for r in inside]
            if factor is not None:
                vals = [v * factor for v in vals]
            return [None] * max(0, min(b, lo) - a) + vals + [None] * max(0, b - max(a, hi + 1))

        vals = phys(0, full // 2) + phys(-(full // 2), 0) if s["signed"] else phys(0, full)
        t = _TABLES[key] = tuple(vals)
    return t


def _bits(s: dict[str, Any], g: _Gen) -> str:
    """Expression of the signal's raw bits: from one payload byte when the field lies inside one (small-int
    arithmetic, no big-int shift), else from the payload integer ``x``."""
    start, length, mask = s["start"], s["length"], s["mask"]
    b, o = divmod(start, 8)
    if o + length <= 8:
        byte = f"data[{b}]"
        if o == 0:
            return byte if length == 8 else f"{byte} & {mask:#x}"
        return f"{byte} >> {o}" if o + length == 8 else f"({byte} >> {o}) & {mask:#x}"
    g.uses_x = True
    if start and start + length == g.nbits:  # the topmost field: x has no bits above it
        return f"x >> {start}"
    shift = f"(x >> {start})" if start else "x"
    return f"{shift} & {mask:#x}"


class _Scope:
    """Decode statements of one branch; table range checks are batched (one ``or`` chain) but flushed before
    any other check, so the first bad signal in DBC order is still the one reported."""

    def __init__(self, ind: str) -> None:
        self.ind = ind
        self.lines: list[str] = []
        self.pending: list[tuple[str, str, str]] = []  # (local, bits expression, error tuple source)

    def flush(self) -> None:
        if not self.pending:
            return
        ind = self.ind
        if len(self.pending) == 1:
            r, _, err = self.pending[0]
            self.lines += [f"{ind}if {r} is None:", f"{ind}    return {err}"]
        else:
            self.lines.append(f"{ind}if " + " or ".join(f"{r} is None" for r, _, _ in self.pending) + ":")
            for r, _, err in self.pending:
                self.lines += [f"{ind}    if {r} is None:", f"{ind}        return {err}"]
        self.pending = []


def _dec_signal(s: dict[str, Any], idx: int, g: _Gen, sc: _Scope, factor: float | None) -> str:
    """Emit the statements for signal s into the scope; return the expression of its value in the dict."""
    n = s["name"]
    r = f"r{idx}"
    ind = sc.ind
    bits = g.struct_bits.get(idx) or _bits(s, g)
    if factor == 1.0:
        factor = None
    if s["float"]:
        sc.flush()
        pk = "_F32" if s["length"] == 32 else "_F64"
        pkn = g.const(pk, _F32 if pk == "_F32" else _F64)
        if s["start"] % 8 == 0:
            sc.lines.append(f"{ind}{r} = {pkn}.unpack_from(data, {s['start'] // 8})[0]")
        else:
            sc.lines.append(f"{ind}{r} = {pkn}.unpack(({bits}).to_bytes({s['length'] // 8}, 'little'))[0]")
        sc.lines += [f"{ind}if {r} != {r}:", f"{ind}    return ('nan', {n!r}, 'NaN')"]
        if s["emin"] is not None:
            lo, hi = g.const(f"_LO{idx}", s["emin"]), g.const(f"_HI{idx}", s["emax"])
            sc.lines += [
                f"{ind}if not ({lo} <= {r} <= {hi}):",
                f"{ind}    return ('out_of_range', {n!r}, f'{{{r}!r}} outside the range')",
            ]
        if factor is not None:
            sc.lines.append(f"{ind}{r} = {r} * {g.const(f'_SI{idx}', factor)}")
        return r
    plain = s["identity"] and not s["signed"] and not s["check_raw"]
    if plain:  # computed inside the returned dict literal
        return bits if factor is None else f"({bits}) * {g.const(f'_SI{idx}', factor)}"
    if s["length"] <= TABLE_BITS:
        t = g.const(f"_T{idx}", _table(s, factor))
        if not s["check_raw"]:
            return f"{t}[{bits}]"
        mn, mx = g.const(f"_MN{idx}", s["min"]), g.const(f"_MX{idx}", s["max"])
        sc.lines.append(f"{ind}{r} = {t}[{bits}]")
        err = f"('out_of_range', {n!r}, f'raw {{{bits}}} outside [{{{mn}}}, {{{mx}}}]')"
        sc.pending.append((r, bits, err))
        return r
    sc.flush()
    sc.lines.append(f"{ind}{r} = {bits}")
    if s["signed"]:
        sc.lines.append(f"{ind}if {r} & {1 << (s['length'] - 1):#x}: {r} -= {1 << s['length']:#x}")
    if s["check_raw"]:
        mn, mx = g.const(f"_MN{idx}", s["min"]), g.const(f"_MX{idx}", s["max"])
        rmin, rmax = g.const(f"_RMIN{idx}", s["rmin"]), g.const(f"_RMAX{idx}", s["rmax"])
        sc.lines += [
            f"{ind}if not ({rmin} <= {r} <= {rmax}):",
            f"{ind}    return ('out_of_range', {n!r}, f'raw {{{r}}} outside [{{{mn}}}, {{{mx}}}]')",
        ]
    if not s["identity"]:
        scale, offset = g.const(f"_SC{idx}", s["scale"]), g.const(f"_OF{idx}", s["offset"])
        sc.lines.append(f"{ind}{r} = {r} * {scale} + {offset}")
    if factor is not None:
        sc.lines.append(f"{ind}{r} = {r} * {g.const(f'_SI{idx}', factor)}")
    return r


_STRUCT_CODES = {16: "H", 32: "I", 64: "Q"}


def _struct_runs(sigs: list, infos: dict, index: dict, g: _Gen, sc: _Scope) -> None:
    """Byte-aligned 16/32/64-bit integer fields that follow each other in the payload are read by one
    ``struct.unpack_from`` (small ints, no big-int shifts); their raw bits go to locals ``u<idx>``.

    Unsigned format codes: the raw bits, exactly what the shift-and-mask expression gives (sign extension
    and tables work on raw bits as before)."""
    run: list[tuple[int, dict[str, Any]]] = []

    def close() -> None:
        if len(run) >= 2:
            fmt = "<" + "".join(_STRUCT_CODES[s["length"]] for _, s in run)
            st = g.const(f"_S{run[0][0]}", struct.Struct(fmt))
            names = [f"u{i}" for i, _ in run]
            sc.lines.append(f"{sc.ind}{', '.join(names)} = {st}.unpack_from(data, {run[0][1]['start'] // 8})")
            for (i, _), nm in zip(run, names, strict=True):
                g.struct_bits[i] = nm
        run.clear()

    for sig in sigs:
        s = infos[sig.name]
        ok = not s["float"] and s["start"] % 8 == 0 and s["length"] in _STRUCT_CODES
        if ok and run and run[-1][1]["start"] + run[-1][1]["length"] == s["start"]:
            run.append((index[sig.name], s))
            continue
        close()
        if ok:
            run.append((index[sig.name], s))
    close()


def _decoder(name: str, msg: Any, root: list, muxer: Any, branches: dict, infos: dict, index: dict,
             ns: dict[str, Any], si: Mapping[str, float] | None) -> str:  # fmt: skip
    """Source of one decoder (wire units, or SI with ``si`` = {signal: factor})."""
    g = _Gen(ns, f"_{name}")
    g.nbits = 8 * msg.length
    factor = (lambda sig: si.get(sig.name)) if si is not None else (lambda sig: None)
    body: list[str] = []
    top = _Scope("    ")
    _struct_runs(root, infos, index, g, top)
    items = [f"{s.name!r}: {_dec_signal(infos[s.name], index[s.name], g, top, factor(s))}" for s in root]
    if muxer is None:
        top.flush()
        body += [*top.lines, "    return {" + ", ".join(items) + "}"]
    else:
        top.flush()
        body += top.lines
        mraw = infos[muxer.name]
        body.append(f"    m = {_bits(mraw, g)}")  # cantools selects the branch by the raw multiplexer value
        known = set(branches)
        for mid, sigs in sorted(branches.items()):
            body.append(f"    if m == {mid}:")
            sc = _Scope("        ")
            _struct_runs(sigs, infos, index, g, sc)
            bitems = [
                f"{s.name!r}: {_dec_signal(infos[s.name], index[s.name], g, sc, factor(s))}" for s in sigs
            ]
            sc.flush()
            body += [*sc.lines, "        return {" + ", ".join(items + bitems) + "}"]
        # Values of the multiplexer's range that select no signals are legal frames with only root signals.
        lo, hi = mraw["rmin"], mraw["rmax"]
        empty = [v for v in range(lo, hi + 1) if v not in known] if hi - lo < 4096 else []
        if empty:
            body.append(f"    if m in {g.const('_EMPTY_MUX', frozenset(empty))}:")
            body.append("        return {" + ", ".join(items) + "}")
        mn = muxer.name
        body.append(f"    return ('malformed', {mn!r}, f'{mn} = {{m}} selects no layout')")
    if g.uses_x:
        body.insert(0, "    x = int.from_bytes(data, 'little')")
    return "\n".join([g.signature(f"def {name}(data):"), *body])


def _encoder(name: str, msg: Any, root: list, muxer: Any, branches: dict, infos: dict, index: dict,
             ns: dict[str, Any], si: Mapping[str, float] | None, e2e: bool, as_int: bool) -> str:  # fmt: skip
    """Source of one encoder: wire or SI values; ``counter`` argument for E2E frames (CRC bits left 0);
    returns the payload bytes, or the payload integer (``as_int``)."""
    g = _Gen(ns, f"_{name}")
    factor = (lambda sig: si.get(sig.name)) if si is not None else (lambda sig: None)
    head = f"def {name}(sig, saturate=False{', counter=None' if e2e else ''}):"
    lines = ["    x = 0"]
    cinfo = infos.get("Counter")
    for sig in root:
        s = infos[sig.name]
        f = factor(sig)
        f = None if f == 1.0 else f
        if e2e and sig.name in ("CRC", "Counter"):
            lines.append("    if counter is None:")
            lines += _enc_lines(s, index[sig.name], g, "        ", f)
            if sig.name == "Counter":
                lines += ["    else:", f"        x |= (counter & {cinfo['mask']:#x}) << {cinfo['start']}"]
            continue
        lines += _enc_lines(s, index[sig.name], g, "    ", f)
    if muxer is not None:
        lines.append(f"    m = round(v{index[muxer.name]})")
        first = True
        for mid, sigs in sorted(branches.items()):
            lines.append(f"    {'if' if first else 'elif'} m == {mid}:")
            first = False
            for sig in sigs:
                f = factor(sig)
                lines += _enc_lines(infos[sig.name], index[sig.name], g, "        ", None if f == 1.0 else f)
        # A multiplexer value without signals (e.g. Mode DISABLED) carries only the root signals.
    lines.append("    return x" if as_int else f"    return x.to_bytes({msg.length}, 'little')")
    return "\n".join([g.signature(head), *lines])


_CODE: dict[str, Any] = {}


def compile_message(msg: Any, si: Mapping[str, float] | None = None, e2e: bool = False) -> FastMessage:
    """Generate and compile the encoders and decoders of one ``cantools`` message.

    ``si``: {signal name: factor} with value_SI = value_wire * factor (``Codec.to_si``); when given, the SI
    variants ``encode_si_int`` / ``decode_si`` are compiled too (the same expressions as converting before
    or after the wire codec, hence the same bits). ``e2e``: the frame's ``CRC``/``Counter`` take the
    ``counter`` argument of ``encode_int``/``encode_si_int`` when it is given (CRC bits 0, the caller adds
    the CRC).
    """
    root, muxer, branches = _signal_groups(msg)
    infos = {sig.name: _sig_info(sig) for sig in msg.signals}
    index = {sig.name: i for i, sig in enumerate(msg.signals)}
    e2e = e2e and {"CRC", "Counter"} <= set(infos) and not infos["Counter"]["signed"]
    ns: dict[str, Any] = {"_err": _err, "MSG": msg.name}
    parts = [
        _encoder("encode", msg, root, muxer, branches, infos, index, ns, None, False, False),
        _encoder("encode_int", msg, root, muxer, branches, infos, index, ns, None, e2e, True),
        _decoder("decode", msg, root, muxer, branches, infos, index, ns, None),
    ]
    if si is not None:
        parts += [
            _encoder("encode_si_int", msg, root, muxer, branches, infos, index, ns, si, e2e, True),
            _decoder("decode_si", msg, root, muxer, branches, infos, index, ns, si),
        ]
    source = "\n\n".join(parts) + "\n"
    code = _CODE.get(source)
    if code is None:  # the 16 nodes' copies of a message share one layout, hence one code object
        code = _CODE[source] = compile(source, f"<fastcodec {msg.name}>", "exec")
    exec(code, ns)
    return FastMessage(
        msg.name, msg.frame_id, msg.length, ns["encode"], ns["decode"], source, ns["encode_int"],
        ns.get("encode_si_int"), ns.get("decode_si"), e2e,
    )  # fmt: skip


def compile_all(messages: Mapping[int, Any]) -> dict[int, FastMessage]:
    """Compile every message that the fast path supports; the others are left out (caller uses cantools)."""
    out = {}
    for fid, msg in messages.items():
        try:
            out[fid] = compile_message(msg)
        except NotImplementedError:
            continue
    return out
