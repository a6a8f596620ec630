"""The NMT slave state machine of one node (CiA 301 §7.3.2): pure, no bytes, no clock."""

from __future__ import annotations

from dbc.canopen import (
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    STATE_OPERATIONAL,
    STATE_PRE_OPERATIONAL,
    STATE_STOPPED,
)

INITIALISING = -1  # before the boot-up message: no heartbeat, NMT commands ignored


class Nmt:
    """State of one node. :meth:`command` applies one NMT command and says what the node must do."""

    def __init__(self) -> None:
        self.state = INITIALISING
        self.transitions = 0

    def boot(self) -> None:
        """Initialisation finished: the boot-up message goes out and the node is PRE-OPERATIONAL."""
        self.state = STATE_PRE_OPERATIONAL
        self.transitions += 1

    def command(self, cs: int) -> str | None:
        """Apply command specifier ``cs``: None, "reset_node" or "reset_communication" (the node then
        re-initialises and boots again), or "unknown" (nothing changes)."""
        if cs == NMT_RESET_NODE:
            self.state = INITIALISING
            return "reset_node"
        if cs == NMT_RESET_COMMUNICATION:
            self.state = INITIALISING
            return "reset_communication"
        target = {NMT_START: STATE_OPERATIONAL, NMT_STOP: STATE_STOPPED,
                  NMT_PRE_OPERATIONAL: STATE_PRE_OPERATIONAL}.get(cs)  # fmt: skip
        if target is None:
            return "unknown"
        if target != self.state:
            self.state = target
            self.transitions += 1
        return None

    @property
    def operational(self) -> bool:
        return self.state == STATE_OPERATIONAL
