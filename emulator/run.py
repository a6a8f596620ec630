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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dbc.errors import read_toml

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
    profile: str = "classic"  # or "canopen": each Engine behind emulator.canopen.CANopenEngine


#: tick rates the loop can honour: the device model's tick is 1 ms of device time whatever the rate, and
#: a realtime period under 100 µs leaves no time for a 16-node tick; below 1 Hz nothing is observable
RATE_RANGE_HZ = (1.0, 10_000.0)
#: per-tick metrics ring: at least one tick, at most 2^22 (~70 min at 1 kHz, ~200 MB of ring)
RING_RANGE = (1, 1 << 22)


def default_margin_us(rate: float) -> float:
    """The spin margin when none is given: 200 µs, at most half the tick period."""
    return min(200.0, 0.5e6 / rate) if rate > 0 else 200.0


def validate_config(cfg: RunConfig) -> None:
    """ValueError (one line, with the reason) for anything in ``cfg`` a run cannot honour — before the run."""
    lo, hi = RATE_RANGE_HZ
    if not (isinstance(cfg.rate, int | float) and lo <= cfg.rate <= hi):
        raise ValueError(f"--rate {cfg.rate:g} Hz: the tick rate must be {lo:g}..{hi:g} Hz")
    period_us = 1e6 / cfg.rate
    if not 0 <= cfg.margin_us < period_us:
        raise ValueError(
            f"--margin-us {cfg.margin_us:g}: the spin margin must be >= 0 and shorter than the tick period "
            f"({period_us:g} µs at {cfg.rate:g} Hz)"
        )
    if cfg.tx_phase_us is not None and not 0 <= cfg.tx_phase_us < period_us:
        raise ValueError(
            f"--tx-phase-us {cfg.tx_phase_us:g}: must be >= 0 and shorter than the tick period "
            f"({period_us:g} µs)"
        )
    r_lo, r_hi = RING_RANGE
    if isinstance(cfg.ring, bool) or not isinstance(cfg.ring, int) or not r_lo <= cfg.ring <= r_hi:
        raise ValueError(f"--ring {cfg.ring}: the per-tick ring must hold {r_lo}..{r_hi} ticks")
    if cfg.duration_s is not None and not (math.isfinite(cfg.duration_s) and cfg.duration_s > 0):
        raise ValueError(f"--duration {cfg.duration_s}: must be a positive number of seconds")
    if not (math.isfinite(cfg.bus_timeout_s) and cfg.bus_timeout_s > 0):
        raise ValueError(f"--bus-timeout {cfg.bus_timeout_s}: must be a positive number of seconds")
    if cfg.rt and not 1 <= cfg.rt_priority <= 99:
        raise ValueError(f"--rt-priority {cfg.rt_priority}: SCHED_FIFO priorities are 1..99")
    if cfg.cpu is not None and not 0 <= cfg.cpu < (os.cpu_count() or 1):
        raise ValueError(f"--cpu {cfg.cpu}: this machine has CPUs 0..{(os.cpu_count() or 1) - 1}")
    if isinstance(cfg.seed, bool) or not isinstance(cfg.seed, int) or cfg.seed < 0:
        raise ValueError(f"--seed {cfg.seed!r}: must be an integer >= 0")
    bad = [n for n in cfg.nodes if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 16]
    if bad or not cfg.nodes or len(set(cfg.nodes)) != len(cfg.nodes):
        raise ValueError(f"nodes {cfg.nodes}: node IDs must be distinct integers 1..16")
    check_firmware_params(cfg.firmware_params, cfg.params, cfg.nodes)


def check_firmware_params(fw: Any, params: Any, nodes: list[int]) -> None:
    """ValueError unless each node's firmware parameters fit its actuator (soft limits inside the stroke,
    coil current limit <= i_max, pressure limit <= the transducer's full scale)."""
    from firmware_model.firmware_params import ActuatorLimits, FirmwareParams
    from firmware_model.plant_params import IEHAParams

    n = len(nodes)
    plants = params if isinstance(params, list | tuple) else [params] * n
    fws = fw if isinstance(fw, list | tuple) else [fw] * n
    if len(plants) != n or len(fws) != n:
        raise ValueError(f"per-node parameter lists need one entry per node ({n} nodes)")
    for node, p, f in zip(nodes, plants, fws, strict=True):
        limits = ActuatorLimits.from_plant_params(p if p is not None else IEHAParams())
        try:
            (f if f is not None else FirmwareParams()).resolved(limits)
        except ValueError as e:
            raise ValueError(f"--firmware-params (node {node}): {e}") from None


def _load_each(p: Any, cls: type, load_one: Any) -> Any:
    """``p`` as given if None or a ``cls``; a list or tuple entry by entry (one per node); else
    ``load_one(p)`` (a path)."""
    if p is None or isinstance(p, cls):
        return p
    if isinstance(p, list | tuple):
        return [_load_each(x, cls, load_one) for x in p]
    return load_one(p)


def load_params(p: Any) -> Any:
    """IEHAParams from an object, a TOML path, or None; ValueError with one line otherwise."""
    from firmware_model.plant_params import IEHAParams, ParamError

    def one(path: Any) -> IEHAParams:
        try:
            return IEHAParams.from_toml(path)
        except ParamError as e:
            raise ValueError(f"--params: {e}") from None

    return _load_each(p, IEHAParams, one)


