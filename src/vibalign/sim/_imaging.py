"""The imaging chain: splatting scatterers into an IQ image, the PSF, node interpolation,
noise and log compression.  Pure functions over arrays."""

from __future__ import annotations

import math

import numpy as np
import scipy.fft

from ..energy._core import fft_workers
from ._device import array_namespace

__all__ = [
    "add_cell_moments",
    "barycentric_weights",
    "chebyshev_nodes",
    "combine_cell_moments",
    "fourier_shift",
    "log_compress",
    "log_constants",
    "mix_nodes",
    "node_groups",
    "nodes_needed",
    "psf_taps",
    "psf_transfer",
    "splat_cells",
    "splat_iq",
]


def chebyshev_nodes(n: int) -> np.ndarray:
    """The ``n`` Chebyshev points of the first kind on [-1, 1] (descending)."""
    j = np.arange(n)
    return np.cos((2 * j + 1) * np.pi / (2 * n))


def barycentric_weights(u, n: int) -> np.ndarray:
    """Lagrange interpolation weights at the Chebyshev nodes for abscissae ``u``.

    Parameters
    ----------
    u : (T,) array_like
        Points in [-1, 1] (normalised vibration phase).
    n : int
        Number of nodes.

    Returns
    -------
    L : (T, n) ndarray
        ``f(u_t) ~= sum_j L[t, j] f(x_j)``; each row sums to 1.
    """
    u = np.atleast_1d(np.asarray(u, float))
    if n == 1:
        return np.ones((u.size, 1))
    x = chebyshev_nodes(n)
    j = np.arange(n)
    w = (-1.0) ** j * np.sin((2 * j + 1) * np.pi / (2 * n))
    diff = u[:, None] - x[None, :]
    exact = np.isclose(diff, 0.0, atol=1e-14)
    diff[exact] = 1.0
    terms = w[None, :] / diff
    out = terms / terms.sum(axis=1, keepdims=True)
    rows = exact.any(axis=1)
    if rows.any():
        out[rows] = exact[rows].astype(float)
    return out


def nodes_needed(phase_swing_rad: float, *, tol: float = 1e-3) -> int:
    """Chebyshev nodes for interpolating ``exp(i*Phi*u)`` on [-1, 1] within ``tol``.

    Uses the Bernstein bound ``2 (Phi/2)^n / n!`` for the degree ``n - 1`` interpolant.
    """
    half = max(float(phase_swing_rad), 1e-6) / 2.0
    for n in range(1, 64):
        if 2.0 * half**n / math.factorial(n) < tol:
            return max(n, 3)
    return 64


def node_groups(phase_swing_rad, n_max: int, *, tol: float = 1e-3, levels=(3, 5)) -> np.ndarray:
    """Nodes each point needs (:func:`nodes_needed`, vectorised), rounded up to a level.

    Parameters
    ----------
    phase_swing_rad : (N,) ndarray
        Each point's carrier-phase swing over the angle range.
    n_max : int
        The most nodes (the top level).
    levels : tuple of int
        The node counts below ``n_max`` a point may get; few levels keep the number of
        groups (each one a set of grids) small.

    Returns
    -------
    n : (N,) ndarray of int
        Each value in ``levels`` (those below ``n_max``) or ``n_max``.
    """
    swing = np.asarray(phase_swing_rad, float)
    out = np.full(swing.shape, int(n_max), np.int64)
    for n in sorted((v for v in levels if v < n_max), reverse=True):
        # the largest swing n nodes interpolate within tol: 2 (swing/2)^n / n! < tol
        limit = 2.0 * (tol * math.factorial(n) / 2.0) ** (1.0 / n)
        out[swing < limit] = n
    return out


def mix_nodes(coef, nodes):
    """Images at other angles from node images: ``coef @ nodes`` with real weights.

    Parameters
    ----------
    coef : (T, K) ndarray of float
        Interpolation weights (:func:`barycentric_weights`), real.
    nodes : (K, ...) ndarray of complex64
        Node images (numpy or CuPy).

    Returns
    -------
    out : (T, ...) ndarray of complex64

    Notes
    -----
    The weights are real, so the product runs as a real one over the images' real and
    imaginary parts side by side (a complex64 image viewed as float32 pairs): half the
    multiplications of a complex product, whose imaginary weights are all zero.
    """
    xp = array_namespace(nodes)
    k = nodes.shape[0]
    flat = xp.ascontiguousarray(nodes).reshape(k, -1).view(np.float32)
    out = xp.asarray(np.asarray(coef, np.float32)) @ flat
    return out.view(np.complex64).reshape((out.shape[0], *nodes.shape[1:]))


