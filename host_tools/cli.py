"""``ieha-ctl``: the robot side of Virtual IEHA — joint controller, record/replay/verify, jitter, plots, fits.

Exit codes (for CI): 0 ok; 1 a check failed (verify mismatch, tracking threshold, device FAULT, no answer);
2 usage or input error (bad option, missing/truncated/foreign trace, bus that cannot be opened). Every
error is one line on stderr, never a traceback. ``--json`` prints one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any

from dbc import cli_types, transport
from dbc.errors import BusError, IEHAError, UsageError

from . import cli_checks
from .identify import command as identify_command
from .replay import FILTER_EXAMPLE
from .study import cli as study_cli  # ieha-ctl study: its parser and command are in host_tools/study/cli.py

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
EXIT_BUS = EXIT_USAGE  # a bus that cannot be chosen or opened: for the robot side, part of its input
# UsageError (bad argument or input file: one line, exit 2) is the family's (dbc.errors), importable here.


class CheckFailed(IEHAError):
    """A check the user asked for did not pass: one line, exit 1."""


_Parser = cli_types.OneLineParser


_pos_float = cli_types.positive_float
_nonneg_float = cli_types.nonneg_float
_pos_int = cli_types.positive_int
_nonneg_int = cli_types.nonneg_int
parse_nodes = cli_types.nodes


def _progress_default() -> bool:
    return sys.stderr.isatty()


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="ieha-ctl",
        description="Virtual IEHA host tools: the robot's joint controller, trace "
        "recording/replay/regression, timing-jitter studies, plots and parameter identification.",
    )
    sub = p.add_subparsers(
        dest="command", metavar="{track,record,replay,verify,jitter,plot,identify}", parser_class=_Parser
    )
    sub.required = True

    t = sub.add_parser("track", help="closed-loop position control of one or more nodes")
    transport.add_bus_arguments(t)
    t.add_argument(
        "--node",
        "--nodes",
        dest="nodes",
        type=parse_nodes,
        default=[1],
        help="node IDs: 1, 1-4 or 1,3 (default 1)",
    )
    t.add_argument(
        "--trajectory",
        action="append",
        default=[],
        metavar="[NODE=]SPEC",
        help="step:AMP[:T0] ramp:RATE sine:AMP:FREQ chirp:AMP:F0:F1[:T] trapezoid:DIST:VMAX:AMAX"
        "[:DWELL] file:PATH.csv hold (SI: m, m/s, Hz, s). Once for all nodes, once per node "
        "in order, or NODE=SPEC. Default step:0.005",
    )
    t.add_argument("--duration", type=_pos_float, default=5.0, help="seconds of control (default 5)")
    t.add_argument("--rate", type=_pos_float, default=1000.0, help="control rate in Hz (default 1000)")
    t.add_argument(
        "--sync",
        action="store_true",
        help="be the time master: SYNC, command, wait for feedback "
        "(use with ieha-emu --mode lockstep: deterministic, faster than real time)",
    )
    t.add_argument("--log", metavar="FILE", help="write every frame sent and received to a trace file")
    t.add_argument(
        "--absolute",
        action="store_true",
        help="trajectory positions are absolute (m over the stroke), not offsets from the start",
    )
    g = t.add_argument_group("controller (SI; see docs/host_tools.md)")
    g.add_argument("--kp", type=_nonneg_float, default=30.0, help="position gain k_p [1/s] (default 30)")
    g.add_argument("--ki", type=_nonneg_float, default=150.0, help="integral gain k_i [1/s²] (default 150)")
    g.add_argument("--kd", type=_nonneg_float, default=0.0, help="velocity-error gain k_d [-] (default 0)")
    g.add_argument("--kff", type=_nonneg_float, default=1.0, help="velocity feed-forward gain (default 1)")
    g.add_argument("--flow-gain", type=_pos_float, help="K_q = 2 N S_p n / S_c [1/s] (default from App. I)")
    g.add_argument("--x-max", type=_pos_float, help="limit of |X*| [m] (default E_max = 0.25e-3)")
    t.add_argument(
        "--timeout",
        type=_pos_float,
        help="seconds to wait for every node to answer and leave BOOT before giving up "
        "(default track.CONNECT_TIMEOUT, 30)",
    )
    t.add_argument(
        "--feedback-timeout",
        type=_pos_float,
        help="--sync: seconds to wait for a tick's feedback before counting it missed "
        "(default track.SYNC_FEEDBACK_TIMEOUT, 2: a lost SYNC, not a slow machine)",
    )
    t.add_argument("--no-reset", action="store_true", help="do not reset a device found in FAULT; fail")
    t.add_argument("--e2e-max-delta", type=_pos_int, default=3, help="accepted Feedback counter advance (3)")
    t.add_argument(
        "--allow-saturation",
        action="store_true",
        help="run a trajectory beyond the stroke or the actuator's top speed (K_q · X_max) anyway",
    )
    t.add_argument("--max-rms", type=_pos_float, metavar="M", help="exit 1 if the RMS error exceeds M metres")
    t.add_argument(
        "--max-error", type=_pos_float, metavar="M", help="exit 1 if the max error exceeds M metres"
    )
    t.add_argument(
        "--max-missed", type=_nonneg_int, metavar="N", help="exit 1 if more than N feedbacks missed"
    )
    _common(t)

    r = sub.add_parser("record", help="record every frame on the bus to a trace file")
    transport.add_bus_arguments(r)
    r.add_argument(
        "-o",
        "--output",
        required=True,
        metavar="FILE",
        help="trace file: .asc .blf .log (candump) .csv .trc .db, .mf4 with asammdf",
    )
    r.add_argument("--duration", type=_pos_float, help="stop after S seconds (default: until SIGINT/SIGTERM)")
    r.add_argument("--max-frames", type=_pos_int, help="stop after N frames")
    r.add_argument("--idle-timeout", type=_pos_float, help="stop after S seconds without a frame")
    _common(r)

    rp = sub.add_parser("replay", help="send a trace's frames again on an absolute schedule")
    rp.add_argument("file", metavar="FILE")
    transport.add_bus_arguments(rp)
    rp.add_argument("--speed", type=_pos_float, default=1.0, help="time scale (2 = twice as fast)")
    rp.add_argument("--loop", type=_pos_int, default=1, metavar="N", help="play the trace N times")
    rp.add_argument("--filter", metavar="IDS", help=f"only these IDs: {FILTER_EXAMPLE},Feedback_N01,...")
    rp.add_argument(
        "--only-commands",
        action="store_true",
        help="only what the robot side sends (SYNC, Command, ParamRequest)",
    )
    rp.add_argument(
        "--refresh-e2e",
        action="store_true",
        help="re-encode Command alive counters and CRCs (keeps a --loop acceptable)",
    )
    _common(rp)

    v = sub.add_parser(
        "verify", help="closed-loop regression: replay commands into the model, compare feedback"
    )
    v.add_argument("file", metavar="FILE")
    v.add_argument("--params", metavar="FILE.toml", help="plant parameters of the model (IEHAParams TOML)")
    v.add_argument("--firmware-params", metavar="FILE.toml", help="firmware parameters (FirmwareParams TOML)")
    v.add_argument("--seed", type=_nonneg_int, help="sensor-noise seed (default: the trace header's, else 0)")
    v.add_argument(
        "--tol",
        action="append",
        default=[],
        metavar="SIGNAL=VALUE",
        help="tolerance in SI for one signal (e.g. Position=1e-5); default 0 = bit-exact",
    )
    v.add_argument("--out", metavar="FILE", help="also write the frames the model produced to a trace")
    _common(v)

    j = sub.add_parser("jitter", help="period, lateness, latency, gaps and bus load of a trace")
    j.add_argument("file", metavar="FILE")
    j.add_argument("--plot", metavar="OUT.png", help="period histogram, latency CDF, bus-load timeline")
    j.add_argument(
        "-b",
        "--bitrate",
        type=cli_types.bit_rate,
        help=f"nominal bitrate for bus load (default: header, else {transport.DEFAULT_BITRATE})",
    )
    j.add_argument(
        "--data-bitrate",
        type=cli_types.data_bit_rate,
        help=f"CAN FD data bitrate (default: header, else {transport.DEFAULT_DATA_BITRATE})",
    )
    j.add_argument(
        "--deadline",
        type=_pos_float,
        default=0.5,
        metavar="FRACTION",
        help="a frame later than FRACTION of its period is a deadline miss (default 0.5)",
    )
    j.add_argument(
        "--latency-deadline",
        type=_pos_float,
        metavar="S",
        help="count command->feedback latencies above S seconds",
    )
    j.add_argument("--window", type=_pos_float, default=0.01, help="bus-load window in s (default 0.01)")
    _common(j)

    pl = sub.add_parser("plot", help="decoded signals against time (the paper's Figs. 6-10 from a trace)")
    pl.add_argument("file", metavar="FILE")
    pl.add_argument("-o", "--output", required=True, metavar="OUT.png")
    pl.add_argument("--node", type=_pos_int, help="node to plot (default: the lowest in the trace)")
    pl.add_argument(
        "--signals",
        nargs="+",
        metavar="SIGNAL",
        help="signals to plot (default: setpoint X*, SpoolPosition X and Eccentricity E, "
        "PressureB-PressureA, Velocity, Position)",
    )
    pl.add_argument("--start", type=_nonneg_float, help="start of the window [s from trace start]")
    pl.add_argument("--end", type=_pos_float, help="end of the window [s from trace start]")
    pl.add_argument(
        "--reference",
        action="append",
        metavar="TRAJECTORY",
        help="Y* of each run of SPOOL_POSITION commands, in order (a track --trajectory spec; "
        "default: the one a track --log header records)",
    )
    _common(pl)

    identify_command.add_parser(sub, _common)
    study_cli.add_subparser(sub, _common)
    return p


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--json", action="store_true", help="print the result as one JSON object on stdout")
    p.add_argument("--progress", dest="progress", action="store_true", default=None, help="progress bar")
    p.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")
    p.add_argument("-q", "--quiet", action="store_true", help="no informational lines on stderr")


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def emit(args: argparse.Namespace, result: dict[str, Any], text: str) -> None:
    if args.json:
        print(json.dumps(_clean(result), default=_json_default, sort_keys=True))
    else:
        print(text)


def _clean(o: Any) -> Any:
    """JSON has no NaN: turn non-finite floats into None."""
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items() if not str(k).startswith("_")}
    if isinstance(o, list | tuple):
        return [_clean(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o


def info(args: argparse.Namespace, line: str) -> None:
    if not getattr(args, "quiet", False):
        print(line, file=sys.stderr, flush=True)


def _open_bus(args: argparse.Namespace, rcvbuf: int | None = None):
    """The bus of the options, opened (a BusError: one line, exit 2 from main)."""
    spec = transport.resolve_args(args)
    if spec.network_warning:  # the first line of output, even with -q
        print(f"ieha-ctl {args.command}: {spec.network_warning}", file=sys.stderr, flush=True)
    bus = transport.open_bus(spec, rcvbuf=rcvbuf)
    info(args, f"bus: {spec.describe()} ({spec.reason})")
    return spec, bus


class _Stop:
    """SIGINT/SIGTERM set an event instead of raising, so loops end cleanly and files get closed."""

    def __init__(self) -> None:
        self.event = threading.Event()
        self.old: dict[int, Any] = {}

    def __enter__(self) -> threading.Event:
        for s in (signal.SIGINT, signal.SIGTERM):
            self.old[s] = signal.signal(s, lambda *_: self.event.set())
        return self.event

    def __exit__(self, *exc: object) -> None:
        for s, h in self.old.items():
            signal.signal(s, h)


# ----------------------------------------------------------------------------------------------- commands
def cmd_track(args: argparse.Namespace) -> int:
    from . import track, trajectories
    from .controller import Gains
    from .traces import BackgroundWriter, TraceError, TraceHeader, TraceWriter

    try:
        trajs = trajectories.per_node(args.nodes, args.trajectory or ["step:0.005"], args.duration)
        kw: dict[str, Any] = {"kp": args.kp, "ki": args.ki, "kd": args.kd, "kff": args.kff}
        if args.flow_gain:
            kw["flow_gain"] = args.flow_gain
        if args.x_max:
            kw["x_max"] = args.x_max
        gains = Gains(**kw)
        cli_checks.trajectories_feasible(trajs, args, gains.flow_gain * gains.x_max)
    except (trajectories.TrajectoryError, ValueError) as e:
        raise UsageError(str(e)) from None
    from .record import RCVBUF

    spec, bus = _open_bus(args, rcvbuf=RCVBUF)  # a stalled loop must not lose feedback in the socket
    cfg = track.TrackConfig(
        nodes=args.nodes,
        trajectories=trajs,
        duration=args.duration,
        rate=args.rate,
        sync=args.sync,
        gains=gains,
        absolute=args.absolute,
        connect_timeout=args.timeout or track.CONNECT_TIMEOUT,
        feedback_timeout=args.feedback_timeout or track.SYNC_FEEDBACK_TIMEOUT,
        reset_faults=not args.no_reset,
        fd=spec.fd,
        e2e_max_delta=args.e2e_max_delta,
        progress=_progress_default() if args.progress is None else args.progress,
        on_wait=lambda line: info(args, f"ieha-ctl track: {line}"),
        rx_filter=not args.log,  # a --log keeps everything on the bus; else only what the loop consumes
    )
    log = None
    try:
        if args.log:
            try:
                header = TraceHeader.new(
                    spec.as_dict(),
                    spec.fd,
                    tool="ieha-ctl track",
                    mode="sync" if args.sync else "free-running",
                    nodes=args.nodes,
                    trajectories={str(n): t.spec for n, t in trajs.items()},
                )
                log = BackgroundWriter(TraceWriter(args.log, header))
            except TraceError as e:
                raise UsageError(str(e)) from None
        try:
            result = track.run(bus, cfg, spec.describe(), log)
        except track.TrackError as e:
            if e.result is not None and args.json:
                print(json.dumps(_clean({**e.result, "error": str(e)}), default=_json_default))
            raise CheckFailed(str(e)) from None
        except KeyboardInterrupt:
            raise CheckFailed("interrupted") from None
    finally:
        if log is not None:
            n = log.close()
            info(args, f"log: {n} frames written to {args.log}")
        bus.shutdown()
    failed = []
    if args.max_rms is not None and not result["rms_error_m"] <= args.max_rms:
        failed.append(f"rms error {result['rms_error_m']:.3g} m > {args.max_rms:g} m")
    if args.max_error is not None and not result["max_error_m"] <= args.max_error:
        failed.append(f"max error {result['max_error_m']:.3g} m > {args.max_error:g} m")
    if args.max_missed is not None and result["missed_feedback"] > args.max_missed:
        failed.append(f"missed feedback {result['missed_feedback']} > {args.max_missed}")
    result["checks_failed"] = failed
    emit(args, result, track.format_result(result))
    if failed:
        raise CheckFailed("; ".join(failed))
    return EXIT_OK


def cmd_record(args: argparse.Namespace) -> int:
    from . import record
    from .traces import TraceHeader

    spec, bus = _open_bus(args, rcvbuf=record.RCVBUF)
    try:
        header = TraceHeader.new(spec.as_dict(), spec.fd)
        with _Stop() as stop:  # a file that cannot be written: TraceError, a UsageError (exit 2)
            result = record.record(
                bus,
                args.output,
                header,
                duration=args.duration,
                max_frames=args.max_frames,
                stop=stop,
                idle_timeout=args.idle_timeout,
                progress=bool(args.progress),
                on_start=lambda: info(args, f"recording to {args.output} (Ctrl-C to stop)"),
            )
    finally:
        bus.shutdown()
    emit(args, result, record.format_result(result))
    return EXIT_OK


def _load_trace(path: str):
    from .traces import load

    trace = load(path)  # TraceError: a UsageError, one line naming the file
    for w in trace.warnings:  # a killed recording: readable up to its last flush, and said so
        print(w, file=sys.stderr)
    return trace


def cmd_replay(args: argparse.Namespace) -> int:
    from . import replay

    trace = _load_trace(args.file)
    ids = replay.parse_filter(args.filter) if args.filter else None  # FilterError: a UsageError
    frames = replay.select(trace.frames, ids, args.only_commands)
    if not frames:
        raise UsageError(f"{args.file}: the filter selects no frames")
    spec, bus = _open_bus(args)
    progress = _progress_default() if args.progress is None else args.progress
    try:
        with _Stop():
            result = replay.replay(
                bus,
                frames,
                speed=args.speed,
                loops=args.loop,
                refresh_e2e=args.refresh_e2e,
                fd=spec.fd,
                progress=progress,
            )
    finally:
        bus.shutdown()
    emit(args, result, replay.format_result(result))
    return EXIT_OK


def cmd_verify(args: argparse.Namespace) -> int:
    from . import verify

    trace = _load_trace(args.file)
    tols = cli_checks.tolerances(args.tol)  # checked up front by main(): cannot fail here
    result = verify.verify(  # a trace that cannot be verified: VerifyInputError, a UsageError
        trace,
        params=args.params,
        firmware_params=args.firmware_params,
        seed=args.seed,
        tolerances=tols,
        out=args.out,
        progress=_progress_default() if args.progress is None else args.progress,
    )
    emit(args, result, verify.format_result(result))
    return EXIT_OK if result["match"] else EXIT_FAIL


def cmd_jitter(args: argparse.Namespace) -> int:
    from . import jitter

    trace = _load_trace(args.file)
    try:
        cli_checks.jitter_window(args.window, trace.frames)
    except ValueError as e:
        raise UsageError(str(e)) from None
    bus = (trace.header.bus if trace.header else None) or {}
    bitrate = args.bitrate or bus.get("bitrate") or transport.DEFAULT_BITRATE
    data_bitrate = args.data_bitrate or bus.get("data_bitrate") or transport.DEFAULT_DATA_BITRATE
    result = jitter.analyse(
        trace.frames,
        bitrate=float(bitrate),
        data_bitrate=float(data_bitrate),
        deadline_frac=args.deadline,
        latency_deadline=args.latency_deadline,
        window=args.window,
    )
    result["trace"] = str(args.file)
    if args.plot:
        out = jitter.plot(result, trace.frames, args.plot)
        result["plot"] = str(out)
        info(args, f"plot: {out}")
    emit(args, result, jitter.format_report(result))
    return EXIT_OK


def cmd_plot(args: argparse.Namespace) -> int:
    from . import plot

    trace = _load_trace(args.file)
    try:
        cli_checks.plot_window(args.start, sorted(trace.frames, key=lambda m: m.timestamp))
    except ValueError as e:
        raise UsageError(str(e)) from None
    result = plot.plot_trace(  # PlotError: a UsageError
        trace,
        args.output,
        node=args.node,
        signals=args.signals,
        start=args.start,
        end=args.end,
        references=args.reference,
    )
    emit(args, result, f"plot: {result['output']} (node {result['node']}, {', '.join(result['signals'])})")
    return EXIT_OK


def cmd_identify(args: argparse.Namespace) -> int:
    return identify_command.run(args)


COMMANDS = {
    "track": cmd_track,
    "record": cmd_record,
    "replay": cmd_replay,
    "verify": cmd_verify,
    "jitter": cmd_jitter,
    "plot": cmd_plot,
    "identify": cmd_identify,
}
COMMANDS["study"] = study_cli.cmd_study


def main(argv: Sequence[str] | None = None) -> int:
    """Parse, check, run; the exception family (dbc.errors) becomes one line and its exit code here only."""
    args = build_parser().parse_args(argv)
    try:
        try:
            cli_checks.check(args)  # every argument judged before a bus, a trace or a model is touched
        except ValueError as e:
            raise UsageError(str(e).splitlines()[0]) from None
        return COMMANDS[args.command](args)
    except UsageError as e:  # bad input: an option, a trace, a filter, a study file (TraceError, ...)
        print(f"ieha-ctl {args.command}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except BusError as e:  # a bus that cannot be chosen or opened
        print(f"ieha-ctl {args.command}: error: {e}", file=sys.stderr)
        return EXIT_BUS
    except CheckFailed as e:
        print(f"ieha-ctl {args.command}: FAILED: {e}", file=sys.stderr)
        return EXIT_FAIL
    except IEHAError as e:  # any other failure the project raises on purpose
        print(f"ieha-ctl {args.command}: error: {e}", file=sys.stderr)
        return EXIT_FAIL
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:  # `ieha-ctl verify --json | head`: the reader left; not our error
        import os

        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())  # so the interpreter's final flush does not raise again
        return 141


if __name__ == "__main__":
    sys.exit(main())
