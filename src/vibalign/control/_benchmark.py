"""The paper's restoration protocol in simulation (``vibalign benchmark paper``).

Translations 1.0 ... 3.0 mm and rotations 2.5 ... 12.5 deg, both signs, N trials each
over different tissue seeds, insertion angles and tip depths; final error, positions
visited, frames, time and needle visibility (CNR > 3) after restoration.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import InputError
from .._json import json_safe
from .._types import Axis
from ._config import RestoreConfig
from ._parallel import TaskPool, check_scheduler, map_tasks, task_pool
from ._results import TrialResult

__all__ = [
    "GEOMETRIES",
    "PAPER_FIGURES",
    "ROTATIONS_DEG",
    "TRANSLATIONS_MM",
    "box_plot",
    "combined_specs",
    "format_table",
    "run_combined_benchmark",
    "run_paper_benchmark",
    "run_trial",
    "summarize",
    "trial_specs",
]

TRANSLATIONS_MM = (1.0, 1.5, 2.0, 2.5, 3.0)
ROTATIONS_DEG = (2.5, 5.0, 7.5, 10.0, 12.5)
#: The paper's measured figures (porcine tissue, section IV / V).
PAPER_FIGURES = {
    "translation": {"mean": 0.41, "std": 0.27, "worst": 1.13, "unit": "mm"},
    "rotation": {"mean": 0.51, "std": 0.19, "worst": 0.91, "unit": "deg"},
}
#: Needle placements the protocol can draw (see :func:`trial_specs`).
GEOMETRIES = ("inplane", "centred")
#: Skin entry this far beyond the end of the array (in-plane insertion), drawn per trial.
ENTRY_GAP_MM = (2.0, 8.0)


def _placement(geometry: str, gap_mm: float, preset: str) -> dict[str, float | None]:
    """Simulator overrides that place the needle for ``geometry``."""
    if geometry == "centred":
        return {"entry_lateral_mm": None}
    from ..sim._config import PRESETS, ImagingConfig

    width = float(PRESETS[preset]["imaging"].get("width_mm", ImagingConfig().width_mm))
    return {"entry_lateral_mm": round(-(0.5 * width + gap_mm), 2)}


def _check_geometry(geometry: str) -> None:
    if geometry not in GEOMETRIES:
        raise InputError(f"geometry: expected one of {', '.join(GEOMETRIES)}, got {geometry!r}")


def trial_specs(
    trials: int,
    *,
    seed: int = 0,
    preset: str = "default",
    axes=("translation", "rotation"),
    geometry: str = "inplane",
) -> list[dict[str, Any]]:
    """Every trial of the protocol: axis, signed offset, seed and simulator overrides.

    Insertion angle (35-65 deg) and tip depth (27-33 mm) are drawn per trial from
    ``seed``; each trial has its own tissue seed.  ``geometry="inplane"`` (default) enters
    the needle through the skin 2-8 mm beyond the end of the array, as an in-plane
    insertion must; ``"centred"`` centres the imaged shaft under the probe instead (for
    steep needles the entry then lies under the array: physically impossible, and the
    hardest case for rotation, whose axis is the probe's centre line).
    """
    if trials < 1:
        raise InputError("trials: need at least 1 trial per offset")
    _check_geometry(geometry)
    rng = np.random.default_rng(seed)
    # a separate stream, so that angles and depths do not depend on the geometry
    gap_rng = np.random.default_rng([seed, 0x6A9])
    specs = []
    k = 0
    # every trial is drawn, then filtered: a one-axis run repeats the full run's trials
    for axis, offsets in ((Axis.TRANSLATION, TRANSLATIONS_MM), (Axis.ROTATION, ROTATIONS_DEG)):
        for off in offsets:
            for sign in (1.0, -1.0):
                for _ in range(trials):
                    gap = float(gap_rng.uniform(*ENTRY_GAP_MM))
                    specs.append(
                        {
                            "id": k,
                            "axis": axis.value,
                            "offset": sign * off,
                            "seed": int(seed * 100_003 + k + 1),
                            "preset": preset,
                            "overrides": {
                                "insertion_angle_deg": round(float(rng.uniform(35, 65)), 2),
                                "tip_depth_mm": round(float(rng.uniform(27, 33)), 2),
                                **_placement(geometry, gap, preset),
                            },
                        }
                    )
                    k += 1
    return [s for s in specs if s["axis"] in axes]


def reference_configs(
    *,
    preset: str = "default",
    strategy: str = "flank",
    seed: int = 99_991,
    axes=("translation", "rotation"),
    geometry: str = "inplane",
    workers: int = 1,
    scheduler: str | None = None,
    metric: str = "paper",
    pool: TaskPool | None = None,
    region: str | None = None,
    echo: bool | None = None,
) -> dict[str, dict[str, Any]]:
    """Calibrate each axis once on a reference world (its own tissue seed).

    Like the paper, Kp and T come from attenuation curves measured beforehand, not on
    the trial's needle; ``e_max`` is left to the running maximum (each trial is a new
    insertion whose peak energy is unknown).  The reference needle has the default
    angle and depth and, for ``geometry="inplane"``, enters 5 mm beyond the array.
    The axes are independent tasks: ``workers``/``scheduler`` run them side by side
    (see :func:`map_tasks`; or ``pool``, workers kept for the trials that follow), with
    the same result.  ``metric`` is the energy every window is measured with
    (``RestoreConfig.metric``), ``region`` where it is averaged (``RestoreConfig.region``),
    ``echo`` whether the runs read the needle's echo (``RestoreConfig.echo_refine``;
    ``None``: its default).
    """
    _check_geometry(geometry)
    todo = [axis.value for axis in Axis if axis.value in axes]
    n = len(todo)
    done = map_tasks(
        _reference_axis,
        todo,
        [preset] * n,
        [strategy] * n,
        [seed] * n,
        [geometry] * n,
        [metric] * n,
        [region] * n,
        [echo] * n,
        workers=max(1, min(workers, n)),
        scheduler=scheduler,
        pool=pool,
    )
    return dict(zip(todo, done, strict=True))


def _reference_axis(
    axis: str,
    preset: str,
    strategy: str,
    seed: int,
    geometry: str,
    metric: str = "paper",
    region: str | None = None,
    echo: bool | None = None,
) -> dict[str, Any]:
    """One axis of :func:`reference_configs` (top-level so that workers can run it)."""
    from ..hardware._worlds import sim_world
    from ._calibrate import calibrate

    axis = Axis(axis)
    w = sim_world(seed=seed, preset=preset, **_placement(geometry, 5.0, preset))
    base = RestoreConfig(axis=axis, metric=metric, region=region)
    if echo is not None:
        base = base.replace(echo_refine=echo)
    if base.needs_pixel_mm:
        base = base.replace(pixel_mm=float(w.sim.imaging.pixel_mm[1]))
    cal = calibrate(w.robot, w.source, w.vibrator, axis=axis, config=base)
    cfg = cal.config.replace(e_max=None, strategy=strategy)
    return {"config": cfg.to_dict(), "calibration": cal.summary()}


def run_trial(spec: dict[str, Any], config: dict[str, Any]) -> dict[str, Any]:
    """One restoration of the protocol (top-level so that worker processes can run it).

    Returns the trial's JSON row (:meth:`TrialResult.to_dict`; ``TrialResult.from_dict``
    turns it back into the results object, whose ``.plot()`` draws the trace).
    """
    from ._report import run_case

    t0 = time.perf_counter()
    res = run_case(
        spec["axis"],
        spec["offset"],
        seed=spec["seed"],
        preset=spec["preset"],
        config=RestoreConfig.from_dict(config),
        calibrate_first=False,
        keep_frames=False,
        overrides=spec["overrides"],
    )
    return TrialResult.from_restoration(spec, res, wall_s=time.perf_counter() - t0).to_dict()


def _stats(rows: list[dict[str, Any]]) -> dict[str, float]:
    err = np.array([r["abs_error"] for r in rows], float)
    return {
        "n": len(rows),
        "mean": float(err.mean()),
        "std": float(err.std(ddof=1)) if len(err) > 1 else 0.0,
        "worst": float(err.max()),
        "positions_mean": float(np.mean([r["positions"] for r in rows])),
        "frames_mean": float(np.mean([r["frames"] for r in rows])),
        "sim_s_mean": float(np.mean([r["sim_s"] for r in rows])),
        "wall_s_mean": float(np.mean([r["wall_s"] for r in rows])),
        "visible_fraction": float(np.mean([r["visible"] for r in rows])),
        "converged_fraction": float(np.mean([r["status"] == "converged" for r in rows])),
    }


def summarize(results: list[dict[str, Any]], trials: int) -> dict[str, Any]:
    """The ``--json`` object plus per-offset tables."""
    out: dict[str, Any] = {"trials": int(trials)}
    tables: dict[str, Any] = {}
    for axis, unit in (("translation", "mm"), ("rotation", "deg")):
        rows = [r for r in results if r["axis"] == axis]
        if not rows:
            continue
        s = _stats(rows)
        out[axis] = {
            f"mean_{unit}": s["mean"],
            f"std_{unit}": s["std"],
            f"worst_{unit}": s["worst"],
            "positions_mean": s["positions_mean"],
            "frames_mean": s["frames_mean"],
            "visible_fraction": s["visible_fraction"],
            "converged_fraction": s["converged_fraction"],
            "sim_s_mean": s["sim_s_mean"],
            "wall_s_mean": s["wall_s_mean"],
        }
        per = {}
        for mag in sorted({abs(r["offset"]) for r in rows}):
            per[f"{mag:g}"] = _stats([r for r in rows if abs(r["offset"]) == mag])
        tables[axis] = per
    return {"summary": out, "per_offset": tables}


def format_table(result: dict[str, Any]) -> str:
    """A plain-text table per offset next to the paper's figures."""
    lines = []
    for axis, per in result["per_offset"].items():
        unit = PAPER_FIGURES[axis]["unit"]
        geo = result.get("geometry", "centred")
        metric = result.get("metric", "paper")
        lines.append(
            f"{axis} (SIMULATION, strategy {result['strategy']}, metric {metric}, needle {geo})"
        )
        lines.append(
            f"  {'offset':>9} {'mean':>6} {'std':>6} {'worst':>6} {'positions':>9} "
            f"{'frames':>7} {'sim s':>6} {'wall s':>6} {'visible':>7}"
        )
        for mag, s in per.items():
            lines.append(
                f"  {mag:>5} {unit:<4}{s['mean']:>6.3f} {s['std']:>6.3f} {s['worst']:>6.3f} "
                f"{s['positions_mean']:>9.1f} {s['frames_mean']:>7.0f} {s['sim_s_mean']:>6.1f} "
                f"{s['wall_s_mean']:>6.1f} {100 * s['visible_fraction']:>6.0f}%"
            )
        a = result["summary"][axis]
        p = PAPER_FIGURES[axis]
        lines.append(
            f"  all     {a[f'mean_{unit}']:.3f} ± {a[f'std_{unit}']:.3f} {unit}, worst "
            f"{a[f'worst_{unit}']:.3f}; paper {p['mean']} ± {p['std']}, worst {p['worst']}; "
            f"positions {a['positions_mean']:.1f}; visible {100 * a['visible_fraction']:.0f}%"
        )
    return "\n".join(lines)


