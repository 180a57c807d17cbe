"""Several actors driving as one: the mean or median of their actions (not in the paper)."""

from __future__ import annotations

import torch
from torch import nn

from policies.networks import Actor

REDUCTIONS = ("mean", "median")


class EnsembleActor(nn.Module):
    """The mean or the median (per action component) of the actions of actors trained for the
    same scenario and action space. With three members the median follows the majority where
    two agree on a manoeuvre and the third does not; the mean lands between them."""

    def __init__(self, actors: list[Actor], reduce: str = "mean") -> None:
        super().__init__()
        if reduce not in REDUCTIONS:
            raise ValueError(f"reduce must be one of {REDUCTIONS}, got {reduce!r}")
        if not actors:
            raise ValueError("an ensemble needs at least one actor")
        first = actors[0].config
        for actor in actors[1:]:
            if (actor.config.scenario, actor.config.action_dim) != (
                first.scenario,
                first.action_dim,
            ):
                raise ValueError(
                    f"cannot average a {actor.config.scenario} actor (action_dim "
                    f"{actor.config.action_dim}) with a {first.scenario} one "
                    f"(action_dim {first.action_dim})"
                )
        self.actors = nn.ModuleList(actors)
        self.config = first
        self.reduce = reduce
        self.kind = f"{reduce} of " + "+".join(actor.config.kind for actor in actors)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        actions = torch.stack([actor(state) for actor in self.actors])
        return actions.mean(dim=0) if self.reduce == "mean" else actions.median(dim=0).values
