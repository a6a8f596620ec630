"""Boot a small QEMU guest with real SocketCAN (vcan) and run a pytest selection inside it.

Why: the kernel of our development and CI machines has no CAN support, so only a guest kernel can prove the
SocketCAN path. The guest is Debian's stock ``linux-image-amd64`` kernel booted under QEMU (TCG by default),
a tiny busybox initramfs, and the *host's own root file system* shared read-only over virtio-9p: the guest
runs the host's Python, the project's ``.venv`` and can-utils, unchanged. An overlay (tmpfs upper) makes the
guest's root writable without ever writing to the host. Results come back through a second, writable 9p share
of a host temporary directory; a host-side timeout always ends QEMU.

Everything is fetched from Debian's package registry with the ordinary clients (``apt-get install`` for the
host tools, ``apt-get download`` + ``dpkg -x`` for the kernel and busybox) and cached under a cache directory
keyed by kernel version, so a second run needs no network.

Usage (from the repository root)::

    .venv/bin/python -m tests.vm.harness                       # runs tests/vm/guest
    .venv/bin/python -m tests.vm.harness -- tests/vm/guest -k fd -x
    .venv/bin/python -m tests.vm.harness --prepare-only        # download + build the initramfs only
    .venv/bin/python -m tests.vm.harness --shell-cmd 'ip -d link show vcan1'

See docs/vm.md.
"""

from __future__ import annotations

import argparse
import dataclasses
import gzip
import hashlib
import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parents[2]
GUEST_TESTS = "tests/vm/guest"
#: The guest's pytest loads only these plugins (PYTEST_DISABLE_PLUGIN_AUTOLOAD): importing hypothesis and
#: xdist under TCG costs half a minute and no guest test uses them.
GUEST_PLUGINS = ("-p", "pytest_timeout", "-p", "host_tools.pytest_plugin")

#: Modules loaded by the initramfs, in dependency order after closure (computed from each module's .modinfo).
#: virtio + 9p mount the host root; overlay makes it writable in RAM; can/vcan give real SocketCAN.
BOOT_MODULES = (
    "virtio_pci",
    "9pnet_virtio",
    "9p",
    "overlay",
    "virtio_rng",
    "can",
    "can_raw",
    "can_dev",
    "vcan",
)
#: Host tools the guest uses through the shared root; package that provides each.
HOST_TOOLS = {
    "qemu-system-x86_64": "qemu-system-x86",
    "cpio": "cpio",
    "candump": "can-utils",
    "ip": "iproute2",
}
KERNEL_META_PACKAGE = "linux-image-amd64"
BUSYBOX_PACKAGE = "busybox-static"

MARK_STAGE1 = "IEHA-VM: initramfs up"
MARK_STAGE2 = "IEHA-VM: guest root up"
MARK_EXIT = "IEHA-VM: pytest exit="
MARK_PYTEST = "test session starts"  # pytest's first line: the guest's Python is up


class HarnessUnavailable(RuntimeError):
    """The harness cannot prepare on this machine (no root to install, no registry, no qemu...)."""


@dataclasses.dataclass(frozen=True)
class Assets:
    kernel_version: str
    vmlinuz: Path
    initramfs: Path
    busybox: Path
    qemu: str


@dataclasses.dataclass
class VMResult:
    returncode: int  # pytest's exit code inside the guest; -1 if the guest never reported one
    output: str  # pytest's output
    console: str  # the whole serial console
    accel: str
    wall_s: float
    timed_out: bool = False
    #: seconds after QEMU's start at which each console marker (MARK_*) first appeared
    marks: dict[str, float] = dataclasses.field(default_factory=dict)
    #: host-side cache preparation before the boot (``prepare_caches``), in seconds
    prep_s: float = 0.0


# --------------------------------------------------------------------------------------------- preparation


def default_cache_dir() -> Path:
    env = os.environ.get("IEHA_VM_CACHE")
    if env:
        return Path(env)
    if os.geteuid() == 0:
        return Path("/var/cache/ieha-vm")
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "ieha-vm"


