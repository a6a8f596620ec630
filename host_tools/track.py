"""``ieha-ctl track``: the robot's joint controller for one or more IEHA nodes.

Each tick it reads the nodes' Feedback, runs :class:`host_tools.controller.PositionController` against the
reference trajectory, and sends each node a Command (Mode SPOOL_POSITION, X* = SpoolPositionSetpoint). The bus
side — E2E signing and checking, SYNC, decoding, the acceptance filter, Tick bookkeeping — is
:class:`host_tools.client.IEHAClient`'s; this module keeps the control law, the trajectories, the timing loop
and the report. Around the run it follows the device state machine:
wait out BOOT, reset a FAULT with a FaultReset rising edge while in Mode DISABLED, enable by commanding
SPOOL_POSITION, and leave the devices DISABLED at the end.

Two timing modes:

* free-running (default): a fixed-rate loop on absolute deadlines (monotonic clock, sleep then spin);
  the controller uses the newest feedback; a missed feedback is a gap in the device's Tick sequence.
* ``--sync`` (time master, docs/architecture.md lock-step semantics): tick k = send SYNC k, then the
  commands computed from feedback k−1, then wait for every node's feedback of tick k (a timeout is a missed
  feedback). With ``ieha-emu --mode lockstep`` the closed loop is deterministic and runs as fast as the two
  processes can exchange frames.

Tracking error is e_k = Y*(t_k) − Y_k with Y_k the feedback used at tick k (free-running: the newest at the
tick; ``--sync``: the feedback of tick k itself). Positions are relative to each node's position when the
run starts unless ``absolute`` is set (then Y* is the trajectory value itself, in m over the 0–100 mm stroke).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np

from dbc.errors import IEHAError

from .client import BOOT, ENABLED, FAULT, MODE_DISABLED, MODE_SPOOL, IEHAClient, NodeView
from .controller import Gains, PositionController
from .jitter import stats
from .response import step_metrics
from .trajectories import Step, Trajectory

STATE_NAMES = {0: "BOOT", 1: "DISABLED", 2: "ENABLED", 3: "FAULT"}
FAULT_NAMES = {
    0: "NONE",
    1: "COMMAND_TIMEOUT",
    2: "E2E_ERRORS",
    3: "OVER_PRESSURE",
    4: "POSITION_LIMIT",
    5: "END_STOP_SPEED",
    6: "COIL_OVERCURRENT",
    7: "SENSOR_IMPLAUSIBLE",
    8: "SUPPLY_PRESSURE_LOSS",
    9: "INVALID_SETPOINT",
}
# Timeouts (s). Each guards against a device that is really absent or gone, never a slow one: a freshly
# started emulator takes seconds to import and boot (more on a loaded machine), and a loaded machine can
# stall either process for a good fraction of a second.
CONNECT_TIMEOUT = 30.0  # no answer (or still BOOT) at the start -> "no feedback from node ..."
WAIT_REPORT_S = 3.0  # while connecting, "waiting for node 1 on ..." this often
LOST_TIMEOUT = 5.0  # no feedback at all during the run -> "lost during the run"
SYNC_FEEDBACK_TIMEOUT = 2.0  # --sync: feedback k not there after this -> counted missed (a lost SYNC)


class TrackError(IEHAError, RuntimeError):
    """The run could not be done as asked (no answer, device fault); one line, exit code 1."""

    def __init__(self, message: str, result: dict[str, Any] | None = None):
        super().__init__(message)
        self.result = result


def fault_name(code: int | None) -> str:
    if code is None:
        return "unknown (no Heartbeat or Emergency seen)"
    return f"{FAULT_NAMES.get(int(code), 'UNKNOWN')} ({int(code)})"


@dataclass
class TrackConfig:
    nodes: list[int]
    trajectories: dict[int, Trajectory]
    duration: float = 5.0
    rate: float = 1000.0
    sync: bool = False
    gains: Gains = field(default_factory=Gains)
    absolute: bool = False
    connect_timeout: float = CONNECT_TIMEOUT  # s for every node to answer and leave BOOT -> TrackError
    feedback_timeout: float = SYNC_FEEDBACK_TIMEOUT  # --sync: s to wait for feedback k before it is missed
    lost_timeout: float = LOST_TIMEOUT  # s without feedback during the run -> TrackError
    reset_faults: bool = True
    fd: bool = False
    e2e_max_delta: int = 3
    disable_ticks: int = 5
    spin_margin: float = 200e-6  # free-running: sleep until this long before a deadline, then spin
    progress: bool = False
    on_wait: Callable[[str], None] | None = None  # told "waiting for node 1 on ..." while connecting
    rx_filter: bool = True  # accept only the nodes' device frames (off: e.g. a --log keeps the whole bus)


class Controller:
    """track's device procedures (connect, fault reset, disable) over the robot-side client."""

    def __init__(self, bus: can.BusABC, cfg: TrackConfig, bus_name: str = "bus", log=None):
        self.cfg = cfg
        self.bus_name = bus_name
        self.log = log  # BackgroundWriter or None: every frame sent, and what the client saw of the bus
        self.client = IEHAClient(
            bus,
            cfg.nodes,
            mode="lockstep" if cfg.sync else "realtime",
            fd=cfg.fd,
            e2e_max_delta=cfg.e2e_max_delta,
            rate=cfg.rate,
            saturate=True,
            keep_history=False,
            tap=log.put if log is not None else None,
            bus_name=bus_name,
            send_timeout=0.01,
            accept_filter=cfg.rx_filter,
        )
        self.client.sync_counter = 1  # track's SYNCs count from 1 (as its traces always had them)
        self.links: dict[int, NodeView] = self.client.links
        self.fault_reset = dict.fromkeys(cfg.nodes, False)
        self.period = self.client.period

    @property
    def foreign(self) -> int:
        return self.client.foreign

    def send_sync(self) -> None:
        self.client.sync()

    def send_command(self, node: int, mode: int, x_cmd: float = 0.0) -> None:
        self.client.command(node, mode, x_cmd, self.fault_reset[node])

    def poll(self, timeout: float) -> int:
        """Process frames until ``timeout`` (s) passes with nothing new; 0 drains what is queued."""
        return self.client.drain(timeout)

    def wait_feedback_tick(self, timeout: float) -> list[int]:
        """--sync: process frames until every node has this tick's feedback; returns the nodes that missed."""
        return self.client.wait_tick(timeout)

    # ------------------------------------------------------------------ ticks
    def idle_tick(self, mode: int = MODE_DISABLED, x: dict[int, float] | None = None) -> list[int]:
        """One tick that sends the same kind of command to every node (connect, reset, disable)."""
        if self.cfg.sync:
            self.send_sync()
            for n in self.cfg.nodes:
                self.send_command(n, mode, (x or {}).get(n, 0.0))
            return self.wait_feedback_tick(self.cfg.feedback_timeout)
        for n in self.cfg.nodes:
            self.send_command(n, mode, (x or {}).get(n, 0.0))
        self.poll(self.period)
        return []

    def no_answer(self, nodes: list[int], what: str) -> TrackError:
        names = ", ".join(str(n) for n in nodes)
        hint = " (is ieha-emu running on this bus?" + (
            " lockstep needs --sync)" if not self.cfg.sync else " is it in --mode lockstep?)"
        )
        return TrackError(
            f"no {what} from node{'s' if len(nodes) > 1 else ''} {names} on {self.bus_name} "
            f"within {self.cfg.connect_timeout:g} s{hint}"
        )

    def connect(self) -> None:
        """Wait until every node answers and has left BOOT; reset faults (FaultReset edge in DISABLED)."""
        t0 = time.monotonic()
        t_end = t0 + self.cfg.connect_timeout
        next_report = t0 + WAIT_REPORT_S
        # sync: need a few consecutive in-step ticks so the SYNC↔Tick offset is right
        in_step = 0
        while True:
            missing = self.idle_tick()
            silent = [n for n, link in self.links.items() if link.fb_count == 0]
            booting = [n for n, link in self.links.items() if link.state in (None, BOOT)]
            if self.cfg.sync:  # a missing node's offset is re-taken on its next feedback (the client's)
                in_step = 0 if missing else in_step + 1
            if not silent and not booting and (not self.cfg.sync or in_step >= 3):
                break
            now = time.monotonic()
            if now >= next_report and self.cfg.on_wait is not None:
                waiting = silent or booting or list(self.cfg.nodes)
                what = " to leave BOOT" if not silent and booting else ""
                self.cfg.on_wait(
                    f"waiting for node{'s' * (len(waiting) > 1)} {', '.join(map(str, waiting))} on "
                    f"{self.bus_name}{what}… ({now - t0:.0f} s; giving up after "
                    f"{self.cfg.connect_timeout:g} s, --timeout)"
                )
                next_report = now + WAIT_REPORT_S
            if now > t_end:
                if silent:
                    raise self.no_answer(silent, "feedback")
                if booting:
                    raise TrackError(
                        f"node(s) {booting} still in BOOT after {self.cfg.connect_timeout:g} s "
                        f"on {self.bus_name}"
                    )
                raise self.no_answer([n for n in self.cfg.nodes], "in-step feedback (SYNC/Tick mismatch)")
        faulted = [n for n, link in self.links.items() if link.state == FAULT]
        if not faulted:
            return
        self._await_fault_codes(faulted)
        if not self.cfg.reset_faults:
            n = faulted[0]
            code = fault_name(self.links[n].fault_code)
            raise TrackError(
                f"node {n} on {self.bus_name} is in FAULT: {code}"
                " (reset it with FaultReset, or run without --no-reset)"
            )
        for value in (0, 1, 1, 1, 0, 0):
            for n in faulted:
                self.fault_reset[n] = value
            self.idle_tick()
        for _ in range(5):
            self.idle_tick()
        still = [n for n in faulted if self.links[n].state == FAULT]
        if still:
            n = still[0]
            raise TrackError(
                f"node {n} on {self.bus_name} stays in FAULT after a FaultReset: "
                f"{fault_name(self.links[n].fault_code)} (its cause is still present)"
            )

    def _await_fault_codes(self, nodes: list[int], ticks: int = 150) -> None:
        """Fault codes come with Heartbeat (100 ms) and Emergency: wait up to ``ticks`` for them."""
        for n in nodes:
            if self.links[n].fault_code in (None, 0):
                self.links[n].fault_code = None
        for _ in range(ticks):
            if all(self.links[n].fault_code not in (None, 0) for n in nodes):
                return
            self.idle_tick()

    def disable(self) -> None:
        """Command DISABLED until every node reports it (or FAULT), at most ``connect_timeout``."""
        for _ in range(self.cfg.disable_ticks):
            self.idle_tick(MODE_DISABLED)
        t_end = time.monotonic() + self.cfg.lost_timeout
        while any(link.state == ENABLED for link in self.links.values()) and time.monotonic() < t_end:
            self.idle_tick(MODE_DISABLED)