def box_plot(results: list[dict[str, Any]], path) -> Path:
    """Final-error box plots per offset, like the paper's Fig. 4."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), layout="constrained")
    for ax, (axis, unit, paper) in zip(
        axes,
        (("translation", "mm", PAPER_FIGURES["translation"]),
         ("rotation", "deg", PAPER_FIGURES["rotation"])),
        strict=True,
    ):  # fmt: skip
        rows = [r for r in results if r["axis"] == axis]
        mags = sorted({abs(r["offset"]) for r in rows})
        data = [[r["abs_error"] for r in rows if abs(r["offset"]) == m] for m in mags]
        if data:
            ax.boxplot(data, tick_labels=[f"{m:g}" for m in mags])
        ax.axhline(paper["mean"], color="C3", ls="--", lw=1, label=f"paper mean {paper['mean']}")
        ax.axhline(paper["worst"], color="C3", ls=":", lw=1, label=f"paper worst {paper['worst']}")
        ax.set_xlabel(f"initial offset ({unit}, both signs)")
        ax.set_ylabel(f"final error ({unit})")
        ax.set_title(f"{axis} (simulation)")
        ax.legend(fontsize=7)
    path = Path(path)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def run_paper_benchmark(
    *,
    trials: int = 10,
    workers: int = 2,
    strategy: str = "flank",
    preset: str = "default",
    seed: int = 0,
    out: str | Path | None = "benchmarks/results/paper.json",
    log: Callable[[str], None] | None = None,
    axes=("translation", "rotation"),
    geometry: str = "inplane",
    scheduler: str | None = None,
    metric: str = "paper",
    region: str | None = None,
    echo: bool | None = None,
) -> dict[str, Any]:
    """Run the protocol; write ``out`` (JSON) and a box plot next to it.

    ``geometry`` places the needles (see :func:`trial_specs`); ``scheduler`` runs the
    trials on Dask instead of ``workers`` local processes (see :func:`map_tasks`);
    ``metric`` is the energy measured (``RestoreConfig.metric``: paper, tracked, lockin,
    tapered), ``region`` where it is averaged (``RestoreConfig.region``: None or shaft),
    ``echo`` whether the runs read the needle's echo (``RestoreConfig.echo_refine``;
    ``None``: its default).

    Returns
    -------
    result : dict
        ``summary`` (the ``--json`` object), ``per_offset``, ``trials``, ``configs``,
        ``strategy``, ``paper``, ``wall_s``.
    """
    if workers < 1:
        raise InputError("workers: need at least 1")
    scheduler = check_scheduler(scheduler)
    t0 = time.perf_counter()
    axes = tuple(Axis(a).value for a in axes)
    specs = trial_specs(trials, seed=seed, preset=preset, axes=axes, geometry=geometry)
    results: list[dict[str, Any]] = []
    # one set of workers for the reference calibrations and the trials (one start-up)
    with task_pool(workers=workers, scheduler=scheduler) as pool:
        configs = reference_configs(
            preset=preset,
            strategy=strategy,
            axes=axes,
            geometry=geometry,
            metric=metric,
            pool=pool,
            region=region,
            echo=echo,
        )
        if log:
            where = f"Dask {scheduler}" if scheduler else f"{workers} worker(s)"
            log(f"benchmark paper: {len(specs)} restorations on {where}")
        cfgs = [configs[s["axis"]]["config"] for s in specs]
        for r in map_tasks(run_trial, specs, cfgs, pool=pool):
            results.append(r)
            if log and len(results) % 10 == 0:
                log(f"  {len(results)}/{len(specs)} done")
    result = {
        **summarize(results, trials),
        "strategy": strategy,
        "metric": metric,
        "region": region,
        "echo": configs[axes[0]]["config"].get("echo_refine"),
        "preset": preset,
        "geometry": geometry,
        "paper": PAPER_FIGURES,
        "configs": configs,
        "trials": results,
        "workers": workers,
        "scheduler": scheduler,
        "cpu_count": os.cpu_count(),
        "wall_s": time.perf_counter() - t0,
    }
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(json_safe(result), indent=1), encoding="utf-8")
        result["box_plot"] = str(box_plot(results, out.with_suffix(".png")))
    return result


# -- the combined restoration (axis "both"), with its baselines ------------------------------
#: Methods of ``vibalign benchmark combined``, all on the same drawn trials.
COMBINED_METHODS = ("combined", "sequential", "alternating")
#: Alternating coordinate search: translation then rotation, repeated until a cycle moves
#: less than these (mm, deg), at most this many cycles.
ALTERNATING_STOP = (0.1, 0.5)
ALTERNATING_CYCLES = 3


def combined_specs(trials: int, *, seed: int = 0, preset: str = "default") -> list[dict[str, Any]]:
    """Drawn trials of the combined protocol: offset ``|d| <= 3`` mm and rotation
    ``|theta| <= 12.5`` deg drawn jointly (uniform), needle angle 35-65 deg, tip depth
    27-33 mm, skin entry 2-8 mm beyond the array; each trial its own tissue seed."""
    if trials < 1:
        raise InputError("trials: need at least 1 trial")
    rng = np.random.default_rng([seed, 0xB07])
    specs = []
    for k in range(trials):
        specs.append(
            {
                "id": k,
                "axis": "both",
                "offset_mm": round(float(rng.uniform(-3.0, 3.0)), 3),
                "rotation_deg": round(float(rng.uniform(-12.5, 12.5)), 3),
                "seed": int(seed * 100_003 + 50_000 + k),
                "preset": preset,
                "overrides": {
                    "insertion_angle_deg": round(float(rng.uniform(35, 65)), 2),
                    "tip_depth_mm": round(float(rng.uniform(27, 33)), 2),
                    **_placement("inplane", float(rng.uniform(*ENTRY_GAP_MM)), preset),
                },
            }
        )
    return specs


def combined_configs(
    *,
    preset: str = "default",
    seed: int = 99_991,
    metric: str = "paper",
    region: str | None = None,
) -> dict[str, Any]:
    """The reference calibrations: axis "both" and the two single axes (the baselines),
    each on the reference world, ``e_max`` left to the running maximum.  ``metric`` and
    ``region`` are the measurement of every window (``RestoreConfig.metric`` and
    ``.region``), for the combined method and the baselines alike."""
    from ..hardware._worlds import sim_world
    from ._calibrate import calibrate

    out = reference_configs(
        preset=preset, strategy="flank", seed=seed, metric=metric, region=region
    )
    w = sim_world(seed=seed, preset=preset, **_placement("inplane", 5.0, preset))
    # the pixel size before the calibration: the shaft region is sized with it
    base = RestoreConfig(
        axis="both", metric=metric, region=region, pixel_mm=float(w.sim.imaging.pixel_mm[1])
    )
    cal = calibrate(w.robot, w.source, w.vibrator, axis="both", config=base)
    cfg = cal.config.replace(e_max=None)
    out["both"] = {"config": cfg.to_dict(), "calibration": cal.summary()}
    return out


def run_combined_trial(spec: dict[str, Any], job: dict[str, Any]) -> dict[str, Any]:
    """One trial of one method (top-level so that worker processes can run it)."""
    from ..hardware._worlds import sim_world
    from ._loop import restore

    method, configs = job["method"], job["configs"]
    t0 = time.perf_counter()
    w = sim_world(seed=spec["seed"], preset=spec["preset"], **spec["overrides"])
    w.sim.misalign(offset_mm=spec["offset_mm"], rotation_deg=spec["rotation_deg"])
    kw = w.restore_kwargs()
    positions, statuses = 0, []

    def run(name: str):
        nonlocal positions
        s = restore(w.robot, w.source, w.vibrator, RestoreConfig.from_dict(configs[name]),
                    keep_frames=False, **kw)  # fmt: skip
        positions += len(s)
        statuses.append(str(s.status))
        return s

    if method == "combined":
        run("both")
    elif method == "sequential":
        run("translation")
        run("rotation")
    elif method == "alternating":
        for _ in range(ALTERNATING_CYCLES):
            before = w.robot.pose()
            run("translation")
            run("rotation")
            rel = w.robot.pose().relative_to(before)
            if abs(rel[1]) < ALTERNATING_STOP[0] and abs(rel[5]) < ALTERNATING_STOP[1]:
                break
    else:
        raise InputError(f"method: expected one of {', '.join(COMBINED_METHODS)}, got {method!r}")
    truth = w.truth()
    return {
        "id": spec["id"],
        "method": method,
        "offset_mm": spec["offset_mm"],
        "rotation_deg": spec["rotation_deg"],
        "overrides": spec["overrides"],
        "final_mm": float(truth["offset_mm"]),
        "final_deg": float(truth["rotation_deg"]),
        "positions": positions,
        "statuses": statuses,
        "cnr_after": float(w.sim.needle_cnr()),
        "wall_s": time.perf_counter() - t0,
    }


def _combined_stats(rows: list[dict[str, Any]]) -> dict[str, Any]:
    mm = np.abs([r["final_mm"] for r in rows])
    deg = np.abs([r["final_deg"] for r in rows])
    return {
        "translation": {
            "mean_mm": float(mm.mean()),
            "std_mm": float(mm.std(ddof=1)) if mm.size > 1 else 0.0,
            "worst_mm": float(mm.max()),
        },
        "rotation": {
            "mean_deg": float(deg.mean()),
            "std_deg": float(deg.std(ddof=1)) if deg.size > 1 else 0.0,
            "worst_deg": float(deg.max()),
        },
        "positions_mean": float(np.mean([r["positions"] for r in rows])),
        "trials": len(rows),
    }


def run_combined_benchmark(
    *,
    trials: int = 10,
    workers: int = 1,
    preset: str = "default",
    seed: int = 0,
    baselines: bool = True,
    out: str | Path | None = "benchmarks/results/combined.json",
    log: Callable[[str], None] | None = None,
    scheduler: str | None = None,
    metric: str = "paper",
    region: str | None = None,
    echo: bool | None = None,
) -> dict[str, Any]:
    """``vibalign benchmark combined``: restore drawn combined offsets with axis "both"
    and, on the same trials, the baselines (sequential translation-then-rotation with
    the single-axis controller; alternating coordinate search).  ``metric`` and
    ``region`` choose the measurement of every window, calibrations included
    (``RestoreConfig.metric``: paper, tracked, lockin, tapered; ``.region``: None or
    shaft); ``echo`` whether every method reads the needle's echo
    (``RestoreConfig.echo_refine``; None: each configuration's default).

    Returns
    -------
    result : dict
        The ``--json`` object: ``translation``, ``rotation``, ``positions_mean``,
        ``trials`` (the combined method's), ``baselines`` (the same per baseline), plus
        ``rows``, ``configs``, ``preset``, ``seed``, ``wall_s``.
    """
    if workers < 1:
        raise InputError("workers: need at least 1")
    scheduler = check_scheduler(scheduler)
    t0 = time.perf_counter()
    refs = combined_configs(preset=preset, metric=metric, region=region)
    configs = {k: v["config"] for k, v in refs.items()}
    if echo is not None:
        configs = {k: RestoreConfig.from_dict(c).replace(echo_refine=echo).to_dict()
                   for k, c in configs.items()}  # fmt: skip
    specs = combined_specs(trials, seed=seed, preset=preset)
    methods = COMBINED_METHODS if baselines else ("combined",)
    tasks = [(s, {"method": m, "configs": configs}) for m in methods for s in specs]
    if log:
        log(f"benchmark combined: {len(tasks)} runs ({', '.join(methods)})")
    rows = list(
        map_tasks(run_combined_trial, [t[0] for t in tasks], [t[1] for t in tasks],
                  workers=workers, scheduler=scheduler)
    )  # fmt: skip
    by = {m: [r for r in rows if r["method"] == m] for m in methods}
    result = {
        **_combined_stats(by["combined"]),
        "baselines": {m: _combined_stats(by[m]) for m in methods if m != "combined"},
        "preset": preset,
        "seed": seed,
        "metric": metric,
        "region": region,
        "echo": {k: c.get("echo_refine") for k, c in configs.items()},
        "simulated": True,
        "rows": rows,
        "configs": configs,
        "wall_s": time.perf_counter() - t0,
    }
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(json_safe(result), indent=1), encoding="utf-8")
    return result
