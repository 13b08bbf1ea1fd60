"""vibration_energy: tracked, lock-in and paper methods, uncertainty and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from vibalign import EnergyEstimate, InputError, vibration_energy
from vibalign.energy import (
    MeasureSettings,
    bandpass_energy,
    energy_metric,
    estimate_frequency,
    tapered_band_energy,
)

FS = 30.0
T = 60


def _scene(f, *, amp=1.0, phase=0.3, noise=0.0, shape=(12, 14), seed=0, t=T, times=None):
    """Pixels with random gains (speckle-like signs) on one sinusoid, plus white noise."""
    rng = np.random.default_rng(seed)
    gains = rng.normal(size=shape)
    n = np.arange(t) / FS if times is None else times
    x = 100.0 + amp * gains[None] * np.sin(2 * np.pi * f * n + phase)[:, None, None]
    if noise:
        x = x + noise * rng.normal(size=x.shape)
    return x


def _reference(f, *, amp_deg=10.0, phase=0.3, t0=-0.2, t1=2.3, rate=100.0):
    t = np.arange(t0, t1, 1.0 / rate)
    return t, amp_deg * np.sin(2 * np.pi * f * t + phase)


@pytest.mark.parametrize("phase", [0.0, 0.3, 2.0])
def test_tracked_equals_paper_for_a_clean_sinusoid_on_a_bin(phase):
    x = _scene(2.0, phase=phase)
    paper = energy_metric(bandpass_energy(x, fs=FS))
    est = vibration_energy(x, fs=FS, method="tracked")
    assert isinstance(est, EnergyEstimate)
    assert est.method == "tracked"
    assert est.f_vib_hz == pytest.approx(2.0, abs=1e-5)
    assert est.energy == pytest.approx(paper, rel=1e-9)
    np.testing.assert_allclose(est.heatmap, bandpass_energy(x, fs=FS), rtol=1e-8, atol=1e-12)
    via_paper = vibration_energy(x, fs=FS, method="paper")
    assert via_paper.energy == paper  # the paper method is bandpass_energy + energy_metric


@pytest.mark.parametrize("f", [1.6, 1.83, 2.1, 2.4])
def test_tracked_keeps_the_energy_off_bin_where_the_paper_loses_it(f):
    x = _scene(f)
    on_bin = vibration_energy(_scene(2.0), fs=FS).energy
    est = vibration_energy(x, fs=FS)
    assert est.f_vib_hz == pytest.approx(f, abs=1e-4)
    # a sinusoid over a non-integer number of cycles has slightly different energy
    assert est.energy == pytest.approx(on_bin, rel=0.03)
    paper = energy_metric(bandpass_energy(x, fs=FS))
    assert paper < 0.95 * est.energy


def test_frequency_estimate_with_noise_and_timestamps():
    rng = np.random.default_rng(3)
    times = np.arange(T) / FS + rng.normal(0, 0.002, T)
    times.sort()
    x = _scene(2.17, noise=0.5, times=times)
    est = vibration_energy(x, fs=FS, timestamps=times)
    assert est.f_vib_hz == pytest.approx(2.17, abs=0.01)
    series = x.reshape(T, -1) - x.reshape(T, -1).mean(axis=0)
    assert estimate_frequency(series, times, (1.5, 2.5)) == pytest.approx(2.17, abs=0.01)


def test_frequency_outside_the_band_stays_at_the_edge():
    est = vibration_energy(_scene(3.0), fs=FS)
    assert 1.5 <= est.f_vib_hz <= 2.5


def test_lockin_follows_the_reference_and_rejects_unlocked_motion():
    f = 2.1
    x = _scene(f)
    ref = _reference(f)
    est = vibration_energy(x, fs=FS, method="lockin", reference=ref)
    assert est.f_vib_hz == pytest.approx(f, abs=1e-4)
    assert est.amplitude_deg == pytest.approx(10.0, rel=1e-4)
    tracked = vibration_energy(x, fs=FS, method="tracked")
    assert est.energy == pytest.approx(tracked.energy, rel=1e-4)
    # a strong pixel-wise motion at 2.3 Hz with a random phase per pixel
    rng = np.random.default_rng(5)
    n = np.arange(T) / FS
    ph = rng.uniform(0, 2 * np.pi, x.shape[1:])
    other = 0.7 * np.sin(2 * np.pi * 2.3 * n[:, None, None] + ph[None])
    locked = vibration_energy(x + other, fs=FS, method="lockin", reference=ref).energy
    free = vibration_energy(x + other, fs=FS, method="tracked").energy
    assert abs(locked - est.energy) < 0.5 * abs(free - est.energy)


def test_lockin_phase_of_the_motor_matters():
    # pixels respond to the motor angle with gain +-1; a reference a quarter period late
    # puts the response in quadrature, which the debiased lock-in removes
    f = 2.0
    x = _scene(f, phase=0.3)
    good = vibration_energy(x, fs=FS, method="lockin", reference=_reference(f, phase=0.3))
    late = vibration_energy(
        x, fs=FS, method="lockin", reference=_reference(f, phase=0.3 - np.pi / 2)
    )
    assert good.energy > 0
    assert late.energy == pytest.approx(-good.energy, rel=1e-6)
    biased = vibration_energy(
        x, fs=FS, method="lockin", reference=_reference(f, phase=0.3 - np.pi / 2), debias=False
    )
    assert abs(biased.energy) < 1e-6 * good.energy


def test_amplitude_normalisation():
    f = 2.0
    base = vibration_energy(_scene(f), fs=FS, method="lockin", reference=_reference(f))
    x = _scene(f, amp=1.1)  # the motor turns 10 % more: the tissue moves 10 % more
    ref = _reference(f, amp_deg=11.0)
    raw = vibration_energy(x, fs=FS, method="lockin", reference=ref)
    # this scene responds linearly to the angle: p = 2
    norm = vibration_energy(
        x, fs=FS, method="lockin", reference=ref, normalise=True, amplitude_exponent=2.0
    )
    assert raw.energy == pytest.approx(1.21 * base.energy, rel=1e-4)
    assert norm.energy == pytest.approx(base.energy, rel=1e-4)
    assert norm.normalised and not raw.normalised
    paper = vibration_energy(
        x, fs=FS, method="paper", reference=ref, normalise=True, amplitude_exponent=2.0
    )
    assert paper.energy == pytest.approx(energy_metric(bandpass_energy(x, fs=FS)) / 1.21)
    # the default exponent is the saturated speckle's, calibrated from a sweep
    from vibalign.energy import AMPLITUDE_EXPONENT, calibrate_amplitude_exponent

    default = vibration_energy(x, fs=FS, method="lockin", reference=ref, normalise=True)
    assert default.energy == pytest.approx(raw.energy * 1.1**-AMPLITUDE_EXPONENT, rel=1e-4)
    amps, es = [], []
    for a in (8.5, 10.0, 11.5):
        est = vibration_energy(
            _scene(f, amp=a / 10.0), fs=FS, method="lockin", reference=_reference(f, amp_deg=a)
        )
        amps.append(est.amplitude_deg)
        es.append(est.energy)
    assert calibrate_amplitude_exponent(amps, es) == pytest.approx(2.0, abs=1e-3)
    with pytest.raises(InputError, match="all amplitudes are equal"):
        calibrate_amplitude_exponent([10.0, 10.0], [1.0, 2.0])
    with pytest.raises(InputError, match="energies must be finite and > 0"):
        calibrate_amplitude_exponent([9.0, 10.0], [1.0, -2.0])


def test_stderr_matches_the_spread_over_windows():
    rng = np.random.default_rng(11)
    energies, errors = [], []
    for _ in range(30):
        x = _scene(2.1, seed=0, shape=(24, 24))
        x = x + 2.0 * rng.normal(size=x.shape)
        est = vibration_energy(x, fs=FS)
        energies.append(est.energy)
        errors.append(est.stderr)
    ratio = np.std(energies) / np.mean(errors)
    assert 0.6 < ratio < 1.6


def test_roi_and_as_dict():
    x = _scene(2.0)
    est = vibration_energy(x, fs=FS, roi=(2, 3, 5, 4))
    assert est.energy == pytest.approx(est.heatmap[3:7, 2:7].mean())
    d = est.as_dict()
    assert d["method"] == "tracked" and set(d) >= {"energy", "f_vib_hz", "stderr"}


def test_bad_input_one_clear_error_each():
    x = _scene(2.0)
    with pytest.raises(InputError, match="takes no reference"):
        vibration_energy(x, fs=FS, method="tracked", reference=_reference(2.0))
    with pytest.raises(InputError, match="needs the motor readback"):
        vibration_energy(x, fs=FS, method="lockin")
    with pytest.raises(InputError, match="reference covers"):
        vibration_energy(x, fs=FS, method="lockin", reference=_reference(2.0, t1=1.0))
    with pytest.raises(InputError, match="outside the band"):
        vibration_energy(x, fs=FS, method="lockin", reference=_reference(3.2))
    t, a = _reference(2.0)
    t = t.copy()
    t[50], t[51] = t[51], t[50]
    with pytest.raises(InputError, match="not monotonic"):
        vibration_energy(x, fs=FS, method="lockin", reference=(t, a))
    with pytest.raises(InputError, match="method must be one of"):
        vibration_energy(x, fs=FS, method="fft")
    with pytest.raises(InputError, match="normalise"):
        vibration_energy(x, fs=FS, normalise=True)
    for exc_args in ({"timestamps": np.zeros(T)}, {"frequency_hz": 4.0}):
        with pytest.raises(InputError):
            vibration_energy(x, fs=FS, **exc_args)


def test_sim_readback_tells_the_jittered_motor_and_lockin_uses_it():
    from vibalign.energy import fit_reference
    from vibalign.sim import SimWorld

    world = SimWorld.create(seed=2, preset="small", frequency_jitter=0.05)
    for _ in range(3):
        batch = world.source.acquire(60)
        t, ang = world.vibrator.readback(batch.timestamps[0] - 0.05)
        assert t[0] >= batch.timestamps[0] - 0.05 and t[-1] <= world.clock + 1e-9
        assert np.all(np.diff(t) > 0) and np.abs(ang).max() <= 10.0 * 1.2
        f_ref, _amp, _ = fit_reference((t, ang), batch.timestamps, (1.5, 2.5), fs=batch.fs)
        tracked = vibration_energy(batch.frames, fs=batch.fs, timestamps=batch.timestamps)
        # the frames alone find the same (jittered) frequency the readback reports
        assert tracked.f_vib_hz == pytest.approx(f_ref, abs=0.02)
        est = vibration_energy(
            batch.frames,
            fs=batch.fs,
            timestamps=batch.timestamps,
            method="lockin",
            reference=(t, ang),
        )
        assert est.energy > 0.8 * tracked.energy
    world.vibrator.stop()
    world.advance(1.0)
    t, ang = world.vibrator.readback(world.clock - 0.5)
    assert t.size >= 49 and np.all(ang == 0)


def test_nuisance_regression_removes_a_heartbeat_harmonic_in_the_band():
    # common-mode periodic motion at 1.2 Hz whose harmonic (2.4 Hz) lies in the band
    rng = np.random.default_rng(8)
    n = np.arange(T) / FS
    x = _scene(2.0, amp=1.0)
    g1, g2 = rng.normal(size=(2, *x.shape[1:]))
    hb = np.sin(2 * np.pi * 1.2 * n + 0.7)[:, None, None] * g1[None] * 3.0
    hb = hb + np.sin(2 * np.pi * 2.4 * n + 1.9)[:, None, None] * g2[None] * 2.0
    clean = vibration_energy(x, fs=FS).energy
    plain = vibration_energy(x + hb, fs=FS)
    fitted = vibration_energy(x + hb, fs=FS, nuisance=True)
    assert fitted.extra["nuisance_hz"] == pytest.approx(1.2, abs=0.02)
    assert abs(fitted.energy - clean) < 0.05 * clean
    assert abs(plain.energy - clean) > 3 * abs(fitted.energy - clean)


def test_rigid_motion_is_undone():
    from scipy.ndimage import gaussian_filter

    from vibalign.energy import compensate_rigid_motion
    from vibalign.energy._motion import _fourier_shift

    # a static speckle-like texture that vibrates a little
    texture = gaussian_filter(np.random.default_rng(2).normal(size=(40, 48)), 1.2)
    x = _scene(2.0, shape=(40, 48)) + 40.0 * texture[None]
    true = np.column_stack([1.5 * np.sin(2 * np.pi * 1.2 * np.arange(T) / FS), np.zeros(T)])
    moved = _fourier_shift(x, true)
    _, shifts, border = compensate_rigid_motion(moved)
    np.testing.assert_allclose(shifts[:, 0], -(true[:, 0] - true[T // 2, 0]), atol=0.05)
    assert border == 4
    est = vibration_energy(moved, fs=FS, motion="rigid")
    inner = vibration_energy(x, fs=FS, roi=(border, border, 48 - 2 * border, 40 - 2 * border))
    assert vibration_energy(moved, fs=FS).energy > 3 * inner.energy  # the motion, uncorrected
    assert est.energy == pytest.approx(inner.energy, rel=0.05)
    assert est.heatmap[0].max() == 0.0
    with pytest.raises(InputError, match="motion must be"):
        vibration_energy(x, fs=FS, motion="affine")


def test_sim_heartbeat_is_a_rigid_motion_at_its_frequency():
    from vibalign.energy import rigid_shifts
    from vibalign.sim import SimWorld

    world = SimWorld.create(seed=1, preset="small", heartbeat_amplitude_mm=0.2, vibrating=False)
    batch = world.source.acquire(60)
    shifts = rigid_shifts(batch.frames)
    px_mm = world.imaging.pixel_mm[0]  # axial pixel size: the heartbeat moves axially
    axial = -shifts[:, 0] * px_mm
    t = batch.timestamps
    r = np.stack([np.ones_like(t), np.sin(2 * np.pi * 1.2 * t), np.cos(2 * np.pi * 1.2 * t)])
    coef = np.linalg.lstsq(r.T, axial, rcond=None)[0]
    assert np.hypot(coef[1], coef[2]) == pytest.approx(0.2, rel=0.15)
    assert np.abs(shifts[:, 1]).max() < 0.2  # nothing laterally
    # off by default: the same world without it does not move
    still = SimWorld.create(seed=1, preset="small", vibrating=False).source.acquire(60)
    assert np.abs(rigid_shifts(still.frames)).max() < 0.05


def test_read_reference_csv_and_codec_names(tmp_path):
    from vibalign.io import codec_is_lossless, read_reference

    p = tmp_path / "r.csv"
    p.write_text("t,angle_deg\n0.0,1.5\n0.01,2.5\n")
    t, a = read_reference(p)
    np.testing.assert_array_equal(t, [0.0, 0.01])
    np.testing.assert_array_equal(a, [1.5, 2.5])
    (tmp_path / "bad.csv").write_text("t\n1\n2\n")
    with pytest.raises(InputError, match="two columns"):
        read_reference(tmp_path / "bad.csv")
    with pytest.raises(InputError, match="no such file"):
        read_reference(tmp_path / "none.csv")
    assert codec_is_lossless("ffv1", None) is True
    assert codec_is_lossless("h264", "High") is False
    assert codec_is_lossless("h264", "High 4:4:4 Predictive") is None
    assert codec_is_lossless("mjpeg", None) is False


def test_displacement_basis_hats_follow_the_measured_motion():
    from scipy.ndimage import gaussian_filter

    from vibalign.energy import correlation_length, displacement_basis
    from vibalign.energy._motion import FRAMES_PER_KNOT, KNOT_FRACTION, _fourier_shift

    texture = gaussian_filter(np.random.default_rng(4).normal(size=(40, 48)), 1.5)
    x = 100.0 + 40.0 * np.repeat(texture[None], T, axis=0)
    assert displacement_basis(x)[0].shape == (1, T)  # still tissue: nothing to resolve
    true = np.column_stack([1.5 * np.sin(2 * np.pi * 1.2 * np.arange(T) / FS), np.zeros(T)])
    basis, info = displacement_basis(_fourier_shift(x, true))
    corr = correlation_length(x, (1.0, 0.0))
    assert 1.0 < corr < 4.0
    assert info["range_px"] == pytest.approx(3.0, rel=0.05)
    spacing = KNOT_FRACTION * corr
    assert basis.shape[0] == min(int(np.ceil(info["range_px"] / spacing)) + 1, T // FRAMES_PER_KNOT)
    np.testing.assert_allclose(basis.sum(axis=0), 1.0)
    assert basis.min() >= 0.0
    assert abs(info["axis"][0]) > 0.99  # the motion is along the rows


def test_displacement_lockin_keeps_the_energy_under_a_heartbeat():
    # a 0.2 mm heartbeat moves the speckle by about a pixel: one coherent lock-in over the
    # window averages the responses of different tissue; resolved by displacement it keeps
    # the motionless scene's energy (seed not used to choose the knot spacing)
    from vibalign.sim import SimWorld

    def mean_energy(**kw):
        world = SimWorld.create(seed=3, preset="small", **kw)
        out = {None: [], "displacement": []}
        for _ in range(4):
            batch = world.source.acquire(60)
            ref = world.vibrator.readback(batch.timestamps[0] - 0.1)
            for motion in out:
                est = vibration_energy(
                    batch.frames,
                    fs=batch.fs,
                    timestamps=batch.timestamps,
                    method="lockin",
                    reference=ref,
                    motion=motion,
                )
                out[motion].append(est)
        return out

    still = mean_energy()
    moving = mean_energy(heartbeat_amplitude_mm=0.2, heartbeat_hz=1.2)
    # without motion it is the plain lock-in, bit for bit
    for a, b in zip(still[None], still["displacement"], strict=True):
        assert b.extra["motion_knots"] == 1
        assert b.energy == a.energy
    e0 = np.mean([e.energy for e in still[None]])
    plain = np.mean([e.energy for e in moving[None]])
    resolved = np.mean([e.energy for e in moving["displacement"]])
    assert plain < 0.8 * e0
    # most of the loss comes back (measured over seeds 3-8: -10 % to +7 %, on fresh seeds
    # 11-16 -10 % to +6 %, plain -50 % to -87 %; docs/energy.md); seed 3 is one of the
    # worst worlds (-7 %)
    assert resolved == pytest.approx(e0, rel=0.12)
    assert e0 - resolved < 0.2 * (e0 - plain)
    assert all(e.extra["motion_knots"] > 2 for e in moving["displacement"])
    with pytest.raises(InputError, match="motion='displacement'"):
        vibration_energy(moving[None][0].heatmap[None].repeat(60, 0), fs=FS, motion="displacement")


# -- tapered: the paper's band energy of the Hann-tapered window --------------------------


@pytest.mark.parametrize("phase", [0.0, 0.3, 2.0])
def test_tapered_equals_paper_for_a_clean_sinusoid_on_a_bin(phase):
    # 2 Hz at T = 60 is bin 4; its neighbours (1.5 and 2.5 Hz) are the band's edges
    x = _scene(2.0, phase=phase)
    heat = tapered_band_energy(x, fs=FS)
    np.testing.assert_allclose(heat, bandpass_energy(x, fs=FS), rtol=1e-9, atol=1e-9)
    est = vibration_energy(x, fs=FS, method="tapered")
    assert est.method == "tapered" and est.f_vib_hz == pytest.approx(2.0, abs=1e-5)
    np.testing.assert_array_equal(est.heatmap, heat)
    assert est.energy == pytest.approx(energy_metric(bandpass_energy(x, fs=FS)), rel=1e-9)


@pytest.mark.parametrize("f", [1.9, 2.1])
def test_tapered_loses_less_than_the_paper_off_the_bin(f):
    on_bin = tapered_band_energy(_scene(2.0), fs=FS).mean()
    x = _scene(f)
    assert tapered_band_energy(x, fs=FS).mean() > 0.93 * on_bin
    assert energy_metric(bandpass_energy(x, fs=FS)) < 0.9 * on_bin


def test_tapered_keeps_the_bins_whose_main_lobe_fits_the_band():
    # T = 120: bins of 0.25 Hz; (1.5, 2.5) keeps 1.75, 2.0 and 2.25 Hz, and the centre
    # (2.0 Hz, on a bin) has the paper's energy over the longer window
    x = _scene(2.0, t=120)
    np.testing.assert_allclose(
        tapered_band_energy(x, fs=FS), bandpass_energy(x, fs=FS), rtol=1e-9, atol=1e-9
    )
    with pytest.raises(InputError, match=r"narrower than the tapered window's main lobe"):
        tapered_band_energy(_scene(2.0), fs=FS, band=(1.6, 2.4))  # 0.8 Hz < 2 x 0.5 Hz


def test_tapered_does_not_let_motion_outside_the_band_leak_into_it():
    # a large slow swing (breathing-like) and a drift (an additive pure tone near the band
    # leaks only a little less: the simulator's heartbeat gain comes from the speckle's
    # broadband response to the motion, docs/energy.md)
    n = np.arange(T) / FS
    gains = np.random.default_rng(5).normal(size=(12, 14))
    signal = tapered_band_energy(_scene(2.0), fs=FS).mean()
    for motion in (
        40.0 * np.sin(2 * np.pi * 0.25 * n + 0.7),
        15.0 * n,
    ):
        x = 100.0 + gains[None] * motion[:, None, None]
        paper_leak = energy_metric(bandpass_energy(x, fs=FS))
        tapered_leak = tapered_band_energy(x, fs=FS).mean()
        assert paper_leak > 0.15 * signal  # the rectangular window's leak is a good part of it
        assert tapered_leak < 0.1 * paper_leak


@pytest.mark.parametrize("dtype", [np.float32, np.uint16])
def test_tapered_integer_and_float32_input_agree_with_float64(dtype):
    x = np.round(_scene(2.1, amp=20.0, noise=2.0) * (10 if dtype == np.uint16 else 1))
    ref = tapered_band_energy(x, fs=FS)
    np.testing.assert_allclose(tapered_band_energy(x.astype(dtype), fs=FS), ref, rtol=1e-5)


def test_tapered_removes_the_mean_when_the_band_reaches_bin_one():
    # T = 20 at 10 Hz: bins of 0.5 Hz; the band (0, 1.6) keeps bins 1 and 2
    n = np.arange(20) / 10.0
    x = 3.0 * np.sin(2 * np.pi * 1.0 * n)[:, None, None] * np.ones((1, 3, 4))
    a = tapered_band_energy(x, fs=10.0, band=(0.0, 1.6))
    np.testing.assert_allclose(tapered_band_energy(x + 1000.0, fs=10.0, band=(0.0, 1.6)), a)
    assert a.min() > 0


def test_tapered_stderr_matches_the_observed_spread():
    energies, reported = [], []
    clean = _scene(2.05, amp=2.0)
    for seed in range(60):
        noise = np.random.default_rng(100 + seed).normal(size=clean.shape)
        est = vibration_energy(clean + noise, fs=FS, method="tapered")
        energies.append(est.energy)
        reported.append(est.stderr)
    ratio = float(np.mean(reported)) / float(np.std(energies, ddof=1))
    assert 0.7 < ratio < 2.5  # conservative (the signal-noise term takes its upper bound)


def test_tapered_refuses_a_reference_and_motion_options():
    with pytest.raises(InputError, match="motion needs metric='tracked' or 'lockin'"):
        MeasureSettings(metric="tapered", motion="rigid")
    assert MeasureSettings(metric="tapered").metric == "tapered"
    with pytest.raises(InputError, match="use at least 60 frames or widen the band"):
        tapered_band_energy(_scene(2.0, t=8), fs=FS)
