"""``Emulator(process=True)``: the run in one ``ieha-emu run`` subprocess — one bus, or a robot's buses.

Why the command line: the API starts exactly what ``ieha-emu run -i … --bus … --bus … --workers N`` starts
(:mod:`emulator.workers`: one process per group of buses, all on the same ``CLOCK_MONOTONIC`` deadlines),
so both go through one set of checks, one merged summary and one set of exit codes. The layout is checked
here before anything starts (:func:`bus_layout`: a ValueError naming the bad bus); what only opening a bus
can tell (:class:`BusError`) comes from :meth:`ProcessRun.start`, which waits until the run reports ready,
i.e. before its first tick. The child's stderr goes to a file (a pipe nobody drains could block a long run)
and its ``error:`` lines become the exceptions' messages, so a worker that dies is named by its buses.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from dbc import transport as _shared
from dbc.errors import BusError, UsageError, one_line

from .buses import BusSpec, parse_bus_spec, resolve
from .workers import READY_MARK, READY_TIMEOUT_S, WorkerError

_SPEC_KEYS = ("interface", "channel", "bitrate", "data_bitrate", "fd", "nodes", "kwargs")
STOP_TIMEOUT_S = 30.0  # SIGTERM to exit: every worker stops its loop and sends its summary (10 s join each)


def _label(i: int, entry: Any) -> str:
    if isinstance(entry, _shared.BusSpec):
        return f"buses[{i}] ({entry.describe()})"
    if isinstance(entry, dict):
        return f"buses[{i}] ({', '.join(f'{k}={v}' for k, v in entry.items())})"
    return f"buses[{i}] ({entry!r})"


def bus_layout(
    buses: Sequence[str | dict | BusSpec],
    nodes_per_bus: int | None = None,
    *,
    fd: bool = False,
    allow_network: bool = False,
) -> list[BusSpec]:
    """The buses of a multi-bus run, each with its nodes; :class:`UsageError` (a ValueError) naming the bus.

    An entry is a ``--bus`` text (``"interface=udp_multicast,channel=ff01::1:2,port=45000,nodes=1;2"``), a
    dict of the same keys (``kwargs`` or any other key: ``can.Bus`` keyword arguments), or a
    :class:`emulator.buses.BusSpec`. ``nodes_per_bus=k`` gives a bus that names no nodes the next k IDs in
    order (bus i: i·k+1 … i·k+k); every node is on one bus only.
    """
    if isinstance(buses, str | dict | _shared.BusSpec) or not buses:
        raise UsageError("buses must be a non-empty list of bus specs (--bus text, dict or BusSpec)")
    if nodes_per_bus is not None and (
        isinstance(nodes_per_bus, bool) or not isinstance(nodes_per_bus, int) or nodes_per_bus < 1
    ):
        raise UsageError(f"nodes_per_bus must be an integer >= 1, got {nodes_per_bus!r}")
    out: list[BusSpec] = []
    owner: dict[int, int] = {}
    for i, entry in enumerate(buses):
        label = _label(i, entry)
        try:
            spec = _one_bus(entry, fd=fd, allow_network=allow_network)
        except (ValueError, BusError, TypeError) as e:
            raise UsageError(f"{label}: {one_line(e)}") from None
        if spec.nodes is None:
            if nodes_per_bus is None:
                raise UsageError(f"{label}: needs nodes (e.g. nodes=1;2), or give nodes_per_bus")
            spec.nodes = list(range(i * nodes_per_bus + 1, (i + 1) * nodes_per_bus + 1))
        bad = [n for n in spec.nodes if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 16]
        if bad or not spec.nodes or len(set(spec.nodes)) != len(spec.nodes):
            raise UsageError(f"{label}: nodes {spec.nodes}: node IDs must be distinct integers 1..16")
        for n in spec.nodes:
            if n in owner:
                raise UsageError(f"{label}: node {n} is also on buses[{owner[n]}]")
            owner[n] = i
        for k, v in spec.kwargs.items():
            if any(c in str(v) for c in ",="):
                raise UsageError(f"{label}: {k}={v!r} cannot be passed on the command line (',' or '=')")
        if any(c in str(spec.channel) for c in ",="):
            raise UsageError(f"{label}: channel {spec.channel!r} cannot be passed on the command line")
        out.append(spec)
    return out


def _one_bus(entry: Any, *, fd: bool, allow_network: bool) -> BusSpec:
    if isinstance(entry, BusSpec):
        return replace(entry, nodes=sorted(entry.nodes) if entry.nodes is not None else None)
    if isinstance(entry, _shared.BusSpec):  # dbc.transport's, without nodes: nodes_per_bus gives them
        return BusSpec(**vars(entry))
    if isinstance(entry, str):
        d = parse_bus_spec(entry)
    elif isinstance(entry, dict):
        d = {k: v for k, v in entry.items() if k in _SPEC_KEYS}
        extra = {k: v for k, v in entry.items() if k not in _SPEC_KEYS}
        d["kwargs"] = {**dict(entry.get("kwargs") or {}), **extra}
        if "nodes" in d:
            nodes = d["nodes"]
            d["nodes"] = [nodes] if isinstance(nodes, int) else list(nodes)
    else:
        raise UsageError(f"a bus is a --bus text, a dict or a BusSpec, got {type(entry).__name__}")
    nodes = d.pop("nodes", None)
    spec = resolve(
        interface=d.get("interface"),
        channel=d.get("channel"),
        bitrate=d.get("bitrate"),
        fd=d.get("fd", fd),
        data_bitrate=d.get("data_bitrate"),
        kwargs=d["kwargs"],
        nodes=sorted(nodes) if nodes is not None else None,
        allow_network=allow_network,
    )
    spec.reason = "given in buses="
    return spec


def bus_option(spec: BusSpec) -> str:
    """The ``--bus`` text of ``spec`` (its nodes, bit rates and FD made explicit)."""
    parts = [f"interface={spec.interface}", f"channel={spec.channel}", f"bitrate={spec.bitrate}"]
    parts.append(f"fd={1 if spec.fd else 0}")
    if spec.fd:
        parts.append(f"data_bitrate={spec.data_bitrate}")
    parts += [f"{k}={v}" for k, v in spec.kwargs.items()]
    parts.append("nodes=" + ";".join(map(str, spec.nodes or [])))
    return ",".join(parts)


def command_line(
    specs: list[BusSpec], nodes: list[int], cfg: Any, *, workers: int | str | None, files: dict[str, Any]
) -> list[str]:
    """``python -m emulator run …`` for ``specs`` (the first bus by ``-i -c -b``, the rest by ``--bus``).

    ``cfg`` is the :class:`emulator.run.RunConfig` already validated; ``files``: ``--params``,
    ``--firmware-params`` and ``--faults`` as paths (None: not given)."""
    first = specs[0]
    args = [sys.executable, "-m", "emulator", "run", *first.cli_args()]
    args += ["--nodes", ",".join(map(str, first.nodes or nodes))]
    for spec in specs[1:]:
        args += ["--bus", bus_option(spec)]
    if any(s.network_warning for s in specs[1:]) and "--allow-network" not in args:
        args.append("--allow-network")
    args += ["--mode", cfg.mode, "--rate", repr(cfg.rate), "--seed", str(cfg.seed)]
    args += ["--bus-timeout", repr(cfg.bus_timeout_s), "--margin-us", repr(cfg.margin_us)]
    if cfg.tx_phase_us is not None:
        args += ["--tx-phase-us", repr(cfg.tx_phase_us)]
    if cfg.bus_timing:
        args.append("--bus-timing")
    if cfg.profile != "classic":
        args += ["--profile", cfg.profile]
    if cfg.duration_s:
        args += ["--duration", repr(cfg.duration_s)]
    if workers is not None:
        args += ["--workers", str(workers)]
    for name, val in files.items():
        if val is not None:
            if not isinstance(val, str | Path):
                raise UsageError(f"process=True needs {name} as a file path")
            args += [name, str(val)]
    return args


class ProcessRun:
    """One ``ieha-emu run`` subprocess: start (until ready), check, stop (SIGTERM), its ``--metrics``."""

    def __init__(self, args: list[str]) -> None:
        fd, self.metrics_file = tempfile.mkstemp(prefix="ieha-emu-", suffix=".json")
        os.close(fd)
        fd, self.stderr_file = tempfile.mkstemp(prefix="ieha-emu-", suffix=".err")
        os.close(fd)
        self.args = [*args, "--metrics", self.metrics_file]
        self.proc: subprocess.Popen | None = None
        self.ready = False

    def start(self, timeout: float = READY_TIMEOUT_S + 30.0) -> None:
        """Start and wait until every bus is open (the run's ready line); before any tick, a bus that does
        not open is :class:`BusError`, anything else that ends the run :class:`WorkerError`."""
        with open(self.stderr_file, "w") as err:
            self.proc = subprocess.Popen(
                self.args, stdout=subprocess.DEVNULL, stderr=err, text=True, start_new_session=True
            )
        end = time.monotonic() + timeout
        while not self.ready:
            if READY_MARK in self._stderr():
                self.ready = True
                return
            code = self.proc.poll()
            if code is not None and READY_MARK not in self._stderr():
                msg = self.error_line() or f"ieha-emu run ended before its first tick (exit {code})"
                self._cleanup()
                if code == 2 or "cannot open bus" in msg:
                    raise BusError(msg)
                raise WorkerError(msg, code)
            if time.monotonic() > end:
                self.stop()
                raise WorkerError(f"ieha-emu run not ready within {timeout:g} s", 1)
            time.sleep(0.05)

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc is not None else None

    def _stderr(self) -> str:
        try:
            return Path(self.stderr_file).read_text(errors="replace")
        except OSError:
            return ""

    def error_line(self) -> str | None:
        """The run's first ``error:`` line (one names the bus or the worker and its buses), without prefix."""
        for line in self._stderr().splitlines():
            if line.startswith("ieha-emu: error: "):
                return line[len("ieha-emu: error: ") :]
        return None

    def failure(self) -> WorkerError | None:
        """The error of a run that ended by itself with a non-zero exit code (a worker died, a bus lost)."""
        code = self.proc.poll() if self.proc is not None else None
        if code in (None, 0):
            return None
        return WorkerError(self.error_line() or f"ieha-emu run ended with exit {code}", code)

    def stop(self) -> tuple[dict[str, Any], WorkerError | None]:
        """SIGTERM (every worker stops cleanly), then the merged ``--metrics`` and the run's error if any."""
        p = self.proc
        assert p is not None
        terminated = p.poll() is None
        if terminated:
            p.terminate()
        try:
            p.wait(timeout=STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        error = self.failure()
        if error is not None and terminated and p.returncode == -signal.SIGKILL:
            error = WorkerError(f"ieha-emu run did not stop within {STOP_TIMEOUT_S:g} s (killed)", 1)
        try:
            import json

            summary = json.loads(Path(self.metrics_file).read_text())
        except (OSError, ValueError):
            summary = {"error": self.error_line() or "no metrics written", "exit_code": p.returncode}
        self._cleanup()
        return summary, error

    def _cleanup(self) -> None:
        for f in (self.metrics_file, self.stderr_file):
            Path(f).unlink(missing_ok=True)
