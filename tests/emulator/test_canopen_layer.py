"""The CiA 301 layer bus-free: bad SDO/NMT input gets its abort or is ignored and counted, never changes
anything; PDOs and commands follow the NMT state; guarded objects; determinism; hypothesis fuzz."""

from __future__ import annotations

import dataclasses
import struct

import can
import cantools
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from dbc import Codec, E2ESender
from dbc import canopen as co
from dbc.generate import HERE, load_template
from emulator.canopen import CANopenEngine
from emulator.canopen.sdo import ParamJob, SdoServer
from emulator.engine import Engine
from firmware_model.firmware_params import ParamStatus

TPL = load_template()
DB = cantools.database.load_file(str(HERE / TPL["canopen"]["dbc_file"]))


def M(aid: int, data: bytes | list[int]) -> can.Message:
    return can.Message(arbitration_id=aid, data=bytes(data), is_extended_id=False)


def booted(nodes=(1, 2)) -> CANopenEngine:
    e = CANopenEngine(Engine(list(nodes)))
    for _ in range(60):
        e.tick([])
    assert all(e.nmt_state(n) == co.STATE_PRE_OPERATIONAL for n in nodes)
    return e


def sdo(e: CANopenEngine, node: int, data) -> list[bytes]:
    out = e.tick([M(0x600 + node, data)])
    return [bytes(m.data) for m in out if m.arbitration_id == 0x580 + node]


def expedited(index: int, sub: int, raw: bytes) -> bytes:
    """An expedited download request with the size indicated."""
    head = bytes([0x23 | (4 - len(raw)) << 2]) + index.to_bytes(2, "little") + bytes([sub])
    return head + raw.ljust(4, b"\0")


def abort_code(reply: bytes) -> int:
    assert reply[0] == 0x80 and len(reply) == 8
    return struct.unpack_from("<I", reply, 4)[0]


def snapshot(e: CANopenEngine) -> tuple:
    """Every value an SDO could change: firmware parameters, 0x1017, NMT states, error registers."""
    fw = tuple(dataclasses.astuple(e.engine.device.node(n).params) for n in e.nodes)
    return fw, tuple((x.heartbeat_ms, x.nmt.state, x.error_register) for x in e.n.values())


def test_frames_decode_with_the_canopen_dbc():
    e = booted([1])
    e.tick([M(0, [1, 1])])
    out = e.tick([M(0x601, [0x40, 0x17, 0x10, 0, 0, 0, 0, 0])])
    kinds = {}
    for _ in range(200):
        for m in out:
            kinds[DB.get_message_by_frame_id(m.arbitration_id).name] = DB.decode_message(
                m.arbitration_id, m.data, decode_choices=False
            )
        out = e.tick([])
    assert kinds["SdoTx_N01"]["SdoIndex"] == 0x1017 and kinds["SdoTx_N01"]["SdoData"] == 100
    assert kinds["Heartbeat_N01"]["NmtState"] == co.STATE_OPERATIONAL
    assert {"Feedback_N01", "Diagnostics_N01"} <= set(kinds)


@pytest.mark.parametrize("length", [0, 1, 3, 4, 7])
def test_sdo_frame_of_wrong_length_is_aborted_and_changes_nothing(length):
    e = booted()
    before = snapshot(e)
    data = bytes([0x2B, 0x01, 0x20, 0x00, 0x32, 0x00, 0, 0])[:length]  # a write of WatchdogTimeout, cut
    (reply,) = sdo(e, 1, data)
    assert abort_code(reply) == co.ABORT["command"]
    assert snapshot(e) == before


@pytest.mark.parametrize("ccs", [5, 6, 7])
def test_unknown_or_block_command_specifier(ccs):
    e = booted()
    before = snapshot(e)
    (reply,) = sdo(e, 2, [ccs << 5, 0x01, 0x20, 0, 5, 0, 0, 0])
    assert abort_code(reply) == co.ABORT["command"]
    assert snapshot(e) == before


def test_segment_without_transfer():
    e = booted()
    for first in (0x00, 0x60):  # download segment, upload segment
        (reply,) = sdo(e, 1, [first, 1, 2, 3, 4, 5, 6, 7])
        assert abort_code(reply) == co.ABORT["command"]


