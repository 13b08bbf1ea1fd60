"""Axis "both" at several operating points, beside the sequential baseline, on the same trials.

Issue 11 asks for ">= 1.5x fewer positions than the sequential baseline, at equal or
better accuracy" next to absolute accuracy targets that need more windows.  This script
measures the trade-off side by side: the combined restoration with each of
``--variants`` (``NAME=JSON`` settings over the reference axis-"both" configuration,
e.g. ``budget9={"combined_positions": 9}``; ``default={}``) and the sequential
baseline (the single-axis default controller on translation, then on rotation), all on
the same drawn trials of ``vibalign benchmark combined`` (its trial draw, its reference
calibrations, its per-trial runner).  SIMULATION.  Writes
``benchmarks/results/combined_tradeoff.json`` and prints a table::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_combined_tradeoff.py \
        --trials 10 --seed 404 --workers 2 \
        --variants 'default={}' 'shaft={"shaft_tolerance": 0.25}' \
        'budget9={"combined_positions": 9}'
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from vibalign._json import json_safe
    from vibalign.control import RestoreConfig
    from vibalign.control._benchmark import (
        _combined_stats,
        combined_configs,
        combined_specs,
        run_combined_trial,
    )
    from vibalign.control._parallel import map_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--seed", type=int, default=404)
    ap.add_argument("--preset", default="default")
    ap.add_argument("--metric", default="paper", help="every window's metric (calibrations too)")
    ap.add_argument("--region", default=None, choices=[None, "shaft"], help="where E is averaged")
    ap.add_argument(
        "--variants",
        nargs="+",
        default=["default={}"],
        help="NAME=JSON: RestoreConfig settings over the axis-both reference",
    )
    ap.add_argument("--no-sequential", action="store_true", help="leave the baseline out")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/combined_tradeoff.json")
    a = ap.parse_args()
    variants = {}
    for v in a.variants:
        name, _, settings = v.partition("=")
        variants[name.strip()] = json.loads(settings or "{}")
    t0 = time.perf_counter()
    configs = {k: v["config"] for k, v in combined_configs(
        preset=a.preset, metric=a.metric, region=a.region).items()}  # fmt: skip
    specs = combined_specs(a.trials, seed=a.seed, preset=a.preset)
    jobs = []
    for name, settings in variants.items():
        both = RestoreConfig.from_dict(configs["both"]).replace(**settings).to_dict()
        jobs += [(s, {"method": "combined", "configs": {**configs, "both": both}}, name)
                 for s in specs]  # fmt: skip
    if not a.no_sequential:
        jobs += [(s, {"method": "sequential", "configs": configs}, "sequential") for s in specs]
    rows = list(map_tasks(run_combined_trial, [j[0] for j in jobs], [j[1] for j in jobs],
                          workers=a.workers))  # fmt: skip
    for row, job in zip(rows, jobs, strict=True):
        row["label"] = job[2]
    labels = list(dict.fromkeys(j[2] for j in jobs))
    summary = {lab: _combined_stats([r for r in rows if r["label"] == lab]) for lab in labels}
    for lab in labels:  # steep needles apart: their shaft is short, the ridge flat
        for name, keep in (("steep", True), ("shallow", False)):
            sel = [r for r in rows if r["label"] == lab
                   and (r["overrides"]["insertion_angle_deg"] >= 55) == keep]  # fmt: skip
            if sel:
                summary[lab][name] = _combined_stats(sel)
    result = {"summary": summary, "variants": variants, "seed": a.seed, "preset": a.preset,
              "metric": a.metric, "region": a.region, "simulated": True, "rows": rows,
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(json_safe(result), indent=1), encoding="utf-8")
    print(
        f"axis both at several operating points (SIMULATION, preset {a.preset}, seed {a.seed}, "
        f"metric {a.metric}, region {a.region})"
    )
    print(f"{'method':<12} {'mm mean/worst':>14} {'deg mean/worst':>15} positions  ratio")
    seq = summary.get("sequential")
    for lab in labels:
        s = summary[lab]
        t, r = s["translation"], s["rotation"]
        ratio = seq["positions_mean"] / s["positions_mean"] if seq else float("nan")
        print(f"{lab:<12} {t['mean_mm']:6.3f} {t['worst_mm']:6.3f}   {r['mean_deg']:6.2f} "
              f"{r['worst_deg']:6.2f}   {s['positions_mean']:6.1f}  {ratio:5.2f}")  # fmt: skip
    print(f"{np.round(result['wall_s'])} s; results: {out}")


if __name__ == "__main__":
    main()
