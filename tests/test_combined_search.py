"""Axis "both" searching for the shaft (``shaft_search``): while no heatmap has shown the
needle and the energies are alike within their noise, the probe looks farther out in
translation instead of following a model fitted to noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vibalign.control import RestoreConfig
from vibalign.control._combined import (
    CombinedObservation,
    combined_step,
    energy_stands_out,
    initial_combined_state,
    ridge_energy,
    search_targets,
)

SHAFT = (-18.0, -6.0)
MID = 0.5 * (SHAFT[0] + SHAFT[1])


def _config(**kw) -> RestoreConfig:
    kw.setdefault("pixel_mm", 0.16)
    return RestoreConfig(axis="both", width=1.4, floor_fraction=0.15, echo_refine=False, **kw)


def _offset(p, cy, cr) -> float:
    """Distance (mm) of the shaft's middle from the image plane at pose ``p``."""
    return (p[0] - cy) * math.cos(math.radians(cr)) + MID * math.sin(math.radians(p[1] - cr))


def _drive(cfg, cy, cr, *, seed, cut_mm=2.5, seen_mm=2.0, cv=0.1):
    """The pure step on a landscape whose vibration vanishes beyond ``cut_mm`` of the
    shaft's middle (tissue motion's energy, not the needle's, is left there: flat, with
    ``cv`` window-to-window noise and a split-half spread as noisy as the simulator's);
    the heatmap shows the shaft within ``seen_mm``.  Returns the final pose and the notes."""
    rng = np.random.default_rng(seed)
    state, p, notes = initial_combined_state(cfg), (0.0, 0.0), []
    for _ in range(cfg.combined_positions + 12):
        off = _offset(p, cy, cr)
        e = 40.0
        if abs(off) <= cut_mm:
            e = float(ridge_energy(p[0], p[1], floor=40.0, amplitude=260.0, center_mm=cy,
                                   center_deg=cr, width=1.4, shaft=SHAFT))  # fmt: skip
        obs = CombinedObservation(
            e * (1 + cv * rng.standard_normal()), p[0], p[1], noise_floor=2.0,
            spread=3 * cv * e * abs(rng.standard_normal()),
            shaft_mm=SHAFT if abs(off) < seen_mm else None,
        )  # fmt: skip
        state, cmd = combined_step(state, obs)
        notes.append(cmd.note)
        assert abs(cmd.move_mm) <= cfg.limits.max_step_mm + 1e-9
        assert abs(cmd.move_deg) <= cfg.limits.max_step_deg + 1e-9
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)
        if cmd.done:
            return p, notes
    raise AssertionError("the run did not end")


def _far_start(rng):
    """A landscape whose ridge the start misses by 3.6-4.5 mm: ``(cy, cr)``."""
    cr = rng.uniform(-8, 8)
    off0 = rng.choice((-1, 1)) * rng.uniform(3.6, 4.5)
    return -(off0 + MID * math.sin(math.radians(cr))) / math.cos(math.radians(cr)), cr


def test_energy_stands_out_for_a_rise_not_for_noise_or_a_fall():
    rng = np.random.default_rng(5)
    noise_out = rise_out = fall_out = 0
    for _ in range(40):
        sd = rng.uniform(5, 50, 6)
        noise = [(0, 0, 500 + s * rng.standard_normal(), s) for s in sd]
        noise_out += energy_stands_out(noise, z=1.96)
        rise = [(0, 0, 500 + 20 * rng.standard_normal(), 20.0) for _ in range(5)]
        rise_out += energy_stands_out([*rise, (0, 0, 700.0, 20.0)], z=1.96)
        fall_out += energy_stands_out([*rise, (0, 0, 300.0, 20.0)], z=1.96)
    assert noise_out <= 6 and rise_out == 40 and fall_out <= 6
    assert not energy_stands_out([(0, 0, 1.0, 1.0), (0, 0, 9.0, 1.0)], z=1.96)


