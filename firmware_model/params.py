"""Deprecated alias of :mod:`firmware_model.plant_params` (renamed because it holds the plant's parameters);
removed in the next release.

Importing it warns once; every name resolves to the new module's object.
"""

import warnings as _warnings
from typing import Any as _Any

import firmware_model.plant_params as _new

_warnings.warn(
    "firmware_model.params is deprecated: import firmware_model.plant_params",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str) -> _Any:
    return getattr(_new, name)
