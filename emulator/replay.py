"""Bus-free helpers for regression and identification (``ieha-ctl verify`` / ``identify`` call these).

(a) :func:`replay_commands` — replay recorded frames into a fresh :class:`~emulator.engine.Engine`, one tick
    per SYNC (lock-step semantics), and return the frames it produced. A trace recorded from an emulator in
    lockstep mode with the same seed and parameters gives back bit-identical payloads: compare
    ``result.frames`` with the recorded device frames, or use ``result.by_tick``.
(b) :func:`simulate_batch` — run one decoded command sequence into k parameter sets at once (a DeviceBatch
    of k devices), returning feedback signals as (ticks, k) arrays: identification evaluates perturbed
    parameter sets in one batched run instead of k runs.
    :func:`commands_from_frames` extracts that command sequence from a trace, E2E-checked like the device.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from dbc.ids import FUNCTION_BASE, SYNC_ID, frame_id, is_function

from .engine import Engine
from .faults import Fault

_FEEDBACK = FUNCTION_BASE["Feedback"]
_COMMAND = FUNCTION_BASE["Command"]


def split_ticks(
    frames: Iterable[can.Message], split: str = "sync", node: int | None = None
) -> tuple[list[list[can.Message]], list[can.Message]]:
    """Group frames into ticks: ([frames of tick 1, tick 2, ...], trailing frames that closed no tick).

    ``split="sync"``: a SYNC closes a tick (it is the last frame of its group), as in lockstep mode.
    ``split="feedback"``: for traces of a free-running (realtime) device: the device's Feedback frame of
    ``node`` (default: the lowest node seen) closes a tick; the Feedback itself is not part of the input.
    Timing races of a free-running loop mean that such a replay is close, not bit-exact.
    """
    ticks: list[list[can.Message]] = []
    cur: list[can.Message] = []
    if split not in ("sync", "feedback"):
        raise ValueError("split must be 'sync' or 'feedback'")
    frames = list(frames)
    if split == "feedback" and node is None:
        fb = [
            m.arbitration_id - _FEEDBACK
            for m in frames
            if is_function(m.arbitration_id, "Feedback") and not m.is_extended_id
        ]
        if not fb:
            raise ValueError("split='feedback': the trace holds no Feedback frame")
        node = min(fb)
    for m in frames:
        if m.is_extended_id:
            cur.append(m)
            continue
        if split == "sync" and m.arbitration_id == SYNC_ID:
            cur.append(m)
            ticks.append(cur)
            cur = []
        elif split == "feedback" and m.arbitration_id == _FEEDBACK + (node or 0):
            ticks.append(cur)
            cur = []
        else:
            cur.append(m)
    return ticks, cur


@dataclass
class ReplayResult:
    """Frames an Engine produced for a replayed input, in order, with the tick each belongs to."""

    frames: list[can.Message]
    ticks: list[int]  # parallel to frames: device tick (1-based)
    n_ticks: int
    counters: dict[str, int]
    trailing_frames: int  # input frames after the last SYNC (they closed no tick)
    engine: Engine = field(repr=False)

    def by_tick(self) -> dict[int, list[can.Message]]:
        out: dict[int, list[can.Message]] = {}
        for t, m in zip(self.ticks, self.frames, strict=True):
            out.setdefault(t, []).append(m)
        return out

    def of(self, function_base: int) -> list[can.Message]:
        """Frames of one function, e.g. ``of(0x180)`` = every node's Feedback."""
        return [m for m in self.frames if function_base < m.arbitration_id <= function_base + 16]


def replay_commands(
    frames: Iterable[can.Message],
    nodes: Sequence[int] | None = None,
    *,
    params: Any = None,
    seed: int = 0,
    fd: bool = False,
    firmware_params: Any = None,
    rate: float = 1000.0,
    faults: Iterable[Fault] | None = None,
    split: str = "sync",
    on_tick: Callable[[Engine, int], None] | None = None,
) -> ReplayResult:
    """Replay recorded frames into a new Engine; returns what it sent (see the module docstring).

    Only what a device receives matters (Command, ParamRequest, SYNC of the hosted nodes); recorded device
    frames in the input are counted and ignored by the Engine. ``nodes`` default: every node that received
    a Command in the trace. Each output frame's ``timestamp`` is its tick time (tick / rate, seconds).
    """
    frames = list(frames)
    if nodes is None:
        nodes = sorted(
            {
                m.arbitration_id - _COMMAND
                for m in frames
                if not m.is_extended_id and is_function(m.arbitration_id, "Command")
            }
        )
        if not nodes:
            raise ValueError("the trace holds no Command frame: nothing to replay")
    eng = Engine(
        nodes, params=params, seed=seed, fd=fd, faults=faults, firmware_params=firmware_params, rate=rate
    )
    groups, trailing = split_ticks(frames, split)
    out: list[can.Message] = []
    ticks: list[int] = []
    for group in groups:
        for m in eng.tick(group):
            m.timestamp = eng.tick_count / rate
            out.append(m)
            ticks.append(eng.tick_count)
        if on_tick is not None:
            on_tick(eng, eng.tick_count)
    return ReplayResult(
        frames=out,
        ticks=ticks,
        n_ticks=eng.tick_count,
        counters=dict(eng.counters),
        trailing_frames=len(trailing),
        engine=eng,
    )