def run(bus: can.BusABC, cfg: TrackConfig, bus_name: str = "bus", log=None) -> dict[str, Any]:
    """Run the whole tracking experiment and return the result dict (see module docstring)."""
    try:
        return _run(Controller(bus, cfg, bus_name, log))
    except ConnectionError as e:  # the client's "cannot send on ..." / "receive failed on ..."
        raise TrackError(str(e)) from None


def _run(ctl: Controller) -> dict[str, Any]:
    cfg, bus_name = ctl.cfg, ctl.bus_name
    ctl.connect()
    nodes = cfg.nodes
    n_nodes = len(nodes)
    y0 = np.array([ctl.links[n].y for n in nodes])
    origin = np.zeros(n_nodes) if cfg.absolute else y0
    pid = PositionController(n_nodes, cfg.gains, dt=ctl.period)
    n_ticks = max(1, round(cfg.duration * cfg.rate))
    err = np.full((n_ticks, n_nodes), np.nan)
    sat = np.zeros(n_nodes, dtype=np.int64)
    missed_sync = np.zeros(n_nodes, dtype=np.int64)
    lateness = np.zeros(n_ticks)
    compute = np.zeros(n_ticks)
    rtt = np.zeros(n_ticks)
    skipped = 0
    fault: dict[str, Any] | None = None
    t_traj = np.arange(n_ticks) / cfg.rate
    refs = {n: cfg.trajectories[n].sample(t_traj) for n in nodes}
    y_ref_all = np.stack([refs[n][0] for n in nodes], axis=1) + origin
    v_ref_all = np.stack([refs[n][1] for n in nodes], axis=1)
    missed_before = {n: ctl.links[n].missed for n in nodes}
    fb_before = {n: ctl.links[n].fb_count for n in nodes}
    bar = _progress(n_ticks, cfg.progress)
    wall0 = time.monotonic()
    next_deadline = wall0
    i = 0
    while i < n_ticks:
        if not cfg.sync:
            _sleep_until(next_deadline, cfg.spin_margin)
            now = time.monotonic()
            late = now - next_deadline
            if late > ctl.period:  # overrun policy: skip the slots we missed (counted), keep the schedule
                skip = min(int(late // ctl.period), n_ticks - 1 - i)
                skipped += skip
                i += skip
                next_deadline += skip * ctl.period
                late = now - next_deadline
            lateness[i] = late
            ctl.poll(0.0)
        t_start = time.monotonic()
        if cfg.sync:
            ctl.send_sync()
        y = np.array([ctl.links[n].y for n in nodes])
        v = np.array([ctl.links[n].v for n in nodes])
        x_cmd = pid.update(y_ref_all[i], v_ref_all[i], y, v)
        sat += pid.saturated
        for j, n in enumerate(nodes):
            ctl.send_command(n, MODE_SPOOL, float(x_cmd[j]))
        compute[i] = time.monotonic() - t_start
        if cfg.sync:
            missing = ctl.wait_feedback_tick(cfg.feedback_timeout)
            rtt[i] = time.monotonic() - t_start
            ctl.poll(0.0)  # the rest of the tick's burst (Diagnostics, Heartbeat) before the next SYNC
            for n in missing:  # (the client re-anchors the SYNC↔Tick offset on the next feedback)
                missed_sync[nodes.index(n)] += 1
            y_now = np.array([ctl.links[n].y for n in nodes])
            err[i] = y_ref_all[i] - y_now
        else:
            err[i] = y_ref_all[i] - y
        states = [ctl.links[n].state for n in nodes]
        if FAULT in states:
            n = nodes[states.index(FAULT)]
            fault = {"node": n, "tick": i}
            break
        lost_after = max(cfg.lost_timeout, 2 * cfg.feedback_timeout) if cfg.sync else cfg.lost_timeout
        stale = [n for n in nodes if time.monotonic() - ctl.links[n].t_fb > lost_after]
        if stale:
            ctl.disable()
            raise TrackError(
                f"feedback from node{'s' if len(stale) > 1 else ''} {', '.join(map(str, stale))} on "
                f"{bus_name} lost during the run: none for {lost_after:g} s"
            )
        if bar is not None:
            bar.update(1)
        i += 1
        next_deadline += ctl.period
    wall = time.monotonic() - wall0
    if bar is not None:
        bar.close()
    if fault is not None:
        ctl._await_fault_codes([fault["node"]])
        link = ctl.links[fault["node"]]
        fault.update(code=link.fault_code, name=fault_name(link.fault_code), data=link.fault_data)
    ctl.disable()

    done = np.isfinite(err).all(axis=1)
    e = err[done]
    per_node: dict[str, Any] = {}
    for j, n in enumerate(nodes):
        link = ctl.links[n]
        ej = np.abs(e[:, j]) if e.size else np.zeros(0)
        missed = int(missed_sync[j]) if cfg.sync else link.missed - missed_before[n]
        per_node[str(n)] = {
            "trajectory": cfg.trajectories[n].spec,
            "start_position_m": float(y0[j]),
            "rms_error_m": float(np.sqrt(np.mean(ej**2))) if ej.size else math.nan,
            "max_error_m": float(ej.max()) if ej.size else math.nan,
            "final_error_m": float(ej[-1]) if ej.size else math.nan,
            "missed_feedback": missed,
            "feedback_frames": link.fb_count - fb_before[n],
            "stale_feedback": link.stale,
            "e2e_rejections": dict(link.rejections),
            "saturated_fraction": float(sat[j] / max(1, len(e))),
            "final_state": STATE_NAMES.get(link.state, str(link.state)),
        }
        traj = cfg.trajectories[n]
        if isinstance(traj, Step):  # Y_k = Y*_k − e_k at the ticks that ran
            per_node[str(n)]["step"] = step_metrics(
                t_traj, y_ref_all[:, j] - err[:, j], float(y_ref_all[-1, j]), traj.amplitude, traj.t0
            )
    rej_total: Counter = Counter()
    for link in ctl.links.values():
        rej_total.update(link.rejections)
    n_done = int(done.sum())
    result: dict[str, Any] = {
        "ok": fault is None,
        "mode": "sync" if cfg.sync else "free-running",
        "bus": bus_name,
        "nodes": nodes,
        "rate_hz": cfg.rate,
        "ticks": n_done,
        "duration_s": n_done / cfg.rate,
        "wall_s": wall,
        "realtime_factor": (n_done / cfg.rate) / wall if wall > 0 else math.nan,
        "rms_error_m": max((p["rms_error_m"] for p in per_node.values()), default=math.nan),
        "max_error_m": max((p["max_error_m"] for p in per_node.values()), default=math.nan),
        "final_error_m": max((p["final_error_m"] for p in per_node.values()), default=math.nan),
        "missed_feedback": sum(p["missed_feedback"] for p in per_node.values()),
        "feedback_frames": sum(p["feedback_frames"] for p in per_node.values()),
        "e2e_rejections": {"total": int(sum(rej_total.values())), **dict(rej_total)},
        "foreign_frames": ctl.foreign,
        "loop": _loop_stats(cfg.sync, lateness[:n_done], compute[:n_done], rtt[:n_done], skipped),
        "per_node": per_node,
        "gains": cfg.gains.__dict__,
        "fault": fault,
    }
    rx = ctl.client.rx
    if rx is not None:  # frames the acceptance filter kept from the loop (none on SocketCAN: the kernel's)
        result.update(rx_filter=rx.method, filtered_frames=rx.discarded, kernel_dropped=rx.drops())
    if fault is not None:
        data = f", FaultData {fault['data']:g}" if fault.get("data") is not None else ""
        raise TrackError(
            f"node {fault['node']} on {bus_name} went to FAULT at tick {fault['tick']}: "
            f"{fault['name']}{data}",
            result,
        )
    return result


def _loop_stats(sync: bool, lateness, compute, rtt, skipped) -> dict[str, Any]:
    out: dict[str, Any] = {"compute_s": stats(compute)}
    if sync:
        out["round_trip_s"] = stats(rtt)
    else:
        out["wake_lateness_s"] = stats(lateness)
        out["skipped_ticks"] = skipped
    return out


def _sleep_until(deadline: float, margin: float) -> None:
    delay = deadline - time.monotonic() - margin
    if delay > 0:
        time.sleep(delay)
    while time.monotonic() < deadline:
        pass


def _progress(total: int, enabled: bool):
    if not enabled:
        return None
    from tqdm import tqdm

    return tqdm(total=total, unit="tick", leave=False, mininterval=0.5)


def format_result(r: dict[str, Any]) -> str:
    mm = 1e3
    lines = [
        f"track ({r['mode']}) on {r['bus']}: {r['ticks']} ticks = {r['duration_s']:.3f} s in "
        f"{r['wall_s']:.3f} s wall ({r['realtime_factor']:.2f}x real time)"
    ]
    for n, p in r["per_node"].items():
        rej = sum(p["e2e_rejections"].values())
        lines.append(
            f"  node {n:>2} {p['trajectory']:<24} rms {p['rms_error_m'] * mm:.4f} mm  "
            f"max {p['max_error_m'] * mm:.4f} mm  final {p['final_error_m'] * mm:.4f} mm  "
            f"missed {p['missed_feedback']}  e2e-rejected {rej}  saturated "
            f"{p['saturated_fraction'] * 100:.1f} %  state {p['final_state']}"
        )
        if "step" in p:
            st, settle = p["step"], p["step"]["settling_time_s"]
            shown = f"{settle * 1e3:.0f} ms" if math.isfinite(settle) else "not within the run"
            lines.append(f"          step: settling (2 %) {shown}, overshoot {st['overshoot_pct']:.1f} %")
    lp = r["loop"]
    c = lp["compute_s"]
    if "round_trip_s" in lp:
        t = lp["round_trip_s"]
        lines.append(
            f"  loop: SYNC->feedback round trip p50 {t['p50'] * 1e6:.0f} µs  "
            f"p99 {t['p99'] * 1e6:.0f} µs"
            f"  max {t['max'] * 1e6:.0f} µs; compute p99 {c['p99'] * 1e6:.0f} µs"
        )
    elif lp.get("wake_lateness_s", {}).get("count"):
        t = lp["wake_lateness_s"]
        lines.append(
            f"  loop: wake lateness p50 {t['p50'] * 1e6:.0f} µs  p99 {t['p99'] * 1e6:.0f} µs  "
            f"max {t['max'] * 1e6:.0f} µs; skipped ticks {lp['skipped_ticks']}; compute p99 "
            f"{c['p99'] * 1e6:.0f} µs"
        )
    lines.append(
        f"  total: rms {r['rms_error_m'] * mm:.4f} mm  max {r['max_error_m'] * mm:.4f} mm  "
        f"final {r['final_error_m'] * mm:.4f} mm  missed feedback {r['missed_feedback']}  "
        f"E2E rejections {r['e2e_rejections']['total']}"
    )
    return "\n".join(lines)
