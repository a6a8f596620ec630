"""One process per bus (or group of buses): ``ieha-emu run --bus … --bus … --workers N|auto``.

Why: one Python thread cannot serve the buses of a whole robot at 1 kHz (the GIL serialises every
device tick); a real robot's buses are independent controllers that share only time. So each group of
buses gets its own process (``multiprocessing`` spawn: no inherited locks or numba state) with its own
:class:`emulator.run.Run`, and all of them tick on the same ``CLOCK_MONOTONIC`` deadlines: the parent
waits until every worker has built its devices and opened its buses, then sends one start time (slot 0),
so the buses stay in phase as on a real robot. Lock-step and fast mode run per bus as in one process.

Life cycle and exit codes: a worker that cannot open a bus reports one line naming it and the run ends
with exit 2 before any tick; Ctrl-C / SIGTERM (to the parent or the whole process group) stops every
worker cleanly; a worker that dies is reported by its buses, the others stop cleanly, exit 1. One summary
is merged from the workers' (:func:`merge_summaries`): buses side by side, counts summed, timing figures of
the worst worker (per percentile) plus each worker's own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from multiprocessing.connection import Connection, wait
from typing import Any

from dbc.errors import IEHAError, UsageError

from .run import Run, RunConfig

START_MARGIN_NS = 200_000_000  # from "all ready" to slot 0: every worker is waiting on its pipe by then
READY_TIMEOUT_S = 120.0  # building engines (numba caches cold) and opening buses


#: in the line a run prints (not with -q) once every bus is open, before its first tick: the Python API's
#: ``process=True`` waits for it (one process: "1 process ready; …", workers: "N workers ready; slot 0 at …")
READY_MARK = " ready; "


class WorkerError(IEHAError, RuntimeError):
    """A worker failed; ``code`` is the exit code of the whole run (2: a bus did not open)."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code


def resolve_workers(value: int | str | None, n_buses: int) -> int:
    """``auto``: one worker per bus, at most one per CPU this process may use; N: at most one per bus."""
    if value in (None, 1, "1"):
        return 1
    if value == "auto":
        try:
            cpus = len(os.sched_getaffinity(0))
        except (AttributeError, OSError):
            cpus = os.cpu_count() or 1
        return max(1, min(n_buses, cpus))
    n = int(value)
    if n < 1:
        raise UsageError(f"--workers must be >= 1 or auto, got {value!r}")
    return min(n, n_buses)


def groups(n_items: int, n_groups: int) -> list[list[int]]:
    """Indices 0..n_items-1 in ``n_groups`` contiguous groups, sizes differing by at most one."""
    base, extra = divmod(n_items, n_groups)
    out, i = [], 0
    for g in range(n_groups):
        size = base + (1 if g < extra else 0)
        out.append(list(range(i, i + size)))
        i += size
    return out


def _sub_config(cfg: RunConfig, idx: list[int]) -> RunConfig:
    """The configuration of one worker: its buses, each with its nodes made explicit."""
    buses = []
    for i in idx:
        spec = dataclasses.replace(cfg.buses[i])
        spec.nodes = list(spec.nodes or cfg.nodes)
        buses.append(spec)
    params = _slice(cfg.params, cfg.nodes, buses)
    fw = _slice(cfg.firmware_params, cfg.nodes, buses)
    nodes = sorted(n for b in buses for n in b.nodes)
    return dataclasses.replace(cfg, buses=buses, nodes=nodes, params=params, firmware_params=fw)


def _slice(value: Any, all_nodes: list[int], buses: list[Any]) -> Any:
    if isinstance(value, list | tuple):
        index = {n: i for i, n in enumerate(all_nodes)}
        return [value[index[n]] for b in buses for n in sorted(b.nodes)]
    return value


