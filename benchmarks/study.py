"""Throughput of ``ieha-ctl study``: the run function in a plain loop, Dask on 1 worker, Dask on all cores.

    .venv/bin/python benchmarks/study.py [--json] [--runs-per-point 10] [--duration 2] [--rounds 1]

The study: 4 tx_jitter std values × 10 seeds × 2 s of simulated time = 40 runs. All three ways run in one
invocation, side by side (the machine is shared and noisy; ``--rounds N`` repeats the three in turn and
reports the medians), and must give the same table (``tables_identical``). Clusters are started and their
workers warmed (codec loaded, kernels compiled) before the clock starts; their start-up is printed apart.

* ``speedup_local_cluster`` = runs/s on the local cluster (one worker process per core) ÷ runs/s on a
  1-worker local cluster;
* ``dask_overhead_pct`` = (wall time on 1 Dask worker − wall time of the plain loop) ÷ the loop's, in %:
  what the Dask path costs per run over calling the run function in a loop;
* ``dask_cpu_overhead_pct``: the same in CPU seconds (the worker's, plus this process's, where the scheduler
  and the client run; the nanny is not counted) — what the wall-time figure is on an idle machine, since
  CPU time does not grow when other processes take the cores.

The load average (``os.getloadavg``) before and after is printed with the figures, and the CPU the
workers actually got (their CPU seconds over the wall seconds, ``cores_used_*``): on a shared machine
other processes take cores from the cluster, and the speedup can be no better than that ratio allows.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

from host_tools.study import execute
from host_tools.study.spec import from_dict


def study(per_point: int, duration: float):
    return from_dict({
        "name": "benchmark",
        "duration_s": duration,
        "trajectory": "sine:0.003:0.5",
        "seeds": per_point,
        "axis": [{"key": "tx_jitter.std_us", "values": [0.0, 500.0, 1000.0, 2000.0]}],
    })  # fmt: skip


def _cpu_s() -> float:
    """CPU seconds this process has used (user + system)."""
    import resource

    ru = resource.getrusage(resource.RUSAGE_SELF)
    return ru.ru_utime + ru.ru_stime


def timed_cluster(s, workers: int) -> tuple[float, float, float, float, object]:
    """(start-up s, wall s of the runs, worker CPU s and this process's CPU s during them, table) on a
    fresh local cluster."""
    t0 = time.perf_counter()
    with execute.local_client(workers) as client:
        client.wait_for_workers(workers)
        client.register_plugin(execute.WarmWorker())  # every worker warm before the clock starts
        cpu0 = client.run(_cpu_s)
        own0 = _cpu_s()
        start = time.perf_counter() - t0
        t1 = time.perf_counter()
        df = execute.run(s, client=client)
        wall = time.perf_counter() - t1
        own = _cpu_s() - own0  # the scheduler and the client live in this process
        cpu1 = client.run(_cpu_s)
    return start, wall, sum(cpu1[w] - cpu0[w] for w in cpu1), own, df


def _run_s(tables) -> list[float]:
    return [float(x) for t in tables for x in t["run_time_s"]]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true")
    ap.add_argument("--runs-per-point", type=int, default=10, help="seeds per jitter value (default 10)")
    ap.add_argument("--duration", type=float, default=2.0, help="simulated seconds per run (default 2)")
    ap.add_argument("--rounds", type=int, default=1, help="repeat the three ways in turn (default 1)")
    ap.add_argument("--workers", type=int, default=execute.cores(), help="cluster size (default: cores)")
    a = ap.parse_args()
    s = study(a.runs_per_point, a.duration)
    n = len(s.runs())
    load0 = os.getloadavg()
    loop_s, one_s, all_s, starts1, startsN, cores1, coresN = [], [], [], [], [], [], []
    loop_cpu, one_cpu = [], []
    tables = []
    for _ in range(a.rounds):
        execute.run_serial(s.runs()[:1])  # warm this process too
        t0, c0 = time.perf_counter(), _cpu_s()
        rows = execute.run_serial(s.runs())
        loop_s.append(time.perf_counter() - t0)
        loop_cpu.append(_cpu_s() - c0)
        tables.append(execute.table(s, {r["run_id"]: r for r in rows}))
        st, w, cpu, own, df = timed_cluster(s, 1)
        starts1.append(st)
        one_s.append(w)
        cores1.append(cpu / w)
        one_cpu.append(cpu + own)
        tables.append(df)
        st, w, cpu, _, df = timed_cluster(s, a.workers)
        startsN.append(st)
        all_s.append(w)
        coresN.append(cpu / w)
        tables.append(df)
    load1 = os.getloadavg()
    cols = [c for c in tables[0].columns if c != "run_time_s"]
    identical = all(t[cols].equals(tables[0][cols]) for t in tables)
    loop, one, alln = (statistics.median(x) for x in (loop_s, one_s, all_s))
    r = {
        "runs": n,
        "simulated_s_per_run": a.duration,
        "workers": a.workers,
        "rounds": a.rounds,
        "runs_per_s_loop": n / loop,
        "runs_per_s_1_worker": n / one,
        "runs_per_s_local_cluster": n / alln,
        "speedup_local_cluster": one / alln,
        "dask_overhead_pct": (one - loop) / loop * 100.0,
        "cluster_start_s_1_worker": statistics.median(starts1),
        "cluster_start_s_local_cluster": statistics.median(startsN),
        "run_s_loop": statistics.median(_run_s(tables[0::3])),
        "run_s_1_worker": statistics.median(_run_s(tables[1::3])),
        "run_s_local_cluster": statistics.median(_run_s(tables[2::3])),
        "cpu_s_per_run_loop": statistics.median(loop_cpu) / n,
        "cpu_s_per_run_1_worker": statistics.median(one_cpu) / n,
        "dask_cpu_overhead_pct": (statistics.median(one_cpu) / statistics.median(loop_cpu) - 1) * 100.0,
        "cores_used_1_worker": statistics.median(cores1),
        "cores_used_local_cluster": statistics.median(coresN),
        "tables_identical": identical,
        "loadavg_before": load0,
        "loadavg_after": load1,
    }
    if a.json:
        print(json.dumps(r))
        return
    print(f"{n} runs of {a.duration:g} s simulated ({a.rounds} round(s), medians); load average "
          f"{load0[0]:.2f} before, {load1[0]:.2f} after")  # fmt: skip
    print(f"  plain loop          {r['runs_per_s_loop']:6.2f} runs/s")
    print(f"  Dask, 1 worker      {r['runs_per_s_1_worker']:6.2f} runs/s   overhead vs loop "
          f"{r['dask_overhead_pct']:+.1f} %   (cluster start {r['cluster_start_s_1_worker']:.1f} s)")
    print(f"  Dask, {a.workers} workers     {r['runs_per_s_local_cluster']:6.2f} runs/s   speedup vs 1 "
          f"worker {r['speedup_local_cluster']:.2f}x   (cluster start "
          f"{r['cluster_start_s_local_cluster']:.1f} s)")
    print(f"  median wall time of one run: loop {r['run_s_loop'] * 1e3:.0f} ms, 1 worker "
          f"{r['run_s_1_worker'] * 1e3:.0f} ms, {a.workers} workers {r['run_s_local_cluster'] * 1e3:.0f} ms "
          "(longer on the cluster = fewer free cores)")
    print(f"  CPU the workers got: {r['cores_used_1_worker']:.2f} cores (1 worker), "
          f"{r['cores_used_local_cluster']:.2f} cores ({a.workers} workers) of {a.workers} "
          "(worker CPU seconds / wall seconds: what other processes left them)")
    print(f"  CPU per run: loop {r['cpu_s_per_run_loop'] * 1e3:.0f} ms, Dask 1 worker (worker + scheduler "
          f"and client) {r['cpu_s_per_run_1_worker'] * 1e3:.0f} ms: overhead "
          f"{r['dask_cpu_overhead_pct']:+.1f} %")
    print(f"  tables identical (except run time): {identical}")


if __name__ == "__main__":
    main()
