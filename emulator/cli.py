"""``ieha-emu``: host virtual IEHAs on a CAN bus (``run``) or show the whole loop in one command (``demo``).

Bus options follow python-can's own tools (``python -m can.logger``): ``-i -c -b --fd --data-bitrate
--bus-kwargs``; python-can's config file and ``CAN_*`` environment apply when ``-i`` is not given. Every
bad argument or file ends the process with one line on stderr and exit code 2; a bus that cannot be opened
or that stays lost exits 1; a clean run exits 0. Errors are the family of :mod:`dbc.errors`, caught once in
:func:`main`: what the options say (argparse, :func:`_options`) is a ``UsageError``, exit 2.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Sequence

from dbc import cli_types
from dbc.errors import BusError, IEHAError, UsageError, one_line

EXIT_USAGE = 2
EXIT_RUNTIME = 1

_Parser = cli_types.OneLineParser


_positive_float = cli_types.positive_float
_nonneg_float = cli_types.nonneg_float
_nonneg_int = cli_types.nonneg_int
_nodes = cli_types.nodes


def _workers(text: str) -> int | str:
    if text == "auto":
        return text
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be a whole number >= 1 or auto, got {text!r}")
    return n


def add_bus_options(p: argparse.ArgumentParser) -> None:
    """python-can's bus options (shared with ``ieha-ctl``: :mod:`dbc.transport`), the emulator's ``--bus``."""
    from dbc.transport import add_bus_arguments

    g = add_bus_arguments(p)
    g.add_argument(
        "--bus",
        action="append",
        default=[],
        metavar="SPEC",
        help="an additional bus: interface=...,channel=...,nodes=5-8[,bitrate=..][,port=..] "
        "(repeatable; nodes separated by ';' inside a spec)",
    )


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(
        prog="ieha-emu",
        description="Virtual IEHA: CAN-bus emulator of the HYDROiD electro-hydraulic "
        "actuator. 'run' hosts devices on a bus; 'demo' runs emulator + joint controller end to end.",
    )
    sub = p.add_subparsers(dest="command", metavar="{run,demo}", parser_class=_Parser)
    sub.required = True
    r = sub.add_parser("run", help="host virtual IEHAs on a CAN bus")
    add_bus_options(r)
    r.add_argument("--nodes", type=_nodes, default=[1], help="node IDs 1..16: 1-4 or 1,3 (default 1)")
    r.add_argument("--rate", type=_positive_float, default=1000.0, help="tick rate in Hz (default 1000)")
    r.add_argument(
        "--mode",
        choices=("realtime", "lockstep", "fast"),
        default="realtime",
        help="realtime: wall clock; lockstep: one tick per SYNC; fast: simulated clock",
    )
    r.add_argument(
        "--duration",
        type=_positive_float,
        help="stop after S seconds (realtime: of wall clock, slots; lockstep/fast: of device time, ticks)",
    )
    r.add_argument("--params", metavar="FILE.toml", help="plant parameters (IEHAParams TOML)")
    r.add_argument("--firmware-params", metavar="FILE.toml", help="firmware parameters (FirmwareParams TOML)")
    r.add_argument("--seed", type=_nonneg_int, default=0, help="seed of sensor noise and faults (default 0)")
    r.add_argument("--faults", metavar="FILE.toml", help="fault scenario (see docs/emulator.md)")
    r.add_argument(
        "--fault",
        action="append",
        default=[],
        metavar="TYPE[:k=v,...]",
        help="one fault, e.g. drop_feedback:node=1,at_s=1,duration_s=0.5,probability=0.2",
    )
    r.add_argument("--metrics", metavar="FILE.json", help="write the run summary as JSON")
    r.add_argument("--csv", metavar="FILE.csv", help="write per-tick metrics (the last --ring ticks)")
    r.add_argument("--ring", type=_nonneg_int, default=1 << 17, help="per-tick ring size (default 131072)")
    r.add_argument("--rt", action="store_true", help="ask for SCHED_FIFO, mlockall, CPU affinity, frozen GC")
    r.add_argument("--rt-priority", type=int, default=80, help="SCHED_FIFO priority with --rt (default 80)")
    r.add_argument("--cpu", type=int, help="CPU to pin to with --rt (default: the last one)")
    r.add_argument(
        "--margin-us",
        type=_nonneg_float,
        default=None,
        help="sleep until this long before a deadline, then spin (default 200 µs, at most half the period)",
    )
    r.add_argument(
        "--tx-phase-us",
        type=_nonneg_float,
        default=None,
        help="realtime: the frames of a tick leave this long after its deadline, so the compute time's "
        "jitter stays off the wire (default 500, at most half the period; 0 = as soon as computed)",
    )
    r.add_argument(
        "--no-spin", action="store_true", help="sleep all the way (no spin; lower CPU, later wake)"
    )
    r.add_argument(
        "--bus-timing",
        action="store_true",
        help="pace own frames to their wire time at the bitrate, in ID-priority order",
    )
    r.add_argument(
        "--bus-timeout",
        type=_positive_float,
        default=10.0,
        help="exit 1 if a lost bus is not back within S seconds (default 10)",
    )
    r.add_argument(
        "--profile",
        choices=["classic", "canopen"],
        default="classic",
        help="protocol on the parameter/heartbeat/EMCY IDs: classic (ParamRequest, Heartbeat; default) or "
        "canopen (CiA 301 NMT, SDO, heartbeat, EMCY; dbc/ieha_canopen.dbc, .eds)",
    )
    r.add_argument(
        "--workers",
        type=_workers,
        default=None,
        metavar="N|auto",
        help="run the buses in N processes (auto: one per bus, at most one per CPU), all ticking on the "
        "same CLOCK_MONOTONIC deadlines; one merged summary (default: one process)",
    )
    r.add_argument("--json", action="store_true", help="print the summary as one JSON object on stdout")
    r.add_argument("-q", "--quiet", action="store_true", help="no per-run banner, summary only")
    d = sub.add_parser(
        "demo",
        help="emulator + joint controller (ieha-ctl) on the default bus: step and sine, "
        "summary, trace and plots",
    )
    add_bus_options(d)
    d.add_argument("--out", default="out/demo", help="output folder (default out/demo)")
    d.add_argument(
        "--seconds", type=_positive_float, default=2.0, help="length of each trajectory (default 2)"
    )
    d.add_argument("--seed", type=_nonneg_int, default=0)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Parse, run, and turn the exception family into one line and its exit code (the only mapping)."""
    from .workers import WorkerError

    args = build_parser().parse_args(argv)
    who = "ieha-emu" if args.command == "run" else f"ieha-emu {args.command}"
    try:
        if args.command == "run":
            return cmd_run(args)
        from .demo import run_demo

        return run_demo(args)
    except UsageError as e:  # bad input: an option, a file, a bus that cannot be chosen
        print(f"{who}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except WorkerError as e:  # its code: 2 when a worker's bus did not open, else 1
        print(f"{who}: error: {e}", file=sys.stderr, flush=True)
        return e.code
    except IEHAError as e:  # a bus that does not open or stays lost once running (BusError), a demo step
        print(f"{who}: error: {e}", file=sys.stderr, flush=True)
        return EXIT_RUNTIME
    except KeyboardInterrupt:
        return 130


def _options(build, args: argparse.Namespace):
    """``build(args)``: everything the options decide, before any bus is opened; what fails here is the
    user's input (a ValueError of the configuration, a file, a bus that cannot be chosen): a UsageError."""
    try:
        return build(args)
    except (ValueError, OSError, BusError) as e:
        raise UsageError(one_line(e)) from None


def _outputs(args: argparse.Namespace) -> None:
    if args.metrics:
        cli_types.check_output(args.metrics, (".json",), "--metrics")
    if args.csv:
        cli_types.check_output(args.csv, (".csv",), "--csv")


def _build_run(args: argparse.Namespace):
    from .run import build_run

    _outputs(args)
    return build_run(args)


def cmd_run(args: argparse.Namespace) -> int:
    from .runner import BusLost

    if args.workers not in (None, 1):
        return cmd_run_workers(args)

    run = _options(_build_run, args)
    log = sys.stderr
    for line in run.network_warnings():
        print(line, file=log, flush=True)
    if not args.quiet:
        for line in run.banner():
            print(line, file=log, flush=True)

    def _stop(signum, frame):
        run.runner.request_stop()

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    code = 0
    try:
        run.start()  # a bus that does not open: BusError, exit 1 (main)
        if not args.quiet:
            from .workers import READY_MARK

            print(f"ieha-emu: 1 process{READY_MARK}buses open, ticking", file=log, flush=True)
        try:
            run.runner.run()
        except BusLost as e:  # the run ends, its summary is still reported
            print(f"ieha-emu: error: {e}", file=log)
            code = EXIT_RUNTIME
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        run.finish()
    summary = run.summary()
    summary["exit_code"] = code
    if args.csv:
        try:
            run.runner.metrics.write_csv(args.csv)
        except OSError as e:
            print(f"ieha-emu: error: cannot write CSV {args.csv}: {e}", file=log)
            code = code or EXIT_RUNTIME
    return _report(args, summary, code, log)


def _report(args: argparse.Namespace, summary: dict, code: int, log) -> int:
    """The end of a run, one process or several: --metrics JSON, then the summary (--json or lines)."""
    from .run import Run

    if args.metrics:
        from .metrics import write_json

        try:
            write_json(summary, args.metrics)
        except OSError as e:
            print(f"ieha-emu: error: cannot write metrics {args.metrics}: {e}", file=log)
            code = code or EXIT_RUNTIME
    if args.json:
        import json

        from .metrics import _jsonable

        print(json.dumps(summary, default=_jsonable), flush=True)
    else:
        for line in Run.summary_lines(summary):
            print(line, file=log, flush=True)
    return code


def cmd_run_workers(args: argparse.Namespace) -> int:
    """``--workers``: the buses in several processes (:mod:`emulator.workers`)."""
    from .run import config_from_args
    from .workers import resolve_workers, run_workers

    cfg = _options(config_from_args, args)
    n = resolve_workers(args.workers, len(cfg.buses or []))
    if n == 1:
        args.workers = None
        return cmd_run(args)
    log = sys.stderr
    if not args.quiet:
        print(f"ieha-emu: {len(cfg.buses or [])} buses in {n} worker processes", file=log, flush=True)
    code, summary = run_workers(cfg, n, quiet=args.quiet, csv=args.csv, log=log)  # WorkerError: main
    return _report(args, summary, code, log)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
