"""Calibration: sweep, attenuation fit, derived Kp / E_max / T, TOML round trip."""

from __future__ import annotations

import numpy as np
import pytest
from doubles import AnalyticWorld, gaussian

from vibalign import InputError
from vibalign.control import (
    RestoreConfig,
    attenuation_model,
    calibrate,
    fit_attenuation,
    restore,
)


def test_fit_attenuation_recovers_parameters():
    x = np.linspace(-3, 3, 9)
    y = attenuation_model(x, 0.05, 1.0, 0.3, 1.2)
    fit = fit_attenuation(x, y)
    assert fit["center"] == pytest.approx(0.3, abs=1e-4)
    assert fit["width"] == pytest.approx(1.2, rel=1e-3)
    assert fit["floor"] + fit["amplitude"] == pytest.approx(1.05, rel=1e-3)
    with pytest.raises(InputError, match="at least 4"):
        fit_attenuation([0, 1], [1, 2])
    with pytest.raises(InputError, match="finite"):
        fit_attenuation([0, 1, 2, 3], [1, np.nan, 2, 3])


def test_calibrate_sweeps_fits_and_returns_to_start(tmp_path):
    world = AnalyticWorld(gaussian(1.5, floor=0.02), offset=0.2, energy_noise=0.01, seed=5)
    result = calibrate(
        world.robot, world.source, world.vibrator, axis="translation", sleep=lambda s: None
    )
    cfg = result.config
    assert result.fit["center"] == pytest.approx(-0.2, abs=0.1)  # peak at -offset
    assert result.fit["width"] == pytest.approx(1.5, rel=0.1)
    assert cfg.e_max == pytest.approx(1.02, rel=0.05)
    assert cfg.width == pytest.approx(result.fit["width"])
    # Kp = 2 w / (normalised drop over two widths)
    drop = result.fit["amplitude"] * (1 - np.exp(-2)) / cfg.e_max
    assert cfg.kp == pytest.approx(2 * result.fit["width"] / drop)
    assert 0.01 <= cfg.threshold <= 0.2
    assert len(result.offsets) == 9 and len(result.repeat_energies) == 6
    assert abs(world.misalignment - 0.2) < 1e-9  # back at the start pose
    assert all(abs(m.amount("translation")) <= 2.0 + 1e-12 for m in world.robot.moves)
    # the TOML it writes drives restore()
    path = cfg.to_toml(tmp_path / "cal.toml")
    loaded = RestoreConfig.from_toml(path)
    assert loaded == cfg
    world.offset = 2.5
    session = restore(
        world.robot, world.source, world.vibrator, loaded, sleep=lambda s: None,
        clock=lambda: world.clock,
    )  # fmt: skip
    assert session.status == "converged"
    assert abs(world.misalignment) < 0.3


def test_threshold_follows_repeatability():
    quiet = AnalyticWorld(gaussian(1.5), energy_noise=0.001, seed=1)
    noisy = AnalyticWorld(gaussian(1.5), energy_noise=0.05, seed=1)
    t = [
        calibrate(w.robot, w.source, w.vibrator, sleep=lambda s: None, repeats=6).config.threshold
        for w in (quiet, noisy)
    ]
    assert 0.01 <= t[0] < 0.05
    assert t[1] > 3 * t[0]


def test_calibrate_rejects_bad_requests():
    world = AnalyticWorld(gaussian(1.5))
    with pytest.raises(InputError, match="repeats"):
        calibrate(world.robot, world.source, world.vibrator, repeats=1)
    with pytest.raises(InputError, match="4 offsets"):
        calibrate(world.robot, world.source, world.vibrator, offsets=[0, 1])
    with pytest.raises(InputError, match="within"):
        calibrate(world.robot, world.source, world.vibrator, offsets=[-30, 0, 1, 2])


def test_calibrate_rotation_and_vibrator_handling():
    world = AnalyticWorld(gaussian(6.0), axis="rotation", vibrator_running=False)
    result = calibrate(world.robot, world.source, world.vibrator, axis="rotation")
    assert result.config.axis.value == "rotation"
    assert result.fit["width"] == pytest.approx(6.0, rel=0.15)
    assert world.vibrator.starts == 1 and world.vibrator.stops == 1
    assert result.summary()["axis"] == "rotation"


class _ShortWindowNoise(AnalyticWorld):
    """Window-to-window noise that falls with the window's length (a rig whose
    disturbances average out over longer windows)."""

    def __init__(self, *args, noise_by_frames, **kw):
        super().__init__(*args, **kw)
        self.noise_by_frames = noise_by_frames

    def frames(self, n):
        self.energy_noise = self.noise_by_frames(n)
        return super().frames(n)


def test_calibrate_lengthens_the_window_only_while_windows_do_not_repeat():
    def noise(n):
        return 0.3 if n < 120 else 0.02

    rigs = [_ShortWindowNoise(gaussian(1.5), noise_by_frames=noise, seed=s) for s in range(2)]
    long = calibrate(rigs[0].robot, rigs[0].source, rigs[0].vibrator, sleep=lambda s: None)
    assert long.config.window_frames == 120
    assert long.config.repeat_cv < 0.1  # measured at the window it chose
    capped = calibrate(
        rigs[1].robot,
        rigs[1].source,
        rigs[1].vibrator,
        sleep=lambda s: None,
        config=RestoreConfig(max_window_frames=100),
    )
    assert capped.config.window_frames == 60  # not beyond max_window_frames
    assert capped.config.repeat_cv > 0.15
    quiet = AnalyticWorld(gaussian(1.5), energy_noise=0.01, seed=3)
    kept = calibrate(quiet.robot, quiet.source, quiet.vibrator, sleep=lambda s: None)
    assert kept.config.window_frames == 60


def test_calibrate_averages_windows_per_offset_and_pools_their_spread():
    world = AnalyticWorld(gaussian(1.5, floor=0.3), energy_noise=0.1, seed=11)
    res = calibrate(
        world.robot, world.source, world.vibrator, sleep=lambda s: None, windows_per_offset=4
    )
    assert res.offset_windows.shape == (9, 4)
    np.testing.assert_allclose(res.energies, res.offset_windows.mean(axis=1))
    # the pooled repeatability (6 + 9 x 4 windows) is close to the true 10 %
    assert 0.07 < res.config.repeat_cv < 0.13
    assert res.summary()["offset_windows"][0] == list(res.offset_windows[0])
    with pytest.raises(InputError, match="windows_per_offset"):
        calibrate(world.robot, world.source, world.vibrator, windows_per_offset=0)


def test_several_windows_per_offset_give_a_truer_width_under_noise():
    # drawn calibrations under 15 % window noise: the width of 3-window means is nearer
    # the truth than that of single windows, in most draws
    errs = {1: [], 3: []}
    for seed in np.random.default_rng(2026).integers(0, 10_000, 12):
        for k in errs:
            w = AnalyticWorld(gaussian(1.5, floor=0.3), energy_noise=0.15, seed=int(seed))
            cfg = RestoreConfig(max_repeat_cv=1.0)
            r = calibrate(
                w.robot,
                w.source,
                w.vibrator,
                sleep=lambda s: None,
                windows_per_offset=k,
                config=cfg,
            )
            errs[k].append(abs(r.fit["width"] - 1.5))
    assert np.median(errs[3]) < np.median(errs[1])
    assert np.mean(errs[3]) < 0.8 * np.mean(errs[1])
