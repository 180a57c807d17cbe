"""The learnability probe on the real simulator: the surrogate demonstrates, a learner fits each
target, and what the object list carries (the ego's speed, the gap decision) is fitted from it."""

from __future__ import annotations

import json

import numpy as np
import pytest

from lab.learnability import LearnabilityConfig, explained_variance, format_table, learnability


@pytest.mark.slow
def test_the_object_list_carries_the_speed_and_the_gap_decision(tmp_path):
    """The object-level state holds the ego's speed and every road user the gap decision is
    made on: the object learner fits both (seeds 0-3 measured at least 0.96 and 0.90), so the
    probe can tell a target the inputs hold from one they do not."""
    config = LearnabilityConfig(
        scenario="left_turn",
        episodes=2,
        held_out=1,
        targets=["speed", "crossing_clear"],
        learners=["objects"],
        steps=150,
        threads=1,
        out=str(tmp_path),
    )
    result = learnability(config)
    assert result["frames"]["train"] > 50 and result["frames"]["held_out"] > 20
    # the demonstrator both waits for a gap and takes one within two episodes
    assert 0.0 < result["crossing_clear_rate"] < 1.0
    rows = result["by_target"]
    assert rows["speed"]["objects"]["held_out_ev"] > 0.9
    assert rows["crossing_clear"]["objects"]["train_ev"] > 0.8
    assert json.loads((tmp_path / "metrics.json").read_text())["by_target"] == rows
    assert "| crossing_clear | " in format_table(result)


def test_overtaking_has_no_crossing_decision_and_the_frames_learner_fits(tmp_path):
    config = LearnabilityConfig(
        scenario="overtake",
        episodes=1,
        held_out=1,
        steps=2,
        learners=["frames"],
        threads=1,
        out=str(tmp_path),
    )
    rows = learnability(config)["by_target"]
    assert set(rows) == {"action", "speed"}
    assert all(set(row) == {"held_out_variance", "frames"} for row in rows.values())


def test_explained_variance_is_one_for_a_perfect_fit_and_zero_for_the_mean():
    y = np.array([-1.0, 0.0, 0.5, 1.0], np.float32)
    assert explained_variance(y, y) == pytest.approx(1.0)
    assert explained_variance(np.full_like(y, y.mean()), y) == pytest.approx(0.0, abs=1e-6)
    assert explained_variance(-y, y) < 0.0


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"targets": ["pedal"]}, "--targets must name some of"),
        ({"learners": []}, "--learners must name some of"),
        ({"held_out": 0}, "must each be at least 1"),
        ({"scenario": "roundabout"}, "unknown scenario"),
    ],
)
def test_bad_options_are_refused(tmp_path, options, message):
    with pytest.raises(ValueError, match=message):
        learnability(LearnabilityConfig(out=str(tmp_path), **options))