def test_toggle_bit_errors_abort_and_change_nothing():
    e = booted()
    before = snapshot(e)
    (ack,) = sdo(e, 1, [0x21, 0x04, 0x20, 0, 4, 0, 0, 0])  # segmented download of PressureLimit, 4 bytes
    assert ack[0] == 0x60
    (reply,) = sdo(e, 1, [0x10 | (3 << 1) | 1, *struct.pack("<f", 20.0), 0, 0, 0])  # toggle 1: wrong
    assert abort_code(reply) == co.ABORT["toggle"]
    assert snapshot(e) == before
    (init,) = sdo(e, 1, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0])  # segmented upload of the device name
    assert init[0] == 0x41
    (seg,) = sdo(e, 1, [0x60, 0, 0, 0, 0, 0, 0, 0])
    assert seg[0] >> 4 & 1 == 0
    (reply,) = sdo(e, 1, [0x60, 0, 0, 0, 0, 0, 0, 0])  # toggle 0 again: wrong
    assert abort_code(reply) == co.ABORT["toggle"]
    (reply,) = sdo(e, 1, [0x70, 0, 0, 0, 0, 0, 0, 0])  # the transfer is gone
    assert abort_code(reply) == co.ABORT["command"]


def test_download_larger_or_smaller_than_the_object():
    e = booted()
    before = snapshot(e)
    cases = [
        ([0x23, 0x01, 0x20, 0, 50, 0, 0, 0], "too_long"),  # expedited 4 bytes into UNSIGNED16
        ([0x2F, 0x04, 0x20, 0, 50, 0, 0, 0], "too_short"),  # expedited 1 byte into REAL32
        ([0x21, 0x04, 0x20, 0, 10, 0, 0, 0], "too_long"),  # segmented, size 10 into REAL32
    ]
    for data, key in cases:
        (reply,) = sdo(e, 1, data)
        assert abort_code(reply) == co.ABORT[key], key
    (ack,) = sdo(e, 1, [0x20, 0x04, 0x20, 0, 0, 0, 0, 0])  # segmented, size not indicated
    assert ack[0] == 0x60
    (reply,) = sdo(e, 1, [0x00, 1, 2, 3, 4, 5, 6, 7])  # 7 bytes into 4
    assert abort_code(reply) == co.ABORT["too_long"]
    (ack,) = sdo(e, 1, [0x20, 0x04, 0x20, 0, 0, 0, 0, 0])
    (reply,) = sdo(e, 1, [0x00 | (5 << 1) | 1, 1, 2, 0, 0, 0, 0, 0])  # 2 bytes, last
    assert abort_code(reply) == co.ABORT["too_short"]
    assert snapshot(e) == before


def test_read_only_missing_and_out_of_range():
    e = booted()
    before = snapshot(e)
    for data, key in [
        ([0x23, 0x00, 0x10, 0, 1, 0, 0, 0], "read_only"),  # device type
        ([0x2B, 0x09, 0x20, 0, 1, 0, 0, 0], "read_only"),  # FirmwareVersion (a firmware answer)
        ([0x40, 0x00, 0x30, 0, 0, 0, 0, 0], "no_object"),
        ([0x40, 0x18, 0x10, 9, 0, 0, 0, 0], "no_sub"),
        ([0x2B, 0x01, 0x20, 0, 0xE9, 0x03, 0, 0], "range"),  # WatchdogTimeout 1001 ms
        ([0x23, 0x04, 0x20, 0, *struct.pack("<f", float("nan"))], "range"),
        ([0x23, 0x04, 0x20, 0, *struct.pack("<f", 3.4028e38)], "range"),  # beyond ParamValue's DBC range
        ([0x23, 0x04, 0x20, 0, *struct.pack("<f", float("-inf"))], "range"),
        ([0x2F, 0x05, 0x20, 0, 0, 0, 0, 0], "range"),  # FeedbackRateDivider 0
    ]:
        (reply,) = sdo(e, 2, data)
        assert abort_code(reply) == co.ABORT[key], (data, key)
    assert snapshot(e) == before


def test_nmt_bad_frames_are_ignored_and_counted():
    e = booted()
    before = snapshot(e)
    e.tick([M(0, [1]), M(0, [1, 0, 0]), M(0, []), M(0, [0x55, 0]), M(0, [3, 1])])
    c = e.counters
    assert c["canopen.nmt.bad_length"] == 3 and c["canopen.nmt.unknown_command"] == 2
    assert snapshot(e) == before
    e.tick([M(0, [1, 7])])  # a node not hosted here
    assert c["canopen.nmt.other_node"] == 1 and snapshot(e) == before


