"""The paper's methods and each scenario's recipe, declared once.

Every consumer reads this module: ``make record``, ``make pretrain`` and ``make finetune`` take
their scenario's recipe as their defaults (an option given on the command line still wins, and
the run's ``config.json`` records the resolved result), the study (``evaluation.study``) passes
the stages only paths, seeds and budgets, and the report takes its rows, names and order from
:data:`TABLE_ROWS`.

A recipe is what the study trains with on one scenario: the policy state, how many
demonstrations, the training traffic, and the fine-tuning options that the scenario needs beyond
the loop's defaults. The numbers behind each choice are in docs/experiments.md.
"""

from __future__ import annotations

from dataclasses import dataclass

# --- the paper's methods (Section IV-D) ------------------------------------------------------


@dataclass(frozen=True)
class Method:
    """An RL method of Table II: a preset of the one fine-tuning loop (``pipeline.finetune``)."""

    paper_name: str
    """Its name in the paper's Table II."""
    policy: str
    """Actor - pta (Transformer-enabled) or cnn (none); on the object state :func:`actor_kind`."""
    init: str | None
    """The behaviour-cloned baseline it starts from (a key of :data:`BASELINES`), or None for a
    from-scratch actor."""
    guidance: bool
    """A guide may take over (Eq. 13); penalty at onset (Eq. 16); supervised actor term (Eq. 15)."""
    prioritized: bool
    """Prioritized replay favouring human-guided transitions (Hug-RL's mechanism)."""
    demonstrations: bool
    """Preload the demonstration dataset into the replay buffer (RLfD)."""

    @property
    def pretrained(self) -> bool:
        """Whether it fine-tunes a behaviour-cloned actor (``--init``)."""
        return self.init is not None


@dataclass(frozen=True)
class Baseline:
    """A behaviour-cloning row of Table II (Eq. 5 on the demonstrations, ``pipeline.pretrain``)."""

    paper_name: str
    """Its name in the paper's Table II."""
    policy: str
    """Actor - pta (TEBC) or cnn (BC); on the object state :func:`actor_kind`."""


METHODS = {
    "pta-rlhg": Method("PTA-RLHG", "pta", "tebc", guidance=True, prioritized=True,
                       demonstrations=False),
    "pta-rl": Method("PTA-RL", "pta", "tebc", guidance=False, prioritized=False,
                     demonstrations=False),
    "pa-rlhg": Method("PA-RLHG", "cnn", "bc", guidance=True, prioritized=True,
                      demonstrations=False),
    "hug-rl": Method("Hug-RL", "cnn", None, guidance=True, prioritized=True,
                     demonstrations=False),
    "rlfd": Method("RLfD", "cnn", None, guidance=False, prioritized=False, demonstrations=True),
    "td3": Method("Vanilla-RL (TD3)", "cnn", None, guidance=False, prioritized=False,
                  demonstrations=False),
}  # fmt: skip
"""The paper's RL methods, ``METHOD=`` of ``make finetune``."""

BASELINES = {"bc": Baseline("BC", "cnn"), "tebc": Baseline("TEBC", "pta")}
"""The paper's behaviour-cloning rows, ``POLICY=`` of ``make pretrain``."""

TABLE_ROWS = ("td3", "rlfd", "hug-rl", "bc", "tebc", "pa-rlhg", "pta-rl", "pta-rlhg")
"""Table II's rows, in the paper's order."""

PAPER_NAMES = {
    **{name: b.paper_name for name, b in BASELINES.items()},
    **{name: m.paper_name for name, m in METHODS.items()},
}
"""Each row's name in the paper."""

OBJECT_KIND = {"pta": "objects", "cnn": "pooled"}
"""The object-level actor of each pixel actor: the Transformer over the road users, or its
max-pooled baseline without a Transformer."""


def actor_kind(policy: str, observation: str) -> str:
    """The ``PolicyConfig.kind`` of a method's or baseline's actor (``policy``: pta or cnn) on
    ``observation`` (frames or objects)."""
    return policy if observation == "frames" else OBJECT_KIND[policy]


# --- the recipes -------------------------------------------------------------------------------


