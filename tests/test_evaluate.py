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
        "route_off_rate",
        "wrong_destination_rate",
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


def test_a_policy_that_never_steers_ends_at_the_wrong_destination(tmp_path):
    """Overtaking succeeds only in lane 3: holding the lane reaches the line in lane 1."""
    import torch

    actor = make_actor(PolicyConfig(kind="cnn"))
    with torch.no_grad():
        actor.decoder[-1].weight.zero_()
        actor.decoder[-1].bias.zero_()
    save_pretrained(actor, tmp_path / "still")
    result = evaluate(
        EvaluateConfig(
            checkpoint=str(tmp_path / "still"), episodes=3, seeds=1, out=str(tmp_path / "eval")
        )
    )
    pooled = result["pooled"]
    assert pooled["success_rate"] == 0.0
    assert pooled["wrong_destination_rate"] == 1.0
    assert pooled["route_off_rate"] == 0.0
    with (tmp_path / "eval" / "episodes.csv").open() as f:
        assert all(r["wrong_destination"] == "True" for r in csv.DictReader(f))


def test_an_ensemble_of_one_policy_twice_drives_as_that_policy(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="pta")), tmp_path / "run")
    single = evaluate(
        EvaluateConfig(
            checkpoint=str(tmp_path / "run"), episodes=2, seeds=1, out=str(tmp_path / "a")
        )
    )
    twice = evaluate(
        EvaluateConfig(
            checkpoint=str(tmp_path / "run"),
            ensemble=[str(tmp_path / "run")],
            episodes=2,
            seeds=1,
            out=str(tmp_path / "b"),
        )
    )
    assert twice["policy"] == "mean of pta+pta" and single["policy"] == "pta"
    assert twice["pooled"] == single["pooled"]
    assert (tmp_path / "a" / "episodes.csv").read_text() == (
        tmp_path / "b" / "episodes.csv"
    ).read_text()


def test_an_ensemble_across_scenarios_is_refused(tmp_path):
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "overtake")
    save_pretrained(make_actor(PolicyConfig(kind="cnn", scenario="left_turn")), tmp_path / "turn")
    with pytest.raises(ValueError, match="cannot average a left_turn actor"):
        evaluate(
            EvaluateConfig(
                checkpoint=str(tmp_path / "overtake"),
                ensemble=[str(tmp_path / "turn")],
                episodes=1,
                seeds=1,
                out=str(tmp_path / "eval"),
            )
        )


def test_a_median_ensemble_follows_the_majority(tmp_path):
    """Two members hold the lane, one steers hard left: the median holds the lane, the mean not."""
    import torch

    for name, bias in (("still", 0.0), ("left", -5.0)):
        actor = make_actor(PolicyConfig(kind="cnn"))
        with torch.no_grad():
            actor.decoder[-1].weight.zero_()
            actor.decoder[-1].bias.fill_(bias)
        save_pretrained(actor, tmp_path / name)

    def run(reduce: str, out: str) -> dict:
        return evaluate(
            EvaluateConfig(
                checkpoint=str(tmp_path / "still"),
                ensemble=[str(tmp_path / "still"), str(tmp_path / "left")],
                ensemble_reduce=reduce,
                episodes=2,
                seeds=1,
                out=str(tmp_path / out),
            )
        )

    median = run("median", "median")
    assert median["policy"] == "median of cnn+cnn+cnn"
    assert median["pooled"]["wrong_destination_rate"] == 1.0  # drove as "still" does
    assert run("mean", "mean")["pooled"]["wrong_destination_rate"] < 1.0