def test_commands_and_pdos_follow_the_nmt_state():
    e = booted([1])
    codec, sender = Codec(), E2ESender()

    def cmd():
        return codec.encode("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 0.0}, sender)

    out = e.tick([cmd()])
    assert not [m for m in out if m.arbitration_id in (0x181, 0x281)]
    assert e.counters["canopen.rx.command_not_operational"] == 1
    assert e.state(1)["state"] == 1  # DISABLED: the command never reached the firmware
    e.tick([M(0, [1, 0])])
    for _ in range(3):
        out = e.tick([cmd()])
    assert e.state(1)["state"] == 2 and any(m.arbitration_id == 0x181 for m in out)
    e.tick([M(0, [2, 1])])  # STOPPED: SDO ignored, no PDO, the watchdog takes the drive to FAULT
    outs = [m for _ in range(40) for m in e.tick([M(0x601, [0x40, 0, 0x10, 0, 0, 0, 0, 0])])]
    assert not [m for m in outs if m.arbitration_id in (0x181, 0x281, 0x581, 0x81)]
    assert e.state(1)["state"] == 3 and e.counters["canopen.tx.emcy_suppressed"] == 1
    assert e.n[1].error_register == 0x11  # generic + communication: COMMAND_TIMEOUT
    assert e.counters["canopen.sdo.ignored_stopped"] == 40


def test_wrong_state_status_is_abort_0x08000022():
    srv = SdoServer(co.object_dictionary(TPL), lambda e: None, lambda e, v: None,
                    TPL["canopen"]["param_status_abort"])  # fmt: skip
    job = ParamJob(co.object_dictionary(TPL)[0x2004].entries[0], write=True, value=30.0)
    assert abort_code(srv.finish(job, "WRONG_STATE", 40.0)) == 0x08000022
    assert abort_code(srv.finish(job, "READ_ONLY", 40.0)) == 0x06010002
    assert srv.finish(job, "OK", 30.0)[0] == 0x60


@pytest.mark.skipif(not hasattr(ParamStatus, "WRONG_STATE"), reason="firmware has no WRONG_STATE status yet")
def test_guarded_objects_answer_0x08000022_while_enabled():
    """Every writable parameter written (a new valid value) while ENABLED: either accepted and in force, or
    refused with SDO abort 0x08000022 and unchanged; at least one is guarded."""
    e = booted([1])
    codec, sender = Codec(), E2ESender()
    e.tick([M(0, [1, 0])])
    for _ in range(3):
        e.tick([codec.encode("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 0.0},
                             sender)])  # fmt: skip
    assert e.state(1)["state"] == 2
    fw = e.engine.device.node(1)
    guarded = 0
    for p in TPL["parameter"]:
        if p["access"] != "rw":
            continue
        obj = co.object_dictionary(TPL)[0x2000 + p["index"]].entries[0]
        old = fw.param_value(p["index"])
        value = old + 1 if obj.dtype.startswith("UNSIGNED") else old * 0.9
        cmd = codec.encode("Command", 1, {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 0.0}, sender)
        out = e.tick([cmd, M(0x601, expedited(0x2000 + p["index"], 0, obj.pack(value)))])
        (reply,) = [bytes(m.data) for m in out if m.arbitration_id == 0x581]
        if reply[0] == 0x80:
            assert abort_code(reply) == 0x08000022, p["name"]
            assert fw.param_value(p["index"]) == old
            guarded += 1
        else:
            assert reply[0] == 0x60
            assert fw.param_value(p["index"]) == pytest.approx(value, rel=1e-6)
    assert guarded >= 1


def test_same_frames_same_bytes():
    frames = [[M(0, [1, 0])], [M(0x601, [0x40, 0x08, 0x10, 0, 0, 0, 0, 0])], [M(0x601, [0x60] + [0] * 7)],
              [M(0x602, [0x23, 0x04, 0x20, 0, *struct.pack("<f", 30.0)])]]  # fmt: skip
    runs = []
    for _ in range(2):
        e = booted()
        runs.append([(m.arbitration_id, bytes(m.data)) for f in frames * 30 for m in e.tick(f)])
    assert runs[0] == runs[1]


_ids = st.sampled_from([0x000, 0x080, 0x081, 0x181, 0x201, 0x202, 0x581, 0x601, 0x602, 0x610, 0x701, 0x7FF])
_frame = st.builds(
    lambda aid, data, ext: can.Message(arbitration_id=aid, data=data, is_extended_id=ext),
    _ids, st.binary(min_size=0, max_size=8), st.booleans(),
)
_sdo_like = st.builds(
    lambda n, cmd, idx, sub, rest: M(0x600 + n, bytes([cmd, *idx.to_bytes(2, "little"), sub]) + rest),
    st.sampled_from([1, 2]), st.integers(0, 255),
    st.sampled_from([0x1000, 0x1001, 0x1008, 0x1017, 0x1018, 0x1600, 0x2001, 0x2004, 0x2005, 0x2110, 0x5555]),
    st.integers(0, 6), st.binary(min_size=4, max_size=4),
)


_real_write = st.builds(
    lambda n, idx, v: M(0x600 + n, bytes([0x23, idx, 0x20, 0]) + struct.pack("<f", v)),
    st.sampled_from([1, 2]), st.sampled_from([2, 3, 4, 8]), st.floats(width=32),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.lists(st.one_of(_frame, _sdo_like, _real_write), max_size=6), min_size=1, max_size=25))
