"""TD3 with human guidance: the losses of Eq. 14-15, target updates (Eq. 12), learning, resuming."""

import numpy as np
import pytest
import torch

from policies import PolicyConfig, TD3Config, TD3Learner, TwinCritic, make_actor
from policies.augment import random_shift

pytestmark = pytest.mark.usefixtures("one_thread")


def make_learner(seed: int = 0, kind: str = "pta", **td3) -> TD3Learner:
    torch.manual_seed(seed)
    config = PolicyConfig(kind=kind)
    return TD3Learner(make_actor(config), TwinCritic(config), TD3Config(seed=seed, **td3))


def make_batch(size: int = 16, seed: int = 0, interventions: float = 0.5) -> dict:
    generator = torch.Generator().manual_seed(seed)
    shape = (size, 2, 45, 80)
    return {
        "state": torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator),
        "next_state": torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator),
        "action": torch.rand(size, 1, generator=generator) * 2 - 1,
        "reward": torch.randn(size, generator=generator),
        "done": torch.rand(size, generator=generator) < 0.1,
        "is_intervention": torch.rand(size, generator=generator) < interventions,
    }


def q1_of_policy(learner: TD3Learner, state: torch.Tensor) -> torch.Tensor:
    return learner.critic(state, learner.actor(state))[0]


def test_actor_loss_is_minus_q1_without_interventions():
    learner = make_learner()
    batch = make_batch(interventions=0.0)
    loss = learner.actor_loss(batch["state"], batch["action"], batch["is_intervention"])
    torch.testing.assert_close(loss, -q1_of_policy(learner, batch["state"]).mean())


def test_interventions_add_the_supervised_term_of_eq_15():
    learner = make_learner(w_intervention=0.7)
    batch = make_batch(interventions=0.5)
    state, action, guided = batch["state"], batch["action"], batch["is_intervention"]
    assert 0 < guided.sum() < len(guided)
    loss = learner.actor_loss(state, action, guided)
    policy_action = learner.actor(state)
    supervised = (guided.float() * ((action - policy_action) ** 2).sum(-1)).sum()
    expected = -q1_of_policy(learner, state).mean() + 0.7 * supervised
    torch.testing.assert_close(loss, expected)
    # Plain TD3 (human_guidance off) ignores the interventions.
    plain = make_learner(human_guidance=False)
    torch.testing.assert_close(
        plain.actor_loss(state, action, guided), -q1_of_policy(plain, state).mean()
    )


def test_the_supervised_term_is_summed_so_it_does_not_shrink_with_the_batch():
    """Hug-RL's reduction: one guided sample weighs the same in a batch of 16 as in one of 64."""
    learner = make_learner()
    small, large = make_batch(size=16, interventions=0.0), make_batch(size=64, interventions=0.0)
    small["is_intervention"][0] = True
    large["is_intervention"][:16] = small["is_intervention"]
    large["state"][:16], large["action"][:16] = small["state"], small["action"]

    def supervised(batch):
        args = (batch["state"], batch["action"])
        with_term = learner.actor_loss(*args, batch["is_intervention"])
        return with_term - learner.actor_loss(*args, torch.zeros_like(batch["is_intervention"]))

    torch.testing.assert_close(supervised(small), supervised(large))
    assert supervised(small) > 0


def test_labels_of_states_left_to_the_agent_pull_the_actor_toward_the_label():
    """A guide's label where the agent drove (``is_labelled``, not ``is_intervention``) is the
    supervised term's target; the executed action stays the critic's."""
    learner = make_learner(w_intervention=1.0, policy_delay=1, actor_lr=1e-3)
    batch = make_batch(size=16, interventions=0.0)
    batch["guide_action"] = torch.full((16, 1), 0.8)
    batch["is_labelled"] = torch.ones(16, dtype=torch.bool)
    state = batch["state"]
    supervised = learner.actor_loss(state, batch["guide_action"], batch["is_labelled"])
    expected = ((0.8 - learner.actor(state)) ** 2).sum() - q1_of_policy(learner, state).mean()
    torch.testing.assert_close(supervised, expected)
    before = (learner.actor(state) - 0.8).abs().mean().item()
    for _ in range(30):
        learner.update(batch)
    after = (learner.actor(state) - 0.8).abs().mean().item()
    assert after < 0.5 * before
    # Without the labels the same batch has no supervised samples: the actor follows -Q alone.
    plain = make_learner(w_intervention=1.0, policy_delay=1, actor_lr=1e-3)
    unlabelled = {k: v for k, v in batch.items() if k not in ("guide_action", "is_labelled")}
    for _ in range(30):
        plain.update(unlabelled)
    assert (plain.actor(state) - 0.8).abs().mean().item() > after


