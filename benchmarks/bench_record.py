"""Cost of recording to an HDF5 session file (issue 5, section 5).

Writes ``--acquisitions`` windows of T = 60 frames of 480 x 640 uint8 (speckle-like
synthetic B-mode with a vibrating band), each with its float64 heatmap, through
``H5SessionWriter.add`` -- exactly what ``restore`` and ``vibalign record`` do per
position -- and reports, side by side in one run, for each filter (none, lzf, gzip 1,
gzip 4) with and without ``fsync``:

* ms per ``add`` (the time the acquisition loop is blocked per window),
* ms per frame and the sustained frame rate to disk (frames / total write time),
* the file size per frame (compression ratio).

Target: sustained >= 60 frames/s to disk.  Writes ``benchmarks/results/record.json`` and
prints a table.  Files go to ``--dir`` (default: a temporary folder on the same disk as
the results) and are deleted.

    python benchmarks/bench_record.py [--acquisitions 8] [--dir /tmp]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.ndimage import gaussian_filter

from vibalign import FrameBatch, Pose
from vibalign.energy import bandpass_energy, energy_metric
from vibalign.session import Acquisition, H5SessionWriter, open_session

T, H, W, FS = 60, 480, 640, 30.0
TARGET_FPS = 60.0
CASES = [
    ("none", None, 1, False),
    ("none+fsync", None, 1, True),
    ("lzf", "lzf", 1, False),
    ("gzip1", "gzip", 1, False),
    ("gzip4", "gzip", 4, False),
    ("gzip1+fsync", "gzip", 1, True),
    ("lzf+fsync", "lzf", 1, True),
]


def speckle_window(seed: int) -> np.ndarray:
    """(T, H, W) uint8 frames: log-compressed, axially smoothed Rayleigh speckle."""
    rng = np.random.default_rng(seed)
    amp = np.abs(rng.normal(size=(H, W)) + 1j * rng.normal(size=(H, W)))
    amp = gaussian_filter(amp, sigma=(2.0, 0.8))
    base = 255 * np.clip(np.log1p(8 * amp) / np.log1p(8 * amp.max()), 0, 1)
    t = np.arange(T) / FS
    out = np.empty((T, H, W), np.uint8)
    band = slice(200, 230)
    for i in range(T):
        img = base + rng.normal(0, 3, size=(H, W))
        img[band] += 25 * np.sin(2 * np.pi * 2.0 * t[i])
        out[i] = np.clip(img, 0, 255).astype(np.uint8)
    return out


def run_case(folder: Path, windows, heats, name, comp, level, fsync) -> dict:
    path = folder / f"bench-{name}.h5"
    path.unlink(missing_ok=True)
    w = H5SessionWriter(path, compression=comp, compression_level=level, fsync=fsync)
    w.begin({"bench": name}, {"band": [1.5, 2.5]})
    add_ms = []
    for i, (frames, heat) in enumerate(zip(windows, heats, strict=True)):
        acq = Acquisition(
            index=i,
            pose=Pose(),
            position=0.0,
            energy=energy_metric(heat),
            heatmap=heat,
            frames=FrameBatch(frames, FS, timestamps=(i * T + np.arange(T)) / FS),
        )
        t0 = time.perf_counter()
        w.add(acq)
        add_ms.append(1e3 * (time.perf_counter() - t0))
    t0 = time.perf_counter()
    w.end("ok", "bench")
    end_ms = 1e3 * (time.perf_counter() - t0)
    size = path.stat().st_size
    with open_session(path) as sf:
        assert sf.n_frames == T * len(windows) and sf.complete
    path.unlink()
    # the first add creates the file: report it apart from the steady state
    steady = add_ms[1:] if len(add_ms) > 1 else add_ms
    total_s = sum(steady) / 1e3
    n_frames = T * len(steady)
    return {
        "case": name,
        "compression": comp,
        "level": level if comp == "gzip" else None,
        "fsync": fsync,
        "first_add_ms": add_ms[0],
        "add_ms_median": float(np.median(steady)),
        "add_ms_max": float(np.max(steady)),
        "ms_per_frame": 1e3 * total_s / n_frames,
        "sustained_fps": n_frames / total_s,
        "end_ms": end_ms,
        "bytes_per_frame": size / (T * len(windows)),
        "raw_bytes_per_frame": H * W + (H * W * 8) / T,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--acquisitions", type=int, default=8)
    ap.add_argument("--dir", type=Path, default=None)
    args = ap.parse_args()
    root = Path(__file__).resolve().parent
    results_dir = root / "results"
    results_dir.mkdir(exist_ok=True)
    n_windows = max(2, args.acquisitions)
    windows = [speckle_window(s) for s in range(min(n_windows, 4))]
    windows = [windows[i % len(windows)] for i in range(n_windows)]
    heats = [bandpass_energy(f, fs=FS) for f in windows]
    rows = []
    with tempfile.TemporaryDirectory(dir=args.dir or results_dir) as tmp:
        for name, comp, level, fsync in CASES:
            rows.append(run_case(Path(tmp), windows, heats, name, comp, level, fsync))
    print(f"recording {n_windows} windows of {T} x {H} x {W} uint8 + float64 heatmap")
    print(
        f"{'case':<13} {'add ms':>8} {'max ms':>8} {'ms/frame':>9} {'fps':>8} "
        f"{'kB/frame':>9} {'ratio':>6}"
    )
    for r in rows:
        print(
            f"{r['case']:<13} {r['add_ms_median']:8.1f} {r['add_ms_max']:8.1f} "
            f"{r['ms_per_frame']:9.2f} {r['sustained_fps']:8.0f} "
            f"{r['bytes_per_frame'] / 1e3:9.1f} "
            f"{r['raw_bytes_per_frame'] / r['bytes_per_frame']:6.2f}"
        )
    default = next(r for r in rows if r["case"] == "gzip1+fsync")
    out = {
        "frames_per_window": T,
        "frame_shape": [H, W],
        "windows": n_windows,
        "target_fps": TARGET_FPS,
        "default_case": "gzip1+fsync",
        "default_meets_target": default["sustained_fps"] >= TARGET_FPS,
        "cases": rows,
        "machine": {
            "platform": platform.platform(),
            "cpus": os.cpu_count(),
            "load": os.getloadavg(),
        },
    }
    (results_dir / "record.json").write_text(json.dumps(out, indent=2) + "\n")
    print(
        f"default (gzip 1 + fsync): {default['sustained_fps']:.0f} fps sustained "
        f"(target {TARGET_FPS:g}) -> {results_dir / 'record.json'}"
    )


if __name__ == "__main__":
    main()
