"""TD3 with human guidance (paper Section III-C/D, Algorithm 1), hyperparameters of Table I.

One :meth:`TD3Learner.update` is one pass of Algorithm 1's update lines on a sampled batch:

- critics: ``y = r + gamma (1 - done) min_i Q'_i(s', clip(pi'(s') + clip(N(0, sigma), -c, c)))``
  (Eq. 8-9) and ``sum_i mean(w (y - Q_i(s, a))^2)`` on the executed action ``a``, which is the
  human's ``a^H`` wherever the human intervened (Eq. 10/14), weighted by the prioritized-replay
  importance weights ``w``;
- every ``policy_delay``-th update ("if delay end"): the actor on
  ``mean(-Q1(s, pi(s))) + w_I sum(L ||a_G - pi(s)||^2)`` (Eq. 15, with the squared error summed
  over the labelled samples as in the Hug-RL code; ``human_guidance=False`` drops the second
  term: plain TD3, Eq. 11), then the soft target update of Eq. 12 for actor and critics. ``L``
  marks the states the guide labelled and ``a_G`` is its label; a guide labels what it drives,
  so by default ``L = I`` and ``a_G = a``: Eq. 15 as written. A guide that also labels the
  states it leaves to the agent (the surrogate's ``label_every_step``) teaches the actor there
  too, while the critic still learns the executed action.

Beyond the paper, ``takeover_margin`` > 0 adds a takeover ranking to the critic loss (after PVP,
Peng et al. 2023): where the guide took over, the agent's rejected proposal is valued at least
the margin below the guide's action. Without it the critic sees only what the guide's action led
to, and the penalty of Eq. 16 on that action makes it look worse than the agent's, whose
consequence (a collision the guide prevented) never reaches the replay.

Reward shaping (Eq. 16) happens where transitions are stored, not here: ``reward`` is used as is.
"""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


@dataclass
class TD3Config:
    batch_size: int = 128
    """Minibatch size (Table I)."""
    gamma: float = 0.95
    """Discount factor (Table I)."""
    tau: float = 1e-3
    """Soft target update factor (Table I)."""
    actor_lr: float = 2e-4
    """Actor learning rate - Table I gives 2e-4 from scratch, 2e-6 when fine-tuning a BC actor."""
    critic_lr: float = 5e-4
    """Critic learning rate (Table I, both settings)."""
    lr_decay: float = 0.996
    """Factor applied to both learning rates by each :meth:`TD3Learner.decay_lr` (per episode)."""
    policy_noise: float = 0.2
    """sigma of the target policy smoothing noise (Eq. 9)."""
    noise_clip: float = 0.5
    """c - the smoothing noise is clipped to [-c, c] (Eq. 9)."""
    policy_delay: int = 2
    """Critic updates per actor and target update."""
    human_guidance: bool = True
    """Add the supervised term of Eq. 15 on intervention samples; False gives plain TD3."""
    w_intervention: float = 3.0
    """w_I of Eq. 15. The squared error is *summed* over the batch's intervention samples while
    ``-Q`` is averaged, as in the Hug-RL code (``3 * sum``): where there is human data the
    supervised term dominates (a batch mean would make it 128 times weaker at equal w_I)."""
    takeover_margin: float = 0.0
    """Takeover ranking, after PVP (Peng et al. 2023) - where a guide took over from the agent,
    each critic is also pushed to value the guide's action at least this much above the agent's
    rejected proposal (0 - off, Eq. 14 alone). A takeover says that the agent's action was the
    worse, where the intervention hides what it would have led to."""
    takeover_weight: float = 1.0
    """Weight of the takeover ranking's squared hinge against the TD loss."""
    actor_warmup: int = 0
    """Critic updates before the first actor step. A fresh critic's action gradient is noise;
    followed by a pretrained actor it undoes the pretraining."""
    exploration_noise: float = 0.1
    """Std of the Gaussian noise the caller adds to actions while collecting (``act``)."""
    seed: int = 0
    """Seed of the learner's target policy noise."""

    def __post_init__(self) -> None:
        if self.batch_size < 1 or self.policy_delay < 1:
            raise ValueError("batch_size and policy_delay must be at least 1")
        if not 0.0 <= self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
            raise ValueError(f"need 0 <= gamma <= 1 and 0 < tau <= 1, got {self.gamma}, {self.tau}")
        if min(self.actor_lr, self.critic_lr, self.lr_decay) <= 0.0:
            raise ValueError("learning rates and lr_decay must be positive")
        if min(self.policy_noise, self.noise_clip, self.w_intervention) < 0.0:
            raise ValueError("policy_noise, noise_clip and w_intervention must be non-negative")
        if min(self.takeover_margin, self.takeover_weight) < 0.0:
            raise ValueError("takeover_margin and takeover_weight must be non-negative")


