"""The study file (TOML): parsing, validation and the list of runs it asks for.

Everything is checked here, before any run starts: each point of the design is built into a complete run
spec and validated the way the run will use it (fault fields by ``emulator.faults.make_fault``, plant and
firmware parameters by their dataclasses, gains by ``host_tools.controller.Gains``, a Python controller
imported and constructed once). A problem is one :class:`StudyError` line naming the file and the key.
docs/study.md is the reference of the format.

A run spec is a plain JSON-able dict (what a Dask task carries); its ``run_id`` is a hash of everything
that determines the result, so a re-run recognises the runs already done, whatever their order.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dbc.errors import UsageError, read_toml

from ..controller import Gains
from .axes import PID_GAINS, TIMING, Axis, apply_point, resolve_key

TOP_KEYS = {
    "name", "mode", "duration_s", "rate_hz", "nodes", "trajectory", "seeds", "seed", "preamble_s",
    "bus_timing", "controller", "plant", "firmware", "fault", "axis", "design", "metrics", "cliff",
}  # fmt: skip
DESIGNS = ("grid", "lhs")


class StudyError(UsageError):
    """A study file that cannot be run; one line naming the file and the key."""


@dataclass
class Study:
    """A parsed, validated study; :meth:`runs` lists its run specs."""

    path: Path | None
    name: str
    base: dict[str, Any]  # the run spec without axis values and seed
    axes: list[Axis]
    design: str = "grid"
    samples: int = 0
    design_seed: int = 0
    seeds: list[int] = field(default_factory=lambda: [0])
    cliff: dict[str, Any] | None = None
    _runs: list[dict[str, Any]] | None = None

    @property
    def axis_keys(self) -> list[str]:
        return [a.key for a in self.axes]

    def points(self) -> list[dict[str, float]]:
        """The design's points: axis key -> value."""
        if not self.axes:
            return [{}]
        if self.design == "grid":
            combos = itertools.product(*(a.values or [] for a in self.axes))
            return [dict(zip(self.axis_keys, c, strict=True)) for c in combos]
        from scipy.stats import qmc

        u = qmc.LatinHypercube(d=len(self.axes), seed=self.design_seed).random(self.samples)
        return [{a.key: a.scale(float(x)) for a, x in zip(self.axes, row, strict=True)} for row in u]

    def runs(self) -> list[dict[str, Any]]:
        """Every run (point × seed) as a complete spec, in table order."""
        if self._runs is None:
            out = []
            for p, point in enumerate(self.points()):
                for seed in self.seeds:
                    spec = apply_point(self.base, point, seed)
                    spec["run_id"] = run_id(spec)
                    spec["point"] = p
                    spec["run_index"] = len(out)
                    out.append(spec)
            self._runs = out
        return self._runs


