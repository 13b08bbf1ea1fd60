"""Speed of the vibration-energy heatmap (issue 2, section 7).

Measures, side by side in one run, at T = 60 frames of 480 x 640 (float32 and uint8
input): the literal reference method (FFT, mask, inverse FFT), the fast method
(restricted DFT as one float64 matrix product), the memory floor (one ``numpy.sum`` pass
over the same array) and the ``StreamingEnergy`` cost per pushed frame (window 60).
Also the crossover between the matrix product and an rfft as the band widens, which sets
``_MATMUL_MAX_BINS``.

Writes ``benchmarks/results/energy.json`` and prints a table.  Timings are medians over
``--repeats`` runs; on a shared machine run it when the load is low (``uptime``).

    python benchmarks/bench_energy.py [--repeats 5] [--no-crossover] [--device cuda]
                                      [--stream-baseline OLD_STREAMING_PY]

``--device cuda`` adds the CuPy path of ``bandpass_energy(device="cuda")`` (frames copied
to the GPU in their own dtype, heatmap copied back, both included), side by side with the
CPU's fast method in the same run.

``--stream-baseline`` loads another version of ``vibalign/energy/_streaming.py`` (e.g.
``git show main:src/vibalign/energy/_streaming.py > /tmp/old_streaming.py``) and times its
``StreamingEnergy.push`` beside the current one on the same frames, in alternating runs of
40 pushes (ratio = median of the ratios of adjacent runs, so a load change hits both).
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import time
from pathlib import Path

import numpy as np

from vibalign.energy import (
    StreamingEnergy,
    StreamingVibrationEnergy,
    _core,
    band_bins,
    bandpass_energy,
    vibration_energy,
)

T, H, W, FS, BAND = 60, 480, 640, 30.0, (1.5, 2.5)
TARGETS = {
    "fast_vs_reference": 20.0,
    "fast_vs_floor": 3.0,
    "stream_ms_per_frame": 1.0,
    "tracked_vs_fast": 2.0,
}


def _median_ms(fn, repeats: int) -> float:
    fn()  # warm-up (page faults, caches, FFT plans)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def _frames(dtype, *, t=T, h=H, w=W, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = np.arange(t) / FS
    x = rng.normal(120.0, 25.0, (t, h, w)).astype(np.float32)
    x += (10.0 * np.sin(2 * np.pi * 2.0 * n)).astype(np.float32)[:, None, None]
    if dtype == np.uint8:
        return np.clip(x, 0, 255).astype(np.uint8)
    return x.astype(dtype)


def bench_batch(dtype, repeats: int) -> dict:
    x = _frames(dtype)
    ref_ms = _median_ms(
        lambda: bandpass_energy(x, fs=FS, band=BAND, method="reference"), max(1, min(repeats, 3))
    )
    fast_ms = _median_ms(lambda: bandpass_energy(x, fs=FS, band=BAND), repeats)
    floor_ms = _median_ms(lambda: np.sum(x), repeats)
    # the tracked metric side by side with the fast paper method (issue 14): interleaved
    # pairs, so that a load change hits both; the ratio is the median of the pair ratios
    pairs = []
    vibration_energy(x, fs=FS, band=BAND)
    for _ in range(2 * repeats + 1):
        t0 = time.perf_counter()
        bandpass_energy(x, fs=FS, band=BAND)
        t1 = time.perf_counter()
        vibration_energy(x, fs=FS, band=BAND)
        t2 = time.perf_counter()
        pairs.append((t1 - t0, t2 - t1))
    pairs_a = np.array(pairs)
    fast2_ms = 1e3 * float(np.median(pairs_a[:, 0]))
    tracked_ms = 1e3 * float(np.median(pairs_a[:, 1]))
    tracked_ratio = float(np.median(pairs_a[:, 1] / pairs_a[:, 0]))
    a = bandpass_energy(x, fs=FS, band=BAND)
    b = bandpass_energy(x, fs=FS, band=BAND, method="reference")
    return {
        "dtype": np.dtype(dtype).name,
        "reference_ms": ref_ms,
        "fast_ms": fast_ms,
        "floor_ms": floor_ms,
        "fast_vs_reference": ref_ms / fast_ms,
        "fast_vs_floor": fast_ms / floor_ms,
        "tracked_ms": tracked_ms,
        "fast_again_ms": fast2_ms,
        "tracked_vs_fast": tracked_ratio,
        "max_rel_diff": float(np.max(np.abs(a - b)) / np.max(np.abs(b))),
        "bytes": int(x.nbytes),
    }


def bench_vibration_stream(method: str, pushes: int = 60) -> dict:
    """StreamingVibrationEnergy on uint8 frames: per push (re-track amortised) and estimate."""
    x = _frames(np.uint8, t=T + pushes, seed=2)
    times = np.arange(T + pushes) / FS
    s = StreamingVibrationEnergy((H, W), fs=FS, window=T, band=BAND, method=method)
    if method == "lockin":
        tr = np.arange(-1.0, (T + pushes) / FS + 1.0, 0.01)
        s.push_reference(tr, 10.0 * np.sin(2 * np.pi * 2.0 * tr))
    s.extend(x[:T], times[:T])
    t0 = time.perf_counter()
    for i in range(T, T + pushes):
        s.push(x[i], times[i])
    push_ms = 1e3 * (time.perf_counter() - t0) / pushes
    t0 = time.perf_counter()
    _ = s.estimate
    return {"method": method, "push_ms": push_ms, "estimate_ms": 1e3 * (time.perf_counter() - t0)}


def bench_stream(dtype, repeats: int, pushes: int = 240, kernels: str = "auto") -> dict:
    x = _frames(dtype, t=T + pushes, seed=1)
    per_push, per_push_metric, worst = [], [], []
    for _ in range(max(1, min(repeats, 3))):
        s = StreamingEnergy((H, W), fs=FS, window=T, band=BAND, kernels=kernels)
        s.extend(x[:T])
        steps = []
        t_all = time.perf_counter()
        for f in x[T : T + pushes // 2]:
            t0 = time.perf_counter()
            s.push(f)
            steps.append(time.perf_counter() - t0)
        per_push.append((time.perf_counter() - t_all) / (pushes // 2))
        t_all = time.perf_counter()
        for f in x[T + pushes // 2 :]:
            t0 = time.perf_counter()
            s.push(f)
            _ = s.metric
            steps.append(time.perf_counter() - t0)
        per_push_metric.append((time.perf_counter() - t_all) / (pushes - pushes // 2))
        worst.append(max(steps))
    t0 = time.perf_counter()
    _ = s.heatmap
    heat_ms = 1e3 * (time.perf_counter() - t0)
    resync_ms = _median_ms(s._resync, max(1, min(repeats, 3)))  # exact recompute from ring
    return {
        "kernels": s.kernels,
        "resync_ms": resync_ms,
        "resync_every": s.resync_every,
        "resync_amortised_ms": resync_ms / s.resync_every,
        "dtype": np.dtype(dtype).name,
        "push_ms": 1e3 * float(np.median(per_push)),
        "push_and_metric_ms": 1e3 * float(np.median(per_push_metric)),
        "worst_push_ms": 1e3 * float(np.median(worst)),
        "heatmap_ms": heat_ms,
    }


def _load_streaming(path: str):
    """Import a ``_streaming.py`` file as a module of ``vibalign.energy`` (relative imports)."""
    spec = importlib.util.spec_from_file_location("vibalign.energy._streaming_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def bench_stream_vs_baseline(path: str, dtype, rounds: int = 15, run: int = 40) -> dict:
    """Per-push time of the current and a baseline StreamingEnergy, side by side.

    They alternate in runs of ``run`` pushes (a live view pushes one stream at a time, so
    each keeps its own state in the cache during its run); the ratio is the median of the
    ratios of adjacent runs, so a load change hits both.
    """
    base_cls = _load_streaming(path).StreamingEnergy
    old = base_cls((H, W), fs=FS, window=T, band=BAND, resync_every=10**9)
    return _alternate(old, dtype, rounds=rounds, run=run)


def bench_stream_kernels(dtype, rounds: int = 15, run: int = 40) -> dict:
    """The numpy push (baseline) and the compiled one (current), side by side."""
    old = StreamingEnergy((H, W), fs=FS, window=T, band=BAND, resync_every=10**9, kernels="numpy")
    return {
        "baseline": "numpy",
        "current": "numba",
        **_alternate(old, dtype, rounds=rounds, run=run, kernels="numba"),
    }


def _alternate(old, dtype, *, rounds: int, run: int, kernels: str = "auto") -> dict:
    x = _frames(dtype, t=T + 120, seed=3)  # 120 distinct frames after the fill, reused
    new = StreamingEnergy((H, W), fs=FS, window=T, band=BAND, resync_every=10**9, kernels=kernels)
    new.extend(x[:T])
    old.extend(x[:T])
    pairs, k = [], 0
    for _ in range(rounds):
        times = []
        for s in (old, new):
            t0 = time.perf_counter()
            for i in range(k, k + run):
                s.push(x[T + i % 120])
            times.append((time.perf_counter() - t0) / run)
        k += run
        pairs.append(times)
    pa = np.array(pairs)
    return {
        "dtype": np.dtype(dtype).name,
        "pushes": rounds * run,
        "baseline_ms": 1e3 * float(np.median(pa[:, 0])),
        "current_ms": 1e3 * float(np.median(pa[:, 1])),
        "current_vs_baseline": float(np.median(pa[:, 1] / pa[:, 0])),
        "max_rel_diff": float(np.max(np.abs(new.heatmap - old.heatmap) / old.heatmap)),
    }


def bench_device(device: str, repeats: int) -> list[dict]:
    """``bandpass_energy(device=...)`` next to the CPU fast method, interleaved."""
    rows = []
    for dtype in (np.float32, np.uint8):
        x = _frames(dtype)
        on_cpu = bandpass_energy(x, fs=FS, band=BAND)
        on_dev = bandpass_energy(x, fs=FS, band=BAND, device=device)  # warm-up (plans, pools)
        pairs = []
        for _ in range(2 * repeats + 1):
            t0 = time.perf_counter()
            bandpass_energy(x, fs=FS, band=BAND)
            t1 = time.perf_counter()
            bandpass_energy(x, fs=FS, band=BAND, device=device)
            t2 = time.perf_counter()
            pairs.append((t1 - t0, t2 - t1))
        pa = np.array(pairs)
        rows.append(
            {
                "dtype": np.dtype(dtype).name,
                "device": device,
                "cpu_ms": 1e3 * float(np.median(pa[:, 0])),
                "device_ms": 1e3 * float(np.median(pa[:, 1])),
                "cpu_vs_device": float(np.median(pa[:, 0] / pa[:, 1])),
                "max_rel_diff_vs_cpu": float(np.max(np.abs(on_dev - on_cpu)) / np.max(on_cpu)),
            }
        )
    return rows


def bench_crossover(repeats: int) -> list[dict]:
    """Matrix product vs rfft (both float64, from float32 input) as the band widens."""
    h, w = 120, 160
    rows = []
    for t in (60, 600):
        x = _frames(np.float32, t=t, h=h, w=w, seed=2).reshape(t, h * w)
        rf = _median_ms(lambda x=x: np.fft.rfft(x.astype(np.float64), axis=0), repeats)
        for hi in (2.5, 5.0, 10.0, 14.0):
            bins = band_bins(t, FS, (1.5, hi))
            mat = _core.dft_matrix(bins, t)
            mm = _median_ms(lambda x=x, mat=mat: _core._project(x, mat), repeats)
            rows.append(
                {"T": t, "band": [1.5, hi], "bins": int(bins.size), "matmul_ms": mm, "rfft_ms": rf}
            )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-crossover", action="store_true")
    ap.add_argument("--device", choices=("cpu", "cuda"), default="cpu")
    ap.add_argument("--stream-baseline", metavar="PATH", help="another _streaming.py to compare")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "energy.json"))
    args = ap.parse_args()

    load_before = os.getloadavg()
    batch = [bench_batch(d, args.repeats) for d in (np.float32, np.uint8)]
    kernel_names = ["numpy"] + (["numba"] if importlib.util.find_spec("numba") else [])
    stream = [
        bench_stream(d, args.repeats, kernels=k)
        for k in kernel_names
        for d in (np.uint8, np.float32)
    ]
    vs_kernels = (
        [bench_stream_kernels(d) for d in (np.uint8, np.float32)] if "numba" in kernel_names else []
    )
    vib_stream = [bench_vibration_stream(m) for m in ("tracked", "lockin")]
    cross = [] if args.no_crossover else bench_crossover(args.repeats)
    dev = bench_device(args.device, args.repeats) if args.device != "cpu" else []
    vs_base = []
    if args.stream_baseline:
        vs_base = [
            bench_stream_vs_baseline(args.stream_baseline, d) for d in (np.uint8, np.float32)
        ]
    result = {
        "shape": [T, H, W],
        "fs": FS,
        "band": list(BAND),
        "repeats": args.repeats,
        "targets": TARGETS,
        "batch": batch,
        "streaming": stream,
        "vibration_streaming": vib_stream,
        "crossover": cross,
        "device": dev,
        "streaming_vs_baseline": vs_base,
        "streaming_numba_vs_numpy": vs_kernels,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "python": platform.python_version(),
            "numpy": np.__version__,
            "loadavg_before": load_before,
            "loadavg_after": os.getloadavg(),
        },
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")

    print(
        f"T={T}, {H}x{W}, band {BAND} Hz at {FS:g} Hz; median of {args.repeats}; "
        f"load {load_before[0]:.2f} -> {os.getloadavg()[0]:.2f}"
    )
    print(
        f"{'input':8} {'reference':>10} {'fast':>8} {'floor':>8} {'ref/fast':>9} "
        f"{'fast/floor':>10} {'max rel diff':>12}"
    )
    for r in batch:
        print(
            f"{r['dtype']:8} {r['reference_ms']:8.1f}ms {r['fast_ms']:6.1f}ms "
            f"{r['floor_ms']:6.1f}ms {r['fast_vs_reference']:8.1f}x "
            f"{r['fast_vs_floor']:9.2f}x {r['max_rel_diff']:12.1e}"
        )
    print(
        f"targets: ref/fast >= {TARGETS['fast_vs_reference']:g}x, fast/floor <= "
        f"{TARGETS['fast_vs_floor']:g}x, streaming <= {TARGETS['stream_ms_per_frame']:g} ms"
    )
    print(
        f"{'stream':8} {'kernels':>7} {'push':>8} {'push+metric':>12} {'worst push':>11} "
        f"{'heatmap':>8} {'resync (every N)':>18}"
    )
    for r in stream:
        print(
            f"{r['dtype']:8} {r['kernels']:>7} {r['push_ms']:6.2f}ms "
            f"{r['push_and_metric_ms']:10.2f}ms {r['worst_push_ms']:9.2f}ms "
            f"{r['heatmap_ms']:6.2f}ms "
            f"{r['resync_ms']:8.1f}ms ({r['resync_every']}) = {r['resync_amortised_ms']:.3f}ms/push"
        )
    print(f"{'tracked':8} {'tracked':>8} {'fast':>8} {'tracked/fast (median of pairs)':>31}")
    for r in batch:
        fast = r["fast_again_ms"]
        print(
            f"{r['dtype']:8} {r['tracked_ms']:6.1f}ms {fast:6.1f}ms "
            f"{r['tracked_vs_fast']:12.2f}x  (target <= {TARGETS['tracked_vs_fast']:g}x)"
        )
    if vib_stream:
        print(f"{'vib stream':10} {'push':>8} {'estimate':>9}")
        for r in vib_stream:
            print(f"{r['method']:10} {r['push_ms']:6.2f}ms {r['estimate_ms']:7.1f}ms")
    if cross:
        print("crossover (120x160, float32 input):   T  bins   matmul     rfft")
        for r in cross:
            print(
                f"  band {r['band'][0]:g}-{r['band'][1]:g} Hz{'':18}{r['T']:4d} {r['bins']:4d} "
                f"{r['matmul_ms']:7.1f}ms {r['rfft_ms']:7.1f}ms"
            )
    for r in dev:
        print(
            f"{r['device']} {r['dtype']:8} cpu {r['cpu_ms']:6.1f}ms device {r['device_ms']:6.1f}ms "
            f"cpu/device {r['cpu_vs_device']:5.2f}x  max rel diff {r['max_rel_diff_vs_cpu']:.1e}"
        )
    for r in vs_kernels:
        print(
            f"push {r['dtype']:8} numpy {r['baseline_ms']:5.2f}ms numba {r['current_ms']:5.2f}ms "
            f"numba/numpy {r['current_vs_baseline']:4.2f}x ({r['pushes']} pushes each, "
            f"alternating runs)  max rel diff {r['max_rel_diff']:.1e}"
        )
    for r in vs_base:
        print(
            f"push {r['dtype']:8} baseline {r['baseline_ms']:5.2f}ms "
            f"current {r['current_ms']:5.2f}ms current/baseline {r['current_vs_baseline']:4.2f}x "
            f"({r['pushes']} pushes each, alternating runs)  max rel diff {r['max_rel_diff']:.1e}"
        )
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
