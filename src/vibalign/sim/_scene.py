"""The physical scene: tissue scatterers, the needle and the shear field around it.

World frame = the probe frame of the aligned pose: x lateral, y elevation (normal to the
needle plane), z depth below the skin (z = 0).  The needle lies in the plane y = 0.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass

import numpy as np

from ._config import ImagingConfig, SceneConfig

__all__ = [
    "Needle",
    "Tissue",
    "make_needle",
    "needle_reflectors",
    "reflector_positions",
    "shear_basis",
    "shear_rotate",
]


@dataclass(frozen=True)
class Needle:
    """A straight needle: tip position, unit direction (hub to tip), radius, length."""

    tip: np.ndarray
    direction: np.ndarray
    radius: float
    length: float

    @property
    def hub(self) -> np.ndarray:
        return self.tip - self.length * self.direction

    def in_frame(self, rotation: np.ndarray, position: np.ndarray) -> Needle:
        """The needle expressed in a probe frame (``x_p = R^T (x_w - p)``)."""
        return Needle(
            rotation.T @ (self.tip - position),
            rotation.T @ self.direction,
            self.radius,
            self.length,
        )


def make_needle(scene: SceneConfig, imaging: ImagingConfig) -> Needle:
    """Place the needle in the plane y = 0 from the scene's angle and tip depth.

    The tip's lateral position is ``tip_lateral_mm``; else it follows from the skin entry
    point ``entry_lateral_mm``; with both None the imaged part of the shaft is centred.
    """
    a = math.radians(scene.insertion_angle_deg)
    d = np.array([math.cos(a), 0.0, math.sin(a)])
    zt = scene.tip_depth_mm
    if scene.tip_lateral_mm is not None:
        xt = scene.tip_lateral_mm
    elif scene.entry_lateral_mm is not None:
        xt = scene.entry_lateral_mm + zt / math.tan(a)
    else:
        z_top = max(imaging.depth_range_mm[0], zt - scene.needle_length_mm * math.sin(a), 0.0)
        z_top = min(z_top, zt)
        xt = 0.5 * (zt - z_top) / math.tan(a)
    return Needle(np.array([xt, 0.0, zt]), d, scene.needle_radius_mm, scene.needle_length_mm)


def _axis_frame(direction: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors normal to ``direction``: e1 in the x-z plane (towards the skin),
    e2 = direction x e1 (the needle-plane normal for a needle in y = 0)."""
    up = np.array([0.0, 0.0, -1.0])
    e1 = up - direction * (up @ direction)
    if np.linalg.norm(e1) < 1e-9:
        e1 = np.array([1.0, 0.0, 0.0]) - direction * direction[0]
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(direction, e1)
    return e1, e2