def load_firmware_params(p: Any) -> Any:
    """FirmwareParams from an object, a flat TOML file (field = value, SI) or None."""
    from firmware_model.firmware_params import FirmwareParams

    def one(path: Any) -> FirmwareParams:
        path = Path(path)
        if path.is_dir():
            raise ValueError(f"--firmware-params {path}: is a folder, not a TOML file")
        data = read_toml(path, ValueError, f"--firmware-params {path}")
        names = {f.name for f in dataclasses.fields(FirmwareParams)}
        unknown = sorted(set(data) - names)
        if unknown:
            raise ValueError(f"--firmware-params {path}: unknown parameter {unknown[0]!r}")
        try:
            return FirmwareParams(**data)
        except (TypeError, ValueError) as e:
            raise ValueError(f"--firmware-params {path}: {e}") from None

    return _load_each(p, FirmwareParams, one)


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
            allow_network=bool(getattr(args, "allow_network", False)),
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
    cfg = RunConfig(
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
        margin_us=default_margin_us(args.rate) if args.margin_us is None else args.margin_us,
        tx_phase_us=args.tx_phase_us,
        spin=not args.no_spin,
        rt=args.rt,
        rt_priority=args.rt_priority,
        cpu=args.cpu,
        bus_timeout_s=args.bus_timeout,
        ring=args.ring,
        profile=getattr(args, "profile", "classic"),
    )
    validate_config(cfg)
    return cfg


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
            if cfg.profile == "canopen":
                from .canopen import CANopenEngine

                eng = CANopenEngine(eng)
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

    def network_warnings(self) -> list[str]:
        """``--allow-network`` let a group leave the host: the first lines of output, even with -q."""
        return [f"ieha-emu: {link.spec.network_warning}" for link in self.links if link.spec.network_warning]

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
        if c.profile != "classic":
            lines.append("ieha-emu: profile canopen: CiA 301 NMT, SDO, heartbeat, EMCY (ieha_canopen.eds)")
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
        from dbc.runinfo import Announcement

        self.announcements = [Announcement(link.spec.as_dict(), self.identity(link)) for link in self.links]

    def identity(self, link: Link) -> dict[str, Any]:
        """What a recorder on this link's bus puts in its trace header so that ``verify`` can replay it."""
        import dataclasses as _dc

        def plain(p: Any) -> Any:
            if p is None:
                return None
            if isinstance(p, list | tuple):
                return [plain(x) for x in p]
            return p.to_dict() if hasattr(p, "to_dict") else _dc.asdict(p)

        c = self.cfg
        return {
            "tool": "ieha-emu",
            "seed": c.seed,
            "mode": c.mode,
            "rate_hz": c.rate,
            "nodes": list(link.engine.nodes),
            "fd": link.spec.fd,
            "params": plain(_per_node(c.params, c.nodes, link.engine.nodes)),
            "firmware_params": plain(_per_node(c.firmware_params, c.nodes, link.engine.nodes)),
            "faults": [f.to_dict() for f in c.faults],
            "started_unix": time.time(),
        }

    def finish(self) -> None:
        for a in getattr(self, "announcements", ()):
            a.remove()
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
            rx = dict(es["rx"])
            pre = link.rx_totals()  # handled before the Engine: own echoes, filtered, kernel drops
            for k, v in pre.items():
                rx[k] = rx.get(k, 0) + v
            rx["frames"] = rx.get("frames", 0) + pre.get("own_echo", 0) + pre.get("filtered", 0)
            buses.append(
                {
                    "bus": link.spec.as_dict(),
                    "nodes": es["nodes"],
                    "ticks": es["ticks"],
                    "sync": es["sync"],
                    "rx": rx,
                    "rx_filter": link.rx_method,
                    "rcvbuf_bytes": link.rcvbuf,
                    "foreign_on_own_id": es.get("foreign_on_own_id", {}),
                    "tx": es["tx"],
                    "e2e_rejections": es["e2e_rejections"],
                    "faults": es["faults"],
                    "bus_load_pct": measured,
                    "configured_load_pct": conf.get("load_pct"),
                    "bus_events": dict(link.counters),
                    **({"canopen": es["canopen"]} if "canopen" in es else {}),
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
            "first_deadline_ns": r.schedule.start_ns if r.schedule is not None else None,  # CLOCK_MONOTONIC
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
        for w in s.get("workers") or []:
            if w.get("died"):
                lines.append(f"  worker {w['worker']}: DIED (exit {w['exit_code']}): {'; '.join(w['buses'])}")
            else:
                lines.append(
                    f"  worker {w['worker']} (pid {w['pid']}): {w['ticks']} ticks, {w['overruns']} overruns, "
                    f"compute {pct(w['compute_us'])}" + (f", error: {w['error']}" if w.get("error") else "")
                )
        for b in s["buses"]:
            if b.get("died"):
                continue
            rx, tx = b["rx"], b["tx"]
            other = {k: v for k, v in rx.items() if k not in ("frames",)}
            lines.append(
                f"  {b['bus']['interface']} {b['bus']['channel']}: rx {rx.get('frames', 0)} frames "
                f"({', '.join(f'{k} {v}' for k, v in sorted(other.items())) or 'none'}), "
                f"tx {tx.get('frames', 0)}"
            )
            spoofed = b.get("foreign_on_own_id") or {}
            if spoofed:
                lines.append(
                    "  warning: frames on the transmit IDs of "
                    + ", ".join(f"node {n} ({v})" for n, v in spoofed.items())
                    + " that this emulator did not send: a second device with the same node ID, or a spoofer"
                )
            if b["rx"].get("kernel_dropped"):
                lines.append(
                    f"  warning: the kernel dropped {b['rx']['kernel_dropped']} frames for this bus's socket "
                    "(receive buffer full: the loop fell behind)"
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
            if "canopen" in b:
                cs = b["canopen"]
                lines.append(
                    "  canopen: NMT state " + ", ".join(f"node {n} {v}" for n, v in cs["nmt_state"].items())
                    + "; " + (", ".join(f"{k} {v}" for k, v in cs["counters"].items()) or "no events")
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
