"""Strategy "model" (estimator + policy) judged as a statistic over drawn landscapes.

Every closed-loop test here draws its worlds (peak position, landscape bumps, noise)
from a fixed-seed generator and asserts a rate, not a hand-picked case.  The landscapes
are the calibration's attenuation model (floor + Gaussian) with speckle-scale bumps of
2 % and multiplicative window-to-window noise of 5-20 %.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from vibalign import Axis
from vibalign.control import (
    Observation,
    RestoreConfig,
    center_sd_bound,
    center_variance_after,
    clip_move,
    fit_peak,
    initial_state,
    step,
)
from vibalign.control._policy import model_fit, next_position, pose_variance

# the shapes calibrate() measures on the simulator's reference world (order of magnitude)
SHAPES = {
    Axis.TRANSLATION: {"width": 1.3, "floor": 0.15, "offsets": (1.0, 1.5, 2.0, 2.5, 3.0)},
    Axis.ROTATION: {"width": 6.0, "floor": 0.4, "offsets": (2.5, 5.0, 7.5, 10.0, 12.5)},
}


def landscape(axis, rng):
    """A drawn world: the true peak offset and ``energy(position)`` without the noise."""
    s = SHAPES[axis]
    offset = float(rng.choice(s["offsets"]) * rng.choice([-1.0, 1.0]))
    width = s["width"] * rng.uniform(0.8, 1.25)  # the trial's needle is not the reference
    floor = s["floor"] * rng.uniform(0.7, 1.3)
    phase = rng.uniform(0, 2 * math.pi)
    scale = rng.uniform(0.5, 2.0)  # scanner gain: the controller never sees E_max

    def energy(x):
        g = floor + (1 - floor) * math.exp(-0.5 * ((x - offset) / width) ** 2)
        return scale * g * (1 + 0.02 * math.sin(2 * math.pi * x / (0.7 * width) + phase))

    return offset, energy


def drive(cfg, energy, rng, cv, *, floor=None, max_steps=60):
    """Close the loop on ``energy`` with multiplicative noise ``cv``; returns the final
    position, the windows taken (the final check included) and the status."""
    state = initial_state(cfg)
    pos, n = 0.0, 0
    for _ in range(max_steps):
        e = energy(pos) * max(1.0 + cv * rng.standard_normal(), 0.05)
        state, cmd = step(state, Observation(energy=e, position=pos, noise_floor=floor))
        n += 1
        sent, _ = clip_move(cmd.move, pos, axis=cfg.axis, limits=cfg.limits)
        pos += sent
        if cmd.done:
            return pos, n + (1 if sent != 0 else 0), cmd.status
    raise AssertionError("controller never finished")


def calibrated(axis, cv, **kw):
    s = SHAPES[axis]
    kw.setdefault("strategy", "model")  # an option; "flank" is the default
    return RestoreConfig(axis=axis, width=s["width"], repeat_cv=cv, floor_fraction=s["floor"], **kw)


def rate(axis, cv, tol, *, n=20, seed=0, strategy="model"):
    rng = np.random.default_rng([seed, int(cv * 1000), 0 if axis is Axis.TRANSLATION else 1])
    cfg = calibrated(axis, cv, strategy=strategy)
    ok, positions = 0, []
    for _ in range(n):
        offset, energy = landscape(axis, rng)
        final, windows, _ = drive(cfg, energy, rng, cv)
        ok += abs(final - offset) <= tol
        positions.append(windows)
    return ok, float(np.mean(positions))


@pytest.mark.parametrize("cv", [0.05, 0.10])
def test_translation_restorations_end_within_a_quarter_mm(cv):
    ok, positions = rate(Axis.TRANSLATION, cv, 0.25)
    assert ok >= 18, f"{ok}/20 within 0.25 mm at {cv:.0%} noise"
    assert positions <= 9.0


def test_translation_under_20_percent_noise_still_ends_near_the_plane():
    ok, _ = rate(Axis.TRANSLATION, 0.20, 0.5)
    assert ok >= 18, f"{ok}/20 within 0.5 mm at 20 % noise"


@pytest.mark.parametrize(("cv", "tol"), [(0.05, 1.5), (0.10, 2.5)])
def test_rotation_restorations_end_near_the_plane(cv, tol):
    ok, positions = rate(Axis.ROTATION, cv, tol)
    assert ok >= 18, f"{ok}/20 within {tol} deg at {cv:.0%} noise"
    assert positions <= 9.0


def test_quiet_landscapes_converge_on_the_interval_in_few_windows():
    rng = np.random.default_rng(7)
    cfg = calibrated(Axis.TRANSLATION, 0.002)
    errs, windows, statuses = [], [], []
    for _ in range(20):
        offset, energy = landscape(Axis.TRANSLATION, rng)
        final, n, status = drive(cfg, energy, rng, 0.002)
        errs.append(abs(final - offset))
        windows.append(n)
        statuses.append(status)
    assert sum(e <= 0.1 for e in errs) >= 18
    assert np.mean(windows) <= 7.5
    assert statuses.count("converged") >= 15


def test_model_beats_or_matches_flank_under_noise():
    """The baseline kept for comparison, on the same draws (10 % noise)."""
    ok_model, _ = rate(Axis.TRANSLATION, 0.10, 0.15, seed=3)
    ok_flank, _ = rate(Axis.TRANSLATION, 0.10, 0.15, seed=3, strategy="flank")
    assert ok_model >= ok_flank - 1


# -- the estimator -------------------------------------------------------------------


def test_fit_peak_is_exact_on_the_model():
    x = np.array([-3.0, -1.0, 0.0, 0.7, 2.0, 3.5])
    e = 0.2 + 0.8 * np.exp(-0.5 * ((x - 0.4) / 1.3) ** 2)
    fit = fit_peak(x, e, 0.01 * e, width=1.3, width_prior_cv=0.3)
    assert fit is not None and fit.inside
    assert fit.center == pytest.approx(0.4, abs=1e-4)
    assert fit.width == pytest.approx(1.3, rel=1e-3)
    assert fit.floor == pytest.approx(0.2, abs=1e-4)


def test_fit_peak_interval_covers_the_truth_at_its_stated_rate():
    """95 % intervals over 100 drawn noisy sweeps: coverage within sampling error."""
    rng = np.random.default_rng(11)
    x = np.array([-2.5, -1.5, -0.5, 0.0, 0.5, 1.5, 2.5])
    covered = 0
    for _ in range(100):
        c = rng.uniform(-0.5, 0.5)
        e = 0.2 + 0.8 * np.exp(-0.5 * ((x - c) / 1.3) ** 2)
        e = e * (1 + 0.1 * rng.standard_normal(x.size))
        fit = fit_peak(x, e, 0.1 * e, width=1.3)
        assert fit is not None
        covered += abs(fit.center - c) <= 1.96 * fit.center_sd
    assert 85 <= covered <= 100


def test_interval_narrows_with_more_windows_and_inflates_with_misfit():
    rng = np.random.default_rng(2)
    x = np.linspace(-2.5, 2.5, 5)
    e = 0.2 + 0.8 * np.exp(-0.5 * (x / 1.3) ** 2)
    few = fit_peak(x, e * (1 + 0.05 * rng.standard_normal(5)), 0.05 * e, width=1.3)
    xx = np.tile(x, 4)
    ee = np.tile(e, 4) * (1 + 0.05 * rng.standard_normal(20))
    many = fit_peak(xx, ee, 0.05 * np.tile(e, 4), width=1.3)
    assert many.center_sd < 0.7 * few.center_sd
    # the same data claimed ten times more precise: chi-square inflates the interval back
    tight = fit_peak(xx, ee, 0.005 * np.tile(e, 4), width=1.3)
    assert tight.chi2_red > 10
    assert tight.center_sd > 0.5 * many.center_sd


def test_fit_peak_needs_three_positions():
    assert fit_peak([0.0, 1.0, 1.0], [1.0, 0.5, 0.5], [0.1] * 3, width=1.0) is None
    with pytest.raises(ValueError, match="equal length"):
        fit_peak([0.0, 1.0], [1.0], [0.1], width=1.0)


def test_a_window_on_the_flank_informs_the_centre_more_than_one_on_top():
    x = np.array([-2.0, -0.5, 0.5, 2.0])
    e = 0.2 + 0.8 * np.exp(-0.5 * (x / 1.3) ** 2)
    fit = fit_peak(x, e, 0.05 * e, width=1.3)
    top = center_variance_after(fit, 0.0, 0.05)
    flank = center_variance_after(fit, 1.3, 0.05)
    assert flank < top < fit.center_sd**2 * (1 + 1e-9)


def test_repeated_windows_share_their_pose_bump():
    """Repeating a window averages its noise, never the landscape's bump at that pose."""
    bump, noise = 0.02, 0.003
    variances = [pose_variance(1.0, [noise**2] * n, bump) for n in (1, 2, 4, 16)]
    assert all(a > b for a, b in itertools.pairwise(variances))
    assert variances[-1] >= bump**2
    assert variances[0] == pytest.approx(bump**2 + noise**2)


