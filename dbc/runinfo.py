"""The emulator's run identity, announced in a side file that recorders on the same bus pick up.

A trace is only verifiable with the seed, plant and firmware parameters, mode and rate of the run that
produced it. Rather than a new frame on the wire (the protocol stays the DBC's), ``ieha-emu`` writes one
small JSON file per running emulator and bus into a per-user run directory, named after the bus
(interface, channel, udp port); ``ieha-ctl record`` and ``track --log`` read the files of their own bus
and copy the entries into the trace header, which ``ieha-ctl verify`` then uses by default.

Directory: ``$IEHA_RUN_DIR``, else ``$XDG_RUNTIME_DIR/ieha``, else ``<tmp>/ieha-<uid>``. A file whose
process is gone (killed emulator) is ignored. Processes on different hosts or in containers without a
shared run directory do not see each other: pass ``--seed``/``--params`` to verify by hand there.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
from pathlib import Path
from typing import Any

UDP_DEFAULT_PORT = 43113  # python-can's udp_multicast default


def run_dir() -> Path:
    env = os.environ.get("IEHA_RUN_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_RUNTIME_DIR")
    if xdg and os.path.isdir(xdg):
        return Path(xdg) / "ieha"
    return Path(tempfile.gettempdir()) / f"ieha-{os.getuid()}"


def bus_key(bus: dict[str, Any]) -> str:
    """Same key for the same wire: interface, channel and (udp_multicast) port; a short hash."""
    iface = str(bus.get("interface", ""))
    ident = [iface, str(bus.get("channel", ""))]
    if iface == "udp_multicast":
        ident.append(str((bus.get("kwargs") or {}).get("port", UDP_DEFAULT_PORT)))
    return hashlib.sha256("\x1f".join(ident).encode()).hexdigest()[:16]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class Announcement:
    """One emulator's entry for one bus; ``remove()`` (or the context exit) deletes it."""

    def __init__(self, bus: dict[str, Any], info: dict[str, Any]):
        self.path = run_dir() / f"{bus_key(bus)}.{os.getpid()}.json"
        self.info = {**info, "pid": os.getpid(), "bus": bus}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            tmp = self.path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.info, sort_keys=True, default=str))
            os.replace(tmp, self.path)
        except OSError:  # an unwritable run directory costs the announcement, never the run
            self.path = None

    def remove(self) -> None:
        if self.path is not None:
            with contextlib.suppress(OSError):
                self.path.unlink()
            self.path = None


def find(bus: dict[str, Any]) -> list[dict[str, Any]]:
    """Entries of the emulators running now on ``bus`` (stale files of dead processes skipped)."""
    out = []
    with contextlib.suppress(OSError):
        for p in sorted(run_dir().glob(f"{bus_key(bus)}.*.json")):
            try:
                info = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            pid = info.get("pid") if isinstance(info, dict) else None
            if isinstance(pid, int) and pid > 0 and _alive(pid):
                out.append(info)
    return out
