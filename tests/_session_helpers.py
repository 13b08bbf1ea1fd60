"""Synthetic acquisitions for the session tests (no simulator needed)."""

from __future__ import annotations

import numpy as np

from vibalign import FrameBatch, Pose
from vibalign.energy import bandpass_energy, energy_metric
from vibalign.session import Acquisition


def synthetic_frames(i: int, *, t: int = 20, shape=(12, 16), fs: float = 10.0, dtype=np.uint8):
    """A window of frames with a 2 Hz flicker whose amplitude depends on ``i``."""
    rng = np.random.default_rng(i)
    tt = np.arange(t) / fs
    amp = 40.0 * np.exp(-(((i - 4) / 3.0) ** 2))
    base = rng.uniform(60, 120, size=shape)
    frames = base[None] + amp * np.sin(2 * np.pi * 2.0 * tt)[:, None, None]
    frames = frames + rng.normal(0, 2, size=(t, *shape))
    hi = np.iinfo(dtype).max
    frames = np.clip(np.rint(frames), 0, hi).astype(dtype)
    return FrameBatch(frames, fs, timestamps=i * t / fs + tt, meta={"window": i})


def synthetic_acquisition(i: int, **kw) -> Acquisition:
    batch = synthetic_frames(i, **kw)
    heat = bandpass_energy(batch.frames, fs=batch.fs)
    return Acquisition(
        index=i,
        pose=Pose.from_rotvec([0.0, 0.5 * i, 0.0], [0.0, 0.0, 0.1 * i]),
        position=0.5 * i,
        energy=energy_metric(heat),
        heatmap=heat,
        frames=batch,
        state="search",
        command_requested=0.5,
        command_sent=0.5,
        move_made=0.49,
        clipped=i == 3,
        timestamp=float(batch.timestamps[-1]),
        truth={"offset_mm": 2.0 - 0.5 * i},
        extra={"pose_commanded": Pose.from_rotvec([0.0, 0.5 * i + 0.01, 0.0], [0, 0, 0])},
    )
