"""The vibration-energy heatmap and metric (paper section II, eqs. 1-3).

``bandpass_energy`` gives the per-pixel energy in a frequency band, ``energy_metric``
its mean (E_avg), ``StreamingEnergy`` the same over a sliding window of pushed frames;
``vibration_energy`` follows the motor's actual frequency (``tracked``) or phase
(``lockin``), or tapers the window (``tapered``), and gives a standard error;
``locate_needle`` the shaft and tip in a heatmap; ``needle_echo`` the needle's own B-mode
brightness along a located line.
"""

from ._core import (
    band_bins,
    bandpass_energy,
    energy_metric,
    frame_interval_jitter,
    min_frames,
    to_grey,
    validate_band,
    validate_roi,
)
from ._echo import NeedleEcho, line_band, needle_echo
from ._locate import NeedleEstimate, locate_needle
from ._measure import (
    Measurement,
    MeasureSettings,
    measure,
    measure_heatmap,
    noise_floor,
    shaft_region,
)
from ._motion import (
    compensate_rigid_motion,
    correlation_length,
    displacement_basis,
    rigid_shifts,
)
from ._resample import resample_uniform
from ._streaming import StreamingEnergy
from ._streaming_vibration import StreamingVibrationEnergy
from ._vibration import (
    AMPLITUDE_EXPONENT,
    METHODS,
    MOTIONS,
    EnergyEstimate,
    calibrate_amplitude_exponent,
    estimate_frequency,
    fit_reference,
    tapered_band_energy,
    validate_reference,
    vibration_energy,
)

__all__ = [
    "AMPLITUDE_EXPONENT",
    "METHODS",
    "MOTIONS",
    "EnergyEstimate",
    "MeasureSettings",
    "Measurement",
    "NeedleEcho",
    "NeedleEstimate",
    "StreamingEnergy",
    "StreamingVibrationEnergy",
    "band_bins",
    "bandpass_energy",
    "calibrate_amplitude_exponent",
    "compensate_rigid_motion",
    "correlation_length",
    "displacement_basis",
    "energy_metric",
    "estimate_frequency",
    "fit_reference",
    "frame_interval_jitter",
    "line_band",
    "locate_needle",
    "measure",
    "measure_heatmap",
    "min_frames",
    "needle_echo",
    "noise_floor",
    "resample_uniform",
    "rigid_shifts",
    "shaft_region",
    "tapered_band_energy",
    "to_grey",
    "validate_band",
    "validate_reference",
    "validate_roi",
    "vibration_energy",
]
