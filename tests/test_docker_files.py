"""What can be checked of docker/ and scripts/setup-vcan.sh without a Docker engine (none runs here).

The compose file parses and names existing paths; every COPY source of the Dockerfile exists and is not
filtered out by its .dockerignore; the image installs every package pyproject declares, as a non-root user;
each service's command is accepted by the project's own CLI parser; the setup script is valid bash.
"""

from __future__ import annotations

import fnmatch
import re
import shlex
import subprocess
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCKER = ROOT / "docker"
COMPOSE = DOCKER / "compose.yaml"
DOCKERFILE = DOCKER / "Dockerfile"
SETUP_VCAN = ROOT / "scripts" / "setup-vcan.sh"


def _compose() -> dict:
    yaml = pytest.importorskip("yaml", reason="PyYAML is needed to parse docker/compose.yaml")
    return yaml.safe_load(COMPOSE.read_text())


def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    text = re.sub(r"\\\n", " ", DOCKERFILE.read_text())
    out = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_compose_parses_with_both_services_on_host_network() -> None:
    doc = _compose()
    services = doc["services"]
    assert {"emulator", "controller"} <= set(services)
    for name, svc in services.items():
        assert svc.get("network_mode") == "host", f"{name}: SocketCAN lives in the host's network namespace"
        assert svc.get("image") or svc.get("build"), name
        assert isinstance(svc["command"], list) and svc["command"], name
    assert "emulator" in services["controller"].get("depends_on", [])


def test_compose_build_paths_exist() -> None:
    builds = [s["build"] for s in _compose()["services"].values() if "build" in s]
    assert builds, "one service must build the image"
    for b in builds:
        context = (COMPOSE.parent / b["context"]).resolve()
        assert context == ROOT, context
        assert (context / b["dockerfile"]).resolve() == DOCKERFILE.resolve()
    images = {s.get("image") for s in _compose()["services"].values()}
    assert len(images) == 1, f"both services run the one image built here: {images}"


def _copy_sources() -> list[str]:
    srcs = []
    for word, rest in _instructions():
        if word in ("COPY", "ADD"):
            parts = [p for p in shlex.split(rest) if not p.startswith("--")]
            srcs += parts[:-1]
    return srcs


def _ignored(path: str, patterns: list[str]) -> bool:
    """Docker's rule: the last matching pattern wins; '!' re-includes."""
    ignored = False
    for pat in patterns:
        neg = pat.startswith("!")
        pat = pat.lstrip("!").rstrip("/")
        if fnmatch.fnmatch(path, pat) or fnmatch.fnmatch(path, pat.removesuffix("/**")) or pat == "**":
            ignored = not neg
    return ignored


def test_dockerfile_copy_sources_exist_and_are_not_ignored() -> None:
    srcs = _copy_sources()
    assert srcs
    patterns = [ln.strip() for ln in (DOCKER / "Dockerfile.dockerignore").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    for src in srcs:
        assert (ROOT / src).exists(), f"COPY source {src} missing in the build context"
        assert not _ignored(src, patterns), f"COPY source {src} is excluded by Dockerfile.dockerignore"
        for f in (ROOT / src).rglob("*.py") if (ROOT / src).is_dir() else []:
            rel = str(f.relative_to(ROOT))
            assert not _ignored(rel, patterns), f"{rel} would be missing from the image"


def test_image_installs_every_declared_package() -> None:
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    include = pyproject["tool"]["setuptools"]["packages"]["find"]["include"]
    top = {p.rstrip("*") for p in include}
    copied = {Path(s).parts[0] for s in _copy_sources()}
    assert top <= copied, f"packages not copied into the image: {top - copied}"
    assert "pyproject.toml" in copied and "README.md" in copied  # the build backend reads both


def test_dockerfile_slim_python_base_and_non_root_user() -> None:
    ins = _instructions()
    base = next(rest for word, rest in ins if word == "FROM")
    m = re.match(r"python:(\d+)\.(\d+)-slim", base)
    assert m and (int(m[1]), int(m[2])) >= (3, 11), base
    words = [w for w, _ in ins]
    users = [rest for w, rest in ins if w == "USER"]
    assert users and users[-1] not in ("root", "0"), users
    last_run_as_root = max(i for i, w in enumerate(words) if w == "RUN" and "pip install" in ins[i][1])
    assert words.index("USER") > last_run_as_root, "install as root, then drop to the user"


def _parser(prog: str):
    module = {"ieha-emu": "emulator.cli", "ieha-ctl": "host_tools.cli"}[prog]
    return pytest.importorskip(module).build_parser()


@pytest.mark.parametrize("service", ["emulator", "controller"])
def test_service_commands_are_accepted_by_the_cli(service: str) -> None:
    cmd = _compose()["services"][service]["command"]
    assert cmd[0] in ("ieha-emu", "ieha-ctl")
    try:
        args = _parser(cmd[0]).parse_args(cmd[1:])
    except SystemExit as e:
        pytest.fail(f"{service}: {' '.join(cmd)} rejected by {cmd[0]}'s parser (exit {e.code})")
    for spec in getattr(args, "trajectory", None) or []:  # checked only at run time by ieha-ctl
        pytest.importorskip("host_tools.trajectories").parse(spec, args.duration)


def test_setup_vcan_script_is_valid_bash_and_explains_itself() -> None:
    assert SETUP_VCAN.stat().st_mode & 0o111, "setup-vcan.sh must be executable"
    r = subprocess.run(["bash", "-n", str(SETUP_VCAN)], capture_output=True, text=True, check=False)
    assert r.returncode == 0, r.stderr
    r = subprocess.run([str(SETUP_VCAN), "--help"], capture_output=True, text=True, check=False, timeout=30)
    assert r.returncode == 0 and "--fd" in r.stdout, r.stdout + r.stderr
    r = subprocess.run([str(SETUP_VCAN), "--no-such-option"], capture_output=True, text=True, check=False,
                       timeout=30)
    assert r.returncode == 2 and "unknown option" in r.stderr
    r = subprocess.run([str(SETUP_VCAN), "not a name"], capture_output=True, text=True, check=False,
                       timeout=30)
    assert r.returncode == 1 and "invalid interface name" in r.stderr


def test_compose_services_can_write_a_fresh_out_owned_by_the_user() -> None:
    """./out is a bind mount owned by whoever made it: the services run as ${IEHA_UID} (documented as
    $(id -u)), and HOME and the caches are in /tmp, writable for any uid."""
    for name, svc in _compose()["services"].items():
        assert svc.get("user", "").startswith("${IEHA_UID"), name
        env = svc.get("environment", {})
        for k in ("HOME", "NUMBA_CACHE_DIR", "MPLCONFIGDIR"):
            assert str(env.get(k, "")).startswith("/tmp"), (name, k)
    assert "IEHA_UID=$(id -u)" in (DOCKER / "README.md").read_text()
