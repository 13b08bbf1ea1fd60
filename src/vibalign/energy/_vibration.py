"""Vibration energy that follows the real motor: frequency tracking and motor lock-in.

The paper's metric (:func:`bandpass_energy` + :func:`energy_metric`) keeps the FFT bins of
a fixed band.  With T = 60 frames at 30 Hz the band (1.5, 2.5) Hz holds one bin (2 Hz), so a
motor at 2.1 Hz leaks part of its energy out of the band and the metric follows the motor's
frequency instead of the alignment.  This module fits the vibration instead:

``tracked``
    estimates the vibration frequency from the frames (an aggregate least-squares
    periodogram over a pixel subset, zero padded, parabolic peak, then parabolic
    refinement of the exact least-squares fit), then fits per pixel
    ``x_t = c + a cos(w t) + b sin(w t)`` by least squares and takes the energy of the
    fitted sinusoid over the window.  On a bin it equals the paper's energy exactly (the
    LS fit is then the DFT coefficient).
``lockin``
    takes the motor's own angle signal ``reference = (t, angle_deg)`` (the vibrator's
    readback), fits its frequency, amplitude and phase, and demodulates every pixel at
    that phase.  A pixel's intensity is a memoryless function of the motor angle, so its
    fundamental is in phase (or anti-phase) with the motor; the quadrature component
    carries only motion that is not locked to the motor and noise, and is subtracted
    (``debias=True``), so those average out instead of adding energy.

The standard error of E comes from the per-pixel residual of the fit (its variance
``s2``: ``var(e) = 4 s2 (e + K s2)``), scaled by the spatial correlation of the noise measured
on the off-frequency spectrum of a central patch (neighbouring pixels share noise, so they are
not independent samples).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._errors import InputError
from ._core import (
    _as_frames,
    _bin_weights,
    _check_bins,
    _check_finite,
    _one_blas_thread,
    _project,
    band_bins,
    bandpass_energy,
    energy_metric,
    validate_band,
    validate_fs,
    validate_roi,
)

__all__ = [
    "AMPLITUDE_EXPONENT",
    "METHODS",
    "MOTIONS",
    "EnergyEstimate",
    "calibrate_amplitude_exponent",
    "estimate_frequency",
    "fit_reference",
    "tapered_band_energy",
    "validate_reference",
    "vibration_energy",
]

METHODS = ("tracked", "lockin", "paper", "tapered")
#: Options of ``motion``: none, undo rigid motion by interpolation, or resolve the response
#: by the measured displacement (lock-in).
MOTIONS = (None, "rigid", "displacement")
#: Default ``p`` of the amplitude normalisation ``E * (nominal / A)^p``: the local slope
#: d ln E / d ln A of the lock-in energy at the aligned pose, measured from readback
#: amplitude sweeps (8.5, 10, 11.5 deg, two windows each) on four simulated worlds
#: (preset "small", seeds 101-104): 0.64 +- 0.06.  Not 2 (a response linear in the angle):
#: at +-10 deg the tissue next to the needle moves by a good fraction of the ultrasound
#: wavelength, so its speckle responds like a phase modulation whose fundamental saturates
#: (J1 of the phase swing, slope 2 x J1'/J1 < 2).  Farther from the needle plane the motion
#: seen is smaller and the slope larger (0.84-0.90 at 1 mm, 1.3 at 2 mm in the same
#: sweeps).  Calibrate it per setup with :func:`calibrate_amplitude_exponent`.
AMPLITUDE_EXPONENT = 0.64

# Pixels used to estimate the frequency (a regular sub-grid); more only costs time.
_FREQ_PIXELS = 4096
# Zero-padding factor of the aggregate periodogram before the parabolic peak.
_PAD = 8
# Rounds of parabolic refinement of the frequency (the spacing shrinks 6x a round).
_REFINE_ROUNDS = 5
# Side of the central patch whose off-frequency spectrum measures the noise correlation.
_PATCH = 32
# Off-frequency bins used for the noise correlation (more only cost time).
_OFF_BINS = 6
# Largest lag (pixels) of the noise autocorrelation summed into the correlation area.
_MAX_LAG = 6


@dataclass(frozen=True)
class EnergyEstimate:
    """Result of :func:`vibration_energy`.

    Attributes
    ----------
    heatmap : (H, W) ndarray of float64
        Per-pixel vibration energy (squared intensity units, as :func:`bandpass_energy`).
    energy : float
        E, the mean of the heatmap (over ``roi`` if one was given).
    f_vib_hz : float
        Vibration frequency used: estimated from the frames (``tracked``, ``paper``),
        from the motor readback (``lockin``), or as given.
    stderr : float
        Standard error of ``energy`` from the noise measured in the window (not from the
        window-to-window changes of the motor, which no single window can see).
    method : str
        ``"tracked"``, ``"lockin"`` or ``"paper"``.
    amplitude_deg : float or None
        Motor amplitude measured from the reference (``lockin``), else None.
    normalised : bool
        Whether ``heatmap``/``energy`` were scaled by ``(nominal / amplitude)^2``.
    n_frames : int
        Window length.
    """

    heatmap: np.ndarray
    energy: float
    f_vib_hz: float
    stderr: float
    method: str
    amplitude_deg: float | None = None
    normalised: bool = False
    n_frames: int = 0
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        """Plain data (no heatmap), JSON-safe."""
        return {
            "method": self.method,
            "energy": float(self.energy),
            "f_vib_hz": float(self.f_vib_hz),
            "stderr": float(self.stderr),
            "amplitude_deg": None if self.amplitude_deg is None else float(self.amplitude_deg),
            "normalised": bool(self.normalised),
            "n_frames": int(self.n_frames),
        }


# --------------------------------------------------------------------------------------
# validation
# --------------------------------------------------------------------------------------
def _frame_times(timestamps, t: int, fs: float) -> np.ndarray:
    if timestamps is None:
        return np.arange(t) / fs
    ts = np.asarray(timestamps, dtype=np.float64).ravel()
    if ts.shape != (t,):
        raise InputError(f"timestamps: expected {t} frame times, got {ts.size}")
    if not np.all(np.isfinite(ts)):
        raise InputError("timestamps: contain non-finite values; give the frame times in s")
    if np.any(np.diff(ts) <= 0):
        raise InputError("timestamps: frame times must increase strictly; sort or fix them")
    return ts


def validate_reference(reference, *, name: str = "reference") -> tuple[np.ndarray, np.ndarray]:
    """Check a motor readback ``(t, angle_deg)`` and return it as two float arrays.

    Accepts a pair of 1-D arrays or an ``(N, 2)`` array; times must increase strictly.
    """
    try:
        if isinstance(reference, np.ndarray) and reference.ndim == 2:
            if reference.shape[1] != 2:
                raise ValueError
            t, a = reference[:, 0], reference[:, 1]
        else:
            t, a = reference
        t = np.asarray(t, dtype=np.float64).ravel()
        a = np.asarray(a, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise InputError(
            f"{name} must be (t, angle_deg): two 1-D arrays or an (N, 2) array"
        ) from None
    if t.shape != a.shape:
        raise InputError(f"{name}: {t.size} times but {a.size} angles; give one angle per time")
    if t.size < 4:
        raise InputError(f"{name}: needs at least 4 samples (t, angle_deg), got {t.size}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(a))):
        raise InputError(f"{name}: contains non-finite values; drop or interpolate them")
    if np.any(np.diff(t) <= 0):
        i = int(np.argmax(np.diff(t) <= 0))
        raise InputError(
            f"{name} timestamps are not monotonic (sample {i + 1} at {t[i + 1]:.6g} s follows "
            f"{t[i]:.6g} s); sort the readback by time and drop duplicates"
        )
    return t, a


# --------------------------------------------------------------------------------------
# least squares at one frequency
# --------------------------------------------------------------------------------------
def _regressors(times: np.ndarray, omega: float, phase: float = 0.0) -> np.ndarray:
    """(3, T): 1, sin(w t + phase), cos(w t + phase)."""
    arg = omega * times + phase
    return np.stack([np.ones_like(times), np.sin(arg), np.cos(arg)])


def _coefficients(proj: np.ndarray, gram: np.ndarray) -> np.ndarray:
    """LS coefficients ``G^-1 proj`` (3, P); the 3 x 3 inverse is well conditioned."""
    return np.linalg.inv(gram) @ proj


def _residual_variance(xs: np.ndarray, r: np.ndarray, gram: np.ndarray):
    """Per-pixel LS coefficients and residual variance of the (T, P) subset ``xs``."""
    proj = r @ xs
    coef = _coefficients(proj, gram)
    rss = np.maximum(np.einsum("tp,tp->p", xs, xs) - np.einsum("kp,kp->p", coef, proj), 0.0)
    return coef, rss / max(xs.shape[0] - r.shape[0], 1)


def _sinusoid_energy(coef: np.ndarray, gram: np.ndarray) -> np.ndarray:
    """Energy over the window of the fitted ``a sin + b cos`` (the mean excluded)."""
    g = gram[1:3, 1:3]
    a, b = coef[1], coef[2]
    e = a * a
    e *= g[0, 0]
    ab = a * b
    ab *= 2.0 * g[0, 1]
    e += ab
    np.multiply(b, b, out=ab)
    ab *= g[1, 1]
    e += ab
    return e


def _ls_power_many(xs: np.ndarray, times: np.ndarray, freqs: np.ndarray) -> np.ndarray:
    """Aggregate explained sum of squares of the LS fit at each frequency (Hz).

    Maximising it minimises the residual; ``xs`` (T, P) has zero mean per column, so the
    fit's mean term explains nothing and only the sine/cosine pair is solved for.
    """
    arg = 2.0 * np.pi * np.outer(freqs, times)
    rows = np.concatenate([np.sin(arg), np.cos(arg)])  # (2F, T)
    with _one_blas_thread():
        proj = rows @ xs  # (2F, P)
    nf = len(freqs)
    out = np.empty(nf)
    for i in range(nf):
        r = _regressors(times, 2.0 * np.pi * freqs[i])
        ginv = np.linalg.inv(r @ r.T)[1:, 1:]  # the mean is zero: only its effect on G
        ps, pc = proj[i], proj[nf + i]
        out[i] = (
            ginv[0, 0] * np.dot(ps, ps)
            + 2.0 * ginv[0, 1] * np.dot(ps, pc)
            + ginv[1, 1] * np.dot(pc, pc)
        )
    return out


def _subset(x: np.ndarray, n_pixels: int = _FREQ_PIXELS) -> np.ndarray:
    """(T, P) float64, a regular sub-grid of at most ``n_pixels`` pixels, mean removed."""
    t, h, w = x.shape
    step = max(1, math.ceil(math.sqrt(h * w / n_pixels)))
    xs = x[:, step // 2 :: step, step // 2 :: step].reshape(t, -1).astype(np.float64)
    return xs - xs.mean(axis=0)


def estimate_frequency(series, times, band) -> float:
    """Frequency (Hz) of the strongest sinusoid within ``band`` in the (T, P) ``series``.

    The aggregate periodogram (sum over the P columns) is evaluated on a grid zero-padded
    ``8x`` finer than ``1/T`` over the band, its peak refined by a parabola through the
    three highest grid values and then by successive parabolic interpolation of the exact
    aggregate least-squares energy (which, unlike the periodogram, accounts for the mean and the
    negative-frequency image).  The result lies in ``[band[0], band[1]]``.
    """
    xs = np.asarray(series, dtype=np.float64)
    if xs.ndim == 1:
        xs = xs[:, None]
    times = np.asarray(times, dtype=np.float64)
    lo, hi = float(band[0]), float(band[1])
    duration = float(times[-1] - times[0]) * xs.shape[0] / max(xs.shape[0] - 1, 1)
    df = 1.0 / (duration * _PAD)
    n_grid = max(3, math.ceil((hi - lo) / df) + 1)
    grid = np.linspace(lo, hi, n_grid)
    arg = 2.0 * np.pi * np.outer(grid, times - times[0])
    with _one_blas_thread():
        c = np.cos(arg) @ xs
        s = np.sin(arg) @ xs
    power = np.sum(c * c + s * s, axis=1)
    k = int(np.argmax(power))
    step = grid[1] - grid[0]
    f0 = grid[k]
    if 0 < k < n_grid - 1:
        y0, y1, y2 = power[k - 1], power[k], power[k + 1]
        den = y0 - 2.0 * y1 + y2
        if den < 0:
            f0 = grid[k] + 0.5 * step * (y0 - y2) / den
    # successive parabolic interpolation of the exact LS energy around the peak: three
    # points per round in one matrix product, the spacing shrinking 6x a round
    t_rel = times - times[0]
    f = min(max(f0, lo), hi)
    h = 0.5 * step
    for _ in range(_REFINE_ROUNDS):
        fr = np.clip(np.array([f - h, f, f + h]), lo, hi)
        p = _ls_power_many(xs, t_rel, fr)
        den = p[0] - 2.0 * p[1] + p[2]
        if fr[0] < f < fr[2] and den < 0:
            f = f + 0.5 * h * (p[0] - p[2]) / den
            f = min(max(f, fr[0]), fr[2])
        else:
            f = float(fr[int(np.argmax(p))])
        h /= 6.0
    return float(f)


# --------------------------------------------------------------------------------------
# the reference (motor readback)
# --------------------------------------------------------------------------------------
def fit_reference(reference, times: np.ndarray, band, *, fs: float):
    """Frequency (Hz), amplitude (deg) and phase (rad) of the motor over the window.

    ``reference`` is ``(t, angle_deg)`` on the clock of ``times``.  The motor angle is
    modelled as ``c + A sin(2 pi f t + phase)`` over the reference samples that fall in
    the window (half a frame period of margin).  Raises :class:`~vibalign.InputError` if
    the reference does not cover the window or its frequency lies outside ``band``.
    """
    t_ref, ang = validate_reference(reference)
    half = 0.5 / fs
    t0, t1 = float(times[0]), float(times[-1])
    if t_ref[0] > t0 + half or t_ref[-1] < t1 - half:
        raise InputError(
            f"reference covers {t_ref[0]:.3f}-{t_ref[-1]:.3f} s but the frames span "
            f"{t0:.3f}-{t1:.3f} s; record the motor readback over the whole window "
            "(same clock as the frame timestamps)"
        )
    keep = (t_ref >= t0 - half) & (t_ref <= t1 + half)
    tr, ar = t_ref[keep], ang[keep]
    if tr.size < 4:
        # a sparse readback: interpolate it at the frame times
        tr, ar = times, np.interp(times, t_ref, ang)
    ar = ar - ar.mean()
    dur = max(tr[-1] - tr[0], 1e-9)
    rate = (tr.size - 1) / dur
    lo, hi = float(band[0]), float(band[1])
    # search well beyond the band so that a motor outside it is recognised as such
    search = (max(0.5 / dur, 0.25 * lo), max(min(0.45 * rate, 4.0 * hi), hi))
    f = estimate_frequency(ar, tr, search)
    if not lo <= f <= hi:
        raise InputError(
            f"reference: the motor runs at {f:.3g} Hz, outside the band ({lo:g}, {hi:g}) Hz; "
            "check the vibrator's frequency or widen --band"
        )
    r = _regressors(tr - t0, 2 * np.pi * f)
    coef, *_ = np.linalg.lstsq(r.T, ar, rcond=None)
    amp = float(math.hypot(coef[1], coef[2]))
    if not amp > 0:
        raise InputError("reference: the motor angle does not move; is the vibrator running?")
    # A sin(wt) + B cos(wt) = amp sin(wt + phase)
    phase = float(math.atan2(coef[2], coef[1]))
    return f, amp, phase


def calibrate_amplitude_exponent(amplitudes_deg, energies) -> float:
    """``p`` of ``E ~ A^p`` from an amplitude sweep: the least-squares slope of ln E on ln A.

    Parameters
    ----------
    amplitudes_deg : (N,) array_like
        Motor amplitudes measured from the readback (``EnergyEstimate.amplitude_deg``),
        at least two distinct values, e.g. windows at 85, 100 and 115 % of the nominal
        amplitude at a fixed pose near alignment.
    energies : (N,) array_like
        The (unnormalised) energies of those windows, > 0.

    Returns
    -------
    p : float
        Pass it as ``amplitude_exponent``.
    """
    a = np.asarray(amplitudes_deg, dtype=np.float64).ravel()
    e = np.asarray(energies, dtype=np.float64).ravel()
    if a.shape != e.shape or a.size < 2:
        raise InputError("calibrate_amplitude_exponent: give one energy per amplitude (>= 2)")
    if not (np.all(np.isfinite(a)) and np.all(a > 0)):
        raise InputError("calibrate_amplitude_exponent: amplitudes must be finite and > 0 deg")
    if not (np.all(np.isfinite(e)) and np.all(e > 0)):
        raise InputError(
            "calibrate_amplitude_exponent: energies must be finite and > 0; measure the "
            "sweep where the vibration is visible (near the needle plane)"
        )
    la = np.log(a)
    if np.ptp(la) < 1e-6:
        raise InputError(
            "calibrate_amplitude_exponent: all amplitudes are equal; sweep the motor "
            "amplitude (e.g. 85, 100, 115 % of nominal)"
        )
    return float(np.polyfit(la, np.log(e), 1)[0])


# --------------------------------------------------------------------------------------
# uncertainty
# --------------------------------------------------------------------------------------
def _noise_correlation_area(
    x: np.ndarray, t_rel: np.ndarray, r: np.ndarray, f_hz: float, fs: float
) -> float:
    """Effective number of pixels sharing one noise sample (>= 1).

    Measured on a central patch: the residual of the sinusoid fit (regressors ``r``) is
    transformed over time, and the spatial autocorrelation of its off-frequency
    coefficients (away from DC, the vibration and its first harmonics) is squared and
    summed within +-6 pixels.  It scales the variance of a pixel mean.
    """
    t, h, w = x.shape
    ph, pw = min(h, _PATCH), min(w, _PATCH)
    if ph < 4 or pw < 4 or t < 8:
        return 1.0
    y0, x0 = (h - ph) // 2, (w - pw) // 2
    patch = x[:, y0 : y0 + ph, x0 : x0 + pw].reshape(t, -1).astype(np.float64)
    # the pseudo-inverse of the small design, not lstsq: LAPACK's gelsd is slow for many
    # right-hand sides (measured 60 ms against 1 ms for a 32 x 32 patch)
    coef = np.linalg.pinv(r.T) @ patch
    resid = (patch - r.T @ coef).reshape(t, ph, pw)
    spec = np.fft.rfft(resid, axis=0)
    freqs = np.fft.rfftfreq(t, 1.0 / fs)
    width = 1.5 * fs / t
    off = freqs > max(2 * width, 0.5 * f_hz)
    for m in (1, 2, 3):
        off &= np.abs(freqs - m * f_hz) > width
    if t % 2 == 0:
        off[-1] = False  # the Nyquist bin is real
    if not off.any():
        return 1.0
    z = spec[np.flatnonzero(off)[:_OFF_BINS]]  # (K, ph, pw) complex
    z = z - z.mean(axis=(1, 2), keepdims=True)
    # autocorrelation by FFT (zero padded: no wrap-around)
    fz = np.fft.fft2(z, s=(2 * ph, 2 * pw))
    ac = np.fft.ifft2(np.abs(fz) ** 2).real.sum(axis=0)
    if not ac[0, 0] > 0:
        return 1.0
    # lags that still pair pixels inside the patch (a small image has fewer than _MAX_LAG)
    my, mx = min(_MAX_LAG, ph - 1), min(_MAX_LAG, pw - 1)
    lag_y = np.r_[np.arange(my + 1), np.arange(-my, 0)]
    lag_x = np.r_[np.arange(mx + 1), np.arange(-mx, 0)]
    # pixel pairs at each lag, to turn the sums into correlations
    counts = np.outer(ph - np.abs(lag_y), pw - np.abs(lag_x))
    sums = ac[np.ix_(lag_y % (2 * ph), lag_x % (2 * pw))]
    rho = (sums / counts) / (ac[0, 0] / (ph * pw))
    return max(1.0, float(np.sum(rho**2)))


# --------------------------------------------------------------------------------------
# motion that is not the motor's
# --------------------------------------------------------------------------------------
# A nuisance peak must stand this many times above the median of the aggregate periodogram.
_NUISANCE_PEAK = 8.0
# Harmonics of a nuisance frequency modelled with it.
_NUISANCE_HARMONICS = 3


def _trend_rows(t_rel: np.ndarray) -> np.ndarray:
    """(2, T): a linear and a quadratic trend over the window (slow drift, breathing)."""
    span = max(float(t_rel[-1] - t_rel[0]), 1e-12)
    u = 2.0 * (t_rel - t_rel[0]) / span - 1.0
    return np.stack([u, 1.5 * u * u - 0.5])  # Legendre P1, P2


def _residual(xs: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``xs`` minus its least-squares fit on ``rows`` (plus a constant)."""
    r = np.vstack([np.ones(xs.shape[0]), rows])
    coef = np.linalg.pinv(r.T) @ xs  # as lstsq, much faster for many columns
    return xs - r.T @ coef


