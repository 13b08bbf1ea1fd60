"""Where is the peak of the simulated rotation landscape, and how flat is it?

For steep needles (55-65 deg) and two placements of the shaft -- ``inplane`` (skin entry
2-8 mm beyond the end of the array, as an in-plane insertion must) and ``centred`` (the
imaged shaft centred under the probe, which for such needles puts the entry under the
array) -- sweep the rotation over -5..5 deg in 0.25-deg steps, one 60-frame window per
angle, and fit the image-mean energy (a parabola in log E over the whole sweep): where is
its peak (against the true plane, 0), and how much does it fall at +-3 and +-5 deg?
Rotation turns the image plane about the probe's centre line, so the lever arm is the
lateral distance of the imaged shaft from it.  Two robust pixel statistics are fitted
alongside the paper's mean energy, to see whether a different metric would put the peak
closer to the true plane: the mean band amplitude ``sqrt(E)`` and the mean of the pixels
below the 99th percentile.

    python benchmarks/rotation_landscape.py --worlds 6 --workers 2

writes ``benchmarks/results/rotation_landscape.json`` and prints a table.  Simulation
only.
"""

from __future__ import annotations

import argparse
import json
import math
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

THETAS = np.round(np.arange(-5.0, 5.0001, 0.25), 4)
WIDTH_MM = 40.0  # default preset


def _log_parabola_peak(x, e):
    a, b, _ = np.polyfit(x, np.log(e), 2)
    return float(-b / (2 * a)) if a < 0 else math.nan


