"""The simulator's GPU render path (sim/_device.py), run with numpy as the array module.

No GPU is needed: the device code takes its array module from its arguments, so with
numpy in CuPy's place it must give the CPU path's images (the same operations in the
same order; only the complex scattered addition is done as float32 pairs, as on CuPy).
"""

from __future__ import annotations

import importlib.util

import numpy as np
import pytest
from typer.testing import CliRunner

from vibalign import ProbeMove
from vibalign._errors import ConfigError
from vibalign.cli import app
from vibalign.sim import SimWorld, _device, _world
from vibalign.sim._device import scatter_add


def _frames(monkeypatch, *, device: bool, moves=1):
    monkeypatch.setenv("VIBALIGN_SIM_KERNELS", "numpy")
    calls = []
    if device:  # the GPU path with numpy standing in for CuPy
        monkeypatch.setattr(_world, "sim_array_module", lambda: np)
        monkeypatch.setattr(_world, "scatter_add", lambda *a: calls.append(1) or scatter_add(*a))
    w = SimWorld.create(seed=3, preset="small")
    assert (w._xp is np) is device
    w.misalign(offset_mm=0.8, rotation_deg=2.0)
    out = [w.source.acquire(20).frames]
    for _ in range(moves):
        w.robot.move(ProbeMove.along("rotation", -1.0))
        out.append(w.source.acquire(20).frames)
    assert bool(calls) is device  # the device path splats through its own scatter
    return np.stack(out), w


def test_device_path_with_numpy_gives_the_cpu_images(monkeypatch):
    cpu, w_cpu = _frames(monkeypatch, device=False)
    monkeypatch.undo()
    dev, w_dev = _frames(monkeypatch, device=True)
    assert cpu.shape == dev.shape and cpu.dtype == dev.dtype
    np.testing.assert_array_equal(dev, cpu)
    # and the IQ images of one render, at several angles, on the device path's splat
    phis = np.linspace(-0.15, 0.15, 7)
    pose = w_dev.pose
    iq_dev = w_dev._render(pose.rotation, pose.position_mm, phis)
    iq_cpu = w_cpu._render(pose.rotation, pose.position_mm, phis)
    np.testing.assert_array_equal(iq_dev, iq_cpu)
    assert float(np.abs(iq_cpu).max()) > 0


def test_device_path_after_the_compiled_set_up(monkeypatch):
    """With the numba kernels installed the slab set-up is compiled (its point data
    packed as float32 rows) and the GPU splat takes its complex weights from there: the
    frames are the CPU path's within float32 rounding."""
    pytest.importorskip("numba")
    cpu, _ = _frames(monkeypatch, device=False)
    monkeypatch.undo()
    monkeypatch.setattr(_world, "sim_array_module", lambda: np)
    monkeypatch.setenv("VIBALIGN_SIM_KERNELS", "numba")
    w = SimWorld.create(seed=3, preset="small")
    assert w._kernels is not None and w._xp is np
    w.misalign(offset_mm=0.8, rotation_deg=2.0)
    out = [w.source.acquire(20).frames]
    w.robot.move(ProbeMove.along("rotation", -1.0))
    out.append(w.source.acquire(20).frames)
    diff = np.abs(np.stack(out).astype(int) - cpu.astype(int))
    assert diff.max() <= 1 and np.mean(diff > 0) < 1e-3


def test_scatter_add_sums_repeated_indices_like_add_at():
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 50, 2000)
    vals = (rng.normal(size=2000) + 1j * rng.normal(size=2000)).astype(np.complex64)
    want = np.zeros(50, np.complex64)
    np.add.at(want, idx, vals)
    got = np.zeros(50, np.complex64)
    scatter_add(got, idx, vals)
    np.testing.assert_array_equal(got, want)


def test_unknown_device_is_one_config_error(monkeypatch):
    monkeypatch.setenv(_device.ENV_VAR, "tpu")
    with pytest.raises(ConfigError, match="VIBALIGN_SIM_DEVICE: device: expected one of cpu, cuda"):
        SimWorld.create(seed=0, preset="small")


@pytest.mark.skipif(importlib.util.find_spec("cupy") is not None, reason="CuPy is installed")
def test_cuda_without_cupy_names_the_install(monkeypatch):
    monkeypatch.setenv(_device.ENV_VAR, "cuda")
    with pytest.raises(ConfigError, match="pip install cupy-cuda12x") as err:
        SimWorld.create(seed=0, preset="small")
    assert "\n" not in str(err.value)


def test_cli_sim_device_is_checked_in_one_line(monkeypatch):
    monkeypatch.delenv(_device.ENV_VAR, raising=False)
    res = CliRunner().invoke(app, ["sweep", "--seeds", "1", "--sim-device", "tpu"])
    assert res.exit_code == 2
    assert "--sim-device: use cpu or cuda, got 'tpu'" in res.output
    assert "Traceback" not in res.output
