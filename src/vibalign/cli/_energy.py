"""``vibalign energy``: the vibration-energy metric (and pictures) of a recorded input."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Annotated

import typer

from .._errors import InputError
from ._common import (
    RECORDING_HELP,
    BandOption,
    FpsOption,
    MotionOption,
    NormaliseOption,
    echo_json,
    user_errors,
    warn,
)

__all__ = ["energy", "register"]

# E measured on H.264 relative to the uncompressed frames, per metric (simulated sequences,
# benchmarks/bench_codecs.py; see docs/energy.md "Lossy video")
LOSSY_LOSS = (
    "measured on simulated sequences, H.264 CRF 18 lowers E by 19-41 % and CRF 28 by "
    "63-86 %, more away from the needle plane"
)
JITTER_WARN = 0.10  # warn when a frame interval deviates more than 10 % from the median
PROGRESS_MIN_WINDOWS = 20  # show a progress bar from this many windows/frames of work


def _progress(total: int, description: str):
    """A rich progress bar on stderr (only on a terminal and for long jobs), else None."""
    if total < PROGRESS_MIN_WINDOWS or not sys.stderr.isatty():
        return None
    from rich.console import Console
    from rich.progress import Progress

    return Progress(console=Console(stderr=True), transient=True), description


def _check_out(path: Path | None, option: str) -> None:
    if path is not None and not Path(path).parent.exists():
        raise InputError(f"{option} {path}: folder {Path(path).parent} does not exist")


def _windows(n_frames: int, window: int | None, hop: int | None) -> list[int]:
    if window is None:
        if hop is not None:
            raise InputError("--hop needs --window (the window length in frames)")
        return []
    if window < 2:
        raise InputError(f"--window must be at least 2 frames, got {window}")
    if hop is None:
        hop = window
    if hop < 1:
        raise InputError(f"--hop must be at least 1 frame, got {hop}")
    if window > n_frames:
        raise InputError(
            f"--window {window} is longer than the input ({n_frames} frames); "
            f"use at most {n_frames}"
        )
    return list(range(0, n_frames - window + 1, hop))


def _run_live(
    device,
    *,
    window,
    hop,
    band,
    roi,
    video,
    fps,
    json_output,
    frames=None,
    igtl_out=None,
    metric="paper",
) -> None:
    try:
        from . import _live
    except ModuleNotFoundError as exc:
        if exc.name and exc.name.endswith("cli._live"):
            raise InputError(
                "--live needs vibalign.cli._live, which this install lacks; update vibalign"
            ) from None
        raise InputError(f'--live needs {exc.name}: pip install "vibalign[video]"') from None
    device = int(device) if str(device).isdigit() else device
    _live.live_energy(
        device,
        window=60 if window is None else window,
        hop=hop,  # None: live_energy's own default
        band=band,
        roi=roi,
        video=video,
        fps=fps,
        json_output=json_output,
        max_frames=frames,
        igtl_out=igtl_out,
        metric=metric,
    )


@user_errors
def energy(
    input: Annotated[
        Path | None,
        typer.Argument(
            help=RECORDING_HELP,
            show_default=False,
        ),
    ] = None,
    fps: FpsOption = None,
    band: BandOption = (1.5, 2.5),
    inclusive: Annotated[
        bool, typer.Option("--inclusive", help="Count bins lying exactly on a band edge.")
    ] = False,
    roi: Annotated[
        tuple[int, int, int, int] | None,
        typer.Option("--roi", help="Region X Y W H in pixels (e.g. the ultrasound sector)."),
    ] = None,
    window: Annotated[
        int | None,
        typer.Option("--window", help="Also give one metric per window of this many frames."),
    ] = None,
    hop: Annotated[
        int | None,
        typer.Option(
            "--hop", help="Frames between window starts (default: the window; --live: window/4)."
        ),
    ] = None,
    heatmap: Annotated[
        Path | None,
        typer.Option(
            "--heatmap",
            help="Write the heatmap of the whole input: PNG picture, or .nrrd (raw energy "
            "with the pixel spacing).",
        ),
    ] = None,
    spacing: Annotated[
        tuple[float, float] | None,
        typer.Option(
            "--spacing",
            help="Pixel spacing DX DY in mm for a .nrrd heatmap "
            "(default: the input's, e.g. a PLUS file's, else 1).",
        ),
    ] = None,
    overlay: Annotated[
        bool, typer.Option("--overlay", help="Blend the --heatmap over the middle frame.")
    ] = False,
    video: Annotated[
        Path | None,
        typer.Option(
            "--video", help="Write an MP4: B-mode | heatmap of the last --window frames (or 2 s)."
        ),
    ] = None,
    dataset: Annotated[str | None, typer.Option("--dataset", help="HDF5 dataset path.")] = None,
    topic: Annotated[str | None, typer.Option("--topic", help="ROS image topic (bags).")] = None,
    metric_name: Annotated[
        str,
        typer.Option(
            "--metric",
            help="paper (the paper's band energy), tracked (follows the motor's frequency), "
            "lockin (demodulates at the motor phase from --reference) or tapered (the "
            "paper's band energy of the Hann-tapered window).",
        ),
    ] = "paper",
    reference: Annotated[
        Path | None,
        typer.Option(
            "--reference",
            help="Motor readback CSV t,angle_deg (s on the frames' clock) for --metric lockin.",
        ),
    ] = None,
    motion: MotionOption = None,
    normalise: NormaliseOption = False,
    live: Annotated[
        str | None,
        typer.Option(
            "--live",
            help="Read a live source, not INPUT: capture index or path, or "
            "igtl://HOST:PORT\\[/DEVICE] (OpenIGTLink, e.g. PLUS Server).",
        ),
    ] = None,
    frames: Annotated[
        int | None,
        typer.Option("--frames", help="--live: stop after this many frames."),
    ] = None,
    igtl_out: Annotated[
        str | None,
        typer.Option(
            "--igtl-out",
            help="--live: serve heatmap and E_avg over OpenIGTLink on HOST:PORT "
            "(loopback when only PORT is given), e.g. for 3D Slicer.",
        ),
    ] = None,
    device: Annotated[
        str,
        typer.Option(
            "--device",
            help="cpu, or cuda: the paper heatmaps on the GPU with CuPy (optional; "
            "--metric paper only, no frequency or standard error).",
        ),
    ] = "cpu",
    json_output: Annotated[
        bool, typer.Option("--json", help="Print exactly one JSON object on stdout.")
    ] = False,
) -> None:
    """Vibration-energy metric E_avg (paper eq. 3) of a recorded input."""
    from ..energy import (
        METHODS,
        EnergyEstimate,
        MeasureSettings,
        StreamingEnergy,
        bandpass_energy,
        energy_metric,
        frame_interval_jitter,
        min_frames,
        validate_band,
        vibration_energy,
    )
    from ..energy._xp import array_module, check_device

    band = validate_band(band)
    if metric_name not in METHODS:
        raise InputError(f"--metric must be one of {', '.join(METHODS)}, got {metric_name!r}")
    device = check_device(device)
    if device != "cpu":
        if metric_name != "paper" or live is not None:
            raise InputError(f"--device {device} computes --metric paper of a recording only")
        array_module(device)  # CuPy and a GPU are there, or one line saying what is missing
    if metric_name == "lockin" and reference is None and live is None:
        raise InputError("--metric lockin needs --reference FILE.csv (the motor readback)")
    if (motion is not None or normalise) and live is not None:
        raise InputError("--motion and --normalise-amplitude apply to a recording, not --live")
    # one error line for a combination the metric cannot take (motion with paper, ...)
    MeasureSettings(metric=metric_name, motion=motion, normalise=normalise)
    if metric_name == "tracked" and reference is not None:
        raise InputError(
            "--metric tracked estimates the frequency from the frames and takes no "
            "--reference; use --metric lockin"
        )
    _check_out(heatmap, "--heatmap")
    _check_out(video, "--video")
    if live is not None:
        if input is not None:
            raise InputError("give either INPUT or --live DEVICE, not both")
        _run_live(
            live,
            window=window,
            hop=hop,
            band=band,
            roi=roi,
            video=video,
            fps=fps,
            json_output=json_output,
            frames=frames,
            igtl_out=igtl_out,
            metric=metric_name,
        )
        return
    if frames is not None or igtl_out is not None:
        raise InputError("--frames and --igtl-out apply to --live")
    if input is None:
        raise InputError("missing INPUT: give a recording (video, folder, .npy, ...) or --live")

    from ..io import read_frames

    batch = read_frames(input, fps=fps, roi=roi, dataset=dataset, topic=topic)
    frames, fs = batch.frames, batch.fs
    validate_band(band, fs=fs)
    n = frames.shape[0]
    if batch.timestamps is not None:
        jitter = frame_interval_jitter(batch.timestamps)
        if jitter > JITTER_WARN:
            warn(
                f"frame intervals jitter by {100 * jitter:.0f} % (> 10 %): the band is "
                "approximate; resample first (vibalign.energy.resample_uniform)"
            )
    lossless = batch.meta.get("lossless")
    if lossless is False:
        warn(
            f"{batch.meta.get('codec')} is a lossy codec: it lowers the vibration energy "
            f"({LOSSY_LOSS}); record losslessly (HDF5 session or FFV1)"
        )
    ref = None
    if reference is not None:
        from ..io import read_reference

        ref = read_reference(reference)
    starts = _windows(n, window, hop)
    times = batch.timestamps

    def measure(lo: int, hi: int):
        if device != "cpu":
            heat = bandpass_energy(
                frames[lo:hi], fs=fs, band=band, inclusive=inclusive, device=device
            )
            nan = float("nan")
            return EnergyEstimate(heat, energy_metric(heat), nan, nan, "paper", n_frames=hi - lo)
        ts = None if times is None else times[lo:hi]
        return vibration_energy(
            frames[lo:hi],
            fs=fs,
            band=band,
            method=metric_name,
            reference=ref,
            timestamps=ts if ts is not None else None,
            inclusive=inclusive,
            motion=motion,
            normalise=normalise,
        )

    if ref is not None and times is None:
        warn("the input has no frame timestamps: the reference is read on the clock n / fs")
    est = measure(0, n)
    heat = est.heatmap
    metric = est.energy

    results = []
    bar = _progress(len(starts), "windows")
    if bar is not None:
        progress, desc = bar
        with progress:
            task = progress.add_task(desc, total=len(starts))
            for s in starts:
                results.append(_window_row(s, measure(s, s + window)))
                progress.advance(task)
    else:
        for s in starts:
            results.append(_window_row(s, measure(s, s + window)))

    if heatmap is not None and heatmap.suffix.lower() == ".nrrd":
        from ..viz import save_heatmap_nrrd

        sp = spacing or batch.meta.get("spacing_mm") or (1.0, 1.0)
        save_heatmap_nrrd(heatmap, heat, spacing_mm=sp)
    elif heatmap is not None:
        from ..viz import overlay_heatmap, render_heatmap, save_png

        rgb = overlay_heatmap(frames[n // 2], heat) if overlay else render_heatmap(heat)
        save_png(heatmap, rgb)

    if video is not None:
        from ..viz import SideBySideVideoWriter

        vw = window if window is not None else min(n, max(min_frames(fs, band), round(2 * fs)))
        stream = StreamingEnergy(frames.shape[1:], fs=fs, window=vw, band=band, inclusive=inclusive)
        bar = _progress(n, "video")
        with SideBySideVideoWriter(video, fs=fs) as writer:
            if bar is not None:
                progress, desc = bar
                with progress:
                    task = progress.add_task(desc, total=n)
                    for f in frames:
                        if stream.push(f).ready:
                            writer.write(f, stream.heatmap, stream.metric)
                        progress.advance(task)
            else:
                for f in frames:
                    if stream.push(f).ready:
                        writer.write(f, stream.heatmap, stream.metric)

    if json_output:
        echo_json(
            {
                "metric": metric,
                "fs": float(fs),
                "frames": int(n),
                "band": [band[0], band[1]],
                "windows": results,
                "method": est.method,
                "f_vib_hz": est.f_vib_hz,
                "stderr": est.stderr,
            }
        )
        return
    h, w = frames.shape[1:]
    print(f"input   {batch.meta.get('path', input)}: {n} frames of {h}x{w} at {fs:g} Hz")
    print(f"band    {band[0]:g}-{band[1]:g} Hz")
    print(f"method  {est.method} (f_vib {est.f_vib_hz:.4g} Hz)")
    print(f"E_avg   {metric:.6g} +- {est.stderr:.2g}")
    if results:
        print(f"windows of {window} frames (start: E_avg)")
        for r in results:
            print(f"  {r['start']:>6d}: {r['metric']:.6g}")
    if heatmap is not None:
        print(f"heatmap {heatmap}")
    if video is not None:
        print(f"video   {video}")


def _window_row(start: int, est) -> dict:
    if est.method == "paper":
        return {"start": int(start), "metric": est.energy}
    return {
        "start": int(start),
        "metric": est.energy,
        "f_vib_hz": est.f_vib_hz,
        "stderr": est.stderr,
    }


def register(app: typer.Typer) -> None:
    """Add ``vibalign energy`` to ``app``."""
    app.command("energy")(energy)
