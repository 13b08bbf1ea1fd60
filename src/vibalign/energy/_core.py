"""Vibration energy of each pixel in a frequency band (paper section II, eqs. 1-3)."""

from __future__ import annotations

import numpy as np

__all__ = ["bandpass_energy", "energy_metric"]


def bandpass_energy(frames, *, fs: float, band=(1.5, 2.5)) -> np.ndarray:
    """Per-pixel energy of the intensity series inside ``band`` (provisional version).

    Parameters
    ----------
    frames : (T, H, W) ndarray
    fs : float
        Frame rate in Hz.
    band : (2,) tuple of float
        Open interval (f_low, f_high) in Hz.

    Returns
    -------
    heatmap : (H, W) ndarray of float64
    """
    x = np.asarray(frames, dtype=np.float64)
    t = x.shape[0]
    freqs = np.fft.rfftfreq(t, d=1.0 / fs)
    keep = (freqs > band[0]) & (freqs < band[1])
    spec = np.fft.rfft(x, axis=0)[keep]
    # Parseval: every kept rfft bin stands for itself and its negative-frequency twin.
    return (2.0 / t) * np.sum(spec.real**2 + spec.imag**2, axis=0)


def energy_metric(heatmap, *, roi=None) -> float:
    """E_avg (eq. 3): mean of the heatmap over the image (or a region of interest)."""
    h = np.asarray(heatmap, dtype=np.float64)
    if roi is not None:
        x, y, w, hh = roi
        h = h[y : y + hh, x : x + w]
    return float(h.mean())
