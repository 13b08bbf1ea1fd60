"""Independent check of vibalign's convolution simulator against PyMUST (SIMUS, 3-D).

The same small scene -- the same tissue scatterers, needle reflectors and shear field,
taken from a :class:`vibalign.sim.SimWorld` -- is imaged at elevation offsets
d = 0, 1, 2, 3 mm by

* vibalign: Gaussian PSF on an IQ carrier + tabulated lens-focused elevation beam;
* PyMUST: SIMUS with a 64-element, lens-focused (element height 5 mm, elevation focus
  22 mm) 6.7 MHz linear array, one plane-wave transmit, I/Q demodulation and
  delay-and-sum beamforming (``dasmtx``).

Both go through the same imaging chain afterwards (electronic noise -30 dB, log
compression over 70 dB, 8-bit), over one vibration period sampled at ``--phases`` frames
(frame rate = phases x 2 Hz, so the 2 Hz bin is the fundamental), and the band energy
E_avg of each offset is normalised by its value at d = 0.  The study quoted in issue 3
found PyMUST 1, .62, .30, .16 vs the convolution model 1, .59, .32, .16.

PyMUST is slow (about 9 ms per scatterer per transmit on one core here): the scene is a
few mm around the needle and each distinct motor angle is one SIMUS call; the PyMUST
images are cached in ``benchmarks/results/pymust_cache_*.npz``.  The curves are also
given without the needle echo (tissue only), which separates the elevation-beam and
shear-field physics from differences in the in-plane PSF around the bright needle.  Needs
``pip install "vibalign[physics]"``.  Writes ``benchmarks/results/pymust.json``.

    .venv/bin/python benchmarks/validate_pymust.py [--seeds 1] [--phases 6]
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from vibalign.energy import bandpass_energy, energy_metric
from vibalign.sim import SimWorld
from vibalign.sim._imaging import log_compress
from vibalign.sim._scene import reflector_positions, shear_rotate

RESULTS = Path(__file__).with_name("results")
WIDTH_MM = 4.0
DEPTH_MM = (28.5, 31.5)
PIXEL_MM = 0.1
ELEV_MM = 3.5  # scatterers kept within this distance of the image plane
DENSITY = 20.0
VIB_HZ = 2.0
PHI0_DEG = 10.0


def make_world(seed: int, density: float = DENSITY, *, matched: bool = True) -> SimWorld:
    """The small validation scene.  ``matched`` gives vibalign the elevation beam of the
    transducer PyMUST simulates (6.7 MHz, 60 % bandwidth, no attenuation down-shift)
    instead of its default effective 5.5 MHz beam."""
    beam = {"elevation_f_mhz": 6.7, "elevation_bandwidth": 0.6} if matched else {}
    h = round((DEPTH_MM[1] - DEPTH_MM[0]) / PIXEL_MM) + 1
    w = round(WIDTH_MM / PIXEL_MM)
    return SimWorld.create(
        seed=seed,
        preset="default",
        shape=(h, w),
        width_mm=WIDTH_MM,
        depth_range_mm=DEPTH_MM,
        insertion_angle_deg=20.0,
        tip_depth_mm=31.0,
        entry_lateral_mm=None,  # the imaged shaft centred, as in the validated scene
        scatterer_density_per_mm3=density,
        elevation_extent_mm=ELEV_MM,
        n_nodes=3,
        vibrating=False,
        **beam,
    )


def scene_points(world: SimWorld, offset_mm: float):
    """Tissue scatterers (probe frame, mm) and amplitudes near the image plane."""
    margin = 0.6
    lo = np.array([-WIDTH_MM / 2 - margin, offset_mm - ELEV_MM, DEPTH_MM[0] - margin])
    hi = np.array([WIDTH_MM / 2 + margin, offset_mm + ELEV_MM, DEPTH_MM[1] + margin])
    pts = world.tissue.in_box(lo, hi)
    keep = np.all((pts[:, :3] >= lo) & (pts[:, :3] <= hi), axis=1) & (pts[:, 3] != 0)
    xyz = pts[keep, :3].astype(float)
    amp = pts[keep, 3].astype(float)
    n = world.needle
    rel = xyz - n.tip
    s = rel @ n.direction
    r = np.linalg.norm(rel - s[:, None] * n.direction, axis=1)
    out = ~((r < n.radius) & (s <= 0))
    return xyz[out], amp[out]


def moved_points(world: SimWorld, xyz: np.ndarray, phi: float) -> np.ndarray:
    sc = world.scene
    return shear_rotate(
        xyz,
        world.needle,
        phi,
        coupling=sc.coupling,
        decay_power=sc.decay_power,
        cutoff_mm=sc.cutoff_mm,
        tip_decay_mm=sc.tip_decay_mm,
    )


def needle_points(world: SimWorld, offset_mm: float):
    sc = world.scene
    pw, amp = reflector_positions(
        world._refl,
        world.needle,
        0.0,
        rotates=sc.needle_echo_rotates,
        specular_deg=sc.needle_specular_deg,
        diffuse_db=sc.needle_diffuse_db,
    )
    keep = (
        (np.abs(pw[:, 1] - offset_mm) <= ELEV_MM)
        & (np.abs(pw[:, 0]) <= WIDTH_MM / 2 + 0.6)
        & (pw[:, 2] >= DEPTH_MM[0] - 0.6)
        & (pw[:, 2] <= DEPTH_MM[1] + 0.6)
        & (np.abs(amp) > 1e-6)
    )
    return pw[keep], amp[keep]


class Pymust:
    """Plane-wave SIMUS + DAS imaging of point sets onto the vibalign pixel grid."""

    def __init__(self, world: SimWorld, *, apodized: bool = False):
        try:
            import pymust
        except ImportError:
            sys.exit('validate_pymust needs PyMUST: pip install "vibalign[physics]"')
        self.pm = pymust
        p = pymust.utils.Param()
        p.fc = world.imaging.f0_mhz * 1e6
        p.pitch = 0.2e-3
        p.width = 0.18e-3
        p.Nelements = 64
        p.height = world.imaging.elevation_aperture_mm * 1e-3
        p.focus = world.imaging.elevation_focus_mm * 1e-3
        p.bandwidth = 60
        p.c = world.imaging.sound_speed_mm_per_us * 1e6 * 1e-3  # mm/us -> m/s
        p.fs = 4 * p.fc
        p.radius = float("inf")
        if apodized:  # Hann transmit apodization, receive f-number 1.5: lower side lobes
            p.TXapodization = np.hanning(66)[1:-1]
            p.fnumber = 1.5
        self.apodized = apodized
        self.param = p
        self.opt = pymust.utils.Options()
        self.opt.WaitBar = False
        self.opt.ParPool = False
        self.delays = np.zeros((1, 64))
        h, w = world.imaging.shape
        dz, dx = world.imaging.pixel_mm
        xs = -WIDTH_MM / 2 + (np.arange(w) + 0.5) * dx
        zs = DEPTH_MM[0] + np.arange(h) * dz
        self.xg, self.zg = np.meshgrid(xs * 1e-3, zs * 1e-3)
        self._das: dict[tuple, object] = {}
        self.n_rf = None

    def image(self, xyz_mm: np.ndarray, rc: np.ndarray) -> np.ndarray:
        pm = self.pm
        out = pm.simus(
            xyz_mm[:, 0] * 1e-3,
            xyz_mm[:, 1] * 1e-3,
            xyz_mm[:, 2] * 1e-3,
            rc,
            self.delays,
            self.param,
            self.opt,
        )
        rf = out[0] if isinstance(out, tuple) else out
        n = round(2 * (DEPTH_MM[1] + 3.0) * 1e-3 / self.param.c * self.param.fs)
        rf = np.pad(rf, ((0, max(0, n - rf.shape[0])), (0, 0)))[:n]
        iq = pm.rf2iq(rf, self.param.fs, self.param.fc)
        key = iq.shape
        if key not in self._das:
            self._das[key] = pm.dasmtx(
                1j * np.array(iq.shape), self.xg, self.zg, self.delays, self.param
            )
        m = self._das[key]
        return (m @ iq.flatten(order="F")).reshape(self.xg.shape, order="F")


def frames_from_iq(iq_k: np.ndarray, ref_rms: float, rng, *, noise_db=-30.0, dr=70.0, gain=45.0):
    noise = (rng.standard_normal(iq_k.shape) + 1j * rng.standard_normal(iq_k.shape)) / math.sqrt(2)
    iq = iq_k + ref_rms * 10 ** (noise_db / 20) * noise
    g = log_compress(iq, reference=ref_rms * 10 ** (gain / 20), dynamic_range_db=dr)
    return np.clip(np.rint(g), 0, 255).astype(np.uint8)


def wall_mask(world: SimWorld, offset_mm: float) -> np.ndarray:
    perp, along = world._needle_coords(np.eye(3), np.array([0.0, offset_mm, 0.0]))
    return (np.abs(perp - world.needle.radius) <= 0.3) & (along <= 0)


def _pymust_images(world, pm, off, phi_u, seed, density, log):
    """PyMUST tissue images per distinct angle and the needle image (cached on disk)."""
    apo = "_apo" if pm.apodized else ""
    cache = RESULTS / f"pymust_cache_s{seed}_d{off:g}_n{len(phi_u)}_rho{density:g}{apo}.npz"
    if cache.exists():
        with np.load(cache) as z:
            return list(z["tissue"]), z["needle"]
    pos = np.array([0.0, float(off), 0.0])
    xyz, amp = scene_points(world, float(off))
    t0 = time.time()
    tis = []
    for phi in phi_u:
        q = moved_points(world, xyz, float(phi)) - pos
        tis.append(pm.image(q, amp))
    npts, namp = needle_points(world, float(off))
    ndl = pm.image(npts - pos, namp) if len(npts) else np.zeros_like(tis[0])
    log(
        f"seed {seed} d={off:g} mm: {len(xyz)} scatterers, {len(phi_u)} angles, "
        f"PyMUST {time.time() - t0:.0f} s"
    )
    RESULTS.mkdir(parents=True, exist_ok=True)
    np.savez(cache, tissue=np.stack(tis), needle=ndl)
    return tis, ndl


def run(
    seed: int,
    offsets,
    phases: int,
    log,
    density: float = DENSITY,
    matched: bool = True,
    apodized: bool = False,
) -> dict:
    """Energy per offset for both simulators, with and without the needle echo."""
    world = make_world(seed, density, matched=matched)
    pm = Pymust(world, apodized=apodized)
    k = np.arange(phases)
    phi_k = math.radians(PHI0_DEG) * np.sin(2 * np.pi * k / phases)
    phi_u, inv = np.unique(np.round(phi_k, 12), return_inverse=True)
    fs = phases * VIB_HZ
    curves: dict[str, list[float]] = {
        "vibalign": [],
        "pymust": [],
        "vibalign_tissue": [],
        "pymust_tissue": [],
    }
    ref: dict[str, float] = {}
    for off in offsets:
        rot, pos = np.eye(3), np.array([0.0, float(off), 0.0])
        iq_v = world._render(rot, pos, phi_u)[inv]
        iq_vt = world._render(rot, pos, phi_u, needle=False)[inv]
        tis, ndl = _pymust_images(world, pm, off, phi_u, seed, density, log)
        if not ref:
            # calibrate PyMUST like vibalign: needle wall 30 dB above the speckle RMS
            i0 = int(np.argmin(np.abs(phi_u)))
            sp = float(np.mean(np.abs(tis[i0]) ** 2))
            wall = wall_mask(world, 0.0)
            npow = float(np.mean(np.abs(ndl[wall]) ** 2)) if wall.any() else 1.0
            ref["pm_gain"] = math.sqrt(sp * 10 ** (world.scene.needle_echo_db / 10) / npow)
            ref["pm_rms"] = math.sqrt(sp)
        iq_pt = np.stack(tis)[inv]
        iq_p = iq_pt + ref["pm_gain"] * ndl[None]
        for name, iq, rms in (
            ("vibalign", iq_v, world._speckle_rms),
            ("pymust", iq_p, ref["pm_rms"]),
            ("vibalign_tissue", iq_vt, world._speckle_rms),
            ("pymust_tissue", iq_pt, ref["pm_rms"]),
        ):
            rng = np.random.default_rng([seed, 17, round(off * 10)])
            fr = frames_from_iq(iq, rms, rng)
            curves[name].append(energy_metric(bandpass_energy(fr, fs=fs)))
    return {n: np.asarray(v) for n, v in curves.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--phases", type=int, default=6, help="frames per vibration period")
    ap.add_argument("--offsets", type=float, nargs="+", default=[0.0, 1.0, 2.0, 3.0])
    ap.add_argument("--density", type=float, default=DENSITY, help="scatterers per mm^3")
    ap.add_argument(
        "--default-beam",
        action="store_true",
        help="give vibalign its default 5.5 MHz effective elevation beam, not PyMUST's",
    )
    ap.add_argument(
        "--apodized",
        action="store_true",
        help="PyMUST with Hann transmit apodization and receive f-number 1.5",
    )
    ap.add_argument("--out", type=Path, default=RESULTS / "pymust.json")
    args = ap.parse_args(argv)
    t_start = time.time()
    per_seed: dict[str, list] = {}
    for seed in range(args.seeds):
        res = run(
            seed,
            args.offsets,
            args.phases,
            lambda m: print(m, flush=True),
            args.density,
            matched=not args.default_beam,
            apodized=args.apodized,
        )
        for k, v in res.items():
            per_seed.setdefault(k, []).append((v / v[0]).tolist())
    mean = {k: np.mean(v, axis=0) for k, v in per_seed.items()}
    rel = np.abs(mean["vibalign"] - mean["pymust"]) / np.maximum(mean["pymust"], 1e-12)
    rel_t = np.abs(mean["vibalign_tissue"] - mean["pymust_tissue"]) / np.maximum(
        mean["pymust_tissue"], 1e-12
    )
    print(
        f"{'offset (mm)':>11} {'PyMUST':>8} {'vibalign':>9} {'rel diff':>9}   "
        f"tissue only: {'PyMUST':>7} {'vibalign':>9} {'rel diff':>9}"
    )
    for i, off in enumerate(args.offsets):
        print(
            f"{off:11.1f} {mean['pymust'][i]:8.3f} {mean['vibalign'][i]:9.3f} {rel[i]:9.1%}   "
            f"{'':13}{mean['pymust_tissue'][i]:7.3f} {mean['vibalign_tissue'][i]:9.3f} "
            f"{rel_t[i]:9.1%}"
        )
    ok = bool(np.all(rel <= 0.15))
    print(f"within 15 % at every offset: {ok}   ({time.time() - t_start:.0f} s)")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps(
            {
                "offsets_mm": list(args.offsets),
                "seeds": args.seeds,
                "phases": args.phases,
                "density_per_mm3": args.density,
                "vibalign_beam": "default" if args.default_beam else "matched to PyMUST",
                "pymust_apodized": args.apodized,
                "pymust": mean["pymust"].tolist(),
                "vibalign": mean["vibalign"].tolist(),
                "per_seed": per_seed,
                "pymust_tissue_only": mean["pymust_tissue"].tolist(),
                "vibalign_tissue_only": mean["vibalign_tissue"].tolist(),
                "relative_difference": rel.tolist(),
                "relative_difference_tissue_only": rel_t.tolist(),
                "within_15_percent": ok,
                "wall_s": time.time() - t_start,
            },
            indent=2,
        )
        + "\n"
    )
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
