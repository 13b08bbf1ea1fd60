"""How much tilt (a turn about the probe's lateral axis) the two-axis restoration tolerates.

The combined restoration (axis "both") moves the elevation offset and the rotation about
the vertical axis; a tilt turns the image plane about the probe's lateral axis, which
neither can undo: the deeper part of the image leaves the needle plane by
``depth * tan(tilt)``.  A straight shaft inclined in depth can still lie in a tilted
plane: along the shaft the tilt's elevation grows linearly with the lateral position, as
a turn about the vertical axis does, so a compensating rotation (about ``tan(insertion
angle) * tilt``) puts the whole shaft back in the plane; the rotation "error" then
measures that compensation, and what matters is how far the imaged shaft stays off the
plane.

For each tilt in ``--tilts`` the same ``--trials`` drawn trials of the combined benchmark
(``vibalign.control._benchmark.combined_specs``, default preset) start at their drawn
offset and rotation *and* the tilt; after the restoration, the simulator's truth gives
the rotation error, the largest distance of the imaged shaft from the image plane
(``needle_in_image()["max_elevation_mm"]``) and the needle's B-mode CNR.  Writes
``benchmarks/results/tilt.json`` and prints a table::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_tilt.py --trials 4 --workers 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def run_one(spec: dict, config: dict, tilt: float) -> dict:
    from vibalign.control import RestoreConfig, restore
    from vibalign.hardware._worlds import sim_world

    w = sim_world(seed=spec["seed"], preset=spec["preset"], **spec["overrides"])
    w.sim.misalign(offset_mm=spec["offset_mm"], rotation_deg=spec["rotation_deg"], tilt_deg=tilt)
    s = restore(w.robot, w.source, w.vibrator, RestoreConfig.from_dict(config),
                keep_frames=False, **w.restore_kwargs())  # fmt: skip
    truth = w.truth()
    seen = w.sim.needle_in_image()
    return {
        "id": spec["id"],
        "tilt_deg": tilt,
        "final_mm": truth["offset_mm"],
        "final_deg": truth["rotation_deg"],
        "final_tilt_deg": truth["tilt_deg"],
        "max_elevation_mm": seen["max_elevation_mm"],
        "cnr_after": float(w.sim.needle_cnr()),
        "positions": len(s),
        "status": str(s.status),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--tilts", default="0,1,2,3,5")
    ap.add_argument("--seed", type=int, default=303)
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/tilt.json")
    args = ap.parse_args()
    from vibalign.control._benchmark import combined_configs, combined_specs
    from vibalign.control._parallel import map_tasks

    t0 = time.perf_counter()
    config = combined_configs(preset="default")["both"]["config"]
    specs = combined_specs(args.trials, seed=args.seed, preset="default")
    tilts = [float(v) for v in args.tilts.split(",")]
    jobs = [(s, t) for t in tilts for s in specs]
    rows = list(
        map_tasks(run_one, [j[0] for j in jobs], [config] * len(jobs), [j[1] for j in jobs],
                  workers=args.workers)
    )  # fmt: skip
    table = []
    for t in tilts:
        rs = [r for r in rows if r["tilt_deg"] == t]
        table.append(
            {
                "tilt_deg": t,
                "trials": len(rs),
                "rotation_mean_deg": float(np.mean([abs(r["final_deg"]) for r in rs])),
                "rotation_worst_deg": float(np.max([abs(r["final_deg"]) for r in rs])),
                "max_elevation_mean_mm": float(np.mean([r["max_elevation_mm"] for r in rs])),
                "max_elevation_worst_mm": float(np.max([r["max_elevation_mm"] for r in rs])),
                "cnr_mean": float(np.mean([r["cnr_after"] for r in rs])),
                "positions_mean": float(np.mean([r["positions"] for r in rs])),
            }
        )
    out = {
        "simulated": True,
        "seed": args.seed,
        "table": table,
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1), encoding="utf-8")
    print("tilt | rotation mean/worst (deg) | shaft off plane mean/worst (mm) | CNR | positions")
    for r in table:
        print(
            f"{r['tilt_deg']:4.1f} | {r['rotation_mean_deg']:.2f} / {r['rotation_worst_deg']:.2f}"
            f" | {r['max_elevation_mean_mm']:.2f} / {r['max_elevation_worst_mm']:.2f} | "
            f"{r['cnr_mean']:.1f} | {r['positions_mean']:.1f}"
        )
    print(f"wrote {args.out} ({out['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