def test_critic_loss_falls_on_a_fixed_batch():
    learner = make_learner(critic_lr=1e-3)
    batch = make_batch(size=32)
    losses = [learner.update(batch)["critic_loss"] for _ in range(50)]
    assert np.mean(losses[-5:]) < 0.5 * np.mean(losses[:5])
    assert learner.updates == 50
    assert learner.td_errors.shape == (32,) and learner.td_errors.dtype == np.float32


def test_targets_move_by_tau_on_actor_steps_only():
    learner = make_learner(tau=0.1)
    batch = make_batch()
    before = [p.clone() for p in learner.critic_target.parameters()]
    first = learner.update(batch)
    assert first["actor_updated"] == 0.0 and "actor_loss" not in first
    for old, new in zip(before, learner.critic_target.parameters(), strict=True):
        assert torch.equal(old, new)
    actor_before = [p.clone() for p in learner.actor_target.parameters()]
    second = learner.update(batch)
    assert second["actor_updated"] == 1.0 and "actor_loss" in second
    pairs = [
        (before, learner.critic_target, learner.critic),
        (actor_before, learner.actor_target, learner.actor),
    ]
    for old_target, target, online in pairs:
        for old, new, current in zip(
            old_target, target.parameters(), online.parameters(), strict=True
        ):
            torch.testing.assert_close(new, 0.9 * old + 0.1 * current)


def test_importance_weights_scale_the_critic_loss():
    learner = make_learner()
    batch = make_batch()
    critic_before = [p.clone() for p in learner.critic.parameters()]
    metrics = learner.update({**batch, "weight": torch.zeros(16)})
    assert metrics["critic_loss"] == 0.0
    for old, new in zip(critic_before, learner.critic.parameters(), strict=True):
        assert torch.equal(old, new)
    with pytest.raises(ValueError, match="weight"):
        learner.update({**batch, "weight": torch.ones(15)})


def test_same_seed_gives_identical_parameters():
    def train() -> list[torch.Tensor]:
        learner = make_learner(seed=3)
        for step in range(4):
            learner.update(make_batch(seed=step))
        return [
            p.detach().clone() for p in [*learner.actor.parameters(), *learner.critic.parameters()]
        ]

    for first, second in zip(train(), train(), strict=True):
        assert torch.equal(first, second)


def test_resuming_from_state_dict_continues_identically():
    learner = make_learner(kind="cnn")
    for step in range(3):
        learner.update(make_batch(seed=step))
    learner.decay_lr()
    resumed = make_learner(seed=9, kind="cnn")
    resumed.load_state_dict(learner.state_dict())
    assert resumed.updates == 3
    assert resumed.actor_optimizer.param_groups[0]["lr"] == pytest.approx(2e-4 * 0.996)
    for step in range(3, 5):
        learner.update(make_batch(seed=step))
        resumed.update(make_batch(seed=step))
    for first, second in zip(
        learner.actor_target.parameters(), resumed.actor_target.parameters(), strict=True
    ):
        assert torch.equal(first, second)


def test_act_returns_clipped_actions():
    learner = make_learner()
    state = make_batch(size=3)["state"].numpy()
    single = learner.act(state[0])
    assert single.shape == (1,) and single.dtype == np.float32
    batch = learner.act(state, noise_std=5.0, rng=np.random.default_rng(0))
    assert batch.shape == (3, 1) and np.abs(batch).max() <= 1.0
    again = learner.act(state, noise_std=5.0, rng=np.random.default_rng(0))
    np.testing.assert_array_equal(batch, again)
    np.testing.assert_allclose(learner.act(state)[0], single, rtol=1e-5, atol=1e-6)


