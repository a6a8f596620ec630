"""The device model's parameter types, for the robot-side tools that run the model in-process.

Why: ``host_tools`` reach the model only through the runtime (docs/architecture.md): ``verify``, ``identify``
and ``study`` build the plant and firmware parameter sets they hand to an in-process emulator, and take the
types from here rather than from ``firmware_model`` directly.
"""

from firmware_model.firmware_params import FirmwareParams
from firmware_model.plant_params import IEHAParams, ParamError

__all__ = ["FirmwareParams", "IEHAParams", "ParamError"]
