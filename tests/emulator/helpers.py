"""The emulator tests' closed loop: a P position law on the robot-side client (host_tools.client).

The client (frames only, no bus) signs the Commands, numbers the SYNCs and decodes and E2E-checks the
devices' frames; this module adds only the control law the tests drive the emulator with.
"""

from __future__ import annotations

import can

from dbc.codec import Decoded
from host_tools.client import FAULT, MODE_DISABLED, MODE_SPOOL, IEHAClient

E_MAX = 2.5e-4  # m, Appendix I: the spool setpoint saturates here


class PositionLaw:
    """P position loop X* = Kp (Y* - Y), clipped to ±E_max (SPOOL_POSITION), over ``client``.

    ``target[node]`` is Y* [m] (None: hold the first position seen). A node in FAULT (e.g. a watchdog trip
    on a loaded machine) is commanded DISABLED with FaultReset toggled, a rising edge every second tick.
    """

    def __init__(self, nodes=(1,), kp: float = 0.25, fd: bool = False) -> None:
        self.client = IEHAClient(None, nodes, fd=fd)
        self.kp = kp
        self.target: dict[int, float | None] = dict.fromkeys(self.client.nodes)
        self._reset_phase = dict.fromkeys(self.client.nodes, False)
        self.resets = 0

    @property
    def position(self) -> dict[int, float]:
        """Y [m] of each node's newest Feedback."""
        return {n: link.y for n, link in self.client.links.items() if link.fb_count}

    def observe(self, msg: can.Message) -> Decoded | None:
        """Give the client a device frame; the decoded Feedback of one of our nodes, else None."""
        res = self.client.observe(msg)
        if isinstance(res, Decoded) and res.function == "Feedback":
            if self.target[res.node] is None:
                self.target[res.node] = res.signals["Position"]
            return res
        return None

    def command(self, node: int) -> can.Message:
        """This tick's Command frame for ``node``."""
        if self.client.links[node].state == FAULT:
            self._reset_phase[node] = not self._reset_phase[node]
            self.resets += self._reset_phase[node]
            return self.client.command_frame(node, MODE_DISABLED, 0.0, self._reset_phase[node])
        y = self.position.get(node)
        tgt = self.target[node]
        x = 0.0 if y is None or tgt is None else max(-E_MAX, min(E_MAX, self.kp * (tgt - y)))
        return self.client.command_frame(node, MODE_SPOOL, x)

    def sync_frame(self) -> can.Message:
        return self.client.sync_frame()
