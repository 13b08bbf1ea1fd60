"""Configuration of a restoration: controller gains, windows and safety limits."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import Field, field_validator, model_validator

from .._errors import ConfigError
from .._safety import SafetyLimits, clip_move
from .._settings import Settings
from .._types import Axis
from ..energy import AMPLITUDE_EXPONENT

__all__ = ["STRATEGIES", "RestoreConfig", "SafetyLimits", "clip_move", "relative_to_drift"]

STRATEGIES = ("paper", "refine", "flank", "model")

# Per-axis defaults (axis units: mm for translation, deg for rotation).
_AXIS_DEFAULTS: dict[Axis, dict[str, float]] = {
    Axis.TRANSLATION: {
        "probe_step": 1.0,
        "kp": 4.0,
        "min_step": 0.1,
        "max_step": 2.0,
        "flank": 2.0,
        "peak_tolerance": 0.1,
        "echo_step": 0.4,
        "echo_refine": True,
    },
    Axis.ROTATION: {
        "probe_step": 2.5,
        "kp": 10.0,
        "min_step": 0.25,
        "max_step": 5.0,
        "flank": 10.0,
        "peak_tolerance": 0.5,
        "echo_step": 2.0,
        "echo_refine": True,
    },
    # axis "both": the one-unit fields are the translation's (mm); the rotation has its
    # own named fields (rotation_probe_step, rotation_flank, rotation_tolerance)
    Axis.BOTH: {
        "probe_step": 1.5,
        "kp": 4.0,
        "min_step": 0.05,
        "max_step": 2.0,
        "flank": 1.5,
        "peak_tolerance": 0.25,
        "echo_step": 0.4,
        "echo_refine": True,
    },
}

_Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
_NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
# TOML and JSON give lists: tuples accept them (and their items any real number)


def _axis_default(name: str) -> Any:
    """Left out (None): the per-axis default, filled in before validation (set after)."""
    t, r = (_AXIS_DEFAULTS[a][name] for a in (Axis.TRANSLATION, Axis.ROTATION))
    if isinstance(t, bool):
        return Field(description=f"left out: {str(t).lower()} for translation, "
                     f"{str(r).lower()} for rotation")  # fmt: skip
    hint = f"left out: {t:g} for translation (mm), {r:g} for rotation (deg)"
    return Field(description=hint)


_Band = Annotated[tuple[float, float], Field(strict=False)]
_Roi = Annotated[
    tuple[
        Annotated[int, Field(ge=0)],
        Annotated[int, Field(ge=0)],
        Annotated[int, Field(ge=1)],
        Annotated[int, Field(ge=1)],
    ],
    Field(strict=False),
]


#: How :meth:`RestoreConfig.to_dict` writes a ``None`` that is not the field's default.
NONE_TEXT = "none"


def _default_not_none(name: str) -> bool:
    field = RestoreConfig.model_fields.get(name)
    return field is not None and not field.is_required() and field.get_default() is not None


class RestoreConfig(Settings):
    """Everything a restoration needs to know, validated and immutable.

    All lengths along the axis are in the axis unit (mm for translation, deg for
    rotation).  Per-axis defaults apply to ``probe_step``, ``kp``, ``min_step`` and
    ``max_step`` when they are left as ``None``.

    Parameters
    ----------
    axis : Axis
        The degree of freedom to restore: ``"translation"``, ``"rotation"`` or
        ``"both"`` (an unknown combined offset, both moved; docs/algorithm.md).
    strategy : {"flank", "model", "paper", "refine"}
        ``"flank"`` (default): the paper's two phases until the peak is bracketed, then
        probe both flanks of the peak and fit the model over the peak's basin.
        ``"model"``: bracket the peak, then fit one attenuation model to every window
        weighted by its uncertainty and probe where the peak's confidence interval
        narrows most, until it is below ``peak_tolerance`` or the budget
        ``max_positions`` is spent (docs/algorithm.md; on the paper benchmark in
        simulation it does not beat "flank" on rotation, so it is not the default).
        ``"paper"``: Algorithm 1 as published (with the interpretations documented in
        docs/algorithm.md).  ``"refine"``: the same two phases, then a parabolic fit of
        log-energy around the best position.
    probe_step : float
        S, the Phase-1 step used to find the direction.
    kp : float
        Proportional gain: axis units per unit of energy difference (normalised
        difference when ``normalize`` is True, raw energy otherwise).
    threshold : float
        T: the run has converged when ``|dE| < T`` above the low-energy filter (same
        units as the difference fed to ``kp``).
    low_energy_fraction : float
        The low-energy filter as a fraction of ``E_max`` (paper: 0.2).
    normalize : bool
        True: differences are divided by ``E_max`` so that ``kp`` and ``threshold`` do
        not depend on scanner gain.  False: the literal raw-energy form.
    e_max : float or None
        Reference maximum energy (from :func:`~vibalign.control.calibrate`).  ``None``:
        the running maximum of the energies seen in this run.
    band : (2,) tuple of float
        Pass band (Hz) of the vibration energy.
    noise_band : (2,) tuple of float
        Out-of-band bins (Hz) used to estimate the noise floor (no-signal detection).
    signal_snr : float
        A window "sees the vibration" when its energy exceeds ``signal_snr`` times its
        off-band noise floor.  When neither the start nor the probe step does, the
        controller tries the other side of the start (``start - probe_step``) and
        stops with status ``"no_signal"`` only when that window sees nothing either.
    window_frames : int
        Frames per acquisition.  :func:`~vibalign.control.calibrate` lengthens it
        (doubling, up to ``max_window_frames``, and measuring again) while the
        window-to-window CV of E_avg, pooled over the repeats at the start pose and the
        windows at each offset, exceeds ``max_repeat_cv``.
    max_repeat_cv : float
        The window-to-window coefficient of variation of E_avg that calibration accepts
        before it lengthens the window.  Under the realistic preset 60-frame windows
        repeat to 24 %, 120-frame ones to 8 % (a 4-s breath is then one whole cycle of
        every window, and the band holds three FFT bins instead of one, so a
        heartbeat-like motion at 1.2 Hz leaks less into it); docs/algorithm.md.
    max_window_frames : int
        The longest window calibration may choose.
    settle_s : float
        Wait after each move before acquiring (s).
    min_step, max_step : float
        Bounds on the controller's proportional step.
    width : float or None
        Width (sigma) of the attenuation curve, from calibration; ``None``: estimated
        from the positions visited (strategy "flank").
    flank : float or None
        Distance of the two flank probes from the estimated centre (strategy "flank");
        default 2 mm / 10 deg.
    flank_reuse : float
        Strategy "flank": a window already measured within this fraction of the flank
        distance of a flank's target serves as that flank (no new window). 0.3; 0.4 on
        translation took about 0.8 windows a run fewer at 0.005 mm more mean error on
        clean simulated tissue, but lost more runs where the landscape is noisy
        (docs/results.md, "Reusing a flank"), and 0.5 cost rotation accuracy.
    refine_iterations : int
        Maximum parabolic refinements (strategy "refine").
    max_iterations : int
        Maximum acquisitions; the run ends with status ``"max_iterations"``.
    max_wall_s : float
        Maximum duration (s, on the loop's clock); status ``"max_wall_time"``.
    vibration_hz, vibration_amplitude_deg : float
        Used when :func:`restore` has to start the vibrator.
    roi : (4,) tuple of int or None
        ``(x, y, w, h)`` pixels for the energy metric; ``None`` = whole image.
    trim : float
        Fraction of the most energetic pixels left out of the energy metric
        (:func:`vibalign.energy.energy_metric`); 0 = the paper's E_avg, recommended.
        Measured on the paper benchmark in simulation, 0.01 brought the peak closer at
        small offsets but lost the needle from 2.5-3 mm and 10-12.5 deg (far from the
        plane the few energetic pixels *are* the signal): see docs/results.md.
    metric : {"paper", "tracked", "lockin", "tapered"}
        The energy every window is measured with (:class:`vibalign.energy.MeasureSettings`):
        ``paper`` (eqs. 1-2, the default), ``tracked`` (the motor's actual frequency, found
        in the frames), ``lockin`` (demodulated at the motor's phase from
        :meth:`Vibrator.readback`; needs a vibrator that reports its angle) or ``tapered``
        (the paper's band energy of the Hann-tapered window: far less leakage of motion
        outside the band, e.g. a heartbeat).  See docs/energy.md.
    motion : {None, "rigid", "displacement"}
        Tissue-motion handling of the ``tracked``/``lockin`` energy
        (:func:`vibalign.energy.vibration_energy`): ``"displacement"`` (``lockin`` only)
        resolves each pixel's response by the measured in-plane displacement, so a
        heartbeat-like motion does not cancel the lock-in energy (docs/energy.md).
    normalise_amplitude : bool
        ``lockin`` only: scale E by (10 deg / the motor's measured amplitude) to the power
        ``amplitude_exponent``, so that a motor whose amplitude wanders does not move the
        metric (a constant factor at another nominal amplitude: the controller compares
        energies, it does not read them absolutely).
    amplitude_exponent : float
        Exponent of that normalisation; the default is the measured
        :data:`vibalign.energy.AMPLITUDE_EXPONENT` (calibrate your own with
        :func:`vibalign.energy.calibrate_amplitude_exponent`).
    repeat_cv : float
        Window-to-window coefficient of variation of E_avg at one pose (motor jitter,
        tissue motion, noise); :func:`~vibalign.control.calibrate` measures it from
        repeated windows.  Strategy "model" weights each window by it.
    landscape_cv : float
        Relative size of the bumps of the energy landscape around the attenuation
        model (speckle-scale, fixed at a pose, so repeating a window does not average
        them): a few per cent in simulation (docs/results.md).
    floor_uncertainty : float
        Uncertainty of the in-band noise energy as a fraction of the off-band noise
        floor (added in quadrature to each window's standard deviation).
    width_prior_cv : float
        Relative standard deviation of the prior on the attenuation width around
        ``width`` (strategy "model"; 0 holds the width fixed).
    floor_fraction : float or None
        Prior on the attenuation floor as a fraction of the peak energy, from
        calibration; ``None``: no prior on the floor.
    floor_prior_sd : float
        Standard deviation of that prior (fraction units).
    drift_mm_per_s : float
        Drift of the needle plane along the probe's elevation axis (mm/s, in the
        translation's sign): where the probe must be to stay on the needle moves this
        fast.  :func:`~vibalign.control.calibrate` measures it from its sweeps and sets
        it with ``follow_drift=True`` (0 when the sweeps do not show one).  The
        controller (every strategy but "paper", axes
        "translation" and "both") reads each window's position relative to the drifting
        plane, ``position - drift_mm_per_s * elapsed_s``, so that windows taken earlier
        in the run point at where the needle is now; 0 (the default) is a static plane.
    confidence_z : float
        The peak's interval is ``centre +- confidence_z * sd`` (1.96: 95 %).
    peak_tolerance : float or None
        Strategy "model" stops when the half-width of the peak's interval is below
        this (axis units); default 0.1 mm / 0.5 deg.
    bracket_z : float
        A peak is bracketed when on each side of the best position a window is lower
        by more than ``bracket_z`` standard deviations of the difference.
    design_widths : tuple of float
        Candidate probe positions of strategy "model", in attenuation widths from the
        estimated centre (both sides); visited positions are candidates too (a repeat).
    grow : float
        Factor by which a seek step grows while the energy keeps rising (up to
        ``max_step``).
    max_positions : int
        Budget of windows (including the final check) for strategy "model"; when it
        is spent the probe goes to the estimate and the run ends with status
        ``"budget"``.
    rotation_probe_step : float
        Axis "both": the rotation step (deg) of the opening design (``probe_step`` is
        its translation step, mm).
    rotation_flank : float
        Axis "both": distance (deg) of the rotation probes from the estimate (``flank``
        is the translation's, mm).
    narrow_far : float or None
        Axis "both": the narrowing candidates also lie this many flanks from the
        estimate (``narrow_far * flank`` in translation, ``narrow_far * rotation_flank``
        turned about the shaft's middle and either end), besides those one flank away;
        the design takes them where they narrow the intervals more per window.  A bin's
        residual is shared by windows at nearby elevations (``profile_corr``), so a
        window farther out can tell more than one beside those seen.  Offered only once
        the profile model is fitted.  ``None`` (default): one flank only.  2 measured
        better on 100 fresh runs of the simulator's clean default preset, but worse under
        its realistic preset's tissue motion and noise (50 runs), so it is an option
        for clean conditions, not the default (docs/results.md).
    min_step_deg : float
        Axis "both": a rotation smaller than this (deg) is not worth a move (``min_step``
        is the translation's, mm).
    rotation_tolerance : float
        Axis "both": the run converges when the half-width of the rotation's interval
        is below this (deg) and the translation's below ``peak_tolerance`` (mm).
    combined_positions : int
        Axis "both": budget of windows, the final check included; when the next window
        would overrun it the probe goes to the estimate and the run ends with status
        ``"budget"`` (when the estimate moves on the way, the final move can cost one
        window more).  The echo's windows (``echo_refine``) come after it.
    shaft_tolerance : float or None
        Axis "both": the run also converges when the half-width of the interval of the
        imaged shaft's distance from the image plane, at both of its ends, is below this
        (mm): the needle is in the plane though the rotation about the probe's axis may
        still be uncertain (a short, steep shaft; docs/algorithm.md).  ``None``: only
        ``peak_tolerance`` and ``rotation_tolerance`` end the run.
    rotation_prior_sd : float or None
        Axis "both": standard deviation (deg) of a Gaussian prior on the aligned pose's
        rotation, centred on the start (the probe was aligned before it drifted).  Where
        the windows pin the rotation (sd well under a degree) it changes nothing; along
        a flat ridge (a short, steep shaft under noise) it keeps the estimate from
        wandering to the travel limit.  10 deg (half the default rotation travel,
        ``limits.max_travel_deg``): measured on a realistic tuning draw, it took the
        rotation's worst error from 9.7 to 4.2 deg.  ``None``: no prior.
    shaft_search : tuple of float
        Axis "both": while no window has located the shaft (the heatmaps show no needle,
        though the energy may pass the noise floor), the probe looks for it in
        translation at these multiples of ``probe_step`` from the start, nearest first,
        the side whose opening window had the more energy first, within the budget;
        the first window that locates the shaft ends the search.  Without a located
        shaft the model has only E_avg, which tissue motion flattens far from the
        needle: in realistic runs that started about 4 mm off the ridge (a steep needle
        turned far), following it ended 13-15 deg off.  ``()``: no search.  Needs
        ``pixel_mm``.
    pixel_mm : float or None
        Axis "both": lateral pixel size (mm) of the image, to place the imaged shaft
        (from :func:`~vibalign.energy.locate_needle`) along the probe's array; the
        simulator fills it in.  ``None``: the shaft is unknown and the model takes the
        image's full width.  Also sizes the ``region`` (square pixels assumed).
    region : {None, "shaft"}
        Where E is averaged (:class:`vibalign.energy.MeasureSettings`): ``None`` the whole
        image (or ``roi``), the paper's E_avg; ``"shaft"`` the pixels within
        ``region_mm`` of the shaft located in each window's own heatmap.  Under tissue
        motion the whole image's mean is nearly flat across poses while the shaft's
        region keeps its fall (measured in docs/results.md); needs ``pixel_mm``.
    region_mm : float
        Half width (mm) of the ``"shaft"`` region.
    prefer_line : bool
        Axis "translation" under ``region="shaft"``, every strategy but "paper" (on
        rotation it was measured no better, docs/results.md): a window whose heatmap
        shows no line (``locate_needle``'s confidence 0), once the run has seen one,
        counts at most the dimmest lined window's E less the threshold ``T``: it ranks
        below every window that shows the needle.  2.5-3 mm off the plane the line
        fades, while the tissue-motion background, which a region without a line
        follows, can read higher farther away (docs/results.md).  And when neither the
        start nor the probe step shows a line, strategies "flank" and "refine" look at
        the other side of the start before following E.
    profile_cv : float
        Axis "both": relative standard deviation of the energy of one lateral bin of the
        shaft's profile (a few hundred pixels of speckle and the landscape's bumps);
        the fit inflates it by the reduced chi-square when the residuals say more.
        0.18: the bins' residual about the model at the true centre, measured on
        simulated tuning draws (17-19 %, spatial: it hardly changes from window to
        window at one pose, and it is nearly independent from bin to bin); it also sets
        how much a candidate window is predicted to narrow the intervals.
    profile_corr, profile_corr_mm : float
        Axis "both": the share of ``profile_cv``'s variance that one bin's windows
        share when the image plane crosses that part of the shaft at nearby elevations
        ``u`` (distance from the needle plane), with correlation
        ``profile_corr * exp(-du^2 / (2 profile_corr_mm^2))``: the slab then passes the
        same tissue, so a window there adds little.  It enters the centres' covariance
        and each candidate window's predicted gain (not the estimate), so the run
        neither stops on a cluster of windows nor takes one more beside them.  Measured
        in the simulator: 0.75 at equal elevation, halving by 0.25 mm (``profile_corr_mm``
        0.2, the measured length); the closed loop is best at a share of 0.2-0.3 on the
        tuning draws (the covariance is also inflated by the reduced chi-square), and
        0.3 is the default.  0 treats every window as independent (before 2026-12-22).
    combined_model : {"profile", "ridge"}
        Axis "both": the model fitted to the windows: ``"profile"`` (the heatmap's energy
        along the shaft, per lateral bin) or ``"ridge"`` (E_avg only, with the shaft's
        extent as the lever arm).
    echo_refine : bool
        Left out: true (measured, docs/results.md, "The needle's echo" and "Axis both
        with the needle's echo"; false gives the runs of before, window for window).  Axis
        "both": where the model's stage ends, three windows translated by
        ``-echo_translation_step``, 0 and ``+echo_translation_step`` (their vertex puts
        the shaft's middle in the plane), then three turned by
        ``-echo_rotation_step``, 0 and ``+echo_rotation_step`` about the middle of the
        imaged shaft (the plane keeps crossing the shaft there, only its ends move),
        and the run ends at the vertex of their echo, turned about that middle: up to
        ``6 + 4 * echo_shifts + 2 * echo_rotation_widen`` windows beyond
        ``combined_positions``.  Strategies
        "flank" and "model", one axis ("paper" and "refine" ignore it): where the
        energy converges, take three
        windows at ``-echo_step``, 0 and ``+echo_step`` about its estimate and go to the
        vertex of the needle's own B-mode brightness there
        (:func:`~vibalign.energy.needle_echo`, in a band of ``echo_half_width_mm``
        about the shaft located in the most energetic window).  Near the plane the
        energy's peak is set by the tissue's speckle, the needle's echo by the needle
        (docs/algorithm.md, "The needle's echo").  Needs ``pixel_mm`` (:func:`restore`
        takes it from a source that reports it; without it the run goes without the
        echo and its session's ``meta["echo"]`` says why).  When the needle
        does not stand out of the tissue beside it (contrast below
        ``echo_min_contrast``) the run ends at the energy's estimate, as without.
    echo_step : float
        Spacing of the three echo windows (mm or deg; left out: 0.4 mm, 2 deg, about
        the echo's own width: closer windows see the curvature of its bumps).
    echo_rotation_step : float
        Axis "both": spacing (deg) of the three echo windows turned about the shaft's
        middle (2.0, as the one-axis rotation's ``echo_step``; 1.25 and 3.0 measured no
        better on the tuning draws, docs/results.md).
    echo_translation_step : float or None
        Axis "both": before the turn, three echo windows translated by
        ``-echo_translation_step``, 0 and ``+echo_translation_step`` (mm) about the
        model's estimate put the shaft's middle in the plane, and the turn is read
        there.  The echo couples the two: its peak in the turn moves 2.7-6.2 deg per mm
        of the middle's distance from the plane (``benchmarks/echo_coupling.py``), while
        in translation it is sharp (50-110 grey levels per mm squared) and hardly moves
        with the turn (0.002-0.07 mm per deg).  0.15 mm keeps the three on the echo's
        parabolic top (0.4 mm reaches its tissue floor).  ``None``: the turn alone.
    echo_noise_check : bool
        Axis "both": check the echo against its own noise
        (:attr:`~vibalign.energy.NeedleEcho.level_sd`, each window's): the turn's vertex,
        its standard error propagated from the three windows, must be within
        ``echo_rotation_max_sd``, and an end must exceed the middle by ``confidence_z``
        of their noise before the three move; else the run ends at the model's estimate.
        Tissue motion moves the echo: under the realistic preset its level varies
        0.2-1.1 grey levels between windows at a fixed pose (0.04-0.08 with the
        nuisances off), as much as a turn of a degree changes it.  (The one-axis
        rotation measured no better with such a check: docs/results.md.)
    echo_rotation_max_sd : float
        Axis "both": that largest standard error of the turn (deg).
    echo_rotation_widen : int
        Axis "both": a turn's three that cannot decide (flat within ``echo_min_span``,
        or, with ``echo_noise_check``, within their noise) are read again at twice
        the step about the same centre (its window kept: two windows more), at most this
        many times, before the run ends at the centre.  A steep needle's short shaft
        changes its echo little over +-2 deg; the span grows with the step squared.
        0 (the default): end at once.  1 measured (docs/results.md, "A wider turn"):
        0.54 -> 0.50 deg mean on 100 default-preset runs, 0.99 -> 0.95 on 60 realistic,
        in 0.4 and 1.3 windows more, but as many of the runs it changed ended farther
        as closer (15 of 34), so it is an option.
    echo_half_width_mm : float
        Half width (mm) of the band the echo is read in: the located line's error and
        the shaft's radius.
    echo_min_contrast : float
        The needle's echo must exceed the tissue beside it by this many robust
        standard deviations (:attr:`~vibalign.energy.NeedleEcho.contrast`) in every
        echo window, else the echo is not used.
    echo_min_span : float
        The three echo windows must differ by at least this much (grey levels of the
        8-bit B-mode, max less min), else the echo is flat there and the run ends at
        the energy's estimate.  1.0: below the least span of the triples about the
        needle plane measured in the simulator (1.05, rotation) and four to eight times
        the level's window-to-window noise (0.13-0.26 grey levels, docs/algorithm.md),
        so a flat echo passes less than once in a thousand.
    echo_in_place_of_flanks : bool
        Strategy "flank": read the echo as soon as the seek has bracketed the peak,
        instead of after probing the energy's flanks (which then are measured only
        where the echo cannot be read).  A window or so fewer and as close on the paired
        benchmark draws, but at the edge of visibility under the realistic disturbances
        with the whole image's E it lost a run the flanks kept (docs/results.md), so
        off by default.
    echo_shifts : int
        When an end of the three is the brightest, the three move by ``echo_step``
        towards it, at most this many times.
    limits : SafetyLimits
    """

    axis: Annotated[Axis, Field(strict=False)] = Axis.TRANSLATION
    strategy: Literal["flank", "model", "paper", "refine"] = "flank"
    probe_step: Annotated[_Positive | None, _axis_default("probe_step")] = None
    kp: Annotated[_Positive | None, _axis_default("kp")] = None
    threshold: _Positive = 0.03
    low_energy_fraction: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] = 0.2
    normalize: bool = True
    e_max: _Positive | None = None
    band: _Band = (1.5, 2.5)
    noise_band: _Band = (3.0, 6.0)
    signal_snr: _Positive = 3.0
    window_frames: Annotated[int, Field(ge=8)] = 60
    max_repeat_cv: _Positive = 0.1
    max_window_frames: Annotated[int, Field(ge=8)] = 240
    settle_s: _NonNegative = 0.1
    min_step: Annotated[_Positive | None, _axis_default("min_step")] = None
    max_step: Annotated[_Positive | None, _axis_default("max_step")] = None
    refine_iterations: Annotated[int, Field(ge=0)] = 2
    width: _Positive | None = None
    flank: Annotated[_Positive | None, _axis_default("flank")] = None
    flank_reuse: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.3
    max_iterations: Annotated[int, Field(ge=3)] = 30
    max_wall_s: _Positive = 300.0
    vibration_hz: _Positive = 2.0
    vibration_amplitude_deg: _Positive = 10.0
    roi: _Roi | None = None
    trim: Annotated[float, Field(ge=0, lt=0.5, allow_inf_nan=False)] = 0.0
    metric: Literal["paper", "tracked", "lockin", "tapered"] = "paper"
    motion: Literal["rigid", "displacement"] | None = None
    normalise_amplitude: bool = False
    amplitude_exponent: Annotated[float, Field(ge=0, allow_inf_nan=False)] = AMPLITUDE_EXPONENT
    repeat_cv: _NonNegative = 0.01
    landscape_cv: _NonNegative = 0.02
    floor_uncertainty: _NonNegative = 0.5
    width_prior_cv: _NonNegative = 0.3
    floor_fraction: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] | None = None
    floor_prior_sd: _Positive = 0.15
    drift_mm_per_s: Annotated[float, Field(ge=-1.0, le=1.0, allow_inf_nan=False)] = 0.0
    confidence_z: _Positive = 1.96
    peak_tolerance: Annotated[_Positive | None, _axis_default("peak_tolerance")] = None
    bracket_z: _Positive = 2.0
    design_widths: Annotated[tuple[_Positive, ...], Field(strict=False, min_length=1)] = (
        0.5,
        0.75,
        1.0,
        1.25,
        1.5,
    )
    grow: Annotated[float, Field(ge=1, allow_inf_nan=False)] = 1.5
    max_positions: Annotated[int, Field(ge=4)] = 9
    rotation_probe_step: _Positive = 5.0
    rotation_flank: _Positive = 5.0
    narrow_far: Annotated[float, Field(gt=1.0, allow_inf_nan=False)] | None = None
    min_step_deg: _Positive = 0.2
    rotation_tolerance: _Positive = 0.8
    combined_positions: Annotated[int, Field(ge=7)] = 14
    shaft_tolerance: _Positive | None = None
    rotation_prior_sd: _Positive | None = 10.0
    shaft_search: Annotated[tuple[_Positive, ...], Field(strict=False)] = (2.0, 3.0)
    pixel_mm: _Positive | None = None
    region: Literal["shaft"] | None = None
    region_mm: _Positive = 2.0
    prefer_line: bool = True
    profile_cv: _Positive = 0.18
    profile_corr: Annotated[float, Field(ge=0.0, lt=1.0)] = 0.3
    profile_corr_mm: _Positive = 0.2
    combined_model: Literal["profile", "ridge"] = "profile"
    echo_refine: Annotated[bool | None, _axis_default("echo_refine")] = None
    echo_step: Annotated[_Positive | None, _axis_default("echo_step")] = None
    echo_noise_check: bool = True
    echo_rotation_step: _Positive = 2.0
    echo_translation_step: _Positive | None = 0.15
    echo_rotation_max_sd: _Positive = 0.5
    echo_rotation_widen: Annotated[int, Field(ge=0)] = 0
    echo_half_width_mm: _Positive = 1.5
    echo_min_contrast: _NonNegative = 2.0
    echo_min_span: _NonNegative = 1.0
    echo_shifts: Annotated[int, Field(ge=0)] = 2
    echo_in_place_of_flanks: bool = False
    limits: Annotated[SafetyLimits, Field(strict=False)] = Field(default_factory=SafetyLimits)

    @model_validator(mode="before")
    @classmethod
    def _axis_defaults(cls, data: Any) -> Any:
        if not isinstance(data, dict):
            return data
        try:
            axis = Axis(data.get("axis", Axis.TRANSLATION))
        except ValueError:
            raise ConfigError(
                f"axis: expected 'translation', 'rotation' or 'both', got {data.get('axis')!r}"
            ) from None
        defaults = _AXIS_DEFAULTS[axis]
        data = {**data, **{k: v for k, v in defaults.items() if data.get(k) is None}}
        # a None written by to_dict for a field whose default is not None
        return {k: None if isinstance(v, str) and v == NONE_TEXT and _default_not_none(k) else v
                for k, v in data.items()}  # fmt: skip

    @field_validator("band", "noise_band")
    @classmethod
    def _ordered_band(cls, band: tuple[float, float]) -> tuple[float, float]:
        lo, hi = band
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
            raise ValueError("need 0 <= f_low < f_high (Hz)")
        return band

    @model_validator(mode="after")
    def _within_limits(self) -> RestoreConfig:
        if self.motion is not None and self.metric in ("paper", "tapered"):
            raise ConfigError(
                f"motion: needs metric 'tracked' or 'lockin' (metric {self.metric!r} takes none)"
            )
        if self.region is not None and self.trim:
            raise ConfigError("region: 'shaft' and trim exclude each other; give one")
        if self.motion == "displacement" and self.metric != "lockin":
            raise ConfigError("motion: 'displacement' needs metric 'lockin' (the motor readback)")
        if self.normalise_amplitude and self.metric != "lockin":
            raise ConfigError(
                "normalise_amplitude: needs metric 'lockin' (the amplitude from the readback)"
            )
        if self.min_step > self.max_step:
            raise ConfigError(f"min_step: {self.min_step} is larger than max_step {self.max_step}")
        first = self.axis.single[0]  # axis "both": the one-unit fields are the translation's
        cap, unit = self.limits.max_step(first), first.unit
        if self.max_step > cap:
            raise ConfigError(
                f"max_step: {self.max_step} {unit} exceeds the safety limit {cap}; "
                "lower max_step or raise limits"
            )
        if self.probe_step > cap:
            raise ConfigError(
                f"probe_step: {self.probe_step} {unit} exceeds the safety limit {cap}"
            )
        if self.axis is Axis.BOTH and self.rotation_probe_step > self.limits.max_step_deg:
            raise ConfigError(
                f"rotation_probe_step: {self.rotation_probe_step} deg exceeds the safety limit "
                f"{self.limits.max_step_deg}"
            )
        return self

    @property
    def uses_echo(self) -> bool:
        """Whether the run reads the needle's echo: ``echo_refine`` on one axis under
        strategy "flank" or "model" (the literal Algorithm 1, "refine" and axis "both"
        do not)."""
        return bool(self.echo_refine) and (
            self.axis is Axis.BOTH or self.strategy in ("flank", "model")
        )

    @property
    def needs_pixel_mm(self) -> bool:
        """Whether a run needs ``pixel_mm``: axis "both", a ``region`` or the echo."""
        return self.axis is Axis.BOTH or self.region is not None or self.uses_echo

    @property
    def flank_distance(self) -> float:
        """Flank probe distance actually used (``flank``, set or defaulted)."""
        return float(self.flank)

    # -- conversions -----------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain data (str, float, int, bool, lists, dicts); ``None`` fields are left out,
        except where ``None`` is not the field's default (``rotation_prior_sd=None``: no
        prior): those are written as the text :data:`NONE_TEXT`, which TOML can hold
        and :meth:`from_dict` reads back as ``None``."""
        out = self.model_dump(mode="json", exclude_none=True)
        for name in type(self).model_fields:
            if getattr(self, name) is None and _default_not_none(name):
                out[name] = NONE_TEXT
        return out

    def to_json(self) -> str:
        """JSON text readable by :meth:`from_json`: :meth:`to_dict`, with JSON's null for
        a ``None`` that is not the field's default."""
        import json

        out = {k: None if v == NONE_TEXT and _default_not_none(k) else v
               for k, v in self.to_dict().items()}  # fmt: skip
        return json.dumps(out, indent=2)

    @classmethod
    def from_toml(cls, path: str | Path) -> RestoreConfig:
        """Read a TOML file; settings may sit at top level or under ``[restore]``."""
        if sys.version_info >= (3, 11):
            import tomllib
        else:  # pragma: no cover
            import tomli as tomllib
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{path}: not valid TOML ({exc})") from None
        if "restore" in data and isinstance(data["restore"], dict):
            data = data["restore"]
        return cls.from_dict(data)

    def to_toml(self, path: str | Path, *, comment: str | None = None) -> Path:
        """Write the configuration as TOML (readable by :meth:`from_toml`)."""
        import tomli_w

        path = Path(path)
        text = tomli_w.dumps({"restore": self.to_dict()})
        if comment:
            text = "".join(f"# {line}\n" for line in comment.splitlines()) + text
        path.write_text(text, encoding="utf-8")
        return path


def relative_to_drift(cfg: RestoreConfig, position: float, elapsed_s) -> float:
    """A window's translation as the controller reads it: relative to the needle plane
    drifting at ``cfg.drift_mm_per_s`` since the run started (unchanged without a
    drift, a time, on the rotation axis or for strategy "paper").

    Moves stay relative, so a target found in these coordinates is reached by the same
    move from the current window (the plane moves ``drift * (a move and a window)``,
    a few um, before the probe gets there).
    """
    v = cfg.drift_mm_per_s
    if not v or elapsed_s is None or cfg.axis is Axis.ROTATION or cfg.strategy == "paper":
        return position
    return position - v * float(elapsed_s)
