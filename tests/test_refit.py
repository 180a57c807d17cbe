"""Refits: the actor cloned again on the labelled states, its target following."""

import numpy as np
import pytest
import torch

from pipeline.offline_data import Transitions
from pipeline.protocol import policy_options
from pipeline.refit import LabelStore, RefitConfig, refit
from policies import PolicyConfig, TD3Config, TD3Learner, TwinCritic, make_actor

pytestmark = pytest.mark.usefixtures("one_thread")


def objects_learner(seed: int = 0) -> TD3Learner:
    torch.manual_seed(seed)
    config = PolicyConfig(
        kind="objects", scenario="left_turn", **policy_options("objects", "left_turn")
    )
    return TD3Learner(make_actor(config), TwinCritic(config), TD3Config())


def transitions(states: np.ndarray, label: float, labelled: bool) -> Transitions:
    n = len(states)
    column = np.full((n, 1), label, np.float32)
    return Transitions(
        state=states,
        next_state=states,
        action=np.zeros((n, 1), np.float32),
        reward=np.zeros(n, np.float32),
        done=np.zeros(n, bool),
        bootstrap=np.ones(n, bool),
        is_intervention=np.zeros(n, bool),
        policy_action=np.zeros((n, 1), np.float32),
        guide_action=column,
        is_labelled=np.full(n, labelled),
        episode_index=np.zeros(n, np.int64),
    )


def test_a_refit_pulls_the_actor_to_the_labels_and_ignores_unlabelled_steps():
    learner = objects_learner()
    rng = np.random.default_rng(0)
    shape = (64, *learner.actor.config.state_shape)
    states = rng.normal(0.0, 0.3, size=shape).astype(np.float32)
    store = LabelStore()
    store.add(transitions(states[:32], 0.6, labelled=True))
    store.add(transitions(states[32:], -0.9, labelled=False))  # no label: never fitted
    assert len(store) == 32
    learner.actor_optimizer.state[next(learner.actor.parameters())] = {"stale": 1}
    state = torch.from_numpy(states[:32])
    before = learner.actor(state).detach()
    result = refit(learner, store.transitions(), steps=150, scratch=False, seed=0)
    after = learner.actor(state).detach()
    assert (after - 0.6).abs().mean() < 0.1 < (before - 0.6).abs().mean()
    assert result["refit_samples"] == 32 and result["refit_loss"] < 0.01
    for online, target in zip(
        learner.actor.parameters(), learner.actor_target.parameters(), strict=True
    ):
        torch.testing.assert_close(online, target)
    assert not learner.actor_optimizer.state, "the moments of the old weights are gone"


def test_a_scratch_refit_does_not_depend_on_the_weights_it_starts_from():
    rng = np.random.default_rng(1)
    learners = [objects_learner(seed) for seed in (0, 1)]
    shape = (16, *learners[0].actor.config.state_shape)
    labels = transitions(rng.normal(0.0, 0.3, size=shape).astype(np.float32), 0.3, labelled=True)
    for scratch in (False, True):
        for learner in learners:
            refit(learner, labels, steps=5, scratch=scratch, seed=7)
        first, second = (learner.actor.state_dict() for learner in learners)
        same = all(torch.equal(first[name], second[name]) for name in first)
        assert same == scratch, "fresh weights: the same actor; warm starts: two"


def test_refits_are_spaced_evenly_over_the_guided_episodes_the_last_with_its_own_steps():
    config = RefitConfig(rounds=3, steps=4000, final_steps=12000)
    assert [config.every(n) for n in (150, 60, 2)] == [50, 20, 1]
    assert RefitConfig().every(150) == 0, "no rounds, no refits"
    assert (config.steps_of(final=False), config.steps_of(final=True)) == (4000, 12000)
    assert RefitConfig(steps=7).steps_of(final=True) == 7, "the last as the others by default"


def test_an_empty_label_store_says_so():
    with pytest.raises(ValueError, match="no labelled states"):
        LabelStore().transitions()