def _log(msg: str) -> None:
    print(msg if msg.startswith("[ieha-vm]") else f"[ieha-vm] {msg}", file=sys.stderr, flush=True)


def _run(cmd: Sequence[str], **kw) -> subprocess.CompletedProcess:
    return subprocess.run(list(cmd), check=False, capture_output=True, text=True, **kw)


class _Apt:
    """The ordinary Debian client, with ``apt-get update`` run at most once, and only when needed."""

    def __init__(self) -> None:
        self.updated = False

    def _require(self) -> None:
        if shutil.which("apt-get") is None:
            raise HarnessUnavailable("apt-get not found: not a Debian-based machine")

    def update(self) -> None:
        if self.updated:
            return
        self._require()
        if os.geteuid() != 0:
            raise HarnessUnavailable("needs root to run apt-get update / install the VM's host packages")
        _log("apt-get update")
        r = _run(["apt-get", "update", "-q"], timeout=300)
        if r.returncode != 0:
            err = r.stderr.strip()[-500:]
            raise HarnessUnavailable(f"apt-get update failed (no package registry?): {err}")
        self.updated = True

    def install(self, packages: Sequence[str]) -> None:
        self.update()
        _log(f"apt-get install {' '.join(packages)}")
        env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
        cmd = ["apt-get", "install", "-y", "-q", "--no-install-recommends", *packages]
        r = _run(cmd, env=env, timeout=900)
        if r.returncode != 0:
            raise HarnessUnavailable(f"apt-get install {packages} failed: {r.stderr.strip()[-800:]}")

    def kernel_package(self) -> str:
        """The concrete kernel package that Debian's ``linux-image-amd64`` meta package depends on."""
        self._require()
        for attempt in range(2):
            r = _run(["apt-cache", "depends", KERNEL_META_PACKAGE])
            m = re.search(r"Depends:\s*(linux-image-[0-9][^\s]*-amd64)", r.stdout)
            if m:
                return m.group(1)
            if attempt == 0:
                self.update()
        why = f"{r.stdout.strip()} {r.stderr.strip()}"[:800]
        raise HarnessUnavailable(f"cannot resolve {KERNEL_META_PACKAGE}: {why}")

    def download(self, package: str, dest: Path) -> Path:
        dest.mkdir(parents=True, exist_ok=True)
        for attempt in range(2):
            # apt-get download writes into the cwd (its warning that _apt cannot write there is harmless)
            r = _run(["apt-get", "download", "-q", package], cwd=dest, timeout=600)
            debs = sorted(dest.glob(f"{package}_*.deb"))
            if r.returncode == 0 and debs:
                return debs[-1]
            if attempt == 0:
                self.update()
        raise HarnessUnavailable(f"apt-get download {package} failed: {r.stderr.strip()[-500:]}")


