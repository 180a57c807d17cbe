"""The recipes: the paper's guided methods learn from takeovers only, in both scenarios and every
profile; the DAgger recipe is the ``dagger`` reference row's alone (the left turn)."""

from types import SimpleNamespace

import pytest

from evaluation.study import PROFILES, StudyConfig, plan, resolve
from guides.surrogate import DAGGER_SPEED_OFFSETS, SurrogateConfig
from pipeline.cli import parse_with_defaults
from pipeline.finetune import FinetuneConfig
from pipeline.recipes import (
    BEYOND_PAPER,
    METHODS,
    PAPER_NAMES,
    RECIPES,
    TABLE_ROWS,
    Guidance,
    finetune_defaults,
    recipe,
)
from pipeline.record import RecordConfig

PAPER_GUIDED = [m for m, spec in METHODS.items() if spec.guidance and m not in BEYOND_PAPER]


def resolved(scenario: str, method: str) -> FinetuneConfig:
    """The config ``make finetune SCENARIO=scenario METHOD=method`` runs with (no other option)."""
    args = [f"--scenario={scenario}", f"--method={method}"]
    return parse_with_defaults(FinetuneConfig, finetune_defaults, args)


def test_the_dagger_row_is_beyond_the_paper_and_last_in_table_ii():
    assert PAPER_GUIDED == ["pta-rlhg", "pa-rlhg", "hug-rl"]
    assert BEYOND_PAPER == ("dagger",) and TABLE_ROWS[-1] == "dagger"
    assert PAPER_NAMES["dagger"] == "DAgger (scripted labeller)"
    dagger = METHODS["dagger"]
    assert dagger.labeller and dagger.guidance and dagger.prioritized
    assert (dagger.policy, dagger.init, dagger.demonstrations) == ("pta", "tebc", False)
    assert [m for m, spec in METHODS.items() if spec.labeller] == ["dagger"]


@pytest.mark.parametrize("scenario", sorted(RECIPES))
@pytest.mark.parametrize("method", PAPER_GUIDED)
def test_the_papers_guided_methods_get_takeovers_only(scenario, method):
    options = recipe(scenario).finetune_defaults(method)
    assert options["surrogate"] == {"label_every_step": False, "danger_only": False,
                                    "speed_offsets": []}  # fmt: skip
    assert "refit" not in options and options["unguided_episodes"] is None
    assert options["updates_per_step"] == 1.0
    config = resolved(scenario, method)
    assert not config.surrogate.label_every_step and not config.surrogate.danger_only
    assert config.surrogate.speed_offsets == [] and config.refit.rounds == 0
    assert config.unguided_episodes is None and config.updates_per_step == 1.0


def test_the_dagger_row_keeps_the_left_turns_old_recipe():
    options = recipe("left_turn").finetune_defaults("dagger")
    assert options["surrogate"] == {"label_every_step": True, "danger_only": True,
                                    "speed_offsets": list(DAGGER_SPEED_OFFSETS)}  # fmt: skip
    assert options["refit"] == {"rounds": 3, "steps": 4000, "final_steps": 12000,
                                "final_scratch": True}  # fmt: skip
    assert options["unguided_episodes"] == 0 and options["updates_per_step"] == 0.1
    config = resolved("left_turn", "dagger")
    assert config.surrogate.label_every_step and config.surrogate.danger_only
    assert config.surrogate.speed_offsets == [-3.0, -1.5, 1.5, 3.0]
    assert (config.refit.rounds, config.refit.steps) == (3, 4000)
    assert (config.refit.final_steps, config.refit.final_scratch) == (12000, True)
    assert config.unguided_episodes == 0 and config.updates_per_step == 0.1
    # the command line still wins
    args = ["--scenario=left_turn", "--method=dagger", "--surrogate.speed_offsets=[]"]
    assert (
        parse_with_defaults(FinetuneConfig, finetune_defaults, args).surrogate.speed_offsets == []
    )


def test_the_dagger_row_has_no_recipe_on_overtaking():
    assert RECIPES["overtake"].dagger is None and not recipe("overtake").offers("dagger")
    with pytest.raises(ValueError, match="^dagger has no recipe on overtake$"):
        recipe("overtake").finetune_defaults("dagger")
    with pytest.raises(ValueError, match="^dagger has no recipe on overtake$"):
        finetune_defaults(SimpleNamespace(scenario="overtake", method="dagger"))


def test_unguided_methods_take_no_guidance_and_the_left_turn_updates_every_step():
    for scenario in RECIPES:
        for method in ("td3", "rlfd", "pta-rl"):
            options = recipe(scenario).finetune_defaults(method)
            assert "surrogate" not in options and "refit" not in options
            assert options["updates_per_step"] == 1.0
    assert RECIPES["overtake"].guided == Guidance()
    # the left turn's guided methods: takeovers only, with the critic's fixes of 2026-12-22
    assert RECIPES["left_turn"].guided == Guidance(
        takeover_margin=1.0, unguided_every=3, actor_lr=2e-4, w_intervention=0.03
    )
    config = resolved("left_turn", "pta-rlhg")
    assert (config.td3.takeover_margin, config.unguided_every) == (1.0, 3)
    assert (config.actor_lr, config.td3.w_intervention) == (2e-4, 0.03)
    assert resolved("overtake", "pta-rlhg").td3.takeover_margin == 0.0


def test_recordings_give_no_speed_labels_by_default():
    assert SurrogateConfig().speed_offsets == []
    assert RecordConfig(scenario="left_turn").surrogate.speed_offsets == []


def test_every_profile_runs_dagger_on_the_left_turn_only():
    for name, profile in PROFILES.items():
        runs = {t.name for t in plan(*resolve(StudyConfig(profile=name))) if t.resumable}
        dagger = {r for r in runs if "/dagger-" in r}
        if "dagger" in profile.methods and "left_turn" in profile.scenarios:
            assert dagger == {f"left_turn/dagger-s{s}" for s in profile.seeds}, name
        else:
            assert not dagger, name
    demo, _, _ = resolve(StudyConfig(profile="demo"))
    assert demo.methods == ("pta-rlhg",) and demo.baselines == ("tebc",)
    assert "dagger" in PROFILES["quick"].methods and "dagger" in PROFILES["paper"].methods
    with pytest.raises(ValueError, match="dagger has no recipe on overtake"):
        resolve(StudyConfig(scenarios=["overtake"], methods=["dagger"]))
