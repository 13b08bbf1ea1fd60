"""vibalign: vibration-based needle alignment for robotic ultrasound.

The maths are pure functions over arrays; devices are behind the Protocols of
:mod:`vibalign.hardware`; the simulator (:mod:`vibalign.sim`) is the default world.
"""

from __future__ import annotations

__version__ = "0.1.0"

from ._errors import (
    ConfigError,
    DeviceError,
    FrameTimeoutError,
    InputError,
    RobotFaultError,
    SessionFormatError,
    SourceEndedError,
    StopRequested,
    VibalignError,
    VibalignWarning,
    VibratorFaultError,
)
from ._types import Axis, FrameBatch, Pose, ProbeMove, Status
from .energy import (
    EnergyEstimate,
    Measurement,
    MeasureSettings,
    NeedleEstimate,
    StreamingEnergy,
    bandpass_energy,
    energy_metric,
    locate_needle,
    measure,
    resample_uniform,
    vibration_energy,
)

__all__ = [
    "Axis",
    "ConfigError",
    "DeviceError",
    "EnergyEstimate",
    "FrameBatch",
    "FrameTimeoutError",
    "InputError",
    "MeasureSettings",
    "Measurement",
    "NeedleEstimate",
    "Pose",
    "ProbeMove",
    "RobotFaultError",
    "SessionFormatError",
    "SourceEndedError",
    "Status",
    "StopRequested",
    "StreamingEnergy",
    "VibalignError",
    "VibalignWarning",
    "VibratorFaultError",
    "__version__",
    "bandpass_energy",
    "energy_metric",
    "locate_needle",
    "measure",
    "resample_uniform",
    "vibration_energy",
]
