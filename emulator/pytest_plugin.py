"""pytest plugin (entry point ``ieha``): a fresh virtual IEHA per test, on a bus of its own.

Installed with the package, it is active in every pytest run; nothing happens unless a test asks for one of
its fixtures (importing this module imports only pytest and the standard library)::

    @pytest.mark.ieha(nodes=[1], mode="lockstep", seed=3)
    def test_enable(ieha_client):
        ieha_client.wait_booted()
        ieha_client.spool(1, 0.0)            # E2E-correct Command (counter + CRC)
        fb = ieha_client.step()[1]           # SYNC, one device tick, its Feedback (SI)
        assert fb["State"] == ENABLED

Fixtures (function scope, each a clean device):

* ``ieha_emulator`` — a started :class:`emulator.api.Emulator` on an isolated bus: ``virtual`` gets a channel
  name of its own, ``udp_multicast`` an interface-local IPv6 group (``ff01::/16`` never leaves the host) and a
  port that no socket holds, derived from the xdist worker, the PID and a counter, so parallel tests and
  pytest-xdist workers never see each other's frames. Stopped at teardown, also when the test failed.
* ``ieha_bus`` — a python-can bus on the same channel, for the test's own controller.
* ``ieha_client`` — :class:`IEHAClient` on ``ieha_bus``: E2E-correct commands out, decoded frames in, and
  ``step()`` that advances the device one tick in lockstep and fast mode.
* ``ieha_trace`` — the :class:`TraceCapture` listening on the bus (candump ``.log``), or None.
* ``ieha_options`` — the resolved :class:`IEHAOptions` of the test.

Options, the first that is set wins: ``@pytest.mark.ieha(...)`` (the closest marker: function, class,
module), the command line (``--ieha-mode`` ...), the ini file (``ieha_mode = lockstep`` ...), the defaults
of :class:`IEHAOptions`. On a failing test the plugin writes the plot of the trace and names both files in
the failure report ("IEHA trace: .../trace.log (N frames), plot: .../plot.png") and in the junit-xml
properties. docs/pytest_plugin.md is the user's guide.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import os
import re
import socket
import threading
import time
from collections import Counter, deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

if TYPE_CHECKING:  # imported lazily at run time: the plugin loads in every pytest session
    import can

    from dbc.codec import Codec, Decoded

    from .api import Emulator
    from .buses import BusSpec

__all__ = ["IEHAClient", "IEHAOptions", "OptionError", "TraceCapture", "isolated_channel", "write_plot"]

MODES = ("realtime", "lockstep", "fast")
TRACE_POLICIES = ("failed", "always", "never")
#: Device states and fault codes (the DBC value tables; firmware_model.types holds the same numbers).
BOOT, DISABLED, ENABLED, FAULT = 0, 1, 2, 3
MODE_DISABLED, MODE_SPOOL, MODE_CURRENT = 0, 1, 2
MAX_KEPT_FRAMES = 500_000  # in memory for the plot (~2 min of one joint at 1 kHz); the file has them all
UDP_PORT_RANGE = (20000, 32768)  # below Linux's ephemeral range (32768-60999): no race with outgoing sockets

_INI: dict[str, tuple[str, str]] = {  # name -> (type, help)
    "ieha_mode": ("string", "emulator mode: realtime, lockstep or fast (default: lockstep)"),
    "ieha_interface": ("string", "bus: virtual or udp_multicast (default: virtual)"),
    "ieha_nodes": ("string", "node IDs of the ieha fixtures, e.g. 1 or 1-4 or 1,3 (default 1)"),
    "ieha_seed": ("string", "seed of sensor noise and fault draws (default 0)"),
    "ieha_rate": ("string", "device tick rate in Hz (default 1000)"),
    "ieha_fd": ("bool", "use the CAN FD profile of the DBC (default false)"),
    "ieha_params": ("string", "plant parameter TOML (IEHAParams), relative to the ini file"),
    "ieha_firmware_params": ("string", "firmware parameter TOML (FirmwareParams), relative to the ini file"),
    "ieha_faults": ("string", "fault scenario TOML, relative to the ini file"),
    "ieha_trace": ("string", "keep the CAN trace: failed (default), always or never (no listener at all)"),
    "ieha_plot": ("bool", "write a PNG plot of the trace for a failing test (default true)"),
}
_CLI = ("mode", "interface", "nodes", "seed", "trace")
_PATH_KEYS = ("params", "firmware_params", "faults")


class OptionError(ValueError):
    """An ieha marker / ini / command-line value that cannot be used; one line naming where it came from."""


# ---------------------------------------------------------------------------------------------- options


@dataclass(frozen=True)
class IEHAOptions:
    """What the fixtures start: the options of :class:`emulator.api.Emulator`, plus bus and trace policy.

    ``bus``: python-can interface; ``virtual`` and ``udp_multicast`` get an isolated channel unless
    ``channel`` is given (then it is used as is: no isolation, e.g. ``socketcan`` ``vcan0`` in the VM).
    ``params`` / ``firmware_params`` / ``faults``: objects, or TOML paths (relative paths: to the test file's
    directory from a marker, to the ini file's directory from the ini). ``faults`` may also be a list of
    fault dicts (``{"type": "drop_feedback", "probability": 0.1}``). ``emulator``: extra keyword arguments
    for ``Emulator`` (e.g. ``bus_timing=True``). ``trace``: when the trace is kept (``failed``: only for a
    failing test; ``never``: no listener is started). ``plot``: a PNG of the trace for a failing test.
    """

    nodes: tuple[int, ...] = (1,)
    mode: str = "lockstep"
    seed: int = 0
    bus: str = "virtual"
    channel: str | None = None
    bus_kwargs: Mapping[str, Any] = field(default_factory=dict)
    rate: float = 1000.0
    fd: bool = False
    params: Any = None
    firmware_params: Any = None
    faults: Any = None
    trace: str = "failed"
    plot: bool = True
    emulator: Mapping[str, Any] = field(default_factory=dict)


OPTION_NAMES = tuple(f.name for f in fields(IEHAOptions))


def _parse_nodes(value: Any, where: str) -> tuple[int, ...]:
    from .buses import parse_nodes

    try:
        if isinstance(value, int) and not isinstance(value, bool):
            value = str(value)
        elif isinstance(value, Iterable) and not isinstance(value, str):
            value = ",".join(str(int(v)) for v in value)
        return tuple(parse_nodes(str(value)))
    except (TypeError, ValueError) as e:
        raise OptionError(f"{where}: nodes: {e}") from None


def _check(key: str, value: Any, where: str, base: Path | None) -> Any:
    """Validate and normalise one option value; OptionError naming ``where`` otherwise."""
    if key == "nodes":
        return _parse_nodes(value, where)
    if key == "mode":
        if value not in MODES:
            raise OptionError(f"{where}: mode must be one of {', '.join(MODES)}, got {value!r}")
        return value
    if key == "seed":
        try:
            seed = int(value)
        except (TypeError, ValueError):
            seed = -1
        if isinstance(value, bool) or seed < 0 or (isinstance(value, float) and value != seed):
            raise OptionError(f"{where}: seed must be an integer >= 0, got {value!r}")
        return seed
    if key == "rate":
        try:
            rate = float(value)
        except (TypeError, ValueError):
            rate = math.nan
        if not (math.isfinite(rate) and rate > 0):
            raise OptionError(f"{where}: rate must be a number > 0 (Hz), got {value!r}")
        return rate
    if key in ("fd", "plot"):
        if isinstance(value, str):
            if value.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise OptionError(f"{where}: {key} must be true or false, got {value!r}")
            return value.lower() in ("1", "true", "yes", "on")
        return bool(value)
    if key == "trace":
        if value not in TRACE_POLICIES:
            raise OptionError(f"{where}: trace must be one of {', '.join(TRACE_POLICIES)}, got {value!r}")
        return value
    if key == "bus":
        if not isinstance(value, str) or not value:
            raise OptionError(f"{where}: bus must be a python-can interface name, got {value!r}")
        return value
    if key == "channel":
        return None if value is None else str(value)
    if key in ("bus_kwargs", "emulator"):
        if not isinstance(value, Mapping):
            raise OptionError(f"{where}: {key} must be a dict, got {value!r}")
        return dict(value)
    if key in _PATH_KEYS and isinstance(value, str | os.PathLike):
        p = Path(value)
        if not p.is_absolute() and base is not None:
            p = base / p
        if not p.is_file():
            raise OptionError(f"{where}: {key}: no such file {p}")
        return p
    return value


def resolve_options(item: pytest.Item) -> IEHAOptions:
    """Marker > command line > ini > defaults, validated (see the module docstring)."""
    config = item.config
    values: dict[str, Any] = {}
    ini_base = config.inipath.parent if config.inipath else config.rootpath
    for key in OPTION_NAMES:
        ini_name = "ieha_interface" if key == "bus" else f"ieha_{key}"
        if ini_name not in _INI:
            continue
        raw = config.getini(ini_name)
        if raw is None or raw == "" or (_INI[ini_name][0] == "bool" and raw is False and key != "plot"):
            continue
        values[key] = _check(key, raw, f"ini option {ini_name}", ini_base)
    for key in _CLI:
        raw = config.getoption(f"ieha_{key}", None)
        if raw is not None:
            name = "bus" if key == "interface" else key
            values[name] = _check(name, raw, f"--ieha-{key}", Path.cwd())
    test_dir = Path(str(item.path)).parent
    for mark in reversed(list(item.iter_markers("ieha"))):  # farthest first, the closest overrides
        if mark.args:
            raise OptionError(f"@pytest.mark.ieha takes keyword arguments only, got {mark.args!r}")
        for key, raw in mark.kwargs.items():
            if key not in OPTION_NAMES:
                raise OptionError(f"@pytest.mark.ieha: unknown option {key!r} "
                                  f"(known: {', '.join(OPTION_NAMES)})")
            values[key] = _check(key, raw, f"@pytest.mark.ieha({key}=...)", test_dir)
    return IEHAOptions(**values)


# ---------------------------------------------------------------------------------------------- buses

_channel_seq = itertools.count(1)


def worker_id() -> str:
    """The pytest-xdist worker (``gw0``, ``gw1``, ...) or ``main``."""
    return os.environ.get("PYTEST_XDIST_WORKER", "main")


def _port_free(port: int) -> bool:
    """No socket holds this UDP port (python-can binds ``("", port)`` with SO_REUSEADDR/SO_REUSEPORT; a probe
    without them fails while any such socket exists)."""
    for family, addr in ((socket.AF_INET6, "::"), (socket.AF_INET, "0.0.0.0")):
        try:
            s = socket.socket(family, socket.SOCK_DGRAM)
        except OSError:
            continue
        try:
            s.bind((addr, port))
        except OSError:
            return False
        finally:
            s.close()
    return True


def isolated_channel(interface: str) -> tuple[str, dict[str, Any]]:
    """(channel, extra ``can.Bus`` kwargs) that no other test, worker or process uses right now.

    ``virtual``: a channel name (virtual channels live inside one process). ``udp_multicast``: an
    interface-local group ``ff01::1e4a:<pid>:<n>`` and a free port. On Linux every socket bound to a port
    receives the datagrams of all groups joined on it (IP_MULTICAST_ALL), so the port, not the group, is
    what isolates; the group keeps traces apart in a capture of the loopback interface.
    """
    n = next(_channel_seq)
    pid = os.getpid()
    if interface == "virtual":
        return f"ieha-{worker_id()}-{pid}-{n}", {}
    if interface == "udp_multicast":
        group = f"ff01::1e4a:{(pid >> 16) & 0xFFFF:x}:{pid & 0xFFFF:x}:{n & 0xFFFF:x}"
        lo, hi = UDP_PORT_RANGE
        span = hi - lo
        start = (pid * 7919 + n * 104729) % span
        for i in range(span):
            port = lo + (start + i * 389) % span  # 389 is prime to the span: every port once
            if _port_free(port):
                return group, {"port": port}
        raise OSError(f"no free UDP port in {lo}..{hi - 1}")
    raise OptionError(f"bus {interface!r} has no isolated channel; give channel=... "
                      "(used as is, not isolated)")


def bus_spec(options: IEHAOptions) -> BusSpec:
    """The :class:`emulator.buses.BusSpec` of a test: the isolated channel unless one is given."""
    from .buses import BusError, resolve

    kwargs = dict(options.bus_kwargs)
    channel = options.channel
    if channel is None:
        channel, extra = isolated_channel(options.bus)
        kwargs = {**extra, **kwargs}
    try:
        spec = resolve(interface=options.bus, channel=channel, fd=options.fd, kwargs=kwargs,
                       nodes=list(options.nodes))
    except BusError as e:
        raise OptionError(str(e)) from None
    spec.reason = f"isolated by the ieha pytest plugin ({worker_id()})" if options.channel is None else (
        "channel given to the ieha pytest plugin (not isolated)")
    return spec


# ---------------------------------------------------------------------------------------------- trace


def _enlarge_receive_buffer(bus: can.BusABC, size: int = 8 << 20) -> None:
    """udp_multicast: a bigger socket buffer, so that a listener starved of CPU for a while (a loaded CI
    machine, a fast-mode loop holding the GIL) does not lose datagrams. Best effort: python-can has no
    public handle on the socket; SO_RCVBUFFORCE needs root, else SO_RCVBUF is capped by rmem_max."""
    sock = getattr(getattr(bus, "_multicast", None), "_socket", None)
    if sock is None:
        return
    for opt in (getattr(socket, "SO_RCVBUFFORCE", None), socket.SO_RCVBUF):
        if opt is None:
            continue
        try:
            sock.setsockopt(socket.SOL_SOCKET, opt, size)
            return
        except OSError:
            continue


class TraceCapture:
    """A listener on the test's bus: every frame into a candump ``.log`` (python-can's writer), and kept.

    Its own bus object on the channel sees what the emulator and the test's controller send. The thread
    writes as frames arrive; :meth:`flush` returns once every frame already delivered to the listener is in
    the file, so a test may replay its own trace (``ieha-ctl verify``) before teardown.
    """

    POLL_S = 0.005

    def __init__(self, spec: BusSpec, path: str | Path) -> None:
        self.spec = spec
        self.path = Path(path)
        self.frames: deque[can.Message] = deque(maxlen=MAX_KEPT_FRAMES)  # the newest, for the plot
        self.count = 0  # frames written to the file
        self.error: BaseException | None = None
        self._bus: can.BusABC | None = None
        self._writer: Any = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._flush_req = 0
        self._flush_done = 0
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None

    def start(self) -> TraceCapture:
        import can

        from .buses import open_bus

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._bus = open_bus(self.spec)
        _enlarge_receive_buffer(self._bus)
        try:
            self._writer = can.io.CanutilsLogWriter(str(self.path))
        except BaseException:
            self._bus.shutdown()
            raise
        self._thread = threading.Thread(target=self._run, name="ieha-trace", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        """Drain the bus, then sleep ``POLL_S`` (or until flush/stop): batches instead of one thread wake-up
        per frame, which costs the test's own loop more than writing the frame does."""
        bus, writer = self._bus, self._writer
        assert bus is not None
        try:
            while True:
                stopping = self._stop.is_set()
                msg = bus.recv(0.0)
                while msg is not None:
                    self._write(writer, msg)
                    msg = bus.recv(0.0)
                with self._cv:  # the listener's queue is empty: everything delivered so far is written
                    if self._flush_done != self._flush_req:
                        with contextlib.suppress(Exception):
                            writer.file.flush()
                        self._flush_done = self._flush_req
                        self._cv.notify_all()
                if stopping:
                    return
                self._wake.wait(self.POLL_S)
                self._wake.clear()
        except BaseException as e:
            self.error = e
        finally:
            with self._cv:
                self._flush_done = self._flush_req
                self._cv.notify_all()

    def _write(self, writer: Any, msg: can.Message) -> None:
        msg.channel = None  # candump names the interface: the writer's "vcan0", so canplayer can replay it
        self.frames.append(msg)
        self.count += 1
        if self.error is None:
            try:
                writer.on_message_received(msg)
            except Exception as e:
                self.error = e

    def flush(self, timeout: float = 5.0) -> Path:
        """Wait until every frame delivered to the listener is in the file; returns the path."""
        if self._thread is None or not self._thread.is_alive():
            return self.path
        with self._cv:
            self._flush_req += 1
            want = self._flush_req
            self._wake.set()
            if not self._cv.wait_for(lambda: self._flush_done >= want, timeout):
                raise TimeoutError(f"IEHA trace listener did not flush within {timeout:g} s")
        if self.error is not None:
            raise RuntimeError(f"IEHA trace {self.path}: {self.error}")
        return self.path

    def stop(self, timeout: float = 5.0) -> None:
        """Drain what the listener holds, close the file and the bus (idempotent)."""
        self._stop.set()
        self._wake.set()
        t = self._thread
        if t is not None:
            t.join(timeout)
            if t.is_alive():
                raise RuntimeError(f"IEHA trace listener thread did not stop within {timeout:g} s")
            self._thread = None
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.stop()
            self._writer = None
        if self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()


