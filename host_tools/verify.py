"""``ieha-ctl verify``: closed-loop regression of a lockstep trace against the model.

The robot-side frames of the trace (SYNC, Command, ParamRequest) are replayed into a fresh in-process
emulator Engine, one tick per SYNC (``emulator.replay.replay_commands``: the lock-step semantics of
docs/architecture.md), and every device frame the model produces is compared with the recorded one of the
same ID and position in that ID's sequence (the i-th Feedback_N01 of the trace against the model's i-th);
the divergence report names the model's tick.

Default: bit-exact, payload against payload — what a trace recorded from ``ieha-emu --mode lockstep`` with
the same seed and parameters must give. With ``--tol SIGNAL=VALUE`` the comparison is per decoded signal
(SI) within tolerance (unlisted signals must be equal; the CRC is then not compared, since it follows the
values).

Alignment (:mod:`host_tools.align`): device ticks are matched to recorded SYNCs by the Feedback's Tick
signal, so SYNCs the device never saw (sent before it was up, or lost by its socket) are reported and not
replayed, and a lost Feedback costs that frame, not the rest of the run; the recorder must start before
the emulator's first tick. Seed, plant and firmware parameters and rate come from the run identity the
emulator announced to the recorder (:mod:`dbc.runinfo`, in the trace header); options override them.
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import can

from dbc.errors import UsageError

from . import protocol
from .traces import Trace, TraceHeader, write_frames

DEVICE_FUNCTIONS = ("Feedback", "Diagnostics", "Heartbeat", "Emergency", "ParamResponse")
E2E_FIELDS = ("CRC",)


class VerifyInputError(UsageError):
    """The trace cannot be verified at all (no SYNC, no commands, bad params): exit 2."""


def _is_fd(trace: Trace) -> bool:
    if trace.header is not None and trace.header.bus.get("fd"):
        return True
    return any(m.is_fd or len(m.data) > 8 for m in trace.frames)


def run_identity(trace: Trace, nodes: list[int]) -> tuple[dict[str, Any] | None, str | None]:
    """The announced emulator run behind the trace's nodes (:mod:`dbc.runinfo`), and a note if ambiguous."""
    ems = list(trace.header.emulators) if trace.header is not None else []
    cands = [e for e in ems if set(e.get("nodes") or []) & set(nodes)]
    if not cands:
        return None, None

    def ident(e: dict[str, Any]) -> tuple:
        return (e.get("seed"), repr(e.get("params")), repr(e.get("firmware_params")), e.get("rate_hz"))

    chosen = max(cands, key=lambda e: e.get("started_unix") or 0)
    note = None
    if len({ident(e) for e in cands}) > 1:
        note = (
            f"{len(cands)} emulator runs announced on the bus; using the last started "
            f"(pid {chosen.get('pid')})"
        )
    return chosen, note


def _settings(trace, nodes, params, firmware_params, seed):
    """Seed, plant and firmware parameters, rate: explicit option > trace header > default; and from where."""
    from emulator import run
    from emulator.model import FirmwareParams, IEHAParams, ParamError

    ident, note = run_identity(trace, nodes)
    notes = [note] if note else []
    used: dict[str, str] = {}
    hdr_seed = trace.header.extra.get("seed") if trace.header is not None else None
    if seed is not None:
        used["seed"] = "--seed"
    elif ident is not None and ident.get("seed") is not None:
        seed, used["seed"] = int(ident["seed"]), "trace header"
    elif hdr_seed is not None:
        seed, used["seed"] = int(hdr_seed), "trace header"
    else:
        seed, used["seed"] = 0, "default (the trace records no emulator run)"
    try:
        if params is not None:
            p, used["params"] = run.load_params(params), f"--params {params}"
        elif ident is not None and ident.get("params") is not None:
            raw = ident["params"]
            p = (
                [IEHAParams.from_dict(x, "trace header") for x in raw]
                if isinstance(raw, list)
                else IEHAParams.from_dict(raw, "trace header")
            )
            used["params"] = "trace header"
        else:
            p, used["params"] = None, "defaults (Appendix I)"
        if firmware_params is not None:
            fp = run.load_firmware_params(firmware_params)
            used["firmware_params"] = f"--firmware-params {firmware_params}"
        elif ident is not None and ident.get("firmware_params") is not None:
            raw = ident["firmware_params"]
            fp = [FirmwareParams(**x) for x in raw] if isinstance(raw, list) else FirmwareParams(**raw)
            used["firmware_params"] = "trace header"
        else:
            fp, used["firmware_params"] = None, "defaults"
    except (ValueError, TypeError, ParamError) as e:
        raise VerifyInputError(str(e)) from None
    rate = float(ident.get("rate_hz") or 1000.0) if ident is not None else 1000.0
    if ident is not None:
        if ident.get("mode") not in (None, "lockstep"):
            notes.append(
                f"the recorded run was in {ident.get('mode')} mode, not lockstep: expect differences"
            )
        if ident.get("faults"):
            kinds = ", ".join(sorted({f.get("type", "?") for f in ident["faults"]}))
            notes.append(f"the recorded run injected faults ({kinds}); they are not replayed")
    return seed, p, fp, rate, used, notes


