"""Random 8-byte ParamRequest payloads on the bus while the controller keeps the node ENABLED: no protection
parameter changes, and every request is answered with exactly one ParamResponse (NaN values included)."""

from __future__ import annotations

import math
import struct

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc.codec import Codec, E2ESender
from emulator.engine import Engine
from firmware_model.firmware_params import PARAM_TABLE, ParamStatus
from firmware_model.types import DeviceState, Mode

GUARDED = [s for s in PARAM_TABLE.values() if s.guarded]
CODEC = Codec()


def _enabled_engine() -> tuple[Engine, E2ESender]:
    eng, tx = Engine([1]), E2ESender()
    for _ in range(60):  # BOOT (50 ticks), then ENABLED by a valid command
        eng.tick([_command(tx)])
    assert eng.state(1)["state"] == DeviceState.ENABLED
    return eng, tx


def _command(tx: E2ESender) -> can.Message:
    signals = {"Mode": int(Mode.SPOOL_POSITION), "FaultReset": 0, "SpoolPositionSetpoint": 0.0}
    return CODEC.encode_si("Command", 1, signals, tx)


def _guarded_values(eng: Engine) -> dict[str, float]:
    fw = eng.device.node(1)
    return {s.attr: getattr(fw.params, s.attr) for s in GUARDED}


PAYLOAD = st.one_of(
    st.binary(min_size=8, max_size=8),
    # well-formed writes to the guarded indices, with valid, invalid and NaN values
    st.tuples(
        st.sampled_from([int(s.index) for s in GUARDED]),
        st.just(1),
        st.one_of(st.floats(width=32), st.sampled_from([1.0, 14.0, 255.0, 1000.0, 0.0, 100.0])),
    ).map(lambda t: bytes([t[0], t[1], 0, 0]) + struct.pack("<f", t[2])),
)


@settings(max_examples=60, deadline=None)
@given(st.lists(PAYLOAD, min_size=1, max_size=30))
def test_random_param_requests_while_enabled(payloads):
    eng, tx = _enabled_engine()
    before = _guarded_values(eng)
    for data in payloads:
        req = can.Message(arbitration_id=0x601, data=data, is_extended_id=False)
        out = eng.tick([_command(tx), req])
        answers = [CODEC.decode(m) for m in out if m.arbitration_id == 0x581]
        assert len(answers) == 1, data.hex()
        status = answers[0].signals["ParamStatus"]
        assert status in set(ParamStatus)
        index, write = data[0], data[1] & 1
        value = struct.unpack("<f", data[4:])[0]
        if write and index in PARAM_TABLE and PARAM_TABLE[index].guarded:
            assert status in (ParamStatus.WRONG_STATE, ParamStatus.OUT_OF_RANGE)
            if not math.isfinite(value):
                assert status == ParamStatus.OUT_OF_RANGE
        assert eng.state(1)["state"] == DeviceState.ENABLED
    assert _guarded_values(eng) == before


def test_nan_read_is_answered_ok():
    eng, tx = _enabled_engine()
    data = bytes([1, 0, 0, 0]) + struct.pack("<f", math.nan)
    out = eng.tick([_command(tx), can.Message(arbitration_id=0x601, data=data, is_extended_id=False)])
    (r,) = [CODEC.decode(m) for m in out if m.arbitration_id == 0x581]
    assert (r.signals["ParamStatus"], r.signals["ParamValue"]) == (ParamStatus.OK, 20.0)
    assert eng.counters["e2e.ParamRequest.nan"] == 1  # still counted as a rejected frame value
