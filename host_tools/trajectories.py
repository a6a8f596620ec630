"""Reference trajectories for the joint controller, in SI (m, m/s, s).

A trajectory gives the piston position reference Y*(t) and its derivative Ẏ*(t); the controller uses Ẏ* as
velocity feed-forward, because the IEHA is a flow source (Ẏ ≈ 2 N S_p n E / S_c, eqs. 4–6) and the spool
setpoint X* is in effect a velocity command. Positions are offsets from the start position unless the
caller adds an absolute origin.

Spec strings (the CLI's ``--trajectory``):

``step:AMP[:T0]``            step of AMP m at T0 s (default 0)
``ramp:RATE[:T0]``           constant velocity RATE m/s from T0 s
``sine:AMP:FREQ``            AMP·sin(2π FREQ t)
``chirp:AMP:F0:F1[:T]``      linear chirp from F0 to F1 Hz over T s (default: the run's duration)
``trapezoid:DIST:VMAX:AMAX[:DWELL]``  move DIST m with velocity ≤ VMAX and acceleration ≤ AMAX, hold
                              DWELL s (default 0.5), move back, repeat
``file:PATH.csv``            columns ``t,position`` (and optionally ``velocity``), SI, linear interpolation
``hold``                     stay at the start position
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dbc.errors import UsageError


class TrajectoryError(UsageError):
    """A trajectory spec or file that cannot be used; the message is one line for the user."""


@dataclass(frozen=True)
class Trajectory:
    """Base class: ``sample(t)`` returns (Y*, Ẏ*) for scalar or array t."""

    spec: str

    def sample(self, t: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def position(self, t: np.ndarray | float) -> np.ndarray:
        return self.sample(t)[0]

    def velocity(self, t: np.ndarray | float) -> np.ndarray:
        return self.sample(t)[1]


@dataclass(frozen=True)
class Hold(Trajectory):
    def sample(self, t):
        t = np.asarray(t, dtype=float)
        return np.zeros_like(t), np.zeros_like(t)


@dataclass(frozen=True)
class Step(Trajectory):
    amplitude: float = 0.0
    t0: float = 0.0

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        return np.where(t >= self.t0, self.amplitude, 0.0), np.zeros_like(t)


@dataclass(frozen=True)
class Ramp(Trajectory):
    rate: float = 0.0
    t0: float = 0.0

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        active = t >= self.t0
        return np.where(active, self.rate * (t - self.t0), 0.0), np.where(active, self.rate, 0.0)


@dataclass(frozen=True)
class Sine(Trajectory):
    amplitude: float = 0.0
    freq: float = 1.0

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        w = 2.0 * math.pi * self.freq
        return self.amplitude * np.sin(w * t), self.amplitude * w * np.cos(w * t)


@dataclass(frozen=True)
class Chirp(Trajectory):
    """Linear chirp: instantaneous frequency f(t) = F0 + (F1 − F0) t / T; holds F1 after T."""

    amplitude: float = 0.0
    f0: float = 0.1
    f1: float = 1.0
    period: float = 10.0

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        k = (self.f1 - self.f0) / self.period
        tc = np.minimum(t, self.period)
        phase = 2.0 * math.pi * (self.f0 * tc + 0.5 * k * tc**2 + self.f1 * np.maximum(t - self.period, 0.0))
        f_inst = np.where(t < self.period, self.f0 + k * t, self.f1)
        return self.amplitude * np.sin(phase), self.amplitude * 2.0 * math.pi * f_inst * np.cos(phase)


@dataclass(frozen=True)
class Trapezoid(Trajectory):
    """Point-to-point moves with a trapezoidal (or triangular) velocity profile: 0 → DIST, hold, → 0, hold."""

    distance: float = 0.0
    vmax: float = 0.01
    amax: float = 0.1
    dwell: float = 0.5

    def _move(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        d = abs(self.distance)
        t_acc = self.vmax / self.amax
        if self.amax * t_acc**2 >= d:  # triangular: never reaches vmax
            t_acc = math.sqrt(d / self.amax)
            v_peak = self.amax * t_acc
            t_flat = 0.0
        else:
            v_peak = self.vmax
            t_flat = (d - self.amax * t_acc**2) / v_peak
        t_move = 2 * t_acc + t_flat
        tau = np.clip(tau, 0.0, t_move)
        t_dec = tau - t_acc - t_flat
        pos = np.where(
            tau < t_acc,
            0.5 * self.amax * tau**2,
            np.where(
                tau < t_acc + t_flat,
                0.5 * self.amax * t_acc**2 + v_peak * (tau - t_acc),
                d - 0.5 * self.amax * (t_move - tau) ** 2,
            ),
        )
        vel = np.where(
            tau < t_acc, self.amax * tau, np.where(tau < t_acc + t_flat, v_peak, v_peak - self.amax * t_dec)
        )
        vel = np.where(tau >= t_move, 0.0, vel)
        sign = 1.0 if self.distance >= 0 else -1.0
        return sign * pos, sign * vel, t_move

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        _, _, t_move = self._move(np.zeros(1))
        cycle = 2 * (t_move + self.dwell)
        tc = np.mod(t, cycle)
        out_p, out_v, _ = self._move(tc)
        back_p, back_v, _ = self._move(tc - (t_move + self.dwell))
        second = tc >= t_move + self.dwell
        return np.where(second, out_p - back_p, out_p), np.where(second, -back_v, out_v)


@dataclass(frozen=True)
class Tabulated(Trajectory):
    """Samples from a CSV file; holds the last value after the end."""

    t: tuple[float, ...] = ()
    y: tuple[float, ...] = ()
    v: tuple[float, ...] = ()

    def sample(self, t):
        t = np.asarray(t, dtype=float)
        tt, yy, vv = np.asarray(self.t), np.asarray(self.y), np.asarray(self.v)
        vel = np.interp(t, tt, vv)
        vel = np.where((t < tt[0]) | (t > tt[-1]), 0.0, vel)
        return np.interp(t, tt, yy), vel


def _floats(parts: list[str], spec: str, names: list[str], n_required: int) -> list[float]:
    if not n_required <= len(parts) <= len(names):
        raise TrajectoryError(f"trajectory {spec!r}: expected {':'.join(names)} ({n_required} required)")
    out = []
    for name, p in zip(names, parts, strict=False):
        try:
            val = float(p)
        except ValueError:
            raise TrajectoryError(f"trajectory {spec!r}: {name}={p!r} is not a number") from None
        if not math.isfinite(val):
            raise TrajectoryError(f"trajectory {spec!r}: {name} must be finite")
        out.append(val)
    return out


def load_csv(path: str | Path, spec: str | None = None) -> Tabulated:
    """Read ``t,position[,velocity]`` (header row optional, SI); velocity defaults to the gradient."""
    path = Path(path)
    spec = spec or f"file:{path}"
    try:
        text = path.read_text()
    except OSError as exc:
        raise TrajectoryError(f"trajectory file {path}: {exc.strerror or exc}") from None
    rows = [r for r in csv.reader(text.splitlines()) if r and not r[0].lstrip().startswith("#")]
    if rows and not _is_number(rows[0][0]):
        header = [c.strip().lower() for c in rows[0]]
        rows = rows[1:]
    else:
        header = ["t", "position", "velocity"][: len(rows[0]) if rows else 2]
    try:
        data = np.array([[float(c) for c in r] for r in rows], dtype=float)
    except ValueError:
        raise TrajectoryError(f"trajectory file {path}: non-numeric value") from None
    if data.ndim != 2 or data.shape[0] < 2 or data.shape[1] < 2:
        raise TrajectoryError(f"trajectory file {path}: need at least two rows of t,position")
    if not np.all(np.isfinite(data)):
        raise TrajectoryError(f"trajectory file {path}: NaN or infinite value")
    t, y = data[:, 0], data[:, 1]
    if np.any(np.diff(t) <= 0):
        raise TrajectoryError(f"trajectory file {path}: time column must be strictly increasing")
    if data.shape[1] >= 3 and "velocity" in header[:3]:
        v = data[:, header.index("velocity")]
    elif data.shape[1] >= 3 and len(header) >= 3:
        v = data[:, 2]
    else:
        v = np.gradient(y, t)
    return Tabulated(spec=spec, t=tuple(t), y=tuple(y), v=tuple(v))


def _is_number(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def parse(spec: str, duration: float | None = None) -> Trajectory:
    """Parse a ``--trajectory`` spec; ``duration`` is the chirp's default sweep time."""
    spec = spec.strip()
    kind, _, rest = spec.partition(":")
    kind = kind.lower()
    parts = rest.split(":") if rest else []
    if kind == "file":
        if not rest:
            raise TrajectoryError("trajectory 'file:' needs a path: file:PATH.csv")
        return load_csv(rest, spec)
    if kind == "hold":
        return Hold(spec=spec)
    if kind == "step":
        amp, *t0 = _floats(parts, spec, ["AMP", "T0"], 1)
        return Step(spec=spec, amplitude=amp, t0=t0[0] if t0 else 0.0)
    if kind == "ramp":
        rate, *t0 = _floats(parts, spec, ["RATE", "T0"], 1)
        return Ramp(spec=spec, rate=rate, t0=t0[0] if t0 else 0.0)
    if kind == "sine":
        amp, freq = _floats(parts, spec, ["AMP", "FREQ"], 2)
        if freq <= 0:
            raise TrajectoryError(f"trajectory {spec!r}: FREQ must be > 0")
        return Sine(spec=spec, amplitude=amp, freq=freq)
    if kind == "chirp":
        vals = _floats(parts, spec, ["AMP", "F0", "F1", "T"], 3)
        period = vals[3] if len(vals) > 3 else (duration or 10.0)
        if vals[1] < 0 or vals[2] <= 0 or period <= 0:
            raise TrajectoryError(f"trajectory {spec!r}: frequencies and T must be positive")
        return Chirp(spec=spec, amplitude=vals[0], f0=vals[1], f1=vals[2], period=period)
    if kind == "trapezoid":
        vals = _floats(parts, spec, ["DIST", "VMAX", "AMAX", "DWELL"], 3)
        if vals[1] <= 0 or vals[2] <= 0 or (len(vals) > 3 and vals[3] < 0):
            raise TrajectoryError(f"trajectory {spec!r}: VMAX and AMAX must be > 0, DWELL >= 0")
        return Trapezoid(
            spec=spec, distance=vals[0], vmax=vals[1], amax=vals[2], dwell=vals[3] if len(vals) > 3 else 0.5
        )
    raise TrajectoryError(
        f"unknown trajectory {spec!r}: use step:AMP, ramp:RATE, sine:AMP:FREQ, chirp:AMP:F0:F1, "
        "trapezoid:DIST:VMAX:AMAX, file:PATH.csv or hold"
    )