class Tissue:
    """Unbounded tissue made of cubic tiles of Poisson point scatterers.

    Each tile is drawn from ``default_rng([seed, ix, iy, iz])`` when first needed, so the
    tissue is fixed in the world, identical for a seed, and memory stays bounded (LRU).

    Parameters
    ----------
    scene : SceneConfig
    seed : int
    max_tiles : int
        Tiles kept in memory.
    """

    def __init__(self, scene: SceneConfig, seed: int, *, max_tiles: int = 2000):
        self.scene = scene
        self.seed = int(seed)
        self.max_tiles = max_tiles
        self._tiles: OrderedDict[tuple[int, int, int], np.ndarray] = OrderedDict()
        self._box: tuple[tuple, np.ndarray] | None = None  # the last in_box result
        rng = np.random.default_rng([self.seed, 0x1AC])
        n = scene.n_inclusions
        self._inc_centres = np.column_stack(
            [rng.uniform(-15, 15, n), rng.uniform(-6, 6, n), rng.uniform(8, 45, n)]
        )
        self._inc_gain = 10 ** (rng.choice([-1.0, 1.0], n) * scene.inclusion_gain_db / 20.0)

    def _gain(self, xyz: np.ndarray) -> np.ndarray:
        g = np.ones(len(xyz), np.float32)
        s = self.scene
        for c, gain in zip(self._inc_centres, self._inc_gain, strict=True):
            inside = np.sum((xyz - c) ** 2, axis=1) < s.inclusion_radius_mm**2
            g[inside] *= gain
        for z_top, z_bot, gain_db in s.layers:
            inside = (xyz[:, 2] >= z_top) & (xyz[:, 2] < z_bot)
            g[inside] *= 10 ** (gain_db / 20.0)
        return g

    def tile(self, key: tuple[int, int, int]) -> np.ndarray:
        """``(N, 4)`` float32 array of x, y, z (mm) and amplitude of one tile."""
        got = self._tiles.get(key)
        if got is not None:
            self._tiles.move_to_end(key)
            return got
        s = self.scene
        t = s.tile_mm
        # tiles start at the skin (iz >= 0: the seed sequence takes no negative entry)
        rng = np.random.default_rng([self.seed, 0x7155, key[0] + 2**20, key[1] + 2**20, key[2]])
        n = rng.poisson(s.scatterer_density_per_mm3 * t**3)
        xyz = rng.random((n, 3))
        xyz += key
        xyz *= t
        amp = rng.standard_normal(n)
        out = np.empty((n, 4), np.float32)
        out[:, :3] = xyz
        if s.n_inclusions or s.layers:
            amp *= self._gain(xyz)
        out[:, 3] = amp
        self._tiles[key] = out
        while len(self._tiles) > self.max_tiles:
            self._tiles.popitem(last=False)
        return out

    def box_tiles(self, lo: np.ndarray, hi: np.ndarray) -> tuple[tuple, list[tuple]]:
        """The tiles overlapping the world box ``[lo, hi]``: a key of the tile range, and
        the tile keys in the order :meth:`in_box` concatenates them."""
        t = self.scene.tile_mm
        lo = np.asarray(lo, float)
        hi = np.asarray(hi, float)
        lo = np.maximum(lo, [-np.inf, -np.inf, 0.0])
        i0 = np.floor(lo / t).astype(int)
        i1 = np.floor(hi / t).astype(int)
        key = (tuple(int(v) for v in i0), tuple(int(v) for v in i1))
        return key, self.tiles_of(key)

    @staticmethod
    def tiles_of(key: tuple) -> list[tuple]:
        """The tile keys of a tile range ``((ix0, iy0, iz0), (ix1, iy1, iz1))``, in the
        order :meth:`in_box` concatenates them (a sub-range keeps its relative order)."""
        (x0, y0, z0), (x1, y1, z1) = key
        return [
            (ix, iy, iz)
            for ix in range(x0, x1 + 1)
            for iy in range(y0, y1 + 1)
            for iz in range(max(z0, 0), z1 + 1)
        ]

    def in_box(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        """All scatterers of the tiles overlapping the world box ``[lo, hi]``."""
        key, tiles = self.box_tiles(lo, hi)
        if self._box is not None and self._box[0] == key:
            return self._box[1]  # nearby poses (a closed loop) cover the same tiles
        parts = [self.tile(k) for k in tiles]
        out = np.concatenate(parts) if parts else np.zeros((0, 4), np.float32)
        out.flags.writeable = False
        self._box = (key, out)
        return out


def needle_reflectors(scene: SceneConfig, needle: Needle, seed: int) -> np.ndarray:
    """Surface reflectors of the shaft below the skin, in needle coordinates.

    Returns
    -------
    refl : (N, 3) ndarray
        ``s`` (mm from the tip towards the hub), ``psi`` (rad around the shaft, 0 = the
        side facing the skin/probe) and a Gaussian amplitude (unit variance, scaled later).
    """
    rng = np.random.default_rng([int(seed), 0x0EED])
    s_max = needle.length
    if needle.direction[2] > 1e-9:  # only the part below the skin
        s_max = min(s_max, needle.tip[2] / needle.direction[2])
    area = 2.0 * math.pi * needle.radius * s_max
    n = max(rng.poisson(scene.needle_reflector_density_per_mm2 * area), 1)
    out = np.empty((n, 3))
    out[:, 0] = rng.uniform(0.0, s_max, n)
    out[:, 1] = rng.uniform(-math.pi, math.pi, n)
    out[:, 2] = rng.standard_normal(n)
    return out


def reflector_positions(
    refl: np.ndarray,
    needle: Needle,
    phi_rad: float,
    *,
    rotates: bool,
    wobble_mm: float = 0.0,
    specular_deg: float | None = None,
    diffuse_db: float = -20.0,
) -> tuple[np.ndarray, np.ndarray]:
    """World positions ``(N, 3)`` and amplitudes ``(N,)`` of the surface reflectors.

    ``needle`` must be in world coordinates (the angle reference ``psi = 0`` is the side
    facing the skin).  ``wobble_mm`` shifts the shaft along the needle-plane normal.  With
    ``specular_deg`` the amplitudes are weighted by a specular lobe around ``psi = 0``
    (fixed in space: the texture turns through it) plus a diffuse floor.
    """
    e1, e2 = _axis_frame(needle.direction)
    psi = refl[:, 1] + (phi_rad if rotates else 0.0)
    pts = (
        needle.tip[None, :]
        - refl[:, :1] * needle.direction[None, :]
        + needle.radius * (np.cos(psi)[:, None] * e1[None, :] + np.sin(psi)[:, None] * e2[None, :])
    )
    if wobble_mm:
        pts = pts + wobble_mm * e2[None, :]
    amp = refl[:, 2].copy()
    if specular_deg is not None:
        ang = np.angle(np.exp(1j * psi))
        lobe = np.exp(-0.5 * (ang / math.radians(specular_deg)) ** 2)
        amp *= lobe + 10 ** (diffuse_db / 20.0)
    return pts, amp


def shear_basis(
    xyz: np.ndarray,
    needle: Needle,
    *,
    coupling: float,
    decay_power: float,
    cutoff_mm: float | None,
    tip_decay_mm: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point quantities of the shear field that do not depend on the motor angle.

    Returns
    -------
    gain : (N,) ndarray
        Turn of each point per radian of shaft turn, ``kappa*(a/r)**(p+1)`` (times the
        cut-offs).
    rho : (N, 3) ndarray
        Radial vector from the shaft axis to the point.
    tang : (N, 3) ndarray
        ``direction x rho`` (azimuthal, ``|tang| = r``).
    """
    a = needle.radius
    rel = xyz - needle.tip[None, :]
    s = rel @ needle.direction  # > 0 beyond the tip
    rho = rel - s[:, None] * needle.direction[None, :]
    r = np.maximum(np.sqrt(np.sum(rho**2, axis=1)), a)
    gain = coupling * (a / r) ** (decay_power + 1.0)
    if cutoff_mm is not None:
        gain = gain * np.exp(-(r - a) / cutoff_mm)
    gain = np.where(s > 0, gain * np.exp(-np.maximum(s, 0.0) / tip_decay_mm), gain)
    tang = np.cross(needle.direction[None, :], rho)
    return gain, rho, tang


def shear_rotate(
    xyz: np.ndarray,
    needle: Needle,
    phi_rad,
    *,
    coupling: float,
    decay_power: float,
    cutoff_mm: float | None,
    tip_decay_mm: float,
) -> np.ndarray:
    """Tissue positions after the quasi-static shear field of a shaft turned by ``phi``.

    Each point turns about the shaft axis by ``beta = kappa*phi*(a/r)**(p+1)`` -- an
    azimuthal displacement ``u = kappa*phi*a*(a/r)**p`` -- times an optional exponential
    cut-off ``exp(-(r-a)/cutoff)`` and, beyond the tip, ``exp(-s/tip_decay)``.

    Parameters
    ----------
    xyz : (N, 3) ndarray
        Points (any frame in which ``needle`` is expressed).
    phi_rad : float or (K,) ndarray
        Motor angle(s).

    Returns
    -------
    moved : (N, 3) or (K, N, 3) ndarray
    """
    gain, rho, tang = shear_basis(
        xyz,
        needle,
        coupling=coupling,
        decay_power=decay_power,
        cutoff_mm=cutoff_mm,
        tip_decay_mm=tip_decay_mm,
    )
    phis = np.atleast_1d(np.asarray(phi_rad, float))
    beta = phis[:, None] * gain[None, :]
    moved = (
        xyz[None]
        + (np.cos(beta) - 1.0)[..., None] * rho[None]
        + np.sin(beta)[..., None] * tang[None]
    )
    return moved[0] if np.ndim(phi_rad) == 0 else moved