_codecs: dict[bool, Codec] = {}
_codec_lock = threading.Lock()


def shared_codec(fd: bool = False) -> Codec:
    """One :class:`dbc.codec.Codec` per profile and process (loading the DBC takes about a second)."""
    with _codec_lock:
        if fd not in _codecs:
            from dbc.codec import Codec

            _codecs[fd] = Codec(fd=fd)
        return _codecs[fd]


def _tick_modulus(codec: Codec) -> int:
    sig = codec.message("Feedback", 1).cantools.get_signal_by_name("Tick")
    return int(sig.maximum) + 1


def trace_series(frames: Sequence[can.Message], fd: bool = False, rate: float = 1000.0
                 ) -> dict[str, Any]:
    """Decoded signals of a trace per node, against device time [s].

    Device time comes from the Feedback ``Tick`` (unwrapped: the classic frame carries it modulo 8, so more
    than 7 lost Feedback frames in a row would shift it); a Command is drawn at the tick after the newest
    Feedback seen before it (the tick it takes effect). Without Feedback, the frame timestamps are used.
    """
    from dbc.codec import Decoded
    from dbc.ids import is_function

    codec = shared_codec(fd)
    mod = _tick_modulus(codec)
    t0 = frames[0].timestamp if frames else 0.0
    have_fb = any(is_function(m.arbitration_id, "Feedback") for m in frames)
    nodes: dict[int, dict[str, list[float]]] = {}
    last_raw: dict[int, int] = {}
    unwrapped: dict[int, int] = {}
    now_tick = -1
    events: list[tuple[int, float, int]] = []  # (node, t, fault code)

    def series(node: int) -> dict[str, list[float]]:
        return nodes.setdefault(node, {k: [] for k in ("t_fb", "Position", "PressureA", "PressureB", "State",
                                                        "t_cmd", "Spool", "Current", "Mode")})

    for m in frames:
        if m.is_extended_id or m.is_error_frame or m.is_remote_frame:
            continue
        res = codec.decode_si(m, check_crc=False)
        if not isinstance(res, Decoded):
            continue
        s, n = res.signals, res.node
        if res.function == "Feedback":
            raw = int(s.get("Tick", 0))
            if n in last_raw:
                unwrapped[n] += (raw - last_raw[n]) % mod or mod
            else:
                unwrapped[n] = raw
            last_raw[n] = raw
            now_tick = max(now_tick, unwrapped[n])
            d = series(n)
            d["t_fb"].append(unwrapped[n] / rate if have_fb else m.timestamp - t0)
            d["Position"].append(s["Position"] * 1e3)
            d["PressureA"].append(s["PressureA"] / 1e5)
            d["PressureB"].append(s["PressureB"] / 1e5)
            d["State"].append(s["State"])
        elif res.function == "Command":
            d = series(n)
            d["t_cmd"].append((now_tick + 1) / rate if have_fb else m.timestamp - t0)
            mode = int(s.get("Mode", 0))
            d["Mode"].append(mode)
            d["Spool"].append(s.get("SpoolPositionSetpoint", 0.0) * 1e3 if mode == MODE_SPOOL else math.nan)
            d["Current"].append(s.get("CoilCurrentSetpoint", 0.0) if mode == MODE_CURRENT else math.nan)
        elif res.function == "Emergency":
            events.append((n, (now_tick / rate) if have_fb else m.timestamp - t0, int(s["FaultCode"])))
    return {"nodes": nodes, "events": events, "device_time": have_fb}


