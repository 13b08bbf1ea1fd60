"""A needle plane that drifts: measured by calibration, followed by the controller.

The closed-loop tests draw their landscapes (peak, width, floor, gain, noise) from a
fixed-seed generator and assert rates.  The plane moves at a constant rate during the
run; the error is taken against where the needle is when the run ends.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vibalign import Axis
from vibalign.control import Observation, RestoreConfig, clip_move, initial_state, step
from vibalign.control._calibrate import fit_drift, shrunk_drift
from vibalign.control._combined import CombinedObservation, combined_step, initial_combined_state
from vibalign.control._config import relative_to_drift

WINDOW_S = 2.5  # a 60-frame window at 30 Hz and the move before the next one


def _sweeps(drift, rng, cv=0.03, width=1.4, floor=0.2):
    """Three alternating sweeps of the calibration's 9 offsets after 6 repeats at 0."""
    offs = [-3.0, -2.0, -1.0, -0.5, 0.0, 0.5, 1.0, 2.0, 3.0]
    xs = [0.0] * 6 + offs + offs[::-1] + offs
    ts = np.arange(len(xs)) * WINDOW_S
    centre = 0.2 + drift * (ts - ts.mean())
    g = floor + (1 - floor) * np.exp(-0.5 * ((np.array(xs) - centre) / width) ** 2)
    return np.array(xs), ts, g * (1 + cv * rng.standard_normal(len(xs)))


@pytest.mark.parametrize("drift", [0.0, 0.005, -0.01])
def test_fit_drift_recovers_the_rate_within_its_interval(drift):
    hits = 0
    rng = np.random.default_rng([11, int(drift * 1e4) % 97])
    for _ in range(20):
        x, t, e = _sweeps(drift, rng)
        got = fit_drift(x, t, e, 0.03 * e)
        assert got["drift_sd"] < 0.004
        hits += abs(got["drift"] - drift) <= 2.0 * got["drift_sd"]
    assert hits >= 17, f"{hits}/20 within 2 standard errors"


def test_fit_drift_rejects_bad_input():
    with pytest.raises(ValueError, match="at least 6"):
        fit_drift([0, 1, 2], [0, 1, 2], [1, 2, 1])
    with pytest.raises(ValueError, match="times must differ"):
        fit_drift(np.arange(8.0), np.zeros(8), np.ones(8))


def test_shrunk_drift_drops_noise_and_keeps_a_clear_drift():
    assert shrunk_drift(0.001, 0.002) == 0.0  # |z| < 1
    assert shrunk_drift(-0.002, 0.002) == 0.0  # |z| = 1
    assert shrunk_drift(0.01, 0.001) == pytest.approx(0.0099)
    assert shrunk_drift(0.004, math.inf) == 0.0


def test_relative_position_only_where_the_drift_applies():
    cfg = RestoreConfig(drift_mm_per_s=0.01)
    assert relative_to_drift(cfg, 1.0, 10.0) == pytest.approx(0.9)
    assert relative_to_drift(cfg, 1.0, None) == 1.0
    assert relative_to_drift(cfg.replace(strategy="paper"), 1.0, 10.0) == 1.0
    assert relative_to_drift(RestoreConfig(axis="rotation", drift_mm_per_s=0.01), 1.0, 10.0) == 1.0
    with pytest.raises(ValueError, match="drift_mm_per_s"):
        RestoreConfig(drift_mm_per_s=math.nan)


def _drifting_world(rng):
    offset = float(rng.uniform(1.0, 3.0) * rng.choice([-1.0, 1.0]))
    width = 1.4 * rng.uniform(0.8, 1.25)
    floor = 0.2 * rng.uniform(0.7, 1.3)
    scale = rng.uniform(0.5, 2.0)

    def energy(x, t, drift):
        return scale * (
            floor + (1 - floor) * math.exp(-0.5 * ((x - offset - drift * t) / width) ** 2)
        )

    return offset, energy


def _drive(cfg, energy, drift, rng, cv):
    state, pos, t = initial_state(cfg), 0.0, 0.0
    for _ in range(60):
        t += WINDOW_S
        e = energy(pos, t, drift) * max(1.0 + cv * rng.standard_normal(), 0.05)
        state, cmd = step(state, Observation(energy=e, position=pos, elapsed_s=t))
        sent, _ = clip_move(cmd.move, pos, axis=cfg.axis, limits=cfg.limits)
        pos += sent
        if cmd.done:
            return pos, t + (WINDOW_S if sent else 0.0)
    raise AssertionError("controller never finished")


