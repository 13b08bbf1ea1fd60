"""One measurement: every loop and the replay measure a window through energy.measure."""

from __future__ import annotations

import math

import numpy as np
import pytest
from _session_helpers import FakeWorld, restored_session, synthetic_frames
from typer.testing import CliRunner

from vibalign import FrameBatch, InputError
from vibalign.cli import app
from vibalign.control import RestoreConfig, calibrate, record, replay_session, restore
from vibalign.energy import (
    MeasureSettings,
    bandpass_energy,
    energy_metric,
    measure,
    noise_floor,
)
from vibalign.session import H5SessionWriter, ReplayFrameSource, Session, open_session

# non-default measurement settings: a replay that ignores any one of them differs
SETTINGS = {"trim": 0.01, "roi": (2, 1, 12, 9), "band": (1.4, 2.7), "window_frames": 30}


def test_measure_is_the_energy_maths_under_its_settings():
    batch = synthetic_frames(0, t=40)
    s = MeasureSettings(band=(1.4, 2.7), roi=(2, 1, 12, 9), trim=0.05, window=40)
    m = measure(batch, s)
    heat = bandpass_energy(batch.frames, fs=batch.fs, band=(1.4, 2.7))
    np.testing.assert_array_equal(m.heatmap, heat)
    assert m.energy == energy_metric(heat, roi=(2, 1, 12, 9), trim=0.05)
    assert m.energy != energy_metric(heat, roi=(2, 1, 12, 9))  # trim matters here
    assert m.noise_floor == noise_floor(
        batch.frames, fs=batch.fs, band=(1.4, 2.7), noise_band=(3.0, 6.0), roi=(2, 1, 12, 9)
    )
    assert m.settings is s and m.n_frames == 40 and m.fs == batch.fs
    assert math.isnan(measure(batch, MeasureSettings(noise_band=None)).noise_floor)


def test_settings_validate_and_round_trip_through_a_session_config():
    s = MeasureSettings(band=(1.4, 2.7), roi=(1, 2, 3, 4), trim=0.01, window=30)
    assert MeasureSettings.from_config(s.to_config()) == s
    cfg = RestoreConfig(**SETTINGS).to_dict()
    assert MeasureSettings.from_config(cfg) == MeasureSettings(
        band=(1.4, 2.7), roi=(2, 1, 12, 9), trim=0.01, window=30
    )
    assert MeasureSettings.from_config({}) == MeasureSettings()
    with pytest.raises(InputError, match="trim"):
        MeasureSettings(trim=1.5)
    with pytest.raises(InputError, match="window"):
        MeasureSettings(window=1)
    with pytest.raises(InputError, match="band"):
        MeasureSettings(band=(3.0, 1.0))


def test_replay_of_a_restoration_under_non_default_settings_is_bit_for_bit(tmp_path):
    # issue 13 bug 2: replay recomputed E without trim (and every other setting but band/roi)
    p = tmp_path / "trim.h5"
    s = restored_session(p, **SETTINGS)
    assert len(s) >= 4
    r = replay_session(p)
    assert r.energies_match is True, r.energy_differences
    assert r.decisions_match is True, r.decision_differences
    np.testing.assert_array_equal(r.energies_replayed, s.energies)
    assert r.to_dict()["energies_match"] is True


def test_replay_of_a_recording_under_non_default_settings_is_bit_for_bit(tmp_path):
    parts = [synthetic_frames(i, t=30) for i in range(4)]
    batch = FrameBatch(
        np.concatenate([p.frames for p in parts]),
        10.0,
        np.concatenate([p.timestamps for p in parts]),
    )
    w = H5SessionWriter(tmp_path / "rec.h5", fsync=False)
    with ReplayFrameSource(batch) as src:
        s = record(src, sinks=[w], window=30, band=(1.4, 2.7), roi=(2, 1, 12, 9), trim=0.05)
    assert len(s) == 4 and s.status == "ok"
    r = replay_session(tmp_path / "rec.h5")
    assert r.energies_match is True and r.ok
    np.testing.assert_array_equal(r.energies_replayed, s.energies)


