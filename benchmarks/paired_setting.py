"""One setting against the default on the same trials, paired run by run.

The reference calibration (``vibalign benchmark``'s reference world and measurement) is
measured once; each drawn trial then runs twice from the same world, with the
calibrated configuration (``default``) and with ``--set NAME=VALUE`` over it
(``variant``; JSON values, e.g. ``--set prefer_line=false``).  ``--axis translation`` or
``rotation`` draws the paper benchmark's trials of that axis, ``--axis both`` the
combined benchmark's.  ``--follow-drift`` calibrates with ``follow_drift=True``, so
``--set drift_mm_per_s=0`` compares following the measured drift with not.
SIMULATION.  Writes JSON (every pair) and prints a table::

    PYTHONPATH=src .venv/bin/python benchmarks/paired_setting.py --axis translation \\
        --seeds 9191,7373 --set prefer_line=false --workers 2
    PYTHONPATH=src .venv/bin/python benchmarks/paired_setting.py --axis both \\
        --seeds 8282,9393 --follow-drift --set drift_mm_per_s=0 --workers 2
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def _reference(
    axis: str,
    preset: str,
    metric: str,
    region: str | None,
    follow_drift: bool = False,
    sim: dict | None = None,
) -> dict:
    from vibalign.control import RestoreConfig, calibrate
    from vibalign.control._benchmark import _placement
    from vibalign.hardware._worlds import sim_world

    place = {**_placement("inplane", 5.0, preset), **(sim or {})}
    w = sim_world(seed=99_991, preset=preset, **place)
    base = RestoreConfig(axis=axis, metric=metric, region=region)
    if region is not None or axis == "both":
        base = base.replace(pixel_mm=float(w.sim.imaging.pixel_mm[1]))
    cal = calibrate(
        w.robot, w.source, w.vibrator, axis=axis, config=base, follow_drift=follow_drift
    )
    return {"config": cal.config.replace(e_max=None).to_dict(), "fit": dict(cal.fit)}


def run_pair(axis: str, spec: dict, configs: dict) -> dict:
    """One drawn trial under both configurations (top-level: pickled to workers)."""
    from vibalign.control._benchmark import run_combined_trial, run_trial

    out = {"spec": spec}
    for arm, cfg in configs.items():
        if axis == "both":
            row = run_combined_trial(spec, {"method": "combined", "configs": {"both": cfg}})
            out[arm] = {"error": row["final_mm"], "deg": row["final_deg"]}
        else:
            row = run_trial(spec, cfg)
            out[arm] = {"error": row["final_error"], "deg": None}
        out[arm].update(positions=row["positions"], status=row.get("status", row.get("statuses")))
    return out


def _summary(rows: list[dict], arm: str) -> dict:
    err = np.array([r[arm]["error"] for r in rows], float)
    out = {
        "mean_abs": float(np.mean(np.abs(err))),
        "median_abs": float(np.median(np.abs(err))),
        "median_signed": float(np.median(err)),
        "worst": float(np.max(np.abs(err))),
        "positions_mean": float(np.mean([r[arm]["positions"] for r in rows])),
    }
    if rows and rows[0][arm]["deg"] is not None:
        deg = np.abs([r[arm]["deg"] for r in rows])
        out.update(deg_mean_abs=float(deg.mean()), deg_worst=float(deg.max()))
    return out


def _pairs(items: list[str]) -> dict:
    """``NAME=VALUE`` strings as a dict, each value read as JSON where it parses."""
    out = {}
    for item in items:
        name, _, value = item.partition("=")
        try:
            out[name.strip()] = json.loads(value)
        except json.JSONDecodeError:
            out[name.strip()] = value
    return out


def main() -> None:
    from vibalign._json import json_safe
    from vibalign.control._benchmark import combined_specs, trial_specs
    from vibalign.control._parallel import map_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axis", choices=("translation", "rotation", "both"), default="translation")
    ap.add_argument("--seeds", default="9191", help="comma-separated trial draws")
    ap.add_argument(
        "--trials", type=int, default=None,
        help="trials per draw (default: 10 for both, one protocol round otherwise)",
    )  # fmt: skip
    ap.add_argument("--preset", default="realistic")
    ap.add_argument("--metric", default="tapered")
    ap.add_argument("--region", default="shaft", help="'shaft' or 'none' (the whole image)")
    ap.add_argument("--set", action="append", required=True, metavar="NAME=VALUE")
    ap.add_argument("--follow-drift", action="store_true", help="calibrate with follow_drift=True")
    ap.add_argument(
        "--sim", action="append", default=[], metavar="NAME=VALUE",
        help="simulator setting over the preset, for the reference and every trial world "
        "(other nuisance levels, e.g. breathing_amplitude_mm=0.3)",
    )  # fmt: skip
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/paired_setting.json")
    a = ap.parse_args()
    region = None if a.region == "none" else a.region
    changes, sim = _pairs(a.set), _pairs(a.sim)
    t0 = time.perf_counter()
    cal = _reference(a.axis, a.preset, a.metric, region, a.follow_drift, sim)
    ref = cal["config"]
    configs = {"default": ref, "variant": {**ref, **changes}}
    specs = []
    for seed in (int(s) for s in a.seeds.split(",")):
        if a.axis == "both":
            specs += combined_specs(a.trials or 10, seed=seed, preset=a.preset)
        else:
            specs += trial_specs(a.trials or 1, seed=seed, preset=a.preset, axes=(a.axis,))
    for spec in specs:
        spec["overrides"] = {**spec["overrides"], **sim}
    n = len(specs)
    rows = list(map_tasks(run_pair, [a.axis] * n, specs, [configs] * n, workers=a.workers))
    result = {
        "simulated": True,
        "axis": a.axis,
        "seeds": a.seeds,
        "preset": a.preset,
        "metric": a.metric,
        "region": region,
        "variant": changes,
        "sim": sim,
        "calibration_fit": cal["fit"],
        "default_config": ref,
        "default": _summary(rows, "default"),
        "variant_summary": _summary(rows, "variant"),
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
    }
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(result), indent=1))
    unit = "deg" if a.axis == "rotation" else "mm"
    gaps = [abs(r["variant"]["error"]) - abs(r["default"]["error"]) for r in rows]
    better, worse = sum(g < 0 for g in gaps), sum(g > 0 for g in gaps)
    print(
        f"SIMULATION, axis {a.axis}, preset {a.preset}, {a.metric}/{region or 'image'}, "
        f"seeds {a.seeds}, {n} trials; variant {changes}; simulator {sim or 'as the preset'}"
    )
    if "drift" in cal["fit"]:
        print(
            f"calibration: drift {cal['fit']['drift'] * 1000:+.2f} +- "
            f"{cal['fit']['drift_sd'] * 1000:.2f} um/s, in the default arm "
            f"{ref['drift_mm_per_s'] * 1000:+.2f}"
        )
    print(
        f"| arm | mean / median / worst ({unit}) | median signed | "
        "rotation mean / worst (deg) | positions |"
    )
    print("|---|---|---|---|---|")
    for arm, s in (("default", result["default"]), ("variant", result["variant_summary"])):
        rot = f"{s['deg_mean_abs']:.2f} / {s['deg_worst']:.2f}" if "deg_mean_abs" in s else "-"
        print(
            f"| {arm} | {s['mean_abs']:.3f} / {s['median_abs']:.3f} / {s['worst']:.3f} | "
            f"{s['median_signed']:+.3f} | {rot} | {s['positions_mean']:.1f} |"
        )
    print(
        f"of {n} pairs: {n - better - worse} end the same, {better} closer with the variant, "
        f"{worse} with the default; wrote {out} ({result['wall_s']:.0f} s)"
    )


if __name__ == "__main__":
    main()
