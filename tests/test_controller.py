"""The pure controller on synthetic energy landscapes."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from doubles import gaussian, lorentzian, plateau, with_local_max

from vibalign import Axis, ConfigError, InputError
from vibalign.control import (
    Command,
    Observation,
    Phase,
    RestoreConfig,
    SafetyLimits,
    attenuation_peak,
    clip_move,
    flank_center,
    global_peak,
    initial_state,
    parabolic_peak,
    peak_estimate,
    step,
)


def drive(landscape, offset, config, *, noise=0.0, seed=0, max_steps=100):
    """Run the controller against ``landscape(true misalignment)``; returns the final
    true misalignment, the status and the commands."""
    rng = np.random.default_rng(seed)
    state = initial_state(config)
    pos = 0.0
    commands: list[Command] = []
    phases = []
    for _ in range(max_steps):
        e = landscape(offset + pos) * max(1.0 + noise * rng.standard_normal(), 0.0)
        phases.append(state.phase)
        state, cmd = step(state, Observation(energy=e, position=pos))
        commands.append(cmd)
        sent, _ = clip_move(cmd.move, pos, axis=config.axis, limits=config.limits)
        pos += sent
        if cmd.done:
            return offset + pos, cmd.status, commands, phases
    raise AssertionError("controller never finished")


GAUSS = gaussian(1.5, floor=0.01)


@pytest.mark.parametrize("strategy", ["refine", "flank"])
@pytest.mark.parametrize("offset", [-3.0, -2.0, -1.0, 0.0, 1.0, 2.5, 3.0])
def test_refine_converges_on_gaussian_peak(offset, strategy):
    cfg = RestoreConfig(e_max=1.01, strategy=strategy)
    final, status, commands, _ = drive(GAUSS, offset, cfg)
    assert status == "converged"
    assert abs(final) < 0.05
    assert len(commands) <= 8


@pytest.mark.parametrize("offset", [-3.0, -1.5, 1.5, 3.0])
def test_paper_strategy_converges_near_the_peak(offset):
    cfg = RestoreConfig(strategy="paper", e_max=1.01)
    final, status, _, _ = drive(GAUSS, offset, cfg)
    assert status == "converged"
    assert abs(final) < 1.0


@pytest.mark.parametrize("strategy", ["refine", "flank"])
@pytest.mark.parametrize("offset", [-12.5, -5.0, 7.5, 12.5])
def test_rotation_on_lorentzian_peak(offset, strategy):
    cfg = RestoreConfig(axis=Axis.ROTATION, e_max=1.0, strategy=strategy)
    final, status, commands, _ = drive(lorentzian(6.0), offset, cfg)
    assert status == "converged"
    assert abs(final) < 0.3  # the flank model is Gaussian: a Lorentzian costs a little
    assert all(abs(c.move) <= 5.0 + 1e-9 for c in commands)


@pytest.mark.parametrize("strategy", ["refine", "flank"])
def test_refine_is_accurate_with_noisy_energies_at_least_18_of_20(strategy):
    # offsets and noise seeds from a fixed-seed generator, not hand-picked
    rng = np.random.default_rng(7013)
    cfg = RestoreConfig(e_max=1.01, threshold=0.05, strategy=strategy)
    finals = []
    offsets, seeds = rng.uniform(-3.0, 3.0, 20), rng.integers(0, 2**31 - 1, 20)
    for offset, seed in zip(offsets, seeds, strict=True):
        final, status, _, _ = drive(GAUSS, float(offset), cfg, noise=0.03, seed=int(seed))
        finals.append(final if status == "converged" else math.inf)
    hits = sum(abs(f) < 0.3 for f in finals)
    assert hits >= 18, f"{hits} of 20 within 0.3 mm: {np.round(finals, 3)}"


def test_stops_on_a_plateau():
    land = plateau(0.75, 1.0)
    final, status, _, _ = drive(land, 2.5, RestoreConfig(e_max=1.0, strategy="flank"))
    assert status == "converged"
    assert abs(final) <= 0.75 + 0.1
    # a flat top has no centre to narrow: strategy "model" spends its budget on it
    # and ends on the top
    final, status, commands, _ = drive(land, 2.5, RestoreConfig(e_max=1.0, strategy="model"))
    assert status == "budget"
    assert abs(final) <= 0.75 + 0.1
    assert len(commands) < RestoreConfig().max_positions
    final, status, _, _ = drive(land, 2.5, RestoreConfig(strategy="paper", e_max=1.0))
    assert status == "converged"
    assert abs(final) <= 1.0


@pytest.mark.parametrize("start", [5.0, 5.5, 6.5])
@pytest.mark.parametrize("strategy", ["paper", "refine"])
def test_escapes_local_maximum_below_low_energy_filter(start, strategy):
    land = with_local_max(gaussian(1.5), at=5.5, height=0.1)
    cfg = RestoreConfig(strategy=strategy, e_max=1.0)
    final, status, commands, _ = drive(land, start, cfg)
    assert status == "converged"
    assert abs(final) < 1.0  # at the main peak, not at the bump (5.5)
    assert any("escape" in c.note for c in commands)


@pytest.mark.parametrize("strategy", ["paper", "refine"])
def test_local_maximum_above_filter_is_where_it_stops(strategy):
    # a broad bump higher than 20 % of E_max: the low-energy filter does not apply, and
    # (as in the paper) the controller settles on it -- documented limitation
    land = with_local_max(gaussian(1.5), at=6.0, height=0.5, width=1.0)
    final, status, _, _ = drive(land, 6.0, RestoreConfig(strategy=strategy, e_max=1.0))
    assert status == "converged"
    assert abs(final - 6.0) < 0.5


def test_first_two_commands_are_the_probe_step_and_direction():
    cfg = RestoreConfig(probe_step=1.0)
    state = initial_state(cfg)
    assert state.phase is Phase.MEASURE_START
    state, cmd = step(state, Observation(energy=0.2, position=0.0))
    assert cmd.move == 1.0 and not cmd.done
    assert state.phase is Phase.PROBE_STEP
    # energy rose: keep the direction
    s2, cmd2 = step(state, Observation(energy=0.5, position=1.0))
    assert s2.phase is Phase.SEEK and s2.direction == 1 and cmd2.move > 0
    # energy fell: reverse
    s3, cmd3 = step(state, Observation(energy=0.1, position=1.0))
    assert s3.direction == -1 and cmd3.move < 0


def test_step_is_pure_and_deterministic():
    cfg = RestoreConfig(e_max=1.0)
    obs = [Observation(0.1, 0.0), Observation(0.3, 1.0), Observation(0.6, 2.0)]
    state = initial_state(cfg)
    snapshot = dataclasses.asdict(state)
    out1 = []
    s = state
    for o in obs:
        s, c = step(s, o)
        out1.append(c)
    s = state
    out2 = []
    for o in obs:
        s, c = step(s, o)
        out2.append(c)
    assert out1 == out2
    assert dataclasses.asdict(state) == snapshot


def test_max_iterations_ends_the_run():
    cfg = RestoreConfig(max_iterations=4, e_max=1.0)
    flat = lambda x: 0.01  # noqa: E731 - always below the filter: never converges
    _, status, commands, _ = drive(flat, 0.0, cfg)
    assert status == "max_iterations"
    assert len(commands) == 4


def test_done_controller_refuses_more_steps():
    cfg = RestoreConfig(max_iterations=3)
    s = initial_state(cfg)
    for k in range(3):
        s, c = step(s, Observation(energy=0.01, position=float(k)))
    assert c.done and s.phase is Phase.DONE
    with pytest.raises(InputError, match="initial_state"):
        step(s, Observation(energy=0.01, position=0.0))


@pytest.mark.parametrize("bad", [float("nan"), -1.0, float("inf")])
def test_bad_energy_is_rejected(bad):
    with pytest.raises(InputError, match="energy"):
        step(initial_state(RestoreConfig()), Observation(energy=bad, position=0.0))


def test_normalize_makes_gains_scale_free():
    raw = RestoreConfig(e_max=1.0)
    scaled = RestoreConfig(e_max=1000.0)
    a = drive(GAUSS, 2.0, raw)
    b = drive(lambda x: 1000 * GAUSS(x), 2.0, scaled)
    assert [c.move for c in a[2]] == pytest.approx([c.move for c in b[2]])
    # the literal raw form needs a gain in raw-energy units
    literal = RestoreConfig(normalize=False, kp=4.0, threshold=0.03, e_max=1.0)
    assert drive(GAUSS, 2.0, literal)[1] == "converged"


def test_parabolic_peak_exact_for_gaussian():
    g = gaussian(1.3, center=0.4)
    xs = [-1.0, 0.2, 1.5]
    assert parabolic_peak(xs, [g(x) for x in xs]) == pytest.approx(0.4, abs=1e-9)
    # not concave: the middle point
    assert parabolic_peak([0, 1, 2], [1, 1, 1]) == 1.0
    assert peak_estimate([(0.0, 1.0), (1.0, 2.0)]) is None


def test_config_validation_names_the_field():
    with pytest.raises(ConfigError, match=r"^kp:"):
        RestoreConfig(kp=-1)
    with pytest.raises(ConfigError, match=r"^axis:"):
        RestoreConfig(axis="sideways")
    with pytest.raises(ConfigError, match=r"^max_step:"):
        RestoreConfig(max_step=3.0)  # above the 2 mm safety limit
    with pytest.raises(ConfigError, match=r"^strategy:"):
        RestoreConfig(strategy="fast")
    with pytest.raises(ConfigError, match=r"^window_frames:"):
        RestoreConfig(window_frames=2)
    with pytest.raises(ConfigError, match=r"^band:"):
        RestoreConfig(band=(2.5, 1.5))
    with pytest.raises(ConfigError, match=r"^limits.max_step_mm:"):
        SafetyLimits(max_step_mm=0)
    with pytest.raises(ConfigError, match=r"^low_energy_fraction:"):
        RestoreConfig(low_energy_fraction=1.5)
    for bad in (0.5, -0.01):
        with pytest.raises(ConfigError, match=r"^trim:"):
            RestoreConfig(trim=bad)
    with pytest.raises(ConfigError, match=r"^bogus: unknown setting"):
        RestoreConfig.from_dict({"bogus": 1})


def test_axis_defaults_and_roundtrip(tmp_path):
    r = RestoreConfig(axis="rotation")
    assert r.probe_step == 2.5 and r.max_step == 5.0
    cfg = RestoreConfig(axis="rotation", kp=7.0, e_max=3.5, roi=(1, 2, 10, 20), trim=0.01)
    assert RestoreConfig.from_dict(cfg.to_dict()) == cfg
    path = cfg.to_toml(tmp_path / "c.toml", comment="calibrated\nby test")
    assert path.read_text().startswith("# calibrated")
    assert RestoreConfig.from_toml(path) == cfg
    (tmp_path / "bad.toml").write_text("kp = [")
    with pytest.raises(ConfigError, match="not valid TOML"):
        RestoreConfig.from_toml(tmp_path / "bad.toml")
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.kp = 1.0  # type: ignore[misc]


def test_clip_move_limits_step_and_travel():
    lim = SafetyLimits()
    assert clip_move(1.0, 0.0, axis="translation", limits=lim) == (1.0, False)
    assert clip_move(5.0, 0.0, axis="translation", limits=lim) == (2.0, True)
    assert clip_move(-9.0, 0.0, axis="rotation", limits=lim) == (-5.0, True)
    sent, clipped = clip_move(2.0, 9.5, axis="translation", limits=lim)
    assert sent == pytest.approx(0.5) and clipped
    # already outside (robot overshoot): never pushed further out, may come back
    assert clip_move(1.0, 10.5, axis="translation", limits=lim) == (0.0, True)
    assert clip_move(-1.0, 10.5, axis="translation", limits=lim) == (-1.0, False)
    assert clip_move(float("nan"), 0.0, axis="translation", limits=lim) == (0.0, True)


def dipped(x):
    """A broad peak with a dip at the top (image plane inside the needle) and a bump."""
    return (
        GAUSS(x)
        - 0.12 * math.exp(-0.5 * (x / 0.35) ** 2)
        + 0.06 * math.exp(-0.5 * ((x - 0.6) / 0.3) ** 2)
    )


@pytest.mark.parametrize("offset", [-3.0, -2.0, 1.0, 2.5, 3.0])
def test_flank_strategy_finds_the_centre_despite_a_dip(offset):
    cfg = RestoreConfig(strategy="flank", e_max=1.0, width=1.5)
    final, status, commands, _ = drive(dipped, offset, cfg)
    assert status == "converged"
    assert abs(final) < 0.1
    assert commands[-1].done


def test_flank_strategy_is_accurate_over_offsets_on_a_dipped_peak():
    offsets = [-3.0, -2.5, -2.0, -1.5, 1.5, 2.0, 2.5, 3.0]
    cfg = RestoreConfig(strategy="flank", e_max=1.0, width=1.5)
    finals = np.array([drive(dipped, o, cfg)[0] for o in offsets])
    assert np.all(np.abs(finals) < 0.25)
    assert np.mean(np.abs(finals)) < 0.1


def test_global_peak_averages_bumps():
    rng = np.random.default_rng(3)
    xs = np.linspace(-4, 4, 11)
    hist = [(x, GAUSS(x - 0.3) * (1 + 0.03 * rng.standard_normal())) for x in xs]
    assert global_peak(hist) == pytest.approx(0.3, abs=0.15)
    assert global_peak([(0.0, 1.0), (1.0, 0.5)]) is None


def test_attenuation_peak_recovers_a_floored_peak_from_uneven_positions():
    # a rotation-like landscape: 45 % floor, width 7 deg, peak at 1.2, sampled unevenly
    def land(x):
        return 0.45 + 0.55 * math.exp(-0.5 * ((x - 1.2) / 7.0) ** 2)

    xs = [-10.0, -5.0, -2.5, 0.0, 2.5, 7.5, 12.5]
    hist = [(x, land(x)) for x in xs]
    assert attenuation_peak(hist, width=7.0) == pytest.approx(1.2, abs=1e-4)
    # with 3 % multiplicative noise it stays close
    rng = np.random.default_rng(0)
    noisy = [(x, e * (1 + 0.03 * rng.standard_normal())) for x, e in hist]
    assert attenuation_peak(noisy, width=7.0) == pytest.approx(1.2, abs=0.6)
    # too few points, a peak beyond the visited positions, a bad width: no estimate
    assert attenuation_peak(hist[:3], width=7.0) is None
    rising = [(x, land(x - 30.0)) for x in xs]
    assert attenuation_peak(rising, width=7.0) is None
    assert attenuation_peak(hist, width=0.0) is None


def test_flank_strategy_without_calibrated_width():
    cfg = RestoreConfig(strategy="flank", e_max=1.0)
    final, status, _, _ = drive(GAUSS, 2.5, cfg, noise=0.01)
    assert status == "converged"
    assert abs(final) < 0.2


def test_flank_center_is_exact_for_a_gaussian():
    g = gaussian(2.0, center=0.37)
    pts = [(-1.5, g(-1.5)), (2.2, g(2.2))]
    assert flank_center(pts, width=2.0) == pytest.approx(0.37, abs=1e-9)
    assert flank_center([(1.0, 1.0), (1.0, 2.0)], width=1.0) == 1.0


def _bump_then_peak(x):
    # broad rotation peak at 0 over a floor, and a narrow bump at -12.5 deg (the start)
    return (
        0.7
        + 0.3 * math.exp(-0.5 * (x / 5.0) ** 2)
        + 0.05 * math.exp(-0.5 * ((x + 12.5) / 1.5) ** 2)
    )


def test_flank_strategy_leaves_a_bump_when_a_flank_finds_more_energy():
    # the start is a local bump: Phase 1 and the reverse step bracket it, and the way to
    # its +flank finds far more energy; the run must go on to the real peak
    cfg = RestoreConfig(axis="rotation", kp=35.0, threshold=0.01, width=5.0, strategy="flank")
    final, status, commands, _ = drive(_bump_then_peak, -12.5, cfg)
    assert status == "converged"
    assert abs(final) < 1.0
    assert any(c.note == "resume seek" for c in commands)
    assert all(abs(c.move) <= 5.0 + 1e-9 for c in commands)


def test_flank_reuse_trades_windows_for_the_flanks_lever_arm():
    """A looser reuse radius serves a flank from a window already measured farther from
    its target: never more windows, fewer on some starts, still on the peak."""
    offsets = [-3.0, -2.5, -2.0, -1.5, -1.0, 1.0, 1.5, 2.0, 2.5, 3.0]
    n_tight, n_loose = [], []
    for o in offsets:
        tight = drive(
            GAUSS, o, RestoreConfig(strategy="flank", e_max=1.01, width=1.5, flank_reuse=0.0)
        )
        loose = drive(
            GAUSS, o, RestoreConfig(strategy="flank", e_max=1.01, width=1.5, flank_reuse=0.6)
        )
        assert tight[1] == loose[1] == "converged"
        assert abs(tight[0]) < 0.05 and abs(loose[0]) < 0.1
        n_tight.append(len(tight[2]))
        n_loose.append(len(loose[2]))
    assert all(a <= b for a, b in zip(n_loose, n_tight, strict=True))
    assert sum(n_loose) < sum(n_tight)


@pytest.mark.parametrize("bad", [-0.1, 1.0])
def test_flank_reuse_is_a_fraction_below_one(bad):
    with pytest.raises(ConfigError, match="flank_reuse"):
        RestoreConfig(flank_reuse=bad)


@pytest.mark.parametrize(("field", "bad"), [("profile_corr", -0.1), ("profile_corr", 1.0),
                                            ("profile_corr_mm", 0.0)])  # fmt: skip
def test_profile_correlation_settings_are_checked(field, bad):
    with pytest.raises(ConfigError, match=field):
        RestoreConfig(**{field: bad})
