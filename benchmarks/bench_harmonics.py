"""Do the vibration's harmonics help the tracked metric?  (issue 14: "fit harmonics if
measurement shows they help").

On the windows of ``bench_metric_noise.py`` (same conditions, seed and offsets; pass its
``--cache`` to reuse rendered windows) it compares, per condition, the CV of E at 0 mm and
the slope-to-noise (E(0) - E(1 mm)) / std E(0) of

- ``tracked``: the shipped metric (fundamental at the frequency estimated from the frames);
- ``h2_nuisance``: the fundamental's energy with the 2nd harmonic fitted jointly;
- ``h1+h2``: the energy of the fundamental plus the 2nd harmonic.

Writes ``benchmarks/results/harmonics.json`` and prints a table.

    python benchmarks/bench_harmonics.py [--windows 20] [--seed 7] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bench_metric_noise as noise

from vibalign.energy import vibration_energy

VARIANTS = ("tracked", "h2_nuisance", "h1+h2")


def _energies(frames, fs, ts) -> tuple[float, float, float]:
    est = vibration_energy(frames, fs=fs, timestamps=ts)
    w = 2 * np.pi * est.f_vib_hz
    tr = ts - ts[0]
    rows = np.stack(
        [np.ones_like(tr), np.sin(w * tr), np.cos(w * tr), np.sin(2 * w * tr), np.cos(2 * w * tr)]
    )
    x = frames.reshape(len(ts), -1).astype(np.float64)
    coef = np.linalg.pinv(rows.T) @ x
    e1 = float(np.mean(np.sum((rows[1:3].T @ coef[1:3]) ** 2, axis=0)))
    e2 = float(np.mean(np.sum((rows[3:5].T @ coef[3:5]) ** 2, axis=0)))
    return est.energy, e1, e1 + e2


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--cache", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    args = ap.parse_args()
    t0 = time.time()
    results = {}
    for name, ov in noise.CONDITIONS.items():
        per_offset = []
        for off in (0.0, noise.OFFSET_MM):
            wins = noise._render(
                ov, seed=args.seed, offset_mm=off, n=args.windows, cache=args.cache
            )
            per_offset.append(np.array([_energies(f, fs, ts) for f, fs, ts, _ in wins]))
        a0, a1 = per_offset
        results[name] = {}
        for j, v in enumerate(VARIANTS):
            sd = float(a0[:, j].std(ddof=1))
            results[name][v] = {
                "cv": sd / float(a0[:, j].mean()),
                "slope_to_noise": float((a0[:, j].mean() - a1[:, j].mean()) / sd),
            }
        cells = "  ".join(
            f"{v} {100 * results[name][v]['cv']:5.1f}% {results[name][v]['slope_to_noise']:7.2f}"
            for v in VARIANTS
        )
        print(f"{name:<24}{cells}", flush=True)
    doc = {
        "benchmark": "harmonics",
        "simulated": True,
        "windows": args.windows,
        "seed": args.seed,
        "results": results,
        "seconds": time.time() - t0,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "harmonics.json").write_text(json.dumps(doc, indent=2) + "\n")


if __name__ == "__main__":
    main()
