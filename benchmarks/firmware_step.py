"""Cost of the device firmware per tick, side by side in one run: the former Python firmware (one object per
node, ``tests/firmware_model/reference_firmware.py``) against the compiled batch (``_firmware_kernel``: one
call for all nodes), at 1 and 16 nodes; and the whole device tick (``DeviceBatch.tick_io``) against the plant
alone, which is what the firmware path should cost little more than.

    .venv/bin/python benchmarks/firmware_step.py [--json] [--nodes 1 16] [--ticks 1000] [--repeat 7]

Every node gets a valid SPOOL_POSITION command every tick on healthy fixed readings after the boot, so the
firmware runs its full path (monitors, command, watchdog) and stays ENABLED. Figures are medians over
``--repeat`` runs of ``--ticks`` ticks in this thread's CPU time (``time.thread_time``; the machine is shared,
compare the ratios of one run; the measurements take turns run by run):

- ``python_fw_us``: ``reference_firmware.Firmware.step`` of every node (the former per-node path);
- ``compiled_fw_us``: the emulator's path through the arrays: latch the command (``io.cmd[:] = 1``; the
  signal values stay from the tick before) and one ``FirmwareBatch.step()`` for all nodes;
- ``compiled_view_us``: ``Firmware.step`` of every node through its view (the standalone per-node API);
- ``plant_us``: ``Plant.step_arrays`` alone (its own plant, the same setpoints as the device's: a slow
  ±0.05 mm sine); ``sensors_us``: ``Sensors.measure_into`` alone;
- ``tick_io_us``: ``DeviceBatch.tick_io`` (sensors + firmware + plant) with the command latched and the
  sine's setpoint written into ``io.spool``;
- ``tick_us``: ``DeviceBatch.tick`` (the dict path: NodeInput in, NodeOutput out).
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests" / "firmware_model"))  # the reference implementation is a test helper

FIGURES = ("python_fw_us", "compiled_fw_us", "compiled_view_us", "plant_us", "sensors_us", "tick_io_us",
           "tick_us")  # fmt: skip


def _timed(fns: dict, ticks: int, repeat: int) -> dict[str, float]:
    """Median µs per call of each function over ``repeat`` runs of ``ticks`` calls (thread CPU time); the
    functions take turns run by run, so a change of the machine's load hits all of them alike."""
    runs: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeat):
        for name, fn in fns.items():
            t0 = time.thread_time()
            for _ in range(ticks):
                fn()
            runs[name].append((time.thread_time() - t0) / ticks * 1e6)
    return {name: statistics.median(r) for name, r in runs.items()}


