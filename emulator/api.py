"""Python API: a virtual IEHA in a ``with`` block, for a firmware team's own tests.

    from emulator.api import Emulator

    with Emulator(interface="virtual", channel="joint", nodes=[1], mode="fast", seed=3) as emu:
        ctl = can.Bus(interface="virtual", channel="joint")   # the controller under test
        emu.step(100)                                          # 100 device ticks, now
        print(emu.state(1)["Y"])

Options are those of ``ieha-emu run`` (bus, nodes, mode, params, seed, faults, rate, ...). What runs where:

* ``bus=None``: bus-free. The Engine runs in the caller's thread; feed frames with :meth:`send` (or pass
  them to :meth:`step`), and read what the devices sent from ``step``'s return value or :meth:`received`.
* ``mode="fast"`` on a bus: also in the caller's thread; each tick first takes every frame the bus holds,
  so a controller in the same process on a ``virtual`` bus runs closed-loop at many times real time.
* ``mode="lockstep"`` on a bus: a background thread ticks once per SYNC received; :meth:`step` waits for
  n more ticks, :meth:`run_until` for a condition.
* ``mode="realtime"`` on a bus: a background thread runs the 1 kHz loop (``process=True``: a separate
  ``ieha-emu run`` process instead, so the test's own Python does not share the GIL with the loop; then
  only :meth:`metrics` after exit is available).
* ``buses=[...]`` (``process=True``, realtime or lockstep): a robot's buses, each with its nodes, in one
  ``ieha-emu run … --bus … --workers N|auto`` subprocess (:mod:`emulator.process_run`): the layout is
  checked at construction, :meth:`start` returns once every bus is open, :meth:`metrics` after
  :meth:`stop` is the merged summary (``buses``: one entry per bus; totals; ``workers``), and a worker that
  died is a :class:`emulator.workers.WorkerError` naming its buses (from :meth:`check` and :meth:`stop`).

Exiting the block (also by an exception) stops the loop within ~100 ms and closes the bus.
"""

from __future__ import annotations

import operator
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

import can

from dbc.errors import IEHAError, UsageError

from .buses import BusSpec, resolve
from .faults import Fault, check_force, load_scenario, make_fault
from .process_run import ProcessRun, bus_layout, command_line
from .run import Run, RunConfig, default_margin_us, load_firmware_params, load_params, validate_config


def _count(v: Any, name: str) -> int:
    """A tick count: an integer (numpy's too) >= 0, else ValueError."""
    try:
        n = operator.index(v)
    except TypeError:
        raise ValueError(f"{name} must be an integer >= 0, got {v!r}") from None
    if n < 0 or isinstance(v, bool):
        raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
    return n


class _LockedEngine:
    """The runner's view of an Engine: ticks under a lock so state()/inject() from another thread see a
    consistent tick boundary."""

    def __init__(self, engine: Any, lock: threading.Lock, after: Callable[[], None]) -> None:
        self._e = engine
        self._lock = lock
        self._after = after

    def tick_scheduled(self, frames):
        with self._lock:
            out = self._e.tick_scheduled(frames)
        self._after()
        return out

    def __getattr__(self, name: str) -> Any:
        return getattr(self._e, name)


