"""How the needle's echo couples the rotation to the translation, on the combined draw.

SIMULATION.  Axis "both"'s echo stage turns the probe about the middle of the imaged
shaft and takes the echo's peak as the rotation, which assumes that middle lies in the
plane.  Each world of ``combined_specs(trials, seed)`` is swept over -4..4 deg about that
middle (one 60-frame window per 0.5 deg) with the middle held ``d`` off the plane, for
several ``d``; the echo (:func:`vibalign.energy.needle_echo`, 95th percentile) is read in
the band of the aligned window's located line.  Reports, per ``d``, where the echo peaks
in rotation (a Gaussian fit over the sweep) and its highest level, and the slope of the
peak against ``d`` (deg per mm): how far a translation error at the middle moves the
echo stage's rotation.

    PYTHONPATH=src python benchmarks/echo_coupling.py --seed 5555 --trials 4 --workers 2
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from _echo_sweep import aligned_shaft, gaussian_peak

GRID = np.arange(-8, 9) * 0.5  # deg about the shaft's middle
OFFSETS = (-0.5, -0.25, 0.0, 0.25, 0.5)  # mm, the middle's distance from the plane


def sweep(spec: dict) -> dict:
    """One world (top-level: pickled to workers)."""
    from vibalign.energy import needle_echo

    w, line, half, mid_mm = aligned_shaft(spec)
    offsets, grid = spec["offsets_mm"], np.asarray(spec["grid_deg"])
    levels = []
    for d in offsets:
        row = []
        for th in grid:
            off = d - mid_mm * math.sin(math.radians(th))
            w.misalign(offset_mm=float(off), rotation_deg=float(th))
            row.append(needle_echo(w.source.acquire(60).frames, line, half_width_px=half).level)
        levels.append(row)
    levels = np.asarray(levels)
    peaks = np.array([gaussian_peak(r, grid) for r in levels])
    ok = np.isfinite(peaks)
    slope = float(np.polyfit(np.asarray(offsets)[ok], peaks[ok], 1)[0]) if ok.sum() >= 3 else None
    return {
        "id": spec["id"],
        "angle_deg": spec["overrides"]["insertion_angle_deg"],
        "shaft_middle_mm": mid_mm,
        "offsets_mm": list(offsets),
        "peak_deg": peaks.tolist(),
        "max_level": levels.max(axis=1).tolist(),
        "slope_deg_per_mm": slope,
        "grid_deg": grid.tolist(),
        "levels": levels.tolist(),
    }


def main() -> None:
    from vibalign.control._benchmark import combined_specs
    from vibalign.control._parallel import map_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=5555)
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--preset", default="default")
    ap.add_argument(
        "--offsets",
        default=",".join(map(str, OFFSETS)),
        help="the middle's distances from the plane (mm), comma-separated",
    )
    ap.add_argument("--step", type=float, default=0.5, help="rotation grid step (deg)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/echo_coupling.json")
    a = ap.parse_args()
    t0 = time.perf_counter()
    offsets = [float(v) for v in a.offsets.split(",")]
    n = round(4.0 / a.step)
    grid = (np.arange(-n, n + 1) * a.step).tolist()
    specs = [{**s, "offsets_mm": offsets, "grid_deg": grid}
             for s in combined_specs(a.trials, seed=a.seed, preset=a.preset)]  # fmt: skip
    rows = list(map_tasks(sweep, specs, workers=a.workers))
    result = {"simulated": True, "seed": a.seed, "preset": a.preset, "rows": rows,
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1), encoding="utf-8")
    print(
        f"SIMULATION, combined draw {a.seed}, preset {a.preset}, {len(rows)} worlds "
        f"({result['wall_s']:.0f} s): the echo's rotation peak (deg) with the shaft's "
        "middle d mm off the plane, and its highest level"
    )
    head = " | ".join(f"d {d:+.2f}" for d in offsets)
    print(f"| needle (deg) | {head} | slope (deg/mm) |")
    print("|---" * (len(offsets) + 2) + "|")
    for r in rows:
        cells = " | ".join(
            f"{p:+.2f} ({m:.1f})" for p, m in zip(r["peak_deg"], r["max_level"], strict=True)
        )
        slope = "-" if r["slope_deg_per_mm"] is None else f"{r['slope_deg_per_mm']:+.1f}"
        print(f"| {r['angle_deg']:.1f} | {cells} | {slope} |")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