def test_fuzz_never_raises_and_answers_well_formed(ticks):
    e = booted()
    states = {co.STATE_PRE_OPERATIONAL, co.STATE_OPERATIONAL, co.STATE_STOPPED}
    for frames in ticks:
        for m in e.tick(frames):
            assert len(m.data) <= 8
            if 0x581 <= m.arbitration_id <= 0x582:
                assert len(m.data) == 8 and m.data[0] >> 5 in (0, 1, 2, 3, 4)
        for n in e.nodes:
            assert e.nmt_state(n) in states
            assert 0 <= e.n[n].heartbeat_ms <= 0xFFFF
            fw = e.engine.device.node(n).params
            assert 1e-3 <= fw.watchdog_timeout <= 1.0 and 1 <= fw.feedback_rate_divider <= 100


def test_heartbeat_stop_fault_silences_the_canopen_heartbeat():
    from emulator.faults import Fault

    e = booted([1])
    k = e.tick_count
    e.inject(Fault("heartbeat_stop", nodes=[1], start_tick=k, duration_ticks=300))
    beats = [m for _ in range(300) for m in e.tick([]) if m.arbitration_id == 0x701]
    assert beats == [] and e.counters["canopen.tx.heartbeat_suppressed"] == 3
    beats = [m for _ in range(200) for m in e.tick([]) if m.arbitration_id == 0x701]
    assert [bytes(m.data) for m in beats] == [b"\x7f", b"\x7f"]


def test_requests_behind_a_parameter_access_wait_in_order_and_the_backlog_is_bounded():
    e = booted([1])
    read = [0x40, 0x01, 0x20, 0, 0, 0, 0, 0]  # WatchdogTimeout: a firmware access, one per tick
    replies = [bytes(m.data) for m in e.tick([M(0x601, read)] * 3) if m.arbitration_id == 0x581]
    assert len(replies) == 1
    replies += [bytes(m.data) for _ in range(2) for m in e.tick([]) if m.arbitration_id == 0x581]
    assert replies == [bytes([0x4B, 0x01, 0x20, 0, 20, 0, 0, 0])] * 3
    e.tick([M(0x601, read)] * (e.BACKLOG + 10))
    assert e.counters["canopen.sdo.backlog_dropped"] == 9


def test_pdos_are_the_classic_profiles_bit_for_bit():
    """Same seed, same Command frames from tick 60 on: the CANopen profile's Feedback and Diagnostics PDOs
    are byte-identical to the classic profile's (layouts, E2E CRC and counter, sensor noise)."""
    classic, cano = Engine([1], seed=7), CANopenEngine(Engine([1], seed=7))
    codec, s1, s2 = Codec(), E2ESender(), E2ESender()
    pdo = (0x181, 0x281)
    got: dict[str, list] = {"classic": [], "canopen": []}
    for k in range(400):
        a, b = [], []
        if k == 60:
            b.append(M(0, [1, 1]))
        if k >= 60:
            x = 1e-4 if k < 250 else -1e-4
            sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": x}
            a.append(codec.encode("Command", 1, sig, s1, si=True))
            b.append(codec.encode("Command", 1, sig, s2, si=True))
        fa, fb = classic.tick(a), cano.tick(b)
        if k >= 60:
            got["classic"] += [(k, m.arbitration_id, bytes(m.data)) for m in fa if m.arbitration_id in pdo]
            got["canopen"] += [(k, m.arbitration_id, bytes(m.data)) for m in fb if m.arbitration_id in pdo]
    assert len(got["classic"]) > 350 and got["canopen"] == got["classic"]
    assert cano.state(1)["state"] == 2