def check_feasible(
    traj: Trajectory,
    duration: float,
    stroke: float,
    v_max: float,
    absolute: bool = False,
    rate: float = 1000.0,
) -> None:
    """TrajectoryError unless ``traj`` stays within what the actuator can do over ``duration`` s: a
    reference velocity |Ẏ*| <= ``v_max`` [m/s] (K_q · X_max: the pump's flow at full eccentricity), a
    travel (the span of Y* offsets, with 0 the start; with ``absolute``, Y* itself) inside the ``stroke``
    [m], and a frequency at most half the control ``rate``. Beyond them the controller only saturates and
    the run measures the saturation, not the firmware. Exact for the built-in shapes (their peaks in
    closed form), the table's own samples for a file."""
    peak, lo, hi, freq = _extent(traj, max(duration, 0.0))
    hint = "lower the amplitude or frequency, or pass --allow-saturation"
    if not all(math.isfinite(x) for x in (peak, lo, hi)):
        raise TrajectoryError(f"trajectory {traj.spec!r}: not finite over the run")
    if peak > v_max * (1.0 + 1e-9):
        raise TrajectoryError(
            f"trajectory {traj.spec!r}: peak velocity {peak:.3g} m/s exceeds the {v_max:.3g} m/s the "
            f"actuator can do (K_q · X_max, pump at full eccentricity); {hint}"
        )
    if freq > rate / 2:
        raise TrajectoryError(
            f"trajectory {traj.spec!r}: {freq:g} Hz is above half the {rate:g} Hz control rate; {hint}"
        )
    if absolute and (lo < 0.0 or hi > stroke):
        raise TrajectoryError(
            f"trajectory {traj.spec!r}: absolute positions {lo:g}..{hi:g} m leave the stroke "
            f"0..{stroke:g} m (pass --allow-saturation to run it anyway)"
        )
    travel = max(hi, 0.0) - min(lo, 0.0)
    if not absolute and travel > stroke:
        raise TrajectoryError(
            f"trajectory {traj.spec!r}: travel {travel:g} m exceeds the {stroke:g} m stroke "
            "(pass --allow-saturation to run it anyway)"
        )