@dataclass
class CommandSequence:
    """Per tick: the valid Command of one node (SI signal dict, or None) and the rejection reasons."""

    commands: list[dict[str, float] | None]
    rejections: list[list[str]]

    def __len__(self) -> int:
        return len(self.commands)


def commands_from_frames(
    frames: Iterable[can.Message],
    node: int,
    *,
    fd: bool = False,
    split: str = "sync",
    max_counter_delta: int = 3,
) -> CommandSequence:
    """The command sequence node ``node`` received, tick by tick, decoded and E2E-checked as the device
    does (the last valid Command of a tick wins)."""
    from dbc.codec import Codec, Decoded, E2EReceiver

    codec = Codec(fd=fd)
    rx = E2EReceiver(max_counter_delta)
    cid = frame_id("Command", node)
    groups, _ = split_ticks(frames, split)
    cmds: list[dict[str, float] | None] = []
    rejs: list[list[str]] = []
    for group in groups:
        cmd = None
        rej: list[str] = []
        for m in group:
            if m.is_extended_id or m.arbitration_id != cid:
                continue
            res = codec.decode_si(m, rx)
            if isinstance(res, Decoded):
                cmd = res.signals
            else:
                rej.append(str(res.reason))
        cmds.append(cmd)
        rejs.append(rej)
    return CommandSequence(cmds, rejs)


FEEDBACK_SIGNALS = ("Position", "Velocity", "PressureA", "PressureB", "State")


def simulate_batch(
    commands: CommandSequence | Sequence[dict[str, float] | None],
    param_sets: Sequence[Any],
    *,
    seed: int = 0,
    firmware_params: Any = None,
    f_ext: float | Sequence[float] | np.ndarray = 0.0,
    signals: Sequence[str] = FEEDBACK_SIGNALS,
    true_state: Sequence[str] = (),
    quantize: bool = True,
    fd: bool = False,
) -> dict[str, np.ndarray]:
    """Drive k devices (one per parameter set) with the same commands; (ticks, k) arrays per signal, SI.

    ``commands``: per tick the SI command dict (``Mode``, ``SpoolPositionSetpoint`` [m] /
    ``CoilCurrentSetpoint`` [A], ``FaultReset``) or None, or a :class:`CommandSequence` (its rejections are
    passed on too). ``f_ext``: external force [N], a scalar or one value per tick. ``quantize``: pass each
    Feedback through the DBC encoder/decoder, so values have the wire's resolution exactly as a recorded
    trace has them. ``true_state``: also return these plant states (e.g. ``("Y", "P_A")``).
    k may exceed 16: the sets run in DeviceBatches of up to 16 (node IDs 1..16), each seeded with ``seed``;
    columns get their own sensor-noise samples (use ``quantize=False`` and compare noise-free signals such
    as positions where that matters).
    """
    from firmware_model.device import DeviceBatch, NodeInput

    if isinstance(commands, CommandSequence):
        cmds, rejs = commands.commands, commands.rejections
    else:
        cmds, rejs = list(commands), [[] for _ in commands]
    k = len(param_sets)
    if k == 0:
        raise ValueError("param_sets is empty")
    n = len(cmds)
    fe = np.broadcast_to(np.asarray(f_ext, dtype=float), (n,))
    codec = None
    if quantize:
        from dbc.codec import Codec

        codec = Codec(fd=fd)
    out = {s: np.empty((n, k)) for s in signals}
    ts = {s: np.empty((n, k)) for s in true_state}
    fw = firmware_params
    for c0 in range(0, k, 16):
        sets = list(param_sets[c0 : c0 + 16])
        ids = list(range(1, len(sets) + 1))
        fwc = fw[c0 : c0 + 16] if isinstance(fw, list | tuple) else fw
        dev = DeviceBatch(ids, sets, seed, fwc)
        for t in range(n):
            inputs = {
                i: NodeInput(command=cmds[t], rejections=rejs[t], param_requests=(), f_ext=float(fe[t]))
                for i in ids
            }
            outputs = dev.tick(inputs)
            for j, i in enumerate(ids):
                fb = outputs[i].feedback
                if codec is not None:
                    wire = codec.encode_si("Feedback", i, {**fb, "Tick": 0, "Counter": 0}, saturate=True)
                    fb = codec.decode_si(wire).signals
                col = c0 + j
                for s in signals:
                    out[s][t, col] = fb[s]
                if true_state:
                    st = dev.true_state(i)
                    for s in true_state:
                        ts[s][t, col] = st[s]
    out.update(ts)
    return out
