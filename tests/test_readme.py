"""The README's commands stay true: the two set-up commands match ./dev and .ci/run, and every ``ieha-emu`` /
``ieha-ctl`` command line in its shell blocks is accepted by the real argument parser (options and
trajectory specs that drifted away from the code fail here, before a newcomer copies them)."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from emulator.cli import build_parser as emu_parser
from host_tools.cli import build_parser as ctl_parser
from host_tools.trajectories import parse as parse_trajectory

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _shell_lines() -> list[str]:
    lines: list[str] = []
    for block in re.findall(r"```bash\n(.*?)```", README, flags=re.S):
        for raw in block.splitlines():
            line = raw.split(" #", 1)[0].strip()
            for part in re.split(r";|&&|(?<!\S)&(?!\S)", line):
                part = re.split(r"\s[>|]", part)[0]  # a redirection or pipe is the shell's, not ours
                part = part.strip().rstrip("&").strip()
                if part.startswith(("ieha-emu ", "ieha-ctl ")) and "…" not in part:
                    lines.append(part)
    return lines


COMMANDS = _shell_lines()


def test_the_two_commands_are_near_the_top_and_ci_runs_the_test_one():
    head = README[: README.index("## Contents")]
    assert "./dev demo" in head and "./dev test" in head
    ci = [ln.strip() for ln in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert "./dev test" in ci
    dev = (ROOT / "dev").read_text()
    assert "demo) exec ieha-emu demo" in dev and "test) exec python -m pytest" in dev


def test_readme_has_commands_to_check():
    assert len(COMMANDS) >= 20
    assert any(c.startswith("ieha-emu run") for c in COMMANDS)
    assert {c.split()[1] for c in COMMANDS if c.startswith("ieha-ctl")} >= {
        "track",
        "record",
        "replay",
        "verify",
        "jitter",
        "identify",
    }


@pytest.mark.parametrize("line", COMMANDS)
def test_readme_command_parses(line):
    argv = shlex.split(line)
    parser = emu_parser() if argv[0] == "ieha-emu" else ctl_parser()
    try:
        args = parser.parse_args(argv[1:])
    except SystemExit as e:  # argparse's way of saying no
        pytest.fail(f"README command rejected by {argv[0]} (exit {e.code}): {line}")
    for spec in getattr(args, "trajectory", None) or []:
        parse_trajectory(spec.split("=", 1)[-1] if re.match(r"^\d+=", spec) else spec)
