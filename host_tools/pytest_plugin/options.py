"""Options of the ieha fixtures: ``@pytest.mark.ieha`` > command line > ini > :class:`IEHAOptions` defaults.

Every value is validated where it is read, so a bad one fails only the tests that use it, with one line
naming where it came from (:class:`OptionError`). Imports only pytest and the standard library: the plugin
loads in every pytest session.
"""

from __future__ import annotations

import math
import os
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import pytest

from dbc.errors import UsageError

__all__ = ["MODES", "OPTION_NAMES", "TRACE_POLICIES", "IEHAOptions", "OptionError", "resolve_options",
           "with_options"]

MODES = ("realtime", "lockstep", "fast")
TRACE_POLICIES = ("failed", "always", "never")

INI: dict[str, tuple[str, str]] = {  # name -> (type, help)
    "ieha_mode": ("string", "emulator mode: realtime, lockstep or fast (default: lockstep)"),
    "ieha_interface": ("string", "bus: virtual or udp_multicast (default: virtual)"),
    "ieha_nodes": ("string", "node IDs of the ieha fixtures, e.g. 1 or 1-4 or 1,3 (default 1)"),
    "ieha_seed": ("string", "seed of sensor noise and fault draws (default 0)"),
    "ieha_rate": ("string", "device tick rate in Hz (default 1000)"),
    "ieha_fd": ("bool", "use the CAN FD profile of the DBC (default false)"),
    "ieha_params": ("string", "plant parameter TOML (IEHAParams), relative to the ini file"),
    "ieha_firmware_params": ("string", "firmware parameter TOML (FirmwareParams), relative to the ini file"),
    "ieha_faults": ("string", "fault scenario TOML, relative to the ini file"),
    "ieha_trace": ("string", "keep the CAN trace: failed (default), always or never (no listener at all)"),
    "ieha_plot": ("bool", "write a PNG plot of the trace for a failing test (default true)"),
    "ieha_buses": ("string", "buses of the ieha_robot fixture, each on its own isolated channel (default 1)"),
    "ieha_workers": ("string", "processes of the ieha_robot fixture: N or auto (default: one process)"),
}
CLI = ("mode", "interface", "nodes", "seed", "trace")
PATH_KEYS = ("params", "firmware_params", "faults")


class OptionError(UsageError):
    """An ieha marker / ini / command-line value that cannot be used; one line naming where it came from."""


@dataclass(frozen=True)
class IEHAOptions:
    """What the fixtures start: the options of :class:`emulator.api.Emulator`, plus bus and trace policy.

    ``bus``: python-can interface; ``virtual`` and ``udp_multicast`` get an isolated channel unless
    ``channel`` is given (then it is used as is: no isolation, e.g. ``socketcan`` ``vcan0`` in the VM).
    ``params`` / ``firmware_params`` / ``faults``: objects, or TOML paths (relative paths: to the test file's
    directory from a marker, to the ini file's directory from the ini). ``faults`` may also be a list of
    fault dicts (``{"type": "drop_feedback", "probability": 0.1}``). ``emulator``: extra keyword arguments
    for ``Emulator`` (e.g. ``bus_timing=True``). ``trace``: when the trace is kept (``failed``: only for a
    failing test; ``never``: no listener is started). ``plot``: a PNG of the trace for a failing test.
    """

    nodes: tuple[int, ...] = (1,)
    mode: str = "lockstep"
    seed: int = 0
    bus: str = "virtual"
    channel: str | None = None
    bus_kwargs: Mapping[str, Any] = field(default_factory=dict)
    rate: float = 1000.0
    fd: bool = False
    params: Any = None
    firmware_params: Any = None
    faults: Any = None
    trace: str = "failed"
    plot: bool = True
    emulator: Mapping[str, Any] = field(default_factory=dict)
    buses: int = 1
    workers: Any = None


OPTION_NAMES = tuple(f.name for f in fields(IEHAOptions))


def _parse_nodes(value: Any, where: str) -> tuple[int, ...]:
    from dbc.transport import parse_nodes

    try:
        if isinstance(value, int) and not isinstance(value, bool):
            value = str(value)
        elif isinstance(value, Iterable) and not isinstance(value, str):
            value = ",".join(str(int(v)) for v in value)
        return tuple(parse_nodes(str(value)))
    except (TypeError, ValueError) as e:
        raise OptionError(f"{where}: nodes: {e}") from None


