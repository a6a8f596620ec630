"""Experiment design: a position trajectory whose trace makes the chosen parameters identifiable.

Why: what a trace can tell depends on what it excites (a chirp alone saturates the valve and never shows the
leakage; a sine never opens the valve fully). The design evaluates candidates from a family of moves, holds,
chirps and slow triangles — each played in closed loop exactly as ``ieha-ctl track --sync`` plays it
(``closed_loop``, bus-free, the emulator's Engine) — and keeps the one with the largest log det of the Fisher
information JᵀJ of the selected parameters (D-optimality; J in sensor-noise units per log-factor, so the
figure is scale-free), among those that stay within the stroke, speed and pressure limits.
The result is a ``t,position,velocity`` CSV (SI, offsets from the start position) for
``track --trajectory file:excite.csv`` (``host_tools.trajectories.load_csv``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import can
import numpy as np

from .. import protocol
from ..controller import DEFAULT_FLOW_GAIN, E_MAX, Gains, PositionController
from ..traces import Trace, TraceHeader
from ..trajectories import Tabulated, Trajectory
from . import identifiability as ida
from . import model

BOOT_TICKS = 50  # disabled ticks before the run (the device boots, the controller reads the start position)
V_FRACTION = 1.0  # reference speed limit: this fraction of the no-load speed K_q·E_max
P_FRACTION = 0.8  # pressure limit: this fraction of the relief pressure (and of the sensor range)


@dataclass
class ClosedLoop:
    """A closed-loop run: the frames as a recorder on the bus would have them, and what was measured."""

    frames: list[can.Message]
    position: np.ndarray
    pressure_max: float
    state_final: int

    def trace(self, path: str = "<in-process>") -> Trace:
        return Trace(
            Path(path), self.frames, TraceHeader.new(bus={"interface": "in-process"}, tool="identify")
        )


def closed_loop(
    traj: Trajectory,
    params=None,
    *,
    seed: int = 0,
    duration: float = 2.0,
    node: int = 1,
    gains: Gains | None = None,
) -> ClosedLoop:
    """Play ``traj`` in lock-step as ``track --sync`` does: per tick SYNC (the device runs one tick with the
    last Command), then the controller computes X* from the newest Feedback it had before that SYNC."""
    from dbc.codec import Codec, Decoded, E2ESender
    from emulator.engine import Engine

    codec, tx = Codec(), E2ESender()
    eng = Engine([node], params=params, seed=seed)
    fb_id = protocol.frame_id("Feedback", node)
    pid = PositionController(1, gains)
    n = round(duration * 1000)
    t = np.arange(n) / 1000.0
    y_ref, v_ref = traj.sample(t)
    frames: list[can.Message] = []
    y = v = math.nan
    state = 0
    pos = np.full(n, math.nan)
    p_max = 0.0
    pending: list[can.Message] = []
    origin = math.nan
    for k in range(BOOT_TICKS + n):
        ts = 100.0 + (k + 1) * 1e-3
        sync = codec.encode("Sync", 0, {"SyncCounter": (k + 1) % 65536})
        sync.timestamp = ts
        frames.append(sync)
        out = eng.tick([*pending, sync])
        i = k - BOOT_TICKS
        if i < 0:
            mode, x = 0, 0.0
        else:
            if math.isnan(origin):
                origin = y
            mode = 1
            x = float(pid.update(np.array([y_ref[i] + origin]), np.array([v_ref[i]]), np.array([y]),
                                 np.array([v]))[0])  # fmt: skip
        cmd = codec.encode_si(
            "Command", node, {"Mode": mode, "FaultReset": 0, "SpoolPositionSetpoint": x}, tx
        )
        for m in out:
            m.timestamp = ts + 2e-4
            frames.append(m)
            if m.arbitration_id == fb_id:
                d = codec.decode_si(m, check_crc=False)
                if isinstance(d, Decoded):
                    y, v, state = d.signals["Position"], d.signals["Velocity"], int(d.signals["State"])
                    p_max = max(p_max, d.signals["PressureA"], d.signals["PressureB"]) if i >= 0 else p_max
                    if i >= 0:
                        pos[i] = y
        cmd.timestamp = ts + 5e-4
        frames.append(cmd)
        pending = [cmd]
    return ClosedLoop(frames, pos - origin, p_max, state)


@dataclass(frozen=True)
class Limits:
    """What the design may ask of the actuator (SI)."""

    stroke: float  # |offset from the start| [m]
    speed: float  # |Ẏ*| [m/s]
    pressure: float  # chamber pressure reading [Pa gauge]

    @classmethod
    def of(cls, params, amplitude: float | None = None) -> Limits:
        room = min(params.Y0, params.stroke - params.Y0) - 2e-3
        stroke = min(room, amplitude if amplitude else 0.01)
        speed = V_FRACTION * DEFAULT_FLOW_GAIN * E_MAX
        return cls(stroke, speed, P_FRACTION * min(params.P_relief, params.p_max))


def _move(y0: float, y1: float, speed: float, dt: float) -> np.ndarray:
    steps = max(1, math.ceil(abs(y1 - y0) / (speed * dt)))
    return np.linspace(y0, y1, steps + 1)[1:]


def candidate(rng: np.random.Generator, lim: Limits, duration: float, dt: float = 1e-3) -> np.ndarray:
    """A random member of the family: fast moves to random levels with holds, sine and chirp segments.

    Slow motion is left out on purpose: near the Stribeck velocity the piston sticks and slips, and a
    replay of the recorded commands then depends on the parameters chaotically (no usable Jacobian)."""
    n = round(duration / dt)
    y: list[float] = [0.0]
    while len(y) < n:
        kind = rng.choice(["move_hold", "sine", "chirp"], p=[0.7, 0.15, 0.15])
        cur = y[-1]
        if kind == "move_hold":  # long fast moves carry most information (valve open, leakage at speed)
            side = -1.0 if cur > 0 else 1.0 if cur < 0 else float(rng.choice([-1.0, 1.0]))
            target = side * float(rng.uniform(0.6, 1.0)) * lim.stroke
            y += list(_move(cur, target, lim.speed * rng.uniform(0.8, 1.0), dt))
            y += [target] * int(rng.uniform(0.02, 0.2) / dt)  # short: long holds stick-slip
        else:
            d = rng.uniform(0.3, 0.8)
            f0 = rng.uniform(0.5, 3.0)
            f1 = f0 if kind == "sine" else rng.uniform(f0, 8.0)
            a = min(lim.stroke - abs(cur), 0.9 * lim.speed / (2 * math.pi * f1))
            a *= rng.uniform(0.6, 1.0)
            tt = np.arange(1, int(d / dt) + 1) * dt
            seg = a * np.sin(2 * math.pi * (f0 * tt + 0.5 * (f1 - f0) / d * tt**2))
            y += list(cur + seg)
            y += list(_move(y[-1], cur, lim.speed, dt))
    return np.clip(np.array(y[:n]), -lim.stroke, lim.stroke)


def tabulate(y: np.ndarray, dt: float = 1e-3, spec: str = "design") -> Tabulated:
    t = np.arange(len(y)) * dt
    v = np.gradient(y, dt)
    return Tabulated(spec=spec, t=tuple(t), y=tuple(y), v=tuple(v))


def plain_step(lim: Limits, duration: float, dt: float = 1e-3) -> np.ndarray:
    """The reference the design must beat: one step of the full stroke limit at 10 % of the run, held."""
    n = round(duration / dt)
    y = np.zeros(n)
    y[int(0.1 * n) :] = lim.stroke
    return y


def score(traj: Tabulated, params, names: list[str], *, seed: int = 0, duration: float = 2.0,
          sigma: dict[str, float] | None = None) -> dict[str, Any]:  # fmt: skip
    """Play ``traj`` on ``params`` and compute log det of the Fisher information of ``names``."""
    run = closed_loop(traj, params, seed=seed, duration=duration)
    tr = run.trace()
    cmds, meas, *_ = model.load(tr, 1, None)
    if sigma is None:
        sigma = model.noise_sigma(model.noise_realisations(cmds, params, count=16, fd=False), meas)
    prob = model.Problem(cmds, meas, params, names, sigma)
    jac = prob.evaluate(np.zeros(len(names)))[1]
    smooth = linear_response(prob)
    ok = run.state_final == 2 and run.pressure_max <= Limits.of(params).pressure
    return {"logdet": ida.fisher_logdet(jac), "jac": jac, "sigma": sigma, "within_limits": bool(ok),
            "smooth": smooth, "pressure_max": run.pressure_max, "run": run}  # fmt: skip


def linear_response(prob: model.Problem, small: float = 1e-3, large: float = 2e-2, tol: float = 0.3) -> bool:
    """Whether the replayed trace responds smoothly to each parameter: the output change of a ``large``
    step is ``large/small`` times that of a ``small`` step within ``tol`` (stick-slip breaks this)."""
    p = len(prob.names)
    eye = np.eye(p)
    out = prob.run([np.zeros(p)] + [small * e for e in eye] + [large * e for e in eye], prob.n)
    for j in range(p):
        d1 = {s: out[s][:, 1 + j] - out[s][:, 0] for s in model.FIT_SIGNALS}
        d2 = {s: out[s][:, 1 + p + j] - out[s][:, 0] for s in model.FIT_SIGNALS}
        a = np.linalg.norm(prob.weigh({s: v[:, None] for s, v in d1.items()}, prob.n))
        b = np.linalg.norm(prob.weigh({s: v[:, None] for s, v in d2.items()}, prob.n))
        if a == 0 or abs(b / a / (large / small) - 1.0) > tol:
            return False
    return True


def design(
    names: list[str],
    params=None,
    *,
    duration: float = 2.0,
    candidates: int = 12,
    seed: int = 0,
    amplitude: float | None = None,
    progress=None,
) -> dict[str, Any]:
    """The best of ``candidates`` random trajectories of the family (and the plain step, for reference)."""
    params = params if params is not None else model.base_params(None)
    lim = Limits.of(params, amplitude)
    rng = np.random.default_rng(seed)
    step = score(tabulate(plain_step(lim, duration)), params, names, duration=duration)
    sigma = step["sigma"]
    best_y, best = None, None
    tried = []
    for k in range(candidates):
        y = candidate(rng, lim, duration)
        s = score(tabulate(y), params, names, duration=duration, sigma=sigma)
        tried.append({"candidate": k, "logdet": s["logdet"], "within_limits": s["within_limits"],
                      "smooth": s["smooth"]})  # fmt: skip
        if progress is not None:
            progress(k, s["logdet"])
        if s["within_limits"] and s["smooth"] and (best is None or s["logdet"] > best["logdet"]):
            best_y, best = y, s
    if best is None:
        raise model.IdentifyInputError(
            "no candidate trajectory stayed within the limits with a smooth response: "
            "lower --amplitude or try another --design-seed"
        )
    j = best["jac"]
    pre = ida.analyse(j, np.zeros((j.shape[0], 1)), names)  # rank / condition only
    cov = np.linalg.pinv(j.T @ j)
    return {
        "names": names,
        "duration_s": duration,
        "position": best_y,
        "logdet": best["logdet"],
        "logdet_step": step["logdet"],
        "rel_std_white": {n: float(math.sqrt(max(cov[i, i], 0.0))) for i, n in enumerate(names)},
        "condition_number": pre["condition_number"],
        "limits": {"stroke_m": lim.stroke, "speed_m_s": lim.speed, "pressure_pa": lim.pressure},
        "pressure_max_pa": best["pressure_max"],
        "candidates": tried,
    }


def write_csv(path: str | Path, y: np.ndarray, dt: float = 1e-3) -> Path:
    """``t,position,velocity`` (SI) as ``trajectories.load_csv`` reads it."""
    t = np.arange(len(y)) * dt
    v = np.gradient(y, dt)
    lines = ["t,position,velocity"] + [f"{a:.6f},{b:.9e},{c:.9e}" for a, b, c in zip(t, y, v, strict=True)]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)