def test_the_search_visits_farther_translations_until_a_window_shows_the_shaft():
    cfg = _config()
    state, p = initial_combined_state(cfg), (0.0, 0.0)
    energies = [500.0, 520.0, 490.0, 480.0, 505.0]  # design: (+step) beats (-step)
    poses = []
    for i in range(12):
        e = energies[i] if i < len(energies) else 500.0 + (i % 2)
        sees = i == 7  # the third search window shows the shaft
        obs = CombinedObservation(e, p[0], p[1], noise_floor=2.0, spread=60.0,
                                  shaft_mm=SHAFT if sees else None)  # fmt: skip
        state, cmd = combined_step(state, obs)
        poses.append(p)
        if i == 4:
            targets = search_targets(cfg, state)
        if 4 <= i < 7:
            assert cmd.note == "search for the shaft" and state.phase == "search"
        if i == 7:
            assert cmd.note != "search for the shaft"
            break
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)
    t = cfg.probe_step
    # nearest first, the more energetic side first, back to the start's rotation
    assert targets == [(2 * t, 0.0), (-2 * t, 0.0), (3 * t, 0.0), (-3 * t, 0.0)]
    assert poses[6] == pytest.approx((2 * t, 0.0))  # reached in two windows (2 mm steps)
    assert poses[7][0] < poses[6][0]  # on the way to the other side


@pytest.mark.parametrize(
    "change",
    [{"shaft_search": ()}, {"pixel_mm": None}, {"combined_model": "ridge"}],
    ids=["off", "no pixel size", "ridge model"],
)
def test_no_search_without_a_way_to_see_the_shaft_or_when_switched_off(change):
    cfg = _config(**change) if "pixel_mm" not in change else _config(pixel_mm=None)
    state, p = initial_combined_state(cfg), (0.0, 0.0)
    for i in range(8):
        obs = CombinedObservation(500.0 + (i % 2), p[0], p[1], noise_floor=2.0, spread=60.0)
        state, cmd = combined_step(state, obs)
        assert cmd.note != "search for the shaft"
        if cmd.done:
            break
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)


def test_the_search_stays_within_the_budget():
    cfg = _config(combined_positions=7)
    state, p, n = initial_combined_state(cfg), (0.0, 0.0), 0
    while True:
        obs = CombinedObservation(500.0 + (n % 2), p[0], p[1], noise_floor=2.0, spread=60.0)
        state, cmd = combined_step(state, obs)
        n += 1
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)
        if cmd.done:
            break
    assert n <= cfg.combined_positions + 1 and state.status == "budget"


def test_the_search_brings_the_needle_into_view_more_often_on_flat_far_landscapes():
    """20 drawn landscapes whose ridge the start misses by 3.6-4.5 mm and whose energy is
    flat beyond 2.5 mm: with the search at least 16 end with the shaft's middle within
    1 mm of the plane, at least 3 more than without (measured 19 and 12)."""
    rng = np.random.default_rng(11)
    on = off = 0
    for k in range(20):
        cy, cr = _far_start(rng)
        p_on, _ = _drive(_config(), cy, cr, seed=k)
        p_off, _ = _drive(_config(shaft_search=()), cy, cr, seed=k)
        on += abs(_offset(p_on, cy, cr)) < 1.0
        off += abs(_offset(p_off, cy, cr)) < 1.0
    assert on >= 16 and on - off >= 3


def test_the_search_leaves_a_landscape_with_a_slope_alone():
    """Where the energy's tail reaches the start, no search: the runs are the same."""
    rng = np.random.default_rng(12)
    same = 0
    for k in range(10):
        cy, cr = _far_start(rng)
        p_on, notes = _drive(_config(), cy, cr, seed=k, cut_mm=math.inf, cv=0.03)
        p_off, _ = _drive(_config(shaft_search=()), cy, cr, seed=k, cut_mm=math.inf, cv=0.03)
        same += p_on == pytest.approx(p_off) and "search for the shaft" not in notes
    assert same >= 9


def test_a_run_out_of_windows_ends_at_the_best_window_not_at_an_unseen_estimate():
    """The model puts the peak beyond every window seen and the budget cannot take the
    probe there: the run ends at the most energetic window, not at a pose no window saw."""
    cfg = _config(combined_positions=7)
    state, p, notes = initial_combined_state(cfg), (0.0, 0.0), []
    for _ in range(20):
        e = float(ridge_energy(p[0], p[1], floor=40.0, amplitude=260.0, center_mm=6.0,
                               center_deg=0.0, width=1.4, shaft=SHAFT))  # fmt: skip
        obs = CombinedObservation(e, p[0], p[1], noise_floor=2.0, shaft_mm=SHAFT)
        state, cmd = combined_step(state, obs)
        notes.append(cmd.note)
        p = (p[0] + cmd.move_mm, p[1] + cmd.move_deg)
        if cmd.done:
            break
    assert state.status == "budget" and any("best window" in n for n in notes)
    best = max(state.history, key=lambda v: v[2])
    assert p == pytest.approx((best[0], best[1]))
    assert state.estimate[0] > best[0] + cfg.flank  # the estimate lay beyond every window
