"""Running a study's runs as Dask tasks, resumably, into one table.

Scale-out is Dask's, not a home-made pool: by default a local ``dask.distributed`` cluster with one worker
process per core (one thread each: a run is CPU-bound Python, so threads would share one GIL); or any
existing cluster given by its scheduler address or a ``Client``. Each task carries its complete run spec
(parameters and seed) and returns its row, so where a run executes changes nothing in it. A worker plugin
loads the DBC codecs and compiles the numba kernels once per worker process, before its first run.

Resume: with ``out`` every finished row is appended to ``OUT/runs.jsonl`` as it arrives (an interrupted
study loses at most the runs in flight); a re-run skips every run whose ``run_id`` is already there.
The table (``OUT/results.csv``, and ``results.parquet`` when pyarrow is installed) is written in run
order, so it does not depend on the order in which workers finished.
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import os
import shutil
import time
from collections.abc import Iterable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from distributed.diagnostics.plugin import WorkerPlugin

from dbc.errors import IEHAError, one_line

from . import sim
from .spec import Study, from_dict, load

if TYPE_CHECKING:
    import pandas as pd
    from distributed import Client

JOURNAL = "runs.jsonl"
TABLE = "results.csv"
PARQUET = "results.parquet"
#: columns of every table, after the run's place (run_index, point, seed) and the study's axes
COLUMNS = ("run_id", "status", "error", *sim.METRICS, "run_time_s")


class ClusterError(IEHAError, RuntimeError):
    """No Dask cluster to run on (a scheduler that does not answer, a local cluster that will not start)."""


class WarmWorker(WorkerPlugin):
    """Loads the codecs and compiles the kernels when a worker joins (once per worker process)."""

    name = "ieha-study-warm"

    def setup(self, worker: Any) -> None:
        sim.warm()


def cores() -> int:
    """CPU cores this process may use (the local cluster's default worker count)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def connect(scheduler: str, timeout: float = 5.0) -> Client:
    """A client of an existing cluster; ClusterError (one line) if the scheduler does not answer."""
    from distributed import Client

    try:
        return Client(scheduler, timeout=f"{timeout}s")
    except (OSError, TimeoutError, ValueError, TypeError) as e:
        why = one_line(e)
        raise ClusterError(f"no Dask scheduler answers at {scheduler} within {timeout:g} s ({why})") from None


@contextlib.contextmanager
def local_client(workers: int | None = None):
    """A local cluster of ``workers`` processes (default: one per core) on 127.0.0.1, closed afterwards."""
    from distributed import Client, LocalCluster

    n = workers or cores()
    try:
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
    except Exception as e:
        raise ClusterError(f"cannot start a local Dask cluster of {n} workers: {e}") from None
    try:
        with Client(cluster) as client:
            yield client
    finally:
        cluster.close()


def _as_study(study: Study | str | Path | dict[str, Any]) -> Study:
    if isinstance(study, Study):
        return study
    if isinstance(study, dict):
        return from_dict(study)
    return load(study)


def read_journal(out: Path) -> dict[str, dict[str, Any]]:
    """Finished rows by run_id from ``OUT/runs.jsonl`` (a line cut short by an interruption is skipped)."""
    rows: dict[str, dict[str, Any]] = {}
    path = out / JOURNAL
    if not path.exists():
        return rows
    with path.open(encoding="utf-8") as f:
        for line in f:
            try:
                row = json.loads(line)
            except ValueError:
                continue
            if isinstance(row, dict) and "run_id" in row:
                rows[row["run_id"]] = row
    return rows


def run(
    study: Study | str | Path | dict[str, Any],
    client: Client | None = None,
    *,
    out: str | Path | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    progress: bool = False,
) -> pd.DataFrame:
    """Run a study; one row per run (see docs/study.md). ``client``: a ``distributed.Client`` to run on;
    else ``scheduler`` (an address) or a local cluster of ``workers`` processes (default one per core).
    ``out``: a directory for the journal (resume) and the table. ``df.attrs`` holds ``resumed``,
    ``executed`` and ``wall_s``."""
    s = _as_study(study)
    runs = s.runs()
    outdir = Path(out) if out is not None else None
    done: dict[str, dict[str, Any]] = {}
    if outdir is not None:
        outdir.mkdir(parents=True, exist_ok=True)
        if s.path is not None and s.path.resolve() != (outdir / "study.toml").resolve():
            shutil.copyfile(s.path, outdir / "study.toml")
        done = read_journal(outdir)
    ids = {r["run_id"] for r in runs}
    resumed = {k: v for k, v in done.items() if k in ids}
    todo = [r for r in runs if r["run_id"] not in resumed]
    t0 = time.perf_counter()
    new: dict[str, dict[str, Any]] = {}
    if todo:
        if client is not None:
            new = _execute(client, todo, outdir, progress, len(runs), len(resumed), s.name)
        elif scheduler is not None:
            with connect(scheduler) as c:
                new = _execute(c, todo, outdir, progress, len(runs), len(resumed), s.name)
        else:
            with local_client(workers) as c:
                new = _execute(c, todo, outdir, progress, len(runs), len(resumed), s.name)
    df = table(s, {**resumed, **new})
    df.attrs.update(resumed=len(resumed), executed=len(new), wall_s=time.perf_counter() - t0, study=s.name)
    if outdir is not None:
        write_table(df, outdir)
    return df


def _execute(
    client: Client,
    todo: list[dict[str, Any]],
    outdir: Path | None,
    progress: bool,
    total: int,
    resumed: int,
    name: str,
) -> dict[str, dict[str, Any]]:
    from distributed import as_completed

    client.register_plugin(WarmWorker())
    specs = {f"ieha-run-{r['run_id']}": r for r in todo}
    futures = client.map(sim.run_one, list(specs.values()), key=list(specs), pure=False)
    bar = _bar(total, resumed, name) if progress else None
    rows: dict[str, dict[str, Any]] = {}
    journal = _open_journal(outdir) if outdir is not None else None
    try:
        for fut in as_completed(futures):
            spec = specs[fut.key]
            try:
                row = fut.result()
            except Exception as e:  # the worker died under the run (KilledWorker) or it could not start
                row = failed_row(spec, f"{type(e).__name__}: {e}")
            row = {**_place(spec), **row}
            rows[spec["run_id"]] = row
            if journal is not None:
                journal.write(json.dumps(row, default=_jsonable) + "\n")
                journal.flush()
            if bar is not None:
                bar.update(1)
                failed = sum(r["status"] != "ok" for r in rows.values())
                if failed:
                    bar.set_postfix(failed=failed, refresh=False)
    finally:
        for f in futures:
            if not f.done():
                f.cancel()
        if journal is not None:
            journal.close()
        if bar is not None:
            bar.close()
    return rows


def _open_journal(outdir: Path):
    """Append to the journal; a line an interruption cut short is ended first, so the next row is whole."""
    path = outdir / JOURNAL
    cut = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
    f = path.open("a", encoding="utf-8")
    if cut:
        f.write("\n")
    return f


def run_serial(runs: Iterable[dict[str, Any]]) -> list[dict[str, Any]]:
    """The run function in a plain loop, in this process (the benchmark's reference for Dask's overhead)."""
    sim.warm()
    return [{**_place(r), **sim.run_one(r)} for r in runs]


def failed_row(spec: dict[str, Any], error: str) -> dict[str, Any]:
    row: dict[str, Any] = {"run_id": spec["run_id"], "status": "failed", "error": error.splitlines()[0][:300]}
    row.update({k: math.nan for k in sim.METRICS})
    row.update(final_state="", final_fault="", run_time_s=math.nan)
    return row


def _place(spec: dict[str, Any]) -> dict[str, Any]:
    return {"run_index": spec["run_index"], "point": spec["point"], "seed": spec["seed"], **spec["axes"]}


def _jsonable(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    return str(o)


def _bar(total: int, initial: int, name: str):
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="run", desc=name, mininterval=0.5, smoothing=0.1)


def table(study: Study, rows: dict[str, dict[str, Any]]) -> pd.DataFrame:
    """The results table in run order: place, axes, run_id, status, error, metrics, run time."""
    import pandas as pd

    cols = ["run_index", "point", "seed", *study.axis_keys, *COLUMNS]
    records = []
    for spec in study.runs():
        row = rows.get(spec["run_id"])
        if row is None:
            continue
        rec = {**{k: row.get(k) for k in COLUMNS}, **_place(spec)}
        records.append(rec)
    df = pd.DataFrame.from_records(records, columns=cols)
    for c in ("missed_feedback", "stale_samples", "e2e_rejections_host", "e2e_rejections_device",
              "commands_superseded", "faults_raised"):  # fmt: skip
        df[c] = df[c].astype("float64")  # NaN for failed runs: float, the same dtype in every table
    for c in ("error", "final_state", "final_fault", "status", "run_id"):
        df[c] = df[c].fillna("").astype(str)
    return df


def write_table(df: pd.DataFrame, outdir: Path) -> list[Path]:
    """``results.csv`` (floats round-trip exactly) and ``results.parquet`` if pyarrow is installed."""
    paths = [outdir / TABLE]
    tmp = outdir / (TABLE + ".tmp")
    df.to_csv(tmp, index=False)
    tmp.replace(paths[0])
    try:
        import pyarrow  # noqa: F401
    except ImportError:
        return paths
    df.to_parquet(outdir / PARQUET, index=False)
    paths.append(outdir / PARQUET)
    return paths
