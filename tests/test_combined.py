"""The combined restoration (axis "both"): the two-dimensional model, its fit, the pure
decision, the closed loop on the simulator and the replay of a combined session."""

from __future__ import annotations

import math

import numpy as np
import pytest
from doubles import NoPixelSizeSource

from vibalign import ConfigError, InputError
from vibalign.control import RestoreConfig, replay_session, restore
from vibalign.control._combined import (
    CombinedObservation,
    combined_step,
    fit_ridge,
    initial_combined_state,
    ridge_energy,
)
from vibalign.hardware._worlds import sim_world

SHAFT = (-18.0, 4.0)


def _model(y, r, cy=0.4, cr=-6.0, shaft=SHAFT):
    return ridge_energy(
        y, r, floor=40.0, amplitude=260.0, center_mm=cy, center_deg=cr, width=1.4, shaft=shaft
    )


def test_ridge_energy_is_the_one_axis_model_without_rotation():
    y = np.linspace(-3, 3, 13)
    e = _model(y, -6.0)
    assert np.allclose(e, 40 + 260 * np.exp(-0.5 * ((y - 0.4) * np.cos(np.radians(6)) / 1.4) ** 2))


def test_ridge_energy_peaks_at_the_centre_and_is_a_ridge():
    gy, gr = np.meshgrid(np.linspace(-3, 3, 121), np.linspace(-18, 6, 97), indexing="ij")
    e = _model(gy, gr)
    i, j = np.unravel_index(np.argmax(e), e.shape)
    assert abs(gy[i, j] - 0.4) <= 0.05 and abs(gr[i, j] + 6.0) <= 0.25
    # turned 8 deg, the best translation puts the plane across the shaft's middle
    col = _model(np.linspace(-4, 4, 801), -6.0 + 8.0)
    y_best = np.linspace(-4, 4, 801)[np.argmax(col)]
    mid = 0.5 * (SHAFT[0] + SHAFT[1])
    assert y_best - 0.4 == pytest.approx(
        -mid * np.sin(np.radians(8)) / np.cos(np.radians(6)), abs=0.03
    )


def test_fit_ridge_recovers_drawn_centres_from_noisy_windows():
    rng = np.random.default_rng(11)
    errors = []
    for _ in range(10):
        cy, cr = rng.uniform(-3, 3), rng.uniform(-12.5, 12.5)
        y = rng.uniform(-4, 4, 14)
        r = rng.uniform(-15, 15, 14)
        e = _model(y, r, cy, cr)
        e = e * (1 + 0.01 * rng.standard_normal(e.size))
        f = fit_ridge(y, r, e, 0.01 * e, shaft=SHAFT, width=1.4, floor_fraction=40 / 300)
        errors.append((abs(f.center_mm - cy), abs(f.center_deg - cr)))
    err = np.array(errors)
    assert np.sum((err[:, 0] < 0.1) & (err[:, 1] < 0.5)) >= 9


def test_fit_ridge_needs_four_poses():
    assert fit_ridge([0, 1, 0], [0, 0, 5], [1, 2, 3], [0.1] * 3, shaft=SHAFT, width=1.4) is None
    with pytest.raises(ValueError, match="equal length"):
        fit_ridge([0, 1], [0], [1, 2], [1, 1], shaft=SHAFT, width=1.4)


def _run_combined_step(cfg, window):
    """The pure step in a loop until done, ``window(pose) -> CombinedObservation``:
    every move within the step limits, the run within the budget; the final pose."""
    state, p, cmd = initial_combined_state(cfg), (0.0, 0.0), None
    for _ in range(cfg.combined_positions + 2):
        state, cmd = combined_step(state, window(p))
        assert abs(cmd.move_mm) <= cfg.limits.max_step_mm + 1e-9
        assert abs(cmd.move_deg) <= cfg.limits.max_step_deg + 1e-9
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)
        if cmd.done:
            break
    assert cmd.done and state.iteration <= cfg.combined_positions
    return p


def test_combined_step_converges_on_a_model_landscape_within_the_budget():
    """The pure decision on drawn model landscapes (no images): rate within tolerance."""
    rng = np.random.default_rng(5)
    cfg = RestoreConfig(axis="both", width=1.4, floor_fraction=0.15, pixel_mm=0.16)
    good = 0
    for _ in range(8):
        cy, cr = rng.uniform(-3, 3), rng.uniform(-12.5, 12.5)

        def window(p, cy=cy, cr=cr):
            e = float(_model(p[0], p[1], cy, cr)) * (1 + 0.01 * rng.standard_normal())
            return CombinedObservation(e, p[0], p[1], noise_floor=2.0, shaft_mm=SHAFT)

        p = _run_combined_step(cfg, window)
        good += abs(p[0] - cy) < 0.2 and abs(p[1] - cr) < 0.6
    assert good >= 7


