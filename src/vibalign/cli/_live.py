"""``vibalign energy --live DEVICE``: the running vibration-energy metric of a capture."""

from __future__ import annotations

import json
import math
import sys
import time
from collections import deque
from typing import Any

import numpy as np

from .._errors import FrameTimeoutError, InputError, SourceEndedError
from .._json import json_safe
from .._types import FrameBatch, Status

__all__ = ["live_energy"]


def _open_source(device, *, fps, roi, source=None):
    if source is not None:
        return source
    from ..hardware import open_frame_source

    return open_frame_source(device, fps=fps, roi=roi)


def _open_publisher(igtl_out):
    if igtl_out is None:
        return None
    from ..hardware.igtl import IgtlPublisher, parse_host_port

    if hasattr(igtl_out, "send_heatmap"):
        return igtl_out
    host, port = parse_host_port(igtl_out) if isinstance(igtl_out, str) else igtl_out
    return IgtlPublisher(host, port)


def live_energy(
    device,
    *,
    window: int = 60,
    hop: int | None = None,
    band=(1.5, 2.5),
    roi=None,
    video=None,
    fps: float | None = None,
    json_output: bool = False,
    duration: float | None = None,
    max_frames: int | None = None,
    source=None,
    display: bool | None = None,
    igtl_out=None,
    metric: str = "paper",
    vibrator=None,
) -> dict[str, Any]:
    """Stream a capture device through :class:`~vibalign.energy.StreamingEnergy`.

    Frames are read one by one from the source :func:`~vibalign.hardware.open_frame_source`
    opens (a capture device or video file, or ``igtl://HOST:PORT[/DEVICE]``); every ``hop``
    frames (once ``window`` frames are in) the metric E_avg of the last ``window`` frames
    is computed and shown on stderr (a rich live line on a terminal, plain lines
    otherwise), and published over OpenIGTLink when ``igtl_out`` is given.  The run ends
    after ``duration`` seconds of frames or ``max_frames`` frames, when a video file ends,
    or on Ctrl-C.

    Parameters
    ----------
    device : int or str
        Capture device index, ``/dev/videoN`` path, a video file, or
        ``igtl://HOST:PORT[/DEVICE]``.
    window : int
        Frames per heatmap.
    hop : int, optional
        Frames between metric updates (default: ``window // 4``, at least 1).
    band : (2,) tuple of float
        Pass band in Hz.
    roi : (4,) tuple of int, optional
        ``(x, y, w, h)`` pixels of the captured frame to keep (the ultrasound image).
    video : str or Path, optional
        Also write an MP4 of ``[B-mode | heatmap]`` (one picture per frame after the
        first window).
    fps : float, optional
        Frame rate to request and assume (Hz); default: what the device reports.
    json_output : bool
        Print one JSON object on stdout at the end (else a one-line summary).
    duration : float, optional
        Seconds of frames to read (``frames / fs``).
    max_frames : int, optional
        Frames to read.
    source : FrameSource, optional
        Use this source instead of opening ``device`` (tests, simulator).
    display : bool, optional
        Force the rich live display on or off (default: on when stderr is a terminal).
    igtl_out : str or (host, port) or IgtlPublisher, optional
        Serve OpenIGTLink there (``"HOST:PORT"``, loopback when the host is left out): the
        heatmap (IMAGE, with the B-mode's geometry when the source knows it) and E_avg
        (STRING) at every update.
    metric : {"paper", "tracked", "lockin", "tapered"}
        ``paper`` / ``tapered``: :class:`~vibalign.energy.StreamingEnergy` (``tapered``
        with ``taper="hann"``); ``tracked`` / ``lockin``:
        :class:`~vibalign.energy.StreamingVibrationEnergy` (``lockin`` reads the motor
        readback of ``vibrator`` every metric update).
    vibrator : Vibrator, optional
        Needed by ``metric="lockin"``.

    Returns
    -------
    summary : dict
        The batch command's keys -- ``metric`` (E_avg of the last ``window`` frames,
        computed by :func:`~vibalign.energy.bandpass_energy` on exactly those frames;
        None when fewer came in), ``fs``, ``frames``, ``band``, ``windows`` (``{"start",
        "metric"}`` per update) -- and the live ones: ``device, window, hop, metrics``
        (list of ``{"frame", "t", "energy"}``), ``last``, ``max``, ``dropped``, ``late``,
        ``duplicated``, ``effective_fs``, ``status``.
    """
    from ..energy import MeasureSettings, StreamingEnergy, measure, measure_heatmap, validate_band

    window = int(window)
    if window < 2:
        raise InputError(f"--window must be at least 2 frames, got {window}")
    hop = max(1, window // 4) if hop is None else int(hop)
    if hop < 1:
        raise InputError(f"--hop must be at least 1 frame, got {hop}")
    band = validate_band(band)
    if max_frames is not None and int(max_frames) < 1:
        raise InputError(f"--frames must be at least 1, got {max_frames}")
    if metric not in ("paper", "tracked", "lockin", "tapered"):
        raise InputError(f"--metric must be paper, tracked, lockin or tapered, got {metric!r}")
    if metric == "lockin" and vibrator is None:
        raise InputError(
            "--metric lockin live needs the vibrator's readback; use --metric tracked here"
        )
    if roi is not None:
        roi = tuple(int(v) for v in roi)
    src = _open_source(device, fps=fps, roi=roi, source=source)
    publisher = _open_publisher(igtl_out)
    served = "{}:{}".format(*publisher.address) if publisher is not None else None
    if served and not json_output:
        print(f"vibalign: serving OpenIGTLink on {served}", file=sys.stderr)
    # a capture opened here crops the ROI itself; a given source is measured inside it
    metric_roi = roi if source is not None else None
    settings = MeasureSettings(
        band=band,
        roi=metric_roi,
        noise_band=None,
        window=window,
        metric="tapered" if metric == "tapered" else "paper",
    )
    metrics: list[dict[str, Any]] = []
    status = Status.OK
    frames = 0
    writer = None
    live = None
    show = sys.stderr.isatty() if display is None else bool(display)
    recent: deque = deque(maxlen=window)  # the frames of the final metric
    try:
        src.connect()
    except BaseException:
        if publisher is not None and publisher is not igtl_out:
            publisher.close()
        raise
    with src:
        fs = float(src.fs)
        if metric in ("paper", "tapered"):
            taper = "hann" if metric == "tapered" else None
            stream = StreamingEnergy(src.frame_shape, fs=fs, window=window, band=band, taper=taper)
        else:
            from ..energy import StreamingVibrationEnergy

            stream = StreamingVibrationEnergy(
                src.frame_shape, fs=fs, window=window, band=band, method=metric
            )
        t_last_ref = -math.inf
        if video is not None:
            from ..viz import SideBySideVideoWriter

            writer = SideBySideVideoWriter(video, fs=fs)
        heat = None
        last = None
        if show:
            from rich.console import Console
            from rich.live import Live

            live = Live(console=Console(stderr=True), refresh_per_second=8, transient=False)
            live.start()
        t_start = time.monotonic()
        try:
            while True:
                if max_frames is not None and frames >= max_frames:
                    break
                if duration is not None and frames / fs >= duration:
                    break
                try:
                    batch = src.acquire(1)
                except SourceEndedError:
                    status = Status.SOURCE_ENDED
                    break
                except FrameTimeoutError as exc:
                    status = Status.FRAME_TIMEOUT
                    print(f"vibalign: warning: {exc}", file=sys.stderr)
                    break
                frame = batch.frames[0]
                if metric in ("paper", "tapered"):
                    stream.push(frame)
                else:
                    ts = batch.timestamps
                    t_frame = float(ts[0]) if ts is not None else frames / fs
                    if metric == "lockin":
                        ref_t, ref_a = vibrator.readback(t_last_ref)
                        keep = ref_t > t_last_ref
                        if keep.any():
                            stream.push_reference(ref_t[keep], ref_a[keep])
                            t_last_ref = float(ref_t[keep][-1])
                    stream.push(frame, t_frame)
                recent.append(frame)
                frames += 1
                if stream.ready and (frames - window) % hop == 0:
                    heat = stream.heatmap
                    last = measure_heatmap(heat, settings, fs=fs, n_frames=window).energy
                    t = float(batch.timestamps[0]) if batch.timestamps is not None else frames / fs
                    metrics.append({"frame": frames, "t": t, "energy": last})
                    if publisher is not None:
                        from ..hardware.igtl import heatmap_geometry

                        publisher.send_heatmap(heat, **heatmap_geometry(src))
                        publisher.send_energy(last)
                    stats = getattr(src, "stats", {})
                    line = (
                        f"E_avg {last:10.4g}  frame {frames:6d}  "
                        f"dropped {stats.get('dropped', 0)}  "
                        f"duplicated {stats.get('duplicated', 0)}"
                    )
                    if stats.get("late"):
                        line += f"  late {stats['late']}"
                    if live is not None:
                        live.update(line)
                    elif not json_output:
                        print(line, file=sys.stderr)
                if writer is not None and heat is not None:
                    writer.write(frame, heat, metric=last)
        except KeyboardInterrupt:
            status = Status.INTERRUPTED
        finally:
            if live is not None:
                live.stop()
            if writer is not None:
                writer.close()
            if publisher is not None:
                publisher.send_state(status)
                if publisher is not igtl_out:
                    publisher.close()
        stats = dict(getattr(src, "stats", {}))
    energies = [m["energy"] for m in metrics]
    final = None
    if len(recent) == window and metric in ("paper", "tapered"):
        final = measure(FrameBatch(np.stack(recent), fs), settings).energy
    elif len(recent) == window:
        final = last  # the streaming tracked/lock-in value equals the batch one (1e-6)
    summary = {
        "metric": final,
        "method": metric,
        "fs": fs,
        "frames": frames,
        "band": list(band),
        "windows": [{"start": m["frame"] - window, "metric": m["energy"]} for m in metrics],
        "device": device if isinstance(device, (int, str)) else str(device),
        "window": window,
        "hop": hop,
        "roi": list(roi) if roi else None,
        "wall_s": time.monotonic() - t_start,
        "metrics": metrics,
        "last": energies[-1] if energies else None,
        "max": max(energies) if energies else None,
        "dropped": stats.get("dropped", 0),
        "late": stats.get("late", 0),
        "duplicated": stats.get("duplicated", 0),
        "effective_fs": stats.get("effective_fs"),
        "video": str(video) if video is not None else None,
        "igtl_out": served,
        "status": status,
    }
    if json_output:
        sys.stdout.write(json.dumps(json_safe(summary), allow_nan=False) + "\n")
        sys.stdout.flush()
    else:
        last_txt = f"{summary['last']:.4g}" if summary["last"] is not None else "n/a"
        print(
            f"{frames} frames at {fs:g} Hz, {len(metrics)} metrics, last E_avg {last_txt}, "
            f"dropped {summary['dropped']}, duplicated {summary['duplicated']} ({status})"
        )
    return summary
