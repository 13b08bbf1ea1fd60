"""One measurement of a window of frames: heatmap, E_avg and noise floor.

Every loop (restore, record, calibrate, live energy, the simulator sweep) and the
offline replay measure a window through :func:`measure` (or, where a streaming estimator
already holds the heatmap, :func:`measure_heatmap`), so that a recorded energy can be
reproduced bit for bit from the recorded frames and :class:`MeasureSettings`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .._errors import InputError
from .._types import FrameBatch
from ._core import _project, bandpass_energy, energy_metric, validate_band
from ._locate import locate_needle
from ._vibration import AMPLITUDE_EXPONENT, METHODS, MOTIONS, vibration_energy

__all__ = [
    "MeasureSettings",
    "Measurement",
    "measure",
    "measure_heatmap",
    "noise_floor",
    "shaft_region",
]


@dataclass(frozen=True)
class MeasureSettings:
    """How a window of frames is turned into a heatmap and a number.

    Parameters
    ----------
    band : (2,) tuple of float
        Pass band in Hz (open interval, see :func:`~vibalign.energy.bandpass_energy`).
    roi : (4,) tuple of int or None
        ``(x, y, w, h)`` pixels the metric averages over (None: the whole image).
    trim : float
        Fraction of the most energetic pixels left out of E_avg (0: the paper's mean).
    noise_band : (2,) tuple of float or None
        Off-band used for the noise floor (Hz); None: no noise floor (``nan``).
    window : int
        Frames per measurement (what the loops acquire).
    metric : {"paper", "tracked", "lockin", "tapered"}
        How the heatmap is made: ``paper`` is :func:`~vibalign.energy.bandpass_energy`
        (eqs. 1-2, the default); ``tracked``, ``lockin`` and ``tapered`` are
        :func:`~vibalign.energy.vibration_energy` (the motor's own frequency from the
        frames, its phase from the vibrator's readback, or the paper's band energy of
        the Hann-tapered window).
    motion : {None, "rigid", "displacement"}
        Motion handling of :func:`~vibalign.energy.vibration_energy` (``tracked`` and
        ``lockin``; ``"displacement"`` needs ``lockin``): ``"displacement"`` keeps the
        lock-in energy under a heartbeat-like in-plane motion.
    normalise : bool
        ``lockin`` only: scale E by ``(nominal / measured amplitude)^amplitude_exponent``.
    amplitude_exponent : float
        ``p`` of the normalisation (default :data:`~vibalign.energy.AMPLITUDE_EXPONENT`,
        measured; calibrate with :func:`~vibalign.energy.calibrate_amplitude_exponent`).
    region : {None, "shaft"}
        ``None``: E is the mean over the image (or ``roi``), the paper's E_avg.
        ``"shaft"``: the mean over the pixels within ``region_px`` of the shaft that
        :func:`~vibalign.energy.locate_needle` finds in the window's own heatmap (inside
        ``roi``), and the noise floor over the same pixels.  Tissue motion (breathing)
        adds energy over the whole image while the vibration's is concentrated along the
        shaft, so the region keeps the fall of E with the misalignment that the whole
        image's mean loses (docs/energy.md).
    region_px : float
        Half width (pixels) of the ``"shaft"`` region.

    Notes
    -----
    The heatmap is computed by one private function of this module, so every loop and
    the replay measure alike under every metric.
    """

    band: tuple[float, float] = (1.5, 2.5)
    roi: tuple[int, int, int, int] | None = None
    trim: float = 0.0
    noise_band: tuple[float, float] | None = (3.0, 6.0)
    window: int = 60
    metric: str = "paper"
    motion: str | None = None
    normalise: bool = False
    amplitude_exponent: float = AMPLITUDE_EXPONENT
    region: str | None = None
    region_px: float = 0.0

    def __post_init__(self) -> None:
        if self.region not in (None, "shaft"):
            raise InputError(f"region must be None or 'shaft', got {self.region!r}")
        region_px = float(self.region_px)
        if self.region is not None:
            if not (math.isfinite(region_px) and region_px > 0):
                raise InputError(
                    f"region 'shaft' needs region_px > 0 (its half width in pixels), got "
                    f"{self.region_px!r}"
                )
            if self.trim:
                raise InputError("trim and region 'shaft' exclude each other: give one")
        object.__setattr__(self, "region_px", region_px)
        if self.metric not in METHODS:
            raise InputError(f"metric must be one of {', '.join(METHODS)}, got {self.metric!r}")
        if self.motion not in MOTIONS:
            raise InputError(f"motion must be None, 'rigid' or 'displacement', got {self.motion!r}")
        if self.motion is not None and self.metric in ("paper", "tapered"):
            raise InputError(
                f"motion needs metric='tracked' or 'lockin' (metric={self.metric!r} takes none)"
            )
        if self.motion == "displacement" and self.metric != "lockin":
            raise InputError("motion='displacement' needs metric='lockin' (the motor readback)")
        if self.normalise and self.metric != "lockin":
            raise InputError("normalise needs metric='lockin' (the amplitude from the readback)")
        p = float(self.amplitude_exponent)
        if not (math.isfinite(p) and p >= 0):
            raise InputError(f"amplitude_exponent must be finite and >= 0, got {p!r}")
        object.__setattr__(self, "amplitude_exponent", p)
        object.__setattr__(self, "normalise", bool(self.normalise))
        object.__setattr__(self, "band", validate_band(self.band))
        if self.roi is not None:
            roi = tuple(int(v) for v in self.roi)
            if len(roi) != 4:
                raise InputError(f"roi must be (x, y, w, h), got {self.roi!r}")
            object.__setattr__(self, "roi", roi)
        trim = float(self.trim)
        if not 0.0 <= trim < 1.0:
            raise InputError(f"trim must be in [0, 1), got {self.trim!r}")
        object.__setattr__(self, "trim", trim)
        if self.noise_band is not None:
            lo, hi = (float(v) for v in self.noise_band)
            object.__setattr__(self, "noise_band", (lo, hi))
        window = int(self.window)
        if window != self.window or window < 2:
            raise InputError(f"window must be at least 2 frames, got {self.window!r}")
        object.__setattr__(self, "window", window)

    @classmethod
    def from_config(cls, config: Mapping[str, Any]) -> MeasureSettings:
        """The settings stored in a session's configuration (``RestoreConfig.to_dict()``
        or a recording's config); missing keys take the defaults."""
        defaults = cls()
        roi = config.get("roi")
        noise_band = config.get("noise_band", defaults.noise_band)
        return cls(
            band=tuple(config.get("band", defaults.band)),
            roi=tuple(roi) if roi else None,
            trim=config.get("trim", defaults.trim),
            noise_band=tuple(noise_band) if noise_band is not None else None,
            window=config.get("window_frames", defaults.window),
            metric=config.get("metric", defaults.metric),
            motion=config.get("motion", defaults.motion),
            # a recording's settings say "normalise", a RestoreConfig "normalise_amplitude"
            normalise=config.get("normalise", config.get("normalise_amplitude", False)),
            amplitude_exponent=config.get("amplitude_exponent", defaults.amplitude_exponent),
            region=config.get("region"),
            region_px=_region_px(config),
        )

    def to_config(self) -> dict[str, Any]:
        """Plain data with the keys :meth:`from_config` reads."""
        out: dict[str, Any] = {
            "band": list(self.band),
            "trim": self.trim,
            "noise_band": None if self.noise_band is None else list(self.noise_band),
            "window_frames": self.window,
            "metric": self.metric,
        }
        # the motion and normalisation keys only when used: older sessions stay as they were
        if self.motion is not None:
            out["motion"] = self.motion
        if self.normalise:
            out["normalise"] = True
            out["amplitude_exponent"] = self.amplitude_exponent
        if self.region is not None:
            out["region"] = self.region
            out["region_px"] = self.region_px
        if self.roi is not None:
            out["roi"] = list(self.roi)
        return out