def test_combined_needs_width_and_pixel_size():
    with pytest.raises(InputError, match="width"):
        initial_combined_state(RestoreConfig(axis="both"))
    w = sim_world(seed=1, preset="small")
    with pytest.raises(InputError, match="pixel_mm"):  # a source that does not know it
        restore(
            w.robot, NoPixelSizeSource(w.source), w.vibrator, RestoreConfig(axis="both", width=1.4)
        )


def _small_config(world) -> RestoreConfig:
    # the small preset's calibrated translation width is close to the default's
    return RestoreConfig(
        axis="both", width=1.4, floor_fraction=0.2, pixel_mm=world.sim.imaging.pixel_mm[1]
    )


def test_combined_restore_records_both_coordinates_and_replays(tmp_path):
    from vibalign.session import H5SessionWriter

    w = sim_world(seed=3, preset="small")
    w.sim.misalign(offset_mm=1.2, rotation_deg=-6.0)
    path = tmp_path / "both.h5"
    s = restore(
        w.robot,
        w.source,
        w.vibrator,
        _small_config(w),
        sinks=[H5SessionWriter(path, fsync=False)],
        **w.restore_kwargs(),
    )
    assert s.status in ("converged", "budget")
    acqs = s.acquisitions
    assert all("position_deg" in a.extra for a in acqs[:-1])
    assert any(abs(a.extra["position_deg"]) > 1 for a in acqs)  # the rotation moved
    for a in acqs[:-1]:  # every move within each axis's step limit
        mm, deg = a.extra["move_sent"]
        assert abs(mm) <= 2.0 + 1e-9 and abs(deg) <= 5.0 + 1e-9
    rep = replay_session(path)
    assert rep.energies_match and rep.decisions_match
    assert len(rep.decisions) >= 6
    assert all(len(d["move_replayed"]) == 2 for d in rep.decisions)
    assert any(d["move_replayed"][1] != 0 for d in rep.decisions)


def test_replay_of_combined_session_detects_a_changed_decision(tmp_path):
    from vibalign.session import H5SessionWriter

    w = sim_world(seed=4, preset="small")
    w.sim.misalign(offset_mm=-1.0, rotation_deg=5.0)
    path = tmp_path / "both.h5"
    cfg = _small_config(w)
    restore(w.robot, w.source, w.vibrator, cfg, sinks=[H5SessionWriter(path, fsync=False)],
            **w.restore_kwargs())  # fmt: skip
    other = replay_session(path, config=cfg.replace(probe_step=1.0))
    assert other.config_override and other.decision_differences


def test_shaft_view_reads_a_window_without_a_line_along_the_earlier_shaft():
    """A window far from the needle shows no line: its profile is read along the shaft
    an earlier window located, so the model sees the bins at their floors."""
    from vibalign.control._combined import shaft_view

    rng = np.random.default_rng(3)
    shape, pixel_mm = (160, 200), 0.2
    rows, cols = np.indices(shape, dtype=float)
    across = (rows - 40.0) - (cols - 30.0) * math.tan(math.radians(25.0))  # a 25 deg shaft
    band = np.exp(-0.5 * (across / 2.5) ** 2) * ((cols > 30) & (cols < 170))
    near = 10.0 * band + rng.exponential(1.0, shape)
    far = rng.exponential(1.0, shape)  # the plane off the needle: no line
    extent, profile, est = shaft_view(near, pixel_mm=pixel_mm)
    assert extent is not None and est is not None and len(profile) >= 5
    assert shaft_view(far, pixel_mm=pixel_mm) == (None, None, None)
    extent_far, profile_far, est_far = shaft_view(far, pixel_mm=pixel_mm, along=est)
    assert extent_far is None and est_far is None
    assert [x for x, _ in profile_far] == [x for x, _ in profile]  # the same bins
    assert all(0.5 < e < 2.0 for _, e in profile_far)  # near the floor (mean 1)
    assert all(e > 3.0 for _, e in profile)
    # a window that shows its own line keeps its own
    assert shaft_view(near, pixel_mm=pixel_mm, along=est)[1] == profile


