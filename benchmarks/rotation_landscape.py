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

writes ``benchmarks/results/rotation_landscape.json`` and prints a table.

``--peaks`` asks a different question: is the offset of the landscape's own peak from the
true plane systematic (the same sign and size across worlds, so that a calibration could
learn it) or random per world?  It sweeps -10..10 deg in 1-deg steps over the rotation
trials of the benchmark's own draws (``trial_specs(1, seed=S)`` for each ``--seeds`` S,
the same tissues, needles and depths as ``compare_strategies.py --run --seed S``), over
one needle in several tissues (the tissue alone) and one tissue under several needles
(the geometry alone), plus a sweep in the opposite order (anything that depends on the
time of the window), and fits the calibration's attenuation model (width held at
``--width``, the default preset's calibrated rotation width) to the windows within
``--fit-range`` of the plane.  With ``--compare`` benchmark JSONs of the same seeds it
also gives, per strategy, how closely each run's final error follows its world's peak.

    python benchmarks/rotation_landscape.py --peaks --seeds 31,32 --workers 2 \
        --compare /tmp/res/paper_flank_default_paper_seed31.json

writes ``benchmarks/results/rotation_peaks.json``.  Simulation only.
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


PEAK_THETAS = np.round(np.arange(-10.0, 10.0001, 1.0), 4)


def peak_sweep(job):
    """One world's rotation landscape over :data:`PEAK_THETAS`, in the given order."""
    from vibalign.energy import bandpass_energy, energy_metric
    from vibalign.sim import SimWorld

    group, seed, overrides, order = job
    w = SimWorld.create(seed=seed, **overrides)
    energies, trimmed = {}, {}
    for th in PEAK_THETAS if order > 0 else PEAK_THETAS[::-1]:
        w.misalign(rotation_deg=float(th))
        b = w.acquire(60)
        heat = bandpass_energy(b.frames, fs=b.fs)
        energies[float(th)] = energy_metric(heat)
        trimmed[float(th)] = energy_metric(heat, trim=0.01)
    return {
        "group": group,
        "seed": seed,
        "overrides": overrides,
        "order": order,
        "energies": [energies[float(th)] for th in PEAK_THETAS],
        "trimmed": [trimmed[float(th)] for th in PEAK_THETAS],
    }


def landscape_peak(
    energies, *, width: float, fit_range: float, width_prior_cv: float = 0.0
) -> float:
    """Centre of the attenuation model fitted to the windows within ``fit_range`` of the
    plane, each with a 2 % standard deviation (``width_prior_cv`` 0: width held)."""
    from vibalign.control._estimator import fit_peak

    e = np.asarray(energies, float)
    m = np.abs(PEAK_THETAS) <= fit_range
    fit = fit_peak(PEAK_THETAS[m], e[m], 0.02 * e[m], width=width, width_prior_cv=width_prior_cv)
    return math.nan if fit is None else float(fit.center)


