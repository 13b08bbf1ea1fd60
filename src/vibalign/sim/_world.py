"""The simulated world: tissue + vibrating needle + robot-held probe, and its renderer."""

from __future__ import annotations

import math
from collections import OrderedDict
from typing import Any

import numpy as np
import scipy.fft

from .._errors import ConfigError, InputError
from .._types import FrameBatch, Pose
from ..energy._core import _one_blas_thread, fft_workers
from ..energy._xp import to_host
from ._beam import ElevationBeam
from ._config import (
    PRESETS,
    ImagingConfig,
    NuisanceConfig,
    RobotConfig,
    SceneConfig,
    split_overrides,
)
from ._device import array_namespace, fft2, ifft2, scatter_add, sim_array_module
from ._imaging import (
    add_cell_moments,
    barycentric_weights,
    chebyshev_nodes,
    combine_cell_moments,
    fourier_shift,
    log_compress,
    log_constants,
    mix_nodes,
    node_groups,
    nodes_needed,
    psf_taps,
    psf_transfer,
    splat_iq,
)
from ._kernels import kernels
from ._scene import Tissue, make_needle, needle_reflectors, reflector_positions

__all__ = ["SimWorld"]

_NODE_LEVELS = (3, 5)  # node counts below the most a scatterer may get (node_groups)
# the per-point arrays of a slab's scatterers (the set-up's outputs the splat reads)
_POINT_FIELDS = ("qy", "qz", "gain", "rho", "tang", "base", "b0", "b1", "cell", "fr", "fc")
_SPLAT_STRIPES = 8  # grid stripes of the compiled splat: up to 4 threads a pass

_WALL_HALF_MM = 0.3  # half width of the needle-wall band used for calibration and CNR
_BG_BAND_MM = (2.5, 5.0)  # in-plane distance band of the CNR background


_TWO_PI = 2.0 * math.pi


def _float_pairs(z: np.ndarray) -> np.ndarray:
    """A complex64 array ``(..., W)`` as its float32 pairs ``(..., 2W)`` (a view)."""
    return np.ascontiguousarray(z).view(np.float32)


def _carrier(phase: np.ndarray) -> np.ndarray:
    """``exp(-i phase)`` as complex64 (float64 phase for absolute depths, float32 for
    displacements).

    A float64 phase (up to ~2000 rad for a depth) is first reduced to [-pi, pi] in
    float64 and then evaluated in float32: numpy's float32 ``cos``/``sin`` are
    vectorised, its float64 ones are not (10x slower measured); the result differs from
    float64 evaluation by about 2e-7 (the float32 rounding of the reduced phase)."""
    xp = array_namespace(phase)  # numpy, or CuPy on the GPU path (sim/_device.py)
    if phase.dtype == np.float64:
        turns = xp.rint(phase * (1.0 / _TWO_PI))
        turns *= _TWO_PI
        phase = xp.subtract(phase, turns, dtype=np.float64).astype(np.float32)
    out = xp.empty(phase.shape, np.complex64)
    xp.cos(phase, out=out.real)
    xp.sin(phase, out=out.imag)
    xp.negative(out.imag, out=out.imag)
    return out


