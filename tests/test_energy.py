"""Exactness and validation of the energy heatmap and metric."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vibalign import InputError
from vibalign.energy import (
    band_bins,
    bandpass_energy,
    energy_metric,
    frame_interval_jitter,
    min_frames,
    resample_uniform,
    to_grey,
)


def _sines(freqs_amps, *, t=60, fs=30.0, shape=(3, 4), offset=100.0):
    n = np.arange(t) / fs
    series = offset + sum(a * np.sin(2 * np.pi * f * n) for f, a in freqs_amps)
    return np.broadcast_to(series[:, None, None], (t, *shape)).copy()


def _rel(a, b):
    """Normwise relative difference (max abs error over max abs value)."""
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize("method", ["fast", "reference"])
@pytest.mark.parametrize("amp", [1.0, 3.5])
def test_sinusoid_on_bin_gives_t_a2_over_2(method, amp):
    x = _sines([(2.0, amp)])
    heat = bandpass_energy(x, fs=30.0, method=method)
    assert heat.shape == (3, 4)
    assert heat.dtype == np.float64
    np.testing.assert_allclose(heat, 60 * amp**2 / 2, rtol=1e-12)


@pytest.mark.parametrize("method", ["fast", "reference"])
@pytest.mark.parametrize("freq", [0.5, 5.0])
def test_out_of_band_sinusoid_gives_zero(method, freq):
    x = _sines([(freq, 10.0)])
    heat = bandpass_energy(x, fs=30.0, method=method)
    assert np.all(heat < 1e-18 * 60 * 100**2)


def test_dc_offset_does_not_count():
    a = bandpass_energy(_sines([(2.0, 1.0)], offset=0.0), fs=30.0)
    b = bandpass_energy(_sines([(2.0, 1.0)], offset=200.0), fs=30.0)
    np.testing.assert_allclose(a, b, rtol=1e-10)


def test_band_edges_on_bins_follow_inclusive():
    # fs=30, T=60: 1.5 Hz and 2.5 Hz are exactly bins 3 and 5.
    np.testing.assert_array_equal(band_bins(60, 30.0, (1.5, 2.5)), [4])
    np.testing.assert_array_equal(band_bins(60, 30.0, (1.5, 2.5), inclusive=True), [3, 4, 5])
    x = _sines([(1.5, 2.0)])
    for method in ("fast", "reference"):
        assert np.all(bandpass_energy(x, fs=30.0, method=method) < 1e-15)
        open_ = bandpass_energy(x, fs=30.0, method=method, inclusive=True)
        np.testing.assert_allclose(open_, 60 * 4 / 2, rtol=1e-12)


def test_inclusive_dc_counts_once():
    x = np.full((10, 2, 2), 3.0)
    for method in ("fast", "reference"):
        heat = bandpass_energy(x, fs=30.0, band=(0.0, 2.0), inclusive=True, method=method)
        np.testing.assert_allclose(heat, 10 * 9.0, rtol=1e-12)  # sum_t 3^2


@settings(max_examples=60, deadline=None)
@given(
    t=st.integers(min_value=2, max_value=97),
    fs=st.sampled_from([10.0, 15.0, 20.0, 25.0, 29.97, 30.0, 60.0]),
    band=st.sampled_from([(1.5, 2.5), (0.5, 4.0), (1.0, 2.0), (0.0, 3.0), (2.0, 4.5)]),
    inclusive=st.booleans(),
    dtype=st.sampled_from(["float64", "float32", "uint8", "uint16"]),
    seed=st.integers(0, 2**16),
)
def test_fast_equals_reference(t, fs, band, inclusive, dtype, seed):
    if fs <= 2 * band[1] or band_bins(t, fs, band, inclusive=inclusive).size == 0:
        return
    rng = np.random.default_rng(seed)
    raw = rng.normal(120.0, 30.0, size=(t, 3, 5))
    raw += 20 * np.sin(2 * np.pi * 2.0 * np.arange(t) / fs)[:, None, None]
    if dtype in ("uint8", "uint16"):
        x = np.clip(raw, 0, 255).astype(dtype)
    else:
        x = raw.astype(dtype)
    ref = bandpass_energy(x, fs=fs, band=band, inclusive=inclusive, method="reference")
    fast = bandpass_energy(x, fs=fs, band=band, inclusive=inclusive, method="fast")
    tol = 1e-5 if dtype == "float32" else 1e-9
    assert _rel(fast, ref) <= tol
    # per pixel too, wherever a pixel carries non-negligible energy
    big = ref > 1e-6 * ref.max()
    np.testing.assert_allclose(fast[big], ref[big], rtol=tol)


def test_reference_equals_literal_ifft_of_fftfreq_mask():
    rng = np.random.default_rng(3)
    x = rng.normal(size=(41, 2, 3))
    fs, lo, hi = 20.0, 1.3, 4.1
    f = np.fft.fftfreq(41, d=1 / fs)
    mask = (np.abs(f) > lo) & (np.abs(f) < hi)
    s = np.fft.ifft(mask[:, None, None] * np.fft.fft(x, axis=0), axis=0)
    literal = np.sum(np.abs(s) ** 2, axis=0)
    for method in ("reference", "fast"):
        np.testing.assert_allclose(
            bandpass_energy(x, fs=fs, band=(lo, hi), method=method), literal, rtol=1e-10
        )


def test_many_bins_use_rfft_path_and_still_match():
    rng = np.random.default_rng(4)
    x = rng.normal(size=(600, 2, 3))
    a = bandpass_energy(x, fs=30.0, band=(1.0, 9.0))  # ~160 bins: rfft route
    b = bandpass_energy(x, fs=30.0, band=(1.0, 9.0), method="reference")
    assert _rel(a, b) < 1e-10


def test_colour_frames_use_bt601_luma():
    rng = np.random.default_rng(5)
    rgb = rng.integers(0, 256, size=(20, 3, 4, 3), dtype=np.uint8)
    grey = 0.299 * rgb[..., 0] + 0.587 * rgb[..., 1] + 0.114 * rgb[..., 2]
    np.testing.assert_allclose(to_grey(rgb), grey, rtol=1e-12)
    np.testing.assert_allclose(to_grey(rgb[..., ::-1], channel_order="bgr"), grey, rtol=1e-12)
    np.testing.assert_allclose(
        bandpass_energy(rgb, fs=30.0, band=(1.0, 5.0)),
        bandpass_energy(grey, fs=30.0, band=(1.0, 5.0)),
        rtol=1e-12,
    )
    with pytest.raises(InputError, match="channel_order"):
        to_grey(rgb, channel_order="gbr")


def test_metric_mean_and_roi():
    heat = np.arange(12.0).reshape(3, 4)
    assert energy_metric(heat) == pytest.approx(5.5)
    # x=1, y=1, w=2, h=2 -> rows 1-2, cols 1-2
    assert energy_metric(heat, roi=(1, 1, 2, 2)) == pytest.approx((5 + 6 + 9 + 10) / 4)
    assert isinstance(energy_metric(heat), float)


@pytest.mark.parametrize(
    ("roi", "match"),
    [((3, 0, 2, 1), "does not fit"), ((0, 0, 0, 1), "does not fit"), ((0, 0, 1), "four")],
)
def test_metric_bad_roi(roi, match):
    with pytest.raises(InputError, match=match):
        energy_metric(np.ones((3, 4)), roi=roi)


def test_metric_trim_leaves_out_the_most_energetic_pixels():
    rng = np.random.default_rng(0)
    heat = rng.permutation(np.arange(200.0)).reshape(10, 20)
    assert energy_metric(heat, trim=0.0) == pytest.approx(heat.mean())
    assert energy_metric(heat, trim=0.01) == pytest.approx(np.arange(198.0).mean())
    assert energy_metric(heat, trim=0.1) == pytest.approx(np.arange(180.0).mean())
    # inside a region: its own top pixels
    sub = heat[2:5, 3:8].ravel()
    expected = np.sort(sub)[: sub.size - 2].mean()
    assert energy_metric(heat, roi=(3, 2, 5, 3), trim=0.1) == pytest.approx(expected)


@pytest.mark.parametrize("trim", [-0.1, 0.5, float("nan"), "a"])
def test_metric_bad_trim(trim):
    with pytest.raises(InputError, match="trim"):
        energy_metric(np.ones((3, 4)), trim=trim)


def test_metric_bad_heatmap():
    with pytest.raises(InputError, match=r"\(H, W\)"):
        energy_metric(np.ones(5))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"fs": 4.0}, "Nyquist"),
        ({"fs": 5.0}, "Nyquist"),
        ({"fs": 30.0, "band": (2.5, 1.5)}, "increasing"),
        ({"fs": 30.0, "band": (-1.0, 2.0)}, ">= 0"),
        ({"fs": 30.0, "band": (1.0,)}, "two numbers"),
        ({"fs": -1.0}, "positive"),
        ({"fs": 30.0, "method": "slow"}, "method"),
    ],
)
def test_bad_arguments(kwargs, match):
    with pytest.raises(InputError, match=match) as info:
        bandpass_energy(np.zeros((60, 2, 2)), **kwargs)
    assert "\n" not in str(info.value)


def test_window_too_short_names_minimum():
    need = min_frames(30.0, (1.5, 2.5))
    assert band_bins(need, 30.0, (1.5, 2.5)).size > 0
    assert band_bins(need - 1, 30.0, (1.5, 2.5)).size == 0
    with pytest.raises(InputError, match=f"at least {need} frames"):
        bandpass_energy(np.zeros((need - 1, 2, 2)), fs=30.0)


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        (np.zeros((1, 4, 4)), "at least 2 frames"),
        (np.zeros((60, 4)), "shape"),
        (np.zeros((60, 4, 4, 2)), "shape"),
        (np.zeros((60, 2, 2), dtype=complex), "real-valued"),
        (np.zeros((60, 2, 2), dtype=bool), "real-valued"),
        (np.zeros((60, 0, 2)), "non-empty"),
    ],
)
def test_bad_frames(frames, match):
    with pytest.raises(InputError, match=match):
        bandpass_energy(frames, fs=30.0)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("method", ["fast", "reference"])
def test_non_finite_frames(bad, method):
    x = np.zeros((60, 3, 3), dtype=np.float32)
    x[7, 1, 2] = bad
    with pytest.raises(InputError, match="non-finite"):
        bandpass_energy(x, fs=30.0, method=method)


def test_resample_uniform_linear_exact():
    ts = np.array([0.0, 0.1, 0.25, 0.3, 0.5])
    frames = (2.0 * ts + 1.0)[:, None, None] * np.ones((1, 2, 3))
    out, tu = resample_uniform(frames, ts, 10.0)
    np.testing.assert_allclose(tu, [0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    np.testing.assert_allclose(out[:, 0, 0], 2.0 * tu + 1.0, rtol=1e-12)
    assert out.shape == (6, 2, 3)


def test_resample_uniform_then_energy_recovers_sinusoid():
    rng = np.random.default_rng(6)
    ts = np.arange(300) / 30.0 + rng.uniform(-0.004, 0.004, 300)
    ts.sort()
    frames = np.sin(2 * np.pi * 2.0 * ts)[:, None, None] * np.ones((1, 2, 2))
    out, tu = resample_uniform(frames, ts, 30.0)
    np.testing.assert_allclose(np.diff(tu), 1 / 30.0, rtol=1e-9)
    heat = bandpass_energy(out[:240], fs=30.0)  # 2 Hz lies on a bin of a 240-frame window
    assert heat[0, 0] == pytest.approx(240 / 2, rel=0.02)


@pytest.mark.parametrize(
    ("ts", "match"),
    [
        ([0.0, 0.2, 0.1], "strictly increasing"),
        ([0.0, 0.1, 0.1], "strictly increasing"),
        ([0.0, np.nan, 0.2], "non-finite"),
        ([0.0, 0.1], "one time per frame"),
    ],
)
def test_resample_bad_timestamps(ts, match):
    with pytest.raises(InputError, match=match):
        resample_uniform(np.zeros((3, 2, 2)), ts, 10.0)


def test_frame_interval_jitter():
    assert frame_interval_jitter(np.arange(10) / 30.0) == pytest.approx(0.0, abs=1e-9)
    ts = np.arange(10) / 30.0
    ts = np.delete(ts, 5)  # a dropped frame doubles one interval
    assert frame_interval_jitter(ts) == pytest.approx(1.0)
    assert frame_interval_jitter([0.0, 1.0]) == 0.0


@pytest.mark.parametrize("dtype", [np.float64, np.float32, np.uint8])
def test_matmul_and_rfft_routes_agree(monkeypatch, dtype):
    from vibalign.energy import _core

    rng = np.random.default_rng(7)
    x = np.clip(rng.normal(100, 30, (64, 5, 70)), 0, 255).astype(dtype)  # several chunks
    monkeypatch.setattr(_core, "_CHUNK_ELEMENTS", 64 * 64)
    monkeypatch.setattr(_core, "_CHUNK_ELEMENTS_F32", 64 * 64)
    monkeypatch.setattr(_core, "_MATMUL_BINS_PER_LOG2T", 1e9)
    a = bandpass_energy(x, fs=30.0, band=(0.5, 9.0))
    monkeypatch.setattr(_core, "_MATMUL_BINS_PER_LOG2T", 0.0)
    b = bandpass_energy(x, fs=30.0, band=(0.5, 9.0))
    ref = bandpass_energy(x, fs=30.0, band=(0.5, 9.0), method="reference")
    # float32 input takes float32 products on mean-shifted blocks (the issue's <= 1e-5)
    tol = 1e-5 if dtype == np.float32 else 1e-12
    assert _rel(a, ref) < tol and _rel(b, ref) < 1e-12


def test_float32_products_keep_a_dc_bin_and_a_large_offset(monkeypatch):
    from vibalign.energy import _core

    monkeypatch.setattr(_core, "_CHUNK_ELEMENTS_F32", 64 * 64)
    rng = np.random.default_rng(8)
    t = np.arange(60) / 30.0
    x = 1e4 + rng.normal(0, 2, (60, 6, 50)) + np.sin(2 * np.pi * 2 * t)[:, None, None]
    x = x.astype(np.float32)
    for band, inclusive in (((1.5, 2.5), False), ((0.0, 3.0), True)):
        a = bandpass_energy(x, fs=30.0, band=band, inclusive=inclusive)
        ref = bandpass_energy(
            x.astype(np.float64), fs=30.0, band=band, inclusive=inclusive, method="reference"
        )
        assert _rel(a, ref) < 1e-5


# -- the array-module (xp) path behind device="cuda", run with numpy as the module ----------
@pytest.mark.parametrize("dtype", [np.float32, np.uint8, np.uint16, np.float64])
@pytest.mark.parametrize(("band", "inclusive"), [((1.5, 2.5), False), ((0.0, 3.0), True)])
def test_xp_path_with_numpy_matches_the_cpu_path(dtype, band, inclusive):
    from vibalign.energy import _core

    rng = np.random.default_rng(11)
    t = np.arange(60) / 30.0
    x = 120 + rng.normal(0, 20, (60, 9, 70)) + 8 * np.sin(2 * np.pi * 2 * t)[:, None, None]
    x = np.clip(x, 0, 255).astype(dtype)
    bins = _core.band_bins(60, 30.0, band, inclusive=inclusive)
    cpu = bandpass_energy(x, fs=30.0, band=band, inclusive=inclusive)
    ref = bandpass_energy(x, fs=30.0, band=band, inclusive=inclusive, method="reference")
    step = _core._CHUNK_ELEMENTS_F32 // 60  # the CPU's blocks
    blocked = _core._energy_xp(x, bins, np, step=step)
    whole = _core._energy_xp(x, bins, np)  # one block, as on a GPU
    assert blocked.shape == whole.shape == (9, 70) and blocked.dtype == np.float64
    if dtype in (np.float32, np.float64):  # the same code, the same numbers
        assert np.array_equal(blocked, cpu)
    else:  # integers: float32 products on the device, float64 conversion on the CPU
        assert _rel(blocked, cpu) < 1e-6
    assert _rel(whole, cpu) < 1e-6 and _rel(whole, ref) < 1e-5


def test_xp_path_keeps_wide_bands_and_large_offsets():
    from vibalign.energy import _core

    rng = np.random.default_rng(12)
    x = (1e4 + rng.normal(0, 2, (60, 6, 50))).astype(np.float32)
    for band in ((1.5, 2.5), (1.0, 14.0)):  # matrix product, then the rfft
        bins = _core.band_bins(60, 30.0, band)
        ref = bandpass_energy(x.astype(np.float64), fs=30.0, band=band, method="reference")
        assert _rel(_core._energy_xp(x, bins, np), ref) < 1e-5


def test_device_cuda_without_cupy_is_one_clear_error(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "cupy", None)  # import cupy raises ImportError
    x = np.zeros((60, 4, 4), np.float32)
    with pytest.raises(InputError, match="CuPy is not installed; pip install cupy-cuda12x"):
        bandpass_energy(x, fs=30.0, device="cuda")
    with pytest.raises(InputError, match="device: expected one of cpu, cuda"):
        bandpass_energy(x, fs=30.0, device="tpu")
    with pytest.raises(InputError, match="runs method 'fast' only"):
        bandpass_energy(x, fs=30.0, device="cuda", method="reference")
