"""The ``vibalign energy`` command."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from typer.testing import CliRunner

from vibalign.cli import app
from vibalign.energy import bandpass_energy

runner = CliRunner()
FS = 30.0


def _sample(path, *, t=120, amp=4.0, shape=(12, 16)):
    n = np.arange(t) / FS
    x = 100 + amp * np.sin(2 * np.pi * 2.0 * n)[:, None, None] * np.ones((1, *shape))
    x[:, :, : shape[1] // 2] = 100.0  # left half still
    np.save(path, x)
    return x


def _run(*args):
    result = runner.invoke(app, ["energy", *map(str, args)])
    return result


def test_json_output_exact_schema(tmp_path):
    x = _sample(tmp_path / "s.npy")
    r = _run(tmp_path / "s.npy", "--fps", FS, "--json")
    assert r.exit_code == 0, r.stderr
    obj = json.loads(r.stdout)
    assert list(obj) == [
        "metric",
        "fs",
        "frames",
        "band",
        "windows",
        "method",
        "f_vib_hz",
        "stderr",
    ]
    assert obj["method"] == "paper" and obj["f_vib_hz"] == pytest.approx(2.0, abs=1e-3)
    assert obj["frames"] == 120 and obj["fs"] == FS and obj["band"] == [1.5, 2.5]
    assert obj["windows"] == []
    assert obj["metric"] == pytest.approx(float(bandpass_energy(x, fs=FS).mean()), rel=1e-12)
    assert obj["metric"] == pytest.approx(0.5 * 120 * 4.0**2 / 2, rel=1e-9)  # half the pixels


def test_windows_and_hop(tmp_path):
    x = _sample(tmp_path / "s.npy")
    r = _run(tmp_path / "s.npy", "--fps", FS, "--window", 60, "--hop", 15, "--json")
    assert r.exit_code == 0, r.stderr
    wins = json.loads(r.stdout)["windows"]
    assert [w["start"] for w in wins] == [0, 15, 30, 45, 60]
    for w in wins:
        ref = bandpass_energy(x[w["start"] : w["start"] + 60], fs=FS).mean()
        assert w["metric"] == pytest.approx(float(ref), rel=1e-12)
    r = _run(tmp_path / "s.npy", "--fps", FS, "--window", 50, "--json")
    assert [w["start"] for w in json.loads(r.stdout)["windows"]] == [0, 50]


def test_band_roi_and_human_summary(tmp_path):
    _sample(tmp_path / "s.npy")
    r = _run(tmp_path / "s.npy", "--fps", FS, "--roi", 8, 0, 8, 12, "--band", 1, 3, "--json")
    obj = json.loads(r.stdout)
    assert obj["band"] == [1.0, 3.0]
    assert obj["metric"] == pytest.approx(120 * 16 / 2, rel=1e-9)  # only the moving half
    r = _run(tmp_path / "s.npy", "--fps", FS, "--window", 60)
    assert r.exit_code == 0
    assert "E_avg" in r.stdout and "120 frames of 12x16 at 30 Hz" in r.stdout
    assert "windows of 60 frames" in r.stdout


def test_pictures_written(tmp_path):
    pytest.importorskip("av")
    _sample(tmp_path / "s.npy")
    png, mp4 = tmp_path / "h.png", tmp_path / "v.mp4"
    r = _run(tmp_path / "s.npy", "--fps", FS, "--heatmap", png, "--video", mp4, "--json")
    assert r.exit_code == 0, r.stderr
    json.loads(r.stdout)  # still exactly one JSON object
    from PIL import Image

    assert np.asarray(Image.open(png)).shape == (12, 16, 3)
    import av

    with av.open(str(mp4)) as c:
        n = sum(1 for _ in c.decode(video=0))
    assert n == 120 - 60 + 1  # one picture per frame once the 2 s window is full
    r = _run(tmp_path / "s.npy", "--fps", FS, "--heatmap", png, "--overlay")
    assert r.exit_code == 0 and png.exists()


def test_jitter_warning(tmp_path):
    t = np.arange(90) / FS
    t[40:] += 0.02  # one interval 60 % too long
    x = 100 + np.sin(2 * np.pi * 2 * t)[:, None, None] * np.ones((1, 4, 4))
    np.savez(tmp_path / "j.npz", frames=x, fs=FS, timestamps=t)
    r = _run(tmp_path / "j.npz", "--json")
    assert r.exit_code == 0
    assert "jitter" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    json.loads(r.stdout)
    np.savez(tmp_path / "k.npz", frames=x, fs=FS, timestamps=np.arange(90) / FS)
    assert "jitter" not in _run(tmp_path / "k.npz", "--json").stderr


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (["--fps", "4"], "Nyquist"),
        (["--fps", "30", "--band", "2.5", "1.5"], "increasing"),
        (["--fps", "30", "--roi", "0", "0", "99", "4"], "does not fit"),
        (["--fps", "30", "--window", "500"], "longer than the input"),
        (["--fps", "30", "--window", "5"], "at least 13 frames"),
        (["--fps", "30", "--hop", "5"], "--hop needs --window"),
        (["--fps", "30", "--heatmap", "/nonexistent/dir/h.png"], "does not exist"),
        ([], "give fps"),
    ],
)
def test_user_errors_one_line_exit_2(tmp_path, extra, match):
    _sample(tmp_path / "s.npy")
    r = _run(tmp_path / "s.npy", *extra)
    assert r.exit_code == 2
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vibalign: error:")
    assert match in lines[0]


def test_missing_and_corrupt_input(tmp_path):
    r = _run(tmp_path / "nope.mp4")
    assert r.exit_code == 2 and "no such file" in r.stderr
    (tmp_path / "bad.mp4").write_bytes(b"junk")
    r = _run(tmp_path / "bad.mp4")
    assert r.exit_code == 2 and "bad.mp4" in r.stderr
    r = _run()
    assert r.exit_code == 2 and "missing INPUT" in r.stderr


def test_live_is_guarded(tmp_path, monkeypatch):
    import vibalign.cli

    monkeypatch.setitem(sys.modules, "vibalign.cli._live", None)  # as if not installed
    monkeypatch.delattr(vibalign.cli, "_live", raising=False)
    r = _run("--live", "0")
    assert r.exit_code == 2 and "--live needs" in r.stderr
    _sample(tmp_path / "s.npy")
    r = _run(tmp_path / "s.npy", "--live", "0")
    assert r.exit_code == 2 and "not both" in r.stderr


def test_live_dispatch(monkeypatch):
    import types

    calls = {}
    fake = types.ModuleType("vibalign.cli._live")
    fake.live_energy = lambda device, **kw: calls.update(device=device, **kw)
    monkeypatch.setitem(sys.modules, "vibalign.cli._live", fake)
    import vibalign.cli

    monkeypatch.setattr(vibalign.cli, "_live", fake, raising=False)
    r = _run("--live", "2", "--window", "30", "--fps", "25", "--json")
    assert r.exit_code == 0, r.stderr
    assert calls["device"] == 2 and calls["window"] == 30 and calls["hop"] is None
    assert calls["fps"] == 25.0 and calls["json_output"] is True and calls["band"] == (1.5, 2.5)


def test_installed_entry_point(tmp_path):
    _sample(tmp_path / "s.npy", t=60)
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "from vibalign.cli import main; main()",
            "energy",
            str(tmp_path / "s.npy"),
            "--fps",
            "30",
            "--json",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["frames"] == 60
    bad = subprocess.run(
        [
            sys.executable,
            "-c",
            "from vibalign.cli import main; main()",
            "energy",
            str(tmp_path / "s.npy"),
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def _offbin(path, *, f=2.1, t=60, shape=(10, 12)):
    rng = np.random.default_rng(4)
    n = np.arange(t) / FS
    g = rng.normal(size=shape)
    x = 100 + 5 * g[None] * np.sin(2 * np.pi * f * n + 0.2)[:, None, None]
    np.savez(path, frames=x, fs=FS, timestamps=n)
    return n


def test_metric_tracked_and_lockin(tmp_path):
    _offbin(tmp_path / "o.npz")
    paper = json.loads(_run(tmp_path / "o.npz", "--json").stdout)
    r = _run(tmp_path / "o.npz", "--metric", "tracked", "--json", "--window", "60")
    assert r.exit_code == 0, r.stderr
    tracked = json.loads(r.stdout)
    assert tracked["method"] == "tracked" and tracked["f_vib_hz"] == pytest.approx(2.1, abs=1e-3)
    assert tracked["metric"] > paper["metric"] and tracked["stderr"] >= 0
    assert tracked["windows"][0]["f_vib_hz"] == pytest.approx(2.1, abs=1e-3)
    tr = np.arange(-0.5, 2.5, 0.01)
    np.savetxt(
        tmp_path / "ref.csv",
        np.column_stack([tr, 10 * np.sin(2 * np.pi * 2.1 * tr + 0.2)]),
        delimiter=",",
        header="t,angle_deg",
        comments="",
    )
    r = _run(
        tmp_path / "o.npz", "--metric", "lockin", "--reference", tmp_path / "ref.csv", "--json"
    )
    assert r.exit_code == 0, r.stderr
    lock = json.loads(r.stdout)
    assert lock["method"] == "lockin" and lock["metric"] == pytest.approx(
        tracked["metric"], rel=1e-3
    )


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--metric", "lockin"], "needs --reference"),
        (["--metric", "fft"], "--metric must be one of"),
        (["--metric", "tracked", "--reference", "REF"], "takes no"),
        (["--metric", "lockin", "--reference", "SHORT"], "reference covers"),
        (["--metric", "lockin", "--reference", "FAST"], "outside the band"),
        (["--metric", "lockin", "--reference", "BACK"], "not monotonic"),
    ],
)
def test_metric_bad_input_one_line(tmp_path, args, match):
    _offbin(tmp_path / "o.npz")
    tr = np.arange(-0.5, 2.5, 0.01)
    refs = {
        "REF": (tr, np.sin(2 * np.pi * 2.1 * tr)),
        "SHORT": (tr[:100], np.sin(2 * np.pi * 2.1 * tr[:100])),
        "FAST": (tr, np.sin(2 * np.pi * 4.0 * tr)),
        "BACK": (tr[::-1], np.sin(2 * np.pi * 2.1 * tr)),
    }
    argv = []
    for a in args:
        if a in refs:
            np.savetxt(tmp_path / f"{a}.csv", np.column_stack(refs[a]), delimiter=",")
            a = tmp_path / f"{a}.csv"
        argv.append(a)
    r = _run(tmp_path / "o.npz", *argv)
    assert r.exit_code == 2
    assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_lossy_codec_warns(tmp_path):
    av = pytest.importorskip("av")
    rng = np.random.default_rng(0)
    for codec, lossy in (("mpeg4", True), ("ffv1", False)):
        path = tmp_path / f"v_{codec}.mkv"
        with av.open(str(path), "w") as c:
            s = c.add_stream(codec, rate=30)
            s.width, s.height = 32, 32
            s.pix_fmt = "yuv420p"
            for _ in range(40):
                img = rng.integers(0, 255, (32, 32, 3), dtype=np.uint8)
                for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                    c.mux(p)
            for p in s.encode():
                c.mux(p)
        r = _run(path, "--json")
        assert r.exit_code == 0, r.stderr
        assert ("lossy codec" in r.stderr) is lossy
        if lossy:
            assert len(r.stderr.strip().splitlines()) == 1 and "FFV1" in r.stderr


def test_device_cuda_without_cupy_exits_2_with_one_line(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "cupy", None)  # as if CuPy were not installed
    _sample(tmp_path / "s.npy")
    r = _run(tmp_path / "s.npy", "--fps", FS, "--device", "cuda")
    assert r.exit_code == 2
    assert "CuPy is not installed" in r.stderr and "Traceback" not in r.stderr
    r = _run(tmp_path / "s.npy", "--fps", FS, "--device", "tpu")
    assert r.exit_code == 2 and "device: expected one of cpu, cuda" in r.stderr
    r = _run(tmp_path / "s.npy", "--fps", FS, "--device", "cpu", "--json")
    assert r.exit_code == 0 and json.loads(r.stdout)["metric"] > 0


def test_motion_option_reaches_the_energy_and_bad_combinations_fail(tmp_path):
    _offbin(tmp_path / "o.npz")
    from vibalign.energy import vibration_energy

    r = _run(tmp_path / "o.npz", "--metric", "tracked", "--motion", "rigid", "--json")
    assert r.exit_code == 0, r.stderr
    rigid = json.loads(r.stdout)
    d = np.load(tmp_path / "o.npz")
    api = vibration_energy(d["frames"], fs=FS, method="tracked", motion="rigid",
                           timestamps=d["timestamps"])  # fmt: skip
    assert rigid["metric"] == pytest.approx(api.energy, rel=1e-9)
    for args, match in (
        (["--motion", "rigid"], "motion needs metric"),
        (["--metric", "tracked", "--motion", "displacement"], "needs metric='lockin'"),
        (["--metric", "tracked", "--normalise-amplitude"], "normalise needs"),
    ):
        r = _run(tmp_path / "o.npz", *args)
        assert r.exit_code == 2
        assert match in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
