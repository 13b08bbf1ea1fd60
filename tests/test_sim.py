"""Unit tests of the simulator: configuration, beam, maths helpers, devices, determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vibalign import (
    ConfigError,
    DeviceError,
    FrameTimeoutError,
    InputError,
    ProbeMove,
    RobotFaultError,
    VibratorFaultError,
)
from vibalign.sim import (
    ElevationBeam,
    ImagingConfig,
    NuisanceConfig,
    SceneConfig,
    SimWorld,
    elevation_profile,
)
from vibalign.sim._imaging import (
    barycentric_weights,
    chebyshev_nodes,
    fourier_shift,
    nodes_needed,
)
from vibalign.sim._scene import Needle, make_needle, shear_rotate


@pytest.fixture(scope="module")
def world():
    return SimWorld.create(seed=0, preset="small")


# ---------------------------------------------------------------- configuration
@pytest.mark.parametrize(
    ("cls", "kwargs", "field"),
    [
        (SceneConfig, {"coupling": 1.5}, "coupling"),
        (SceneConfig, {"insertion_angle_deg": 90.0}, "insertion_angle_deg"),
        (SceneConfig, {"scatterer_density_per_mm3": float("nan")}, "scatterer_density"),
        (SceneConfig, {"vibration_waveform": "triangle"}, "vibration_waveform"),
        (ImagingConfig, {"shape": (8, 8)}, "shape"),
        (ImagingConfig, {"depth_range_mm": (40.0, 20.0)}, "depth_range_mm"),
        (ImagingConfig, {"fs": 0.0}, "fs"),
        (ImagingConfig, {"shape": (32, 32)}, "too coarse"),
        (NuisanceConfig, {"breathing_amplitude_mm": 5.0}, "breathing_amplitude_mm"),
        (SceneConfig, {"entry_lateral_mm": float("inf")}, "entry_lateral_mm"),
    ],
)
def test_config_rejects_bad_values_naming_the_field(cls, kwargs, field):
    with pytest.raises(ConfigError, match=field) as info:
        cls(**kwargs)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("angle", [35.0, 50.0, 65.0])
def test_needle_placement_entry_tip_or_centred(angle):
    im = ImagingConfig()
    a = math.radians(angle)
    # in-plane insertion: the shaft crosses the skin (z = 0) at the entry point
    n = make_needle(SceneConfig(insertion_angle_deg=angle, entry_lateral_mm=-25.0), im)
    s = -n.tip[2] / n.direction[2]
    np.testing.assert_allclose(n.tip + s * n.direction, [-25.0, 0.0, 0.0], atol=1e-9)
    assert n.tip[0] == pytest.approx(-25.0 + 30.0 / math.tan(a))
    # an explicit tip wins; with neither, the imaged part (5 mm to the tip) is centred
    assert make_needle(SceneConfig(tip_lateral_mm=3.0, entry_lateral_mm=-25.0), im).tip[0] == 3.0
    c = make_needle(SceneConfig(insertion_angle_deg=angle), im)
    x_top = c.tip[0] - (c.tip[2] - im.depth_range_mm[0]) / math.tan(a)
    assert x_top == pytest.approx(-c.tip[0])


def test_create_rejects_unknown_setting_and_preset():
    with pytest.raises(ConfigError, match="unknown simulator setting 'colour'"):
        SimWorld.create(preset="small", colour=3)
    with pytest.raises(ConfigError, match="preset"):
        SimWorld.create(preset="huge")
    with pytest.raises(ConfigError, match="seed"):
        SimWorld.create(preset="small", seed=-1)


def test_configs_are_frozen():
    cfg = SceneConfig()
    with pytest.raises(AttributeError):
        cfg.coupling = 0.1  # type: ignore[misc]
    assert cfg.replace(coupling=0.3).coupling == 0.3
    assert cfg.to_dict()["needle_gauge_mm"] == pytest.approx(1.27)


# ---------------------------------------------------------------- elevation beam
def test_elevation_beam_width_and_side_lobes_at_30mm():
    beam = ElevationBeam((20.0, 40.0), extent_mm=5.0)
    fwhm = beam.fwhm_mm(30.0)
    assert 1.4 <= fwhm <= 2.0
    y = np.linspace(3.0, 4.0, 51)
    a = np.abs(beam(y, np.full_like(y, 30.0))) / np.abs(beam(np.zeros(1), np.full(1, 30.0)))
    level = 20 * np.log10(a)
    assert -40.0 <= level.max() <= -27.0
    # a Gaussian main lobe of the same FWHM would be below -100 dB at 3.5 mm: tails exist
    sigma = fwhm / 2.355
    gauss_db = 20 * np.log10(math.exp(-0.5 * (3.5 / sigma) ** 2))
    assert gauss_db < -100.0
    assert level[25] > -45.0


def test_elevation_profile_is_even_and_normalised():
    y = np.array([0.0, 0.7, 1.4])
    w_pos = elevation_profile(y, 25.0)
    w_neg = elevation_profile(-y, 25.0)
    np.testing.assert_allclose(w_pos, w_neg)
    assert abs(w_pos[0]) == pytest.approx(1.0)
    assert np.all(np.diff(np.abs(w_pos)) < 0)


# ---------------------------------------------------------------- maths helpers
def test_barycentric_weights_reproduce_polynomials():
    n = 9
    x = chebyshev_nodes(n)
    u = np.linspace(-1, 1, 37)
    coef = barycentric_weights(u, n)
    np.testing.assert_allclose(coef.sum(axis=1), 1.0, atol=1e-12)
    f = lambda v: 3 * v**8 - v**5 + 0.5 * v - 2  # noqa: E731
    np.testing.assert_allclose(coef @ f(x), f(u), atol=1e-10)
    # exactly at a node: the weight is one-hot
    np.testing.assert_allclose(barycentric_weights(x[3:4], n)[0], np.eye(n)[3])


@pytest.mark.parametrize("swing", [0.5, 3.0, 6.0])
def test_nodes_needed_meets_the_tolerance(swing):
    n = nodes_needed(swing, tol=1e-3)
    x = chebyshev_nodes(n)
    u = np.linspace(-1, 1, 201)
    approx = barycentric_weights(u, n) @ np.exp(1j * swing * x)
    assert np.max(np.abs(approx - np.exp(1j * swing * u))) < 1e-3
    assert nodes_needed(6.0) > nodes_needed(3.0)


def test_fourier_shift_integer_shift_is_a_roll_with_carrier_phase():
    rng = np.random.default_rng(1)
    iq = (rng.standard_normal((1, 16, 20)) + 1j * rng.standard_normal((1, 16, 20))).astype(
        np.complex64
    )
    out = fourier_shift(iq, np.array([[2.0, -3.0]]), 0.7)
    expect = np.roll(iq, (2, -3), axis=(1, 2)) * np.exp(-1j * 0.7 * 2.0)
    np.testing.assert_allclose(out, expect, atol=1e-5)


def test_shear_field_magnitude_direction_and_out_of_plane_motion():
    a = 0.635
    needle = Needle(np.array([0.0, 0.0, 30.0]), np.array([1.0, 0.0, 0.0]), a, 90.0)
    # points in the needle plane (y = 0) above and below the shaft, on its hub side
    pts = np.array([[-5.0, 0.0, 30.0 - 2.0], [-5.0, 0.0, 30.0 + 4.0]])
    phi = math.radians(10.0)
    moved = shear_rotate(
        pts, needle, phi, coupling=0.5, decay_power=1.0, cutoff_mm=None, tip_decay_mm=2.0
    )
    disp = moved - pts
    r = np.array([2.0, 4.0])
    np.testing.assert_allclose(np.linalg.norm(disp, axis=1), 0.5 * phi * a * (a / r), rtol=1e-3)
    # in the needle plane the motion is out of that plane (elevation)
    assert np.all(np.abs(disp[:, 1]) > 50 * np.abs(disp[:, [0, 2]]).max())
    # beyond the tip it decays
    far = shear_rotate(
        np.array([[6.0, 0.0, 28.0]]),
        needle,
        phi,
        coupling=0.5,
        decay_power=1.0,
        cutoff_mm=None,
        tip_decay_mm=2.0,
    )
    assert np.linalg.norm(far - [6.0, 0.0, 28.0]) < 0.1 * np.linalg.norm(disp[0])


def test_node_interpolation_matches_direct_render(world):
    nodes, phi_max = world.nodes()
    pose = world.pose
    phis = np.array([0.37 * phi_max, -0.81 * phi_max])
    direct = world._render(pose.rotation, pose.position_mm, phis)
    coef = barycentric_weights(phis / phi_max, nodes.shape[0]).astype(np.complex64)
    interp = (coef @ nodes.reshape(nodes.shape[0], -1)).reshape(direct.shape)
    err = np.linalg.norm(interp - direct) / np.linalg.norm(direct)
    assert err < 2e-3


# ---------------------------------------------------------------- devices
def test_devices_report_the_worlds_state(world):
    # (that every device class implements its whole base class: test_device_interfaces.py)
    w = SimWorld.create(seed=0, preset="small", offset_mm=1.0)
    assert np.allclose(w.robot.pose().as_vector(), w.pose.as_vector())
    start = w.robot.pose()
    w.robot.move(ProbeMove.along("translation", 0.5))
    assert w.robot.pose().relative_to(start)[1] == pytest.approx(0.5)
    w.robot.set_reference()
    assert np.allclose(w.robot.reference.as_vector(), w.robot.pose().as_vector())
    w.robot.set_reference(start)
    assert w.robot.reference is start
    assert w.source.acquire(3).frames.shape[1:] == w.source.frame_shape
    assert world.vibrator.running
    assert world.vibrator.frequency_hz == 2.0
    assert world.vibrator.amplitude_deg == 10.0
    assert world.source.frame_shape == (96, 96)
    assert world.source.fs == 30.0


def test_acquire_shapes_timestamps_and_clock():
    w = SimWorld.create(seed=3, preset="small")
    t0 = w.clock
    batch = w.source.acquire(12)
    assert batch.frames.shape == (12, 96, 96)
    assert batch.frames.dtype == np.uint8
    np.testing.assert_allclose(batch.timestamps, t0 + np.arange(12) / 30.0)
    assert w.clock == pytest.approx(t0 + 12 / 30.0)
    assert "truth" not in batch.meta and "offset_mm" not in batch.meta
    with pytest.raises(InputError, match="n_frames"):
        w.source.acquire(0)
    with pytest.raises(InputError, match="n_frames"):
        w.source.acquire(2.5)  # type: ignore[arg-type]


def test_translation_and_rotation_moves_change_the_truth():
    w = SimWorld.create(seed=0, preset="small", offset_mm=2.0)
    assert w.truth()["offset_mm"] == pytest.approx(2.0)
    made = w.robot.move(ProbeMove.along("translation", -1.5))
    assert made.amount("translation") == pytest.approx(-1.5)
    assert w.truth()["offset_mm"] == pytest.approx(0.5)
    w.misalign(rotation_deg=5.0)
    assert w.truth() == pytest.approx({"offset_mm": 0.0, "rotation_deg": 5.0, "tilt_deg": 0.0})
    w.robot.move(ProbeMove.along("rotation", -2.0))
    assert w.truth()["rotation_deg"] == pytest.approx(3.0)
    assert w.truth()["offset_mm"] == pytest.approx(0.0, abs=1e-9)  # pivot stays put
    t = w.clock
    w.robot.move(ProbeMove.along("translation", 1.0))
    assert w.clock > t  # moves take simulated time


def test_robot_clips_long_moves_and_workspace():
    w = SimWorld.create(seed=0, preset="small", max_step_mm=2.0, workspace_mm=3.0)
    made = w.robot.move(ProbeMove.along("translation", 5.0))
    assert made.amount("translation") == pytest.approx(2.0)
    made = w.robot.move(ProbeMove.along("translation", 2.0))
    assert made.amount("translation") == pytest.approx(1.0, abs=1e-6)
    assert w.truth()["offset_mm"] == pytest.approx(3.0, abs=1e-6)
    with pytest.raises(InputError, match="workspace"):
        w.misalign(offset_mm=10.0)


def test_fault_injection_is_one_shot():
    w = SimWorld.create(seed=0, preset="small")
    before = w.truth()
    w.robot.inject_fault("protective stop")
    with pytest.raises(RobotFaultError, match="protective stop"):
        w.robot.move(ProbeMove.along("translation", 1.0))
    assert w.truth() == before and w.robot.stops == 1
    w.robot.move(ProbeMove.along("translation", 1.0))
    w.source.inject_timeout()
    with pytest.raises(FrameTimeoutError):
        w.source.acquire(5)
    assert len(w.source.acquire(5)) == 5
    w.vibrator.inject_fault()
    with pytest.raises(VibratorFaultError):
        w.vibrator.start()
    assert not w.vibrator.running


def test_closed_devices_refuse_and_reconnect():
    w = SimWorld.create(seed=0, preset="small")
    with w.robot as r:
        assert r.is_connected
    assert not w.robot.is_connected
    with pytest.raises(DeviceError, match="connect"):
        w.robot.move(ProbeMove.along("translation", 1.0))
    w.robot.connect()
    w.robot.move(ProbeMove.along("translation", 1.0))


def test_vibrator_validates_settings(world):
    with pytest.raises(InputError, match="frequency_hz"):
        world.vibrator.start(frequency_hz=-1.0)
    with pytest.raises(InputError, match="amplitude_deg"):
        world.vibrator.start(amplitude_deg=90.0)


# ---------------------------------------------------------------- determinism, nuisances
def test_same_seed_same_frames_different_seed_different():
    a = SimWorld.create(seed=5, preset="small", offset_mm=1.0)
    b = SimWorld.create(seed=5, preset="small", offset_mm=1.0)
    c = SimWorld.create(seed=6, preset="small", offset_mm=1.0)
    fa, fb, fc = (w.source.acquire(8).frames for w in (a, b, c))
    np.testing.assert_array_equal(fa, fb)
    assert np.mean(fa != fc) > 0.5
    # the next acquisition at the same pose has new noise, reproducibly
    ga, gb = a.source.acquire(8).frames, b.source.acquire(8).frames
    np.testing.assert_array_equal(ga, gb)
    assert np.any(ga != fa)
    assert a.needle_cnr() == b.needle_cnr()


def test_dropped_and_duplicated_frames():
    w = SimWorld.create(
        seed=1, preset="small", drop_probability=0.2, duplicate_probability=0.2, n_nodes=3
    )
    batch = w.source.acquire(40)
    dt = np.diff(batch.timestamps)
    assert batch.meta["dropped"] > 0 and batch.meta["duplicated"] > 0
    assert np.sum(dt > 1.5 / 30.0) > 0
    same = [np.array_equal(batch.frames[i], batch.frames[i - 1]) for i in range(1, 40)]
    assert sum(same) == batch.meta["duplicated"]


def test_breathing_and_drift_nuisances():
    still = SimWorld.create(seed=2, preset="small", vibrating=False, grabber_noise=0.0)
    breathe = SimWorld.create(
        seed=2,
        preset="small",
        vibrating=False,
        grabber_noise=0.0,
        breathing_amplitude_mm=0.3,
        breathing_hz=0.25,
    )
    f0 = still.source.acquire(30).frames.astype(float)
    f1 = breathe.source.acquire(30).frames.astype(float)
    assert np.std(f1, axis=0).mean() > 2 * np.std(f0, axis=0).mean()
    drift = SimWorld.create(seed=2, preset="small", drift_mm_per_s=0.1)
    drift.source.acquire(30)  # 1 s
    assert drift.truth()["offset_mm"] == pytest.approx(-0.1, abs=1e-9)


def test_vibration_settings_follow_the_vibrator():
    w = SimWorld.create(seed=0, preset="small", n_nodes=5)
    w.vibrator.stop()
    assert not np.any(w.motor_angle(np.linspace(0, 1, 5)))
    w.vibrator.start(frequency_hz=3.0, amplitude_deg=5.0)
    t = np.linspace(0, 1, 301)
    phi = w.motor_angle(t)
    assert np.max(np.abs(phi)) == pytest.approx(math.radians(5.0), rel=1e-3)
    spec = np.abs(np.fft.rfft(phi[:-1]))
    assert np.argmax(spec) == 3


def test_first_order_beam_update_matches_exact_lookup(world):
    pose = world.pose
    phis = np.array([math.radians(10.0), math.radians(-7.0)])
    fast = world._render(pose.rotation, pose.position_mm, phis)
    exact = world._render(pose.rotation, pose.position_mm, phis, exact=True)
    assert np.linalg.norm(fast - exact) / np.linalg.norm(exact) < 1e-3


# ---------------------------------------------------------------- fast new-pose render
def test_fast_render_matches_the_direct_evaluation():
    """Per-scatterer node counts and the moment splat agree with every scatterer at every
    angle (the original path) within the node interpolation error, in plane and rotated."""
    w = SimWorld.create(seed=1, preset="small")
    for off, rot in ((0.0, 0.0), (1.5, 6.0)):
        w.misalign(offset_mm=off, rotation_deg=rot)
        pose = w.pose
        phi_max = w._phase_range()
        phis = phi_max * chebyshev_nodes(w._n_nodes(phi_max))
        fast = w._render(pose.rotation, pose.position_mm, phis, needle=False)
        ref = w._render(pose.rotation, pose.position_mm, phis, needle=False, reference=True)
        assert np.linalg.norm(fast - ref) / np.linalg.norm(ref) < 1e-3
        vib_f, vib_r = fast - fast.mean(axis=0), ref - ref.mean(axis=0)
        assert np.linalg.norm(vib_f - vib_r) / np.linalg.norm(vib_r) < 3e-3


def test_splat_cells_equals_the_bilinear_splat():
    from vibalign.sim._imaging import splat_cells, splat_iq

    rng = np.random.default_rng(3)
    h, w, n = 30, 40, 500
    rows, cols = rng.uniform(0, h - 1.01, (2, n)), rng.uniform(0, w - 1.01, (2, n))
    vals = (rng.standard_normal((2, n)) + 1j * rng.standard_normal((2, n))).astype(np.complex64)
    r0, c0 = np.floor(rows), np.floor(cols)
    got = splat_cells(
        (r0 * w + c0).astype(np.int64),
        (rows - r0).astype(np.float32),
        (cols - c0).astype(np.float32),
        vals,
        (h, w),
    )
    for k in range(2):
        np.testing.assert_allclose(got[k], splat_iq(rows[k], cols[k], vals[k], (h, w)), atol=2e-6)


def test_node_groups_round_the_bound_up_to_a_level():
    from vibalign.sim._imaging import node_groups

    swing = np.array([0.0, 0.2, 0.6, 1.0, 2.0, 3.6])
    got = node_groups(swing, 10)
    need = np.array([nodes_needed(s) for s in swing])
    assert np.all(got >= need) and np.all(np.isin(got, (3, 5, 10)))
    assert list(got) == [3, 3, 5, 5, 10, 10]


def test_tilt_turns_the_plane_about_the_lateral_axis():
    w = SimWorld.create(seed=0, preset="small", vibrating=False)
    w.misalign(offset_mm=0.5, rotation_deg=3.0, tilt_deg=2.0)
    t = w.truth()
    assert t["tilt_deg"] == pytest.approx(2.0)
    assert t["rotation_deg"] == pytest.approx(3.0)
    assert t["offset_mm"] == pytest.approx(0.5)
    # the tilted plane leaves the needle plane with depth: the tip is off by depth * tan
    w.misalign(tilt_deg=2.0)
    seen = w.needle_in_image()
    depth = w.needle.tip[2]
    assert abs(seen["tip_elevation_mm"]) == pytest.approx(
        depth * math.tan(math.radians(2.0)), rel=0.02
    )
    with pytest.raises(InputError, match="tilt_deg"):
        w.misalign(tilt_deg=math.nan)


# ---------------------------------------------------------------- per-world caches
def test_carrier_of_a_large_phase_matches_the_exact_exponential():
    from vibalign.sim._world import _carrier

    phase = np.random.default_rng(5).uniform(0.0, 2500.0, 20_000)  # 2 k0 z at up to 55 mm
    got = _carrier(phase)
    assert got.dtype == np.complex64
    np.testing.assert_allclose(got, np.exp(-1j * phase), rtol=0, atol=1e-6)
    small = np.float32([0.0, 0.3, -1.2])
    np.testing.assert_allclose(_carrier(small), np.exp(-1j * small.astype(float)), atol=1e-7)


def test_tile_basis_equals_the_shear_basis():
    """The per-tile shear basis (one column at a time) is :func:`shear_basis` of the
    tiles' scatterers, without those inside the shaft or above the skin."""
    from vibalign.sim._scene import shear_basis

    w = SimWorld.create(seed=2, preset="small")
    tiles = [(0, 0, 6), (0, -1, 7), (-1, 0, 7)]
    w._add_tile_basis(tiles)
    sc = w.scene
    for t in tiles:
        pts = w.tissue.tile(t)
        xyz = pts[:, :3].astype(float)
        gain, rho, tang = shear_basis(
            xyz, w.needle, coupling=sc.coupling, decay_power=sc.decay_power,
            cutoff_mm=sc.cutoff_mm, tip_decay_mm=sc.tip_decay_mm,
        )  # fmt: skip
        s_ax = (xyz - w.needle.tip) @ w.needle.direction
        keep = (pts[:, 3] != 0) & ~((np.sum(rho**2, axis=1) < w.needle.radius**2) & (s_ax <= 0))
        got = w._tile_basis[t]
        assert keep.sum() == len(got["amp"]) and keep.sum() < len(pts) + 1
        np.testing.assert_array_equal(got["xyz"], xyz[keep])
        np.testing.assert_array_equal(got["amp"], pts[keep, 3])
        np.testing.assert_allclose(got["gain"], gain[keep], rtol=1e-6)
        np.testing.assert_allclose(got["rho"], rho[keep], rtol=1e-6, atol=1e-7)
        np.testing.assert_allclose(got["tang"], tang[keep], rtol=1e-6, atol=1e-7)


