"""MF4 (ASAM MDF 4) traces: our writer and reader round-trip, and a file asammdf wrote itself is read."""

from __future__ import annotations

import can
import numpy as np
import pytest

asammdf = pytest.importorskip("asammdf")

from host_tools import traces  # noqa: E402


def _frames(n: int) -> list[can.Message]:
    return [
        can.Message(timestamp=1.0 + i * 1e-3, arbitration_id=0x181 + i % 3,
                    data=bytes((i + j) & 0xFF for j in range(8)), is_extended_id=False)
        for i in range(n)
    ]  # fmt: skip


def test_mf4_round_trip(tmp_path):
    path = tmp_path / "x.mf4"
    sent = _frames(50)
    traces.write_frames(path, sent, traces.TraceHeader.new(bus={}))
    got = list(traces.iter_frames(path))
    def key(m):
        return m.arbitration_id, bytes(m.data)

    assert [key(m) for m in got] == [key(m) for m in sent]
    assert [m.timestamp - got[0].timestamp for m in got] == pytest.approx(
        [m.timestamp - sent[0].timestamp for m in sent], abs=1e-6
    )
    assert traces.load(path).header is not None


def test_mf4_written_by_asammdf_directly(tmp_path):
    """A bus-logging MF4 built with asammdf's own API (as a Vector/ETAS tool writes one), no python-can."""
    from asammdf import MDF, Signal
    from asammdf.blocks.v4_blocks import SourceInformation
    from asammdf.blocks.v4_constants import BUS_TYPE_CAN, SOURCE_BUS

    n = 20
    dt = np.dtype([("CAN_DataFrame.BusChannel", "<u1"), ("CAN_DataFrame.ID", "<u4"),
                   ("CAN_DataFrame.IDE", "<u1"), ("CAN_DataFrame.DLC", "<u1"),
                   ("CAN_DataFrame.DataLength", "<u1"), ("CAN_DataFrame.DataBytes", "(8,)u1"),
                   ("CAN_DataFrame.Dir", "<u1")])  # fmt: skip
    samples = np.zeros(n, dtype=dt)
    samples["CAN_DataFrame.ID"] = 0x200 + np.arange(n) % 4
    samples["CAN_DataFrame.DLC"] = 8
    samples["CAN_DataFrame.DataLength"] = 8
    samples["CAN_DataFrame.DataBytes"] = (np.arange(n)[:, None] * 8 + np.arange(8)) % 256
    mdf = MDF(version="4.10")
    src = SourceInformation(source_type=SOURCE_BUS, bus_type=BUS_TYPE_CAN)
    mdf.append(Signal(name="CAN_DataFrame", samples=samples, timestamps=np.arange(n) * 1e-3, source=src))
    path = tmp_path / "vendor.mf4"
    mdf.save(path, overwrite=True)
    mdf.close()
    got = list(traces.iter_frames(path))
    assert [m.arbitration_id for m in got] == [0x200 + i % 4 for i in range(n)]
    assert bytes(got[3].data) == bytes(range(24, 32))
    assert traces.load(path, check_header=False).header is None  # no sidecar: a trace from another tool


def test_record_to_mf4(record_burst, tmp_path):
    """``ieha-ctl record -o x.mf4``'s recorder: the frames of the bus in an MF4 file, then read back."""
    record_burst(tmp_path / "rec.mf4", 2000, duration=60)  # asserts every frame arrived, in order


def test_trace_commands_read_mf4(capsys, lockstep_factory, tmp_path):
    """``ieha-ctl verify`` and ``jitter`` on a lock-step trace stored as MF4: bit-exact, 300 feedbacks."""
    import json

    from host_tools.cli import main

    path = lockstep_factory(tmp_path / "lockstep.mf4")
    assert main(["verify", str(path), "--seed", "7"]) == 0
    assert "MATCH (bit-exact)" in capsys.readouterr().out
    assert main(["jitter", str(path), "--json"]) == 0
    r = json.loads(capsys.readouterr().out)
    assert r["lockstep"] and r["ids"]["Feedback_N01"]["count"] == 300
