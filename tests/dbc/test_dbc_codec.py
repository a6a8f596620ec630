"""dbc.codec: round trips, E2E and the typed rejections."""

from __future__ import annotations

import math

import can
import pytest

from dbc import Decoded, E2EReceiver, E2ESender, EncodeError, Reason, Rejection


def frame(**kw) -> can.Message:
    """A standard-ID frame (python-can defaults to extended IDs)."""
    return can.Message(is_extended_id=False, **kw)


def mid_values(info) -> dict[str, float]:
    """A legal value for every signal of the frame: the middle of its range (Mode = SPOOL_POSITION)."""
    out = {}
    for s in info.cantools.signals:
        lo, hi = s.minimum, s.maximum
        if s.is_float:
            out[s.name] = 1.5
        elif s.name == "Mode":
            out[s.name] = 1
        else:
            v = (lo + hi) / 2
            out[s.name] = round(v) if s.conversion.scale == 1 else v
    return out


def test_every_frame_round_trips(codec):
    for info in codec.messages():
        sig = mid_values(info)
        msg = codec.encode(info.function, info.node, sig, e2e=E2ESender() if info.e2e else None)
        assert msg.arbitration_id == info.frame_id and len(msg.data) == info.length
        assert msg.is_fd == codec.fd
        res = codec.decode(msg)
        assert isinstance(res, Decoded), res
        assert (res.function, res.node) == (info.function, info.node)
        for name, value in res.signals.items():
            if name in ("CRC", "Counter"):
                continue
            scale = info.cantools.get_signal_by_name(name).conversion.scale
            assert value == pytest.approx(sig[name], abs=scale / 2 + 1e-12), name


def test_si_round_trip_converts_units(classic):
    si = {
        "State": 2,
        "Tick": 5,
        "Position": 0.0423,
        "Velocity": -0.015,
        "PressureA": 12.5e5,
        "PressureB": 0.3e5,
    }
    msg = classic.encode_si("Feedback", 4, si, e2e=E2ESender())
    wire = classic.decode(msg).signals
    assert wire["Position"] == pytest.approx(42.3, abs=0.001)
    assert wire["Velocity"] == pytest.approx(-15.0, abs=0.05)
    assert wire["PressureA"] == pytest.approx(12.5, abs=0.025)
    back = classic.decode_si(msg).signals
    assert back["Position"] == pytest.approx(0.0423, abs=1e-6)
    assert back["PressureB"] == pytest.approx(0.3e5, abs=2.5e3)


@pytest.mark.parametrize("index,si,wire", [(1, 0.02, 20.0), (2, 0.005, 5.0), (4, 40e5, 40.0), (5, 1, 1.0)])
def test_param_value_converted_by_its_index_unit(classic, index, si, wire):
    msg = classic.encode_si("ParamRequest", 9, {"ParamIndex": index, "ParamAccess": 1, "ParamValue": si})
    assert classic.decode(msg).signals["ParamValue"] == pytest.approx(wire, rel=1e-6)
    assert classic.decode_si(msg).signals["ParamValue"] == pytest.approx(si, rel=1e-6)


def test_parameter_table_from_dbc(classic):
    p = classic.parameters
    assert [p[i].name for i in range(1, 11)] == [
        "WatchdogTimeout",
        "PositionSoftLimitMin",
        "PositionSoftLimitMax",
        "PressureLimit",
        "FeedbackRateDivider",
        "E2EMaxCounterDelta",
        "E2EMaxConsecutiveErrors",
        "CoilCurrentLimit",
        "FirmwareVersion",
        "NodeId",
    ]
    assert {i for i, q in p.items() if q.access == "ro"} == {9, 10}
    assert p[1].unit == "ms" and p[4].unit == "bar"


def command(codec, sender, **kw):
    sig = {"Mode": 1, "FaultReset": 0, "SpoolPositionSetpoint": 0.1, **kw}
    return codec.encode("Command", 2, sig, e2e=sender)


def test_bad_crc_rejected(codec):
    msg = command(codec, E2ESender())
    data = bytearray(msg.data)
    data[3] ^= 0x01
    res = codec.decode(frame(arbitration_id=msg.arbitration_id, data=data, is_fd=codec.fd))
    assert isinstance(res, Rejection) and res.reason == "crc" and res.node == 2 and res.function == "Command"