def test_record_from_a_session_file(tmp_path):
    # issue 13 bug 1: `vibalign record --source s.h5` ended in a TypeError
    first = tmp_path / "s.h5"
    restored_session(first)
    second = tmp_path / "s2.h5"
    r = CliRunner().invoke(
        app, ["record", "--source", str(first), "--out", str(second), "--window", "40", "--json"]
    )
    assert r.exit_code == 0, r.output + str(r.exception)
    with open_session(first) as a, open_session(second) as b:
        assert b.n_frames == a.n_frames and b.n_acquisitions == a.n_acquisitions
        assert b.meta["source"] == "session" and b.status == "ok"
        np.testing.assert_array_equal(
            b.frame_range(0, b.n_frames)[0], a.frame_range(0, a.n_frames)[0]
        )
        # the same windows measured the same way (recorded under the default settings)
        np.testing.assert_array_equal(b.energies, a.energies)
    # and an --fps override reaches the replayed source
    third = tmp_path / "s3.h5"
    r = CliRunner().invoke(
        app, ["record", "--source", str(first), "--out", str(third), "--fps", "10", "--count", "1"]
    )
    assert r.exit_code == 0, r.output + str(r.exception)
    with open_session(third) as c:
        assert c.frames(0).fs == 10.0


# -- every loop measures through the shared measurement ---------------------------------------
MARK = 1.0e6  # added to E by the patched shared measurement


@pytest.fixture
def marked(monkeypatch):
    """Patch the one place E is computed: a loop that computes E another way is caught."""
    import vibalign.energy._measure as m

    orig = m._energy
    monkeypatch.setattr(m, "_energy", lambda heat, s, *mask: orig(heat, s, *mask) + MARK)


def _all_marked(values) -> bool:
    v = np.asarray(values, dtype=float)
    return v.size > 0 and bool(np.all(v >= MARK))


@pytest.mark.filterwarnings("ignore::scipy.optimize.OptimizeWarning")  # fitting marked E
def test_every_loop_uses_the_shared_measurement(marked, tmp_path):
    cfg = RestoreConfig(window_frames=40, settle_s=0.0, max_iterations=4)
    w = FakeWorld()
    s = restore(w.robot, w.source, w.vibrator, cfg, sleep=lambda _: None)
    assert _all_marked(s.energies), "restore"

    w = FakeWorld()
    with ReplayFrameSource(w.source.acquire(80)) as src:
        rec = record(src, window=40)
    assert _all_marked(rec.energies), "record"

    w = FakeWorld()
    cal = calibrate(w.robot, w.source, w.vibrator, config=cfg, offsets=[-2, -1, 1, 2], repeats=2)
    assert _all_marked(cal.energies) and _all_marked(cal.repeat_energies), "calibrate"

    from vibalign.sim import attenuation_sweep

    sweep = attenuation_sweep(
        axis="translation", offsets=[0.0, 1.0], seeds=1, frames=30, preset="small"
    )
    assert _all_marked(sweep.metric), "simulator sweep"

    from vibalign.cli._live import live_energy

    w = FakeWorld()
    out = live_energy(
        "fake", window=40, hop=20, source=ReplayFrameSource(w.source.acquire(80)), display=False
    )
    assert _all_marked([m["energy"] for m in out["metrics"]]), "live energy"

    from vibalign.hardware._worlds import sim_world
    from vibalign.monitor import Monitor, MonitorSettings

    mon_session = Session()
    with sim_world(seed=2, preset="small") as w:
        Monitor(
            w, RestoreConfig(), settings=MonitorSettings(chunk_frames=10), sinks=[mon_session]
        ).run(max_frames=150)
    assert _all_marked([a.energy for a in mon_session.acquisitions if a.heatmap is not None]), (
        "monitor"
    )

    p = tmp_path / "r.h5"
    restored_session(p, max_iterations=3)
    rep = replay_session(p)
    assert _all_marked(rep.energies_replayed), "replay"
    assert rep.energies_match is True  # recorded and replayed through the same path


def test_typed_acquisition_fields_are_stored_and_read(tmp_path):
    p = tmp_path / "t.h5"
    s = restored_session(p)
    a = s.acquisitions[0]
    assert a.n_frames == 40 and np.isfinite(a.noise_floor) and a.note
    b = Session.load(p).acquisitions[0]
    assert (b.note, b.noise_floor, b.n_frames) == (a.note, a.noise_floor, a.n_frames)
    assert "note" not in b.extra and "noise_floor" not in b.extra


