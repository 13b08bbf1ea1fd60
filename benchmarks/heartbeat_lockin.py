"""Lock-in energy under a heartbeat-like motion, over several worlds (issue 14).

For each world (``small`` preset, seeds given), the mean lock-in E of a few 60-frame
windows with a heartbeat (default 0.2 mm, 1.2 Hz, axial) against the same world without
it, plain and with ``motion="displacement"``, at the aligned pose or ``--offset-mm`` from
the needle plane.
The heartbeat's phase is drawn from each world's seed.  Choose the method on some seeds
and report it on others.  Writes ``benchmarks/results/heartbeat_lockin.json`` and prints
a table.

    python benchmarks/heartbeat_lockin.py [--seeds 3 4 5 6 7 8] [--windows 4] [--offset-mm 0]
        [--amplitude-mm 0.2] [--hz 1.2] [--direction-deg 90] [--rows 96] [--frames 60]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from vibalign.energy import vibration_energy
from vibalign.sim import SimWorld

MOTIONS = (None, "displacement")


def mean_energies(seed: int, windows: int, frames: int = 60, **overrides) -> dict[str, float]:
    world = SimWorld.create(seed=seed, preset="small", **overrides)
    out: dict[str, list[float]] = {str(m): [] for m in MOTIONS}
    for _ in range(windows):
        batch = world.source.acquire(frames)
        ref = world.vibrator.readback(batch.timestamps[0] - 0.1)
        for motion in MOTIONS:
            est = vibration_energy(
                batch.frames, fs=batch.fs, timestamps=batch.timestamps, method="lockin",
                reference=ref, motion=motion,
            )  # fmt: skip
            out[str(motion)].append(est.energy)
    return {k: float(np.mean(v)) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[3, 4, 5, 6, 7, 8])
    ap.add_argument("--windows", type=int, default=4)
    ap.add_argument("--frames", type=int, default=60, help="frames per window (30 Hz)")
    ap.add_argument("--offset-mm", type=float, default=0.0)
    ap.add_argument("--amplitude-mm", type=float, default=0.2, help="heartbeat amplitude")
    ap.add_argument("--hz", type=float, default=1.2, help="heartbeat frequency")
    ap.add_argument("--direction-deg", type=float, default=90.0, help="90 = axial, 0 = lateral")
    ap.add_argument(
        "--rows", type=int, default=None,
        help="image rows over the same depth (the small preset has 96: 0.17 mm, more than "
        "the axial PSF's sigma of 0.12 mm; a finer grid shows what the splat's pixel grid "
        "adds to the change)",
    )  # fmt: skip
    ap.add_argument("--out", default="benchmarks/results/heartbeat_lockin.json")
    args = ap.parse_args()
    rows = []
    print(f"{'seed':>5} {'plain':>8} {'displacement':>13}   (change of lock-in E)")
    for seed in args.seeds:
        pose = {"offset_mm": args.offset_mm}
        if args.rows is not None:
            pose["shape"] = (args.rows, 96)
        still = mean_energies(seed, args.windows, args.frames, **pose)
        beat = mean_energies(
            seed,
            args.windows,
            args.frames,
            heartbeat_amplitude_mm=args.amplitude_mm,
            heartbeat_hz=args.hz,
            heartbeat_direction_deg=args.direction_deg,
            **pose,
        )
        row = {"seed": seed, **{f"change_{k}": beat[k] / still["None"] - 1 for k in beat}}
        rows.append(row)
        print(f"{seed:>5} {row['change_None']:>+8.3f} {row['change_displacement']:>+13.3f}")
    disp = [r["change_displacement"] for r in rows]
    plain = [r["change_None"] for r in rows]
    print(f"mean  {np.mean(plain):>+8.3f} {np.mean(disp):>+13.3f}   target |change| <= 0.05")
    inside = sum(abs(d) <= 0.05 for d in disp)
    print(f"displacement within 5 %: {inside} of {len(disp)} worlds")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({**vars(args), "out": str(args.out), "rows": rows}, indent=1))
    print(f"results: {out}")


if __name__ == "__main__":
    main()
