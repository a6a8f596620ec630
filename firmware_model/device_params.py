"""Deprecated alias of :mod:`firmware_model.firmware_params` (renamed because it holds the firmware's
settings and parameter table); removed in the next release.

Importing it warns once; every name resolves to the new module's object.
"""

import warnings as _warnings
from typing import Any as _Any

import firmware_model.firmware_params as _new

_warnings.warn(
    "firmware_model.device_params is deprecated: import firmware_model.firmware_params",
    DeprecationWarning,
    stacklevel=2,
)


def __getattr__(name: str) -> _Any:
    return getattr(_new, name)