def test_combined_restore_in_the_shaft_region_measures_there_and_replays(tmp_path):
    """axis "both" with region "shaft": every window's E is the mean over its own shaft
    region (not the image), and replay re-measures it so, decision for decision."""
    from vibalign.energy import energy_metric
    from vibalign.session import H5SessionWriter

    w = sim_world(seed=5, preset="small")
    w.sim.misalign(offset_mm=0.8, rotation_deg=4.0)
    path = tmp_path / "both_region.h5"
    cfg = _small_config(w).replace(region="shaft", metric="tapered")
    s = restore(w.robot, w.source, w.vibrator, cfg, sinks=[H5SessionWriter(path, fsync=False)],
                **w.restore_kwargs())  # fmt: skip
    assert s.status in ("converged", "budget")
    a = s.acquisitions[0]
    assert a.energy != pytest.approx(energy_metric(a.heatmap), rel=1e-3)
    rep = replay_session(path)
    assert rep.energies_match and rep.decisions_match


def test_fit_profile_recovers_drawn_centres_from_noisy_profiles():
    from vibalign.control._combined import fit_profile

    rng = np.random.default_rng(12)
    bins = np.arange(-18.0, 4.1, 3.0)
    errors = []
    for _ in range(10):
        cy, cr = rng.uniform(-3, 3), rng.uniform(-12.5, 12.5)
        floors, amps = rng.uniform(100, 300, bins.size), rng.uniform(800, 2000, bins.size)
        y, r = rng.uniform(-4, 4, 8), rng.uniform(-15, 15, 8)
        profiles = []
        for yi, ri in zip(y, r, strict=True):
            d = (yi - cy) * np.cos(np.radians(cr))
            g = np.exp(-((d + bins * np.sin(np.radians(ri - cr))) ** 2) / (2 * 1.4**2))
            e = (floors + amps * g) * (1 + 0.02 * rng.standard_normal(bins.size))
            profiles.append(tuple(zip(bins.tolist(), e.tolist(), strict=True)))
        f = fit_profile(y, r, profiles, width=1.4)
        errors.append((abs(f.center_mm - cy), abs(f.center_deg - cr)))
    err = np.array(errors)
    assert np.sum((err[:, 0] < 0.1) & (err[:, 1] < 0.5)) >= 9
    assert fit_profile(y[:3], r[:3], profiles[:3], width=1.4) is None  # too few poses


@pytest.mark.slow
def test_combined_restore_on_drawn_small_worlds_brings_the_translation_back():
    """Closed loop, small preset (its shaft lies under the probe's centre line, the hard
    case for the rotation: only the translation is held to a tolerance here)."""
    rng = np.random.default_rng(2024)
    ok_mm = better_deg = 0
    n = 5
    for _ in range(n):
        d, th = rng.uniform(-2.5, 2.5), rng.uniform(-10, 10)
        w = sim_world(seed=int(rng.integers(1, 10**6)), preset="small",
                      insertion_angle_deg=float(rng.uniform(25, 45)))  # fmt: skip
        w.sim.misalign(offset_mm=d, rotation_deg=th)
        cfg = _small_config(w)
        s = restore(w.robot, w.source, w.vibrator, cfg, keep_frames=False,
                    **w.restore_kwargs())  # fmt: skip
        # the budget, the final check and a longer last move; the echo's windows after it
        triples = 1 + (cfg.echo_translation_step is not None)  # translation, then the turn
        echo = triples * (3 + 2 * cfg.echo_shifts) + 2 * cfg.echo_rotation_widen
        most = cfg.combined_positions + 2 + echo * cfg.uses_echo
        assert s.status in ("converged", "budget") and len(s) <= most
        t = w.truth()
        ok_mm += abs(t["offset_mm"]) < 0.35
        better_deg += abs(t["rotation_deg"]) < max(abs(th), 2.0)
    assert ok_mm >= 4 and better_deg >= 3