def _nuisance_frequency(xs, t_rel, fs, exclude) -> float | None:
    """The strongest periodic motion outside ``exclude`` (list of (lo, hi) Hz), or None.

    Searched on the aggregate periodogram of the detrended pixel subset from 0.75 cycles
    per window to 0.45 fs; a peak counts when it stands ``_NUISANCE_PEAK`` times above the
    median of the periodogram.
    """
    duration = float(t_rel[-1] - t_rel[0]) * len(t_rel) / max(len(t_rel) - 1, 1)
    xd = _residual(xs, _trend_rows(t_rel))
    grid = np.arange(0.75 / duration, 0.45 * fs, 1.0 / (_PAD * duration))
    allowed = np.ones(grid.size, bool)
    for a, b in exclude:
        allowed &= (grid < a) | (grid > b)
    if allowed.sum() < 5:
        return None
    arg = 2.0 * np.pi * np.outer(grid, t_rel)
    with _one_blas_thread():
        c = np.cos(arg) @ xd
        sn = np.sin(arg) @ xd
    power = np.sum(c * c + sn * sn, axis=1)
    cand = np.where(allowed, power, -np.inf)
    k = int(np.argmax(cand))
    if not power[k] > _NUISANCE_PEAK * float(np.median(power[allowed])):
        return None
    step = grid[1] - grid[0]
    # refined like the vibration frequency (exact LS energy, parabolic steps)
    return estimate_frequency(xd, t_rel, (max(grid[0], grid[k] - step), grid[k] + step))


