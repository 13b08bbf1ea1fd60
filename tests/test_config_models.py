"""The settings models (pydantic): one-line field-named errors, strictness, round trips, schema."""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import pytest

from vibalign import ConfigError
from vibalign.control import RestoreConfig, SafetyLimits
from vibalign.sim import ImagingConfig, NuisanceConfig, SceneConfig
from vibalign.sim._config import RobotConfig

DOCS = Path(__file__).resolve().parents[1] / "docs"


@pytest.mark.parametrize(
    ("make", "start"),
    [
        (lambda: RestoreConfig(kp="4"), "kp: Input should be a valid number"),
        (lambda: RestoreConfig(normalize=1), "normalize: Input should be a valid boolean"),
        (lambda: RestoreConfig(window_frames=60.0), "window_frames: Input should be a valid int"),
        (lambda: RestoreConfig(roi=(0, 0, 4)), "roi: too few values"),
        (lambda: RestoreConfig(limits={"max_travel_mm": -1}), "limits.max_travel_mm: Input"),
        (lambda: RestoreConfig(limits={"max_jump": 1}), "limits.max_jump: unknown setting"),
        (lambda: RestoreConfig(min_step=2.5), "min_step: 2.5 is larger than max_step 2.0"),
        (lambda: SafetyLimits(max_step_deg=float("nan")), "limits.max_step_deg: Input should be"),
        (lambda: SceneConfig(tile_mm=30.0), "SceneConfig.tile_mm: Input should be less than"),
        (lambda: SceneConfig(needle_echo_rotates="yes"), "SceneConfig.needle_echo_rotates:"),
        (lambda: ImagingConfig(gain_db=80.0), "ImagingConfig.gain_db: use 0..dynamic_range_db"),
        (lambda: NuisanceConfig(breathing_hz=0.0), "NuisanceConfig.breathing_hz: Input"),
        (lambda: RobotConfig(pivot_mm=(0.0, 1.0)), "RobotConfig.pivot_mm: too few values"),
        (lambda: RestoreConfig.from_dict([1, 2]), "config: expected a table of settings"),
        (lambda: RestoreConfig.from_json("{oops"), "not valid JSON"),
    ],
)
def test_errors_are_one_configerror_line_starting_with_the_field(make, start):
    with pytest.raises(ConfigError) as info:
        make()
    msg = str(info.value)
    assert msg.startswith(start), msg
    assert "\n" not in msg and "pydantic" not in msg
    assert info.value.__cause__ is None  # no chained pydantic traceback either:
    assert info.value.__context__ is None or info.value.__suppress_context__


def test_range_errors_quote_the_allowed_range_and_unit():
    with pytest.raises(ConfigError, match=r"got 90\.0 \(allowed 5-85 degrees to the skin\)$"):
        SceneConfig(insertion_angle_deg=90.0)
    with pytest.raises(ConfigError, match=r"^ImagingConfig.fs: .* \(allowed 0.1-1000 Hz\)$"):
        ImagingConfig(fs=2000.0)


def test_values_are_typed_and_defaults_unchanged():
    cfg = RestoreConfig(axis="rotation", band=[1, 3], roi=[1, 2, 30, 40], limits={})
    assert cfg.band == (1.0, 3.0) and isinstance(cfg.band[0], float)
    assert cfg.roi == (1, 2, 30, 40) and cfg.limits == SafetyLimits()
    # the per-axis defaults fill what is left out
    assert (cfg.probe_step, cfg.kp, cfg.min_step, cfg.max_step, cfg.flank) == (
        2.5,
        10.0,
        0.25,
        5.0,
        10.0,
    )
    t = RestoreConfig()
    assert (t.probe_step, t.kp, t.min_step, t.max_step, t.flank) == (1.0, 4.0, 0.1, 2.0, 2.0)
    assert (t.window_frames, t.threshold, t.trim, t.strategy) == (60, 0.03, 0.0, "flank")
    assert SafetyLimits().to_dict() == {
        "max_step_mm": 2.0,
        "max_step_deg": 5.0,
        "max_travel_mm": 10.0,
        "max_travel_deg": 20.0,
    }
    assert ImagingConfig(shape=[96, 96], width_mm=20, depth_range_mm=[22, 38]).shape == (96, 96)


