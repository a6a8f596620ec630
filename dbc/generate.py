"""Render ``dbc/ieha.dbc`` and ``dbc/ieha_fd.dbc`` from ``dbc/templates/protocol.toml``.

DBC has no way to take the node ID as a parameter, so every per-node message is written out once per node
(frame ID = function base + node ID). Both files come from the one template so that they cannot drift apart;
a test compares the checked-in files with this generator's output.

With the template's ``[canopen]`` section it also writes the CANopen profile's DBC and EDS
(``dbc.canopen``).

Usage: ``python -m dbc.generate [--check | --markdown]`` (``--check`` exits 1 if a checked-in file is stale,
``--markdown`` prints the message and signal tables of docs/protocol.md).
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
TEMPLATE = HERE / "templates" / "protocol.toml"

SEND_TYPES = ["Cyclic", "Event"]
VFRAME_FORMATS = [
    "StandardCAN", "ExtendedCAN", "reserved", "J1939PG", "reserved", "reserved", "reserved", "reserved",
    "reserved", "reserved", "reserved", "reserved", "reserved", "reserved",
    "StandardCAN_FD", "ExtendedCAN_FD",
]  # fmt: skip
NS = [
    "NS_DESC_", "CM_", "BA_DEF_", "BA_", "VAL_", "CAT_DEF_", "CAT_", "FILTER", "BA_DEF_DEF_", "EV_DATA_",
    "ENVVAR_DATA_", "SGTYPE_", "SGTYPE_VAL_", "BA_DEF_SGTYPE_", "BA_SGTYPE_", "SIG_TYPE_REF_", "VAL_TABLE_",
    "SIG_GROUP_", "SIG_VALTYPE_", "SIGTYPE_VALTYPE_", "BO_TX_BU_", "BA_DEF_REL_", "BA_REL_",
    "BA_DEF_DEF_REL_", "BU_SG_REL_", "BU_EV_REL_", "BU_BO_REL_", "SG_MUL_VAL_",
]  # fmt: skip


def load_template(path: Path = TEMPLATE) -> dict[str, Any]:
    with path.open("rb") as f:
        return tomllib.load(f)


def _num(x: float) -> str:
    """A number as DBC text: integers without a decimal point, others in Python's shortest repr."""
    if isinstance(x, int) or (float(x).is_integer() and abs(x) < 1e15):
        return str(int(x))
    return repr(float(x))


