"""What the echo sweeps share (``echo_combined.py``, ``echo_coupling.py``). SIMULATION."""

from __future__ import annotations

import numpy as np


def gaussian_peak(y: np.ndarray, grid: np.ndarray) -> float:
    """The centre of a Gaussian plus a floor fitted to the sweep ``y`` over ``grid``
    (nan when the fit fails or its centre falls outside the grid)."""
    from scipy.optimize import curve_fit

    def f(x, base, amp, centre, width):
        return base + amp * np.exp(-((x - centre) ** 2) / (2 * width**2))

    p0 = [float(np.min(y)), float(np.ptp(y)) + 1e-6, float(grid[np.argmax(y)]), 3.0]
    try:
        p, _ = curve_fit(f, grid, y, p0=p0, maxfev=20000)
    except RuntimeError:
        return float("nan")
    return float(p[2]) if grid[0] <= p[2] <= grid[-1] else float("nan")


def aligned_shaft(spec: dict):
    """The world of ``spec``, aligned, and the shaft located in its first window:
    ``(world, line_px, half_width_px, middle_mm)``, the echo's band half-width from
    ``RestoreConfig`` and the lateral position of the line's middle from the centre line."""
    from vibalign.control import RestoreConfig
    from vibalign.energy import bandpass_energy, locate_needle
    from vibalign.sim import SimWorld

    w = SimWorld.create(seed=spec["seed"], preset=spec["preset"], **spec["overrides"])
    px = float(w.imaging.pixel_mm[1])
    half = RestoreConfig().echo_half_width_mm / px
    b = w.source.acquire(60)
    line = locate_needle(bandpass_energy(b.frames, fs=b.fs)).line_px
    (c0, _), (c1, _) = line
    mid_mm = (0.5 * (c0 + c1) + 0.5 - 0.5 * b.frames.shape[2]) * px
    return w, line, half, mid_mm
