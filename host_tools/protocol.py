"""What host_tools needs to know about frame IDs, besides the codec: function and node from an ID.

The ID scheme is the binding contract of docs/architecture.md (frame ID = function base + node, 1..16);
cycle times come from the DBC itself, so a trace from another tool is analysed against the same schedule.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

# The ID scheme itself is dbc.ids' (one home for protocol facts); re-exported for host_tools.
# HOST_FUNCTIONS: what the robot side sends (``replay --only-commands`` and ``verify`` keep these).
from dbc.ids import FUNCTION_BASE, HOST_FUNCTIONS, MAX_NODE, SYNC_ID, classify, frame_id

__all__ = [
    "FUNCTION_BASE",
    "HOST_FUNCTIONS",
    "MAX_NODE",
    "SYNC_ID",
    "classify",
    "cycle_time",
    "frame_id",
    "id_name",
]


def id_name(arbitration_id: int) -> str:
    c = classify(arbitration_id)
    if c is None:
        return f"0x{arbitration_id:03X}"
    function, node = c
    return "SYNC" if function == "Sync" else f"{function}_N{node:02d}"


@cache
def _cycle_times(fd: bool) -> dict[int, float]:
    """Frame ID -> nominal period [s] from the DBC's GenMsgCycleTime (0 = event-driven, left out)."""
    try:
        import cantools

        import dbc as dbc_pkg
    except ImportError:
        return {}
    base = Path(dbc_pkg.__file__).parent
    path = base / ("ieha_fd.dbc" if fd else "ieha.dbc")
    if not path.is_file():
        return {}
    db = cantools.database.load_file(str(path), strict=False)
    return {m.frame_id: m.cycle_time / 1000.0 for m in db.messages if m.cycle_time}


def cycle_time(arbitration_id: int, fd: bool = False) -> float | None:
    """The DBC's nominal period of this ID in seconds, or None (event-driven or foreign)."""
    return _cycle_times(fd).get(arbitration_id)
