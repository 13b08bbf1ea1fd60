"""Where the needle's echo peaks, and what three echo windows make of it, over drawn worlds.

SIMULATION.  Each world is a trial of the paper benchmark's draw (``trial_specs``: the
same tissues, needles and entries as ``vibalign benchmark paper --seed S``), swept about
its needle plane along one axis (one 60-frame window per pose).  The echo
(:func:`vibalign.energy.needle_echo`, ``RestoreConfig.echo_half_width_mm``) is read in a
band about the shaft located in one window's heatmap and kept for the whole sweep, as
the controller does.  For each world it reports

* the peak of the echo (a Gaussian fit over the whole sweep): where a controller that
  found it exactly would end (the energy's own peak needs a sweep several of its widths
  wide: ``benchmarks/rotation_landscape.py --peaks``);
* the echo controller's three-window estimate (the vertex of the parabola through the
  echo at ``c - step``, ``c``, ``c + step``) for energy estimates ``c`` a little off the
  plane, its error, and the triples' span (max less min, grey levels);
* the echo level's window-to-window noise (second differences along the sweep).

Writes JSON and prints a table::

    PYTHONPATH=src python benchmarks/echo_landscape.py --axis rotation --seeds 31,32,33 \\
        --workers 2 [--preset realistic] [--geometry centred]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

#: Sweep half span (grid steps) and the grid step per axis (mm, deg).
HALF_STEPS = 12
GRID_STEP = {"translation": 0.05, "rotation": 0.25}


def _gauss_peak(x: np.ndarray, y: np.ndarray) -> float:
    from scipy.optimize import curve_fit

    def f(v, a, c, s, b):
        return b + a * np.exp(-((v - c) ** 2) / (2 * s * s))

    try:
        span = float(x[-1] - x[0])
        p, _ = curve_fit(f, x, y, p0=[np.ptp(y), x[np.argmax(y)], 0.3 * span, y.min()],
                         maxfev=20000)  # fmt: skip
    except RuntimeError:
        return float("nan")
    return float(p[1]) if x[0] <= p[1] <= x[-1] else float("nan")


def _vertex(x, y) -> float:
    c = np.polyfit(np.asarray(x) - x[1], y, 2)
    return float(x[1] - c[1] / (2 * c[0])) if c[0] < 0 else float("nan")


def sweep(spec: dict, axis: str, preset: str) -> dict:
    """One world's sweep (top-level: pickled to workers)."""
    from vibalign.control import RestoreConfig
    from vibalign.energy import bandpass_energy, locate_needle, needle_echo
    from vibalign.sim import SimWorld

    w = SimWorld.create(seed=spec["seed"], preset=preset, **spec["overrides"])
    cfg = RestoreConfig(axis=axis)
    half_px = cfg.echo_half_width_mm / float(w.imaging.pixel_mm[1])
    grid = np.arange(-HALF_STEPS, HALF_STEPS + 1) * GRID_STEP[axis]
    frames, heats = [], []
    for x in grid:
        w.misalign(
            **({"offset_mm": float(x)} if axis == "translation" else {"rotation_deg": float(x)})
        )
        b = w.source.acquire(60)
        heat = bandpass_energy(b.frames, fs=b.fs)
        frames.append(b.frames)
        heats.append(heat)
    line = locate_needle(heats[HALF_STEPS]).line_px  # the band from the aligned window
    echo = np.array([needle_echo(f, line, half_width_px=half_px).level for f in frames])
    contrast = [float(needle_echo(f, line, half_width_px=half_px).contrast) for f in frames[::6]]
    k = round(cfg.echo_step / GRID_STEP[axis])
    triples = []
    for off in (-3, 0, 3):  # the energy's estimate up to 3 grid steps off the plane
        i = HALF_STEPS + off
        idx = [i - k, i, i + k]
        if idx[0] < 0 or idx[2] >= grid.size:
            continue
        v = _vertex(grid[idx], echo[idx])
        triples.append({"centre": float(grid[i]), "vertex": v, "span": float(np.ptp(echo[idx]))})
    return {
        "id": spec["id"],
        "angle_deg": spec["overrides"]["insertion_angle_deg"],
        "echo_peak": _gauss_peak(grid, echo),
        "triples": triples,
        "echo_noise": float(np.std(echo[:-2] - 2 * echo[1:-1] + echo[2:]) / np.sqrt(6)),
        "contrast": contrast,
    }


def main() -> None:
    from vibalign.control._benchmark import trial_specs
    from vibalign.control._parallel import map_tasks

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--axis", choices=("translation", "rotation"), default="rotation")
    ap.add_argument("--seeds", default="31,32")
    ap.add_argument("--preset", default="default")
    ap.add_argument("--geometry", choices=("inplane", "centred"), default="inplane")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--out", default="benchmarks/results/echo_landscape.json")
    a = ap.parse_args()
    t0 = time.perf_counter()
    specs = []
    for seed in (int(s) for s in a.seeds.split(",")):
        for s in trial_specs(1, seed=seed, preset=a.preset, axes=(a.axis,), geometry=a.geometry):
            specs.append({**s, "id": f"{seed}:{s['id']}"})
    n = len(specs)
    rows = list(map_tasks(sweep, specs, [a.axis] * n, [a.preset] * n, workers=a.workers))
    unit = "mm" if a.axis == "translation" else "deg"

    def absmean(v):
        v = np.abs(np.asarray(v, float))
        return float(np.nanmean(v)), float(np.nanmax(v)), int(np.isnan(v).sum())

    vert = [t["vertex"] for r in rows for t in r["triples"]]
    spans = [t["span"] for r in rows for t in r["triples"]]
    summary = {
        "echo_peak": absmean([r["echo_peak"] for r in rows]),
        "three_window_vertex": absmean(vert),
        "span_percentiles_0_2_10_50": [float(v) for v in np.percentile(spans, [0, 2, 10, 50])],
        "echo_noise_percentiles_10_50_90": [
            float(v) for v in np.percentile([r["echo_noise"] for r in rows], [10, 50, 90])
        ],
    }
    result = {"simulated": True, "axis": a.axis, "seeds": a.seeds, "preset": a.preset,
              "geometry": a.geometry, "summary": summary, "rows": rows,
              "wall_s": time.perf_counter() - t0}  # fmt: skip
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1))
    print(f"SIMULATION, {a.axis}, preset {a.preset}, geometry {a.geometry}, seeds {a.seeds}, "
          f"{n} worlds ({result['wall_s']:.0f} s)")  # fmt: skip
    print(f"| distance from the plane ({unit}) | mean abs | worst | not found |")
    print("|---|---|---|---|")
    for name, key in (("the echo's own peak", "echo_peak"),
                      ("the echo's three-window vertex", "three_window_vertex")):  # fmt: skip
        m, worst, nan = summary[key]
        print(f"| {name} | {m:.3f} | {worst:.3f} | {nan} |")
    sp, nz = summary["span_percentiles_0_2_10_50"], summary["echo_noise_percentiles_10_50_90"]
    print(f"three-window span (grey levels), percentiles 0/2/10/50: "
          f"{' / '.join(f'{v:.2f}' for v in sp)}")  # fmt: skip
    print(f"echo level noise (grey levels), percentiles 10/50/90: "
          f"{' / '.join(f'{v:.3f}' for v in nz)}; wrote {out}")  # fmt: skip


if __name__ == "__main__":
    main()
