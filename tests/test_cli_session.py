"""vibalign record / replay / inspect / roi, and the live energy loop."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from _session_helpers import restored_session
from typer.testing import CliRunner

from vibalign.cli import app
from vibalign.control import replay_session
from vibalign.session import Session, open_session

cv2 = pytest.importorskip("cv2")
runner = CliRunner()


def _run(*args):
    return runner.invoke(app, [str(a) for a in args])


def _video(path, n=90, fs=30.0, size=(80, 60)):
    w, h = size
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fs, (w, h))
    tt = np.arange(n) / fs
    rng = np.random.default_rng(0)
    base = rng.uniform(40, 200, size=(h, w))
    for t in tt:
        img = base.copy()
        img[20:40, 20:60] += 40 * np.sin(2 * np.pi * 2.0 * t)  # the vibrating needle
        img = np.clip(img, 0, 255).astype(np.uint8)
        vw.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    vw.release()
    return path


@pytest.fixture(scope="module")
def restored(tmp_path_factory):
    p = tmp_path_factory.mktemp("cli") / "restored.h5"
    restored_session(p)
    return p


def test_record_sim_then_inspect_and_replay(tmp_path):
    out = tmp_path / "sim.h5"
    r = _run(
        "record",
        "--source",
        "sim",
        "--preset",
        "small",
        "--out",
        out,
        "--count",
        "3",
        "--window",
        "30",
        "--notes",
        "phantom 2",
        "--json",
    )
    assert r.exit_code == 0, r.output
    rec = json.loads(r.stdout.strip().splitlines()[-1])
    assert rec["acquisitions"] == 3 and rec["status"] == "ok"
    r = _run("inspect", out, "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert info["acquisitions"] == 3 and info["frames"] == 90 and info["complete"] is True
    assert info["notes"] == "phantom 2"
    r = _run("replay", out)
    assert r.exit_code == 0 and "reproduced bit for bit" in r.stdout


def test_record_from_video_with_roi_until_it_ends(tmp_path):
    vid = _video(tmp_path / "screen.avi")
    out = tmp_path / "v.h5"
    r = _run("record", "--source", vid, "--out", out, "--window", "30", "--roi", 10, 10, 60, 40)
    assert r.exit_code == 0, r.output
    s = Session.load(out)
    assert len(s) == 3 and s.status == "ok" and "source ended" in s.message
    assert s.acquisitions[0].frames.frames.shape == (30, 40, 60)
    assert s.acquisitions[0].frames.meta["roi"] == [10, 10, 60, 40]


def test_record_refuses_existing_output(tmp_path):
    out = tmp_path / "x.h5"
    out.write_bytes(b"")
    r = _run("record", "--source", "sim", "--out", out, "--count", "1")
    assert r.exit_code == 2
    assert "already exists" in r.stderr and "--overwrite" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_replay_json_and_exit_codes(restored, tmp_path):
    r = _run("replay", restored, "--json")
    assert r.exit_code == 0, r.output
    rep = json.loads(r.stdout)
    assert rep["energies_match"] and rep["decisions_match"] and rep["ok"]
    bad = tmp_path / "bad.h5"
    bad.write_bytes(restored.read_bytes())
    with h5py.File(bad, "r+") as f:
        f["acquisitions/energy"][1] += 1.0
    r = _run("replay", bad)
    assert r.exit_code == 1 and "#1: recorded" in r.stdout


def test_replay_with_other_config(restored, tmp_path):
    from vibalign.control import RestoreConfig

    cfg = RestoreConfig.from_dict(Session.load(restored, frames=False).config)
    toml = cfg.replace(probe_step=cfg.probe_step / 2).to_toml(tmp_path / "step.toml")
    r = _run("replay", restored, "--config", toml)
    assert r.exit_code == 0, r.output
    assert "under the given config" in r.stdout and " *" in r.stdout
    r = _run("replay", restored, "--config", tmp_path / "missing.toml")
    assert r.exit_code == 2


def test_inspect_plot_and_text(restored, tmp_path):
    png = tmp_path / "fig.png"
    r = _run("inspect", restored, "--plot", png)
    assert r.exit_code == 0, r.output
    assert png.stat().st_size > 1000
    assert "converged" in r.stdout and "probe_step" in r.stdout


def test_inspect_bad_files(tmp_path):
    (tmp_path / "t.h5").write_text("nope")
    r = _run("inspect", tmp_path / "t.h5")
    assert r.exit_code == 2 and "not a readable HDF5" in r.stderr
    r = _run("inspect", tmp_path / "missing.h5")
    assert r.exit_code == 2


def test_roi_snapshot(tmp_path):
    vid = _video(tmp_path / "screen.avi", n=5)
    snap = tmp_path / "snap.png"
    r = _run("roi", vid, "--roi", 10, 10, 60, 40, "--out", snap, "--json")
    assert r.exit_code == 0, r.output
    info = json.loads(r.stdout)
    assert (info["width"], info["height"]) == (80, 60) and info["roi"] == [10, 10, 60, 40]
    img = cv2.imread(str(snap))
    assert img.shape == (60, 80, 3)
    assert tuple(img[10, 30]) == (0, 255, 0)  # the ROI's top edge is drawn in green
    r = _run("roi", vid, "--roi", 50, 10, 60, 40, "--out", snap)
    assert r.exit_code == 2 and "outside the 80x60" in r.stderr


def test_live_energy_on_a_video_through_the_capture_path(tmp_path, capsys):
    from vibalign.cli._live import live_energy
    from vibalign.energy import bandpass_energy, energy_metric

    vid = _video(tmp_path / "live.avi", n=90)
    out = tmp_path / "heat.mp4"
    summary = live_energy(
        vid, window=60, hop=15, roi=(10, 10, 60, 40), video=out, json_output=True, display=False
    )
    printed = json.loads(capsys.readouterr().out)
    assert printed["frames"] == 90 and printed["status"] == "source_ended"
    assert [m["frame"] for m in summary["metrics"]] == [60, 75, 90]
    assert out.stat().st_size > 0
    # the last metric is the energy of the last 60 frames as read by the capture path
    from vibalign.hardware.capture import CaptureFrameSource

    with CaptureFrameSource(vid, roi=(10, 10, 60, 40)) as src:
        frames = src.acquire(90).frames[30:]
    expect = energy_metric(bandpass_energy(frames, fs=30.0))
    assert summary["last"] == pytest.approx(expect, rel=1e-9)


def test_energy_live_command(tmp_path):
    vid = _video(tmp_path / "live.avi", n=70)
    r = _run("energy", "--live", vid, "--window", "60", "--json")
    assert r.exit_code == 0, r.output
    assert json.loads(r.stdout)["frames"] == 70


def test_sigkill_during_cli_recording_of_the_simulator(tmp_path):
    out = tmp_path / "killed.h5"
    exe = Path(sys.executable).with_name("vibalign")
    cmd = [
        str(exe),
        "record",
        "--source",
        "sim",
        "--preset",
        "small",
        "--out",
        str(out),
        "--duration",
        "600",
        "--window",
        "30",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    n = 0
    deadline = time.monotonic() + 90
    try:
        while n < 3 and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
            if out.exists():
                with open_session(out) as sf:  # read while the recorder writes (SWMR)
                    n = sf.n_acquisitions
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        err = proc.stderr.read()
        proc.stderr.close()
    assert proc.returncode == -signal.SIGKILL, err
    assert n >= 3, "the recorder did not get going"
    with open_session(out) as sf:
        assert not sf.complete and sf.status == "running"
        assert sf.n_acquisitions >= n
        assert sf.n_frames == 30 * sf.n_acquisitions
    r = _run("inspect", out, "--json")
    assert json.loads(r.stdout)["complete"] is False
    rep = replay_session(out)
    assert rep.energies_match is True  # every completed position is intact


@pytest.mark.parametrize("metric", ["tracked", "lockin", "tapered"])
def test_live_energy_tracked_lockin_and_tapered_on_the_simulator(metric):
    from vibalign import vibration_energy
    from vibalign.cli._live import live_energy
    from vibalign.sim import SimWorld

    world = SimWorld.create(seed=4, preset="small")
    start = world.clock
    summary = live_energy(
        None,
        window=60,
        hop=20,
        source=world.source,
        vibrator=world.vibrator,
        metric=metric,
        max_frames=100,
        display=False,
    )
    assert [m["frame"] for m in summary["metrics"]] == [60, 80, 100]
    # the same frames again (same seed, same calls) give the batch estimate of the last window
    again = SimWorld.create(seed=4, preset="small")
    batches = [again.source.acquire(1) for _ in range(100)]
    frames = np.concatenate([b.frames for b in batches[40:]])
    ts = np.concatenate([b.timestamps for b in batches[40:]])
    ref = again.vibrator.readback(start) if metric == "lockin" else None
    est = vibration_energy(frames, fs=30.0, timestamps=ts, method=metric, reference=ref)
    assert summary["last"] == pytest.approx(est.energy, rel=0.02)
    if metric == "tapered":  # streamed exactly, and the final value on the same frames
        assert summary["last"] == pytest.approx(est.energy, rel=1e-6)
        assert summary["metric"] == pytest.approx(est.energy, rel=1e-6)


def test_live_lockin_needs_a_vibrator():
    from vibalign import InputError
    from vibalign.cli._live import live_energy
    from vibalign.sim import SimWorld

    with pytest.raises(InputError, match="readback"):
        live_energy(None, source=SimWorld.create(preset="small").source, metric="lockin")