@dataclass(frozen=True)
class Measurement:
    """The result of measuring one window.

    Attributes
    ----------
    heatmap : (H, W) ndarray
        Per-pixel band energy.
    energy : float
        E_avg (equation 3) under ``settings.roi`` and ``settings.trim``.
    noise_floor : float
        Off-band noise floor of E_avg (see :func:`noise_floor`); ``nan`` when not
        computed or not computable.
    settings : MeasureSettings
        What produced these numbers.
    fs : float
        Frame rate of the window (Hz).
    n_frames : int
        Frames in the window.
    f_vib_hz : float
        The vibration frequency the ``tracked``/``lockin`` metric used (``nan`` for
        ``paper``).
    stderr : float
        Standard error of ``energy`` from the window itself (``tracked``/``lockin`` over
        the whole image without trim; ``nan`` otherwise).
    region : (H, W) ndarray of bool or None
        The pixels ``energy`` averages under ``settings.region`` (:func:`shaft_region`);
        None for the whole image or its roi.
    line_confidence : float
        Under ``settings.region``: the confidence of the line the region follows
        (:func:`locate_needle`; 0: the heatmap shows no line); ``nan`` otherwise.
    """

    heatmap: np.ndarray = field(repr=False)
    energy: float
    noise_floor: float
    settings: MeasureSettings
    fs: float
    n_frames: int
    f_vib_hz: float = math.nan
    stderr: float = math.nan
    region: np.ndarray | None = field(default=None, repr=False)
    line_confidence: float = math.nan
    line_px: tuple[tuple[float, float], tuple[float, float]] | None = None

    def has_signal(self, snr: float) -> bool:
        """False when E_avg is within ``snr`` times a finite noise floor."""
        return not (math.isfinite(self.noise_floor) and self.energy <= snr * self.noise_floor)


