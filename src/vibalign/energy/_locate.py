"""Needle localisation from the vibration-energy heatmap.

The vibrating shaft shakes the tissue around it, so the heatmap is a bright band along the
part of the shaft that lies in (or near) the image slab.  :func:`locate_needle` finds it in
four steps, all pure array maths:

1. **Energy weights.**  The heatmap is smoothed (Gaussian, ``smooth_px``); the background
   level is its median.  The brightest ``1 - quantile`` of the pixels take part, each
   weighted by its excess over the level of the ``quantile``.
2. **Initial line: energy-weighted Hough vote.**  Every candidate votes with its weight for
   the lines through it (1 deg x 2 px bins, accumulator smoothed); the peak is robust to
   bright blobs off the shaft because a blob votes for many lines and a band for one.
3. **Refinement: iteratively reweighted total least squares.**  All candidates, weighted
   by energy times a Tukey biweight of their distance from the current line (scale: three
   robust widths of the band), give the weighted principal axis; ten rounds.  The shear
   field decays with the distance from the shaft's axis, so the band's axis is taken as
   the shaft's (the band is not quite symmetric: in the simulator the estimated tip lies
   0.4 mm to the side of the true one on average, docs/locate.md).
4. **Ends and tip.**  The mean smoothed energy within the band (three widths either
   side), per pixel along the line, is a profile.  The energetic segment is the run
   where a heavily smoothed profile stays above a quarter of the way from the background
   (the median far from the line) to its upper quartile, short gaps bridged.  Each end is
   first placed where the profile falls below ``background + tip_fraction * (local -
   background)``, ``local`` being the median level over the 30 pixels inside that end.
   Tissue ahead of a vibrating tip is dragged too, so the energy does not stop at the tip
   but fades over a few millimetres; at the tip end the estimate is therefore the *knee*
   of the profile: the corner of the best least-squares fit of "plateau, then a straight
   fall through that half-level crossing", less (in quadrature) the ramp a sharp end
   blurred by the smoothing would show by itself.  **The tip is the deeper end** (larger
   row): an in-plane insertion goes down from the skin, so the shaft's far end is its
   deepest point.  A horizontal shaft (the two ends within a pixel of the same depth)
   takes the right end, as for a needle entering from the left of the image;
   ``tip="left"`` or ``"right"`` picks that end instead whatever the depth.

Frames, when given, refine the direction and the tip with the B-mode shaft: a smooth steel
shaft is a bright static line, so if the temporal mean image has a ridge parallel to the
energy line within the band, at least ``bmode_min_contrast`` speckle standard deviations
above its flanks, the ridge's robust straight-line fit gives the direction (the ridge is
sharper than the band), and the point where the ridge falls half way to its flanks gives
the tip.  Where the shaft is invisible in B-mode the frames change nothing.

The confidence in [0, 1] is the product of three terms: the share of the candidates'
excess energy that lies within the band of the segment, beyond what a band of that area
would collect by chance, mapped linearly from [0.2, 0.5] to [0, 1]; the linearity
``1 - lambda_2 / lambda_1`` of the band's weighted covariance; and the band's contrast
``(median in the band - background) / background`` mapped from [1, 3] to [0, 1].  It says
whether there is a line at all, not how accurate it is.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import ndimage

from .._errors import InputError
from ._core import validate_roi

__all__ = ["NeedleEstimate", "locate_needle"]

_TIP_RULES = ("deeper", "left", "right")
_CONF_SHARE = (0.2, 0.5)  # band energy share (beyond chance) mapped to confidence 0 and 1
_CONF_CONTRAST = (1.0, 3.0)  # band level over the background, (band - bg) / bg, to 0 and 1
_HOUGH_ANGLE_STEP_DEG = 1.0
_HOUGH_RHO_STEP_PX = 2.0
_IRLS_ROUNDS = 10


def _as_pixel_mm(pixel_mm) -> tuple[float, float] | None:
    """``None``, one number (square pixels) or ``(row_mm, col_mm)`` -> ``(row_mm, col_mm)``."""
    if pixel_mm is None:
        return None
    try:
        vals = [float(v) for v in np.atleast_1d(np.asarray(pixel_mm, dtype=float))]
    except (TypeError, ValueError):
        raise InputError(
            f"pixel_mm must be a pixel size in mm or (row_mm, col_mm), got {pixel_mm!r}"
        ) from None
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise InputError(
            f"pixel_mm must be positive: one size in mm or (row_mm, col_mm), got {pixel_mm!r}"
        )
    return vals[0], vals[1]


def _point(p) -> tuple[float, float]:
    return (float(p[0]), float(p[1]))


@dataclass(frozen=True)
class NeedleEstimate:
    """The needle found in a heatmap, in pixels of the full image (``(col, row)`` points).

    Attributes
    ----------
    angle_deg : float
        Shaft direction in the pixel grid, from the +column axis towards +row (depth), in
        [0, 180): a needle entering at the upper left and going deeper to the right has an
        angle between 0 and 90.
    offset_px : float
        Signed distance of the line from pixel (0, 0): the line is the set of points
        ``(c, r)`` with ``-c sin(angle) + r cos(angle) = offset_px``.
    line_px : ((c0, r0), (c1, r1))
        The two ends of the energetic segment; the second is the tip.
    tip_px : (col, row)
        The tip (the deeper end, see :func:`locate_needle`).
    confidence : float
        In [0, 1]; near 0 for a heatmap with no line in it.
    width_px : float
        Robust half width of the energetic band (pixels, across the line).
    pixel_mm : (row_mm, col_mm) or None
        Pixel size; when known the ``*_mm`` properties give the same estimate in mm, with
        points as ``(lateral, depth)`` from the centre of pixel (0, 0).
    """

    angle_deg: float
    offset_px: float
    line_px: tuple[tuple[float, float], tuple[float, float]]
    tip_px: tuple[float, float]
    confidence: float
    width_px: float
    pixel_mm: tuple[float, float] | None = None

    def _to_mm(self, p) -> tuple[float, float] | None:
        if self.pixel_mm is None:
            return None
        return (p[0] * self.pixel_mm[1], p[1] * self.pixel_mm[0])

    @property
    def direction_px(self) -> tuple[float, float]:
        """Unit vector ``(dc, dr)`` of the shaft in the pixel grid (towards +row)."""
        a = math.radians(self.angle_deg)
        return (math.cos(a), math.sin(a))

    @property
    def angle_mm_deg(self) -> float | None:
        """The shaft's physical angle (mm), same convention as ``angle_deg``."""
        if self.pixel_mm is None:
            return None
        dc, dr = self.direction_px
        return math.degrees(math.atan2(dr * self.pixel_mm[0], dc * self.pixel_mm[1])) % 180.0

    @property
    def tip_mm(self) -> tuple[float, float] | None:
        """The tip as ``(lateral, depth)`` in mm from the centre of pixel (0, 0)."""
        return self._to_mm(self.tip_px)

    @property
    def line_mm(self) -> tuple[tuple[float, float], tuple[float, float]] | None:
        """The segment's ends in mm (``(lateral, depth)`` from pixel (0, 0))."""
        if self.pixel_mm is None:
            return None
        a, b = self.line_px
        return (self._to_mm(a), self._to_mm(b))  # type: ignore[return-value]

    @property
    def offset_mm(self) -> float | None:
        """Signed distance (mm) of the line from pixel (0, 0), normal pointing deeper."""
        if self.pixel_mm is None:
            return None
        ang = math.radians(self.angle_mm_deg)  # type: ignore[arg-type]
        x, z = self.tip_mm  # type: ignore[misc]
        return -x * math.sin(ang) + z * math.cos(ang)

    @property
    def length_px(self) -> float:
        """Length of the energetic segment in pixels."""
        (c0, r0), (c1, r1) = self.line_px
        return math.hypot(c1 - c0, r1 - r0)

    def region_mask(
        self, shape, *, half_width_px: float, extend_px: float | None = None
    ) -> np.ndarray:
        """The pixels within ``half_width_px`` of the shaft's segment, extended along it.

        Parameters
        ----------
        shape : (2,) tuple of int
            ``(H, W)`` of the image.
        half_width_px : float
            Distance from the line (pixels) a pixel may lie at.
        extend_px : float, optional
            How far the region goes beyond each end of the segment (default 2.5 half
            widths: the tissue ahead of the tip and by the hub moves too).  A segment
            shorter than four half widths is first lengthened to that about its middle.

        Returns
        -------
        mask : (H, W) ndarray of bool
        """
        return band_mask(
            shape, self.line_px, self.direction_px, half_width_px=half_width_px,
            extend_px=extend_px,
        )  # fmt: skip

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready values; ``*_mm`` keys only when the pixel size is known."""
        out: dict[str, Any] = {
            "angle_deg": self.angle_deg,
            "offset_px": self.offset_px,
            "tip_px": list(self.tip_px),
            "line_px": [list(p) for p in self.line_px],
            "confidence": self.confidence,
            "width_px": self.width_px,
        }
        if self.pixel_mm is not None:
            out.update(
                {
                    "pixel_mm": list(self.pixel_mm),
                    "angle_mm_deg": self.angle_mm_deg,
                    "offset_mm": self.offset_mm,
                    "tip_mm": list(self.tip_mm),  # type: ignore[arg-type]
                    "line_mm": [list(p) for p in self.line_mm],  # type: ignore[union-attr]
                }
            )
        return out


def band_mask(shape, line_px, direction, *, half_width_px, extend_px=None, across_px=None):
    """The pixels within ``half_width_px`` of the segment ``line_px`` (unit ``direction``),
    extended ``extend_px`` beyond each end (default 2.5 half widths; a segment shorter
    than four half widths lengthened to that about its middle); with ``across_px``
    ``(lo, hi)``, the two bands ``lo <= |across| <= hi`` beside it instead."""
    half = float(half_width_px)
    if not (math.isfinite(half) and half > 0):
        raise InputError(f"half_width_px must be > 0, got {half_width_px!r}")
    ext = 2.5 * half if extend_px is None else float(extend_px)
    (c0, r0), (c1, r1) = line_px
    length = math.hypot(c1 - c0, r1 - r0)
    reach = 0.5 * max(length, 4.0 * half) + ext
    along, perp = segment_coords(shape, (0.5 * (c0 + c1), 0.5 * (r0 + r1)), direction)
    if across_px is None:
        return (np.abs(perp) <= half) & (np.abs(along) <= reach)
    lo, hi = across_px
    return (np.abs(along) <= reach) & (np.abs(perp) >= lo) & (np.abs(perp) <= hi)


def segment_coords(shape, mid, direction) -> tuple[np.ndarray, np.ndarray]:
    """``(along, across)``, each ``(H, W)``: every pixel's distance (pixels) along and
    across a line through ``mid`` ``(col, row)`` with unit ``direction`` ``(dc, dr)``."""
    h, w = (int(v) for v in shape)
    dc, dr = direction
    mid_c, mid_r = mid
    rr, cc = np.mgrid[0:h, 0:w]
    along = (cc - mid_c) * dc + (rr - mid_r) * dr
    across = -(cc - mid_c) * dr + (rr - mid_r) * dc
    return along, across


def _check_heatmap(heatmap) -> np.ndarray:
    try:
        h = np.asarray(heatmap, dtype=np.float64)
    except (TypeError, ValueError):
        raise InputError("heatmap must be a numeric (H, W) array") from None
    if h.ndim != 2:
        raise InputError(f"heatmap must be a 2-D (H, W) array, got shape {h.shape}")
    if min(h.shape) < 8:
        raise InputError(f"heatmap must be at least 8 x 8 pixels, got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise InputError("heatmap contains non-finite values; compute it from finite frames")
    if h.min() < 0:
        raise InputError(
            "heatmap has negative values; give an energy map (e.g. bandpass_energy's output)"
        )
    return h


def _hough_peak(cols, rows, weights, shape) -> tuple[float, float]:
    """Angle (rad, of the line's direction) and offset of the best energy-weighted line."""
    h, w = shape
    thetas = np.deg2rad(np.arange(0.0, 180.0, _HOUGH_ANGLE_STEP_DEG))
    # normal form: -c sin(t) + r cos(t) = rho, |rho| <= the image diagonal
    diag = math.hypot(h, w)
    n_rho = math.ceil(2 * diag / _HOUGH_RHO_STEP_PX) + 1
    rho = -np.outer(np.sin(thetas), cols) + np.outer(np.cos(thetas), rows)
    idx = np.clip(np.rint((rho + diag) / _HOUGH_RHO_STEP_PX).astype(np.int64), 0, n_rho - 1)
    flat = idx + (np.arange(len(thetas)) * n_rho)[:, None]
    acc = np.bincount(
        flat.ravel(),
        weights=np.broadcast_to(weights, flat.shape).ravel(),
        minlength=len(thetas) * n_rho,
    ).reshape(len(thetas), n_rho)
    acc = ndimage.gaussian_filter(acc, (1.0, 1.0), mode=("wrap", "nearest"))
    k_t, k_r = np.unravel_index(int(np.argmax(acc)), acc.shape)
    return float(thetas[k_t]), float(k_r * _HOUGH_RHO_STEP_PX - diag)


def _tukey(u: np.ndarray) -> np.ndarray:
    return np.where(np.abs(u) < 1.0, (1.0 - u**2) ** 2, 0.0)


def _weighted_axis(pts: np.ndarray, wts: np.ndarray):
    """Weighted centroid, unit direction and eigenvalues (major, minor) of a point cloud."""
    sw = float(wts.sum())
    c = (wts[:, None] * pts).sum(axis=0) / sw
    d = pts - c
    cov = (wts[:, None, None] * d[:, :, None] * d[:, None, :]).sum(axis=0) / sw
    evals, evecs = np.linalg.eigh(cov)
    return c, evecs[:, 1], (float(evals[1]), float(max(evals[0], 0.0)))


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``(start, stop)`` index pairs (stop exclusive) of the True runs of a 1-D mask."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1), strict=True))


def _mean_frame(frames, shape) -> np.ndarray:
    """The temporal mean grey image of ``(T, H, W)``, ``(T, H, W, 3)`` or ``(H, W)`` frames."""
    f = np.asarray(frames)
    if f.dtype.kind not in "uif":
        raise InputError(f"frames must be numeric, got dtype {f.dtype}")
    if f.ndim == 4 and f.shape[-1] in (3, 4):
        f = f[..., :3].mean(axis=-1)
    if f.ndim == 3:
        f = f.mean(axis=0, dtype=np.float64)
    if f.ndim != 2 or f.shape != tuple(shape):
        raise InputError(
            f"frames {np.shape(frames)} do not match the heatmap {tuple(shape)}; give the "
            "(T, H, W) frames the heatmap was computed from"
        )
    f = np.asarray(f, dtype=np.float64)
    if not np.all(np.isfinite(f)):
        raise InputError("frames contain non-finite values")
    return f


def locate_needle(
    heatmap,
    *,
    frames=None,
    pixel_mm=None,
    roi: Sequence[int] | None = None,
    smooth_px: float = 1.5,
    quantile: float = 0.95,
    tip_fraction: float = 0.5,
    tip: str = "deeper",
    bmode_min_contrast: float = 2.0,
) -> NeedleEstimate:
    """Locate the vibrating needle's shaft and tip in a vibration-energy heatmap.

    See the module docstring for the method.

    Parameters
    ----------
    heatmap : (H, W) array_like
        Non-negative band energy per pixel (:func:`bandpass_energy`).
    frames : (T, H, W) or (H, W) array_like, optional
        The B-mode frames the heatmap came from; where the shaft shows in B-mode its
        ridge refines the direction.
    pixel_mm : float or (row_mm, col_mm), optional
        Pixel size; the estimate then also gives mm (``angle_mm_deg``, ``tip_mm``...).
    roi : (x, y, w, h) tuple of int, optional
        Search only this region (pixels: column, row, width, height); the estimate is in
        the coordinates of the full image.
    smooth_px : float
        Gaussian smoothing of the heatmap (sigma, pixels) against speckle.
    quantile : float
        Pixels below this quantile of the smoothed heatmap do not take part, in (0, 1).
    tip_fraction : float
        The segment ends where the energy along the line falls below this fraction of its
        peak above the background, in (0, 1).
    tip : {"deeper", "left", "right"}
        Which end of the segment is the tip (see the module docstring).
    bmode_min_contrast : float
        With ``frames``: the B-mode ridge must stand this many speckle standard deviations
        above its surroundings to refine the direction.

    Returns
    -------
    NeedleEstimate

    Raises
    ------
    InputError
        A heatmap that is not a finite, non-negative 2-D array of at least 8 x 8 pixels,
        a bad ROI, pixel size or option.
    """
    h_full = _check_heatmap(heatmap)
    px = _as_pixel_mm(pixel_mm)
    if tip not in _TIP_RULES:
        raise InputError(f"tip must be one of {', '.join(_TIP_RULES)}, got {tip!r}")
    for name, v, lo, hi in (
        ("quantile", quantile, 0.0, 1.0),
        ("tip_fraction", tip_fraction, 0.0, 1.0),
    ):
        if not (isinstance(v, (int, float)) and lo < float(v) < hi):
            raise InputError(f"{name} must be a number in ({lo:g}, {hi:g}), got {v!r}")
    if not (isinstance(smooth_px, (int, float)) and 0.0 <= float(smooth_px) <= 50.0):
        raise InputError(f"smooth_px must be a sigma in pixels, 0-50, got {smooth_px!r}")
    x0 = y0 = 0
    if roi is not None:
        roi = validate_roi(roi, h_full.shape)
        x0, y0, rw, rh = roi
        if min(rw, rh) < 8:
            raise InputError(f"roi must be at least 8 x 8 pixels, got w={rw}, h={rh}")
        h_img = h_full[y0 : y0 + rh, x0 : x0 + rw]
    else:
        h_img = h_full
    bmode = None
    if frames is not None:
        bmode = _mean_frame(frames, h_full.shape)
        if roi is not None:
            bmode = bmode[y0 : y0 + rh, x0 : x0 + rw]
    shape = h_img.shape
    s = ndimage.gaussian_filter(h_img, float(smooth_px)) if smooth_px > 0 else h_img
    level = float(np.median(s))
    thr = float(np.quantile(s, quantile))
    rows_all, cols_all = np.indices(shape, dtype=np.float64)
    cand = s > thr
    flat_est = NeedleEstimate(0.0, 0.0, ((0.0, 0.0), (0.0, 0.0)), (0.0, 0.0), 0.0, 0.0, px)
    if cand.sum() < 3 or not float(s.max()) > level:
        return _shift(flat_est, x0, y0)
    cols, rows = cols_all[cand], rows_all[cand]
    wts = s[cand] - thr
    pts = np.column_stack([cols, rows])

    theta, rho = _hough_peak(cols, rows, wts, shape)
    direction = np.array([math.cos(theta), math.sin(theta)])
    normal = np.array([-direction[1], direction[0]])
    centre = rho * normal
    # initial scale: a tenth of the short side, at least 4 px
    scale = max(4.0, 0.1 * min(shape))
    width = scale / 3.0
    for _ in range(_IRLS_ROUNDS):
        dist = (pts - centre) @ normal
        rw = wts * _tukey(dist / scale)
        if rw.sum() <= 0:
            break
        centre, direction, _ = _weighted_axis(pts, rw)
        normal = np.array([-direction[1], direction[0]])
        dist = (pts - centre) @ normal
        inl = rw > 0
        # robust half width of the band: 1.4826 * weighted median |distance|
        width = max(1.0, 1.4826 * _weighted_median(np.abs(dist[inl]), rw[inl]))
        scale = max(3.0, 3.0 * width)

    if direction[1] < 0 or (direction[1] == 0 and direction[0] < 0):
        direction = -direction  # point deeper (towards +row)
    normal = np.array([-direction[1], direction[0]])

    # energy profile along the line, over the band
    rel_c = cols_all - centre[0]
    rel_r = rows_all - centre[1]
    along = rel_c * direction[0] + rel_r * direction[1]
    across = rel_c * normal[0] + rel_r * normal[1]
    half_band = max(3.0, 3.0 * width)
    band = np.abs(across) <= half_band
    far = np.abs(across) > 4.0 * half_band
    background = float(np.median(s[far])) if far.sum() >= 16 else level
    t_lo = math.floor(float(along[band].min()))
    n_bins = math.ceil(float(along[band].max())) - t_lo + 1
    k = np.rint(along[band] - t_lo).astype(np.int64)
    sums = np.bincount(k, weights=s[band], minlength=n_bins)
    counts = np.bincount(k, minlength=n_bins)
    valid = counts >= max(2, int(half_band))  # bins the image covers across the band
    raw = np.full(n_bins, background)
    raw[valid] = sums[valid] / counts[valid]
    # the profile's own blur along the line: the heatmap smoothing and the 1 px binning
    blur = math.sqrt(float(smooth_px) ** 2 + 1.0 / 12.0)
    found = _segment(raw, valid, background, float(tip_fraction), blur=blur)
    if found is None:
        return _shift(flat_est, x0, y0)
    t0, t1 = t_lo + found[0], t_lo + found[1]
    p0 = centre + t0 * direction
    p1 = centre + t1 * direction

    # confidence: share of the candidates' excess energy inside the segment's band
    dist = (pts - centre) @ normal
    t_c = (pts - centre) @ direction
    in_seg = (np.abs(dist) <= max(1.5, 2.0 * width)) & (t_c >= t0 - width) & (t_c <= t1 + width)
    share = float(wts[in_seg].sum() / wts.sum())
    # what a band of that size would collect by chance: its share of the image's area
    rel_all = np.column_stack([cols_all.ravel(), rows_all.ravel()]) - centre
    d_all, t_all = rel_all @ normal, rel_all @ direction
    area = float(
        np.mean(
            (np.abs(d_all) <= max(1.5, 2.0 * width)) & (t_all >= t0 - width) & (t_all <= t1 + width)
        )
    )
    share = max(share - area, 0.0) / max(1.0 - area, 1e-12)
    lin = 0.0
    if in_seg.sum() >= 3:
        _, _, (l1, l2) = _weighted_axis(pts[in_seg], wts[in_seg])
        lin = 1.0 - l2 / l1 if l1 > 0 else 0.0
    # and how far the band stands above the background
    in_band = band & (along >= t0) & (along <= t1)
    band_level = float(np.median(s[in_band])) if in_band.any() else background
    contrast = (band_level - background) / max(background, 1e-12 * max(band_level, 1e-300))
    lo_s, hi_s = _CONF_SHARE
    lo_c, hi_c = _CONF_CONTRAST
    conf = float(
        np.clip((share - lo_s) / (hi_s - lo_s), 0.0, 1.0)
        * np.clip(lin, 0.0, 1.0)
        * np.clip((contrast - lo_c) / (hi_c - lo_c), 0.0, 1.0)
    )

    if bmode is not None:
        refined = _bmode_refine(bmode, centre, direction, t0, t1, half_band, bmode_min_contrast)
        if refined is not None:
            new_dir, tip_t = refined
            if tip_t is not None and _tip_is_far_end(tip, direction, t1 - t0):
                t1 = tip_t  # the B-mode shaft's end is sharper than the energy's
            # the refined line through the segment's middle, ends at the same positions
            mid = centre + 0.5 * (t0 + t1) * direction
            half = 0.5 * (t1 - t0)
            direction = new_dir
            p0 = mid - half * direction
            p1 = mid + half * direction
            centre = mid

    # the direction points deeper (or right when horizontal), so p1 is the deeper end
    far = _tip_is_far_end(tip, direction, float(np.hypot(*(p1 - p0))))
    tip_p, hub_p = (p1, p0) if far else (p0, p1)
    angle = math.degrees(math.atan2(direction[1], direction[0])) % 180.0
    if angle >= 180.0 - 1e-12:
        angle = 0.0
    est = NeedleEstimate(
        angle_deg=float(angle),
        offset_px=0.0,
        line_px=(_point(hub_p), _point(tip_p)),
        tip_px=_point(tip_p),
        confidence=conf,
        width_px=float(width),
        pixel_mm=px,
    )
    return _shift(est, x0, y0)


def _tip_is_far_end(rule: str, direction, length: float) -> bool:
    """Whether the tip is the segment's end towards ``direction`` (which points deeper).

    ``"deeper"``: that end, unless the segment (``length`` px) drops less than one pixel
    over its length (a horizontal shaft), then the right end."""
    if rule == "deeper" and abs(direction[1]) * length >= 1.0:
        return True
    return (direction[0] >= 0) == (rule != "left")


def _segment(raw, valid, background, tip_fraction, *, blur, gap=10, edge_window=30):
    """Ends ``(i0, i1)`` (fractional bins) of the energetic run of a profile, or None.

    The run is found on a heavily smoothed profile at a quarter of the way from the
    background to the upper-quartile level (gaps shorter than ``gap`` bins bridged); each
    end is then placed where the lightly smoothed profile crosses ``background +
    tip_fraction * (local - background)``, ``local`` being the median of the raw profile
    over the last ``edge_window`` bins inside that end (the energy along a shaft varies,
    so each end is judged against its own neighbourhood).
    """
    n = raw.size
    coarse = ndimage.gaussian_filter1d(raw, 4.0, mode="nearest")
    fine = ndimage.gaussian_filter1d(raw, 2.0, mode="nearest")
    upper = float(np.quantile(coarse[valid], 0.75))
    if not upper > background:
        return None
    above = (coarse > background + 0.25 * (upper - background)) & valid
    above = ndimage.binary_closing(np.pad(above, gap), np.ones(gap, bool))[gap:-gap] & valid
    runs = _runs(above)
    if not runs:
        return None
    i0, i1 = max(runs, key=lambda r: float(np.sum(coarse[r[0] : r[1]] - background)))
    i1 -= 1  # inclusive

    def end(i_end: int, step: int) -> float:
        # local level from the raw profile inside this end of the run
        lo, hi = (i_end - edge_window + 1, i_end + 1) if step > 0 else (i_end, i_end + edge_window)
        lo, hi = max(lo, i0), min(hi, i1 + 1)
        local = float(np.median(raw[lo:hi]))
        cut = background + tip_fraction * (local - background)
        # walk outwards from inside the run while the smooth profile stays above the cut
        # (speckle dips in the fine one do not stop it), then back to the fine crossing
        i = i_end
        while 0 <= i + step < n and valid[i + step] and coarse[i + step] > cut:
            i += step
        k = i + step * gap // 2
        k = min(max(k, 0), n - 1)
        while (k - i_end) * step > -edge_window and not (valid[k] and fine[k] > cut):
            k -= step
        j = k + step
        if not (0 <= j < n and valid[j]):
            return float(k)
        a, b = fine[k] - cut, fine[j] - cut
        return k + step * (a / (a - b)) if a != b else float(k)

    return end(i0, -1), _knee(raw, valid, background, i0, end(i1, +1), edge_window, blur)


def _knee(raw, valid, background, i0, i_end, window, blur):
    """Where the profile starts to fall towards its deep end: the corner of the best
    fitting plateau-then-ramp model ``L`` up to ``tau``, a straight fall to the background
    at the half-level crossing ``i_end`` and beyond (least squares over ``window`` bins
    before ``i_end`` and half that after)."""
    lo = max(math.floor(i_end) - 2 * window, int(i0))
    hi = min(math.ceil(i_end) + window // 2, raw.size)
    t = np.arange(lo, hi, dtype=float)
    y = raw[lo:hi] - background
    ok = valid[lo:hi]
    t, y = t[ok], y[ok]
    if t.size < 8:
        return float(i_end)

    def sse(tau: float) -> float:
        # the ramp from the plateau at tau reaches half the plateau at i_end, so it
        # reaches the background at 2 i_end - tau
        z = 2.0 * i_end - tau
        shape = np.clip((z - t) / (z - tau), 0.0, 1.0)
        den = float(shape @ shape)
        if den <= 0:
            return np.inf
        level = float(shape @ y) / den
        return float(np.sum((y - level * shape) ** 2))

    taus = np.arange(max(lo, i_end - 2 * window), i_end, 0.25)
    if taus.size == 0:
        return float(i_end)
    costs = np.array([sse(tau) for tau in taus])
    best_tau = float(taus[int(np.argmin(costs))])
    # a sharp end blurred by the smoothing (sigma ``blur``) fits a ramp of half length
    # sqrt(3) blur by itself: take that part out, in quadrature
    half = i_end - best_tau
    return float(i_end - math.sqrt(max(half**2 - 3.0 * blur**2, 0.0)))


def _weighted_median(x: np.ndarray, w: np.ndarray) -> float:
    order = np.argsort(x)
    cw = np.cumsum(w[order])
    return float(x[order][np.searchsorted(cw, 0.5 * cw[-1])])


def _bmode_refine(bmode, centre, direction, t0, t1, half_band, min_contrast):
    """The direction of the B-mode shaft ridge along the energetic segment, or None.

    The mean frame is sampled on lines parallel to the energy line (1 px steps, up to
    ``4 half_band`` either side).  The shaft's wall is a bright static ridge: if the
    median across-profile peaks at least ``min_contrast`` speckle standard deviations
    above its flanks, the ridge's position per step along the line is fitted by a robust
    straight line, and its slope turns the direction.
    """
    normal = np.array([-direction[1], direction[0]])
    span = t1 - t0
    if span < 20:
        return None
    ts = np.arange(t0 + 0.1 * span, t1 - 0.1 * span, 1.0)
    u_max = max(12.0, 4.0 * half_band)
    us = np.arange(-u_max, u_max + 0.5, 1.0)
    pts = centre[None, None, :] + ts[:, None, None] * direction + us[None, :, None] * normal
    samples = ndimage.map_coordinates(
        bmode, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1, mode="nearest"
    ).reshape(len(ts), len(us))
    cross = np.median(samples, axis=0)
    inner = np.abs(us) <= 2.0 * half_band
    k = int(np.flatnonzero(inner)[np.argmax(cross[inner])])
    flank = np.abs(us - us[k]) >= 0.5 * u_max
    if flank.sum() < 4:
        return None
    bg = float(np.median(cross[flank]))
    sd = float(np.std(samples[:, flank]))
    if not sd > 0 or (cross[k] - bg) / sd < min_contrast:
        return None
    # ridge position per step: sub-pixel peak within +-3 px of the mean ridge
    lo, hi = max(k - 3, 1), min(k + 4, len(us) - 1)
    sub = samples[:, lo:hi]
    j = np.argmax(sub, axis=1) + lo
    j = np.clip(j, 1, len(us) - 2)
    rows = np.arange(len(ts))
    ym, y0, yp = samples[rows, j - 1], samples[rows, j], samples[rows, j + 1]
    den = ym - 2 * y0 + yp
    frac = np.where(den < 0, 0.5 * (ym - yp) / np.where(den < 0, den, -1.0), 0.0)
    pos = us[j] + np.clip(frac, -0.5, 0.5)
    wts = np.maximum(y0 - bg, 0.0)
    if wts.sum() <= 0:
        return None
    # robust straight line pos = a + b t (Tukey reweighting, scale 3 MADs, at least 1 px)
    w_fit = wts.copy()
    slope = 0.0
    for _ in range(_IRLS_ROUNDS):
        if w_fit.sum() <= 0:
            return None
        A = np.column_stack([np.ones_like(ts), ts])
        sw = np.sqrt(w_fit)
        coef, *_ = np.linalg.lstsq(A * sw[:, None], pos * sw, rcond=None)
        res = pos - A @ coef
        mad = 1.4826 * float(np.median(np.abs(res[w_fit > 0])))
        w_fit = wts * _tukey(res / max(3.0 * mad, 1.0))
        slope = float(coef[1])
    turn = math.atan(slope)
    c, s_ = math.cos(turn), math.sin(turn)
    new_dir = np.array([c * direction[0] + s_ * normal[0], c * direction[1] + s_ * normal[1]])
    new_normal = np.array([-new_dir[1], new_dir[0]])
    # the ridge's line: through the ridge at the segment's middle, along the new direction
    t_mid = 0.5 * (t0 + t1)
    ridge_mid = centre + t_mid * direction + (coef[0] + coef[1] * t_mid) * normal
    # its end towards +t: where the ridge brightness falls half way to the flanks
    t_end = _ridge_end(bmode, ridge_mid, new_dir, new_normal, t1 - t_mid, bg)
    tip_t = None
    if t_end is not None:
        tip_point = ridge_mid + t_end * new_dir
        tip_t = float((tip_point - centre) @ direction)
    return new_dir, tip_t


def _ridge_end(bmode, mid, direction, normal, t_energy_end, bg, *, search=40.0):
    """Position (along ``direction`` from ``mid``) where the ridge through ``mid`` ends, or
    None.  The ridge level is the median brightness on the inner part of the segment; the
    end is the first step, walking out from ``search`` px before the energetic end, where
    the (lightly smoothed) ridge falls below half way between that level and ``bg``."""
    start = max(t_energy_end - search, 0.5 * t_energy_end)
    ts = np.arange(-0.5 * t_energy_end, t_energy_end + search, 1.0)
    if ts.size < 10:
        return None
    offs = np.array([-1.0, 0.0, 1.0])
    pts = mid[None, None, :] + ts[:, None, None] * direction + offs[None, :, None] * normal
    h, w = bmode.shape
    inside = (
        (pts[..., 0] >= 0) & (pts[..., 0] <= w - 1) & (pts[..., 1] >= 0) & (pts[..., 1] <= h - 1)
    ).all(axis=1)
    vals = (
        ndimage.map_coordinates(
            bmode, [pts[..., 1].ravel(), pts[..., 0].ravel()], order=1, mode="nearest"
        )
        .reshape(len(ts), len(offs))
        .max(axis=1)
    )
    vals = ndimage.gaussian_filter1d(vals, 1.5, mode="nearest")
    inner = (ts <= start) & inside
    if inner.sum() < 5:
        return None
    level = float(np.median(vals[inner]))
    cut = bg + 0.5 * (level - bg)
    i = int(np.searchsorted(ts, start))
    if i >= ts.size or vals[i] <= cut:
        return None
    while i + 1 < ts.size and inside[i + 1] and vals[i + 1] > cut:
        i += 1
    if i + 1 >= ts.size or not inside[i + 1]:
        return None  # the ridge runs out of the image or the search window: no end seen
    a, b = vals[i] - cut, vals[i + 1] - cut
    return float(ts[i] + a / (a - b))


def _shift(est: NeedleEstimate, dx: float, dy: float) -> NeedleEstimate:
    """The estimate moved by ``(dx, dy)`` pixels (ROI to full image); sets the offset."""
    (a, b), (c, d) = est.line_px
    hub = (a + dx, b + dy)
    tip = (c + dx, d + dy)
    ang = math.radians(est.angle_deg)
    offset = -tip[0] * math.sin(ang) + tip[1] * math.cos(ang)
    return NeedleEstimate(
        angle_deg=est.angle_deg,
        offset_px=float(offset),
        line_px=(hub, tip),
        tip_px=tip,
        confidence=est.confidence,
        width_px=est.width_px,
        pixel_mm=est.pixel_mm,
    )
