"""Deprecated: the ieha pytest plugin is :mod:`host_tools.pytest_plugin` (it plays the robot side).

Kept for one release so that ``pytest_plugins = ["emulator.pytest_plugin"]``, ``-p emulator.pytest_plugin``
and ``from emulator.pytest_plugin import IEHAClient`` keep working: importing it warns and re-exports the
public names. As a plugin it registers the real one (under the entry point's name ``ieha``, unless that is
already loaded or blocked with ``-p no:ieha``), so the hooks and fixtures exist once.
"""

from __future__ import annotations

import warnings
from typing import Any

from host_tools.pytest_plugin import (
    IEHAOptions,
    OptionError,
    TraceCapture,
    bus_spec,
    isolated_channel,
    resolve_options,
    with_options,
    worker_id,
    write_plot,
)
from host_tools.pytest_plugin.options import MODES, OPTION_NAMES, TRACE_POLICIES

__all__ = [  # noqa: F822 - the client's names come lazily from __getattr__
"BOOT", "DISABLED", "ENABLED", "FAULT", "MODES", "MODE_CURRENT", "MODE_DISABLED", "MODE_SPOOL",
           "OPTION_NAMES", "TRACE_POLICIES", "IEHAClient", "IEHAOptions", "OptionError", "TraceCapture",
           "bus_spec", "isolated_channel", "resolve_options", "with_options", "worker_id",
           "write_plot"]

warnings.warn("emulator.pytest_plugin is deprecated and will be removed: use host_tools.pytest_plugin "
              "(the pytest entry point 'ieha' loads it)", DeprecationWarning, stacklevel=2)


_CLIENT_NAMES = ("IEHAClient", "BOOT", "DISABLED", "ENABLED", "FAULT", "MODE_CURRENT", "MODE_DISABLED",
                 "MODE_SPOOL")


def __getattr__(name: str) -> Any:
    if name in _CLIENT_NAMES:  # lazily: the client imports python-can and the codec
        import host_tools.client

        return getattr(host_tools.client, name)
    if name == "shared_codec":  # lazily: host_tools.signals imports numpy
        from host_tools.signals import shared_codec

        return shared_codec
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def pytest_addhooks(pluginmanager: Any) -> None:
    """Registered as a plugin: make sure the real plugin is (once)."""
    import host_tools.pytest_plugin as real

    if pluginmanager.is_registered(real):
        return
    name = "ieha" if not pluginmanager.is_blocked("ieha") else "host_tools.pytest_plugin"
    pluginmanager.register(real, name)