def _heatmap(
    batch: FrameBatch, fs: float, settings: MeasureSettings, reference
) -> tuple[np.ndarray, float, float]:
    """(heatmap, f_vib_hz, stderr) of one window under ``settings.metric``."""
    if settings.metric == "paper":
        return bandpass_energy(batch.frames, fs=fs, band=settings.band), math.nan, math.nan
    est = vibration_energy(
        batch.frames,
        fs=fs,
        band=settings.band,
        method=settings.metric,
        reference=reference if settings.metric == "lockin" else None,
        timestamps=batch.timestamps,
        motion=settings.motion,
        normalise=settings.normalise,
        amplitude_exponent=settings.amplitude_exponent,
    )
    stderr = est.stderr if settings.roi is None and settings.trim == 0 else math.nan
    return est.heatmap, float(est.f_vib_hz), float(stderr)


def _region_px(config: Mapping[str, Any]) -> float:
    """A configuration's region half width in pixels: ``region_px``, or a
    ``RestoreConfig``'s ``region_mm`` over its ``pixel_mm``."""
    if config.get("region_px") is not None:
        return float(config["region_px"])
    if config.get("region") and config.get("region_mm") and config.get("pixel_mm"):
        return float(config["region_mm"]) / float(config["pixel_mm"])
    return 0.0


def shaft_region(heatmap: np.ndarray, settings: MeasureSettings) -> np.ndarray | None:
    """The pixels E averages under ``settings.region`` (None: the image or its roi).

    The shaft is located in this heatmap (inside ``settings.roi``), so every window
    carries its own region and a replay finds the same one.
    """
    return _region_and_confidence(heatmap, settings)[0]


def _region_and_confidence(heatmap, settings: MeasureSettings):
    """``(mask, line confidence, segment)`` of :func:`shaft_region` (``(None, nan,
    None)``: no region; the segment ``None`` too where no line was found)."""
    if settings.region is None:
        return None, math.nan, None
    heat = np.asarray(heatmap, dtype=np.float64)
    est = locate_needle(heat, roi=settings.roi)
    mask = est.region_mask(heat.shape, half_width_px=settings.region_px)
    if settings.roi is not None:
        c, r, w, h = settings.roi
        inside = np.zeros_like(mask)
        inside[r : r + h, c : c + w] = True
        mask &= inside
    line = tuple(tuple(map(float, q)) for q in est.line_px) if est.confidence > 0 else None
    return mask, float(est.confidence), line


def _energy(heatmap: np.ndarray, settings: MeasureSettings, mask=None) -> float:
    if settings.region is None:
        return energy_metric(heatmap, roi=settings.roi, trim=settings.trim)
    if mask is None:
        mask = shaft_region(heatmap, settings)
    return float(np.mean(np.asarray(heatmap, dtype=np.float64)[mask]))


