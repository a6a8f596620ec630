"""One study run: the in-process emulator and a joint controller on a simulated-time network.

Why not the emulator's own fast or lock-step loop: there every frame of a tick is delivered before the
controller runs, so sub-tick timing (a Feedback sent 300 µs late by ``tx_jitter``, a controller that wakes
up 200 µs late, a 700 µs command latency) cannot change anything. Here every frame has an arrival time in
integer nanoseconds of simulated time:

* device tick k runs at t_k = k·T (T = 1/rate) on the Commands that arrived by t_k (the Engine's lock-step
  contract: the last valid Command of the window is latched); its frames leave at t_k + offset (the Engine's
  transmit faults and ``bus_timing``) and arrive one wire time later (``Engine.wire_ns``, 1 Mbit/s);
* the controller's activation j is at a_j = j·T_c + φ + δ_j (its own period T_c, phase φ and seeded period
  jitter δ_j on absolute deadlines, as ``ieha-ctl track`` schedules); it sees the frames that arrived by a_j,
  and its Commands arrive at a_j + latency_j + wire time.

The controller talks to the device through :class:`host_tools.client.IEHAClient` (the one robot-side
client: E2E-correct Commands, decoded Feedback) on :class:`SimBus`, a python-can-like bus in simulated time.
A run is a pure function of its spec: the Engine's noise and faults draw from the run's seed, the
controller's timing from a separate stream of the same seed, so a run is bit-reproducible on any machine
and under any load. Errors are measured on the plant's true position, not on what the sensor reported.
"""

from __future__ import annotations

import heapq
import importlib
import itertools
import math
import os
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from dbc.errors import IEHAError

#: Device states / fault codes by number (the DBC value tables, as ``host_tools.track`` names them).
from ..track import FAULT_NAMES, STATE_NAMES

ENABLED = 2
METRICS = (
    "rms_error_m",
    "max_error_m",
    "final_error_m",
    "settling_time_s",
    "overshoot_pct",
    "missed_feedback",
    "stale_samples",
    "e2e_rejections_host",
    "e2e_rejections_device",
    "commands_superseded",
    "faults_raised",
    "final_state",
    "final_fault",
)
#: What this worker process has loaded and run (``worker_info``): proof that the DBC codec and the numba
#: kernels are loaded once per worker, not once per run.
_WORKER: dict[str, Any] = {"runs": 0, "codecs": set(), "warm_s": None}


class RunError(IEHAError, RuntimeError):
    """A run that could not be done as specified (the device never enabled, a controller raised)."""


class SimBus:
    """The controller's bus in simulated time (the subset of ``can.BusABC`` that IEHAClient uses).

    ``send`` queues a frame for the device (the loop stamps its arrival after the activation); ``recv``
    returns, in arrival order, the device frames that have arrived by ``now_ns``, never waiting: in
    simulated time nothing more can arrive while the controller runs.
    """

    def __init__(self) -> None:
        self.now_ns = 0
        self.sent: list[Any] = []
        self._rx: list[tuple[int, int, Any]] = []
        self._seq = itertools.count()

    def send(self, msg: Any, timeout: float | None = None) -> None:
        self.sent.append(msg)

    def deliver(self, arrival_ns: int, msg: Any) -> None:
        heapq.heappush(self._rx, (arrival_ns, next(self._seq), msg))

    def recv(self, timeout: float | None = None) -> Any:
        rx = self._rx
        if rx and rx[0][0] <= self.now_ns:
            t, _, msg = heapq.heappop(rx)
            msg.timestamp = t * 1e-9
            return msg
        return None

    def shutdown(self) -> None:
        self._rx.clear()


# ------------------------------------------------------------------------------------------- controllers


class PIDController:
    """The built-in controller: ``ieha-ctl track``'s PID with velocity feed-forward
    (``host_tools.controller``), as a step function of the same form as a user's."""

    def __init__(self, nodes: list[int], dt: float, **gains: float) -> None:
        from ..controller import Gains, PositionController

        self.nodes = nodes
        self.pid = PositionController(len(nodes), Gains(**gains), dt=dt)

    def __call__(self, client: Any, t: float, ref: dict[int, tuple[float, float]]) -> None:
        fb = client.feedback
        y = np.array([fb[n]["Position"] for n in self.nodes])
        v = np.array([fb[n]["Velocity"] for n in self.nodes])
        y_ref = np.array([ref[n][0] for n in self.nodes])
        v_ref = np.array([ref[n][1] for n in self.nodes])
        x = self.pid.update(y_ref, v_ref, y, v)
        for n, xi in zip(self.nodes, x, strict=True):
            client.spool(n, float(xi))