def test_cached_box_and_groups_give_the_render_of_a_fresh_world():
    """A pose rendered after other poses (reused box, cached tile basis and node groups)
    equals the same pose rendered first by a fresh world, bit for bit."""
    target = dict(offset_mm=0.8, rotation_deg=4.0)
    warm = SimWorld.create(seed=4, preset="small")
    for off, rot in ((0.0, 0.0), (1.6, 0.0), (0.4, 7.0), (0.9, 4.5)):
        warm.misalign(offset_mm=off, rotation_deg=rot)
        warm.nodes()
    warm.misalign(**target)
    fresh = SimWorld.create(seed=4, preset="small", **target)
    np.testing.assert_array_equal(warm.nodes()[0], fresh.nodes()[0])


def test_node_groups_of_a_selection_are_a_stable_partition():
    w = SimWorld.create(seed=3, preset="small")
    box, sel = w._slab_candidates(w.pose.rotation, w.pose.position_mm)
    k, phi_ref = 10, math.radians(10.0)
    perm, groups = w._grouped(box, sel, k, phi_ref)
    levels, level_of = w._box_levels(box, k, phi_ref)
    lev = level_of[sel]
    assert sorted(perm.tolist()) == list(range(sel.size))
    assert [g[0] for g in groups] == [n for i, n in enumerate(levels) if np.any(lev == i)]
    for n, a, b in groups:
        part = sel[perm[a:b]]
        assert np.all(np.diff(part) > 0)  # box order inside a group
        assert np.all(lev[perm[a:b]] == levels.index(n))


