"""The paper-protocol benchmark: its trial draw, needle placements and statistics."""

from __future__ import annotations

import numpy as np
import pytest

from vibalign import InputError
from vibalign.control._benchmark import (
    ENTRY_GAP_MM,
    ROTATIONS_DEG,
    TRANSLATIONS_MM,
    format_table,
    summarize,
    trial_specs,
)


def test_trial_specs_cover_the_protocol_both_signs():
    specs = trial_specs(3)
    assert len(specs) == 3 * 2 * (len(TRANSLATIONS_MM) + len(ROTATIONS_DEG))
    assert len({s["seed"] for s in specs}) == len(specs)  # a tissue per trial
    for axis, offsets in (("translation", TRANSLATIONS_MM), ("rotation", ROTATIONS_DEG)):
        got = sorted(s["offset"] for s in specs if s["axis"] == axis)
        want = sorted(sign * o for o in offsets for sign in (1, -1) for _ in range(3))
        assert got == want
    for s in specs:
        o = s["overrides"]
        assert 35 <= o["insertion_angle_deg"] <= 65 and 27 <= o["tip_depth_mm"] <= 33


def test_inplane_needles_enter_beside_the_array_centred_ones_are_centred():
    inplane = trial_specs(2, geometry="inplane")
    centred = trial_specs(2, geometry="centred")
    half_width = 20.0  # default preset: 40 mm wide
    for a, b in zip(inplane, centred, strict=True):
        entry = a["overrides"]["entry_lateral_mm"]
        assert -half_width - ENTRY_GAP_MM[1] <= entry <= -half_width - ENTRY_GAP_MM[0]
        assert b["overrides"]["entry_lateral_mm"] is None  # preset placement overridden
        # same angles, depths and tissues: only the placement differs
        for k in ("insertion_angle_deg", "tip_depth_mm"):
            assert a["overrides"][k] == b["overrides"][k]
        assert a["seed"] == b["seed"]
    small = trial_specs(1, preset="small")
    assert all(s["overrides"]["entry_lateral_mm"] <= -10.0 - ENTRY_GAP_MM[0] for s in small)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"trials": 0}, "trials"), ({"trials": 1, "geometry": "side"}, "geometry")],
)
def test_trial_specs_reject_bad_arguments(kwargs, match):
    with pytest.raises(InputError, match=match):
        trial_specs(**kwargs)


def _row(axis, offset, err, positions=8, visible=True, status="converged"):
    return {
        "axis": axis,
        "offset": offset,
        "final_error": err,
        "abs_error": abs(err),
        "positions": positions,
        "frames": positions * 60,
        "sim_s": 1.0,
        "wall_s": 2.0,
        "visible": visible,
        "status": status,
    }


def test_summarize_gives_mean_std_worst_per_axis_and_offset():
    rows = [
        _row("rotation", 2.5, 0.1),
        _row("rotation", -2.5, -0.3, positions=10),
        _row("rotation", 5.0, 0.5, visible=False, status="max_iterations"),
        _row("translation", 1.0, 0.2),
    ]
    out = summarize(rows, trials=1)
    rot = out["summary"]["rotation"]
    err = np.array([0.1, 0.3, 0.5])
    assert rot["mean_deg"] == pytest.approx(err.mean())
    assert rot["std_deg"] == pytest.approx(err.std(ddof=1))
    assert rot["worst_deg"] == pytest.approx(0.5)
    assert rot["positions_mean"] == pytest.approx(26 / 3)
    assert rot["visible_fraction"] == pytest.approx(2 / 3)
    assert rot["converged_fraction"] == pytest.approx(2 / 3)
    assert out["summary"]["translation"]["worst_mm"] == pytest.approx(0.2)
    assert out["per_offset"]["rotation"]["2.5"]["n"] == 2
    assert out["per_offset"]["rotation"]["2.5"]["mean"] == pytest.approx(0.2)
    table = format_table({**out, "strategy": "flank", "geometry": "inplane"})
    assert "SIMULATION" in table and "needle inplane" in table and "paper 0.51" in table
