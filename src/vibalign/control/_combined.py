"""The combined restoration (axis "both"): an unknown translation and rotation at once.

The two-dimensional attenuation model
-------------------------------------
A window's energy is the floor plus the vibration of the imaged shaft, each point of it
attenuated by the elevation beam according to its distance from the image plane.  With
the probe turned by ``theta`` about its vertical axis through the pivot (the probe's
centre line) and the pivot ``d`` off the needle plane, the shaft point at lateral ``x``
(along the array) lies ``d + x sin(theta)`` off the plane, so

    E(y, r) = floor + A * mean over x in [x0, x1] of exp(-(d + x sin theta)^2 / (2 w^2))
    d = (y - c_y) cos(c_r),   theta = r - c_r

with ``y`` (mm) and ``r`` (deg) the probe's displacement from the start along its
elevation axis and about its vertical axis, ``(c_y, c_r)`` the aligned pose in those
coordinates, ``w`` the attenuation width (the calibrated translation width), and
``[x0, x1]`` the lateral extent of the imaged shaft, which the heatmap gives
(:func:`shaft_extent`, from :func:`vibalign.energy.locate_needle`).  At ``theta = 0`` it
is the one-axis attenuation model of :func:`vibalign.control.attenuation_model`; the
mean over the shaft has a closed form in ``erf``.  The shaft's extent is the lever arm
that couples the two axes: the energy is a ridge along ``d = -x_mid sin(theta)`` (the
plane crossing the middle of the shaft), falling along the ridge as the turned plane
leaves the shaft's ends, and only its top, ``(c_y, c_r)``, has the whole shaft in the
plane.

Every window enters one weighted least-squares fit (:func:`fit_ridge`), weighted as in
strategy "model" (``energy_sigma``: calibrated repeatability, landscape bumps, the
window's split-half spread, the noise floor), with the same weak priors on the width and
the floor fraction; its posterior covariance gives both centres with an interval.  The
per-bin version (:func:`fit_profile`) takes a bin's residual as correlated between windows
that put that part of the shaft at nearby distances from the needle plane
(``RestoreConfig.profile_corr``): the slab then passes the same tissue, and a window
beside those seen tells less than an independent one would.

The decision
------------
:func:`combined_step` is a pure ``step(state, observation) -> (state, command)``:

1. an opening design of five windows around the start (the start, then ``+-probe_step``
   in translation and ``+-rotation_probe_step`` in rotation, each one move within the
   step limits);
2. then, after every window, the model is fitted to all windows: while its estimate lies
   farther than a flank from every window seen, the probe goes towards it (steps within
   the limits, each one a window); near it, the next window is the candidate around the
   estimate (``+-flank``, ``+-rotation_flank`` and the diagonals) that narrows the two
   intervals most per window it costs;
   while too few windows located the shaft for the profile model but one did, the next
   window is around that one instead (:func:`_shaft_anchor`); while none did and no
   window's energy stands out of the others' (:func:`energy_stands_out`), the probe searches
   farther out in translation instead (``shaft_search``, :func:`search_targets`);
3. it stops when the intervals' half-widths are within ``peak_tolerance`` (mm) and
   ``rotation_tolerance`` (deg) ("converged"; with ``shaft_tolerance``, also when the
   imaged shaft's two ends are that close to the plane, :func:`shaft_sd`) or when the
   next window would overrun ``combined_positions`` ("budget"), and goes to the
   estimate (to the best window seen instead when the estimate lies beyond a flank
   from every window: no window has looked there);
4. with ``echo_refine`` (on by default), instead of ending there it reads the needle's
   own B-mode echo (:func:`vibalign.energy.needle_echo`, in the band about the shaft
   located in the most energetic window): first in three windows translated by
   ``-+echo_translation_step`` (:func:`echo_translation_targets`), whose vertex puts the
   shaft's middle in the plane (the echo's peak in the turn moves with it), then in
   three windows turned by
   ``-+echo_rotation_step`` about the middle of the imaged shaft (:func:`echo_targets`),
   and ends at the vertex of the parabola through them, turned about that middle; an
   end the brightest moves the three (``echo_shifts``), three that cannot decide (flat,
   or within their noise) can be read again at twice the step (``echo_rotation_widen``,
   off by default), and a flat echo or a window whose needle does not stand out ends at the model's
   estimate.  The energy's estimate
   errs along the ridge (a turn about the shaft's middle), which is the turn the echo
   resolves: near the plane the energy follows the tissue's speckle, the echo the
   needle.

Both fits take a Gaussian prior on the rotation about the start
(``rotation_prior_sd``), which matters only along a flat ridge.

``no_signal``, ``max_wall_time`` and ``max_iterations`` are decided here too, so
:func:`vibalign.control.replay_session` reproduces every decision and stop from the
record.  See docs/algorithm.md.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .._errors import InputError
from .._types import Axis
from ._config import RestoreConfig, relative_to_drift
from ._controller import _clean_line, parabolic_peak
from ._estimator import WIDTH_BOUNDS, energy_sigma

__all__ = [
    "CombinedCommand",
    "CombinedObservation",
    "CombinedState",
    "ProfileFit",
    "RidgeFit",
    "combined_step",
    "echo_targets",
    "echo_translation_targets",
    "energy_stands_out",
    "fit_profile",
    "fit_ridge",
    "initial_combined_state",
    "ridge_energy",
    "search_targets",
    "shaft_extent",
    "shaft_profile",
    "shaft_sd",
    "shaft_view",
]

_SQRT2 = math.sqrt(2.0)
#: Grid of the fit's starting points: translation and rotation spacing (mm, deg), and
#: how far beyond the windows seen it reaches.
_GRID_STEP = (0.25, 1.0)
_GRID_REACH = (4.0, 15.0)
#: Starting points refined by least squares (the best of the grid's local minima).
_STARTS = 4
#: A candidate within this many flanks of a pose already seen is not measured again.
REPEAT_RADIUS = 0.25
#: A shaft estimate is used when locate_needle's confidence is at least this.
MIN_SHAFT_CONFIDENCE = 0.3


# -- the model ---------------------------------------------------------------------------
def ridge_energy(y, r, *, floor, amplitude, center_mm, center_deg, width, shaft):
    """The two-dimensional attenuation model (see the module docstring).

    Parameters
    ----------
    y, r : array_like
        Probe displacement from the start: elevation (mm) and rotation (deg).
    floor, amplitude : float
    center_mm, center_deg : float
        The aligned pose in the same coordinates.
    width : float
        Attenuation width (mm).
    shaft : (2,) tuple of float
        Lateral extent ``(x0, x1)`` of the imaged shaft, mm from the probe's centre line.

    Returns
    -------
    energy : ndarray
        Broadcast shape of ``y`` and ``r``.
    """
    from scipy.special import erf

    x0, x1 = float(shaft[0]), float(shaft[1])
    th = np.radians(np.asarray(r, float) - center_deg)
    d = (np.asarray(y, float) - center_mm) * math.cos(math.radians(center_deg))
    s = np.sin(th)
    a = (d + x0 * s) / (_SQRT2 * width)
    b = (d + x1 * s) / (_SQRT2 * width)
    diff = b - a
    small = np.abs(diff) < 1e-6
    safe = np.where(small, 1.0, diff)
    mean = np.where(
        small, np.exp(-((0.5 * (a + b)) ** 2)), 0.5 * math.sqrt(math.pi) * (erf(b) - erf(a)) / safe
    )
    return floor + amplitude * mean


@dataclass(frozen=True)
class RidgeFit:
    """The two-dimensional attenuation model fitted to the windows so far.

    Attributes
    ----------
    center_mm, center_deg : float
        The aligned pose (displacement from the start).
    sd_mm, sd_deg : float
        Their posterior standard deviations (inflated by the reduced chi-square when the
        residuals exceed the stated uncertainties).
    floor, amplitude, width : float
    chi2_red : float
    shaft : (2,) tuple of float
    covariance : (5, 5) ndarray
        Of (floor, amplitude, center_mm, center_deg, width), inflated as the sds are.
    """

    center_mm: float
    center_deg: float
    sd_mm: float
    sd_deg: float
    floor: float
    amplitude: float
    width: float
    chi2_red: float
    shaft: tuple[float, float]
    covariance: np.ndarray

    @property
    def params(self) -> np.ndarray:
        return np.array([self.floor, self.amplitude, self.center_mm, self.center_deg, self.width])

    def predict(self, y, r) -> np.ndarray:
        return _model(self.params, y, r, self.shaft)

    def variances_after(self, y: float, r: float, sigma: float) -> tuple[float, float]:
        """Predicted variances of the two centres after one more window at ``(y, r)``."""
        j = _jacobian(self.params, np.array([y]), np.array([r]), self.shaft)[0]
        info = _inverse(self.covariance) + np.outer(j, j) / (sigma * sigma)
        cov = _inverse(info)
        return float(cov[2, 2]), float(cov[3, 3])


def _model(p, y, r, shaft):
    floor, amp, cy, cr, w = p
    return ridge_energy(
        y, r, floor=floor, amplitude=amp, center_mm=cy, center_deg=cr, width=w, shaft=shaft
    )


def _jacobian(p, y, r, shaft) -> np.ndarray:
    """d model / d params at the points, (N, 5), by central differences."""
    p = np.asarray(p, float)
    steps = np.array([1.0, 1.0, 1e-4, 1e-3, 1e-4])  # floor and amplitude enter linearly
    cols = []
    for k in range(5):
        if k == 0:
            cols.append(np.ones(np.shape(y)))
            continue
        if k == 1:
            q = p.copy()
            q[0], q[1] = 0.0, 1.0
            cols.append(_model(q, y, r, shaft))
            continue
        hi, lo = p.copy(), p.copy()
        hi[k] += steps[k]
        lo[k] -= steps[k]
        cols.append((_model(hi, y, r, shaft) - _model(lo, y, r, shaft)) / (2 * steps[k]))
    return np.column_stack(cols)


def _inverse(m: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(m)
    except np.linalg.LinAlgError:
        return np.linalg.pinv(m)


def fit_ridge(
    ys: Sequence[float],
    rs: Sequence[float],
    energies: Sequence[float],
    sigmas: Sequence[float],
    *,
    shaft: tuple[float, float],
    width: float,
    width_prior_cv: float = 0.3,
    floor_fraction: float | None = None,
    floor_prior_sd: float = 0.15,
    reach_mm: float = 10.0,
    reach_deg: float = 20.0,
    rotation_prior_sd: float | None = None,
) -> RidgeFit | None:
    """Fit the two-dimensional attenuation model to every window, weighted.

    Parameters
    ----------
    ys, rs, energies, sigmas : (N,) sequence of float
        One entry per window: elevation (mm) and rotation (deg) displacement, E_avg and
        its standard deviation.
    shaft : (2,) tuple of float
        Lateral extent of the imaged shaft (mm from the probe's centre line).
    width : float
        Prior width (mm, the calibrated translation width).
    width_prior_cv, floor_fraction, floor_prior_sd
        The priors, as for :func:`vibalign.control.fit_peak`.
    reach_mm, reach_deg : float
        The centres are looked for within these distances of the start (the travel
        limits).
    rotation_prior_sd : float or None
        Standard deviation (deg) of a Gaussian prior on ``center_deg`` about the start
        (``RestoreConfig.rotation_prior_sd``); ``None``: none.

    Returns
    -------
    RidgeFit or None
        ``None`` with fewer than 4 windows at distinct poses, or when no fit has a
        positive amplitude.

    Notes
    -----
    The model has local minima (the ridge can be matched on either side), so the
    centres are first searched on a grid (floor and amplitude solved linearly, the width
    at its prior) and the best few grid points refined by bounded least squares
    (scipy.optimize.least_squares); the best refinement is kept.
    """
    from scipy.optimize import least_squares

    y = np.asarray(ys, float)
    r = np.asarray(rs, float)
    e = np.asarray(energies, float)
    s = np.asarray(sigmas, float)
    if not (y.shape == r.shape == e.shape == s.shape) or y.ndim != 1:
        raise ValueError("fit_ridge: ys, rs, energies and sigmas must be 1-D of equal length")
    poses = {(round(a, 6), round(b, 6)) for a, b in zip(y, r, strict=True)}
    if len(poses) < 4 or not (width > 0) or e.max() <= 0:
        return None
    shaft = (float(min(shaft)), float(max(shaft)))
    s = np.maximum(s, 1e-12 * float(e.max()))
    wts = 1.0 / s**2

    # 1. grid over the centres: floor and amplitude by weighted linear least squares
    ly = max(y.min() - _GRID_REACH[0], -reach_mm)
    hy = min(y.max() + _GRID_REACH[0], reach_mm)
    lr = max(r.min() - _GRID_REACH[1], -reach_deg)
    hr = min(r.max() + _GRID_REACH[1], reach_deg)
    gy = np.arange(ly, hy + 1e-9, _GRID_STEP[0])
    gr = np.arange(lr, hr + 1e-9, _GRID_STEP[1])
    cy, cr = np.meshgrid(gy, gr, indexing="ij")
    m = _grid_basis(y, r, cy, cr, width, shaft)  # (gy, gr, N)
    sw, sm, smm = wts.sum(), (wts * m).sum(-1), (wts * m * m).sum(-1)
    se, sme = (wts * e).sum(), (wts * m * e).sum(-1)
    det = sw * smm - sm * sm
    with np.errstate(divide="ignore", invalid="ignore"):
        amp = (sw * sme - sm * se) / det
        flo = (se - amp * sm) / sw
    amp = np.where(np.isfinite(amp) & (amp > 0), amp, 0.0)
    flo = np.clip(np.where(np.isfinite(flo), flo, 0.0), 0.0, None)
    res = flo[..., None] + amp[..., None] * m - e
    cost = (wts * res * res).sum(-1)
    cost = np.where(amp > 0, cost, np.inf) + _prior_cost(cr, rotation_prior_sd)
    if not np.isfinite(cost).any():
        return None
    starts = _local_minima(cost, _STARTS)

    # 2. refine the best grid points, all parameters free (with the priors)
    w_sd = width_prior_cv * width

    def residuals(p):
        out = [(_model(p, y, r, shaft) - e) / s]
        if rotation_prior_sd is not None:
            out.append(np.array([p[3] / rotation_prior_sd]))
        if w_sd > 0:
            out.append(np.array([(p[4] - width) / w_sd]))
        if floor_fraction is not None:
            fraction = p[0] / max(p[0] + p[1], 1e-300)
            out.append(np.array([(fraction - floor_fraction) / floor_prior_sd]))
        return np.concatenate(out)

    w_lo, w_hi = WIDTH_BOUNDS if w_sd > 0 else (1 - 1e-9, 1 + 1e-9)
    lower = np.array([0.0, 0.0, -reach_mm, -reach_deg, width * w_lo])
    upper = np.array([np.inf, np.inf, reach_mm, reach_deg, width * w_hi])
    best = None
    for i, j in starts:
        p0 = np.array([flo[i, j], max(amp[i, j], 1e-9 * e.max()), cy[i, j], cr[i, j], width])
        p0 = np.clip(p0, lower + 1e-9, upper - 1e-9)
        try:
            sol = least_squares(residuals, p0, bounds=(lower, upper), x_scale="jac", max_nfev=200)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None or not (best.x[1] > 0) or not np.all(np.isfinite(best.x)):
        return None
    p = best.x
    jac = _jacobian(p, y, r, shaft) / s[:, None]
    info = jac.T @ jac
    if w_sd > 0:
        info[4, 4] += 1.0 / w_sd**2
    if rotation_prior_sd is not None:
        info[3, 3] += 1.0 / rotation_prior_sd**2
    else:
        info[4, 4] = 1.0
    if floor_fraction is not None:  # the floor prior's row, linearised
        tot = p[0] + p[1]
        g = np.array([p[1] / tot**2, -p[0] / tot**2, 0, 0, 0]) / floor_prior_sd
        info = info + np.outer(g, g)
    cov = _inverse(info)
    rr = (_model(p, y, r, shaft) - e) / s
    n_priors = (1 if w_sd > 0 else 0) + (1 if floor_fraction is not None else 0)
    n_priors += 1 if rotation_prior_sd is not None else 0
    dof = y.size - (5 if w_sd > 0 else 4) + n_priors
    chi2_red = float(np.sum(rr * rr) / dof) if dof > 0 else math.nan
    cov = cov * (max(1.0, chi2_red) if math.isfinite(chi2_red) else 1.0)
    return RidgeFit(
        center_mm=float(p[2]),
        center_deg=float(p[3]),
        sd_mm=float(math.sqrt(max(cov[2, 2], 0.0))),
        sd_deg=float(math.sqrt(max(cov[3, 3], 0.0))),
        floor=float(p[0]),
        amplitude=float(p[1]),
        width=float(p[4]),
        chi2_red=chi2_red,
        shaft=shaft,
        covariance=cov,
    )


def _prior_cost(cr, sd: float | None):
    """The rotation prior's term of the fit's cost (0 without a prior)."""
    return 0.0 if sd is None else (np.asarray(cr, float) / sd) ** 2


def _grid_basis(y, r, cy, cr, width, shaft) -> np.ndarray:
    """The model's shape (floor 0, amplitude 1) at every window for every grid centre:
    ``(len(gy), len(gr), N)``."""
    from scipy.special import erf

    x0, x1 = shaft
    th = np.radians(r[None, None, :] - cr[..., None])
    d = (y[None, None, :] - cy[..., None]) * np.cos(np.radians(cr))[..., None]
    sn = np.sin(th)
    a = (d + x0 * sn) / (_SQRT2 * width)
    b = (d + x1 * sn) / (_SQRT2 * width)
    diff = b - a
    small = np.abs(diff) < 1e-6
    safe = np.where(small, 1.0, diff)
    return np.where(
        small, np.exp(-((0.5 * (a + b)) ** 2)), 0.5 * math.sqrt(math.pi) * (erf(b) - erf(a)) / safe
    )


def _local_minima(cost: np.ndarray, k: int) -> list[tuple[int, int]]:
    """Up to ``k`` grid points that are local minima of ``cost``, lowest first."""
    from scipy.ndimage import minimum_filter

    finite = np.where(np.isfinite(cost), cost, np.inf)
    local = (finite == minimum_filter(finite, size=3, mode="nearest")) & np.isfinite(finite)
    idx = np.argwhere(local)
    order = np.argsort(finite[local])
    out = [tuple(int(v) for v in idx[o]) for o in order[:k]]
    if not out:
        out = [tuple(int(v) for v in np.unravel_index(np.argmin(finite), cost.shape))]
    return out


def _usable(heatmap, pixel_mm):
    """The heatmap as a float array when a shaft can be read from it, else None."""
    if heatmap is None or pixel_mm is None:
        return None
    heat = np.asarray(heatmap, float)
    if heat.ndim != 2 or not np.isfinite(heat).all() or heat.max() <= 0:
        return None
    return heat


def _located(heatmap, pixel_mm):
    """``(heat, estimate)`` of a usable heatmap, or None (see :func:`shaft_extent`)."""
    heat = _usable(heatmap, pixel_mm)
    if heat is None:
        return None
    from ..energy import locate_needle

    try:
        est = locate_needle(heat)
    except ValueError:
        return None
    if est.line_px is None or not est.confidence >= MIN_SHAFT_CONFIDENCE:
        return None
    return heat, est


def shaft_view(heatmap, *, pixel_mm: float | None, along=None):
    """``(shaft_extent, shaft_profile, estimate)`` of one heatmap from one line fit.

    Parameters
    ----------
    heatmap : (H, W) ndarray or None
    pixel_mm : float or None
    along : NeedleEstimate, optional
        The shaft located in an earlier window.  When this heatmap's own line fit finds
        no shaft, the profile is taken along that line instead (extent and estimate are
        then ``None``): the plane far from the needle shows no line, and the energy of
        the bins where the shaft lies, near their floors, is the evidence that the
        needle is not there.  Without it such windows told the profile model nothing,
        and an approach could walk on while E fell (a realistic run went to 9.7 mm).

    Returns
    -------
    extent : (x0, x1, confidence) or None
        As :func:`shaft_extent`.
    profile : tuple of (x_mm, energy) pairs, or None
        As :func:`shaft_profile`.
    estimate : NeedleEstimate or None
        This heatmap's own shaft.
    """
    found = _located(heatmap, pixel_mm)
    if found is None:
        heat = None if along is None or along.line_px is None else _usable(heatmap, pixel_mm)
        return None, None if heat is None else _profile(heat, along, pixel_mm), None
    return _extent(*found, pixel_mm), _profile(*found, pixel_mm), found[1]


def shaft_extent(heatmap, *, pixel_mm: float | None) -> tuple[float, float, float] | None:
    """Lateral extent of the imaged shaft in a heatmap: ``(x0, x1, confidence)``.

    ``x`` in mm from the image's middle column (the probe's centre line), from the two
    ends of :func:`vibalign.energy.locate_needle`'s energetic segment.  ``None`` when the
    pixel size is unknown, the heatmap is missing, or the line's confidence is below
    :data:`MIN_SHAFT_CONFIDENCE`.
    """
    found = _located(heatmap, pixel_mm)
    return None if found is None else _extent(*found, pixel_mm)


def _extent(heat, est, pixel_mm):
    mid = 0.5 * (heat.shape[1] - 1)
    xs = sorted((float(p[0]) - mid) * float(pixel_mm) for p in est.line_px)
    return xs[0], xs[1], float(est.confidence)


#: Lateral bins (mm) of the shaft's energy profile, and half the band across the shaft
#: (mm) whose mean energy each bin takes.
PROFILE_BIN_MM = 1.5
PROFILE_BAND_MM = 1.5
#: A bin enters a window's profile when the segment runs at least this fraction of the
#: bin's width within it (length along the line: a steep shaft crosses a bin's lateral
#: width in a longer stretch; an end bin barely reached takes its energy from the few
#: pixels by the tip or the image edge, an outlier), and the fit when at least this
#: fraction of the windows with a profile (and 3) saw it.  (Measured on tuning draws:
#: counting lateral cover instead dropped the end bins of steep shafts and did worse.)
PROFILE_MIN_COVER = 0.9
PROFILE_MIN_SEEN = 0.5


def shaft_profile(heatmap, *, pixel_mm: float | None) -> tuple[tuple[float, float], ...] | None:
    """The heatmap's energy along the shaft, binned by lateral position.

    The shaft is :func:`vibalign.energy.locate_needle`'s line in this heatmap; each bin
    of :data:`PROFILE_BIN_MM` of lateral position (mm from the image's middle column,
    bins centred on multiples of the bin width) that the energetic segment covers gives
    the mean energy of the band within :data:`PROFILE_BAND_MM` of the line.

    Returns
    -------
    profile : tuple of (x_mm, energy) pairs, or None
        ``None`` as for :func:`shaft_extent`.
    """
    found = _located(heatmap, pixel_mm)
    return None if found is None else _profile(*found, pixel_mm)


def _profile(heat, est, pixel_mm):
    from scipy.ndimage import map_coordinates

    (c0, r0), (c1, r1) = est.line_px
    n = max(int(math.hypot(c1 - c0, r1 - r0)), 2)
    t = np.linspace(0.0, 1.0, n)
    a = math.radians(est.angle_deg)
    half = max(round(PROFILE_BAND_MM / float(pixel_mm)), 1)
    across = np.arange(-half, half + 1)
    cc = c0 + t[:, None] * (c1 - c0) - across[None, :] * math.sin(a)
    rr = r0 + t[:, None] * (r1 - r0) + across[None, :] * math.cos(a)
    vals = map_coordinates(heat, [rr.ravel(), cc.ravel()], order=1, mode="nearest")
    along = vals.reshape(cc.shape).mean(axis=1)
    mid = 0.5 * (heat.shape[1] - 1)
    x = (c0 + t * (c1 - c0) - mid) * float(pixel_mm)
    k = np.round(x / PROFILE_BIN_MM).astype(int)
    out = []
    for b in np.unique(k):
        sel = k == b
        if sel.sum() * float(pixel_mm) >= PROFILE_MIN_COVER * PROFILE_BIN_MM:  # along the line
            out.append((float(b * PROFILE_BIN_MM), float(along[sel].mean())))
    return tuple(out) if len(out) >= 2 else None


@dataclass(frozen=True)
class ProfileFit:
    """The per-bin model fitted to the shaft's energy profiles of the windows so far.

    Each lateral bin ``k`` of the shaft has its own floor and amplitude (the tissue
    around that part of the shaft), and its energy in window ``i`` is
    ``f_k + a_k exp(-(d_i + x_k sin theta_i)^2 / (2 w^2))``: one window sees the
    distance of every part of the shaft from its plane, so both centres follow from few
    windows.

    Attributes
    ----------
    center_mm, center_deg, sd_mm, sd_deg, width, chi2_red
        As in :class:`RidgeFit`.
    bins : (K,) ndarray
        Lateral bin centres (mm).
    floors, amplitudes : (K,) ndarray
    covariance : (3, 3) ndarray
        Of (center_mm, center_deg, width), the bins' floors and amplitudes profiled out.
    profile_cv : float
        Relative standard deviation assumed for one bin's energy.
    profile_corr, profile_corr_mm : float
        The share of it correlated between windows at nearby elevations, and over how
        many mm (0: independent windows); see :func:`fit_profile`.
    inflation : float
        The factor (reduced chi-square, at least 1) the covariance was inflated by.
    data : tuple of (N,) ndarray, (N,) ndarray, (N, K) ndarray
        The windows' poses and the bins' energies fitted (NaN: a bin not seen).
    priors : tuple
        The rotation prior's sd (or None) and the width prior's sd (0: width held).
    """

    center_mm: float
    center_deg: float
    sd_mm: float
    sd_deg: float
    width: float
    chi2_red: float
    bins: np.ndarray
    floors: np.ndarray
    amplitudes: np.ndarray
    covariance: np.ndarray
    profile_cv: float
    profile_corr: float = 0.0
    profile_corr_mm: float = 0.2
    inflation: float = 1.0
    data: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    priors: tuple[float | None, float] = (None, 0.0)

    def variances_after(self, y: float, r: float, sigma: float | None = None):
        """Predicted variances of the two centres after one more window at ``(y, r)``
        (the bins' floors and amplitudes held at their estimates; with correlated bins,
        profiled out, and the new window's correlation with the windows seen included)."""
        p = np.array([self.center_mm, self.center_deg, self.width])
        if self.profile_corr > 0 and self.data is not None:
            ys, rs, table = self.data
            info = _bins_information(
                p, ys, rs, self.bins, table, self.floors, self.amplitudes,
                cv=self.profile_cv, corr=self.profile_corr, corr_mm=self.profile_corr_mm,
                priors=self.priors, extra=(float(y), float(r)),
            )  # fmt: skip
            cov = _inverse(info) * self.inflation
            return float(cov[0, 0]), float(cov[1, 1])
        g, dg = _bin_shapes(p, [y], [r], self.bins)
        sig = np.maximum(self.profile_cv * (self.floors + self.amplitudes * g[0]), 1e-12)
        j = np.column_stack([self.amplitudes * d[0] for d in dg]) / sig[:, None]
        cov = _inverse(_inverse(self.covariance) + j.T @ j)
        return float(cov[0, 0]), float(cov[1, 1])


def _bin_table(profiles, ys, rs):
    """Windows with a profile, as arrays: poses (N,), bins (K,), energies (N, K) with
    NaN where a window's segment does not cover a bin."""
    keep = [i for i, p in enumerate(profiles) if p]
    bins = sorted({x for i in keep for x, _ in profiles[i]})
    col = {x: j for j, x in enumerate(bins)}
    table = np.full((len(keep), len(bins)), np.nan)
    for row, i in enumerate(keep):
        for x, e in profiles[i]:
            table[row, col[x]] = e
    return np.asarray(ys, float)[keep], np.asarray(rs, float)[keep], np.array(bins), table


def _bin_elevations(p, y, r, bins) -> np.ndarray:
    """``(N, K)``: each bin's distance from the image plane, ``d + x sin(theta)``."""
    cy, cr = float(p[0]), float(p[1])
    th = np.radians(np.asarray(r, float)[:, None] - cr)
    d = (np.asarray(y, float)[:, None] - cy) * math.cos(math.radians(cr))
    return d + np.asarray(bins, float)[None, :] * np.sin(th)


def _bin_shapes(p, y, r, bins):
    """The model's attenuation ``(N, K)`` at (center_mm, center_deg, width) ``p`` and its
    derivatives by each of the three, by central differences."""
    p = np.asarray(p, float)

    def shapes(q):
        return np.exp(-(_bin_elevations(q, y, r, bins) ** 2) / (2 * q[2] * q[2]))

    dg = []
    for k, h in enumerate((1e-4, 1e-3, 1e-4)):
        hi, lo = p.copy(), p.copy()
        hi[k] += h
        lo[k] -= h
        dg.append((shapes(hi) - shapes(lo)) / (2 * h))
    return shapes(p), dg


def _bin_covariance(u, s, corr: float, corr_mm: float) -> np.ndarray:
    """One bin's ``(n, n)`` covariance over windows at elevations ``u`` with standard
    deviations ``s``: a share ``corr`` of the variance correlated over ``corr_mm`` of
    elevation (the same tissue under the slab), the rest independent."""
    du = (u[:, None] - u[None, :]) / corr_mm
    rho = corr * np.exp(-0.5 * du * du)
    np.fill_diagonal(rho, 1.0)
    return s[:, None] * s[None, :] * rho


def _bins_information(p, y, r, bins, table, floors, amps, *, cv, corr, corr_mm, priors,
                      extra=None) -> np.ndarray:  # fmt: skip
    """Fisher information ``(3, 3)`` of (center_mm, center_deg, width) from the bins'
    correlated energies, each bin's floor and amplitude profiled out; with ``extra`` a
    ``(y, r)`` window added, predicted at the model and correlated with those seen."""
    p = np.asarray(p, float)
    y, r = np.asarray(y, float), np.asarray(r, float)
    if extra is not None:
        y, r = np.append(y, extra[0]), np.append(r, extra[1])
    g, dg = _bin_shapes(p, y, r, bins)
    u = _bin_elevations(p, y, r, bins)
    info = np.zeros((3, 3))
    scale = max(float(np.nanmax(table)), 1e-300)
    for k in range(bins.size):
        rows = np.flatnonzero(np.isfinite(table[:, k]))
        e = table[rows, k]
        if extra is not None:
            rows = np.append(rows, y.size - 1)
            e = np.append(e, floors[k] + amps[k] * g[-1, k])
        s = np.maximum(cv * np.abs(e), 1e-12 * scale)
        cinv = _inverse(_bin_covariance(u[rows, k], s, corr, corr_mm))
        jac = np.column_stack([amps[k] * d[rows, k] for d in dg] + [np.ones(rows.size), g[rows, k]])
        full = jac.T @ cinv @ jac
        tt, tb, bb = full[:3, :3], full[:3, 3:], full[3:, 3:]
        info += tt - tb @ _inverse(bb) @ tb.T
    rot_sd, w_sd = priors
    if rot_sd is not None:
        info[1, 1] += 1.0 / rot_sd**2
    if w_sd > 0:
        info[2, 2] += 1.0 / w_sd**2
    else:
        info[2, :] = info[:, 2] = 0.0
        info[2, 2] = 1.0
    return info


def fit_profile(
    ys: Sequence[float],
    rs: Sequence[float],
    profiles: Sequence[Sequence[tuple[float, float]] | None],
    *,
    width: float,
    width_prior_cv: float = 0.3,
    profile_cv: float = 0.18,
    profile_corr: float = 0.0,
    profile_corr_mm: float = 0.2,
    reach_mm: float = 10.0,
    reach_deg: float = 20.0,
    rotation_prior_sd: float | None = None,
) -> ProfileFit | None:
    """Fit the per-bin model (:class:`ProfileFit`) to the windows' shaft profiles.

    Parameters
    ----------
    ys, rs : (N,) sequence of float
        Poses of the windows (mm, deg from the start).
    profiles : (N,) sequence
        Each window's :func:`shaft_profile` (``None``: the window is left out).
    width : float
        Prior attenuation width (mm).
    width_prior_cv : float
    profile_cv : float
        Relative standard deviation of one bin's energy (speckle of a few hundred
        pixels, the landscape's bumps; 0.18 measured in the simulator, the default of
        ``RestoreConfig.profile_cv``); the covariance is inflated by the reduced
        chi-square when the residuals say more.
    profile_corr, profile_corr_mm : float
        The share of that variance that a bin's energy shares with the bin's other
        windows at a nearby elevation ``u = d + x sin(theta)`` (correlation
        ``profile_corr * exp(-du^2 / (2 profile_corr_mm^2))``): the slab passes the same
        tissue.  0 (default here): independent windows.  With a share,
        the centres' covariance and a candidate window's predicted gain use that
        covariance; the estimate is the independent fit's (``RestoreConfig.profile_corr``).
    reach_mm, reach_deg : float
        The centres are looked for within these distances of the start.
    rotation_prior_sd : float or None
        As for :func:`fit_ridge`.

    Returns
    -------
    ProfileFit or None
        ``None`` with fewer than 4 windows with a profile at distinct poses or fewer
        than 2 bins seen by at least 3 windows.

    Notes
    -----
    Variable projection: for given centres and width, each bin's floor and amplitude
    are a weighted linear least-squares fit; the centres are searched on a grid (width
    at its prior), and the best grid points refined with the width free
    (scipy.optimize.least_squares on the projected residuals, whose Jacobian gives the
    centres' covariance with the linear parameters profiled out).
    """
    from scipy.optimize import least_squares

    if len(ys) != len(rs) or len(ys) != len(profiles):
        raise ValueError("fit_profile: ys, rs and profiles must have equal length")
    y, r, bins, table = _bin_table(profiles, ys, rs)
    if len({(round(a, 6), round(b, 6)) for a, b in zip(y, r, strict=True)}) < 4:
        return None
    seen = np.sum(np.isfinite(table), axis=0)
    keep = seen >= max(3.0, PROFILE_MIN_SEEN * table.shape[0])
    if keep.sum() < 2 or not (width > 0):
        return None
    bins, table = bins[keep], table[:, keep]
    mask = np.isfinite(table)
    e = np.where(mask, table, 0.0)
    sig = np.maximum(profile_cv * np.abs(e), 1e-12 * max(float(np.nanmax(table)), 1e-300))
    wts = np.where(mask, 1.0 / sig**2, 0.0)  # (N, K)

    def shapes(cy, cr, w):  # broadcast over leading grid axes: (..., N, K)
        cy, cr = np.asarray(cy, float)[..., None, None], np.asarray(cr, float)[..., None, None]
        th = np.radians(r[:, None] - cr)
        d = (y[:, None] - cy) * np.cos(np.radians(cr))
        return np.exp(-((d + bins[None, :] * np.sin(th)) ** 2) / (2 * w * w))

    def project(m):  # per-bin linear fit: floors, amplitudes, weighted residuals
        sw, se = wts.sum(-2), (wts * e).sum(-2)
        sm, smm, sme = (wts * m).sum(-2), (wts * m * m).sum(-2), (wts * m * e).sum(-2)
        det = sw * smm - sm * sm
        with np.errstate(divide="ignore", invalid="ignore"):
            amp = np.where(det > 0, (sw * sme - sm * se) / det, 0.0)
        amp = np.clip(amp, 0.0, None)
        flo = np.clip((se - amp * sm) / np.maximum(sw, 1e-300), 0.0, None)
        res = (flo[..., None, :] + amp[..., None, :] * m - e) * np.sqrt(wts)
        return flo, amp, res

    ly, hy = max(y.min() - _GRID_REACH[0], -reach_mm), min(y.max() + _GRID_REACH[0], reach_mm)
    lr, hr = max(r.min() - _GRID_REACH[1], -reach_deg), min(r.max() + _GRID_REACH[1], reach_deg)
    gy = np.arange(ly, hy + 1e-9, _GRID_STEP[0])
    gr = np.arange(lr, hr + 1e-9, _GRID_STEP[1])
    cy, cr = np.meshgrid(gy, gr, indexing="ij")
    _, _, res = project(shapes(cy, cr, width))
    cost = (res * res).sum(axis=(-1, -2)) + _prior_cost(cr, rotation_prior_sd)
    starts = _local_minima(cost, _STARTS)
    w_sd = width_prior_cv * width

    def residuals(p):
        out = [project(shapes(p[0], p[1], p[2]))[2].ravel()[mask.ravel()]]
        if rotation_prior_sd is not None:
            out.append(np.array([p[1] / rotation_prior_sd]))
        if w_sd > 0:
            out.append(np.array([(p[2] - width) / w_sd]))
        return np.concatenate(out)

    w_lo, w_hi = WIDTH_BOUNDS if w_sd > 0 else (1 - 1e-9, 1 + 1e-9)
    lower = np.array([-reach_mm, -reach_deg, width * w_lo])
    upper = np.array([reach_mm, reach_deg, width * w_hi])
    best = None
    for i, j in starts:
        p0 = np.clip(np.array([cy[i, j], cr[i, j], width]), lower + 1e-9, upper - 1e-9)
        try:
            sol = least_squares(residuals, p0, bounds=(lower, upper), x_scale="jac", max_nfev=100)
        except (ValueError, np.linalg.LinAlgError):
            continue
        if best is None or sol.cost < best.cost:
            best = sol
    if best is None or not np.all(np.isfinite(best.x)):
        return None
    p = best.x
    flo, amp, res = project(shapes(p[0], p[1], p[2]))
    n_obs = int(mask.sum())
    dof = n_obs - (2 * bins.size + (3 if w_sd > 0 else 2)) + (1 if w_sd > 0 else 0)
    dof += 1 if rotation_prior_sd is not None else 0
    priors = (rotation_prior_sd, w_sd)
    if profile_corr > 0:
        info = _bins_information(
            p, y, r, bins, table, flo, amp, cv=profile_cv, corr=profile_corr,
            corr_mm=profile_corr_mm, priors=priors,
        )  # fmt: skip
    else:
        info = best.jac.T @ best.jac
        if w_sd <= 0:
            info[2, 2] = 1.0
    cov = _inverse(info)
    chi2_red = float(np.sum(res * res) / dof) if dof > 0 else math.nan
    inflation = max(1.0, chi2_red) if math.isfinite(chi2_red) else 1.0
    cov = cov * inflation
    return ProfileFit(
        center_mm=float(p[0]),
        center_deg=float(p[1]),
        sd_mm=float(math.sqrt(max(cov[0, 0], 0.0))),
        sd_deg=float(math.sqrt(max(cov[1, 1], 0.0))),
        width=float(p[2]),
        chi2_red=chi2_red,
        bins=bins,
        floors=np.asarray(flo, float),
        amplitudes=np.asarray(amp, float),
        covariance=cov,
        profile_cv=profile_cv,
        profile_corr=profile_corr,
        profile_corr_mm=profile_corr_mm,
        inflation=inflation,
        data=(y, r, table),
        priors=priors,
    )


# -- the decision ------------------------------------------------------------------------
@dataclass(frozen=True)
class CombinedObservation:
    """One window as the combined controller sees it.

    Parameters
    ----------
    energy : float
        E_avg (>= 0).
    position_mm, position_deg : float
        Measured displacement from the start: elevation (mm) and rotation (deg).
    noise_floor, spread, elapsed_s : float or None
        As in :class:`vibalign.control.Observation`.
    shaft_mm : (2,) tuple of float or None
        Lateral extent of the imaged shaft in this window's heatmap
        (:func:`shaft_extent`); ``None``: not found.
    profile : tuple of (x_mm, energy) pairs or None
        The heatmap's energy along the shaft (:func:`shaft_profile`); ``None``: not
        found (the window then enters the E_avg model only).
    line_px : ((c0, r0), (c1, r1)) or None
        Under ``echo_refine``: the shaft's segment located in this window's heatmap
        (pixels), the band the echo stage reads if this window is the most energetic.
    echo, echo_contrast, echo_sd : float or None
        Under ``echo_refine``, in phase "echo": the needle's brightness in this window
        within the band about :attr:`CombinedState.echo_line`
        (:func:`vibalign.energy.needle_echo`), how far it stands out, and its own
        uncertainty (:attr:`~vibalign.energy.NeedleEcho.level_sd`; None: not known).
    """

    energy: float
    position_mm: float
    position_deg: float
    noise_floor: float | None = None
    spread: float | None = None
    elapsed_s: float | None = None
    shaft_mm: tuple[float, float] | None = None
    profile: tuple[tuple[float, float], ...] | None = None
    line_px: tuple[tuple[float, float], tuple[float, float]] | None = None
    echo: float | None = None
    echo_contrast: float | None = None
    echo_sd: float | None = None


@dataclass(frozen=True)
class CombinedCommand:
    """The requested move (before safety clipping, per axis) and whether the run ends."""

    move_mm: float
    move_deg: float
    done: bool = False
    status: str | None = None
    note: str = ""

    @property
    def is_zero(self) -> bool:
        return self.move_mm == 0.0 and self.move_deg == 0.0


@dataclass(frozen=True)
class CombinedState:
    """Explicit, immutable state of the combined controller."""

    config: RestoreConfig
    phase: str = "design"
    iteration: int = 0
    origin: tuple[float, float] | None = None
    history: tuple[tuple[float, float, float, float], ...] = ()  # (mm, deg, E, sigma)
    profiles: tuple[tuple[tuple[float, float], ...] | None, ...] = ()
    shaft: tuple[float, float] | None = None
    shaft_energy: float = -1.0
    signal_seen: bool = False
    estimate: tuple[float, float] | None = None
    goal: tuple[float, float] | None = None
    status: str | None = None
    # echo_refine: the most energetic window's located segment (and its E), the band the
    # echo is read in once phase "echo" starts, the pose it is read about, the windows
    # read (mm, deg, level, level sd), the shifts made, and the model stage's status
    best_line: tuple[tuple[float, float], tuple[float, float]] | None = None
    best_line_energy: float = -1.0
    echo_line: tuple[tuple[float, float], tuple[float, float]] | None = None
    echo_center: tuple[float, float] | None = None
    echo_points: tuple[tuple[float, float, float, float], ...] = ()
    echo_shifts: int = 0
    echo_status: str | None = None
    # the translation triple before the turn (echo_translation_step): its reads, shifts
    echo_axis: str = "rotation"
    echo_t_points: tuple[tuple[float, float, float, float], ...] = ()
    echo_t_shifts: int = 0
    # the turn's step over echo_rotation_step: doubled each time its three could not decide
    echo_scale: float = 1.0


def initial_combined_state(config: RestoreConfig) -> CombinedState:
    """The state before the first window (``config.axis`` must be ``"both"``)."""
    if not isinstance(config, RestoreConfig):
        raise InputError("initial_combined_state: config must be a RestoreConfig")
    if config.axis is not Axis.BOTH:
        raise InputError("initial_combined_state: config.axis must be 'both'")
    if config.width is None:
        raise InputError(
            "axis 'both' needs the attenuation width: run calibrate(axis='both') or set width"
        )
    return CombinedState(config=config)


def _about_shaft(shaft, deg: float) -> tuple[float, float]:
    """A rotation by ``deg`` about the middle of the imaged shaft, as (mm, deg): the
    elevation move that keeps the point where the plane crosses the shaft in place."""
    mid = 0.0 if shaft is None else 0.5 * (shaft[0] + shaft[1])
    return -mid * math.sin(math.radians(deg)), deg


def _about_ends(shaft, degs) -> list[tuple[float, float]]:
    """Turns by each of ``degs`` about either end of the shaft, as (mm, deg) moves."""
    if shaft is None:
        return []
    return [(-end * math.sin(math.radians(v)), v) for end in shaft for v in degs]


def narrow_offsets(cfg: RestoreConfig, shaft, *, far: bool = True) -> list[tuple[float, float]]:
    """The narrowing candidates, as (mm, deg) offsets from the estimate: the estimate
    itself, ``+-flank`` in translation, ``+-rotation_flank`` turned about the shaft's
    middle and either end, the same ``narrow_far`` times farther out (with ``far`` and
    ``narrow_far`` not None), and the four diagonals."""
    ft, fr = cfg.flank, cfg.rotation_flank
    offsets = [(0.0, 0.0), (ft, 0.0), (-ft, 0.0)]
    offsets += [_about_shaft(shaft, v) for v in (fr, -fr)]
    # rotations about the shaft's ends: the longest lever arm, the steepest fall
    offsets += _about_ends(shaft, (fr, -fr))
    if far and cfg.narrow_far is not None:  # farther out: elevations not seen yet
        far_y, far_r = cfg.narrow_far * ft, cfg.narrow_far * fr
        offsets += [(far_y, 0.0), (-far_y, 0.0)]
        offsets += [_about_shaft(shaft, v) for v in (far_r, -far_r)]
        offsets += _about_ends(shaft, (far_r, -far_r))
    k = 1.0 / math.sqrt(2.0)
    for sy in (1, -1):
        for sr in (1, -1):
            ay, ar = _about_shaft(shaft, sr * k * fr)
            offsets.append((sy * k * ft + ay, ar))
    return offsets


def _design(cfg: RestoreConfig, shaft) -> tuple[tuple[float, float], ...]:
    """The opening windows, relative to the start: translations of ``+-probe_step`` and
    rotations of ``+-rotation_probe_step`` about the middle of the shaft."""
    t, r = cfg.probe_step, cfg.rotation_probe_step
    return ((0.0, 0.0), (t, 0.0), _about_shaft(shaft, r), (-t, 0.0), _about_shaft(shaft, -r))


def _windows(cfg: RestoreConfig, a, b) -> int:
    """Windows a move from ``a`` to ``b`` costs (one per step of the slower axis)."""
    dy, dr = abs(b[0] - a[0]), abs(b[1] - a[1])
    if dy < 0.5 * cfg.min_step and dr < 0.5 * cfg.min_step_deg:
        return 0
    lim = cfg.limits
    return max(math.ceil(dy / lim.max_step_mm - 1e-9), math.ceil(dr / lim.max_step_deg - 1e-9), 1)


def _towards(cfg: RestoreConfig, p, target) -> tuple[float, float]:
    """The move from ``p`` towards ``target``, scaled down as a whole to one step."""
    dy, dr = target[0] - p[0], target[1] - p[1]
    scale = 1.0
    if abs(dy) > cfg.limits.max_step_mm:
        scale = min(scale, cfg.limits.max_step_mm / abs(dy))
    if abs(dr) > cfg.limits.max_step_deg:
        scale = min(scale, cfg.limits.max_step_deg / abs(dr))
    return dy * scale, dr * scale


def _inside_travel(cfg: RestoreConfig, target) -> tuple[float, float]:
    ty, tr = cfg.limits.max_travel_mm, cfg.limits.max_travel_deg
    return (min(max(target[0], -ty), ty), min(max(target[1], -tr), tr))


def _sees_signal(cfg: RestoreConfig, obs: CombinedObservation) -> bool:
    if obs.noise_floor is None or not math.isfinite(obs.noise_floor):
        return True
    return obs.energy > cfg.signal_snr * float(obs.noise_floor)


def _clean_profile(profile):
    if not profile:
        return None
    return tuple((float(x), float(e)) for x, e in profile)


def combined_fit(state: CombinedState) -> RidgeFit | ProfileFit | None:
    """The model fitted to the state's windows: the per-bin model of the shaft's
    profiles (:func:`fit_profile`) when it can be fitted, else the E_avg model
    (:func:`fit_ridge`); ``None`` before 4 distinct poses."""
    cfg = state.config
    if not state.history:
        return None
    h = np.asarray(state.history, float)
    fit = (
        None
        if cfg.combined_model == "ridge"
        else fit_profile(
            h[:, 0],
            h[:, 1],
            state.profiles,
            width=float(cfg.width),
            width_prior_cv=cfg.width_prior_cv,
            profile_cv=cfg.profile_cv,
            profile_corr=cfg.profile_corr,
            profile_corr_mm=cfg.profile_corr_mm,
            reach_mm=cfg.limits.max_travel_mm,
            reach_deg=cfg.limits.max_travel_deg,
            rotation_prior_sd=cfg.rotation_prior_sd,
        )
    )
    if fit is not None:
        return fit
    shaft = state.shaft if state.shaft is not None else (-20.0, 20.0)
    return fit_ridge(
        h[:, 0],
        h[:, 1],
        h[:, 2],
        h[:, 3],
        shaft=shaft,
        width=float(cfg.width),
        width_prior_cv=cfg.width_prior_cv,
        floor_fraction=cfg.floor_fraction,
        floor_prior_sd=cfg.floor_prior_sd,
        reach_mm=cfg.limits.max_travel_mm,
        reach_deg=cfg.limits.max_travel_deg,
        rotation_prior_sd=cfg.rotation_prior_sd,
    )


def centres_covariance(fit: RidgeFit | ProfileFit) -> np.ndarray:
    """The (2, 2) covariance of the fit's centres, (mm, deg)."""
    cov = np.asarray(fit.covariance, float)
    k = 2 if isinstance(fit, RidgeFit) else 0
    return cov[k : k + 2, k : k + 2]


def shaft_sd(fit: RidgeFit | ProfileFit, shaft: tuple[float, float]) -> tuple[float, float]:
    """Standard deviations (mm) of the distance of the imaged shaft's two ends from the
    image plane, with the probe at the fit's estimate.

    At the estimate, the end at lateral ``x`` lies ``-(dc_y cos c_r + x dc_r)`` off the
    plane for errors ``(dc_y, dc_r)`` of the centres (``dc_r`` in radians), so its
    variance is the centres' covariance projected on ``(cos c_r, x)``.  Along the ridge
    (a turn about the shaft's middle) both ends move little: the needle is in the plane
    though the rotation is uncertain.
    """
    cov = centres_covariance(fit)
    out = []
    for x in shaft:
        g = np.array([math.cos(math.radians(fit.center_deg)), float(x) * math.pi / 180.0])
        out.append(float(math.sqrt(max(g @ cov @ g, 0.0))))
    return out[0], out[1]


def search_targets(cfg: RestoreConfig, state: CombinedState) -> list[tuple[float, float]]:
    """The poses (mm, deg from the start) the search for the shaft visits, in order:
    translations of ``k * probe_step`` for each ``k`` in ``shaft_search``, nearest
    first, each first on the side whose opening translation window had more energy.
    Empty before the opening design has been seen."""
    h = state.history
    if state.origin is None or len(h) < 4:
        return []
    side = 1.0 if h[1][2] >= h[3][2] else -1.0  # the design's (+probe_step, -probe_step)
    o, t = state.origin, cfg.probe_step
    return [_inside_travel(cfg, (o[0] + s * k * t, o[1]))
            for k in sorted(cfg.shaft_search) for s in (side, -side)]  # fmt: skip


def energy_stands_out(history, *, z: float) -> bool:
    """Whether the most energetic window stands out of the others: its energy exceeds
    their median by more than ``z`` times the two's combined noise.  A rise points to
    the needle; a window that merely reads low (a fall, or noise) does not say where it
    is.  ``history`` rows are ``(mm, deg, E, sigma)``; False for fewer than 3 windows."""
    h = np.asarray(history, float)
    if h.shape[0] < 3:
        return False
    best = int(np.argmax(h[:, 2]))
    rest = np.delete(h, best, axis=0)
    mid = rest[np.argsort(rest[:, 2])[(rest.shape[0] - 1) // 2]]  # the (lower) median
    return bool(h[best, 2] - mid[2] > z * math.hypot(h[best, 3], mid[3]))


def _search_target(cfg: RestoreConfig, st: CombinedState, p) -> tuple[float, float] | None:
    """The next pose of the search for the shaft (``shaft_search``), or None: a window
    has located it (or read a profile along it), a window's energy stands out of the
    others' (:func:`energy_stands_out`: the model has a rise to follow), the
    search cannot see the shaft (no ``pixel_mm``, model "ridge"), every target was
    visited, or the budget cannot take the next."""
    if not cfg.shaft_search or cfg.pixel_mm is None or cfg.combined_model != "profile":
        return None
    if st.shaft is not None or any(prof for prof in st.profiles):
        return None
    if energy_stands_out(st.history, z=cfg.confidence_z):
        return None  # the energy already rises somewhere: the model can follow it
    ft, fr = cfg.flank, cfg.rotation_flank
    for x in search_targets(cfg, st):
        if any(math.hypot((x[0] - v[0]) / ft, (x[1] - v[1]) / fr) < REPEAT_RADIUS
               for v in st.history):  # fmt: skip
            continue
        if st.iteration + _windows(cfg, p, x) + 1 > cfg.combined_positions:
            return None
        return x
    return None


def _best_seen(st: CombinedState) -> tuple[float, float]:
    """The pose (mm, deg) of the window whose shaft profile is brightest, or of the most
    energetic window when none located the shaft."""
    seen = [(max(e for _, e in prof), i) for i, prof in enumerate(st.profiles) if prof]
    i = max(seen)[1] if seen else max(range(len(st.history)), key=lambda k: st.history[k][2])
    return (st.history[i][0], st.history[i][1])


def _shaft_anchor(cfg: RestoreConfig, st: CombinedState, p) -> tuple[float, float] | None:
    """The next pose around the window that saw the shaft best, while too few windows
    saw it for the profile model (the E_avg fallback is then all there is, and under
    noise and tissue motion E_avg can be nearly flat over the whole range: following
    it ran the probe 10-30 deg away in realistic tuning runs, while the one window that
    located the shaft had the plane within a millimetre of the needle).

    The pattern is the opening design's, centred on that window (the one whose profile
    is brightest); a pose already seen is skipped, and so is one the budget cannot
    take.  ``None`` when no window saw the shaft or the pattern is exhausted.
    """
    seen = [(max(e for _, e in prof), i) for i, prof in enumerate(st.profiles) if prof]
    if not seen:
        return None
    a = st.history[max(seen)[1]]
    ft, fr = cfg.flank, cfg.rotation_flank
    best, cost = None, math.inf
    for dy, dr in _design(cfg, st.shaft)[1:]:
        x = _inside_travel(cfg, (a[0] + dy, a[1] + dr))
        if any(math.hypot((x[0] - v[0]) / ft, (x[1] - v[1]) / fr) < REPEAT_RADIUS
               for v in st.history):  # fmt: skip
            continue
        n = max(_windows(cfg, p, x), 1)
        if st.iteration + n + 1 > cfg.combined_positions:
            continue
        if n < cost:
            best, cost = x, n
    return best


def combined_step(
    state: CombinedState, observation: CombinedObservation
) -> tuple[CombinedState, CombinedCommand]:
    """Advance the combined controller by one window (see the module docstring).

    Parameters
    ----------
    state : CombinedState
        From :func:`initial_combined_state` or the previous call.
    observation : CombinedObservation

    Returns
    -------
    state : CombinedState
    command : CombinedCommand
        The requested move per axis, before the safety limits.
    """
    if state.phase == "done":
        raise InputError("combined_step: the controller is done; start again")
    o = observation
    vals = (o.energy, o.position_mm, o.position_deg)
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in vals) or o.energy < 0:
        raise InputError(
            "combined_step: observation needs a finite energy >= 0 and finite positions, "
            f"got {o.energy}, {o.position_mm}, {o.position_deg}"
        )
    cfg = state.config
    p = (relative_to_drift(cfg, float(o.position_mm), o.elapsed_s), float(o.position_deg))
    sigma = energy_sigma(
        float(o.energy),
        relative=math.hypot(cfg.repeat_cv, cfg.landscape_cv),
        spread=o.spread,
        noise_floor=o.noise_floor,
        floor_relative=cfg.floor_uncertainty,
    )
    shaft, shaft_e = state.shaft, state.shaft_energy
    if o.shaft_mm is not None and o.energy > shaft_e and state.phase != "echo":
        # the brightest window's shaft: the clearest band, the plane closest to the needle
        # (kept through phase "echo", whose three windows turn about its middle)
        shaft, shaft_e = (float(o.shaft_mm[0]), float(o.shaft_mm[1])), float(o.energy)
    line, line_e = state.best_line, state.best_line_energy
    seen = _clean_line(o.line_px)  # the one-axis step's check: None for none or a bad one
    if seen is not None and o.energy > line_e:
        line, line_e = seen, float(o.energy)
    st = dataclasses.replace(
        state,
        iteration=state.iteration + 1,
        origin=state.origin if state.origin is not None else p,
        history=(*state.history, (p[0], p[1], float(o.energy), sigma)),
        profiles=(*state.profiles, _clean_profile(o.profile)),
        shaft=shaft,
        shaft_energy=shaft_e,
        signal_seen=state.signal_seen or _sees_signal(cfg, o),
        best_line=line,
        best_line_energy=line_e,
    )

    def done(status: str, note: str, target=None, base=None):
        base = st if base is None else base
        if target is not None:
            move = (target[0] - p[0], target[1] - p[1])
            if _windows(cfg, p, target) > 1:  # longer than one step: go there first
                new = dataclasses.replace(base, phase="goal", goal=target, status=status)
                return new, CombinedCommand(*_towards(cfg, p, target), note=f"towards {note}")
            if _windows(cfg, p, target) == 0:
                move = (0.0, 0.0)
        else:
            move = (0.0, 0.0)
        new = dataclasses.replace(base, phase="done", status=status, goal=None)
        return new, CombinedCommand(move[0], move[1], done=True, status=status, note=note)

    def finish(status: str, note: str, target):
        """The model's stage ends at ``target``: go there, or read the echo about it."""
        if cfg.uses_echo and st.best_line is not None and st.shaft is not None:
            first = "translation" if cfg.echo_translation_step is not None else "rotation"
            new = dataclasses.replace(
                st, phase="echo", estimate=target, echo_line=st.best_line,
                echo_center=target, echo_points=(), echo_shifts=0,
                echo_status=status, echo_axis=first, echo_t_points=(), echo_t_shifts=0,
                echo_scale=1.0,
            )  # fmt: skip
            return _echo_next(new, p, done)
        return done(status, note, target)

    if o.elapsed_s is not None and o.elapsed_s > cfg.max_wall_s:
        return done("max_wall_time", f"stopped after {cfg.max_wall_s:g} s (max_wall_s)")
    if state.phase == "goal" and state.goal is not None:
        return done(state.status or "converged", "to estimate", state.goal)
    if state.phase == "echo":
        return _echo_window(st, o, p, done)
    origin = st.origin
    design = _design(cfg, st.shaft)
    if st.iteration < len(design):
        nxt = design[st.iteration]
        target = _inside_travel(cfg, (origin[0] + nxt[0], origin[1] + nxt[1]))
        new = dataclasses.replace(st, phase="design")
        return new, CombinedCommand(*_towards(cfg, p, target), note="design")
    if not st.signal_seen:
        return done("no_signal", "no vibration signal in the opening windows")
    target = _search_target(cfg, st, p)
    if target is not None:  # no heatmap has shown the needle yet: look farther for it
        new = dataclasses.replace(st, phase="search")
        return new, CombinedCommand(*_towards(cfg, p, target), note="search for the shaft")
    fit = combined_fit(st)
    h = st.history
    best = max(h, key=lambda v: v[2])
    if fit is None:
        return finish("converged", "to best (no model fit)", (best[0], best[1]))
    c = _inside_travel(cfg, (fit.center_mm, fit.center_deg))
    st = dataclasses.replace(st, estimate=c)
    used = st.iteration
    if isinstance(fit, RidgeFit) and cfg.combined_model == "profile":
        anchor = _shaft_anchor(cfg, st, p)
        if anchor is not None:  # too few windows saw the shaft: look around where one did
            new = dataclasses.replace(st, phase="anchor")
            return new, CombinedCommand(*_towards(cfg, p, anchor), note="shaft anchor")
    z = cfg.confidence_z
    ft, fr = cfg.flank, cfg.rotation_flank

    def dist(a, b) -> float:  # in flank units
        return math.hypot((a[0] - b[0]) / ft, (a[1] - b[1]) / fr)

    near = min(dist(c, (v[0], v[1])) for v in h)
    tight = z * fit.sd_mm <= cfg.peak_tolerance and z * fit.sd_deg <= cfg.rotation_tolerance
    if not tight and cfg.shaft_tolerance is not None and st.shaft is not None:
        tight = z * max(shaft_sd(fit, st.shaft)) <= cfg.shaft_tolerance
    if tight and near <= 1.0:
        return finish("converged", "to estimate", c)
    if used >= cfg.max_iterations:
        return done("max_iterations", "to estimate", c)
    if near > 1.0:  # far from every window: go and look there
        if used + _windows(cfg, p, c) + 1 > cfg.combined_positions:
            # no window left to look there: end where the needle was seen best, not at
            # a pose no window has seen (an E_avg fit can extrapolate anywhere)
            return finish("budget", "to best window (estimate unseen)", _best_seen(st))
        new = dataclasses.replace(st, phase="approach")
        return new, CombinedCommand(*_towards(cfg, p, c), note="approach")
    # near the estimate: the window that narrows both intervals most per window it costs
    sig_rel = math.hypot(cfg.repeat_cv, cfg.landscape_cv)
    tol = (cfg.peak_tolerance / z) ** 2, (cfg.rotation_tolerance / z) ** 2
    now = fit.sd_mm**2 / tol[0] + fit.sd_deg**2 / tol[1]
    choice, score = None, -math.inf
    # the far candidates answer the profile model's correlated bins; the E_avg fallback's
    # windows are independent (far candidates with independent windows measured worse)
    for dy, dr in narrow_offsets(cfg, st.shaft, far=isinstance(fit, ProfileFit)):
        x = _inside_travel(cfg, (c[0] + dy, c[1] + dr))
        if any(dist(x, (v[0], v[1])) < REPEAT_RADIUS for v in h):
            continue  # a pose seen: its landscape bumps do not average out by repeating
        cost = _windows(cfg, p, x)
        if used + max(cost, 1) + max(_windows(cfg, x, c), 1) > cfg.combined_positions:
            continue
        if isinstance(fit, ProfileFit):
            vy, vr = fit.variances_after(x[0], x[1])
        else:
            e_pred = float(fit.predict(x[0], x[1]))
            vy, vr = fit.variances_after(x[0], x[1], max(sig_rel * e_pred, 1e-12))
        gain = (now - (vy / tol[0] + vr / tol[1])) / max(cost, 1)
        if gain > score:
            choice, score = x, gain
    if choice is None:
        return finish("budget", "to estimate", c)
    new = dataclasses.replace(st, phase="refine")
    return new, CombinedCommand(*_towards(cfg, p, choice), note="narrow")


# -- the needle's echo (RestoreConfig.echo_refine) ---------------------------------------
def echo_targets(cfg: RestoreConfig, st: CombinedState) -> list[tuple[float, float]]:
    """The three echo windows about :attr:`CombinedState.echo_center`, as (mm, deg) poses
    inside the travel: turned by ``-echo_rotation_step``, 0 and ``+echo_rotation_step``
    about the middle of the imaged shaft, so that the plane keeps crossing the shaft
    where the model put it and only the shaft's ends move."""
    cy, cr = st.echo_center
    d = float(cfg.echo_rotation_step) * st.echo_scale
    poses = []
    for k in (-1, 0, 1):
        ay, ar = _about_shaft(st.shaft, k * d)
        poses.append(_inside_travel(cfg, (cy + ay, cr + ar)))
    return poses


def echo_translation_targets(cfg: RestoreConfig, st: CombinedState) -> list[tuple[float, float]]:
    """The translation triple about :attr:`CombinedState.echo_center` (mm, deg), inside
    the travel: ``-echo_translation_step``, 0 and ``+echo_translation_step`` along the
    elevation, at the centre's rotation."""
    cy, cr = st.echo_center
    h = float(cfg.echo_translation_step)
    return [_inside_travel(cfg, (cy + k * h, cr)) for k in (-1, 0, 1)]


def _echo_t_read(cfg: RestoreConfig, points, target):
    """The translation-triple window read at ``target`` (within ``flank_reuse`` of its
    step in translation, ``min_step_deg`` in rotation), or None."""
    h, r = float(cfg.echo_translation_step) * cfg.flank_reuse, cfg.min_step_deg
    near = [q for q in points if abs(q[0] - target[0]) <= h and abs(q[1] - target[1]) <= r]
    return min(near, key=lambda q: abs(q[0] - target[0])) if near else None


def _triple(st: CombinedState, p, done, targets, read, *, axis: int, note: str):
    """``(step, (xs, ys, sds))`` of an echo triple: while a target has no read, ``step``
    goes to the nearest along ``axis`` (0 mm, 1 deg; or stops at ``max_iterations``);
    once all three are read, ``step`` is None and the reads' coordinates along ``axis``,
    levels and level sds follow."""
    cfg = st.config
    missing = [t for t, q in zip(targets, read, strict=True) if q is None]
    if missing:
        if st.iteration >= cfg.max_iterations:
            return done("max_iterations", "to estimate", st.echo_center, st), ((), (), ())
        t = min(missing, key=lambda t: abs(t[axis] - p[axis]))
        return (st, CombinedCommand(*_towards(cfg, p, t), note=note)), ((), (), ())
    return None, tuple([q[k] for q in read] for k in (axis, 2, 3))


def _echo_translation(st: CombinedState, p, done):
    """The translation triple (``echo_axis`` "translation"): go to the nearest window not
    read yet, or put the centre at the vertex of the three (an end the brightest moves
    them by a step, at most ``echo_shifts`` times) and go on to the turn there.  A flat,
    squeezed or noisy triple leaves the centre where it is."""
    cfg = st.config
    targets = echo_translation_targets(cfg, st)
    read = [_echo_t_read(cfg, st.echo_t_points, t) for t in targets]
    step, (xs, ys, sds) = _triple(st, p, done, targets, read, axis=0, note="echo (translation)")
    if step is not None:
        return step
    cy, cr = st.echo_center
    v = cy
    check = cfg.echo_noise_check
    if len(set(xs)) == 3 and max(ys) - min(ys) >= cfg.echo_min_span:
        if ys[1] >= ys[0] and ys[1] >= ys[2]:
            peak = min(max(parabolic_peak(xs, ys, log=False), xs[0]), xs[2])
            if not check or _vertex_sd(xs, ys, sds) <= cfg.echo_translation_step:
                v = peak
        elif not check or _brighter(ys, sds, cfg.confidence_z):
            end = read[0] if ys[0] > ys[2] else read[2]
            if st.echo_t_shifts < cfg.echo_shifts:  # the echo rises beyond an end
                moved = dataclasses.replace(
                    st, echo_center=(end[0], cr), echo_t_shifts=st.echo_t_shifts + 1
                )
                return _echo_translation(moved, p, done)
            v = end[0]
    turn = dataclasses.replace(st, echo_axis="rotation", echo_center=(v, cr), echo_points=())
    return _echo_next(turn, p, done)


def _echo_read(cfg: RestoreConfig, points, target):
    """The echo window read closest to ``target`` (within ``flank_reuse`` of
    ``echo_step`` in translation and of ``echo_rotation_step`` in rotation), as
    ``(mm, deg, level, level sd)``, or None."""
    dy, dr = float(cfg.echo_step), float(cfg.echo_rotation_step)
    r = cfg.flank_reuse
    near = [q for q in points
            if abs(q[0] - target[0]) <= r * dy and abs(q[1] - target[1]) <= r * dr]  # fmt: skip
    if not near:
        return None
    return min(near, key=lambda q: math.hypot((q[0] - target[0]) / dy, (q[1] - target[1]) / dr))


def _vertex_sd(xs, ys, sds) -> float:
    """Standard error (deg) of the parabola's vertex through the three echo levels, from
    each level's own uncertainty (first-order propagation)."""
    v0 = parabolic_peak(xs, ys, log=False)
    var, h = 0.0, 1e-3  # h in grey levels: the vertex is smooth in them near the top
    for i, sd in enumerate(sds):
        bumped = list(ys)
        bumped[i] += h
        var += ((parabolic_peak(xs, bumped, log=False) - v0) / h * sd) ** 2
    return math.sqrt(var)


def _brighter(ys, sds, z: float) -> bool:
    """Whether the brighter end exceeds the middle by more than ``z`` of their noise."""
    i = 0 if ys[0] > ys[2] else 2
    return ys[i] - ys[1] > z * math.hypot(sds[i], sds[1])


def _echo_gone(st: CombinedState, done, note: str):
    """The echo cannot decide: end at its centre, the model's estimate (moved into the
    plane by the translation triple where that one decided), as without the echo."""
    return done(st.echo_status or "converged", note, st.echo_center, st)


def _echo_wider(st: CombinedState, p, done, note: str):
    """The turn's three cannot decide at this step (flat, or within their noise): read
    them again at twice the step about the same centre, whose window is kept (a short
    or steep shaft's echo changes little over a small turn; its span grows with the
    step squared, the echo's noise does not), at most ``echo_rotation_widen`` times;
    then end at the centre."""
    if st.echo_scale >= 2.0**st.config.echo_rotation_widen:
        return _echo_gone(st, done, note)
    return _echo_next(dataclasses.replace(st, echo_scale=2.0 * st.echo_scale), p, done)


def _echo_next(st: CombinedState, p, done):
    """Go to the nearest echo window not read yet, or decide from the three: the vertex
    of the parabola through them in grey levels (a log-compressed Gaussian echo), turned
    about the shaft's middle; an end the brightest moves the three (``echo_shifts``)."""
    cfg = st.config
    if st.echo_axis == "translation":
        return _echo_translation(st, p, done)
    targets = echo_targets(cfg, st)
    read = [_echo_read(cfg, st.echo_points, t) for t in targets]
    step, (xs, ys, sds) = _triple(st, p, done, targets, read, axis=1, note="echo")
    if step is not None:
        return step
    if len(set(xs)) < 3:  # squeezed by the travel limit
        return _echo_gone(st, done, "to estimate")
    if max(ys) - min(ys) < cfg.echo_min_span:  # flat at this step: it tells nothing
        return _echo_wider(st, p, done, "to estimate (flat echo)")
    limit = cfg.echo_rotation_max_sd if cfg.echo_noise_check else None
    if ys[1] >= ys[0] and ys[1] >= ys[2]:
        v = min(max(parabolic_peak(xs, ys, log=False), xs[0]), xs[2])
        if limit is not None and _vertex_sd(xs, ys, sds) > limit:
            return _echo_wider(st, p, done, "to estimate (noisy echo)")
        note = "to echo peak"
    elif limit is not None and not _brighter(ys, sds, cfg.confidence_z):
        # an end the brightest by less than the level's noise: no direction to move in
        return _echo_wider(st, p, done, "to estimate (noisy echo)")
    elif st.echo_shifts < cfg.echo_shifts:  # the echo rises beyond an end: move the three
        end = read[0] if ys[0] > ys[2] else read[2]
        moved = dataclasses.replace(
            st, echo_center=(end[0], end[1]), echo_shifts=st.echo_shifts + 1
        )
        return _echo_next(moved, p, done)
    else:
        v = xs[0] if ys[0] > ys[2] else xs[2]
        note = "to echo best"
    cy, cr = st.echo_center
    ay, ar = _about_shaft(st.shaft, v - cr)
    return done(st.echo_status or "converged", note, _inside_travel(cfg, (cy + ay, cr + ar)), st)


def _echo_window(st: CombinedState, o: CombinedObservation, p, done):
    """Phase "echo": take the window's echo, then the next window or the decision.  A
    window whose needle does not stand out of the tissue beside it
    (``echo_min_contrast``) ends the run at the model's estimate."""
    cfg = st.config
    ok = (
        o.echo is not None
        and math.isfinite(o.echo)
        and o.echo_contrast is not None
        and o.echo_contrast >= cfg.echo_min_contrast
    )
    if not ok:
        return _echo_gone(st, done, "to estimate (no echo)")
    sd = float(o.echo_sd) if o.echo_sd is not None and math.isfinite(o.echo_sd) else 0.0
    point = (p[0], p[1], float(o.echo), sd)
    if st.echo_axis == "translation":
        new = dataclasses.replace(st, echo_t_points=(*st.echo_t_points, point))
    else:
        new = dataclasses.replace(st, echo_points=(*st.echo_points, point))
    return _echo_next(new, p, done)