def test_grey_frames_equal_the_rolled_noise_fields():
    """The cached, scaled and tiled noise pools give the frames of np.roll'ed fields."""
    from vibalign.sim._imaging import log_compress

    w = SimWorld.create(seed=6, preset="small")
    iq = w.nodes()[0][:3]
    got = w._to_grey(iq, np.random.default_rng(11))
    again = w._to_grey(iq, np.random.default_rng(11))  # cached pools
    np.testing.assert_array_equal(got, again)
    im = w.imaging
    elec, grab = w._noise_pools()
    rng = np.random.default_rng(11)
    _p, h, wd = elec.shape
    picks = [rng.integers(0, _p, 3), rng.integers(0, h, 3), rng.integers(0, wd, 3)]
    gpicks = [rng.integers(0, _p, 3), rng.integers(0, h, 3), rng.integers(0, wd, 3)]
    sig = np.float32(w._speckle_rms * 10 ** (im.noise_db / 20.0))
    ref = w._speckle_rms * 10 ** (im.gain_db / 20.0)
    for i in range(3):
        e = np.roll(elec[picks[0][i]], (picks[1][i], picks[2][i]), axis=(0, 1)) * sig
        g = log_compress(e + iq[i], reference=ref, dynamic_range_db=im.dynamic_range_db)
        gr = np.roll(grab[gpicks[0][i]], (gpicks[1][i], gpicks[2][i]), axis=(0, 1))
        g += gr * np.float32(im.grabber_noise)
        np.testing.assert_array_equal(got[i], np.clip(np.rint(g), 0, 255).astype(np.uint8))


