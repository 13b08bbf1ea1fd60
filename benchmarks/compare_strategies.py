"""Strategies side by side on the same trials: one markdown row per benchmark JSON.

    python benchmarks/compare_strategies.py benchmarks/results/paper_*_seed7.json
    python benchmarks/compare_strategies.py --run --preset realistic --seed 7 --trials 1 \
        --strategies model,flank,paper          # run them first, one calibration for all

``--run`` does what ``vibalign benchmark paper --strategy S`` does for each strategy S
(the same reference calibration, which does not depend on the strategy, the same drawn
trials) but calibrates once, and writes ``paper_<strategy>_<preset>_<metric>_seed<seed>.json``
in the benchmark's own format into ``--out-dir``.

``--set [AXIS.]NAME=VALUE`` overrides a RestoreConfig field after the calibration (e.g.
``--set rotation.peak_tolerance=0.8``; an experiment, recorded in the JSON as
``overrides``) and ``--tag`` names such a run in the file name and the table.

Each JSON comes from ``vibalign benchmark paper`` (same ``--seed`` and ``--trials``, so
the same tissues, needles and offsets); the table gives, per axis, the mean / worst
final error, the mean positions (windows, the final check included), how the runs
ended, and the frames per window the calibration chose.  A second table gives, per
preset, axis and metric, what the reference calibration measured (width, floor
fraction, window-to-window CV) and the Cramer-Rao bound those imply for the peak
position with 6 windows on the peak (:func:`vibalign.control.center_sd_bound`): no
strategy can do better on those landscapes.  Simulation.
"""

from __future__ import annotations

import argparse
import json
from collections import Counter

from vibalign.control._benchmark import _stats
from vibalign.control._estimator import center_sd_bound

#: Windows on the peak for the bound (the start, the probe step and the final check of
#: a 9-window budget are not on it).
BOUND_WINDOWS = 6


def row(result: dict) -> str:
    tag = f" {result['tag']}" if result.get("tag") else ""
    cells = [
        f"`{result['strategy']}`{tag}",
        result.get("preset", "default"),
        result.get("metric", "paper"),
    ]
    for axis in ("translation", "rotation"):
        rows = [r for r in result["trials"] if r["axis"] == axis]
        if not rows:
            cells += ["", "", "", ""]
            continue
        s = _stats(rows)
        ends = Counter(r["status"] for r in rows)
        window = result["configs"][axis]["config"].get("window_frames", 60)
        cells += [
            f"{s['mean']:.3f} / {s['worst']:.3f}",
            f"{s['positions_mean']:.1f}",
            f"{window}",
            ", ".join(f"{k} {v}" for k, v in sorted(ends.items())),
        ]
    cells.append(f"{result['wall_s']:.0f}")
    return "| " + " | ".join(cells) + " |"


def bound_rows(results: list[dict]) -> list[str]:
    seen, out = set(), []
    for result in results:
        for axis, c in result["configs"].items():
            key = (result.get("preset", "default"), axis, result.get("metric", "paper"))
            if key in seen:
                continue
            seen.add(key)
            cfg, fit = c["config"], c["calibration"]["fit"]
            e_max = fit["floor"] + fit["amplitude"]
            ff = min(max(fit["floor"] / e_max, 0.0), 0.99)
            cv = max(float(cfg.get("repeat_cv", 0.0)), float(cfg.get("landscape_cv", 0.02)))
            sd = center_sd_bound(
                width=fit["width"], floor_fraction=ff, cv=cv, windows=BOUND_WINDOWS
            )
            out.append(
                f"| {key[0]} | {axis} | {key[2]} | {cfg.get('window_frames', 60)} | "
                f"{fit['width']:.2f} | {ff:.2f} | {100 * float(cfg.get('repeat_cv', 0)):.1f} % | "
                f"{sd:.3f} | {0.8 * sd:.3f} |"
            )
    return out


def overrides(pairs: list[str] | None, axis: str) -> dict:
    """``--set name=value`` (every axis) or ``--set axis.name=value`` as config fields.

    Values are JSON (``0.8``, ``[0.5, 1]``, ``null``); a bare word is a string.
    """
    out = {}
    for pair in pairs or []:
        name, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--set: use name=value, got {pair!r}")
        target, dot, field = name.rpartition(".")
        if dot and target != axis:
            continue
        try:
            out[field] = json.loads(value)
        except json.JSONDecodeError:
            out[field] = value
    return out


def run(a) -> list[str]:
    """Run the benchmark for each strategy on the same trials; returns the JSON paths."""
    import os
    import time
    from pathlib import Path

    from vibalign._json import json_safe
    from vibalign.control._benchmark import (
        PAPER_FIGURES,
        box_plot,
        reference_configs,
        run_trial,
        summarize,
        trial_specs,
    )
    from vibalign.control._parallel import map_tasks

    t0 = time.perf_counter()
    axes = tuple(a.axis) if a.axis else ("translation", "rotation")
    configs = reference_configs(preset=a.preset, axes=axes, metric=a.metric)
    cal_s = time.perf_counter() - t0
    specs = trial_specs(a.trials, seed=a.seed, preset=a.preset, axes=axes)
    paths = []
    for strategy in a.strategies.split(","):
        t1 = time.perf_counter()
        cfgs = {
            k: {**v, "config": {**v["config"], **overrides(a.set, k), "strategy": strategy}}
            for k, v in configs.items()
        }
        rows = list(
            map_tasks(
                run_trial, specs, [cfgs[s["axis"]]["config"] for s in specs], workers=a.workers
            )
        )
        result = {
            **summarize(rows, a.trials),
            "strategy": strategy,
            "tag": a.tag,
            "overrides": list(a.set or []),
            "metric": a.metric,
            "preset": a.preset,
            "geometry": "inplane",
            "paper": PAPER_FIGURES,
            "configs": cfgs,
            "trials": rows,
            "workers": a.workers,
            "scheduler": None,
            "cpu_count": os.cpu_count(),
            "seed": a.seed,
            "wall_s": cal_s + time.perf_counter() - t1,
        }
        tag = f"_{a.tag}" if a.tag else ""
        out = Path(a.out_dir) / f"paper_{strategy}{tag}_{a.preset}_{a.metric}_seed{a.seed}.json"
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(json_safe(result), indent=1), encoding="utf-8")
        box_plot(rows, out.with_suffix(".png"))
        print(f"wrote {out}", flush=True)
        paths.append(str(out))
    return paths


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("results", nargs="*")
    ap.add_argument("--run", action="store_true", help="run the strategies first")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--metric", default="paper")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trials", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--strategies", default="model,flank,paper")
    ap.add_argument("--axis", action="append", default=None)
    ap.add_argument("--out-dir", default="benchmarks/results")
    ap.add_argument(
        "--set",
        action="append",
        default=None,
        metavar="[AXIS.]NAME=VALUE",
        help="override a RestoreConfig field after the calibration (experiments)",
    )
    ap.add_argument("--tag", default="", help="added to the JSON file names")
    a = ap.parse_args()
    paths = list(a.results) + (run(a) if a.run else [])
    results = []
    for path in paths:
        with open(path, encoding="utf-8") as f:
            results.append(json.load(f))
    print(
        "| strategy | preset | metric | translation mean / worst (mm) | positions | frames | ends "
        "| rotation mean / worst (deg) | positions | frames | ends | wall (s) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        print(row(r))
    print()
    print(
        "| preset | axis | metric | frames | calibrated width | floor fraction | window CV "
        f"| bound on sd(centre), {BOUND_WINDOWS} windows | implied mean error |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for line in bound_rows(results):
        print(line)


if __name__ == "__main__":
    main()