def _quote(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _val_pairs(table: dict[str, str]) -> str:
    items = sorted(((int(k), v) for k, v in table.items()), reverse=True)
    return " ".join(f"{k} {_quote(v)}" for k, v in items)


def param_comment(tpl: dict[str, Any]) -> str:
    """The ParamIndex comment: one "index name [unit] access" entry per parameter (parsed by dbc.codec)."""
    entries = "; ".join(f"{p['index']} {p['name']} [{p['unit']}] {p['access']}" for p in tpl["parameter"])
    return f"Parameter table: {entries}"


def _instances(tpl: dict[str, Any], profile: str) -> list[tuple[dict[str, Any], int | None]]:
    """(message template, node or None) for every frame of the profile, sorted by frame ID."""
    out = []
    for msg in tpl["message"]:
        if profile not in msg["profiles"]:
            continue
        if msg.get("node", True):
            out.extend((msg, n) for n in range(1, tpl["nodes"] + 1))
        else:
            out.append((msg, None))
    out.sort(key=lambda mn: mn[0]["base"] + (mn[1] or 0))
    return out


def render(tpl: dict[str, Any], profile: str) -> str:
    """The DBC text of one profile ("classic" or "fd")."""
    prof = tpl["profile"][profile]
    fd = prof["frame_format"].endswith("_FD")
    nodes = [tpl["node_name"].format(nn=n) for n in range(1, tpl["nodes"] + 1)]
    ctrl = tpl["controller"]
    lines: list[str] = [f'VERSION "{tpl["version"]}"', "", "", "NS_ :"]
    lines += [f"\t{ns}" for ns in NS]
    lines += ["", "BS_:", "", "BU_: " + " ".join([ctrl, *nodes]), ""]
    for name, table in tpl["value_tables"].items():
        lines.append(f"VAL_TABLE_ {name} {_val_pairs(table)} ;")
    lines.append("")

    insts = _instances(tpl, profile)
    comments: list[str] = [
        f"CM_ {_quote(_file_comment(tpl, profile))};",
        f"CM_ BU_ {ctrl} {_quote('The robot-side joint controller (host tools).')};",
    ]
    comments += [f"CM_ BU_ {nd} {_quote(f'IEHA device, node ID {i}.')};" for i, nd in enumerate(nodes, 1)]
    attrs: list[str] = []
    vals: list[str] = []
    valtypes: list[str] = []
    for msg, node in insts:
        fid = msg["base"] + (node or 0)
        mname = msg["name"] if node is None else f"{msg['function']}_N{node:02d}"
        dev = nodes[node - 1] if node else None
        if msg["sender"] == "controller":
            sender, receivers = ctrl, (dev if dev else ",".join(nodes))
        else:
            sender, receivers = dev, ctrl
        lines.append(f"BO_ {fid} {mname}: {msg['dlc']} {sender}")
        for sig in msg["signals"]:
            mux = sig.get("mux")
            muxs = "" if mux is None else (" M" if mux == "M" else f" m{mux}")
            sign = "-" if sig["type"] == "s" else "+"
            scale, offset = sig.get("scale", 1), sig.get("offset", 0)
            lines.append(
                f" SG_ {sig['name']}{muxs} : {sig['start']}|{sig['len']}@1{sign}"
                f" ({_num(scale)},{_num(offset)}) [{_num(sig['min'])}|{_num(sig['max'])}]"
                f" {_quote(sig.get('unit', ''))} {receivers}"
            )
            text = sig.get("comment")
            if sig["name"] == "ParamIndex":
                text = param_comment(tpl)
            if text:
                comments.append(f"CM_ SG_ {fid} {sig['name']} {_quote(text)};")
            if "table" in sig:
                vals.append(f"VAL_ {fid} {sig['name']} {_val_pairs(tpl['value_tables'][sig['table']])} ;")
            if sig["type"] == "f":
                valtypes.append(f"SIG_VALTYPE_ {fid} {sig['name']} : 1;")
        lines.append("")
        comments.append(f"CM_ BO_ {fid} {_quote(msg['comment'])};")
        attrs.append(f'BA_ "GenMsgCycleTime" BO_ {fid} {msg["cycle_ms"]};')
        attrs.append(f'BA_ "GenMsgSendType" BO_ {fid} {SEND_TYPES.index(msg["send_type"])};')
        if fd:
            attrs.append(f'BA_ "VFrameFormat" BO_ {fid} {VFRAME_FORMATS.index(prof["frame_format"])};')
            attrs.append(f'BA_ "CANFD_BRS" BO_ {fid} {1 if prof.get("brs") else 0};')
        attrs.append(f'BA_ "E2EProtected" BO_ {fid} {1 if msg["e2e"] else 0};')
    for i, nd in enumerate(nodes, 1):
        attrs.append(f'BA_ "NodeId" BU_ {nd} {i};')

    lines.append("")
    lines += comments
    defs = [
        'BA_DEF_  "BusType" STRING ;',
        'BA_DEF_  "DBName" STRING ;',
        'BA_DEF_  "Baudrate" INT 0 10000000;',
        'BA_DEF_ BO_  "GenMsgCycleTime" INT 0 65535;',
        'BA_DEF_ BO_  "GenMsgSendType" ENUM ' + ",".join(_quote(s) for s in SEND_TYPES) + ";",
        'BA_DEF_ BO_  "E2EProtected" INT 0 1;',
        'BA_DEF_ BU_  "NodeId" INT 0 255;',
    ]
    defaults = [
        'BA_DEF_DEF_  "BusType" "";',
        'BA_DEF_DEF_  "DBName" "";',
        'BA_DEF_DEF_  "Baudrate" 1000000;',
        'BA_DEF_DEF_  "GenMsgCycleTime" 0;',
        'BA_DEF_DEF_  "GenMsgSendType" "Event";',
        'BA_DEF_DEF_  "E2EProtected" 0;',
        'BA_DEF_DEF_  "NodeId" 0;',
    ]
    head_attrs = [
        f'BA_ "BusType" {_quote(prof["bus_type"])};',
        f'BA_ "DBName" {_quote(Path(prof["file"]).stem)};',
        f'BA_ "Baudrate" {prof["baudrate"]};',
    ]
    if fd:
        defs += [
            'BA_DEF_  "BaudrateCANFD" INT 0 16000000;',
            'BA_DEF_ BO_  "VFrameFormat" ENUM ' + ",".join(_quote(s) for s in VFRAME_FORMATS) + ";",
            'BA_DEF_ BO_  "CANFD_BRS" ENUM "0","1";',
        ]
        defaults += [
            'BA_DEF_DEF_  "BaudrateCANFD" 5000000;',
            'BA_DEF_DEF_  "VFrameFormat" "StandardCAN_FD";',
            'BA_DEF_DEF_  "CANFD_BRS" "1";',
        ]
        head_attrs.append(f'BA_ "BaudrateCANFD" {prof["data_baudrate"]};')
    lines += defs + defaults + head_attrs + attrs + vals + valtypes
    return "\n".join(lines) + "\n"


def _file_comment(tpl: dict[str, Any], profile: str) -> str:
    prof = tpl["profile"][profile]
    rate = f"{prof['baudrate'] // 1000} kbit/s"
    if "data_baudrate" in prof:
        rate += f" nominal, {prof['data_baudrate'] // 1000} kbit/s data"
    return (
        f"Virtual IEHA protocol, {prof['bus_type']} profile ({rate}). Generated by dbc/generate.py from "
        "dbc/templates/protocol.toml: do not edit. Frame ID = function base + node ID (1..16)."
    )


def canopen_template(tpl: dict[str, Any]) -> dict[str, Any]:
    """The template of the CANopen profile's DBC: the base profile's PDO/SYNC messages and the [canopen]
    messages (NMT, EMCY, SDO, heartbeat) that replace the rest of the base profile's frames."""
    co = tpl["canopen"]
    base = tpl["profile"][co["base_profile"]]
    msgs = [dict(m, profiles=["canopen"]) for m in tpl["message"]
            if co["base_profile"] in m["profiles"] and m["function"] in co["pdo_functions"]]  # fmt: skip
    msgs += [dict(m, profiles=["canopen"]) for m in co["message"]]
    return dict(
        tpl,
        message=msgs,
        value_tables={**tpl["value_tables"], **co["value_tables"]},
        profile={"canopen": dict(base, file=co["dbc_file"], bus_type=base["bus_type"] + " (CANopen)")},
    )


def outputs(tpl: dict[str, Any] | None = None) -> dict[Path, str]:
    """Every generated file and its text: one DBC per profile, the CANopen profile's DBC and its EDS."""
    from . import canopen  # imports this module

    tpl = tpl or load_template()
    out = {HERE / p["file"]: render(tpl, name) for name, p in tpl["profile"].items()}
    if "canopen" in tpl:
        out[HERE / tpl["canopen"]["dbc_file"]] = render(canopen_template(tpl), "canopen")
        out[HERE / tpl["canopen"]["eds_file"]] = canopen.render_eds(tpl)
    return out


def markdown(tpl: dict[str, Any] | None = None) -> str:
    """docs/protocol.md's message and signal tables, then the parameter table (a test keeps them in step)."""
    return markdown_messages(tpl) + "\n\n" + markdown_parameters(tpl)


def markdown_parameters(tpl: dict[str, Any] | None = None) -> str:
    tpl = tpl or load_template()
    out = ["| index | parameter | unit | access |", "|---:|---|---|---|"]
    for p in tpl["parameter"]:
        access = "read-only" if p["access"] == "ro" else "read/write"
        out.append(f"| {p['index']} | {p['name']} | {p['unit']} | {access} |")
    return "\n".join(out)


def markdown_messages(tpl: dict[str, Any] | None = None) -> str:
    """The message table and one signal table per message layout."""
    tpl = tpl or load_template()
    out = [
        "| function | frame ID | DBC name | classic DLC | FD DLC | rate | sender | E2E |",
        "|---|---|---|---:|---:|---|---|---|",
    ]
    by_fn: dict[str, dict[str, Any]] = {}
    for msg in tpl["message"]:
        for prof in msg["profiles"]:
            by_fn.setdefault(msg["function"], {})[prof] = msg
    for fn, profs in sorted(by_fn.items(), key=lambda kv: next(iter(kv[1].values()))["base"]):
        m = next(iter(profs.values()))
        node = m.get("node", True)
        fid = f"{m['base']:#05x} + n" if node else f"{m['base']:#05x}"
        name = f"{fn}_N01..N16" if node else m["name"]
        rate = f"{1000 // m['cycle_ms']} Hz ({m['cycle_ms']} ms)" if m["cycle_ms"] else "event"
        dl = {p: (str(profs[p]["dlc"]) if p in profs else "—") for p in ("classic", "fd")}
        sender = "controller" if m["sender"] == "controller" else "device"
        out.append(f"| {fn} | {fid} | {name} | {dl['classic']} | {dl['fd']} | {rate} | {sender} |"
                   f" {'yes' if m['e2e'] else 'no'} |")  # fmt: skip
    for msg in tpl["message"]:
        profs = " and ".join(msg["profiles"])
        out += ["", f"#### {msg['function']} ({profs}, {msg['dlc']} bytes)", "", msg["comment"], ""]
        out += ["| signal | start\\|len | type | scale | offset | range | unit | values / notes |",
                "|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for sig in msg["signals"]:
            kind = {"u": "unsigned", "s": "signed", "f": "float32"}[sig["type"]]
            mux = sig.get("mux")
            if mux == "M":
                kind += ", multiplexer"
            elif mux is not None:
                kind += f", if Mode = {tpl['value_tables']['Mode'][str(mux)]}"
            note = sig.get("comment", "")
            if "table" in sig:
                tab = ", ".join(f"{k} {v}" for k, v in tpl["value_tables"][sig["table"]].items())
                note = (note + " " if note else "") + tab
            out.append(
                f"| {sig['name']} | {sig['start']}\\|{sig['len']} | {kind} | {_num(sig.get('scale', 1))} |"
                f" {_num(sig.get('offset', 0))} | {_num(sig['min'])} .. {_num(sig['max'])} |"
                f" {sig.get('unit', '') or '—'} | {note} |"
            )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if a checked-in DBC differs")
    ap.add_argument("--markdown", nargs="?", const="all",
                    choices=["all", "messages", "parameters", "canopen"],
                    help="print the docs/protocol.md tables and exit")  # fmt: skip
    args = ap.parse_args(argv)
    if args.markdown:
        from . import canopen

        fn = {"all": markdown, "messages": markdown_messages, "parameters": markdown_parameters,
              "canopen": canopen.markdown}[args.markdown]  # fmt: skip
        print(fn())
        return 0
    stale = []
    for path, text in outputs().items():
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(path.name)
        else:
            path.write_text(text)
            print(f"wrote {path}")
    if stale:
        print("stale: " + ", ".join(stale) + " (run python -m dbc.generate)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
