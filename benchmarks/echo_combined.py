"""The needle's echo turning about the imaged shaft's middle, on the combined draw.

SIMULATION.  For axis "both" a rotation stage of the echo would turn the probe about the
middle of the imaged shaft (the point where the plane crosses the needle stays put), so
only the shaft's ends move.  Each world of ``combined_specs(trials, seed)`` is swept at
its aligned translation over -6..6 deg about that middle (one 60-frame window per 0.5
deg), and the echo read in a band fixed from the aligned window's located line: over
the whole band (as the one-axis echo does) and over its two end quarters (the longest
lever arm).  Reports where each peaks (a Gaussian fit over the sweep) and its span.
It measured whether a combined echo stage could work, before axis "both" had one (the
controller's stage: docs/algorithm.md, "The needle's echo, axis both").

    PYTHONPATH=src python benchmarks/echo_combined.py --seed 404 --trials 10 --workers 2
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
from _echo_sweep import aligned_shaft, gaussian_peak

GRID = np.arange(-12, 13) * 0.5  # deg about the shaft's middle


def sweep(spec: dict) -> dict:
    """One world (top-level: pickled to workers)."""
    from vibalign.energy import needle_echo

    w, line, half, mid_mm = aligned_shaft(spec)
    (c0, r0), (c1, r1) = line
    length = math.hypot(c1 - c0, r1 - r0)
    dc, dr = (c1 - c0) / length, (r1 - r0) / length
    q = 0.25 * length
    ends = [((c0, r0), (c0 + q * dc, r0 + q * dr)), ((c1 - q * dc, r1 - q * dr), (c1, r1))]
    whole, outer = [], []
    for th in GRID:
        w.misalign(offset_mm=-mid_mm * math.sin(math.radians(th)), rotation_deg=float(th))
        f = w.source.acquire(60).frames
        whole.append(needle_echo(f, line, half_width_px=half).level)
        outer.append(float(np.mean([needle_echo(f, e, half_width_px=half).level for e in ends])))
    whole, outer = np.array(whole), np.array(outer)
    return {
        "id": spec["id"],
        "angle_deg": spec["overrides"]["insertion_angle_deg"],
        "shaft_middle_mm": mid_mm,
        "whole_peak_deg": gaussian_peak(whole, GRID),
        "ends_peak_deg": gaussian_peak(outer, GRID),
        "whole_span": float(np.ptp(whole)),
        "ends_span": float(np.ptp(outer)),
        "grid_deg": GRID.tolist(),
        "whole": whole.tolist(),
        "ends": outer.tolist(),
    }


def main() -> None:
    from vibalign.control._benchmark import combined_specs
    from vibalign.control._parallel import map_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=404)
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/echo_combined.json")
    a = ap.parse_args()
    t0 = time.perf_counter()
    specs = combined_specs(a.trials, seed=a.seed, preset=a.preset)
    rows = list(map_tasks(sweep, specs, workers=a.workers))
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {"simulated": True, "seed": a.seed, "preset": a.preset, "rows": rows,
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    out.write_text(json.dumps(result, indent=1))
    print(
        f"SIMULATION, combined draw {a.seed}, preset {a.preset}, {len(rows)} worlds "
        f"({result['wall_s']:.0f} s): the echo's peak, turning about the shaft's middle"
    )
    print("| needle (deg) | whole band: peak (deg) / span | end quarters: peak / span |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r['angle_deg']:.1f} | {r['whole_peak_deg']:+.3f} / {r['whole_span']:.1f} | "
              f"{r['ends_peak_deg']:+.3f} / {r['ends_span']:.1f} |")  # fmt: skip
    for key in ("whole_peak_deg", "ends_peak_deg"):
        v = np.abs([r[key] for r in rows])
        print(f"{key}: mean abs {np.nanmean(v):.3f}, worst {np.nanmax(v):.3f}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
