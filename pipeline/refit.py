"""Refits inside fine-tuning: the actor cloned again on every label the run has gathered.

Every ``every`` guided episodes the actor is fitted by behaviour cloning (Eq. 5 on the guide's
labels, ``Transitions.guide_action``) to the demonstrations plus every step a guide labelled in
the run so far - DAgger's round (Ross et al., 2011) inside the online stage, starting from the
current actor. One TD3 update per step moves the actor by a small, decaying step on a batch
that is mostly unlabelled; a refit fits the labels of the states the actor drives into.
The critics are untouched; the target actor is reset to the refitted one, and the actor's
Adam moments are cleared (they belong to the weights before).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from tqdm import tqdm

from pipeline.offline_data import Transitions, concatenate, with_speed_labels
from pipeline.pretrain import BC_LR, bc_step
from policies.networks import make_actor


@dataclass
class RefitConfig:
    """When and how hard the actor is cloned again on the run's labels."""

    every: int = 0
    """Guided episodes between refits (0 - never, Algorithm 1's online stage as written)."""
    steps: int = 4000
    """Behaviour-cloning steps per refit (batch ``batch_size``)."""
    lr: float | None = None
    """Adam learning rate of a refit (default - ``pipeline.pretrain.BC_LR``, cloning's)."""
    batch_size: int = 128
    """Labelled samples per step."""
    shift: int = 4
    """Random translation of pixel states by up to this many pixels (pretraining's; objects -
    none)."""
    scratch: bool = False
    """Start each refit from freshly initialised weights (DAgger's new policy each round), not
    from the current actor."""
    final_steps: int | None = None
    """Steps of the run's last refit, whose actor the run delivers (default - ``steps``). The
    refits before it only steer which states the next episodes label, and can be shorter."""
    final_scratch: bool | None = None
    """Whether the run's last refit starts from fresh weights (default - ``scratch``)."""

    def for_refit(self, final: bool) -> RefitConfig:
        """The settings of one refit: the last one's where they are set."""
        if not final:
            return self
        steps = self.steps if self.final_steps is None else self.final_steps
        scratch = self.scratch if self.final_scratch is None else self.final_scratch
        return replace(self, steps=steps, scratch=scratch)


class LabelStore:
    """The labelled states a refit clones: the demonstrations, then each labelled step of the
    run (the guide's takeovers; with ``label_every_step``, every guided step), each with the
    states of its counterfactual speed labels (``with_speed_labels``)."""

    def __init__(self) -> None:
        self._parts: list[Transitions] = []

    def add(self, data: Transitions) -> None:
        labelled = with_speed_labels(data)
        if len(labelled):
            self._parts.append(labelled)

    def __len__(self) -> int:
        return sum(len(part) for part in self._parts)

    def transitions(self) -> Transitions:
        if not self._parts:
            raise ValueError("no labelled states to refit the actor on")
        if len(self._parts) > 1:  # concatenate once, keep one part
            self._parts = [concatenate(self._parts)]
        return self._parts[0]


def refit(learner, labels: Transitions, config: RefitConfig, seed: int) -> dict:
    """Fit ``learner.actor`` to ``labels`` for ``config.steps`` steps; the target actor follows
    and the actor optimizer's moments are cleared. Returns the mean loss of the last tenth of
    the steps (``refit_loss``), the labelled samples (``refit_samples``) and the steps taken
    (``refit_steps``)."""
    actor = learner.actor
    if config.scratch:
        torch.manual_seed(seed)
        actor.load_state_dict(make_actor(actor.config).state_dict())
    lr = BC_LR[actor.config.kind] if config.lr is None else config.lr
    optimizer = torch.optim.Adam(actor.parameters(), lr=lr)
    rng = np.random.default_rng(seed)
    shifts = torch.Generator().manual_seed(seed)
    tail = max(1, config.steps // 10)
    losses = []
    actor.train()
    bar = tqdm(range(config.steps), desc=f"refit on {len(labels)} labels", leave=False)
    for _ in bar:
        rows = rng.integers(0, len(labels), size=config.batch_size)
        losses.append(bc_step(actor, optimizer, labels, rows, config.shift, shifts))
    actor.eval()
    learner.actor_target.load_state_dict(actor.state_dict())
    learner.actor_optimizer.state.clear()
    return {
        "refit_loss": float(np.mean(losses[-tail:])),
        "refit_samples": len(labels),
        "refit_steps": config.steps,
    }
