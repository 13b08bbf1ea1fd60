"""``vibalign simulate`` and ``vibalign sweep`` (small preset, few frames)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from vibalign.cli import app
from vibalign.io import read_frames
from vibalign.sim import attenuation_sweep, simulate_sequence, write_sequence

runner = CliRunner()


@pytest.mark.parametrize("suffix", [".npz", ".h5"])
def test_simulate_writes_a_readable_sequence_with_metadata(tmp_path, suffix):
    out = tmp_path / f"seq{suffix}"
    res = runner.invoke(
        app,
        [
            "simulate",
            "--offset-mm",
            "1.5",
            "--rotation-deg",
            "2",
            "--frames",
            "12",
            "--seed",
            "3",
            "--preset",
            "small",
            "--out",
            str(out),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)
    assert info["truth"]["offset_mm"] == pytest.approx(1.5)
    assert info["truth"]["rotation_deg"] == pytest.approx(2.0)
    batch = read_frames(out)
    assert batch.frames.shape == (12, 96, 96)
    assert batch.fs == pytest.approx(30.0)
    if suffix == ".npz":
        meta = json.loads(str(np.load(out)["meta"]))
    else:
        import h5py

        with h5py.File(out) as f:
            meta = json.loads(f.attrs["meta"])
    assert meta["seed"] == 3 and meta["scene"]["needle_gauge_mm"] == pytest.approx(1.27)
    assert meta["imaging"]["f0_mhz"] == pytest.approx(6.7)


def test_simulate_rejects_bad_output_with_one_line(tmp_path):
    res = runner.invoke(app, ["simulate", "--out", str(tmp_path / "x.avi")])
    assert res.exit_code == 2
    assert "unknown format" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = runner.invoke(app, ["simulate", "--out", str(tmp_path / "no" / "x.npz")])
    assert res.exit_code == 2 and "does not exist" in res.stderr


def test_sweep_json_and_figures(tmp_path):
    res = runner.invoke(
        app,
        [
            "sweep",
            "--axis",
            "translation",
            "--from",
            "0",
            "--to",
            "3",
            "--step",
            "3",
            "--seeds",
            "1",
            "--frames",
            "30",
            "--preset",
            "small",
            "--out-dir",
            str(tmp_path),
            "--json",
        ],
    )
    assert res.exit_code == 0, res.output
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1
    obj = json.loads(lines[0])
    assert set(obj) == {"axis", "offsets", "metric_mean", "metric_std", "normalized"}
    assert obj["offsets"] == [0.0, 3.0]
    assert obj["normalized"][0] == pytest.approx(1.0)
    assert obj["normalized"][1] < 0.6
    assert (tmp_path / "sweep-translation.png").stat().st_size > 1000
    assert (tmp_path / "montage-translation.png").stat().st_size > 1000
    assert str(tmp_path / "sweep-translation.png") in res.stderr


def test_sweep_rejects_bad_ranges():
    res = runner.invoke(app, ["sweep", "--from", "3", "--to", "1"])
    assert res.exit_code == 2 and "--to" in res.stderr
    res = runner.invoke(app, ["sweep", "--axis", "tilt"])
    assert res.exit_code == 2 and "--axis" in res.stderr


def test_library_sweep_and_sequence_roundtrip(tmp_path):
    result = attenuation_sweep(
        axis="rotation", offsets=[0.0, 10.0], seeds=[0], frames=30, preset="small"
    )
    assert result.metric.shape == (1, 2)
    assert result.cnr.shape == (1, 2)
    assert len(result.examples) == 2
    batch = simulate_sequence(offset_mm=0.0, frames=6, preset="small", seed=1)
    path = write_sequence(batch, tmp_path / "s.npz")
    np.testing.assert_array_equal(read_frames(path).frames, batch.frames)


def test_sim_kernels_option_selects_the_kernels_and_rejects_bad_names(monkeypatch, tmp_path):
    from vibalign.sim._kernels import ENV_VAR

    monkeypatch.setenv(ENV_VAR, "numpy")  # recorded, so the test's own setting is undone
    monkeypatch.delenv(ENV_VAR)
    for command in (["sweep"], ["study", "--param", "kp=2"], ["benchmark", "paper"]):
        res = runner.invoke(app, [*command, "--sim-kernels", "fortran"])
        assert res.exit_code == 2, res.output
        assert "--sim-kernels: use numpy, numba or auto" in res.stderr
        assert len(res.stderr.strip().splitlines()) == 1
        assert ENV_VAR not in __import__("os").environ
    args = ["sweep", "--from", "0", "--to", "0", "--step", "1", "--seeds", "1", "--frames", "30"]
    res = runner.invoke(
        app, [*args, "--preset", "small", "--out-dir", str(tmp_path), "--sim-kernels", "numpy"]
    )
    assert res.exit_code == 0, res.output
    assert __import__("os").environ[ENV_VAR] == "numpy"


def test_sim_kernels_numba_without_numba_names_the_extra(monkeypatch):
    from vibalign.sim import _kernels

    monkeypatch.delenv(_kernels.ENV_VAR, raising=False)

    def numba_missing():
        raise ImportError("No module named 'numba'")

    monkeypatch.setattr(_kernels, "_compiled", numba_missing)
    res = runner.invoke(app, ["sweep", "--sim-kernels", "numba"])
    assert res.exit_code == 2, res.output
    assert "vibalign[fast]" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    assert _kernels.ENV_VAR not in __import__("os").environ