def test_python_api_profile_canopen_bus_free():
    from emulator.api import Emulator

    with Emulator(None, nodes=[4], mode="fast", profile="canopen") as emu:
        out = emu.step(60)
        assert [bytes(m.data) for m in out if m.arbitration_id == 0x704] == [b"\x00"]
        out = emu.step(1, [M(0x604, [0x40, 0x18, 0x10, 4, 0, 0, 0, 0])])
        serial = [bytes(m.data) for m in out if m.arbitration_id == 0x584]
        assert serial == [bytes([0x43, 0x18, 0x10, 4, 4, 0, 0, 0])]  # 0x1018:4 serial number = node ID
    with pytest.raises(ValueError, match="profile"):
        Emulator(None, profile="j1939")


_any_sdo = st.builds(
    lambda cmd, idx, sub, rest: bytes([cmd, *idx.to_bytes(2, "little"), sub]) + rest,
    st.integers(0, 255),
    st.sampled_from([0x1001, 0x1008, 0x1017, 0x1018, 0x2001, 0x2002, 0x2003, 0x2004, 0x2005, 0x2006, 0x2009]),
    st.integers(0, 1), st.binary(min_size=0, max_size=4),
)


_hb_write = st.builds(  # always accepted: heartbeat time 0..65535 ms
    lambda v: bytes([0x2B, 0x17, 0x10, 0, *v.to_bytes(2, "little"), 0, 0]), st.integers(0, 65535)
)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(_any_sdo, _hb_write), min_size=1, max_size=30))
def test_fuzz_sdo_changes_values_only_with_a_download_ack(requests):
    """One SDO request per tick: whenever a value changed, the answer was a download acknowledgement
    (initiate 0x60, or the last segment's 0x20/0x30); aborts and uploads never change anything."""
    e = booted([1])
    for data in requests:
        before = snapshot(e)
        replies = sdo(e, 1, data)
        if snapshot(e) != before:
            assert len(replies) == 1 and replies[0][0] in (0x60, 0x20, 0x30), (data.hex(), replies)
        for r in replies:
            assert len(r) == 8


def test_reset_node_restores_parameters_reset_communication_keeps_them():
    e = booted([1])

    def read(index):
        (r,) = sdo(e, 1, [0x40, index & 0xFF, index >> 8, 0, 0, 0, 0, 0])
        return r

    fw = e.engine.device.node(1)
    power_on_max = fw.param_value(3)
    for data in ([0x23, 0x04, 0x20, 0, *struct.pack("<f", 30.0)],  # PressureLimit 30 bar
                 [0x23, 0x03, 0x20, 0, *struct.pack("<f", 99.0)],
                 [0x23, 0x02, 0x20, 0, *struct.pack("<f", 96.0)],  # soft min above the power-on max
                 [0x2B, 0x17, 0x10, 0, 20, 0, 0, 0]):  # fmt: skip
        assert sdo(e, 1, data)[0][0] == 0x60
    e.tick([M(0, [0x82, 1])])  # reset communication: parameters kept, 0x1017 back to 100
    assert struct.unpack("<f", read(0x2004)[4:])[0] == 30.0 and read(0x1017)[4] == 100
    out = e.tick([M(0, [0x81, 1])])  # reset node
    assert [bytes(m.data) for m in out if m.arbitration_id == 0x701] == [b"\x00"]
    assert fw.param_value(4) == 40.0 and fw.param_value(2) == 5.0
    assert fw.param_value(3) == pytest.approx(power_on_max, abs=1e-5)  # ParamValue is a float32
    assert e.counters["canopen.nmt.reset_param_refused"] == 0
    assert e.nmt_state(1) == co.STATE_PRE_OPERATIONAL