@pytest.mark.parametrize("strategy", ["flank", "model"])
def test_a_drift_the_controller_knows_is_followed(strategy):
    """At 10 um/s a run of 6-9 windows sees the needle move 0.15-0.25 mm: told the
    drift, the controller ends where the needle is at the end; not told, behind it."""
    drift, cv = 0.01, 0.03
    errors = {}
    for told in (True, False):
        rng = np.random.default_rng([7, len(strategy)])
        cfg = RestoreConfig(
            strategy=strategy,
            width=1.4,
            floor_fraction=0.2,
            repeat_cv=cv,
            drift_mm_per_s=drift if told else 0.0,
        )
        errs = []
        for _ in range(20):
            offset, energy = _drifting_world(rng)
            final, t_end = _drive(cfg, energy, drift, rng, cv)
            errs.append(final - (offset + drift * t_end))
        errors[told] = np.array(errs)
    told, blind = errors[True], errors[False]
    assert np.sum(np.abs(told) <= 0.1) >= 18, told.round(3)
    assert abs(np.median(told)) < 0.04, told.round(3)
    assert np.median(blind) < -0.04, blind.round(3)  # lags the needle
    assert np.mean(np.abs(told)) < np.mean(np.abs(blind))


def test_combined_step_reads_positions_relative_to_the_drifting_plane():
    cfg = RestoreConfig(axis=Axis.BOTH, width=1.4, drift_mm_per_s=0.02)
    st = initial_combined_state(cfg)
    st, _ = combined_step(
        st, CombinedObservation(energy=1.0, position_mm=0.5, position_deg=1.0, elapsed_s=10.0)
    )
    assert st.history[-1][0] == pytest.approx(0.3)
    assert st.history[-1][1] == 1.0
    still = initial_combined_state(cfg.replace(drift_mm_per_s=0.0))
    still, _ = combined_step(
        still, CombinedObservation(energy=1.0, position_mm=0.5, position_deg=1.0, elapsed_s=10.0)
    )
    assert still.history[-1][0] == 0.5


@pytest.mark.slow
@pytest.mark.parametrize("drift", [0.0, 0.01])
def test_calibration_measures_the_simulated_drift(drift):
    from vibalign.control import calibrate
    from vibalign.hardware._worlds import sim_world

    w = sim_world(seed=5, preset="small", drift_mm_per_s=drift)
    cal = calibrate(w.robot, w.source, w.vibrator, axis="translation", follow_drift=True)
    got = cal.config.drift_mm_per_s
    assert cal.fit["drift_sd"] < 0.003
    assert cal.summary()["drift_mm_per_s"] == got
    if drift:
        assert got == pytest.approx(drift, rel=0.35)
    else:
        assert abs(got) < 0.002


@pytest.mark.slow
def test_calibration_reports_the_drift_and_hands_it_on_only_when_asked():
    from vibalign.control import calibrate
    from vibalign.hardware._worlds import sim_world

    w = sim_world(seed=6, preset="small", drift_mm_per_s=0.01)
    cal = calibrate(w.robot, w.source, w.vibrator, axis="both")
    assert cal.fit["drift"] == pytest.approx(0.01, rel=0.35)
    assert cal.config.drift_mm_per_s == 0.0


# -- the shaft's line as evidence (RestoreConfig.prefer_line) ---------------------------


def _edge_world(rng):
    """A landscape as the realistic preset's shaft region reads it (docs/results.md):
    the needle's fall out to about 2.6 mm, where its line fades, and beyond it the
    tissue-motion background, here drawn to read higher the farther the probe goes."""
    offset = float(rng.uniform(2.6, 3.0) * rng.choice([-1.0, 1.0]))
    width, floor = 1.5 * rng.uniform(0.85, 1.15), 0.2 * rng.uniform(0.8, 1.2)
    reach = 2.6 * rng.uniform(0.9, 1.1)  # where the line fades
    rise = rng.uniform(0.05, 0.15)  # background gain per mm beyond it

    def observe(x):
        d = abs(x - offset)
        needle = floor + (1 - floor) * math.exp(-0.5 * (d / width) ** 2)
        background = 0.33 + rise * max(d - reach, 0.0)
        seen = d < reach
        return (needle if seen else max(needle, background)), (0.6 if seen else 0.0)

    return offset, observe


