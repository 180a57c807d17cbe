"""The road-user probe on the real simulator: a policy that reads its frames reacts when the
cars vanish from them, and nothing changes where the scenario has no pedestrians."""

from __future__ import annotations

import json

import numpy as np
import torch

from evaluation.road_user_probe import RoadUserProbeConfig, render_without, road_user_probe
from pipeline.protocol import frame_options
from policies.checkpoint import save_pretrained
from policies.config import PolicyConfig
from policies.networks import make_actor


def untrained_checkpoint(tmp_path, scenario):
    torch.manual_seed(0)
    actor = make_actor(PolicyConfig(kind="pta", scenario=scenario, **frame_options(scenario)))
    # a visible response: the default last layer starts the actor near the zero action
    torch.nn.init.normal_(actor.decoder[-1].weight, std=0.5)
    return save_pretrained(actor, tmp_path / "policy")


def test_an_actor_that_reads_its_frames_reacts_to_the_cars(tmp_path):
    out = tmp_path / "probe.json"
    config = RoadUserProbeConfig(
        checkpoint=str(untrained_checkpoint(tmp_path, "overtake")), episodes=1, out=str(out)
    )
    result = road_user_probe(config)
    assert result["scenario"] == "overtake" and result["steps"] > 10
    assert result["change_without_cars"] > 1e-3  # its pixels changed, so did its action
    assert result["change_without_pedestrians"] == 0.0  # overtaking has none to remove
    assert json.loads(out.read_text())["steps"] == result["steps"]


def test_removals_change_only_the_drawing():
    import gymnasium as gym

    import scenarios

    env = gym.make(scenarios.ENV_IDS["left_turn"], density=1.0)
    env.reset(seed=3)
    base = env.unwrapped
    seen = {"cars": False, "pedestrians": False}
    for _ in range(40):  # until both kinds of road user have been in view
        vehicles, objects = list(base.road.vehicles), list(base.road.objects)
        real = render_without(base, None)
        for removal in seen:
            seen[removal] |= bool((render_without(base, removal) != real).any())
        assert base.road.vehicles == vehicles and base.road.objects == objects
        assert np.array_equal(render_without(base, None), real)
        env.step(np.array([0.0], np.float32))
    assert all(seen.values()), seen


def test_an_object_level_policy_is_refused_in_one_line(tmp_path):
    import pytest

    from pipeline.protocol import policy_options

    config = PolicyConfig(
        kind="objects", scenario="left_turn", **policy_options("objects", "left_turn")
    )
    save_pretrained(make_actor(config), tmp_path / "objects")
    with pytest.raises(ValueError, match="object-level policy") as error:
        road_user_probe(RoadUserProbeConfig(checkpoint=str(tmp_path / "objects"), episodes=1))
    assert "\n" not in str(error.value)
