"""Demonstrations with the car pushed off the demonstrator's line (DART, Laskey et al. 2017).

A clone fitted on clean demonstrations has seen only the states its demonstrator drives
through; its first small error leads it where no label exists (covariate shift). DART's remedy
asks nothing a person cannot give: while the person demonstrates, the car executes their
command plus a slow random push, the person corrects for the push as they would for a gust or a
slippery road, and the dataset keeps what they *commanded* as the label
(``complementary_info.guide_action``) beside what the car did (``action``). The labels then
cover the states around the demonstrator's line, with the demonstrator's own corrections.

The push is piecewise constant: a draw of N(0, ``std``) held for ``hold`` steps (a white
perturbation at 5 Hz averages out before the car's speed moves). It acts only on
demonstrations, never on a step the agent drives or a takeover in fine-tuning.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from guides.base import GuideDecision


@dataclass
class PerturbConfig:
    """The push added to a demonstrator's executed action while recording."""

    std: float = 0.0
    """Std of each push, in action units ([-1, 1]); 0 - none (the default)."""
    hold: int = 5
    """Steps each push is held (5 - one second at the scenarios' 5 Hz)."""
    seed: int = 0
    """Seed of the pushes; each episode draws from its own stream (``seed``, episode index), so
    that an episode is the same whichever worker or session records it."""

    def __post_init__(self) -> None:
        if self.std < 0.0:
            raise ValueError(f"perturb.std must be non-negative, got {self.std}")
        if self.hold < 1:
            raise ValueError(f"perturb.hold must be at least 1 step, got {self.hold}")


class PerturbedGuide:
    """A guide whose demonstrations are executed with a held random push (DART).

    Everything but the demonstration's executed action is the wrapped guide's: its kind, its
    window, its takeovers (which are never pushed), its review of an episode.
    """

    def __init__(self, guide, config: PerturbConfig) -> None:
        self.guide, self.config = guide, config
        self.reset(0)

    def __getattr__(self, name: str):
        return getattr(self.guide, name)

    @property
    def settings(self) -> dict:
        c = self.config
        return {**self.guide.settings, "perturbation": {"std": c.std, "hold": c.hold}}

    def reset(self, episode: int) -> None:
        self.guide.reset(episode)
        self.rng = np.random.default_rng([self.config.seed, episode, 0xDA27])
        self.push = np.zeros(1, np.float32)
        self.steps = 0

    def __call__(self, env, agent_action: np.ndarray | None) -> GuideDecision:
        decision = self.guide(env, agent_action)
        if agent_action is not None or not decision.takeover:
            return decision
        if self.steps % self.config.hold == 0:
            shape = np.shape(decision.action)
            self.push = self.rng.normal(0.0, self.config.std, size=shape).astype(np.float32)
        self.steps += 1
        label = decision.label if decision.label is not None else decision.action
        executed = np.clip(decision.action + self.push, -1.0, 1.0).astype(np.float32)
        return replace(decision, action=executed, label=np.asarray(label, np.float32))