class Emulator:
    """A running set of virtual IEHAs (see the module docstring).

    Args:
        bus: ``"default"`` (vcan0 if present, else udp_multicast), None (bus-free), a :class:`BusSpec`, or a
            dict of ``emulator.buses.resolve`` arguments. ``interface``/``channel``/``bitrate``/``fd``/
            ``bus_kwargs`` override it, as ``-i -c -b --fd --bus-kwargs`` do.
        nodes: node IDs 1..16.
        mode: ``"realtime"``, ``"lockstep"`` or ``"fast"``.
        params: IEHAParams, a TOML path, or a list (one per node). firmware_params: likewise.
        seed: sensor noise and fault draws.
        faults: a scenario TOML path, or Fault objects / dicts (``{"type": "drop_feedback", ...}``).
        rate: tick rate [Hz]. duration: stop by itself after this many seconds of device time.
        process: realtime (or lockstep with ``buses``) — run ``ieha-emu run`` in a subprocess.
        buses: instead of ``bus``, several buses in one subprocess (``process=True``): each a ``--bus`` text
            (``"interface=udp_multicast,channel=ff01::1:2,port=45000,nodes=1;2"``), a dict of those keys or a
            :class:`BusSpec` with ``nodes`` (see :func:`emulator.process_run.bus_layout`); ValueError
            (:class:`dbc.errors.UsageError`) naming the bad bus.
        nodes_per_bus: with ``buses``, the nodes of a bus that names none: bus i hosts i·k+1 … i·k+k.
        workers: with ``buses``, ``N`` or ``"auto"`` processes (``--workers``); None: one process.
        profile: ``"classic"`` or ``"canopen"`` (CiA 301 device layer, ``emulator.canopen``).
        allow_network: accept a udp_multicast group that leaves this host (as ``--allow-network``).
        outbox_limit: bus-free mode keeps at most this many sent frames for :meth:`received` (the oldest
            go first, counted in ``outbox_dropped``), so a long run that only uses ``step()``'s return value
            stays bounded in memory; 0 keeps none.
    """

    def __init__(
        self,
        bus: str | BusSpec | dict | None = "default",
        *,
        buses: Sequence[str | dict | BusSpec] | None = None,
        nodes_per_bus: int | None = None,
        workers: int | str | None = None,
        nodes: Sequence[int] | None = None,
        mode: str = "realtime",
        params: Any = None,
        firmware_params: Any = None,
        seed: int = 0,
        faults: str | Path | Iterable[Fault | dict] | None = None,
        rate: float = 1000.0,
        duration: float | None = None,
        bus_timing: bool = False,
        margin_us: float | None = None,
        tx_phase_us: float | None = None,
        process: bool = False,
        interface: str | None = None,
        channel: Any = None,
        bitrate: int | None = None,
        fd: bool = False,
        bus_kwargs: dict[str, Any] | None = None,
        bus_timeout: float = 10.0,
        log: Any = None,
        profile: str = "classic",
        allow_network: bool = False,
        outbox_limit: int = 50_000,
    ) -> None:
        if profile not in ("classic", "canopen"):
            raise ValueError(f"profile must be classic or canopen, got {profile!r}")
        self.profile = profile
        if mode not in ("realtime", "lockstep", "fast"):
            raise ValueError(f"mode must be realtime, lockstep or fast, got {mode!r}")
        if isinstance(outbox_limit, bool) or not isinstance(outbox_limit, int) or outbox_limit < 0:
            raise ValueError(f"outbox_limit must be an integer >= 0, got {outbox_limit!r}")
        self.mode = mode
        self.nodes = sorted(int(n) for n in (nodes if nodes is not None else (1,)))
        self.rate = float(rate)
        self.seed = int(seed)
        self.fd = fd
        fault_list: list[Fault] = []
        if isinstance(faults, str | Path):
            fault_list, sseed = load_scenario(faults, self.rate)
            if sseed is not None and seed == 0:
                self.seed = sseed
        elif faults is not None:
            fault_list = [f if isinstance(f, Fault) else make_fault(f, self.rate, "fault") for f in faults]
        if buses is not None:
            if bus != "default" or interface is not None or channel is not None or bus_kwargs or bitrate:
                raise UsageError("give bus (or interface/channel/bitrate/bus_kwargs) or buses, not both")
            if nodes is not None:
                raise UsageError("with buses, each bus names its nodes (or give nodes_per_bus), not nodes")
            if not process or mode not in ("realtime", "lockstep"):
                raise UsageError(
                    "buses run in one ieha-emu subprocess: pass process=True, mode realtime or lockstep"
                )
        elif workers is not None or nodes_per_bus is not None:
            raise UsageError("workers and nodes_per_bus are for buses=[...]")
        if (
            workers is not None
            and workers != "auto"
            and (isinstance(workers, bool) or not isinstance(workers, int) or workers < 1)
        ):
            raise UsageError(f"workers must be an integer >= 1 or 'auto', got {workers!r}")
        self.workers = workers
        if interface is not None or channel is not None or bus_kwargs:
            bus = {"interface": interface, "channel": channel}
        specs: list[BusSpec] | None = None
        if buses is not None:
            specs = bus_layout(buses, nodes_per_bus, fd=fd, allow_network=allow_network)
            spec = specs[0]
            self.nodes = sorted(n for b in specs for n in b.nodes or [])
        elif bus is None:
            spec = None
        elif isinstance(bus, BusSpec):
            spec = bus
        elif isinstance(bus, dict):
            spec = resolve(
                **{**bus, "bitrate": bitrate, "fd": fd, "kwargs": dict(bus_kwargs or {})},
                allow_network=allow_network,
            )
        elif bus == "default":
            spec = resolve(bitrate=bitrate, fd=fd, kwargs=dict(bus_kwargs or {}), allow_network=allow_network)
        else:
            raise ValueError(f"bus must be 'default', None, a BusSpec or a dict, got {bus!r}")
        self.spec = spec
        self.specs = specs if specs is not None else ([spec] if spec else [])
        if process and (spec is None or mode not in ("realtime", "lockstep")):
            raise UsageError("process=True is for realtime or lockstep mode on a bus")
        self.process = process
        self.cfg = RunConfig(
            buses=list(self.specs) or None,
            nodes=self.nodes,
            mode=mode,
            rate=self.rate,
            duration_s=duration,
            params=load_params(params),
            firmware_params=load_firmware_params(firmware_params),
            seed=self.seed,
            faults=fault_list,
            bus_timing=bus_timing,
            margin_us=default_margin_us(self.rate) if margin_us is None else margin_us,
            tx_phase_us=tx_phase_us,
            bus_timeout_s=bus_timeout,
            profile=profile,
        )
        validate_config(self.cfg)  # everything a run cannot honour fails here, not in start()
        self._args: list[str] | None = None
        if process:
            files = {"--params": params, "--firmware-params": firmware_params, "--faults": faults}
            self._args = command_line(
                self.specs, self.nodes, self.cfg, workers=workers if buses is not None else None, files=files
            )
        self._prun: ProcessRun | None = None
        self._lock = threading.Lock()
        self._tick_cv = threading.Condition()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        self._inbox: list[can.Message] = []
        self._outbox: deque[can.Message] = deque(maxlen=outbox_limit)
        self.outbox_dropped = 0  # sent frames pushed out of the bounded outbox before received() took them
        self._pred: Callable[[Emulator], bool] | None = None
        self._pred_hit = threading.Event()
        self._final: dict[str, Any] | None = None
        self._log = log if log is not None else sys.stderr
        self.run: Run | None = None
        self.engine: Any = None

    # ------------------------------------------------------------------ life cycle
    def __enter__(self) -> Emulator:
        self.start()
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        try:
            self.stop()
        except IEHAError:
            if exc_type is None:  # else the block's own exception is the one to see
                raise

    def start(self) -> Emulator:
        if self.process:
            assert self._args is not None
            prun = ProcessRun(self._args)
            prun.start()  # returns once every bus is open; BusError / WorkerError before any tick
            self._prun = prun
            return self
        if self.spec is None:
            from .engine import Engine

            c = self.cfg
            self.engine = Engine(
                self.nodes,
                params=c.params,
                seed=c.seed,
                fd=self.fd,
                faults=c.faults,
                firmware_params=c.firmware_params,
                rate=c.rate,
                bus_timing=c.bus_timing,
            )
            if self.profile == "canopen":
                from .canopen import CANopenEngine

                self.engine = CANopenEngine(self.engine)
            return self
        self.run = Run(self.cfg, stop=self._stop, log=self._log)
        link = self.run.links[0]
        self.engine = link.engine
        link.engine = _LockedEngine(self.engine, self._lock, self._after_tick)
        self.run.start()
        if self.mode in ("realtime", "lockstep"):
            self._thread = threading.Thread(target=self._loop, name="ieha-emu", daemon=True)
            self._thread.start()
        return self

    def _loop(self) -> None:
        assert self.run is not None
        try:
            self.run.runner.run()
        except BaseException as e:
            self._error = e
        finally:
            with self._tick_cv:
                self._tick_cv.notify_all()

    def _after_tick(self) -> None:
        if self._pred is not None and not self._pred_hit.is_set():
            try:
                if self._pred(self):
                    self._pred_hit.set()
            except Exception as e:
                self._error = e
                self._pred_hit.set()
        with self._tick_cv:
            self._tick_cv.notify_all()

    def stop(self) -> None:
        """Stop the loop and close the bus (idempotent). ``process=True``: stops every worker and keeps the
        merged summary for :meth:`metrics`; then raises the run's :class:`WorkerError` if it failed by
        itself (a worker died, a bus stayed lost)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._prun is not None:
            prun, self._prun = self._prun, None
            self._final, error = prun.stop()
            if error is not None:
                raise error
        if self.run is not None:
            if self._final is None:
                self.run.runner.ended_ns = self.run.runner.ended_ns or time.monotonic_ns()
                self._final = self.run.summary()
            self.run.finish()

    @property
    def pid(self) -> int | None:
        """``process=True``: the process id of ``ieha-emu run`` (its workers are its children)."""
        return self._prun.pid if self._prun is not None else None

    def check(self) -> None:
        """Raise the loop's error now if it has one: ``process=True``, the :class:`WorkerError` of a run
        that ended by itself with a failure (a worker died: the message names its buses); else the loop
        thread's."""
        if self._prun is not None:
            error = self._prun.failure()
            if error is not None:
                raise error
            return
        self._check()

    def _check(self) -> None:
        if self._error is not None:
            e, self._error = self._error, None
            raise RuntimeError(f"emulator loop failed: {e}") from e

    # ------------------------------------------------------------------ stepping
    @property
    def tick(self) -> int:
        """Device ticks run so far."""
        return self.engine.tick_count if self.engine is not None else 0

    def send(self, *frames: can.Message) -> None:
        """Bus-free mode: frames for the device, consumed by the next tick."""
        if self.spec is not None:
            raise RuntimeError("send() is for bus=None; on a bus, send with your own can.Bus")
        self._inbox.extend(frames)

    def received(self) -> list[can.Message]:
        """Bus-free mode: the frames the devices sent since the last call (at most ``outbox_limit``, the
        newest; ``outbox_dropped`` counts the older ones it lost)."""
        out = list(self._outbox)
        self._outbox.clear()
        return out

    def step(
        self, n: int = 1, frames: Sequence[can.Message] = (), timeout: float = 10.0
    ) -> list[can.Message]:
        """Advance exactly ``n`` ticks (fast, and bus-free in any mode) or wait for ``n`` more SYNC-driven
        ticks (lockstep on a bus; TimeoutError after ``timeout`` s). Returns the frames sent (bus-free/fast).

        Bus-free lockstep: each tick is closed by a SYNC the emulator adds itself (after ``frames``).
        """
        n = _count(n, "n")
        self._check()
        if self.spec is None:
            return self._step_local(n, frames)
        if self.mode == "fast":
            return self._step_fast(n)
        if self.mode == "lockstep":
            target = self.tick + n
            self._wait(lambda: self.tick >= target, timeout, f"{n} SYNC-driven ticks")
            return []
        raise RuntimeError("step() is for lockstep and fast mode; realtime runs by itself")

    def _step_local(self, n: int, frames: Sequence[can.Message]) -> list[can.Message]:
        out: list[can.Message] = []
        pending = list(self._inbox) + list(frames)
        self._inbox = []
        for _ in range(n):
            if self.mode == "lockstep":
                pending.append(self.engine.codec.encode("Sync", 0, {"SyncCounter": self.tick % 65536}))
            out.extend(self.engine.tick(pending))
            pending = []
            if self._pred is not None and self._pred(self):
                self._pred_hit.set()
                break
        box = self._outbox
        over = len(box) + len(out) - (box.maxlen or 0)
        if over > 0:
            self.outbox_dropped += over
        box.extend(out)
        return out

    def _step_fast(self, n: int) -> list[can.Message]:
        assert self.run is not None
        r = self.run.runner
        link = self.run.links[0]
        eng, lock, send, record = self.engine, self._lock, r._send, r.metrics.record
        out: list[can.Message] = []
        # The caller's thread runs every tick, so nobody waits on the tick condition: the Engine is called
        # under the lock directly (not through _LockedEngine, whose notify is for the threaded modes) and
        # the predicate is checked here, after the tick and before its frames go out, as _after_tick does.
        for _ in range(n):
            r.poll_fast()
            frames, link.rx = link.rx, []
            with lock:
                sched = eng.tick_scheduled(frames)
            if self._pred is not None and not self._pred_hit.is_set():
                self._after_tick()
            for _, m in sched:
                send(link, m)
                out.append(m)
            record(r.metrics.n, 0, 0, 0, len(frames), len(sched), timed=False)
            if self._pred_hit.is_set():
                break
        self._check()
        return out

    def run_until(
        self, predicate: Callable[[Emulator], bool], timeout_ticks: int, timeout: float = 60.0
    ) -> bool:
        """Advance (fast / bus-free) or wait (lockstep, realtime) until ``predicate(emu)`` holds after a
        tick; False if ``timeout_ticks`` ticks passed first. The predicate runs right after each tick, in
        the loop's thread, so it sees that exact tick's state."""
        timeout_ticks = _count(timeout_ticks, "timeout_ticks")
        self._check()
        self._pred_hit.clear()
        self._pred = predicate
        try:
            if predicate(self):
                return True
            start = self.tick
            if self.spec is None or self.mode == "fast":
                while self.tick - start < timeout_ticks and not self._pred_hit.is_set():
                    self.step(min(100, timeout_ticks - (self.tick - start)))
                return self._pred_hit.is_set()
            self._wait(
                lambda: self._pred_hit.is_set() or self.tick - start >= timeout_ticks,
                timeout,
                "the predicate",
            )
            return self._pred_hit.is_set()
        finally:
            self._pred = None
            self._check()

    def _wait(self, cond: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        with self._tick_cv:
            while not cond():
                if self._error is not None:
                    self._check()
                if self._thread is None or not self._thread.is_alive():
                    self._check()
                    raise RuntimeError("the emulator loop is not running")
                left = end - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"waited {timeout:g} s for {what}; at tick {self.tick}")
                self._tick_cv.wait(min(left, 0.1))

    # ------------------------------------------------------------------ state and control
    def state(self, node: int) -> dict[str, Any]:
        """True state of ``node``: Y, Ydot, P_A, P_B, E, X, i_coil (SI), state, fault, tick, counters."""
        self._need_engine("state()")
        with self._lock:
            return self.engine.state(node)

    def inject(
        self,
        fault: str | Fault,
        node: int | Sequence[int] | None = None,
        at_tick: int | None = None,
        duration_ticks: int | None = None,
        **params: Any,
    ) -> Fault:
        """Add a fault now (``at_tick`` None: from the next tick) on ``node`` (None: all), for
        ``duration_ticks`` (None: until the end). ``params`` as in the scenario TOML, e.g.
        ``inject("sensor_bias", node=1, sensor="p_a", value=2e5)``."""
        self._need_engine("inject()")
        if isinstance(fault, Fault):
            f = fault
        else:
            entry: dict[str, Any] = {"type": fault, **params}
            if node is not None:
                entry["nodes"] = [node] if isinstance(node, int) else list(node)
            entry["at_tick"] = self.tick if at_tick is None else at_tick
            if duration_ticks is not None:
                entry["duration_ticks"] = duration_ticks
            f = make_fault(entry, self.rate, where=f"inject({fault!r})")
        with self._lock:
            self.engine.inject(f)
        return f

    def set_external_force(self, node: int, newtons: float) -> None:
        """External load force F_c [N] on ``node`` from the next tick (persists until changed)."""
        self._need_engine("set_external_force()")
        check_force(newtons, "set_external_force")
        with self._lock:
            self.engine.set_external_force(node, newtons)

    @property
    def counters(self) -> dict[str, int]:
        """Engine counters (frames by kind, rejections by reason, faults) and bus events."""
        self._need_engine("counters")
        with self._lock:
            out = dict(self.engine.counters)
        if self.spec is None:
            out["api.outbox_dropped"] = self.outbox_dropped
        if self.run is not None:
            out.update(
                {
                    f"bus.{k}" if not k.startswith("bus.") else k: v
                    for k, v in self.run.links[0].counters.items()
                }
            )
        return out

    def metrics(self) -> dict[str, Any]:
        """The run summary (the JSON of ``--metrics``): timing percentiles, frames, rejections, bus load."""
        if self._final is not None:
            return self._final
        if self.process:
            raise RuntimeError("process=True: metrics are available after the emulator stopped")
        if self.run is not None:
            with self._lock:
                return self.run.summary()
        with self._lock:
            return {"mode": self.mode, "ticks": self.engine.tick_count, **self.engine.summary()}

    def _need_engine(self, what: str) -> None:
        if self.process:
            raise RuntimeError(f"{what} is not available with process=True (the loop is in another process)")
        if self.engine is None:
            raise RuntimeError(f"{what}: the emulator is not started (use 'with Emulator(...)')")