# -- the metric is a measurement setting: tracked / lock-in through every loop ----------------
def test_measure_under_the_tracked_and_lockin_metrics_is_vibration_energy():
    from vibalign.energy import vibration_energy

    batch = synthetic_frames(4, t=40)
    m = measure(batch, MeasureSettings(metric="tracked", window=40))
    est = vibration_energy(batch.frames, fs=batch.fs, method="tracked", timestamps=batch.timestamps)
    np.testing.assert_array_equal(m.heatmap, est.heatmap)
    assert m.energy == pytest.approx(est.energy, rel=1e-12)
    assert m.f_vib_hz == pytest.approx(est.f_vib_hz) and m.stderr == pytest.approx(est.stderr)
    paper = measure(batch, MeasureSettings(window=40))
    assert math.isnan(paper.f_vib_hz) and math.isnan(paper.stderr)
    with pytest.raises(InputError, match="metric must be one of"):
        MeasureSettings(metric="fancy")
    with pytest.raises(InputError, match="reference"):  # lock-in needs the motor readback
        measure(batch, MeasureSettings(metric="lockin", window=40))
    s = MeasureSettings(metric="lockin", window=40)
    assert MeasureSettings.from_config(s.to_config()) == s
    s = MeasureSettings(
        metric="lockin", window=40, motion="displacement", normalise=True, amplitude_exponent=0.7
    )
    assert MeasureSettings.from_config(s.to_config()) == s
    assert "motion" not in MeasureSettings().to_config()  # older sessions unchanged
    for bad, match in (
        ({"metric": "tracked", "motion": "displacement"}, "needs metric='lockin'"),
        ({"metric": "paper", "motion": "rigid"}, "motion needs metric"),
        ({"metric": "tracked", "normalise": True}, "normalise needs"),
        ({"metric": "lockin", "motion": "affine"}, "motion must be"),
        ({"metric": "lockin", "amplitude_exponent": -1.0}, "amplitude_exponent"),
    ):
        with pytest.raises(InputError, match=match):
            MeasureSettings(**bad)


def test_measure_passes_motion_and_normalisation_to_vibration_energy():
    from vibalign.energy import vibration_energy
    from vibalign.sim import SimWorld

    world = SimWorld.create(seed=2, preset="small", heartbeat_amplitude_mm=0.2)
    batch = world.source.acquire(60)
    ref = world.vibrator.readback(batch.timestamps[0] - 0.1)
    s = MeasureSettings(metric="lockin", motion="displacement", normalise=True, noise_band=None)
    m = measure(batch, s, reference=ref)
    est = vibration_energy(
        batch.frames,
        fs=batch.fs,
        timestamps=batch.timestamps,
        method="lockin",
        reference=ref,
        motion="displacement",
        normalise=True,
    )
    assert est.extra["motion_knots"] > 1
    np.testing.assert_array_equal(m.heatmap, est.heatmap)
    assert m.energy == est.energy


@pytest.mark.parametrize("metric", ["tracked", "lockin"])
def test_restore_under_a_robust_metric_records_and_replays_bit_for_bit(tmp_path, metric):
    from vibalign.hardware._worlds import sim_world

    cfg = RestoreConfig(axis="translation", metric=metric, settle_s=0.0, max_iterations=6)
    p = tmp_path / f"{metric}.h5"
    with sim_world(seed=3, preset="small") as w:
        w.sim.misalign(offset_mm=1.0)
        with H5SessionWriter(p, fsync=False) as sink:
            s = restore(w.robot, w.source, w.vibrator, cfg, sinks=[sink], **w.restore_kwargs())
    assert len(s) >= 3 and np.all(np.isfinite(s.energies))
    with open_session(p) as sf:
        assert sf.config["metric"] == metric
        if metric == "lockin":
            assert all(sf.reference(i) is not None for i in range(sf.n_acquisitions))
    r = replay_session(p)
    assert r.energies_match is True, r.energy_differences
    assert r.decisions_match is True, r.decision_differences


# -- the shaft region -----------------------------------------------------------------------


def _line_heatmap(shape=(60, 80), *, peak=50.0, floor=1.0, seed=0):
    """A floor of random energies plus a bright band along a 30-deg line."""
    rng = np.random.default_rng(seed)
    h, w = shape
    rr, cc = np.mgrid[0:h, 0:w]
    a = math.radians(30.0)
    perp = -(cc - 10) * math.sin(a) + (rr - 12) * math.cos(a)
    along = (cc - 10) * math.cos(a) + (rr - 12) * math.sin(a)
    band = np.exp(-0.5 * (perp / 2.0) ** 2) * ((along > 0) & (along < 50))
    return floor * rng.exponential(size=shape) + peak * band, perp, along


def test_region_mask_covers_the_located_segment_and_its_ends():
    from vibalign.energy import locate_needle

    heat, perp, along = _line_heatmap()
    est = locate_needle(heat)
    mask = est.region_mask(heat.shape, half_width_px=4.0)
    assert mask.dtype == bool and mask.shape == heat.shape
    # on the shaft, inside the band: kept; far off it: not
    assert mask[(np.abs(perp) < 2) & (along > 5) & (along < 45)].mean() > 0.97
    assert not mask[np.abs(perp) > 6].any()
    assert mask[(np.abs(perp) < 2) & (along > 48) & (along < 55)].mean() > 0.9  # beyond the tip
    with pytest.raises(InputError, match="half_width_px must be > 0"):
        est.region_mask(heat.shape, half_width_px=0.0)


