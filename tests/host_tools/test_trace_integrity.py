"""A cut or corrupt trace is a one-line error naming the file and line for every tool that reads traces, and
a recording is complete only when it holds every frame received before the stop."""

from __future__ import annotations

import threading

import can
import pytest

from host_tools import cli, record, traces


def _frames(n=200):
    return [
        can.Message(
            timestamp=1.0 + i * 1e-3, arbitration_id=0x181, is_extended_id=False, data=bytes([i % 256] * 8)
        )
        for i in range(n)
    ]


@pytest.fixture
def cut_csv(tmp_path):
    path = traces.write_frames(tmp_path / "cut.csv", _frames())
    data = path.read_bytes()
    path.write_bytes(data[: len(data) - 7])  # mid-line, inside frame 200 (line 201)
    return path


@pytest.mark.parametrize(
    "argv",
    [
        ["replay", "{p}", "-i", "virtual", "-c", "integrity"],
        ["jitter", "{p}"],
        ["plot", "{p}", "-o", "{d}/x.png"],
        ["identify", "{p}"],
        ["verify", "{p}"],
    ],
    ids=lambda a: a[0],
)
def test_a_csv_cut_mid_line_is_an_error_naming_the_line(argv, cut_csv, capsys):
    args = [a.format(p=cut_csv, d=cut_csv.parent) for a in argv]
    assert cli.main(args) == cli.EXIT_USAGE
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0]
    assert f"{cut_csv}: truncated at line 201 (last line incomplete)" in err[0]
    assert "MISMATCH" not in err[0]


def test_a_corrupt_line_names_its_line(tmp_path):
    path = traces.write_frames(tmp_path / "bad.log", _frames())
    lines = path.read_text().splitlines(keepends=True)
    lines[41] = "garbage\n"
    path.write_text("".join(lines))
    with pytest.raises(traces.TraceError, match=r"bad\.log: line 42: "):
        traces.load(path)


def test_stop_drains_what_the_socket_already_holds(tmp_path):
    """The recorder that fell behind: frames received before SIGINT are written, and complete is true."""
    with (
        can.Bus(interface="virtual", channel="drain") as rx,
        can.Bus(interface="virtual", channel="drain") as tx,
    ):
        for m in _frames(500):
            tx.send(m)
        stop = threading.Event()
        stop.set()  # SIGINT arrived before the loop read anything
        hdr = traces.TraceHeader.new(bus={})
        r = record.record(rx, tmp_path / "d.log", hdr, stop=stop)
    assert r["frames"] == 500 and r["stop_reason"] == "stopped"
    tr = traces.load(tmp_path / "d.log")
    assert len(tr.frames) == 500 and tr.header.complete and tr.header.frames == 500


def test_an_unclosed_recording_is_incomplete_and_says_so(tmp_path):
    path = tmp_path / "open.log"
    w = traces.TraceWriter(path, traces.TraceHeader.new(bus={}))
    for m in _frames(50):
        w.write(m)
    w.checkpoint()  # what the writer thread does every CHECKPOINT_S; then the process dies
    tr = traces.load(path)
    assert not tr.header.complete and tr.header.frames == 50 and len(tr.frames) == 50
    assert tr.warnings and "not closed" in tr.warnings[0]
    w.close()
    tr = traces.load(path)
    assert tr.header.complete and not tr.warnings
