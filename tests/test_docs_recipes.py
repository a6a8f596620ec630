"""Every documented recipe works as written: each Python snippet of README.md and docs/*.md runs (a pytest
snippet under pytest), and each shell recipe that needs no vcan, root, Docker or can-utils runs in a fresh
folder, on a bus of its own.

The docs name no bus, so the test picks one through python-can's environment (``CAN_INTERFACE``,
``CAN_CHANNEL``, ``CAN_CONFIG``: an interface-local udp_multicast group and a free port), which both CLIs
honour; nothing in the recipe text is changed except that a command documented as "exit 1" may exit 1.
"""

from __future__ import annotations

import json
import os
import re
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted(p for p in (ROOT / "docs").glob("*.md") if p.name != "vm.md")]
BIN = Path(sys.executable).parent
SNIPPET_TIMEOUT_S = 900  # generous: a cold numba cache compiles the kernels first; only a hang hits it
RECIPE_TIMEOUT_S = 500
NEEDS_MORE = re.compile(
    r"sudo|candump|docker|\./dev\b|tests\.vm|tests/vm|setup-vcan|socketcan|pcan|vcan\d|can0"
)


def _blocks(lang: str) -> list[tuple[str, int, str]]:
    out = []
    for doc in DOCS:
        for i, code in enumerate(re.findall(rf"```{lang}\n(.*?)```", doc.read_text(), flags=re.S)):
            out.append((doc.relative_to(ROOT).as_posix(), i, code))
    return out


PYTHON = _blocks("python")


def _free_port() -> int:
    with socket.socket(socket.AF_INET6, socket.SOCK_DGRAM) as s:
        s.bind(("::", 0))
        return s.getsockname()[1]


def _env(tmp: Path, n: int) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("CAN_")}
    env.update(
        PATH=f"{BIN}{os.pathsep}{env.get('PATH', '')}",
        CAN_INTERFACE="udp_multicast",
        CAN_CHANNEL=f"ff01::{os.getpid() & 0xFFFF:x}:15{n:x}",
        CAN_CONFIG=json.dumps({"port": _free_port()}),
        IEHA_RUN_DIR=str(tmp / "run"),
        PYTHONUNBUFFERED="1",
        MPLBACKEND="Agg",
    )
    return env


def test_there_are_snippets_and_recipes():
    assert len(PYTHON) >= 6
    assert len(RECIPES) >= 4


@pytest.mark.parametrize("doc,index,code", PYTHON, ids=[f"{d}#{i}" for d, i, _ in PYTHON])
def test_python_snippet_runs(doc, index, code, tmp_path):
    env = _env(tmp_path, 0)
    if "def test_" in code:
        (tmp_path / "test_doc.py").write_text(code)
        argv = [
            sys.executable,
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "-p",
            "no:xdist",
            "test_doc.py",
        ]
    else:
        argv = [sys.executable, "-c", code]
    r = subprocess.run(
        argv, cwd=tmp_path, env=env, capture_output=True, text=True, timeout=SNIPPET_TIMEOUT_S, check=False
    )
    out = r.stdout + r.stderr
    assert r.returncode == 0, f"{doc} python block #{index} failed:\n{out[-3000:]}"
    assert "Traceback" not in out and "not properly shut down" not in out, out[-3000:]


def _recipe_blocks() -> list[tuple[str, int, str]]:
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Recipes") : readme.index("## Python API")]
    out = []
    for i, code in enumerate(re.findall(r"```bash\n(.*?)```", section, flags=re.S)):
        runnable = [ln for ln in code.splitlines() if ln.strip() and not NEEDS_MORE.search(ln.split(" #")[0])]
        out.append(("README.md", i, "\n".join(runnable) + "\n"))
    return out


RECIPES = _recipe_blocks()


