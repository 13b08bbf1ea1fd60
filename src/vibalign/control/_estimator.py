"""The peak estimator of strategy "model": one attenuation model fitted to every window.

Every observation ``(position x_i, energy E_i, standard deviation s_i)`` enters one
weighted least-squares fit of the calibration's attenuation model

    E(x) = floor + amplitude * exp(-(x - center)^2 / (2 width^2))

(:func:`vibalign.control.attenuation_model`), with weak Gaussian priors on the width
(around the calibrated width) and on the floor as a fraction of the peak (around the
calibrated fraction): a small Bayesian fit whose posterior covariance, from the
Jacobian of the whitened residuals, gives the peak position with a confidence
interval.  :func:`center_variance_after` predicts how much one more window at a given
position would narrow that interval (the policy's design criterion).  Pure functions
over arrays: no state, no I/O.  See docs/algorithm.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["PeakFit", "center_sd_bound", "center_variance_after", "energy_sigma", "fit_peak"]

#: The fitted width stays within these multiples of the prior width (a fit that wants
#: more is not the calibrated kind of peak); with ``width_prior_cv`` 0.3 they are far
#: outside the prior's reach.
WIDTH_BOUNDS = (0.25, 4.0)


def energy_sigma(
    energy: float,
    *,
    relative: float,
    spread: float | None = None,
    noise_floor: float | None = None,
    floor_relative: float = 0.0,
) -> float:
    """Standard deviation of one window's E_avg from what is known about it.

    Parameters
    ----------
    energy : float
        The window's E_avg.
    relative : float
        Relative (multiplicative) part: window-to-window repeatability at one pose
        (calibration) and the landscape's own bumps, combined in quadrature by the caller.
    spread : float or None
        Split-window spread of this window (:func:`vibalign.control.split_window_spread`),
        an absolute standard deviation; ``None`` or ``nan``: not measured.
    noise_floor : float or None
        Off-band noise floor of this window (:func:`vibalign.control.noise_floor`).
    floor_relative : float
        How well the in-band noise energy is known, as a fraction of the floor.

    Returns
    -------
    sigma : float
        ``sqrt((relative E)^2 + spread^2 + (floor_relative floor)^2)``, > 0.
    """
    var = (relative * energy) ** 2
    if spread is not None and math.isfinite(spread):
        var += spread**2
    if noise_floor is not None and math.isfinite(noise_floor):
        var += (floor_relative * noise_floor) ** 2
    return math.sqrt(var) if var > 0 else max(abs(energy), 1.0) * 1e-9


@dataclass(frozen=True)
class PeakFit:
    """The attenuation model fitted to the observations so far.

    Attributes
    ----------
    center, center_sd : float
        Peak position and its posterior standard deviation (inflated by the reduced
        chi-square when the residuals exceed the stated uncertainties).
    floor, amplitude, width : float
        The other model parameters.
    chi2_red : float
        Reduced chi-square of the residuals (``nan`` when there are no degrees of
        freedom beyond the priors).
    lo, hi : float
        Range of the positions observed.
    covariance : (4, 4) ndarray
        Posterior covariance of (floor, amplitude, center, width), inflated as
        ``center_sd`` is.
    """

    center: float
    center_sd: float
    floor: float
    amplitude: float
    width: float
    chi2_red: float
    lo: float
    hi: float
    covariance: np.ndarray

    @property
    def inside(self) -> bool:
        """The centre lies within the observed positions (an estimate, not an extrapolation)."""
        return self.lo < self.center < self.hi

    def half_width(self, z: float) -> float:
        """Half-width of the ``+-z`` standard-deviation interval of the centre."""
        return z * self.center_sd

    def predict(self, x) -> np.ndarray:
        """Model energy at ``x``."""
        x = np.asarray(x, float)
        return self.floor + self.amplitude * np.exp(-0.5 * ((x - self.center) / self.width) ** 2)


def _jacobian(x: np.ndarray, floor: float, amp: float, c: float, w: float) -> np.ndarray:
    """d model / d (floor, amplitude, center, width) at ``x``: (N, 4)."""
    u = (x - c) / w
    g = np.exp(-0.5 * u * u)
    return np.column_stack([np.ones_like(x), g, amp * g * u / w, amp * g * u * u / w])


def fit_peak(
    positions: Sequence[float],
    energies: Sequence[float],
    sigmas: Sequence[float],
    *,
    width: float,
    width_prior_cv: float = 0.3,
    floor_fraction: float | None = None,
    floor_prior_sd: float = 0.15,
) -> PeakFit | None:
    """Fit the attenuation model to every observation, weighted by its uncertainty.

    Parameters
    ----------
    positions, energies, sigmas : (N,) sequence of float
        One entry per window (repeated windows at one position are separate entries).
    width : float
        Prior width (the calibrated one), axis units, > 0.
    width_prior_cv : float
        Relative standard deviation of the width prior (0: width held fixed).
    floor_fraction : float or None
        Prior on ``floor / (floor + amplitude)`` (the calibrated fraction); ``None``: no
        prior on the floor.
    floor_prior_sd : float
        Standard deviation of that prior (fraction units).

    Returns
    -------
    fit : PeakFit or None
        ``None`` with fewer than 3 distinct positions, when the fit fails, or when the
        fitted amplitude is not positive.
    """
    from scipy.optimize import least_squares

    x = np.asarray(positions, float)
    e = np.asarray(energies, float)
    s = np.asarray(sigmas, float)
    if not (x.shape == e.shape == s.shape) or x.ndim != 1:
        raise ValueError("fit_peak: positions, energies and sigmas must be 1-D of equal length")
    if np.unique(np.round(x, 6)).size < 3 or not (width > 0) or e.max() <= 0:
        return None
    s = np.maximum(s, 1e-12 * max(float(e.max()), 1e-300))
    lo, hi = float(x.min()), float(x.max())
    w_sd = width_prior_cv * width

    def residuals(p):
        floor, amp, c, w = p
        model = floor + amp * np.exp(-0.5 * ((x - c) / w) ** 2)
        r = [(model - e) / s]
        if w_sd > 0:
            r.append(np.array([(w - width) / w_sd]))
        if floor_fraction is not None:
            fraction = floor / max(floor + amp, 1e-300)
            r.append(np.array([(fraction - floor_fraction) / floor_prior_sd]))
        return np.concatenate(r)

    i = int(np.argmax(e))
    f0 = float(e.min()) * 0.8 if floor_fraction is None else floor_fraction * float(e.max())
    p0 = np.array([f0, max(float(e.max()) - f0, 1e-12), float(x[i]), width])
    span = max(hi - lo, width)
    w_lo, w_hi = WIDTH_BOUNDS if w_sd > 0 else (1 - 1e-9, 1 + 1e-9)  # held: fixed
    lower = [0.0, 0.0, lo - span, width * w_lo]
    upper = [np.inf, np.inf, hi + span, width * w_hi]
    p0 = np.clip(p0, np.array(lower) + 1e-12, np.array(upper) - 1e-12)
    try:
        sol = least_squares(residuals, p0, bounds=(lower, upper), x_scale="jac", max_nfev=400)
    except (ValueError, np.linalg.LinAlgError):
        return None
    floor, amp, c, w = (float(v) for v in sol.x)
    if not (amp > 0 and np.all(np.isfinite(sol.x))):
        return None
    jac = sol.jac
    if w_sd <= 0:  # width held: its column carries no information
        jac = jac.copy()
        jac[:, 3] = 0.0
    info = jac.T @ jac
    if w_sd <= 0:
        info[3, 3] = 1.0
    try:
        cov = np.linalg.inv(info)
    except np.linalg.LinAlgError:
        cov = np.linalg.pinv(info)
    r = (floor + amp * np.exp(-0.5 * ((x - c) / w) ** 2) - e) / s
    # degrees of freedom: windows minus fitted parameters plus prior rows
    n_params = 4 if w_sd > 0 else 3
    n_priors = (1 if w_sd > 0 else 0) + (1 if floor_fraction is not None else 0)
    dof = x.size - n_params + n_priors
    chi2_red = float(np.sum(r * r) / dof) if dof > 0 else math.nan
    scale = max(1.0, chi2_red) if math.isfinite(chi2_red) else 1.0
    cov = cov * scale
    sd = float(math.sqrt(max(cov[2, 2], 0.0)))
    return PeakFit(
        center=c,
        center_sd=sd,
        floor=floor,
        amplitude=amp,
        width=w,
        chi2_red=chi2_red,
        lo=lo,
        hi=hi,
        covariance=cov,
    )


def center_variance_after(fit: PeakFit, x: float, sigma: float) -> float:
    """Predicted variance of the centre after one more window at ``x`` (std ``sigma``).

    The posterior information ``inv(covariance)`` plus the Fisher information of one
    observation of the model at ``x``: ``j j^T / sigma^2`` with ``j`` the model's
    gradient in (floor, amplitude, center, width).
    """
    j = _jacobian(np.array([float(x)]), fit.floor, fit.amplitude, fit.center, fit.width)[0]
    try:
        info = np.linalg.inv(fit.covariance)
    except np.linalg.LinAlgError:
        info = np.linalg.pinv(fit.covariance)
    info = info + np.outer(j, j) / (sigma * sigma)
    try:
        return float(np.linalg.inv(info)[2, 2])
    except np.linalg.LinAlgError:
        return float(np.linalg.pinv(info)[2, 2])


def center_sd_bound(*, width: float, floor_fraction: float, cv: float, windows: int) -> float:
    """The smallest standard deviation of the peak position ``windows`` windows can give.

    A Cramer-Rao bound for the attenuation model with everything but the centre known:
    each window at distance ``u`` widths from the centre carries the Fisher information
    ``(dE/dc)^2 / sigma^2`` with ``sigma = cv * E`` (multiplicative window noise), and
    the best design puts every window at the ``u`` that maximises it.  No estimator or
    policy does better with as many windows; fitting the floor, amplitude and width too
    only widens it.

    Parameters
    ----------
    width : float
        Attenuation width (axis units), > 0.
    floor_fraction : float
        ``floor / (floor + amplitude)``, in [0, 1).
    cv : float
        Window-to-window coefficient of variation of E_avg, > 0.
    windows : int
        Windows spent on the peak (>= 1).

    Returns
    -------
    sd : float
        Axis units.
    """
    if not (width > 0 and 0 <= floor_fraction < 1 and cv > 0 and windows >= 1):
        raise ValueError(
            "center_sd_bound: need width > 0, 0 <= floor_fraction < 1, cv > 0, windows >= 1"
        )
    u = np.linspace(0.01, 4.0, 4000)
    g = np.exp(-0.5 * u * u)
    amp = 1.0 - floor_fraction
    slope = amp * g * u / width  # dE/dc at u widths from the centre (peak energy 1)
    info = (slope / (cv * (floor_fraction + amp * g))) ** 2
    return float(1.0 / math.sqrt(windows * float(info.max())))
