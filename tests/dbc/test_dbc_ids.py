"""dbc.ids is the one home of the ID scheme: it must agree with every frame of both DBC profiles."""

from __future__ import annotations

import pytest

from dbc import ids
from dbc.codec import Codec


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_every_dbc_frame_has_the_id_of_the_scheme(fd):
    codec = Codec(fd=fd)
    for info in codec.messages():
        assert ids.classify(info.frame_id) == (info.function, info.node)
        assert ids.frame_id(info.function, info.node or 0) == info.frame_id
    assert codec.frame_id("Sync") == ids.SYNC_ID


def test_acceptance_lists():
    rx = ids.device_rx_ids([1, 3])
    assert rx == {ids.SYNC_ID, 0x201, 0x203, 0x601, 0x603}
    tx = ids.device_tx_ids([2])
    assert tx == {0x082, 0x182, 0x282, 0x582, 0x702}
    assert ids.controller_rx_ids([2], ["Feedback"]) == {0x182}
    f = ids.can_filters({0x201, 0x080})
    assert f == [
        {"can_id": 0x080, "can_mask": 0x7FF, "extended": False},
        {"can_id": 0x201, "can_mask": 0x7FF, "extended": False},
    ]
    assert ids.classify(0x7FF) is None and ids.classify(0x180) is None
    with pytest.raises(ValueError):
        ids.frame_id("Command", 17)
