"""Bit-identity of the device path against frames recorded with bc97102 (see reference_scenario.py).

A failure here means an output byte changed: if that is intended (a protocol or model change), say so in
the commit and regenerate with ``python tests/reference/reference_scenario.py``.
"""

from __future__ import annotations

import subprocess
import sys

import pytest
import reference_scenario as ref

from host_tools.traces import load as load_trace


def _rows(frames) -> list[tuple[int, bool, str]]:
    return [(m.arbitration_id, bool(m.is_fd), bytes(m.data).hex()) for m in frames]


def test_lockstep_trace_reproduced_bit_for_bit():
    recorded = load_trace(ref.LOCKSTEP_FILE).frames
    now = ref.lockstep_frames()
    assert len(now) == len(recorded)
    first = next(
        (i for i, (a, b) in enumerate(zip(_rows(now), _rows(recorded), strict=True)) if a != b), None
    )
    assert first is None, f"frame {first} differs: now {_rows(now)[first]}, bc97102 {_rows(recorded)[first]}"


@pytest.mark.parametrize("fd", [False, True], ids=["classic", "fd"])
def test_fast_mode_sequence_reproduced_bit_for_bit(fd):
    recorded = (ref.FAST_FD_FILE if fd else ref.FAST_FILE).read_text().splitlines()
    now = ref.format_fast(ref.fast_frames(fd)).splitlines()
    first = next((i for i, (a, b) in enumerate(zip(now, recorded, strict=False)) if a != b), None)
    assert first is None, f"line {first + 1} differs: now {now[first]!r}, bc97102 {recorded[first]!r}"
    assert len(now) == len(recorded)


def test_ieha_ctl_verify_matches_the_old_trace():
    p = subprocess.run(
        [sys.executable, "-m", "host_tools.cli", "verify", str(ref.LOCKSTEP_FILE)],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert p.returncode == 0, p.stdout + p.stderr
    assert "MATCH (bit-exact)" in p.stdout
