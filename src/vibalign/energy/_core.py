"""Vibration energy of each pixel in a frequency band (paper section II, eqs. 1-3).

The paper's heatmap (eqs. 1-2) is, per pixel ``(i, j)``,

    S' = iFFT(M * FFT(S)),    E'_ij = sum_t |S'_t|^2,

with ``M`` the binary mask that keeps the frequencies ``f`` with ``f_low < |f| < f_high``.
By Parseval, ``sum_t |S'_t|^2 = (1/T) sum_k |M_k X_k|^2`` where ``X = FFT(S)``; for a real
signal ``|X_{T-k}| = |X_k|``, so every in-band bin ``0 < k < T/2`` counts twice.  The fast
method therefore only needs the few DFT coefficients inside the band, which it computes as
one matrix product ``(2K, T) @ (T, H*W)`` (cosine and sine rows), in float64.
"""

from __future__ import annotations

import contextlib
import contextvars
import math
from collections.abc import Sequence

import numpy as np

from .._errors import InputError

__all__ = [
    "band_bins",
    "bandpass_energy",
    "energy_metric",
    "frame_interval_jitter",
    "min_frames",
    "to_grey",
    "validate_band",
]

# ITU-R BT.601 luma weights (as OpenCV's RGB2GRAY / BGR2GRAY and PIL's "L" mode).
_LUMA_RGB = (0.299, 0.587, 0.114)

# A band edge closer than this (relative) to a bin frequency counts as "on the bin".
_EDGE_RTOL = 1e-9

# The fast method uses the matrix product while the band has at most
# _MATMUL_BINS_PER_LOG2T * log2(T) bins, else an rfft (measured with
# benchmarks/bench_energy.py --crossover rows: at T = 60 the product still wins with 24 bins,
# at T = 600 the two cost the same near 65 bins).
_MATMUL_BINS_PER_LOG2T = 6.0

# Elements (T * pixels) per chunk when converting non-float64 input to float64: about
# 4 MB of float64 (8192 pixels at T = 60), the fastest of 512..8192 pixels measured on the
# shared 2-core machine (uint8 and float32 input, 480 x 640 x 60).
_CHUNK_ELEMENTS = 8192 * 60
# Float32 input: blocks of 8192 pixels at T = 60 (about 2 MB of float32), the fastest of
# 2048..16384 measured the same way (benchmarks/bench_energy.py, 2026-12-16).
_CHUNK_ELEMENTS_F32 = 8192 * 60


