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
    labeller: bool = False
    """The surrogate labels every step it watches, at counterfactual speeds too, and the actor
    is re-cloned on the labels: a scripted labeller's reference row, not the paper's method (a
    person gives only takeovers)."""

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
    "dagger": Method("DAgger (scripted labeller)", "pta", "tebc", guidance=True, prioritized=True,
                     demonstrations=False, labeller=True),
}  # fmt: skip
"""The RL methods, ``METHOD=`` of ``make finetune``: the paper's, and ``dagger``, a reference row
beyond it (:data:`BEYOND_PAPER`) that a script can give and a person cannot."""

BASELINES = {"bc": Baseline("BC", "cnn"), "tebc": Baseline("TEBC", "pta")}
"""The paper's behaviour-cloning rows, ``POLICY=`` of ``make pretrain``."""

TABLE_ROWS = ("td3", "rlfd", "hug-rl", "bc", "tebc", "pa-rlhg", "pta-rl", "pta-rlhg", "dagger")
"""Table II's rows: the paper's, in its order, then the rows beyond it (:data:`BEYOND_PAPER`)."""

BEYOND_PAPER = ("dagger",)
"""Rows of Table II that are not in the paper: reference methods, left out of the paper's
ordering check and of its comparison table."""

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
class Guidance:
    """How a guided method's runs are guided and re-cloned on one scenario."""

    unguided_episodes: int | None = None
    """The unguided episodes at the end of a run (None - the loop's default: 100, or the last
    fifth of shorter runs)."""
    label_every_step: bool = False
    """The surrogate labels every step it watches, not only those it drives (a script's option)."""
    danger_only: bool = False
    """The surrogate takes over only in danger."""
    speed_offsets: tuple[float, ...] = ()
    """The surrogate's counterfactual speed labels [m/s offsets] (``--surrogate.speed_offsets``)."""
    refits: int = 0
    """Times a run clones its actor again on every label so far (``--refit.rounds``; 0 - never)."""
    refit_steps: int = 4000
    """Behaviour-cloning steps of each refit before the last."""
    refit_final_steps: int | None = None
    """Steps of the last refit, whose actor the run delivers (None - ``refit_steps``)."""
    refit_final_scratch: bool = False
    """Whether the last refit starts from fresh weights rather than the current actor."""
    updates_per_step: float | None = None
    """TD3 updates per step driven (None - the recipe's ``updates_per_step``)."""
    takeover_margin: float = 0.0
    """The critic's takeover ranking: the guide's action valued at least this much above the
    agent's rejected one (``--td3.takeover_margin``; 0 - off)."""
    unguided_every: int = 0
    """Every this many episodes one runs without the guide (``--unguided_every``; 0 - none)."""
    actor_lr: float | None = None
    """Actor learning rate (``--actor_lr``; None - the loop's: 2e-5 for a pretrained actor)."""
    w_intervention: float | None = None
    """w_I of Eq. 15 (``--td3.w_intervention``; None - Hug-RL's 3)."""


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
    """Fine-tuning's TD3 updates per step driven, every method (unless its guidance says
    otherwise)."""
    guided: Guidance = Guidance()
    """The paper's guided methods (pta-rlhg, pa-rlhg, hug-rl): takeovers only."""
    dagger: Guidance | None = None
    """The ``dagger`` reference row's guidance (None - no such row on this scenario)."""

    def record_defaults(self) -> dict:
        """``pipeline.record``'s options that this recipe sets."""
        return {"episodes": self.demonstrations, "rear_vacancy": self.rear_vacancy}

    def pretrain_defaults(self, baseline: str) -> dict:
        """``pipeline.pretrain``'s options of the baseline ``baseline`` (bc or tebc)."""
        return {
            "policy": actor_kind(BASELINES[baseline].policy, self.observation),
            "steps": self.bc_steps,
        }

    def offers(self, method: str) -> bool:
        """Whether ``method`` has a recipe here (a labeller's row needs its ``dagger``)."""
        return not METHODS[method].labeller or self.dagger is not None

    def guidance(self, method: str) -> Guidance | None:
        """The guidance of ``method`` (None - an unguided method), or a one-line ``ValueError``
        for a labeller's row that this recipe has none for."""
        if not METHODS[method].guidance:
            return None
        if not METHODS[method].labeller:
            return self.guided
        if self.dagger is None:
            scenario = next((s for s, r in RECIPES.items() if r is self), "this scenario")
            raise ValueError(f"{method} has no recipe on {scenario}")
        return self.dagger

    def finetune_defaults(self, method: str) -> dict:
        """``pipeline.finetune``'s options of ``method`` on this recipe (nested as the config)."""
        guidance = self.guidance(method)
        options: dict = {
            "observation": self.observation,
            "rear_vacancy": self.rear_vacancy,
            "density_low": self.density_low,
            "updates_per_step": self.updates_per_step,
        }
        if guidance is None:
            return options
        if guidance.updates_per_step is not None:
            options["updates_per_step"] = guidance.updates_per_step
        options["unguided_episodes"] = guidance.unguided_episodes
        options["unguided_every"] = guidance.unguided_every
        options["td3"] = {"takeover_margin": guidance.takeover_margin}
        if guidance.w_intervention is not None:
            options["td3"]["w_intervention"] = guidance.w_intervention
        if guidance.actor_lr is not None:
            options["actor_lr"] = guidance.actor_lr
        options["surrogate"] = {
            "label_every_step": guidance.label_every_step,
            "danger_only": guidance.danger_only,
            "speed_offsets": list(guidance.speed_offsets),
        }
        if guidance.refits > 0:
            options["refit"] = {
                "rounds": guidance.refits,
                "steps": guidance.refit_steps,
                "final_steps": guidance.refit_final_steps,
                "final_scratch": guidance.refit_final_scratch,
            }
        return options


RECIPES = {
    "overtake": Recipe(demonstrations=20, rear_vacancy=0.3),
    "left_turn": Recipe(
        demonstrations=100,
        updates_per_step=1.0,
        guided=Guidance(  # takeovers only, the loop's unguided tail
            takeover_margin=1.0, unguided_every=3, actor_lr=2e-4, w_intervention=0.03
        ),
        dagger=Guidance(
            unguided_episodes=0,
            label_every_step=True,
            danger_only=True,
            speed_offsets=(-3.0, -1.5, 1.5, 3.0),
            refits=3,
            refit_steps=4000,
            refit_final_steps=12000,
            refit_final_scratch=True,
            updates_per_step=0.1,
        ),
    ),
}
"""Each scenario's recipe. On both, the paper's guided methods (PTA-RLHG, PA-RLHG, Hug-RL) learn
from the guide's takeovers only, with the loop's unguided tail: what a person can give.

Overtaking: 20 demonstrations (under three minutes of driving) clone to a TEBC near 95% that
the guide's takeovers have something to correct; 100 clone to about 98%, leaving fine-tuning
nothing to show. Training traffic varies (a car from behind left out with chance 0.3, densities
in [0.5, 1]) so that the test's 60-80% lies inside it. No ``dagger`` row.

Left turn: the clone needs its 100 demonstrations; every method makes one TD3 update per step
driven. The ``dagger`` reference row (beyond the paper) keeps the DAgger-like recipe the guided
methods once followed, which a script can give and a person cannot: the surrogate takes over
only in danger and labels every step, also at other ego speeds (``DAGGER_SPEED_OFFSETS`` of
``guides.surrogate``), so the agent drives into its own mistakes, labelled; three times a run
the actor is cloned again on every label and the demonstrations, the last time afresh for 12000
steps (the actor the run delivers); no unguided tail; one TD3 update per ten steps."""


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
