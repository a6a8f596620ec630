"""Axis keys of a study: what each swept name (``jitter.std_us``, ``controller.kp``, ``plant.m``) changes
in a run spec, and the run spec of one design point.

Namespaces: ``controller.<timing or gain>``, ``plant.<IEHAParams field>``, ``firmware.<FirmwareParams
field>``, and ``<fault id or type>.<field>`` for a ``[[fault]]`` of the study (a fault type the file does
not list is added by the axis, with that type's defaults).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass
from typing import Any

from ..controller import Gains

TIMING = {
    "rate_hz": None,  # None: the device rate
    "phase_us": 500.0,
    "period_jitter_us": 0.0,
    "period_jitter_distribution": "normal",
    "latency_us": 0.0,
    "latency_jitter_us": 0.0,
}
PID_GAINS = tuple(f.name for f in dataclasses.fields(Gains))
FAULT_TIMES = ("at_s", "at_tick", "duration_s", "duration_ticks")
#: a fault only an axis names is added with its type's defaults, except: a swept std_us means normal jitter
IMPLICIT = {
    ("tx_jitter", "std_us"): {"distribution": "normal"},
    ("tx_jitter", "mean_us"): {"distribution": "normal"},
}


@dataclass
class Axis:
    """One swept quantity: ``key`` (e.g. ``tx_jitter.std_us``) and its grid ``values`` or its LHS range."""

    key: str
    values: list[float] | None = None
    low: float | None = None
    high: float | None = None
    log: bool = False
    integer: bool = False

    def scale(self, u: float) -> float:
        """Map u ∈ [0, 1) onto the range (an LHS sample)."""
        assert self.low is not None and self.high is not None
        if self.log:
            v = math.exp(math.log(self.low) + u * (math.log(self.high) - math.log(self.low)))
        else:
            v = self.low + u * (self.high - self.low)
        return float(round(v)) if self.integer else float(v)


def resolve_key(base: dict[str, Any], key: str) -> tuple[str, Any]:
    """Where an axis key lands in a run spec: (kind, target); KeyError with a one-line reason."""
    from emulator.faults import FAULT_TYPES
    from emulator.model import FirmwareParams, IEHAParams

    head, _, name = key.partition(".")
    if not name:
        raise KeyError(f"unknown axis {key!r}: use controller.X, plant.X, firmware.X or FAULT.FIELD")
    if head == "controller":
        c = base["controller"]
        if name in TIMING:
            return "timing", name
        if c["type"] == "pid" and name not in PID_GAINS:
            raise KeyError(f"unknown axis {key!r}: the PID's gains are {', '.join(PID_GAINS)}; its timing "
                           f"{', '.join(TIMING)}")  # fmt: skip
        return "gain", name
    if head == "plant":
        if name not in {f.name for f in dataclasses.fields(IEHAParams)}:
            raise KeyError(f"unknown axis {key!r}: {name!r} is not a plant parameter (IEHAParams)")
        return "plant", name
    if head == "firmware":
        if name not in {f.name for f in dataclasses.fields(FirmwareParams)}:
            raise KeyError(f"unknown axis {key!r}: {name!r} is not a firmware parameter (FirmwareParams)")
        return "firmware", name
    faults = base["faults"]
    hits = [i for i, f in enumerate(faults) if f["_id"] == head]
    if not hits:
        hits = [i for i, f in enumerate(faults) if f["type"] == head and not f["_id"]]
        if len(hits) > 1:
            raise KeyError(f"axis {key!r} is ambiguous: {len(hits)} {head} faults; give them id = '...'")
    if hits:
        ftype = faults[hits[0]]["type"]
    elif head in FAULT_TYPES:
        ftype = head  # a fault only the axis mentions: added with the type's defaults
    else:
        known = ["controller", "plant", "firmware", *[f["_id"] for f in faults if f["_id"]], *FAULT_TYPES]
        raise KeyError(f"unknown axis {key!r}: {head!r} is none of {', '.join(known)}")
    if name not in FAULT_TYPES[ftype] and name not in FAULT_TIMES:
        fields = [*FAULT_TYPES[ftype], *FAULT_TIMES]
        raise KeyError(f"unknown axis {key!r}: {ftype} has no field {name!r} (fields: {', '.join(fields)})")
    return "fault", (hits[0] if hits else None, ftype, name)


def apply_point(base: dict[str, Any], point: dict[str, float], seed: int) -> dict[str, Any]:
    """The run spec of one point and seed (axis values in place; ``axes`` keeps them for the table)."""
    spec = copy.deepcopy(base)
    spec["seed"] = int(seed)
    spec["axes"] = dict(point)
    added: dict[str, dict[str, Any]] = {}
    for key, value in point.items():
        kind, target = resolve_key(base, key)
        if kind == "timing":
            spec["controller"]["timing"][target] = value
        elif kind == "gain":
            spec["controller"]["params"][target] = value
        elif kind in ("plant", "firmware"):
            spec[kind][target] = int(value) if float(value).is_integer() and _is_int_field(kind, target) \
                else value
        else:
            idx, ftype, name = target
            if idx is None:
                extra = IMPLICIT.get((ftype, name), {})
                entry = added.setdefault(ftype, {"_id": None, "type": ftype, **extra})
            else:
                entry = spec["faults"][idx]
            entry[name] = int(value) if name.endswith("_ticks") or name == "copies" else value
    spec["faults"].extend(added.values())
    for f in spec["faults"]:
        f.pop("_id", None)
    return spec


def _is_int_field(kind: str, name: str) -> bool:
    from emulator.model import FirmwareParams, IEHAParams

    cls = IEHAParams if kind == "plant" else FirmwareParams
    f = next(f for f in dataclasses.fields(cls) if f.name == name)
    return "int" in str(f.type) and "float" not in str(f.type)
