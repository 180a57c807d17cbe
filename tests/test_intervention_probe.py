"""The intervention probe on real checkpoints: same episodes for each, takeovers where due."""

import json
from dataclasses import replace

import torch

from evaluation.intervention_probe import ProbeConfig, probe
from policies.checkpoint import save_pretrained
from policies.config import PolicyConfig
from policies.networks import make_actor


def never_steering_actor():
    actor = make_actor(PolicyConfig(kind="cnn"))
    with torch.no_grad():
        actor.decoder[-1].weight.zero_()
        actor.decoder[-1].bias.zero_()  # tanh(0): the steering stays centred
    return actor


def test_the_surrogate_takes_over_from_a_policy_that_never_changes_lane(tmp_path, one_thread):
    save_pretrained(never_steering_actor(), tmp_path / "still" / "pretrained_model")
    out = tmp_path / "probe.json"
    config = ProbeConfig(
        checkpoints=[str(tmp_path / "still")],
        episodes=2,
        exploration_noise=0.0,
        out=str(out),
    )
    (first,), (again,) = probe(config), probe(config)  # driven twice, in two calls
    # the expert steers into lane 2 at once; the agent holds 0: a disagreement every episode
    assert first["interventions"] >= first["episodes"]
    assert first["reasons"].get("disagreement", 0) >= 1
    assert sum(first["reasons"].values()) == first["interventions"]
    assert 0 < first["intervened_fraction"] <= 1
    assert "surrogate" in first["guide"]
    assert {k: v for k, v in first.items() if k != "checkpoint"} == {
        k: v for k, v in again.items() if k != "checkpoint"
    }, "every checkpoint meets the same episodes, noise and surrogate draws"
    written = json.loads(out.read_text())
    assert written["seeds"] == [1_900_000, 1_900_001], "the validation protocol's block 90"
    assert len(written["results"]) == 1
    _, reused = probe(replace(config, checkpoints=[str(tmp_path / "still")] * 2, out=None))
    assert reused == {**first, "same_as": first["checkpoint"]}, "equal weights: not driven again"
