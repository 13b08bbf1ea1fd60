"""Axis "both" with the needle's echo (``echo_refine``): after the model's estimate, three
windows turned about the imaged shaft's middle and the vertex of their echo."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vibalign.control import RestoreConfig, replay_session, restore
from vibalign.control._combined import (
    CombinedObservation,
    combined_step,
    echo_targets,
    initial_combined_state,
    ridge_energy,
)
from vibalign.hardware._worlds import sim_world

SHAFT = (-18.0, 4.0)
LINE = ((40.0, 30.0), (160.0, 110.0))  # any segment: the step only keeps it for the loop


def _config(**kw) -> RestoreConfig:
    return RestoreConfig(axis="both", width=1.4, floor_fraction=0.15, pixel_mm=0.16, **kw)


def _drive(cfg, cy, cr, echo, *, seed=0, contrast=5.0, echo_sd=None):
    """The pure step in a loop on a model energy landscape centred at ``(cy, cr)``, each
    window's echo ``echo(mm, deg)``; returns the final pose, the phases and the poses."""
    rng = np.random.default_rng(seed)
    state, p, cmd = initial_combined_state(cfg), (0.0, 0.0), None
    phases, poses = [], []
    for _ in range(cfg.combined_positions + 12):
        e = ridge_energy(p[0], p[1], floor=40.0, amplitude=260.0, center_mm=cy,
                         center_deg=cr, width=1.4, shaft=SHAFT)  # fmt: skip
        obs = CombinedObservation(
            float(e) * (1 + 0.01 * rng.standard_normal()), p[0], p[1], noise_floor=2.0,
            shaft_mm=SHAFT, line_px=LINE, echo=echo(*p), echo_contrast=contrast,
            echo_sd=echo_sd,
        )  # fmt: skip
        phases.append(state.phase)
        poses.append(p)
        state, cmd = combined_step(state, obs)
        assert abs(cmd.move_mm) <= cfg.limits.max_step_mm + 1e-9
        assert abs(cmd.move_deg) <= cfg.limits.max_step_deg + 1e-9
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)
        if cmd.done:
            break
    assert cmd.done
    return p, phases, poses, state


def test_the_echo_takes_the_rotation_past_the_energys_bias_at_least_18_of_20():
    """Drawn landscapes whose echo peaks 0.6-1.5 deg from the energy's peak (the energy
    near the plane follows the tissue's speckle): with the echo 18 of 20 end within
    0.3 deg of the echo's peak, without it at most 5."""
    rng = np.random.default_rng(2026)
    with_echo = without = 0
    for k in range(20):
        cy, cr = rng.uniform(-2.5, 2.5), rng.uniform(-10, 10)
        peak = cr + rng.choice((-1, 1)) * rng.uniform(0.6, 1.5)
        noise = np.random.default_rng(k)

        def echo(mm, deg, peak=peak, noise=noise):
            return 200.0 - 1.5 * (deg - peak) ** 2 + 0.2 * noise.standard_normal()

        on, *_ = _drive(_config(echo_refine=True), cy, cr, echo, seed=k)
        off, *_ = _drive(_config(echo_refine=False), cy, cr, echo, seed=k)
        with_echo += abs(on[1] - peak) <= 0.3
        without += abs(off[1] - peak) <= 0.3
    assert with_echo >= 18 and without <= 5


def test_the_echo_windows_turn_about_the_shafts_middle():
    cfg = _config(echo_refine=True)
    p, phases, poses, state = _drive(cfg, 0.8, -4.0, lambda mm, deg: 200.0 - (deg + 3.0) ** 2)
    assert "echo" in phases
    mid = 0.5 * (SHAFT[0] + SHAFT[1])
    (cy, cr) = state.estimate
    read = [q for q, ph in zip(poses, phases, strict=True) if ph == "echo"]
    for y, r in echo_targets(cfg, state):
        assert min(math.hypot(y - a, r - b) for a, b in read) < 1e-6  # each window was read
        # the elevation move that keeps the shaft's middle where the plane crosses it
        assert y - state.echo_center[0] == pytest.approx(
            -mid * math.sin(math.radians(r - state.echo_center[1])), abs=1e-9
        )
    # the end is the vertex's turn about the middle, from where the model put the probe
    assert p[0] - cy == pytest.approx(-mid * math.sin(math.radians(p[1] - cr)), abs=0.2)


