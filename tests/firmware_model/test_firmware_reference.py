"""The compiled firmware (``firmware.Firmware`` over ``_firmware_kernel``) against the former Python
implementation (``reference_firmware.py``, kept verbatim): random sequences of commands (valid, invalid, NaN,
±inf, odd modes, missing setpoints), rejections, parameter reads and writes (guarded ones while ENABLED too)
and sensor readings (NaN, out of range, stuck, jumps, over-pressure, supply loss, overcurrent, soft limits,
end stops), fault resets. Every output and counter must be equal, floats bit for bit (NaN == NaN).

The same for whole devices: ``DeviceBatch.tick`` against the former tick loop over reference firmware objects,
and ``DeviceBatch.tick_io`` driven through ``io`` like the emulator against ``tick``."""

from __future__ import annotations

import dataclasses
import math
import struct

import numpy as np
import reference_firmware as ref
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_model.device import DeviceBatch, NodeInput
from firmware_model.firmware import INVALID_COMMAND_REASONS, REJECTION_REASONS, Firmware
from firmware_model.firmware_params import TICK_S, ActuatorLimits, FirmwareParams, ParamRequest
from firmware_model.plant import Plant
from firmware_model.plant_params import IEHAParams
from firmware_model.sensors import Sensors

LIM = ActuatorLimits()
NAN, INF = math.nan, math.inf


# ----------------------------------------------------------------------------------------- equality
def _bits(x: float) -> bytes:
    return struct.pack("<d", x)


