"""Calibration: sweep offsets, fit the attenuation curve, derive Kp, E_max and T."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._errors import InputError
from .._types import Axis, ProbeMove
from ..energy import measure
from ._config import RestoreConfig, clip_move
from ._controller import attenuation_model
from ._loop import axis_position, measure_settings

__all__ = ["CalibrationResult", "attenuation_model", "calibrate", "fit_attenuation", "fit_drift"]

#: Windows measured at every calibration offset (``calibrate(windows_per_offset=...)``).
#: Under the realistic preset's 11-18 % window-to-window CV one window per offset put the
#: fitted width at 2-3x the noise-free one (docs/results.md); the mean of several, taken
#: in sweeps of alternating direction (so that slow drift and breathing average out over
#: the sweep instead of tilting it), brings it back.
WINDOWS_PER_OFFSET = 3

#: The loosest width prior calibration hands strategy "model" (relative sd): a width
#: known worse than this is left almost free (the fit's own bounds still hold it).
MAX_WIDTH_PRIOR_CV = 1.0

_DEFAULT_OFFSETS = {
    Axis.TRANSLATION: (-3.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 3.0),
    Axis.ROTATION: (-12.5, -7.5, -5.0, -2.5, 0.0, 2.5, 5.0, 7.5, 12.5),
}


def fit_attenuation(offsets, energies, sigma=None) -> dict[str, float]:
    """Fit :func:`attenuation_model` to measured energies (scipy.optimize.curve_fit).

    Parameters
    ----------
    offsets, energies : (N,) array_like
        N >= 4 positions and their E_avg.
    sigma : (N,) array_like or None
        Standard deviation of each energy (weights of the fit); ``None``: equal.

    Returns
    -------
    params : dict
        ``floor``, ``amplitude``, ``center``, ``width``, ``width_sd`` (its standard error,
        from the fit's covariance scaled by the residuals) and ``rms`` (residual).
    """
    from scipy.optimize import curve_fit

    x = np.asarray(offsets, dtype=float)
    y = np.asarray(energies, dtype=float)
    if x.shape != y.shape or x.ndim != 1 or x.size < 4:
        raise InputError("fit_attenuation: need at least 4 (offset, energy) pairs of equal length")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise InputError("fit_attenuation: offsets and energies must be finite")
    span = float(np.ptp(x)) or 1.0
    i = int(np.argmax(y))
    p0 = [float(y.min()), float(y.max() - y.min()) or 1.0, float(x[i]), span / 4]
    lo = [0.0, 0.0, float(x.min()) - span, span / 100]
    hi = [np.inf, np.inf, float(x.max()) + span, 4 * span]
    p0[0] = min(max(p0[0], lo[0]), 1e300)
    try:
        popt, pcov = curve_fit(
            attenuation_model, x, y, p0=p0, bounds=(lo, hi), maxfev=10000, sigma=sigma
        )
    except (RuntimeError, ValueError) as exc:
        raise InputError(f"fit_attenuation: the attenuation curve did not fit ({exc})") from None
    rms = float(np.sqrt(np.mean((attenuation_model(x, *popt) - y) ** 2)))
    return {
        "floor": float(popt[0]),
        "amplitude": float(popt[1]),
        "center": float(popt[2]),
        "width": float(popt[3]),
        "width_sd": float(math.sqrt(pcov[3, 3])) if np.isfinite(pcov[3, 3]) else math.inf,
        "rms": rms,
    }


def fit_drift(offsets, times, energies, sigma=None, *, start=None) -> dict[str, float]:
    """Fit the attenuation curve with a centre that moves at a constant rate.

    ``E = floor + amplitude * exp(-(x - center - drift * (t - t_mid))^2 / (2 width^2))``
    (scipy.optimize.curve_fit), ``t_mid`` the middle of the windows' times.  The sweeps
    of alternating direction see the curve at each offset early and late, which is what
    separates a drift from the curve's shape.

    Parameters
    ----------
    offsets, times, energies : (N,) array_like
        Every window: its position, its time (s) and its E_avg; N >= 6.
    sigma : (N,) array_like or None
        Standard deviation of each energy.
    start : dict or None
        :func:`fit_attenuation` parameters to start from (default: fitted here).

    Returns
    -------
    params : dict
        ``drift`` (axis units per second), ``drift_sd`` (its standard error, from the
        covariance scaled by the residuals), ``center`` (at ``t_mid``), ``width``,
        ``t_mid``.
    """
    from scipy.optimize import curve_fit

    x, t, y = (np.asarray(v, dtype=float) for v in (offsets, times, energies))
    if not (x.shape == t.shape == y.shape) or x.ndim != 1 or x.size < 6:
        raise InputError(
            "fit_drift: need at least 6 (offset, time, energy) triples of equal length"
        )
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
        raise InputError("fit_drift: offsets, times and energies must be finite")
    t_mid = 0.5 * float(t.min() + t.max())
    span_t = float(np.ptp(t))
    if span_t <= 0:
        raise InputError("fit_drift: the windows' times must differ")
    p = start if start is not None else fit_attenuation(x, y, sigma)
    span = float(np.ptp(x)) or 1.0

    def model(xt, floor, amplitude, center, width, drift):
        xx, tt = xt
        return attenuation_model(xx - drift * (tt - t_mid), floor, amplitude, center, width)

    p0 = [p["floor"], max(p["amplitude"], 1e-12), p["center"], p["width"], 0.0]
    vmax = 2.0 * span / span_t  # the centre crosses the sweep twice over: not a drift
    lo = [0.0, 0.0, float(x.min()) - span, span / 100, -vmax]
    hi = [np.inf, np.inf, float(x.max()) + span, 4 * span, vmax]
    p0 = [min(max(v, a + 1e-12 * (abs(a) + 1)), b) for v, a, b in zip(p0, lo, hi, strict=True)]
    try:
        popt, pcov = curve_fit(model, (x, t), y, p0=p0, bounds=(lo, hi), sigma=sigma, maxfev=10000)
    except (RuntimeError, ValueError) as exc:
        raise InputError(f"fit_drift: the drifting curve did not fit ({exc})") from None
    sd = float(math.sqrt(pcov[4, 4])) if np.isfinite(pcov[4, 4]) else math.inf
    return {
        "drift": float(popt[4]),
        "drift_sd": sd,
        "center": float(popt[2]),
        "width": float(popt[3]),
        "t_mid": t_mid,
    }


@dataclass(frozen=True)
class CalibrationResult:
    """What :func:`calibrate` measured and the configuration derived from it.

    Attributes
    ----------
    config : RestoreConfig
        ``kp``, ``e_max`` and ``threshold`` set from the measurements.
    offsets, energies : (N,) ndarray
        Measured sweep (offsets from the calibration's start pose).
        ``energies`` is the mean of the windows at each offset.
    repeat_energies : (R,) ndarray
        Repeated windows at the start pose (repeatability).
    fit : dict
        :func:`fit_attenuation` parameters.
    offset_windows : (N, K) ndarray or None
        Every window at every offset (K = ``windows_per_offset``).
    """

    config: RestoreConfig
    offsets: np.ndarray
    energies: np.ndarray
    repeat_energies: np.ndarray
    fit: dict[str, float] = field(default_factory=dict)
    offset_windows: np.ndarray | None = None

    def summary(self) -> dict[str, Any]:
        c = self.config
        return {
            "axis": c.axis.value,
            "kp": c.kp,
            "e_max": c.e_max,
            "threshold": c.threshold,
            "width": c.width,
            "drift_mm_per_s": c.drift_mm_per_s,
            "fit": dict(self.fit),
            "repeat_cv": float(np.std(self.repeat_energies) / np.mean(self.repeat_energies))
            if self.repeat_energies.size and np.mean(self.repeat_energies) > 0
            else math.nan,
            "repeat_cv_used": c.repeat_cv,
            "offsets": [float(v) for v in self.offsets],
            "energies": [float(v) for v in self.energies],
            "offset_windows": None
            if self.offset_windows is None
            else [[float(v) for v in row] for row in self.offset_windows],
        }


def pooled_cv(windows) -> float:
    """Window-to-window coefficient of variation pooled over poses.

    Parameters
    ----------
    windows : (N, K) array_like
        K >= 2 windows at each of N poses (a 1-D array is one pose).

    Returns
    -------
    cv : float
        ``sqrt(mean_i(var_i / mean_i^2))`` with ``ddof=1`` variances: the relative
        repeatability at any pose (poses whose mean is not positive are left out); 0
        when nothing can be pooled.
    """
    w = np.atleast_2d(np.asarray(windows, dtype=float))
    if w.shape[1] < 2:
        return 0.0
    mean = w.mean(axis=1)
    ok = mean > 0
    if not ok.any():
        return 0.0
    rel = w[ok].var(axis=1, ddof=1) / mean[ok] ** 2
    return float(math.sqrt(rel.mean()))


def _repeat_cv(repeat_energies, offset_windows=None) -> float:
    """The CV pooled over the repeats at one pose and the windows at each offset, each
    pose's relative variance weighted by its degrees of freedom."""
    rep = np.asarray(repeat_energies, dtype=float)
    groups = [rep] if rep.size > 1 else []
    if offset_windows is not None:
        ow = np.atleast_2d(np.asarray(offset_windows, dtype=float))
        if ow.shape[1] > 1:
            groups += list(ow)
    parts = [(pooled_cv(g[None, :]) ** 2, g.size - 1) for g in groups]
    dof = sum(d for _, d in parts)
    return math.sqrt(sum(v * d for v, d in parts) / dof) if dof > 0 else 0.0


def derive_gains(
    fit: dict[str, float], repeat_energies, *, axis: Axis, offset_windows=None
) -> dict[str, float]:
    """Kp, E_max and T from a fitted curve and repeated energies at one pose.

    ``E_max`` is the fitted peak (floor + amplitude).  ``Kp`` is the inverse of the mean
    slope of the *normalised* curve between the peak and two widths out (axis units per
    unit of normalised energy), so that ``Kp * dE`` after a step is about that step
    where the curve is steepest, and smaller near the peak.  ``T`` is three standard
    deviations of a difference of two windows, ``3 * sqrt(2) * std(E) / E_max``,
    bounded to [0.01, 0.2].  The flank distance of strategy "flank" is the width: one
    standard deviation from the peak is where the curve is steepest, so a flank energy
    there says most about where the centre is.  ``repeat_cv`` (the repeatability that
    strategy "model" weights windows by) is the CV pooled (:func:`pooled_cv`) over the
    repeated windows at the start and ``offset_windows`` (several windows at each
    offset), and ``floor_fraction`` (the prior on the model's floor) the fitted floor over
    ``E_max``.
    """
    e_max = fit["floor"] + fit["amplitude"]
    width = fit["width"]
    drop = fit["amplitude"] * (1.0 - math.exp(-2.0)) / e_max  # normalised, over 2 widths
    kp = 2.0 * width / drop if drop > 0 else None
    rep = np.asarray(repeat_energies, dtype=float)
    std = float(np.std(rep, ddof=1)) if rep.size > 1 else 0.0
    threshold = min(max(3.0 * math.sqrt(2.0) * std / e_max, 0.01), 0.2)
    repeat_cv = _repeat_cv(rep, offset_windows)
    out = {
        "e_max": e_max,
        "threshold": threshold,
        "width": width,
        "flank": width,
        "repeat_cv": repeat_cv,
        "floor_fraction": min(max(fit["floor"] / e_max, 0.0), 0.95) if e_max > 0 else 0.0,
        "width_cv": fit.get("width_sd", 0.0) / width if width > 0 else math.inf,
    }
    if kp is not None and math.isfinite(kp):
        out["kp"] = kp
    return out


def calibrate(
    robot,
    source,
    vibrator,
    *,
    axis: Axis | str = Axis.TRANSLATION,
    offsets: Sequence[float] | None = None,
    repeats: int = 6,
    windows_per_offset: int = WINDOWS_PER_OFFSET,
    config: RestoreConfig | None = None,
    sleep: Callable[[float], None] = time.sleep,
    return_to_start: bool = True,
    follow_drift: bool = False,
) -> CalibrationResult:
    """Sweep offsets around the current pose and derive a restoration configuration.

    Parameters
    ----------
    robot, source, vibrator : ProbeRobot, FrameSource, Vibrator
        The probe should start near the needle plane.
    axis : Axis
        ``"both"``: the translation sweep, whose width, floor fraction, repeatability,
        ``e_max`` and ``threshold`` the combined model uses (its rotation follows from the
        shaft's lever arm, seen in the heatmap), into an axis-"both" configuration.
    offsets : sequence of float or None
        Offsets from the current pose to visit (mm or deg); default a 9-point sweep
        (+-3 mm or +-12.5 deg).
    repeats : int
        Windows taken at the start pose for the repeatability of E (>= 2).
    windows_per_offset : int
        Windows measured at each offset (>= 1), in sweeps of alternating direction; the
        fit takes their mean, and their spread joins ``repeat_cv``.
    config : RestoreConfig or None
        Base configuration (window, band, limits...); its ``kp``, ``e_max``,
        ``threshold``, ``width``, ``flank``, ``repeat_cv`` and ``floor_fraction`` are
        replaced.
    sleep : callable
        Settle wait after each move.
    return_to_start : bool
        Move back to the start pose at the end.
    follow_drift : bool
        Axes "translation" and "both": hand the drift the sweeps measure
        (:func:`fit_drift`, shrunk by :func:`shrunk_drift`) to the controller as
        ``drift_mm_per_s``.  Off by default: in simulation it removed part of the
        lag it is for but did not make restorations more accurate (docs/results.md,
        "A drifting plane"); the estimate is in ``fit`` (``drift``, ``drift_sd``)
        either way.

    Returns
    -------
    result : CalibrationResult
    """
    axis = Axis(axis)
    if axis is Axis.BOTH:
        return _calibrate_both(
            robot,
            source,
            vibrator,
            offsets=offsets,
            repeats=repeats,
            config=config,
            sleep=sleep,
            return_to_start=return_to_start,
            follow_drift=follow_drift,
        )
    base = config if config is not None else RestoreConfig(axis=axis)
    if base.axis is not axis:
        base = base.replace(axis=axis)
    if repeats < 2:
        raise InputError("calibrate: repeats must be >= 2 to measure repeatability")
    if isinstance(windows_per_offset, bool) or int(windows_per_offset) != windows_per_offset:
        raise InputError("calibrate: windows_per_offset must be a whole number >= 1")
    if windows_per_offset < 1:
        raise InputError("calibrate: windows_per_offset must be >= 1")
    windows_per_offset = int(windows_per_offset)
    offs = list(_DEFAULT_OFFSETS[axis] if offsets is None else offsets)
    if len(offs) < 4:
        raise InputError("calibrate: need at least 4 offsets to fit the attenuation curve")
    travel = base.limits.max_travel(axis)
    if any(abs(o) > travel for o in offs):
        raise InputError(f"calibrate: offsets must stay within +-{travel:g} {axis.unit}")
    started = False
    if not vibrator.running:
        vibrator.start(frequency_hz=base.vibration_hz, amplitude_deg=base.vibration_amplitude_deg)
        started = True
    start = robot.pose()

    times: list[float | None] = []  # each window's mid time, in the order measured

    def measure_here() -> float:
        settings = measure_settings(base)
        batch = source.acquire(settings.window)
        stamps = batch.timestamps
        times.append(None if stamps is None else float(np.mean(stamps)))
        reference = None
        if settings.metric == "lockin" and stamps is not None:
            reference = vibrator.readback(float(stamps[0]) - 1.0 / batch.fs)
        return measure(batch, settings, reference=reference).energy

    def go_to(target: float) -> None:
        for _ in range(50):
            pos = axis_position(robot.pose(), start, axis)
            if abs(target - pos) < 1e-6:
                return
            sent, _ = clip_move(target - pos, pos, axis=axis, limits=base.limits)
            if sent == 0.0:
                return
            robot.move(ProbeMove.along(axis, sent))
            if base.settle_s:
                sleep(base.settle_s)

    order = sorted(offs)
    try:
        while True:
            times.clear()
            rep = np.array([measure_here() for _ in range(repeats)])
            seen_x: dict[float, list[float]] = {o: [] for o in order}
            seen_e: dict[float, list[float]] = {o: [] for o in order}
            seen_t: dict[float, list[float | None]] = {o: [] for o in order}
            for sweep in range(windows_per_offset):
                for off in order if sweep % 2 == 0 else order[::-1]:
                    go_to(off)
                    seen_x[off].append(axis_position(robot.pose(), start, axis))
                    seen_e[off].append(measure_here())
                    seen_t[off].append(times[-1])
            cv = _repeat_cv(rep, np.array([seen_e[o] for o in order]))
            # windows too short for the rig's disturbances: lengthen them and measure
            # again (decided on every window of the sweep, not on the few repeats)
            if cv <= base.max_repeat_cv or 2 * base.window_frames > base.max_window_frames:
                break
            base = base.replace(window_frames=2 * base.window_frames)
            go_to(0.0)
        if return_to_start:
            go_to(0.0)
    except BaseException:
        robot.stop()
        raise
    finally:
        if started:
            vibrator.stop()
    x = np.array([np.mean(seen_x[o]) for o in order])
    windows = np.array([seen_e[o] for o in order])
    e = windows.mean(axis=1)
    cv = pooled_cv(windows) if windows_per_offset > 1 else 0.0
    # weights: the pooled relative repeatability at each offset's mean (equal when unknown)
    sigma = cv * np.maximum(e, 1e-12 * max(float(e.max()), 1e-300)) if cv > 0 else None
    fit = fit_attenuation(x, e, sigma)
    gains = derive_gains(fit, rep, axis=axis, offset_windows=windows)
    kp = gains.get("kp", base.kp)
    drift = base.drift_mm_per_s
    if axis is Axis.TRANSLATION:
        fit.update(_sweep_drift(rep, times[:repeats], seen_x, seen_e, seen_t, order, cv, fit))
        if follow_drift:
            drift = shrunk_drift(fit.get("drift", 0.0), fit.get("drift_sd", math.inf))
    result_cfg = base.replace(
        kp=kp,
        e_max=gains["e_max"],
        threshold=gains["threshold"],
        width=gains["width"],
        flank=gains["flank"],
        repeat_cv=gains["repeat_cv"],
        floor_fraction=gains["floor_fraction"],
        drift_mm_per_s=drift,
        # the width prior is no tighter than the calibration knows the width
        width_prior_cv=min(max(base.width_prior_cv, gains["width_cv"]), MAX_WIDTH_PRIOR_CV),
    )
    return CalibrationResult(
        config=result_cfg,
        offsets=x,
        energies=e,
        repeat_energies=rep,
        fit=fit,
        offset_windows=windows,
    )


def shrunk_drift(drift: float, sd: float) -> float:
    """The drift handed to the controller: the estimate shrunk towards 0 by
    ``max(0, 1 - 1 / z^2)``, ``z = drift / sd`` (the empirical-Bayes posterior mean under
    a zero-mean normal prior whose variance is estimated as ``drift^2 - sd^2``), so an
    estimate within its noise adds no noise and a clear one is used nearly whole."""
    if not (math.isfinite(drift) and math.isfinite(sd)) or drift == 0.0:
        return 0.0
    if sd <= 0:
        return float(drift)
    keep = 1.0 - (sd / drift) ** 2
    return float(drift * keep) if keep > 0 else 0.0


def _sweep_drift(rep, rep_times, seen_x, seen_e, seen_t, order, cv, fit) -> dict[str, float]:
    """:func:`fit_drift` over every window of a calibration (the repeats at the start
    pose and each sweep's windows); ``{}`` when a window has no time or it does not fit."""
    x = [0.0] * len(rep) + [v for o in order for v in seen_x[o]]
    t = list(rep_times) + [v for o in order for v in seen_t[o]]
    e = list(rep) + [v for o in order for v in seen_e[o]]
    if len(x) < 6 or any(v is None for v in t) or np.ptp(np.asarray(t, float)) <= 0:
        return {}
    ea = np.asarray(e, float)
    sigma = cv * np.maximum(ea, 1e-12 * max(float(ea.max()), 1e-300)) if cv > 0 else None
    try:
        got = fit_drift(x, t, e, sigma, start=fit)
    except InputError:
        return {}
    return {"drift": got["drift"], "drift_sd": got["drift_sd"]}


def _calibrate_both(robot, source, vibrator, *, config, **kwargs) -> CalibrationResult:
    """``calibrate(axis="both")``: the translation sweep, its results in a "both" config.

    The combined model (:mod:`vibalign.control._combined`) needs the attenuation width
    in mm, the floor fraction and the repeatability; the translation sweep measures all
    three.  The rotation needs no sweep of its own: the model's rotation width is the
    translation width over the lever arm of the imaged shaft.
    """
    base = config if config is not None else RestoreConfig(axis=Axis.BOTH)
    if base.axis is not Axis.BOTH:
        base = base.replace(axis=Axis.BOTH)
    one = base.replace(axis=Axis.TRANSLATION, min_step=None, flank=None, peak_tolerance=None)
    cal = calibrate(robot, source, vibrator, axis=Axis.TRANSLATION, config=one, **kwargs)
    c = cal.config
    both = base.replace(
        e_max=c.e_max,
        threshold=c.threshold,
        width=c.width,
        flank=c.width,
        repeat_cv=c.repeat_cv,
        floor_fraction=c.floor_fraction,
        drift_mm_per_s=c.drift_mm_per_s,
        window_frames=c.window_frames,
        width_prior_cv=c.width_prior_cv,
    )
    return dataclasses.replace(cal, config=both)