def write_plot(frames: Sequence[can.Message], path: str | Path, title: str = "", fd: bool = False,
               rate: float = 1000.0) -> Path:
    """PNG of a trace: Position, chamber pressures and the commanded set-point per node vs time.

    Uses matplotlib's object API on an Agg canvas (no pyplot state, no display, safe in any thread).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from firmware_model.types import FaultCode

    path = Path(path)
    data = trace_series(frames, fd, rate)
    fig = Figure(figsize=(10, 8), layout="constrained")
    FigureCanvasAgg(fig)
    ax_y, ax_p, ax_c = fig.subplots(3, 1, sharex=True)
    for node, d in sorted(data["nodes"].items()):
        ax_y.plot(d["t_fb"], d["Position"], label=f"node {node}")
        ax_p.plot(d["t_fb"], d["PressureA"], label=f"P_A node {node}")
        ax_p.plot(d["t_fb"], d["PressureB"], "--", label=f"P_B node {node}")
        if any(not math.isnan(v) for v in d["Spool"]):
            ax_c.step(d["t_cmd"], d["Spool"], where="post", label=f"X* node {node} [mm]")
        if any(not math.isnan(v) for v in d["Current"]):
            ax_c.step(d["t_cmd"], d["Current"], where="post", label=f"i* node {node} [A]")
    for node, t, code in data["events"]:
        name = FaultCode(code).name if code in FaultCode._value2member_map_ else str(code)
        for ax in (ax_y, ax_p, ax_c):
            ax.axvline(t, color="red", alpha=0.5, lw=0.8)
        ax_y.annotate(f"node {node}: {name}", (t, 1.0), xycoords=("data", "axes fraction"), fontsize=8,
                      color="red", rotation=90, va="top", ha="right")
    ax_y.set_ylabel("Position Y [mm]")
    ax_p.set_ylabel("pressure (gauge) [bar]")
    ax_c.set_ylabel("command set-point")
    ax_c.set_xlabel("device time [s] (from the Feedback Tick)" if data["device_time"] else
                    "time since the first frame [s]")
    for ax in (ax_y, ax_p, ax_c):
        ax.grid(True, alpha=0.3)
        if ax.lines:
            ax.legend(loc="best", fontsize=7)
    if not frames:
        ax_y.text(0.5, 0.5, "no frames on the bus", transform=ax_y.transAxes, ha="center")
    fig.suptitle(title or "IEHA trace", fontsize=9)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    return path


# ---------------------------------------------------------------------------------------------- client


class IEHAClient:
    """The robot side of a test: E2E-correct Command frames out, decoded device frames in (SI units).

    Commands are encoded by the DBC codec with one :class:`dbc.e2e.E2ESender` (alive counter + CRC8), the
    device's frames decoded with an :class:`dbc.e2e.E2EReceiver` (rejections are counted in
    ``rejections``). ``step()`` advances the closed loop by one device tick:

    * lockstep: send SYNC, then wait for every node's Feedback of that tick (docs/architecture.md: the
      commands sent before SYNC k are latched at SYNC k and Feedback k answers it);
    * fast (``emulator`` given): send SYNC (so that the trace has tick boundaries and replays like a
      lockstep one), ``emulator.step(1)``, then read the Feedback;
    * realtime: wait for the next Feedback of every node.

    State seen on the bus: ``feedback[node]`` (latest Feedback signals, SI, plus ``tick``: the client's tick
    count when it arrived), ``history[node]`` (every Feedback), ``emergencies`` (node, FaultCode, FaultData,
    tick), ``heartbeat[node]``, ``fault_code(node)``.
    """

    def __init__(self, bus: can.BusABC, nodes: Sequence[int] = (1,), *, emulator: Emulator | None = None,
                 mode: str | None = None, fd: bool = False, e2e_max_delta: int = 3,
                 timeout: float = 5.0) -> None:
        from dbc.e2e import E2EReceiver, E2ESender

        self.bus = bus
        self.nodes = sorted(int(n) for n in nodes)
        self.emulator = emulator
        self.mode = mode or (emulator.mode if emulator is not None else "lockstep")
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.mode == "fast" and emulator is None:
            raise ValueError("fast mode: pass the emulator (the client advances it with emulator.step)")
        self.codec = shared_codec(fd)
        self.sender = E2ESender()
        self.receiver = E2EReceiver(max_delta=e2e_max_delta)
        self.timeout = timeout
        self.ticks = 0  # ticks advanced by step()
        self.sync_counter = 0
        self.feedback: dict[int, dict[str, Any]] = {}
        self.history: dict[int, list[dict[str, Any]]] = {n: [] for n in self.nodes}
        self.heartbeat: dict[int, dict[str, Any]] = {}
        self.emergencies: list[dict[str, Any]] = []
        self.rejections: Counter[str] = Counter()
        self.sent = 0
        self._fb_ids = {self.codec.frame_id("Feedback", n): n for n in self.nodes}
        self._loops_back = type(bus).__name__ == "UdpMulticastBus"

    # ------------------------------------------------------------------ commands
    def command(self, node: int, mode: int, setpoint: float = 0.0, fault_reset: bool = False) -> can.Message:
        """Send one Command: ``mode`` 0 DISABLED, 1 SPOOL_POSITION (``setpoint`` X* [m]), 2 COIL_CURRENT
        (``setpoint`` i* [A]). Raises :class:`dbc.codec.EncodeError` for a value the DBC cannot carry."""
        signals = {"Mode": int(mode), "FaultReset": 1 if fault_reset else 0,
                   "SpoolPositionSetpoint": setpoint if mode == MODE_SPOOL else 0.0,
                   "CoilCurrentSetpoint": setpoint if mode == MODE_CURRENT else 0.0}
        msg = self.codec.encode_si("Command", node, signals, self.sender)
        self.bus.send(msg)
        self.sent += 1
        return msg

    def spool(self, node: int, x: float) -> can.Message:
        """Mode SPOOL_POSITION with X* = ``x`` [m] (enables a DISABLED device)."""
        return self.command(node, MODE_SPOOL, x)

    def current(self, node: int, i: float) -> can.Message:
        """Mode COIL_CURRENT with i* = ``i`` [A]."""
        return self.command(node, MODE_CURRENT, i)

    def disable(self, node: int, fault_reset: bool = False) -> can.Message:
        """Mode DISABLED; ``fault_reset=True`` after a False one is the rising edge that clears a fault."""
        return self.command(node, MODE_DISABLED, 0.0, fault_reset)

    def sync(self) -> can.Message:
        """Send SYNC (SyncCounter = ticks sent so far, mod 65536): one lockstep tick."""
        msg = self.codec.encode("Sync", 0, {"SyncCounter": self.sync_counter % 65536})
        self.sync_counter += 1
        self.bus.send(msg)
        return msg

    # ------------------------------------------------------------------ receiving
    def poll(self, timeout: float = 0.0) -> list[Decoded]:
        """Read what the bus holds (waiting up to ``timeout`` s for the first frame); returns it decoded."""
        from dbc.codec import Decoded

        out: list[Decoded] = []
        msg = self.bus.recv(timeout)
        while msg is not None:
            res = self._take(msg)
            if isinstance(res, Decoded):
                out.append(res)
            msg = self.bus.recv(0.0)
        return out

    def _take(self, msg: can.Message) -> Any:
        from dbc.codec import Decoded

        info = self.codec.by_id.get(msg.arbitration_id) if not msg.is_extended_id else None
        if info is None or info.function in ("Command", "Sync", "ParamRequest"):
            return None  # foreign, or our own frame looped back (udp_multicast)
        if info.node not in self.history:
            return None
        res = self.codec.decode_si(msg, self.receiver)
        if not isinstance(res, Decoded):
            self.rejections[str(res.reason)] += 1
            return res
        s = dict(res.signals)
        s["tick"] = self.ticks
        if res.function == "Feedback":
            self.feedback[res.node] = s
            self.history[res.node].append(s)
        elif res.function == "Heartbeat":
            self.heartbeat[res.node] = s
        elif res.function == "Emergency":
            self.emergencies.append({"node": res.node, "FaultCode": int(s["FaultCode"]),
                                     "FaultData": s["FaultData"], "tick": self.ticks})
        return res

    def wait_feedback(self, nodes: Iterable[int] | None = None, timeout: float | None = None
                      ) -> dict[int, dict[str, Any]]:
        """Wait until a new Feedback of each node arrived; TimeoutError naming the silent nodes."""
        want = set(self.nodes if nodes is None else nodes)
        end = time.monotonic() + (self.timeout if timeout is None else timeout)
        got: dict[int, dict[str, Any]] = {}
        while want - set(got):
            left = end - time.monotonic()
            if left <= 0:
                missing = ", ".join(map(str, sorted(want - set(got))))
                raise TimeoutError(f"no Feedback from node {missing} within "
                                   f"{self.timeout if timeout is None else timeout:g} s (tick {self.ticks})")
            msg = self.bus.recv(left)
            if msg is None:
                continue
            res = self._take(msg)
            node = self._fb_ids.get(msg.arbitration_id)
            if node is not None and getattr(res, "function", None) == "Feedback":
                got[node] = self.feedback[node]
        self.poll(0.0)
        return got

    # ------------------------------------------------------------------ closed loop
    def step(self, n: int = 1, *, feedback: bool = True) -> dict[int, dict[str, Any]]:
        """Advance ``n`` device ticks (see the class docstring); returns the last Feedback per node.

        Send this tick's commands before calling it. ``feedback=False`` (lockstep/fast) does not wait for
        Feedback, e.g. with a ``drop_feedback`` fault or a FeedbackRateDivider > 1.
        """
        for _ in range(n):
            self.ticks += 1
            if self.mode == "realtime":
                self.wait_feedback()
                continue
            emu = self.emulator
            target = emu.tick + 1 if emu is not None else 0
            sync = self.sync()
            if self.mode == "fast":
                assert emu is not None
                if self._loops_back:
                    self._wait_echo(sync)
                emu.step(1)
            elif emu is not None and emu.spec is not None and not emu.process:
                self._wait_sent(emu, target)
            if feedback:
                self.wait_feedback()
            else:
                self.poll(0.0)
        return {k: self.feedback[k] for k in self.nodes if k in self.feedback}

    def _wait_echo(self, sync: can.Message) -> None:
        """udp_multicast loops our own frames back: once our SYNC is in our socket, the kernel has put it
        (and the commands sent before it) into the emulator's socket too, so its next tick takes them."""
        from dbc.ids import SYNC_ID

        end = time.monotonic() + self.timeout
        data = bytes(sync.data)
        while True:
            msg = self.bus.recv(max(0.0, end - time.monotonic()))
            if msg is None:
                raise TimeoutError(f"udp_multicast did not loop our SYNC back within {self.timeout:g} s")
            if msg.arbitration_id == SYNC_ID and not msg.is_extended_id and bytes(msg.data) == data:
                return
            self._take(msg)

    def _wait_sent(self, emu: Emulator, target: int) -> None:
        """Lockstep: wait until the emulator ran tick ``target`` and sent all of its frames, so that the
        next SYNC never overtakes a Diagnostics or Heartbeat frame of this tick on the bus (the trace then
        assigns every device frame to the SYNC it answers, as ``ieha-ctl verify`` expects). Sent frames
        are the runner's bus counters; the Engine's ``tx.frames`` counts the frames a tick produced."""
        end = time.monotonic() + self.timeout
        while True:
            c = emu.counters
            done = c.get("bus.tx.frames", 0) + c.get("bus.tx.errors", 0) + c.get("bus.tx.bus_down", 0)
            if emu.tick >= target and done >= c.get("tx.frames", 0):
                return
            if time.monotonic() > end:
                raise TimeoutError(f"the emulator did not run tick {target} within {self.timeout:g} s "
                                   f"of SYNC (at tick {emu.tick})")
            time.sleep(5e-5)

    def state(self, node: int) -> int | None:
        """Device state of the latest Feedback (0 BOOT, 1 DISABLED, 2 ENABLED, 3 FAULT), None before any."""
        fb = self.feedback.get(node)
        return None if fb is None else int(fb["State"])

    def fault_code(self, node: int) -> int | None:
        """FaultCode of the node's latest Emergency, else of its latest Heartbeat, else None."""
        for e in reversed(self.emergencies):
            if e["node"] == node:
                return e["FaultCode"]
        hb = self.heartbeat.get(node)
        return None if hb is None or "FaultCode" not in hb else int(hb["FaultCode"])

    def wait_booted(self, timeout_ticks: int = 1000) -> int:
        """Step until every node reports a state other than BOOT; returns the ticks it took."""
        for k in range(1, timeout_ticks + 1):
            self.step()
            if all(self.state(n) not in (None, BOOT) for n in self.nodes):
                return k
        raise TimeoutError(f"nodes still in BOOT after {timeout_ticks} ticks")

    def enable(self, x: float = 0.0, timeout_ticks: int = 1000) -> None:
        """Boot, then command SPOOL_POSITION X* = ``x`` to every node until all report ENABLED."""
        self.wait_booted(timeout_ticks)
        for _ in range(timeout_ticks):
            for n in self.nodes:
                self.spool(n, x)
            self.step()
            if all(self.state(n) == ENABLED for n in self.nodes):
                return
        why = ", ".join(f"{n}: state {self.state(n)} fault {self.fault_code(n)}" for n in self.nodes)
        raise TimeoutError(f"nodes not ENABLED after {timeout_ticks} ticks: {why}")


