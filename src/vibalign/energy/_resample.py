"""Resampling frames with non-uniform timestamps onto a uniform time grid."""

from __future__ import annotations

import math

import numpy as np

from .._errors import InputError
from ._core import _as_frames, validate_fs

__all__ = ["resample_uniform"]


def resample_uniform(frames, timestamps, fs: float):
    """Linearly interpolate frames taken at ``timestamps`` onto a uniform grid at ``fs``.

    Parameters
    ----------
    frames : (T, H, W) or (T, H, W, 3) array_like
        Frames in acquisition order (colour is turned to grey, see ``to_grey``).
    timestamps : (T,) array_like of float
        Acquisition time of each frame in seconds; strictly increasing.
    fs : float
        Target frame rate in Hz.

    Returns
    -------
    frames_uniform : (N, H, W) ndarray
        float32 for float32 input, float64 otherwise.
    t_uniform : (N,) ndarray of float64
        ``timestamps[0] + n / fs`` for every instant inside the recorded span.
    """
    fs = validate_fs(fs)
    x = _as_frames(frames)
    ts = np.asarray(timestamps, dtype=np.float64)
    if ts.ndim != 1 or ts.shape[0] != x.shape[0]:
        raise InputError(
            f"timestamps must be a (T,) array with one time per frame; got shape {ts.shape} "
            f"for {x.shape[0]} frames"
        )
    if not np.all(np.isfinite(ts)):
        raise InputError("timestamps contain non-finite values; give times in seconds")
    if not np.all(np.diff(ts) > 0):
        i = int(np.argmax(np.diff(ts) <= 0))
        raise InputError(
            f"timestamps must be strictly increasing; timestamps[{i + 1}]={ts[i + 1]:g} s "
            f"<= timestamps[{i}]={ts[i]:g} s (sort the frames or drop duplicates)"
        )
    span = ts[-1] - ts[0]
    n = math.floor(span * fs * (1 + 1e-12) + 1e-9) + 1
    t_uniform = ts[0] + np.arange(n) / fs
    t_uniform = np.minimum(t_uniform, ts[-1])
    idx = np.clip(np.searchsorted(ts, t_uniform, side="right") - 1, 0, ts.size - 2)
    a = (t_uniform - ts[idx]) / (ts[idx + 1] - ts[idx])
    dtype = np.float32 if x.dtype == np.float32 else np.float64
    a = a.astype(dtype)[:, None, None]
    lo = x[idx].astype(dtype, copy=False)
    hi = x[idx + 1].astype(dtype, copy=False)
    out = lo + a * (hi - lo)
    return out, t_uniform
