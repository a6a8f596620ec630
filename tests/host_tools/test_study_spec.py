"""Study files: parsing, the runs they expand to, and one-line errors naming the file and the key."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import pytest

from host_tools.cli import main
from host_tools.study.spec import StudyError, from_dict, load

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "jitter_study.toml"


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def test_example_study_parses_into_point_times_seed_runs():
    s = load(EXAMPLE)
    runs = s.runs()
    assert s.axis_keys == ["jitter.std_us"]
    assert len(runs) == len(s.axes[0].values) * len(s.seeds) == 40
    assert len({r["run_id"] for r in runs}) == len(runs)
    r = runs[6]  # point 1, seed 1
    assert (r["point"], r["seed"], r["axes"]) == (1, 1, {"jitter.std_us": 500.0})
    (fault,) = r["faults"]
    assert fault == {"type": "tx_jitter", "distribution": "normal", "mean_us": 0, "std_us": 500.0}
    assert r["controller"]["timing"]["latency_us"] == 50
    assert r["controller"]["timing"]["rate_hz"] == 1000.0  # the device rate by default


def test_run_id_depends_on_what_the_run_does_not_on_its_place():
    d = {"seeds": 2, "axis": [{"key": "drop_feedback.probability", "values": [0.0, 0.1]}]}
    a = {r["run_id"] for r in from_dict(d).runs()}
    d2 = {"seeds": 2, "axis": [{"key": "drop_feedback.probability", "values": [0.1, 0.0, 0.2]}]}
    b = {r["run_id"] for r in from_dict(d2).runs()}
    assert a < b  # reordered and extended: the old runs are recognised (resume)
    d3 = {**d, "duration_s": 1.5}
    assert not a & {r["run_id"] for r in from_dict(d3).runs()}


def test_ranges_grid_product_and_axis_namespaces():
    s = from_dict({
        "controller": {"kp": 20.0},
        "axis": [
            {"key": "controller.latency_us", "range": {"start": 0, "stop": 1000, "step": 250}},
            {"key": "plant.m", "range": {"start": 1, "stop": 100, "num": 3, "scale": "log"}},
            {"key": "firmware.watchdog_timeout", "values": [0.02]},
            {"key": "controller.kp", "values": [10, 40]},
        ],
    })  # fmt: skip
    assert s.axes[0].values == [0.0, 250.0, 500.0, 750.0, 1000.0]
    assert s.axes[1].values == pytest.approx([1.0, 10.0, 100.0])
    runs = s.runs()
    assert len(runs) == 5 * 3 * 1 * 2
    last = runs[-1]
    assert last["controller"]["timing"]["latency_us"] == 1000.0
    assert last["plant"] == {"m": pytest.approx(100.0)}
    assert last["firmware"] == {"watchdog_timeout": 0.02}
    assert last["controller"]["params"] == {"kp": 40}


def test_latin_hypercube_fills_each_range_once_per_stratum():
    d = {
        "design": {"type": "lhs", "samples": 20, "seed": 3},
        "axis": [
            {"key": "tx_jitter.std_us", "range": {"start": 10, "stop": 1000, "scale": "log"}},
            {"key": "controller.period_jitter_us", "range": {"start": 0, "stop": 200}},
        ],
    }
    s = from_dict(d)
    pts = s.points()
    assert len(pts) == 20
    u = sorted(math.log(p["tx_jitter.std_us"] / 10) / math.log(100) for p in pts)
    assert all(i / 20 <= x < (i + 1) / 20 for i, x in enumerate(u))  # one sample per twentieth
    assert all(0 <= p["controller.period_jitter_us"] < 200 for p in pts)
    assert from_dict(d).points() == pts  # the design's own seed fixes it
    assert from_dict({**d, "design": {**d["design"], "seed": 4}}).points() != pts
    # a swept jitter std means normal jitter even without a [[fault]] table
    assert s.runs()[0]["faults"][0]["distribution"] == "normal"


@pytest.mark.parametrize(
    ("body", "key", "words"),
    [
        ('[[axis]]\nkey = "tx_jiter.std_us"\nvalues = [1]', "axis (tx_jiter.std_us)", "unknown axis"),
        ('[[axis]]\nkey = "tx_jitter.sdt_us"\nvalues = [1]', "axis (tx_jitter.sdt_us)", "no field 'sdt_us'"),
        ('[[axis]]\nkey = "plant.mass"\nvalues = [1]', "axis (plant.mass)", "not a plant parameter"),
        ('[[axis]]\nkey = "controller.kq"\nvalues = [1]', "axis (controller.kq)", "PID's gains"),
        ('[[axis]]\nkey = "plant.m"\nrange = {start = 1, stop = 2, num = 0}', "range.num", ">= 1"),
        ('[[axis]]\nkey = "plant.m"\nrange = {start = 0, stop = 2, num = 3, scale = "log"}', "range",
         "log scale"),
        ('[[axis]]\nkey = "plant.m"\nrange = {start = 5, stop = 2, step = 1}', "range", "stop 2 < start 5"),
        ('[[axis]]\nkey = "plant.m"\nvalues = []', "values", "non-empty"),
        ('[[axis]]\nkey = "plant.m"\nvalues = [1, 2]\nrange = {start = 1, stop = 2, num = 2}', "axis[0]",
         "not both"),
        ('[[axis]]\nkey = "tx_jitter.std_us"\nvalues = [0, -5]', "fault[0]", "std_us must be in"),
        ('[[axis]]\nkey = "plant.m"\nvalues = [8, -1]', "plant", "'m': must be > 0"),
        ('[[axis]]\nkey = "controller.latency_us"\nvalues = [-1]', "controller.latency_us", ">= 0"),
        ("durations = 2", "durations", "unknown key"),
        ('trajectory = "sine:0.003"', "trajectory", "sine"),
        ('[controller]\ntype = "python"\ncallable = "no_such_module_xyz:make"', "controller.callable",
         "No module named 'no_such_module_xyz'"),
        ('[cliff]\nmetric = "rms"\nratio = 2', "cliff.metric", "unknown metric"),
        ('[design]\ntype = "lhs"\nsamples = 4\n[[axis]]\nkey = "plant.m"\nvalues = [1]', "values",
         "Latin hypercube"),
    ],
)
def test_bad_study_is_one_line_naming_file_and_key(tmp_path, body, key, words):
    p = write(tmp_path, body + "\n")
    with pytest.raises(StudyError) as ei:
        load(p)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{p}: ")
    assert key in msg and words in msg, msg


def test_cli_bad_study_exits_2_with_one_line_before_anything_runs(tmp_path, capsys):
    p = write(tmp_path, '[[axis]]\nkey = "delay_feedback.delay_uss"\nvalues = [100]\n')
    out = tmp_path / "out"
    assert main(["study", str(p), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0
    assert err.startswith("ieha-ctl study: error: ") and str(p) in err and "delay_uss" in err
    assert not out.exists()  # nothing ran, nothing was written


def test_cli_python_controller_that_cannot_be_imported(tmp_path, capsys):
    (tmp_path / "ctl_broken.py").write_text("raise ImportError('missing dependency fancy_lib')\n")
    p = write(tmp_path, '[controller]\ntype = "python"\ncallable = "ctl_broken:make"\n')
    assert main(["study", str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert "controller.callable" in err and "fancy_lib" in err and err.count("\n") == 0


def test_python_controller_factory_is_checked_with_the_study_params(tmp_path):
    (tmp_path / "ctl_p.py").write_text(textwrap.dedent("""
        def make(nodes, dt, kp):
            def step(client, t, ref):
                pass
            return step
    """))
    ok = write(tmp_path, '[controller]\ntype = "python"\ncallable = "ctl_p:make"\nparams = {kp = 3.0}\n')
    s = load(ok)
    assert s.runs()[0]["controller"]["params"] == {"kp": 3.0}
    assert s.runs()[0]["sys_path"] == [str(tmp_path.resolve())]
    # an edited controller is another run: resume must not reuse the old rows
    with open(tmp_path / "ctl_p.py", "a") as f:
        f.write("# tuned\n")
    assert load(ok).runs()[0]["run_id"] != s.runs()[0]["run_id"]
    bad = write(tmp_path, '[controller]\ntype = "python"\ncallable = "ctl_p:make"\nparams = {kq = 3.0}\n',
                "bad.toml")  # fmt: skip
    with pytest.raises(StudyError, match=r"controller.params: ctl_p:make\(nodes, dt, \*\*params\) failed"):
        load(bad)