def _worker_main(index: int, cfg: RunConfig, conn: Connection, quiet: bool, csv: str | None) -> None:
    """One worker: build, open, report ready, wait for the start time, run, send the summary.

    Stop comes over the pipe (``("stop",)``, or its end-of-file if the parent died), read by a thread that
    sets the loop's local ``threading.Event``: no shared lock or semaphore that a killed sibling could
    leave held (a ``multiprocessing.Event`` deadlocks its ``set()`` when a waiter was SIGKILLed)."""
    stop = threading.Event()

    def _on_signal(*_: object) -> None:
        stop.set()

    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, _on_signal)
    from dbc.transport import BusError

    from .runner import BusLost

    try:
        run = Run(cfg, stop=stop, log=sys.stderr)
        if not quiet:
            for line in run.banner():
                print(f"{line} [worker {index}]", file=sys.stderr, flush=True)
        _warm_up(run)
        run.start()
    except BusError as e:
        conn.send(("open_error", str(e)))
        return
    except Exception as e:  # anything else that stops a worker before its first tick
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send(("ready", os.getpid()))
    start_ns = None
    while not stop.is_set():
        try:
            if not conn.poll(0.05):
                continue
            msg = conn.recv()
        except (EOFError, OSError):
            break
        if msg[0] == "start":
            start_ns = msg[1]
        break

    def _watch() -> None:
        try:
            while conn.recv()[0] != "stop":
                pass
        except (EOFError, OSError):
            pass
        stop.set()

    threading.Thread(target=_watch, name="ieha-stop-watch", daemon=True).start()
    code, err = 0, None
    try:
        if start_ns is not None and not stop.is_set():
            run.runner.start_at_ns = start_ns
            try:
                run.runner.run()
            except BusLost as e:
                code, err = 1, str(e)
                print(f"ieha-emu: error: {e}", file=sys.stderr, flush=True)
    finally:
        run.finish()
    summary = run.summary()
    summary["exit_code"] = code
    if csv:
        with contextlib.suppress(OSError):
            run.runner.metrics.write_csv(_csv_path(csv, index))
    conn.send(("done", code, summary, err))


def _warm_up(run: Run) -> None:
    """Tick a scratch Engine of each bus's layout a few times before reporting ready: the first ticks of a
    process load the compiled plant (numba) and build caches, hundreds of ms that must not fall into the
    agreed schedule. The run's own Engines are untouched (their ticks stay bit-identical)."""
    from .engine import Engine

    for link in run.links:
        e = link.engine
        scratch = Engine(e.nodes, fd=e.fd, rate=e.rate, codec=e.codec)
        for _ in range(3):
            scratch.tick(())


def _csv_path(csv: str, index: int) -> str:
    root, ext = os.path.splitext(csv)
    return f"{root}.worker{index}{ext or '.csv'}"


def _describe(cfg: RunConfig) -> str:
    return "; ".join(
        f"{b.describe()} nodes {','.join(map(str, b.nodes or cfg.nodes))}" for b in cfg.buses or []
    )


