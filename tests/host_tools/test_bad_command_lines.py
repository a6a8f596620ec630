"""Bad command lines of both CLIs: every one is refused before anything runs, with exit code 2, exactly one
line on stderr, nothing on stdout and no traceback. Table-driven; most cases run ``main(argv)`` in-process
(fast), a few run the installed commands in a subprocess (the real entry points, and no hang)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from emulator import cli as emu_cli
from host_tools import cli as ctl_cli

FW_FILES = {
    "fw_type": 'watchdog_timeout = "fast"\n',
    "fw_nan": "watchdog_timeout = nan\n",
    "fw_zero": "watchdog_timeout = 0.0\n",
    "fw_negative": "pressure_limit = -1e5\n",
    "fw_absurd": "pressure_limit = 1e30\n",
    "fw_unknown": "watchdog = 0.02\n",
    "fw_int": "boot_ticks = 2.5\n",
    "fw_coil": "coil_current_limit = 10.0\n",  # above the actuator's i_max (3 A)
    "fw_build": "stuck_ticks = 0\n",
    "fw_bool": "e2e_max_consecutive_errors = true\n",
}
PLANT_FILES = {
    "p_beta": "beta = 1e300\n",
    "p_type": 'beta = "oil"\n',
    "p_nan": "m = nan\n",
    "p_zero": "N = 0\n",
    "p_unit_slip": "P_s = 5.0\n",  # bar written where Pa is meant
}
FAULT_FILES = {
    "f_force": '[[fault]]\ntype = "external_force"\nnewtons = 1e30\n',
    "f_type": '[[fault]]\ntype = "meltdown"\n',
    "f_bias": '[[fault]]\ntype = "sensor_bias"\nsensor = "position"\nvalue = 1e9\n',
}

V = ["-i", "virtual", "-c", "bad-cli"]  # never the default bus
# (argv, a fragment the one-line message must contain); {T} trace, {D} a folder, {X} a missing folder,
# {name} one of the files above
EMU = [
    (["run", *V, "--rate", "1e9"], "--rate"),
    (["run", *V, "--rate", "1e-9"], "--rate"),
    (["run", *V, "--rate", "nan"], "positive finite"),
    (["run", *V, "--margin-us", "1e9"], "--margin-us"),
    (["run", *V, "--tx-phase-us", "5000"], "--tx-phase-us"),
    (["run", *V, "--ring", "0"], "--ring"),
    (["run", *V, "--ring", "1e12"], "not an integer"),
    (["run", *V, "--nodes", "0"], "node IDs"),
    (["run", *V, "--nodes", "17"], "node IDs"),
    (["run", *V, "--duration", "-1"], "positive"),
    (["run", *V, "--seed", "-3"], ">= 0"),
    (["run", *V, "--cpu", "4096", "--rt"], "--cpu"),
    (["run", *V, "--rt", "--rt-priority", "500"], "--rt-priority"),
    (["run", *V, "--mode", "lockstep", "--rt"], "--rt"),
    (["run", *V, "--bus-kwargs", "prot=43114"], "prot"),
    (["run", *V, "--bus-kwargs", "nokey"], "NAME=VALUE"),
    (["run", *V, "--bus-kwargs", "receive_own_messages=maybe"], "True or False"),
    (["run", "-i", "udp_multicast", "-c", "ff11::1e4a:10", "--bus-kwargs", "port=x"], "integer"),
    (["run", *V, "--bus", "interface=udp_multicast,channel=239.1.1.1,nodes=2"], "--allow-network"),
    (["run", *V, "--bus", "interface=virtual,channel=x,nodes=2,bitrate=-5"], "bit/s"),
    (["run", *V, "--fault", "drop_feedback:at_s=-1"], ">= 0"),
    (["run", "-i", "udp_multicast", "-c", "239.74.163.2"], "--allow-network"),
    (["run", "-i", "udp_multicast", "-c", "ff15::1e4a:10"], "--allow-network"),
    (["run", "-i", "udp_multicast", "-c", "ff02::1e4a:10"], "--allow-network"),
    (["run", *V, "-b", "-1"], "bit"),
    (["run", *V, "-b", "1e9"], "invalid int value"),
    (["run", *V, "-b", "100000000"], "bit/s"),
    (["run", *V, "--fd", "--data-bitrate", "0"], "data bitrate"),
    (["run", "-i", "nosuchbus"], "unknown python-can interface"),
    (["run", *V, "--bus", "interface=virtual,channel=x"], "nodes="),
    (["run", *V, "--nodes", "1-2", "--bus", "interface=virtual,channel=x,nodes=2"], "two buses"),
    (["run", *V, "--fault", "external_force:newtons=1e30"], "newtons"),
    (["run", *V, "--fault", "external_force:profile=sine,amplitude=1e30"], "amplitude"),
    (["run", *V, "--fault", "drop_feedback:probability=2"], "probability"),
    (["run", *V, "--fault", "delay_feedback:delay_us=1e12"], "delay_us"),
    (["run", *V, "--fault", "sensor_bias:sensor=p_a,value=nan"], "value"),
    (["run", *V, "--fault", "nosuchfault"], "unknown fault type"),
    (["run", *V, "--faults", "{f_force}"], "newtons"),
    (["run", *V, "--faults", "{f_type}"], "unknown fault type"),
    (["run", *V, "--faults", "{f_bias}"], "value"),
    (["run", *V, "--faults", "{D}"], "fault scenario"),
    (["run", *V, "--params", "{p_beta}"], "bulk modulus must be 1e7..1e11 Pa"),
    (["run", *V, "--params", "{p_type}"], "expected a number"),
    (["run", *V, "--params", "{p_nan}"], "finite"),
    (["run", *V, "--params", "{p_zero}"], "N"),
    (["run", *V, "--params", "{p_unit_slip}"], "P_s"),
    (["run", *V, "--params", "{D}"], "folder"),
    (["run", *V, "--params", "{X}/p.toml"], "not found"),
    (["run", *V, "--firmware-params", "{fw_type}"], "expected a number"),
    (["run", *V, "--firmware-params", "{fw_nan}"], "finite"),
    (["run", *V, "--firmware-params", "{fw_zero}"], "WatchdogTimeout must be 1..1000 ms"),
    (["run", *V, "--firmware-params", "{fw_negative}"], "PressureLimit"),
    (["run", *V, "--firmware-params", "{fw_absurd}"], "PressureLimit"),
    (["run", *V, "--firmware-params", "{fw_unknown}"], "unknown parameter"),
    (["run", *V, "--firmware-params", "{fw_int}"], "integer"),
    (["run", *V, "--firmware-params", "{fw_coil}"], "CoilCurrentLimit"),
    (["run", *V, "--firmware-params", "{fw_build}"], "stuck_ticks"),
    (["run", *V, "--firmware-params", "{fw_bool}"], "expected an integer"),
    (["run", *V, "--firmware-params", "{D}"], "folder"),
    (["run", *V, "--metrics", "{D}"], "folder"),
    (["run", *V, "--metrics", "{X}/m.json"], "does not exist"),
    (["run", *V, "--metrics", "{D}/m.txt"], "unknown file type"),
    (["run", *V, "--csv", "{D}"], "folder"),
    (["run", *V, "--csv", "{X}/m.csv"], "does not exist"),
    (["run", *V, "--nosuchoption"], "unrecognized"),
    (["demo", *V, "--seconds", "0"], "positive"),
    (["demo", "-i", "udp_multicast", "-c", "239.1.2.3"], "--allow-network"),
    (["demo", *V, "--bus-kwargs", "prot=1"], "prot"),
    (["nosuchcommand"], "invalid choice"),
]
CTL = [
    (["track", *V, "--trajectory", "sine:1e9:1e9"], "peak velocity"),
    (["track", *V, "--trajectory", "sine:0.01:5"], "--allow-saturation"),
    (["track", *V, "--trajectory", "sine:1e-9:900"], "half the 1000 Hz control rate"),
    (["track", *V, "--trajectory", "ramp:0.012", "--duration", "10"], "stroke"),
    (["track", *V, "--trajectory", "step:1"], "stroke"),
    (["track", *V, "--trajectory", "ramp:1"], "peak velocity"),
    (["track", *V, "--trajectory", "trapezoid:0.02:1:1"], "peak velocity"),
    (["track", *V, "--trajectory", "chirp:0.005:0.1:100"], "peak velocity"),
    (["track", *V, "--absolute", "--trajectory", "step:0.2"], "stroke"),
    (["track", *V, "--trajectory", "sine:nan:1"], "finite"),
    (["track", *V, "--trajectory", "wobble:1"], "unknown trajectory"),
    (["track", *V, "--trajectory", "file:{X}/t.csv"], "trajectory file"),
    (["track", *V, "--e2e-max-delta", "99"], "--e2e-max-delta"),
    (["track", *V, "--e2e-max-delta", "15"], "--e2e-max-delta"),
    (["track", *V, "--rate", "1e9"], "--rate"),
    (["track", *V, "--duration", "-1"], "positive"),
    (["track", *V, "--kp", "nan"], "finite"),
    (["track", *V, "--x-max", "1"], "--x-max"),
    (["track", *V, "--log", "{D}"], "folder"),
    (["track", *V, "--log", "{X}/t.log"], "does not exist"),
    (["track", *V, "--log", "{D}/t.xyz"], "unknown file type"),
    (["track", *V, "--node", "17"], "node IDs"),
    (["track", *V, "--bus-kwargs", "prot=1"], "prot"),
    (["track", "-i", "udp_multicast", "-c", "239.1.2.3"], "--allow-network"),
    (["track", "-i", "udp_multicast", "-c", "ff05::1"], "--allow-network"),
    (["track", *V, "-b", "-1"], "bit"),
    (["record", *V, "-o", "{D}"], "folder"),
    (["record", *V, "-o", "{X}/r.blf"], "does not exist"),
    (["record", *V, "-o", "{D}/r.xyz"], "unknown file type"),
    (["record", *V, "-o", "{D}/r.blf", "--duration", "0"], "positive"),
    (["record", "-i", "udp_multicast", "-c", "239.1.2.3", "-o", "{D}/r.blf"], "--allow-network"),
    (["record", *V, "-o", "{D}/r.blf", "--bus-kwargs", "prot=1"], "prot"),
    (["replay", "{T}", *V, "--speed", "1e9"], "--speed"),
    (["replay", "{T}", *V, "--loop", "0"], ">= 1"),
    (["replay", "{T}", *V, "--filter", "0xZZZ"], "filter"),
    (["replay", "{T}", "-i", "udp_multicast", "-c", "ff0e::1"], "--allow-network"),
    (["replay", "{X}/t.log", *V], "no such trace file"),
    (["verify", "{T}", "--tol", "Position=nan"], "finite"),
    (["verify", "{T}", "--tol", "Position=-1"], ">= 0"),
    (["verify", "{T}", "--tol", "Positoin=1e-5"], "no signal"),
    (["verify", "{T}", "--tol", "Position"], "SIGNAL=VALUE"),
    (["verify", "{T}", "--params", "{D}"], "folder"),
    (["verify", "{T}", "--params", "{p_beta}"], "bulk modulus must be 1e7..1e11 Pa"),
    (["verify", "{T}", "--params", "{p_type}"], "expected a number"),
    (["verify", "{T}", "--firmware-params", "{fw_type}"], "expected a number"),
    (["verify", "{T}", "--firmware-params", "{fw_nan}"], "finite"),
    (["verify", "{T}", "--firmware-params", "{fw_zero}"], "WatchdogTimeout"),
    (["verify", "{T}", "--firmware-params", "{fw_negative}"], "PressureLimit"),
    (["verify", "{T}", "--firmware-params", "{fw_absurd}"], "PressureLimit"),
    (["verify", "{T}", "--firmware-params", "{fw_int}"], "integer"),
    (["verify", "{T}", "--firmware-params", "{fw_coil}"], "CoilCurrentLimit"),
    (["verify", "{T}", "--firmware-params", "{fw_unknown}"], "unknown parameter"),
    (["verify", "{T}", "--firmware-params", "{D}"], "folder"),
    (["verify", "{T}", "--out", "{X}/o.log"], "does not exist"),
    (["verify", "{T}", "--out", "{D}"], "folder"),
    (["verify", "{T}", "--out", "{D}/o.xyz"], "unknown file type"),
    (["verify", "{T}", "--seed", "-1"], ">= 0"),
    (["jitter", "{T}", "--window", "1e-12"], "--window"),
    (["jitter", "{T}", "--window", "nan"], "positive finite"),
    (["jitter", "{T}", "--window", "1e6"], "--window"),
    (["jitter", "{T}", "-b", "-1"], "bit rate"),
    (["jitter", "{T}", "-b", "0"], "bit rate"),
    (["jitter", "{T}", "--data-bitrate", "1e12"], "not an integer"),
    (["jitter", "{T}", "--deadline", "5"], "--deadline"),
    (["jitter", "{T}", "--latency-deadline", "1e9"], "--latency-deadline"),
    (["jitter", "{T}", "--plot", "{D}"], "folder"),
    (["jitter", "{T}", "--plot", "{D}/j.xyz"], "unknown file type"),
    (["jitter", "{T}", "--plot", "{X}/j.png"], "does not exist"),
    (["plot", "{T}", "-o", "{D}"], "folder"),
    (["plot", "{T}", "-o", "{D}/p.xyz"], "unknown file type"),
    (["plot", "{T}", "-o", "{X}/p.png"], "does not exist"),
    (["plot", "{T}", "-o", "{D}/p.png", "--start", "5", "--end", "1"], "--start"),
    (["plot", "{T}", "-o", "{D}/p.png", "--node", "99"], "node IDs"),
    (["plot", "{T}", "-o", "{D}/p.png", "--signals", "Position", "Position"], "twice"),
    (["plot", "{T}", "-o", "{D}/p.png", "--start", "-1"], ">= 0"),
    (["plot", "{T}", "-o", "{D}/p.png", "--start", "100"], "after the end of the trace"),
    (["identify", "{T}", "--params", "beta,beta"], "twice"),
    (["identify", "{T}", "--params", "beta,,C_d"], "empty"),
    (["identify", "{T}", "--out", "{D}"], "folder"),
    (["identify", "{T}", "--out", "{D}/fit.json"], "unknown file type"),
    (["identify", "{T}", "--start", "{p_beta}"], "bulk modulus"),
    (["identify", "{T}", "--start", "{D}"], "folder"),
    (["identify", "{T}", "--max-nfev", "1000000"], "--max-nfev"),
    (["identify", "{T}", "--node", "0"], ">= 1"),
    (["identify", "--design", "--params", "beta"], "--design needs -o"),
    (["study", "{X}.toml", "--out", "{D}/study"], "no such study file"),
    (["study", "{study_axes}", "--out", "{D}/study"], "unknown key"),
    (["nosuchcommand"], "invalid choice"),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory, lockstep_log):
    d = tmp_path_factory.mktemp("bad")
    out = {"T": str(lockstep_log), "D": str(d / "folder"), "X": str(d / "missing")}
    (d / "folder").mkdir()
    study = {"study_axes": '[study]\nduration = 1\n[axes]\n"nonsense.x" = [1, 2]\n'}
    for name, text in {**FW_FILES, **PLANT_FILES, **FAULT_FILES, **study}.items():
        path = d / f"{name}.toml"
        path.write_text(text)
        out[name] = str(path)
    return out


def _argv(argv: list[str], files: dict[str, str]) -> list[str]:
    return [a.format(**files) for a in argv]


def _call(main, argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = main(argv)
    except SystemExit as e:  # argparse's own errors
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


def _assert_one_line_usage_error(code, out, err, fragment, argv):
    assert code == 2, (argv, code, err)
    assert "Traceback" not in err and out == "", (argv, out, err)
    assert err.count("\n") == 1 and err.endswith("\n"), (argv, err)
    assert fragment in err, (argv, fragment, err)


@pytest.mark.parametrize("argv, fragment", EMU, ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_ieha_emu_bad_command_line(argv, fragment, files, capsys):
    argv = _argv(argv, files)
    _assert_one_line_usage_error(*_call(emu_cli.main, argv, capsys), fragment, argv)


@pytest.mark.parametrize("argv, fragment", CTL, ids=lambda v: " ".join(v) if isinstance(v, list) else None)
def test_ieha_ctl_bad_command_line(argv, fragment, files, capsys):
    argv = _argv(argv, files)
    _assert_one_line_usage_error(*_call(ctl_cli.main, argv, capsys), fragment, argv)


def test_every_subcommand_is_covered():
    def commands(parser):
        sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
        return set(sub.choices)

    assert commands(emu_cli.build_parser()) <= {c[0][0] for c in EMU}
    assert commands(ctl_cli.build_parser()) <= {c[0][0] for c in CTL}


SUBPROCESS = [
    ("emulator", ["run", *V, "--rate", "1e9", "--mode", "fast"], "--rate"),  # hung before
    ("emulator", ["run", "-i", "udp_multicast", "-c", "239.74.163.2"], "--allow-network"),
    ("emulator", ["run", *V, "--firmware-params", "{fw_type}"], "expected a number"),
    ("host_tools.cli", ["jitter", "{T}", "--window", "1e-12"], "--window"),  # tried to allocate 37 TiB
    ("host_tools.cli", ["verify", "{T}", "--firmware-params", "{fw_nan}"], "finite"),
    ("host_tools.cli", ["plot", "{T}", "-o", "{D}/p.xyz"], "unknown file type"),
]


@pytest.mark.parametrize("module, argv, fragment", SUBPROCESS, ids=lambda v: str(v))
def test_bad_command_line_in_a_subprocess(module, argv, fragment, files):
    argv = _argv(argv, files)
    p = subprocess.run(
        [sys.executable, "-m", module, *argv], capture_output=True, text=True, timeout=120
    )
    _assert_one_line_usage_error(p.returncode, p.stdout, p.stderr, fragment, argv)


def test_allow_network_is_said_in_the_first_line(capsys, monkeypatch, tmp_path):
    """With --allow-network a wide group is accepted and the first line of output says so, also with -q.
    The bus is never opened here (opening is stopped before a socket exists): tests put no traffic on a
    network."""
    from dbc import transport
    from dbc.transport import BusError
    from emulator import run

    def refuse(*_a, **_k):
        raise BusError("not opened in this test")

    monkeypatch.setattr(run.Run, "start", refuse)
    code, _, err = _call(emu_cli.main, ["run", "-q", "-i", "udp_multicast", "-c", "239.74.163.2",
                                        "--allow-network"], capsys)
    assert code == 1 and err.splitlines()[0].startswith("ieha-emu: warning: --allow-network: IPv4 group")
    monkeypatch.setattr(transport, "open_bus", refuse)
    code, _, err = _call(ctl_cli.main, ["record", "-q", "-i", "udp_multicast", "-c", "ff05::1e4a:10",
                                        "--allow-network", "-o", str(tmp_path / "r.blf")], capsys)
    assert code == 2 and err.splitlines()[0].startswith("ieha-ctl record: warning: --allow-network")
