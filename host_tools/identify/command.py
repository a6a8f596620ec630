"""``ieha-ctl identify`` argument parsing and command (kept here so cli.py holds only two lines of it)."""

from __future__ import annotations

import argparse

from dbc import cli_types


def add_parser(sub, common) -> None:
    i = sub.add_parser(
        "identify",
        help="fit model parameters to a recorded trace, or design an exciting trajectory (--design)",
    )
    i.add_argument("file", metavar="FILE", nargs="?", help="trace to fit (not with --design)")
    i.add_argument(
        "--node", type=cli_types.positive_int, help="node to fit (default: the lowest with commands)"
    )
    i.add_argument(
        "--params",
        default="beta,C_in,F_c,C_d",
        metavar="NAMES",
        help="comma-separated IEHAParams names to fit (default beta,C_in,F_c,C_d)",
    )
    i.add_argument("--start", metavar="FILE.toml", help="start / fixed parameters (default: the model's)")
    i.add_argument(
        "--seed",
        type=cli_types.nonneg_int,
        help="the trace's sensor-noise seed, if known (lock-step emulator trace; omit for hardware)",
    )
    i.add_argument("--max-ticks", type=cli_types.positive_int, help="fit only the first N ticks")
    i.add_argument("--max-nfev", type=cli_types.positive_int, default=60, help="evaluations per stage (60)")
    i.add_argument("--starts", type=cli_types.positive_int, default=4, help="multi-start count (4)")
    i.add_argument(
        "--max-rel-std",
        type=cli_types.positive_float,
        default=0.02,
        help="report a parameter only if its 1σ is at most this fraction (0.02)",
    )
    i.add_argument("--out", metavar="FILE.toml", help="write the fitted parameter set (identified values)")
    i.add_argument("--design", action="store_true", help="write an exciting trajectory instead of fitting")
    i.add_argument(
        "-o", "--output", metavar="OUT.csv", help="--design: trajectory file (t,position,velocity)"
    )
    i.add_argument("--duration", type=cli_types.positive_float, default=2.0, help="--design: length [s] (2)")
    i.add_argument(
        "--amplitude", type=cli_types.positive_float, help="--design: max offset from the start [m] (0.01)"
    )
    i.add_argument("--candidates", type=cli_types.positive_int, default=12, help="--design: candidates (12)")
    i.add_argument("--design-seed", type=cli_types.nonneg_int, default=0, help="--design: search seed")
    common(i)


def run(args: argparse.Namespace) -> int:
    from ..cli import EXIT_FAIL, EXIT_OK, UsageError, _load_trace, _progress_default, emit
    from . import core, design, model

    names = [n.strip() for n in args.params.split(",") if n.strip()]
    progress = _progress_default() if args.progress is None else args.progress
    try:
        if args.design:
            if args.file:
                raise UsageError("--design writes a trajectory; it takes no trace FILE")
            if not args.output:
                raise UsageError("--design needs -o OUT.csv")
            base = model.base_params(args.start)
            core._check_names(base, names)
            r = design.design(names, base, duration=args.duration, candidates=args.candidates,
                              seed=args.design_seed, amplitude=args.amplitude)  # fmt: skip
            design.write_csv(args.output, r.pop("position"))
            r["output"] = args.output
            text = (
                f"design: {args.output} ({args.duration:g} s, "
                f"|offset| ≤ {r['limits']['stroke_m'] * 1e3:.3g} mm, "
                f"|speed| ≤ {r['limits']['speed_m_s'] * 1e3:.3g} mm/s, peak pressure "
                f"{r['pressure_max_pa'] / 1e5:.3g} bar): log det Fisher information {r['logdet']:.4g} vs "
                f"{r['logdet_step']:.4g} for a plain step; predicted ±1σ (white noise) "
                + ", ".join(f"{n} {v * 100:.3g} %" for n, v in r["rel_std_white"].items())
                + f"\n  play it: ieha-ctl track --sync --trajectory file:{args.output} "
                f"--duration {args.duration:g}"
            )
            emit(args, r, text)
            return EXIT_OK
        if not args.file:
            raise UsageError("give a trace FILE to fit (or --design -o OUT.csv)")
        trace = _load_trace(args.file)
        result = core.identify(
            trace,
            node=args.node,
            names=names,
            start=args.start,
            seed=args.seed,
            max_ticks=args.max_ticks,
            max_nfev=args.max_nfev,
            n_starts=args.starts,
            max_rel_std=args.max_rel_std,
            out=args.out,
            progress=progress,
        )
    except model.IdentifyInputError as e:
        raise UsageError(str(e)) from None
    emit(args, result, core.format_result(result))
    return EXIT_OK if result["success"] else EXIT_FAIL