def test_fit_profile_leaves_out_a_bin_few_windows_saw():
    """An end bin reached by few windows (its energy from the pixels by the tip or the
    image edge: an outlier) does not enter the fit."""
    from vibalign.control._combined import fit_profile

    rng = np.random.default_rng(13)
    bins = np.arange(-18.0, 4.1, 1.5)
    errors = []
    for _ in range(10):
        cy, cr = rng.uniform(-3, 3), rng.uniform(-12.5, 12.5)
        floors, amps = rng.uniform(100, 300, bins.size), rng.uniform(800, 2000, bins.size)
        y, r = rng.uniform(-4, 4, 10), rng.uniform(-15, 15, 10)
        profiles = []
        for i, (yi, ri) in enumerate(zip(y, r, strict=True)):
            d = (yi - cy) * np.cos(np.radians(cr))
            g = np.exp(-((d + bins * np.sin(np.radians(ri - cr))) ** 2) / (2 * 1.4**2))
            e = (floors + amps * g) * (1 + 0.02 * rng.standard_normal(bins.size))
            prof = list(zip(bins.tolist(), e.tolist(), strict=True))
            if i < 4:  # 4 of 10 windows reach a bin beyond the tip, with wild energies
                prof.append((6.0, float(rng.uniform(2000, 8000))))
            profiles.append(tuple(prof))
        f = fit_profile(y, r, profiles, width=1.4)
        assert 6.0 not in f.bins
        errors.append((abs(f.center_mm - cy), abs(f.center_deg - cr)))
    err = np.array(errors)
    assert np.sum((err[:, 0] < 0.1) & (err[:, 1] < 0.5)) >= 9


def _profiles(rng, bins, cy, cr, y, r, cv):
    floors, amps = rng.uniform(100, 300, bins.size), rng.uniform(800, 2000, bins.size)
    out = []
    for yi, ri in zip(y, r, strict=True):
        d = (yi - cy) * np.cos(np.radians(cr))
        g = np.exp(-((d + bins * np.sin(np.radians(ri - cr))) ** 2) / (2 * 1.4**2))
        e = (floors + amps * g) * (1 + cv * rng.standard_normal(bins.size))
        out.append(tuple(zip(bins.tolist(), e.tolist(), strict=True)))
    return out


def test_rotation_prior_holds_a_flat_ridge_and_leaves_a_pinned_rotation():
    """A short steep shaft far beside the centre line under bin noise: the rotation is
    poorly observable along the ridge, and the prior draws the estimate towards the
    start and narrows it; a long shaft pins the rotation and the prior hardly moves it."""
    from vibalign.control._combined import fit_profile

    rng = np.random.default_rng(21)
    short, long_ = np.arange(-19.5, -12.9, 1.5), np.arange(-18.0, 15.1, 1.5)
    shrunk = moved = 0
    err_free, err_prior = [], []
    n = 10
    for _ in range(n):
        cy, cr = rng.uniform(-2, 2), rng.uniform(-6, 6)
        y, r = rng.uniform(-3, 3, 8), rng.uniform(-8, 8, 8)
        kw = {"width": 1.4, "profile_cv": 0.18}
        prof = _profiles(rng, short, cy, cr, y, r, 0.18)
        free = fit_profile(y, r, prof, **kw)
        prior = fit_profile(y, r, prof, rotation_prior_sd=10.0, **kw)
        shrunk += abs(prior.center_deg) <= abs(free.center_deg) + 1e-6
        assert prior.sd_deg <= free.sd_deg + 1e-9
        err_free.append(abs(free.center_deg - cr))
        err_prior.append(abs(prior.center_deg - cr))
        prof = _profiles(rng, long_, cy, cr, y, r, 0.05)
        a = fit_profile(y, r, prof, width=1.4)
        b = fit_profile(y, r, prof, width=1.4, rotation_prior_sd=10.0)
        moved += abs(a.center_deg - b.center_deg) > 0.05
    assert shrunk >= 9 and moved <= 1
    assert np.mean(err_prior) <= np.mean(err_free)


def test_shaft_sd_is_small_along_the_ridge_and_large_across_it():
    from vibalign.control._combined import RidgeFit, shaft_sd

    def fit(cov2):
        cov = np.eye(5)
        cov[2:4, 2:4] = cov2
        return RidgeFit(0.4, -3.0, 0.0, 0.0, 10.0, 100.0, 1.4, 1.0, (-20.0, -13.0), cov)

    # a turn of 1 deg about x = -16.5 moves the pivot by 16.5 sin(1 deg) = 0.288 mm
    k = 16.5 * np.pi / 180
    along = np.array([[k * k, k], [k, 1.0]]) * 4.0  # 2 deg sd, perfectly along the ridge
    ends = shaft_sd(fit(along), (-20.0, -13.0))
    assert max(ends) < 0.13 and max(ends) == pytest.approx(2 * 3.5 * np.pi / 180, rel=0.02)
    across = np.diag([0.3**2, 1e-8])  # 0.3 mm of pure translation: both ends 0.3 mm off
    off = 0.3 * np.cos(np.radians(3.0))  # the pivot moves along the elevation axis
    assert shaft_sd(fit(across), (-20.0, -13.0)) == pytest.approx((off, off), rel=1e-3)