def run_workers(
    cfg: RunConfig, n_workers: int, *, quiet: bool = False, csv: str | None = None, log: Any = None
) -> tuple[int, dict[str, Any]]:
    """Run ``cfg``'s buses in ``n_workers`` processes; (exit code, merged summary).

    Raises :class:`WorkerError` (code 2) if a bus cannot be opened or a worker fails before its first tick.
    """
    log = log if log is not None else sys.stderr
    buses = cfg.buses or []
    seen: set[int] = set()
    for b in buses:  # the one-process Run checks this too; here before any worker starts
        nodes = set(b.nodes or cfg.nodes)
        if seen & nodes:
            raise UsageError(f"node {min(seen & nodes)} is on two buses")
        seen |= nodes
    ctx = mp.get_context("spawn")
    subs = [_sub_config(cfg, g) for g in groups(len(buses), n_workers)]
    procs, conns = [], []
    for i, sub in enumerate(subs):
        parent_end, child_end = ctx.Pipe()
        p = ctx.Process(target=_worker_main, args=(i, sub, child_end, quiet, csv), name=f"ieha-emu-w{i}")
        procs.append(p)
        conns.append(parent_end)
    stop = _Stop(conns)
    old = {s: signal.signal(s, stop.request) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        for p in procs:
            p.start()
        _wait_ready(procs, conns, subs, stop)
        start_ns = time.monotonic_ns() + START_MARGIN_NS
        for c in conns:
            with contextlib.suppress(OSError):
                c.send(("start", start_ns))
        if not quiet:
            print(
                f"ieha-emu: {len(procs)} workers{READY_MARK}slot 0 at CLOCK_MONOTONIC {start_ns / 1e9:.6f} s",
                file=log,
                flush=True,
            )
        results, died = _collect(procs, conns, subs, stop, log)
    except BaseException:
        stop.set()
        _join(procs)
        raise
    finally:
        for s, h in old.items():
            signal.signal(s, h)
    _join(procs)
    code = 1 if died or any(r[0] != 0 for r in results.values()) else 0
    merged = merge_summaries(cfg, subs, results, died)
    merged["start_monotonic_ns"] = start_ns
    merged["exit_code"] = code
    return code, merged


class _Stop:
    """The parent's stop: set once, it tells every worker over its pipe (signal-handler safe enough:
    a short write to each pipe)."""

    def __init__(self, conns: list[Connection]) -> None:
        self._conns = conns
        self._set = False
        self.requested = False  # by a signal handler; the parent's loops pass it on (no I/O in a handler)

    def request(self, *_: object) -> None:
        self.requested = True

    def poll(self) -> None:
        if self.requested:
            self.set()

    def is_set(self) -> bool:
        return self._set

    def set(self) -> None:
        if self._set:
            return
        self._set = True
        for c in self._conns:
            with contextlib.suppress(OSError, ValueError):
                c.send(("stop",))


def _wait_ready(procs: list, conns: list[Connection], subs: list[RunConfig], stop: _Stop) -> None:
    ready: set[int] = set()
    end = time.monotonic() + READY_TIMEOUT_S
    while len(ready) < len(procs):
        if stop.requested:
            stop.set()
            raise WorkerError("interrupted before the first tick", 130)
        if time.monotonic() > end:
            raise WorkerError(f"workers not ready within {READY_TIMEOUT_S:g} s", 1)
        for obj in wait([*conns, *(p.sentinel for p in procs)], timeout=0.1):
            if obj in conns:
                i = conns.index(obj)
                try:
                    msg = obj.recv()
                except EOFError:
                    continue
                if msg[0] == "ready":
                    ready.add(i)
                else:
                    stop.set()
                    raise WorkerError(msg[1], 2)
            else:
                i = [p.sentinel for p in procs].index(obj)
                if i not in ready and not conns[i].poll():
                    stop.set()
                    raise WorkerError(
                        f"worker {i} ({_describe(subs[i])}) died before its first tick "
                        f"(exit {procs[i].exitcode})",
                        2,
                    )


def _collect(
    procs: list, conns: list[Connection], subs: list[RunConfig], stop: _Stop, log: Any
) -> tuple[dict[int, tuple[int, dict, str | None]], dict[int, int | None]]:
    """Wait for every worker's summary; a worker that exits without one died (the others are stopped)."""
    results: dict[int, tuple[int, dict, str | None]] = {}
    died: dict[int, int | None] = {}
    while len(results) + len(died) < len(procs):
        stop.poll()
        live = [i for i in range(len(procs)) if i not in results and i not in died]
        objs = wait([conns[i] for i in live] + [procs[i].sentinel for i in live], timeout=0.2)
        for i in live:
            c, p = conns[i], procs[i]
            if c in objs or c.poll():
                try:
                    msg = c.recv()
                except (EOFError, OSError):
                    msg = None
                if msg is not None and msg[0] == "done":
                    results[i] = (msg[1], msg[2], msg[3])
                    if msg[1] != 0 or subs[i].duration_s is None:
                        stop.set()  # ended by a lost bus or a signal, not its duration: the others stop too
                    continue
            if p.sentinel in objs and i not in results and not c.poll():
                p.join(1.0)
                died[i] = p.exitcode
                print(
                    f"ieha-emu: error: worker {i} ({_describe(subs[i])}) died (exit {p.exitcode}); "
                    "stopping the others",
                    file=log,
                    flush=True,
                )
                stop.set()
    return results, died


def _join(procs: list) -> None:
    for p in procs:
        p.join(10.0)
        if p.is_alive():
            p.kill()
            p.join(2.0)


_TIMING = ("lateness_us", "period_error_us", "compute_us", "tx_lateness_us")


def merge_summaries(
    cfg: RunConfig,
    subs: list[RunConfig],
    results: dict[int, tuple[int, dict, str | None]],
    died: dict[int, int | None],
) -> dict[str, Any]:
    """One summary of a multi-process run: the per-bus entries of every worker (each with its worker),
    counts summed over workers, timing figures the worst worker's per percentile, and ``workers``."""
    sums = [results[i][1] for i in sorted(results)]
    buses: list[dict[str, Any]] = []
    workers = []
    for i, sub in enumerate(subs):
        if i in results:
            s = results[i][1]
            for b in s["buses"]:
                buses.append({**b, "worker": i})
            workers.append(
                {
                    "worker": i,
                    "pid": s.get("pid"),
                    "buses": [b.describe() for b in sub.buses or []],
                    "nodes": s["nodes"],
                    "ticks": s["ticks"],
                    "slots": s["slots"],
                    "overruns": s["overruns"],
                    "first_deadline_ns": s.get("first_deadline_ns"),
                    "exit_code": results[i][0],
                    "error": results[i][2],
                    **{k: s[k] for k in _TIMING},
                }
            )
        else:
            for b in sub.buses or []:
                buses.append({"bus": b.as_dict(), "nodes": b.nodes, "worker": i, "died": True})
            workers.append(
                {"worker": i, "buses": [b.describe() for b in sub.buses or []], "died": True,
                 "exit_code": died.get(i)}
            )  # fmt: skip
    rej: dict[str, int] = {}
    for s in sums:
        for k, v in s["e2e_rejections"].items():
            rej[k] = rej.get(k, 0) + v
    out: dict[str, Any] = {
        "mode": cfg.mode,
        "rate_hz": cfg.rate,
        "seed": cfg.seed,
        "nodes": sorted(n for s in sums for n in s["nodes"]),
        "workers": workers,
        "started_unix": min((s["started_unix"] for s in sums), default=None),
        "elapsed_s": max((s["elapsed_s"] for s in sums), default=0.0),
        "ticks": max((s["ticks"] for s in sums), default=0),
        "slots": max((s["slots"] for s in sums), default=0),
        "overruns": sum(s["overruns"] for s in sums),
        "rt_throttled": sum(s["rt_throttled"] for s in sums),
        "stop_latency_ms": max(
            (s["stop_latency_ms"] for s in sums if s["stop_latency_ms"] is not None), default=None
        ),
        "tx_phase_us": sums[0]["tx_phase_us"] if sums else None,
        "tx_phase_missed": sum(s["tx_phase_missed"] for s in sums),
        "frames_in": sum(s["frames_in"] for s in sums),
        "frames_out": sum(s["frames_out"] for s in sums),
        "e2e_rejections": rej,
        "buses": buses,
        "faults": sums[0]["faults"] if sums else [],
        "rt": {str(i): s["rt"] for i, s in zip(sorted(results), sums, strict=True) if s["rt"]},
        "pid": os.getpid(),
        "died_workers": sorted(died),
    }
    for key in _TIMING:
        out[key] = _worst([s[key] for s in sums])
    return out


def _worst(hists: list[dict[str, Any]]) -> dict[str, Any]:
    """Per percentile the worst worker's value; ``n`` summed; ``mean`` weighted by n."""
    hists = [h for h in hists if h and h.get("n")]
    if not hists:
        return {"p50": None, "p99": None, "p99.9": None, "max": None, "mean": None, "n": 0}
    n = sum(h["n"] for h in hists)
    out = {k: max(h[k] for h in hists) for k in ("p50", "p99", "p99.9", "max")}
    out["mean"] = sum(h["mean"] * h["n"] for h in hists) / n
    out["n"] = n
    out["of"] = "worst worker per percentile"
    return out
