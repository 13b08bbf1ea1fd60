"""Following a drifting needle plane: the same trials with and without the drift.

The reference calibration (``vibalign benchmark``'s reference world and measurement)
measures the drift of the plane from its sweeps (``fit_drift``); each trial then runs
twice from the same drawn world, once with that drift handed to the controller
(``RestoreConfig.drift_mm_per_s``, as ``calibrate(follow_drift=True)`` sets it) and once
with 0 (the default).  ``--axis translation`` draws the paper benchmark's translation
trials, ``--axis both`` the combined benchmark's.  SIMULATION.  Writes JSON (every
paired run) and prints a table::

    PYTHONPATH=src .venv/bin/python benchmarks/drift_follow.py --axis both \\
        --seeds 8282,9393 --preset realistic --metric tapered --region shaft --workers 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _reference(axis: str, preset: str, metric: str, region: str | None) -> dict:
    from vibalign.control import RestoreConfig, calibrate
    from vibalign.control._benchmark import _placement
    from vibalign.hardware._worlds import sim_world

    w = sim_world(seed=99_991, preset=preset, **_placement("inplane", 5.0, preset))
    base = RestoreConfig(axis=axis, metric=metric, region=region)
    if region is not None or axis == "both":
        base = base.replace(pixel_mm=float(w.sim.imaging.pixel_mm[1]))
    cal = calibrate(w.robot, w.source, w.vibrator, axis=axis, config=base, follow_drift=True)
    return {"config": cal.config.replace(e_max=None).to_dict(), "fit": dict(cal.fit)}


def run_pair(axis: str, spec: dict, config: dict) -> dict:
    """One drawn trial, with the calibrated drift and with none (top-level: pickled)."""
    from vibalign.control._benchmark import run_combined_trial, run_trial

    out = {"spec": spec}
    for arm, drift in (("follow", config["drift_mm_per_s"]), ("static", 0.0)):
        cfg = dict(config, drift_mm_per_s=drift)
        if axis == "both":
            row = run_combined_trial(spec, {"method": "combined", "configs": {"both": cfg}})
            out[arm] = {
                "mm": row["final_mm"],
                "deg": row["final_deg"],
                "positions": row["positions"],
            }
        else:
            row = run_trial(spec, cfg)
            out[arm] = {"mm": row["final_error"], "deg": None, "positions": row["positions"]}
    return out


def _summary(rows: list[dict], arm: str) -> dict:
    mm = np.array([r[arm]["mm"] for r in rows], float)
    out = {
        "mm_mean_abs": float(np.mean(np.abs(mm))),
        "mm_worst": float(np.max(np.abs(mm))),
        "mm_median_signed": float(np.median(mm)),
        "positions_mean": float(np.mean([r[arm]["positions"] for r in rows])),
    }
    if rows and rows[0][arm]["deg"] is not None:
        deg = np.abs([r[arm]["deg"] for r in rows])
        out.update(deg_mean_abs=float(deg.mean()), deg_worst=float(deg.max()))
    return out


def main() -> None:
    from vibalign._json import json_safe
    from vibalign.control._benchmark import combined_specs, trial_specs
    from vibalign.control._parallel import map_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axis", choices=("translation", "both"), default="both")
    ap.add_argument("--seeds", default="8282", help="comma-separated trial draws")
    ap.add_argument(
        "--trials", type=int, default=None,
        help="trials per draw (default: 10 for both, one protocol round for translation)",
    )  # fmt: skip
    ap.add_argument("--preset", default="realistic")
    ap.add_argument("--metric", default="tapered")
    ap.add_argument("--region", default="shaft", help="'shaft' or 'none' (the whole image)")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/drift_follow.json")
    a = ap.parse_args()
    region = None if a.region == "none" else a.region
    t0 = time.perf_counter()
    ref = _reference(a.axis, a.preset, a.metric, region)
    specs = []
    for seed in (int(s) for s in a.seeds.split(",")):
        if a.axis == "both":
            specs += combined_specs(a.trials or 10, seed=seed, preset=a.preset)
        else:
            specs += trial_specs(a.trials or 1, seed=seed, preset=a.preset, axes=("translation",))
    n = len(specs)
    rows = list(map_tasks(run_pair, [a.axis] * n, specs, [ref["config"]] * n, workers=a.workers))
    result = {
        "simulated": True,
        "axis": a.axis,
        "seeds": a.seeds,
        "preset": a.preset,
        "metric": a.metric,
        "region": region,
        "drift_measured": ref["fit"].get("drift"),
        "drift_sd": ref["fit"].get("drift_sd"),
        "drift_followed": ref["config"]["drift_mm_per_s"],
        "follow": _summary(rows, "follow"),
        "static": _summary(rows, "static"),
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(result), indent=1))
    print(
        f"SIMULATION, axis {a.axis}, preset {a.preset}, {a.metric}/{region or 'image'}, "
        f"seeds {a.seeds}, {n} trials; drift measured {result['drift_measured'] * 1000:+.2f} "
        f"+- {result['drift_sd'] * 1000:.2f} um/s, followed {result['drift_followed'] * 1000:+.2f}"
    )
    print(
        "| arm | translation mean / worst (mm) | median signed (mm) "
        "| rotation mean / worst (deg) | positions |"
    )
    print("|---|---|---|---|---|")
    for arm in ("follow", "static"):
        s = result[arm]
        rot = f"{s['deg_mean_abs']:.2f} / {s['deg_worst']:.2f}" if "deg_mean_abs" in s else "-"
        print(
            f"| {arm} | {s['mm_mean_abs']:.3f} / {s['mm_worst']:.3f} | "
            f"{s['mm_median_signed']:+.3f} | {rot} | {s['positions_mean']:.1f} |"
        )
    print(f"wrote {out} ({result['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