def test_a_repeat_is_not_chosen_where_the_pose_bump_dominates():
    """Window noise (0.3 %) far below the landscape's bumps (2 %): re-measuring a visited
    flank cannot average its bump, so the design puts the next window at a new pose
    (fitting repeats as independent windows chose the repeat in 4 of these 20 draws)."""
    rng = np.random.default_rng(5)
    cfg = calibrated(Axis.TRANSLATION, 0.003)
    repeats = 0
    for _ in range(20):
        c = float(rng.uniform(-0.05, 0.05))
        xs = [-2.6, -1.3, 0.0, 1.3, 1.3 + float(rng.uniform(0.5, 1.5))]
        bumps = 1 + 0.02 * rng.standard_normal(len(xs))
        hist = [
            (x, (0.15 + 0.85 * math.exp(-0.5 * ((x - c) / 1.3) ** 2)) * b)
            for x, b in zip(xs, bumps, strict=True)
        ]
        sig = [math.hypot(cfg.repeat_cv, cfg.landscape_cv) * e for _, e in hist]
        x = next_position(cfg, model_fit(cfg, hist, sig), hist, sig, floor=None)
        repeats += any(abs(x - h[0]) < 1e-6 for h in hist)
    assert repeats == 0, f"{repeats}/20 designs repeated a pose"