def peaks_main(args) -> None:
    from vibalign.control._benchmark import trial_specs

    jobs = []
    for seed in (int(v) for v in args.seeds.split(",")):
        for spec in trial_specs(1, seed=seed, axes=("rotation",)):
            jobs.append((f"benchmark seed {seed}", spec["seed"], spec["overrides"], 1))
    needle = {"insertion_angle_deg": 50.0, "tip_depth_mm": 30.0, "entry_lateral_mm": -25.0}
    for k in range(0 if args.benchmark_only else args.tissues):
        jobs.append(("tissue alone", 700 + k, needle, 1))
    if not args.benchmark_only:
        for angle in (35.0, 45.0, 55.0, 65.0):
            for depth in (27.0, 33.0):
                geometry = {**needle, "insertion_angle_deg": angle, "tip_depth_mm": depth}
                jobs.append(("geometry alone", 701, geometry, 1))
        for k in range(2):
            jobs.append(("reverse order", 700 + k, needle, -1))
        jobs.append(("reference (seed 99991)", 99991, needle, 1))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers) as pool:
        rows = list(pool.map(peak_sweep, jobs))
    for r in rows:
        r["peak_deg"] = landscape_peak(r["energies"], width=args.width, fit_range=args.fit_range)
        # the trimmed mean (top 1 % of pixels left out) has its own, flatter landscape:
        # its width is fitted (weak prior around the E_avg width)
        r["trimmed_peak_deg"] = landscape_peak(
            r["trimmed"], width=args.width, fit_range=args.fit_range, width_prior_cv=0.5
        )
    summary = {}
    head = ("group", "metric", "n", "mean", "sd", "mean |c|", "worst |c|")
    print("{:<24} {:<8} {:>3} {:>7} {:>6} {:>8} {:>9}".format(*head))
    for group in dict.fromkeys(r["group"] for r in rows):
        for metric, key in (("E_avg", "peak_deg"), ("trimmed", "trimmed_peak_deg")):
            c = np.array([r[key] for r in rows if r["group"] == group])
            summary.setdefault(group, {})[metric] = s = {
                "n": int(c.size),
                "mean_deg": float(c.mean()),
                "sd_deg": float(c.std(ddof=1)) if c.size > 1 else 0.0,
                "mean_abs_deg": float(np.abs(c).mean()),
                "worst_abs_deg": float(np.abs(c).max()),
            }
            print(
                f"{group:<24} {metric:<8} {s['n']:>3} {s['mean_deg']:>+7.2f} {s['sd_deg']:>6.2f} "
                f"{s['mean_abs_deg']:>8.2f} {s['worst_abs_deg']:>9.2f}"
            )
    bench = [r for r in rows if r["group"].startswith("benchmark")]
    c = np.array([r["peak_deg"] for r in bench])
    corr = {}
    for name in ("insertion_angle_deg", "tip_depth_mm", "entry_lateral_mm"):
        v = np.array([r["overrides"][name] for r in bench], float)
        corr[name] = float(np.corrcoef(v, c)[0, 1])
    print("correlation of the benchmark worlds' peak with " + ", ".join(
        f"{k} {v:+.2f}" for k, v in corr.items()))  # fmt: skip
    forward = {r["seed"]: r["peak_deg"] for r in rows if r["group"] == "tissue alone"}
    reverse = [abs(r["peak_deg"] - forward[r["seed"]]) for r in rows if r["order"] < 0]
    if reverse:
        print(f"reverse order moves the peak by at most {max(reverse):.3f} deg")
    follow = {}
    peak_of = {r["seed"]: r["peak_deg"] for r in bench}
    for path in args.compare or []:
        res = json.loads(Path(path).read_text(encoding="utf-8"))
        pairs = [
            (t["final_error"], peak_of[t["seed"]])
            for t in res["trials"]
            if t["axis"] == "rotation" and t["seed"] in peak_of
        ]
        if len(pairs) < 3:
            continue
        err, pk = (np.array(v) for v in zip(*pairs, strict=True))
        name = res["strategy"] + (f" {res['tag']}" if res.get("tag") else "")
        follow[f"{name} seed {res.get('seed')}"] = f = {
            "n": len(pairs),
            "mean_abs_error_deg": float(np.abs(err).mean()),
            "mean_abs_peak_deg": float(np.abs(pk).mean()),
            "correlation": float(np.corrcoef(err, pk)[0, 1]),
            "mean_abs_error_from_peak_deg": float(np.abs(err - pk).mean()),
        }
        print(
            f"{name} (seed {res.get('seed')}, {f['n']} runs): final error "
            f"{f['mean_abs_error_deg']:.3f} deg mean, its worlds' own peaks "
            f"{f['mean_abs_peak_deg']:.3f}; correlation "
            f"{f['correlation']:+.2f}; |final - peak| {f['mean_abs_error_from_peak_deg']:.3f} deg"
        )
    out = Path(args.out if args.out != DEFAULT_OUT else PEAKS_OUT)
    out.parent.mkdir(parents=True, exist_ok=True)
    from vibalign._json import json_safe

    result = {
        "thetas_deg": PEAK_THETAS.tolist(),
        "width_deg": args.width,
        "fit_range_deg": args.fit_range,
        "summary": summary,
        "correlation": corr,
        "follow": follow,
        "rows": rows,
        "wall_s": time.perf_counter() - t0,
        "command": "python benchmarks/rotation_landscape.py --peaks "
        f"--seeds {args.seeds} --workers {args.workers} --width {args.width} "
        f"--fit-range {args.fit_range} --tissues {args.tissues}"
        + (" --benchmark-only" if args.benchmark_only else "")
        + "".join(f" --compare {p}" for p in args.compare or []),
    }
    out.write_text(json.dumps(json_safe(result), indent=1, allow_nan=False), encoding="utf-8")
    print(f"results: {out} ({result['wall_s']:.0f} s)")


DEFAULT_OUT = "benchmarks/results/rotation_landscape.json"
PEAKS_OUT = "benchmarks/results/rotation_peaks.json"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--worlds", type=int, default=6, help="worlds per placement")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default=DEFAULT_OUT)
    ap.add_argument("--peaks", action="store_true", help="where each world's peak lies")
    ap.add_argument("--seeds", default="31,32", help="--peaks: benchmark draws to sweep")
    ap.add_argument("--tissues", type=int, default=8, help="--peaks: tissues for one needle")
    ap.add_argument("--width", type=float, default=6.76, help="--peaks: model width (deg)")
    ap.add_argument("--fit-range", type=float, default=7.0, help="--peaks: fit within (deg)")
    ap.add_argument("--compare", action="append", help="--peaks: benchmark JSONs, same seeds")
    ap.add_argument(
        "--benchmark-only", action="store_true", help="--peaks: only the benchmark's worlds"
    )
    args = ap.parse_args()
    if args.peaks:
        peaks_main(args)
        return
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