def import_callable(target: str, sys_path: list[str] | None = None) -> Callable[..., Any]:
    """``module:function`` -> the function (the study file's directory first on sys.path)."""
    for p in reversed(sys_path or []):
        if p not in sys.path:
            sys.path.insert(0, p)
    mod_name, sep, attr = target.partition(":")
    if not sep or not mod_name or not attr:
        raise ValueError(f"{target!r} is not module:function")
    mod = importlib.import_module(mod_name)
    obj: Any = mod
    for part in attr.split("."):
        obj = getattr(obj, part)
    if not callable(obj):
        raise TypeError(f"{target} is not callable")
    return obj


def source_hash(obj: Any) -> str:
    """SHA-256 of the file that defines ``obj`` ("" if it has none, e.g. a builtin)."""
    import hashlib
    import inspect

    try:
        path = inspect.getsourcefile(obj)
    except TypeError:
        return ""
    if not path:
        return ""
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def make_controller(spec: dict[str, Any], nodes: list[int], dt: float) -> Callable[..., Any]:
    """The step function of one run: the built-in PID, or the user's factory ``f(nodes, dt, **params)``."""
    c = spec["controller"]
    if c["type"] == "pid":
        return PIDController(nodes, dt, **c["params"])
    factory = import_callable(c["callable"], spec.get("sys_path"))
    if c.get("source_sha256") and source_hash(factory) != c["source_sha256"]:
        # a long-lived worker imported an older version of the module: this run is for the edited one
        importlib.reload(sys.modules[factory.__module__])
        factory = import_callable(c["callable"], spec.get("sys_path"))
    step = factory(list(nodes), dt, **c["params"])
    if not callable(step):
        raise TypeError(f"{c['callable']} returned {type(step).__name__}, not a step(client, t, ref)")
    return step


# ------------------------------------------------------------------------------------------- timing


class ControllerClock:
    """Activation times and command latencies of the controller [ns], from their own seeded stream."""

    def __init__(self, timing: dict[str, Any], seed: int) -> None:
        self.period_ns = round(1e9 / timing["rate_hz"])
        self.phase_ns = round(timing["phase_us"] * 1e3)
        self.jitter_us = float(timing["period_jitter_us"])
        self.uniform = timing["period_jitter_distribution"] == "uniform"
        self.latency_us = float(timing["latency_us"])
        self.latency_jitter_us = float(timing["latency_jitter_us"])
        self.rng = np.random.default_rng([int(seed), 0xC7B1])
        self._j = 0
        self._last = -1

    def next_activation(self) -> int:
        """a_j on absolute deadlines; never before a_{j−1} (a late wake-up does not reorder the loop)."""
        nominal = self._j * self.period_ns + self.phase_ns
        self._j += 1
        d = 0.0
        if self.jitter_us > 0:
            if self.uniform:
                d = self.rng.uniform(-self.jitter_us, self.jitter_us)
            else:
                d = self.rng.normal(0.0, self.jitter_us)
        a = max(nominal + round(d * 1e3), self._last + 1, 0)
        self._last = a
        return a

    def latency_ns(self) -> int:
        lat = self.latency_us
        if self.latency_jitter_us > 0:
            lat += self.rng.normal(0.0, self.latency_jitter_us)
        return max(0, round(lat * 1e3))


# ------------------------------------------------------------------------------------------- the run


def _emulator(spec: dict[str, Any], preamble_ticks: int):
    from emulator.api import Emulator
    from emulator.faults import make_fault
    from emulator.model import FirmwareParams, IEHAParams

    rate = float(spec["rate_hz"])
    faults = []
    for i, entry in enumerate(spec["faults"]):
        f = make_fault(entry, rate, where=f"fault #{i + 1}")
        f.start_tick += preamble_ticks  # study times count from the start of the tracking window
        faults.append(f)
    params = IEHAParams().replace(**spec["plant"]) if spec["plant"] else None
    fw = FirmwareParams(**spec["firmware"]) if spec["firmware"] else None
    emu = Emulator(
        bus=None,
        nodes=spec["nodes"],
        mode=spec["mode"],
        params=params,
        firmware_params=fw,
        seed=int(spec["seed"]),
        faults=faults,
        rate=rate,
        bus_timing=bool(spec.get("bus_timing", False)),
    )
    return emu.start()