# -- stops decided in the pure step ------------------------------------------------------


@pytest.mark.parametrize("strategy", ["flank", "model"])
def test_no_signal_tries_the_other_side_before_giving_up(strategy):
    cfg = RestoreConfig(e_max=None, strategy=strategy)
    state = initial_state(cfg)
    floor = 1.0
    moves, positions = [], []
    pos = 0.0
    for _ in range(3):
        state, cmd = step(state, Observation(energy=1.5, position=pos, noise_floor=floor))
        moves.append(cmd)
        positions.append(pos)
        pos += cmd.move
        if cmd.done:
            break
    assert [c.note for c in moves][:2] == ["probe step", "no signal: other side"]
    assert positions[2] == pytest.approx(-cfg.probe_step)  # start - S
    assert moves[-1].done and moves[-1].status == "no_signal"


def test_signal_on_the_other_side_is_followed():
    s = SHAPES[Axis.TRANSLATION]
    cfg = RestoreConfig(width=s["width"], floor_fraction=0.05, strategy="model")

    def energy(x):  # needle 3 mm on the negative side; the start barely sees it
        return 0.5 + 10.0 * math.exp(-0.5 * ((x + 3.0) / 1.3) ** 2)

    final, _, status = drive(cfg, energy, np.random.default_rng(0), 0.02, floor=0.4)
    assert status in ("converged", "budget")
    assert abs(final + 3.0) < 0.3


def test_wall_time_stop_is_decided_by_step():
    cfg = RestoreConfig(max_wall_s=10.0)
    state = initial_state(cfg)
    state, cmd = step(state, Observation(energy=1.0, position=0.0, elapsed_s=2.0))
    assert not cmd.done
    state, cmd = step(state, Observation(energy=1.1, position=1.0, elapsed_s=10.5))
    assert cmd.done and cmd.status == "max_wall_time" and cmd.move == 0.0


def test_budget_is_respected_with_the_final_check():
    rng = np.random.default_rng(4)
    for _ in range(10):
        cfg = calibrated(Axis.ROTATION, 0.2, max_positions=7)
        _, energy = landscape(Axis.ROTATION, rng)
        _, windows, status = drive(cfg, energy, rng, 0.2)
        assert windows <= 7
        assert status in ("converged", "budget")


def test_observation_fields_are_validated():
    from vibalign import InputError

    with pytest.raises(InputError, match="noise_floor"):
        step(initial_state(RestoreConfig()), Observation(1.0, 0.0, noise_floor="x"))


