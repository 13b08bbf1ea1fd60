"""vibalign restore / calibrate / demo / benchmark paper on the command line."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from vibalign.cli import app
from vibalign.control import RestoreConfig

runner = CliRunner()


def invoke(*args):
    return runner.invoke(app, list(args))


def test_restore_help_lists_the_options():
    res = invoke("restore", "--help")
    assert res.exit_code == 0
    for opt in ("--world", "--axis", "--config", "--record", "--offset-mm", "--rotation-deg"):
        assert opt in res.output


def test_bad_world_and_config_are_one_line_errors(tmp_path):
    res = invoke("restore", "--world", "moon")
    assert res.exit_code == 2
    assert "--world: expected sim, ur or ros" in res.output
    assert "Traceback" not in res.output
    bad = tmp_path / "bad.toml"
    bad.write_text("[restore]\nkp = -3\n")
    res = invoke("restore", "--config", str(bad))
    assert res.exit_code == 2 and "kp:" in res.output
    res = invoke("restore", "--world", "ur")
    assert res.exit_code == 2 and "--robot-host" in res.output
    res = invoke("restore", "--world", "ros")
    assert res.exit_code == 2 and "ROS 2" in res.output
    # a motion handling the metric cannot take: refused before any device opens
    res = invoke("restore", "--motion", "displacement")
    assert res.exit_code == 2 and "motion: needs metric" in res.output
    res = invoke("calibrate", "--metric", "tracked", "--normalise-amplitude")
    assert res.exit_code == 2 and "normalise_amplitude: needs metric 'lockin'" in res.output


@pytest.mark.slow
def test_calibrate_then_restore_on_small_sim(tmp_path):
    cfg_path = tmp_path / "cal.toml"
    res = invoke(
        "calibrate", "--preset", "small", "--offsets", "-2,-1,0,1,2", "--repeats", "2",
        "-o", str(cfg_path), "--follow-drift", "--json",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    summary = json.loads(res.stdout.strip().splitlines()[-1])
    assert summary["axis"] == "translation" and summary["e_max"] > 0
    cfg = RestoreConfig.from_toml(cfg_path)
    assert cfg.e_max == pytest.approx(summary["e_max"]) and cfg.width > 0
    # a still plane: the sweeps' drift is within its noise, and none is handed on
    assert abs(summary["fit"]["drift"]) < 3 * summary["fit"]["drift_sd"] < 0.01
    assert cfg.drift_mm_per_s == summary["drift_mm_per_s"] and abs(cfg.drift_mm_per_s) < 0.002
    res = invoke(
        "restore", "--preset", "small", "--config", str(cfg_path), "--offset-mm", "2.0",
        "--seed", "3", "--json",
    )  # fmt: skip
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert res.exit_code == 0, res.output
    assert out["status"] == "converged"
    assert abs(out["truth_after"]["offset_mm"]) < 1.0
    assert abs(out["truth_before"]["offset_mm"] - 2.0) < 1e-6


@pytest.mark.slow
def test_demo_quick_writes_the_report(tmp_path):
    out = tmp_path / "demo"
    res = invoke("demo", "--quick", "--out-dir", str(out))
    assert res.exit_code == 0, res.output
    assert "report:" in res.output
    assert "initial error" in res.output
    summary = json.loads((out / "summary.json").read_text())
    cases = {c["axis"]: c for c in summary["cases"]}
    assert set(cases) == {"translation", "rotation", "both"}
    assert cases["translation"]["initial_error"] == pytest.approx(3.0)
    assert cases["both"]["initial_error"] == pytest.approx(2.0)
    assert cases["both"]["initial_error_deg"] == pytest.approx(-8.0)
    assert abs(cases["translation"]["final_error"]) < 1.0
    for c in cases.values():
        assert (out / c["files"]["trace"]).stat().st_size > 0
        assert (out / c["files"]["snapshots"]).stat().st_size > 0
    assert (out / "report.md").read_text().startswith("# vibalign demo report (SIMULATION)")


def test_dry_run_is_for_the_ur_and_reaches_its_adapter(monkeypatch):
    res = invoke("restore", "--axis", "translation", "--dry-run")
    assert res.exit_code == 2 and "--dry-run applies to --world ur" in res.output

    import vibalign.hardware.ur as ur

    seen = {}

    def fake_connect(host, *, dry_run=False, **kw):
        seen.update(host=host, dry_run=dry_run)
        raise ur.RobotFaultError("no controller at this address (test)")

    monkeypatch.setattr(ur, "connect_ur", fake_connect)
    res = invoke(
        "restore", "--world", "ur", "--robot-host", "ur.invalid", "--capture", "0",
        "--vibrator", "tcp://127.0.0.1:1", "--dry-run",
    )  # fmt: skip
    assert seen == {"host": "ur.invalid", "dry_run": True}
    assert res.exit_code == 2 and "no controller at this address" in res.output


def test_region_option_restores_on_the_simulator_and_bad_values_are_one_line(tmp_path):
    res = invoke("restore", "--region", "tip")
    assert res.exit_code == 2 and "region:" in res.output and "Traceback" not in res.output
    cal = tmp_path / "cal.toml"
    res = invoke(
        "calibrate", "--preset", "small", "--offsets", "-2,-1,0,1,2", "--repeats", "2",
        "--region", "shaft", "-o", str(cal), "--json",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    cfg = RestoreConfig.from_toml(cal)
    assert cfg.region == "shaft" and cfg.pixel_mm > 0  # the simulator's pixel size
    res = invoke(
        "restore", "--preset", "small", "--config", str(cal), "--offset-mm", "1.5",
        "--seed", "3", "--json",
    )  # fmt: skip
    assert res.exit_code == 0, res.output
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert abs(out["truth_after"]["offset_mm"]) < 0.5
