"""Deprecated alias of :mod:`dbc.transport` (renamed because it opens python-can buses (cantools' bus.py is a
DBC's bus definition)); removed in the next release.

Importing it warns once; every name resolves to the new module's object.
"""

import warnings as _warnings
from typing import Any as _Any

import dbc.transport as _new

_warnings.warn("dbc.bus is deprecated: import dbc.transport", DeprecationWarning, stacklevel=2)


def __getattr__(name: str) -> _Any:
    return getattr(_new, name)
