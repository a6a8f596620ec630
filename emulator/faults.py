"""Fault scenarios: what goes wrong, on which node, when, and how it shows.

A scenario is a list of :class:`Fault` windows, from a TOML file (``--faults FILE.toml``), from the command
line (``--fault TYPE:key=value,...``) or from the API (``Emulator.inject``). Every random draw comes from one
generator seeded from the run's seed, so a faulty run replays exactly. Two families:

* transmit-side (applied by the Engine to encoded frames): ``drop_feedback``, ``delay_feedback``,
  ``duplicate_feedback``, ``tx_jitter``, ``corrupt_crc``, ``corrupt_counter``, ``heartbeat_stop``;
* device-side (handed to the model's fault modifiers each tick): ``sensor_bias``, ``sensor_noise``,
  ``sensor_stuck``, ``leakage``, ``supply_loss``, ``stuck_spool``, ``external_force``.

Each active fault counts what it did under ``faults.<type>.<what>`` in the metrics.

TOML format::

    seed = 7                      # optional; default: the run's --seed
    [[fault]]
    type = "drop_feedback"
    node = 1                      # or nodes = [1, 2]; omitted = every node
    at_s = 1.0                    # or at_tick = 1000; default 0
    duration_s = 0.5              # or duration_ticks = 500; omitted = until the end
    probability = 0.2             # per frame; default 1
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dbc.errors import UsageError, read_toml

TX_FAULTS = {
    "drop_feedback": {"probability": 1.0},
    "delay_feedback": {"probability": 1.0, "delay_ticks": None, "delay_us": None},
    "duplicate_feedback": {"probability": 1.0, "copies": 1},
    "tx_jitter": {
        "distribution": "uniform",
        "low_us": 0.0,
        "high_us": 100.0,
        "mean_us": 0.0,
        "std_us": 50.0,
        "functions": None,
    },
    "corrupt_crc": {"probability": 1.0, "function": "Feedback"},
    "corrupt_counter": {"probability": 1.0, "function": "Feedback"},
    "heartbeat_stop": {},
}
DEVICE_FAULTS = {
    "sensor_bias": {"sensor": "position", "value": None},
    "sensor_noise": {"sensor": "position", "std": None},
    "sensor_stuck": {"sensor": "position"},  # holds the last reading
    "leakage": {"factor": 10.0},
    "supply_loss": {"factor": 0.0},
    "stuck_spool": {},
    "external_force": {
        "profile": "constant",
        "newtons": 0.0,
        "amplitude": 0.0,
        "freq_hz": 1.0,
        "offset": 0.0,
        "rate": 0.0,
        "points": None,
    },
}
FAULT_TYPES = {**TX_FAULTS, **DEVICE_FAULTS}
SENSORS = (
    "position",
    "velocity",
    "p_a",
    "p_b",
    "spool_position",
    "eccentricity",
    "coil_current",
    "supply_pressure",
    "oil_temperature",
)  # firmware_model.sensors.CHANNELS
SENSOR_ALIASES = {"pressure_a": "p_a", "pressure_b": "p_b"}
JITTER_DISTRIBUTIONS = ("uniform", "normal", "exponential")
FORCE_PROFILES = ("constant", "step", "sine", "ramp", "table")


#: |F| of an external load force: 17x what 250 bar on the piston (S_c = 2.356 cm²) holds; beyond it the
#: plant's numbers, not the firmware, decide what happens
MAX_FORCE_N = 1e5
#: largest meaningful |bias| or noise std per sensor (SI): a few times each sensor's range
SENSOR_SCALE = {
    "position": 1.0,
    "velocity": 100.0,
    "p_a": 1e8,
    "p_b": 1e8,
    "spool_position": 1e-2,
    "eccentricity": 1e-2,
    "coil_current": 100.0,
    "supply_pressure": 1e8,
    "oil_temperature": 1000.0,
}
#: longest delay or jitter a fault may add to a frame: 1 s (the watchdog is at most 1 s)
MAX_DELAY_US = 1e6
MAX_DELAY_TICKS = 10_000


def check_force(newtons: Any, where: str) -> float:
    """A finite external force within ±MAX_FORCE_N, else FaultError (one line)."""
    return _num(where, "force", newtons, -MAX_FORCE_N, MAX_FORCE_N,
                "an external force beyond 17x what 250 bar on the piston holds")


class FaultError(UsageError):
    """A scenario that cannot be used; one line naming the file, the entry and the field (a ValueError)."""


@dataclass
class Fault:
    type: str
    nodes: list[int] | None = None  # None: every node
    start_tick: int = 0
    duration_ticks: int | None = None  # None: until the end of the run
    params: dict[str, Any] = field(default_factory=dict)

    def active(self, tick: int) -> bool:
        if tick < self.start_tick:
            return False
        return self.duration_ticks is None or tick < self.start_tick + self.duration_ticks

    def applies(self, node: int) -> bool:
        return self.nodes is None or node in self.nodes

    def force(self, tick: int, rate: float) -> float:
        """External load force F_c [N] of an ``external_force`` profile, time relative to the fault start."""
        p = self.params
        t = (tick - self.start_tick) / rate
        prof = p["profile"]
        if prof in ("constant", "step"):
            return float(p["newtons"])
        if prof == "sine":
            return float(p["offset"] + p["amplitude"] * math.sin(2 * math.pi * p["freq_hz"] * t))
        if prof == "ramp":
            return float(p["offset"] + p["rate"] * t)
        pts = p["points"]
        return float(np.interp(t, [q[0] for q in pts], [q[1] for q in pts]))

    def to_dict(self) -> dict[str, Any]:
        return {
            "type": self.type,
            "nodes": self.nodes,
            "start_tick": self.start_tick,
            "duration_ticks": self.duration_ticks,
            **{k: v for k, v in self.params.items() if v is not None},
        }


def make_fault(entry: dict[str, Any], rate: float = 1000.0, where: str = "fault") -> Fault:
    """Validate one fault entry (TOML table, CLI or API keywords) into a :class:`Fault`."""
    entry = dict(entry)
    ftype = entry.pop("type", None)
    if ftype not in FAULT_TYPES:
        raise FaultError(f"{where}: unknown fault type {ftype!r} (known: {', '.join(FAULT_TYPES)})")
    nodes: list[int] | None = None
    if "node" in entry:
        nodes = [entry.pop("node")]
    if "nodes" in entry:
        nodes = list(entry.pop("nodes"))
    if nodes is not None:
        for n in nodes:
            if not isinstance(n, int) or isinstance(n, bool) or not 1 <= n <= 16:
                raise FaultError(f"{where}: node must be an integer 1..16, got {n!r}")

    def ticks(key_t: str, key_s: str) -> int | None:
        if key_t in entry and key_s in entry:
            raise FaultError(f"{where}: give {key_t} or {key_s}, not both")
        if key_t in entry:
            v = entry.pop(key_t)
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise FaultError(f"{where}: {key_t} must be an integer >= 0, got {v!r}")
            return v
        if key_s in entry:
            v = entry.pop(key_s)
            if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise FaultError(f"{where}: {key_s} must be a number >= 0, got {v!r}")
            return round(v * rate)
        return None

    start = ticks("at_tick", "at_s") or 0
    duration = ticks("duration_ticks", "duration_s")
    params = dict(FAULT_TYPES[ftype])
    for k, v in entry.items():
        if k not in params:
            raise FaultError(
                f"{where}: {ftype} has no field {k!r} (fields: node(s), at_s/at_tick, "
                f"duration_s/duration_ticks{', ' if params else ''}{', '.join(params)})"
            )
        params[k] = v
    _check_params(ftype, params, where)
    return Fault(type=ftype, nodes=nodes, start_tick=start, duration_ticks=duration, params=params)


def _num(
    where: str, name: str, v: Any, lo: float | None = None, hi: float | None = None, why: str = ""
) -> float:
    if not isinstance(v, int | float) or isinstance(v, bool) or not math.isfinite(v):
        raise FaultError(f"{where}: {name} must be a finite number, got {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        if lo is not None and hi is not None:
            bound = f"in [{lo:g}, {hi:g}]"
        else:
            bound = f">= {lo:g}" if lo is not None else f"<= {hi:g}"
        reason = f" ({why})" if why else ""
        raise FaultError(f"{where}: {name} must be {bound}, got {v!r}{reason}")
    return float(v)


def _check_params(ftype: str, p: dict[str, Any], where: str) -> None:
    if "probability" in p:
        p["probability"] = _num(where, "probability", p["probability"], 0.0, 1.0)
    if ftype == "delay_feedback":
        if (p["delay_ticks"] is None) == (p["delay_us"] is None):
            raise FaultError(f"{where}: delay_feedback needs exactly one of delay_ticks, delay_us")
        dt = p["delay_ticks"]
        bad = not isinstance(dt, int) or isinstance(dt, bool) or not 0 <= dt <= MAX_DELAY_TICKS
        if dt is not None and bad:
            raise FaultError(f"{where}: delay_ticks must be an integer 0..{MAX_DELAY_TICKS}")
        if p["delay_us"] is not None:
            p["delay_us"] = _num(where, "delay_us", p["delay_us"], 0.0, MAX_DELAY_US)
    elif ftype == "duplicate_feedback":
        if not isinstance(p["copies"], int) or not 1 <= p["copies"] <= 10:
            raise FaultError(f"{where}: copies must be an integer 1..10")
    elif ftype == "tx_jitter":
        if p["distribution"] not in JITTER_DISTRIBUTIONS:
            raise FaultError(f"{where}: distribution must be one of {', '.join(JITTER_DISTRIBUTIONS)}")
        for k in ("low_us", "high_us", "mean_us", "std_us"):
            p[k] = _num(where, k, p[k], 0.0, MAX_DELAY_US)
        if p["low_us"] > p["high_us"]:
            raise FaultError(f"{where}: low_us must be <= high_us")
    elif ftype in ("corrupt_crc", "corrupt_counter"):
        if p["function"] not in ("Feedback", "Command"):
            raise FaultError(f"{where}: function must be Feedback (the E2E-protected device frame)")
    elif ftype.startswith("sensor_"):
        p["sensor"] = SENSOR_ALIASES.get(p["sensor"], p["sensor"])
        if p["sensor"] not in SENSORS:
            raise FaultError(f"{where}: sensor must be one of {', '.join(SENSORS)}, got {p['sensor']!r}")
        key = {"sensor_bias": "value", "sensor_noise": "std"}.get(ftype)
        if key is not None:
            if p[key] is None:
                raise FaultError(f"{where}: {ftype} needs {key} (SI units: m, m/s, Pa, A)")
            scale = SENSOR_SCALE[p["sensor"]]
            p[key] = _num(where, key, p[key], 0.0 if ftype == "sensor_noise" else -scale, scale,
                          f"a few times the {p['sensor']} sensor's range, SI")
    elif ftype == "leakage":
        p["factor"] = _num(where, "factor", p["factor"], 0.0, 1e6)
    elif ftype == "supply_loss":
        p["factor"] = _num(where, "factor", p["factor"], 0.0, 1.0)
    elif ftype == "external_force":
        if p["profile"] not in FORCE_PROFILES:
            raise FaultError(f"{where}: profile must be one of {', '.join(FORCE_PROFILES)}")
        why = "an external force beyond 17x what 250 bar on the piston holds"
        for k in ("newtons", "amplitude", "offset"):
            p[k] = _num(where, k, p[k], -MAX_FORCE_N, MAX_FORCE_N, why)
        if abs(p["offset"]) + abs(p["amplitude"]) > MAX_FORCE_N:
            raise FaultError(f"{where}: |offset| + |amplitude| must be <= {MAX_FORCE_N:g} N ({why})")
        p["freq_hz"] = _num(where, "freq_hz", p["freq_hz"], 0.0, 500.0, "at most the Nyquist rate of 1 kHz")
        p["rate"] = _num(where, "rate", p["rate"], -MAX_FORCE_N, MAX_FORCE_N, "N/s")
        if p["profile"] == "table":
            pts = p["points"]
            if (
                not isinstance(pts, list)
                or len(pts) < 1
                or not all(isinstance(q, list) and len(q) == 2 for q in pts)
            ):
                raise FaultError(f"{where}: table profile needs points = [[t_s, newtons], ...]")
            for q in pts:
                _num(where, "points", q[0], 0.0)
                _num(where, "points", q[1], -MAX_FORCE_N, MAX_FORCE_N, why)
            if any(b[0] < a[0] for a, b in itertools.pairwise(pts)):
                raise FaultError(f"{where}: table points must be sorted by time")


def load_scenario(path: str | Path, rate: float = 1000.0) -> tuple[list[Fault], int | None]:
    """(faults, seed or None) from a TOML scenario file; FaultError with a one-line message otherwise."""
    p = Path(path)
    data = read_toml(p, FaultError, f"fault scenario {p}")
    extra = set(data) - {"seed", "fault"}
    if extra:
        raise FaultError(
            f"fault scenario {p}: unknown top-level key {sorted(extra)[0]!r} (use seed, [[fault]])"
        )
    seed = data.get("seed")
    if seed is not None and (not isinstance(seed, int) or isinstance(seed, bool) or seed < 0):
        raise FaultError(f"fault scenario {p}: seed must be an integer >= 0")
    entries = data.get("fault", [])
    if not isinstance(entries, list):
        raise FaultError(f"fault scenario {p}: 'fault' must be an array of tables ([[fault]])")
    faults = [make_fault(e, rate, where=f"fault scenario {p}, fault #{i + 1}") for i, e in enumerate(entries)]
    return faults, seed


def parse_cli_fault(text: str, rate: float = 1000.0) -> Fault:
    """``TYPE[:key=value,...]``, e.g. ``drop_feedback:node=1,at_s=1,duration_s=0.5,probability=0.2``."""
    ftype, _, rest = text.partition(":")
    entry: dict[str, Any] = {"type": ftype.strip()}
    for part in filter(None, rest.split(",")):
        if "=" not in part:
            raise FaultError(f"--fault {text!r}: {part!r} is not key=value")
        k, v = (s.strip() for s in part.split("=", 1))
        entry[k] = _cli_value(v)
    if "nodes" in entry and not isinstance(entry["nodes"], list):
        entry["nodes"] = [entry["nodes"]]
    return make_fault(entry, rate, where=f"--fault {text!r}")


def _cli_value(v: str) -> Any:
    if ";" in v:
        return [_cli_value(x) for x in v.split(";") if x]
    for conv in (int, float):
        try:
            return conv(v)
        except ValueError:
            pass
    return v