@dataclass(frozen=True)
class Recipe:
    """What the study trains with on one scenario, beyond the stages' own defaults."""

    demonstrations: int
    """Demonstration episodes recorded (``make record``'s default ``EPISODES``)."""
    observation: str = "objects"
    """The policy state of every actor - objects (the road users the frames show, a token each)
    or frames (two stacked grayscale frames)."""
    rear_vacancy: float = 0.0
    """Overtaking - chance that each car coming from behind is left out of a training episode
    (recording and fine-tuning)."""
    density_low: float | None = 0.5
    """Fine-tuning - each episode draws its density in [density_low, 1] (None - every episode at
    density 1). The demonstrations stay at density 1."""
    bc_steps: int = 4000
    """Behaviour-cloning gradient steps (batch 128)."""
    updates_per_step: float = 1.0
    """Fine-tuning's TD3 updates per step driven, every method."""
    guided_unguided_episodes: int | None = None
    """Guided methods - the unguided episodes at the end of a run (None - the loop's default:
    100, or the last fifth of shorter runs)."""
    guided_label_every_step: bool = False
    """Guided methods - the surrogate labels every step it watches, not only those it drives
    (a script's option: a person gives only takeovers)."""
    guided_danger_only: bool = False
    """Guided methods - the surrogate takes over only in danger."""
    guided_refits: int = 0
    """Guided methods - times a run clones its actor again on every label so far, evenly spaced
    over its guided episodes (``--refit.rounds``; 0 - never)."""
    refit_steps: int = 4000
    """Behaviour-cloning steps of each refit before the last."""
    refit_final_steps: int | None = None
    """Steps of the last refit, whose actor the run delivers (None - ``refit_steps``)."""
    refit_final_scratch: bool = False
    """Whether the last refit starts from fresh weights rather than the current actor."""

    def record_defaults(self) -> dict:
        """``pipeline.record``'s options that this recipe sets."""
        return {"episodes": self.demonstrations, "rear_vacancy": self.rear_vacancy}

    def pretrain_defaults(self, baseline: str) -> dict:
        """``pipeline.pretrain``'s options of the baseline ``baseline`` (bc or tebc)."""
        return {
            "policy": actor_kind(BASELINES[baseline].policy, self.observation),
            "steps": self.bc_steps,
        }

    def finetune_defaults(self, method: str) -> dict:
        """``pipeline.finetune``'s options of ``method`` on this recipe (nested as the config)."""
        options: dict = {
            "observation": self.observation,
            "rear_vacancy": self.rear_vacancy,
            "density_low": self.density_low,
            "updates_per_step": self.updates_per_step,
        }
        if not METHODS[method].guidance:
            return options
        options["unguided_episodes"] = self.guided_unguided_episodes
        options["surrogate"] = {
            "label_every_step": self.guided_label_every_step,
            "danger_only": self.guided_danger_only,
        }
        if self.guided_refits:
            options["refit"] = {
                "rounds": self.guided_refits,
                "steps": self.refit_steps,
                "final_steps": self.refit_final_steps,
                "final_scratch": self.refit_final_scratch,
            }
        return options


RECIPES = {
    "overtake": Recipe(demonstrations=20, rear_vacancy=0.3),
    "left_turn": Recipe(
        demonstrations=100,
        updates_per_step=0.1,
        guided_unguided_episodes=0,
        guided_label_every_step=True,
        guided_danger_only=True,
        guided_refits=3,
        refit_steps=4000,
        refit_final_steps=12000,
        refit_final_scratch=True,
    ),
}
"""Each scenario's recipe.

Overtaking: 20 demonstrations (under three minutes of driving) clone to a TEBC near 95% that
the guide's takeovers have something to correct; 100 clone to about 98%, leaving fine-tuning
nothing to show. Training traffic varies (a car from behind left out with chance 0.3, densities
in [0.5, 1]) so that the test's 60-80% lies inside it.

Left turn: the clone needs its 100 demonstrations. Guided runs follow a DAgger-like recipe: the
surrogate takes over only in danger and labels every step (also at other ego speeds, its
left-turn default ``speed_offsets``), so the agent drives into its own mistakes, labelled; three
times a run the actor is cloned again on every label and the demonstrations, the last time
afresh for 12000 steps (the actor the run delivers); no unguided tail. Every method makes one
TD3 update per ten steps."""


def recipe(scenario: str) -> Recipe:
    """The recipe of ``scenario``, or a one-line ``ValueError``."""
    if scenario not in RECIPES:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(RECIPES)}")
    return RECIPES[scenario]


def record_defaults(config) -> dict:
    """``pipeline.record``'s defaults from the recipe of ``config.scenario`` (for
    ``pipeline.cli.parse_with_defaults``)."""
    return recipe(config.scenario).record_defaults()


def finetune_defaults(config) -> dict:
    """``pipeline.finetune``'s defaults from the recipe of ``config.scenario`` for
    ``config.method`` (none for an unknown method, which the stage then refuses in one line)."""
    if config.method not in METHODS:
        return {}
    return recipe(config.scenario).finetune_defaults(config.method)
