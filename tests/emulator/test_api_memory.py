"""The bus-free API stays bounded in memory when the caller only uses ``step()``'s return value."""

from __future__ import annotations

import pytest

from emulator.api import Emulator


def _rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


@pytest.mark.slow
def test_sixteen_nodes_stepped_long_keep_a_bounded_outbox_and_rss():
    limit = 20_000
    with Emulator(None, nodes=range(1, 17), mode="fast", outbox_limit=limit) as emu:
        sent = sum(len(emu.step(1000)) for _ in range(5))  # warm-up: caches, numba, the outbox fills
        assert len(emu._outbox) == limit and emu.outbox_dropped == sent - limit
        rss0 = _rss_mb()
        for _ in range(25):
            sent += len(emu.step(1000))
        grown = _rss_mb() - rss0
        assert sent > 30_000 * 16  # every node sends at least its Feedback each tick
        assert len(emu._outbox) == limit
        assert emu.outbox_dropped == sent - limit
        assert emu.counters["api.outbox_dropped"] == sent - limit
        # unbounded, the 25 000 ticks would hold > 400 000 frames (> 80 MB at ~200 B per can.Message)
        assert grown < 20.0, f"RSS grew {grown:.1f} MB"
        newest = emu.received()
        assert len(newest) == limit and emu.received() == []


def test_outbox_keeps_what_received_has_not_taken_and_counts_nothing_dropped_below_the_limit():
    with Emulator(None, nodes=[1], mode="fast") as emu:
        out = emu.step(100)
        assert emu.received() == out and emu.outbox_dropped == 0
    with pytest.raises(ValueError, match="outbox_limit"):
        Emulator(None, outbox_limit=-1)
