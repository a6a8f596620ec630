"""Deprecated alias of :mod:`emulator.replay` (renamed because it replays commands into an offline Engine);
removed in the next release.

Importing it warns once; every name resolves to the new module's object.
"""

import warnings as _warnings
from typing import Any as _Any

import emulator.replay as _new

_warnings.warn("emulator.sim is deprecated: import emulator.replay", DeprecationWarning, stacklevel=2)


def __getattr__(name: str) -> _Any:
    return getattr(_new, name)
