"""``vibalign demo``: restore a 3 mm and a 12.5 deg misalignment in the simulator and
write a report folder (traces, snapshots, video, sessions, summary)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from .._errors import VibalignError
from .._json import json_safe
from .._types import Axis
from ..hardware._worlds import sim_world
from ._calibrate import calibrate
from ._config import RestoreConfig
from ._loop import restore
from ._plot import plot_restoration, plot_snapshots
from ._results import Restoration

__all__ = [
    "COMBINED_DEMO",
    "DEMO_CASES",
    "restoration_video",
    "run_case",
    "run_demo",
    "run_restoration",
]

#: (axis, initial misalignment) of the demo, as in the paper's Fig. 5.
DEMO_CASES: tuple[tuple[Axis, float], ...] = ((Axis.TRANSLATION, 3.0), (Axis.ROTATION, 12.5))
#: The demo's combined case (axis "both"): an offset of this many mm and deg at once.
COMBINED_DEMO: tuple[float, float] = (2.0, -8.0)


def run_restoration(
    world,
    config: RestoreConfig,
    *,
    offset_mm: float = 0.0,
    rotation_deg: float = 0.0,
    calibrate_first: bool = True,
    sinks=(),
    progress: Callable | None = None,
    keep_frames: bool = True,
    meta: dict[str, Any] | None = None,
) -> Restoration:
    """Calibrate at the needle plane (optional), misalign (simulator only), restore.

    The one sequence behind ``vibalign restore``, the demo and the paper benchmark.

    Parameters
    ----------
    world : World
        From :func:`vibalign.hardware._worlds.open_world` or ``sim_world``.
    config : RestoreConfig
    offset_mm, rotation_deg : float
        Misalignment applied before the restoration (``world.sim`` only).
    calibrate_first : bool
        Replace ``config``'s gains by a calibration sweep at the start pose.
    sinks, progress, keep_frames, meta
        As for :func:`~vibalign.control.restore`.

    Returns
    -------
    Restoration
        Errors and CNR are NaN on a rig with no ground truth.
    """
    t0 = time.perf_counter()
    sim = world.sim
    cfg = config
    if cfg.needs_pixel_mm and cfg.pixel_mm is None and sim is not None:
        cfg = cfg.replace(pixel_mm=float(sim.imaging.pixel_mm[1]))  # columns, mm
    cal = None
    if calibrate_first:
        cal = calibrate(world.robot, world.source, world.vibrator, axis=cfg.axis, config=cfg)
        cfg = cal.config
    if sim is not None:
        sim.misalign(offset_mm=offset_mm, rotation_deg=rotation_deg)
    sim_t0 = float(sim.clock) if sim is not None else math.nan
    truth_before = dict(world.truth()) if world.truth else None
    cnr_before = float(sim.needle_cnr()) if sim is not None else math.nan
    session = restore(
        world.robot,
        world.source,
        world.vibrator,
        cfg,
        sinks=sinks,
        progress=progress,
        keep_frames=keep_frames,
        meta=meta,
        **world.restore_kwargs(),
    )
    truth_after = dict(world.truth()) if world.truth else None
    key = cfg.axis.truth_key
    return Restoration(
        session=session,
        config=cfg,
        calibration=cal.summary() if cal is not None else None,
        initial_error=float(truth_before[key]) if truth_before else math.nan,
        final_error=float(truth_after[key]) if truth_after else math.nan,
        cnr_before=cnr_before,
        cnr_after=float(sim.needle_cnr()) if sim is not None else math.nan,
        sim_s=float(sim.clock) - sim_t0 if sim is not None else math.nan,
        wall_s=time.perf_counter() - t0,
        truth_before=truth_before,
        truth_after=truth_after,
    )


def run_case(
    axis: Axis | str,
    offset: float,
    *,
    seed: int = 0,
    preset: str = "default",
    config: RestoreConfig | None = None,
    calibrate_first: bool = True,
    sinks=(),
    progress: Callable | None = None,
    keep_frames: bool = True,
    overrides: dict[str, Any] | None = None,
) -> Restoration:
    """One simulated restoration: (calibrate at the needle plane,) misalign, restore.

    Returns
    -------
    Restoration
    """
    axis = Axis(axis)
    cfg = config if config is not None else RestoreConfig(axis=axis)
    if cfg.axis is not axis:
        cfg = cfg.replace(axis=axis)
    world = sim_world(seed=seed, preset=preset, **(overrides or {}))
    return run_restoration(
        world,
        cfg,
        offset_mm=offset if axis is Axis.TRANSLATION else 0.0,
        rotation_deg=offset if axis is Axis.ROTATION else 0.0,
        calibrate_first=calibrate_first,
        sinks=sinks,
        progress=progress,
        keep_frames=keep_frames,
        meta={"world": "sim", "seed": seed, "preset": preset, "initial_offset": offset},
    )


def restoration_video(session, path, *, frames_per_step: int = 8, fs: float = 8.0) -> Path:
    """A side-by-side MP4 (B-mode | heatmap) of a restoration, a few frames per step."""
    from ..viz import write_side_by_side_video

    frames, heats, metrics = [], [], []
    for a in session.acquisitions:
        if a.frames is None or a.heatmap is None:
            continue
        win = np.asarray(a.frames.frames)
        pick = np.linspace(0, len(win) - 1, min(frames_per_step, len(win))).astype(int)
        for k in pick:
            frames.append(np.asarray(win[k], dtype=np.float64))
            heats.append(a.heatmap)
            metrics.append(a.energy)
    if not frames:
        raise VibalignError("restoration_video: the session holds no frames")
    stack = np.stack(frames)
    lo, hi = float(stack.min()), float(stack.max())
    stack = ((stack - lo) / (hi - lo or 1.0) * 255).astype(np.uint8)
    return write_side_by_side_video(path, stack, np.stack(heats), fs=fs, metrics=metrics)


def _h5_sink(path: Path):
    try:
        from ..session import H5SessionWriter
    except ImportError:
        return None
    return H5SessionWriter(path, overwrite=True, fsync=False)


def run_demo(
    out_dir: str | Path = "vibalign-demo",
    *,
    quick: bool = False,
    seed: int = 0,
    video: bool = True,
    record: bool = True,
    progress_factory: Callable[[str], Callable | None] | None = None,
    calibrate_first: bool = False,
    preset: str | None = None,
) -> dict[str, Any]:
    """Restore the paper's two showcase misalignments and a combined one (axis "both",
    :data:`COMBINED_DEMO`, calibrated at the needle plane first) in simulation; write a
    report.

    Parameters
    ----------
    out_dir : str or Path
        Report folder (created).
    quick : bool
        Small images (the simulator's "small" preset), no video: for tests.
    seed : int
        Simulator seed.
    video, record : bool
        Write the MP4s and the HDF5 sessions (when those parts are installed).
    progress_factory : callable, optional
        ``progress_factory(case_name)`` returns a ``progress`` callback for
        :func:`restore` (the CLI's live display).
    calibrate_first : bool
        Run :func:`calibrate` at the needle plane before misaligning (slower; the
        default configuration needs no calibration).
    preset : str or None
        Simulator preset; ``None``: "small" when ``quick``, else "default".

    Returns
    -------
    summary : dict
        Also written to ``out_dir/summary.json``; the report is ``out_dir/report.md``.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if preset is None:
        preset = "small" if quick else "default"
    cases = []
    for axis, offset in (*DEMO_CASES, (Axis.BOTH, None)):
        name = axis.value
        sinks, notes = [], []
        if record:
            try:
                sink = _h5_sink(out / f"{name}.h5")
            except (VibalignError, OSError) as exc:
                sink, _ = None, notes.append(f"session file not written: {exc}")
            if sink is not None:
                sinks.append(sink)
        progress = progress_factory(name) if progress_factory else None
        if axis is Axis.BOTH:  # its model needs the calibrated width: always calibrated
            res = run_restoration(
                sim_world(seed=seed, preset=preset),
                RestoreConfig(axis=Axis.BOTH),
                offset_mm=COMBINED_DEMO[0],
                rotation_deg=COMBINED_DEMO[1],
                calibrate_first=True,
                sinks=sinks,
                progress=progress,
                meta={"world": "sim", "seed": seed, "preset": preset},
            )
        else:
            res = run_case(
                axis,
                offset,
                seed=seed,
                preset=preset,
                sinks=sinks,
                progress=progress,
                calibrate_first=calibrate_first,
            )
        session = res.session
        files = {
            "trace": plot_restoration(session, path=out / f"{name}_trace.png").name,
        }
        snap = plot_snapshots(session, path=out / f"{name}_snapshots.png")
        if snap is not None:
            files["snapshots"] = snap.name
        if sinks:
            files["session"] = f"{name}.h5"
        if video and not quick:
            try:
                files["video"] = restoration_video(session, out / f"{name}.mp4").name
            except (ImportError, VibalignError, OSError, ValueError) as exc:
                notes.append(f"video not written: {str(exc).splitlines()[0]}")
        case = res.to_dict()
        if axis is Axis.BOTH and res.truth_before and res.truth_after:
            case["initial_error_deg"] = float(res.truth_before["rotation_deg"])
            case["final_error_deg"] = float(res.truth_after["rotation_deg"])
        case["files"] = files
        case["notes"] = notes
        case["trace"] = {
            "positions": [float(v) for v in session.positions],
            "energies": [float(v) for v in session.energies],
            "states": session.states,
        }
        cases.append(case)
    summary = {"preset": preset, "seed": seed, "calibrated": calibrate_first, "cases": cases}
    (out / "summary.json").write_text(json.dumps(json_safe(summary), indent=2), encoding="utf-8")
    (out / "report.md").write_text(_markdown(summary), encoding="utf-8")
    return summary


def _markdown(summary: dict[str, Any]) -> str:
    lines = [
        "# vibalign demo report (SIMULATION)",
        "",
        f"Simulator preset `{summary['preset']}`, seed {summary['seed']}. Each case: "
        "misalign the probe from the needle plane, then restore it using only the vibration "
        "energy (the simulator's ground truth is used for the errors below, never by the "
        "controller).",
        "",
        "| case | initial error | final error | positions | frames | needle CNR before -> after"
        " | status |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in summary["cases"]:
        u = c["unit"]
        if "final_error_deg" in c:  # the combined case: both axes
            lines.append(
                f"| {c['axis']} | {c['initial_error']:+.2f} mm, {c['initial_error_deg']:+.2f} deg"
                f" | {c['final_error']:+.3f} mm, {c['final_error_deg']:+.3f} deg | "
                f"{c['positions']} | {c['frames']} | {c['cnr_before']:.1f} -> "
                f"{c['cnr_after']:.1f} | {c['status']} |"
            )
            continue
        lines.append(
            f"| {c['axis']} | {c['initial_error']:+.2f} {u} | {c['final_error']:+.3f} {u} | "
            f"{c['positions']} | {c['frames']} | {c['cnr_before']:.1f} -> {c['cnr_after']:.1f} "
            f"| {c['status']} |"
        )
    lines.append("")
    for c in summary["cases"]:
        lines.append(f"## {c['axis']}")
        lines.append("")
        for kind, fname in c["files"].items():
            if fname.endswith(".png"):
                lines.append(f"![{kind}]({fname})")
            else:
                lines.append(f"- {kind}: `{fname}`")
        for note in c["notes"]:
            lines.append(f"- note: {note}")
        lines.append("")
    return "\n".join(lines)