def test_frame_under_another_nodes_id_fails_crc(classic):
    msg = command(classic, E2ESender())
    res = classic.decode(frame(arbitration_id=msg.arbitration_id + 1, data=msg.data))
    assert res.reason == Reason.CRC


def test_explicit_crc_is_sent_as_given(classic):
    msg = classic.encode("Command", 2, {"Mode": 0, "FaultReset": 0, "Counter": 3, "CRC": 0x00})
    good = classic.encode("Command", 2, {"Mode": 0, "FaultReset": 0, "Counter": 3})
    assert msg.data[0] == 0 and msg.data[1:] == good.data[1:]
    assert (classic.decode(msg).reason == "crc") == (good.data[0] != 0)


def test_counter_window(classic):
    tx, rx = E2ESender(), E2EReceiver(max_delta=2)
    first = command(classic, tx)
    assert isinstance(classic.decode(first, rx), Decoded)
    assert classic.decode(first, rx).reason == "counter"  # repeated
    command(classic, tx)  # lost frame: advance 2 is still inside the window
    assert isinstance(classic.decode(command(classic, tx), rx), Decoded)
    for _ in range(2):
        command(classic, tx)  # two lost: advance 3 > 2
    assert classic.decode(command(classic, tx), rx).reason == "counter"
    assert isinstance(classic.decode(command(classic, tx), rx), Decoded)  # re-anchored after the jump


def test_counter_wraps_and_crc_errors_do_not_touch_state(classic):
    tx, rx = E2ESender(start=14), E2EReceiver(max_delta=1)
    for _ in range(20):
        msg = command(classic, tx)
        bad = bytearray(msg.data)
        bad[0] ^= 0xFF
        assert classic.decode(frame(arbitration_id=msg.arbitration_id, data=bad), rx).reason == "crc"
        assert isinstance(classic.decode(msg, rx), Decoded)


def test_receiver_state_is_per_node(classic):
    tx, rx = E2ESender(), E2EReceiver()
    for node in (1, 2, 1, 2):
        msg = classic.encode("Command", node, {"Mode": 0, "FaultReset": 0}, e2e=tx)
        assert isinstance(classic.decode(msg, rx), Decoded)


@pytest.mark.parametrize("n", [0, 1, 7, 9])
def test_wrong_dlc(classic, n):
    res = classic.decode(frame(arbitration_id=0x203, data=bytes(n), dlc=n))
    assert isinstance(res, Rejection) and res.reason == "wrong_dlc"


def test_unknown_and_extended_ids(classic):
    assert classic.decode(frame(arbitration_id=0x7FF, data=bytes(8))).reason == "unknown_id"
    assert classic.decode(can.Message(arbitration_id=0x201, data=bytes(8), is_extended_id=True)).reason == (
        "unknown_id"
    )
    assert classic.decode(frame(arbitration_id=0x211, data=bytes(8))).reason == "unknown_id"  # node 17


def test_remote_frame_and_garbage_are_malformed(classic):
    assert classic.decode(frame(arbitration_id=0x203, is_remote_frame=True, dlc=8)).reason == "malformed"
    assert classic.decode(object()).reason == "malformed"
    assert classic.decode(None).reason == "malformed"


def test_nan_and_out_of_range_on_decode(classic):
    nan_frame = bytes([1, 0, 0, 0]) + b"\x00\x00\xc0\x7f"  # ParamValue = float32 NaN
    res = classic.decode(frame(arbitration_id=0x605, data=nan_frame))
    assert res.reason == "nan" and res.signal == "ParamValue"
    inf_frame = bytes([1, 0, 0, 0]) + b"\x00\x00\x80\x7f"
    assert classic.decode(frame(arbitration_id=0x605, data=inf_frame)).reason == "out_of_range"
    # Command with SpoolPositionSetpoint raw 0x7FFF = 0.32767 mm > 0.3 mm, valid CRC
    msg = classic.encode("Command", 5, {"Mode": 1, "FaultReset": 0, "Counter": 0, "SpoolPositionSetpoint": 0})
    data = bytearray(msg.data)
    data[3], data[4] = 0xFF, 0x7F
    data[0] = classic.crc.frame_crc(msg.arbitration_id, data)
    res = classic.decode(frame(arbitration_id=msg.arbitration_id, data=data))
    assert res.reason == "out_of_range" and res.signal == "SpoolPositionSetpoint"