def _pair(rec: list[tuple[int, can.Message]], mod: list[tuple[int, can.Message]], tol: int):
    """Merge two tick-ordered lists; pairs within ``tol`` ticks, else one side alone."""
    i = j = 0
    out: list[tuple[int, can.Message | None, can.Message | None]] = []
    while i < len(rec) or j < len(mod):
        if i < len(rec) and j < len(mod) and abs(rec[i][0] - mod[j][0]) <= tol:
            out.append((mod[j][0], rec[i][1], mod[j][1]))
            i += 1
            j += 1
        elif j >= len(mod) or (i < len(rec) and rec[i][0] < mod[j][0]):
            out.append((rec[i][0], rec[i][1], None))
            i += 1
        else:
            out.append((mod[j][0], None, mod[j][1]))
            j += 1
    return out


def verify(
    trace: Trace,
    *,
    params: Any = None,
    firmware_params: Any = None,
    seed: int | None = None,
    tolerances: dict[str, float] | None = None,
    out: str | Path | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Replay and compare; the result dict's ``match`` is the verdict (see the module docstring)."""
    from dbc.codec import Codec, Decoded
    from emulator import replay

    from .align import align

    tolerances = dict(tolerances or {})
    # file order can differ from arrival order when the writer logs its own sends (track --log): the
    # timestamps (one clock) give the order the bus saw; the sort is stable for equal stamps.
    frames = sorted(trace.frames, key=lambda m: m.timestamp)
    n_sync = sum(1 for m in frames if m.arbitration_id == protocol.SYNC_ID and not m.is_extended_id)
    if n_sync == 0:
        raise VerifyInputError(
            f"{trace.path}: no SYNC frames: verify needs a lockstep trace "
            "(ieha-ctl track --sync against ieha-emu --mode lockstep)"
        )
    nodes = sorted(
        {
            c[1]
            for m in frames
            if (c := protocol.classify(m.arbitration_id)) is not None
            and c[0] in ("Command", *DEVICE_FUNCTIONS)
            and not m.is_extended_id
        }
    )
    if not any((c := protocol.classify(m.arbitration_id)) and c[0] == "Command" for m in frames):
        raise VerifyInputError(f"{trace.path}: no Command frames: nothing to replay")
    fd = _is_fd(trace)
    seed, p, fp, rate, used, notes = _settings(trace, nodes, params, firmware_params, seed)
    codec = Codec(fd=fd)

    def decode(m: can.Message) -> dict[str, float] | None:
        d = codec.decode_si(m, check_crc=False)
        return d.signals if isinstance(d, Decoded) else None

    def attempt(start_offset: int | None) -> tuple[dict[str, Any], Any, Any]:
        al = align(frames, nodes, fd, start_offset)
        bar = None
        on_tick = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n_sync, unit="tick", leave=False, mininterval=0.5)

            def on_tick(_eng, _k):
                bar.update(1)

        try:
            res = replay.replay_commands(
                al.robot, nodes, params=p, seed=seed, fd=fd, firmware_params=fp, rate=rate, on_tick=on_tick
            )
        finally:
            if bar is not None:
                bar.close()
        return _compare(al, res, decode, tolerances), al, res

    r, al, res = attempt(None)
    if not r["match"] and al.aligned and al.unseen_at_start > 0:
        # the device's first Feedback may have come after the next SYNC (a slow start): one SYNC earlier
        r2, al2, res2 = attempt(al.unseen_at_start - 1)
        if (
            r2["match"]
            or r2["differing_frames"] + r2["missing_in_model"] < r["differing_frames"] + r["missing_in_model"]
        ):
            r, al, res = r2, al2, res2
    if out:
        write_frames(
            out,
            res.frames,
            TraceHeader.new(
                bus={"interface": "in-process replay", "fd": fd}, fd=fd, tool="ieha-ctl verify", seed=seed
            ),
        )
    r.update(
        trace=str(trace.path),
        nodes=nodes,
        ticks=res.n_ticks,
        seed=seed,
        params=used["params"],
        used=used,
        notes=notes,
        tolerances=tolerances,
        aligned=al.aligned,
        not_seen_by_device={"syncs": al.unseen_at_start, "robot_frames": al.robot_before_start},
        unanswered_syncs=al.unanswered,
        ticks_without_recorded_sync=al.inserted,
    )
    return r


