"""The needle's own echo: its measurement and the controller's echo phase."""

from __future__ import annotations

import math

import numpy as np
import pytest
from doubles import NoPixelSizeSource, gaussian

from vibalign import Axis, InputError
from vibalign.control import Observation, Phase, RestoreConfig, clip_move, initial_state, step
from vibalign.energy import line_band, needle_echo

LINE = ((10.0, 20.0), (50.0, 40.0))


def _frames(bright: float, *, seed: int = 0, shape=(64, 64), t: int = 8) -> np.ndarray:
    """Speckle-like grey frames with a line ``bright`` grey levels above the tissue."""
    rng = np.random.default_rng(seed)
    x = 120.0 + 12.0 * rng.standard_normal((t, *shape))
    x[:, line_band(shape, LINE, half_width_px=1.0)] += bright
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


def test_line_band_holds_the_segment_and_the_side_bands_lie_beside_it():
    band = line_band((64, 64), LINE, half_width_px=3.0)
    side = line_band((64, 64), LINE, half_width_px=3.0, across_px=(6.0, 12.0))
    assert band[20, 10] and band[30, 30] and band[40, 50]
    assert not band[5, 60] and not (band & side).any()
    assert side.sum() > band.sum()


def test_a_bright_line_stands_out_and_no_line_does_not():
    lit = needle_echo(_frames(60.0), LINE, half_width_px=3.0)
    dark = needle_echo(_frames(0.0), LINE, half_width_px=3.0)
    assert lit.level > dark.level + 40
    assert lit.contrast > 10
    assert abs(dark.contrast) < 1.5
    # brighter line, higher level: the echo is monotone in the needle's brightness
    levels = [needle_echo(_frames(b), LINE, half_width_px=3.0).level for b in (10, 30, 50)]
    assert levels[0] < levels[1] < levels[2]


def test_the_echo_level_sd_is_half_the_difference_of_the_window_halves():
    still = np.repeat(_frames(60.0, t=1), 8, axis=0)  # the same frame eight times
    assert needle_echo(still, LINE, half_width_px=3.0).level_sd == 0.0
    moved = still.astype(float)
    moved[4:] += 6.0  # the second half six grey levels brighter (tissue moved)
    e = needle_echo(moved, LINE, half_width_px=3.0)
    assert e.level_sd == pytest.approx(3.0, abs=1e-9)
    assert math.isnan(needle_echo(still[:1], LINE, half_width_px=3.0).level_sd)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"line_px": ((1, 1), (1, 1))}, "coincide"),
        ({"line_px": ((1, 1),)}, "two"),
        ({"line_px": LINE, "quantile": 1.0}, "quantile"),
        ({"line_px": LINE, "half_width_px": 0.0}, "half_width_px"),
    ],
)
def test_bad_echo_input_is_one_clear_error(kwargs, match):
    args = {"half_width_px": 3.0, **kwargs}
    line = args.pop("line_px")
    with pytest.raises(InputError, match=match):
        needle_echo(_frames(30.0), line, **args)
    with pytest.raises(InputError, match="frames"):
        needle_echo(np.zeros((4, 4)), LINE, half_width_px=3.0)


# -- the controller's echo phase on synthetic landscapes --------------------------------
def drive_echo(offset, cfg, *, bias, echo_width, contrast=4.0, noise=0.02, seed=0):
    """Run the pure step on an energy peak ``bias`` off the plane (the tissue's speckle
    moves it) and a needle echo centred on the plane (grey levels: a parabola, as a
    log-compressed Gaussian is).  Returns the final true offset, the status, the
    windows and the phases."""
    rng = np.random.default_rng(seed)
    energy = gaussian(1.5 if cfg.axis is Axis.TRANSLATION else 6.0, floor=0.01, center=bias)
    state, pos, phases = initial_state(cfg), 0.0, []
    for n in range(1, 60):
        x = offset + pos
        e = energy(x) * max(1.0 + noise * rng.standard_normal(), 0.0)
        echo = echo_c = None
        if state.echo_line is not None:
            echo = 200.0 - 20.0 * (x / echo_width) ** 2 + 0.2 * rng.standard_normal()
            echo_c = contrast
        phases.append(state.phase)
        obs = Observation(
            energy=e, position=pos, line_px=LINE, echo=echo, echo_contrast=echo_c
        )  # fmt: skip
        state, cmd = step(state, obs)
        sent, _ = clip_move(cmd.move, pos, axis=cfg.axis, limits=cfg.limits)
        pos += sent
        if cmd.done:
            return offset + pos, cmd.status, n, phases
    raise AssertionError("controller never finished")


@pytest.mark.parametrize("axis, scale", [("translation", 1.0), ("rotation", 4.0)])
def test_the_echo_takes_the_run_past_the_energys_own_peak_at_least_18_of_20(axis, scale):
    # drawn from a fixed-seed generator: offsets, the energy peak's bias, noise seeds
    rng = np.random.default_rng(4141)
    cfg = RestoreConfig(axis=axis, e_max=1.01, threshold=0.05, pixel_mm=0.15, echo_refine=False)
    with_echo = cfg.replace(echo_refine=True)
    hits = {False: 0, True: 0}
    for _ in range(20):
        offset = float(rng.uniform(-3.0, 3.0) * scale)
        bias = float(rng.choice([-1, 1]) * rng.uniform(0.15, 0.3) * scale)
        seed = int(rng.integers(0, 2**31 - 1))
        for on, c in ((False, cfg), (True, with_echo)):
            final, status, _, phases = drive_echo(
                offset, c, bias=bias, echo_width=0.5 * scale, seed=seed
            )  # fmt: skip
            assert status == "converged"
            assert (Phase.ECHO in phases) is on
            hits[on] += abs(final) < 0.1 * scale
    assert hits[True] >= 18, hits
    assert hits[False] <= 10, hits  # the energy alone stops at its own biased peak


