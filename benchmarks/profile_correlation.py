"""How the shaft profile's bins err about the model, and how that error is correlated.

The combined controller (axis "both") fits each lateral bin of the shaft's energy profile
as ``f_k + a_k exp(-u^2 / (2 w^2))`` with ``u = d + x_k sin(theta)`` the bin's distance
from the needle plane.  This script measures the bins' relative residual about that model
(true centre, each bin's floor and amplitude and one width fitted per world) and its
correlation between two windows of the same bin as a function of their elevation
difference ``|u_i - u_j|``, separately for pairs of a translation sweep, of a rotation
sweep and across the two.  If the correlation depends on ``du`` alone, whatever pose
produced it, the residual is the tissue under the slab at that elevation (a landscape
bump), which is what ``RestoreConfig.profile_corr`` / ``profile_corr_mm`` model.

Worlds: ``vibalign benchmark combined``'s trial draw (``combined_specs(--trials,
seed=--seed)``), each swept at its aligned pose over translation -2.5..2.5 mm (0.125 mm
steps, rotation 0) and rotation -8..8 deg (0.5 deg steps, translation 0), one 60-frame
window per pose, the paper's heatmap (``--metric tapered``: the Hann-tapered one).
SIMULATION.

    python benchmarks/profile_correlation.py --seed 7 --trials 6 --workers 2

writes ``benchmarks/results/profile_correlation.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

TRANSLATIONS_MM = np.round(np.arange(-2.5, 2.5001, 0.125), 4)
ROTATIONS_DEG = np.round(np.arange(-8.0, 8.0001, 0.5), 4)
WIDTHS_MM = np.arange(0.5, 3.0, 0.05)  # the world's width is fitted on this grid
DU_EDGES_MM = (0.0, 0.05, 0.1, 0.15, 0.2, 0.3, 0.4, 0.6, 0.8, 1.0, 1.5, 2.0, 3.0)


def sweep(job: tuple[dict, str]) -> dict:
    """One world's shaft profiles over both sweeps."""
    from vibalign.control._combined import shaft_profile
    from vibalign.energy import bandpass_energy, tapered_band_energy
    from vibalign.sim import SimWorld

    spec, metric = job
    heatmap = tapered_band_energy if metric == "tapered" else bandpass_energy

    world = SimWorld.create(seed=spec["seed"], preset=spec["preset"], **spec["overrides"])
    pixel_mm = float(world.imaging.pixel_mm[1])
    windows = []
    for kind, values in (("translation", TRANSLATIONS_MM), ("rotation", ROTATIONS_DEG)):
        for v in values:
            d = float(v) if kind == "translation" else 0.0
            th = float(v) if kind == "rotation" else 0.0
            world.misalign(offset_mm=d, rotation_deg=th)
            batch = world.acquire(60)
            profile = shaft_profile(heatmap(batch.frames, fs=batch.fs), pixel_mm=pixel_mm)
            windows.append({"kind": kind, "offset_mm": d, "rotation_deg": th, "profile": profile})
    return {"spec": spec, "windows": windows}


def residuals(world: dict):
    """Elevations ``(N, K)``, relative residuals ``(N, K)`` (NaN: bin not seen) and the
    width fitted, with the true centre."""
    rows = [w for w in world["windows"] if w["profile"]]
    bins = sorted({x for w in rows for x, _ in w["profile"]})
    col = {x: j for j, x in enumerate(bins)}
    x = np.array(bins)
    e = np.full((len(rows), len(bins)), np.nan)
    u = np.zeros_like(e)
    for i, w in enumerate(rows):
        for xb, eb in w["profile"]:
            e[i, col[xb]] = eb
        u[i] = w["offset_mm"] + x * math.sin(math.radians(w["rotation_deg"]))
    best = None
    for width in WIDTHS_MM:
        g = np.exp(-(u**2) / (2 * width**2))
        rel = np.full_like(e, np.nan)
        for k in range(e.shape[1]):
            m = np.isfinite(e[:, k])
            if m.sum() < 8:
                continue
            a = np.column_stack([np.ones(m.sum()), g[m, k]]) / e[m, k][:, None]
            coef, *_ = np.linalg.lstsq(a, np.ones(m.sum()), rcond=None)  # relative LS
            model = a @ coef * e[m, k]
            rel[m, k] = (e[m, k] - model) / model
        cost = float(np.nansum(rel**2))
        if best is None or cost < best[0]:
            best = (cost, float(width), rel)
    kinds = np.array([w["kind"] for w in rows])
    return u, best[2], best[1], kinds


