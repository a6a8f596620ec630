"""``ieha-ctl study`` on real Dask clusters: the local one (worker processes), and a ``dask-scheduler`` with
two ``dask-worker`` processes on 127.0.0.1 through ``--scheduler`` — the same table, bit for bit."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pandas as pd
import pytest

from host_tools.cli import main
from host_tools.study import execute, sim
from host_tools.study.spec import load

pytestmark = pytest.mark.slow

STUDY = """
name = "tiny"
duration_s = 0.3
trajectory = "sine:0.003:0.5"
seeds = 2

[[axis]]
key = "tx_jitter.std_us"
values = [0, 1500]

[[axis]]
key = "controller.latency_us"
values = [0, 900]

[cliff]
metric = "stale_samples"
threshold = 10
"""
START_S = 180.0  # generous: process start-up on a loaded machine; no result depends on it


def table_without_run_time(path: Path) -> pd.DataFrame:
    df = pd.read_csv(path, keep_default_na=False, dtype=str)  # compared as the text in the file
    return df.drop(columns=["run_time_s"])


@pytest.fixture(scope="module")
def study_file(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("study") / "tiny.toml"
    p.write_text(textwrap.dedent(STUDY))
    return p


@pytest.fixture(scope="module")
def local_run(study_file, tmp_path_factory):
    """The study once on a local cluster of 2 worker processes, through the CLI."""
    out = tmp_path_factory.mktemp("local")
    rc = main(["study", str(study_file), "--out", str(out), "--workers", "2", "--no-progress", "-q"])
    return rc, out


def test_local_cluster_writes_table_and_plots_and_a_serial_loop_agrees(local_run, study_file, capsys):
    rc, out = local_run
    assert rc == 0
    df = pd.read_csv(out / "results.csv")
    assert len(df) == 8 and (df["status"] == "ok").all()
    assert list(df.columns[:5]) == ["run_index", "point", "seed", "tx_jitter.std_us", "controller.latency_us"]
    assert (out / "metrics_vs_tx_jitter.std_us.png").stat().st_size > 10_000
    assert (out / "metrics_vs_controller.latency_us.png").exists() and (out / "heatmap.png").exists()
    # the same runs in a plain loop in this process: the same values
    rows = execute.run_serial(load(study_file).runs())
    serial = execute.table(load(study_file), {r["run_id"]: r for r in rows})
    cols = [c for c in serial.columns if c not in ("run_time_s", "error")]
    pd.testing.assert_frame_equal(df[cols], serial[cols], check_dtype=False)


def test_rerun_resumes_everything_and_the_table_is_identical(local_run, study_file, capsys):
    _, out = local_run
    before = table_without_run_time(out / "results.csv")
    capsys.readouterr()
    assert main(["study", str(study_file), "--out", str(out), "--no-progress", "-q", "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["resumed"], summary["executed"]) == (8, 0)
    pd.testing.assert_frame_equal(before, table_without_run_time(out / "results.csv"))
    cl = {(c["axis"], tuple(c["others"].values())): c["cliff_x"] for c in summary["cliffs"]}
    # more than 10 stale samples: only with 1.5 ms Feedback jitter
    assert cl[("tx_jitter.std_us", (0.0,))] == 1500.0
    assert cl[("controller.latency_us", (0.0,))] is None


def test_codec_and_kernels_load_once_per_worker(study_file):
    s = load(study_file)
    with execute.local_client(2) as client:
        execute.run(s, client=client)
        infos = client.run(sim.worker_info)
    assert len(infos) == 2
    assert sum(i["runs"] for i in infos.values()) == 8
    for i in infos.values():
        assert i["warm_s"] is not None  # the worker plugin ran before the first task
        # every run of the worker used the same codec object: the Engine and the client share the
        # process's one Codec (dbc.codec.shared_codec)
        assert i["runs"] == 0 or i["codec_objects"] == 1


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@pytest.fixture
def dask_cluster(tmp_path):
    """A real ``dask-scheduler`` and two ``dask-worker`` processes on 127.0.0.1; yields the address."""
    sched_file = tmp_path / "scheduler.json"
    common = {"cwd": tmp_path, "start_new_session": True, "stdout": subprocess.DEVNULL,
              "stderr": subprocess.DEVNULL}  # fmt: skip
    procs = [subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port", "0",
         "--no-dashboard", "--scheduler-file", str(sched_file)], **common)]  # fmt: skip
    try:
        end = time.monotonic() + START_S
        while not sched_file.exists() or not sched_file.read_text().strip():
            assert procs[0].poll() is None, "dask-scheduler exited"
            assert time.monotonic() < end, "dask-scheduler did not start"
            time.sleep(0.2)
        address = json.loads(sched_file.read_text())["address"]
        for _ in range(2):
            worker = [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                      "--host", "127.0.0.1", "--no-dashboard", "--no-nanny"]  # fmt: skip
            procs.append(subprocess.Popen(worker, **common))
        from distributed import Client

        with Client(address, timeout=f"{START_S}s") as c:
            c.wait_for_workers(2, timeout=START_S)
        yield address
    finally:
        _stop(procs)


def test_existing_cluster_through_scheduler_gives_the_same_table(local_run, study_file, dask_cluster,
                                                                  tmp_path, capsys):  # fmt: skip
    _, local_out = local_run
    assert dask_cluster.startswith("tcp://127.0.0.1:")
    out = tmp_path / "remote"
    assert main(["study", str(study_file), "--out", str(out), "--scheduler", dask_cluster, "--no-progress",
                 "-q", "--no-plots"]) == 0  # fmt: skip
    pd.testing.assert_frame_equal(
        table_without_run_time(local_out / "results.csv"), table_without_run_time(out / "results.csv")
    )


def test_scheduler_that_does_not_answer_is_one_line_exit_2(study_file, tmp_path, capsys):
    port = _free_port()
    t0 = time.monotonic()
    rc = main(["study", str(study_file), "--out", str(tmp_path / "o"), "--scheduler",
               f"tcp://127.0.0.1:{port}", "--no-progress", "-q"])  # fmt: skip
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.count("\n") == 0, err
    assert err.startswith("ieha-ctl study: error: no Dask scheduler answers at tcp://127.0.0.1:")
    assert not (tmp_path / "o" / "results.csv").exists()
    assert time.monotonic() - t0 < START_S