class SimWorld:
    """A tissue block with a vibrating needle, imaged by a robot-held linear probe.

    Build one with :meth:`create`.  The devices (``robot``, ``source``, ``vibrator``)
    implement the :mod:`vibalign.hardware` Protocols and share this world's clock;
    :meth:`truth` and :meth:`needle_cnr` are for benchmarks and tests only.

    Parameters
    ----------
    scene, imaging, nuisance, robot : config dataclasses
    seed : int
        Chooses the tissue sample, the needle's surface, the vibration phase and the
        noise sequence.
    """

    def __init__(
        self,
        scene: SceneConfig,
        imaging: ImagingConfig,
        nuisance: NuisanceConfig | None = None,
        robot: RobotConfig | None = None,
        *,
        seed: int = 0,
    ):
        from ._devices import SimFrameSource, SimProbeRobot, SimVibrator

        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ConfigError(f"seed: use a non-negative integer, got {seed!r}")
        self.scene = scene
        self.imaging = imaging
        self.nuisance = nuisance or NuisanceConfig()
        self.robot_config = robot or RobotConfig()
        self.seed = int(seed)
        self._clock = 0.0
        self._pose = Pose()
        self._rng = np.random.default_rng([self.seed, 0xF4A])
        self._vib_phase0 = float(np.random.default_rng([self.seed, 0xB1]).uniform(0, 2 * np.pi))
        # a patient's breathing and heartbeat are not in phase with the run's start
        self._motion_phase0 = np.random.default_rng([self.seed, 0xB2]).uniform(0, 2 * np.pi, 2)
        # what the motor actually does: (from time s, frequency Hz, amplitude deg), piecewise
        # constant; amplitude 0 = stopped.  The vibrator's readback samples it.
        self._motor_log: list[tuple[float, float, float]] = [(0.0, 0.0, 0.0)]
        im = imaging
        h, w = im.shape
        dz, dx = im.pixel_mm
        self._px = (dz, dx)
        margin_mm = 4.0 * max(im.sigma_axial_mm, im.sigma_lateral_mm) + (
            self.nuisance.breathing_amplitude_mm + self.nuisance.heartbeat_amplitude_mm
        )
        self._mz = math.ceil(margin_mm / dz) + 2
        self._mx = math.ceil(margin_mm / dx) + 2
        hp = scipy.fft.next_fast_len(h + 2 * self._mz)
        wp = scipy.fft.next_fast_len(w + 2 * self._mx)
        self._padded = (hp, wp)
        self._H = psf_transfer(self._padded, self._px, im.sigma_axial_mm, im.sigma_lateral_mm)
        self._psf_taps = psf_taps(
            self._px, im.sigma_axial_mm, im.sigma_lateral_mm, shape=self._padded
        )
        z0, z1 = im.depth_range_mm
        self._beam = ElevationBeam(
            (max(z0 - 2.0, 0.5), z1 + 2.0),
            extent_mm=im.elevation_extent_mm,
            f_mhz=im.elevation_f_mhz,
            bandwidth=im.elevation_bandwidth,
            aperture_mm=im.elevation_aperture_mm,
            focus_mm=im.elevation_focus_mm,
            sound_speed=im.sound_speed_mm_per_us,
        )
        self.tissue = Tissue(scene, self.seed)
        self.needle = make_needle(scene, im)
        self._refl = needle_reflectors(scene, self.needle, self.seed)
        self._cache: OrderedDict[tuple, np.ndarray] = OrderedDict()
        self._basis: tuple[tuple, dict] | None = None  # the last box's shear basis
        self._basis_tiles: set[tuple] = set()  # and its tiles
        self._tile_basis: OrderedDict[tuple, dict[str, np.ndarray]] = OrderedDict()
        self._tiled_pools: dict[int, tuple[float, np.ndarray]] = {}
        self._speckle_rms = 1.0
        self._needle_gain = 1.0
        self._kernels = kernels()  # None: the numpy path
        self._grid_work: np.ndarray | None = None  # the compiled splat's grids, kept
        self._xp = sim_array_module()  # None: new poses rendered on the CPU
        self._H_device = None if self._xp is None else self._xp.asarray(self._H)
        self._calibrate()
        self.robot = SimProbeRobot(self)
        self.source = SimFrameSource(self)
        self.vibrator = SimVibrator(self)

    # ------------------------------------------------------------------ creation
    @classmethod
    def create(
        cls,
        *,
        seed: int = 0,
        offset_mm: float = 0.0,
        rotation_deg: float = 0.0,
        tilt_deg: float = 0.0,
        preset: str = "default",
        vibrating: bool = True,
        frequency_hz: float = 2.0,
        amplitude_deg: float = 10.0,
        **overrides: Any,
    ) -> SimWorld:
        """A world from a preset plus field overrides, probe at the given misalignment.

        Parameters
        ----------
        seed : int
        offset_mm, rotation_deg, tilt_deg : float
            Initial misalignment (see :meth:`misalign`).
        preset : {"default", "realistic", "small"}
            "default" = 256 x 256 px over 40 x 40 mm; "small" = 96 x 96 px over
            16 x 16 mm around the needle (same physics, cheap for closed-loop tests).
        vibrating, frequency_hz, amplitude_deg
            Vibrator state after creation (running at 2 Hz, +-10 deg by default).
        **overrides
            Any field of :class:`SceneConfig`, :class:`ImagingConfig`,
            :class:`NuisanceConfig` or :class:`RobotConfig`, e.g. ``coupling=0.4``.
        """
        if preset not in PRESETS:
            raise ConfigError(f"preset: unknown {preset!r}; use one of {', '.join(PRESETS)}")
        groups = split_overrides(overrides)
        base = PRESETS[preset]
        try:
            world = cls(
                SceneConfig(**{**base["scene"], **groups["scene"]}),
                ImagingConfig(**{**base["imaging"], **groups["imaging"]}),
                NuisanceConfig(**{**base["nuisance"], **groups["nuisance"]}),
                RobotConfig(**{**base["robot"], **groups["robot"]}),
                seed=seed,
            )
        except TypeError as exc:  # e.g. a tuple where a number is expected
            raise ConfigError(f"simulator settings: {exc}") from None
        world.misalign(offset_mm=offset_mm, rotation_deg=rotation_deg, tilt_deg=tilt_deg)
        if vibrating:
            world.vibrator.start(frequency_hz=frequency_hz, amplitude_deg=amplitude_deg)
        return world

    # ------------------------------------------------------------------ state
    @property
    def clock(self) -> float:
        """Simulated time in seconds."""
        return self._clock

    def advance(self, seconds: float) -> None:
        """Let simulated time pass (robot motion, waiting)."""
        if not (math.isfinite(seconds) and seconds >= 0):
            raise InputError(f"advance: seconds must be finite and >= 0, got {seconds}")
        self._clock += float(seconds)

    @property
    def pose(self) -> Pose:
        """Current probe pose in the world (world = the aligned probe frame)."""
        return self._pose

    def set_pose(self, pose: Pose) -> None:
        self._pose = pose

    def pivot_world(self, pose: Pose | None = None) -> np.ndarray:
        pose = pose or self._pose
        return pose.position_mm + pose.rotation @ np.asarray(self.robot_config.pivot_mm)

    def _drift_mm(self) -> float:
        return self.nuisance.drift_mm_per_s * self._clock

    def truth(self) -> dict[str, float]:
        """Signed misalignment of the image plane relative to the needle plane.

        ``offset_mm``: distance of the rotation pivot from the needle plane along its
        normal (world y); ``rotation_deg``: angle of the image plane about the vertical
        axis (positive = counter-clockwise seen from above the skin); ``tilt_deg``: angle
        of the image plane's normal out of the horizontal (a turn about the probe's
        lateral axis: positive = the deeper image leans towards +y).
        """
        yax = self._pose.rotation[:, 1]
        rot = math.degrees(math.atan2(-yax[0], yax[1]))
        tilt = math.degrees(math.asin(max(-1.0, min(1.0, float(yax[2])))))
        off = float(self.pivot_world()[1] - self._drift_mm())
        return {"offset_mm": off + 0.0, "rotation_deg": float(rot) + 0.0, "tilt_deg": tilt + 0.0}

    def misalign(
        self, *, offset_mm: float = 0.0, rotation_deg: float = 0.0, tilt_deg: float = 0.0
    ) -> None:
        """Put the probe at this misalignment: tilted about its lateral axis and turned
        about its vertical axis through the pivot, then offset along the elevation."""
        values = (("offset_mm", offset_mm), ("rotation_deg", rotation_deg), ("tilt_deg", tilt_deg))
        for name, v in values:
            if not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise InputError(f"misalign: {name} must be a finite number, got {v!r}")
        rc = self.robot_config
        turned = math.hypot(rotation_deg, tilt_deg)
        if abs(offset_mm) > rc.workspace_mm or turned > rc.workspace_deg:
            raise InputError(
                f"misalign: keep |offset_mm| <= {rc.workspace_mm} and the rotation and tilt "
                f"within {rc.workspace_deg} deg (the robot workspace)"
            )
        rz = Pose.from_rotvec((0, 0, 0), (0.0, 0.0, float(rotation_deg))).rotation
        rx = Pose.from_rotvec((0, 0, 0), (float(tilt_deg), 0.0, 0.0)).rotation
        rot = rz @ rx
        pivot = np.asarray(rc.pivot_mm, float)
        pivot_world = pivot + np.array([0.0, float(offset_mm) + self._drift_mm(), 0.0])
        self._pose = Pose(pivot_world - rot @ pivot, rot)

    # ------------------------------------------------------------------ rendering
    def _render(
        self,
        rotation: np.ndarray,
        position: np.ndarray,
        phis: np.ndarray,
        *,
        tissue: bool = True,
        needle: bool = True,
        padded: bool = False,
        phi_ref: float = 1.0,
        exact: bool = False,
        reference: bool = False,
    ) -> np.ndarray:
        """Complex IQ images ``(K, H, W)`` at motor angles ``phis`` (rad) for one pose.

        Per pose, the scatterers near the image slab are selected and everything that
        does not depend on the motor angle is computed once (shear basis, beam weight and
        its elevation slope, carrier phase, splat cell); per angle only the displacement,
        the change of carrier phase and the first-order change of the beam weight are
        applied (``exact=True`` looks the beam up again instead), then all angles are
        splatted and convolved with the PSF in one batched FFT.

        A scatterer far from the shaft barely moves, so its contribution is a
        low-degree function of the angle: each scatterer is evaluated only at the few
        Chebyshev nodes its own carrier-phase swing needs (the bound of
        :func:`nodes_needed`), and the group's images are interpolated to ``phis``.
        ``reference=True`` evaluates every scatterer at every angle instead (the
        original, slower path, kept to test the fast one against).
        """
        im = self.imaging
        h, w = im.shape
        mz, mx = self._mz, self._mx
        phis = np.asarray(phis, float)
        device = self._on_device(exact, reference)
        if self._kernels is not None and not (device or exact or reference):
            with _one_blas_thread():  # BLAS's spinning threads would take numba's cores
                work, mix = self._splat_compiled(rotation, position, phis, tissue, needle, phi_ref)
            return self._psf_compiled(work, mix, padded)
        with _one_blas_thread():
            grids = self._splat_all(
                rotation, position, phis, tissue, needle, phi_ref, exact, reference
            )
        xp, psf = (self._xp, self._H_device) if device else (np, self._H)
        # in place where the module allows: the grids and their spectra are not used again
        spec = fft2(xp, grids)
        spec *= psf[None]
        iq = to_host(ifft2(xp, spec).astype(np.complex64, copy=False))
        if padded:
            return iq
        return np.ascontiguousarray(iq[:, mz : mz + h, mx : mx + w])

    def _splat_compiled(self, rotation, position, phis, tissue, needle, phi_ref):
        """The compiled path's splat grids: each node group's grids stacked in a kept
        workspace ``(S, Hp, Wp)`` (the group at ``phis`` themselves first, the needle
        added to it; fresh arrays of this size would page-fault again every pose) and the
        real weights ``(K, S)`` that interpolate them to ``phis``."""
        hp, wp = self._padded
        k = len(phis)
        pts = self._tissue_points(rotation, position, phis) if tissue else None
        groups = pts["groups"] if tissue else []
        total = k + sum(n for n, _a, _b in groups if n < k)
        # a needle echo that does not change with the angle is one more grid, mixed
        # into every image with weight 1 (not added to each of them)
        static_needle = needle and self._needle_is_static()
        total += static_needle
        size = total * hp * wp
        if self._grid_work is None or self._grid_work.size < size:
            self._grid_work = np.empty(size, np.complex64)
        work = self._grid_work[:size].reshape(total, hp * wp)
        with self._kernels.parallel_threads(fft_workers()) as threads:
            self._kernels.fill_zero(work.reshape(-1).view(np.float32), threads)
        mix = np.zeros((k, total), np.float32)
        mix[:, :k] = np.eye(k, dtype=np.float32)
        if tissue:
            phi_top = float(np.max(np.abs(phis))) if k else 0.0
            apart = pts["stripes_apart"]
            at_row = k
            for (n, _a, _b), part in zip(groups, pts["stripes"], strict=True):
                if n >= k:
                    self._splat_into(work[:k], pts, phis, part, apart)
                    continue
                rows = work[at_row : at_row + n]
                self._splat_into(rows, pts, phi_top * chebyshev_nodes(n), part, apart)
                mix[:, at_row : at_row + n] = barycentric_weights(phis / phi_top, n)
                at_row += n
        if static_needle:
            mix[:, -1] = 1.0
            self._needle_grids(work[-1:].reshape(1, hp, wp), rotation, position, phis, phi_ref)
        elif needle:
            self._needle_grids(work[:k].reshape(k, hp, wp), rotation, position, phis, phi_ref)
        return work.reshape(total, hp, wp), mix

    def _psf_compiled(self, work: np.ndarray, mix: np.ndarray, padded: bool) -> np.ndarray:
        """Node images from the compiled splat's grids: each the ``mix`` of the
        workspace's grids, convolved with the PSF directly (separable): the FFT
        product's images within float32 rounding, only the rows and columns returned."""
        k = mix.shape[0]
        if padded:
            (hh, ww), r0, c0 = self._padded, 0, 0
        else:
            (hh, ww), r0, c0 = self.imaging.shape, self._mz, self._mx
        out = np.empty((k, hh, ww), np.complex64)
        kz, kx = self._psf_taps
        with self._kernels.parallel_threads(fft_workers()) as threads:  # any: same images
            self._kernels.psf_convolve(
                work.view(np.float32), mix, out.view(np.float32), threads, kz, kx, r0, c0
            )
        return out

    def _on_device(self, exact: bool, reference: bool) -> bool:
        """This render's tissue splat and FFTs run on the GPU (``VIBALIGN_SIM_DEVICE``);
        the exact-beam and reference paths, kept to test the fast one, stay on the CPU."""
        return self._xp is not None and not exact and not reference

    def _splat_all(self, rotation, position, phis, tissue, needle, phi_ref, exact, reference):
        """The splat grids ``(K, Hp, Wp)`` of the tissue and the needle (on the GPU for
        the device path: the needle's few reflectors are splatted on the CPU and added)."""
        device = self._on_device(exact, reference)
        if tissue and not reference:
            grids = self._tissue_grids(rotation, position, phis, exact=exact)
        else:
            grids = np.zeros((len(phis), *self._padded), np.complex64)
            if tissue:
                self._tissue_reference(grids, rotation, position, phis, exact=exact)
        if device and not tissue:
            grids = self._xp.asarray(grids)
        if needle:
            host = np.zeros((len(phis), *self._padded), np.complex64) if device else grids
            self._needle_grids(host, rotation, position, phis, phi_ref)
            if device:
                grids += self._xp.asarray(host)
        return grids

    def _slab_bounds(self) -> tuple[float, float, float, float]:
        """Lateral and depth limits (mm, probe frame) of the padded render grid."""
        im = self.imaging
        hp, wp = self._padded
        dz, dx = self._px
        x_lo = -0.5 * im.width_mm - (self._mx + 1) * dx
        zz_lo = im.depth_range_mm[0] - (self._mz + 1) * dz
        return x_lo, x_lo + (wp + 1) * dx, zz_lo, zz_lo + (hp + 1) * dz

    _BASIS_FIELDS = ("xyz", "xyz32", "amp", "gain", "swing", "rho", "tang")

    def _box_basis(self, key: tuple, tiles: list[tuple]) -> dict[str, np.ndarray]:
        """World-frame shear basis of the scatterers of some tiles.

        It does not depend on the pose: it is computed once per tile (for the tiles not
        seen before, in one batch) and the box's arrays are the tiles' concatenated in
        the order of :meth:`Tissue.in_box`, so a closed loop whose poses cross tile
        boundaries pays for the new tiles only.  The box of the last pose is kept.
        """
        got = self._basis
        if got is not None and got[0] == key:
            return got[1]
        cache = self._tile_basis
        missing = [t for t in tiles if t not in cache]
        if missing or not tiles:
            self._add_tile_basis(missing)
        for t in tiles:
            cache.move_to_end(t)
        basis = {
            name: np.concatenate([cache[t][name] for t in tiles] or [self._empty_basis[name]])
            for name in self._BASIS_FIELDS
        }
        while len(cache) > max(self.tissue.max_tiles, len(tiles)):
            cache.popitem(last=False)
        self._basis = (key, basis)
        self._basis_tiles = set(tiles)
        return basis

    def _box_levels(self, box: dict, k: int, phi_ref: float) -> tuple[list[int], np.ndarray]:
        """The node counts of the groups at ``k`` angles up to ``phi_ref`` and, per box
        scatterer, the index of its group (int8; :func:`node_groups` of its phase swing,
        which depends on the scatterer, not on the pose), kept with the box."""
        levels = sorted({n for n in _NODE_LEVELS if n < k} | {k})
        gkey = ("_levels", k, phi_ref)
        got = box.get(gkey)
        if got is None:
            k2 = 2.0 * self.imaging.k0_per_mm
            need = node_groups(box["swing"] * (k2 * phi_ref), k, levels=_NODE_LEVELS)
            got = box[gkey] = np.searchsorted(np.asarray(levels), need).astype(np.int8)
        return levels, got

    def _grouped(self, box: dict, idx: np.ndarray, k: int, phi_ref: float):
        """The selected scatterers ``idx`` (box order) ordered by group, each group in box
        order (a stable radix sort of an int8 key), and the groups ``(n, start, stop)``."""
        levels, level_of = self._box_levels(box, k, phi_ref)
        lev = level_of[idx]
        perm = np.argsort(lev, kind="stable")
        bounds = np.cumsum([0, *np.bincount(lev, minlength=len(levels)).tolist()]).tolist()
        groups = [
            (n, bounds[i], bounds[i + 1]) for i, n in enumerate(levels) if bounds[i + 1] > bounds[i]
        ]
        return perm, groups

    def _add_tile_basis(self, tiles: list[tuple]) -> None:
        """Compute the shear basis of these tiles' scatterers in one batch.

        The arithmetic of :func:`shear_basis`, one coordinate column at a time
        (contiguous arrays: 3-4x fewer memory passes than on ``(N, 3)`` rows)."""
        sc = self.scene
        ndl = self.needle
        parts = [self.tissue.tile(t) for t in tiles] or [np.zeros((0, 4), np.float32)]
        owner = np.repeat(np.arange(len(parts)), [len(p) for p in parts])
        pts = np.concatenate(parts)
        if self._kernels is not None:
            m, *arrays = self._kernels.tile_basis(
                pts, owner, ndl.tip, ndl.direction, ndl.radius, sc.coupling, sc.decay_power,
                -1.0 if sc.cutoff_mm is None else sc.cutoff_mm, sc.tip_decay_mm,
            )  # fmt: skip
            names = ("xyz", "xyz32", "amp", "gain", "swing", "rho", "tang", "owner")
            fields = {name: v[:m] for name, v in zip(names, arrays, strict=True)}
            self._store_tile_basis(tiles, fields, fields.pop("owner"), len(parts))
            return
        tip = ndl.tip.tolist()
        d = ndl.direction.tolist()
        a = ndl.radius
        rel = [pts[:, i].astype(np.float64) - tip[i] for i in range(3)]
        s_ax = rel[0] * d[0] + rel[1] * d[1] + rel[2] * d[2]  # > 0 beyond the tip
        rho = [rel[i] - s_ax * d[i] for i in range(3)]
        r2 = rho[0] * rho[0] + rho[1] * rho[1] + rho[2] * rho[2]
        radial = np.sqrt(r2)
        r = np.maximum(radial, a)
        gain = sc.coupling * (a / r) ** (sc.decay_power + 1.0)
        if sc.cutoff_mm is not None:
            gain = gain * np.exp(-(r - a) / sc.cutoff_mm)
        gain = np.where(s_ax > 0, gain * np.exp(-np.maximum(s_ax, 0.0) / sc.tip_decay_mm), gain)
        # tang = direction x rho, as numpy.cross forms it
        tang = [
            d[1] * rho[2] - d[2] * rho[1],
            d[2] * rho[0] - d[0] * rho[2],
            d[0] * rho[1] - d[1] * rho[0],
        ]
        # tissue only (no amplitude above the skin) and no scatterers inside the steel shaft
        out = np.flatnonzero((pts[:, 3] != 0) & ~((r2 < a**2) & (s_ax <= 0)))
        n = out.size
        fields = {
            "xyz": pts[out, :3].astype(np.float64),
            "xyz32": np.ascontiguousarray(pts[out, :3]),
            "amp": pts[out, 3],
            "gain": gain[out].astype(np.float32),
            # the carrier-phase swing per radian of motor angle per unit k2 (|tang| = |rho|)
            "swing": gain[out] * radial[out],
            "rho": np.empty((n, 3), np.float32),
            "tang": np.empty((n, 3), np.float32),
        }
        for i in range(3):
            fields["rho"][:, i] = rho[i][out]
            fields["tang"][:, i] = tang[i][out]
        self._store_tile_basis(tiles, fields, owner[out], len(parts))

    def _store_tile_basis(self, tiles, fields, owner, n_parts) -> None:
        """Keep the batch's basis per tile (views of the batch's arrays)."""
        ends = np.cumsum(np.bincount(owner, minlength=n_parts)).tolist()
        starts = [0, *ends[:-1]]
        for i, t in enumerate(tiles):
            a, b = starts[i], ends[i]
            self._tile_basis[t] = {name: fields[name][a:b] for name in self._BASIS_FIELDS}
        if not tiles:
            self._empty_basis = fields

    def _slab_candidates(self, rotation, position) -> tuple[dict, np.ndarray]:
        """The box's shear basis and the indices of its scatterers near the slab
        (a coarse float32 cut on the elevation: most of the box is outside the slab)."""
        ext = self.imaging.elevation_extent_mm
        x_lo, x_hi, zz_lo, zz_hi = self._slab_bounds()
        corners = np.array(
            [[x, y, z] for x in (x_lo, x_hi) for y in (-ext, ext) for z in (zz_lo, zz_hi)]
        )
        world_c = corners @ rotation.T + position
        y_axis = rotation[:, 1]
        _key, tiles = self.tissue.box_tiles(world_c.min(axis=0), world_c.max(axis=0))
        tiles = self._covering_tiles(self._slab_tiles(tiles, y_axis, position))
        box = self._box_basis(tiles, list(tiles))
        if self._kernels is not None:  # one pass, no (N,) temporaries
            out = np.empty(box["amp"].size, np.int64)
            with self._kernels.parallel_threads(fft_workers()) as threads:  # the same indices
                n = self._kernels.near_plane(
                    threads, box["xyz32"], y_axis.astype(np.float32),
                    np.float32(position @ y_axis), np.float32(ext + 0.25), out,
                )  # fmt: skip
            return box, out[:n]
        qy = box["xyz32"] @ y_axis.astype(np.float32) - np.float32(position @ y_axis)
        return box, np.flatnonzero(np.abs(qy) <= ext + 0.25)

    def _slab_tiles(self, tiles: list[tuple], y_axis, position) -> tuple:
        """The tiles of an axis-aligned box that can hold scatterers near the slab: a
        turned probe's box is much thicker than its slab, and a tile whose centre lies
        farther from the image plane than the slab's half-thickness plus the tile's
        half-diagonal holds none of them (tiles keep their order)."""
        if not tiles:
            return ()
        t = self.scene.tile_mm
        keys = np.asarray(tiles, np.float64)
        dist = np.abs(((keys + 0.5) * t - position) @ y_axis)
        reach = self.imaging.elevation_extent_mm + 0.5 + 0.5 * math.sqrt(3.0) * t
        near = (dist <= reach).tolist()
        return tuple(tile for tile, keep in zip(tiles, near, strict=True) if keep)

    def _covering_tiles(self, tiles: tuple) -> tuple:
        """The last box's tiles while they hold all of ``tiles``, else ``tiles``: the next
        poses of a closed loop (small moves) mostly find their tiles in the last box.  A
        pose's scatterers are then the same, in the same order (tiles keep their
        relative order in a larger set), so the images do not depend on which box held
        them."""
        got = self._basis
        if got is not None and got[0] != tiles and self._basis_tiles.issuperset(tiles):
            return got[0]
        return tiles

    def _slab_scatterers(self, rotation, position):
        """Tissue scatterers near the image slab: probe-frame positions (float64),
        amplitudes and the shear basis (float32), without the ones inside the shaft."""
        ext = self.imaging.elevation_extent_mm
        x_lo, x_hi, zz_lo, zz_hi = self._slab_bounds()
        box, sel = self._slab_candidates(rotation, position)
        q = (box["xyz"][sel] - position) @ rotation
        keep = (
            (np.abs(q[:, 1]) <= ext + 0.2)
            & (q[:, 0] >= x_lo)
            & (q[:, 0] <= x_hi)
            & (q[:, 2] >= zz_lo)
            & (q[:, 2] <= zz_hi)
        )
        sel = sel[keep]
        rot32 = rotation.astype(np.float32)
        return (
            q[keep],
            box["amp"][sel],
            box["gain"][sel],
            box["rho"][sel] @ rot32,  # probe frame (a rotation keeps the cross product)
            box["tang"][sel] @ rot32,
        )

    def _tissue_points(self, rotation, position, phis: np.ndarray) -> dict[str, Any]:
        """Everything about the slab's scatterers that does not depend on the angle,
        sorted by the number of nodes each needs at the angles ``phis``."""
        dz, dx = self._px
        hp, wp = self._padded
        ext = self.imaging.elevation_extent_mm
        k2 = 2.0 * self.imaging.k0_per_mm
        k = len(phis)
        phi_ref = float(np.max(np.abs(phis))) if k else 0.0
        grouped = not (phi_ref == 0.0 or k <= 3)
        box, sel = self._slab_candidates(rotation, position)
        # a pure translation (the translation axis of a closed loop) needs no rotation
        turned = not np.array_equal(rotation, np.eye(3))
        if self._kernels is not None:
            return self._tissue_points_compiled(
                box, sel, rotation, position, turned, k, grouped, phi_ref
            )
        q = box["xyz"][sel] - position
        if turned:
            q = q @ rotation
        qy, qz = q[:, 1], q[:, 2]
        rows = qz * (1.0 / dz) + (-self.imaging.depth_range_mm[0] / dz + self._mz)
        cols = q[:, 0] * (1.0 / dx) + (0.5 * self.imaging.width_mm / dx - 0.5 + self._mx)
        # one pixel of room on every side for a displaced point's cell (all in the margin)
        ok = np.abs(qy) <= ext + 0.2
        ok &= rows >= 1
        ok &= rows < hp - 2
        ok &= cols >= 1
        ok &= cols < wp - 2
        order = np.flatnonzero(ok)
        if grouped:
            perm, groups = self._grouped(box, sel[order], k, phi_ref)
            order = order[perm]
        else:
            groups = [(k, 0, order.size)] if order.size else []
        idx = sel[order]
        # contiguous columns from here on (the lateral position is in ``cols``)
        qy, qz, rows, cols = qy[order], qz[order], rows[order], cols[order]
        r0 = np.floor(rows)
        c0 = np.floor(cols)
        rot32 = rotation.astype(np.float32)
        w0, wy = self._beam.with_slope(qy, qz)
        base = box["amp"][idx] * _carrier(k2 * qz)
        return {
            "groups": groups,
            "qy": qy.astype(np.float32),
            "qz": qz.astype(np.float32),
            "gain": box["gain"][idx],
            # probe frame (a rotation keeps the cross product)
            "rho": np.ascontiguousarray((box["rho"][idx] @ rot32 if turned else box["rho"][idx]).T),
            "tang": np.ascontiguousarray(
                (box["tang"][idx] @ rot32 if turned else box["tang"][idx]).T
            ),
            "base": base,
            "b0": base * w0,
            "b1": base * wy,
            "cell": (r0 * wp + c0).astype(np.int64),
            "fr": (rows - r0).astype(np.float32),
            "fc": (cols - c0).astype(np.float32),
        }

    def _tissue_points_compiled(self, box, sel, rotation, position, turned, k, grouped, phi_ref):
        """:meth:`_tissue_points` by the compiled kernel (see :mod:`._kernels`)."""
        im = self.imaging
        dz, dx = self._px
        hp, wp = self._padded
        beam = self._beam
        if grouped:
            levels, level_of = self._box_levels(box, k, phi_ref)
        else:
            levels, level_of = [k], self._no_levels(box)
        work = self._setup_workspace(sel.size)
        # grid stripes for the threaded splat (at least 3 rows: see splat_stripes)
        stripe_rows = max(3, -(-hp // _SPLAT_STRIPES))
        n_stripes = -(-hp // stripe_rows)
        with self._kernels.parallel_threads(fft_workers()) as threads:  # any: same arrays
            counts = self._kernels.slab_setup(
                threads, box["xyz"], sel, np.asarray(position, np.float64),
                np.asarray(rotation, np.float64), turned, im.elevation_extent_mm + 0.2, 1.0 / dz,
                -im.depth_range_mm[0] / dz + self._mz, 1.0 / dx,
                0.5 * im.width_mm / dx - 0.5 + self._mx, hp, wp, beam.table,
                float(beam.z[0]), float(beam._dz), float(beam._dy), beam.extent_mm,
                box["amp"], box["gain"], box["rho"], box["tang"], 2.0 * im.k0_per_mm,
                level_of, len(levels), stripe_rows, n_stripes, *work.values(),
            )  # fmt: skip
        parts = counts.reshape(len(levels), n_stripes)
        bounds = np.cumsum([0, *parts.sum(axis=1).tolist()]).tolist()
        n_kept = bounds[-1]
        pts = {name: work[name][:n_kept] for name in ("qy", "qz", "base", "cell")}
        pack = work["pack"]
        rows = self._kernels.PACK_ROWS_OF
        for name in ("gain", "rho", "tang", "fr", "fc"):
            i, n = rows[name]
            pts[name] = pack[i, :n_kept] if n == 1 else pack[i : i + n, :n_kept]
        # the whole arrays (C-contiguous, the splat's indices below n_kept): the compiled
        # splat's point data
        pts["pack"], pts["cell_all"] = pack, work["cell"]
        pts["groups"] = [
            (n, bounds[i], bounds[i + 1]) for i, n in enumerate(levels) if bounds[i + 1] > bounds[i]
        ]
        # each group's stripe bounds (indices of its points)
        pts["stripes"] = [
            bounds[i] + np.concatenate([[0], np.cumsum(parts[i])]).astype(np.int64)
            for i in range(len(levels))
            if bounds[i + 1] > bounds[i]
        ]
        # the stripes may be splatted at once where no point moves by a pixel or more
        swing_px = self._max_swing(box) * phi_ref / min(dz, dx)
        pts["stripes_apart"] = bool(swing_px < 1.0)
        return pts

    @staticmethod
    def _max_swing(box: dict) -> float:
        """The largest displacement per radian of the motor angle (mm) of the box's
        scatterers (kept with the box)."""
        got = box.get("_max_swing")
        if got is None:
            sw = box["swing"]
            got = box["_max_swing"] = float(np.max(np.abs(sw))) if sw.size else 0.0
        return got

    # the compiled slab set-up's outputs, in its argument order (keep, key and src:
    # scratch; pack: the splat's float32 rows, PACK_ROWS of them)
    _SETUP_FIELDS = (
        ("keep", np.bool_, ()), ("key", np.int64, ()), ("src", np.int64, ()),
        ("qy", np.float32, ()), ("qz", np.float32, ()), ("base", np.complex64, ()),
        ("cell", np.int64, ()), ("pack", np.float32, "rows"),
    )  # fmt: skip

    def _setup_workspace(self, n: int) -> dict[str, np.ndarray]:
        """The compiled slab set-up's output arrays for ``n`` candidates, kept across
        poses (grown by a quarter when short): fresh arrays of some 40 MB a pose cost
        their pages' faults again every pose (the set-up took 38 ms a pose instead of
        22, measured at the default preset).  A pose's points are views into them, used
        before the next pose is set up."""
        got = getattr(self, "_workspace", None)
        if got is None or got["keep"].size < n:
            size = int(n * 1.25) + 1024
            rows = (self._kernels.PACK_ROWS,)
            got = {
                name: np.empty((*(rows if lead == "rows" else lead), size), dt)
                for name, dt, lead in self._SETUP_FIELDS
            }
            self._workspace = got
        return got

    @staticmethod
    def _no_levels(box: dict) -> np.ndarray:
        """One group for all the box's scatterers (kept with the box)."""
        got = box.get("_no_levels")
        if got is None:
            got = box["_no_levels"] = np.zeros(box["amp"].shape, np.int8)
        return got

    def _tissue_grids(self, rotation, position, phis: np.ndarray, *, exact: bool) -> np.ndarray:
        """Splat grids ``(K, Hp, Wp)`` of the tissue at angles ``phis``, each scatterer
        evaluated at the nodes its phase swing needs (see :meth:`_render`)."""
        hp, wp = self._padded
        pts = self._tissue_points(rotation, position, phis)
        k = len(phis)
        phi_ref = float(np.max(np.abs(phis))) if k else 0.0
        xp = self._xp if self._on_device(exact, False) else np
        out = xp.zeros((k, hp, wp), np.complex64)
        if "b0" not in pts:  # the compiled set-up's points, for the GPU or exact splat
            pack = pts["pack"][:, : pts["cell"].size]
            for name in ("b0", "b1"):
                i = self._kernels.PACK_ROWS_OF[name][0]
                pts[name] = (pack[i] + 1j * pack[i + 1]).astype(np.complex64)
        for n, a, b in pts["groups"]:
            sub = {name: xp.asarray(pts[name][..., a:b]) for name in _POINT_FIELDS}
            at = phis if n >= k else phi_ref * chebyshev_nodes(n)
            g = self._tissue_at(sub, at, exact=exact)
            out += g if n >= k else mix_nodes(barycentric_weights(phis / phi_ref, n), g)
        return out

    # scatterers per step of _tissue_at: its (nodes x points) arrays stay in the cache
    _SPLAT_CHUNK = 32768

    def _tissue_at(self, pts: dict, phis: np.ndarray, *, exact: bool) -> np.ndarray:
        """Splat grids ``(K, Hp, Wp)`` of some scatterers at angles ``phis``.

        In runs of ``_SPLAT_CHUNK`` scatterers, all angles at once: the per-point
        arithmetic is the same, and the moments are accumulated in the same order
        (:func:`add_cell_moments`), so the grids are those of one pass over all points.
        (The compiled path splats in :meth:`_splat_compiled`.)
        """
        hp, wp = self._padded
        k = len(phis)
        n_pts = pts["gain"].shape[-1]
        large = self.scene.coupling * float(np.max(np.abs(phis), initial=0.0)) > 0.3
        device = self._on_device(exact, False)
        xp = self._xp if device else np
        moments = xp.zeros((4, k * hp * wp), np.complex64)
        moving = bool(np.any(phis != 0.0))
        phis32 = xp.asarray(phis.astype(np.float32)[:, None])
        # the GPU takes all points at once: its cache is not the CPU's
        step = n_pts if device else self._SPLAT_CHUNK
        for a in range(0, n_pts, max(step, 1)):
            sub = {name: v[..., a : a + step] for name, v in pts.items()}
            cell, fr, fc, vals = self._moved_points(sub, phis32, exact, large, moving)
            add_cell_moments(
                moments, cell, fr, fc, vals, hp * wp, scatter=scatter_add if device else None
            )
        return combine_cell_moments(moments, k, (hp, wp))

    def _splat_into(self, grids, pts: dict, phis: np.ndarray, stripes, apart: bool) -> None:
        """Add the compiled set-up's points of ``stripes`` (the bounds of a group's
        stripes) at angles ``phis`` to ``grids`` ``(K, Hp*Wp)``, the stripes on threads
        where the points lie ``apart``."""
        dz, dx = self._px
        wp = self._padded[1]
        large = self.scene.coupling * float(np.max(np.abs(phis), initial=0.0)) > 0.3
        with self._kernels.parallel_threads(fft_workers() if apart else 1) as threads:
            self._kernels.splat_stripes(
                grids, stripes, threads, pts["pack"], pts["cell_all"], phis.astype(np.float32),
                2.0 * self.imaging.k0_per_mm, np.float32(1.0 / dz), np.float32(1.0 / dx), wp,
                large,
            )  # fmt: skip

    def _moved_points(self, pts: dict, phis32, exact: bool, large: bool, moving: bool):
        """Cells, fractional offsets and complex values ``(K, N)`` of scatterers at the
        angles ``phis32`` (``(K, 1)`` float32)."""
        dz, dx = self._px
        k2 = 2.0 * self.imaging.k0_per_mm
        beta = phis32 * pts["gain"][None, :]
        # the tissue turns by little (|beta| <= coupling * phi_max, 0.1 rad by default):
        # Taylor series, error beta^5/120 and beta^6/720 (libm's sin/cos cost 3x more)
        b2 = beta * beta
        sb = beta * (np.float32(1.0) - b2 * np.float32(1.0 / 6.0))
        cb = b2 * (b2 * np.float32(1.0 / 24.0) - np.float32(0.5))
        if large:
            xp = array_namespace(beta)
            cb = xp.cos(beta) - np.float32(1.0)  # a large turn: the exact functions
            sb = xp.sin(beta)
        rho, tang = pts["rho"], pts["tang"]
        d_x = cb * rho[0] + sb * tang[0]
        d_y = cb * rho[1] + sb * tang[1]
        d_z = cb * rho[2] + sb * tang[2]
        if exact:
            vals = pts["base"] * self._beam(pts["qy"] + d_y, pts["qz"] + d_z)
        else:
            vals = pts["b0"] + pts["b1"] * d_y
        if moving:
            vals *= _carrier(k2 * d_z)
        # a displaced point may cross into the next cell (by under a pixel): move its cell
        fr = pts["fr"] + d_z * np.float32(1.0 / dz)
        fc = pts["fc"] + d_x * np.float32(1.0 / dx)
        step_r = array_namespace(fr).floor(fr)
        step_c = array_namespace(fc).floor(fc)
        fr -= step_r
        fc -= step_c
        cell = pts["cell"] + (step_r * self._padded[1] + step_c).astype(np.int64)
        return cell, fr, fc, vals

    def _tissue_reference(self, grids, rotation, position, phis, *, exact: bool) -> None:
        """Every scatterer at every angle, bilinear splat of the moved positions."""
        im = self.imaging
        dz, dx = self._px
        k2 = 2.0 * im.k0_per_mm
        hp, wp = self._padded
        col0 = 0.5 * im.width_mm / dx - 0.5 + self._mx
        row0 = -im.depth_range_mm[0] / dz + self._mz
        q, amp, gain, rho, tang = self._slab_scatterers(rotation, position)
        gain = gain.astype(np.float32)
        rho = rho.astype(np.float32)
        tang = tang.astype(np.float32)
        w0, wy = self._beam.with_slope(q[:, 1], q[:, 2])
        base = (amp * _carrier(k2 * q[:, 2])).astype(np.complex64)
        b0, b1 = base * w0, base * wy
        qf = q.astype(np.float32)
        for k, phi in enumerate(phis):
            beta = np.float32(phi) * gain
            cb = (np.cos(beta) - 1.0)[:, None]
            sb = np.sin(beta)[:, None]
            disp = cb * rho + sb * tang
            moved = qf + disp
            if exact:
                vals = base * self._beam(moved[:, 1], moved[:, 2])
            else:
                vals = b0 + b1 * disp[:, 1]
            if phi != 0.0:
                vals = vals * _carrier(k2 * disp[:, 2])
            grids[k] += splat_iq(moved[:, 2] / dz + row0, moved[:, 0] / dx + col0, vals, (hp, wp))

    def _needle_is_static(self) -> bool:
        """The needle's echo is the same at every motor angle (it does not turn with the
        shaft and does not wobble)."""
        return not self.scene.needle_echo_rotates and not self.nuisance.wobble_mm

    def _needle_grids(self, grids, rotation, position, phis, phi_ref) -> None:
        """Add the needle's surface reflectors to the splat grids."""
        im, sc = self.imaging, self.scene
        dz, dx = self._px
        hp, wp = self._padded
        ext = im.elevation_extent_mm
        k2 = 2.0 * im.k0_per_mm
        col0 = 0.5 * im.width_mm / dx - 0.5 + self._mx
        row0 = -im.depth_range_mm[0] / dz + self._mz
        static = self._needle_is_static()
        for k, phi in enumerate(phis):
            if static and k > 0:
                break
            wob = self.nuisance.wobble_mm * float(phi) / max(phi_ref, 1e-12)
            pw, ramp = reflector_positions(
                self._refl,
                self.needle,
                float(phi),
                rotates=sc.needle_echo_rotates,
                wobble_mm=wob,
                specular_deg=sc.needle_specular_deg,
                diffuse_db=sc.needle_diffuse_db,
            )
            q = (pw - position) @ rotation
            keep = (np.abs(q[:, 1]) <= ext) & (np.abs(ramp) > 1e-6)
            q = q[keep]
            vals = (self._needle_gain * ramp[keep]) * self._beam(q[:, 1], q[:, 2])
            vals = vals * _carrier(k2 * q[:, 2])
            rows, cols = q[:, 2] / dz + row0, q[:, 0] / dx + col0
            if (
                self._kernels is not None
                and grids.flags.c_contiguous
                and (not static or len(grids) == 1)
            ):
                self._kernels.add_bilinear(grids[k].reshape(-1), rows, cols, vals, hp, wp)
                continue
            one = splat_iq(rows, cols, vals, (hp, wp))
            if static:
                grids += one[None]
            else:
                grids[k] += one

    def _calibrate(self) -> None:
        """Set the needle echo level and the speckle RMS from an aligned render."""
        rot, pos = np.eye(3), np.zeros(3)
        tis = self._render(rot, pos, np.zeros(1), needle=False)[0]
        ndl = self._render(rot, pos, np.zeros(1), tissue=False)[0]
        perp, along = self._needle_coords(rot, pos)
        bg = (np.abs(perp) > _BG_BAND_MM[0]) | (along > 2.0)
        wall = (np.abs(perp - self.needle.radius) <= _WALL_HALF_MM) & (along <= 0)
        sp = float(np.mean(np.abs(tis[bg]) ** 2)) if bg.any() else float(np.mean(np.abs(tis) ** 2))
        self._speckle_rms = math.sqrt(max(sp, 1e-30))
        if wall.any():
            npow = float(np.mean(np.abs(ndl[wall]) ** 2))
            target = sp * 10 ** (self.scene.needle_echo_db / 10.0)
            self._needle_gain = math.sqrt(target / max(npow, 1e-30))

    def _needle_coords(self, rotation, position) -> tuple[np.ndarray, np.ndarray]:
        """Signed in-plane distance of each pixel from the projected shaft (> 0 towards the
        skin) and position along it (mm, <= 0 on the shaft side of the tip)."""
        im = self.imaging
        h, w = im.shape
        dz, dx = self._px
        z0 = im.depth_range_mm[0]
        n = self.needle.in_frame(rotation, position)
        d = np.array([n.direction[0], n.direction[2]])
        d /= max(np.linalg.norm(d), 1e-12)
        tip = np.array([n.tip[0], n.tip[2]])
        xs = -0.5 * im.width_mm + (np.arange(w) + 0.5) * dx
        zs = z0 + np.arange(h) * dz
        px = xs[None, :] - tip[0]
        pz = zs[:, None] - tip[1]
        along = px * d[0] + pz * d[1]
        perp = px * d[1] - pz * d[0]  # > 0 on the skin side of the shaft
        return perp, along

    # ------------------------------------------------------------------ acquisition
    def _phase_range(self) -> float:
        """Largest motor angle (rad) the nodes must cover at the current settings."""
        if not self.vibrator.running:
            return 0.0
        amp = math.radians(self.vibrator.amplitude_deg)
        return amp * (1.0 + 3.0 * self.nuisance.amplitude_jitter)

    def _n_nodes(self, phi_max: float) -> int:
        if phi_max == 0.0:
            return 1
        if self.imaging.n_nodes is not None:
            return self.imaging.n_nodes
        a = self.needle.radius
        disp = self.scene.coupling * a * phi_max
        if self.scene.needle_echo_rotates:
            disp = max(disp, a * phi_max)
        disp += self.nuisance.wobble_mm
        return nodes_needed(2.0 * self.imaging.k0_per_mm * disp)

    def _render_pose(self) -> Pose:
        drift = self._drift_mm()
        if drift == 0.0:
            return self._pose
        q = round(drift, 3)  # 1 um steps keep the cache useful
        return Pose(self._pose.position_mm - np.array([0.0, q, 0.0]), self._pose.rotation)

    def nodes(self) -> tuple[np.ndarray, float]:
        """Node IQ images for the current pose (cached) and the angle range they span."""
        phi_max = self._phase_range()
        pose = self._render_pose()
        padded = self.nuisance.any_rigid_motion
        key = (
            pose.position_mm.round(6).tobytes(),
            pose.rotation.round(9).tobytes(),
            round(phi_max, 9),
            padded,
        )
        got = self._cache.get(key)
        if got is not None:
            self._cache.move_to_end(key)
            return got, phi_max
        n = self._n_nodes(phi_max)
        phis = phi_max * chebyshev_nodes(n) if n > 1 else np.zeros(1)
        iq = self._render(
            pose.rotation, pose.position_mm, phis, padded=padded, phi_ref=max(phi_max, 1e-12)
        )
        self._cache[key] = iq
        while len(self._cache) > self.imaging.cache_poses:
            self._cache.popitem(last=False)
        return iq, phi_max

    def motor_angle(self, t) -> np.ndarray:
        """Motor angle (rad) at times ``t`` for the vibrator's current settings."""
        t = np.asarray(t, float)
        if not self.vibrator.running:
            return np.zeros_like(t)
        return self._motor_angle(t, self.vibrator.frequency_hz, self.vibrator.amplitude_deg)

    def _motor_angle(self, t, f_hz, amp_deg) -> np.ndarray:
        arg = 2 * np.pi * f_hz * t + self._vib_phase0
        if self.scene.vibration_waveform == "square":
            b = self.scene.squareness
            wave = np.tanh(b * np.sin(arg)) / math.tanh(b)
        else:
            wave = np.sin(arg)
        return math.radians(amp_deg) * wave

    def log_motor(self, t_from: float, frequency_hz: float, amplitude_deg: float) -> None:
        """Record that the motor runs at these settings from ``t_from`` on (0 deg: stopped)."""
        log = self._motor_log
        while len(log) > 1 and log[-1][0] >= t_from:
            log.pop()  # a later record replaces what it overlaps
        log.append((float(t_from), float(frequency_hz), float(amplitude_deg)))
        if len(log) > 100_000:
            del log[1 : len(log) - 50_000]

    def motor_readback(self, since: float, *, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """Motor angle (deg) sampled at ``rate_hz`` on the world clock from ``since`` to now."""
        since = max(float(since), 0.0)
        k0 = math.ceil(since * rate_hz - 1e-9)
        k1 = math.floor(self._clock * rate_hz + 1e-9)
        t = np.arange(k0, k1 + 1) / rate_hz
        starts = np.array([r[0] for r in self._motor_log])
        seg = np.searchsorted(starts, t, side="right") - 1
        ang = np.zeros_like(t)
        for i in np.unique(seg):
            _, f, a = self._motor_log[max(int(i), 0)]
            sel = seg == i
            if a:
                ang[sel] = np.degrees(self._motor_angle(t[sel], f, a))
        return t, ang

    def acquire(self, n_frames: int) -> FrameBatch:
        """Acquire ``n_frames`` consecutive frames at the current pose (advances the clock)."""
        if isinstance(n_frames, bool) or not isinstance(n_frames, (int, np.integer)):
            raise InputError(f"acquire: n_frames must be a positive integer, got {n_frames!r}")
        n_frames = int(n_frames)
        if not 1 <= n_frames <= 100_000:
            raise InputError(f"acquire: n_frames must be 1-100000, got {n_frames}")
        im, nu = self.imaging, self.nuisance
        rng = self._rng
        fs = im.fs
        # frame slots: drops skip a slot (a gap), duplicates repeat the previous image
        slots = []
        dup = np.zeros(n_frames, bool)
        k = 0
        while len(slots) < n_frames:
            if im.drop_probability and rng.random() < im.drop_probability:
                k += 1
                continue
            if slots and im.duplicate_probability and rng.random() < im.duplicate_probability:
                dup[len(slots)] = True
            slots.append(k)
            k += 1
        slots_a = np.asarray(slots, float)
        t = self._clock + slots_a / fs
        if im.timing_jitter_s:
            t = t + rng.normal(0.0, im.timing_jitter_s, n_frames)
        nodes, phi_max = self.nodes()
        if self.vibrator.running:
            f = self.vibrator.frequency_hz * (1.0 + nu.frequency_jitter * rng.standard_normal())
            a = self.vibrator.amplitude_deg * (1.0 + nu.amplitude_jitter * rng.standard_normal())
            # the jittered motor runs from this acquisition's first frame on
            self.log_motor(min(float(t[0]), self._clock), f, a)
            phi = self._motor_angle(t, f, a)
            u = np.clip(phi / phi_max, -1.0, 1.0)
        else:
            u = np.zeros(n_frames)
        # duplicated frames carry the previous frame's content
        src = np.arange(n_frames)
        for i in range(1, n_frames):
            if dup[i]:
                src[i] = src[i - 1]
        coef = barycentric_weights(u[src], nodes.shape[0])
        if nu.any_rigid_motion:
            with _one_blas_thread():  # a small product: BLAS threads only cost under load
                iq = self._apply_breathing(mix_nodes(coef, nodes), t[src])
            frames = self._to_grey(iq, rng)
        else:
            frames = self._to_grey(nodes, rng, coef=coef)
        frames[dup] = frames[src[dup]]
        self._clock = float(self._clock + (slots_a[-1] + 1.0) / fs)
        meta = {
            "source": "vibalign.sim",
            "seed": self.seed,
            "pose": self._pose.as_vector().tolist(),
            "vibrating": bool(self.vibrator.running),
            "frequency_hz": float(self.vibrator.frequency_hz),
            "amplitude_deg": float(self.vibrator.amplitude_deg),
            "dropped": int(k - n_frames),
            "duplicated": int(dup.sum()),
        }
        return FrameBatch(frames, fs, t, meta)

    def _apply_breathing(self, iq: np.ndarray, t: np.ndarray) -> np.ndarray:
        nu, im = self.nuisance, self.imaging
        dz, dx = self._px
        breath0, heart0 = self._motion_phase0
        s = nu.breathing_amplitude_mm * np.sin(2 * np.pi * nu.breathing_hz * t + breath0)
        ang = math.radians(nu.breathing_direction_deg)
        shifts = np.column_stack([s * math.sin(ang) / dz, s * math.cos(ang) / dx])
        if nu.heartbeat_amplitude_mm:
            hb = nu.heartbeat_amplitude_mm * np.sin(2 * np.pi * nu.heartbeat_hz * t + heart0)
            ang = math.radians(nu.heartbeat_direction_deg)
            shifts += np.column_stack([hb * math.sin(ang) / dz, hb * math.cos(ang) / dx])
        out = fourier_shift(iq, shifts, 2.0 * im.k0_per_mm * dz)
        h, w = im.shape
        return np.ascontiguousarray(out[:, self._mz : self._mz + h, self._mx : self._mx + w])

    _POOL = 8  # noise fields kept per world (electronic and frame-grabber)

    def _noise_pools(self) -> tuple[np.ndarray, np.ndarray]:
        """Unit-variance white noise fields, drawn once per world from its seed."""
        pools = getattr(self, "_pools", None)
        if pools is None:
            rng = np.random.default_rng([self.seed, 0x9015E])
            h, w = self.imaging.shape
            shape = (self._POOL, h, w)
            # (re + 1j im) / sqrt(2), formed in complex64 (no complex128 temporaries)
            elec = np.empty(shape, np.complex64)
            elec.real = rng.standard_normal(shape, dtype=np.float32)
            elec.imag = rng.standard_normal(shape, dtype=np.float32)
            elec /= np.float32(math.sqrt(2.0))
            grab = rng.standard_normal(shape, dtype=np.float32)
            pools = self._pools = (elec, grab)
        return pools

    def _noise_offsets(self, pool: np.ndarray, n: int, rng: np.random.Generator):
        """Where ``n`` noise frames come from: pool fields at random circular shifts.

        The fields are white, so a shifted field is uncorrelated, pixel by pixel, with the
        unshifted one: each frame gets fresh noise at the cost of a copy.  Returns, per
        frame, the field and the corner of the shifted field in the field tiled 2 x 2
        (``np.roll`` without the copy):
        ``np.roll(f, (sy, sx))[r, c] = f[r - sy, c - sx] = tiled[h - sy + r, w - sx + c]``.
        """
        p, h, w = pool.shape
        pick = rng.integers(0, p, n)
        sy = rng.integers(0, h, n)
        sx = rng.integers(0, w, n)
        return pick, h - sy, w - sx

    def _scaled_tiled(self, pool: np.ndarray, scale: np.float32) -> np.ndarray:
        """The pool times ``scale``, tiled 2 x 2 (kept per world: the scale is fixed once
        the echo levels are calibrated)."""
        got = self._tiled_pools.get(id(pool))
        if got is None or got[0] != float(scale):
            tiled = np.tile(pool, (1, 2, 2))
            tiled *= scale
            got = self._tiled_pools[id(pool)] = (float(scale), tiled)
        return got[1]

    def _to_grey(self, iq: np.ndarray, rng: np.random.Generator, *, coef=None) -> np.ndarray:
        """8-bit frames: electronic noise, log compression, frame-grabber noise, rounding.

        ``iq`` (T, H, W) is the IQ stack, or with ``coef`` (T, K) the node images
        (K, H, W) it mixes (:func:`mix_nodes`; the compiled kernel mixes pixel by pixel
        and never forms the stack).  Frame by frame, so that each step's arrays stay in
        the cache (the same element-wise operations in the same order as on the whole
        stack)."""
        im = self.imaging
        elec, grab = self._noise_pools()
        if coef is not None and self._kernels is None:
            with _one_blas_thread():  # a small product: BLAS threads only cost under load
                iq, coef = mix_nodes(coef, iq), None
        n = iq.shape[0] if coef is None else coef.shape[0]
        h, w = iq.shape[1:]
        sig = np.float32(self._speckle_rms * 10 ** (im.noise_db / 20.0))
        ref = self._speckle_rms * 10 ** (im.gain_db / 20.0)
        gn = np.float32(im.grabber_noise)
        # the electronic noise's shifts are drawn before the grabber's
        e_pick, e_r, e_c = self._noise_offsets(elec, n, rng)
        elec_t = self._scaled_tiled(elec, sig)
        if im.grabber_noise:
            g_pick, g_r, g_c = self._noise_offsets(grab, n, rng)
            grab_t = self._scaled_tiled(grab, gn)
        if self._kernels is not None:
            if not im.grabber_noise:
                g_pick = g_r = g_c = np.zeros(n, np.int64)
                grab_t = np.zeros((1, 2 * h, 2 * w), np.float32)
            out = np.empty((n, h, w), np.uint8)
            mixed = coef is not None
            weights = np.asarray(coef if mixed else np.zeros((n, 1)), np.float32)
            with self._kernels.parallel_threads(fft_workers()) as threads:
                self._kernels.grey_frames(
                    out, threads, mixed, weights, _float_pairs(iq), _float_pairs(elec_t), e_pick,
                    e_r, e_c, grab_t, g_pick, g_r, g_c,
                    bool(im.grabber_noise), *log_constants(ref, im.dynamic_range_db),
                )  # fmt: skip
            return out
        noisy = np.empty(iq.shape[1:], np.complex64)
        out = np.empty(iq.shape, np.uint8)
        for i in range(n):
            r0, c0 = e_r[i], e_c[i]
            np.add(elec_t[e_pick[i], r0 : r0 + h, c0 : c0 + w], iq[i], out=noisy)
            g = log_compress(noisy, reference=ref, dynamic_range_db=im.dynamic_range_db)
            if im.grabber_noise:
                r0, c0 = g_r[i], g_c[i]
                g += grab_t[g_pick[i], r0 : r0 + h, c0 : c0 + w]
            np.rint(g, out=g)
            np.clip(g, 0, 255, out=g)
            out[i] = g
        return out

    # ------------------------------------------------------------------ ground truth
    def needle_mask(self) -> np.ndarray:
        """``(H, W)`` bool: pixels of the needle's projected band (within one radius of the
        projected shaft, tip side excluded) at the current pose."""
        perp, along = self._needle_coords(self._render_pose().rotation, self._pose.position_mm)
        return (np.abs(perp) <= self.needle.radius + _WALL_HALF_MM) & (along <= 0)

    def needle_in_image(self) -> dict[str, Any]:
        """The needle projected orthogonally into the image plane at the current pose.

        Ground truth for needle localisation (benchmarks and tests only).  Pixel points are
        ``(col, row)`` in the image grid (column ``c`` at lateral ``-width/2 + (c + 0.5) dx``,
        row ``r`` at depth ``z_first + r dz``); mm points are ``(lateral, depth)`` in the
        probe frame.

        Returns
        -------
        dict
            ``angle_deg`` (pixel grid, from +column towards +row, in [0, 180)),
            ``angle_mm_deg`` (the same in mm), ``tip_px``, ``tip_mm``, ``line_px`` and
            ``line_mm`` (the part of the shaft below the skin inside the image, hub side
            first, ``None`` if none is), ``tip_in_image``, ``tip_elevation_mm`` (signed
            distance of the tip from the image plane) and ``max_elevation_mm`` (largest
            distance of the imaged part of the shaft from the plane).
        """
        im = self.imaging
        h, w = im.shape
        dz, dx = self._px
        z0 = im.depth_range_mm[0]
        pose = self._render_pose()
        n = self.needle.in_frame(pose.rotation, pose.position_mm)

        def to_px(p):
            return ((p[0] + 0.5 * im.width_mm) / dx - 0.5, (p[2] - z0) / dz)

        # part of the shaft below the skin: world depth >= 0 (s from the tip to the hub)
        wz_tip = float(self.needle.tip[2])
        wz_dir = float(self.needle.direction[2])
        s_max = n.length if wz_dir <= 1e-12 else min(n.length, wz_tip / wz_dir)
        # clip s in [0, s_max] to the image rectangle (pixel centres), Liang-Barsky
        tip_c, tip_r = to_px(n.tip)
        dc, dr = -n.direction[0] / dx, -n.direction[2] / dz  # per mm of s, towards the hub
        lo, hi = 0.0, s_max
        for p0, dp, bound_lo, bound_hi in ((tip_c, dc, 0.0, w - 1.0), (tip_r, dr, 0.0, h - 1.0)):
            if abs(dp) < 1e-15:
                if not bound_lo <= p0 <= bound_hi:
                    lo, hi = 1.0, 0.0
                continue
            a, b = (bound_lo - p0) / dp, (bound_hi - p0) / dp
            lo, hi = max(lo, min(a, b)), min(hi, max(a, b))
        line_px = line_mm = None
        max_elev = None
        if hi >= lo:
            ends = [n.tip - hi * n.direction, n.tip - lo * n.direction]  # hub side first
            line_px = [list(map(float, to_px(p))) for p in ends]
            line_mm = [[float(p[0]), float(p[2])] for p in ends]
            max_elev = float(max(abs(ends[0][1]), abs(ends[1][1])))
        ang_px = math.degrees(math.atan2(n.direction[2] / dz, n.direction[0] / dx)) % 180.0
        ang_mm = math.degrees(math.atan2(n.direction[2], n.direction[0])) % 180.0
        return {
            "angle_deg": float(ang_px),
            "angle_mm_deg": float(ang_mm),
            "tip_px": list(map(float, to_px(n.tip))),
            "tip_mm": [float(n.tip[0]), float(n.tip[2])],
            "line_px": line_px,
            "line_mm": line_mm,
            "tip_in_image": bool(0.0 <= tip_c <= w - 1.0 and 0.0 <= tip_r <= h - 1.0),
            "tip_elevation_mm": float(n.tip[1]) + 0.0,
            "max_elevation_mm": max_elev,
        }

    def needle_cnr(self) -> float:
        """B-mode needle contrast-to-noise ratio at the current pose.

        ``CNR = (mean(wall) - mean(bg)) / std(bg)`` on the grey levels of a frame at motor
        angle 0, where *wall* is the band within 0.3 mm of the projected wall facing the
        probe (in-plane distance ``a +- 0.3`` mm from the projected axis, skin side) and
        *bg* the bands 2.5-5 mm from the axis on both sides, all on the shaft side of the
        tip.  Noise is drawn from a fixed
        generator, so the value depends on the pose only.
        """
        nodes, _phi_max = self.nodes()
        iq = mix_nodes(barycentric_weights(np.zeros(1), nodes.shape[0]), nodes)
        if self.nuisance.any_rigid_motion:
            h, w = self.imaging.shape
            iq = iq[:, self._mz : self._mz + h, self._mx : self._mx + w]
        g = self._to_grey(iq, np.random.default_rng([self.seed, 0xC1]))[0].astype(float)
        pose = self._render_pose()
        perp, along = self._needle_coords(pose.rotation, pose.position_mm)
        side = along <= 0
        wall = (np.abs(perp - self.needle.radius) <= _WALL_HALF_MM) & side
        bg = (np.abs(perp) >= _BG_BAND_MM[0]) & (np.abs(perp) <= _BG_BAND_MM[1]) & side
        if wall.sum() < 5 or bg.sum() < 5:
            return 0.0
        sd = float(g[bg].std())
        return float((g[wall].mean() - g[bg].mean()) / max(sd, 1e-9))