def measure(n: int, ticks: int, repeat: int) -> dict[str, float]:
    import numpy as np
    import reference_firmware as ref

    from firmware_model import _firmware_kernel as K
    from firmware_model.device import DeviceBatch, NodeInput
    from firmware_model.firmware import FirmwareBatch
    from firmware_model.firmware_params import ActuatorLimits
    from firmware_model.plant import Plant
    from firmware_model.plant_params import IEHAParams
    from firmware_model.types import DeviceState

    p = IEHAParams()
    nodes = list(range(1, n + 1))
    lim = ActuatorLimits.from_plant_params(p)
    cmd = {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": 2e-5}
    rd = (0.05, 1e-3, 2e5, 1e5, 2e-5, 2e-5, 0.01, p.P_s)
    fns = {}

    # the former Python firmware, one object per node
    old = [ref.Firmware(nid, None, lim) for nid in nodes]
    views = FirmwareBatch(nodes, [None] * n, [lim] * n).members
    for _ in range(60):
        for fw in old:
            fw.step(cmd, (), (), *rd)
        for fw in views:
            fw.step(cmd, (), (), *rd)
    assert all(fw.state == DeviceState.ENABLED for fw in old + views), "not ENABLED: the benchmark is wrong"

    def python_fw() -> None:
        for fw in old:
            fw.step(cmd, (), (), *rd)

    fns["python_fw_us"] = python_fw

    def compiled_view() -> None:
        for fw in views:
            fw.step(cmd, (), (), *rd)

    fns["compiled_view_us"] = compiled_view

    # the compiled batch through its arrays, as the emulator drives DeviceBatch.io
    fwb = FirmwareBatch(nodes, [None] * n, [lim] * n)
    fwb.meas[:8] = np.array(rd)[:, None]
    fwb.cf[K.CF_MODE], fwb.cf[K.CF_RESET], fwb.cf[K.CF_SPOOL] = 1.0, 0.0, 2e-5
    fwb.ci[K.CI_HAS_SPOOL] = 1
    latch = fwb.ci[K.CI_CMD]

    def compiled_fw() -> None:
        latch[:] = 1
        fwb.step()

    for _ in range(60):
        compiled_fw()
    assert (fwb.I[K.I_STATE] == int(DeviceState.ENABLED)).all()
    fns["compiled_fw_us"] = compiled_fw

    # whole device ticks vs the plant alone
    dev = DeviceBatch(nodes, p, seed=1)
    io = dev.io
    io.mode[:], io.reset[:], io.spool[:], io.has_spool[:] = 1.0, 0.0, 2e-5, 1

    sine = [5e-5 * math.sin(2 * math.pi * k / 1000.0) for k in range(1000)]  # ±0.05 mm, 1 Hz: no end stop
    kio = [0]

    def tick_io() -> None:
        io.spool[:] = sine[kio[0] % 1000]
        kio[0] += 1
        io.cmd[:] = 1
        dev.tick_io()

    for _ in range(60):
        tick_io()
    assert (io.state == int(DeviceState.ENABLED)).all(), "nodes not ENABLED: the benchmark is wrong"
    fns["tick_io_us"] = tick_io
    kt = [0]
    cmds = [{nid: NodeInput(command={**cmd, "SpoolPositionSetpoint": x}) for nid in nodes} for x in sine]

    def tick() -> None:
        dev.tick(cmds[kt[0] % 1000])
        kt[0] += 1

    fns["tick_us"] = tick

    sensors = dev.sensors
    plant = Plant([p] * n, n)  # the plant alone, its own instance on the same setpoints
    mode = np.full(n, 1, dtype=np.int64)
    setp = np.zeros(n)
    fx = np.zeros(n)
    kp = [0]

    def plant_step() -> None:
        setp[:] = sine[kp[0] % 1000]
        kp[0] += 1
        plant.step_arrays(mode, setp, fx)

    fns["plant_us"] = plant_step
    meas = np.empty((9, n))
    fns["sensors_us"] = lambda: sensors.measure_into(plant._st, plant._T_oil_ro, meas)
    out = _timed(fns, ticks, repeat)
    # the same inputs gave the same outputs on both per-node paths (a benchmark of a wrong path is worthless)
    assert all(a.counters() == b.counters() for a, b in zip(views, old, strict=True))
    assert all(fw.state == DeviceState.ENABLED for fw in old + views + dev.firmware)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    ap.add_argument("--nodes", type=int, nargs="+", default=[1, 16])
    ap.add_argument("--ticks", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=7)
    args = ap.parse_args(argv)
    load = os.getloadavg()
    res = {str(n): measure(n, args.ticks, args.repeat) for n in args.nodes}
    for r in res.values():
        r["python_over_compiled"] = r["python_fw_us"] / r["compiled_fw_us"]
        r["tick_io_over_plant"] = r["tick_io_us"] / r["plant_us"]
        r["firmware_share_of_tick_io"] = r["compiled_fw_us"] / r["tick_io_us"]
    if args.json:
        print(json.dumps({"loadavg": load, "results": res}, indent=2))
        return 0
    print(f"median CPU µs per tick ({args.repeat} x {args.ticks} ticks); load average {load[0]:.2f}")
    print(f"{'figure':<26}" + "".join(f"{n + ' node' + ('s' if n != '1' else ''):>12}" for n in res))
    for f in (*FIGURES, "python_over_compiled", "tick_io_over_plant", "firmware_share_of_tick_io"):
        print(f"{f:<26}" + "".join(f"{res[n][f]:12.2f}" for n in res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