# ---------------------------------------------------------------------------------------------- pytest hooks


def pytest_addoption(parser: pytest.Parser) -> None:
    for name, (kind, help_) in _INI.items():
        parser.addini(name, help_, type=kind, default=None if kind == "string" else name == "ieha_plot")
    group = parser.getgroup("ieha", "virtual IEHA fixtures (emulator.pytest_plugin)")
    group.addoption("--ieha-mode", dest="ieha_mode", default=None, choices=MODES,
                    help="emulator mode for every ieha test (overrides the ini; a marker overrides this)")
    group.addoption("--ieha-interface", dest="ieha_interface", default=None,
                    help="bus of the ieha fixtures: virtual or udp_multicast")
    group.addoption("--ieha-nodes", dest="ieha_nodes", default=None, help="node IDs, e.g. 1-4")
    group.addoption("--ieha-seed", dest="ieha_seed", default=None, help="seed for every ieha test")
    group.addoption("--ieha-trace", dest="ieha_trace", default=None, choices=TRACE_POLICIES,
                    help="keep CAN traces: failed (default), always, never")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line(
        "markers",
        "ieha(nodes=[1], mode='lockstep', seed=0, bus='virtual', params=None, firmware_params=None, "
        "faults=None, rate=1000, fd=False, trace='failed', plot=True, channel=None, bus_kwargs={}, "
        "emulator={}): options of the ieha_emulator / ieha_bus / ieha_client fixtures "
        "(emulator.pytest_plugin)",
    )


