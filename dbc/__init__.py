"""The IEHA CAN protocol: DBC files (generated from ``templates/protocol.toml``), codec, E2E, frame bits.

``from dbc import Codec`` is the entry point; see ``dbc.codec`` for the contract and docs/protocol.md for the
message table. This package imports none of the project's other packages. The package exports what
``dbc.codec`` exports (its ``__all__``, the E2E sender/receiver included), so the list lives there only;
they are loaded on first use, so that ``import dbc.errors`` or ``dbc.ids`` does not load cantools.
"""

from __future__ import annotations

from typing import Any

__all__ = [
    "DBC_CLASSIC", "DBC_FD", "FUNCTIONS", "UNIT_TO_SI", "Codec", "Decoded", "E2EReceiver", "E2ESender",
    "EncodeError", "MessageInfo", "Parameter", "Reason", "Rejection",
    "shared_codec",
]  # fmt: skip  (= dbc.codec.__all__, tested)


def __getattr__(name: str) -> Any:
    if name in __all__:
        from . import codec

        return getattr(codec, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
