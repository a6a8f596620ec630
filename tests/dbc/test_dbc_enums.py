"""The DBC value tables carry the numbers of firmware_model.types (the dbc package must not import it)."""

from __future__ import annotations

import pytest

from dbc import Codec
from firmware_model.types import DeviceState, FaultCode, Mode

CASES = [
    ("Command", "Mode", Mode),
    ("Feedback", "State", DeviceState),
    ("Heartbeat", "State", DeviceState),
    ("Heartbeat", "FaultCode", FaultCode),
    ("Emergency", "FaultCode", FaultCode),
]


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
@pytest.mark.parametrize("function,signal,enum", CASES)
def test_value_table_equals_enum(fd, function, signal, enum):
    codec = Codec(fd=fd)
    for node in range(1, 17):
        sig = codec.message(function, node).cantools.get_signal_by_name(signal)
        table = {int(k): str(v) for k, v in sig.choices.items()}
        assert table == {e.value: e.name for e in enum}


def test_dbc_package_does_not_import_other_layers():
    import ast
    from pathlib import Path

    import dbc

    for path in Path(dbc.__file__).parent.glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0:
                names = [node.module or ""]
            for n in names:
                assert n.split(".")[0] not in {"firmware_model", "emulator", "host_tools"}, (path, n)


def test_parameter_table_agrees_with_firmware():
    """Index, name, wire unit, SI factor and access of each parameter: same in the DBC and firmware_params."""
    from dbc import UNIT_TO_SI

    dp = pytest.importorskip("firmware_model.firmware_params")
    PARAM_TABLE, ParamAccess, ParamIndex, ParamStatus = (
        dp.PARAM_TABLE,
        dp.ParamAccess,
        dp.ParamIndex,
        dp.ParamStatus,
    )

    codec = Codec()
    assert set(codec.parameters) == {int(i) for i in ParamIndex}
    for index, p in codec.parameters.items():
        spec = PARAM_TABLE[index]
        assert (p.name, p.unit) == (spec.name, spec.unit)
        assert (p.access == "rw") == spec.writable
        assert UNIT_TO_SI[p.unit] == spec.scale
    for function, signal, enum in [("ParamResponse", "ParamStatus", ParamStatus),
                                   ("ParamRequest", "ParamAccess", ParamAccess),
                                   ("ParamResponse", "ParamIndex", ParamIndex)]:  # fmt: skip
        choices = codec.message(function, 1).cantools.get_signal_by_name(signal).choices
        table = {int(k): str(v).replace("_", "").lower() for k, v in choices.items() if int(k) != 0 or enum
                 is not ParamIndex}  # fmt: skip
        assert table == {e.value: e.name.replace("_", "").lower() for e in enum}