# ---------------------------------------------------------------- optional compiled kernels
def test_kernel_setting_is_checked(monkeypatch):
    from vibalign.sim import _kernels

    monkeypatch.setenv(_kernels.ENV_VAR, "fortran")
    with pytest.raises(ConfigError, match="VIBALIGN_SIM_KERNELS"):
        _kernels.kernels()
    monkeypatch.setenv(_kernels.ENV_VAR, "numpy")
    assert _kernels.kernels() is None
    try:
        import numba  # noqa: F401
    except ImportError:
        monkeypatch.setenv(_kernels.ENV_VAR, "auto")
        assert _kernels.kernels() is None  # falls back to numpy
        monkeypatch.setenv(_kernels.ENV_VAR, "numba")
        with pytest.raises(ConfigError, match=r"vibalign\[fast\]"):
            _kernels.kernels()


def test_numba_kernels_agree_with_the_numpy_path(monkeypatch):
    """The compiled path (numba installed) renders the same node images and grey frames
    as the numpy path within float32 rounding."""
    pytest.importorskip("numba")
    from vibalign.sim import _kernels

    worlds = {}
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_kernels.ENV_VAR, mode)
        w = SimWorld.create(seed=7, preset="small", offset_mm=0.7, rotation_deg=3.0)
        assert (w._kernels is None) == (mode == "numpy")
        worlds[mode] = (w.nodes()[0], w.source.acquire(20).frames, w.needle_cnr())
    (n0, f0, c0), (n1, f1, c1) = worlds["numpy"], worlds["numba"]
    assert np.abs(n1 - n0).max() < 1e-5 * np.abs(n0).max()
    diff = np.abs(f1.astype(int) - f0.astype(int))
    assert diff.max() <= 1 and np.mean(diff > 0) < 1e-3
    assert c1 == pytest.approx(c0, abs=1e-3)