def run_one(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one study point with one seed; the row of the results table (a failed run: status + error)."""
    t0 = time.perf_counter()
    row: dict[str, Any] = {"run_id": spec["run_id"], "status": "ok", "error": ""}
    try:
        row.update(simulate(spec))
    except Exception as e:  # a failing run is a row of the table, never the end of the study
        row.update({k: math.nan for k in METRICS})
        row.update(status="failed", error=f"{type(e).__name__}: {e}".splitlines()[0][:300])
        row["final_state"] = row["final_fault"] = ""
    row["run_time_s"] = time.perf_counter() - t0
    _WORKER["runs"] += 1
    return row


def simulate(spec: dict[str, Any]) -> dict[str, Any]:
    """The closed loop of one run (module docstring); returns the metrics."""
    nodes = [int(n) for n in spec["nodes"]]
    rate = float(spec["rate_hz"])
    T = round(1e9 / rate)
    duration = float(spec["duration_s"])
    P = max(1, round(spec["preamble_s"] * rate))  # boot + enable, before the window (no study faults yet)
    n_win = max(1, round(duration * rate))
    emu = _emulator(spec, P)
    try:
        return _loop(spec, emu, nodes, T, duration, P, n_win)
    finally:
        emu.stop()


def _loop(
    spec: dict[str, Any], emu: Any, nodes: list[int], T: int, duration: float, P: int, n_win: int
) -> dict[str, Any]:
    """Device ticks and controller activations in time order (module docstring); the metrics."""
    from ..client import IEHAClient
    from ..trajectories import Step, parse

    eng = emu.engine
    bus = SimBus()
    client = IEHAClient(bus, nodes, mode="lockstep", fd=False, e2e_max_delta=3)
    _WORKER["codecs"].update({id(eng.codec), id(client.codec)})
    timing = spec["controller"]["timing"]
    clock = ControllerClock(timing, spec["seed"])
    dt_c = clock.period_ns * 1e-9
    step = make_controller(spec, nodes, dt_c)
    trajs = {n: parse(spec["trajectory"][str(n)], duration) for n in nodes}
    plant = eng.device.plant  # its ``state``: a snapshot of the true state after the last tick
    idx = [eng.device.index(n) for n in nodes]
    lockstep = spec["mode"] == "lockstep"
    wire = eng.wire_ns

    inbox: list[tuple[int, int, Any]] = []  # Commands on their way to the device: (arrival, seq, msg)
    seq = itertools.count()
    origin: np.ndarray | None = None
    t_win0 = P * T  # start of the tracking window [ns]
    y_true = np.zeros((n_win, len(nodes)))
    stale = 0
    a = clock.next_activation()
    total = P + n_win
    for k in range(total):
        t_k = k * T
        while a < t_k:  # controller activations before this device tick
            bus.now_ns = a
            before = [len(client.history[n]) for n in nodes]
            client.poll(0.0)
            if a >= t_win0:
                if origin is None:
                    missing = [n for n in nodes if client.state(n) != ENABLED]
                    if missing:
                        raise RunError(
                            f"node {missing[0]} not ENABLED after the {spec['preamble_s']:g} s preamble "
                            f"(state {client.state(missing[0])}, fault {client.fault_code(missing[0])})"
                        )
                    origin = np.array([client.feedback[n]["Position"] for n in nodes])
                else:
                    stale += sum(len(client.history[n]) == b for n, b in zip(nodes, before, strict=True))
                t = (a - t_win0) * 1e-9
                ref = {}
                for j, n in enumerate(nodes):
                    y_r, v_r = trajs[n].sample(t)
                    ref[n] = (float(y_r) + float(origin[j]), float(v_r))
                step(client, t, ref)
            else:
                for n in nodes:  # preamble: wait out BOOT, enable by commanding SPOOL_POSITION X* = 0
                    client.spool(n, 0.0)
            if bus.sent:
                t_send = a + clock.latency_ns()
                for msg in bus.sent:  # one after another on the wire
                    t_send += wire(msg)
                    heapq.heappush(inbox, (t_send, next(seq), msg))
                bus.sent = []
            a = clock.next_activation()
        frames = []
        while inbox and inbox[0][0] <= t_k:
            frames.append(heapq.heappop(inbox)[2])
        if lockstep:
            frames.append(eng.codec.encode("Sync", 0, {"SyncCounter": k % 65536}))
        for off, msg in eng.tick_scheduled(frames):
            bus.deliver(t_k + off + wire(msg), msg)
        w = k - P
        if w >= 0:  # the plant state after tick k is at t_{k+1}
            y_true[w] = plant.state.Y[idx]
    if origin is None:
        raise RunError("the controller never ran in the tracking window (controller rate too low?)")
    t_ref = (np.arange(n_win) + 1) * (T * 1e-9)
    y_ref = np.stack([trajs[n].sample(t_ref)[0] for n in nodes], axis=1) + origin
    err = y_ref - y_true
    abs_e = np.abs(err)
    band = spec["metrics"]["settle_band_m"]
    if band is None:
        peak = float(np.max(np.abs(y_ref - origin))) if y_ref.size else 0.0
        band = max(0.02 * peak, 1e-5)
    out = np.nonzero((abs_e > band).any(axis=1))[0]
    if not len(out):
        settling = 0.0
    elif out[-1] == n_win - 1:
        settling = math.nan  # not settled by the end of the window
    else:
        settling = float(t_ref[out[-1] + 1])
    overshoot = math.nan
    steps = [trajs[n] for n in nodes if isinstance(trajs[n], Step) and trajs[n].amplitude]
    if len(steps) == len(nodes):
        ov = []
        for j, n in enumerate(nodes):
            s = trajs[n]
            after = t_ref >= s.t0
            beyond = (y_true[after, j] - (origin[j] + s.amplitude)) * math.copysign(1.0, s.amplitude)
            ov.append(max(0.0, float(beyond.max(initial=0.0))) / abs(s.amplitude) * 100.0)
        overshoot = max(ov)
    bus.now_ns = 1 << 62  # what is still on the wire arrives: only what never came counts as missed
    client.poll(0.0)
    c = eng.counters
    accepted = sum(len(client.history[n]) for n in nodes)
    missed = max(0, int(c.get("tx.Feedback", 0)) - accepted)
    dev_rej = sum(v for key, v in c.items() if key.startswith("rx.rejected."))
    states = [emu.state(n) for n in nodes]
    worst = max(states, key=lambda s: (int(s["state"]) == 3, int(s["fault"])))
    return {
        "rms_error_m": float(np.sqrt(np.mean(err**2, axis=0)).max()),
        "max_error_m": float(abs_e.max()),
        "final_error_m": float(abs_e[-1].max()),
        "settling_time_s": settling,
        "overshoot_pct": overshoot,
        "missed_feedback": int(missed),
        "stale_samples": int(stale),
        "e2e_rejections_host": int(sum(client.rejections.values())),
        "e2e_rejections_device": int(dev_rej),
        "commands_superseded": int(c.get("rx.command_superseded", 0)),
        "faults_raised": len(client.emergencies),
        "final_state": STATE_NAMES.get(int(worst["state"]), str(worst["state"])),
        "final_fault": FAULT_NAMES.get(int(worst["fault"]), str(worst["fault"])),
    }


def warm() -> dict[str, Any]:
    """Load the DBC codecs and compile the numba kernels in this process (a Dask worker's set-up), so that
    no run pays for them; returns :func:`worker_info`."""
    if _WORKER["warm_s"] is None:
        t0 = time.perf_counter()
        from dbc.codec import shared_codec
        from emulator.api import Emulator

        shared_codec(False)
        with Emulator(bus=None, nodes=[1], mode="fast") as emu:
            emu.step(5)
        _WORKER["warm_s"] = time.perf_counter() - t0
    return worker_info()


def worker_info() -> dict[str, Any]:
    """This process: pid, runs done, distinct codec objects the runs used, warm-up time."""
    return {
        "pid": os.getpid(),
        "runs": _WORKER["runs"],
        "codec_objects": len(_WORKER["codecs"]),
        "warm_s": _WORKER["warm_s"],
    }
