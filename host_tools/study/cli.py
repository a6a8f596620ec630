"""``ieha-ctl study STUDY.toml --out DIR``: the subcommand's arguments and its command function.

Exit codes as every ``ieha-ctl`` command: 0 every run finished; 1 some runs failed (recorded as failed
rows, the study went on; the table and plots are still written); 2 a study file that cannot be run or no
cluster to run on (one line, before anything runs).
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any


def add_subparser(sub: Any, common: Callable[[argparse.ArgumentParser], None]) -> argparse.ArgumentParser:
    """Add ``study`` to ``ieha-ctl``'s subcommands (``common``: its --json/--progress/-q options)."""
    if isinstance(sub.metavar, str) and sub.metavar.endswith("}") and "study" not in sub.metavar:
        sub.metavar = sub.metavar[:-1] + ",study}"  # the usage line lists the commands by name
    s = sub.add_parser(
        "study",
        help="timing-jitter study: sweep faults, timing, gains, plant; table, plots, the cliff",
        description="Run every point × seed of a study file in simulated time (bit-reproducible) as Dask "
        "tasks; write DIR/results.csv (+ .parquet with pyarrow) and PNG plots; a re-run skips runs already "
        "in DIR. See docs/study.md.",
    )
    s.add_argument("study", metavar="STUDY.toml")
    s.add_argument("--out", required=True, metavar="DIR", help="results, plots and the resume journal")
    s.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run on this existing Dask cluster (default: a local one)",
    )
    s.add_argument(
        "--workers", type=int, metavar="N", help="local cluster: N worker processes (default: one per core)"
    )
    s.add_argument("--no-plots", action="store_true", help="write the table only")
    common(s)
    return s


def cmd_study(args: argparse.Namespace) -> int:
    from ..cli import EXIT_OK, CheckFailed, UsageError, emit, info
    from . import execute, report
    from .spec import StudyError, load

    if args.workers is not None and args.workers < 1:
        raise UsageError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None and args.workers is not None:
        raise UsageError("--workers is for the local cluster; the cluster behind --scheduler has its own")
    try:
        study = load(args.study)
    except StudyError as e:
        raise UsageError(str(e)) from None
    n = len(study.runs())
    where = args.scheduler or f"a local Dask cluster of {args.workers or execute.cores()} workers"
    info(args, f"study {study.name}: {n} runs ({len(study.points())} points × {len(study.seeds)} seeds) "
         f"on {where}; results in {args.out}")  # fmt: skip
    progress = sys.stderr.isatty() if args.progress is None else args.progress
    try:
        df = execute.run(
            study, out=args.out, workers=args.workers, scheduler=args.scheduler, progress=progress
        )
    except execute.ClusterError as e:
        raise UsageError(str(e)) from None
    except OSError as e:
        raise UsageError(f"--out {args.out}: {e}") from None
    tables = [f"{args.out}/{execute.TABLE}"] + (
        [f"{args.out}/{execute.PARQUET}"] if _has_pyarrow() else []
    )
    plots = []
    if not args.no_plots:
        from .plots import plot_study

        plots = plot_study(df, study, args.out)
    result = report.summary(df, study, plots, tables)
    emit(args, result, report.format_summary(result, study))
    if result["failed"]:
        raise CheckFailed(f"{result['failed']} of {result['runs']} runs failed (see the error column of "
                          f"{tables[0]}); the others are in the table")  # fmt: skip
    return EXIT_OK


def _has_pyarrow() -> bool:
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return False
    return True