@dataclass
class _TestRun:
    """What the fixtures of one test leave for the report hook."""

    options: IEHAOptions
    capture: TraceCapture | None = None
    emulator: Any = None
    failed: bool = False
    attached: str | None = None
    plot_path: Path | None = None


_RUN = pytest.StashKey[_TestRun]()


def _safe_name(nodeid: str) -> str:
    name = re.sub(r"[^A-Za-z0-9_.-]+", "_", nodeid.split("::", 1)[-1])[:60]
    return name or "test"


@pytest.hookimpl(wrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Any:
    report = yield
    run = item.stash.get(_RUN, None)
    if run is None:
        return report
    if not report.failed:
        if report.when == "call" and run.options.trace == "always" and run.capture is not None:
            report.sections.append(("IEHA", f"IEHA trace: {run.capture.path}"))  # shown with -rP
            item.user_properties.append(("ieha_trace", str(run.capture.path)))
        return report
    run.failed = True
    first = run.attached is None
    text = _failure_note(item, run)
    if text is None:
        return report
    if first and run.capture is not None:  # junit-xml takes the properties from the teardown report
        item.user_properties.append(("ieha_trace", str(run.capture.path)))
        if run.plot_path is not None:
            item.user_properties.append(("ieha_plot", str(run.plot_path)))
    longrepr = report.longrepr
    if hasattr(longrepr, "addsection"):
        longrepr.addsection("IEHA", text)
    elif isinstance(longrepr, str):
        report.longrepr = f"{longrepr}\n\n{text}"
    else:
        report.sections.append(("IEHA", text))
    return report


def _failure_note(item: pytest.Item, run: _TestRun) -> str | None:
    """Flush the trace, draw the plot (once per test) and say where both are."""
    cap = run.capture
    if cap is None:
        return None
    if run.attached is not None:
        return run.attached
    notes = []
    try:
        cap.flush()
    except Exception as e:
        notes.append(f"trace flush failed: {e}")
    plot = "not drawn (plot=False)"
    if run.options.plot:
        try:
            title = item.nodeid if cap.count == len(cap.frames) else (
                f"{item.nodeid} (last {len(cap.frames)} of {cap.count} frames)")
            run.plot_path = write_plot(list(cap.frames), cap.path.with_name("plot.png"), title=title,
                                       fd=run.options.fd, rate=run.options.rate)
            plot = str(run.plot_path)
        except Exception as e:
            plot = f"failed ({type(e).__name__}: {e})"
    text = f"IEHA trace: {cap.path} ({cap.count} frames), plot: {plot}"
    if run.emulator is not None:
        with contextlib.suppress(Exception):
            states = []
            for n in run.emulator.nodes:
                st = run.emulator.state(n)
                states.append(f"node {n} {getattr(st['state'], 'name', st['state'])} "
                              f"fault {getattr(st['fault'], 'name', st['fault'])} Y {st['Y'] * 1e3:.3f} mm")
            text += f"\nIEHA at tick {run.emulator.tick}: " + "; ".join(states)
    if notes:
        text += "\n" + "\n".join(notes)
    run.attached = text
    return text


# ---------------------------------------------------------------------------------------------- fixtures


@pytest.fixture
def ieha_options(request: pytest.FixtureRequest) -> IEHAOptions:
    """The resolved options of this test (marker > command line > ini > defaults)."""
    try:
        return resolve_options(request.node)
    except OptionError as e:
        pytest.fail(str(e), pytrace=False)


@pytest.fixture
def _ieha_run(request: pytest.FixtureRequest, ieha_options: IEHAOptions):
    run = _TestRun(ieha_options)
    request.node.stash[_RUN] = run
    yield run


@pytest.fixture
def _ieha_spec(ieha_options: IEHAOptions) -> BusSpec:
    try:
        return bus_spec(ieha_options)
    except OptionError as e:
        pytest.fail(str(e), pytrace=False)


@pytest.fixture
def ieha_trace(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory,
               _ieha_run: _TestRun, _ieha_spec: BusSpec):
    """The :class:`TraceCapture` of this test's bus (None with ``trace="never"``). Its file is
    ``<basetemp>/ieha-<test>N/trace.log``; it is deleted after a passing test unless ``trace="always"``."""
    opts = _ieha_run.options
    if opts.trace == "never":
        yield None
        return
    directory = tmp_path_factory.mktemp(f"ieha-{_safe_name(request.node.nodeid)}", numbered=True)
    cap = TraceCapture(_ieha_spec, directory / "trace.log")
    _ieha_run.capture = cap
    cap.start()
    try:
        yield cap
    finally:
        cap.stop()
        if not _ieha_run.failed and opts.trace == "failed":
            with contextlib.suppress(OSError):
                cap.path.unlink()
                directory.rmdir()


@pytest.fixture
def ieha_emulator(_ieha_run: _TestRun, _ieha_spec: BusSpec, ieha_trace: TraceCapture | None):
    """A started :class:`emulator.api.Emulator` on this test's isolated bus; stopped at teardown."""
    from .api import Emulator

    o = _ieha_run.options
    before = set(threading.enumerate())
    faults = o.faults
    if isinstance(faults, Path):
        faults = str(faults)
    emu = Emulator(bus=_ieha_spec, nodes=list(o.nodes), mode=o.mode, params=o.params,
                   firmware_params=o.firmware_params, seed=o.seed, faults=faults, rate=o.rate, fd=o.fd,
                   **dict(o.emulator))
    try:
        emu.start()
        _ieha_run.emulator = emu
        yield emu
    finally:
        emu.stop()
        _ieha_run.emulator = None
        left = [t for t in threading.enumerate() if t not in before and t.name.startswith("ieha-emu")
                and t.is_alive()]
        if left:
            raise RuntimeError(f"IEHA emulator thread(s) still running after stop: {[t.name for t in left]}")


@pytest.fixture
def ieha_bus(ieha_emulator: Emulator, _ieha_spec: BusSpec):
    """A python-can bus on the emulator's channel, for the test's own controller; shut down at teardown."""
    from .buses import open_bus

    bus = open_bus(_ieha_spec)
    try:
        yield bus
    finally:
        bus.shutdown()


@pytest.fixture
def ieha_client(ieha_bus: can.BusABC, ieha_emulator: Emulator, ieha_options: IEHAOptions) -> IEHAClient:
    """An :class:`IEHAClient` on ``ieha_bus`` for every node of the test."""
    return IEHAClient(ieha_bus, ieha_options.nodes, emulator=ieha_emulator, fd=ieha_options.fd)


def with_options(options: IEHAOptions, **changes: Any) -> IEHAOptions:
    """A copy of ``options`` with ``changes`` validated like marker keywords."""
    return replace(options, **{k: _check(k, v, "with_options", Path.cwd()) for k, v in changes.items()})
