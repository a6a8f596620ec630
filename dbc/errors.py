"""The project's one exception family, in the lowest layer every CLI and the Python API reach.

As cantools has one family (``Error`` → ``ParseError`` / ``EncodeError`` / ``DecodeError``), every error
this project raises on purpose is an :class:`IEHAError` whose message is one line that says what to change,
so each CLI catches the family once at its top level and a caller of the Python API can catch one base:

* :class:`UsageError` — bad input: an argument, a file, a value (also a ``ValueError``, as before). CLIs:
  one line, exit 2. Input errors of one kind subclass it (``TraceError``, ``FaultError``, ...).
* :class:`BusError` — a bus that cannot be chosen, opened or used (also a ``RuntimeError``); each CLI has
  its exit code for it (``ieha-ctl``: 2, the bus is part of its input; ``ieha-emu``: 1 once it runs).
* other subclasses of :class:`IEHAError` for a run that failed (``WorkerError``, ``CheckFailed``, ...).

``firmware_model`` imports nothing of the project (it is pure), so its ``ParamError`` stays a plain
``ValueError``; the tools that load parameters turn it into a :class:`UsageError` with the option's name.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any


class IEHAError(Exception):
    """Base of every error the project raises on purpose; the message is one line naming what to change."""


class UsageError(IEHAError, ValueError):
    """Bad input (an argument, a file, a value): one line, exit 2 from every CLI."""


class BusError(IEHAError, RuntimeError):
    """A bus that cannot be chosen, opened or used; the message is one line naming the bus."""


def one_line(e: BaseException) -> str:
    """The first line of an exception's message, or its type's name if it has none."""
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def read_toml(
    path: str | Path, error: type[Exception], where: str, missing: str = "no such file"
) -> dict[str, Any]:
    """The table of a TOML file (UTF-8, as TOML says), or ``error("{where}: ...")`` with one line saying
    why not: ``missing``, cannot read (a folder, no permission, not UTF-8), or not valid TOML."""
    import tomllib

    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise error(f"{where}: {missing}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise error(f"{where}: cannot read: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise error(f"{where}: not valid TOML: {e}") from None