@pytest.mark.parametrize(
    ("echo", "contrast"),
    [(lambda mm, deg: 180.0, 5.0), (lambda mm, deg: 200.0 - (deg - 1.0) ** 2, 0.5)],
    ids=["flat", "no contrast"],
)
def test_a_flat_or_unseen_echo_ends_at_the_models_estimate(echo, contrast):
    cfg = _config(echo_refine=False)
    plain, *_ = _drive(cfg, -1.0, 6.0, echo, seed=3)
    final, phases, _, state = _drive(
        cfg.replace(echo_refine=True), -1.0, 6.0, echo, seed=3, contrast=contrast
    )
    assert "echo" in phases and state.status in ("converged", "budget")
    # (the run without the echo does not take a last move under half a min_step)
    assert final[0] == pytest.approx(plain[0], abs=0.5 * cfg.min_step + 1e-9)
    assert final[1] == pytest.approx(plain[1], abs=0.5 * cfg.min_step_deg + 1e-9)


def test_echo_refine_for_axis_both():
    assert _config(echo_refine=True).uses_echo
    assert not _config(echo_refine=False).uses_echo
    with pytest.raises(ValueError, match="echo_rotation_step"):
        _config(echo_rotation_step=0.0)


def test_the_combined_echo_is_read_in_the_simulator_and_replayed(tmp_path):
    from vibalign.session import H5SessionWriter

    w = sim_world(seed=3, preset="small")
    w.sim.misalign(offset_mm=1.2, rotation_deg=-6.0)
    path = tmp_path / "both_echo.h5"
    cfg = RestoreConfig(axis="both", width=1.4, floor_fraction=0.2,
                        pixel_mm=w.sim.imaging.pixel_mm[1], echo_refine=True)  # fmt: skip
    s = restore(w.robot, w.source, w.vibrator, cfg, sinks=[H5SessionWriter(path, fsync=False)],
                **w.restore_kwargs())  # fmt: skip
    assert s.status in ("converged", "budget")
    echoes = [a for a in s.acquisitions if "echo" in a.extra]
    assert len(echoes) >= 3 and all(a.state == "echo" for a in echoes)
    assert all(a.extra["echo_contrast"] > 2.0 for a in echoes)
    rep = replay_session(path)
    assert rep.energies_match and rep.decisions_match


def test_an_echo_noisier_than_its_turn_ends_at_the_models_estimate():
    """A level that moves by more than the triple tells (tissue motion): the vertex's
    standard error exceeds ``echo_rotation_max_sd``, so the run ends where the model put
    it; with the check off it goes to the (noisy) vertex.  (One triple: the turn read
    again wider is its own test below.)"""
    cfg = _config(echo_refine=False, echo_rotation_widen=0)

    def echo(mm, deg):
        return 200.0 - 0.3 * (deg - 4.0) ** 2  # a shallow echo: 1.2 grey levels over 2 deg

    plain, *_ = _drive(cfg, 0.5, 3.0, echo, seed=4)
    noisy, phases, *_ = _drive(cfg.replace(echo_refine=True), 0.5, 3.0, echo, seed=4,
                               echo_sd=1.0)  # fmt: skip
    assert "echo" in phases
    assert noisy[1] == pytest.approx(plain[1], abs=0.5 * cfg.min_step_deg + 1e-9)
    quiet, *_ = _drive(cfg.replace(echo_refine=True), 0.5, 3.0, echo, seed=4, echo_sd=0.01)
    assert abs(quiet[1] - 4.0) < abs(plain[1] - 4.0)  # a quiet echo is followed
    unchecked, *_ = _drive(cfg.replace(echo_refine=True, echo_noise_check=False), 0.5, 3.0,
                           echo, seed=4, echo_sd=1.0)  # fmt: skip
    assert unchecked[1] != pytest.approx(plain[1], abs=0.5 * cfg.min_step_deg)
    # read again at twice the step, an echo still noisier than the wider turn ends there too
    wider, phases_w, *_ = _drive(cfg.replace(echo_refine=True, echo_rotation_widen=1), 0.5,
                                 3.0, echo, seed=4, echo_sd=8.0)  # fmt: skip
    assert phases_w.count("echo") >= phases.count("echo") + 2  # (+ a step on the way)
    assert wider[1] == pytest.approx(plain[1], abs=0.5 * cfg.min_step_deg + 1e-9)


def _coupled_echo(ye, re_, *, a=50.0, b=0.4, s=-0.03):
    """An echo peaking at the pose ``(ye, re_)`` whose ridge tilts as the simulator's:
    sharp in the elevation of the shaft's middle (``a`` grey levels per mm squared),
    shallow in the turn (``b`` per deg squared), the elevation's peak moving ``s`` mm per
    deg of turn, so that with the middle off the plane the turn's peak moves about
    ``a s / (a s^2 + b)`` deg per mm (-3.8 here; 2.7-6.2 measured)."""
    mid = 0.5 * (SHAFT[0] + SHAFT[1])

    def echo(mm, deg):
        u = (mm - ye) * math.cos(math.radians(re_)) + mid * math.sin(math.radians(deg - re_))
        w = deg - re_
        return 200.0 - a * (u - s * w) ** 2 - b * w**2

    return echo


