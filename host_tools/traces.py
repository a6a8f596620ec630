"""Trace files: python-can's readers and writers, our header, and one-line errors for bad files.

Any format python-can handles works (``.asc .blf .log`` (candump -l) ``.csv .trc .db``, ``.mf4`` with
asammdf, optionally ``.gz``). The header (DBC sha256, bus, start time, frame count, whether the file was
closed cleanly) goes to a JSON sidecar ``<trace>.meta.json`` because most formats have no place for it;
``.asc`` also carries it in-band as a ``// ieha-header {...}`` comment line, which ASC readers skip.

Truncation is detected where the format allows: a text trace whose last line has no newline (named by its
line number), a BLF whose header records a larger file size, or fewer frames than the sidecar recorded.

A recording survives SIGKILL: the writer flushes on a time budget (every :data:`CHECKPOINT_S`), each flush
a whole number of frames (the file's buffer is larger than what a checkpoint holds, so the OS only sees
our flushes), rewrites a BLF's file header and the sidecar with the frames flushed so far and
``complete: false``; ``close()`` sets ``complete: true``. The header also carries the run identity of the
emulators announced on the recorded bus (:mod:`dbc.runinfo`), which ``ieha-ctl verify`` uses by default.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import hashlib
import io
import json
import logging
import os
import queue
import threading
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import can
import numpy as np

from dbc.errors import UsageError

HEADER_TAG = "// ieha-header "
META_SUFFIX = ".meta.json"
TEXT_FORMATS = {".asc", ".log", ".csv", ".trc", ".txt"}
CHECKPOINT_S = 0.05  # at most this much of a recording is lost to SIGKILL (plus the kernel's share)
ANNOUNCE_POLL_S = 0.5  # how often a recorder looks for emulators announced on its bus
FILE_BUFFER = 1 << 20  # larger than any checkpoint's worth of frames at 1 Mbit/s (~6 KiB)


class TraceError(UsageError):
    """A missing, truncated, foreign or unreadable trace file; the message is one line."""


def dbc_sha256(fd: bool = False) -> str | None:
    """sha256 of the DBC the frames are defined by (``dbc/ieha.dbc``, or the FD profile if separate)."""
    try:
        import dbc as _dbc_pkg
    except ImportError:
        return None
    base = Path(_dbc_pkg.__file__).parent
    candidates = ([base / "ieha_fd.dbc"] if fd else []) + [base / "ieha.dbc"]
    for path in candidates:
        if path.is_file():
            return hashlib.sha256(path.read_bytes()).hexdigest()
    return None


@dataclass
class TraceHeader:
    """What a trace needs to be interpreted later: which protocol, which bus, when."""

    dbc_sha256: str | None
    bus: dict[str, Any]
    start_time: float
    start_time_iso: str = ""
    tool: str = "ieha-ctl"
    format: str = ""
    frames: int | None = None  # complete: every frame; else frames flushed at the last checkpoint
    complete: bool = False  # closed cleanly with every frame received written
    flushed_unix: float | None = None  # wall time of the last checkpoint
    emulators: list[dict[str, Any]] = field(default_factory=list)  # run identities seen on the bus
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def new(
        cls, bus: dict[str, Any], fd: bool = False, tool: str = "ieha-ctl record", **extra: Any
    ) -> TraceHeader:
        now = time.time()
        return cls(
            dbc_sha256=dbc_sha256(fd),
            bus=bus,
            start_time=now,
            start_time_iso=_dt.datetime.fromtimestamp(now, _dt.UTC).isoformat(),
            tool=tool,
            extra=dict(extra),
        )

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TraceHeader:
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


def meta_path(path: str | Path) -> Path:
    return Path(str(path) + META_SUFFIX)


def _suffix(path: Path) -> str:
    suffixes = [s.lower() for s in path.suffixes]
    if suffixes and suffixes[-1] == ".gz":
        return suffixes[-2] if len(suffixes) > 1 else ""
    return suffixes[-1] if suffixes else ""


class TraceWriter:
    """A python-can writer plus our header; ``checkpoint()`` makes what was written durable, ``close()``
    marks the trace complete."""

    def __init__(self, path: str | Path, header: TraceHeader, *, announce: bool = True):
        self.path = Path(path)
        self.header = header
        header.format = _suffix(self.path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.writer = can.Logger(str(self.path))
        except ValueError as exc:
            raise TraceError(f"{self.path}: {exc}") from None
        except OSError as exc:
            raise TraceError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        except (ImportError, NotImplementedError) as exc:
            raise TraceError(f"{self.path}: format needs an optional package: {exc}") from None
        self.frames = 0
        self._numeric_channels = header.format in (".blf", ".asc", ".mf4")
        if header.format == ".asc" and hasattr(self.writer, "file"):
            self.writer.file.write(HEADER_TAG + header.to_json() + "\n")
        self._rebuffer()
        if isinstance(self.writer, can.SqliteWriter):  # its own thread commits; on our budget, not 5 s
            self.writer.MAX_TIME_BETWEEN_WRITES = CHECKPOINT_S
            self.writer.GET_MESSAGE_TIMEOUT = CHECKPOINT_S / 2
        self._announce = announce and bool(header.bus)
        self._seen: dict[str, dict[str, Any]] = {}
        self._last_poll = -1e9
        self.last_checkpoint = time.monotonic()
        self._dirty = False
        self._poll_announcements()
        self.header.frames = 0
        self.header.flushed_unix = time.time()
        self._write_meta()

    def _rebuffer(self) -> None:
        """Give the file a buffer no checkpoint fills, so the OS sees whole frames at our flushes only."""
        f = getattr(self.writer, "file", None)
        try:
            if isinstance(f, io.TextIOWrapper) and isinstance(f.buffer, io.BufferedWriter):
                enc = f.encoding
                newline = "\r\n" if isinstance(self.writer, can.TRCWriter) else None
                f.flush()
                raw = f.detach().detach()
                self.writer.file = io.TextIOWrapper(
                    io.BufferedWriter(raw, FILE_BUFFER), encoding=enc, newline=newline
                )
            elif isinstance(f, io.BufferedWriter):
                f.flush()
                self.writer.file = io.BufferedWriter(f.detach(), FILE_BUFFER)
        except (OSError, ValueError, AttributeError):  # an exotic file object: keep python-can's own
            pass

    def _poll_announcements(self) -> bool:
        if not self._announce:
            return False
        from dbc import runinfo

        self._last_poll = time.monotonic()
        new = False
        for info in runinfo.find(self.header.bus, since=self.header.start_time):
            key = f"{info.get('pid')}:{info.get('started_unix')}"
            if key not in self._seen:
                self._seen[key] = info
                new = True
        if new:
            self.header.emulators = list(self._seen.values())
        return new

    def _write_meta(self) -> None:
        tmp = meta_path(self.path).with_suffix(".tmp")
        tmp.write_text(self.header.to_json() + "\n")
        os.replace(tmp, meta_path(self.path))

    def write(self, msg: can.Message) -> None:
        if self._numeric_channels and not isinstance(msg.channel, int):
            # BLF/ASC/MF4 store a channel number; a bus name ("vcan0", a multicast group) maps to channel 1
            msg.channel = None
        self.writer.on_message_received(msg)
        self.frames += 1
        self._dirty = True

    def _durable_frames(self) -> int:
        if isinstance(self.writer, can.SqliteWriter):
            return int(self.writer.num_frames)
        return self.frames

    def checkpoint(self) -> None:
        """Flush every frame written so far to the OS, BLF header and sidecar included."""
        w = self.writer
        if isinstance(w, can.BLFWriter):
            while w._buffer_size > 0 and not w.file.closed:
                w._flush()
            w.file.flush()
            pos = w.file.tell()
            w.file.seek(0)
            w._write_header(pos)
            w.file.seek(pos)
            w.file.flush()
        elif hasattr(w, "file") and hasattr(w.file, "flush"):
            w.file.flush()
        self.header.frames = self._durable_frames()
        self.header.flushed_unix = time.time()
        self._write_meta()
        self._dirty = False
        self.last_checkpoint = time.monotonic()

    def maybe_checkpoint(self, now: float) -> None:
        """Checkpoint when frames are pending for :data:`CHECKPOINT_S`, or a new emulator announced itself."""
        if self._announce and now - self._last_poll >= ANNOUNCE_POLL_S and self._poll_announcements():
            self._dirty = True
        if self._dirty and now - self.last_checkpoint >= CHECKPOINT_S:
            self.checkpoint()

    def close(self, *, complete: bool = True) -> None:
        """Close the file; ``complete`` False: the caller knows frames are missing (a write error)."""
        self._poll_announcements()
        self.writer.stop()
        self.header.frames = self.frames
        self.header.complete = complete
        self.header.flushed_unix = time.time()
        self._write_meta()

    def __enter__(self) -> TraceWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class BackgroundWriter:
    """A :class:`TraceWriter` fed through a queue on its own thread: the caller's loop never waits on disk.

    ``put`` is a lock-free queue append; ``close`` drains everything queued, then closes the file, so a
    frame handed over before ``close`` is always written.
    """

    _STOP = object()

    def __init__(self, writer: TraceWriter):
        self.writer = writer
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, name="trace-writer", daemon=True)
        self.thread.start()

    def put(self, msg: can.Message) -> None:
        self.queue.put(msg)

    def _run(self) -> None:
        get, write, stop, empty = self.queue.get, self.writer.write, self._STOP, queue.Empty
        maybe_checkpoint, clock = self.writer.maybe_checkpoint, time.monotonic
        while True:
            try:
                msg = get(timeout=CHECKPOINT_S)
            except empty:
                msg = None
            if msg is stop:
                return
            if msg is not None and self.error is None:
                try:
                    write(msg)
                except BaseException as exc:  # keep draining; report at close
                    self.error = exc
            if self.error is None:
                try:
                    maybe_checkpoint(clock())
                except BaseException as exc:
                    self.error = exc

    def close(self) -> int:
        """Flush, close and return the number of frames written; re-raises a write error as TraceError."""
        self.queue.put(self._STOP)
        self.thread.join()
        self.writer.close(complete=self.error is None)
        if self.error is not None:
            raise TraceError(f"{self.writer.path}: write failed: {self.error}")
        return self.writer.frames


def read_header(path: str | Path) -> TraceHeader | None:
    """Our header from the sidecar, else from an ASC comment, else None (a trace from another tool)."""
    path = Path(path)
    mp = meta_path(path)
    if mp.is_file():
        try:
            return TraceHeader.from_dict(json.loads(mp.read_text()))
        except (ValueError, TypeError):
            raise TraceError(f"{mp}: header sidecar is not valid JSON") from None
    if _suffix(path) == ".asc" and path.suffix.lower() != ".gz":
        with contextlib.suppress(OSError), path.open(errors="replace") as f:
            for _, line in zip(range(50), f, strict=False):
                if line.startswith(HEADER_TAG):
                    try:
                        return TraceHeader.from_dict(json.loads(line[len(HEADER_TAG) :]))
                    except (ValueError, TypeError):
                        return None
    return None


def _check_complete(path: Path, fmt: str) -> None:
    if path.suffix.lower() == ".gz":
        return
    size = path.stat().st_size
    if size == 0:
        raise TraceError(f"{path}: empty file")
    if fmt in TEXT_FORMATS:
        with path.open("rb") as f:
            head = f.read(4096)
            try:
                head.decode("utf-8")
            except UnicodeDecodeError as exc:
                if exc.start < len(head) - 4:  # not just a multi-byte character cut by the 4 KiB read
                    raise TraceError(f"{path}: not a {fmt} trace (binary content)") from None
            if b"\x00" in head:
                raise TraceError(f"{path}: not a {fmt} trace (binary content)")
            f.seek(-1, os.SEEK_END)
            if f.read(1) != b"\n":
                raise TraceError(f"{path}: truncated at line {_count_lines(path) + 1} (last line incomplete)")
    elif fmt == ".blf":
        try:
            reader = can.io.BLFReader(str(path))
        except Exception:
            raise TraceError(f"{path}: not a BLF file") from None
        try:
            recorded = reader.file_size
        finally:
            reader.stop()
        if recorded == 0 or recorded > size:
            raise TraceError(
                f"{path}: truncated or not closed (BLF header says {recorded} bytes, file has {size})"
            )


def _count_lines(path: Path) -> int:
    n = 0
    with path.open("rb") as f:
        while chunk := f.read(1 << 20):
            n += chunk.count(b"\n")
    return n


def _line_of_frame(path: Path, fmt: str, n: int) -> int | None:
    """Line number of frame ``n`` (0-based) in a one-frame-per-line format, after its header lines."""
    if fmt not in (".csv", ".log", ".trc"):
        return None
    head = 0
    with contextlib.suppress(OSError), path.open("rb") as f:
        for line in f:
            s = line.strip()
            if fmt == ".csv" and head == 0 and s.startswith(b"timestamp"):
                head = 1
                continue
            if (fmt == ".trc" and s.startswith(b";")) or not s:
                head += 1
                continue
            break
    return head + n + 1


def iter_frames(path: str | Path) -> Iterator[can.Message]:
    """Yield the frames of a trace; raises :class:`TraceError` for anything unusable."""
    path = Path(path)
    if not path.exists():
        raise TraceError(f"{path}: no such trace file")
    if not path.is_file():
        raise TraceError(f"{path}: not a file")
    fmt = _suffix(path)
    _check_complete(path, fmt)
    # python-can's TRC reader logs unparsable lines instead of raising; count them as an error.
    bad_lines: list[str] = []

    class _Catch(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if record.levelno >= logging.WARNING:
                bad_lines.append(record.getMessage())

    handler = _Catch()
    can_log = logging.getLogger("can")
    can_log.addHandler(handler)
    try:
        try:
            reader = can.LogReader(str(path))
        except ValueError as exc:
            raise TraceError(f"{path}: {exc}") from None
        except (ImportError, NotImplementedError) as exc:
            raise TraceError(f"{path}: format needs an optional package: {exc}") from None
        except Exception as exc:
            raise TraceError(f"{path}: not a {fmt or 'known'} trace ({type(exc).__name__}: {exc})") from None
        n = 0
        try:
            for msg in reader:
                if bad_lines:
                    raise TraceError(f"{path}: {_where(path, fmt, n)}unreadable: {bad_lines[0][:80]}")
                n += 1
                yield msg
        except TraceError:
            raise
        except Exception as exc:
            raise TraceError(
                f"{path}: {_where(path, fmt, n)}not a valid {fmt} trace after frame {n} "
                f"({type(exc).__name__}: {exc})"
            ) from None
        finally:
            reader.stop()
        if bad_lines:
            raise TraceError(f"{path}: {_where(path, fmt, n)}unreadable: {bad_lines[0][:80]}")
        if n == 0:
            raise TraceError(f"{path}: no CAN frames (empty or not a CAN trace)")
    finally:
        can_log.removeHandler(handler)


def _where(path: Path, fmt: str, n: int) -> str:
    line = _line_of_frame(path, fmt, n)
    return f"line {line}: " if line is not None else ""


@dataclass
class Trace:
    """A loaded trace: the frames in file order, our header if any, and numpy columns for analysis.
    ``warnings``: one line each (a recording that was not closed), for the caller to print."""

    path: Path
    frames: list[can.Message]
    header: TraceHeader | None
    warnings: list[str] = field(default_factory=list)

    @property
    def timestamps(self) -> np.ndarray:
        return np.fromiter((m.timestamp for m in self.frames), dtype=float, count=len(self.frames))

    @property
    def ids(self) -> np.ndarray:
        return np.fromiter((m.arbitration_id for m in self.frames), dtype=np.int64, count=len(self.frames))

    @property
    def duration(self) -> float:
        ts = self.timestamps
        return float(ts.max() - ts.min()) if len(ts) else 0.0


def load(path: str | Path, *, check_header: bool = True) -> Trace:
    """Read a whole trace. With our header, a frame count that does not match is a truncated file."""
    path = Path(path)
    frames = list(iter_frames(path))
    header = read_header(path)
    warnings: list[str] = []
    if check_header and header is not None and header.frames is not None and len(frames) < header.frames:
        what = "header recorded" if header.complete else "header recorded as flushed"
        raise TraceError(f"{path}: truncated: {len(frames)} frames, {what} {header.frames}")
    if header is not None and not header.complete and header.frames is not None:  # a sidecar, not ASC's
        when = (
            _dt.datetime.fromtimestamp(header.flushed_unix, _dt.UTC).strftime("%H:%M:%S.%f")[:-3]
            if header.flushed_unix
            else "?"
        )
        warnings.append(
            f"warning: {path}: the recording was not closed (killed?); {len(frames)} frames read, "
            f"{header.frames or 0} flushed by {when} UTC: frames after that were lost"
        )
    ts = np.fromiter((m.timestamp for m in frames), dtype=float, count=len(frames))
    if not np.all(np.isfinite(ts)):
        raise TraceError(f"{path}: frame with a non-finite timestamp")
    return Trace(path=path, frames=frames, header=header, warnings=warnings)


def check_dbc(trace: Trace, fd: bool = False) -> str | None:
    """A warning line if the trace was recorded with a different DBC than the one installed."""
    if trace.header is None or not trace.header.dbc_sha256:
        return None
    ours = dbc_sha256(fd)
    if ours and ours != trace.header.dbc_sha256:
        return (
            f"warning: {trace.path} was recorded with DBC sha256 {trace.header.dbc_sha256[:12]}…, "
            f"installed DBC is {ours[:12]}…"
        )
    return None


def write_frames(path: str | Path, frames: list[can.Message], header: TraceHeader | None = None) -> Path:
    """Write frames in one go (tests, verify's output trace)."""
    header = header or TraceHeader.new(bus={}, tool="ieha-ctl")
    with TraceWriter(path, header) as w:
        for m in frames:
            w.write(m)
    return Path(path)
