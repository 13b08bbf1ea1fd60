"""Elevation (slice-thickness) beam profile of a lens-focused linear array.

The image plane of a 1-D linear array is not a plane but a slab: in elevation (the
probe's y axis) the beam is shaped by the element height and an acoustic lens.  The
two-way pressure response to a point at elevation ``y`` and depth ``z`` is computed from
the Fresnel (paraxial) diffraction integral of a lens-focused rectangular aperture,
averaged over the pulse bandwidth (which fills the nulls of the monochromatic pattern).
The result has the main lobe (FWHM ~1.5 mm at 30 mm for the defaults) and the side-lobe
tails (-30 to -40 dB at 3-4 mm) that make a needle fade gradually, not vanish, when the
plane moves away from it.
"""

from __future__ import annotations

import functools

import numpy as np

__all__ = ["ElevationBeam", "elevation_profile"]


def _one_way(y: np.ndarray, z, *, f_mhz, c, aperture, focus, n_eta=201) -> np.ndarray:
    """Fresnel integral of a focused rect aperture: depths ``z`` (Z,), elevations ``y`` (N,)."""
    k = 2.0 * np.pi * f_mhz / c
    eta = np.linspace(-aperture / 2.0, aperture / 2.0, n_eta)
    z = np.atleast_1d(np.asarray(z, dtype=float))[:, None, None]
    phase = k * ((y[None, :, None] - eta) ** 2 / (2.0 * z) - eta**2 / (2.0 * focus))
    return np.exp(1j * phase).sum(axis=2) * (eta[1] - eta[0])


def elevation_profile(
    y_mm,
    z_mm: float,
    *,
    f_mhz: float = 5.5,
    bandwidth: float = 0.5,
    aperture_mm: float = 5.0,
    focus_mm: float = 22.0,
    sound_speed: float = 1.54,
    n_freq: int = 9,
) -> np.ndarray:
    """Complex two-way elevation response at depth ``z_mm``, normalised on axis.

    Parameters
    ----------
    y_mm : (N,) array_like
        Elevation distances from the image plane in mm.
    z_mm : float or (Z,) array_like
        Depth(s) in mm.
    f_mhz, bandwidth : float
        Centre frequency and fractional (FWHM) bandwidth of the pulse.
    aperture_mm, focus_mm : float
        Element height and lens focal depth.

    Returns
    -------
    w : (N,) or (Z, N) ndarray of complex128
        Magnitude ``sqrt(sum_f g(f) |P_f(y)|^2 / sum_f g(f) |P_f(0)|^2)`` (two-way
        ``P_f = U_f^2``), phase of the centre-frequency response relative to ``y = 0``.
    """
    y = np.abs(np.asarray(y_mm, dtype=float))
    z = np.maximum(np.atleast_1d(np.asarray(z_mm, dtype=float)), 0.5)
    kw = dict(c=sound_speed, aperture=aperture_mm, focus=focus_mm)
    if bandwidth > 0 and n_freq > 1:
        fr = f_mhz * (1.0 + bandwidth * np.linspace(-0.75, 0.75, n_freq))
        g = np.exp(-0.5 * ((fr - f_mhz) / (bandwidth * f_mhz / 2.355)) ** 2)
    else:
        fr, g = np.array([f_mhz]), np.array([1.0])
    y0 = np.concatenate([[0.0], y])
    power = np.zeros((z.size, y0.size))
    for fi, gi in zip(fr, g, strict=True):
        power += gi * np.abs(_one_way(y0, z, f_mhz=fi, **kw) ** 2) ** 2
    centre = _one_way(y0, z, f_mhz=f_mhz, **kw) ** 2
    mag = np.sqrt(power[:, 1:] / power[:, :1])
    phase = np.angle(centre[:, 1:] * np.conj(centre[:, :1]))
    out = mag * np.exp(1j * phase)
    return out[0] if np.ndim(z_mm) == 0 else out


