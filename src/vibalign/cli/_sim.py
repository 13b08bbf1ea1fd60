"""``vibalign simulate`` and ``vibalign sweep``: sequences and attenuation curves from the
simulated world (:mod:`vibalign.sim`)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import numpy as np
import typer

from .._errors import InputError
from ._common import SimDeviceOption, SimKernelsOption, echo_json, use_sim_kernels, user_errors

__all__ = ["register", "simulate", "sweep"]

DEFAULT_SWEEP_DIR = Path("vibalign-report")


def _info(msg: str) -> None:
    print(msg, file=sys.stderr)


@user_errors
def simulate(
    out: Annotated[
        Path, typer.Option("--out", "-o", help="Output file: .npz, .h5 or .mp4 (+ .json).")
    ],
    offset_mm: Annotated[
        float, typer.Option("--offset-mm", help="Translation of the image plane (mm).")
    ] = 0.0,
    rotation_deg: Annotated[
        float, typer.Option("--rotation-deg", help="Rotation about the probe axis (deg).")
    ] = 0.0,
    frames: Annotated[int, typer.Option("--frames", "-T", help="Number of frames.")] = 60,
    seed: Annotated[int, typer.Option("--seed", help="Tissue sample / noise seed.")] = 0,
    preset: Annotated[
        str,
        typer.Option(
            "--preset",
            help="default (256x256, 40x40 mm), realistic (default with rig and patient "
            "disturbances) or small (96x96).",
        ),
    ] = "default",
    json_output: Annotated[
        bool, typer.Option("--json", help="Print one JSON object (path, shape, fs, truth).")
    ] = False,
) -> None:
    """Write one simulated B-mode sequence with its metadata (fs, pose, scene)."""
    from ..sim import simulate_sequence, write_sequence

    suffix = out.suffix.lower()
    if suffix not in (".npz", ".h5", ".hdf5", ".mp4"):
        raise InputError(f"--out {out}: unknown format; use a .npz, .h5 or .mp4 file name")
    if not out.parent.exists():
        raise InputError(f"--out {out}: folder {out.parent} does not exist; create it first")
    if frames < 1:
        raise InputError(f"--frames must be at least 1, got {frames}")
    batch = simulate_sequence(
        offset_mm=offset_mm,
        rotation_deg=rotation_deg,
        frames=frames,
        seed=seed,
        preset=preset,
    )
    path = write_sequence(batch, out)
    t, h, w = batch.frames.shape
    if json_output:
        echo_json(
            {
                "path": str(path),
                "frames": t,
                "shape": [h, w],
                "fs": batch.fs,
                "truth": batch.meta["truth"],
                "seed": seed,
                "preset": preset,
            }
        )
    else:
        print(f"wrote {path} ({t} frames of {h}x{w} at {batch.fs:g} fps)")


@user_errors
def sweep(
    axis: Annotated[
        str, typer.Option("--axis", help="translation (mm) or rotation (deg).")
    ] = "translation",
    start: Annotated[float, typer.Option("--from", help="First offset.")] = 0.0,
    stop: Annotated[float, typer.Option("--to", help="Last offset (included).")] = 4.0,
    step: Annotated[float, typer.Option("--step", help="Offset step.")] = 0.5,
    seeds: Annotated[int, typer.Option("--seeds", help="Tissue samples (seeds 0..n-1).")] = 4,
    frames: Annotated[int, typer.Option("--frames", "-T", help="Frames per offset.")] = 60,
    preset: Annotated[
        str, typer.Option("--preset", help="default, realistic or small.")
    ] = "default",
    out_dir: Annotated[
        Path,
        typer.Option("--out-dir", help="Folder for the figure and montage PNGs."),
    ] = DEFAULT_SWEEP_DIR,
    json_output: Annotated[
        bool,
        typer.Option(
            "--json",
            help="Print one JSON object: axis, offsets, metric_mean, metric_std, normalized.",
        ),
    ] = False,
    workers: Annotated[
        int, typer.Option("--workers", help="Parallel processes (one seed per task).")
    ] = 1,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Run the seeds on Dask: 'local' or tcp://HOST:PORT. Needs vibalign[dask].",
        ),
    ] = None,
    sim_kernels: SimKernelsOption = None,
    sim_device: SimDeviceOption = None,
) -> None:
    """Attenuation curve E_avg(offset) over seeds, with Fig. 3- and Fig. 2-like pictures."""
    from ..control._parallel import check_scheduler, map_tasks
    from ..sim import plot_attenuation, plot_montage
    from ..sim._sequence import merge_sweeps, sweep_one_seed

    if axis not in ("translation", "rotation"):
        raise InputError(f"--axis: use translation or rotation, got {axis!r}")
    if not (np.isfinite([start, stop, step]).all() and step > 0):
        raise InputError(f"--step must be a positive number, got {step}")
    if stop < start:
        raise InputError(f"--to ({stop}) must not be below --from ({start})")
    n = int(np.floor((stop - start) / step + 1e-9)) + 1
    if n > 200:
        raise InputError(f"{n} offsets is too many; use a larger --step (at most 200 offsets)")
    if seeds < 1:
        raise InputError(f"--seeds must be at least 1, got {seeds}")
    if frames < 4:
        raise InputError(f"--frames must be at least 4, got {frames}")
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    scheduler = check_scheduler(scheduler)
    use_sim_kernels(sim_kernels, device=sim_device)
    offsets = start + step * np.arange(n)
    options = {"axis": axis, "offsets": offsets, "frames": frames, "preset": preset}
    seed_list = list(range(seeds))
    parts = map_tasks(
        sweep_one_seed,
        seed_list,
        [options] * seeds,
        workers=workers,
        scheduler=scheduler,
    )
    result = merge_sweeps(list(parts))
    out_dir.mkdir(parents=True, exist_ok=True)
    fig_path = out_dir / f"sweep-{axis}.png"
    montage_path = out_dir / f"montage-{axis}.png"
    plot_attenuation(result, fig_path)
    plot_montage(result, montage_path)
    if json_output:
        echo_json(result.to_json())
        _info(f"figure: {fig_path}\nmontage: {montage_path}")
        return
    unit = "mm" if axis == "translation" else "deg"
    print(f"{'offset (' + unit + ')':>13} {'E_avg mean':>11} {'std':>9} {'E/E0':>6} {'CNR':>6}")
    for k, off in enumerate(result.offsets):
        print(
            f"{off:13.2f} {result.metric_mean[k]:11.4g} {result.metric_std[k]:9.3g} "
            f"{result.normalized[k]:6.3f} {result.cnr[:, k].mean():6.2f}"
        )
    print(f"figure: {fig_path}\nmontage: {montage_path}")


def register(app: typer.Typer) -> None:
    """Add ``vibalign simulate`` and ``vibalign sweep`` to ``app``."""
    app.command("simulate")(simulate)
    app.command("sweep")(sweep)
