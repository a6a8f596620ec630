"""Up-front checks of ``ieha-ctl`` arguments: everything that can be judged before a bus is opened, a trace
read or a model run, so that bad input is one line and exit 2, never a traceback or a wasted run.

:func:`check` runs on the parsed arguments of every command; the few checks that need the trace
(:func:`jitter_window`) or the parsed trajectories (:func:`trajectories_feasible`) are called by the
command itself. Every check raises ``ValueError`` with the one-line message.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

from dbc import cli_types
from dbc.e2e import COUNTER_MODULO

from . import protocol

#: the Feedback counter check accepts an advance of 1..N; N = 15 would accept a frame repeated one behind
MAX_E2E_DELTA = COUNTER_MODULO - 2
#: control and replay rates a host loop can honour (the device ticks at 1 kHz)
RATE_RANGE_HZ = (1.0, 10_000.0)
#: bus-load window of ``jitter``: at least 100 µs (a tenth of a tick), at most 10⁷ bins over the trace
MIN_WINDOW_S = 1e-4
MAX_WINDOW_BINS = 10_000_000
MAX_WINDOW_S = 60.0


def check(args: argparse.Namespace) -> None:
    """The checks of ``args.command`` (ValueError with one line)."""
    _CHECKS.get(args.command, lambda _a: None)(args)


def _track(a: argparse.Namespace) -> None:
    _rate(a.rate, "--rate")
    if not 1 <= a.e2e_max_delta <= MAX_E2E_DELTA:
        raise ValueError(
            f"--e2e-max-delta {a.e2e_max_delta}: must be 1..{MAX_E2E_DELTA} (a 4-bit alive counter: "
            f"{MAX_E2E_DELTA + 1} would accept a frame repeated one behind)"
        )
    if a.log:
        cli_types.check_output(a.log, cli_types.TRACE_SUFFIXES, "--log")
    if a.x_max is not None and a.x_max > 1e-2:
        raise ValueError(f"--x-max {a.x_max:g} m: a spool setpoint limit beyond 10 mm is no IEHA's")


def _record(a: argparse.Namespace) -> None:
    cli_types.check_output(a.output, cli_types.TRACE_SUFFIXES, "-o/--output")


def _replay(a: argparse.Namespace) -> None:
    if not 1e-3 <= a.speed <= 1e3:
        raise ValueError(f"--speed {a.speed:g}: must be 0.001..1000 (time scale of the trace)")


def _verify(a: argparse.Namespace) -> None:
    from emulator import run

    params = run.load_params(a.params)  # ValueError names the file and the parameter
    fw = run.load_firmware_params(a.firmware_params)
    if fw is not None:
        run.check_firmware_params(fw, params, [1])
    tolerances(a.tol)
    if a.out:
        cli_types.check_output(a.out, cli_types.TRACE_SUFFIXES, "--out")


def _jitter(a: argparse.Namespace) -> None:
    if a.plot:
        cli_types.check_output(a.plot, cli_types.IMAGE_SUFFIXES, "--plot")
    if not 0 < a.deadline <= 1:
        raise ValueError(f"--deadline {a.deadline:g}: a fraction of the period, 0 < FRACTION <= 1")
    if a.latency_deadline is not None and a.latency_deadline > 10:
        raise ValueError(f"--latency-deadline {a.latency_deadline:g} s: at most 10 s")
    if not MIN_WINDOW_S <= a.window <= MAX_WINDOW_S:
        raise ValueError(
            f"--window {a.window:g} s: the bus-load window must be {MIN_WINDOW_S:g}..{MAX_WINDOW_S:g} s"
        )


def jitter_window(window: float, frames: list[Any]) -> None:
    """The bus-load histogram has span/window bins: refuse a window that would need more than 10⁷."""
    if len(frames) < 2:
        return
    span = float(frames[-1].timestamp) - float(frames[0].timestamp)
    if math.isfinite(span) and span / window > MAX_WINDOW_BINS:
        raise ValueError(
            f"--window {window:g} s: {span / window:.3g} windows over the {span:g} s trace "
            f"(at most {MAX_WINDOW_BINS:g}; use a window >= {span / MAX_WINDOW_BINS:.3g} s)"
        )


def _plot(a: argparse.Namespace) -> None:
    cli_types.check_output(a.output, cli_types.IMAGE_SUFFIXES, "-o/--output")
    _node(a.node)
    if a.start is not None and a.end is not None and not a.start < a.end:
        raise ValueError(f"--start {a.start:g} s must be before --end {a.end:g} s")
    if a.signals and len(set(a.signals)) != len(a.signals):
        raise ValueError(f"--signals {' '.join(a.signals)}: a signal is named twice")


def plot_window(start: float | None, frames: list[Any]) -> None:
    """A ``--start`` after the trace's end would plot nothing."""
    if start is None or len(frames) < 2:
        return
    span = float(frames[-1].timestamp) - float(frames[0].timestamp)
    if start >= span:
        raise ValueError(f"--start {start:g} s is after the end of the trace ({span:.3g} s long)")


