"""Rigid in-plane motion of the whole image (heartbeat, breathing, probe drift).

Per frame, the shift against the window's middle frame is the peak of their FFT cross-
correlation with a three-point parabolic sub-pixel fit, refined on the shifted frames.

Two ways to use it:

- :func:`compensate_rigid_motion` moves the frames back by the Fourier shift theorem.
  Pixels within the largest shift of the border receive wrapped-around content and should
  be left out of a metric.  A log-compressed speckle image is not band-limited (it is the
  log of the envelope of a band-limited echo, sampled near its resolution), so
  interpolating it by a fraction of a pixel does not recover what the pixel would have
  shown: measured in the simulator, a 0.2 mm heartbeat still costs the lock-in energy
  24 % after compensation with the true shifts.
- :func:`displacement_basis` only *measures* the motion: it returns piecewise-linear
  ("hat") functions of each frame's displacement along the main motion axis, with knots a
  fraction of the speckle correlation length apart, so that an estimator can model each
  pixel's response as a function of where the tissue under it is (no interpolation of the
  image; see ``motion="displacement"`` in :func:`~vibalign.energy.vibration_energy`).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "compensate_rigid_motion",
    "correlation_length",
    "displacement_basis",
    "rigid_shifts",
]

#: Knot spacing of :func:`displacement_basis` as a fraction of the speckle correlation
#: length (half width at half maximum of the image autocorrelation along the motion).
#: Measured in the simulator (heartbeat 0.2 mm, 1.2 Hz, 60-frame windows, worlds 3-8, the
#: lock-in with one quadrature coefficient): mean change of E against the motionless
#: scene -5.9 / -3.6 / -3.0 % at 0 mm and +1.0 / +1.3 / +1.8 % at 1 mm for 0.4 / 0.35 /
#: 0.3; the spread between worlds (about 5 %) hardly depends on it (docs/energy.md).
KNOT_FRACTION = 0.3
#: At least this many frames per knot: the number of knots is capped at
#: ``T // FRAMES_PER_KNOT`` (each knot carries a mean and an in-phase coefficient; the
#: quadrature coefficient is one for the window).
FRAMES_PER_KNOT = 6
#: A knot whose hat sums to fewer frames than this over the window is dropped (the
#: lightest first; its neighbours' hats then reach over it): with too few frames its
#: in-phase and quadrature coefficients are fitted on a fraction of a motor cycle and the
#: fit becomes ill-conditioned (measured in the simulator's "all" condition: a 1.6-frame
#: end knot made the design's condition number 3000 and E negative).
MIN_KNOT_FRAMES = 4.0


def _fourier_shift(x: np.ndarray, shifts: np.ndarray) -> np.ndarray:
    _, h, w = x.shape
    ky = np.fft.fftfreq(h)[:, None]
    kx = np.fft.fftfreq(w)[None, :]
    spec = np.fft.fft2(x)
    phase = np.exp(
        2j * np.pi * (ky[None] * shifts[:, 0, None, None] + kx[None] * shifts[:, 1, None, None])
    )
    return np.fft.ifft2(spec * phase).real


def _peak_offsets(x: np.ndarray) -> np.ndarray:
    t, h, w = x.shape
    xm = x - x.mean(axis=(1, 2), keepdims=True)
    # the cross-correlation of real images: the half spectrum is enough (same values)
    spec = np.fft.rfft2(xm)
    ref = np.conj(spec[t // 2])
    corr = np.fft.irfft2(spec * ref[None], s=(h, w))
    out = np.zeros((t, 2))
    for k in range(t):
        c = corr[k]
        i, j = np.unravel_index(int(np.argmax(c)), c.shape)

        def sub(a, b, d):
            den = a - 2.0 * b + d
            return 0.5 * (a - d) / den if den < 0 else 0.0

        dy = sub(c[(i - 1) % h, j], c[i, j], c[(i + 1) % h, j])
        dx = sub(c[i, (j - 1) % w], c[i, j], c[i, (j + 1) % w])
        out[k] = ((i + dy + h / 2) % h - h / 2, (j + dx + w / 2) % w - w / 2)
    return out


def rigid_shifts(frames, *, iterations: int = 2) -> np.ndarray:
    """(T, 2) shift (rows, columns; pixels) of each frame against the middle frame."""
    x = np.asarray(frames, dtype=np.float64)
    total = np.zeros((x.shape[0], 2))
    for _ in range(max(1, int(iterations))):
        cur = _fourier_shift(x, total) if np.any(total) else x
        total = total + _peak_offsets(cur)
    return total


def compensate_rigid_motion(frames, *, iterations: int = 2):
    """Frames moved back onto the middle frame: ``(frames (T, H, W) float64, shifts (T, 2),
    border)`` where ``border`` pixels at each edge hold wrapped-around content."""
    x = np.asarray(frames, dtype=np.float64)
    shifts = rigid_shifts(x, iterations=iterations)
    border = math.ceil(float(np.abs(shifts).max())) + 1 if shifts.size else 0
    return _fourier_shift(x, shifts), shifts, border


def correlation_length(frames, direction=(1.0, 0.0), *, n_frames: int = 5) -> float:
    """Speckle correlation length (pixels) along ``direction`` = (rows, cols).

    The half width at half maximum of the autocorrelation of the mean-removed frames
    (``n_frames`` of them spread over the window), along the rows and along the columns,
    linearly interpolated between lags; for an oblique direction the two are combined as
    the radius of the ellipse they span.
    """
    x = np.asarray(frames, dtype=np.float64)
    t, h, w = x.shape
    pick = np.unique(np.linspace(0, t - 1, min(n_frames, t)).round().astype(int))
    f = x[pick] - x[pick].mean(axis=(1, 2), keepdims=True)
    spec = np.fft.rfft2(f, s=(2 * h, 2 * w))
    ac = np.fft.irfft2(np.abs(spec) ** 2, s=(2 * h, 2 * w)).sum(axis=0)
    if not ac[0, 0] > 0:
        return 1.0

    def hwhm(a: np.ndarray) -> float:
        a = a / a[0]
        below = np.flatnonzero(a < 0.5)
        if not below.size:
            return float(len(a))
        k = int(below[0])
        return float(k - 1 + (a[k - 1] - 0.5) / (a[k - 1] - a[k]))

    ly = hwhm(ac[: h // 2, 0])
    lx = hwhm(ac[0, : w // 2])
    dy, dx = (float(v) for v in direction)
    norm = math.hypot(dy, dx)
    if norm == 0:
        return min(ly, lx)
    dy, dx = dy / norm, dx / norm
    return 1.0 / math.sqrt((dy / ly) ** 2 + (dx / lx) ** 2)


def displacement_basis(frames, *, knot_fraction: float | None = None):
    """Hat functions of each frame's displacement: ``(basis (K, T), info)``.

    The rigid shifts (:func:`rigid_shifts`) are projected on their main axis (the first
    principal direction of the mean-removed shift track) to one displacement ``p_t`` per
    frame.  Knots are spread evenly over ``[min p, max p]``, about ``knot_fraction``
    speckle correlation lengths apart (:func:`correlation_length` along that axis), at
    most ``T // FRAMES_PER_KNOT`` of them; a knot carrying fewer than ``MIN_KNOT_FRAMES``
    frames is dropped.  Row ``k`` is the piecewise-linear function that is 1 at knot ``k``
    and 0 at its neighbours (constant beyond the end knots); the rows sum to 1.  When the
    displacement spans less than one spacing, ``basis`` is a single row of ones (nothing
    to resolve).  Knot spacing ``knot_fraction`` defaults to :data:`KNOT_FRACTION`.

    ``info`` holds ``shifts`` (T, 2), ``axis`` (2,), ``displacement_px`` (T,),
    ``range_px``, ``spacing_px``, ``correlation_px`` and (when resolved) ``knots_px``.
    """
    x = np.asarray(frames, dtype=np.float64)
    t = x.shape[0]
    shifts = rigid_shifts(x)
    s = shifts - shifts.mean(axis=0)
    if np.any(s):
        axis = np.linalg.svd(s, full_matrices=False)[2][0]
    else:
        axis = np.array([1.0, 0.0])
    p = s @ axis
    span = float(p.max() - p.min()) if t else 0.0
    corr = correlation_length(x, axis)
    frac = KNOT_FRACTION if knot_fraction is None else float(knot_fraction)
    spacing = max(frac * corr, 1e-6)
    intervals = min(math.ceil(span / spacing), max(t // FRAMES_PER_KNOT - 1, 0))
    info = {
        "shifts": shifts,
        "axis": axis,
        "displacement_px": p,
        "range_px": span,
        "correlation_px": corr,
        "spacing_px": spacing,
    }
    if intervals <= 1:
        return np.ones((1, t)), info
    knots = list(np.linspace(p.min(), p.max(), intervals + 1))
    while True:
        # hat k: 1 at knot k, 0 at its neighbours, constant beyond the end knots
        basis = np.stack([np.interp(p, knots, np.eye(len(knots))[k]) for k in range(len(knots))])
        mass = basis.sum(axis=1)
        if len(knots) <= 2 or mass.min() >= MIN_KNOT_FRAMES:
            break
        del knots[int(np.argmin(mass))]
    info["spacing_px"] = float(np.mean(np.diff(knots)))
    info["knots_px"] = np.asarray(knots)
    return basis, info