def test_compiled_log_is_within_float32_rounding():
    """The frame kernel's ln (from the float's bits) is within 3 float32 ulps of the exact
    value (numpy's float32 log: about 2), over the powers the imaging chain meets."""
    pytest.importorskip("numba")
    from vibalign.sim import _numba_kernels as k

    rng = np.random.default_rng(3)
    p = np.exp(rng.uniform(np.log(1e-30), np.log(1e12), 50_000)).astype(np.float32)
    p[:4] = (1.0, 2.0, np.float32(np.sqrt(2.0)), np.float32(1e-30))
    out = np.empty_like(p)
    mant = np.empty(p.size, np.int32)
    k._ln_row(out, p.view(np.int32), mant, mant.view(np.float32))
    exact = np.log(p.astype(np.float64))
    ulp = np.spacing(np.abs(exact).astype(np.float32)).astype(np.float64)
    ours = np.abs(out - exact) / ulp
    assert ours.max() <= 3.0
    assert np.mean(ours > 1.0) < 0.05  # mostly correctly rounded
    assert out[0] == 0.0 and abs(out[1] - np.log(2.0)) < 1e-7


def test_numba_kernels_agree_under_rigid_motion(monkeypatch):
    """With breathing the frames come from the IQ stack (the fused kernel's other path):
    still the numpy path's grey levels within float32 rounding."""
    pytest.importorskip("numba")
    from vibalign.sim import _kernels

    frames = {}
    for mode in ("numpy", "numba"):
        monkeypatch.setenv(_kernels.ENV_VAR, mode)
        w = SimWorld.create(seed=5, preset="small", offset_mm=0.4, breathing_amplitude_mm=0.3)
        assert w.nuisance.any_rigid_motion
        frames[mode] = w.source.acquire(12).frames
    diff = np.abs(frames["numba"].astype(int) - frames["numpy"].astype(int))
    assert diff.max() <= 1 and np.mean(diff > 0) < 1e-3