def test_models_are_frozen_and_replace_validates_again():
    cfg = RestoreConfig()
    with pytest.raises(dataclasses.FrozenInstanceError, match=r"replace\(kp=\.\.\.\)"):
        cfg.kp = 3.0  # type: ignore[misc]
    assert cfg.replace(kp=3.0).kp == 3.0 and cfg.kp == 4.0
    with pytest.raises(ConfigError, match=r"^kp:"):
        cfg.replace(kp=0.0)
    assert SceneConfig().replace(coupling=0.5).coupling == 0.5
    assert hash(cfg) == hash(RestoreConfig())


def test_toml_and_json_round_trips(tmp_path):
    cfg = RestoreConfig(
        axis="rotation",
        strategy="refine",
        roi=(2, 3, 40, 50),
        e_max=12.5,
        trim=0.01,
        limits=SafetyLimits(max_step_deg=4.0, max_travel_deg=15.0),
        max_step=4.0,
    )
    assert RestoreConfig.from_toml(cfg.to_toml(tmp_path / "c.toml", comment="a\nb")) == cfg
    text = cfg.to_json()
    assert json.loads(text)["limits"]["max_step_deg"] == 4.0 and "width" not in json.loads(text)
    assert RestoreConfig.from_json(text) == cfg
    for model in (SceneConfig(layers=((5.0, 9.0, 3.0),)), ImagingConfig(fs=25.0), RobotConfig()):
        assert type(model).from_json(model.to_json()) == model


def test_documented_json_schema_is_current():
    sys.path.insert(0, str(DOCS))
    try:
        from config_schema import OUT, schemas
    finally:
        sys.path.remove(str(DOCS))
    stored = json.loads(OUT.read_text(encoding="utf-8"))
    assert stored == json.loads(json.dumps(schemas())), "run: python docs/config_schema.py"
    restore = stored["$defs"]["RestoreConfig"]
    assert restore["additionalProperties"] is False and "required" not in restore
    assert restore["properties"]["limits"] == {"$ref": "#/$defs/SafetyLimits"}
    assert restore["properties"]["trim"]["exclusiveMaximum"] == 0.5


def test_motion_and_amplitude_normalisation_reach_the_measurement():
    from vibalign.control import measure_settings
    from vibalign.energy import MeasureSettings

    cfg = RestoreConfig(metric="lockin", motion="displacement", normalise_amplitude=True)
    s = measure_settings(cfg)
    assert (s.metric, s.motion, s.normalise) == ("lockin", "displacement", True)
    # the replay reads the same settings back from the session's stored config
    assert MeasureSettings.from_config(cfg.to_dict()) == s
    assert RestoreConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.parametrize(
    ("kwargs", "start"),
    [
        ({"motion": "rigid"}, "motion: needs metric 'tracked' or 'lockin'"),
        ({"metric": "tracked", "motion": "displacement"}, "motion: 'displacement' needs"),
        ({"metric": "tracked", "normalise_amplitude": True}, "normalise_amplitude: needs"),
        ({"metric": "lockin", "motion": "warp"}, "motion: Input should be"),
    ],
)
def test_motion_combinations_one_line(kwargs, start):
    with pytest.raises(ConfigError) as exc:
        RestoreConfig(**kwargs)
    assert str(exc.value).startswith(start) and "\n" not in str(exc.value)


def test_a_none_that_is_not_the_default_survives_dict_toml_and_json(tmp_path):
    """TOML has no null: ``rotation_prior_sd=None`` (no prior) used to be dropped by
    ``to_dict`` and come back as its default (10 deg), in saved configurations, session
    records and benchmark workers alike."""
    cfg = RestoreConfig(axis="both", width=1.4, rotation_prior_sd=None, narrow_far=2.0)
    assert cfg.rotation_prior_sd is None
    assert RestoreConfig.from_dict(cfg.to_dict()) == cfg
    assert RestoreConfig.from_toml(cfg.to_toml(tmp_path / "c.toml")) == cfg
    assert RestoreConfig.from_json(cfg.to_json()) == cfg
    plain = RestoreConfig(axis="both", width=1.4)
    assert RestoreConfig.from_dict(plain.to_dict()) == plain and plain.rotation_prior_sd == 10
    assert "e_max" not in plain.to_dict() and "narrow_far" not in plain.to_dict()  # None defaults
