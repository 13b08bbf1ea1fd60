"""The "realistic" simulator preset: its disturbances are on, and the metric varies."""

from __future__ import annotations

import numpy as np

from vibalign.energy import bandpass_energy, energy_metric
from vibalign.sim import SimWorld
from vibalign.sim._config import PRESETS, REALISTIC_HEARTBEAT


def test_realistic_preset_turns_the_disturbances_on():
    w = SimWorld.create(preset="realistic", seed=3)
    nu = w.nuisance
    assert nu.frequency_jitter > 0 and nu.amplitude_jitter > 0
    assert nu.breathing_amplitude_mm > 0 and nu.drift_mm_per_s != 0
    assert w.imaging.noise_db > SimWorld.create(preset="default", seed=3).imaging.noise_db
    # the heartbeat-like motion near the band is on too
    assert set(REALISTIC_HEARTBEAT) <= set(PRESETS["realistic"]["nuisance"])
    assert nu.heartbeat_amplitude_mm > 0 and 1.0 <= nu.heartbeat_hz <= 1.5
    # same scene as the default preset
    assert PRESETS["realistic"]["scene"] == PRESETS["default"]["scene"]


def test_realistic_disturbances_make_windows_differ_at_one_pose():
    small = {"shape": (96, 96), "width_mm": 20.0, "depth_range_mm": (22.0, 38.0)}
    quiet = SimWorld.create(preset="default", seed=1, offset_mm=1.0, **small)
    noisy = SimWorld.create(preset="realistic", seed=1, offset_mm=1.0, **small)

    def cv(w):
        es = []
        for _ in range(6):
            b = w.source.acquire(60)
            es.append(energy_metric(bandpass_energy(b.frames, fs=b.fs)))
        return float(np.std(es) / np.mean(es))

    assert cv(noisy) > 0.02 > cv(quiet)


def test_breathing_starts_at_a_phase_drawn_from_the_world_seed():
    # a patient's breath is not in phase with the run's start: the first window of a run
    # must not always cover the same part of a breath.  Breathing alone (no vibration,
    # a still tissue otherwise): the first window's energy follows the phase.
    small = {"shape": (48, 48), "width_mm": 20.0, "depth_range_mm": (22.0, 38.0)}

    def first_window(seed):
        w = SimWorld.create(
            preset="default", seed=seed, vibrating=False, breathing_amplitude_mm=0.3, **small
        )
        return w._motion_phase0[0], w.source.acquire(15).frames.astype(float)

    phases = [first_window(s)[0] for s in range(8)]
    assert np.ptp(phases) > 2.0  # spread over the cycle, not one fixed phase
    assert first_window(3)[0] == first_window(3)[0]  # the same world breathes alike
    np.testing.assert_array_equal(first_window(3)[1], first_window(3)[1])