def psf_transfer(shape, pixel_mm, sigma_axial_mm, sigma_lateral_mm) -> np.ndarray:
    """DFT of the sampled Gaussian envelope PSF centred on pixel (0, 0).

    Parameters
    ----------
    shape : (Hp, Wp) tuple of int
        Padded grid size.
    pixel_mm : (dz, dx) tuple of float

    Returns
    -------
    H : (Hp, Wp) ndarray of complex64
        ``fft2`` of ``exp(-z^2/2 sz^2 - x^2/2 sx^2)`` with circular indexing.
    """
    hp, wp = shape
    dz, dx = pixel_mm
    iz = np.fft.fftfreq(hp, 1.0 / hp)  # 0, 1, ..., -1 (circular offsets in pixels)
    ix = np.fft.fftfreq(wp, 1.0 / wp)
    kz = np.exp(-0.5 * (iz * dz / sigma_axial_mm) ** 2)
    kx = np.exp(-0.5 * (ix * dx / sigma_lateral_mm) ** 2)
    return np.outer(np.fft.fft(kz), np.fft.fft(kx)).astype(np.complex64)


def psf_taps(pixel_mm, sigma_axial_mm, sigma_lateral_mm, *, shape, floor=1e-8):
    """The sampled Gaussian envelope PSF of :func:`psf_transfer` as its two separable
    factors, cut where they fall below ``floor`` (float32 resolves 6e-8 of the centre).

    Returns
    -------
    kz, kx : (2 Rz + 1,), (2 Rx + 1,) ndarray of float32
        Centred taps, each half at most half of ``shape`` (the padded grid, whose
        circular convolution they stand for).
    """
    out = []
    for d, sigma, n in zip(pixel_mm, (sigma_axial_mm, sigma_lateral_mm), shape, strict=True):
        radius = min(math.ceil(sigma / d * math.sqrt(-2.0 * math.log(floor))), (n - 1) // 2)
        i = np.arange(-radius, radius + 1)
        out.append(np.exp(-0.5 * (i * d / sigma) ** 2).astype(np.float32))
    return out[0], out[1]


def splat_iq(rows, cols, values, shape) -> np.ndarray:
    """Bilinear splat of complex point values onto a grid.

    Parameters
    ----------
    rows, cols : (N,) ndarray of float
        Fractional pixel coordinates; points outside ``[0, H-1) x [0, W-1)`` are dropped.
    values : (N,) ndarray of complex
    shape : (H, W) tuple of int

    Returns
    -------
    grid : (H, W) ndarray of complex64
    """
    h, w = shape
    keep = (rows >= 0) & (rows < h - 1) & (cols >= 0) & (cols < w - 1)
    r = rows[keep]
    c = cols[keep]
    v = values[keep]
    r0 = r.astype(np.int64)
    c0 = c.astype(np.int64)
    fr = (r - r0).astype(np.float32)
    fc = (c - c0).astype(np.float32)
    base = r0 * w + c0
    idx = np.concatenate([base, base + 1, base + w, base + w + 1])
    wts = np.concatenate([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc])
    vv = np.concatenate([v, v, v, v]) * wts
    re = np.bincount(idx, weights=vv.real, minlength=h * w)
    im = np.bincount(idx, weights=vv.imag, minlength=h * w)
    out = np.empty(h * w, np.complex64)
    out.real = re
    out.imag = im
    return out.reshape(h, w)


def splat_cells(cell, fr, fc, values, shape) -> np.ndarray:
    """Bilinear splat of ``K`` sets of point values, given each point's cell.

    The same as :func:`splat_iq` per set, but accumulating the four moments
    ``v, v fr, v fc, v fr fc`` per cell and combining them on the grid costs one pass
    over the points per moment instead of four scattered ones.

    Parameters
    ----------
    cell : (N,) or (K, N) ndarray of int
        Flat index ``r0 * W + c0`` of each point's cell, with ``0 <= r0 < H - 1`` and
        ``0 <= c0 < W - 1``.
    fr, fc : (K, N) ndarray of float32
        Fractional row and column offsets from the cell corner, in [0, 1].
    values : (K, N) ndarray of complex64
    shape : (H, W) tuple of int

    Returns
    -------
    grids : (K, H, W) ndarray of complex64
    """
    h, w = shape
    k = values.shape[0]
    moments = np.zeros((4, k * h * w), np.complex64)
    add_cell_moments(moments, cell, fr, fc, values, h * w)
    return combine_cell_moments(moments, k, shape)


def add_cell_moments(moments, cell, fr, fc, values, cells: int, *, scatter=None) -> None:
    """Accumulate the four moments of :func:`splat_cells` of some points into ``moments``.

    ``moments`` is ``(4, K * cells)`` complex64; calling this for consecutive runs of the
    points adds them in the same order as one call for all (the same sums, bit for bit).
    ``scatter(target, idx, values)`` replaces ``numpy.add.at`` (the GPU path's
    :func:`vibalign.sim._device.scatter_add`; the arrays are then all of its module).
    """
    k = values.shape[0]
    if scatter is None:
        scatter = np.add.at  # unbuffered, and faster than bincount (numpy >= 1.25)
        cell = np.asarray(cell)
    idx = (array_namespace(cell).arange(k)[:, None] * cells + cell).ravel()
    v_r = values * fr
    scatter(moments[0], idx, values.ravel())
    scatter(moments[1], idx, v_r.ravel())
    scatter(moments[2], idx, (values * fc).ravel())
    scatter(moments[3], idx, (v_r * fc).ravel())


def combine_cell_moments(moments, k: int, shape) -> np.ndarray:
    """The ``(K, H, W)`` grids of :func:`splat_cells` from its accumulated moments."""
    h, w = shape
    m0, m1, m2, m3 = (m.reshape(k, h, w) for m in moments)
    grid = m0 - m1 - m2 + m3
    grid[:, 1:, :] += (m1 - m3)[:, :-1, :]
    grid[:, :, 1:] += (m2 - m3)[:, :, :-1]
    grid[:, 1:, 1:] += m3[:, :-1, :-1]
    return grid.astype(np.complex64)


def fourier_shift(iq: np.ndarray, shifts_px: np.ndarray, k0_dz: float) -> np.ndarray:
    """Shift IQ images rigidly by sub-pixel amounts (Fourier shift theorem).

    Parameters
    ----------
    iq : (T, H, W) ndarray of complex
    shifts_px : (T, 2) ndarray
        ``(rows, cols)`` shift of the content in pixels (positive = deeper / right).
    k0_dz : float
        ``2 * k0 * dz``: carrier phase per row of axial shift (a deeper scatterer has a
        later echo, hence a carrier phase ``-2 k0 dz``).

    Returns
    -------
    shifted : (T, H, W) ndarray of complex64
    """
    _t, h, w = iq.shape
    fz = np.fft.fftfreq(h)[None, :, None]
    fx = np.fft.fftfreq(w)[None, None, :]
    sz = shifts_px[:, 0][:, None, None]
    sx = shifts_px[:, 1][:, None, None]
    spec = scipy.fft.fft2(iq, axes=(1, 2), workers=fft_workers())
    ramp = np.exp(-2j * np.pi * (fz * sz + fx * sx)).astype(np.complex64)
    out = scipy.fft.ifft2(spec * ramp, axes=(1, 2), workers=fft_workers())
    carrier = np.exp(-1j * k0_dz * shifts_px[:, 0]).astype(np.complex64)
    return (out * carrier[:, None, None]).astype(np.complex64)


def log_constants(reference: float, dynamic_range_db: float) -> tuple[np.float32, ...]:
    """The float32 constants of :func:`log_compress`: ``10 / ln 10``, ``20 log10(ref)``,
    the dynamic range and ``255 / DR``."""
    return (
        np.float32(10.0 / math.log(10.0)),
        np.float32(20 * math.log10(reference)),
        np.float32(dynamic_range_db),
        np.float32(255.0 / dynamic_range_db),
    )


def log_compress(iq, *, reference: float, dynamic_range_db: float) -> np.ndarray:
    """Envelope and log compression to grey levels in [0, 255] (float32).

    ``reference`` is the envelope mapped to 255; ``dynamic_range_db`` below it maps to 0.
    """
    ln_to_db, ref_db, dr_db, scale = log_constants(reference, dynamic_range_db)
    re = iq.real
    p = np.multiply(re, re, dtype=np.float32)
    im = iq.imag
    p += np.multiply(im, im, dtype=np.float32)
    # in place: (10 log10(max(p, 1e-30)) - 20 log10(ref) + DR) * 255 / DR, clipped to
    # [0, 255]; 10 log10(p) as (10 / ln 10) ln(p): numpy's float32 log is vectorised, its
    # log10 is not (2.5x slower measured, the same to a few float32 ulps)
    np.maximum(p, np.float32(1e-30), out=p)
    np.log(p, out=p)
    p *= ln_to_db
    p -= ref_db
    p += dr_db
    p *= scale
    return np.clip(p, 0.0, 255.0, out=p)
