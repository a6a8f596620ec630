"""The CANopen profile's generated files: the EDS the canopen library loads, the DBC cantools loads, the
PDO mappings that cover exactly the classic frames' bits, and the docs block."""

from __future__ import annotations

import re
from pathlib import Path

import cantools
import pytest

from dbc import canopen as co
from dbc.generate import HERE, load_template

TPL = load_template()
DOC = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def test_canopen_dbc_loads_and_ids_are_unique():
    db = cantools.database.load_file(str(HERE / TPL["canopen"]["dbc_file"]), strict=True)
    ids = [m.frame_id for m in db.messages]
    assert len(ids) == len(set(ids))
    names = {m.name for m in db.messages}
    want = {"NMT", "SYNC", "Heartbeat_N01", "SdoRx_N16", "SdoTx_N01", "Emergency_N05", "Feedback_N01"}
    assert want <= names
    assert not {n for n in names if n.startswith(("ParamRequest", "ParamResponse"))}
    classic = cantools.database.load_file(str(HERE / "ieha.dbc"))
    for fn in TPL["canopen"]["pdo_functions"]:
        name = "SYNC" if fn == "Sync" else f"{fn}_N03"
        a, b = db.get_message_by_name(name), classic.get_message_by_name(name)
        assert (a.frame_id, a.length) == (b.frame_id, b.length)
        def layout(m):
            return [(s.name, s.start, s.length) for s in m.signals]

        assert layout(a) == layout(b)


def test_canopen_library_loads_the_eds():
    canopen = pytest.importorskip("canopen")
    od = canopen.import_od(str(HERE / TPL["canopen"]["eds_file"]), 7)
    ours = co.object_dictionary(TPL)
    for idx, obj in ours.items():
        for e in obj.entries:
            var = od[idx] if obj.kind == "VAR" else od[idx][e.sub]
            assert var.data_type == co.DATA_TYPES[e.dtype][0], (hex(idx), e.sub)
            if e.default is not None:
                assert var.default == e.value(7), (hex(idx), e.sub)
    assert od.device_information.product_name == TPL["canopen"]["device_name"]


@pytest.mark.parametrize("fn", ["Command", "Feedback", "Diagnostics"])
def test_pdo_mapping_covers_the_frame(fn):
    od = co.object_dictionary(TPL)
    p = TPL["canopen"]["pdo"][fn]
    mapi = 0x1600 + p["rpdo"] - 1 if "rpdo" in p else 0x1A00 + p["tpdo"] - 1
    msg = next(m for m in TPL["message"] if m["function"] == fn and "classic" in m["profiles"])
    bit, fields = 0, {}
    for e in od[mapi].entries[1:]:
        index, sub, length = e.default >> 16, (e.default >> 8) & 0xFF, e.default & 0xFF
        if index != 0x0005:
            sig = od[index].entries[sub].signal
            assert sig[2] == bit and sig[3] == length
            fields[sig[1]] = bit
        bit += length
    assert bit == msg["dlc"] * 8
    starts = {s["start"] for s in msg["signals"]}
    assert set(fields.values()) == starts


def test_emcy_table_covers_every_fault():
    table = co.emcy_table(TPL)
    assert set(table) == {int(k) for k in TPL["value_tables"]["FaultCode"] if int(k)}
    assert all(reg & 0x01 for _, reg in table.values())


def test_docs_block_is_current():
    text = DOC.read_text()
    tag = "python -m dbc.generate --markdown canopen"
    m = re.search(rf"<!-- BEGIN {re.escape(tag)} -->\n(.*?)\n<!-- END {re.escape(tag)} -->", text, re.S)
    assert m, "docs/protocol.md lacks the CANopen block"
    assert m[1] == co.markdown(TPL), f"docs/protocol.md CANopen block is stale: paste `{tag}`"
