"""The test protocol on a tiny real checkpoint: every metric written, seeds and densities right."""

import csv
import json

import pytest

from evaluation.evaluate import EvaluateConfig, evaluate
from pipeline.protocol import TEST_SEED_BASE
from policies.checkpoint import CheckpointError, save_pretrained
from policies.config import PolicyConfig
from policies.networks import make_actor


def test_evaluation_writes_every_metric_under_the_test_protocol(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "run" / "pretrained_model")
    out = tmp_path / "eval"
    result = evaluate(
        EvaluateConfig(checkpoint=str(tmp_path / "run"), episodes=2, seeds=2, out=str(out))
    )
    for key in (
        "success_rate",
        "collision_rate",
        "distance_mean",
        "distance_std",
        "smoothness_mean",
    ):
        assert key in result["pooled"]
    assert set(result["across_seeds"]) >= {"success_rate", "collision_rate", "distance_mean"}
    assert json.loads((out / "metrics.json").read_text())["guidance"] == "none"
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 4
    assert all(int(r["seed"]) >= TEST_SEED_BASE for r in rows)
    assert len({r["seed"] for r in rows}) == 4, "evaluation seeds get disjoint reset seeds"
    assert all(0.6 <= float(r["density"]) <= 0.8 for r in rows)
    assert all(float(r["smoothness"]) >= 0.0 for r in rows)


def test_a_checkpoint_of_another_scenario_is_refused(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="pta")), tmp_path / "ckpt")
    with pytest.raises(CheckpointError, match="left_turn"):
        evaluate(
            EvaluateConfig(
                checkpoint=str(tmp_path / "ckpt"),
                scenario="left_turn",
                episodes=1,
                seeds=1,
                out=str(tmp_path / "eval"),
            )
        )