def _extent(traj: Trajectory, duration: float) -> tuple[float, float, float, float]:
    """(peak |Ẏ*|, min Y*, max Y*, highest frequency) over [0, duration]."""
    if isinstance(traj, Step):
        return 0.0, min(traj.amplitude, 0.0), max(traj.amplitude, 0.0), 0.0
    if isinstance(traj, Ramp):
        end = traj.rate * max(duration - traj.t0, 0.0)
        return abs(traj.rate), min(end, 0.0), max(end, 0.0), 0.0
    if isinstance(traj, Sine):
        a = abs(traj.amplitude)
        return a * 2.0 * math.pi * traj.freq, -a, a, traj.freq
    if isinstance(traj, Chirp):
        a, f = abs(traj.amplitude), max(traj.f0, traj.f1)
        return a * 2.0 * math.pi * f, -a, a, f
    if isinstance(traj, Trapezoid):
        d = abs(traj.distance)
        v = min(traj.vmax, math.sqrt(d * traj.amax))
        return v, min(traj.distance, 0.0), max(traj.distance, 0.0), 0.0
    if isinstance(traj, Tabulated):
        y, v = np.asarray(traj.y), np.asarray(traj.v)
        return float(np.abs(v).max()), float(y.min()), float(y.max()), 0.0
    return 0.0, 0.0, 0.0, 0.0  # Hold


def per_node(nodes: list[int], specs: list[str], duration: float) -> dict[int, Trajectory]:
    """``--trajectory`` values -> one trajectory per node: one spec for all, one per node in order, or
    NODE=SPEC."""
    named: dict[int, str] = {}
    plain: list[str] = []
    for s in specs:
        head, sep, rest = s.partition("=")
        if sep and head.strip().isdigit():
            named[int(head)] = rest
        else:
            plain.append(s)
    out: dict[int, Trajectory] = {}
    if plain and len(plain) not in (1, len(nodes)):
        raise TrajectoryError(
            f"{len(plain)} trajectories for {len(nodes)} nodes: give one, one per node, or NODE=SPEC"
        )
    for idx, n in enumerate(nodes):
        if n in named:
            spec = named[n]
        elif plain:
            spec = plain[0] if len(plain) == 1 else plain[idx]
        else:
            raise TrajectoryError(f"no trajectory for node {n}")
        out[n] = parse(spec, duration)
    for n in named:
        if n not in nodes:
            raise TrajectoryError(f"trajectory given for node {n}, which is not in --node")
    return out