def same(a: object, b: object) -> bool:
    """Equal, floats bit for bit except that any NaN equals any NaN; dicts/lists element-wise."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) or isinstance(b, float):
        a, b = float(a), float(b)
        return (math.isnan(a) and math.isnan(b)) or _bits(a) == _bits(b)
    return a == b and type(a) is type(b) if isinstance(a, bool | type(None)) else a == b


def assert_same(new: Firmware, old: ref.Firmware, where: str) -> None:
    for attr in ("state", "fault", "mode", "drive_mode"):
        a, b = getattr(new, attr), getattr(old, attr)
        assert a is b, f"{where}: {attr} {a!r} != {b!r}"  # the same IntEnum member
    for attr in ("fault_data", "setpoint", "drive_setpoint", "tick", "emergencies", "param_responses",
                 "rejections", "faults_raised"):  # fmt: skip
        a, b = getattr(new, attr), getattr(old, attr)
        assert same(a, b), f"{where}: {attr} {a!r} != {b!r}"
    assert same(new.counters(), old.counters()), f"{where}: counters\n{new.counters()}\n{old.counters()}"
    assert dataclasses.astuple(new.params) == dataclasses.astuple(old.params), where
    assert new.cause_active() == old.cause_active(), where


# ----------------------------------------------------------------------------------------- strategies
ODD = st.sampled_from([NAN, INF, -INF])
MODES = st.sampled_from([0.0, 1.0, 2.0, 0, 1, 2, -0.0, 1.5, 3.0, -1.0, NAN, INF, None])
RESETS = st.sampled_from([0.0, 1.0, 0.4, 0.5, 0.6, NAN, INF, -INF, None])
SETPOINTS = st.one_of(
    st.none(), ODD, st.floats(-1e-3, 1e-3), st.floats(-5.0, 5.0), st.sampled_from([4e-4, -4e-4, 3.0, -3.0])
)


@st.composite
def commands(draw: st.DrawFn) -> dict | None:
    kind = draw(st.sampled_from(["none", "none", "spool", "coil", "off", "reset", "odd"]))
    if kind == "none":
        return None
    if kind == "spool":
        return {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": draw(st.floats(-5e-4, 5e-4))}
    if kind == "coil":
        return {"Mode": 2.0, "FaultReset": 0.0, "CoilCurrentSetpoint": draw(st.floats(-4.0, 4.0))}
    if kind == "off":
        return {"Mode": 0.0, "FaultReset": 0.0}
    if kind == "reset":
        return {"Mode": 0.0, "FaultReset": 1.0}
    cmd = {"Mode": draw(MODES), "FaultReset": draw(RESETS), "SpoolPositionSetpoint": draw(SETPOINTS),
           "CoilCurrentSetpoint": draw(SETPOINTS), "Counter": 3.0}  # fmt: skip
    # a None setpoint counts as missing, like an absent one; FaultReset and Mode are numbers or absent
    return {k: v for k, v in cmd.items() if v is not None or ("Setpoint" in k and draw(st.booleans()))}


REASONS = st.sampled_from(REJECTION_REASONS + INVALID_COMMAND_REASONS + ("bogus",))
WIRE_VALUES = st.one_of(
    st.sampled_from([0.0, 1.0, 2.0, 3.0, 5.0, 7.0, 14.0, 20.0, 50.0, 98.0, 99.5, 150.0, 0.5, 1.5, 2.9, 10.0,
                     30.0, 45.0, 255.0, 300.0, 1000.0, -1.0, 1e6, NAN, INF]),
    st.floats(-10.0, 300.0),
)
REQUESTS = st.builds(
    ParamRequest,
    index=st.sampled_from([0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11, 200, 1.0, 1.5, NAN, INF]),
    access=st.sampled_from([0, 1, 1, 2, 7]),
    value=WIRE_VALUES,
)
KINDS = ("healthy", "healthy", "hold", "nan", "pos_out", "jump", "stuck", "over_p", "supply", "current",
         "end_stop", "soft_limit", "random", "edge", "edge")  # fmt: skip
ANY = st.floats(allow_nan=True, allow_infinity=True)
SEGMENT = st.tuples(st.sampled_from(KINDS), st.integers(1, 8), st.integers(0, 7), st.booleans(),
                    st.lists(ANY, min_size=8, max_size=8))  # fmt: skip
FW_PARAMS = st.builds(
    FirmwareParams,
    watchdog_timeout=st.sampled_from([0.001, 0.002, 0.005, 0.02]),
    e2e_max_consecutive_errors=st.integers(1, 6),
    boot_ticks=st.integers(0, 4),
    stuck_ticks=st.integers(1, 4),
    pressure_debounce_ticks=st.integers(1, 3),
    supply_debounce_ticks=st.integers(1, 3),
    limit_debounce_ticks=st.integers(1, 3),
    i2t_overload_time=st.sampled_from([0.002, 0.005, 0.5]),
)
HEALTHY = [0.05, 0.0, 2e5, 0.5e5, 0.0, 0.0, 0.0, LIM.p_supply_nominal]
_P = FirmwareParams().resolved(LIM)
#: readings exactly at a monitor's threshold (default parameters), per channel: the comparisons' boundaries
EDGES = (
    (LIM.y_min - _P.position_range_margin, LIM.y_max + _P.position_range_margin, _P.position_soft_limit_min,
     _P.position_soft_limit_max, LIM.y_min + _P.end_stop_zone, LIM.y_max - _P.end_stop_zone, -0.0),
    (_P.max_velocity, -_P.max_velocity, _P.limit_velocity_epsilon, -_P.end_stop_speed_max, 1.0, -1.0),
    (_P.pressure_limit, _P.pressure_reset_fraction * _P.pressure_limit,
     LIM.p_sensor_min - _P.pressure_range_margin, LIM.p_sensor_max - _P.pressure_range_margin),
    (_P.pressure_limit, _P.pressure_reset_fraction * _P.pressure_limit, 0.5e5, 2e5),
    (1.5 * LIM.x_max, -1.5 * LIM.x_max),
    (_P.stuck_eccentricity_fraction * LIM.e_max, -1.5 * LIM.e_max, 0.05 * LIM.e_max, -0.05 * LIM.e_max),
    (1.5 * LIM.i_max, _P.coil_current_limit, -2.0 * _P.coil_current_limit),
    (_P.supply_loss_fraction * LIM.p_supply_nominal, LIM.p_sensor_max - _P.pressure_range_margin),
)


def readings(kind: str, ch: int, flag: bool, rnd: list[float], prev: list[float]) -> list[float]:
    """The 8 readings (Firmware.step order) of one tick of a segment of ``kind``."""
    r = list(HEALTHY)
    if kind == "hold":
        r = list(prev)
    elif kind == "nan":
        r[ch] = NAN
    elif kind == "pos_out":
        r[0] = LIM.y_max + 0.01 if flag else LIM.y_min - 0.01
    elif kind == "jump":
        r[0] = prev[0] + (0.01 if flag else -0.003)
    elif kind == "stuck":  # 0.5 E_max: exactly the stuck monitor's threshold
        r[0], r[5] = prev[0], (0.8, 0.5, 0.3)[ch % 3] * LIM.e_max * (1 if flag else -1)
    elif kind == "over_p":
        r[2 if flag else 3] = 45e5
    elif kind == "supply":
        r[7] = 0.1 * LIM.p_supply_nominal
    elif kind == "current":
        r[6] = 2.5 if flag else -4.0
    elif kind == "end_stop":
        r[0], r[1] = (0.005, -1.0) if flag else (0.095, 1.0)
    elif kind == "soft_limit":
        r[0], r[1], r[5] = (0.003, -0.01, 0.0) if flag else (0.097, 0.0, 0.1 * LIM.e_max)
    elif kind == "edge":  # a threshold on one channel, the others as in the last tick (runs stay runs)
        r = list(prev)
        r[ch] = EDGES[ch][int(abs(rnd[0]) if math.isfinite(rnd[0]) else 0) % len(EDGES[ch])]
    elif kind == "random":
        r = [x if ch % 2 else r[k] + 1e-3 * (x if math.isfinite(x) else 1.0) for k, x in enumerate(rnd)]
    return r


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(params=FW_PARAMS, segments=st.lists(SEGMENT, min_size=1, max_size=12), data=st.data())
def test_compiled_firmware_equals_the_python_reference(params, segments, data):
    new = Firmware(3, dataclasses.replace(params), LIM)
    old = ref.Firmware(3, dataclasses.replace(params), LIM)
    assert_same(new, old, "after init")
    prev = list(HEALTHY)
    k = 0
    for kind, length, ch, flag, rnd in segments:
        for _ in range(length):
            r = readings(kind, ch, flag, rnd, prev)
            prev = r
            cmd = data.draw(commands())
            rej = data.draw(st.lists(REASONS, max_size=3) | st.just([]))
            req = data.draw(st.lists(REQUESTS, max_size=2) | st.just([]) | st.just([]))
            new.step(None if cmd is None else dict(cmd), list(rej), list(req), *r)
            old.step(None if cmd is None else dict(cmd), list(rej), list(req), *r)
            assert_same(new, old, f"tick {k} ({kind}; cmd {cmd}; rej {rej}; req {req}; readings {r})")
            k += 1


def test_the_reference_run_reaches_every_fault():
    """The strategies above can reach every fault code (so the comparison covers every path)."""
    seen: set[int] = set()
    p = FirmwareParams(boot_ticks=0, stuck_ticks=2, i2t_overload_time=0.002, e2e_max_consecutive_errors=2)
    spool = {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": 1e-4}
    for kind, flag, cmd, rej in [("healthy", True, None, ["crc"] * 2), ("healthy", True, {"Mode": NAN}, []),
                                 ("healthy", True, None, []), ("over_p", True, spool, []),
                                 ("supply", True, spool, []), ("current", True, spool, []),
                                 ("pos_out", True, spool, []), ("end_stop", True, spool, []),
                                 ("soft_limit", True, spool, [])]:  # fmt: skip
        new, old = Firmware(1, dataclasses.replace(p), LIM), ref.Firmware(1, dataclasses.replace(p), LIM)
        prev = list(HEALTHY)
        for t in range(40):
            r = readings(kind, 0, flag, [0.0] * 8, prev)
            prev = r
            c = spool if t < 2 else cmd
            new.step(c, rej if t >= 2 else [], [], *r)
            old.step(c, rej if t >= 2 else [], [], *r)
            assert_same(new, old, f"{kind} tick {t}")
            seen |= {int(e["FaultCode"]) for e in new.emergencies}
    assert seen == set(range(1, 10)), seen


# ----------------------------------------------------------------------------------------- whole devices
class ReferenceDevice:
    """The former ``DeviceBatch.tick``: Plant, Sensors, one reference Firmware per node stepped in Python."""

    def __init__(self, nodes: list[int], p: IEHAParams, seed: int, fwp: FirmwareParams) -> None:
        self.nodes = nodes
        self.plant = Plant([p] * len(nodes), len(nodes))
        self.sensors = Sensors([p] * len(nodes), len(nodes), seed=seed)
        lim = ActuatorLimits.from_plant_params(p)
        self.fw = [ref.Firmware(n, fwp, lim) for n in nodes]
        self.f_ext = np.zeros(len(nodes))
        self.meas = np.empty((9, len(nodes)))

    def tick(self, inputs: dict[int, NodeInput]) -> dict[int, dict]:
        for nid, inp in inputs.items():
            if inp.f_ext is not None:
                self.f_ext[self.nodes.index(nid)] = inp.f_ext
        plant = self.plant
        pos, vel, p_a, p_b, spool, ecc, i_coil, p_sup, temp = self.sensors.measure_into(
            plant._st, plant._T_oil_ro, self.meas
        ).tolist()
        out, drive, setp = {}, [], []
        for i, (nid, fw) in enumerate(zip(self.nodes, self.fw, strict=True)):
            inp = inputs.get(nid, NodeInput())
            fw.step(inp.command, inp.rejections, inp.param_requests,
                    pos[i], vel[i], p_a[i], p_b[i], spool[i], ecc[i], i_coil[i], p_sup[i])  # fmt: skip
            drive.append(fw.drive_mode)
            setp.append(fw.drive_setpoint)
            st_, tick = int(fw.state), fw.tick
            out[nid] = {
                "feedback": {"Position": pos[i], "Velocity": vel[i], "PressureA": p_a[i], "PressureB": p_b[i],
                             "State": st_, "Tick": tick},
                "diagnostics": {"Eccentricity": ecc[i], "SpoolPosition": spool[i], "CoilCurrent": i_coil[i],
                                "SupplyPressure": p_sup[i], "OilTemperature": temp[i]},
                "heartbeat": {"State": st_, "FaultCode": int(fw.fault), "UptimeMs": tick * TICK_S,
                              "FirmwareVersion": fw.version},
                "emergencies": fw.emergencies, "param_responses": fw.param_responses,
                "state": fw.state, "fault": fw.fault, "tick": tick,
            }  # fmt: skip
        plant.step_arrays(np.array(drive, dtype=np.int64), np.array(setp), self.f_ext)
        return out


DEV_COMMANDS = st.one_of(
    st.none(),
    st.builds(lambda x: {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": x}, st.floats(-4e-4, 4e-4)),
    st.builds(lambda x: {"Mode": 2.0, "FaultReset": 0.0, "CoilCurrentSetpoint": x}, st.floats(-3.0, 3.0)),
    st.just({"Mode": 0.0, "FaultReset": 1.0}),
    st.just({"Mode": 0.0, "FaultReset": 0.0}),
    st.builds(lambda m, r, s: {"Mode": m, "FaultReset": r, "SpoolPositionSetpoint": s,
                               "CoilCurrentSetpoint": s}, MODES.filter(lambda m: m is not None),
              RESETS.filter(lambda r: r is not None), ODD | st.floats(-1.0, 1.0)),
)
DEV_INPUT = st.builds(
    NodeInput,
    command=DEV_COMMANDS,
    rejections=st.lists(st.sampled_from(REJECTION_REASONS), max_size=2),
    param_requests=st.lists(REQUESTS, max_size=2) | st.just([]) | st.just([]),
    f_ext=st.none() | st.none() | st.floats(-2000.0, 2000.0),
)


NODES = [2, 5, 9]


def _load_io(dev: DeviceBatch, inputs: dict[int, NodeInput]) -> dict:
    """What the emulator does with ``dev.io``: the decoded signal values as they are, counts per reason."""
    io = dev.io
    preq = {}
    for nid, inp in inputs.items():
        c = dev.index(nid)
        if inp.f_ext is not None:
            io.f_ext[c] = inp.f_ext
        cmd = inp.command
        if cmd is not None:
            io.cmd[c] = 1
            io.mode[c] = cmd.get("Mode", NAN)
            io.reset[c] = cmd.get("FaultReset", 0.0)
            for key, val, has in (("SpoolPositionSetpoint", io.spool, io.has_spool),
                                  ("CoilCurrentSetpoint", io.current, io.has_current)):  # fmt: skip
                has[c] = key in cmd
                val[c] = cmd.get(key, 0.0)
        for r in inp.rejections:
            io.rej[c, REJECTION_REASONS.index(r)] += 1
        if inp.param_requests:
            preq[nid] = inp.param_requests
    return preq


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    fwp=FW_PARAMS,
    ticks=st.lists(st.dictionaries(st.sampled_from(NODES), DEV_INPUT, max_size=3), min_size=1, max_size=80),
    bias=st.sampled_from([None, ("position", 0.2), ("p_a", 60e5), ("supply_pressure", -9e5),
                          ("velocity", 20.0)]),
)
def test_device_tick_and_tick_io_equal_the_former_tick_loop(fwp, ticks, bias):
    nodes, p = NODES, IEHAParams()
    old = ReferenceDevice(nodes, p, 4, fwp)
    new = DeviceBatch(nodes, p, seed=4, firmware_params=fwp)
    arr = DeviceBatch(nodes, p, seed=4, firmware_params=fwp)
    for k, inputs in enumerate(ticks):
        if bias is not None and k == len(ticks) // 2:
            for d in (old, new, arr):
                d.sensors.bias[bias[0]][1] += bias[1]
        a = old.tick(inputs)
        b = new.tick(inputs)
        arr.tick_io(_load_io(arr, inputs) or None)
        io = arr.io
        assert io.tick == k
        for nid in nodes:
            o, n = a[nid], b[nid]
            got = {f: getattr(n, f) for f in o}
            assert same(got, o), f"tick {k} node {nid}:\n{got}\n{o}"
            assert n.state is o["state"] and n.fault is o["fault"]
            c = arr.index(nid)
            fb, dg = o["feedback"], o["diagnostics"]
            want = [fb["Position"], fb["Velocity"], fb["PressureA"], fb["PressureB"], dg["SpoolPosition"],
                    dg["Eccentricity"], dg["CoilCurrent"], dg["SupplyPressure"], dg["OilTemperature"]]
            assert same(io.meas[:, c].tolist(), want), f"tick {k} node {nid}: io.meas"
            em = [{"FaultCode": int(e[0]), "FaultData": e[1]} for e in io.emerg[c, : io.n_emerg[c]].tolist()]
            assert same(em, o["emergencies"]), f"tick {k} node {nid}: io emergencies {em}"
            assert (int(io.state[c]), int(io.fault[c])) == (int(o["state"]), int(o["fault"]))
            assert same(float(io.fault_data[c]), new.node(nid).fault_data)
            assert same(io.param_responses.get(nid, []), o["param_responses"])
            assert int(io.version[c]) == o["heartbeat"]["FirmwareVersion"]
            assert same(new.counters(nid), old.fw[nodes.index(nid)].counters())
            assert same(arr.counters(nid), old.fw[nodes.index(nid)].counters())
            assert new.feedback_divider(nid) == old.fw[nodes.index(nid)].params.feedback_rate_divider
            assert arr.e2e_max_counter_delta(nid) == old.fw[nodes.index(nid)].params.e2e_max_counter_delta
        assert not io.cmd.any() and not io.rej.any()  # cleared by the tick
    assert same(new.plant._st.tolist(), old.plant._st.tolist())
    assert same(arr.plant._st.tolist(), old.plant._st.tolist())


def test_fault_reset_decisions_on_odd_readings_equal_the_reference():
    """Every fault, then a reset command on a reading that is NaN, ±inf or at a threshold in each channel:
    the decision (cleared or refused, what is raised next) is the reference's."""
    p = FirmwareParams(boot_ticks=0, stuck_ticks=2, i2t_overload_time=0.002, e2e_max_consecutive_errors=2)
    spool = {"Mode": 1.0, "FaultReset": 0.0, "SpoolPositionSetpoint": 1e-4}
    off, reset = {"Mode": 0.0, "FaultReset": 0.0}, {"Mode": 0.0, "FaultReset": 1.0}
    runs = 0
    for kind, cmd, rej in [("healthy", None, ["crc"] * 2), ("healthy", {"Mode": NAN}, []),
                           ("healthy", None, []), ("over_p", spool, []), ("supply", spool, []),
                           ("current", spool, []), ("pos_out", spool, []), ("end_stop", spool, []),
                           ("soft_limit", spool, []), ("stuck", spool, [])]:  # fmt: skip
        for ch in range(8):
            for value in (NAN, INF, -INF, *EDGES[ch]):
                new = Firmware(1, dataclasses.replace(p), LIM)
                old = ref.Firmware(1, dataclasses.replace(p), LIM)
                prev = list(HEALTHY)
                for t in range(30):
                    r = readings(kind, 0, True, [0.0] * 8, prev)
                    prev = r
                    c = spool if t < 2 else cmd
                    for fw in (new, old):
                        fw.step(c, rej if t >= 2 else [], [], *r)
                    if new.state == 3:
                        break
                assert_same(new, old, f"{kind}: to the fault")
                r = list(prev)
                r[ch] = value
                for k, c in enumerate((off, reset, off, reset, off)):
                    for fw in (new, old):
                        fw.step(c, [], [], *r)
                    assert_same(new, old, f"{kind}: reset {k} with reading {ch} = {value}")
                runs += 1
    assert runs > 300
