"""Deprecated alias of :mod:`emulator.run` (renamed because it assembles a run); removed in the next release.

Importing it warns once; every name resolves to the new module's object.
"""

import warnings as _warnings
from typing import Any as _Any

import emulator.run as _new

_warnings.warn("emulator.app is deprecated: import emulator.run", DeprecationWarning, stacklevel=2)


def __getattr__(name: str) -> _Any:
    return getattr(_new, name)
