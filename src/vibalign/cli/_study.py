"""``vibalign study``: the restoration protocol over a grid of settings (simulation)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from .._errors import InputError
from ._common import (
    SimDeviceOption,
    SimKernelsOption,
    echo_json,
    progress_log,
    use_sim_kernels,
    user_errors,
)

__all__ = ["register", "study"]


@user_errors
def study(
    param: Annotated[
        list[str],
        typer.Option(
            "--param",
            help="NAME=V1,V2,... (repeatable): a restoration setting (kp, window_frames, "
            "band=1.5:2.5, strategy, ...) or a simulator setting (coupling, noise_db, ...).",
        ),
    ],
    trials: Annotated[int, typer.Option("--trials", help="Trials per offset and sign.")] = 2,
    preset: Annotated[str, typer.Option("--preset", help="Simulator preset.")] = "small",
    axis: Annotated[
        list[str] | None, typer.Option("--axis", help="translation and/or rotation (repeatable).")
    ] = None,
    strategy: Annotated[
        str, typer.Option("--strategy", help="flank, model, refine or paper.")
    ] = "flank",
    workers: Annotated[int, typer.Option("--workers", help="Parallel processes.")] = 2,
    scheduler: Annotated[
        str | None,
        typer.Option(
            "--scheduler",
            help="Run on Dask: 'local' or tcp://HOST:PORT. Needs vibalign[dask].",
        ),
    ] = None,
    out_dir: Annotated[
        Path, typer.Option("--out-dir", help="Folder for study.json and study.png.")
    ] = Path("vibalign-report"),
    json_out: Annotated[
        bool, typer.Option("--json", help="Print one JSON object (settings and statistics).")
    ] = False,
    sim_kernels: SimKernelsOption = None,
    sim_device: SimDeviceOption = None,
) -> None:
    """Final error and positions of the paper protocol for every combination of settings."""
    from ..control._study import format_study, parse_params, plot_study, run_study

    grid = parse_params(param)
    axes = tuple(axis) if axis else ("translation",)
    for a in axes:
        if a not in ("translation", "rotation"):
            raise InputError(f"--axis: use translation or rotation, got {a!r}")
    if trials < 1:
        raise InputError(f"--trials must be at least 1, got {trials}")
    if workers < 1:
        raise InputError(f"--workers must be at least 1, got {workers}")
    use_sim_kernels(sim_kernels, device=sim_device)
    result = run_study(
        grid,
        trials=trials,
        preset=preset,
        axes=axes,
        strategy=strategy,
        workers=workers,
        scheduler=scheduler,
        log=progress_log(json_out),
    )
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "study.json").write_text(json.dumps(result, indent=1, default=list) + "\n")
    png = plot_study(result, out_dir / "study.png")
    if json_out:
        echo_json(result)
        print(f"figure: {png}", file=sys.stderr)
        return
    print(format_study(result))
    print(f"results: {out_dir / 'study.json'}\nfigure: {png}")


def register(app: typer.Typer) -> None:
    """Add ``vibalign study`` to ``app``."""
    app.command("study")(study)
