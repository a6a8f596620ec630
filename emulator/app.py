"""One emulator run as the CLI and the API start it: configuration, links, banner, summary.

``RunConfig`` holds exactly the options of ``ieha-emu run``; ``Run`` builds the Engines (one per bus, the
nodes on that bus in one DeviceBatch), opens the buses, applies ``--rt``, and turns the runner's metrics
and the engines' counters into the summary (printed, and written by ``--metrics`` as JSON).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .buses import BusSpec, parse_bus_spec, resolve, resolve_args
from .faults import Fault, load_scenario, parse_cli_fault
from .runner import Link, Runner

COMPILING = "ieha-emu: compiling the model kernels (once, about a minute)…"


@dataclass
class RunConfig:
    """The options of ``ieha-emu run`` (and of ``emulator.api.Emulator``). ``buses`` None: bus-free."""

    buses: list[BusSpec] | None = None
    nodes: list[int] = field(default_factory=lambda: [1])
    mode: str = "realtime"
    rate: float = 1000.0
    duration_s: float | None = None
    params: Any = None  # IEHAParams, path to TOML, or None (Appendix I defaults)
    firmware_params: Any = None  # FirmwareParams, path to TOML, or None
    seed: int = 0
    faults: list[Fault] = field(default_factory=list)
    bus_timing: bool = False
    margin_us: float = 200.0
    tx_phase_us: float | None = None  # realtime: frames of slot k leave at deadline_k + this (0: when
    # computed); None: 500 µs, at most half the period
    spin: bool = True
    rt: bool = False
    rt_priority: int = 80
    cpu: int | None = None
    bus_timeout_s: float = 10.0
    ring: int = 1 << 17


def load_params(p: Any) -> Any:
    """IEHAParams from an object, a TOML path, or None; ValueError with one line otherwise."""
    from firmware_model.params import IEHAParams, ParamError

    if p is None or isinstance(p, IEHAParams):
        return p
    if isinstance(p, list | tuple):
        return [load_params(x) for x in p]
    try:
        return IEHAParams.from_toml(p)
    except ParamError as e:
        raise ValueError(f"--params: {e}") from None


def load_firmware_params(p: Any) -> Any:
    """FirmwareParams from an object, a flat TOML file (field = value, SI) or None."""
    from firmware_model.device_params import FirmwareParams

    if p is None or isinstance(p, FirmwareParams):
        return p
    if isinstance(p, list | tuple):
        return [load_firmware_params(x) for x in p]
    path = Path(p)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"--firmware-params {path}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise ValueError(f"--firmware-params {path}: cannot read: {e}") from None
    names = {f.name for f in dataclasses.fields(FirmwareParams)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ValueError(f"--firmware-params {path}: unknown parameter {unknown[0]!r}")
    try:
        return FirmwareParams(**data)
    except (TypeError, ValueError) as e:
        raise ValueError(f"--firmware-params {path}: {e}") from None


def config_from_args(args: argparse.Namespace) -> RunConfig:
    """Namespace of ``ieha-emu run`` -> RunConfig; ValueError (one line) for anything unusable."""
    first = resolve_args(args, nodes=args.nodes)
    buses = [first]
    for text in args.bus:
        spec = parse_bus_spec(text)
        if "nodes" not in spec:
            raise ValueError(f"--bus {text!r}: needs nodes=... (e.g. nodes=5-8)")
        extra = resolve(
            interface=spec.get("interface"),
            channel=spec.get("channel"),
            bitrate=spec.get("bitrate"),
            fd=spec.get("fd", args.fd),
            data_bitrate=spec.get("data_bitrate"),
            kwargs=spec["kwargs"],
            nodes=spec["nodes"],
        )
        extra.reason = "given with --bus"
        buses.append(extra)
    faults: list[Fault] = []
    seed = args.seed
    if args.faults:
        faults, scenario_seed = load_scenario(args.faults, args.rate)
        if scenario_seed is not None and seed == 0:
            seed = scenario_seed
    faults += [parse_cli_fault(t, args.rate) for t in args.fault]
    if args.mode != "realtime" and args.rt:
        raise ValueError("--rt only makes sense with --mode realtime")
    return RunConfig(
        buses=buses,
        nodes=args.nodes,
        mode=args.mode,
        rate=args.rate,
        duration_s=args.duration,
        params=load_params(args.params),
        firmware_params=load_firmware_params(args.firmware_params),
        seed=seed,
        faults=faults,
        bus_timing=args.bus_timing,
        margin_us=args.margin_us,
        tx_phase_us=args.tx_phase_us,
        spin=not args.no_spin,
        rt=args.rt,
        rt_priority=args.rt_priority,
        cpu=args.cpu,
        bus_timeout_s=args.bus_timeout,
        ring=args.ring or 1,
    )


def build_run(args: argparse.Namespace) -> Run:
    return Run(config_from_args(args))


class Run:
    """Engines + links + runner for one configuration."""

    def __init__(self, cfg: RunConfig, stop: Any = None, log: Any = None, opener: Any = None) -> None:
        from firmware_model.warmup import warmup

        from .engine import Engine

        # compile (or load) every model kernel now: no loop may wait on numba inside its first tick
        warmup(lambda: print(COMPILING, file=log or sys.stderr, flush=True))
        self.cfg = cfg
        if cfg.margin_us * 1000 >= 1e9 / cfg.rate and cfg.rt:
            raise ValueError("--margin-us must be shorter than the tick period with --rt (never spin 100 %)")
        specs = cfg.buses or []
        seen: set[int] = set()
        self.links: list[Link] = []
        for spec in specs:
            nodes = spec.nodes or cfg.nodes
            dup = seen & set(nodes)
            if dup:
                raise ValueError(f"node {min(dup)} is on two buses")
            seen |= set(nodes)
            eng = Engine(
                nodes,
                params=_per_node(cfg.params, cfg.nodes, nodes),
                seed=cfg.seed,
                fd=spec.fd,
                faults=cfg.faults,
                firmware_params=_per_node(cfg.firmware_params, cfg.nodes, nodes),
                rate=cfg.rate,
                bus_timing=cfg.bus_timing,
                bitrate=spec.bitrate,
                data_bitrate=spec.data_bitrate,
            )
            link = Link(spec=spec, engine=eng)
            if opener is not None:
                link.opener = opener
            self.links.append(link)
        if cfg.mode != "realtime":
            self.tx_phase_us = 0.0
        elif cfg.tx_phase_us is None:
            self.tx_phase_us = min(500.0, 0.5e6 / cfg.rate)
        else:
            self.tx_phase_us = cfg.tx_phase_us
        self.runner = Runner(
            self.links,
            mode=cfg.mode,
            rate=cfg.rate,
            duration_s=cfg.duration_s,
            margin_us=cfg.margin_us,
            spin=cfg.spin,
            bus_timeout_s=cfg.bus_timeout_s,
            metrics_capacity=cfg.ring,
            stop=stop,
            log=log,
            tx_phase_us=self.tx_phase_us,
        )
        self.rt_report: dict[str, str] = {}
        self.configured: list[dict[str, float]] = []
        for link in self.links:
            try:
                from .bustiming import configured_load

                s = link.spec
                self.configured.append(
                    configured_load(link.engine.codec, link.engine.nodes, cfg.rate, s.bitrate, s.data_bitrate)
                )
            except (ImportError, AttributeError):
                self.configured.append({"load_pct": math.nan})
        self.started_wall = time.time()

    def banner(self) -> list[str]:
        lines = []
        for i, link in enumerate(self.links):
            s = link.spec
            lines.append(f"ieha-emu: bus {s.describe()} ({s.reason})" + (f" [bus {i + 1}]" if i else ""))
        c = self.cfg
        for link, conf in zip(self.links, self.configured, strict=True):
            nodes = ",".join(map(str, link.engine.nodes))
            load = conf.get("load_pct", math.nan)
            lines.append(
                f"ieha-emu: nodes {nodes} on {link.spec.interface} {link.spec.channel}: mode {c.mode}, "
                f"{c.rate:g} Hz, seed {c.seed}, configured traffic {load:.1f} % of "
                f"{link.spec.bitrate / 1e6:g} Mbit/s (worst-case stuffing, with 1 command/node/tick)"
            )
            if load > 100.0:
                lines.append(
                    f"ieha-emu: warning: configured traffic {load:.0f} % exceeds what a real "
                    f"{link.spec.bitrate / 1e6:g} Mbit/s bus carries; frames would queue and be late"
                )
            elif load > 80.0:
                lines.append(
                    f"ieha-emu: note: configured traffic {load:.0f} % is above the usual 80 % design limit"
                )
        if c.faults:
            lines.append(f"ieha-emu: faults: {', '.join(f.type for f in c.faults)}")
        if self.rt_report:
            lines.append("ieha-emu: --rt: " + "; ".join(f"{k} {v}" for k, v in self.rt_report.items()))
        return lines

    def start(self) -> None:
        if self.cfg.rt:
            from .rt import apply_rt

            self.rt_report = apply_rt(self.cfg.rt_priority, self.cfg.cpu)
            print(
                "ieha-emu: --rt: " + "; ".join(f"{k} {v}" for k, v in self.rt_report.items()),
                file=self.runner.log,
                flush=True,
            )
        self.runner.open()

    def finish(self) -> None:
        self.runner.close()

    def summary(self) -> dict[str, Any]:
        r = self.runner
        m = r.metrics
        elapsed = r.elapsed_s()
        buses = []
        tot_rej: dict[str, int] = {}
        for link, conf in zip(self.links, self.configured, strict=True):
            es = link.engine.summary()
            wire = es["tx_wire_s"] + es["rx_wire_s"]
            dev_time = link.engine.tick_count / self.cfg.rate
            span = elapsed if self.cfg.mode == "realtime" else dev_time  # lockstep/fast: per device second
            measured = 100.0 * wire / span if span > 0 else None
            for k, v in es["e2e_rejections"].items():
                tot_rej[k] = tot_rej.get(k, 0) + v
            buses.append(
                {
                    "bus": link.spec.as_dict(),
                    "nodes": es["nodes"],
                    "ticks": es["ticks"],
                    "sync": es["sync"],
                    "rx": es["rx"],
                    "tx": es["tx"],
                    "e2e_rejections": es["e2e_rejections"],
                    "faults": es["faults"],
                    "bus_load_pct": measured,
                    "configured_load_pct": conf.get("load_pct"),
                    "bus_events": dict(link.counters),
                }
            )
        ticks = m.n
        summary: dict[str, Any] = {
            "mode": self.cfg.mode,
            "rate_hz": self.cfg.rate,
            "seed": self.cfg.seed,
            "nodes": sorted(n for link in self.links for n in link.engine.nodes),
            "started_unix": self.started_wall,
            "elapsed_s": elapsed,
            "ticks": ticks,
            "slots": r.slots,
            "overruns": r.schedule.overruns if r.schedule is not None else 0,
            "rt_throttled": r.rt_throttled,
            "stop_latency_ms": (r.ended_ns - r.stop_requested_ns) / 1e6
            if r.stop_requested_ns is not None and r.ended_ns
            else None,
            "lateness_us": m.lateness.summary(),
            "period_error_us": m.period_error.summary(),
            "compute_us": m.compute_hist.summary(),
            "tx_phase_us": self.tx_phase_us if self.cfg.mode == "realtime" else None,
            "tx_lateness_us": m.tx_lateness.summary(),
            "tx_phase_missed": r.tx_phase_missed,
            "frames_in": int(sum(b["rx"].get("frames", 0) for b in buses)),
            "frames_out": int(sum(b["tx"].get("frames", 0) for b in buses)),
            "e2e_rejections": tot_rej,
            "buses": buses,
            "faults": [f.to_dict() for f in self.cfg.faults],
            "rt": self.rt_report,
            "pid": os.getpid(),
        }
        return summary

    @staticmethod
    def summary_lines(s: dict[str, Any]) -> list[str]:
        def pct(d: dict[str, Any]) -> str:
            if not d or d.get("n", 0) == 0:
                return "n/a"
            return "  ".join(f"{k} {d[k]:.0f}" for k in ("p50", "p99", "p99.9", "max")) + " µs"

        lines = [
            f"ieha-emu: {s['ticks']} ticks in {s['elapsed_s']:.3f} s ({s['mode']}, {s['rate_hz']:g} Hz), "
            f"{s['overruns']} overruns (skipped slots)"
        ]
        if s["mode"] == "realtime":
            lines.append(f"  lateness      {pct(s['lateness_us'])}")
            lines.append(f"  period error  {pct(s['period_error_us'])}")
        lines.append(f"  compute       {pct(s['compute_us'])}")
        if s["mode"] == "realtime" and s.get("tx_phase_us"):
            lines.append(
                f"  tx lateness   {pct(s['tx_lateness_us'])} (frames due {s['tx_phase_us']:g} µs after "
                f"the deadline; {s['tx_phase_missed']} ticks computed past it)"
            )
        for b in s["buses"]:
            rx, tx = b["rx"], b["tx"]
            other = {k: v for k, v in rx.items() if k not in ("frames",)}
            lines.append(
                f"  {b['bus']['interface']} {b['bus']['channel']}: rx {rx.get('frames', 0)} frames "
                f"({', '.join(f'{k} {v}' for k, v in sorted(other.items())) or 'none'}), "
                f"tx {tx.get('frames', 0)}"
            )
            rej = b["e2e_rejections"]
            lines.append(f"  E2E rejections: {', '.join(f'{k} {v}' for k, v in rej.items()) or 'none'}")
            load = b["bus_load_pct"]
            lines.append(
                f"  bus load {(f'{load:.1f} %') if load is not None else 'n/a'} of "
                f"{b['bus']['bitrate'] / 1e6:g} Mbit/s measured, configured "
                f"{b['configured_load_pct']:.1f} %"
            )
            if b["faults"]:
                lines.append(
                    "  faults: "
                    + "; ".join(
                        f"{t} " + ", ".join(f"{k} {v}" for k, v in d.items()) for t, d in b["faults"].items()
                    )
                )
            ev = b["bus_events"]
            if ev:
                lines.append("  bus events: " + ", ".join(f"{k} {v}" for k, v in sorted(ev.items())))
        return lines


def _per_node(value: Any, all_nodes: list[int], nodes: list[int]) -> Any:
    """Slice a per-node list of parameter sets for the nodes of one bus."""
    if isinstance(value, list | tuple):
        index = {n: i for i, n in enumerate(all_nodes)}
        return [value[index[n]] for n in nodes]
    return value
