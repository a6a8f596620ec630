"""dbc.routes gives exactly the codec's verdicts and bytes, frame for frame (the Engine relies on it)."""

from __future__ import annotations

import random

import can
import pytest

from dbc.codec import Codec, Decoded, E2EReceiver, E2ESender
from dbc.routes import rx_route, tx_route


@pytest.fixture(scope="module", params=[False, True], ids=["classic", "fd"])
def codec(request):
    return Codec(fd=request.param)


def _frames(codec, rng):
    tx = E2ESender()
    for _ in range(300):
        sig = {
            "Mode": rng.choice([0, 1, 2]),
            "FaultReset": rng.randrange(2),
            "SpoolPositionSetpoint": rng.uniform(-3e-4, 3e-4),
            "CoilCurrentSetpoint": rng.uniform(-9, 9),
        }
        m = codec.encode_si("Command", 3, sig, tx)
        r = rng.random()
        if r < 0.1:
            m.data[0] ^= 1 + rng.randrange(255)  # bad CRC
        elif r < 0.15:
            m = can.Message(arbitration_id=m.arbitration_id, data=m.data[:5], is_extended_id=False)
        elif r < 0.2:
            m = can.Message(
                arbitration_id=m.arbitration_id, is_remote_frame=True, dlc=len(m.data), is_extended_id=False
            )
        elif r < 0.25:
            m.data = bytes(rng.randrange(256) for _ in range(len(m.data)))
        elif r < 0.28:
            tx.next_counter("Command", 3)  # a counter jump
        yield m  # fmt: skip


def test_rx_route_verdicts_equal_decode_si(codec):
    rng = random.Random(1)
    a, b = E2EReceiver(3), E2EReceiver(3)
    route = rx_route(codec, "Command", 3, a)
    n_ok = 0
    for m in _frames(codec, rng):
        got = route(m)
        want = codec.decode_si(m, b)
        if isinstance(want, Decoded):
            assert got == want.signals
            n_ok += 1
        else:
            assert got == str(want.reason)
    assert 100 < n_ok < 300
    sync = rx_route(codec, "Sync", 0)
    m = codec.encode("Sync", 0, {"SyncCounter": 77})
    assert sync(m) == codec.decode_si(m).signals


def test_tx_route_bytes_equal_encode_data(codec):
    rng = random.Random(2)
    s1, s2 = E2ESender(), E2ESender()
    fb = tx_route(codec, "Feedback", 5, s1)
    assert fb.frame_id == codec.frame_id("Feedback", 5)
    sig_names = codec.message("Feedback", 5).signals
    for _ in range(200):
        sig = {n: rng.uniform(-1e-3, 1e-3) for n in sig_names if n not in ("CRC", "Counter")}
        sig.update(State=rng.randrange(4), Tick=rng.randrange(8))
        assert fb.encode(sig) == codec.encode_data("Feedback", 5, sig, s2, saturate=True, si=True)[1]
    pr = tx_route(codec, "ParamResponse", 2, si=False)
    sig = {"ParamIndex": 1, "ParamAccess": 0, "ParamStatus": 0, "ParamValue": 20.0}
    sig = {k: v for k, v in sig.items() if k in codec.message("ParamResponse", 2).signals}
    assert pr.encode(sig) == codec.encode_data("ParamResponse", 2, sig, saturate=True)[1]
    with pytest.raises(KeyError):
        tx_route(codec, "Command", 17)
