"""How much the energy metric varies from window to window at a fixed pose (issue 14).

For each condition (motor frequency jitter 5 %, amplitude jitter 10 %, heartbeat-like motion
at 1.2 Hz of 0.2 mm, breathing at 0.25 Hz, electronic noise at -22 dB, all together, and a
clean baseline) a simulated world (preset "small") is imaged at the aligned pose and at a
1 mm offset, ``--windows`` windows of 60 frames each.  Per metric it reports

- ``cv``: standard deviation / mean of E over the windows at the aligned pose;
- ``slope_to_noise``: (mean E(0) - mean E(1 mm)) / std E(0), how many noise sigmas the
  metric drops over 1 mm;
- ``stderr_ratio``: the mean reported standard error over the observed std (1 = honest);
- ``heartbeat_change``: E with the heartbeat over E without it, same seed and pose.

Metrics: ``paper`` (bandpass_energy + energy_metric), ``inclusive`` (the band edges on
bins kept), ``tapered`` (the Hann-tapered band energy, edges kept), ``tracked``,
``lockin`` (motor readback), ``lockin_norm`` (lock-in with the amplitude normalisation,
its exponent calibrated from a readback amplitude sweep on a world of another seed;
``lockin_norm_default`` with the library's default ``AMPLITUDE_EXPONENT``,
``lockin_norm_p2`` with the small-motion exponent 2),
``tracked_nuis`` / ``lockin_nuis`` (``nuisance=True``), ``lockin_mc`` (``motion="rigid"``),
``lockin_disp`` (``motion="displacement"``), ``lockin_disp_norm`` (displacement and
normalisation) and ``all_in`` (lock-in with rigid compensation, nuisance regression and
normalisation).  Nothing the simulator alone knows enters the estimates: the frequency
comes from the frames, the phase and amplitude from the vibrator's readback.

Every window is rendered once and measured by all metrics; work the metrics share is done
once per window (the rigid compensation of ``lockin_mc``/``all_in`` is computed once and
passed as compensated frames with the inner region as ROI, which is what
``motion="rigid"`` does; a normalised E is the unnormalised one times the same scale).
``--cache DIR`` keeps the rendered windows as ``.npz`` so that a rerun only measures.

Writes ``benchmarks/results/metric_noise.json`` and prints a table.

    python benchmarks/bench_metric_noise.py [--windows 20] [--seed 7] [--cache DIR]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import time
import zlib
from pathlib import Path

import numpy as np

from vibalign.energy import (
    AMPLITUDE_EXPONENT,
    bandpass_energy,
    calibrate_amplitude_exponent,
    compensate_rigid_motion,
    energy_metric,
    vibration_energy,
)
from vibalign.sim import SimWorld
from vibalign.sim._config import PRESETS, REALISTIC_HEARTBEAT

CONDITIONS: dict[str, dict] = {
    "baseline": {},
    "freq_jitter_5pc": {"frequency_jitter": 0.05},
    "amp_jitter_10pc": {"amplitude_jitter": 0.10},
    "heartbeat_1.2Hz_0.2mm": {"heartbeat_amplitude_mm": 0.2, "heartbeat_hz": 1.2},
    "breathing_0.25Hz_0.3mm": {"breathing_amplitude_mm": 0.3, "breathing_hz": 0.25},
    "noise_-22dB": {"noise_db": -22.0},
}
CONDITIONS["all"] = {k: v for c in list(CONDITIONS.values()) for k, v in c.items()}
# the realistic preset's disturbances (its nuisances and electronic noise) on this scene
CONDITIONS["realistic_preset"] = {
    **PRESETS["realistic"]["nuisance"],
    "noise_db": PRESETS["realistic"]["imaging"]["noise_db"],
}
# ... without its heartbeat, and its heartbeat alone: which disturbance costs which metric
CONDITIONS["realistic_no_heartbeat"] = {
    **CONDITIONS["realistic_preset"],
    "heartbeat_amplitude_mm": 0.0,
}
CONDITIONS["realistic_heartbeat_only"] = dict(REALISTIC_HEARTBEAT)
METRICS = (
    "paper",
    "inclusive",
    "tapered",
    "tracked",
    "lockin",
    "lockin_norm",
    "lockin_norm_default",
    "lockin_norm_p2",
    "tracked_nuis",
    "lockin_nuis",
    "lockin_mc",
    "lockin_disp",
    "lockin_disp_norm",
    "all_in",
)
OFFSET_MM = 1.0
WINDOW = 60
SWEEP_DEG = (8.5, 10.0, 11.5)
NOMINAL_DEG = 10.0


def _estimates(f, fs, ts, ref, exponent: float) -> dict[str, tuple[float, float]]:
    """(E, stderr) per metric for one window; also the frequencies used."""
    common = {"fs": fs, "timestamps": ts}
    lock = {**common, "method": "lockin", "reference": ref}
    out: dict[str, tuple[float, float]] = {}
    paper = vibration_energy(f, method="paper", **common)  # E is energy_metric(bandpass)
    out["paper"] = (paper.energy, paper.stderr)
    out["inclusive"] = (energy_metric(bandpass_energy(f, fs=fs, inclusive=True)), math.nan)
    tapered = vibration_energy(f, method="tapered", **common)
    out["tapered"] = (tapered.energy, tapered.stderr)
    tracked = vibration_energy(f, **common)
    out["tracked"] = (tracked.energy, tracked.stderr)
    lk = vibration_energy(f, **lock)
    out["lockin"] = (lk.energy, lk.stderr)

    def scaled(est, p):
        s = (NOMINAL_DEG / est.amplitude_deg) ** p
        return (est.energy * s, est.stderr * s)

    out["lockin_norm"] = scaled(lk, exponent)
    out["lockin_norm_default"] = scaled(lk, AMPLITUDE_EXPONENT)
    out["lockin_norm_p2"] = scaled(lk, 2.0)
    e = vibration_energy(f, nuisance=True, **common)
    out["tracked_nuis"] = (e.energy, e.stderr)
    e = vibration_energy(f, nuisance=True, **lock)
    out["lockin_nuis"] = (e.energy, e.stderr)
    # motion="rigid" once: compensated frames, E over the rows/columns clear of the border
    comp, _shifts, border = compensate_rigid_motion(f)
    _t, h, w = f.shape
    border = min(border, (min(h, w) - 1) // 2)
    roi = (border, border, w - 2 * border, h - 2 * border) if border else None
    e = vibration_energy(comp, roi=roi, **lock)
    out["lockin_mc"] = (e.energy, e.stderr)
    e = vibration_energy(comp, roi=roi, nuisance=True, **lock)
    out["all_in"] = scaled(e, exponent)
    e = vibration_energy(f, motion="displacement", **lock)
    out["lockin_disp"] = (e.energy, e.stderr)
    out["lockin_disp_norm"] = scaled(e, exponent)
    out["_f"] = (tracked.f_vib_hz, lk.f_vib_hz)
    out["_knots"] = (float(e.extra.get("motion_knots", 1)), float(e.extra["motion_range_px"]))
    return out


def _render(overrides: dict, *, seed: int, offset_mm: float, n: int, cache: Path | None):
    """``n`` windows (frames, fs, timestamps, readback) at a pose, from the cache if there."""
    key = None
    if cache is not None:
        tag = json.dumps([overrides, seed, offset_mm, n, WINDOW], sort_keys=True)
        key = cache / f"win_{zlib.crc32(tag.encode()):08x}.npz"
        if key.exists():
            z = np.load(key)
            return [
                (z["frames"][i], float(z["fs"]), z["t"][i], (z[f"rt{i}"], z[f"ra{i}"]))
                for i in range(n)
            ]
    world = SimWorld.create(seed=seed, preset="small", offset_mm=offset_mm, **overrides)
    wins = []
    for _ in range(n):
        batch = world.source.acquire(WINDOW)
        ref = world.vibrator.readback(batch.timestamps[0] - 0.1)
        wins.append((batch.frames, batch.fs, batch.timestamps, ref))
    if key is not None:
        cache.mkdir(parents=True, exist_ok=True)
        arrays = {
            "frames": np.stack([w[0] for w in wins]),
            "fs": np.float64(wins[0][1]),
            "t": np.stack([w[2] for w in wins]),
        }
        for i, w in enumerate(wins):
            arrays[f"rt{i}"], arrays[f"ra{i}"] = w[3]
        np.savez(key, **arrays)
    return wins


def calibrate_exponent(*, seed: int, n: int, cache: Path | None) -> tuple[float, list]:
    """p of E ~ A^p from a readback amplitude sweep at the aligned pose (another seed)."""
    amps, energies = [], []
    for a in SWEEP_DEG:
        for f, fs, ts, ref in _render(
            {"amplitude_deg": a}, seed=seed, offset_mm=0.0, n=n, cache=cache
        ):
            e = vibration_energy(f, fs=fs, timestamps=ts, method="lockin", reference=ref)
            amps.append(e.amplitude_deg)
            energies.append(e.energy)
    return calibrate_amplitude_exponent(amps, energies), list(zip(amps, energies, strict=True))


def _summary(at0, at1) -> dict[str, dict[str, float]]:
    out = {}
    for m in METRICS:
        e0 = np.array([r[m][0] for r in at0])
        e1 = np.array([r[m][0] for r in at1])
        s0 = np.array([r[m][1] for r in at0])
        sd = float(np.std(e0, ddof=1))
        out[m] = {
            "mean_0mm": float(e0.mean()),
            "mean_1mm": float(e1.mean()),
            "cv": sd / float(e0.mean()),
            "slope_to_noise": float((e0.mean() - e1.mean()) / sd) if sd > 0 else math.inf,
            "stderr_ratio": float(s0.mean() / sd) if sd > 0 and np.isfinite(s0).all() else None,
        }
    f_tr = np.array([r["_f"][0] for r in at0])
    f_lk = np.array([r["_f"][1] for r in at0])
    out["_diagnostics"] = {
        # windows where the frames' frequency estimate is not the motor's (readback)
        "tracked_off_motor_fraction": float(np.mean(np.abs(f_tr - f_lk) > 0.1)),
        "tracked_f_hz": [float(v) for v in f_tr],
        "motor_f_hz": [float(v) for v in f_lk],
        "displacement_knots_mean": float(np.mean([r["_knots"][0] for r in at0])),
        "motion_range_px_mean": float(np.mean([r["_knots"][1] for r in at0])),
    }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--windows", type=int, default=20)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "results")
    ap.add_argument("--cache", type=Path, default=None, help="keep rendered windows here")
    ap.add_argument("--conditions", nargs="*", default=list(CONDITIONS), choices=list(CONDITIONS))
    args = ap.parse_args()
    t0 = time.time()
    exponent, sweep = calibrate_exponent(seed=args.seed + 1000, n=2, cache=args.cache)
    names = list(dict.fromkeys(["baseline", *args.conditions]))
    results, render_s, measure_s = {}, 0.0, 0.0
    for name in names:
        ov = CONDITIONS[name]
        rows = []
        for off in (0.0, OFFSET_MM):
            a = time.time()
            wins = _render(ov, seed=args.seed, offset_mm=off, n=args.windows, cache=args.cache)
            b = time.time()
            rows.append([_estimates(f, fs, ts, ref, exponent) for f, fs, ts, ref in wins])
            render_s += b - a
            measure_s += time.time() - b
        results[name] = _summary(*rows)
        print(f"  {name} done ({time.time() - t0:.0f} s)", flush=True)
    base = results["baseline"]
    heartbeat_change = None
    if "heartbeat_1.2Hz_0.2mm" in results:
        hb = results["heartbeat_1.2Hz_0.2mm"]
        heartbeat_change = {m: hb[m]["mean_0mm"] / base[m]["mean_0mm"] - 1.0 for m in METRICS}
    ratio_all = None
    if "all" in results:
        ratio_all = {
            m: results["all"][m]["slope_to_noise"] / results["all"]["paper"]["slope_to_noise"]
            for m in METRICS
        }
    targets = {}
    if "freq_jitter_5pc" in results:
        targets["freq_jitter_tracked_cv<=0.03"] = (
            results["freq_jitter_5pc"]["tracked"]["cv"] <= 0.03
        )
    if "amp_jitter_10pc" in results:
        for m in ("lockin_norm", "lockin_norm_default"):
            targets[f"amp_jitter_{m}_cv<=0.03"] = results["amp_jitter_10pc"][m]["cv"] <= 0.03
    if heartbeat_change:
        targets["heartbeat_lockin_change<=0.05"] = abs(heartbeat_change["lockin"]) <= 0.05
        targets["heartbeat_lockin_disp_change<=0.05"] = abs(heartbeat_change["lockin_disp"]) <= 0.05
    if ratio_all:
        for m in ("tracked", "tapered", "lockin_disp", "lockin_disp_norm"):
            targets[f"all_slope_to_noise>=3x_paper({m})"] = ratio_all[m] >= 3.0
    doc = {
        "benchmark": "metric_noise",
        "simulated": True,
        "preset": "small",
        "windows": args.windows,
        "seed": args.seed,
        "window_frames": WINDOW,
        "fs_hz": 30.0,
        "offset_mm": OFFSET_MM,
        "amplitude_exponent": exponent,
        "amplitude_exponent_default": AMPLITUDE_EXPONENT,
        "amplitude_sweep": {"seed": args.seed + 1000, "nominal_deg": SWEEP_DEG, "points": sweep},
        "conditions": {n: CONDITIONS[n] for n in names},
        "results": results,
        "heartbeat_change": heartbeat_change,
        "all_slope_to_noise_vs_paper": ratio_all,
        "targets_met": targets,
        "seconds": time.time() - t0,
        "seconds_render": render_s,
        "seconds_measure": measure_s,
        "machine": platform.platform(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "metric_noise.json").write_text(json.dumps(doc, indent=2) + "\n")
    print(f"amplitude exponent (readback sweep, seed {args.seed + 1000}): {exponent:.3f}")
    print("CV of E at 0 mm / slope-to-noise (E(0)-E(1mm))/sd / stderr ratio")
    for name, r in results.items():
        print(f"{name}:")
        for m in METRICS:
            q = r[m]
            ratio = "-" if q["stderr_ratio"] is None else f"{q['stderr_ratio']:.2f}"
            print(f"    {m:<18}{100 * q['cv']:>8.1f}% {q['slope_to_noise']:>8.2f} {ratio:>6}")
        d = r["_diagnostics"]
        print(
            f"    tracked off the motor in {100 * d['tracked_off_motor_fraction']:.0f} %"
            " of windows;"
            f" displacement knots {d['displacement_knots_mean']:.1f}"
            f" (motion {d['motion_range_px_mean']:.2f} px)"
        )
    if heartbeat_change:
        print(
            "heartbeat change of E:", {m: f"{100 * v:+.1f}%" for m, v in heartbeat_change.items()}
        )
    if ratio_all:
        print("all: slope-to-noise / paper's:", {m: f"{v:.2f}" for m, v in ratio_all.items()})
    print("targets:", targets)
    print(f"{doc['seconds']:.0f} s (render {render_s:.0f} s, measure {measure_s:.0f} s)")


if __name__ == "__main__":
    main()