def test_no_echo_contrast_ends_at_the_energys_estimate():
    cfg = RestoreConfig(axis="rotation", e_max=1.01, pixel_mm=0.15, echo_refine=False)
    plain, _, n_plain, _ = drive_echo(7.5, cfg, bias=1.0, echo_width=2.0, seed=3)
    dim, status, n_dim, phases = drive_echo(
        7.5, cfg.replace(echo_refine=True), bias=1.0, echo_width=2.0, contrast=0.5, seed=3
    )  # fmt: skip
    assert status == "converged" and Phase.ECHO in phases
    assert Phase.REFINE not in phases[phases.index(Phase.ECHO) :]  # the flanks were read
    # in place of the flanks: those are measured after all
    skip = cfg.replace(echo_refine=True, echo_in_place_of_flanks=True)
    _, status, _, phases = drive_echo(7.5, skip, bias=1.0, echo_width=2.0, contrast=0.5, seed=3)
    assert status == "converged" and Phase.REFINE in phases[phases.index(Phase.ECHO) :]
    # the one echo window that showed no needle costs a window; the end is the same
    assert math.isclose(dim, plain, abs_tol=0.5 * cfg.min_step + 1e-9)
    assert n_dim <= n_plain + 2


def test_the_echo_phase_stays_within_its_windows():
    # however the echo reads, the run ends within the echo windows' span about the
    # energy's estimate: echo_step times (1 + echo_shifts) at most
    cfg = RestoreConfig(axis="rotation", e_max=1.01, pixel_mm=0.15, echo_refine=True)
    reach = cfg.echo_step * (1 + cfg.echo_shifts)
    plain_cfg = cfg.replace(echo_refine=False)
    for seed, width in ((1, 0.05), (2, 50.0), (3, 2.0)):
        plain, *_ = drive_echo(5.0, plain_cfg, bias=-4.0, echo_width=width, seed=seed)
        final, status, _, _ = drive_echo(5.0, cfg, bias=-4.0, echo_width=width, seed=seed)
        assert status == "converged"
        assert abs(final - plain) <= reach + 1e-9


def test_the_echo_is_read_in_the_simulator_and_replayed(tmp_path):
    sim = pytest.importorskip("vibalign.sim")
    from vibalign.control import replay_session, restore
    from vibalign.session import H5SessionWriter

    w = sim.SimWorld.create(seed=2, offset_mm=2.0, preset="small")
    p = tmp_path / "echo.h5"
    cfg = RestoreConfig(settle_s=0.0)  # translation's default reads the echo
    s = restore(w.robot, w.source, w.vibrator, cfg, sinks=[H5SessionWriter(p, fsync=False)],
                sleep=lambda _: None, clock=lambda: w.clock)  # fmt: skip
    assert s.config["pixel_mm"] == pytest.approx(w.imaging.pixel_mm[1])  # from the source
    echoes = [a for a in s.acquisitions if "echo" in a.extra]
    assert len(echoes) >= 3 and all(a.state == "echo" for a in echoes)
    assert all(a.extra["echo_contrast"] > 2.0 for a in echoes)  # the needle stands out
    r = replay_session(p)
    assert r.energies_match is True and r.decisions_match is True


def test_without_a_pixel_size_the_run_goes_without_the_echo_and_says_so():
    sim = pytest.importorskip("vibalign.sim")
    from vibalign.control import restore

    w = sim.SimWorld.create(seed=2, offset_mm=2.0, preset="small")
    s = restore(w.robot, NoPixelSizeSource(w.source), w.vibrator, RestoreConfig(settle_s=0.0),
                sleep=lambda _: None)  # fmt: skip
    assert "pixel size" in s.meta["echo"] and s.config["echo_refine"] is False
    assert not any(a.state == "echo" for a in s.acquisitions)


@pytest.mark.parametrize("kwargs", [{"strategy": "paper"}, {"strategy": "refine"}])
def test_echo_refine_applies_under_flank_and_model_and_to_axis_both(kwargs):
    cfg = RestoreConfig(echo_refine=True, **kwargs)
    assert not cfg.uses_echo
    assert RestoreConfig(echo_refine=True, strategy="model").uses_echo
    assert not RestoreConfig(echo_refine=False).uses_echo
    assert RestoreConfig().uses_echo and RestoreConfig(axis="rotation").uses_echo  # defaults
    assert RestoreConfig(axis="both", echo_refine=True).uses_echo  # its own stage


def test_the_literal_algorithm_never_reads_the_echo():
    cfg = RestoreConfig(strategy="paper", e_max=1.01, pixel_mm=0.15, echo_refine=True)
    _, _, _, phases = drive_echo(2.0, cfg, bias=0.3, echo_width=0.5, seed=5)
    assert Phase.ECHO not in phases


def test_a_flat_echo_ends_at_the_energys_estimate():
    # an echo that does not change across the three windows (a needle drawn at every
    # elevation, say) must not move the end: the run ends where the energy put it
    cfg = RestoreConfig(axis="translation", e_max=1.01, pixel_mm=0.15, echo_refine=False)
    plain, *_ = drive_echo(2.0, cfg, bias=0.25, echo_width=1e6, seed=8)
    flat, status, _, phases = drive_echo(
        2.0, cfg.replace(echo_refine=True), bias=0.25, echo_width=1e6, seed=8
    )  # fmt: skip
    assert status == "converged" and Phase.ECHO in phases
    # (a window within half a min_step of the estimate is not worth the move)
    assert math.isclose(flat, plain, abs_tol=0.5 * cfg.min_step + 1e-9)