def test_decay_lr_multiplies_both_learning_rates():
    learner = make_learner(actor_lr=2e-6)
    learner.decay_lr()
    learner.decay_lr()
    assert learner.actor_optimizer.param_groups[0]["lr"] == pytest.approx(2e-6 * 0.996**2)
    assert learner.critic_optimizer.param_groups[0]["lr"] == pytest.approx(5e-4 * 0.996**2)


def test_actor_warmup_holds_the_actor_while_targets_follow():
    learner = make_learner(actor_warmup=2, tau=0.5)
    batch = make_batch()
    actor_before = [p.clone() for p in learner.actor.parameters()]
    target_before = [p.clone() for p in learner.critic_target.parameters()]
    assert learner.update(batch)["actor_updated"] == 0.0
    assert learner.update(batch)["actor_updated"] == 0.0  # a delay step, but still warming up
    for old, new in zip(actor_before, learner.actor.parameters(), strict=True):
        assert torch.equal(old, new)
    assert any(
        not torch.equal(old, new)
        for old, new in zip(target_before, learner.critic_target.parameters(), strict=True)
    )
    learner.update(batch)
    assert learner.update(batch)["actor_updated"] == 1.0


def test_random_shift_translates_each_sample_within_the_pad():
    pixels = torch.zeros(64, 2, 45, 80)
    pixels[:, :, 20, 40] = 1.0
    shifted = random_shift(pixels, 4, torch.Generator().manual_seed(0))
    assert shifted.shape == pixels.shape
    for sample in shifted:
        rows, cols = torch.nonzero(sample[0], as_tuple=True)
        assert len(rows) == 1 and abs(rows.item() - 20) <= 4 and abs(cols.item() - 40) <= 4
        assert torch.equal(sample[0], sample[1])  # both frames of a stack move together
    assert len({tuple(torch.nonzero(s[0])[0].tolist()) for s in shifted}) > 10


def takeover_batch(size: int = 32, seed: int = 0) -> dict:
    """A batch in which the guide drove half the steps, overruling the agent's proposal."""
    batch = make_batch(size, seed, interventions=0.5)
    generator = torch.Generator().manual_seed(seed + 1)
    proposal = torch.rand(size, 1, generator=generator) * 2 - 1
    batch["policy_action"] = torch.where(
        batch["is_intervention"][:, None], proposal, batch["action"]
    )
    return batch


def guide_minus_agent(learner: TD3Learner, batch: dict) -> float:
    """Mean Q1(s, a_guide) - Q1(s, a_agent) over the batch's takeovers."""
    taken = batch["is_intervention"]
    with torch.no_grad():
        guide = learner.critic(batch["state"][taken], batch["action"][taken])[0]
        agent = learner.critic(batch["state"][taken], batch["policy_action"][taken])[0]
    return float((guide - agent).mean())


def test_takeover_ranking_values_the_guides_action_above_the_agents():
    batch = takeover_batch()
    plain = make_learner(critic_lr=3e-3)
    ranked = make_learner(critic_lr=3e-3, takeover_margin=2.0, takeover_weight=5.0)
    for _ in range(100):
        plain.update(batch)
        metrics = ranked.update(batch)
    assert metrics["takeover_samples"] == float(batch["is_intervention"].sum())
    assert guide_minus_agent(ranked, batch) > 1.0
    assert guide_minus_agent(ranked, batch) > guide_minus_agent(plain, batch) + 0.5


def test_takeover_values_are_reported_only_where_the_guide_overruled_the_agent():
    learner = make_learner()
    metrics = learner.update(takeover_batch())
    assert {"q_guide", "q_agent", "takeover_samples"} <= set(metrics)
    # Demonstrations: the guide drove, but there was no agent to overrule (proposal = action).
    demos = make_batch(interventions=1.0)
    demos["policy_action"] = demos["action"].clone()
    assert "takeover_samples" not in learner.update(demos)
    with pytest.raises(ValueError, match="non-negative"):
        TD3Config(takeover_margin=-1.0)