def test_combined_step_looks_around_the_one_window_that_saw_the_shaft():
    """When too few windows located the shaft for the profile model, the next window is
    around the one that did, not wherever the E_avg model points."""
    cfg = RestoreConfig(axis="both", width=1.4, floor_fraction=0.15, pixel_mm=0.16)
    state, p = initial_combined_state(cfg), (0.0, 0.0)
    prof = tuple((float(x), 500.0 + 10 * x) for x in np.arange(-18.0, 4.1, 1.5))
    notes = []
    for i in range(7):
        saw = i == 3  # only the fourth opening window sees the shaft
        obs = CombinedObservation(
            1000.0 + 5 * i, p[0], p[1], noise_floor=2.0,
            shaft_mm=SHAFT if saw else None, profile=prof if saw else None,
        )  # fmt: skip
        state, cmd = combined_step(state, obs)
        notes.append(cmd.note)
        if i == 4:
            seen = state.history[3]
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)
        if i >= 4:
            dist = np.hypot((p[0] - seen[0]) / cfg.flank, (p[1] - seen[1]) / cfg.rotation_flank)
            assert cmd.note == "shaft anchor" and dist <= 1.5
    assert notes[:4] == ["design"] * 4  # the opening design is not changed


def _bumpy_landscape(rng, bins, cy, cr, *, cv=0.18, share=0.75, ell_mm=0.2):
    """A shaft-profile landscape with the simulator's measured bumps: relative bumps of
    ``cv``, a share ``share`` of them a smooth random function of each bin's elevation
    ``u`` (correlation length ``ell_mm``, random Fourier features), fixed for the
    landscape, the rest new in every window.  Returns ``profile(y, r)``."""
    m = 64
    freq = rng.standard_normal((bins.size, m)) / ell_mm
    phase = rng.uniform(0, 2 * np.pi, (bins.size, m))
    floors, amps = rng.uniform(100, 300, bins.size), rng.uniform(800, 2000, bins.size)

    def profile(y, r):
        u = (y - cy) * np.cos(np.radians(cr)) + bins * np.sin(np.radians(r - cr))
        smooth = np.sqrt(2.0 / m) * np.cos(freq * u[:, None] + phase).sum(-1)
        rel = np.sqrt(share) * smooth + np.sqrt(1 - share) * rng.standard_normal(bins.size)
        e = (floors + amps * np.exp(-(u**2) / (2 * 1.4**2))) * (1 + cv * rel)
        return tuple(zip(bins.tolist(), e.tolist(), strict=True))

    return profile


def _bumpy_profiles(rng, bins, cy, cr, y, r, **kw):
    """The profiles of :func:`_bumpy_landscape` at the poses ``(y, r)``."""
    profile = _bumpy_landscape(rng, bins, cy, cr, **kw)
    return [profile(yi, ri) for yi, ri in zip(y, r, strict=True)]


def test_correlated_bins_give_an_interval_that_covers_the_centre_more_often():
    """Windows clustered near the centre, as a converging run takes them, over bins
    whose bumps are correlated in elevation: independent windows overstate what the
    cluster tells (the interval misses the centre), the correlated covariance less so;
    the estimate itself is the same."""
    from vibalign.control._combined import fit_profile

    rng = np.random.default_rng(5)
    bins = np.arange(-15.0, 15.1, 1.5)
    covered = {0.0: 0, 0.75: 0}
    n = 40
    for _ in range(n):
        cy, cr = rng.uniform(-2, 2), rng.uniform(-6, 6)
        y, r = cy + rng.normal(0, 0.4, 10), cr + rng.normal(0, 1.5, 10)
        prof = _bumpy_profiles(rng, bins, cy, cr, y, r)
        fits = {c: fit_profile(y, r, prof, width=1.4, profile_corr=c) for c in covered}
        assert fits[0.75].center_deg == fits[0.0].center_deg
        for c, f in fits.items():
            covered[c] += abs(f.center_deg - cr) <= 1.96 * f.sd_deg
    assert covered[0.75] >= covered[0.0] + 5  # measured 27 against 18 of 40
    assert covered[0.75] >= 0.55 * n


