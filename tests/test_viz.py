"""Heatmap pictures, overlays, figures and side-by-side videos."""

from __future__ import annotations

import matplotlib
import numpy as np
import pytest

from vibalign import InputError
from vibalign.viz import (
    SideBySideVideoWriter,
    compose_side_by_side,
    heatmap_levels,
    overlay_heatmap,
    plot_heatmap,
    render_heatmap,
    save_png,
    write_side_by_side_video,
)


def _heat(h=20, w=30):
    yy, xx = np.mgrid[:h, :w]
    return np.exp(-((yy - h / 2) ** 2 + (xx - w / 3) ** 2) / 20.0)


def test_levels_drop_small_values_and_normalise():
    heat = _heat()
    levels, kept = heatmap_levels(heat, quantile=0.9)
    assert kept.mean() == pytest.approx(0.1, abs=0.01)
    assert np.all(levels[~kept] == 0) and levels.max() == pytest.approx(1.0)
    assert np.all((levels >= 0) & (levels <= 1))
    # monotone: larger energy never gets a lower level
    order = np.argsort(heat, axis=None)
    assert np.all(np.diff(levels.ravel()[order]) >= -1e-12)
    all_levels, all_kept = heatmap_levels(heat, quantile=0.0)
    assert all_kept.all() and all_levels.min() == 0.0 and all_levels.max() == 1.0


def test_render_heatmap_colours():
    heat = _heat()
    rgb = render_heatmap(heat, quantile=0.5, cmap="viridis")
    assert rgb.shape == (20, 30, 3) and rgb.dtype == np.uint8
    low = np.array(matplotlib.colormaps["viridis"](0.0, bytes=True)[:3])
    top = np.array(matplotlib.colormaps["viridis"](1.0, bytes=True)[:3])
    np.testing.assert_array_equal(rgb[0, 0], low)  # dropped corner
    np.testing.assert_array_equal(rgb[np.unravel_index(heat.argmax(), heat.shape)], top)
    flat = render_heatmap(np.zeros((4, 5)))
    assert flat.shape == (4, 5, 3) and len(np.unique(flat.reshape(-1, 3), axis=0)) == 1


def test_overlay_leaves_dropped_pixels_untouched():
    frame = np.full((20, 30), 77, np.uint8)
    out = overlay_heatmap(frame, _heat(), alpha=0.5, quantile=0.9)
    assert out.shape == (20, 30, 3) and out.dtype == np.uint8
    assert np.all(out[0, 0] == 77)
    peak = np.unravel_index(_heat().argmax(), (20, 30))
    assert np.any(out[peak] != 77)
    np.testing.assert_array_equal(
        overlay_heatmap(frame, _heat(), alpha=0.0), np.stack([frame] * 3, -1)
    )
    float_frame = np.linspace(0, 1, 600).reshape(20, 30)
    assert overlay_heatmap(float_frame, _heat()).dtype == np.uint8


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"alpha": 1.5}, "alpha"), ({"quantile": 2.0}, "quantile"), ({"cmap": "nope"}, "colour map")],
)
def test_overlay_bad_arguments(kwargs, match):
    with pytest.raises(InputError, match=match):
        overlay_heatmap(np.zeros((20, 30)), _heat(), **kwargs)


def test_bad_heatmaps():
    with pytest.raises(InputError, match="non-finite"):
        render_heatmap(np.array([[1.0, np.nan]]))
    with pytest.raises(InputError, match=r"\(H, W\)"):
        render_heatmap(np.zeros(3))
    with pytest.raises(InputError, match="differ"):
        overlay_heatmap(np.zeros((5, 5)), _heat())


def test_save_png_roundtrip(tmp_path):
    from PIL import Image

    rgb = render_heatmap(_heat())
    p = save_png(tmp_path / "h.png", rgb)
    np.testing.assert_array_equal(np.asarray(Image.open(p)), rgb)
    with pytest.raises(InputError, match="does not exist"):
        save_png(tmp_path / "no" / "h.png", rgb)
    with pytest.raises(InputError, match="uint8"):
        save_png(tmp_path / "f.png", rgb.astype(float))


def test_plot_heatmap_returns_fig_ax_with_colorbar():
    import matplotlib.pyplot as plt

    fig, ax = plot_heatmap(_heat(), frame=np.zeros((20, 30)), title="t")
    assert len(fig.axes) == 2  # image + colour bar
    assert ax.get_title() == "t"
    plt.close(fig)
    fig2, ax2 = plt.subplots()
    f, a = plot_heatmap(_heat(), ax=ax2, colorbar=False)
    assert f is fig2 and a is ax2 and len(fig2.axes) == 1
    plt.close(fig2)


def test_compose_side_by_side_prints_metric():
    frame = np.zeros((40, 50), np.uint8)
    heat = np.zeros((40, 50))
    plain = compose_side_by_side(frame, heat)
    labelled = compose_side_by_side(frame, heat, metric=12.5)
    assert plain.shape == labelled.shape == (40, 100, 3)
    assert np.any(labelled[:15, :50] != plain[:15, :50])  # text drawn top-left
    np.testing.assert_array_equal(labelled[20:, 50:], plain[20:, 50:])


def _read_video(path):
    av = pytest.importorskip("av")
    with av.open(str(path)) as c:
        return np.stack([f.to_ndarray(format="rgb24") for f in c.decode(video=0)])


@pytest.mark.parametrize("backend", ["pyav", "opencv"])
def test_side_by_side_video(tmp_path, backend):
    pytest.importorskip("av" if backend == "pyav" else "cv2")
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (6, 21, 33), dtype=np.uint8)  # odd sizes get padded
    heats = np.stack([_heat(21, 33) * (t + 1) for t in range(6)])
    p = tmp_path / "v.mp4"
    with SideBySideVideoWriter(p, fs=10, backend=backend) as video:
        for f, h in zip(frames, heats, strict=True):
            video.write(f, h)
    assert video.count == 6
    got = _read_video(p)
    assert got.shape == (6, 22, 66, 3)


def test_write_side_by_side_video_callable_and_array(tmp_path):
    pytest.importorskip("av")
    frames = np.zeros((5, 16, 16), np.uint8)
    heats = np.stack([_heat(16, 16)] * 5)
    p = write_side_by_side_video(tmp_path / "a.mp4", frames, heats, fs=5, metrics=[1, 2, 3, 4, 5])
    assert _read_video(p).shape[0] == 5

    def heat_of(t, frame):
        return None if t < 2 else (heats[t], float(t))

    q = write_side_by_side_video(tmp_path / "b.mp4", frames, heat_of, fs=5)
    assert _read_video(q).shape[0] == 3
    with pytest.raises(InputError, match="must match"):
        write_side_by_side_video(tmp_path / "c.mp4", frames, heats[:2], fs=5)
    with pytest.raises(InputError, match="does not exist"):
        write_side_by_side_video(tmp_path / "x" / "c.mp4", frames, heats, fs=5)
