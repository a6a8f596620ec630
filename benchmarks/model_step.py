"""Cost of the plant model: one 1 ms tick, 1 actuator and per actuator in a batch of 32, vs the reference.

    .venv/bin/python benchmarks/model_step.py [--json] [--horizon 0.1] [--compare]

All figures come from one run, side by side (the machine is shared and noisy): medians over repeats, JIT
compilation excluded (warm-up). The cost is this process's CPU time (``time.thread_time``: other processes'
load does not inflate it); the wall-clock medians are printed next to it (``*_wall``). The reference is the
independent full-order solve_ivp(Radau, rtol 1e-8) formulation of tests/firmware_model/reference_model.py on
the same horizon of the same experiment (the paper's 0.025 cm step). ``--compare`` also prints the
model-vs-reference errors on the paper's 0.5 s step.

The rest case (``us_per_tick_setpoint0``, ``us_per_tick_neutral``): one actuator held at spool setpoint
exactly 0 (what a settled closed loop on quantised feedback sends) or in NEUTRAL, long after a 1 µm move so
that its states have decayed towards zero, timed in alternation with one following a moving setpoint (5 Hz,
10 µm sine); ``ratio_setpoint0_vs_moving`` ≈ 1 means rest costs no more than motion (states sinking into
subnormal floats made it 4-7x, see ``_kernel.py``).

Old vs new kernel (``kernel_bc97102_*``): the kernel as released in bc97102, frozen in
tests/firmware_model/reference_kernel.py, and the current one step copies of the same batch (1, 16, 32
actuators, the paper's step experiment) in alternation in this run; ``kernel_speedup_n*`` is old / new CPU
time per actuator-tick, and ``kernel_bits_equal`` says whether the two ended in bit-identical states.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests" / "firmware_model"))

import reference_kernel
import reference_model

from firmware_model import _kernel as K
from firmware_model.plant import Plant, simulate
from firmware_model.plant_params import IEHAParams
from firmware_model.types import DriveMode


def _per_tick(
    n: int, p: IEHAParams, ticks: int, repeats: int, with_state: bool = False
) -> tuple[float, float]:
    """Median (CPU, wall) seconds per tick."""
    plant = Plant(p, n)
    mode = np.full(n, int(DriveMode.SPOOL_POSITION), dtype=np.int64)
    sp = np.full(n, p.E_max)
    fx = np.zeros(n)
    plant.step(mode, sp, fx)  # compile / load the cache
    cpu, wall = [], []
    for _ in range(repeats):
        plant.reset()
        c0, w0 = time.thread_time(), time.perf_counter()
        for _ in range(ticks):
            plant.step(mode, sp, fx)
            if with_state:
                _ = plant.state
        cpu.append((time.thread_time() - c0) / ticks)
        wall.append((time.perf_counter() - w0) / ticks)
    return statistics.median(cpu), statistics.median(wall)


def _rest_vs_moving(p: IEHAParams, ticks: int, repeats: int) -> dict[str, tuple[float, float]]:
    """Median (CPU, wall) seconds per tick at rest (setpoint 0, NEUTRAL) and on a moving setpoint."""
    f = np.zeros(1)
    zero = np.zeros(1)
    spool = np.full(1, int(DriveMode.SPOOL_POSITION), dtype=np.int64)
    neutral = np.full(1, int(DriveMode.NEUTRAL), dtype=np.int64)
    sine = [np.array([1e-5 * math.sin(2.0 * math.pi * 5.0 * k * p.dt)]) for k in range(ticks)]
    cases = {"setpoint0": (Plant(p, 1), spool), "neutral": (Plant(p, 1), neutral)}
    for plant, mode in cases.values():
        for k in range(900):  # a 1 µm move, then 0.6 s at rest before timing: the decayed states
            if k < 300:
                plant.step(spool, np.full(1, 1e-6), f)
            else:
                plant.step(mode, zero, f)
    moving = Plant(p, 1)
    moving.step(spool, sine[1], f)
    cpu: dict[str, list[float]] = {k: [] for k in (*cases, "moving")}
    wall: dict[str, list[float]] = {k: [] for k in cpu}
    for _ in range(repeats):  # alternate the cases: the shared machine's load hits them alike
        for name, (plant, mode) in cases.items():
            c0, w0 = time.thread_time(), time.perf_counter()
            for _ in range(ticks):
                plant.step(mode, zero, f)
            cpu[name].append((time.thread_time() - c0) / ticks)
            wall[name].append((time.perf_counter() - w0) / ticks)
        c0, w0 = time.thread_time(), time.perf_counter()
        for sp in sine:
            moving.step(spool, sp, f)
        cpu["moving"].append((time.thread_time() - c0) / ticks)
        wall["moving"].append((time.perf_counter() - w0) / ticks)
    return {k: (statistics.median(cpu[k]), statistics.median(wall[k])) for k in cpu}


def _old_vs_new(p: IEHAParams, n: int, ticks: int, repeats: int) -> tuple[float, float, bool]:
    """Median CPU seconds per actuator-tick of bc97102's kernel and of the current one; states bit-equal?"""
    plant = Plant(p, n)
    mode = np.full(n, int(DriveMode.SPOOL_POSITION), dtype=np.int64)
    sp = np.full(n, p.E_max)
    fx = np.zeros(n)
    norec = np.zeros((1, 1, reference_kernel.NR))
    st, rp = plant._st.copy(), plant._rp.copy()

    def old() -> None:
        reference_kernel.step_kernel(
            plant._par, plant._lti, st, rp, mode, sp, fx, plant._leak, plant._supf, plant._stuck,
            plant.n_sub, plant.dt, norec, False,
        )  # fmt: skip

    def new() -> None:  # the kernel call of Plant.step, without its Python-side checks (as old())
        K.step_kernel(
            plant._par, plant._lti, plant._st, plant._rp, plant._ph, mode, sp, fx, plant._leak, plant._supf,
            plant._stuck, plant.n_sub, plant.dt, norec, False,
        )  # fmt: skip

    old()
    new()
    equal = True
    times: dict[str, list[float]] = {"old": [], "new": []}
    for _ in range(repeats):  # both from the same reset state, in alternation
        plant.reset()
        st[:], rp[:] = plant._st, plant._rp
        for name, fn in (("old", old), ("new", new)):
            c0 = time.thread_time()
            for _ in range(ticks):
                fn()
            times[name].append((time.thread_time() - c0) / ticks / n)
        equal &= bool(np.array_equal(st.view(np.int64), plant._st.view(np.int64)))
    return statistics.median(times["old"]), statistics.median(times["new"]), equal


