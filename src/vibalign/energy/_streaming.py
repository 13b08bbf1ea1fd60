"""Band energy over a sliding window of pushed frames (a sliding DFT of the in-band bins)."""

from __future__ import annotations

import math

import numpy as np
from scipy.linalg import blas

from .._errors import ConfigError, InputError
from ._core import (
    _bin_weights,
    _check_bins,
    _project,
    band_bins,
    dft_matrix,
    to_grey,
    validate_band,
    validate_fs,
    validate_shape,
)
from ._vibration import _taper_rows

# Pixels per block of a push: the block's float64 frame difference (256 kB) stays in the
# L2 cache between its conversion and its use (measured at 480 x 640: 20480-61440 were
# equally fast, 8192-10000 slower from the per-call overhead).
_PUSH_BLOCK = 32768
# Elements per BLAS axpy call.  OpenBLAS splits an axpy of more than 10 000 elements over
# threads, which is much slower on a loaded machine; 8192 keeps every call single-threaded.
_AXPY_CHUNK = 8192
# Exact integer difference of two frames of an unsigned ring dtype (no float rounding).
_INT_DIFF = {np.dtype(np.uint8): np.int16, np.dtype(np.uint16): np.int32}

#: The push's implementations: "numba" (compiled, one pass), "numpy" (BLAS axpy in
#: blocks) or "auto" (numba for images of at least _AUTO_MIN_PIXELS when it imports).
PUSH_KERNELS = ("auto", "numba", "numpy")
# Below this many pixels "auto" stays with numpy: importing numba and loading the cached
# kernel (0.5-1 s once per process, about 1 s more per frame dtype when not cached) costs
# more than a small image's pushes save.
_AUTO_MIN_PIXELS = 1 << 16

__all__ = ["StreamingEnergy"]


def _push_kernel(kernels: str, n_pixels: int):
    """The compiled update for ``kernels`` (None: the numpy path)."""
    if kernels not in PUSH_KERNELS:
        raise InputError(f"kernels must be one of {', '.join(PUSH_KERNELS)}, got {kernels!r}")
    if kernels == "numpy" or (kernels == "auto" and n_pixels < _AUTO_MIN_PIXELS):
        return None
    try:
        from ._numba_push import sliding_dft_update
    except ImportError:
        if kernels == "auto":
            return None
        raise ConfigError(
            "kernels='numba' needs numba: pip install 'vibalign[fast]' (or kernels='numpy')"
        ) from None
    return sliding_dft_update


def _all_finite(flat: np.ndarray) -> bool:
    """Whether a float frame has no NaN or inf: max and min propagate NaN and an inf is one
    of them (two SIMD reductions, half the time of one pairwise sum)."""
    return math.isfinite(np.maximum.reduce(flat)) and math.isfinite(np.minimum.reduce(flat))