class ElevationBeam:
    """A tabulated elevation profile ``w(y, z)`` with fast bilinear look-up.

    Parameters
    ----------
    z_range_mm : (2,) tuple of float
        Depths to tabulate.
    extent_mm : float
        Largest ``|y|`` tabulated; the response is zero beyond.
    dy_mm, dz_mm : float
        Table spacing.
    tgc : bool
        Scale each depth so that ``integral |w|^2 dy`` is constant (time-gain
        compensation: uniform speckle brightness with depth); shapes are unchanged.
    **beam : dict
        Passed to :func:`elevation_profile`.
    """

    def __init__(self, z_range_mm, *, extent_mm=5.0, dy_mm=0.02, dz_mm=1.0, tgc=True, **beam):
        z0, z1 = float(z_range_mm[0]), float(z_range_mm[1])
        self.extent_mm = float(extent_mm)
        self.y = np.arange(0.0, self.extent_mm + 2 * dy_mm, dy_mm)
        nz = max(int(np.ceil((z1 - z0) / dz_mm)) + 1, 2)
        self.z = np.linspace(z0, z1, nz)
        self.table = _table(tuple(self.y.round(6)), tuple(self.z.round(6)), tgc, **beam)
        self._dy = self.y[1] - self.y[0]
        self._dz = self.z[1] - self.z[0]

    def __call__(self, y_mm: np.ndarray, z_mm: np.ndarray) -> np.ndarray:
        """Complex weights for points at elevation ``y_mm`` and depth ``z_mm`` (same shape)."""
        ay = np.abs(y_mm)
        fy = ay / self._dy
        fz = np.clip((z_mm - self.z[0]) / self._dz, 0.0, len(self.z) - 1.000001)
        iy = np.minimum(fy.astype(np.int64), len(self.y) - 2)
        iz = fz.astype(np.int64)
        ty = (fy - iy).astype(np.float32)
        tz = (fz - iz).astype(np.float32)
        t = self.table
        w = (
            t[iz, iy] * ((1 - tz) * (1 - ty))
            + t[iz, iy + 1] * ((1 - tz) * ty)
            + t[iz + 1, iy] * (tz * (1 - ty))
            + t[iz + 1, iy + 1] * (tz * ty)
        )
        return np.where(ay <= self.extent_mm, w, 0).astype(np.complex64)

    def with_slope(self, y_mm: np.ndarray, z_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Weights and their elevation derivative ``dw/dy`` (per mm) at the points.

        One look-up: the slope is that of the bilinear interpolant along ``|y|`` (with the
        sign of ``y``), from the same four table entries as the weight.
        """
        y_mm = np.asarray(y_mm)
        ay = np.abs(y_mm)
        fy = ay / self._dy
        fz = np.clip((z_mm - self.z[0]) / self._dz, 0.0, len(self.z) - 1.000001)
        iy = np.minimum(fy.astype(np.int64), len(self.y) - 2)
        iz = fz.astype(np.int64)
        ty = (fy - iy).astype(np.float32)
        tz = (fz - iz).astype(np.float32)
        flat = self.table.ravel()
        ny = self.table.shape[1]
        i00 = iz * ny + iy
        t00, t01 = flat[i00], flat[i00 + 1]
        t10, t11 = flat[i00 + ny], flat[i00 + ny + 1]
        near = t00 + (t10 - t00) * tz  # the two table columns, interpolated in depth
        far = t01 + (t11 - t01) * tz
        inside = ay <= self.extent_mm
        step = far - near
        w = np.where(inside, near + step * ty, 0).astype(np.complex64, copy=False)
        sign = np.where(y_mm < 0, np.float32(-1.0 / self._dy), np.float32(1.0 / self._dy))
        slope = np.where(inside, step * sign, 0).astype(np.complex64, copy=False)
        return w, slope

    def fwhm_mm(self, z_mm: float) -> float:
        """Full width at half maximum (two-way amplitude) at depth ``z_mm``."""
        yy = np.linspace(0, self.extent_mm, 2001)
        a = np.abs(self(yy, np.full_like(yy, z_mm)))
        a = a / a[0]
        return float(2 * yy[np.argmax(a < 0.5)])


@functools.lru_cache(maxsize=8)
def _table(y: tuple, z: tuple, tgc: bool = True, **beam) -> np.ndarray:
    ya = np.asarray(y)
    out = np.asarray(elevation_profile(ya, np.asarray(z), **beam))
    if tgc:
        # time-gain compensation: equal speckle power at every depth (the slice
        # thickness, hence the number of scatterers per resolution cell, changes with z)
        power = np.sum(np.abs(out) ** 2, axis=1)
        out = out * np.sqrt(power.max() / power)[:, None]
    out = out.astype(np.complex64)
    out.flags.writeable = False
    return out
