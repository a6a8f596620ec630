"""Cost of the device firmware per tick, side by side in one run: the former Python firmware (one object per
node, ``tests/firmware_model/reference_firmware.py``) against the compiled batch (``_firmware_kernel``: one
call for all nodes), at 1 and 16 nodes; and the whole device tick (``DeviceBatch.tick_io``) against the plant
alone, which is what the firmware path should cost little more than.

    .venv/bin/python benchmarks/firmware_step.py [--json] [--nodes 1 16] [--ticks 1000] [--repeat 7]

Every node gets a valid SPOOL_POSITION command every tick on healthy fixed readings after the boot, so the
firmware runs its full path (monitors, command, watchdog) and stays ENABLED. Figures are medians over
``--repeat`` runs of ``--ticks`` ticks in this thread's CPU time (``time.thread_time``; the machine is shared,
compare the ratios of one run):

- ``python_fw_us``: ``reference_firmware.Firmware.step`` of every node (the former per-node path);
- ``compiled_fw_us``: the emulator's path through the arrays: latch the command (``io.cmd[:] = 1``; the
  signal values stay from the tick before) and one ``FirmwareBatch.step()`` for all nodes;
- ``compiled_view_us``: ``Firmware.step`` of every node through its view (the standalone per-node API);
- ``plant_us``: ``Plant.step_arrays`` alone; ``sensors_us``: ``Sensors.measure_into`` alone;
- ``tick_io_us``: ``DeviceBatch.tick_io`` (sensors + firmware + plant) with the command latched as above;
- ``tick_us``: ``DeviceBatch.tick`` (the dict path: NodeInput in, NodeOutput out).
"""

from __future__ import annotations

import argparse
import json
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


def _timed(fn, ticks: int, repeat: int) -> float:
    """Median µs per call of ``fn`` over ``repeat`` runs of ``ticks`` calls (thread CPU time)."""
    runs = []
    for _ in range(repeat):
        t0 = time.thread_time()
        for _ in range(ticks):
            fn()
        runs.append((time.thread_time() - t0) / ticks * 1e6)
    return statistics.median(runs)


def measure(n: int, ticks: int, repeat: int) -> dict[str, float]:
    import numpy as np
    import reference_firmware as ref

    from firmware_model import _firmware_kernel as K
    from firmware_model.device import DeviceBatch, NodeInput
    from firmware_model.device_params import ActuatorLimits
    from firmware_model.firmware import FirmwareBatch
    from firmware_model.params import IEHAParams
    from firmware_model.types import DeviceState

    p = IEHAParams()
    nodes = list(range(1, n + 1))
    lim = ActuatorLimits.from_plant_params(p)
    cmd = {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": 2e-5}
    rd = (0.05, 1e-3, 2e5, 1e5, 2e-5, 2e-5, 0.01, p.P_s)
    out: dict[str, float] = {}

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

    out["python_fw_us"] = _timed(python_fw, ticks, repeat)

    def compiled_view() -> None:
        for fw in views:
            fw.step(cmd, (), (), *rd)

    out["compiled_view_us"] = _timed(compiled_view, ticks, repeat)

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
    out["compiled_fw_us"] = _timed(compiled_fw, ticks, repeat)
    # the same inputs give the same outputs on both paths (a benchmark of a wrong path would be worthless)
    assert all(a.counters() == b.counters() for a, b in zip(views, old, strict=True))

    # whole device ticks vs the plant alone
    dev = DeviceBatch(nodes, p, seed=1)
    io = dev.io
    io.mode[:], io.reset[:], io.spool[:], io.has_spool[:] = 1.0, 0.0, 2e-5, 1

    def tick_io() -> None:
        io.cmd[:] = 1
        dev.tick_io()

    for _ in range(60):
        tick_io()
    assert (io.state == int(DeviceState.ENABLED)).all(), "nodes not ENABLED: the benchmark is wrong"
    out["tick_io_us"] = _timed(tick_io, ticks, repeat)
    inputs = {nid: NodeInput(command=cmd) for nid in nodes}
    out["tick_us"] = _timed(lambda: dev.tick(inputs), ticks, repeat)

    plant, sensors = dev.plant, dev.sensors
    mode = np.full(n, 1, dtype=np.int64)
    setp = np.full(n, 2e-5)
    fx = np.zeros(n)
    out["plant_us"] = _timed(lambda: plant.step_arrays(mode, setp, fx), ticks, repeat)
    meas = np.empty((9, n))
    out["sensors_us"] = _timed(lambda: sensors.measure_into(plant._st, plant._T_oil_ro, meas), ticks, repeat)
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
