"""CiA 301 device layer: an Engine behind NMT, heartbeat, SDO and EMCY (``ieha-emu run --profile canopen``).

:class:`CANopenEngine` has the Engine's tick interface, so every runner drives it unchanged. Per tick:

* Receive: NMT (0x000, node-addressed or broadcast) and SDO requests (0x600+n) are handled here; Command
  PDOs reach the Engine only while the node is OPERATIONAL (otherwise the firmware sees no command: a
  DISABLED drive stays neutral, an ENABLED one falls to its watchdog, COMMAND_TIMEOUT, neutral). SYNC and
  everything else go to the Engine as they are (it counts echoes and foreign frames).
* Device parameters (0x2000 + ParamIndex) are read and written through the Engine's own parameter path —
  a ParamRequest frame of the classic profile handed to the Engine in this tick — so the firmware serves
  them exactly as in the classic profile (range checks, guarded states); its ParamResponse becomes the
  SDO answer (ParamStatus -> abort code by the template's ``param_status_abort``) and never reaches the bus.
* NMT reset node restores the writable device parameters to their power-on values (through the same
  path); reset communication keeps them. Both reset 0x1017 and end an SDO transfer, then boot again.
* Transmit: Feedback/Diagnostics PDOs only in OPERATIONAL; the Engine's Emergency becomes a CiA 301 EMCY
  (not in STOPPED) and sets 0x1001; the classic Heartbeat is replaced by the boot-up message (once the
  firmware left BOOT, and after each NMT reset) and the 1-byte heartbeat every 0x1017 ms.

Deterministic like the Engine: everything follows from the frames and the tick count.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import can

from dbc import EncodeError
from dbc import canopen as co
from dbc.generate import load_template

from .nmt import INITIALISING, Nmt
from .sdo import ParamJob, SdoServer

_BOOT = 0  # firmware DeviceState.BOOT (the DBC's DeviceState value table)


class _Node:
    def __init__(self, node: int, od: dict[int, co.Object], status_abort: dict[str, int], hb_ms: int) -> None:
        self.node = node
        self.nmt = Nmt()
        self.error_register = 0
        self.heartbeat_ms = hb_ms
        self.last: dict[str, bytes] = {}  # last PDO payload by function (Command received, others sent)
        self.sdo = SdoServer(od, self.read, self.write, status_abort)
        self.booted_once = False

    def read(self, e: co.Entry) -> object:
        if e.param is not None:
            return None
        if e.index == 0x1001:
            return self.error_register
        if e.index == 0x1017:
            return self.heartbeat_ms
        if e.signal is not None:
            fn, _, start, length, signed = e.signal
            data = self.last.get(fn)
            if data is None:
                return 0
            raw = (int.from_bytes(data, "little") >> start) & ((1 << length) - 1)
            if signed and raw >> (length - 1):
                raw -= 1 << length
            return bool(raw) if e.dtype == "BOOLEAN" else raw
        return e.value(self.node)

    def write(self, e: co.Entry, value: object) -> str | None:
        if e.index == 0x1017:
            self.heartbeat_ms = int(value)  # type: ignore[call-overload]
            return None
        return "read_only"


class CANopenEngine:
    """The CiA 301 view of ``engine`` (an ``emulator.engine.Engine`` of the classic profile)."""

    def __init__(self, engine: Any, template: dict[str, Any] | None = None) -> None:
        if getattr(engine, "fd", False):
            raise ValueError("the CANopen profile is classic CAN (CiA 301): not with --fd")
        self.engine = engine
        tpl = template or load_template()
        self.od = co.object_dictionary(tpl)
        self.emcy = co.emcy_table(tpl)
        cot = tpl["canopen"]
        self.status_names = {int(k): v for k, v in tpl["value_tables"]["ParamStatus"].items()}
        self.hb_default = int(cot["heartbeat_ms"])
        self.base = int(cot["manufacturer_base"])
        self.nodes = list(engine.nodes)
        self.counters = engine.counters  # one counter set: ours under "canopen."
        self.rate = float(engine.rate)
        self.n = {n: _Node(n, self.od, cot["param_status_abort"], self.hb_default) for n in self.nodes}
        codec = engine.codec
        self._tx: dict[int, tuple[str, int]] = {}
        for fn in ("Feedback", "Diagnostics", "Emergency", "ParamResponse", "Heartbeat"):
            for n in self.nodes:
                self._tx[codec.frame_id(fn, n)] = (fn, n)
        self._cmd = {codec.frame_id("Command", n): n for n in self.nodes}
        self._sdo = {co.SDO_RX_BASE + n: n for n in self.nodes}
        self._backlog: dict[int, list[bytes]] = {n: [] for n in self.nodes}
        self.tx_wire_ns = 0  # of what this layer sent (the Engine's figure includes what it dropped)
        # power-on values of the writable device parameters (restored by NMT reset node), read from the device
        self._param_index = {p["name"]: p["index"] for p in tpl["parameter"]}
        rw = [p["index"] for p in tpl["parameter"] if p["access"] == "rw"]
        self._power_on = {n: {i: engine.device.node(n).param_value(i) for i in rw} for n in self.nodes}
        self._jobs: dict[int, list[ParamJob | None]] = {}
        self._to_engine: list[Any] = []

    @property
    def extra_rx_ids(self) -> frozenset[int]:
        """IDs this layer consumes beyond the Engine's (the bus runner's acceptance filter adds them)."""
        return frozenset({co.NMT_ID})

    def __getattr__(self, name: str) -> Any:  # tick_count, codec, state, inject, ... are the Engine's
        return getattr(self.__dict__["engine"], name)

    def nmt_state(self, node: int) -> int:
        """The node's NMT state (dbc.canopen.STATE_*; -1 while initialising)."""
        return self.n[node].nmt.state

    # ---------------------------------------------------------------------------------------- tick
    def tick(self, frames_in: Sequence[can.Message] = ()) -> list[can.Message]:
        return [m for _, m in self.tick_scheduled(frames_in)]

    def tick_scheduled(self, frames_in: Sequence[can.Message] = ()) -> list[tuple[int, can.Message]]:
        k = self.engine.tick_count
        c = self.counters
        out: list[tuple[int, can.Message]] = []
        to_engine: list[Any] = []
        jobs: dict[int, list[ParamJob | None]] = {}  # per node, the open parameter accesses in order
        self._jobs, self._to_engine = jobs, to_engine  # None: a reset-node restore (no SDO answer)
        for n, backlog in self._backlog.items():
            if backlog:
                pending, self._backlog[n] = backlog, []
                for data in pending:
                    self._sdo_in(n, data, out, to_engine, jobs)
        for msg in frames_in:
            try:
                aid = int(msg.arbitration_id)
                plain = not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame)
                data = bytes(msg.data)
            except Exception:
                to_engine.append(msg)  # the Engine counts what it cannot read
                continue
            if plain and aid == co.NMT_ID:
                self._nmt(data, out)
            elif plain and aid == co.SYNC_ID and len(data) < 2:
                c["canopen.rx.sync_cia301"] += 1  # a CiA 301 SYNC (no or 1-byte counter): ticks the
                # lock-step runner like ours; the Engine would count it as a wrong-length SYNC
            elif plain and aid in self._sdo:
                n = self._sdo[aid]
                st = self.n[n].nmt.state
                if st in (INITIALISING, co.STATE_STOPPED):
                    c["canopen.sdo.ignored_" + ("stopped" if st == co.STATE_STOPPED else "initialising")] += 1
                else:
                    self._sdo_in(n, data, out, to_engine, jobs)
            elif aid in self._cmd and not msg.is_extended_id:
                node = self.n[self._cmd[aid]]
                if node.nmt.operational:
                    node.last["Command"] = data
                    to_engine.append(msg)
                else:
                    c["canopen.rx.command_not_operational"] += 1
            else:
                to_engine.append(msg)
        frames = self.engine.tick_scheduled(to_engine)
        for off, msg in frames:
            fn_node = self._tx.get(msg.arbitration_id)
            if fn_node is None:
                out.append((off, msg))
                continue
            fn, n = fn_node
            node = self.n[n]
            if fn in ("Feedback", "Diagnostics"):
                node.last[fn] = bytes(msg.data)
                if node.nmt.operational:
                    out.append((off, msg))
                else:
                    c["canopen.tx.pdo_suppressed"] += 1
            elif fn == "Emergency":
                self._emcy(node, msg, off, out)
            elif fn == "ParamResponse":
                self._param_response(node, msg, off, out, jobs)
        for n, left in jobs.items():  # the Engine answers every request in its tick; never expected
            for job in left:
                if job is not None:
                    out.append((0, self._frame(co.SDO_TX_BASE + n, node_abort(job))))
                c["canopen.sdo.unanswered"] += 1
        self._heartbeats(k, out)
        out.sort(key=lambda f: f[0])
        wire = self.engine.wire_ns
        self.tx_wire_ns += sum(wire(m) for _, m in out)
        c["canopen.tx.frames"] += len(out)
        return out

    # ---------------------------------------------------------------------------------------- NMT
    def _nmt(self, data: bytes, out: list) -> None:
        c = self.counters
        if len(data) != 2:
            c["canopen.nmt.bad_length"] += 1
            return
        cs, target = data[0], data[1]
        if target != 0 and target not in self.n:
            c["canopen.nmt.other_node"] += 1
            return
        c["canopen.nmt.commands"] += 1
        for n in [target] if target else self.nodes:
            node = self.n[n]
            if node.nmt.state == INITIALISING:
                c["canopen.nmt.ignored_initialising"] += 1
                continue
            what = node.nmt.command(cs)
            if what == "unknown":
                c["canopen.nmt.unknown_command"] += 1
                return
            if what is not None:  # reset node / communication: communication objects to defaults, boot
                c["canopen.nmt." + what] += 1
                node.heartbeat_ms = self.hb_default
                node.sdo.upload = node.sdo.download = None
                self._backlog[n].clear()
                if what == "reset_node":
                    self._restore(n)
                self._boot(node, out)

    def _restore(self, n: int) -> None:
        """Reset application: every writable device parameter back to its power-on value, written through
        the firmware like an SDO write (a soft-limit pair in the order that keeps min < max)."""
        fw = self.engine.device.node(n)
        power_on = self._power_on[n]
        writes = sorted(power_on.items())
        lo, hi = self._param_index.get("PositionSoftLimitMin"), self._param_index.get("PositionSoftLimitMax")
        if lo in power_on and hi in power_on and power_on[lo] >= fw.param_value(hi):
            writes.sort(key=lambda iv: iv[0] != hi)  # raise the max before the min
        for idx, value in writes:
            self._to_engine.append(self.engine.codec.encode(
                "ParamRequest", n, {"ParamIndex": idx, "ParamAccess": 1, "ParamValue": value}
            ))  # fmt: skip
            self._jobs.setdefault(n, []).append(None)

    def _boot(self, node: _Node, out: list) -> None:
        node.nmt.boot()
        node.booted_once = True
        out.append((0, self._frame(co.HEARTBEAT_BASE + node.node, b"\x00")))
        self.counters["canopen.tx.boot_up"] += 1

    def _heartbeats(self, k: int, out: list) -> None:
        for n, node in self.n.items():
            if node.nmt.state == INITIALISING:
                if not node.booted_once and self.engine.state(n)["state"] != _BOOT:
                    self._boot(node, out)
                continue
            every = round(node.heartbeat_ms * self.rate / 1000.0)
            if every > 0 and (k + n) % every == 0:
                faults = self.engine.faults
                if any(f.type == "heartbeat_stop" and f.applies(n) and f.active(k) for f in faults):
                    self.counters["canopen.tx.heartbeat_suppressed"] += 1  # the fault acts on ours
                    continue
                out.append((0, self._frame(co.HEARTBEAT_BASE + n, bytes([node.nmt.state]))))
                self.counters["canopen.tx.heartbeat"] += 1

    # ---------------------------------------------------------------------------------------- SDO
    BACKLOG = 64  # SDO requests of a node waiting for the tick after a parameter access; more are dropped

    def _sdo_in(self, n: int, data: bytes, out: list, to_engine: list, jobs: dict) -> None:
        """Serve one request, or keep it for the next tick while a parameter access of this node is open
        (the firmware answers that one in this tick; a client waits for it anyway)."""
        if jobs.get(n):
            if len(self._backlog[n]) < self.BACKLOG:
                self._backlog[n].append(data)
            else:
                self.counters["canopen.sdo.backlog_dropped"] += 1
            return
        self._sdo_request(n, data, out, to_engine, jobs)

    def _sdo_request(self, n: int, data: bytes, out: list, to_engine: list, jobs: dict) -> None:
        node = self.n[n]
        res = node.sdo.handle(data)
        self.counters["canopen.sdo.requests"] += 1
        if res is None:
            return
        if isinstance(res, bytes):
            out.append((0, self._frame(co.SDO_TX_BASE + n, res)))
            return
        p = res.entry.param
        try:
            req = self.engine.codec.encode(
                "ParamRequest", n, {"ParamIndex": p, "ParamAccess": int(res.write), "ParamValue": res.value}
            )
        except (EncodeError, ValueError, OverflowError):  # a float32 beyond ParamValue's DBC range
            out.append((0, self._frame(co.SDO_TX_BASE + n, node.sdo.refuse(res, "range"))))
            return
        to_engine.append(req)
        jobs.setdefault(n, []).append(res)

    def _param_response(self, node: _Node, msg: can.Message, off: int, out: list, jobs: dict) -> None:
        pending = jobs.get(node.node)
        if not pending:
            self.counters["canopen.sdo.stray_param_response"] += 1
            return
        job = pending.pop(0)
        dec = self.engine.codec.decode(msg)
        sig = getattr(dec, "signals", None)
        if job is None:  # a reset-node restore
            if sig is None or int(sig["ParamStatus"]) != 0:
                self.counters["canopen.nmt.reset_param_refused"] += 1
            return
        if sig is None:
            reply = node_abort(job)
        else:
            status = self.status_names.get(int(sig["ParamStatus"]), "UNKNOWN")
            reply = node.sdo.finish(job, status, float(sig["ParamValue"]))
        out.append((off, self._frame(co.SDO_TX_BASE + node.node, reply)))

    # ---------------------------------------------------------------------------------------- EMCY
    def _emcy(self, node: _Node, msg: can.Message, off: int, out: list) -> None:
        dec = self.engine.codec.decode(msg)
        sig = getattr(dec, "signals", None)
        if sig is None:
            self.counters["canopen.tx.emcy_undecodable"] += 1
            return
        fault = int(sig["FaultCode"])
        if fault:
            code, node.error_register = self.emcy.get(fault, (0xFF00 | fault, 0x81))
        else:  # error reset: the cleared fault's code rides in FaultData
            code, node.error_register = 0, 0
        if node.nmt.state == co.STATE_STOPPED:
            self.counters["canopen.tx.emcy_suppressed"] += 1
            return
        data = co.emcy_data(code, node.error_register, fault, float(sig["FaultData"]))
        out.append((off, self._frame(co.EMCY_BASE + node.node, data)))
        self.counters["canopen.tx.emcy"] += 1

    @staticmethod
    def _frame(aid: int, data: bytes) -> can.Message:
        return can.Message(arbitration_id=aid, data=data, is_extended_id=False)

    # ---------------------------------------------------------------------------------------- results
    def summary(self) -> dict[str, Any]:
        s = self.engine.summary()
        s["engine_tx"], s["tx"] = s["tx"], {"frames": self.counters["canopen.tx.frames"]}
        s["tx_wire_s"] = self.tx_wire_ns / 1e9
        s["canopen"] = {
            "nmt_state": {n: node.nmt.state for n, node in self.n.items()},
            "counters": self.counters.sub("canopen"),
        }
        return s


def node_abort(job: ParamJob) -> bytes:
    return co.sdo_abort(job.entry.index, job.entry.sub, co.ABORT["general"])