BATCH_KEYS = (
    "state",
    "action",
    "reward",
    "next_state",
    "done",
    "is_intervention",
    "guide_action",
    "is_labelled",
    "weight",
    "policy_action",
)
"""What :meth:`TD3Learner.update` reads from a batch (``guide_action``, ``is_labelled``,
``weight`` and ``policy_action`` are optional)."""


def per_sample(batch: dict[str, torch.Tensor], key: str, size: int) -> torch.Tensor:
    """``batch[key]`` as a float ``(B,)`` vector; a ``(B, 1)`` column is accepted, since a
    silently broadcast ``(B, 1) - (B,)`` would give a ``(B, B)`` loss."""
    value = batch[key].float()
    if value.numel() != size:
        raise ValueError(f"batch[{key!r}] has shape {tuple(value.shape)}, expected ({size},)")
    return value.reshape(size)


def frozen_copy(module: torch.nn.Module) -> torch.nn.Module:
    """A target network: a copy that never receives gradients."""
    return copy.deepcopy(module).requires_grad_(False)


class TD3Learner:
    """Actor, twin critics, their targets and optimizers.

    After each :meth:`update`, ``td_errors`` holds the per-sample ``|y - Q|`` (mean over the two
    critics, as a ``(B,)`` float32 numpy array, before the step) for prioritized replay.
    """

    def __init__(
        self, actor: nn.Module, critic: nn.Module, config: TD3Config | None = None
    ) -> None:
        self.config = config or TD3Config()
        self.actor, self.critic = actor, critic
        self.actor_target, self.critic_target = frozen_copy(actor), frozen_copy(critic)
        # The fused kernel steps all parameters in one pass: 3% faster updates on the CPU here.
        self.actor_optimizer = torch.optim.Adam(
            actor.parameters(), lr=self.config.actor_lr, fused=True
        )
        self.critic_optimizer = torch.optim.Adam(
            critic.parameters(), lr=self.config.critic_lr, fused=True
        )
        self.device = next(actor.parameters()).device
        self.generator = torch.Generator(device=self.device).manual_seed(self.config.seed)
        self.updates = 0
        self.td_errors = np.zeros(0, dtype=np.float32)

    def update(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """One critic step, and every ``policy_delay``-th call an actor step and target update.

        ``batch`` (tensors or numpy arrays; other keys are ignored): ``state``/``next_state``
        (B, *state_shape) policy states, ``action`` (B, A) as executed, ``reward``
        (B,) already shaped, ``done`` (B,) terminal (not time-limit) flags, ``is_intervention``
        (B,), optional ``guide_action`` (B, A) and ``is_labelled`` (B,) the guide's labels and
        where it gave them (default - ``action`` where ``is_intervention``), optional ``weight``
        (B,) importance-sampling weights.

        Returns ``critic_loss`` (both critics' weighted squared TD errors, summed: their
        parameters are disjoint, so this is each critic minimising its own Eq. 14), ``q1_mean``,
        ``q2_mean``, ``target_mean``, ``td_error_mean``, ``actor_updated`` (0 or 1), on actor
        steps ``actor_loss``, and where the batch holds takeovers (``policy_action`` given)
        ``takeover_samples``, ``q_guide`` and ``q_agent`` (:meth:`takeover_terms`; the ranking
        loss, if on, is inside ``critic_loss``). The per-sample TD errors are left in
        ``self.td_errors``.
        """
        batch = {
            key: torch.as_tensor(batch[key]).to(self.device) for key in BATCH_KEYS if key in batch
        }
        size = batch["state"].shape[0]
        # Each state is converted once and shared by the networks that read it.
        inputs = self.actor.prepare(batch["state"])
        next_inputs = self.actor.prepare(batch["next_state"])
        action = batch["action"].float().reshape(size, -1)
        reward, done = per_sample(batch, "reward", size), per_sample(batch, "done", size)
        is_intervention = per_sample(batch, "is_intervention", size)
        label = (
            batch["guide_action"].float().reshape(size, -1) if "guide_action" in batch else action
        )
        is_labelled = (
            per_sample(batch, "is_labelled", size) if "is_labelled" in batch else is_intervention
        )
        weight = per_sample(batch, "weight", size) if "weight" in batch else torch.ones_like(reward)

        target = self.critic_target_value(next_inputs, reward, done)
        features = self.critic.features(inputs)
        q1, q2 = self.critic.head(features, action)
        critic_loss = (weight * ((target - q1) ** 2 + (target - q2) ** 2)).mean()
        takeover = self.takeover_terms(batch, features, q1, q2, is_intervention, action)
        if "loss" in takeover:
            critic_loss = critic_loss + self.config.takeover_weight * takeover.pop("loss")
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        self.updates += 1
        self.td_errors = (0.5 * ((target - q1).abs() + (target - q2).abs())).detach().cpu().numpy()

        metrics = {
            "critic_loss": critic_loss.item(),
            "q1_mean": q1.mean().item(),
            "q2_mean": q2.mean().item(),
            "target_mean": target.mean().item(),
            "td_error_mean": float(self.td_errors.mean()),
            "actor_updated": 0.0,
            **takeover,
        }
        if self.updates % self.config.policy_delay == 0:
            if self.updates > self.config.actor_warmup:
                actor_loss = self.actor_loss_prepared(inputs, label, is_labelled)
                self.actor_optimizer.zero_grad(set_to_none=True)
                actor_loss.backward(inputs=list(self.actor.parameters()))
                self.actor_optimizer.step()
                metrics["actor_loss"] = actor_loss.item()
                metrics["actor_updated"] = 1.0
            self.soft_update()
        return metrics

    def takeover_terms(
        self,
        batch: dict[str, torch.Tensor],
        features: torch.Tensor,
        q1: torch.Tensor,
        q2: torch.Tensor,
        is_intervention: torch.Tensor,
        action: torch.Tensor,
    ) -> dict:
        """On the batch's takeover samples (the guide drove, the agent's rejected proposal is
        known): ``q_guide`` and ``q_agent``, Q1 of the executed (guide's) action and of the
        agent's, their count, and, with ``takeover_margin`` > 0, ``loss``: both critics' mean
        ``relu(Q(s, a_agent) - Q(s, a_guide) + margin)^2`` (gradients reach both actions'
        values: the guide's goes up as the agent's goes down). Empty without takeovers."""
        if "policy_action" not in batch:
            return {}
        proposal = batch["policy_action"].float().reshape(action.shape)
        rejected = (is_intervention > 0) & (proposal - action).abs().amax(dim=-1).gt(1e-6)
        if not bool(rejected.any()):
            return {}
        chosen = rejected.nonzero().squeeze(1)
        agent_q = self.critic.head(features[:, chosen], proposal[chosen])
        guide_q = torch.stack([q1[chosen], q2[chosen]])
        terms = {
            "takeover_samples": float(len(chosen)),
            "q_guide": guide_q[0].mean().item(),
            "q_agent": agent_q[0].mean().item(),
        }
        if self.config.takeover_margin > 0.0:
            gap = agent_q - guide_q + self.config.takeover_margin
            terms["loss"] = F.relu(gap).pow(2).sum(dim=0).mean()
        return terms

    @torch.no_grad()
    def critic_target_value(
        self, next_inputs: torch.Tensor, reward: torch.Tensor, done: torch.Tensor
    ) -> torch.Tensor:
        """``y`` of Eq. 8 with the clipped target policy noise of Eq. 9, ``(B,)``, from prepared
        next states."""
        next_action = self.actor_target.forward_prepared(next_inputs)
        clip = self.config.noise_clip
        noise = torch.randn(next_action.shape, generator=self.generator, device=self.device)
        noise = (noise * self.config.policy_noise).clamp(-clip, clip)
        next_action = (next_action + noise).clamp(-1.0, 1.0)
        q1, q2 = self.critic_target.head(self.critic_target.features(next_inputs), next_action)
        return reward + self.config.gamma * (1.0 - done) * torch.minimum(q1, q2)

    def actor_loss(
        self, state: torch.Tensor, label: torch.Tensor, is_labelled: torch.Tensor
    ) -> torch.Tensor:
        """Eq. 15: ``mean(-Q1(s, pi(s))) + w_I sum(L ||a_G - pi(s)||^2)`` for a batch of states,
        their guide labels ``a_G`` and the flags ``L`` of the labelled ones."""
        return self.actor_loss_prepared(self.actor.prepare(state), label, is_labelled)

    def actor_loss_prepared(
        self, inputs: torch.Tensor, label: torch.Tensor, is_labelled: torch.Tensor
    ) -> torch.Tensor:
        """:meth:`actor_loss` on states already converted by the actor's ``prepare``.

        The critic's encoder features do not depend on the actor, so they are computed without
        autograd; the gradient reaches the actor through the critic's MLP head alone.
        """
        policy_action = self.actor.forward_prepared(inputs)
        with torch.no_grad():
            features = self.critic.features(inputs)
        q1 = self.critic.head(features, policy_action)[0]
        loss = -q1.mean()
        if self.config.human_guidance:
            squared_error = ((label.to(policy_action.dtype) - policy_action) ** 2).sum(dim=-1)
            guided = is_labelled.to(policy_action.dtype) * squared_error
            loss = loss + self.config.w_intervention * guided.sum()
        return loss

    @torch.no_grad()
    def soft_update(self) -> None:
        """Eq. 12: ``theta' <- tau theta + (1 - tau) theta'`` for actor and critics, each network
        in one multi-tensor call rather than a Python loop of per-parameter ``lerp_``."""
        for online, target in ((self.actor, self.actor_target), (self.critic, self.critic_target)):
            targets, onlines = list(target.parameters()), list(online.parameters())
            torch._foreach_lerp_(targets, onlines, self.config.tau)

    def act(
        self, state: np.ndarray, noise_std: float = 0.0, rng: np.random.Generator | None = None
    ) -> np.ndarray:
        """``pi(s)`` plus optional Gaussian exploration noise, clipped to [-1, 1].

        ``state`` is one policy state (returns ``(A,)``) or a batch of them (returns ``(B, A)``).
        """
        single = state.ndim == len(self.actor.config.state_shape)
        with torch.inference_mode():
            tensor = torch.as_tensor(state, device=self.device)
            action = self.actor(tensor[None] if single else tensor).cpu().numpy()
        if noise_std > 0.0:
            rng = rng if rng is not None else np.random.default_rng()
            action = action + rng.normal(0.0, noise_std, size=action.shape)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        return action[0] if single else action

    def decay_lr(self) -> None:
        """Multiply both learning rates by ``lr_decay`` (Table I: once per episode)."""
        for optimizer in (self.actor_optimizer, self.critic_optimizer):
            for group in optimizer.param_groups:
                group["lr"] *= self.config.lr_decay

    def state_dict(self) -> dict:
        """Everything needed to resume: networks, targets, optimizers, counter, noise generator."""
        return {
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_optimizer": self.actor_optimizer.state_dict(),
            "critic_optimizer": self.critic_optimizer.state_dict(),
            "updates": self.updates,
            "generator": self.generator.get_state(),
            "config": asdict(self.config),
        }

    def load_state_dict(self, state: dict) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        # Optimizers keep the given moment tensors rather than copying them: copy, so that a
        # state_dict taken from a live learner is not shared with it.
        self.actor_optimizer.load_state_dict(copy.deepcopy(state["actor_optimizer"]))
        self.critic_optimizer.load_state_dict(copy.deepcopy(state["critic_optimizer"]))
        self.updates = int(state["updates"])
        self.generator.set_state(state["generator"])
