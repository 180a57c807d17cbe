"""Behaviour cloning from a recorded LeRobot dataset: data path, training, checkpoint, rollouts."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

import scenarios
from guides import SurrogateConfig
from pipeline.agent import PolicyAgent
from pipeline.offline_data import load_transitions, shaped_reward, split_episodes
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.protocol import EVALUATION_SEED_BASE, TEST_SEED_BASE, evaluation_seeds
from pipeline.record import RecordConfig, record
from pipeline.rollout import run_episode
from policies.checkpoint import load_policy


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "overtake-demos"
    record(RecordConfig(scenario="overtake", episodes=3, dataset=str(root), seed=7))
    return root


def test_dataset_states_equal_the_simulator_states(demos, replay_actor):
    """The same preprocessing feeds BC and the policy in the simulator: identical tensors."""
    transitions = load_transitions(demos)
    episode0 = transitions.select(transitions.episode_index == 0)
    actor = replay_actor(episode0.action)
    env = gym.make(scenarios.ENV_IDS["overtake"])
    _, summary = run_episode(env, None, 0, seed=7, agent=PolicyAgent(actor))
    assert summary.steps == len(episode0)
    np.testing.assert_array_equal(np.stack(actor.states), episode0.state)
    assert (episode0.state[0, 0] == episode0.state[0, 1]).all(), "first frame repeats"


def test_transitions_split_by_episode_and_shape_the_reward_at_onset_only(demos):
    transitions = load_transitions(demos)
    train, val = split_episodes(transitions, 0.34, seed=0)
    assert set(train.episode_index).isdisjoint(val.episode_index)
    assert len(train) + len(val) == len(transitions)
    flags = np.array([False, True, True, False, True, True])
    transitions = transitions.select(np.arange(6))
    transitions.is_intervention = flags
    transitions.episode_index = np.array([0, 0, 0, 0, 0, 1])
    shaped = shaped_reward(transitions, penalty=1.0)
    np.testing.assert_allclose(shaped - transitions.reward, [0, -1, 0, 0, -1, -1])


@pytest.mark.slow
def test_a_tiny_real_bc_run_fits_the_demonstrations_and_saves_a_loadable_policy(demos, tmp_path):
    out = tmp_path / "bc"
    config = PretrainConfig(
        dataset=str(demos),
        policy="pta",
        out=str(out),
        steps=200,
        batch_size=32,
        log_every=50,
        eval_episodes=2,
        lr=1e-3,
        keep_best=False,  # the fit on the training frames is the point here
    )
    result = pretrain(config)
    curve = (out / "train_log.csv").read_text().splitlines()
    assert len(curve) == 1 + 4
    data = load_transitions(demos)
    actor = load_policy(out / "pretrained_model", scenario="overtake")
    with torch.inference_mode():
        residual = torch.from_numpy(data.action) - actor(torch.from_numpy(data.state))
    # an untrained actor outputs ~0 (its last layer starts within +-3e-3): its error is E[a^2]
    assert (residual**2).mean() < 0.9 * (data.action**2).mean()
    assert result["evaluation"]["episodes"] == 2
    seeds = result["evaluation"]["seeds"]  # the validation protocol's: never a test episode
    assert EVALUATION_SEED_BASE <= min(seeds) and max(seeds) < TEST_SEED_BASE
    assert json.loads((out / "eval.json").read_text())["policy"] == "pta"
    assert any((out / "tensorboard").iterdir())
    state = data.state[:8]
    again = pretrain(config)["final_train_loss"]
    assert again == result["final_train_loss"], "seeded and deterministic on the CPU"
    with torch.inference_mode():
        np.testing.assert_array_equal(
            actor(torch.from_numpy(state)).numpy(),
            load_policy(out / "pretrained_model")(torch.from_numpy(state)).numpy(),
        )


@pytest.mark.slow
def test_cloning_fits_the_surrogates_labels_not_its_noisy_driving(tmp_path):
    """Demonstrations driven with noise (DART) are cloned on the expert's clean labels."""
    root = tmp_path / "noisy-demos"
    noisy = SurrogateConfig(action_noise=0.5)
    record(
        RecordConfig(scenario="overtake", episodes=2, dataset=str(root), seed=7, surrogate=noisy)
    )
    data = load_transitions(root)
    noise = data.action - data.guide_action
    assert data.is_labelled.all() and 0.3 < noise.std() < 0.6
    out = tmp_path / "bc"
    config = PretrainConfig(dataset=str(root), policy="pta", out=str(out), steps=300,
                            batch_size=32, eval_episodes=0, lr=1e-3, keep_best=False)  # fmt: skip
    pretrain(config)
    actor = load_policy(out / "pretrained_model", scenario="overtake")
    with torch.inference_mode():
        predicted = actor(torch.from_numpy(data.state)).numpy()
    to_labels = ((predicted - data.guide_action) ** 2).mean()
    assert to_labels < 0.5 * ((predicted - data.action) ** 2).mean()


def test_evaluation_seeds_are_disjoint_from_training_and_between_runs():
    assert set(evaluation_seeds(0, 50)).isdisjoint(evaluation_seeds(1, 50))
    assert min(evaluation_seeds(0, 50)) >= EVALUATION_SEED_BASE