def _compare(al, res, decode, tolerances) -> dict[str, Any]:
    model: dict[int, list[tuple[int, can.Message]]] = defaultdict(list)
    for m, k in zip(res.frames, res.ticks, strict=True):
        model[m.arbitration_id].append((k, m))
    last_tick = max((v[-1][0] for v in al.device.values() if v), default=0)
    identical = differing = 0
    max_err: dict[str, float] = {}
    first: dict[str, Any] | None = None
    missing_in_model: list[tuple[int, int]] = []  # (tick, ID): the device sent it, the model did not
    not_in_trace: list[tuple[int, int]] = []  # the model sent it mid-trace, the trace lacks it
    no_feedback: list[int] = []  # ticks with a SYNC but no recorded Feedback (lost or never sent)
    after_end = 0  # model frames after the trace's last device frame (the trace was cut)
    for fid in sorted(set(model) | set(al.device)):
        tol = 0 if fid in al.exact_ids else 1
        occ: dict[int, int] = defaultdict(int)
        for tick, r, mm in sorted(_pair(al.device.get(fid, []), model.get(fid, []), tol), key=lambda x: x[0]):
            key = (tick, fid, occ[tick])
            occ[tick] += 1
            if r is None:
                if tick > last_tick:
                    after_end += 1
                elif protocol.classify(fid)[0] == "Feedback":
                    no_feedback.append(tick)
                else:
                    not_in_trace.append((tick, fid))
                    if first is None or tick < first["tick"]:
                        first = _divergence(key, r, mm, decode, "not in trace")
                continue
            if mm is None:
                missing_in_model.append((tick, fid))
                if first is None or tick < first["tick"]:
                    first = _divergence(key, r, mm, decode, "missing in model")
                continue
            same_bytes = bytes(r.data) == bytes(mm.data)
            rs, ms = decode(r), decode(mm)
            ok = same_bytes
            if rs is not None and ms is not None:
                for s in rs.keys() & ms.keys():
                    a, b = float(rs[s]), float(ms[s])
                    e = (
                        abs(a - b)
                        if (math.isfinite(a) and math.isfinite(b))
                        else (0.0 if a == b else math.inf)
                    )
                    if e > max_err.get(s, -1.0):
                        max_err[s] = e
                if tolerances and not same_bytes:
                    ok = all(
                        abs(float(rs[s]) - float(ms[s])) <= tolerances.get(s, 0.0)
                        for s in rs.keys() & ms.keys()
                        if s not in E2E_FIELDS
                    )
            if same_bytes:
                identical += 1
            else:
                differing += 1
            if not ok and (first is None or tick < first["tick"]):
                first = _divergence(key, r, mm, decode, "payload differs")
    within = first is None and not missing_in_model and not not_in_trace
    return {
        "match": within,
        "bit_exact": within and differing == 0,
        "recorded_device_frames": sum(len(v) for v in al.device.values()),
        "model_frames": len(res.frames),
        "identical_frames": identical,
        "differing_frames": differing,
        "missing_in_model": len(missing_in_model),
        "not_in_trace": len(not_in_trace),
        "ticks_without_recorded_feedback": sorted(set(no_feedback)),
        "model_frames_after_trace_end": after_end,
        "last_recorded_tick": last_tick,
        "max_abs_error": dict(sorted(max_err.items())),
        "first_divergence": first,
    }


