"""The fit's forward model: a trace's commands and Feedback, and the weighted residual of a parameter set.

Why it is built this way:

- Parameters are fitted as θ = log(value / start) (positive, scale-free: a step of 0.01 is 1 % for β as for
  C_in), F_s follows F_c (the Stribeck ratio is kept, F_s ≥ F_c).
- Residuals are in units of the sensor noise: each signal's difference is divided by the standard deviation
  of that signal's noise, measured from seeded noise realisations of the parameter set (sensor noise,
  ADC and wire quantisation as the params and the DBC give them). The cost at the true parameters is then a
  known χ² (≈ m/2 for m residuals): the noise floor that tells "at the optimum" from "stopped early".
- The pressure sensors' constant offsets are nuisance values: each pressure residual's mean is removed.
- The model itself runs noise-free and unquantised (smooth in θ, so forward differences give J); with the
  trace's noise seed known (a lock-step emulator trace), that seed's sensor-noise realisation is added, so
  only the quantisation of the recording remains in the residual.
- One batched run (``emulator.replay.simulate_batch``, p + 1 parameter sets) gives the residual and its
  forward-difference Jacobian together.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np

from dbc.errors import UsageError

from .. import protocol
from ..traces import Trace

FIT_SIGNALS = ("Position", "Velocity", "PressureA", "PressureB")
OFFSET_SIGNALS = ("PressureA", "PressureB")
QUIET = {
    "p_noise": 0.0,
    "x_noise": 0.0,
    "e_noise": 0.0,
    "i_noise": 0.0,
    "ps_noise": 0.0,
    "p_offset_std": 0.0,
    "T_noise": 0.0,
    "p_res": 0.0,
    "enc_res": 1e-12,
}  # no sensor noise, offsets or ADC steps
NO_QUANT = {"p_res": 0.0, "enc_res": 1e-12}
FD_STEP = 1e-3  # forward-difference step in θ (0.1 %)


class IdentifyInputError(UsageError):
    """The trace or the options cannot be used for a fit: exit 2."""


def base_params(start: str | Path | None = None):
    """IEHAParams from a TOML file, or the model's defaults (Appendix I + assumptions)."""
    from emulator.model import IEHAParams, ParamError

    if start is None:
        return IEHAParams()
    try:
        return IEHAParams.from_toml(start)
    except (ParamError, OSError, ValueError) as e:
        raise IdentifyInputError(f"--start {start}: {e}") from None


def measured_feedback(trace: Trace, node: int, fd: bool) -> dict[str, np.ndarray]:
    """The node's recorded Feedback signals (SI) in order, one row per device tick."""
    from dbc.codec import Codec, Decoded

    codec = Codec(fd=fd)
    fid = protocol.frame_id("Feedback", node)
    rows: list[dict[str, float]] = []
    for m in sorted(trace.frames, key=lambda m: m.timestamp):
        if m.arbitration_id != fid or m.is_extended_id:
            continue
        d = codec.decode_si(m, check_crc=False)
        if isinstance(d, Decoded):
            rows.append(d.signals)
    return {s: np.array([r[s] for r in rows], dtype=float) for s in (*FIT_SIGNALS, "State")} if rows else {}


def load(trace: Trace, node: int | None, max_ticks: int | None):
    """(commands, measured, node, fd, lockstep, n_nodes) of one node of a trace, checked for use in a fit."""
    from emulator import replay

    frames = trace.frames
    fd = any(m.is_fd or len(m.data) > 8 for m in frames)
    cmd_nodes = sorted(
        {c[1] for m in frames if (c := protocol.classify(m.arbitration_id)) and c[0] == "Command"}
    )
    if not cmd_nodes:
        raise IdentifyInputError(f"{trace.path}: no Command frames: nothing drove the device")
    if node is None:
        node = cmd_nodes[0]
    elif node not in cmd_nodes:
        raise IdentifyInputError(f"{trace.path}: no Command frames for node {node} (nodes: {cmd_nodes})")
    lockstep = any(m.arbitration_id == protocol.SYNC_ID for m in frames)
    ordered = sorted(frames, key=lambda m: m.timestamp)
    if lockstep:  # as verify does: SYNCs the device never saw (it started late) are not device ticks
        from ..align import align

        ordered = align(ordered, [node], fd).robot
    commands = replay.commands_from_frames(ordered, node, fd=fd, split="sync" if lockstep else "feedback")
    meas = measured_feedback(trace, node, fd)
    if not meas:
        raise IdentifyInputError(f"{trace.path}: no Feedback frames of node {node}")
    n = min(len(commands), len(meas["Position"]))
    if max_ticks:
        n = min(n, max_ticks)
    if n < 50:
        raise IdentifyInputError(f"{trace.path}: only {n} ticks with command and feedback; need at least 50")
    cmds = replay.CommandSequence(commands.commands[:n], commands.rejections[:n])
    meas = {s: v[:n] for s, v in meas.items()}
    if not np.any(meas["State"] == 2):
        raise IdentifyInputError(f"{trace.path}: node {node} was never ENABLED: the trace excites nothing")
    return cmds, meas, node, fd, lockstep, len(cmd_nodes)


