"""Latency from a new frame to the dashboard page (issue 12, section 4).

A synthetic 30 Hz source (speckle-like uint8 B-mode with a band flickering at 2 Hz,
paced by the wall clock, like a frame grabber) feeds a :class:`vibalign.monitor.Monitor`
(streaming energy on every frame, window 60) whose dashboard is served on 127.0.0.1
and opened in headless chromium (Playwright, Debian's /usr/bin/chromium).  For every
frame the page draws, it records ``Date.now() - wall``, where ``wall`` is the
``time.time()`` at which the frame came out of the source (same machine, same clock);
the benchmark adds how long that frame had waited in the source since its capture (the
source keeps only its newest frame, like a grabber: a late reader loses frames, counted
as dropped, instead of building a backlog).  So the *age* covers the wait, the energy
update, the heatmap, the encoding, the websocket and the page's decoding and drawing
into the canvas (the screen shows it at the next refresh, up to 16 ms later at 60 Hz,
not included).

Cases, side by side in one run: 480 x 640 (the target), 240 x 320, and 480 x 640 with
websocket compression on (uvicorn's default; the dashboard turns it off).  Also measured:
the server side alone (source -> message encoded), the fraction of frames the page drew,
``GET /api/state`` round trips while frames stream, and while a simulated restoration
runs in the monitor's thread (page responsiveness).

Target: median and 95th percentile of the age <= 100 ms at 30 Hz and 480 x 640.  Writes
``benchmarks/results/monitor_latency.json`` and prints a table.

    python benchmarks/bench_monitor_latency.py [--seconds 15] [--warmup 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from vibalign import FrameBatch
from vibalign.control import RestoreConfig
from vibalign.hardware._worlds import World, sim_world
from vibalign.hardware.base import FrameSource
from vibalign.monitor import Monitor, MonitorSettings
from vibalign.web import WebServer
from vibalign.web._app import encode_update

FS = 30.0
TARGET_MS = 100.0
CASES = [
    ("480x640", (480, 640), False),
    ("240x320", (240, 320), False),
    ("480x640+deflate", (480, 640), True),  # uvicorn's default compression, for comparison
]
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


class PacedSpeckle(FrameSource):
    """Frames at ``fs`` in wall time: speckle plus a band flickering at 2 Hz.

    Like a frame grabber that keeps only its newest frame: a reader that comes late gets
    the newest frame already captured (the ones it missed are dropped and counted), and
    ``lateness[i]`` is how long the ``i``-th delivered frame had waited since its capture.
    """

    def __init__(self, shape, fs=FS, seed=0):
        h, w = shape
        rng = np.random.default_rng(seed)
        base = np.abs(rng.normal(size=(h, w)) + 1j * rng.normal(size=(h, w)))
        base = 255 * np.clip(np.log1p(8 * base) / np.log1p(8 * base.max()), 0, 1)
        n = int(fs)  # one second of frames, cycled (2 Hz fits exactly)
        self.frames = np.empty((n, h, w), np.uint8)
        band = slice(h // 2 - h // 16, h // 2 + h // 16)
        for i in range(n):
            img = base + rng.normal(0, 3, size=(h, w))
            img[band] *= 1.0 + 0.25 * np.sin(2 * np.pi * 2.0 * i / fs)
            self.frames[i] = np.clip(img, 0, 255)
        self._fs, self._shape = fs, (h, w)
        self._k = 0  # next frame to capture
        self._t0 = None
        self.lateness: list[float] = []
        self.dropped = 0

    def connect(self):
        pass

    def close(self):
        pass

    @property
    def is_connected(self):
        return True

    @property
    def fs(self):
        return self._fs

    @property
    def frame_shape(self):
        return self._shape

    def acquire(self, n_frames):
        if self._t0 is None:
            self._t0 = time.monotonic()
        out, ts = [], []
        for _ in range(n_frames):
            now = time.monotonic()
            newest = int((now - self._t0) * self._fs)  # last frame already captured
            if newest > self._k:  # late: skip to the newest, the others are lost
                self.dropped += newest - self._k
                self._k = newest
            due = self._t0 + self._k / self._fs
            if due > now:
                time.sleep(due - now)
            self.lateness.append(max(0.0, time.monotonic() - due))
            out.append(self.frames[self._k % len(self.frames)])
            ts.append(due)
            self._k += 1
        return FrameBatch(np.stack(out), self._fs, np.array(ts))


def run_case(ctx, shape, *, seconds, warmup, deflate=False):
    source = PacedSpeckle(shape)
    # the simulator's probe and motor: the probe never moves here, the motor runs
    sim = sim_world(preset="small").sim
    world = World(sim.robot, source, sim.vibrator, kind="bench", clock=time.monotonic)
    mon = Monitor(world, RestoreConfig(), settings=MonitorSettings(chunk_frames=1))
    server_ms, encode_ms = [], []

    def server_side(update):  # called after the publisher encoded the same frame
        server_ms.append((time.time() - update.wall) * 1e3)

    srv = WebServer(mon, port=0, ws_deflate=deflate).start()
    mon.subscribe(server_side, heatmap=True)
    mon.start()
    page = ctx.new_page()
    page.goto(srv.url)
    page.wait_for_function("window.__vibalign.frames > 0", timeout=60_000)
    time.sleep(warmup)
    page.evaluate("window.__vibalign.latencies = []; window.__vibalign.latencyIndex = []")
    frames0, drawn0 = mon.frames, page.evaluate("window.__vibalign.frames")
    dropped0 = source.dropped
    n_server0 = len(server_ms)
    state_ms = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        t = time.perf_counter()
        with urllib.request.urlopen(srv.url + "api/state", timeout=10) as r:
            r.read()
        state_ms.append((time.perf_counter() - t) * 1e3)
        time.sleep(0.5)
    got = page.evaluate("[window.__vibalign.latencies, window.__vibalign.latencyIndex]")
    lat, idx = np.array(got[0], float), np.array(got[1], int)
    # frame age when drawn = wait in the grabber + delivery -> page (update.index counts
    # the frames delivered, so frame index i is the i-th delivered one)
    late_ms = np.array(source.lateness, float) * 1e3
    age = lat + late_ms[np.clip(idx - 1, 0, late_ms.size - 1)]
    dropped = source.dropped - dropped0
    frames = mon.frames - frames0
    drawn = page.evaluate("window.__vibalign.frames") - drawn0
    # the encoding alone, on a frame of this case (the heatmap is ready by now)
    sample = {}
    mon.subscribe(lambda u: u.heatmap is not None and sample.setdefault("u", u), heatmap=True)
    while "u" not in sample:
        time.sleep(0.01)
    for _ in range(20):
        t = time.perf_counter()
        encode_update(sample["u"])
        encode_ms.append((time.perf_counter() - t) * 1e3)
    page.close()
    mon.shutdown()
    mon.join(10)
    srv.stop()
    srv_lat = np.array(server_ms[n_server0:], float)
    return {
        "shape": list(shape),
        "fs": FS,
        "seconds": seconds,
        "frames_produced": int(frames),
        "frames_drawn": int(drawn),
        "drawn_fraction": float(drawn / frames) if frames else None,
        "source_dropped": int(dropped),
        "age_ms": _stats(age),  # capture -> drawn: the figure the target applies to
        "page_ms": _stats(lat),  # delivered by the source -> drawn
        "server_ms": _stats(srv_lat),
        "encode_ms": _stats(np.array(encode_ms)),  # a frame with its heat overlay
        "api_state_ms": _stats(np.array(state_ms)),
        "meets_target": bool(
            age.size and np.median(age) <= TARGET_MS and np.percentile(age, 95) <= TARGET_MS
        ),
    }


def during_restoration(ctx, *, timeout_s=120.0):
    """``GET /api/state`` round trips and page updates while a simulated restoration runs.

    The simulator (small preset) drifts 2.5 mm at t = 4 s; ``--auto`` restores it in the
    monitor's thread while this polls the API every 0.1 s.
    """
    from vibalign.monitor import SimDrift

    w = sim_world(seed=21, preset="small")
    mon = Monitor(
        w,
        RestoreConfig(),
        settings=MonitorSettings(auto=True, pace=True),
        drift=SimDrift([(4.0, 2.5, 0.0, 0.0)]),
    )
    srv = WebServer(mon, port=0).start()
    mon.start(duration_s=600)
    page = ctx.new_page()
    page.goto(srv.url)
    during, seen_restoring, drawn = [], False, None
    t_start = t_end = None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        t = time.perf_counter()
        with urllib.request.urlopen(srv.url + "api/state", timeout=10) as r:
            status = json.loads(r.read())["status"]
        ms = (time.perf_counter() - t) * 1e3
        if status == "restoring":
            if not seen_restoring:
                seen_restoring, t_start = True, time.monotonic()
                drawn = page.evaluate("window.__vibalign.frames")
            during.append(ms)
        elif seen_restoring:
            t_end = time.monotonic()
            drawn = page.evaluate("window.__vibalign.frames") - drawn
            break
        time.sleep(0.1)
    page.close()
    mon.shutdown()
    mon.join(10)
    srv.stop()
    restorations = [s.status for s in mon.restorations]
    return {
        "restorations": restorations,
        "restoration_wall_s": (t_end - t_start) if t_end else None,
        "page_updates_during": drawn if t_end else None,
        "api_state_ms_during": _stats(np.array(during)),
    }


def _stats(x):
    if not x.size:
        return None
    return {
        "n": int(x.size),
        "median": float(np.median(x)),
        "p95": float(np.percentile(x, 95)),
        "p99": float(np.percentile(x, 99)),
        "max": float(x.max()),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=15.0, help="measured seconds per case")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds ignored per case")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/results/monitor_latency.json"))
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or "/usr/bin/chromium"
    results = {}
    with tempfile.TemporaryDirectory() as profile, sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            profile, executable_path=chromium, headless=True, args=FLAGS
        )
        for name, shape, deflate in CASES:
            results[name] = run_case(
                ctx, shape, seconds=args.seconds, warmup=args.warmup, deflate=deflate
            )
        restoring = during_restoration(ctx)
        ctx.close()
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    med = {name: r["age_ms"]["median"] for name, r in results.items()}
    ratio = med["480x640"] / med["240x320"]
    deflate_ratio = med["480x640+deflate"] / med["480x640"]
    out = {
        "benchmark": "monitor_latency",
        "target_ms": TARGET_MS,
        "cases": results,
        "median_ratio_480x640_vs_240x320": ratio,
        "median_ratio_deflate_vs_none": deflate_ratio,
        "during_restoration": restoring,
        "machine": {
            "platform": platform.platform(),
            "python": platform.python_version(),
            "cpus": os.cpu_count(),
            "loadavg": load,
            "threads": threading.active_count(),
        },
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=2))
    print(f"frame -> page latency at {FS:g} Hz (ms; age = captured -> drawn in the canvas)")
    print(f"{'case':16s} {'age med':>8s} {'p95':>7s} {'p99':>7s} {'max':>7s} {'server med':>11s} "
          f"{'encode':>7s} {'drawn':>6s} {'dropped':>8s} {'/api/state':>11s}")  # fmt: skip
    for name, r in results.items():
        ag, sv = r["age_ms"], r["server_ms"]
        print(
            f"{name:16s} {ag['median']:8.1f} {ag['p95']:7.1f} {ag['p99']:7.1f} {ag['max']:7.1f} "
            f"{sv['median']:11.1f} {r['encode_ms']['median']:7.1f} "
            f"{100 * r['drawn_fraction']:5.0f}% {r['source_dropped']:8d} "
            f"{r['api_state_ms']['median']:10.1f}"
        )
    print(
        f"median ratios: 480x640 / 240x320 {ratio:.2f}, deflate / none {deflate_ratio:.2f}; "
        f"load average {load}"
    )
    st = restoring["api_state_ms_during"]
    if st and restoring["restoration_wall_s"]:
        print(
            f"during a simulated restoration ({restoring['restoration_wall_s']:.1f} s, "
            f"{restoring['restorations']}): GET /api/state median {st['median']:.1f} ms, "
            f"max {st['max']:.1f} ms over {st['n']} requests; the page drew "
            f"{restoring['page_updates_during']} updates"
        )
    print(f"results: {args.out}")


if __name__ == "__main__":
    main()
