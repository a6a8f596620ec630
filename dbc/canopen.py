"""The CANopen (CiA 301) profile: object dictionary, EDS, and the bytes of NMT, heartbeat, SDO and EMCY.

Everything comes from the ``[canopen]`` section of ``templates/protocol.toml`` and its base profile's
messages, so the object dictionary, the EDS, the DBC of this profile and the device's frames cannot drift
apart. The device side (``emulator.canopen``) keeps the state (NMT state, SDO transfers); this module only
knows what the bytes mean.

Object dictionary (:func:`object_dictionary`): the communication objects 0x1000, 0x1001, 0x1005, 0x1008..
0x100A, 0x1014, 0x1017, 0x1018 and the fixed PDO communication/mapping objects (0x1400/0x1600, 0x1800/0x1A00
+ n-1), the device parameters of ParamRequest at ``manufacturer_base + ParamIndex`` (values in their wire
unit), and one record per PDO function (``pdo_objects``) whose sub-indices are the signals in DBC order —
the raw integers of the frame, read-only, their last value on the bus.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

from .generate import load_template
from .ids import NMT_ID as NMT_ID  # re-exported: the CiA 301 names beside the rest
from .ids import SYNC_ID as SYNC_ID

# ---------------------------------------------------------------------------------------------- constants
SDO_TX_BASE = 0x580  # server -> client
SDO_RX_BASE = 0x600  # client -> server
HEARTBEAT_BASE = 0x700
EMCY_BASE = 0x080

NMT_START, NMT_STOP, NMT_PRE_OPERATIONAL, NMT_RESET_NODE, NMT_RESET_COMMUNICATION = 1, 2, 128, 129, 130
STATE_BOOT_UP, STATE_STOPPED, STATE_OPERATIONAL, STATE_PRE_OPERATIONAL = 0, 4, 5, 127

#: SDO abort codes (CiA 301, table 22) the server uses.
ABORT = {
    "toggle": 0x05030000,  # toggle bit not alternated
    "timeout": 0x05040000,
    "command": 0x05040001,  # client/server command specifier not valid or unknown
    "unsupported": 0x06010000,  # unsupported access to an object
    "write_only": 0x06010001,  # attempt to read a write-only object
    "read_only": 0x06010002,  # attempt to write a read-only object
    "no_object": 0x06020000,  # object does not exist in the object dictionary
    "length": 0x06070010,  # data type does not match, length of service parameter does not match
    "too_long": 0x06070012,
    "too_short": 0x06070013,
    "no_sub": 0x06090011,  # sub-index does not exist
    "range": 0x06090030,  # value range of parameter exceeded
    "general": 0x08000000,
    "cannot_store": 0x08000020,
    "device_state": 0x08000022,  # data cannot be transferred because of the present device state
}

#: CiA 301 data types: code, struct format (little-endian), size in bytes (strings: variable).
DATA_TYPES: dict[str, tuple[int, str | None, int]] = {
    "BOOLEAN": (0x0001, "<?", 1),
    "INTEGER8": (0x0002, "<b", 1),
    "INTEGER16": (0x0003, "<h", 2),
    "INTEGER32": (0x0004, "<i", 4),
    "UNSIGNED8": (0x0005, "<B", 1),
    "UNSIGNED16": (0x0006, "<H", 2),
    "UNSIGNED32": (0x0007, "<I", 4),
    "REAL32": (0x0008, "<f", 4),
    "VISIBLE_STRING": (0x0009, None, 0),
}
_ACCESS_EDS = {"ro": "ro", "rw": "rw", "const": "const"}


@dataclass(frozen=True, slots=True)
class Entry:
    """One sub-index. ``default`` plus the node ID when ``plus_node`` (COB-IDs, the serial number).

    ``param``: the ParamIndex behind it (served by the device firmware); ``signal``: (function, signal
    name, start bit, length, signed) of a PDO-mapped field; ``pdo_mapping``: may be mapped into a PDO."""

    index: int
    sub: int
    name: str
    dtype: str
    access: str  # ro | rw | const
    default: Any = 0
    plus_node: bool = False
    param: int | None = None
    signal: tuple[str, str, int, int, bool] | None = None
    pdo_mapping: bool = False

    @property
    def size(self) -> int:
        return DATA_TYPES[self.dtype][2]

    def value(self, node: int) -> Any:
        return self.default + node if self.plus_node else self.default

    def pack(self, value: Any) -> bytes:
        fmt = DATA_TYPES[self.dtype][1]
        if fmt is None:
            return str(value).encode("ascii", "replace")
        if self.dtype == "REAL32":
            return struct.pack(fmt, float(value))
        return struct.pack(fmt, int(value))

    def unpack(self, data: bytes) -> Any:
        """The value of exactly ``size`` bytes (ValueError otherwise)."""
        fmt = DATA_TYPES[self.dtype][1]
        if fmt is None:
            return data.decode("ascii", "replace")
        return struct.unpack(fmt, data)[0]


@dataclass(frozen=True, slots=True)
class Object:
    index: int
    name: str
    kind: str  # VAR | RECORD
    entries: tuple[Entry, ...]


def _var(index: int, name: str, dtype: str, access: str, default: Any = 0, **kw: Any) -> Object:
    return Object(index, name, "VAR", (Entry(index, 0, name, dtype, access, default, **kw),))


def _record(index: int, name: str, subs: list[tuple[str, str, str, Any, dict[str, Any]]]) -> Object:
    entries = [Entry(index, 0, "Highest sub-index supported", "UNSIGNED8", "const", len(subs))]
    entries += [Entry(index, i, n, t, a, d, **kw) for i, (n, t, a, d, kw) in enumerate(subs, 1)]
    return Object(index, name, "RECORD", tuple(entries))


def _signal_type(sig: dict[str, Any]) -> str:
    """The narrowest type that holds the field where it lies in its first byte: masters (the canopen
    library) read a bit field by unpacking the type's width from the field's byte offset."""
    if sig["len"] == 1:
        return "BOOLEAN"
    span = sig["start"] % 8 + sig["len"]
    width = 8 if span <= 8 else 16 if span <= 16 else 32
    if sig["type"] == "f":
        return "REAL32"
    return ("INTEGER" if sig["type"] == "s" else "UNSIGNED") + str(width)


def _base_messages(tpl: dict[str, Any]) -> dict[str, dict[str, Any]]:
    co = tpl["canopen"]
    return {m["function"]: m for m in tpl["message"]
            if co["base_profile"] in m["profiles"] and m["function"] in co["pdo_functions"]}  # fmt: skip


def _pdo_objects(tpl: dict[str, Any]) -> list[Object]:
    """Per PDO function: the signal record, its communication object and its fixed mapping."""
    co = tpl["canopen"]
    msgs = _base_messages(tpl)
    out: list[Object] = []
    for fn, rec in co["pdo_objects"].items():
        msg = msgs[fn]
        subs: list[tuple[str, str, str, Any, dict[str, Any]]] = []
        mapping: list[int] = []
        bit = 0
        seen_start: set[int] = set()
        for sig in msg["signals"]:
            subs.append((sig["name"], _signal_type(sig), "ro", 0,
                         {"signal": (fn, sig["name"], sig["start"], sig["len"], sig["type"] == "s"),
                          "pdo_mapping": True}))  # fmt: skip
            if sig["start"] in seen_start:  # a multiplexed signal shares the bits of the one before
                continue
            seen_start.add(sig["start"])
            if sig["start"] > bit:  # a gap: dummy entry of data type UNSIGNED8 (0x0005), gap bits long
                mapping.append((0x0005 << 16) | (sig["start"] - bit))
            mapping.append((rec << 16) | (len(subs) << 8) | sig["len"])
            bit = sig["start"] + sig["len"]
        if bit < msg["dlc"] * 8:
            mapping.append((0x0005 << 16) | (msg["dlc"] * 8 - bit))
        out.append(_record(rec, f"{fn} PDO data", subs))
        p = co["pdo"][fn]
        if "rpdo" in p:
            comm, mapi, label = 0x1400 + p["rpdo"] - 1, 0x1600 + p["rpdo"] - 1, f"RPDO{p['rpdo']}"
        else:
            comm, mapi, label = 0x1800 + p["tpdo"] - 1, 0x1A00 + p["tpdo"] - 1, f"TPDO{p['tpdo']}"
        csubs: list[tuple[str, str, str, Any, dict[str, Any]]] = [
            ("COB-ID used by PDO", "UNSIGNED32", "const", msg["base"], {"plus_node": True}),
            ("Transmission type", "UNSIGNED8", "const", p["transmission_type"], {}),
        ]
        if "tpdo" in p:
            csubs += [("Inhibit time", "UNSIGNED16", "const", 0, {}),
                      ("Reserved", "UNSIGNED8", "const", 0, {}),
                      ("Event timer", "UNSIGNED16", "const", msg["cycle_ms"], {})]  # fmt: skip
        out.append(_record(comm, f"{label} communication parameter ({fn})", csubs))
        out.append(_record(mapi, f"{label} mapping parameter ({fn})",
                           [(f"Mapped object {i}", "UNSIGNED32", "const", m, {})
                            for i, m in enumerate(mapping, 1)]))  # fmt: skip
    return out


def firmware_version(tpl: dict[str, Any]) -> tuple[int, int]:
    """(major, minor) as the template's version string says (the device's FirmwareVersion parameter)."""
    major, _, minor = str(tpl["version"]).partition(".")
    return int(major), int(minor or 0)


def object_dictionary(tpl: dict[str, Any] | None = None) -> dict[int, Object]:
    """Every object of the device, by index, in index order."""
    tpl = tpl or load_template()
    co = tpl["canopen"]
    major, minor = firmware_version(tpl)
    objs = [
        _var(0x1000, "Device type", "UNSIGNED32", "const", 0),
        _var(0x1001, "Error register", "UNSIGNED8", "ro", 0),
        _var(0x1005, "COB-ID SYNC", "UNSIGNED32", "const", 0x080),
        _var(0x1008, "Manufacturer device name", "VISIBLE_STRING", "const", co["device_name"]),
        _var(0x1009, "Manufacturer hardware version", "VISIBLE_STRING", "const", co["hardware_version"]),
        _var(0x100A, "Manufacturer software version", "VISIBLE_STRING", "const", f"{major}.{minor}"),
        _var(0x1014, "COB-ID EMCY", "UNSIGNED32", "const", EMCY_BASE, plus_node=True),
        _var(0x1017, "Producer heartbeat time", "UNSIGNED16", "rw", co["heartbeat_ms"]),
        _record(0x1018, "Identity object", [
            ("Vendor-ID", "UNSIGNED32", "const", co["vendor_id"], {}),
            ("Product code", "UNSIGNED32", "const", co["product_code"], {}),
            ("Revision number", "UNSIGNED32", "const", (major << 16) | minor, {}),
            ("Serial number", "UNSIGNED32", "const", 0, {"plus_node": True}),
        ]),
    ]
    base = co["manufacturer_base"]
    for p in tpl["parameter"]:
        access = "rw" if p["access"] == "rw" else "ro"
        unit = "" if p["unit"] == "-" else f" [{p['unit']}]"
        objs.append(_var(base + p["index"], p["name"] + unit, co["parameter_types"][p["name"]], access,
                         None, param=p["index"]))  # fmt: skip  (the value is the device's)
    objs += _pdo_objects(tpl)
    return {o.index: o for o in sorted(objs, key=lambda o: o.index)}


def entry(od: dict[int, Object], index: int, sub: int) -> Entry | str:
    """The entry at (index, sub), or the ABORT key why there is none."""
    obj = od.get(index)
    if obj is None:
        return "no_object"
    if sub >= len(obj.entries) or obj.entries[sub].sub != sub:
        return "no_sub"
    return obj.entries[sub]


# --------------------------------------------------------------------------------------------------- EMCY
def emcy_table(tpl: dict[str, Any] | None = None) -> dict[int, tuple[int, int]]:
    """FaultCode number -> (EMCY error code, error register 0x1001 incl. bit 0 "generic error")."""
    tpl = tpl or load_template()
    by_name = {v: int(k) for k, v in tpl["value_tables"]["FaultCode"].items()}
    return {by_name[name]: (e["code"], 0x01 | e["register"]) for name, e in tpl["canopen"]["emcy"].items()}


def emcy_data(error_code: int, register: int, fault_code: int, fault_data: float) -> bytes:
    """8 bytes: error code (u16 LE), error register, manufacturer bytes FaultCode (u8) + FaultData (f32)."""
    return struct.pack("<HBBf", error_code, register, fault_code, fault_data)


# ------------------------------------------------------------------------------------------ SDO framing
def sdo_abort(index: int, sub: int, code: int) -> bytes:
    return struct.pack("<BHBI", 0x80, index, sub, code)


def sdo_upload_expedited(index: int, sub: int, data: bytes) -> bytes:
    """Initiate upload response carrying 1..4 bytes (e = 1, s = 1, n = 4 - len)."""
    n = 4 - len(data)
    return struct.pack("<BHB", 0x43 | (n << 2), index, sub) + data + bytes(n)


def sdo_upload_segmented(index: int, sub: int, size: int) -> bytes:
    """Initiate upload response of a segmented transfer (e = 0, s = 1, size in bytes 4..7)."""
    return struct.pack("<BHBI", 0x41, index, sub, size)


def sdo_upload_segment(toggle: int, chunk: bytes, last: bool) -> bytes:
    """Upload segment response: scs 0, toggle, n = 7 - len unused bytes, c = last."""
    n = 7 - len(chunk)
    return bytes([(toggle << 4) | (n << 1) | int(last)]) + chunk + bytes(n)


def sdo_download_ack(index: int, sub: int) -> bytes:
    return struct.pack("<BHBI", 0x60, index, sub, 0)


def sdo_download_segment_ack(toggle: int) -> bytes:
    return bytes([0x20 | (toggle << 4)]) + bytes(7)


# ---------------------------------------------------------------------------------------------------- EDS
def _eds_value(e: Entry) -> str | None:
    if e.default is None:
        return None
    if e.dtype == "VISIBLE_STRING":
        return str(e.default)
    if e.dtype == "REAL32":
        return repr(float(e.default))
    if e.plus_node:
        return f"$NODEID+0x{e.default:X}"
    return f"0x{int(e.default):X}" if e.dtype.startswith("UNSIGNED") else str(int(e.default))


def _eds_entry(lines: list[str], e: Entry, section: str) -> None:
    lines += [
        f"[{section}]",
        f"ParameterName={e.name}",
        "ObjectType=0x7",
        f"DataType=0x{DATA_TYPES[e.dtype][0]:04X}",
        f"AccessType={_ACCESS_EDS[e.access]}",
    ]
    value = _eds_value(e)
    if value is not None:
        lines.append(f"DefaultValue={value}")
    lines += [f"PDOMapping={1 if e.pdo_mapping else 0}", ""]


def render_eds(tpl: dict[str, Any] | None = None) -> str:
    """The EDS (CiA 306) of the device; DefaultValue of per-node values is written with $NODEID."""
    tpl = tpl or load_template()
    co = tpl["canopen"]
    od = object_dictionary(tpl)
    major, minor = firmware_version(tpl)
    n_rx = sum(1 for p in co["pdo"].values() if "rpdo" in p)
    lines = [
        "; Generated by dbc/generate.py from dbc/templates/protocol.toml: do not edit.",
        "[FileInfo]",
        f"FileName={co['eds_file']}",
        "FileVersion=1",
        "FileRevision=0",
        "EDSVersion=4.0",
        f"Description={co['device_name']}: CiA 301 device on the IEHA protocol's IDs",
        "CreatedBy=Virtual IEHA",
        "",
        "[DeviceInfo]",
        "VendorName=Virtual IEHA",
        f"VendorNumber=0x{co['vendor_id']:X}",
        f"ProductName={co['device_name']}",
        f"ProductNumber=0x{co['product_code']:X}",
        f"RevisionNumber=0x{(major << 16) | minor:X}",
        *[f"BaudRate_{r}={1 if r == 1000 else 0}" for r in (10, 20, 50, 125, 250, 500, 800, 1000)],
        "SimpleBootUpMaster=0",
        "SimpleBootUpSlave=1",
        "Granularity=0",
        "DynamicChannelsSupported=0",
        "GroupMessaging=0",
        f"NrOfRXPDO={n_rx}",
        f"NrOfTXPDO={len(co['pdo']) - n_rx}",
        "LSS_Supported=0",
        "",
        "[DummyUsage]",
        *[f"Dummy000{i}={1 if i == 5 else 0}" for i in range(1, 8)],
        "",
    ]
    groups = {
        "MandatoryObjects": [i for i in od if i in (0x1000, 0x1001, 0x1018)],
        "OptionalObjects": [i for i in od if 0x1000 <= i < 0x2000 and i not in (0x1000, 0x1001, 0x1018)],
        "ManufacturerObjects": [i for i in od if 0x2000 <= i < 0x6000],
    }
    for group, idxs in groups.items():
        lines.append(f"[{group}]")
        lines.append(f"SupportedObjects={len(idxs)}")
        lines += [f"{k}=0x{i:04X}" for k, i in enumerate(idxs, 1)]
        lines.append("")
    for idx, obj in od.items():
        if obj.kind == "VAR":
            _eds_entry(lines, obj.entries[0], f"{idx:04X}")
            continue
        lines += [f"[{idx:04X}]", f"ParameterName={obj.name}", "ObjectType=0x9",
                  f"SubNumber=0x{len(obj.entries):X}", ""]  # fmt: skip
        for e in obj.entries:
            _eds_entry(lines, e, f"{idx:04X}sub{e.sub:X}")
    return "\n".join(lines)


def markdown(tpl: dict[str, Any] | None = None) -> str:
    """docs/protocol.md's CANopen block: the frames of the profile, EMCY codes, abort codes, objects."""
    tpl = tpl or load_template()
    cot = tpl["canopen"]
    out = ["| function | frame ID | DLC | rate | sender | layout |", "|---|---|---:|---|---|---|"]
    kept = [m for m in tpl["message"]
            if cot["base_profile"] in m["profiles"] and m["function"] in cot["pdo_functions"]]  # fmt: skip
    for m in sorted([*kept, *cot["message"]], key=lambda m: m["base"]):
        fid = f"{m['base']:#05x} + n" if m.get("node", True) else f"{m['base']:#05x}"
        rate = f"{m['cycle_ms']} ms" if m["cycle_ms"] else "event"
        if m["function"] == "Heartbeat":
            rate = "0x1017 (default 100 ms)"
        layout = "CiA 301"
        if m in kept:
            layout = "classic profile (E2E)" if m["e2e"] else "classic profile"
        out.append(f"| {m['function']} | {fid} | {m['dlc']} | {rate} | {m['sender']} | {layout} |")
    faults = tpl["value_tables"]["FaultCode"]
    by_name = {v: k for k, v in faults.items()}
    out += ["", "| FaultCode | EMCY error code | error register (0x1001) |", "|---|---|---|"]
    for name, e in cot["emcy"].items():
        out.append(f"| {by_name[name]} {name} | 0x{e['code']:04X} | 0x{0x01 | e['register']:02X} |")
    out.append("| (fault cleared) | 0x0000 error reset | 0x00 |")
    out += ["", "| refused write (ParamStatus) | SDO abort code |", "|---|---|"]
    out += [f"| {k} | 0x{v:08X} |" for k, v in cot["param_status_abort"].items()]
    return "\n".join(out) + "\n\n" + markdown_objects(tpl)


def markdown_objects(tpl: dict[str, Any] | None = None) -> str:
    """docs/protocol.md's object dictionary table."""
    od = object_dictionary(tpl)
    out = ["| index | sub | name | type | access | default |", "|---|---:|---|---|---|---|"]
    for idx, obj in od.items():
        for e in obj.entries:
            name = e.name if obj.kind == "VAR" else f"{obj.name}: {e.name}"
            value = _eds_value(e) or "the device"
            out.append(f"| 0x{idx:04X} | {e.sub} | {name} | {e.dtype} | {e.access} | {value} |")
    return "\n".join(out)
