"""The SDO server of one node (CiA 301 §7.2.4): expedited and segmented upload/download, aborts.

Bytes in, bytes out (framing from ``dbc.canopen``). Values the layer owns are read and written at once;
device parameters are served by the device firmware inside the next device tick, so for those the server
returns a :class:`ParamJob` and builds the answer from the firmware's result (:meth:`SdoServer.finish`).

Bad input never changes an object: a frame that is not 8 bytes, an unknown or unsupported command
specifier (block transfers), a segment without a transfer, a toggle bit that did not alternate, data longer
or shorter than the object, a write to a read-only object: each gets its abort code (``dbc.canopen.ABORT``)
and ends the transfer in progress.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass

from dbc import canopen as co
from dbc.canopen import ABORT, Entry, Object


@dataclass(slots=True)
class ParamJob:
    """A parameter access for the firmware: read, or write ``value`` (wire unit), of ParamIndex ``param``."""

    entry: Entry
    write: bool
    value: float = 0.0
    toggle: int | None = None  # a segmented download's last segment: the ack carries its toggle


class SdoServer:
    """``read(entry)`` -> value, or None for a device parameter; ``write(entry, value)`` -> abort key or
    None, for the objects the layer owns (only called for writable ones)."""

    def __init__(
        self,
        od: dict[int, Object],
        read: Callable[[Entry], object],
        write: Callable[[Entry, object], str | None],
        status_abort: dict[str, int],
    ) -> None:
        self.od = od
        self._read = read
        self._write = write
        self.status_abort = status_abort
        self.upload: tuple[Entry, bytes, int, int] | None = None  # entry, data, offset, next toggle
        self.download: tuple[Entry, int | None, bytearray, int] | None = None  # entry, size, data, toggle
        self.aborts: dict[int, int] = {}  # abort code -> times sent

    # ---------------------------------------------------------------------------------------- helpers
    def _abort(self, index: int, sub: int, key: str) -> bytes:
        self.upload = self.download = None
        code = ABORT[key]
        self.aborts[code] = self.aborts.get(code, 0) + 1
        return co.sdo_abort(index, sub, code)

    def _where(self, data: bytes) -> tuple[int, int]:
        if self.upload is not None:
            return self.upload[0].index, self.upload[0].sub
        if self.download is not None:
            return self.download[0].index, self.download[0].sub
        if len(data) >= 4:
            return int.from_bytes(data[1:3], "little"), data[3]
        return 0, 0

    # ---------------------------------------------------------------------------------------- requests
    def handle(self, data: bytes) -> bytes | ParamJob | None:
        """One request frame's payload -> the answer, a job for the firmware, or None (client abort)."""
        data = bytes(data)
        if len(data) != 8:
            idx, sub = self._where(data)
            return self._abort(idx, sub, "command")
        ccs = data[0] >> 5
        if ccs == 4:  # abort transfer from the client: end it, no answer
            self.upload = self.download = None
            return None
        if ccs == 1:
            return self._initiate_download(data)
        if ccs == 2:
            return self._initiate_upload(data)
        if ccs == 0:
            return self._download_segment(data)
        if ccs == 3:
            return self._upload_segment(data)
        idx, sub = self._where(data)  # 5, 6 block transfers (not supported), 7 undefined
        return self._abort(idx, sub, "command")

    def _lookup(self, data: bytes) -> Entry | bytes:
        idx, sub = int.from_bytes(data[1:3], "little"), data[3]
        e = co.entry(self.od, idx, sub)
        if isinstance(e, str):
            return self._abort(idx, sub, e)
        return e

    def _initiate_upload(self, data: bytes) -> bytes | ParamJob:
        self.upload = self.download = None
        e = self._lookup(data)
        if isinstance(e, bytes):
            return e
        value = self._read(e)
        if value is None:
            return ParamJob(e, write=False)
        return self._upload_reply(e, value)

    def _upload_reply(self, e: Entry, value: object) -> bytes:
        try:
            raw = e.pack(value)
        except (struct.error, ValueError, TypeError, OverflowError):
            return self._abort(e.index, e.sub, "general")
        if 0 < len(raw) <= 4:
            return co.sdo_upload_expedited(e.index, e.sub, raw)
        self.upload = (e, raw, 0, 0)
        return co.sdo_upload_segmented(e.index, e.sub, len(raw))

    def _upload_segment(self, data: bytes) -> bytes:
        if self.upload is None or self.download is not None:
            return self._abort(*self._where(data), "command")
        e, raw, off, toggle = self.upload
        t = (data[0] >> 4) & 1
        if t != toggle:
            return self._abort(e.index, e.sub, "toggle")
        chunk = raw[off : off + 7]
        last = off + 7 >= len(raw)
        self.upload = None if last else (e, raw, off + 7, toggle ^ 1)
        return co.sdo_upload_segment(t, chunk, last)

    def _writable(self, e: Entry) -> str | None:
        if e.access != "rw":
            return "read_only"
        if e.size == 0:
            return "unsupported"
        return None

    def _initiate_download(self, data: bytes) -> bytes | ParamJob:
        self.upload = self.download = None
        e = self._lookup(data)
        if isinstance(e, bytes):
            return e
        why = self._writable(e)
        if why:
            return self._abort(e.index, e.sub, why)
        expedited, sized = data[0] & 0x02, data[0] & 0x01
        if expedited:
            n = 4 - ((data[0] >> 2) & 0x03) if sized else e.size
            if n != e.size:
                return self._abort(e.index, e.sub, "too_long" if n > e.size else "too_short")
            return self._store(e, data[4 : 4 + n], None)
        size = int.from_bytes(data[4:8], "little") if sized else None
        if size is not None and size != e.size:
            return self._abort(e.index, e.sub, "too_long" if size > e.size else "too_short")
        self.download = (e, size, bytearray(), 0)
        return co.sdo_download_ack(e.index, e.sub)

    def _download_segment(self, data: bytes) -> bytes | ParamJob:
        if self.download is None or self.upload is not None:
            return self._abort(*self._where(data), "command")
        e, size, buf, toggle = self.download
        t = (data[0] >> 4) & 1
        if t != toggle:
            return self._abort(e.index, e.sub, "toggle")
        n = 7 - ((data[0] >> 1) & 0x07)
        buf += data[1 : 1 + n]
        if len(buf) > e.size:
            return self._abort(e.index, e.sub, "too_long")
        if not data[0] & 0x01:  # more segments follow
            self.download = (e, size, buf, toggle ^ 1)
            return co.sdo_download_segment_ack(t)
        self.download = None
        if len(buf) != e.size:
            return self._abort(e.index, e.sub, "too_short")
        return self._store(e, bytes(buf), t)

    def _store(self, e: Entry, raw: bytes, toggle: int | None) -> bytes | ParamJob:
        value = e.unpack(raw)
        if isinstance(value, float) and not math.isfinite(value):
            return self._abort(e.index, e.sub, "range")
        if e.param is not None:
            return ParamJob(e, write=True, value=float(value), toggle=toggle)
        why = self._write(e, value)
        if why:
            return self._abort(e.index, e.sub, why)
        return self._ack(e, toggle)

    def _ack(self, e: Entry, toggle: int | None) -> bytes:
        return co.sdo_download_ack(e.index, e.sub) if toggle is None else co.sdo_download_segment_ack(toggle)

    def refuse(self, job: ParamJob, key: str) -> bytes:
        """The abort of a job that cannot be handed to the firmware."""
        return self._abort(job.entry.index, job.entry.sub, key)

    # ---------------------------------------------------------------------------------------- results
    def finish(self, job: ParamJob, status: str, value: float) -> bytes:
        """The answer to ``job`` once the firmware served it (``status``: its ParamStatus name)."""
        e = job.entry
        if status != "OK":
            code = self.status_abort.get(status, ABORT["general"])
            self.aborts[code] = self.aborts.get(code, 0) + 1
            return co.sdo_abort(e.index, e.sub, code)
        if job.write:
            return self._ack(e, job.toggle)
        if e.dtype != "REAL32":
            value = round(value)
        return self._upload_reply(e, value)