def _drive_lined(cfg, observe, rng, cv):
    state, pos = initial_state(cfg), 0.0
    for _ in range(60):
        e, conf = observe(pos)
        e *= max(1.0 + cv * rng.standard_normal(), 0.05)
        state, cmd = step(state, Observation(energy=e, position=pos, line_confidence=conf))
        sent, _ = clip_move(cmd.move, pos, axis=cfg.axis, limits=cfg.limits)
        pos += sent
        if cmd.done:
            return pos
    raise AssertionError("controller never finished")


def test_a_window_that_shows_the_line_outranks_one_that_does_not():
    """Starts 2.6-3 mm off, at the edge of the line's reach: reading E alone, the rising
    background leads runs away; with the line as evidence they come back."""
    ends = {}
    for prefer in (True, False):
        rng = np.random.default_rng(21)
        cfg = RestoreConfig(width=1.5, floor_fraction=0.2, repeat_cv=0.05, prefer_line=prefer)
        errs = []
        for _ in range(20):
            offset, observe = _edge_world(rng)
            errs.append(_drive_lined(cfg, observe, rng, 0.05) - offset)
        ends[prefer] = np.abs(errs)
    assert np.sum(ends[True] <= 0.3) >= 18, ends[True].round(2)
    assert np.sum(ends[False] > 1.0) >= 4, ends[False].round(2)  # the runaways it prevents


def test_without_a_line_measured_the_rule_changes_nothing():
    rng = np.random.default_rng(3)
    _, observe = _edge_world(rng)
    runs = []
    for prefer in (True, False):
        cfg = RestoreConfig(width=1.5, floor_fraction=0.2, repeat_cv=0.05, prefer_line=prefer)
        state, pos, moves = initial_state(cfg), 0.0, []
        for _ in range(12):
            state, cmd = step(state, Observation(energy=observe(pos)[0], position=pos))
            moves.append(cmd.move)
            pos += clip_move(cmd.move, pos, axis=cfg.axis, limits=cfg.limits)[0]
            if cmd.done:
                break
        runs.append(moves)
    assert runs[0] == runs[1]


@pytest.mark.slow
def test_a_run_whose_probe_step_loses_the_line_replays_its_decisions(tmp_path):
    from vibalign.control import replay_session, restore
    from vibalign.hardware._worlds import sim_world
    from vibalign.session import H5SessionWriter
    from vibalign.sim._config import PRESETS

    nuisance = {**PRESETS["realistic"]["nuisance"], "noise_db": -22.0}
    path = tmp_path / "line.h5"
    with sim_world(seed=3, preset="small", **nuisance) as w:
        cfg = RestoreConfig(
            region="shaft",
            metric="tapered",
            pixel_mm=float(w.sim.imaging.pixel_mm[1]),
            settle_s=0.0,
            width=1.5,
            floor_fraction=0.2,
            threshold=0.1,
            kp=4.0,
        )
        w.sim.misalign(offset_mm=3.0)
        with H5SessionWriter(path, fsync=False) as sink:
            s = restore(w.robot, w.source, w.vibrator, cfg, sinks=[sink], **w.restore_kwargs())
        assert abs(w.truth()["offset_mm"]) < 0.3
    confs = [a.extra.get("line_confidence") for a in s.acquisitions]
    assert confs[0] > 0 and confs[1] == 0.0  # the probe step went away and lost the line
    r = replay_session(path)
    assert r.energies_match is True, r.energy_differences
    assert r.decisions_match is True, r.decision_differences


def test_replay_feeds_the_recorded_line_confidence_to_the_controller():
    from vibalign.control._replay import _observation

    obs = _observation(5.0, 1.0, {"line_confidence": 0.0, "elapsed_s": 4.0})
    assert obs.line_confidence == 0.0 and obs.elapsed_s == 4.0
    assert _observation(5.0, 1.0, {}).line_confidence is None
