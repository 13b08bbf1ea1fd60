"""Hardware Protocols and adapters.

Adapters for real devices live one per module and import their driver libraries lazily,
so ``import vibalign.hardware`` never needs an optional extra.
"""

from .base import Device, FrameSource, ProbeRobot, Vibrator
from .capture import CaptureFrameSource

__all__ = ["CaptureFrameSource", "Device", "FrameSource", "ProbeRobot", "Vibrator"]