def _divergence(key, r, m, decode, what: str) -> dict[str, Any]:
    tick, fid, occ = key
    d: dict[str, Any] = {"tick": tick, "frame": protocol.id_name(fid), "index": occ, "what": what}
    if r is not None:
        d["recorded_data"] = bytes(r.data).hex()
    if m is not None:
        d["model_data"] = bytes(m.data).hex()
    if r is not None and m is not None:
        rs, ms = decode(r), decode(m)
        if rs is not None and ms is not None:
            d["signals"] = {
                s: {"recorded": rs[s], "model": ms[s]}
                for s in sorted(rs.keys() & ms.keys())
                if rs[s] != ms[s]
            }
    return d


def _first(items: list[int], sep: str = ", ", n: int = 5) -> str:
    """The first ``n`` of ``items`` joined by ``sep``, with ", …" when there are more."""
    return sep.join(map(str, items[:n])) + (", …" if len(items) > n else "")


def format_result(r: dict[str, Any]) -> str:
    verdict = (
        ("MATCH (bit-exact)" if r["bit_exact"] else "MATCH (within tolerances)") if r["match"] else "MISMATCH"
    )
    used = r.get("used", {})
    lines = [
        f"verify {r['trace']}: {verdict}",
        f"  {r['ticks']} ticks, nodes {r['nodes']}; seed {r['seed']} ({used.get('seed', '?')}), plant params "
        f"{used.get('params', r['params'])}, firmware params {used.get('firmware_params', 'defaults')}",
        f"  device frames: recorded {r['recorded_device_frames']}, model {r['model_frames']}, identical "
        f"{r['identical_frames']}, differing {r['differing_frames']}, missing in model "
        f"{r['missing_in_model']}, not in trace {r['not_in_trace']}",
    ]
    nsd = r.get("not_seen_by_device") or {}
    if nsd.get("syncs"):
        lines.append(
            f"  not seen by the device: the first {nsd['syncs']} SYNCs ({nsd['robot_frames']} robot frames), "
            "sent before it answered; not replayed"
        )
    if r.get("unanswered_syncs"):
        u = r["unanswered_syncs"]
        lines.append(
            f"  {len(u)} SYNCs the device did not answer (trace SYNC #{_first(u, ', #')}): not replayed"
        )
    if r.get("ticks_without_recorded_sync"):
        t = r["ticks_without_recorded_sync"]
        lines.append(
            f"  {len(t)} device ticks with no recorded SYNC (ticks {_first(t)}): a SYNC was inserted"
        )
    if r.get("ticks_without_recorded_feedback"):
        t = r["ticks_without_recorded_feedback"]
        lines.append(
            f"  {len(t)} ticks whose SYNC has no recorded Feedback (ticks {_first(t)}): "
            "lost on the way or never sent"
        )
    if r.get("model_frames_after_trace_end"):
        lines.append(
            f"  the trace ends at device tick {r['last_recorded_tick']}: "
            f"{r['model_frames_after_trace_end']} model frames of later ticks not compared"
        )
    if not r.get("aligned", True):
        lines.append("  no Feedback with a Tick in the trace: every recorded SYNC replayed as a device tick")
    for n in r.get("notes") or []:
        lines.append(f"  note: {n}")
    fd = r["first_divergence"]
    if fd is not None:
        lines.append(
            f"  first divergence: tick {fd['tick']} {fd['frame']} "
            f"(frame #{fd['index']} of its ID in that tick): {fd['what']}"
        )
        if "recorded_data" in fd or "model_data" in fd:
            lines.append(f"    recorded {fd.get('recorded_data', '-')}  model {fd.get('model_data', '-')}")
        for s, v in (fd.get("signals") or {}).items():
            lines.append(f"    {s:<16} recorded {v['recorded']:<14.6g} model {v['model']:<14.6g}")
    errs = {s: e for s, e in r["max_abs_error"].items() if e}
    if errs:
        lines.append("  max |error| per signal (SI): " + ", ".join(f"{s} {e:.3g}" for s, e in errs.items()))
    elif r["max_abs_error"]:
        lines.append("  max |error| per signal: 0 for all " + str(len(r["max_abs_error"])) + " signals")
    return "\n".join(lines)