def declared_range(name: str) -> tuple[float, float]:
    """The range the parameter set itself accepts (IEHAParams field metadata): no model run may leave it."""
    from emulator.model import IEHAParams

    for f in dataclasses.fields(IEHAParams):
        if f.name == name and "range" in f.metadata:
            lo, hi, _ = f.metadata["range"]
            return float(lo), float(hi)
    return 0.0, math.inf


def params_at(base, names: list[str], p0: np.ndarray, theta: np.ndarray, **extra: float):
    """The parameter set at θ (log-factors of p0), F_s following F_c. A value a finite-difference step pushes
    past the declared range (e.g. C_d a hair above 1 at its bound) is held at the range's edge."""
    vals = p0 * np.exp(theta)
    kw = {n: float(np.clip(v, *declared_range(n))) for n, v in zip(names, vals, strict=True)}
    if "F_c" in kw and "F_s" not in kw:
        kw["F_s"] = float(base.F_s) * kw["F_c"] / float(base.F_c)
    return base.replace(**extra, **kw)


def noise_realisations(commands, params, *, count: int = 32, seed: int = 0, fd: bool = False) -> dict:
    """``count`` seeded realisations of what the sensors and the wire add to the noise-free Feedback of
    ``params`` on these commands: {signal: (ticks, count)}. Pressure columns have their mean removed.

    Each realisation also shifts the start position Y0 by a uniform fraction of the position's wire step:
    the encoder is not dithered, so during a hold its quantisation error is a constant the fit cannot tell
    from a parameter's effect; where the trace sits on the encoder grid is unknown, and drawing it makes
    that error part of the spread instead of an unseen bias."""
    from emulator import replay

    rng = np.random.default_rng(seed)
    step = max(float(params.enc_res), position_wire_step(fd))
    sets = [params.replace(Y0=float(params.Y0 + rng.uniform(-0.5, 0.5) * step)) for _ in range(count)]
    out: dict[str, list[np.ndarray]] = {s: [] for s in FIT_SIGNALS}
    for c0 in range(0, count, 16):
        chunk = sets[c0 : c0 + 16]
        noisy = replay.simulate_batch(
            commands, chunk, seed=seed + 7919 * c0, quantize=True, fd=fd, signals=FIT_SIGNALS
        )
        quiet = replay.simulate_batch(
            commands, [q.replace(**QUIET) for q in chunk], quantize=False, fd=fd, signals=FIT_SIGNALS
        )
        for s in FIT_SIGNALS:
            out[s].append(noisy[s] - quiet[s])
    res = {s: np.concatenate(v, axis=1) for s, v in out.items()}
    for s in OFFSET_SIGNALS:
        res[s] = res[s] - res[s].mean(axis=0, keepdims=True)
    return res


def position_wire_step(fd: bool = False) -> float:
    """The Feedback Position's resolution on the wire [m], from the DBC."""
    from dbc.codec import UNIT_TO_SI, Codec

    c = Codec(fd=fd)
    sig = c.db.get_message_by_frame_id(c.frame_id("Feedback", 1)).get_signal_by_name("Position")
    return float(sig.scale) * UNIT_TO_SI[sig.unit]


