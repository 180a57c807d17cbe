"""The traffic breakdown: which episodes start with cars coming from behind, and their outcomes."""

import gymnasium as gym
import pytest
import torch

from evaluation.evaluate import EvaluateConfig, evaluate
from evaluation.traffic_breakdown import BreakdownConfig, breakdown, cars_from_behind
from policies.checkpoint import save_pretrained
from policies.config import PolicyConfig
from policies.networks import make_actor
from scenarios import ENV_IDS


def test_training_traffic_always_has_cars_from_behind_and_lower_traffic_not():
    def scenes(density):
        env = gym.make(ENV_IDS["overtake"], density=density)
        found = []
        for seed in range(20):
            env.reset(seed=seed)
            found.append(cars_from_behind(env))
        return found

    assert all(s["lane 2"] and s["lane 3"] for s in scenes(1.0))
    assert not all(s["lane 2"] and s["lane 3"] for s in scenes(0.6))


def test_the_breakdown_splits_a_real_evaluation(tmp_path):
    actor = make_actor(PolicyConfig(kind="cnn"))
    with torch.no_grad():
        actor.decoder[-1].weight.zero_()
        actor.decoder[-1].bias.zero_()  # never steers: every episode a wrong destination
    save_pretrained(actor, tmp_path / "still")
    out = tmp_path / "eval"
    evaluate(EvaluateConfig(checkpoint=str(tmp_path / "still"), episodes=4, seeds=1, out=str(out)))
    table = breakdown(BreakdownConfig(run=str(out)))
    assert sum(e["episodes"] for e in table) == 4
    assert all(e["wrong_destination"] == pytest.approx(1.0) for e in table)


def test_a_folder_without_an_evaluation_is_refused(tmp_path):
    with pytest.raises(FileNotFoundError, match="episodes.csv"):
        breakdown(BreakdownConfig(run=str(tmp_path)))


def test_rear_vacancy_leaves_cars_from_behind_out_of_training_episodes():
    env = gym.make(ENV_IDS["overtake"], config={"rear_vacancy": 0.5})
    scenes = []
    for seed in range(20):
        env.reset(seed=seed)
        scenes.append(cars_from_behind(env))
    assert any(not s["lane 3"] for s in scenes) and any(s["lane 3"] for s in scenes)
    assert any(not s["lane 2"] for s in scenes)


def test_rear_vacancy_is_refused_outside_overtaking_and_outside_0_1():
    from pipeline.session import make_training_env

    with pytest.raises(ValueError, match="overtaking option"):
        make_training_env("left_turn", 1.0, rear_vacancy=0.2)
    with pytest.raises(ValueError, match=r"\[0, 1\)"):
        make_training_env("overtake", 1.0, rear_vacancy=1.0)
