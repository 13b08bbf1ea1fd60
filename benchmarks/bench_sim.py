"""Speed of the simulator: frames per second and the time of one 60-frame acquisition.

For each preset: the world's creation, a cold acquisition (new pose: scatterer selection,
shear field and the Chebyshev-node images are computed), and warm acquisitions at the
same pose (node interpolation, noise, log compression, 8-bit).  Wall-clock and process
CPU times (all threads: with ``VIBALIGN_SIM_KERNELS=numba`` a lone process renders on
every core, docs/scaling.md) are both reported; the machine's load average is recorded
because the CPU may be shared.  Writes ``benchmarks/results/sim.json``.

``--baseline-src DIR`` measures another version of the code side by side: each round
runs this benchmark once in a subprocess on ``DIR`` (e.g. ``/work/main/src``) and once
on this checkout's ``src``, alternately, and reports the medians over the rounds and
their ratios (the simulator's kernels follow ``VIBALIGN_SIM_KERNELS`` in both, and where
new poses are rendered ``VIBALIGN_SIM_DEVICE``: ``cuda`` for the GPU path).

    .venv/bin/python benchmarks/bench_sim.py [--reps 10]
    .venv/bin/python benchmarks/bench_sim.py --reps 5 --rounds 3 --baseline-src ../main/src
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from vibalign import ProbeMove
from vibalign.sim import SimWorld

RESULTS = Path(__file__).with_name("results")


def _timed(fn):
    w0, c0 = time.perf_counter(), time.process_time()
    out = fn()
    return out, time.perf_counter() - w0, time.process_time() - c0


def bench(preset: str, reps: int, frames: int = 60) -> dict:
    world, t_create, _ = _timed(lambda: SimWorld.create(seed=0, preset=preset))
    world.misalign(offset_mm=1.0)
    _, cold_wall, cold_cpu = _timed(lambda: world.source.acquire(frames))
    walls, cpus = [], []
    for _ in range(reps):
        _, w, c = _timed(lambda: world.source.acquire(frames))
        walls.append(w)
        cpus.append(c)
    # a closed-loop-like pattern: a small move to a new pose, then one acquisition
    moves, move_cpus = [], []
    for _ in range(min(reps, 5)):
        world.robot.move(ProbeMove.along("translation", -0.15))
        _, w, c = _timed(lambda: world.source.acquire(frames))
        moves.append(w)
        move_cpus.append(c)
    h, w = world.imaging.shape
    warm = float(np.median(walls))
    return {
        "preset": preset,
        "shape": [h, w],
        "field_of_view_mm": [
            world.imaging.depth_range_mm[1] - world.imaging.depth_range_mm[0],
            world.imaging.width_mm,
        ],
        "nodes": int(world.nodes()[0].shape[0]),
        "create_s": t_create,
        "acquisition_cold_s": cold_wall,
        "acquisition_cold_cpu_s": cold_cpu,
        "acquisition_warm_s": warm,
        "acquisition_warm_cpu_s": float(np.median(cpus)),
        "fps_warm": frames / warm,
        "fps_warm_cpu": frames / float(np.median(cpus)),
        "acquisition_after_move_s": float(np.median(moves)),
        "acquisition_after_move_cpu_s": float(np.median(move_cpus)),
        "frames": frames,
        "reps": reps,
    }


_SIDE_BY_SIDE = (
    ("create_s", "create s"),
    ("acquisition_after_move_s", "60 after move s"),
    ("acquisition_after_move_cpu_s", "(cpu s)"),
    ("acquisition_warm_s", "60 warm s"),
)


def _child(src: Path, reps: int) -> list[dict]:
    env = {**os.environ, "PYTHONPATH": str(src)}
    cmd = [sys.executable, __file__, "--reps", str(reps), "--child"]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def side_by_side(baseline: Path, reps: int, rounds: int) -> dict:
    """Alternate runs of the baseline source and this checkout's: medians and ratios."""
    here = Path(__file__).resolve().parents[1] / "src"
    runs: dict[str, list[list[dict]]] = {"baseline": [], "this": []}
    load_before = os.getloadavg()
    for _ in range(rounds):
        runs["baseline"].append(_child(baseline, reps))
        runs["this"].append(_child(here, reps))
    load_after = os.getloadavg()
    table = []
    for i, preset in enumerate(("default", "small")):
        row = {"preset": preset}
        for key, _label in _SIDE_BY_SIDE:
            b = float(np.median([r[i][key] for r in runs["baseline"]]))
            t = float(np.median([r[i][key] for r in runs["this"]]))
            row[key] = {"baseline": b, "this": t, "ratio": t / b}
        table.append(row)
    print(f"side by side, {rounds} rounds (medians), baseline {baseline} vs {here}")
    print(f"{'preset':>8} " + " ".join(f"{label:>24}" for _k, label in _SIDE_BY_SIDE))
    for row in table:
        cells = [
            f"{row[k]['baseline']:7.3f} -> {row[k]['this']:6.3f} {row[k]['ratio']:5.2f}x"
            for k, _l in _SIDE_BY_SIDE
        ]
        print(f"{row['preset']:>8} " + " ".join(f"{c:>24}" for c in cells))
    print(f"load average before/after: {load_before[0]:.2f} / {load_after[0]:.2f}")
    return {
        "side_by_side": table,
        "runs": runs,
        "baseline_src": str(baseline),
        "this_src": str(here),
        "kernels": os.environ.get("VIBALIGN_SIM_KERNELS", "numpy"),
        "device": os.environ.get("VIBALIGN_SIM_DEVICE", "cpu"),
        "load_average_before": load_before,
        "load_average_after": load_after,
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=10)
    ap.add_argument("--baseline-src", type=Path, default=None)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        print(json.dumps([bench(p, args.reps) for p in ("default", "small")]))
        return 0
    if args.baseline_src is not None:
        result = side_by_side(args.baseline_src.resolve(), args.reps, args.rounds)
        RESULTS.mkdir(parents=True, exist_ok=True)
        out = RESULTS / "sim-side-by-side.json"
        out.write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {out}")
        return 0
    load_before = os.getloadavg()
    rows = [bench(p, args.reps) for p in ("default", "small")]
    load_after = os.getloadavg()
    print(
        f"{'preset':>8} {'shape':>9} {'fps warm':>9} {'fps cpu':>8} {'60 warm s':>10} "
        f"{'60 cold s':>10} {'60 after move s':>16} {'(cpu s)':>8}"
    )
    for r in rows:
        print(
            f"{r['preset']:>8} {r['shape'][0]:>4}x{r['shape'][1]:<4} {r['fps_warm']:9.0f} "
            f"{r['fps_warm_cpu']:8.0f} {r['acquisition_warm_s']:10.3f} "
            f"{r['acquisition_cold_s']:10.3f} {r['acquisition_after_move_s']:16.3f} "
            f"{r['acquisition_after_move_cpu_s']:8.3f}"
        )
    print(f"load average before/after: {load_before[0]:.2f} / {load_after[0]:.2f}")
    req = rows[0]["fps_warm"]
    print(f"default 256x256: {req:.0f} fps (required >= 100, goal >= 300)")
    RESULTS.mkdir(parents=True, exist_ok=True)
    out = RESULTS / "sim.json"
    out.write_text(
        json.dumps(
            {
                "results": rows,
                "load_average_before": load_before,
                "load_average_after": load_after,
                "cpu_count": os.cpu_count(),
                "machine": platform.machine(),
                "python": platform.python_version(),
                "numpy": np.__version__,
                "kernels": os.environ.get("VIBALIGN_SIM_KERNELS", "numpy"),
                "device": os.environ.get("VIBALIGN_SIM_DEVICE", "cpu"),
            },
            indent=2,
        )
        + "\n"
    )
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
