"""Probe restoration: the controller (estimator + policy, and the paper's two-phase
Algorithm 1), its run loop and calibration.

``step`` is a pure decision (no time, no I/O); ``restore`` drives any ProbeRobot,
FrameSource and Vibrator with it and returns a :class:`vibalign.session.Session`;
``record`` is the same run loop with no controller; ``replay_session`` recomputes a
recorded session.
"""

from ..energy import noise_floor  # moved to the energy layer; kept here for old imports
from ._calibrate import CalibrationResult, attenuation_model, calibrate, fit_attenuation
from ._combined import (
    CombinedCommand,
    CombinedObservation,
    CombinedState,
    ProfileFit,
    RidgeFit,
    combined_step,
    fit_profile,
    fit_ridge,
    initial_combined_state,
)
from ._config import STRATEGIES, RestoreConfig, SafetyLimits, clip_move
from ._controller import (
    Command,
    ControllerState,
    Observation,
    Phase,
    attenuation_peak,
    flank_center,
    global_peak,
    initial_state,
    parabolic_peak,
    peak_estimate,
    step,
)
from ._estimator import PeakFit, center_sd_bound, center_variance_after, energy_sigma, fit_peak
from ._loop import axis_position, measure_settings, record, restore, split_window_spread
from ._replay import ReplayReport, replay_session

__all__ = [
    "STRATEGIES",
    "CalibrationResult",
    "CombinedCommand",
    "CombinedObservation",
    "CombinedState",
    "Command",
    "ControllerState",
    "Observation",
    "PeakFit",
    "Phase",
    "ProfileFit",
    "ReplayReport",
    "RestoreConfig",
    "RidgeFit",
    "SafetyLimits",
    "attenuation_model",
    "attenuation_peak",
    "axis_position",
    "calibrate",
    "center_sd_bound",
    "center_variance_after",
    "clip_move",
    "combined_step",
    "energy_sigma",
    "fit_attenuation",
    "fit_peak",
    "fit_profile",
    "fit_ridge",
    "flank_center",
    "global_peak",
    "initial_combined_state",
    "initial_state",
    "measure_settings",
    "noise_floor",
    "parabolic_peak",
    "peak_estimate",
    "record",
    "replay_session",
    "restore",
    "split_window_spread",
    "step",
]