def test_compiled_sincos_is_within_float32_rounding():
    """The slab set-up's carrier uses a polynomial sin/cos on [-pi, pi]: as close to the
    exact values as float32 rounding allows (half an ulp of 1: 6e-8)."""
    pytest.importorskip("numba")
    from vibalign.sim import _numba_kernels as k

    x = np.linspace(-np.pi, np.pi, 3001).astype(np.float32)
    got = np.array([k.sincos_reduced(v) for v in x], np.float64)
    exact = x.astype(np.float64)
    assert np.abs(got[:, 0] - np.sin(exact)).max() < 6e-8
    assert np.abs(got[:, 1] - np.cos(exact)).max() < 6e-8


def _render_once(seed: int):
    w = SimWorld.create(seed=seed, preset="small", offset_mm=0.6, rotation_deg=2.0)
    return w.nodes()[0], w.source.acquire(16).frames


def test_numba_threads_do_not_change_the_images(monkeypatch):
    """The compiled kernels run on numba's threads in a lone process and on one inside a
    parallel task: the node images and frames are the same bit for bit, also when two
    Python threads render at once (one of them then runs its kernels serially)."""
    pytest.importorskip("numba")
    import threading

    from vibalign.energy._core import one_fft_worker
    from vibalign.sim import _kernels

    monkeypatch.setenv(_kernels.ENV_VAR, "numba")
    with one_fft_worker():
        serial = [_render_once(s) for s in (4, 5)]
    threaded = [_render_once(s) for s in (4, 5)]
    together: dict[int, tuple] = {}
    workers = [
        threading.Thread(target=lambda s=s: together.__setitem__(s, _render_once(s)))
        for s in (4, 5)
    ]
    for t in workers:
        t.start()
    for t in workers:
        t.join()
    for (n0, f0), (n1, f1), s in zip(serial, threaded, (4, 5), strict=True):
        assert np.array_equal(n0, n1) and np.array_equal(f0, f1)
        assert np.array_equal(n0, together[s][0]) and np.array_equal(f0, together[s][1])


def test_compiled_near_plane_cut_is_the_same_on_any_number_of_threads():
    """The compiled coarse cut of the slab's candidates: numpy's selection, in order, on
    one thread or several (each step writes its points at its own place).  Every step
    ends on a far point, where a store past the step's last place would land on the
    next step's first one (a race that a first version had: it failed here 5 of 5)."""
    pytest.importorskip("numba")
    from vibalign.sim import _numba_kernels as k

    rng = np.random.default_rng(2)
    pts = rng.normal(size=(16 * k._NEAR_CHUNK + 5, 3)).astype(np.float32)
    pts[k._NEAR_CHUNK - 1 :: k._NEAR_CHUNK, 1] = 50.0
    axis = np.array([0.1, 0.99, 0.05], np.float32)
    want = np.flatnonzero(np.abs(pts @ axis - np.float32(0.2)) <= np.float32(0.5))
    for threads in (1, 2, 2, 3):
        out = np.full(len(pts), -1, np.int64)
        n = k.near_plane(threads, pts, axis, np.float32(0.2), np.float32(0.5), out)
        assert n == want.size
        np.testing.assert_array_equal(out[:n], want)