def validate_band(band, *, fs: float | None = None) -> tuple[float, float]:
    """Check a frequency band ``(f_low, f_high)`` in Hz and return it as floats.

    Raises :class:`~vibalign.InputError` if the band is malformed, negative, not
    increasing, or (when ``fs`` is given) not below the Nyquist frequency ``fs / 2``.
    """
    try:
        lo, hi = (float(v) for v in band)
    except (TypeError, ValueError):
        raise InputError(f"band must be two numbers (f_low, f_high) in Hz, got {band!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise InputError(f"band must be finite, got ({lo}, {hi}); give e.g. band=(1.5, 2.5)")
    if lo < 0:
        raise InputError(f"band f_low must be >= 0 Hz, got {lo}; give e.g. band=(1.5, 2.5)")
    if not hi > lo:
        raise InputError(
            f"band must be increasing (f_low < f_high), got ({lo}, {hi}); give e.g. band=(1.5, 2.5)"
        )
    if fs is not None:
        fs = validate_fs(fs)
        if not fs > 2.0 * hi:
            raise InputError(
                f"fs={fs:g} Hz is too low for band ({lo:g}, {hi:g}) Hz: the frame rate must "
                f"exceed 2*f_high = {2 * hi:g} Hz (Nyquist); lower the band or give the true fps"
            )
    return lo, hi


def validate_shape(shape) -> tuple[int, int]:
    """Check a frame shape ``(H, W)`` in pixels."""
    try:
        h, w = (int(v) for v in shape)
    except (TypeError, ValueError):
        raise InputError(f"shape must be (H, W) in pixels, got {shape!r}") from None
    if h <= 0 or w <= 0:
        raise InputError(f"shape must be positive (H, W), got {shape!r}")
    return h, w


def validate_fs(fs) -> float:
    """Check a frame rate in Hz."""
    try:
        fs = float(fs)
    except (TypeError, ValueError):
        raise InputError(f"fs must be a frame rate in Hz, got {fs!r}") from None
    if not (math.isfinite(fs) and fs > 0):
        raise InputError(f"fs must be a positive, finite frame rate in Hz, got {fs}")
    return fs


def _on_or_inside(f: float, lo: float, hi: float, inclusive: bool) -> bool:
    on_lo = math.isclose(f, lo, rel_tol=_EDGE_RTOL, abs_tol=1e-12)
    on_hi = math.isclose(f, hi, rel_tol=_EDGE_RTOL, abs_tol=1e-12)
    if on_lo or on_hi:
        return inclusive
    return lo < f < hi


def band_bins(n_frames: int, fs: float, band=(1.5, 2.5), *, inclusive: bool = False):
    """Indices ``k`` of the rfft bins (frequency ``k * fs / T``) inside the band.

    A bin whose frequency equals a band edge (to a relative 1e-9) is kept only when
    ``inclusive`` is true: ``False`` gives the open interval of the paper,
    ``f_low < |f| < f_high``; ``True`` gives ``f_low <= |f| <= f_high``.

    Parameters
    ----------
    n_frames : int
        Window length ``T``.
    fs : float
        Frame rate in Hz.
    band : (2,) tuple of float
        ``(f_low, f_high)`` in Hz.
    inclusive : bool
        Whether a bin exactly on a band edge is in the band.

    Returns
    -------
    bins : (K,) ndarray of int
        Sorted bin indices, all in ``0 <= k <= T // 2``.
    """
    lo, hi = validate_band(band)
    t = int(n_frames)
    fs = float(fs)
    return np.array(
        [k for k in range(t // 2 + 1) if _on_or_inside(k * fs / t, lo, hi, inclusive)],
        dtype=np.intp,
    )


def _bin_weights(bins: np.ndarray, t: int) -> np.ndarray:
    """How often each rfft bin occurs in the full spectrum (1 for DC and Nyquist, else 2)."""
    w = np.full(bins.shape, 2.0)
    w[bins == 0] = 1.0
    if t % 2 == 0:
        w[bins == t // 2] = 1.0
    return w


def min_frames(fs: float, band=(1.5, 2.5), *, inclusive: bool = False) -> int:
    """The smallest window ``T`` (>= 2) that has at least one frequency bin in the band."""
    lo, hi = validate_band(band, fs=fs)
    fs = float(fs)
    # the bin spacing fs/T is below the band width once T > fs / (hi - lo)
    t_max = max(2, math.ceil(fs / (hi - lo)) + 2)
    for t in range(2, t_max + 1):
        if band_bins(t, fs, (lo, hi), inclusive=inclusive).size:
            return t
    return t_max  # pragma: no cover - unreachable by the spacing argument


def to_grey(frames, *, channel_order: str = "rgb", keep_dtype: bool = False) -> np.ndarray:
    """Convert colour frames ``(..., 3)`` to grey with the ITU-R BT.601 luma rule.

    ``Y = 0.299 R + 0.587 G + 0.114 B`` (as OpenCV's ``RGB2GRAY``/``BGR2GRAY``).
    ``channel_order`` says how the last axis is ordered: ``"rgb"`` (PyAV, PIL, matplotlib,
    the default) or ``"bgr"`` (OpenCV).  The result is float32 for float32 input and
    float64 otherwise; with ``keep_dtype`` integer input stays in its dtype, rounded to
    the nearest integer (as ``cvtColor`` does; what the file readers return).
    """
    x = np.asarray(frames)
    if x.shape[-1:] != (3,):
        raise InputError(f"colour frames must end with 3 channels, got shape {x.shape}")
    order = str(channel_order).lower()
    if order not in ("rgb", "bgr"):
        raise InputError(f"channel_order must be 'rgb' or 'bgr', got {channel_order!r}")
    w = np.array(_LUMA_RGB if order == "rgb" else _LUMA_RGB[::-1])
    if keep_dtype and np.issubdtype(x.dtype, np.integer) and x.ndim >= 2:
        out = np.empty(x.shape[:-1], dtype=x.dtype)
        info = np.iinfo(x.dtype)
        for i in range(x.shape[0]):  # frame by frame: no full float64 copy
            out[i] = np.clip(np.rint(x[i] @ w), info.min, info.max)
        return out
    dtype = np.float32 if x.dtype == np.float32 else np.float64
    return (x @ w.astype(dtype)).astype(dtype, copy=False)


def _as_frames(frames, *, channel_order: str = "rgb") -> np.ndarray:
    """Validate ``frames`` and return a (T, H, W) real array (colour converted to grey)."""
    x = np.asarray(frames)
    if x.dtype == bool or not (
        np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.floating)
    ):
        raise InputError(
            f"frames must be a real-valued array (uint8, uint16, float...), got dtype {x.dtype}"
        )
    if x.ndim == 4 and x.shape[-1] == 3:
        x = to_grey(x, channel_order=channel_order)
    elif x.ndim != 3:
        raise InputError(
            f"frames must have shape (T, H, W) or (T, H, W, 3) for colour, got shape {x.shape}"
        )
    if x.shape[0] < 2:
        raise InputError(f"frames must hold at least 2 frames over time, got {x.shape[0]}")
    if x.shape[1] == 0 or x.shape[2] == 0:
        raise InputError(f"frames must have a non-empty image size, got shape {x.shape}")
    if x.dtype == np.float16:
        x = x.astype(np.float32)
    return x


def _check_bins(bins: np.ndarray, t: int, fs: float, band, inclusive: bool) -> None:
    if bins.size == 0:
        need = min_frames(fs, band, inclusive=inclusive)
        raise InputError(
            f"a window of {t} frames at fs={fs:g} Hz has no frequency bin inside band "
            f"({band[0]:g}, {band[1]:g}) Hz (bin spacing fs/T = {fs / t:g} Hz); "
            f"use at least {need} frames"
        )


def _check_finite(heat: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Non-finite input turns into non-finite energies: check the small output only."""
    if not np.all(np.isfinite(heat)):
        if np.issubdtype(x.dtype, np.floating) and not np.all(np.isfinite(x)):
            bad = int(np.count_nonzero(~np.isfinite(x)))
            raise InputError(
                f"frames contain {bad} non-finite values (NaN or inf); "
                "clean or interpolate them first"
            )
        raise InputError("energy overflowed float64: rescale the frames (e.g. to 0..1)")
    return heat


def dft_matrix(bins: np.ndarray, t: int, *, dtype=np.float64) -> np.ndarray:
    """Rows ``cos(2 pi k n / T)`` then ``sin(2 pi k n / T)`` for each bin ``k``: (2K, T)."""
    n = np.arange(t)
    phase = 2.0 * np.pi * np.outer(bins, n) / t
    return np.concatenate([np.cos(phase), np.sin(phase)]).astype(dtype, copy=False)


_BLAS_CONTROLLER = None

# FFT worker threads for the simulator's batched transforms: all cores in a single
# process, one inside a parallel task (:func:`one_fft_worker`), where the tasks already
# take every core.  An explicit ``workers=-1`` overrides ``scipy.fft.set_workers``, so the
# simulator asks here instead.
_FFT_WORKERS: contextvars.ContextVar[int] = contextvars.ContextVar(
    "vibalign_fft_workers", default=-1
)


def fft_workers() -> int:
    """The ``workers`` argument for the simulator's ``scipy.fft`` calls (see above)."""
    return _FFT_WORKERS.get()


@contextlib.contextmanager
def one_fft_worker():
    """Within this context :func:`fft_workers` is 1 (and ``scipy.fft``'s default too)."""
    import scipy.fft

    token = _FFT_WORKERS.set(1)
    try:
        with scipy.fft.set_workers(1):
            yield
    finally:
        _FFT_WORKERS.reset(token)


def _one_blas_thread():
    """Context limiting BLAS to one thread (via threadpoolctl, when installed).

    The products here are small (2K rows, a cache-sized chunk of pixels) and memory-bound;
    measured on the shared 2-core machine, OpenBLAS's worker threads made them up to 30x
    slower under load and never faster (benchmarks/bench_energy.py).
    """
    global _BLAS_CONTROLLER
    if _BLAS_CONTROLLER is None:
        try:
            from threadpoolctl import ThreadpoolController

            _BLAS_CONTROLLER = ThreadpoolController()
        except ImportError:  # optional: without it BLAS keeps its own threading
            _BLAS_CONTROLLER = False
    if _BLAS_CONTROLLER is False:
        return contextlib.nullcontext()
    return _BLAS_CONTROLLER.limit(limits=1, user_api="blas")


def _project(x2d: np.ndarray, mat: np.ndarray) -> np.ndarray:
    """``mat @ x2d`` in float64 for any input dtype, chunked over pixels when converting."""
    with _one_blas_thread():
        return _project_chunks(x2d, mat)


def _project_chunks(x2d: np.ndarray, mat: np.ndarray) -> np.ndarray:
    if x2d.dtype == np.float64:
        return mat @ x2d
    if x2d.dtype == np.float32:
        return _project_float32(x2d, mat)
    n_pix = x2d.shape[1]
    step = max(64, _CHUNK_ELEMENTS // x2d.shape[0])
    out = np.empty((mat.shape[0], n_pix))
    buf = np.empty((x2d.shape[0], min(step, n_pix)))
    for a in range(0, n_pix, step):
        b = min(a + step, n_pix)
        chunk = buf[:, : b - a]
        np.copyto(chunk, x2d[:, a:b], casting="unsafe")
        np.matmul(mat, chunk, out=out[:, a:b])
    return out


def _project_float32(
    x2d: np.ndarray, mat: np.ndarray, weights=None, *, xp=np, step: int | None = None
):
    """``mat @ x2d`` for float32 input without a float64 copy of the frames.

    Per cache-sized block of pixels, each pixel's first frame is subtracted (in
    float32) and the product is a float32 matrix product: the rows of an in-band bin sum
    to zero, so the offset changes nothing but the rounding, and without it the float32
    sums carry the error of the large mean level (measured: <= 1e-6 of the reference,
    benchmarks/bench_energy.py).  The first frame, not the mean, because it costs no
    pass of its own; any per-pixel value inside the signal's range does.  A DC row gets
    its share of the offset back.

    With ``weights`` (``(K,)``, one per bin; ``mat`` = cosine rows then sine rows) the
    block's band power ``sum_k w_k (re_k^2 + im_k^2)`` is formed in float64 while the
    block is in the cache, and that ``(H*W,)`` sum is returned instead of the product.

    Written against the array module ``xp`` (numpy or CuPy, see :mod:`._xp`): ``x2d`` is
    an ``xp`` array, ``step`` the pixels per block (default: cache-sized; on a GPU one
    block of all pixels).
    """
    t, n_pix = x2d.shape
    step = max(64, _CHUNK_ELEMENTS_F32 // t) if step is None else max(1, int(step))
    m32 = xp.asarray(mat.astype(np.float32))
    rowsum_host = mat.sum(axis=1)
    has_dc = bool(np.any(np.abs(rowsum_host) > 1e-9 * t))
    rowsum = xp.asarray(rowsum_host)[:, None]
    k = mat.shape[0] // 2
    if weights is None:
        out = xp.empty((mat.shape[0], n_pix))
    else:
        weights = [float(v) for v in weights]
        out = xp.empty(n_pix)
        sq = xp.empty((mat.shape[0], min(step, n_pix)))
    buf = xp.empty((t, min(step, n_pix)), xp.float32)
    res = xp.empty((mat.shape[0], min(step, n_pix)), xp.float32)
    for a in range(0, n_pix, step):
        b = min(a + step, n_pix)
        chunk, r = buf[:, : b - a], res[:, : b - a]
        shift = x2d[0, a:b]
        xp.subtract(x2d[:, a:b], shift, out=chunk)
        xp.matmul(m32, chunk, out=r)
        if weights is None:
            out[:, a:b] = r
            if has_dc:
                out[:, a:b] += rowsum * shift.astype(xp.float64)[None, :]
            continue
        p = sq[:, : b - a]
        p[...] = r
        if has_dc:
            p += rowsum * shift.astype(xp.float64)[None, :]
        xp.multiply(p, p, out=p)
        blk = out[a:b]
        xp.add(p[0], p[k], out=blk)
        if weights[0] != 1.0:
            blk *= weights[0]
        for i in range(1, k):
            blk += weights[i] * (p[i] + p[k + i])
    return out


def _energy_xp(x: np.ndarray, bins: np.ndarray, xp, *, step: int | None = None) -> np.ndarray:
    """:func:`_energy_fast` on the device of the array module ``xp`` (numpy or CuPy).

    The frames go to the device in their own dtype (uint8 moves a quarter of float32's
    bytes) and become float32 there -- exact for 8- and 16-bit integers and float32 --
    then take the float32 path of :func:`_project_float32` in one block (``step``
    pixels per block if given).  Float64 and wider integers stay float64.  Returns the
    ``(H, W)`` float64 heatmap on the host.
    """
    with _one_blas_thread() if xp is np else contextlib.nullcontext():
        return _energy_xp_run(x, bins, xp, step)


def _energy_xp_run(x, bins, xp, step):
    from ._xp import to_host

    t, h, w = x.shape
    weights = _bin_weights(bins, t)
    x2d = xp.asarray(np.ascontiguousarray(x).reshape(t, h * w))
    exact32 = x.dtype == np.float32 or (np.issubdtype(x.dtype, np.integer) and x.itemsize <= 2)
    if bins.size <= _MATMUL_BINS_PER_LOG2T * math.log2(t) and exact32:
        x32 = x2d if x2d.dtype == xp.float32 else x2d.astype(xp.float32)
        heat = _project_float32(x32, dft_matrix(bins, t), weights, xp=xp, step=step or h * w)
    elif bins.size <= _MATMUL_BINS_PER_LOG2T * math.log2(t):
        proj = xp.asarray(dft_matrix(bins, t)) @ x2d.astype(xp.float64)
        k = bins.size
        heat = xp.asarray(weights) @ (proj[:k] ** 2 + proj[k:] ** 2)
    else:
        spec = xp.fft.rfft(x2d.astype(xp.float64), axis=0)[xp.asarray(bins)]
        heat = xp.asarray(weights) @ (spec.real**2 + spec.imag**2)
    return to_host(heat).reshape(h, w) / t


def _energy_fast(x: np.ndarray, bins: np.ndarray) -> np.ndarray:
    t, h, w = x.shape
    x2d = x.reshape(t, h * w)
    weights = _bin_weights(bins, t)
    if bins.size <= _MATMUL_BINS_PER_LOG2T * math.log2(t) and x.dtype == np.float32:
        with _one_blas_thread():  # the band power per cache-sized block (no (2K, N) array)
            heat = _project_float32(x2d, dft_matrix(bins, t), weights)
        heat /= t
        return heat.reshape(h, w)
    if bins.size <= _MATMUL_BINS_PER_LOG2T * math.log2(t):
        proj = _project(x2d, dft_matrix(bins, t))  # (2K, H*W): Re X_k, -Im X_k
        k = bins.size
        power = proj[:k] ** 2 + proj[k:] ** 2
    else:
        spec = np.fft.rfft(x2d.astype(np.float64, copy=False), axis=0)[bins]
        power = spec.real**2 + spec.imag**2
    heat = (weights @ power) / t
    return heat.reshape(h, w)


def _energy_reference(x: np.ndarray, fs: float, bins: np.ndarray) -> np.ndarray:
    """Eqs. 1-2 literally: FFT over time, binary mask on |f|, inverse FFT, sum of |S'|^2."""
    t = x.shape[0]
    spectrum = np.fft.fft(x.astype(np.float64, copy=False), axis=0)
    mask = np.zeros(t)
    mask[bins] = 1.0
    mask[(t - bins) % t] = 1.0  # the negative-frequency twins (-f has the same |f|)
    filtered = np.fft.ifft(mask[:, None, None] * spectrum, axis=0)
    return np.sum(filtered.real**2 + filtered.imag**2, axis=0)


def bandpass_energy(
    frames,
    *,
    fs: float,
    band=(1.5, 2.5),
    method: str = "fast",
    inclusive: bool = False,
    channel_order: str = "rgb",
    device: str = "cpu",
) -> np.ndarray:
    """Per-pixel vibration energy of the intensity series inside a frequency band.

    Parameters
    ----------
    frames : (T, H, W) or (T, H, W, 3) array_like
        Frames over time, any real dtype (uint8, uint16, float32, float64).  Colour frames
        are turned to grey with the ITU-R BT.601 luma rule (see :func:`to_grey`).
    fs : float
        Frame rate in Hz; must exceed ``2 * band[1]``.
    band : (2,) tuple of float
        ``(f_low, f_high)`` in Hz; the paper uses (1.5, 2.5) for a 2 Hz vibration.
    method : {"fast", "reference"}
        ``"reference"`` computes eqs. 1-2 literally (FFT, binary mask on ``|f|``, inverse
        FFT, sum of ``|S'_t|^2``).  ``"fast"`` gives the same numbers from the in-band DFT
        coefficients only (Parseval), computed as one matrix product in float64.
    inclusive : bool
        How a band edge lying exactly on a frequency bin ``k * fs / T`` is treated:
        ``False`` (default, as the paper writes it) keeps ``f_low < |f| < f_high``;
        ``True`` keeps ``f_low <= |f| <= f_high``.
    channel_order : {"rgb", "bgr"}
        Channel order of colour frames.
    device : {"cpu", "cuda"}
        Where the fast method runs: ``"cuda"`` uses CuPy on the current GPU (optional,
        ``pip install cupy-cuda12x``; float32 products with float64 band power, within
        1e-6 of the CPU), with the same code as the CPU path (see :mod:`._xp`).

    Returns
    -------
    heatmap : (H, W) ndarray of float64
        ``E'_ij = sum_t |S'_ij,t|^2`` in squared intensity units.

    Raises
    ------
    InputError
        Bad shape/dtype, fewer than 2 frames, a band at or above Nyquist, a window with no
        frequency bin in the band, or non-finite values.
    """
    fs = validate_fs(fs)
    lo, hi = validate_band(band, fs=fs)
    if method not in ("fast", "reference"):
        raise InputError(f"method must be 'fast' or 'reference', got {method!r}")
    from ._xp import array_module, check_device

    device = check_device(device)
    if device != "cpu" and method != "fast":
        raise InputError(f"device {device!r} runs method 'fast' only, got method {method!r}")
    xp = array_module(device)
    x = _as_frames(frames, channel_order=channel_order)
    t = x.shape[0]
    bins = band_bins(t, fs, (lo, hi), inclusive=inclusive)
    _check_bins(bins, t, fs, (lo, hi), inclusive)
    with np.errstate(invalid="ignore", over="ignore"):  # non-finite input: checked below
        if method == "reference":
            heat = _energy_reference(x, fs, bins)
        elif xp is not np:
            heat = _energy_xp(x, bins, xp)
        else:
            heat = _energy_fast(x, bins)
    return _check_finite(heat, x)


def validate_roi(roi, shape: tuple[int, int], *, name: str = "roi") -> tuple[int, int, int, int]:
    """Check a region of interest ``(x, y, w, h)`` in pixels against an image ``(H, W)``."""
    try:
        vals = [float(v) for v in roi]
    except (TypeError, ValueError):
        raise InputError(
            f"{name} must be four integers (x, y, w, h) in pixels, got {roi!r}"
        ) from None
    if len(vals) != 4 or not all(math.isfinite(v) and v == int(v) for v in vals):
        raise InputError(f"{name} must be four integers (x, y, w, h) in pixels, got {roi!r}")
    x, y, w, h = (int(v) for v in vals)
    height, width = int(shape[0]), int(shape[1])
    if x < 0 or y < 0 or w <= 0 or h <= 0 or x + w > width or y + h > height:
        raise InputError(
            f"{name} (x={x}, y={y}, w={w}, h={h}) does not fit inside the {width}x{height} "
            "(width x height) image; need x, y >= 0, w, h > 0, x + w <= width, y + h <= height"
        )
    return x, y, w, h


def energy_metric(heatmap, *, roi: Sequence[int] | None = None, trim: float = 0.0) -> float:
    """E_avg of eq. 3: the mean energy per pixel of a heatmap.

    Parameters
    ----------
    heatmap : (H, W) array_like
        Output of :func:`bandpass_energy`.
    roi : (4,) tuple of int, optional
        ``(x, y, w, h)`` in pixels (column, row, width, height): average only over this
        region, e.g. the ultrasound sector of a captured scanner screen.
    trim : float
        Fraction of the most energetic pixels left out of the mean, in [0, 0.5).  The
        default 0 is the paper's E_avg.  A few bright speckle spots carry much of the
        energy of a heatmap; leaving the top 1 % out makes the metric vary less with the
        speckle at a pose (``benchmarks/rotation_landscape.py``), but far from the needle
        plane those few pixels are the signal.

    Returns
    -------
    metric : float
    """
    h = np.asarray(heatmap, dtype=np.float64)
    if h.ndim != 2 or h.size == 0:
        raise InputError(f"heatmap must be a non-empty (H, W) array, got shape {h.shape}")
    try:
        trim = float(trim)
    except (TypeError, ValueError):
        trim = math.nan
    if not 0.0 <= trim < 0.5:
        raise InputError(f"trim: expected a fraction in [0, 0.5), got {trim!r}")
    if roi is not None:
        x, y, w, hh = validate_roi(roi, h.shape)
        h = h[y : y + hh, x : x + w]
    if trim == 0.0:
        return float(h.mean())
    flat = h.ravel()
    keep = max(flat.size - round(trim * flat.size), 1)
    # the `keep` smallest values, in linear time
    return float(np.partition(flat, keep - 1)[:keep].mean())


def frame_interval_jitter(timestamps) -> float:
    """Largest deviation of a frame interval from the median interval, as a fraction.

    ``0.1`` means some interval is 10 % longer or shorter than the median (a dropped frame
    gives about 1.0).  Returns 0 for fewer than 3 timestamps.
    """
    ts = np.asarray(timestamps, dtype=np.float64).ravel()
    if ts.size < 3:
        return 0.0
    dt = np.diff(ts)
    med = float(np.median(dt))
    if not med > 0:
        return math.inf
    return float(np.max(np.abs(dt - med)) / med)
