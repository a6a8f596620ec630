"""The trace of a test: a listener thread with a bus of its own writes every frame on the test's channel to
a candump ``.log`` (python-can's writer) and keeps the newest in memory for the failure plot.
"""

from __future__ import annotations

import contextlib
import threading
from collections import deque
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # imported lazily at run time: the plugin loads in every pytest session
    import can

    from emulator.buses import BusSpec

__all__ = ["MAX_KEPT_FRAMES", "RECEIVE_BUFFER", "TraceCapture"]

MAX_KEPT_FRAMES = 500_000  # in memory for the plot (~2 min of one joint at 1 kHz); the file has them all
#: receive buffer of the listener's socket (udp_multicast, socketcan; best effort, dbc.transport), so that a
#: listener starved of CPU for a while (a loaded CI machine, a fast-mode loop holding the GIL) loses nothing
RECEIVE_BUFFER = 8 << 20


class TraceCapture:
    """A listener on the test's bus: every frame into a candump ``.log`` (python-can's writer), and kept.

    Its own bus object on the channel sees what the emulator and the test's controller send. The thread
    writes as frames arrive; :meth:`flush` returns once every frame already delivered to the listener is in
    the file, so a test may replay its own trace (``ieha-ctl verify``) before teardown.
    """

    POLL_S = 0.005

    def __init__(self, spec: BusSpec, path: str | Path) -> None:
        self.spec = spec
        self.path = Path(path)
        self.frames: deque[can.Message] = deque(maxlen=MAX_KEPT_FRAMES)  # the newest, for the plot
        self.count = 0  # frames written to the file
        self.error: BaseException | None = None
        self._bus: can.BusABC | None = None
        self._writer: Any = None
        self._stop = threading.Event()
        self._wake = threading.Event()
        self._flush_req = 0
        self._flush_done = 0
        self._cv = threading.Condition()
        self._thread: threading.Thread | None = None

    def start(self) -> TraceCapture:
        import can

        from dbc.transport import enlarge_receive_buffer, open_bus

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._bus = open_bus(self.spec)
        enlarge_receive_buffer(self._bus, RECEIVE_BUFFER)
        try:
            self._writer = can.io.CanutilsLogWriter(str(self.path))
        except BaseException:
            self._bus.shutdown()
            raise
        self._thread = threading.Thread(target=self._run, name="ieha-trace", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        """Drain the bus, then sleep ``POLL_S`` (or until flush/stop): batches instead of one thread wake-up
        per frame, which costs the test's own loop more than writing the frame does."""
        bus, writer = self._bus, self._writer
        assert bus is not None
        try:
            while True:
                stopping = self._stop.is_set()
                msg = bus.recv(0.0)
                while msg is not None:
                    self._write(writer, msg)
                    msg = bus.recv(0.0)
                with self._cv:  # the listener's queue is empty: everything delivered so far is written
                    if self._flush_done != self._flush_req:
                        with contextlib.suppress(Exception):
                            writer.file.flush()
                        self._flush_done = self._flush_req
                        self._cv.notify_all()
                if stopping:
                    return
                self._wake.wait(self.POLL_S)
                self._wake.clear()
        except BaseException as e:
            self.error = e
        finally:
            with self._cv:
                self._flush_done = self._flush_req
                self._cv.notify_all()

    def _write(self, writer: Any, msg: can.Message) -> None:
        msg.channel = None  # candump names the interface: the writer's "vcan0", so canplayer can replay it
        self.frames.append(msg)
        self.count += 1
        if self.error is None:
            try:
                writer.on_message_received(msg)
            except Exception as e:
                self.error = e

    def flush(self, timeout: float = 5.0) -> Path:
        """Wait until every frame delivered to the listener is in the file; returns the path."""
        if self._thread is None or not self._thread.is_alive():
            return self.path
        with self._cv:
            self._flush_req += 1
            want = self._flush_req
            self._wake.set()
            if not self._cv.wait_for(lambda: self._flush_done >= want, timeout):
                raise TimeoutError(f"IEHA trace listener did not flush within {timeout:g} s")
        if self.error is not None:
            raise RuntimeError(f"IEHA trace {self.path}: {self.error}")
        return self.path

    def stop(self, timeout: float = 5.0) -> None:
        """Drain what the listener holds, close the file and the bus (idempotent)."""
        self._stop.set()
        self._wake.set()
        t = self._thread
        if t is not None:
            t.join(timeout)
            if t.is_alive():
                raise RuntimeError(f"IEHA trace listener thread did not stop within {timeout:g} s")
            self._thread = None
        if self._writer is not None:
            with contextlib.suppress(Exception):
                self._writer.stop()
            self._writer = None
        if self._bus is not None:
            with contextlib.suppress(Exception):
                self._bus.shutdown()
            self._bus = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()