def run_id(spec: dict[str, Any]) -> str:
    """Hash of what determines a run's result (not its place in the table, not where files live)."""
    keep = {k: v for k, v in spec.items() if k not in ("run_id", "point", "run_index", "sys_path")}
    text = json.dumps(keep, sort_keys=True, separators=(",", ":"), default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ------------------------------------------------------------------------------------------- loading


def load(path: str | Path) -> Study:
    """Read and validate a study file."""
    p = Path(path)
    data = read_toml(p, StudyError, str(p), missing="no such study file")
    return from_dict(data, source=str(p), base_dir=p.resolve().parent, path=p)


def from_dict(
    data: dict[str, Any], source: str = "<study>", base_dir: Path | None = None, path: Path | None = None
) -> Study:
    """A study from its TOML table (``source`` names it in errors; ``base_dir`` for relative paths)."""
    P = _Parser(source, base_dir or Path.cwd())
    return P.study(copy.deepcopy(data), path)


class _Parser:
    def __init__(self, source: str, base_dir: Path) -> None:
        self.src = source
        self.dir = base_dir

    def err(self, key: str, msg: str) -> StudyError:
        return StudyError(f"{self.src}: {key}: {msg}")

    # --------------------------------------------------------------- scalars
    def num(self, key: str, v: Any, lo: float | None = None, positive: bool = False) -> float:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
            raise self.err(key, f"must be a finite number, got {v!r}")
        if positive and not v > 0:
            raise self.err(key, f"must be > 0, got {v!r}")
        if lo is not None and v < lo:
            raise self.err(key, f"must be >= {lo:g}, got {v!r}")
        return float(v)

    def int_(self, key: str, v: Any, lo: int = 0) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise self.err(key, f"must be an integer >= {lo}, got {v!r}")
        return int(v)

    def table(self, key: str, v: Any) -> dict[str, Any]:
        if not isinstance(v, dict):
            raise self.err(key, f"must be a table, got {type(v).__name__}")
        return v

    # --------------------------------------------------------------- study
    def study(self, d: dict[str, Any], path: Path | None) -> Study:
        unknown = sorted(set(d) - TOP_KEYS)
        if unknown:
            raise self.err(unknown[0], f"unknown key (known: {', '.join(sorted(TOP_KEYS))})")
        mode = d.get("mode", "fast")
        if mode not in ("fast", "lockstep"):
            raise self.err("mode", f"must be fast or lockstep, got {mode!r}")
        rate = self.num("rate_hz", d.get("rate_hz", 1000.0), positive=True)
        nodes = self.nodes(d.get("nodes", [1]))
        duration = self.num("duration_s", d.get("duration_s", 2.0), positive=True)
        base: dict[str, Any] = {
            "mode": mode,
            "rate_hz": rate,
            "nodes": nodes,
            "duration_s": duration,
            "preamble_s": self.num("preamble_s", d.get("preamble_s", 0.1), positive=True),
            "bus_timing": bool(d.get("bus_timing", False)),
            "trajectory": self.trajectory(d.get("trajectory", "step:0.002"), nodes, duration),
            "controller": self.controller(self.table("controller", d.get("controller", {})), rate),
            "plant": self.table("plant", d.get("plant", {})),
            "firmware": self.table("firmware", d.get("firmware", {})),
            "faults": self.faults(d.get("fault", [])),
            "metrics": self.metrics(self.table("metrics", d.get("metrics", {}))),
        }
        if base["controller"]["type"] == "python":
            base["sys_path"] = [str(self.dir)]
        seeds = self.seeds(d.get("seeds", 1), d.get("seed", 0))
        design = self.table("design", d.get("design", {}))
        unknown = sorted(set(design) - {"type", "samples", "seed"})
        if unknown:
            raise self.err(f"design.{unknown[0]}", "unknown key (known: type, samples, seed)")
        kind = design.get("type", "grid")
        if kind not in DESIGNS:
            raise self.err("design.type", f"must be grid or lhs, got {kind!r}")
        samples = 0
        if kind == "lhs":
            samples = self.int_("design.samples", design.get("samples", 0), lo=1)
        raw_axes = d.get("axis", [])
        if not isinstance(raw_axes, list):
            raise self.err("axis", "must be an array of tables ([[axis]])")
        axes = [self.axis(i, a, kind) for i, a in enumerate(raw_axes)]
        keys = [a.key for a in axes]
        dup = next((k for k in keys if keys.count(k) > 1), None)
        if dup:
            raise self.err("axis", f"{dup!r} is swept twice")
        study = Study(
            path=path,
            name=str(d.get("name", path.stem if path else "study")),
            base=base,
            axes=axes,
            design=kind,
            samples=samples,
            design_seed=self.int_("design.seed", design.get("seed", 0)),
            seeds=seeds,
            cliff=self.cliff(d.get("cliff"), keys),
        )
        self.validate(study)
        return study

    def nodes(self, v: Any) -> list[int]:
        if isinstance(v, int) and not isinstance(v, bool):
            v = [v]
        if (
            not isinstance(v, list)
            or not v
            or any(isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 16 for n in v)
            or len(set(v)) != len(v)
        ):
            raise self.err("nodes", f"must be distinct node IDs 1..16, got {v!r}")
        return sorted(v)

    def trajectory(self, v: Any, nodes: list[int], duration: float) -> dict[str, str]:
        from ..trajectories import TrajectoryError, parse

        if isinstance(v, str):
            per = {str(n): v for n in nodes}
        elif isinstance(v, dict):
            per = {str(k): s for k, s in v.items()}
            extra = sorted(set(per) - {str(n) for n in nodes})
            if extra:
                raise self.err(f"trajectory.{extra[0]}", "is not one of the study's nodes")
            missing = [n for n in nodes if str(n) not in per]
            if missing:
                raise self.err("trajectory", f"no trajectory for node {missing[0]}")
        else:
            raise self.err("trajectory", "must be a spec string (e.g. 'sine:0.003:0.5') or a node table")
        for n, s in per.items():
            key = "trajectory" if isinstance(v, str) else f"trajectory.{n}"
            if not isinstance(s, str):
                raise self.err(key, f"must be a spec string, got {s!r}")
            if s.strip().lower().startswith("file:"):
                f = Path(s.strip()[5:])
                s = "file:" + str(f if f.is_absolute() else (self.dir / f).resolve())
                per[n] = s
            try:
                parse(s, duration)
            except TrajectoryError as e:
                raise self.err(key, str(e)) from None
        return per

    def controller(self, c: dict[str, Any], rate: float) -> dict[str, Any]:
        kind = c.get("type", "pid")
        timing = dict(TIMING)
        params: dict[str, Any] = {}
        for k, v in c.items():
            if k in ("type", "callable", "params"):
                continue
            if k in TIMING:
                timing[k] = v
            elif kind == "pid" and k in PID_GAINS:
                params[k] = v
            else:
                known = list(TIMING) + (list(PID_GAINS) if kind == "pid" else ["callable", "params"])
                raise self.err(f"controller.{k}", f"unknown key (known: type, {', '.join(known)})")
        if timing["rate_hz"] is None:
            timing["rate_hz"] = rate
        if kind == "pid":
            if "callable" in c or "params" in c:
                raise self.err("controller.callable", "is for type = 'python' (the built-in PID takes gains)")
            return {"type": "pid", "params": params, "timing": timing}
        if kind != "python":
            raise self.err("controller.type", f"must be pid or python, got {kind!r}")
        target = c.get("callable")
        if not isinstance(target, str):
            raise self.err("controller.callable", "type = 'python' needs callable = 'module:function'")
        user = self.table("controller.params", c.get("params", {}))
        return {"type": "python", "callable": target, "params": dict(user), "timing": timing}

    def faults(self, entries: Any) -> list[dict[str, Any]]:
        from emulator.faults import FAULT_TYPES

        if not isinstance(entries, list):
            raise self.err("fault", "must be an array of tables ([[fault]])")
        out = []
        for i, e in enumerate(entries):
            e = dict(self.table(f"fault[{i}]", e))
            if e.get("type") not in FAULT_TYPES:
                raise self.err(f"fault[{i}].type", f"unknown fault type {e.get('type')!r} "
                               f"(known: {', '.join(FAULT_TYPES)})")  # fmt: skip
            fid = e.pop("id", None)
            if fid is not None and not isinstance(fid, str):
                raise self.err(f"fault[{i}].id", f"must be a string, got {fid!r}")
            out.append({"_id": fid, **e})
        ids = [f["_id"] for f in out if f["_id"]]
        dup = next((x for x in ids if ids.count(x) > 1), None)
        if dup:
            raise self.err("fault", f"two faults have id {dup!r}")
        return out

    def metrics(self, m: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(m) - {"settle_band_m"})
        if unknown:
            raise self.err(f"metrics.{unknown[0]}", "unknown key (known: settle_band_m)")
        band = m.get("settle_band_m")
        if band is not None:
            band = self.num("metrics.settle_band_m", band, positive=True)
        return {"settle_band_m": band}

    def seeds(self, v: Any, first: Any) -> list[int]:
        first = self.int_("seed", first)
        if isinstance(v, list):
            if not v:
                raise self.err("seeds", "the list is empty")
            return [self.int_("seeds", s) for s in v]
        return [first + i for i in range(self.int_("seeds", v, lo=1))]

    def axis(self, i: int, a: Any, design: str) -> Axis:
        a = self.table(f"axis[{i}]", a)
        key = a.get("key")
        where = f"axis[{i}]" + (f" ({key})" if isinstance(key, str) else "")
        if not isinstance(key, str) or not key:
            raise self.err(f"axis[{i}].key", "missing: what to sweep, e.g. key = 'tx_jitter.std_us'")
        unknown = sorted(set(a) - {"key", "values", "range", "integer"})
        if unknown:
            raise self.err(f"{where}.{unknown[0]}", "unknown key (known: key, values, range, integer)")
        integer = bool(a.get("integer", False))
        if ("values" in a) == ("range" in a):
            raise self.err(where, "give values = [...] or range = {start, stop, ...}, not both or neither")
        if "values" in a:
            if design == "lhs":
                raise self.err(f"{where}.values", "a Latin hypercube samples a range: range = {start, stop}")
            vals = a["values"]
            if not isinstance(vals, list) or not vals:
                raise self.err(f"{where}.values", "must be a non-empty list of numbers")
            nums = [self.num(f"{where}.values", v) for v in vals]
            return Axis(key, values=[float(round(v)) if integer else v for v in nums], integer=integer)
        r = self.table(f"{where}.range", a["range"])
        unknown = sorted(set(r) - {"start", "stop", "num", "step", "scale"})
        if unknown:
            known = "start, stop, num, step, scale"
            raise self.err(f"{where}.range.{unknown[0]}", f"unknown key (known: {known})")
        for k in ("start", "stop"):
            if k not in r:
                raise self.err(f"{where}.range", f"needs {k}")
        start = self.num(f"{where}.range.start", r["start"])
        stop = self.num(f"{where}.range.stop", r["stop"])
        scale = r.get("scale", "linear")
        if scale not in ("linear", "log"):
            raise self.err(f"{where}.range.scale", f"must be linear or log, got {scale!r}")
        log = scale == "log"
        if log and not (start > 0 and stop > 0):
            raise self.err(f"{where}.range", f"a log scale needs start and stop > 0, got {start:g}..{stop:g}")
        if design == "lhs":
            if not start < stop:
                raise self.err(f"{where}.range", f"needs start < stop, got {start:g}..{stop:g}")
            if "num" in r or "step" in r:
                raise self.err(f"{where}.range", "a Latin hypercube takes design.samples, not num/step")
            return Axis(key, low=start, high=stop, log=log, integer=integer)
        import numpy as np

        if ("num" in r) == ("step" in r):
            raise self.err(f"{where}.range", "give num (points, both ends included) or step, not both")
        if "num" in r:
            num = self.int_(f"{where}.range.num", r["num"], lo=1)
            if num > 1 and start == stop:
                raise self.err(f"{where}.range", "start == stop with num > 1: the points would repeat")
            vals = (np.geomspace if log else np.linspace)(start, stop, num)
        else:
            if log:
                raise self.err(f"{where}.range.step", "a log range takes num, not step")
            step = self.num(f"{where}.range.step", r["step"], positive=True)
            if stop < start:
                raise self.err(f"{where}.range", f"stop {stop:g} < start {start:g} with step > 0")
            n = math.floor((stop - start) / step + 1e-9) + 1
            if n > 100_000:
                raise self.err(f"{where}.range", f"{n} points: too many for a grid axis")
            vals = start + step * np.arange(n)
        out = [float(round(v)) if integer else float(v) for v in vals]
        return Axis(key, values=out, integer=integer)

    def cliff(self, c: Any, keys: list[str]) -> dict[str, Any] | None:
        from .sim import METRICS

        if c is None:
            return None
        c = self.table("cliff", c)
        unknown = sorted(set(c) - {"metric", "threshold", "ratio", "axis"})
        if unknown:
            raise self.err(f"cliff.{unknown[0]}", "unknown key (known: metric, threshold, ratio, axis)")
        metric = c.get("metric", "rms_error_m")
        numeric = [m for m in METRICS if m not in ("final_state", "final_fault")]
        if metric not in numeric:
            raise self.err("cliff.metric", f"unknown metric {metric!r} (known: {', '.join(numeric)})")
        if ("threshold" in c) == ("ratio" in c):
            raise self.err("cliff", "give threshold (in the metric's unit) or ratio (to the first point)")
        out: dict[str, Any] = {"metric": metric}
        if "threshold" in c:
            out["threshold"] = self.num("cliff.threshold", c["threshold"])
        else:
            out["ratio"] = self.num("cliff.ratio", c["ratio"], positive=True)
        axis = c.get("axis")
        if axis is not None and axis not in keys:
            raise self.err("cliff.axis", f"{axis!r} is not one of the study's axes ({', '.join(keys)})")
        out["axis"] = axis
        return out

    # --------------------------------------------------------------- validation
    def validate(self, study: Study) -> None:
        """Resolve every axis key, then build and check every point (and import the controller)."""
        base = study.base
        for a in study.axes:
            try:
                resolve_key(base, a.key)
            except KeyError as e:
                raise self.err(f"axis ({a.key})", str(e.args[0])) from None
        points = study.points()
        for point in points:
            spec = apply_point(base, point, study.seeds[0])
            where = ", ".join(f"{k} = {v:g}" for k, v in point.items()) or "the study"
            self.check_spec(spec, where, study.axes)
        c = base["controller"]
        if c["type"] == "python":
            from .sim import import_callable, source_hash

            try:
                factory = import_callable(c["callable"], base.get("sys_path"))
            except Exception as e:
                raise self.err("controller.callable", f"cannot import {c['callable']!r}: "
                               f"{type(e).__name__}: {e}") from None  # fmt: skip
            c["source_sha256"] = source_hash(factory)  # an edited controller is a new run (resume)
            spec = apply_point(base, points[0], study.seeds[0])
            dt = 1.0 / spec["controller"]["timing"]["rate_hz"]
            try:
                step = factory(list(base["nodes"]), dt, **spec["controller"]["params"])
            except Exception as e:
                raise self.err("controller.params", f"{c['callable']}(nodes, dt, **params) failed: "
                               f"{type(e).__name__}: {e}") from None  # fmt: skip
            if not callable(step):
                raise self.err("controller.callable", f"{c['callable']} must return a step(client, t, ref) "
                               f"callable, returned {type(step).__name__}")  # fmt: skip

    def check_spec(self, spec: dict[str, Any], where: str, axes: list[Axis]) -> None:
        from emulator.faults import FaultError, make_fault
        from emulator.model import FirmwareParams, IEHAParams, ParamError

        def fail(key: str, e: Exception) -> StudyError:
            return self.err(key, f"{e}" + (f" (at {where})" if axes else ""))

        rate = spec["rate_hz"]
        for i, f in enumerate(spec["faults"]):
            try:
                make_fault(f, rate, where=f"{f['type']}")
            except FaultError as e:
                raise fail(f"fault[{i}] ({f['type']})", e) from None
        try:
            IEHAParams().replace(**spec["plant"])
        except (ParamError, TypeError) as e:
            raise fail("plant", e) from None
        names = {f.name for f in dataclasses.fields(FirmwareParams)}
        unknown = sorted(set(spec["firmware"]) - names)
        if unknown:
            raise self.err(f"firmware.{unknown[0]}", "unknown firmware parameter")
        try:
            FirmwareParams(**spec["firmware"])
        except (TypeError, ValueError) as e:
            raise fail("firmware", e) from None
        c = spec["controller"]
        if c["type"] == "pid":
            try:
                Gains(**c["params"])
            except (TypeError, ValueError) as e:
                raise fail("controller", e) from None
        t = c["timing"]
        for k in ("rate_hz", "phase_us", "period_jitter_us", "latency_us", "latency_jitter_us"):
            v = t[k]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v < 0:
                raise fail(f"controller.{k}", ValueError(f"must be a number >= 0, got {v!r}"))
        if not t["rate_hz"] > 0:
            raise fail("controller.rate_hz", ValueError("must be > 0"))
        if t["period_jitter_distribution"] not in ("normal", "uniform"):
            raise self.err("controller.period_jitter_distribution", "must be normal or uniform")
        if t["phase_us"] * 1e-6 >= 1.0 / t["rate_hz"]:
            raise fail("controller.phase_us", ValueError("must be less than the controller's period"))