def test_mode_outside_table_is_out_of_range(classic):
    msg = classic.encode("Command", 5, {"Mode": 0, "FaultReset": 0, "Counter": 0})
    data = bytearray(msg.data)
    data[1] |= 0x70  # Mode = 7
    data[0] = classic.crc.frame_crc(msg.arbitration_id, data)
    assert classic.decode(frame(arbitration_id=msg.arbitration_id, data=data)).reason == "out_of_range"


def test_encode_rejects_nan_out_of_range_and_missing(classic):
    base = {"State": 1, "Tick": 0, "Position": 10.0, "Velocity": 0.0, "PressureA": 1.0, "PressureB": 1.0}
    with pytest.raises(EncodeError) as e:
        classic.encode("Feedback", 1, {**base, "Position": math.nan}, e2e=E2ESender())
    assert e.value.reason == "nan"
    with pytest.raises(EncodeError) as e:
        classic.encode("Feedback", 1, {**base, "Position": 100.5}, e2e=E2ESender())
    assert e.value.reason == "out_of_range" and e.value.signal == "Position"
    with pytest.raises(EncodeError) as e:
        classic.encode("Feedback", 1, {k: v for k, v in base.items() if k != "Velocity"}, e2e=E2ESender())
    assert e.value.reason == "missing"
    with pytest.raises(EncodeError):
        classic.encode("Feedback", 1, base)  # no sender, no Counter


def test_saturate_clamps_but_never_nan(classic):
    base = {"State": 1, "Tick": 0, "Position": -0.01, "Velocity": 1e9, "PressureA": 1.0, "PressureB": 1.0}
    res = classic.decode(classic.encode("Feedback", 1, base, e2e=E2ESender(), saturate=True))
    assert res.signals["Position"] == 0 and res.signals["Velocity"] == pytest.approx(100.0)
    with pytest.raises(EncodeError):
        classic.encode("Feedback", 1, {**base, "Velocity": math.nan}, e2e=E2ESender(), saturate=True)


def test_unknown_function_or_node(classic, fd):
    with pytest.raises(KeyError):
        classic.encode("Nope", 1, {})
    with pytest.raises(KeyError):
        classic.encode("Command", 17, {})
    with pytest.raises(KeyError):
        fd.encode("Diagnostics", 1, {})  # the FD profile carries these in Feedback


def test_sync_node_zero_or_none(classic):
    a = classic.encode("Sync", None, {"SyncCounter": 7})
    b = classic.encode("Sync", 0, {"SyncCounter": 7})
    assert a.arbitration_id == b.arbitration_id == 0x80 and a.data == b.data
    res = classic.decode(a)
    assert res.function == "Sync" and res.node == 0 and res.signals == {"SyncCounter": 7}


def test_j1850_profile_differs_and_round_trips():
    from dbc import Codec

    j = Codec(crc="j1850")
    a = Codec()
    sig = {"Mode": 2, "FaultReset": 1, "CoilCurrentSetpoint": 0.25, "Counter": 4}
    mj, ma = j.encode("Command", 1, sig), a.encode("Command", 1, sig)
    assert mj.data[1:] == ma.data[1:] and mj.data[0] != ma.data[0]
    assert isinstance(j.decode(mj), Decoded) and a.decode(mj).reason == "crc"


def test_cycle_times_exposed(classic, fd):
    assert classic.cycle_ms("Feedback") == 1 and classic.cycle_ms("Diagnostics") == 10
    assert classic.cycle_ms("Heartbeat") == 100 and classic.cycle_ms("Emergency") == 0
    assert fd.cycle_ms("Feedback") == 1


def test_package_exports_the_codec_names() -> None:
    """``dbc``'s lazy exports are exactly ``dbc.codec.__all__`` and the same objects."""
    import dbc
    import dbc.codec

    assert dbc.__all__ == dbc.codec.__all__
    assert all(getattr(dbc, name) is getattr(dbc.codec, name) for name in dbc.__all__)