def correlations(worlds: list[dict]) -> dict:
    pairs: dict[str, list] = {"translation": [], "rotation": [], "across": []}
    per_world = []
    for world in worlds:
        u, rel, width, kinds = residuals(world)
        per_world.append(
            {
                "insertion_angle_deg": world["spec"]["overrides"]["insertion_angle_deg"],
                "width_mm": width,
                "relative_rms": float(np.sqrt(np.nanmean(rel**2))),
            }
        )
        for k in range(rel.shape[1]):
            seen = np.flatnonzero(np.isfinite(rel[:, k]))
            for ii, i in enumerate(seen):
                for j in seen[ii + 1 :]:
                    key = kinds[i] if kinds[i] == kinds[j] else "across"
                    pairs[key].append((abs(u[i, k] - u[j, k]), rel[i, k], rel[j, k]))
    table = {}
    for key, p in pairs.items():
        p = np.array(p)
        rows = []
        for lo, hi in itertools.pairwise(DU_EDGES_MM):
            s = p[(p[:, 0] >= lo) & (p[:, 0] < hi)] if len(p) else p
            if len(s) > 30:
                c = np.mean(s[:, 1] * s[:, 2]) / math.sqrt(
                    np.mean(s[:, 1] ** 2) * np.mean(s[:, 2] ** 2)
                )
                rows.append({"du_lo_mm": lo, "du_hi_mm": hi, "pairs": len(s), "corr": float(c)})
        table[key] = rows
    return {"worlds": per_world, "correlation": table}


def main() -> None:
    from vibalign.control._benchmark import combined_specs

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--trials", type=int, default=6)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--metric", default="paper", choices=["paper", "tapered"])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/profile_correlation.json")
    a = ap.parse_args()
    t0 = time.perf_counter()
    specs = combined_specs(a.trials, seed=a.seed, preset=a.preset)
    with ProcessPoolExecutor(a.workers) as pool:
        worlds = list(pool.map(sweep, [(s, a.metric) for s in specs]))
    result = {"seed": a.seed, "preset": a.preset, "metric": a.metric, "simulated": True,
              **correlations(worlds)}  # fmt: skip
    result["wall_s"] = time.perf_counter() - t0
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1), encoding="utf-8")
    print(f"shaft-profile residuals (SIMULATION, preset {a.preset}, metric {a.metric}, "
          f"seed {a.seed})")  # fmt: skip
    for w in result["worlds"]:
        print(f"  needle {w['insertion_angle_deg']:5.1f} deg: width {w['width_mm']:.2f} mm, "
              f"relative rms {w['relative_rms']:.3f}")  # fmt: skip
    kinds = list(result["correlation"])
    print("  du (mm)     " + "".join(f"{k:>13}" for k in kinds))
    for i, lo in enumerate(DU_EDGES_MM[:-1]):
        cells = []
        for k in kinds:
            row = [r for r in result["correlation"][k] if r["du_lo_mm"] == lo]
            cells.append(f"{row[0]['corr']:+13.2f}" if row else " " * 13)
        print(f"  {lo:4.2f}-{DU_EDGES_MM[i + 1]:4.2f}  " + "".join(cells))
    print(f"{result['wall_s']:.0f} s; results: {out}")


if __name__ == "__main__":
    main()
