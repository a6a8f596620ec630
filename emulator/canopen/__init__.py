"""CiA 301 device layer around the Engine (``ieha-emu run --profile canopen``); see :mod:`.layer`."""

from .layer import CANopenEngine

__all__ = ["CANopenEngine"]