def _check(key: str, value: Any, where: str, base: Path | None) -> Any:
    """Validate and normalise one option value; OptionError naming ``where`` otherwise."""
    if key == "nodes":
        return _parse_nodes(value, where)
    if key == "mode":
        if value not in MODES:
            raise OptionError(f"{where}: mode must be one of {', '.join(MODES)}, got {value!r}")
        return value
    if key == "seed":
        try:
            seed = int(value)
        except (TypeError, ValueError):
            seed = -1
        if isinstance(value, bool) or seed < 0 or (isinstance(value, float) and value != seed):
            raise OptionError(f"{where}: seed must be an integer >= 0, got {value!r}")
        return seed
    if key == "rate":
        try:
            rate = float(value)
        except (TypeError, ValueError):
            rate = math.nan
        if not (math.isfinite(rate) and rate > 0):
            raise OptionError(f"{where}: rate must be a number > 0 (Hz), got {value!r}")
        return rate
    if key in ("fd", "plot"):
        if isinstance(value, str):
            if value.lower() not in ("1", "0", "true", "false", "yes", "no", "on", "off"):
                raise OptionError(f"{where}: {key} must be true or false, got {value!r}")
            return value.lower() in ("1", "true", "yes", "on")
        return bool(value)
    if key == "buses":
        try:
            n = int(value)
        except (TypeError, ValueError):
            n = 0
        if isinstance(value, bool) or n < 1 or n > 16 or (isinstance(value, float) and value != n):
            raise OptionError(f"{where}: buses must be an integer 1..16, got {value!r}")
        return n
    if key == "workers":
        if value is None or value == "auto":
            return value
        try:
            n = int(value)
        except (TypeError, ValueError):
            n = 0
        if isinstance(value, bool) or n < 1:
            raise OptionError(f"{where}: workers must be an integer >= 1 or auto, got {value!r}")
        return n
    if key == "trace":
        if value not in TRACE_POLICIES:
            raise OptionError(f"{where}: trace must be one of {', '.join(TRACE_POLICIES)}, got {value!r}")
        return value
    if key == "bus":
        if not isinstance(value, str) or not value:
            raise OptionError(f"{where}: bus must be a python-can interface name, got {value!r}")
        return value
    if key == "channel":
        return None if value is None else str(value)
    if key in ("bus_kwargs", "emulator"):
        if not isinstance(value, Mapping):
            raise OptionError(f"{where}: {key} must be a dict, got {value!r}")
        return dict(value)
    if key in PATH_KEYS and isinstance(value, str | os.PathLike):
        p = Path(value)
        if not p.is_absolute() and base is not None:
            p = base / p
        if not p.is_file():
            raise OptionError(f"{where}: {key}: no such file {p}")
        return p
    return value


def resolve_options(item: pytest.Item) -> IEHAOptions:
    """Marker > command line > ini > defaults, validated (see the module docstring)."""
    config = item.config
    values: dict[str, Any] = {}
    ini_base = config.inipath.parent if config.inipath else config.rootpath
    for key in OPTION_NAMES:
        ini_name = "ieha_interface" if key == "bus" else f"ieha_{key}"
        if ini_name not in INI:
            continue
        raw = config.getini(ini_name)
        if raw is None or raw == "" or (INI[ini_name][0] == "bool" and raw is False and key != "plot"):
            continue
        values[key] = _check(key, raw, f"ini option {ini_name}", ini_base)
    for key in CLI:
        raw = config.getoption(f"ieha_{key}", None)
        if raw is not None:
            name = "bus" if key == "interface" else key
            values[name] = _check(name, raw, f"--ieha-{key}", Path.cwd())
    test_dir = Path(str(item.path)).parent
    for mark in reversed(list(item.iter_markers("ieha"))):  # farthest first, the closest overrides
        if mark.args:
            raise OptionError(f"@pytest.mark.ieha takes keyword arguments only, got {mark.args!r}")
        for key, raw in mark.kwargs.items():
            if key not in OPTION_NAMES:
                raise OptionError(f"@pytest.mark.ieha: unknown option {key!r} "
                                  f"(known: {', '.join(OPTION_NAMES)})")
            values[key] = _check(key, raw, f"@pytest.mark.ieha({key}=...)", test_dir)
    return IEHAOptions(**values)


def with_options(options: IEHAOptions, **changes: Any) -> IEHAOptions:
    """A copy of ``options`` with ``changes`` validated like marker keywords."""
    return replace(options, **{k: _check(k, v, "with_options", Path.cwd()) for k, v in changes.items()})
