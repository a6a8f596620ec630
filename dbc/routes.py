"""Compiled per-frame routes of the codec: one frame ID's decode or encode as a single call.

Why: a device at 1 kHz decodes its Command and encodes its Feedback every tick; ``Codec.decode_si`` /
``encode_data`` look the frame up and choose a path each time. A route does that once, for one frame ID and
(for E2E frames) one receiver or sender, and keeps only the call: the compiled SI decoder/encoder of
``dbc.fastcodec`` with the payload-integer CRC, or — where the compiled path cannot take a frame (remote or
error frames, a wrong length, an unusual data type, a frame without a compiled layout) — the codec itself.
So every verdict and every byte is the codec's (``tests/dbc`` holds routes to that against the codec).

* :func:`rx_route` → ``decode(msg) -> dict | str``: the SI signals, or the rejection reason (a
  :class:`~dbc.codec.Reason` value), exactly what ``codec.decode_si(msg, receiver)`` says.
* :func:`tx_route` → :class:`TxRoute`: the frame's ID and FD flags, and ``encode(signals) -> bytes``, what
  ``codec.encode_data(function, node, signals, sender, saturate=..., si=...)`` gives (and raises).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .codec import Codec
    from .e2e import E2EReceiver, E2ESender

__all__ = ["TxRoute", "rx_route", "tx_route"]


def rx_route(codec: Codec, function: str, node: int, receiver: E2EReceiver | None = None) -> Callable:
    """``decode(msg) -> dict | str`` of one frame (see the module docstring); KeyError if there is none.

    ``receiver``: the E2E state of this node's frames (its counter check); None: no counter check."""
    from .codec import Decoded, Reason

    reasons = {str(r): str(r) for r in Reason}
    info = codec.message(function, node)
    fn, nd, length = info.function, info.node, info.length
    dec = info.fast.decode_si if info.fast is not None and info.fast_si else None
    if info.e2e and (info.crc_int is None or receiver is None):
        dec = None
    crc_int = info.crc_int if info.e2e else None
    crc_const = info.crc_const
    general = codec.decode_si

    def decode(msg: Any) -> dict[str, Any] | str:
        if dec is not None:
            try:
                msg.timestamp  # noqa: B018 - the codec reads it first: an object without it is malformed
                if not (msg.is_remote_frame or msg.is_error_frame):
                    data = msg.data
                    cls = data.__class__
                    if (cls is bytearray or cls is bytes) and len(data) == length and msg.dlc == length:
                        if crc_int is not None:  # E2E: CRC, then the alive counter (codec order)
                            if crc_int(int.from_bytes(data, "little"), crc_const) != data[0]:
                                return "crc"
                            if receiver.check(fn, nd, data[1] & 0x0F) is not None:
                                return "counter"
                        res = dec(data)
                        if res.__class__ is dict:
                            return res
                        return reasons.get(res[0], "malformed")
            except Exception:  # as the codec: anything that breaks decoding is a malformed frame
                return "malformed"
        res = general(msg, receiver)  # remote/error frame, wrong length, odd data type: the codec
        if res.__class__ is Decoded:
            return res.signals
        return str(getattr(res, "reason", "malformed"))

    return decode


@dataclass(frozen=True, slots=True)
class TxRoute:
    """One transmitted frame: its ID and flags, and ``encode(signals) -> bytes``."""

    function: str
    node: int
    frame_id: int
    is_fd: bool
    brs: bool
    encode: Callable[[Mapping[str, Any]], bytes]


def tx_route(
    codec: Codec,
    function: str,
    node: int,
    sender: E2ESender | None = None,
    *,
    si: bool = True,
    saturate: bool = True,
) -> TxRoute:
    """The :class:`TxRoute` of one frame (see the module docstring); KeyError if the profile has none.

    ``sender``: supplies the alive counter of E2E frames (None: the caller's ``Counter`` signal)."""
    info = codec.message(function, node)
    fast, length = info.fast, info.length
    encode: Callable[[Mapping[str, Any]], bytes]
    if si and fast is not None and info.fast_si and fast.encode_si_int is not None and not info.e2e:
        enc = fast.encode_si_int

        def encode(signals: Mapping[str, Any]) -> bytes:
            return enc(signals, saturate).to_bytes(length, "little")

    elif (
        si and fast is not None and info.fast_si and fast.encode_si_int is not None and info.e2e and fast.e2e
        and info.crc_int is not None and sender is not None
    ):  # fmt: skip
        enc, next_counter = fast.encode_si_int, sender.next_counter
        crc_int, crc_const = info.crc_int, info.crc_const
        fn, nd = info.function, info.node

        def encode(signals: Mapping[str, Any]) -> bytes:
            # as Codec.encode_data: the counter drawn first, the CRC from the payload integer
            x = enc(signals, saturate, next_counter(fn, nd))
            return (x | crc_int(x, crc_const)).to_bytes(length, "little")

    else:
        general = codec.encode_data

        def encode(signals: Mapping[str, Any]) -> bytes:
            return general(function, node, signals, sender, saturate=saturate, si=si)[1]

    return TxRoute(info.function, info.node, info.frame_id, info.is_fd, info.brs and info.is_fd, encode)