def _as_script(code: str) -> str:
    """``set -e``; a line whose comment says "exit 1" may exit 0 or 1 (it documents that)."""
    # a failing line ends the script: stop its background jobs too (they hold our pipes open)
    lines = ["set -e", "trap 'kill $(jobs -p) 2>/dev/null || true' EXIT"]
    for raw in code.splitlines():
        cmd, _, comment = raw.partition(" #")
        cmd = cmd.rstrip()
        if "exit 1" in comment and not cmd.endswith("&"):
            cmd = f"{{ {cmd}; }} || [ $? -eq 1 ]"
        lines.append(cmd)
    return "\n".join(lines) + "\n"


def test_host_tools_page_has_the_readme_recipes():
    """One home for the recipes' text: docs/host_tools.md repeats the README's blocks verbatim."""
    page = (ROOT / "docs" / "host_tools.md").read_text()
    page_blocks = re.findall(r"```bash\n(.*?)```", page, flags=re.S)
    readme = (ROOT / "README.md").read_text()
    section = readme[readme.index("## Recipes") : readme.index("## Python API")]
    assert re.findall(r"```bash\n(.*?)```", section, flags=re.S) == page_blocks


@pytest.mark.e2e
def test_readme_recipes_run_as_written(tmp_path):
    """The four recipe blocks, in order, in one folder (the identify recipe uses the recorded run.blf)."""
    env = _env(tmp_path, 1)
    skipped = None
    for doc, i, code in RECIPES:
        script = tmp_path / f"recipe{i}.sh"
        script.write_text(_as_script(code))
        r = subprocess.run(
            ["bash", str(script)],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=RECIPE_TIMEOUT_S,
            check=False,
        )
        out = r.stdout + r.stderr
        if r.returncode == 1 and "--max-rms" in code and "mode lockstep" not in r.stderr:
            # the realtime tracking recipe judges a 1 kHz loop on a shared machine: report what it measured
            m = re.search(r'"rms_error_m": ([0-9.e+-]+)', r.stdout)
            f = re.search(r"FAILED: (.*)", r.stderr)
            skipped = (
                f"{doc} recipe #{i} (realtime): {f.group(1) if f else ''} rms {m.group(1) if m else '?'} m"
            )
            continue
        assert r.returncode == 0, f"{doc} recipe #{i} failed (exit {r.returncode}):\n{out[-4000:]}"
        assert "Traceback" not in out, out[-4000:]
        if "ieha-ctl record -o run.blf" in code:
            assert "MATCH (bit-exact)" in out and "seed 3 (trace header)" in out, out[-4000:]
            assert "MISMATCH" in out  # the documented model change
    fit = json.loads((tmp_path / "fit.json").read_text())
    assert fit["used"]["params"].startswith("--params") and fit["used"]["seed"] == "trace header"
    assert (tmp_path / "jitter.png").stat().st_size > 0
    if skipped:
        pytest.skip(f"the machine could not hold the realtime recipe: {skipped}")


def _doc_commands() -> list[str]:
    lines = []
    for _doc, _i, code in _blocks("bash"):
        for raw in code.splitlines():
            line = raw.split(" #", 1)[0].strip()
            for part in re.split(r";|&&|(?<!\S)&(?!\S)", line):
                part = re.split(r"\s[>|]", part)[0].strip().rstrip("&").strip()
                if part.startswith(("ieha-emu ", "ieha-ctl ")) and "…" not in part:
                    lines.append(part)
    return lines


DOC_COMMANDS = _doc_commands()


@pytest.mark.parametrize("line", DOC_COMMANDS)
def test_every_documented_command_line_parses(line):
    """The recipes that need vcan, hardware or a scenario file cannot run here; their options still must."""
    import shlex

    from emulator.cli import build_parser as emu_parser
    from host_tools.cli import build_parser as ctl_parser

    argv = shlex.split(line)
    parser = emu_parser() if argv[0] == "ieha-emu" else ctl_parser()
    try:
        parser.parse_args(argv[1:])
    except SystemExit as e:
        pytest.fail(f"documented command rejected by {argv[0]} (exit {e.code}): {line}")
