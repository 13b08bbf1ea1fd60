"""StreamingEnergy: streamed == one-shot, no drift, validation."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from vibalign import ConfigError, InputError
from vibalign.energy import StreamingEnergy, _streaming, bandpass_energy, tapered_band_energy


def _frames(n, shape=(3, 4), *, fs=30.0, seed=0, dtype=np.float64, offset=500.0):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    x = offset + rng.normal(0, 5, (n, *shape)) + 8 * np.sin(2 * np.pi * 2.0 * t)[:, None, None]
    if np.issubdtype(dtype, np.integer):
        x = np.clip(x - offset + 128, 0, 255)
    return x.astype(dtype)


def _rel(a, b):
    return float(np.max(np.abs(a - b) / np.abs(b)))


KERNELS = ["numpy", pytest.param("numba", marks=pytest.mark.skipif(
    importlib.util.find_spec("numba") is None, reason="numba not installed"))]  # fmt: skip


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.uint8])
@pytest.mark.parametrize(("window", "band"), [(60, (1.5, 2.5)), (45, (0.5, 4.0)), (17, (1.0, 3.0))])
def test_streamed_equals_one_shot_at_every_push(dtype, window, band, kernels):
    x = _frames(3 * window + 7, dtype=dtype)
    s = StreamingEnergy(x.shape[1:], fs=30.0, window=window, band=band, kernels=kernels)
    assert s.kernels == kernels
    for i, frame in enumerate(x):
        assert s.push(frame) is s
        assert s.count == i + 1
        assert s.ready == (i + 1 >= window)
        if s.ready:
            ref = bandpass_energy(x[i + 1 - window : i + 1], fs=30.0, band=band)
            assert s.metric == pytest.approx(float(ref.mean()), rel=1e-6)  # before heatmap
            assert _rel(s.heatmap, ref) <= 1e-6
            assert s.metric == pytest.approx(float(ref.mean()), rel=1e-6)  # cached heatmap
            assert s.start == i + 1 - window


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.uint8, np.uint16])
def test_blocks_and_axpy_chunks_split_the_image_exactly(monkeypatch, dtype):
    # blocks and BLAS chunks that do not divide the 7 x 9 image, and a band of 3 bins
    monkeypatch.setattr(_streaming, "_PUSH_BLOCK", 10)
    monkeypatch.setattr(_streaming, "_AXPY_CHUNK", 4)
    x = _frames(100, shape=(7, 9), dtype=dtype)
    s = StreamingEnergy((7, 9), fs=30.0, window=40, band=(1.0, 3.0), kernels="numpy")
    for i, frame in enumerate(x, start=1):
        s.push(frame)
        if i >= 40 and i % 7 == 0:
            ref = bandpass_energy(x[i - 40 : i], fs=30.0, band=(1.0, 3.0))
            assert _rel(s.heatmap, ref) <= 1e-6, i


@pytest.mark.parametrize("kernels", KERNELS[1:])
def test_compiled_push_equals_the_numpy_push(kernels):
    # a wide band (3 bins), uint8 frames, then a float frame that upcasts the ring
    x = _frames(130, shape=(50, 61), dtype=np.uint8, seed=3)
    fast = StreamingEnergy((50, 61), fs=30.0, window=40, band=(1.0, 3.0), kernels=kernels)
    ref = StreamingEnergy((50, 61), fs=30.0, window=40, band=(1.0, 3.0), kernels="numpy")
    pushed = x.astype(np.float64)
    pushed[100] += 0.25
    for i, frame in enumerate(x):
        f = pushed[i] if i == 100 else frame
        fast.push(f)
        ref.push(f)
        if fast.ready and i % 9 == 0:
            np.testing.assert_allclose(fast.heatmap, ref.heatmap, rtol=1e-12, atol=0)
    batch = bandpass_energy(pushed[-40:], fs=30.0, band=(1.0, 3.0))
    np.testing.assert_allclose(fast.heatmap, batch, rtol=1e-6)


@pytest.mark.parametrize("kernels", KERNELS[1:])
def test_auto_kernels_compile_only_for_large_images(kernels):
    assert StreamingEnergy((3, 4), fs=30.0, window=60).kernels == "numpy"
    assert StreamingEnergy((256, 256), fs=30.0, window=60).kernels == kernels


def test_kernels_option_is_validated(monkeypatch):
    with pytest.raises(InputError, match="kernels must be one of auto, numba, numpy"):
        StreamingEnergy((3, 4), fs=30.0, window=60, kernels="cuda")
    # without numba: "auto" falls back to numpy, "numba" says how to get it
    monkeypatch.setitem(sys.modules, "numba", None)
    monkeypatch.delitem(sys.modules, "vibalign.energy._numba_push", raising=False)
    assert StreamingEnergy((300, 300), fs=30.0, window=60).kernels == "numpy"
    with pytest.raises(ConfigError, match=r"kernels='numba' needs numba: pip install"):
        StreamingEnergy((3, 4), fs=30.0, window=60, kernels="numba")


def test_image_larger_than_one_push_block():
    shape = (190, 190)  # 36 100 pixels: more than one _PUSH_BLOCK and many BLAS chunks
    assert shape[0] * shape[1] > _streaming._PUSH_BLOCK
    x = _frames(75, shape=shape, dtype=np.uint8, seed=4)
    s = StreamingEnergy(shape, fs=30.0, window=60).extend(x)
    np.testing.assert_allclose(s.heatmap, bandpass_energy(x[-60:], fs=30.0), rtol=1e-9)
    assert s.metric == pytest.approx(float(bandpass_energy(x[-60:], fs=30.0).mean()), rel=1e-9)


def test_inclusive_edges_follow_bandpass_energy():
    x = _frames(90)
    s = StreamingEnergy((3, 4), fs=30.0, window=60, band=(1.5, 2.5), inclusive=True)
    s.extend(x)
    ref = bandpass_energy(x[-60:], fs=30.0, band=(1.5, 2.5), inclusive=True)
    assert _rel(s.heatmap, ref) <= 1e-9


def test_no_drift_after_ten_thousand_pushes():
    n, window = 10_050, 60
    x = _frames(n, shape=(2, 2), offset=3000.0, seed=1)
    checks = {window, 1234, 5000, 9999, n}
    for resync in (None, 7, 10**9):  # default, frequent, and never (pure recursion)
        s = StreamingEnergy((2, 2), fs=30.0, window=window, resync_every=resync)
        for i, frame in enumerate(x, start=1):
            s.push(frame)
            if i in checks:
                ref = bandpass_energy(x[i - window : i], fs=30.0)
                assert _rel(s.heatmap, ref) <= 1e-6, (resync, i)


def test_chunked_extend_equals_one_shot_and_frame_pushes():
    x = _frames(200, seed=2)
    a = StreamingEnergy((3, 4), fs=30.0, window=60)
    b = StreamingEnergy((3, 4), fs=30.0, window=60)
    for chunk in np.array_split(x, [13, 50, 51, 140]):
        a.extend(chunk)
    for frame in x:
        b.push(frame)
    np.testing.assert_allclose(a.heatmap, b.heatmap, rtol=1e-12)
    np.testing.assert_allclose(a.heatmap, bandpass_energy(x[-60:], fs=30.0), rtol=1e-9)


def test_colour_frames_and_reset():
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (40, 3, 4, 3), dtype=np.uint8)
    s = StreamingEnergy((3, 4), fs=30.0, window=30, band=(1.0, 5.0))
    s.extend(rgb)
    np.testing.assert_allclose(
        s.heatmap, bandpass_energy(rgb[-30:], fs=30.0, band=(1.0, 5.0)), rtol=1e-9
    )
    s.reset()
    assert s.count == 0 and not s.ready
    with pytest.raises(InputError, match="0 of 30 frames"):
        _ = s.metric


def test_dtype_upgrade_mid_stream():
    x = _frames(80, dtype=np.uint8)
    s = StreamingEnergy((3, 4), fs=30.0, window=60)
    s.extend(x[:40])
    y = x[40:].astype(np.float64) + 0.25
    s.extend(y)
    ref = bandpass_energy(np.concatenate([x[20:40].astype(float), y]), fs=30.0)
    assert _rel(s.heatmap, ref) <= 1e-9


def test_heatmap_is_read_only():
    s = StreamingEnergy((3, 4), fs=30.0, window=20, band=(1.0, 5.0)).extend(_frames(20))
    with pytest.raises(ValueError, match="read-only"):
        s.heatmap[0, 0] = 1.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"window": 5}, "at least 13 frames"),
        ({"window": 1}, ">= 2"),
        ({"window": 60, "fs": 4.0}, "Nyquist"),
        ({"window": 60, "band": (3.0, 2.0)}, "increasing"),
        ({"window": 60, "resync_every": 0}, "resync_every"),
    ],
)
def test_bad_construction(kwargs, match):
    kw = {"fs": 30.0, **kwargs}
    with pytest.raises(InputError, match=match):
        StreamingEnergy((3, 4), **kw)


def test_bad_shape_and_frames():
    with pytest.raises(InputError, match="shape"):
        StreamingEnergy((0, 4), fs=30.0, window=60)
    s = StreamingEnergy((3, 4), fs=30.0, window=60)
    with pytest.raises(InputError, match="expected"):
        s.push(np.zeros((4, 3)))
    with pytest.raises(InputError, match="non-finite"):
        s.push(np.full((3, 4), np.nan))
    for bad in (np.inf, -np.inf, np.nan):
        frame = np.ones((3, 4), dtype=np.float32)
        frame[1, 2] = bad
        with pytest.raises(InputError, match="non-finite"):
            s.push(frame)
    assert s.count == 0
    s.push(np.full((3, 4), np.finfo(np.float32).max, dtype=np.float32))  # huge is finite
    assert s.count == 1


@pytest.mark.parametrize("kernels", KERNELS)
@pytest.mark.parametrize(
    ("window", "fs", "band"),
    [(60, 30.0, (1.5, 2.5)), (120, 30.0, (1.5, 2.5)), (20, 10.0, (0.0, 1.6))],
)
def test_tapered_stream_equals_the_batch_tapered_energy(window, fs, band, kernels):
    # (0, 1.6) Hz at 0.5-Hz bins keeps bin 1, whose neighbour is the mean (left out)
    x = _frames(3 * window + 5, shape=(5, 6), fs=fs, dtype=np.float32, seed=2)
    s = StreamingEnergy((5, 6), fs=fs, window=window, band=band, taper="hann", kernels=kernels)
    for i, frame in enumerate(x):
        s.push(frame)
        if s.ready and (i % 5 == 0 or i == len(x) - 1):
            ref = tapered_band_energy(
                x[i + 1 - window : i + 1].astype(np.float64), fs=fs, band=band
            )
            assert _rel(s.heatmap, ref) <= 1e-9, i
            assert s.metric == pytest.approx(float(ref.mean()), rel=1e-9)


def test_tapered_stream_validation():
    with pytest.raises(InputError, match="taper must be None or 'hann'"):
        StreamingEnergy((3, 4), fs=30.0, window=60, taper="blackman")
    with pytest.raises(InputError, match="give one or the other"):
        StreamingEnergy((3, 4), fs=30.0, window=60, taper="hann", inclusive=True)
    with pytest.raises(InputError, match="narrower than the tapered window's main lobe"):
        StreamingEnergy((3, 4), fs=30.0, window=40, taper="hann")
