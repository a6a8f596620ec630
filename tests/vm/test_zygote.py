"""Host-side checks of the VM stage's helpers: a CLI forked by the guest's zygote behaves as its script does,
and the progress sink picks the guest's milestones and test results out of the console stream."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

HERE = Path(__file__).parent
ROOT = HERE.parents[1]

# Run in a fresh single-threaded interpreter (an xdist worker has threads: no place to fork from).
SCRIPT = textwrap.dedent("""
    import importlib.util, json, signal, sys, time
    from pathlib import Path
    spec = importlib.util.spec_from_file_location("z", sys.argv[1])
    z = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(z)
    d = Path(sys.argv[2])
    out = {}

    def fork(name, cmd, stdin="/dev/null"):
        with open(stdin, "rb") as i, open(d / f"{name}.out", "wb") as o, open(d / f"{name}.err", "wb") as e:
            assert z.forkable(cmd), cmd
            return z.Forked(cmd, i.fileno(), o.fileno(), e.fileno(), d)

    def result(name, p):
        out[name] = [p.wait(120), (d / f"{name}.out").read_text(), (d / f"{name}.err").read_text()]

    result("bad", fork("bad", ["ieha-ctl", "no-such-command"]))
    result("json", fork("json", ["python", "-m", "json.tool"], stdin=str(d / "in.json")))
    rec = fork("rec", ["ieha-ctl", "record", "-i", "virtual", "-c", "zyg", "-o", str(d / "r.log")])
    t_end = time.monotonic() + 120
    while "recording to" not in (d / "rec.err").read_text() and time.monotonic() < t_end:
        time.sleep(0.1)
    rec.send_signal(signal.SIGINT)
    result("rec", rec)
    print(json.dumps(out))
""")


def test_forked_cli_matches_its_script(tmp_path: Path) -> None:
    (tmp_path / "in.json").write_text('{"b": [1, 2], "a": null}')
    r = subprocess.run([sys.executable, "-c", SCRIPT, str(HERE / "guest" / "zygote.py"), str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=600, check=False)
    assert r.returncode == 0, r.stderr[-3000:]
    forked = json.loads(r.stdout.strip().splitlines()[-1])
    bin_dir = Path(sys.executable).parent
    real_bad = subprocess.run([str(bin_dir / "ieha-ctl"), "no-such-command"], capture_output=True, text=True,
                              timeout=300, check=False)
    assert forked["bad"] == [real_bad.returncode, real_bad.stdout, real_bad.stderr]
    assert forked["bad"][0] == 2 and "Traceback" not in forked["bad"][2]
    real_json = subprocess.run([sys.executable, "-m", "json.tool"], input='{"b": [1, 2], "a": null}',
                               capture_output=True, text=True, timeout=300, check=False)
    assert forked["json"] == [0, real_json.stdout, ""]
    # SIGINT reaches the CLI's own handler, as in a fresh process: the recording ends cleanly
    rc, _, err = forked["rec"]
    assert rc == 0 and "Traceback" not in err, err


def _load_test_vm():
    import importlib.util

    spec = importlib.util.spec_from_file_location("ieha_vm_test_vm", HERE / "test_vm.py")
    assert spec and spec.loader
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_progress_shows_milestones_and_test_results(monkeypatch: pytest.MonkeyPatch) -> None:
    prog = _load_test_vm().Progress(None)
    said: list[str] = []
    monkeypatch.setattr(prog, "say", said.append)
    stream = ("noise\r\nIEHA-VM: guest root up: 6.1\r\n===== test session starts =====\r\n"
              "collecting ... collected 2 items\r\ntests/vm/guest/test_a.py::test_one ",
              "PASSED [ 50%]\r\ntests/vm/guest/test_a.py::test_two FAILED [100%]\r\n",
              "1.0s call tests/vm/guest/test_a.py::test_one\r\n===== 1 failed, 1 passed in 3.2s =====\r\n")
    for chunk in stream:
        prog(chunk)
    assert said == [
        "IEHA-VM: guest root up: 6.1",
        "===== test session starts =====",
        "collecting ... collected 2 items",
        "running tests/vm/guest/test_a.py::test_one",
        "tests/vm/guest/test_a.py::test_one PASSED [ 50%]",
        "tests/vm/guest/test_a.py::test_two FAILED [100%]",
        "===== 1 failed, 1 passed in 3.2s =====",
    ]
