"""The frame-ID scheme of the IEHA protocol, in one place: SYNC, function bases, node range, who sends what.

Frame ID = function base + node (nodes 1..16), SYNC a broadcast at 0x080 (docs/architecture.md). The DBC
files are generated from the same scheme (``templates/protocol.toml``) and ``tests/dbc`` checks that every
frame of both profiles has the ID given here, so tools that only need an ID's meaning (a router, a
recorder's filter, a receive filter in the kernel) need not load a DBC.

Also the acceptance lists a CAN controller would be programmed with: :func:`device_rx_ids` (what a hosted
node consumes) and :func:`controller_rx_ids` (what a joint controller consumes of its nodes), and
:func:`can_filters` to turn an ID set into python-can ``can_filters`` (exact 11-bit matches).
"""

from __future__ import annotations

from collections.abc import Iterable

SYNC_ID = 0x080
NMT_ID = 0x000  # CiA 301 network management (the canopen profile consumes it)
NODES = range(1, 17)
MAX_NODE = NODES.stop - 1
FUNCTION_BASE: dict[str, int] = {
    "Emergency": 0x080,
    "Feedback": 0x180,
    "Command": 0x200,
    "Diagnostics": 0x280,
    "ParamResponse": 0x580,
    "ParamRequest": 0x600,
    "Heartbeat": 0x700,
}
#: Functions the robot side sends (the device consumes them); the rest the devices send.
HOST_FUNCTIONS = frozenset({"Sync", "Command", "ParamRequest"})
DEVICE_FUNCTIONS = ("Emergency", "Feedback", "Diagnostics", "ParamResponse", "Heartbeat")
STD_MASK = 0x7FF


def frame_id(function: str, node: int = 0) -> int:
    """The standard ID of ``function`` for ``node`` (Sync: any node). KeyError/ValueError if there is none."""
    if function == "Sync":
        return SYNC_ID
    if node not in NODES:
        raise ValueError(f"node must be {NODES.start}..{MAX_NODE}, got {node}")
    return FUNCTION_BASE[function] + node


def classify(arbitration_id: int) -> tuple[str, int] | None:
    """(function, node) for an IEHA frame ID, ("Sync", 0) for SYNC, None for a foreign ID."""
    if arbitration_id == SYNC_ID:
        return "Sync", 0
    for function, base in FUNCTION_BASE.items():
        node = arbitration_id - base
        if 1 <= node <= MAX_NODE:
            return function, node
    return None


def ids_of(function: str, nodes: Iterable[int] = NODES) -> frozenset[int]:
    """The IDs of one function for ``nodes`` (e.g. every node's Feedback)."""
    return frozenset(frame_id(function, n) for n in nodes)


def is_function(arbitration_id: int, function: str) -> bool:
    """Whether a standard ID is ``function``'s for some node 1..16."""
    return 1 <= arbitration_id - FUNCTION_BASE[function] <= MAX_NODE


def device_rx_ids(nodes: Iterable[int]) -> frozenset[int]:
    """What hosted ``nodes`` consume: SYNC, their Command and ParamRequest."""
    nodes = list(nodes)
    return frozenset({SYNC_ID}) | ids_of("Command", nodes) | ids_of("ParamRequest", nodes)


def device_tx_ids(nodes: Iterable[int]) -> frozenset[int]:
    """What hosted ``nodes`` send (every device function, whichever the profile has)."""
    nodes = list(nodes)
    return frozenset(i for f in DEVICE_FUNCTIONS for i in ids_of(f, nodes))


def controller_rx_ids(nodes: Iterable[int], functions: Iterable[str] = DEVICE_FUNCTIONS) -> frozenset[int]:
    """What a joint controller of ``nodes`` consumes: their device frames (default: all of them)."""
    nodes = list(nodes)
    return frozenset(i for f in functions for i in ids_of(f, nodes))


def can_filters(ids: Iterable[int]) -> list[dict[str, int | bool]]:
    """python-can ``can_filters`` accepting exactly these standard IDs (SocketCAN: in the kernel)."""
    return [{"can_id": i, "can_mask": STD_MASK, "extended": False} for i in sorted(set(ids))]