# -- what the landscape allows -------------------------------------------------------


def test_center_sd_bound_grows_with_noise_and_floor_and_falls_with_windows():
    b = {
        k: center_sd_bound(width=1.3, floor_fraction=f, cv=cv, windows=n)
        for k, (f, cv, n) in {
            "base": (0.2, 0.05, 6), "noisier": (0.2, 0.10, 6), "flatter": (0.8, 0.05, 6),
            "more": (0.2, 0.05, 24),
        }.items()
    }  # fmt: skip
    assert b["noisier"] == pytest.approx(2 * b["base"], rel=1e-6)  # linear in the CV
    assert b["more"] == pytest.approx(b["base"] / 2, rel=1e-6)  # 1 / sqrt(windows)
    assert b["flatter"] > 2 * b["base"]  # a high floor hides the peak
    assert center_sd_bound(width=2.6, floor_fraction=0.2, cv=0.05, windows=6) == pytest.approx(
        2 * b["base"], rel=1e-6
    )
    with pytest.raises(ValueError, match="floor_fraction"):
        center_sd_bound(width=1.0, floor_fraction=1.0, cv=0.1, windows=3)


def test_no_fit_beats_the_bound_on_drawn_noisy_sweeps():
    # 6 windows per draw, at the bound's own best design (both flanks), the width and
    # floor known: the fitted centres scatter at least as much as the bound says
    rng = np.random.default_rng(31)
    width, ff, cv = 1.3, 0.4, 0.10
    bound = center_sd_bound(width=width, floor_fraction=ff, cv=cv, windows=6)
    x = np.array([-1.1, -1.0, -0.9, 0.9, 1.0, 1.1]) * width
    centres = []
    for _ in range(200):
        truth = rng.normal(0, 0.1)
        e = ff + (1 - ff) * np.exp(-0.5 * ((x - truth) / width) ** 2)
        e = e * (1 + cv * rng.standard_normal(x.size))
        fit = fit_peak(x, e, cv * e, width=width, width_prior_cv=0.0, floor_fraction=ff,
                       floor_prior_sd=1e-3)  # fmt: skip
        centres.append(fit.center - truth)
    sd = float(np.std(centres))
    assert 0.9 * bound <= sd <= 2.0 * bound, (sd, bound)


def test_a_window_with_a_large_stderr_weighs_less():
    from vibalign.control._controller import observation_sigma

    cfg = RestoreConfig(repeat_cv=0.05, landscape_cv=0.0)
    quiet = observation_sigma(cfg, Observation(energy=100.0, position=0.0))
    loud = observation_sigma(cfg, Observation(energy=100.0, position=0.0, stderr=20.0))
    both = observation_sigma(cfg, Observation(100.0, 0.0, spread=10.0, stderr=20.0))
    assert quiet == pytest.approx(5.0)
    assert loud == pytest.approx(math.hypot(5.0, 20.0))
    assert both == pytest.approx(loud)  # the larger of the window's own two estimates
    nan = observation_sigma(cfg, Observation(100.0, 0.0, stderr=float("nan")))
    assert nan == pytest.approx(quiet)


def test_realistic_shaped_landscapes_end_near_the_plane_within_the_budget():
    # the realistic preset's translation landscape as its reference calibration measures
    # it at 120-frame windows (floor 76 % of the peak, 5.7 % window CV; docs/results.md):
    # the bound on the mean error is 0.14 mm with 6 windows on the peak, so the rate
    # asked here is a loose one
    rng = np.random.default_rng([2026, 12, 16])
    width, floor, cv = 1.2, 0.76, 0.06
    cfg = RestoreConfig(
        strategy="model", width=width, repeat_cv=cv, floor_fraction=floor, axis="translation"
    )
    errs, windows = [], []
    for _ in range(20):
        offset = float(rng.choice((1.0, 1.5, 2.0, 2.5, 3.0)) * rng.choice([-1.0, 1.0]))
        w = width * rng.uniform(0.8, 1.25)

        def energy(x, offset=offset, w=w):
            return floor + (1 - floor) * math.exp(-0.5 * ((x - offset) / w) ** 2)

        final, n, _ = drive(cfg, energy, rng, cv)
        errs.append(abs(final - offset))
        windows.append(n)
    assert sum(e <= 0.6 for e in errs) >= 16, errs
    assert max(windows) <= cfg.max_positions
