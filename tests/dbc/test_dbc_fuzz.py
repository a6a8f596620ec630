"""Any frame in: a Decoded or a typed Rejection, never an exception (hypothesis over all IDs and lengths)."""

from __future__ import annotations

import can
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import Codec, Decoded, E2EReceiver, Reason, Rejection
from dbc.bits import FD_LENGTHS

CODECS = {False: Codec(fd=False), True: Codec(fd=True)}
REASONS = {r.value for r in Reason}
RX = {False: E2EReceiver(max_delta=3), True: E2EReceiver(max_delta=1)}


def check(codec: Codec, msg, rx=None) -> Decoded | Rejection:
    res = codec.decode(msg, rx)
    assert isinstance(res, Decoded | Rejection)
    if isinstance(res, Rejection):
        assert res.reason in REASONS and isinstance(res.detail, str) and res.detail
    else:
        info = codec.by_id[msg.arbitration_id]
        assert (res.function, res.node) == (info.function, info.node)
        assert set(res.signals) <= set(info.signals)
    si = codec.decode_si(msg)
    assert isinstance(si, Decoded | Rejection)
    return res


def fix_crc(codec: Codec, aid: int, data: bytes) -> bytes:
    info = codec.by_id.get(aid)
    if info is None or not info.e2e or len(data) != info.length:
        return data
    return bytes([codec.crc.frame_crc(aid, data)]) + data[1:]


def _any_frame(fd: bool, aid: int, payload: bytes, good_crc: bool, with_rx: bool, crc_reason: bool, **msg_kw):
    """Decode one frame of the profile (its CRC made right if ``good_crc``): never an exception, and the
    rejection reason is unknown_id / wrong_dlc where those apply (``crc_reason``: then crc for a bad CRC)."""
    codec = CODECS[fd]
    if good_crc:
        payload = fix_crc(codec, aid, payload)
    msg = can.Message(arbitration_id=aid, data=payload, is_extended_id=False, **msg_kw)
    res = check(codec, msg, RX[fd] if with_rx else None)
    info = codec.by_id.get(aid)
    if info is None:
        assert res.reason == "unknown_id"
    elif len(payload) != info.length:
        assert res.reason == "wrong_dlc"
    elif crc_reason and info.e2e and not good_crc and payload[0] != codec.crc.frame_crc(aid, payload):
        assert res.reason == "crc"


ids = st.one_of(st.integers(0, 0x7FF), st.sampled_from(sorted(CODECS[False].by_id)))


@settings(max_examples=800, deadline=None)
@given(ids, st.integers(0, 8), st.data(), st.booleans(), st.booleans(), st.booleans())
def test_classic_any_frame(aid, n, data, good_crc, with_rx, fd_flag):
    payload = data.draw(st.binary(min_size=n, max_size=n))
    _any_frame(False, aid, payload, good_crc, with_rx, crc_reason=True, is_fd=fd_flag)


fd_ids = st.one_of(st.integers(0, 0x7FF), st.sampled_from(sorted(CODECS[True].by_id)))


@settings(max_examples=800, deadline=None)
@given(
    fd_ids,
    st.one_of(st.sampled_from(FD_LENGTHS), st.integers(0, 64)),
    st.data(),
    st.booleans(),
    st.booleans(),
)
def test_fd_any_frame(aid, n, data, good_crc, with_rx):
    payload = data.draw(st.binary(min_size=n, max_size=n))
    _any_frame(True, aid, payload, good_crc, with_rx, crc_reason=False, is_fd=True, bitrate_switch=True)


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 0x1FFFFFFF), st.binary(max_size=8))
def test_extended_ids_are_unknown(aid, payload):
    res = check(CODECS[False], can.Message(arbitration_id=aid, data=payload, is_extended_id=True))
    assert res.reason == "unknown_id"


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sorted(CODECS[False].by_id)), st.binary(max_size=8), st.integers(-5, 70),
       st.booleans(), st.booleans())  # fmt: skip
def test_inconsistent_messages_never_raise(aid, payload, dlc, remote, error):
    msg = can.Message(arbitration_id=aid, data=payload, is_extended_id=False, check=False)
    msg.dlc = dlc
    msg.is_remote_frame = remote
    msg.is_error_frame = error
    check(CODECS[False], msg)


def test_non_messages_never_raise():
    class Weird:
        arbitration_id = "x"

    for obj in (None, 3, "frame", b"\x00" * 8, Weird(), can.Message(arbitration_id=0x181, data=None,
                                                                    is_extended_id=False)):  # fmt: skip
        res = CODECS[False].decode(obj)
        assert isinstance(res, Rejection) and res.reason in REASONS
