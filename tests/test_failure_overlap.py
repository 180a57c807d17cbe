"""Failure overlap across real evaluations of the same test episodes."""

import csv

import pytest
import torch

from evaluation.evaluate import EvaluateConfig, evaluate
from evaluation.failure_overlap import OverlapConfig, overlap
from evaluation.perception_bound import PerceptionBoundConfig, perception_bound
from policies.checkpoint import save_pretrained
from policies.config import PolicyConfig
from policies.networks import make_actor


def still_policy_evaluation(tmp_path, episodes: int):
    actor = make_actor(PolicyConfig(kind="cnn"))
    with torch.no_grad():
        actor.decoder[-1].weight.zero_()
        actor.decoder[-1].bias.zero_()  # never steers: fails every overtaking episode
    save_pretrained(actor, tmp_path / "still")
    out = tmp_path / "still-eval"
    evaluate(
        EvaluateConfig(checkpoint=str(tmp_path / "still"), episodes=episodes, seeds=1, out=str(out))
    )
    return out


def test_episodes_are_counted_by_how_many_policies_failed_them(tmp_path):
    still = still_policy_evaluation(tmp_path, episodes=4)
    expert = tmp_path / "expert-eval"
    perception_bound(
        PerceptionBoundConfig(episodes=4, seeds=1, perceptions=["full"], out=str(expert))
    )
    with (expert / "episodes.csv").open() as f:
        expert_failures = sum(r["success"] != "True" for r in csv.DictReader(f))
    result = overlap(OverlapConfig(runs=[str(still), str(expert)]))
    assert result["episodes"] == 4
    assert result["success_rate"][str(still)] == 0.0
    assert result["success_rate"][str(expert)] == 1 - expert_failures / 4
    assert result["episodes_failed_by_any"] == 4
    assert result["episodes_failed_by_k"] == {1: 4 - expert_failures, 2: expert_failures}
    assert len(result["failed_by_all"]) == expert_failures


def test_evaluations_of_different_episodes_are_refused(tmp_path):
    still = still_policy_evaluation(tmp_path, episodes=2)
    other = tmp_path / "other"
    perception_bound(
        PerceptionBoundConfig(episodes=3, seeds=1, perceptions=["full"], out=str(other))
    )
    with pytest.raises(ValueError, match="tested other episodes"):
        overlap(OverlapConfig(runs=[str(still), str(other)]))
    with pytest.raises(ValueError, match="at least two"):
        overlap(OverlapConfig(runs=[str(still)]))
