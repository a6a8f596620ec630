"""firmware_model.warmup: after it, no code path of the emulator or the model compiles anything new."""

from __future__ import annotations

from firmware_model import warmup as W


def _signatures() -> dict[str, int]:
    return {k: len(d.signatures) for k, d in W.dispatchers().items()}


def test_warmup_covers_every_kernel_signature_the_runtime_uses():
    W.warmup()
    names = set(W.kernels())
    # the compiled kernels: one cache index file each (the component functions are inlined into them)
    entry = {"_kernel.step_kernel", "_kernel.init_pistons", "_kernel.check_inputs", "sensors._measure_kernel",
             "_firmware_kernel.firmware_step"}
    assert entry <= names
    assert len(W.dispatchers()) > len(names)
    before = _signatures()
    # the entry points called from Python have their signatures now (inlined functions never get one)
    assert all(before[k] >= 1 for k in entry) and before["sensors._measure_kernel"] == 3

    from emulator.api import Emulator
    from firmware_model.plant import Plant, simulate
    from firmware_model.plant_params import IEHAParams
    from firmware_model.sensors import Sensors

    with Emulator(bus=None, mode="fast", nodes=[1, 2], seed=3) as emu:
        emu.step(300)
        emu.set_external_force(1, 100.0)
        emu.inject("sensor_bias", node=1, sensor="position", value=1e-3, duration_ticks=3)
        emu.inject("sensor_stuck", node=2, sensor="p_a", duration_ticks=3)
        emu.step(20)
    with Emulator(bus=None, mode="lockstep", nodes=[1]) as emu:
        emu.step(10)
    p = IEHAParams()
    plant = Plant([p, p])
    plant.spool_stuck = [True, False]
    plant.step([1, 2], [1e-5, 0.1], [0.0, 10.0], record=True)
    Sensors([p, p], 2).measure(plant.state)
    simulate(p, 5, drive_mode=1, setpoint=1e-5)
    assert _signatures() == before  # nothing compiled after the warm-up


def test_warmup_reports_a_warm_cache_as_warm():
    W.warmup()
    assert W.cache_is_warm()  # the compile just above (or an earlier one) wrote every index file
