"""The modules renamed for what they hold keep their old names for one release: importing an old name warns
(DeprecationWarning naming the new module) and every name is the new module's object."""

from __future__ import annotations

import importlib
import sys
import warnings

import pytest

RENAMED = [
    ("dbc.bus", "dbc.transport", "open_bus"),
    ("firmware_model.params", "firmware_model.plant_params", "IEHAParams"),
    ("firmware_model.device_params", "firmware_model.firmware_params", "FirmwareParams"),
    ("emulator.sim", "emulator.replay", "replay_commands"),
    ("emulator.app", "emulator.run", "RunConfig"),
]


@pytest.mark.parametrize("old, new, name", RENAMED)
def test_old_module_name_warns_and_resolves_to_the_new_objects(old: str, new: str, name: str) -> None:
    sys.modules.pop(old, None)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mod = importlib.import_module(old)
    assert any(issubclass(w.category, DeprecationWarning) and new in str(w.message) for w in caught), caught
    assert getattr(mod, name) is getattr(importlib.import_module(new), name)
    with pytest.raises(AttributeError):
        mod.no_such_name  # noqa: B018


def test_the_project_itself_imports_no_old_name() -> None:
    """The CLIs, the API and the plugin load without touching a deprecated alias."""
    import subprocess

    modules = ("emulator.cli", "host_tools.cli", "emulator.api", "host_tools.pytest_plugin",
               "host_tools.verify", "host_tools.identify", "host_tools.study", "emulator.demo",
               "emulator.workers", "emulator.canopen")
    code = "import warnings; warnings.simplefilter('error', DeprecationWarning)\nimport " + ", ".join(modules)
    subprocess.run([sys.executable, "-c", code], check=True)


def test_no_source_file_names_an_old_module() -> None:
    """Also the imports inside functions, which importing the modules does not reach."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    aliases = {old for old, _, _ in RENAMED} | {"emulator.pytest_plugin"}
    pat = re.compile(r"^\s*(?:from\s+(\S+)\s+import\s+(\w+)|import\s+(\S+))", re.M)
    hits = []
    for py in root.glob("[a-z]*/**/*.py"):
        if ".venv" in py.parts or py.name == "test_renamed_modules.py" or "plugin" in py.parts:
            continue
        if ".".join(py.relative_to(root).with_suffix("").parts) in aliases:
            continue
        for m in pat.finditer(py.read_text()):
            names = {m.group(1), f"{m.group(1)}.{m.group(2)}", m.group(3)}
            if names & aliases:
                hits.append(f"{py.relative_to(root)}: {m.group(0).strip()}")
    assert not hits, hits
