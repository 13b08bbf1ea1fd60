"""Reproduction of the paper's qualitative findings by the simulator, over several seeds.

Tolerances as in issue 3.  Translation properties use the "small" preset (same physics,
smaller field of view); the rotation property needs the full-width image and uses
"default".
"""

from __future__ import annotations

import numpy as np
import pytest

from vibalign.energy import bandpass_energy, energy_metric
from vibalign.sim import SimWorld

SEEDS = (0, 1, 2)
OFFSETS = (0.0, 1.0, 2.0, 3.0, 4.0)


def _energy(world, frames=60):
    batch = world.source.acquire(frames)
    heat = bandpass_energy(batch.frames, fs=batch.fs)
    return energy_metric(heat), heat


@pytest.fixture(scope="module")
def translation_sweep():
    """Per seed: E_avg at OFFSETS, CNR at 0/3.6/4 mm, band/median at 3 mm, E without vibration."""
    out = {"E": [], "cnr": [], "band": [], "off": []}
    for seed in SEEDS:
        w = SimWorld.create(seed=seed, preset="small")
        out["E"].append([])
        for d in OFFSETS:
            w.misalign(offset_mm=d)
            e, heat = _energy(w)
            out["E"][-1].append(e)
            if d == 3.0:
                mask = w.needle_mask()
                out["band"].append(heat[mask].mean() / np.median(heat))
        cnr = []
        for d in (0.0, 3.6, 4.0):
            w.misalign(offset_mm=d)
            cnr.append(w.needle_cnr())
        out["cnr"].append(cnr)
        w.misalign(offset_mm=0.0)
        w.vibrator.stop()
        out["off"].append(_energy(w)[0])
    return {k: np.asarray(v) for k, v in out.items()}


def test_needle_visible_in_plane_invisible_beyond_3_6_mm(translation_sweep):
    cnr = translation_sweep["cnr"]
    assert np.all(cnr[:, 0] > 3.0), cnr
    assert np.all(cnr[:, 1:] < 1.0), cnr


def test_heatmap_highlights_needle_band_at_3_mm(translation_sweep):
    assert np.all(translation_sweep["band"] >= 3.0), translation_sweep["band"]


def test_energy_falls_monotonically_with_translation(translation_sweep):
    e = translation_sweep["E"].mean(axis=0)
    assert np.all(np.diff(e) < 0), e
    ratio = e[0] / e[3]
    assert 2.0 <= ratio <= 5.0, ratio


def test_vibration_off_falls_to_noise_floor(translation_sweep):
    e0 = translation_sweep["E"][:, 0]
    assert np.all(translation_sweep["off"] <= 0.2 * e0)


def test_energy_symmetric_in_the_sign_of_the_offset():
    w = SimWorld.create(seed=0, preset="small")
    e = {}
    for d in (-2.0, 0.0, 2.0):
        w.misalign(offset_mm=d)
        e[d] = _energy(w)[0]
    assert e[-2.0] < 0.8 * e[0.0] and e[2.0] < 0.8 * e[0.0]
    assert 0.6 < e[-2.0] / e[2.0] < 1.6


@pytest.mark.slow
def test_energy_falls_more_slowly_with_rotation():
    angles = (0.0, 5.0, 12.5)
    rot, trans3 = [], []
    for seed in SEEDS[:2]:
        w = SimWorld.create(seed=seed, preset="default")
        rot.append([])
        for a in angles:
            w.misalign(rotation_deg=a)
            rot[-1].append(_energy(w)[0])
        w.misalign(offset_mm=3.0)
        trans3.append(_energy(w)[0] / rot[-1][0])
    r = np.mean(rot, axis=0)
    assert np.all(np.diff(r) < 0), r
    ratio = r[-1] / r[0]
    assert 0.5 <= ratio <= 0.8, ratio
    assert ratio > np.mean(trans3)  # slower than translation (E(3 mm)/E(0))


@pytest.mark.slow
def test_rotation_falls_faster_when_the_shaft_lies_away_from_the_probe_centre_line():
    # Rotation turns the plane about the probe's centre line: a shaft point at lateral
    # distance x leaves the plane by x sin(angle).  A steep needle entering beside the
    # probe (in-plane insertion) lies far from that line; the same needle centred under
    # the probe lies on it, and its energy hardly changes with rotation.
    falls = {}
    for entry in (-25.0, None):
        w = SimWorld.create(seed=3, insertion_angle_deg=60.0, entry_lateral_mm=entry)
        e0 = _energy(w)[0]
        w.misalign(rotation_deg=7.5)
        falls[entry] = 1.0 - _energy(w)[0] / e0
    assert falls[-25.0] > 0.2
    assert falls[-25.0] > 2.0 * falls[None], falls