def test_the_translation_triple_puts_the_middle_in_the_plane_before_the_turn():
    """Drawn landscapes whose echo peaks 0.1-0.25 mm (at the shaft's middle) and 0.3-1
    deg from the energy's peak: with the translation triple at least 17 of 20 end within
    0.3 deg and 0.05 mm of the echo's peak, the turn alone at most 10 (measured 19 and 0)."""
    rng = np.random.default_rng(31)
    mid = 0.5 * (SHAFT[0] + SHAFT[1])
    with_t = alone = 0
    for k in range(20):
        cy, cr = rng.uniform(-2.5, 2.5), rng.uniform(-10, 10)
        du = rng.choice((-1, 1)) * rng.uniform(0.1, 0.25)
        dr = rng.choice((-1, 1)) * rng.uniform(0.3, 1.0)
        ye = cy + (du - mid * math.sin(math.radians(dr))) / math.cos(math.radians(cr + dr))
        echo = _coupled_echo(ye, cr + dr)

        def close(p, ye=ye, re_=cr + dr):
            u = (p[0] - ye) * math.cos(math.radians(re_)) + mid * math.sin(math.radians(p[1] - re_))
            return abs(p[1] - re_) <= 0.3 and abs(u) <= 0.05

        on, *_ = _drive(_config(echo_refine=True), cy, cr, echo, seed=k, echo_sd=0.02)
        off, *_ = _drive(_config(echo_refine=True, echo_translation_step=None), cy, cr, echo,
                         seed=k, echo_sd=0.02)  # fmt: skip
        with_t += close(on)
        alone += close(off)
    assert with_t >= 17 and alone <= 10


def test_the_translation_triple_moves_only_the_translation_then_turns_there():
    cfg = _config(echo_refine=True)
    _, phases, poses, state = _drive(cfg, 0.8, -4.0, _coupled_echo(0.9, -3.5), echo_sd=0.02)
    read = [q for q, ph in zip(poses, phases, strict=True) if ph == "echo"]
    cy, cr = state.estimate
    h = cfg.echo_translation_step
    first = read[:3]  # the translation triple about the model's estimate (a window that
    # lands within flank_reuse of a target, the last step shortened by the limits, counts)
    got = sorted(q[0] - cy for q in first)
    assert got == pytest.approx([-h, 0.0, h], abs=cfg.flank_reuse * h)
    assert all(abs(q[1] - cr) <= cfg.min_step_deg for q in first)
    # then the turn about the shaft's middle, from the translation's vertex
    assert state.echo_center[1] == pytest.approx(cr) and state.echo_center[0] != cy
    assert len(read) >= 6
    _, phases_off, _, _ = _drive(
        cfg.replace(echo_translation_step=None), 0.8, -4.0, _coupled_echo(0.9, -3.5),
        echo_sd=0.02,
    )  # fmt: skip
    assert phases_off.count("echo") == phases.count("echo") - 3
    with pytest.raises(ValueError, match="echo_translation_step"):
        _config(echo_translation_step=0.0)


def test_a_turn_flat_at_its_step_is_read_again_wider_at_least_18_of_20():
    """A short shaft's echo changes less than ``echo_min_span`` over +-2 deg but more over
    +-4: with ``echo_rotation_widen`` the turn is read again at twice the step and ends
    at the echo's peak, without it at the model's estimate."""
    rng = np.random.default_rng(77)
    wide = narrow = 0
    for k in range(20):
        cy, cr = rng.uniform(-2.5, 2.5), rng.uniform(-10, 10)
        peak = cr + rng.choice((-1, 1)) * rng.uniform(1.0, 1.6)

        def echo(mm, deg, peak=peak):
            return 200.0 - 0.07 * (deg - peak) ** 2  # span 0.3-0.8 at +-2 deg, 1.1-2 at +-4

        on, *_ = _drive(_config(echo_refine=True, echo_rotation_widen=1), cy, cr, echo, seed=k)
        off, *_ = _drive(_config(echo_refine=True, echo_rotation_widen=0), cy, cr, echo, seed=k)
        wide += abs(on[1] - peak) <= 0.3
        narrow += abs(off[1] - peak) <= 0.3
    assert wide >= 18 and narrow <= 5
    with pytest.raises(ValueError, match="echo_rotation_widen"):
        _config(echo_rotation_widen=-1)