def test_correlated_bins_predict_that_a_repeated_pose_tells_little():
    from vibalign.control._combined import fit_profile

    rng = np.random.default_rng(8)
    bins = np.arange(-15.0, 15.1, 1.5)
    less = 0
    n = 10
    for _ in range(n):
        cy, cr = rng.uniform(-2, 2), rng.uniform(-6, 6)
        y, r = cy + rng.uniform(-2, 2, 8), cr + rng.uniform(-6, 6, 8)
        prof = _bumpy_profiles(rng, bins, cy, cr, y, r)
        gains = {}
        for c in (0.0, 0.75):
            f = fit_profile(y, r, prof, width=1.4, profile_corr=c)
            vy, vr = f.variances_after(float(y[0]), float(r[0]))
            assert 0 < vr <= f.sd_deg**2 * (1 + 1e-9) and 0 < vy <= f.sd_mm**2 * (1 + 1e-9)
            gains[c] = 1.0 - vr / f.sd_deg**2
        less += gains[0.75] < gains[0.0]
    assert less >= 9


def test_correlated_information_tends_to_the_independent_fits_covariance():
    """With a vanishing share the Fisher information of the correlated bins (floors and
    amplitudes profiled out per bin) gives the independent fit's covariance."""
    from vibalign.control._combined import fit_profile

    rng = np.random.default_rng(3)
    bins = np.arange(-15.0, 15.1, 1.5)
    close = 0
    for _ in range(5):
        cy, cr = rng.uniform(-2, 2), rng.uniform(-6, 6)
        y, r = rng.uniform(-3, 3, 9), rng.uniform(-8, 8, 9)
        prof = _profiles(rng, bins, cy, cr, y, r, 0.18)
        a, b = (fit_profile(y, r, prof, width=1.4, profile_corr=c, rotation_prior_sd=10.0)
                for c in (0.0, 1e-9))  # fmt: skip
        assert b.center_mm == a.center_mm and b.center_deg == a.center_deg
        close += abs(b.sd_mm / a.sd_mm - 1) < 0.05 and abs(b.sd_deg / a.sd_deg - 1) < 0.05
    assert close >= 4


def test_narrowing_candidates_reach_out_by_narrow_far():
    from vibalign.control._combined import narrow_offsets

    base = RestoreConfig(axis="both", width=1.4, pixel_mm=0.16, narrow_far=2.0)
    assert RestoreConfig(axis="both").narrow_far is None  # an option, not the default
    for shaft in (None, (-18.0, 4.0)):
        near = narrow_offsets(base.replace(narrow_far=None), shaft)
        far = narrow_offsets(base.replace(narrow_far=2.0), shaft)
        assert max(abs(r) for _, r in near) == pytest.approx(base.rotation_flank)
        assert max(abs(y) for y, r in near if r == 0) == pytest.approx(base.flank)
        assert max(abs(r) for _, r in far) == pytest.approx(2 * base.rotation_flank)
        assert max(abs(y) for y, r in far if r == 0) == pytest.approx(2 * base.flank)
        assert set(near) <= set(far) and len(far) == len(near) + 4 + (4 if shaft else 0)
    # a turn about the shaft's middle keeps the crossing in place: d = -x_mid sin(theta)
    (y, r), mid = narrow_offsets(base, (-18.0, 4.0))[3], -7.0
    assert y == pytest.approx(-mid * math.sin(math.radians(r)))


def test_combined_step_with_far_candidates_on_bumpy_profile_landscapes():
    """Closed loop of the pure step on drawn profile landscapes whose bumps are
    correlated in elevation: every move within the step limits, and the runs end near
    the centre."""
    bins = np.arange(-18.0, 4.1, 1.5)
    shaft = (float(bins[0]), float(bins[-1]))
    rng = np.random.default_rng(17)
    cfg = RestoreConfig(axis="both", width=1.4, floor_fraction=0.15, pixel_mm=0.16,
                        narrow_far=2.0)  # fmt: skip
    assert cfg.profile_corr > 0  # the default under test
    good, n = 0, 8
    for _ in range(n):
        cy, cr = rng.uniform(-2.5, 2.5), rng.uniform(-10, 10)
        profile = _bumpy_landscape(rng, bins, cy, cr)

        def window(p, profile=profile):
            prof = profile(*p)
            e = float(np.mean([v for _, v in prof]))
            return CombinedObservation(e, p[0], p[1], noise_floor=2.0, shaft_mm=shaft,
                                       profile=prof)  # fmt: skip

        p = _run_combined_step(cfg, window)
        good += abs(p[0] - cy) < 0.3 and abs(p[1] - cr) < 1.5
    assert good >= n - 2


def test_narrow_far_is_beyond_one_flank():
    with pytest.raises(ConfigError, match="narrow_far"):
        RestoreConfig(axis="both", narrow_far=1.0)
