"""How axis "both" runs end: the controller's last decision, and how far off each leaves.

SIMULATION.  Runs the combined restoration (the benchmark's reference calibration and
trial draw, ``vibalign benchmark combined``) and groups the runs by the note of the
decision that ended them ("to echo peak", "to estimate (flat echo)", "to estimate (noisy
echo)", "to best window (estimate unseen)", ...), with the rotation and translation
left in each group and the model's error where the echo stage began (the simulator's
truth at its first window; the controller never reads it).  It tells which part of the
stage the remaining error comes from.

    VIBALIGN_SIM_KERNELS=numba PYTHONPATH=src python benchmarks/combined_endings.py \\
        --seeds 6565,6767,6969,7171,7373,7575 --workers 2
"""

from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict
from pathlib import Path

import numpy as np


def run(spec: dict, config: dict) -> dict:
    """One trial (top-level: pickled to workers)."""
    from vibalign.control import RestoreConfig, restore
    from vibalign.hardware._worlds import sim_world

    w = sim_world(seed=spec["seed"], preset=spec["preset"], **spec["overrides"])
    w.sim.misalign(offset_mm=spec["offset_mm"], rotation_deg=spec["rotation_deg"])
    s = restore(w.robot, w.source, w.vibrator, RestoreConfig.from_dict(config),
                keep_frames=False, **w.restore_kwargs())  # fmt: skip
    acq = s.acquisitions
    decided = [a.note for a in acq if a.note.startswith("to ")]
    echo = [a for a in acq if a.state == "echo" and a.truth]
    truth = w.truth()
    return {
        "id": spec["id"],
        "seed": spec["seed"],
        "angle_deg": spec["overrides"]["insertion_angle_deg"],
        "ending": decided[-1] if decided else str(s.status),
        "status": str(s.status),
        "positions": len(s),
        "echo_windows": len(echo),
        "model_mm": echo[0].truth["offset_mm"] if echo else None,
        "model_deg": echo[0].truth["rotation_deg"] if echo else None,
        "final_mm": float(truth["offset_mm"]),
        "final_deg": float(truth["rotation_deg"]),
    }


def main() -> None:
    from vibalign.control import RestoreConfig
    from vibalign.control._benchmark import combined_configs, combined_specs
    from vibalign.control._parallel import map_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="6565", help="trial draws, comma-separated")
    ap.add_argument("--trials", type=int, default=10, help="trials per draw")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--metric", default="paper")
    ap.add_argument("--region", default=None, choices=[None, "shaft"])
    ap.add_argument("--set", default="{}", help="JSON: RestoreConfig settings over axis both's")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/combined_endings.json")
    a = ap.parse_args()
    t0 = time.perf_counter()
    configs = combined_configs(preset=a.preset, metric=a.metric, region=a.region)
    both = RestoreConfig.from_dict(configs["both"]["config"]).replace(**json.loads(a.set))
    specs = [s for seed in a.seeds.split(",")
             for s in combined_specs(a.trials, seed=int(seed), preset=a.preset)]  # fmt: skip
    rows = list(map_tasks(run, specs, [both.to_dict()] * len(specs), workers=a.workers))
    groups = defaultdict(list)
    for r in rows:
        groups[r["ending"]].append(r)
    summary = {}
    for ending, rs in sorted(groups.items(), key=lambda kv: -len(kv[1])):
        deg = np.abs([r["final_deg"] for r in rs])
        summary[ending] = {
            "runs": len(rs),
            "deg_mean": float(deg.mean()),
            "deg_worst": float(deg.max()),
            "mm_mean": float(np.mean(np.abs([r["final_mm"] for r in rs]))),
            "steep": sum(r["angle_deg"] >= 55 for r in rs),
        }
    result = {"simulated": True, "seeds": a.seeds, "preset": a.preset, "metric": a.metric,
              "region": a.region, "set": json.loads(a.set), "summary": summary, "rows": rows,
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1), encoding="utf-8")
    print(f"SIMULATION, axis both, preset {a.preset}, draws {a.seeds}: {len(rows)} runs "
          f"({result['wall_s']:.0f} s)")  # fmt: skip
    print("| ending | runs | deg mean / worst | mm mean | needles >= 55 deg |")
    print("|---|---|---|---|---|")
    for ending, v in summary.items():
        print(f"| {ending} | {v['runs']} | {v['deg_mean']:.2f} / {v['deg_worst']:.2f} | "
              f"{v['mm_mean']:.3f} | {v['steep']} |")  # fmt: skip
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
