"""``vibalign locate``: the needle's shaft and tip from the energy heatmap of a recording."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from .._errors import InputError
from ._common import RECORDING_HELP, BandOption, FpsOption, echo_json, user_errors

__all__ = ["locate", "register"]


@user_errors
def locate(
    input: Annotated[
        Path,
        typer.Argument(
            help=RECORDING_HELP,
            show_default=False,
        ),
    ],
    fps: FpsOption = None,
    band: BandOption = (1.5, 2.5),
    roi: Annotated[
        tuple[int, int, int, int] | None,
        typer.Option(
            "--roi",
            help="Search only region X Y W H in pixels; output stays in the "
            "input's pixel coordinates.",
        ),
    ] = None,
    pixel_mm: Annotated[
        float | None,
        typer.Option("--pixel-mm", help="Pixel size in mm (square pixels): adds mm fields."),
    ] = None,
    use_frames: Annotated[
        bool,
        typer.Option(
            "--bmode/--no-bmode", help="Refine direction and tip with the B-mode shaft if visible."
        ),
    ] = True,
    heatmap: Annotated[
        Path | None,
        typer.Option(
            "--heatmap",
            help="Write the heatmap over the middle frame, with the needle drawn, as PNG.",
        ),
    ] = None,
    dataset: Annotated[str | None, typer.Option("--dataset", help="HDF5 dataset path.")] = None,
    topic: Annotated[str | None, typer.Option("--topic", help="ROS image topic (bags).")] = None,
    json_output: Annotated[
        bool, typer.Option("--json", help="Print exactly one JSON object on stdout.")
    ] = False,
) -> None:
    """Locate the vibrating needle (shaft line, segment ends, tip) in a recording."""
    from ..energy import bandpass_energy, locate_needle, validate_band
    from ..io import read_frames

    band = validate_band(band)
    if heatmap is not None and not heatmap.parent.exists():
        raise InputError(f"--heatmap {heatmap}: folder {heatmap.parent} does not exist")
    batch = read_frames(input, fps=fps, dataset=dataset, topic=topic)
    frames, fs = batch.frames, batch.fs
    validate_band(band, fs=fs)
    heat = bandpass_energy(frames, fs=fs, band=band)
    est = locate_needle(heat, frames=frames if use_frames else None, pixel_mm=pixel_mm, roi=roi)
    if heatmap is not None:
        from ..viz import overlay_heatmap, save_png

        save_png(heatmap, overlay_heatmap(frames[frames.shape[0] // 2], heat, needle=est))
    d = est.to_dict()
    out = {
        "angle_deg": d["angle_deg"],
        "tip_px": d["tip_px"],
        "line_px": d["line_px"],
        "confidence": d["confidence"],
        "offset_px": d["offset_px"],
    }
    for key in ("pixel_mm", "angle_mm_deg", "tip_mm", "line_mm", "offset_mm"):
        if key in d:
            out[key] = d[key]
    if json_output:
        echo_json(out)
        return
    (c0, r0), (c1, r1) = est.line_px
    print(f"input      {batch.meta.get('path', input)}: {frames.shape[0]} frames at {fs:g} Hz")
    print(f"angle      {est.angle_deg:.2f} deg (from +column towards +row)")
    print(f"tip        col {est.tip_px[0]:.1f}, row {est.tip_px[1]:.1f}")
    print(f"segment    ({c0:.1f}, {r0:.1f}) -> ({c1:.1f}, {r1:.1f})")
    if est.tip_mm is not None:
        print(
            f"tip (mm)   lateral {est.tip_mm[0]:.2f}, depth {est.tip_mm[1]:.2f} from pixel (0, 0)"
        )
    print(f"confidence {est.confidence:.2f}")
    if heatmap is not None:
        print(f"heatmap    {heatmap}")


def register(app: typer.Typer) -> None:
    """Add ``vibalign locate`` to ``app``."""
    app.command("locate")(locate)
