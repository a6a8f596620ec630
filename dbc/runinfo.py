"""The emulator's run identity, announced in a side file that recorders on the same bus pick up.

A trace is only verifiable with the seed, plant and firmware parameters, mode and rate of the run that
produced it. Rather than a new frame on the wire (the protocol stays the DBC's), ``ieha-emu`` writes one
small JSON file per running emulator and bus into a per-user run directory, named after the bus
(interface, channel, udp port); ``ieha-ctl record`` and ``track --log`` read the files of their own bus
and copy the entries into the trace header, which ``ieha-ctl verify`` then uses by default. At its end the
emulator stamps ``ended_unix`` into its file (a recorder stopped after the emulator still finds it); files
of processes gone for an hour are removed by the next emulator.

Directory: ``$IEHA_RUN_DIR``, else ``$XDG_RUNTIME_DIR/ieha``, else ``<tmp>/ieha-<uid>``. Processes on
different hosts or in containers without a shared run directory do not see each other: pass
``--seed``/``--params`` to verify by hand there.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import tempfile
import time
from pathlib import Path
from typing import Any

UDP_DEFAULT_PORT = 43113  # python-can's udp_multicast default
KEEP_S = 3600.0  # files of finished or vanished runs older than this are removed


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
    """One emulator's entry for one bus; ``remove()`` stamps its end (the file stays for recorders)."""

    def __init__(self, bus: dict[str, Any], info: dict[str, Any]):
        self.path: Path | None = run_dir() / f"{bus_key(bus)}.{os.getpid()}.json"
        self.info = {**info, "pid": os.getpid(), "bus": bus}
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True, mode=0o700)
            _cleanup(self.path.parent)
            self._write()
        except OSError:  # an unwritable run directory costs the announcement, never the run
            self.path = None

    def _write(self) -> None:
        assert self.path is not None
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.info, sort_keys=True, default=str))
        os.replace(tmp, self.path)

    def remove(self) -> None:
        if self.path is not None:
            self.info["ended_unix"] = time.time()
            with contextlib.suppress(OSError):
                self._write()
            self.path = None


def _cleanup(d: Path) -> None:
    now = time.time()
    for p in d.glob("*.json"):
        with contextlib.suppress(OSError, ValueError):
            if now - p.stat().st_mtime < KEEP_S:
                continue
            info = json.loads(p.read_text())
            if info.get("ended_unix") or not _alive(int(info.get("pid", 0))):
                p.unlink()


def find(bus: dict[str, Any], since: float | None = None) -> list[dict[str, Any]]:
    """Entries of the emulators on ``bus`` running now, or (``since``) ended after that wall time."""
    out = []
    with contextlib.suppress(OSError):
        for p in sorted(run_dir().glob(f"{bus_key(bus)}.*.json")):
            try:
                info = json.loads(p.read_text())
            except (OSError, ValueError):
                continue
            if not isinstance(info, dict):
                continue
            pid, ended = info.get("pid"), info.get("ended_unix")
            if ended is not None:
                if since is not None and float(ended) >= since:
                    out.append(info)
            elif isinstance(pid, int) and pid > 0 and _alive(pid):
                out.append(info)
    return out
