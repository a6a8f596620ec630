"""Fixtures every test folder may use."""

from __future__ import annotations

import can
import pytest


@pytest.fixture
def no_can_config(monkeypatch, tmp_path):
    """No python-can configuration: no CAN_* environment, no config file, no ``can.rc``; returns the path
    of the one config file python-can now reads (absent until a test writes it)."""
    for var in ("CAN_INTERFACE", "CAN_CHANNEL", "CAN_BITRATE", "CAN_CONFIG"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path))
    monkeypatch.setattr(can, "rc", {})
    canrc = tmp_path / "canrc"
    monkeypatch.setattr(can.util, "CONFIG_FILES", [str(canrc)])
    return canrc