def _identify(a: argparse.Namespace) -> None:
    from emulator import run

    _node(a.node)
    names = [n.strip() for n in a.params.split(",")]
    if not all(names):
        raise ValueError(f"--params {a.params!r}: empty name in the list")
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"--params {a.params!r}: {dup[0]} is named twice")
    if a.start:
        run.load_params(a.start)
    if a.max_nfev > 10_000:
        raise ValueError(f"--max-nfev {a.max_nfev}: at most 10000 iterations")
    if a.out:
        cli_types.check_output(a.out, (".toml",), "--out")


def _node(node: int | None) -> None:
    if node is not None and not 1 <= node <= protocol.MAX_NODE:
        raise ValueError(f"--node {node}: node IDs are 1..{protocol.MAX_NODE}")


def _rate(rate: float, name: str) -> None:
    lo, hi = RATE_RANGE_HZ
    if not lo <= rate <= hi:
        raise ValueError(f"{name} {rate:g} Hz: must be {lo:g}..{hi:g} Hz")


def tolerances(items: list[str]) -> dict[str, float]:
    """``--tol SIGNAL=VALUE`` -> {signal: tolerance}; the signal must be one the devices send, the value
    finite and >= 0 (SI)."""
    known = device_signals()
    out: dict[str, float] = {}
    for t in items:
        name, sep, val = t.partition("=")
        name = name.strip()
        try:
            if not sep:
                raise ValueError
            v = float(val)
        except ValueError:
            raise ValueError(f"--tol {t!r}: expected SIGNAL=VALUE (SI)") from None
        if not (math.isfinite(v) and v >= 0):
            raise ValueError(f"--tol {t!r}: the tolerance must be a finite number >= 0 (SI)")
        if name not in known:
            raise ValueError(f"--tol {t!r}: {name!r} is no signal the devices send (e.g. Position, Velocity)")
        if name in out:
            raise ValueError(f"--tol {t!r}: {name} is given twice")
        out[name] = v
    return out


def device_signals() -> set[str]:
    """Names of the signals in the device-sent messages of both DBC profiles."""
    from dbc.codec import Codec

    names: set[str] = set()
    for fd in (False, True):
        for info in Codec(fd=fd).messages():
            if info.function in protocol.HOST_FUNCTIONS:
                continue
            names.update(s.name for s in info.cantools.signals)
    return names


def trajectories_feasible(trajs: dict[int, Any], args: argparse.Namespace, v_max: float) -> None:
    """Each node's trajectory within the stroke (the DBC's Position range) and ``v_max`` [m/s], unless
    ``--allow-saturation``."""
    from .trajectories import check_feasible

    if args.allow_saturation:
        return
    stroke = position_range_m()
    for traj in trajs.values():
        check_feasible(traj, args.duration, stroke, v_max, absolute=args.absolute, rate=args.rate)


def position_range_m() -> float:
    """The stroke the protocol can report: the top of Feedback.Position, in m."""
    from dbc.codec import Codec

    sig = Codec().message("Feedback", 1).cantools.get_signal_by_name("Position")
    return float(sig.maximum) * 1e-3  # mm on the wire


_CHECKS: dict[str, Callable[[argparse.Namespace], None]] = {
    "track": _track,
    "record": _record,
    "replay": _replay,
    "verify": _verify,
    "jitter": _jitter,
    "plot": _plot,
    "identify": _identify,
}
