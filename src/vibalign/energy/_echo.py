"""The needle's own echo: how bright the shaft is in B-mode along a given line.

The vibration energy finds the needle plane from metres of tissue around the shaft, but
near the plane its peak is set by that tissue's speckle: at ``+theta`` and ``-theta`` the
slab passes different scatterers, so each world's energy peak lies a few tenths of a
degree off the plane (docs/results.md, "The landscape's own peak").  The needle is a
reflector of its own, many times brighter than tissue, and its brightness falls on both
sides of the plane as the elevation beam leaves it.  Measured over a fixed band around
the located shaft, it is a second, finer alignment signal for the last few degrees
(docs/algorithm.md, "The needle's echo").
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._errors import InputError
from ._locate import band_mask

__all__ = ["NeedleEcho", "line_band", "needle_echo"]

#: The side bands, in band half widths from the line: the tissue beside the needle.
SIDE_BANDS = (2.0, 4.0)


def _line(line_px) -> tuple[tuple[float, float], tuple[float, float]]:
    try:
        (c0, r0), (c1, r1) = line_px
        out = ((float(c0), float(r0)), (float(c1), float(r1)))
    except (TypeError, ValueError):
        raise InputError(f"line_px must be two (col, row) points, got {line_px!r}") from None
    if not all(math.isfinite(v) for p in out for v in p):
        raise InputError(f"line_px must be finite, got {line_px!r}")
    if math.hypot(out[1][0] - out[0][0], out[1][1] - out[0][1]) <= 0:
        raise InputError("line_px: the two points coincide; give a segment")
    return out


def line_band(
    shape, line_px, *, half_width_px: float, extend_px: float | None = None,
    across_px: tuple[float, float] | None = None,
) -> np.ndarray:  # fmt: skip
    """The pixels within ``half_width_px`` of a segment, extended along it.

    Parameters
    ----------
    shape : (2,) tuple of int
        ``(H, W)`` of the image.
    line_px : ((c0, r0), (c1, r1))
        The segment's ends (pixels, ``(col, row)``), e.g. ``NeedleEstimate.line_px``.
    half_width_px, extend_px : float
        As for :meth:`~vibalign.energy.NeedleEstimate.region_mask` (the same band).
    across_px : (2,) tuple of float, optional
        Instead of ``|across| <= half_width_px``: ``lo <= |across| <= hi`` (two bands
        beside the line, for the background).

    Returns
    -------
    mask : (H, W) ndarray of bool
    """
    (c0, r0), (c1, r1) = line = _line(line_px)
    length = math.hypot(c1 - c0, r1 - r0)
    direction = ((c1 - c0) / length, (r1 - r0) / length)
    return band_mask(shape, line, direction, half_width_px=half_width_px, extend_px=extend_px,
                     across_px=across_px)  # fmt: skip


@dataclass(frozen=True)
class NeedleEcho:
    """The needle's B-mode brightness in one window.

    Attributes
    ----------
    level : float
        The ``quantile`` of the window's mean frame (grey levels) within the band.
    background : float
        The same quantile in the two side bands (the tissue beside the needle).
    spread : float
        Robust standard deviation of the side bands' mean-frame grey levels
        (1.4826 median absolute deviation).
    level_sd : float
        The level's own uncertainty: half the difference between the levels of the
        window's two halves (``nan`` for fewer than two frames).  Tissue motion within
        the window (breathing, drift) moves it; in the simulator it is 0.03-0.05 grey
        levels with every nuisance off and 0.2-1.0 under the realistic preset, close to
        the level's window-to-window spread at a fixed pose (0.04-0.08 and 0.2-1.1).
    """

    level: float
    background: float
    spread: float
    level_sd: float = math.nan

    @property
    def contrast(self) -> float:
        """``(level - background) / spread``: how far the needle stands out of the
        tissue beside it (``nan`` when it cannot be told)."""
        if not (math.isfinite(self.spread) and self.spread > 0):
            return math.nan
        return (self.level - self.background) / self.spread


def needle_echo(frames, line_px, *, half_width_px: float, quantile: float = 0.95) -> NeedleEcho:
    """The needle's brightness along ``line_px`` in a window of B-mode frames.

    Parameters
    ----------
    frames : (T, H, W) ndarray
        The window (grey levels, as recorded: log-compressed B-mode).
    line_px : ((c0, r0), (c1, r1))
        The shaft's segment (pixels), e.g. located once with
        :func:`~vibalign.energy.locate_needle` and kept for every window compared.
    half_width_px : float
        Half width of the band (pixels): wide enough to hold the shaft's wall where the
        located line is off by a little.
    quantile : float
        Which quantile of the band's mean-frame grey levels (0.95: the wall's brightest
        pixels, whatever share of the band the shaft fills).

    Returns
    -------
    NeedleEcho

    Notes
    -----
    Grey levels are log-compressed, so a Gaussian fall of the echo's amplitude with the
    distance from the plane is a parabola in ``level``: fit the vertex of ``level``
    without taking its log.  The frames are averaged first: the vibration and the
    speckle's flicker average out, and the needle's wall stays.
    """
    x = np.asarray(frames)
    if x.ndim != 3 or x.shape[0] < 1:
        raise InputError(f"needle_echo: frames must be (T, H, W), got shape {x.shape}")
    q = float(quantile)
    if not 0.0 < q < 1.0:
        raise InputError(f"needle_echo: quantile must be in (0, 1), got {quantile!r}")
    shape = x.shape[1:]
    band = line_band(shape, line_px, half_width_px=half_width_px)
    half = float(half_width_px)
    side = line_band(
        shape, line_px, half_width_px=half, across_px=(SIDE_BANDS[0] * half, SIDE_BANDS[1] * half)
    )
    if not band.any():
        return NeedleEcho(math.nan, math.nan, math.nan)
    rows = np.flatnonzero(band.any(axis=1) | side.any(axis=1))
    cols = np.flatnonzero(band.any(axis=0) | side.any(axis=0))
    box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
    sub = x[(slice(None), *box)]
    mean = sub.mean(axis=0, dtype=np.float64)
    inside = band[box]
    level = float(np.quantile(mean[inside], q))
    level_sd = math.nan
    if sub.shape[0] >= 2:
        h = sub.shape[0] // 2
        first = np.quantile(sub[:h].mean(axis=0, dtype=np.float64)[inside], q)
        second = np.quantile(sub[h:].mean(axis=0, dtype=np.float64)[inside], q)
        level_sd = 0.5 * abs(float(first) - float(second))
    bg = mean[side[box]]
    if bg.size < 8:
        return NeedleEcho(level, math.nan, math.nan, level_sd)
    med = float(np.median(bg))
    spread = 1.4826 * float(np.median(np.abs(bg - med)))
    return NeedleEcho(level, float(np.quantile(bg, q)), spread, level_sd)
