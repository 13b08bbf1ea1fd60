"""Where single-axis restorations go wrong: runs grouped by their first decision.

Reads the JSON of ``vibalign benchmark paper ... --json --out FILE`` and groups the runs
of one axis by the probe step's change of E (within or beyond the calibrated noise
threshold ``T * e_ref`` of the axis' reference calibration; rise or fall) and by whether
the step went towards the needle plane (from the simulator's truth).  Prints the mean and
worst final error per group and how many runs end beyond ``--beyond``.  SIMULATION only
(the truth is the simulator's).

    python benchmarks/first_step.py /tmp/rot.json --axis rotation --beyond 0.8

``--sweep SEED`` instead sweeps the rotation trials' worlds of ``trial_specs(1,
seed=SEED)`` (the first ``--worlds``) over fixed angles with the measurement of the
JSON's rotation configuration (one window per angle) and prints E, the locator's line
confidence and the located segment's length per angle: how far the landscape falls
beyond the protocol's offsets.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

SWEEP_DEG = (-20.0, -15.0, -12.5, -10.0, -7.5, -5.0, -2.5, 0.0)
SWEEP_DEG += tuple(-v for v in reversed(SWEEP_DEG[:-1]))


def groups(bench: dict, axis: str) -> dict[tuple[str, str, str], list[float]]:
    """Final absolute errors keyed by (within/beyond T, rise/fall, towards/away)."""
    cal = bench["configs"][axis]["calibration"]
    e_ref, t = float(cal["e_max"]), float(cal["threshold"])
    out: dict[tuple[str, str, str], list[float]] = {}
    for row in bench["trials"]:
        if row["axis"] != axis:
            continue
        tr = row["trace"]
        e, truth = tr["energies"], tr["truth"]
        if len(e) < 2:
            continue
        gain = (e[1] - e[0]) / e_ref
        key = (
            "within T" if abs(gain) < t else "beyond T",
            "rise" if gain >= 0 else "fall",
            "towards" if abs(truth[1]) < abs(truth[0]) else "away",
        )
        out.setdefault(key, []).append(float(row["abs_error"]))
    return out


def sweep(bench: dict, seed: int, worlds: int) -> list[dict]:
    from vibalign.control import RestoreConfig
    from vibalign.control._benchmark import trial_specs
    from vibalign.control._loop import measure_settings
    from vibalign.energy import locate_needle, measure
    from vibalign.hardware._worlds import sim_world

    cfg = RestoreConfig.from_dict(bench["configs"]["rotation"]["config"])
    preset = bench.get("preset", "default")
    settings = measure_settings(cfg)
    specs = trial_specs(1, seed=seed, preset=preset, axes=("rotation",))[:worlds]
    rows = []
    for spec in specs:
        w = sim_world(seed=spec["seed"], preset=preset, **spec["overrides"])
        px = float(w.sim.imaging.pixel_mm[1])
        for deg in SWEEP_DEG:
            w.sim.misalign(offset_mm=0.0, rotation_deg=deg)
            m = measure(w.source.acquire(cfg.window_frames), settings)
            (c0, r0), (c1, r1) = locate_needle(m.heatmap, pixel_mm=px).line_px
            rows.append(
                {
                    "world": spec["seed"],
                    "needle_deg": spec["overrides"]["insertion_angle_deg"],
                    "rotation_deg": deg,
                    "energy": float(m.energy),
                    "line_confidence": float(m.line_confidence),
                    "segment_mm": float(np.hypot(c1 - c0, r1 - r0)) * px,
                }
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bench", type=Path, help="JSON of vibalign benchmark paper --json --out")
    ap.add_argument("--axis", choices=("translation", "rotation"), default="rotation")
    ap.add_argument("--beyond", type=float, default=0.8, help="error counted as a miss")
    ap.add_argument("--sweep", type=int, default=None, metavar="SEED")
    ap.add_argument("--worlds", type=int, default=4)
    a = ap.parse_args()
    bench = json.loads(a.bench.read_text())
    if a.sweep is not None:
        rows = sweep(bench, a.sweep, a.worlds)
        print("SIMULATION")
        print("| world | needle (deg) | rotation (deg) | E | line confidence | segment (mm) |")
        for r in rows:
            print(
                f"| {r['world']} | {r['needle_deg']:.1f} | {r['rotation_deg']:+.1f} | "
                f"{r['energy']:.1f} | {r['line_confidence']:.2f} | {r['segment_mm']:.1f} |"
            )
        return
    found = groups(bench, a.axis)
    unit = "deg" if a.axis == "rotation" else "mm"
    print(f"SIMULATION, axis {a.axis}, {sum(map(len, found.values()))} runs")
    print(f"| probe step | runs | mean error ({unit}) | worst | beyond {a.beyond:g} |")
    print("|---|---|---|---|---|")
    for key in sorted(found):
        v = np.asarray(found[key])
        print(
            f"| {key[1]} {key[0]}, {key[2]} | {v.size} | {v.mean():.2f} | {v.max():.2f} | "
            f"{int((v > a.beyond).sum())} |"
        )


if __name__ == "__main__":
    main()