def seed_noise(commands, params, seed: int, fd: bool) -> dict[str, np.ndarray]:
    """The sensor-noise realisation of ``seed`` for a one-node device (unquantised): {signal: (ticks,)}."""
    from emulator import replay

    sets = [params.replace(**NO_QUANT), params.replace(**QUIET)]
    noisy = replay.simulate_batch(commands, sets[:1], seed=seed, quantize=False, fd=fd, signals=FIT_SIGNALS)
    quiet = replay.simulate_batch(commands, sets[1:], seed=seed, quantize=False, fd=fd, signals=FIT_SIGNALS)
    return {s: noisy[s][:, 0] - quiet[s][:, 0] for s in FIT_SIGNALS}


class Problem:
    """Weighted residuals r(θ) and Jacobian J(θ) of one fit on the first ``ticks`` ticks of the trace."""

    def __init__(
        self,
        commands,
        measured: dict[str, np.ndarray],
        base,
        names: list[str],
        sigma: dict[str, float],
        *,
        fd: bool = False,
        f_ext: float = 0.0,
        offset: dict[str, np.ndarray] | None = None,
        on_eval=None,
    ):
        self.commands = commands
        self.meas = measured
        self.base = base
        self.names = names
        self.p0 = np.array([float(getattr(base, n)) for n in names])
        self.sigma = sigma
        self.fd = fd
        self.f_ext = f_ext
        self.offset = offset  # known sensor-noise realisation added to the model's output
        self.n = len(commands)
        self.cache: dict[tuple[bytes, int], tuple[np.ndarray, np.ndarray]] = {}
        self.evaluations = 0
        self.model_ticks = 0
        self.on_eval = on_eval

    def params_at(self, theta: np.ndarray):
        return params_at(self.base, self.names, self.p0, theta, **QUIET)

    def weigh(self, diff: dict[str, np.ndarray], n: int) -> np.ndarray:
        """Stack per-signal differences (ticks, ...) into noise-unit residuals (pressure means removed)."""
        parts = []
        for s in FIT_SIGNALS:
            d = diff[s][:n]
            if s in OFFSET_SIGNALS:
                d = d - d.mean(axis=0, keepdims=True)
            parts.append(d / self.sigma[s])
        return np.concatenate(parts, axis=0)

    def run(self, thetas: list[np.ndarray], n: int) -> dict[str, np.ndarray]:
        from emulator import replay

        out = replay.simulate_batch(
            commands_prefix(self.commands, n),
            [self.params_at(t) for t in thetas],
            quantize=False,
            fd=self.fd,
            f_ext=self.f_ext,
            signals=FIT_SIGNALS,
        )
        self.model_ticks += n * len(thetas)
        return out

    def evaluate(self, theta: np.ndarray, n: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        n = self.n if n is None else n
        theta = np.asarray(theta, dtype=float)
        key = (theta.tobytes(), n)
        hit = self.cache.get(key)
        if hit is not None:
            return hit
        thetas = [theta] + [theta + FD_STEP * e for e in np.eye(len(theta))]
        out = self.run(thetas, n)
        diff = {}
        for s in FIT_SIGNALS:
            model = out[s][:n]
            if self.offset is not None:
                model = model + self.offset[s][:n, None]
            diff[s] = model - self.meas[s][:n, None]
        r = self.weigh(diff, n)
        r0 = r[:, 0]
        jac = (r[:, 1:] - r0[:, None]) / FD_STEP
        self.cache = {key: (r0, jac)}
        self.evaluations += 1
        if self.on_eval is not None:
            self.on_eval(0.5 * float(r0 @ r0))
        return r0, jac


def commands_prefix(commands, n: int):
    """The first n ticks of a CommandSequence."""
    from emulator import replay

    return replay.CommandSequence(commands.commands[:n], commands.rejections[:n])


def noise_sigma(noise: dict[str, np.ndarray], measured: dict[str, np.ndarray]) -> dict[str, float]:
    """Per-signal noise std from realisations; floored so a noise-free trace still gets finite weights."""
    out = {}
    for s in FIT_SIGNALS:
        sd = float(np.std(noise[s]))
        floor = 1e-6 * max(float(np.std(measured[s])), 1e-12)
        out[s] = max(sd, floor) if math.isfinite(sd) else floor
    return out


def describe_trace(measured: dict[str, Any]) -> dict[str, float]:
    return {s: float(np.std(measured[s])) for s in FIT_SIGNALS}