def test_measure_in_the_shaft_region_keeps_the_contrast_a_diffuse_floor_hides():
    from vibalign.energy import measure_heatmap, shaft_region

    s = MeasureSettings(region="shaft", region_px=4.0)
    energies = {"image": [], "region": []}
    for peak in (50.0, 10.0):  # "aligned" and "misaligned": the band dims, the floor stays
        heat, _perp, _along = _line_heatmap(peak=peak, floor=5.0)
        mask = shaft_region(heat, s)
        energies["image"].append(float(heat.mean()))
        energies["region"].append(float(heat[mask].mean()))
        got = measure_heatmap(heat, s, fs=30.0, n_frames=60).energy
        assert got == energies["region"][-1]
        whole = measure_heatmap(heat, MeasureSettings(), fs=30.0, n_frames=60).energy
        assert whole == pytest.approx(energies["image"][-1])
    fall = {k: v[1] / v[0] for k, v in energies.items()}
    assert fall["region"] < 0.5 < fall["image"]


def test_region_settings_validate_round_trip_and_size_from_the_restore_config():
    from vibalign.control import measure_settings

    s = MeasureSettings(region="shaft", region_px=6.5, metric="tapered")
    assert MeasureSettings.from_config(s.to_config()) == s
    assert "region" not in MeasureSettings().to_config()  # older sessions read unchanged
    with pytest.raises(InputError, match="region must be None or 'shaft'"):
        MeasureSettings(region="tip")
    with pytest.raises(InputError, match="needs region_px > 0"):
        MeasureSettings(region="shaft")
    with pytest.raises(InputError, match="trim and region 'shaft' exclude each other"):
        MeasureSettings(region="shaft", region_px=3.0, trim=0.01)
    cfg = RestoreConfig(region="shaft", region_mm=2.0, pixel_mm=0.25)
    assert measure_settings(cfg).region_px == pytest.approx(8.0)
    assert MeasureSettings.from_config(cfg.to_dict()).region_px == pytest.approx(8.0)
    with pytest.raises(InputError, match="region 'shaft' needs the image's pixel size"):
        measure_settings(RestoreConfig(region="shaft"))


def test_restore_in_the_shaft_region_converges_and_replays_bit_for_bit(tmp_path):
    from vibalign.hardware._worlds import sim_world

    p = tmp_path / "region.h5"
    with sim_world(seed=3, preset="small") as w:
        cfg = RestoreConfig(
            axis="translation",
            region="shaft",
            pixel_mm=float(w.sim.imaging.pixel_mm[1]),
            settle_s=0.0,
            max_iterations=8,
        )
        w.sim.misalign(offset_mm=1.5)
        with H5SessionWriter(p, fsync=False) as sink:
            s = restore(w.robot, w.source, w.vibrator, cfg, sinks=[sink], **w.restore_kwargs())
        assert abs(w.truth()["offset_mm"]) < 0.4
    assert np.all(np.isfinite(s.energies))
    r = replay_session(p)
    assert r.energies_match is True, r.energy_differences
    assert r.decisions_match is True, r.decision_differences


@pytest.mark.slow
def test_shaft_region_restores_drawn_translations_under_tissue_motion():
    # the realistic preset's disturbances (jitter, breathing, drift, heartbeat, -22 dB) on
    # the small scene; a rate over drawn trials, calibrated on another tissue
    from vibalign.control._report import run_case
    from vibalign.hardware._worlds import sim_world
    from vibalign.sim._config import PRESETS

    nuisance = {**PRESETS["realistic"]["nuisance"], "noise_db": -22.0}
    rng = np.random.default_rng(20261222)
    trials = [
        (int(rng.integers(1, 10**6)), float(rng.choice([-1, 1]) * rng.uniform(1.0, 3.0)))
        for _ in range(8)
    ]
    w = sim_world(seed=99991, preset="small", **nuisance)
    base = RestoreConfig(
        axis="translation",
        metric="tapered",
        region="shaft",
        pixel_mm=float(w.sim.imaging.pixel_mm[1]),
    )
    cfg = calibrate(w.robot, w.source, w.vibrator, axis="translation", config=base).config
    errors = [
        abs(
            run_case(
                "translation", off, seed=seed, preset="small", config=cfg.replace(e_max=None),
                calibrate_first=False, keep_frames=False, overrides=nuisance,
            ).final_error
        )
        for seed, off in trials
    ]  # fmt: skip
    assert sum(e <= 0.3 for e in errors) >= 7, errors
