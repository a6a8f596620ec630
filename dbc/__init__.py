"""The IEHA CAN protocol: DBC files (generated from ``templates/protocol.toml``), codec, E2E, frame bits.

``from dbc import Codec`` is the entry point; see ``dbc.codec`` for the contract and docs/protocol.md for the
message table. This package imports none of the project's other packages. The package exports what
``dbc.codec`` exports (its ``__all__``, the E2E sender/receiver included), so the list lives there only.
"""

from .codec import *  # noqa: F403
from .codec import __all__ as __all__