def _extract(deb: Path, dest: Path) -> None:
    tmp = dest.with_name(dest.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    r = _run(["dpkg-deb", "-x", str(deb), str(tmp)])
    if r.returncode != 0:
        raise HarnessUnavailable(f"dpkg -x {deb.name} failed: {r.stderr.strip()}")
    shutil.rmtree(dest, ignore_errors=True)
    tmp.rename(dest)


def _ensure_host_tools(apt: _Apt) -> None:
    missing = [pkg for tool, pkg in HOST_TOOLS.items() if shutil.which(tool) is None
               and not Path("/usr/sbin", tool).exists()]
    if not missing:
        return
    if os.geteuid() != 0:
        raise HarnessUnavailable(f"missing host packages {missing} and not root to install them")
    apt.install(sorted(set(missing)))
    still = [t for t in HOST_TOOLS if shutil.which(t) is None and not Path("/usr/sbin", t).exists()]
    if still:
        raise HarnessUnavailable(f"still missing after install: {still}")


def _cached_kernel(cache: Path) -> str | None:
    """Newest kernel already unpacked in the cache (lets the harness run with no registry)."""
    found = sorted(p.name.removeprefix("kernel-") for p in cache.glob("kernel-*")
                   if (p / ".complete").exists())
    return found[-1] if found else None


def _module_closure(moddir: Path, wanted: Sequence[str]) -> list[Path]:
    """Module files for ``wanted`` plus their dependencies, dependencies first (as ``depmod`` would order)."""
    by_name = {p.name.removesuffix(".ko").replace("-", "_"): p for p in moddir.rglob("*.ko")}
    builtin_file = moddir / "modules.builtin"
    builtin = set()
    if builtin_file.exists():
        builtin = {Path(line).name.removesuffix(".ko").replace("-", "_")
                   for line in builtin_file.read_text().split()}
    order: list[Path] = []
    seen: set[str] = set()

    def visit(name: str) -> None:
        name = name.replace("-", "_")
        if name in seen or name in builtin:
            return
        seen.add(name)
        if name not in by_name:
            raise HarnessUnavailable(f"kernel module {name} not found in {moddir}")
        info = by_name[name].read_bytes()
        m = re.search(rb"(?:^|\x00)depends=([^\x00]*)\x00", info)
        for dep in (m.group(1).decode().split(",") if m and m.group(1) else []):
            visit(dep)
        order.append(by_name[name])

    for w in wanted:
        visit(w)
    return order


INIT_SCRIPT = r"""#!/bin/busybox sh
# Stage 1 (initramfs): load virtio/9p/overlay/CAN modules, build a writable overlay over the host's read-only
# root, mount the results share, switch_root into the job script written by the host.
/bin/busybox mkdir -p /proc /sys /dev /lower /rw /newroot /sbin /usr/bin /usr/sbin
/bin/busybox --install -s
mount -t proc proc /proc
mount -t sysfs sys /sys
mount -t devtmpfs dev /dev
echo "@STAGE1@"
fail() { echo "IEHA-VM-ERROR: $*"; poweroff -f; }
for m in $(cat /modules.list); do insmod "/modules/$m" || echo "IEHA-VM-ERROR: insmod $m"; done
mount -t 9p -o trans=virtio,version=9p2000.L,ro,msize=262144,cache=loose hostroot /lower || fail "9p hostroot"
mount -t tmpfs -o size=70% tmpfs /rw || fail "tmpfs /rw"
mkdir -p /rw/upper /rw/work
mount -t overlay -o lowerdir=/lower,upperdir=/rw/upper,workdir=/rw/work overlay /newroot \
    || fail "overlay root"
# no separate tmpfs on /tmp: the overlay already keeps every write in RAM, and a clone or venv under the
# host's /tmp (CI may put one there) must stay visible
mkdir -p /newroot/tmp/ieha-vm
mount -t 9p -o trans=virtio,version=9p2000.L,msize=262144 results /newroot/tmp/ieha-vm || fail "9p results"
mount --move /proc /newroot/proc
mount --move /sys /newroot/sys
mount --move /dev /newroot/dev
exec switch_root /newroot /bin/sh /tmp/ieha-vm/job.sh
""".replace("@STAGE1@", MARK_STAGE1)


def _build_initramfs(kdir: Path, kver: str, busybox: Path, out: Path) -> None:
    moddir = kdir / "lib" / "modules" / kver
    modules = _module_closure(moddir, BOOT_MODULES)
    with tempfile.TemporaryDirectory(prefix="ieha-initramfs-") as td:
        root = Path(td)
        (root / "bin").mkdir()
        (root / "modules").mkdir()
        shutil.copy2(busybox, root / "bin" / "busybox")
        (root / "bin" / "sh").symlink_to("busybox")
        for m in modules:
            shutil.copy2(m, root / "modules" / m.name)
        (root / "modules.list").write_text("\n".join(m.name for m in modules) + "\n")
        init = root / "init"
        init.write_text(INIT_SCRIPT)
        init.chmod(0o755)
        files = sorted(str(p.relative_to(root)) for p in root.rglob("*"))
        r = subprocess.run(["cpio", "-o", "-H", "newc", "--quiet", "-R", "0:0"], cwd=root,
                           input="\n".join(files).encode(), capture_output=True, check=False)
        if r.returncode != 0:
            raise HarnessUnavailable(f"cpio failed: {r.stderr.decode().strip()}")
    tmp = out.with_suffix(".partial")
    tmp.write_bytes(gzip.compress(r.stdout, compresslevel=6))
    tmp.rename(out)
    _log(f"built {out.name}: {len(modules)} modules ({', '.join(m.stem for m in modules)})")


def prepare(cache_dir: Path | None = None) -> Assets:
    """Install/download what is missing, build the initramfs once per (kernel, busybox, init script)."""
    if sys.platform != "linux":
        raise HarnessUnavailable("the VM harness runs on Linux only")
    cache = cache_dir or default_cache_dir()
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise HarnessUnavailable(f"cache dir {cache} not writable: {e}") from e
    apt = _Apt()
    _ensure_host_tools(apt)

    # The kernel: resolve the current one from the registry; fall back to the cached one when offline.
    try:
        kpkg = os.environ.get("IEHA_VM_KERNEL_PKG") or apt.kernel_package()
        kver = kpkg.removeprefix("linux-image-")
    except HarnessUnavailable:
        kver = _cached_kernel(cache)
        if kver is None:
            raise
        kpkg = f"linux-image-{kver}"
    kdir = cache / f"kernel-{kver}"
    if not (kdir / ".complete").exists():
        _log(f"fetching kernel {kpkg}")
        _extract(apt.download(kpkg, cache / "debs"), kdir)
        (kdir / ".complete").write_text(kpkg + "\n")
    vmlinuz = kdir / "boot" / f"vmlinuz-{kver}"
    if not vmlinuz.exists():
        raise HarnessUnavailable(f"{vmlinuz} missing in {kpkg}")

    bdir = cache / "busybox"
    busybox = bdir / "bin" / "busybox"
    if not busybox.exists():
        _log(f"fetching {BUSYBOX_PACKAGE}")
        _extract(apt.download(BUSYBOX_PACKAGE, cache / "debs"), bdir)
    if not busybox.exists():
        raise HarnessUnavailable(f"{busybox} missing after unpacking {BUSYBOX_PACKAGE}")

    key = hashlib.sha256(INIT_SCRIPT.encode() + repr(BOOT_MODULES).encode() + busybox.read_bytes())
    key = key.hexdigest()
    initramfs = cache / f"initramfs-{kver}-{key[:12]}.cpio.gz"
    if not initramfs.exists():
        _build_initramfs(kdir, kver, busybox, initramfs)
    qemu = shutil.which("qemu-system-x86_64")
    assert qemu is not None  # _ensure_host_tools checked it
    return Assets(kver, vmlinuz, initramfs, busybox, qemu)


# ------------------------------------------------------------------------------------------ compiled caches

#: The project's source trees byte-compiled on the host before the boot (the guest never writes .pyc).
PYC_TREES = ("dbc", "emulator", "firmware_model", "host_tools", "tests")
#: numba keys cached machine code on the CPU name: one name for host and guest, whatever QEMU reports.
NUMBA_CPU = "generic"


def numba_cache_dir(cache: Path) -> Path:
    """One numba cache per checkout (numba's cache index is keyed on the source path and its stamp)."""
    key = hashlib.sha256(f"{REPO_ROOT}|{sys.version}".encode()).hexdigest()[:12]
    return cache / f"numba-{key}"


def prepare_caches(cache: Path, python: str = sys.executable,
                   log: Callable[[str], None] = _log) -> tuple[dict[str, str], float]:
    """Byte-compile the project and compile (or validate) the model's numba kernels on the host, into a
    cache the guest reads through its read-only root share: a guest process then loads machine code
    instead of compiling it under TCG (minutes). Returns the guest's extra environment and the seconds spent.
    Failures are not fatal (the guest then compiles for itself, slowly) but are logged."""
    t0 = time.monotonic()
    trees = [t for t in PYC_TREES if (REPO_ROOT / t).is_dir()]
    r = _run([python, "-m", "compileall", "-q", "-j", "0", *trees], cwd=REPO_ROOT, timeout=600)
    if r.returncode != 0:
        log(f"compileall failed (the guest compiles what it imports): {r.stdout[-300:]}{r.stderr[-300:]}")
    ndir = numba_cache_dir(cache)
    ndir.mkdir(parents=True, exist_ok=True)
    (ndir / "repo").write_text(f"{REPO_ROOT}\n")
    env = {"NUMBA_CACHE_DIR": str(ndir), "NUMBA_CPU_NAME": NUMBA_CPU}
    r = _run([python, "-m", "tests.vm.warm"], cwd=REPO_ROOT, env={**os.environ, **env}, timeout=900)
    if r.returncode != 0:
        log(f"[ieha-vm] warming the numba cache failed: {r.stderr.strip()[-800:]}")
    else:
        log(f"[ieha-vm] host caches ready in {time.monotonic() - t0:.1f} s: {r.stdout.strip()}")
    for old in cache.glob("numba-*"):  # caches of checkouts that are gone (CI's fresh clones)
        repo = old / "repo"
        if old != ndir and (not repo.exists() or not Path(repo.read_text().strip()).is_dir()):
            shutil.rmtree(old, ignore_errors=True)
    return env, time.monotonic() - t0


# --------------------------------------------------------------------------------------------- running


def _job_script(command: str, env: dict[str, str]) -> str:
    exports = "\n".join(f"export {k}={shlex.quote(v)}" for k, v in env.items())
    return f"""# Stage 2, run by the host's /bin/sh (guest root = host root under a tmpfs overlay).
# Written by tests/vm/harness.py for one run.
BB=/tmp/ieha-vm/busybox
R=/tmp/ieha-vm
export PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin
{exports}
echo "{MARK_STAGE2}: $(uname -r)"
mkdir -p "$HOME" /run /var/tmp
IP=$(command -v ip) || IP="$BB ip"
$IP link set up lo
$IP link add dev vcan0 type vcan && $IP link set up vcan0 || echo "IEHA-VM-ERROR: vcan0"
$IP link add dev vcan1 type vcan && $IP link set vcan1 mtu 72 && $IP link set up vcan1 \\
    || echo "IEHA-VM-ERROR: vcan1 (CAN FD)"
cd {shlex.quote(str(REPO_ROOT))}
: > $R/output.txt
$BB tail -f $R/output.txt > /dev/console 2>&1 &
TAIL=$!
# to a file, not a pipe: a background process the command leaves behind must not hold the job open
( {command} ) > $R/output.txt 2>&1 < /dev/null
echo $? > $R/rc
sleep 1
kill $TAIL 2>/dev/null
echo "{MARK_EXIT}$(cat $R/rc 2>/dev/null || echo missing)"
sync
$BB umount $R 2>/dev/null
$BB poweroff -f
"""


def _qemu_cmd(assets: Assets, results: Path, accel: str, console: Path, memory_mb: int,
              smp: int) -> list[str]:
    append = "console=ttyS0 panic=-1 quiet loglevel=4 rdinit=/init"
    cmd = [
        assets.qemu, "-nodefaults", "-no-user-config", "-no-reboot",
        "-machine", "q35", "-m", str(memory_mb), "-smp", str(smp),
        "-display", "none", "-monitor", "none", "-nic", "none",
        "-serial", f"file:{console}",
        "-kernel", str(assets.vmlinuz), "-initrd", str(assets.initramfs), "-append", append,
        "-virtfs", "local,path=/,mount_tag=hostroot,security_model=none,readonly=on,multidevs=remap",
        "-virtfs", f"local,path={results},mount_tag=results,security_model=none,multidevs=remap",
        "-device", "virtio-rng-pci",
    ]
    if accel == "kvm":
        cmd += ["-accel", "kvm", "-cpu", "host"]
    else:
        cmd += ["-accel", "tcg,thread=multi", "-cpu", os.environ.get("IEHA_VM_CPU", "max")]
    return cmd


def _kvm_usable() -> bool:
    return os.access("/dev/kvm", os.R_OK | os.W_OK)


def _boot(assets: Assets, command: str, env: dict[str, str], accel: str, timeout: float,
          stage_timeout: float | None, memory_mb: int, smp: int,
          sink: Callable[[str], None] | None) -> VMResult:
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="ieha-vm-") as td:
        results = Path(td) / "share"
        results.mkdir()
        shutil.copy2(assets.busybox, results / "busybox")
        (results / "job.sh").write_text(_job_script(command, env))
        console = Path(td) / "console.log"
        console.touch()
        proc = subprocess.Popen(_qemu_cmd(assets, results, accel, console, memory_mb, smp),
                                stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        pos, text, timed_out = 0, "", False
        marks: dict[str, float] = {}
        try:
            while True:
                done = proc.poll() is not None
                with console.open("rb") as f:
                    f.seek(pos)
                    chunk = f.read().decode(errors="replace")
                pos += len(chunk.encode(errors="replace"))
                if chunk:
                    text += chunk
                    for mark in (MARK_STAGE1, MARK_STAGE2, MARK_PYTEST, MARK_EXIT):
                        if mark not in marks and mark in text:
                            marks[mark] = time.monotonic() - t0
                    if sink:
                        sink(chunk)
                if done:
                    break
                elapsed = time.monotonic() - t0
                if stage_timeout is not None and MARK_STAGE2 not in text and elapsed > stage_timeout:
                    timed_out = True
                    break
                if elapsed > timeout:
                    timed_out = True
                    break
                time.sleep(0.2)
        finally:
            if proc.poll() is None:
                proc.kill()
            qemu_out = proc.communicate(timeout=30)[0].decode(errors="replace")
        if qemu_out.strip():
            text += "\n[qemu] " + qemu_out
        rc_file = results / "rc"
        rc = int(rc_file.read_text().strip()) if rc_file.exists() and rc_file.read_text().strip() else -1
        out_file = results / "output.txt"
        output = out_file.read_text(errors="replace") if out_file.exists() else ""
    return VMResult(rc, output, text, accel, time.monotonic() - t0, timed_out, marks)


def guest_env() -> dict[str, str]:
    """Environment of the guest's job: the host venv first on PATH, writable caches in the guest's tmpfs."""
    venv_bin = str(Path(sys.executable).parent)
    env = {
        "PATH": f"{venv_bin}:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin",
        "HOME": "/tmp/home",
        "IEHA_VM_GUEST": "1",
        "PYTEST_DISABLE_PLUGIN_AUTOLOAD": "1",
        "PYTHONDONTWRITEBYTECODE": "1",
        "PYTHONUNBUFFERED": "1",
        "NUMBA_CACHE_DIR": "/tmp/numba-cache",  # prepare_caches points it at the host-prepared cache
        "NUMBA_CPU_NAME": NUMBA_CPU,
        "OPENBLAS_NUM_THREADS": "1",  # no BLAS thread pool in a process the guest tests fork (zygote.py)
        "MPLBACKEND": "Agg",
        "LANG": "C.UTF-8",
    }
    for k in ("CI", "OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "IEHA_VM_FORK", "IEHA_VM_HOLD_AT"):
        if k in os.environ:
            env[k] = os.environ[k]
    return env


def run(pytest_args: Sequence[str] = (GUEST_TESTS,), *, shell_cmd: str | None = None,
        accel: str | None = None, timeout: float = 900.0, kvm_probe_s: float = 20.0,
        memory_mb: int = 2048, smp: int = 2, cache_dir: Path | None = None,
        sink: Callable[[str], None] | None = None, assets: Assets | None = None,
        log: Callable[[str], None] = _log) -> VMResult:
    """Boot once, run ``pytest <pytest_args>`` (or ``shell_cmd``) in the guest on real vcan0/vcan1, power off.

    ``accel``: ``tcg`` (default, known to work here), ``kvm``, or ``auto`` (KVM if /dev/kvm is usable and the
    guest reaches its root within ``kvm_probe_s``; else TCG). Env ``IEHA_VM_ACCEL`` sets the default.
    ``sink`` gets the serial console as it comes, ``log`` the harness's own progress lines.
    """
    assets = assets or prepare(cache_dir)
    accel = accel or os.environ.get("IEHA_VM_ACCEL", "tcg")
    if accel not in ("tcg", "kvm", "auto"):
        raise ValueError(f"accel must be tcg, kvm or auto, not {accel!r}")
    python = shlex.quote(sys.executable)
    command = shell_cmd or " ".join(
        [python, "-m", "pytest", "-p", "no:cacheprovider", *GUEST_PLUGINS,
         "--basetemp=/tmp/pytest-tmp", *map(shlex.quote, pytest_args)])
    env = guest_env()
    log("[ieha-vm] preparing the compiled caches on the host (.pyc, numba kernels)")
    extra, prep_s = prepare_caches(cache_dir or default_cache_dir(), log=log)
    env.update(extra)
    res = _run_accel(assets, command, env, accel, timeout, kvm_probe_s, memory_mb, smp, sink)
    res.prep_s = prep_s
    return res


def _run_accel(assets: Assets, command: str, env: dict[str, str], accel: str, timeout: float,
               kvm_probe_s: float, memory_mb: int, smp: int,
               sink: Callable[[str], None] | None) -> VMResult:
    if accel in ("auto", "kvm") and _kvm_usable():
        res = _boot(assets, command, env, "kvm", timeout, kvm_probe_s, memory_mb, smp, sink)
        if accel == "kvm" or not (res.timed_out and MARK_STAGE2 not in res.console):
            return res
        _log(f"KVM guest did not reach its root in {kvm_probe_s:.0f} s: falling back to TCG")
    elif accel == "kvm":
        raise HarnessUnavailable("/dev/kvm is not usable")
    return _boot(assets, command, env, "tcg", timeout, None, memory_mb, smp, sink)


def summary_line(output: str) -> str:
    """pytest's closing line (``== 5 passed, 1 skipped in 12.3s ==``), or '' if there is none."""
    pat = re.compile(r"^=+ .*\b(passed|failed|error|skipped|no tests)")
    lines = [ln for ln in output.splitlines() if pat.match(ln)]
    return lines[-1].strip("= ") if lines else ""


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.vm.harness", description=__doc__.split("\n\n")[0])
    ap.add_argument("--accel", choices=("tcg", "kvm", "auto"), default=None,
                    help="QEMU accelerator (default: env IEHA_VM_ACCEL or tcg)")
    ap.add_argument("--timeout", type=float, default=900.0, help="host-side limit in seconds; QEMU is killed")
    ap.add_argument("--cache-dir", type=Path, default=None, help=f"default: {default_cache_dir()}")
    ap.add_argument("--memory", type=int, default=2048, help="guest memory in MiB")
    ap.add_argument("--smp", type=int, default=2, help="guest CPUs")
    ap.add_argument("--prepare-only", action="store_true", help="install/download/build, do not boot")
    ap.add_argument("--shell-cmd", default=None, help="run this shell command in the guest instead of pytest")
    ap.add_argument("--quiet", action="store_true", help="do not stream the guest console")
    ap.add_argument("pytest_args", nargs="*", help=f"after '--': pytest arguments (default: {GUEST_TESTS})")
    args = ap.parse_args(argv)
    try:
        assets = prepare(args.cache_dir)
    except HarnessUnavailable as e:
        print(f"VM harness unavailable: {e}", file=sys.stderr)
        return 3
    if args.prepare_only:
        print(f"kernel {assets.kernel_version}\n{assets.vmlinuz}\n{assets.initramfs}")
        return 0
    sink = None if args.quiet else (lambda s: (sys.stdout.write(s), sys.stdout.flush()))
    res = run(args.pytest_args or [GUEST_TESTS], shell_cmd=args.shell_cmd, accel=args.accel,
              timeout=args.timeout, memory_mb=args.memory, smp=args.smp, sink=sink, assets=assets)
    if args.quiet:
        sys.stdout.write(res.output)
    state = "TIMED OUT" if res.timed_out else f"exit {res.returncode}"
    print(f"\n[ieha-vm] guest {state} ({res.accel}, kernel {assets.kernel_version}, {res.wall_s:.1f} s wall)")
    if res.timed_out:
        return 124
    return res.returncode if res.returncode >= 0 else 1


if __name__ == "__main__":
    sys.exit(main())