def _compare(p: IEHAParams) -> dict[str, float]:
    run = simulate(p, 500, DriveMode.SPOOL_POSITION, p.E_max)
    ref = reference_model.solve(p, 0.5, lambda _t: p.E_max, t_eval=run["t"])
    dp, dp_ref = run["P_A"][:, 0] - run["P_B"][:, 0], ref["P_A"] - ref["P_B"]
    return {
        "ref_err_Y_rel_displacement": float(np.max(np.abs(run["Y"][:, 0] - ref["Y"])) / np.ptp(ref["Y"])),
        "ref_err_E_rel_Emax": float(np.max(np.abs(run["E"][:, 0] - ref["E"])) / p.E_max),
        "ref_err_peak_dP_rel": float(abs(dp.max() - dp_ref.max()) / dp_ref.max()),
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--horizon", type=float, default=0.1, help="s of the step experiment for the ratio")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--compare", action="store_true", help="also the model-vs-reference errors (0.5 s step)")
    args = ap.parse_args()
    p = IEHAParams()
    ticks = round(args.horizon / p.dt)
    single = _per_tick(1, p, ticks, args.repeats)
    single_state = _per_tick(1, p, ticks, args.repeats, with_state=True)
    batch = _per_tick(32, p, ticks, args.repeats)
    rest = _rest_vs_moving(p, ticks, args.repeats)
    kernels = {n: _old_vs_new(p, n, ticks, args.repeats) for n in (1, 16, 32)}
    c0, w0 = time.thread_time(), time.perf_counter()
    reference_model.solve(p, args.horizon, lambda _t: p.E_max)
    t_ref, t_ref_wall = time.thread_time() - c0, time.perf_counter() - w0
    res = {
        "us_per_tick_single": single[0] * 1e6,
        "us_per_tick_single_with_state": single_state[0] * 1e6,
        "us_per_tick_batch32": batch[0] * 1e6,
        "us_per_actuator_tick_batch32": batch[0] * 1e6 / 32,
        "horizon_s": args.horizon,
        "model_s_for_horizon_single": single[0] * ticks,
        "reference_s_for_horizon": t_ref,
        "speedup_vs_reference": t_ref / (single[0] * ticks),
        "realtime_factor_single": p.dt / single[0],
        "us_per_tick_setpoint0": rest["setpoint0"][0] * 1e6,
        "us_per_tick_neutral": rest["neutral"][0] * 1e6,
        "us_per_tick_moving_setpoint": rest["moving"][0] * 1e6,
        "ratio_setpoint0_vs_moving": rest["setpoint0"][0] / rest["moving"][0],
        "ratio_neutral_vs_moving": rest["neutral"][0] / rest["moving"][0],
        **{f"kernel_bc97102_us_per_actuator_tick_n{n}": o * 1e6 for n, (o, _, _) in kernels.items()},
        **{f"kernel_now_us_per_actuator_tick_n{n}": w * 1e6 for n, (_, w, _) in kernels.items()},
        **{f"kernel_speedup_n{n}": o / w for n, (o, w, _) in kernels.items()},
        "kernel_bits_equal": all(eq for _, _, eq in kernels.values()),
        "us_per_tick_single_wall": single[1] * 1e6,
        "us_per_actuator_tick_batch32_wall": batch[1] * 1e6 / 32,
        "us_per_tick_setpoint0_wall": rest["setpoint0"][1] * 1e6,
        "us_per_tick_moving_setpoint_wall": rest["moving"][1] * 1e6,
        "reference_s_for_horizon_wall": t_ref_wall,
        "speedup_vs_reference_wall": t_ref_wall / (single[1] * ticks),
        "n_sub": p.n_sub,
        "numba_disable_jit": os.environ.get("NUMBA_DISABLE_JIT", "0"),
        "load_average_1min": os.getloadavg()[0],
    }
    if args.compare:
        res.update(_compare(p))
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:40s} {v:.4g}" if isinstance(v, float) else f"{k:40s} {v}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