def measure(
    batch: FrameBatch, settings: MeasureSettings | None = None, *, reference=None
) -> Measurement:
    """Measure one window of frames.

    Parameters
    ----------
    batch : FrameBatch
        ``frames`` (T, H, W), ``fs`` and (for ``tracked``/``lockin``) ``timestamps``.
    settings : MeasureSettings, optional
        Defaults to ``MeasureSettings()`` (the paper's band, whole image, mean).
    reference : (t, angle_deg) pair of (N,) ndarray, optional
        The vibrator's motor readback over the window (:meth:`Vibrator.readback`), on
        the clock of ``batch.timestamps``; needed by ``metric="lockin"``, ignored by
        the others.

    Returns
    -------
    Measurement
    """
    settings = MeasureSettings() if settings is None else settings
    if not isinstance(batch, FrameBatch):
        raise InputError("measure: batch must be a FrameBatch (frames and fs)")
    fs = float(batch.fs)
    heat, f_vib, stderr = _heatmap(batch, fs, settings, reference)
    mask, line_conf, line = _region_and_confidence(heat, settings)
    if mask is not None:
        stderr = math.nan  # the estimate's standard error is of the whole image's mean
    floor = math.nan
    if settings.noise_band is not None:
        floor = noise_floor(
            batch.frames,
            fs=fs,
            band=settings.band,
            noise_band=settings.noise_band,
            roi=settings.roi,
            mask=mask,
        )
    energy = _energy(heat, settings, mask)
    return Measurement(
        heat, energy, floor, settings, fs, len(batch), f_vib, stderr, mask, line_conf, line
    )


def measure_heatmap(
    heatmap: np.ndarray, settings: MeasureSettings, *, fs: float, n_frames: int
) -> Measurement:
    """Measure a heatmap a streaming estimator already computed (no noise floor).

    Parameters
    ----------
    heatmap : (H, W) ndarray
    settings : MeasureSettings
    fs : float
        Hz.
    n_frames : int
        Frames the heatmap spans.
    """
    heat = np.asarray(heatmap)
    mask, line_conf, line = _region_and_confidence(heat, settings)
    energy = _energy(heat, settings, mask)
    return Measurement(
        heat, energy, math.nan, settings, float(fs), int(n_frames), region=mask,
        line_confidence=line_conf, line_px=line,
    )  # fmt: skip


def noise_floor(
    frames, *, fs: float, band=(1.5, 2.5), noise_band=(3.0, 6.0), roi=None, mask=None
) -> float:
    """Off-band noise floor of E_avg, scaled to the width of ``band``.

    The median over the out-of-band FFT bins (``noise_band``, open interval, below
    Nyquist) of the image-mean per-bin energy, times the number of bins in ``band``:
    what E_avg would be with no vibration.  The median keeps a harmonic of the
    vibration inside ``noise_band`` from inflating the estimate.

    Parameters
    ----------
    frames : (T, H, W) ndarray
    fs : float
        Frame rate in Hz.
    band, noise_band : (2,) tuple of float
        Hz.
    roi : (4,) tuple of int or None
        ``(x, y, w, h)`` as for :func:`vibalign.energy.energy_metric`.
    mask : (H, W) ndarray of bool, optional
        Only these pixels (a measurement region, :func:`shaft_region`); ``roi`` is then
        ignored.

    Returns
    -------
    floor : float
        ``nan`` when ``noise_band`` holds no FFT bin (window too short or fs too low).
    """
    x = np.asarray(frames)
    if x.ndim != 3:
        raise InputError(f"noise_floor: frames must be (T, H, W), got shape {x.shape}")
    if mask is not None:
        x = x[:, np.asarray(mask, dtype=bool)][:, ::4]  # a quarter of the region's pixels
    else:
        if roi is not None:
            c, r, w, h = roi
            x = x[:, r : r + h, c : c + w]
        x = x[:, ::2, ::2]  # a quarter of the pixels is plenty for a floor
    t = x.shape[0]
    freqs = np.fft.rfftfreq(t, d=1.0 / fs)
    n_in = int(np.count_nonzero((freqs > band[0]) & (freqs < band[1])))
    keep = np.flatnonzero((freqs > noise_band[0]) & (freqs < min(noise_band[1], 0.999 * fs / 2)))
    if keep.size == 0 or n_in == 0:
        return math.nan
    # the few off-band DFT bins as one matrix product (a full FFT computes every bin)
    ang = (2.0 * np.pi / t) * np.outer(keep, np.arange(t))
    proj = _project(x.reshape(t, -1), np.vstack([np.cos(ang), np.sin(ang)]))
    m = keep.size
    per_bin = (2.0 / t) * np.mean(proj[:m] ** 2 + proj[m:] ** 2, axis=1)
    return float(np.median(per_bin) * n_in)