class StreamingEnergy:
    """The vibration-energy heatmap of the last ``window`` frames, updated per frame.

    After each :meth:`push`, :attr:`heatmap` equals
    ``bandpass_energy(last_window_frames, fs=fs, band=band, inclusive=inclusive)``.

    Algorithm: for each in-band rfft bin ``k`` it keeps ``Y_k = sum_m x_m e^{-i 2 pi k m / N}``
    over the absolute frame indices ``m`` of the current window (``N = window``).  That
    differs from the window's own DFT coefficient only by the phase factor
    ``e^{i 2 pi k s / N}`` (``s`` = index of the window's first frame), which leaves
    ``|X_k|`` -- all the energy needs -- unchanged.  A push of frame ``m`` replaces frame
    ``m - N`` (same phase), so ``Y_k += (x_m - x_{m-N}) e^{-i 2 pi k m / N}``: O(K * H * W)
    per push, independent of the window length.  A ring buffer holds the last ``N`` frames,
    frame ``m`` in slot ``m mod N``; every ``resync_every`` pushes ``Y`` is recomputed exactly
    from the ring (one matrix product), so rounding errors cannot accumulate.

    Parameters
    ----------
    shape : (2,) tuple of int
        ``(H, W)`` of the frames.
    fs : float
        Frame rate in Hz.
    window : int
        Number of frames ``N`` the heatmap describes.
    band : (2,) tuple of float
        ``(f_low, f_high)`` in Hz.
    inclusive : bool
        Band-edge rule, as in :func:`bandpass_energy`.
    resync_every : int, optional
        Exact recomputation period in pushes (default: ``10 * window``; any multiple of
        the window keeps the amortised cost O(K * H * W)).  Between resyncs the recursion
        alone stays within 1e-6 of the exact energy even over 10 000 pushes (tested); the
        resync only bounds the worst case.
    channel_order : {"rgb", "bgr"}
        Channel order of colour frames ``(H, W, 3)``.
    taper : {None, "hann"}
        ``"hann"``: the heatmap is :func:`~vibalign.energy.tapered_band_energy` of the
        window (``vibration_energy(method="tapered")``) instead of the paper's.  The
        periodic Hann taper is three neighbouring DFT bins in frequency
        (``X_w(k) = X(k) / 2 - (X(k-1) + X(k+1)) / 4``), so the sliding DFT keeps the bins
        around each tapered bin and combines them, with the window's phase, when the
        heatmap is read: exact, at about three times the state of one bin.
    kernels : {"auto", "numba", "numpy"}
        Implementation of :meth:`push`: ``"numba"`` a compiled single pass over the pixels
        (needs ``vibalign[fast]``; compiled once per frame dtype and cached on disk),
        ``"numpy"`` BLAS updates in cache-sized blocks, ``"auto"`` (default) numba when it
        is installed and the image has at least 65 536 pixels.  Both give the same energy
        to about 1e-12; their speeds are in docs/energy.md ("Speed").

    Attributes
    ----------
    count : int
        Frames pushed since creation or :meth:`reset`.
    ready : bool
        Whether ``window`` frames have been pushed.
    """

    def __init__(
        self,
        shape,
        *,
        fs: float,
        window: int,
        band=(1.5, 2.5),
        inclusive: bool = False,
        resync_every: int | None = None,
        channel_order: str = "rgb",
        taper: str | None = None,
        kernels: str = "auto",
    ) -> None:
        h, w = validate_shape(shape)
        self._update = _push_kernel(kernels, h * w)
        self.kernels = "numpy" if self._update is None else "numba"
        self.fs = validate_fs(fs)
        self.band = validate_band(band, fs=self.fs)
        if int(window) != window or window < 2:
            raise InputError(f"window must be an integer >= 2 frames, got {window!r}")
        self.window = int(window)
        self.inclusive = bool(inclusive)
        self.shape = (h, w)
        self.channel_order = channel_order
        if taper not in (None, "hann"):
            raise InputError(f"taper must be None or 'hann', got {taper!r}")
        if taper is not None and self.inclusive:
            raise InputError(
                "inclusive is the paper's band-edge rule; taper='hann' keeps the bins whose "
                "main lobe fits the band: give one or the other"
            )
        self.taper = taper
        if taper is None:
            bins = band_bins(self.window, self.fs, self.band, inclusive=self.inclusive)
            _check_bins(bins, self.window, self.fs, self.band, self.inclusive)
        else:
            tbins, _rows, self._taper_weights = _taper_rows(self.window, self.fs, self.band)
            bins = np.unique(np.concatenate([tbins - 1, tbins, tbins + 1]))
            # where bins k-1, k, k+1 of each tapered bin k sit in the state
            self._taper_index = np.searchsorted(bins, np.stack([tbins - 1, tbins, tbins + 1]))
        if resync_every is None:
            resync_every = 10 * self.window
        if int(resync_every) != resync_every or resync_every < 1:
            raise InputError(f"resync_every must be a positive integer, got {resync_every!r}")
        self.resync_every = int(resync_every)
        self._bins = bins
        self._weights = _bin_weights(bins, self.window)
        self._mat = dft_matrix(bins, self.window)  # (2K, N): cos rows then sin rows
        phase = 2.0 * np.pi * np.outer(bins, np.arange(self.window)) / self.window
        self._cos = np.cos(phase)  # (K, N): phase of slot j for bin k
        self._sin = np.sin(phase)
        # per slot, contiguous: what the compiled update takes for each bin
        self._slot_cos = np.ascontiguousarray(self._cos.T)
        self._slot_neg_sin = np.ascontiguousarray(-self._sin.T)
        self.reset()

    # -- state ---------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget every pushed frame."""
        k = self._bins.size
        n_pix = self.shape[0] * self.shape[1]
        self.count = 0
        self._since_sync = 0
        self._ring: np.ndarray | None = None  # allocated at the first push (its dtype)
        self._re = np.zeros((k, n_pix))
        self._im = np.zeros((k, n_pix))
        self._diff = np.empty(min(n_pix, _PUSH_BLOCK))  # scratch buffers of push()
        self._int_diff: np.ndarray | None = None
        self._heat: np.ndarray | None = None

    @property
    def ready(self) -> bool:
        """True once ``window`` frames have been pushed."""
        return self.count >= self.window

    @property
    def start(self) -> int:
        """Index (0-based, counted since reset) of the oldest frame in the window."""
        return max(0, self.count - self.window)

    # -- pushing -------------------------------------------------------------------------
    def _frame(self, frame) -> np.ndarray:
        x = np.asarray(frame)
        if x.ndim == 3 and x.shape[-1] == 3:
            x = to_grey(x, channel_order=self.channel_order)
        if x.shape != self.shape:
            raise InputError(
                f"frame has shape {x.shape}, expected {self.shape} (or {(*self.shape, 3)})"
            )
        if x.dtype == bool or not (
            np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)
        ):
            raise InputError(f"frame must be real-valued, got dtype {x.dtype}")
        return x

    def _ensure_ring(self, dtype: np.dtype) -> None:
        if self._ring is None:
            keep = dtype if dtype in (np.uint8, np.uint16, np.float32) else np.float64
            self._ring = np.zeros((self.window, *self.shape), dtype=keep)
        elif not np.can_cast(dtype, self._ring.dtype, casting="safe"):
            self._ring = self._ring.astype(np.float64)

    def push(self, frame) -> StreamingEnergy:
        """Add one frame ``(H, W)`` (or ``(H, W, 3)`` colour); returns ``self``."""
        x = self._frame(frame)
        self._ensure_ring(x.dtype)
        slot = self.count % self.window
        flat = x.reshape(-1)
        old = self._ring[slot].reshape(-1)
        # NaN/inf would poison the state: check before anything changes
        if np.issubdtype(x.dtype, np.floating) and not _all_finite(flat):
            raise InputError("frame contains non-finite values (NaN or inf); clean it first")
        if self._update is not None:
            self._update(
                flat, old, self._re, self._im, self._slot_cos[slot], self._slot_neg_sin[slot]
            )
        else:
            self._push_numpy(x, flat, old, slot)
        self.count += 1
        self._since_sync += 1
        self._heat = None
        if self._since_sync >= self.resync_every and self.ready:
            self._resync()
        return self

    def _push_numpy(self, x, flat, old, slot) -> None:
        int_diff = _INT_DIFF.get(self._ring.dtype) if np.issubdtype(x.dtype, np.integer) else None
        if int_diff is not None and (self._int_diff is None or self._int_diff.dtype != int_diff):
            self._int_diff = np.empty(self._diff.size, dtype=int_diff)
        # Y_k += d * e^{-i 2 pi k slot / N} as BLAS axpy: a fused multiply-add in one call,
        # where numpy needs a product temporary and a second pass (at 480 x 640 the two
        # updates took 0.33 ms against 0.60 ms, in blocks of 8192).  What remains is mostly
        # memory traffic: the two float64 state arrays (2 x 2.4 MB), read and written once.
        coef = [
            (self._re[i], self._cos[i, slot], self._im[i], -self._sin[i, slot])
            for i in range(self._bins.size)
        ]
        axpy, diff, step, chunk = blas.daxpy, self._diff, _PUSH_BLOCK, _AXPY_CHUNK
        for a in range(0, flat.size, step):
            b = min(a + step, flat.size)
            new_b, old_b = flat[a:b], old[a:b]
            d = diff[: b - a]
            if int_diff is not None:
                # integer subtraction, then one conversion: cheaper than a casting subtract
                di = self._int_diff[: b - a]
                np.subtract(new_b, old_b, out=di, dtype=int_diff)
                np.copyto(d, di)
            else:
                np.subtract(new_b, old_b, out=d, dtype=np.float64)  # exact for float32 frames
            old_b[...] = new_b  # the ring slot takes the new frame
            for re, c, im, s in coef:
                for o in range(0, b - a, chunk):
                    m = min(chunk, b - a - o)
                    if c:
                        axpy(diff, re, m, c, o, 1, a + o)
                    if s:
                        axpy(diff, im, m, s, o, 1, a + o)

    def extend(self, frames) -> StreamingEnergy:
        """Push every frame of a ``(n, H, W)`` (or ``(n, H, W, 3)``) block in order."""
        for frame in np.asarray(frames):
            self.push(frame)
        return self

    def _resync(self) -> None:
        ring = self._ring.reshape(self.window, -1)
        proj = _project(ring, self._mat)
        k = self._bins.size
        self._re = proj[:k].copy()
        self._im = -proj[k:]
        self._since_sync = 0

    # -- results -------------------------------------------------------------------------
    def _require_ready(self) -> None:
        if not self.ready:
            raise InputError(
                f"StreamingEnergy has {self.count} of {self.window} frames; "
                "push more (check .ready) before reading the heatmap"
            )

    def _tapered_heat(self) -> np.ndarray:
        # the window's own coefficients X_k = Y_k e^{i 2 pi k s / N} (s: its first frame),
        # the mean's (bin 0) left out as tapered_band_energy removes it
        n = self.window
        phase = 2.0 * np.pi * ((self._bins * self.start) % n) / n
        c, s = np.cos(phase), np.sin(phase)
        heat = np.zeros(self._re.shape[1])
        for j, weight in enumerate(self._taper_weights):
            xr = np.zeros_like(heat)
            xi = np.zeros_like(heat)
            for idx, gain in zip(self._taper_index[:, j], (-0.25, 0.5, -0.25), strict=True):
                if self._bins[idx] == 0:
                    continue
                re, im = self._re[idx], self._im[idx]
                xr += gain * (c[idx] * re - s[idx] * im)
                xi += gain * (s[idx] * re + c[idx] * im)
            heat += weight * (xr * xr + xi * xi)
        return heat

    @property
    def heatmap(self) -> np.ndarray:
        """(H, W) ndarray of float64: band energy of the last ``window`` frames."""
        self._require_ready()
        if self._heat is None and self.taper is not None:
            heat = self._tapered_heat().reshape(self.shape)
            heat.flags.writeable = False
            self._heat = heat
        if self._heat is None:
            heat = np.zeros(self._re.shape[1])
            tmp = np.empty_like(heat)
            for i, wk in enumerate(self._weights / self.window):
                np.multiply(self._re[i], self._re[i], out=tmp)
                tmp += self._im[i] ** 2
                heat += wk * tmp if wk != 1.0 else tmp
            heat = heat.reshape(self.shape)
            heat.flags.writeable = False
            self._heat = heat
        return self._heat

    @property
    def metric(self) -> float:
        """E_avg (eq. 3) of the current heatmap (computed without forming it)."""
        self._require_ready()
        if self._heat is not None or self.taper is not None:
            return float(self.heatmap.mean())
        total = 0.0
        for i, wk in enumerate(self._weights):
            re, im = self._re[i], self._im[i]
            # einsum, not BLAS dot: no worker threads (slow on a loaded machine)
            total += wk * (np.einsum("i,i->", re, re) + np.einsum("i,i->", im, im))
        return float(total / (self.window * self._re.shape[1]))

    def __repr__(self) -> str:
        return (
            f"StreamingEnergy(shape={self.shape}, fs={self.fs:g}, window={self.window}, "
            f"band={self.band}, taper={self.taper!r}, kernels={self.kernels!r}, "
            f"count={self.count})"
        )