def _harmonic_rows(t_rel, f_n, fs, avoid_hz, min_sep_hz) -> np.ndarray:
    """(2K, T) sine/cosine rows at the harmonics of ``f_n`` below 0.45 fs, leaving out those
    closer than ``min_sep_hz`` to ``avoid_hz`` (the motor: they cannot be told apart)."""
    rows = []
    for m in range(1, _NUISANCE_HARMONICS + 1):
        f = m * f_n
        if f >= 0.45 * fs or (avoid_hz is not None and abs(f - avoid_hz) < min_sep_hz):
            continue
        arg = 2.0 * np.pi * f * t_rel
        rows += [np.sin(arg), np.cos(arg)]
    return np.array(rows).reshape(-1, len(t_rel))


# --------------------------------------------------------------------------------------
# the estimator
# --------------------------------------------------------------------------------------
def _taper_bins(t: int, fs: float, band) -> np.ndarray:
    """The rfft bins whose Hann main lobe (the bin +- one bin) lies inside the band."""
    lo, hi = band
    df = fs / t
    k = np.arange(1, t // 2 + 1)
    tol = 1e-9 * df
    bins = k[((k - 1) * df >= lo - tol) & ((k + 1) * df <= hi + tol)]
    if bins.size == 0:
        need = math.ceil(2.0 * fs / (hi - lo) - 1e-9)
        raise InputError(
            f"band ({lo:g}, {hi:g}) Hz is narrower than the tapered window's main lobe "
            f"(3 bins of fs/T = {df:g} Hz): use at least {need} frames or widen the band "
            f"to 2 fs/T = {2 * df:g} Hz"
        )
    return bins


def _taper_rows(t: int, fs: float, band):
    """(bins, (2K, T) Hann-weighted cosine then sine rows, per-bin weights).

    The weights scale the bins' power so that a sinusoid at the band's centre has the
    paper's energy ``T A^2 / 2`` (mean over its phase): exactly the paper's for a centre
    on a bin."""
    bins = _taper_bins(t, fs, band)
    n = np.arange(t)
    taper = 0.5 - 0.5 * np.cos(2.0 * np.pi * n / t)  # periodic Hann
    phase = 2.0 * np.pi * np.outer(bins, n) / t
    rows = np.vstack([np.cos(phase), -np.sin(phase)]) * taper
    weights = _bin_weights(bins, t)
    centre = np.pi * (band[0] + band[1]) * n / fs
    probe = np.stack([np.cos(centre), np.sin(centre)])  # unit sinusoids, two phases
    proj = rows @ probe.T  # (2K, 2)
    k = bins.size
    power = np.sum(weights[:, None] * (proj[:k] ** 2 + proj[k:] ** 2), axis=0).mean()
    weights = weights * (t / 2.0) / power
    return bins, rows, weights


def tapered_band_energy(frames, *, fs: float, band=(1.5, 2.5), channel_order: str = "rgb"):
    """Band energy of the Hann-tapered window: the paper's heatmap without its leakage.

    Per pixel, ``c sum_k |sum_t w_t x_t e^{-i 2 pi k t / T}|^2`` over the rfft bins ``k``
    whose main lobe lies inside the band (``f_low <= (k - 1) fs / T`` and
    ``(k + 1) fs / T <= f_high``; at T = 60 and 30 Hz the band (1.5, 2.5) Hz keeps the
    2 Hz bin), ``w`` the periodic Hann taper of the window, ``c`` such that a sinusoid at
    the band's centre has the paper's energy ``T A^2 / 2``.  The rectangular window of
    eqs. 1-2 leaks motion outside the band into it through sidelobes that fall as ``1/f``
    (and the leak changes with the motion's phase in each window); the taper's fall as
    ``1/f^3``.  Measured in the simulator (docs/energy.md), a 50-um heartbeat at 1.2 Hz
    makes the paper's E vary 12 % from window to window and this one 0.7 %.  The price:
    white noise counts 1.5 times (the taper's noise bandwidth), and a motor off the bin
    loses less than with the paper's window but still some (5 % at 0.1 Hz off a 0.5-Hz
    bin spacing, against 10-13 %); :func:`vibration_energy` ``method="tracked"`` follows it.

    Parameters
    ----------
    frames : (T, H, W) or (T, H, W, 3) array_like
        Frames over time, any real dtype, at a uniform rate.
    fs : float
        Frame rate in Hz.
    band : (2,) tuple of float
        ``(f_low, f_high)`` in Hz; at least two bins (``2 fs / T``) wide.
    channel_order : {"rgb", "bgr"}

    Returns
    -------
    heatmap : (H, W) ndarray of float64

    Raises
    ------
    InputError
        Everything :func:`bandpass_energy` refuses, and a band narrower than the taper's
        main lobe (with the window length that would fit).
    """
    fs = validate_fs(fs)
    band = validate_band(band, fs=fs)
    x = _as_frames(frames, channel_order=channel_order)
    t, h, w = x.shape
    bins, rows, weights = _taper_rows(t, fs, band)
    x2d = x.reshape(t, h * w)
    if bins.min() < 2:
        # the Hann taper has DC weight in bins 0 and 1: remove each pixel's mean first
        x2d = x2d - x2d.mean(axis=0, dtype=np.float64)
    with np.errstate(invalid="ignore", over="ignore"):
        proj = _project(x2d, rows)  # rows of bins >= 2 sum to zero: offsets cancel
    k = bins.size
    heat = np.zeros(h * w)
    for i in range(k):
        heat += weights[i] * (proj[i] ** 2 + proj[k + i] ** 2)
    return _check_finite(heat.reshape(h, w), x)


@functools.lru_cache(maxsize=16)
def _taper_noise_terms(t: int, fs: float, band: tuple[float, float]) -> tuple[float, float]:
    """``(gain, floor)`` of the tapered energy's variance ``4 s2 (gain e + floor s2)`` under
    white noise of variance ``s2``: the energy is the quadratic form ``x^T Q x``; its
    noise-only part has variance ``2 s2^2 tr(Q^2)`` and its signal-noise cross term at most
    ``4 s2 rho(Q) e`` (``rho`` the largest eigenvalue).  For the paper's rectangular
    window both are 1 per bin, giving its ``4 s2 (e + K s2)``.  The per-bin weights
    carry the normalisation to the band's centre."""
    _bins, rows, weights = _taper_rows(t, fs, band)
    wrows = rows * np.sqrt(np.concatenate([weights, weights]))[:, None]
    q = wrows.T @ wrows
    return float(np.linalg.eigvalsh(q)[-1]), float(np.sum(q * q) / 2.0)


def vibration_energy(
    frames,
    *,
    fs: float,
    band=(1.5, 2.5),
    method: str = "tracked",
    reference=None,
    timestamps=None,
    frequency_hz: float | None = None,
    normalise: bool = False,
    nominal_amplitude_deg: float = 10.0,
    amplitude_exponent: float = AMPLITUDE_EXPONENT,
    debias: bool = True,
    nuisance: bool = False,
    motion: str | None = None,
    inclusive: bool = False,
    roi=None,
    channel_order: str = "rgb",
) -> EnergyEstimate:
    """Vibration energy of a window of frames, following the motor's actual frequency.

    Parameters
    ----------
    frames : (T, H, W) or (T, H, W, 3) array_like
        Frames over time, any real dtype.
    fs : float
        Frame rate in Hz.
    band : (2,) tuple of float
        ``(f_low, f_high)`` in Hz: where the vibration frequency may lie (``tracked``
        searches it, ``lockin`` checks the motor against it, ``paper`` keeps its bins).
    method : {"tracked", "lockin", "paper"}
        ``"paper"`` is :func:`bandpass_energy` + :func:`energy_metric` unchanged.
        ``"tracked"`` estimates the frequency from the frames and fits a sinusoid per
        pixel; ``"lockin"`` demodulates each pixel at the motor phase of ``reference``;
        ``"tapered"`` is the paper's band energy of the Hann-tapered window
        (:func:`tapered_band_energy`: far less leakage of motion outside the band).
    reference : (t, angle_deg) pair of (N,) arrays or (N, 2) array, optional
        The motor readback (:meth:`Vibrator.readback`), on the clock of ``timestamps``.
        Required by ``lockin``, refused by ``tracked``; with ``paper`` it only serves
        ``normalise``.
    timestamps : (T,) array_like, optional
        Frame times in s (default ``n / fs``).  The fits use them, so non-uniform
        timing is handled exactly by ``tracked`` and ``lockin``.
    frequency_hz : float, optional
        Use this vibration frequency instead of estimating it (``tracked``).
    normalise : bool
        Multiply heatmap and E by ``(nominal_amplitude_deg / amplitude)^p`` with the
        motor amplitude measured from ``reference`` (needed) and ``p`` =
        ``amplitude_exponent``: a motor whose amplitude wanders 10 % then does not move
        the metric.
    nominal_amplitude_deg : float
        The amplitude the normalised E refers to (the paper's +-10 deg).
    amplitude_exponent : float
        ``p`` in the normalisation ``(nominal / amplitude)^p``: 2 for a small motion (the
        intensity change is linear in the angle); the default
        :data:`AMPLITUDE_EXPONENT` (0.64) is the slope measured at the aligned pose in the
        simulator, where the speckle response saturates.  Calibrate it per setup from an
        amplitude sweep with :func:`calibrate_amplitude_exponent`.
    debias : bool
        ``lockin`` only: subtract the quadrature energy (motion not locked to the motor and
        noise contribute equally to both components), so E is unbiased for them.  Pixel
        values may then be negative.
    nuisance : bool
        ``tracked``/``lockin``: also fit, jointly with the vibration, a quadratic trend
        (drift, breathing) and the strongest periodic motion found outside the vibration
        (e.g. a heartbeat and its harmonics, one of which may fall inside the band), so
        that its leakage does not count as vibration energy.
    motion : {None, "rigid", "displacement"}
        ``"rigid"``: first undo the rigid in-plane motion of the whole image (heartbeat,
        breathing) frame by frame (:func:`~vibalign.energy.compensate_rigid_motion`); the
        heatmap is then 0 within the largest shift of the border and E is the mean of the
        rest (or of ``roi``).  Costs about T FFTs of the image.
        ``"displacement"`` (``lockin`` only): measure the rigid motion the same way but do
        not move the frames; instead fit each pixel's mean and motor response as
        piecewise-linear functions of the measured displacement
        (:func:`~vibalign.energy.displacement_basis`) and take the energy of the whole
        fitted motor-locked part (see docs/energy.md).  Equals the plain lock-in when the
        tissue moves less than one knot spacing.
    inclusive : bool
        Band-edge rule of ``paper``.
    roi : (4,) tuple of int, optional
        ``(x, y, w, h)``: E is the mean over this region (the heatmap stays whole).
    channel_order : {"rgb", "bgr"}

    Returns
    -------
    EnergyEstimate

    Raises
    ------
    InputError
        Everything :func:`bandpass_energy` refuses, a reference given to ``tracked``, a
        missing reference for ``lockin``, a reference that does not cover the window, whose
        frequency lies outside the band or whose timestamps are not monotonic.
    """
    fs = validate_fs(fs)
    lo, hi = validate_band(band, fs=fs)
    if method not in METHODS:
        raise InputError(f"method must be one of {', '.join(METHODS)}; got {method!r}")
    if method == "tracked" and reference is not None:
        raise InputError(
            "method='tracked' estimates the frequency from the frames and takes no reference; "
            "use method='lockin' to use the motor readback"
        )
    if method == "lockin" and reference is None:
        raise InputError(
            "method='lockin' needs the motor readback: reference=(t, angle_deg) "
            "(Vibrator.readback(), or --reference FILE.csv)"
        )
    if normalise and reference is None:
        raise InputError("normalise=True needs reference=(t, angle_deg) to measure the amplitude")
    if not (math.isfinite(nominal_amplitude_deg) and nominal_amplitude_deg > 0):
        raise InputError(f"nominal_amplitude_deg must be > 0, got {nominal_amplitude_deg}")
    if motion not in MOTIONS:
        raise InputError(f"motion must be None, 'rigid' or 'displacement', got {motion!r}")
    if motion == "displacement" and method != "lockin":
        raise InputError(
            "motion='displacement' resolves the motor-locked response by tissue position and "
            "needs the motor phase: use method='lockin' with reference=(t, angle_deg)"
        )
    x = _as_frames(frames, channel_order=channel_order)
    t, h, w = x.shape
    if roi is not None:
        roi = validate_roi(roi, (h, w))
    border = 0
    if motion == "rigid":
        from ._motion import compensate_rigid_motion

        x, _shifts, border = compensate_rigid_motion(x)
        border = min(border, (min(h, w) - 1) // 2)
        if roi is None and border:
            roi = (border, border, w - 2 * border, h - 2 * border)
    basis = None
    motion_info: dict[str, Any] = {}
    if motion == "displacement":
        from ._motion import displacement_basis

        basis, minfo = displacement_basis(x)
        motion_info = {
            "motion_range_px": minfo["range_px"],
            "motion_knots": int(basis.shape[0]),
            "motion_spacing_px": minfo["spacing_px"],
        }
        if basis.shape[0] == 1:
            basis = None  # the tissue hardly moves: the plain lock-in
    times = _frame_times(timestamps, t, fs)
    t_rel = times - times[0]
    if frequency_hz is not None:
        frequency_hz = validate_fs(frequency_hz)
        if not lo <= frequency_hz <= hi:
            raise InputError(f"frequency_hz={frequency_hz:g} lies outside band ({lo:g}, {hi:g})")

    amp = None
    phase = 0.0
    if reference is not None:
        f_ref, amp, phase = fit_reference(reference, times, (lo, hi), fs=fs)
        # the phase was fitted on t - times[0]: the regressors below use the same origin
    x2d = x.reshape(t, h * w)
    xs = _subset(x)  # frequency estimate
    # the noise is measured on a sub-grid of the region E averages (a sum over pixels
    # is estimated from a regular sample of them)
    xv = xs if roi is None else _subset(x[:, roi[1] : roi[1] + roi[3], roi[0] : roi[0] + roi[2]])
    n_region = h * w if roi is None else roi[2] * roi[3]

    extra_rows = np.empty((0, t))
    f_nuisance = None
    duration = t / fs
    min_sep = 0.4 / duration
    if method == "lockin":
        f_vib = f_ref
    else:
        phase = 0.0
        f_vib = frequency_hz or estimate_frequency(xs, t_rel, (lo, hi))
    if method in ("tracked", "lockin") and nuisance:
        # alternate once: the nuisance frequency on what the vibration leaves, then the
        # vibration frequency (tracked) on what the nuisance and the trend leave
        for _ in range(2):
            motor = _regressors(t_rel, 2 * np.pi * f_vib, phase)[1:]
            exclude = [(m * f_vib - 0.5 / duration, m * f_vib + 0.5 / duration) for m in (1, 2, 3)]
            f_nuisance = _nuisance_frequency(_residual(xs, motor), t_rel, fs, exclude)
            if method != "tracked" or frequency_hz:
                break
            rows = _trend_rows(t_rel)
            if f_nuisance is not None:
                harm = _harmonic_rows(t_rel, f_nuisance, fs, None, 0.0)
                rows = np.vstack([rows, harm])
            f_vib = estimate_frequency(_residual(xs, rows), t_rel, (lo, hi))
        extra_rows = _trend_rows(t_rel)
        if f_nuisance is not None:
            harm = _harmonic_rows(t_rel, f_nuisance, fs, f_vib, min_sep)
            extra_rows = np.vstack([extra_rows, harm])
    if basis is not None:
        r, e, var = _displacement_lockin(
            x2d, xv, t_rel, 2 * np.pi * f_vib, phase, basis, extra_rows, debias
        )
        heat = e.reshape(h, w)
    else:
        r = np.vstack([_regressors(t_rel, 2 * np.pi * f_vib, phase), extra_rows])
        heat, var = _one_frequency_fit(x, x2d, xv, r, method, debias, fs, (lo, hi), inclusive)
    heat = _check_finite(np.ascontiguousarray(heat, dtype=np.float64), x)
    if border:
        heat = heat.copy()
        heat[:border] = 0.0
        heat[-border:] = 0.0
        heat[:, :border] = 0.0
        heat[:, -border:] = 0.0
    area = _noise_correlation_area(x, t_rel, r, f_vib, fs)
    scale = 1.0
    if normalise:
        scale = (nominal_amplitude_deg / amp) ** float(amplitude_exponent)
        heat = heat * scale
    heat.flags.writeable = False
    e_val = energy_metric(heat, roi=roi)
    # var(E) = sum of the pixel variances / N^2, the sum estimated from the sample
    var_sum = float(np.sum(var)) * n_region / var.size
    stderr = math.sqrt(max(var_sum, 0.0) * area) / n_region * scale
    return EnergyEstimate(
        heatmap=heat,
        energy=e_val,
        f_vib_hz=float(f_vib),
        stderr=stderr,
        method=method,
        amplitude_deg=None if amp is None else float(amp),
        normalised=bool(normalise),
        n_frames=t,
        extra={
            "noise_area_px": area,
            "phase_rad": float(phase),
            "nuisance_hz": f_nuisance,
            "regressors": int(r.shape[0]),
            **motion_info,
        },
    )


def _one_frequency_fit(x, x2d, xv, r, method, debias, fs, band, inclusive):
    """(heatmap (H, W), per-pixel variance on the subset) for the plain fits."""
    t, h, w = x.shape
    gram = r @ r.T
    coef_v, s2 = _residual_variance(xv, r, gram)
    if method == "tapered":
        heat = tapered_band_energy(x, fs=fs, band=band)
        e_v = tapered_band_energy(xv.reshape(t, 1, -1), fs=fs, band=band).ravel()
        gain, floor = _taper_noise_terms(t, fs, tuple(band))
        return heat, 4.0 * s2 * (gain * e_v + floor * s2)
    if method == "paper":
        bins = band_bins(t, fs, band, inclusive=inclusive)
        _check_bins(bins, t, fs, band, inclusive)
        heat = bandpass_energy(x, fs=fs, band=band, inclusive=inclusive)
        # the in-band energy of the sampled pixels, each bin adding its own noise term
        e_v = bandpass_energy(xv.reshape(t, 1, -1), fs=fs, band=band, inclusive=inclusive)
        return heat, 4.0 * s2 * (e_v.ravel() + bins.size * s2)
    # the LS coefficients of the sine and cosine are linear in the data: fold G^-1 into
    # the regressors and project once on two rows (as the paper's one-bin product)
    fit_rows = np.ascontiguousarray((np.linalg.inv(gram) @ r)[1:3])
    with np.errstate(invalid="ignore", over="ignore"):
        ab = _project(x2d, fit_rows)
    coef = (None, ab[0], ab[1])  # the mean's coefficient is not needed
    if method == "tracked":
        e = _sinusoid_energy(coef, gram)
        var = 4.0 * s2 * (_sinusoid_energy(coef_v, gram) + s2)
    else:
        # in phase (sin, the motor's own shape) and quadrature energy
        e = gram[1, 1] * coef[1] ** 2
        e_v = gram[1, 1] * coef_v[1] ** 2
        if debias:
            e = e - gram[2, 2] * coef[2] ** 2
            e_v = e_v - gram[2, 2] * coef_v[2] ** 2
        var = 4.0 * s2 * (np.maximum(e_v, 0.0) + (1.0 if debias else 0.5) * s2)
    return e.reshape(h, w), var


def _displacement_lockin(x2d, xv, t_rel, omega, phase, basis, extra_rows, debias):
    """Lock-in with the response resolved by tissue displacement (``motion="displacement"``).

    Each pixel is modelled as ``x_t = sum_k h_k(p_t) (c_k + I_k sin(w t + phase)) +
    Q cos(w t + phase) + extra rows``, with ``h_k`` the hat functions of the measured
    displacement ``p_t`` (``basis``, rows summing to 1): the mean intensity and the response
    to the motor may change with where the tissue under the pixel is.  The energy is that of
    the fitted in-phase part over the window, ``sum_t (sum_k I_k h_k sn_t)^2``, minus the
    quadrature energy scaled to the in-phase part's white-noise share (``debias``): a
    shifted speckle pattern keeps its response energy, so this stays what the motionless
    scene gives, whereas one coherent ``I`` over the window averages responses of different
    tissue and cancels.

    The quadrature part is one coefficient over the window, not one per knot: a pixel's
    response is a memoryless function of the motor angle, so it has no quadrature part at
    any displacement, and the quadrature term only measures noise for the debiasing.
    Resolved by knot, it also absorbs the part of the in-phase response (and of the motor
    harmonics) that the hats cannot represent (``h_k sin`` and ``h_k cos`` overlap where a
    hat localises in time), which the debiasing then removes as if it were noise: measured
    in the simulator (heartbeat 0.2 mm, worlds 3-8), one coefficient per knot left E
    10.5 % low on average, one for the window 5.9 % (same knots) and 3.0 % with the finer
    knots it allows (docs/energy.md).

    Returns ``(design (n, T), energy (P,), var (Pv,))``.
    """
    arg = omega * t_rel + phase
    hs = basis * np.sin(arg)
    hc = np.cos(arg)[None]
    k = basis.shape[0]
    r = np.vstack([basis, hs, hc, extra_rows])
    pinv = np.linalg.pinv(r.T)  # (n, T): the LS coefficients are pinv @ x
    a_i, a_q = hs @ hs.T, hc @ hc.T
    # white noise puts s2 * tr(A cov) into each part's fitted energy: the quadrature
    # energy is scaled to the in-phase part's noise share before it is subtracted
    cov = pinv @ pinv.T
    tr_i = float(np.trace(a_i @ cov[k : 2 * k, k : 2 * k]))
    tr_q = float(a_q[0, 0] * cov[2 * k, 2 * k])
    q_scale = tr_i / tr_q if tr_q > 0 else 1.0

    def energy(ci, cq):
        e = np.einsum("kp,kp->p", a_i @ ci, ci)
        if debias:
            e -= q_scale * a_q[0, 0] * cq[0] ** 2
        return e

    rows = np.ascontiguousarray(pinv[k : 2 * k + 1])
    with np.errstate(invalid="ignore", over="ignore"):
        c = _project(x2d, rows)
    e = energy(c[:k], c[k:])
    coef_v = pinv @ xv
    rss = np.maximum(np.einsum("tp,tp->p", xv, xv) - np.einsum("tp,tp->p", r.T @ coef_v, xv), 0.0)
    s2 = rss / max(xv.shape[0] - np.linalg.matrix_rank(r), 1)
    e_v = energy(coef_v[k : 2 * k], coef_v[2 * k : 2 * k + 1])
    var = 4.0 * s2 * (np.maximum(e_v, 0.0) + (1.0 if debias else 0.5) * tr_i * s2)
    return r, e, var


def _window_stderr(x, t_rel, r, gram, coef_e, method, debias, fs, f_vib):
    """Standard error of E for a window (same estimate as :func:`vibration_energy`)."""
    xs = _subset(x)
    coef_v, s2 = _residual_variance(xs, r, gram)
    if method == "tracked":
        var = 4.0 * s2 * (_sinusoid_energy(coef_v, gram) + s2)
    else:
        e_v = gram[1, 1] * coef_v[1] ** 2
        if debias:
            e_v = e_v - gram[2, 2] * coef_v[2] ** 2
        var = 4.0 * s2 * (np.maximum(e_v, 0.0) + (1.0 if debias else 0.5) * s2)
    area = _noise_correlation_area(x, t_rel, r, f_vib, fs)
    n = x.shape[1] * x.shape[2]
    return math.sqrt(max(float(np.sum(var)) * n / var.size, 0.0) * area) / n
