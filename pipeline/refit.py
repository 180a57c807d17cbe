"""Refits inside fine-tuning: the actor cloned again on every label the run has gathered.

``rounds`` times a run, evenly spaced over its guided episodes, the actor is fitted by
behaviour cloning (Eq. 5 on the guide's labels, ``Transitions.guide_action``) to the
demonstrations plus every step a guide labelled in the run so far - DAgger's round (Ross et
al., 2011) inside the online stage, starting from the current actor. One TD3 update per step
moves the actor by a small, decaying step on a batch that is mostly unlabelled; a refit fits the
labels of the states the actor drives into. The critics are untouched; the target actor is reset
to the refitted one, and the actor's Adam moments are cleared (they belong to the weights before).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from pipeline.offline_data import Transitions, concatenate, with_speed_labels
from pipeline.pretrain import BC_LR, bc_step
from policies.networks import make_actor

BATCH_SIZE = 128
"""Labelled samples per refit step (behaviour cloning's batch)."""
SHIFT = 4
"""Random translation of pixel states by up to this many pixels (pretraining's; objects -
none)."""


@dataclass
class RefitConfig:
    """How often and how hard the actor is cloned again on the run's labels."""

    rounds: int = 0
    """Refits per run, evenly spaced over the run's guided episodes (0 - never, Algorithm 1's
    online stage as written)."""
    steps: int = 4000
    """Behaviour-cloning steps of each refit before the last (batch ``BATCH_SIZE``, behaviour
    cloning's Adam rate), from the current actor."""
    final_steps: int | None = None
    """Steps of the run's last refit, whose actor the run delivers (None - ``steps``). The refits
    before it only steer which states the next episodes label, and can be shorter."""
    final_scratch: bool = False
    """Start the run's last refit from freshly initialised weights (DAgger's new policy), not
    from the current actor."""

    def every(self, guided_episodes: int) -> int:
        """Guided episodes between refits (0 - no refits)."""
        return max(1, guided_episodes // self.rounds) if self.rounds else 0

    def steps_of(self, final: bool) -> int:
        """The behaviour-cloning steps of a refit, the run's last (``final``) or another."""
        return self.steps if not final or self.final_steps is None else self.final_steps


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


def refit(learner, labels: Transitions, steps: int, scratch: bool, seed: int) -> dict:
    """Fit ``learner.actor`` to ``labels`` for ``steps`` steps, from fresh weights if ``scratch``
    (seeded by ``seed``, as the batches are); the target actor follows and the actor optimizer's
    moments are cleared. Returns the mean loss of the last tenth of the steps (``refit_loss``),
    the labelled samples (``refit_samples``) and the steps taken (``refit_steps``)."""
    actor = learner.actor
    if scratch:
        torch.manual_seed(seed)
        actor.load_state_dict(make_actor(actor.config).state_dict())
    optimizer = torch.optim.Adam(actor.parameters(), lr=BC_LR[actor.config.kind])
    rng = np.random.default_rng(seed)
    shifts = torch.Generator().manual_seed(seed)
    tail = max(1, steps // 10)
    losses = []
    actor.train()
    bar = tqdm(range(steps), desc=f"refit on {len(labels)} labels", leave=False)
    for _ in bar:
        rows = rng.integers(0, len(labels), size=BATCH_SIZE)
        losses.append(bc_step(actor, optimizer, labels, rows, SHIFT, shifts))
    actor.eval()
    learner.actor_target.load_state_dict(actor.state_dict())
    learner.actor_optimizer.state.clear()
    return {
        "refit_loss": float(np.mean(losses[-tail:])),
        "refit_samples": len(labels),
        "refit_steps": steps,
    }