def sweep(job):
    from vibalign.energy import bandpass_energy, energy_metric
    from vibalign.sim import SimWorld

    k, placement, angle, depth, gap = job
    entry = -(0.5 * WIDTH_MM + gap) if placement == "inplane" else None
    w = SimWorld.create(
        seed=5000 + k, insertion_angle_deg=angle, tip_depth_mm=depth, entry_lateral_mm=entry
    )
    energies, variants = [], {"amplitude": [], "trimmed": []}
    for th in THETAS:
        w.misalign(rotation_deg=float(th))
        b = w.acquire(60)
        heat = bandpass_energy(b.frames, fs=b.fs)
        energies.append(energy_metric(heat))
        variants["amplitude"].append(float(np.sqrt(heat).mean()))
        variants["trimmed"].append(float(heat[heat <= np.quantile(heat, 0.99)].mean()))
    e = np.asarray(energies)
    i0 = int(np.argmin(np.abs(THETAS)))

    def fall(at: float, v=e) -> float:
        return float(1.0 - 0.5 * (v[THETAS == -at][0] + v[THETAS == at][0]) / v[i0])

    # lateral distance of the imaged shaft from the rotation axis (rms over the image)
    x_tip = float(w.needle.tip[0])
    z0 = float(w.imaging.depth_range_mm[0])
    x_top = x_tip - (depth - z0) / math.tan(math.radians(angle))
    xs = np.clip(np.linspace(x_top, x_tip, 200), -0.5 * WIDTH_MM, 0.5 * WIDTH_MM)
    return {
        "world": k,
        "placement": placement,
        "insertion_angle_deg": angle,
        "tip_depth_mm": depth,
        "entry_lateral_mm": entry,
        "lever_rms_mm": float(np.sqrt(np.mean(xs**2))),
        "peak_fit_deg": _log_parabola_peak(THETAS, e),
        "peak_argmax_deg": float(THETAS[int(np.argmax(e))]),
        "fall_at_3deg": fall(3.0),
        "fall_at_5deg": fall(5.0),
        "energies": e.tolist(),
        "variants": {
            name: {
                "peak_fit_deg": _log_parabola_peak(THETAS, np.asarray(v)),
                "fall_at_5deg": fall(5.0, np.asarray(v)),
                "values": v,
            }
            for name, v in variants.items()
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=6, help="worlds per placement")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default="benchmarks/results/rotation_landscape.json")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    draws = [
        (float(rng.uniform(55, 65)), float(rng.uniform(27, 33)), float(rng.uniform(2, 8)))
        for _ in range(args.worlds)
    ]
    # the same needles, tissues and depths in both placements
    jobs = [
        (k, placement, a, d, g)
        for k, (a, d, g) in enumerate(draws)
        for placement in ("inplane", "centred")
    ]
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(sweep, jobs))
    summary = {}
    print(f"{'placement':<9} {'angle':>6} {'lever rms':>9} {'fall 3 deg':>10} "
          f"{'fall 5 deg':>10} {'peak (fit)':>10} {'peak (argmax)':>13}")  # fmt: skip
    for r in rows:
        print(
            f"{r['placement']:<9} {r['insertion_angle_deg']:>6.1f} {r['lever_rms_mm']:>7.1f}mm "
            f"{100 * r['fall_at_3deg']:>9.1f}% {100 * r['fall_at_5deg']:>9.1f}% "
            f"{r['peak_fit_deg']:>+10.2f} {r['peak_argmax_deg']:>+13.2f}"
        )
    for placement in ("inplane", "centred"):
        sel = [r for r in rows if r["placement"] == placement]
        fit = np.abs([r["peak_fit_deg"] for r in sel])
        arg = np.abs([r["peak_argmax_deg"] for r in sel])
        summary[placement] = {
            "worlds": len(sel),
            "fall_at_3deg_mean": float(np.mean([r["fall_at_3deg"] for r in sel])),
            "fall_at_5deg_mean": float(np.mean([r["fall_at_5deg"] for r in sel])),
            "lever_rms_mm_mean": float(np.mean([r["lever_rms_mm"] for r in sel])),
            "peak_fit_abs_mean_deg": float(np.nanmean(fit)) if np.isfinite(fit).any() else None,
            "peak_fit_abs_worst_deg": float(np.nanmax(fit)) if np.isfinite(fit).any() else None,
            "peak_fit_not_concave": int(np.isnan(fit).sum()),
            "peak_argmax_abs_mean_deg": float(arg.mean()),
            "peak_argmax_abs_worst_deg": float(arg.max()),
        }
        for name in ("amplitude", "trimmed"):
            vf = np.abs([r["variants"][name]["peak_fit_deg"] for r in sel])
            summary[placement][name] = {
                "peak_fit_abs_mean_deg": float(np.nanmean(vf)) if np.isfinite(vf).any() else None,
                "peak_fit_abs_worst_deg": float(np.nanmax(vf)) if np.isfinite(vf).any() else None,
                "fall_at_5deg_mean": float(
                    np.mean([r["variants"][name]["fall_at_5deg"] for r in sel])
                ),
            }
        s = summary[placement]
        fit_txt = (
            f"{s['peak_fit_abs_mean_deg']:.2f} deg (worst {s['peak_fit_abs_worst_deg']:.2f})"
            if s["peak_fit_abs_mean_deg"] is not None
            else "n/a"
        )
        print(
            f"{placement}: falls {100 * s['fall_at_3deg_mean']:.1f} % at +-3 deg, "
            f"{100 * s['fall_at_5deg_mean']:.1f} % at +-5 deg; |peak| "
            f"fit {fit_txt}, {s['peak_fit_not_concave']} not concave; argmax "
            f"{s['peak_argmax_abs_mean_deg']:.2f} deg (worst {s['peak_argmax_abs_worst_deg']:.2f})"
        )
        for name in ("amplitude", "trimmed"):
            v = s[name]
            if v["peak_fit_abs_mean_deg"] is not None:
                print(
                    f"  {name}: |peak| fit {v['peak_fit_abs_mean_deg']:.2f} deg (worst "
                    f"{v['peak_fit_abs_worst_deg']:.2f}), falls {100 * v['fall_at_5deg_mean']:.1f} "
                    "% at +-5 deg"
                )
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    result = {
        "thetas_deg": THETAS.tolist(),
        "summary": summary,
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
        "command": "python benchmarks/rotation_landscape.py "
        f"--worlds {args.worlds} --workers {args.workers} --seed {args.seed}",
    }
    from vibalign._json import json_safe

    out.write_text(json.dumps(json_safe(result), indent=1, allow_nan=False), encoding="utf-8")
    print(f"results: {out} ({result['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
