"""The learned perception stage: its geometry, its fit, its checkpoint, and policies that read
only the camera through it."""

import json

import gymnasium as gym
import numpy as np
import pytest
import torch

from evaluation.evaluate import EvaluateConfig, evaluate
from evaluation.perception_eval import PerceptionEvalConfig, evaluate_perception, match
from pipeline.agent import PolicyAgent
from pipeline.perception import (
    drive_frames,
    perception_config,
)
from pipeline.protocol import TEST_BLIND_SPOT, policy_options
from policies.checkpoint import CheckpointError, save_pretrained
from policies.config import PolicyConfig
from policies.networks import make_actor
from policies.perception import Tracker, decode, load_perception, targets
from scenarios import ENV_IDS
from scenarios.base import STATE_FIELDS


@pytest.mark.parametrize("scenario", ["overtake", "left_turn"])
def test_targets_decode_back_to_the_exact_rows(scenario):
    """Perfect heads give back the simulator's rows: the pixel geometry of targets and decode
    agree, road users half out of the frame included."""
    frames = drive_frames(scenario, [7], [1.0], [False], [0.0], progress=False)
    config = perception_config(scenario)
    objects, velocity = frames.objects[::5], frames.ego_velocity[::5]
    target = targets(objects, velocity, config)
    heatmap = np.full(target["heatmap"].shape, -10.0, np.float32)
    regression = np.zeros((len(objects), 4, *config.grid), np.float32)
    for (i, row, col), kind, offset, v, centre in zip(
        target["index"],
        target["kind"],
        target["offset"],
        target["velocity"],
        target["centre"],
        strict=True,
    ):
        if centre:
            heatmap[i, kind, row, col] = 10.0
        regression[i, :2, row, col] = offset
        regression[i, 2:, row, col] = v
    found = decode(
        torch.from_numpy(heatmap),
        torch.from_numpy(regression),
        torch.from_numpy(velocity / config.velocity_scale),
        config,
    ).numpy()
    shown = objects[:, :, 4] >= 0
    assert shown.sum() > 10
    for truth, rows in zip(objects, found, strict=True):
        t = truth[truth[:, 4] >= 0]
        f = rows[rows[:, 4] >= 0]
        # road users whose centres share a cell are one peak: each detection is one of them
        assert len(f) <= len(t)
        pairs = match(t * 40.0, f * 40.0, 0.01)
        assert len(pairs) == len(f)
        for i, j, _ in pairs:
            np.testing.assert_allclose(f[j, 2:], t[i, 2:], atol=1e-4)


def test_the_fit_learns_and_the_checkpoint_round_trips(overtake_perception, tmp_path):
    out, summary = overtake_perception
    curve = json.loads((out / "perception_train.json").read_text())["curve"]
    assert summary["frames"] > 100
    assert curve[-1]["heatmap"] < 0.5 * curve[0]["heatmap"]
    model = load_perception(out)
    frames = drive_frames("overtake", [123], [0.8], [False], [0.0], progress=False)
    states, speed = torch.from_numpy(frames.states[:8]), torch.from_numpy(frames.speed[:8])
    again = load_perception(out)
    assert torch.equal(model.detect(states, speed), again.detect(states, speed))
    (tmp_path / "config.json").write_text('{"format": "pta-rlhg-policy"}')
    with pytest.raises(CheckpointError, match="not a perception checkpoint"):
        load_perception(tmp_path)


def test_perception_eval_writes_metrics_and_a_picture(overtake_perception, tmp_path):
    out, _ = overtake_perception
    result = evaluate_perception(
        PerceptionEvalConfig(
            checkpoint=str(out), episodes=1, out=str(tmp_path), threads=1, progress=False
        )
    )
    saved = json.loads((tmp_path / "metrics.json").read_text())
    assert saved["kinds"]["car"]["road_users"] > 0
    assert 0.0 <= saved["kinds"]["car"]["recall"] <= 1.0
    assert (tmp_path / "detections.png").stat().st_size > 1000
    assert result["protocol"]["name"] == "test"


def test_a_learned_perception_agent_never_reads_the_object_list(overtake_perception):
    """On the real simulator, the object list replaced by garbage leaves a learned-perception
    agent's actions unchanged; the exact-perception agent (the control) changes."""
    out, _ = overtake_perception
    perception = load_perception(out)
    torch.manual_seed(1)
    config = PolicyConfig(
        scenario="overtake", kind="objects", **policy_options("objects", "overtake")
    )
    actor = make_actor(config).eval()
    env = gym.make(ENV_IDS["overtake"], density=1.0)
    rng = np.random.default_rng(0)
    learned, learned_garbage = (
        PolicyAgent(actor, perception=perception),
        PolicyAgent(actor, perception=perception),
    )
    exact, exact_garbage = PolicyAgent(actor), PolicyAgent(actor)
    observation, _ = env.reset(seed=11)
    differs = 0
    for _ in range(15):
        garbage = dict(
            observation, objects=rng.normal(0, 1, observation["objects"].shape).astype(np.float32)
        )
        a, b = learned(observation), learned_garbage(garbage)
        np.testing.assert_array_equal(a, b)
        differs += not np.array_equal(exact(observation), exact_garbage(garbage))
        observation, *_ = env.step(a)
    assert differs > 0
    env.close()


def test_evaluate_records_the_learned_perception(overtake_perception, tmp_path):
    out, _ = overtake_perception
    config = PolicyConfig(
        scenario="overtake", kind="objects", **policy_options("objects", "overtake")
    )
    checkpoint = save_pretrained(make_actor(config), tmp_path / "policy")
    result = evaluate(
        EvaluateConfig(
            checkpoint=str(checkpoint),
            episodes=1,
            seeds=1,
            out=str(tmp_path / "eval"),
            perception="learned",
            perception_model=str(out),
        )
    )
    assert result["protocol"]["perception"] == "learned"
    assert result["protocol"]["perception_model"] == str(out)
    with pytest.raises(ValueError, match="perception must be one of"):
        evaluate(
            EvaluateConfig(
                checkpoint=str(checkpoint),
                episodes=1,
                seeds=1,
                out=str(tmp_path / "e2"),
                perception="oracle",
            )
        )


def test_a_peak_a_cell_off_a_cars_centre_decodes_to_the_centre():
    """The regression targets of the cells around a car's centre point at the centre: a heatmap
    peak on any of them decodes to the exact row; each car weighs one in the loss."""
    frames = drive_frames("overtake", [7], [1.0], [False], [0.0], progress=False)
    config = perception_config("overtake")
    objects, velocity = frames.objects[::10], frames.ego_velocity[::10]
    target = targets(objects, velocity, config)
    cars = (target["kind"] == 0) & ~target["centre"]
    assert cars.sum() > 20
    regression = np.zeros((len(objects), 4, *config.grid), np.float32)
    for (i, row, col), offset, v in zip(
        target["index"], target["offset"], target["velocity"], strict=True
    ):
        regression[i, :2, row, col], regression[i, 2:, row, col] = offset, v
    for n in np.flatnonzero(cars)[:20]:
        i, row, col = target["index"][n]
        heatmap = np.full((1, 2, *config.grid), -30.0, np.float32)
        heatmap[0, 0, row, col] = 10.0
        found = decode(
            torch.from_numpy(heatmap),
            torch.from_numpy(regression[i : i + 1]),
            torch.from_numpy(velocity[i : i + 1] / config.velocity_scale),
            config,
        ).numpy()[0]
        truth = objects[i][objects[i][:, 4] == 0]
        assert np.abs(truth[:, :4] - found[0, :4]).sum(axis=1).min() < 1e-4
    per_car = np.zeros(len(objects))
    np.add.at(per_car, target["index"][:, 0], target["weight"] * (target["kind"] == 0))
    np.testing.assert_allclose(per_car, (objects[:, :, 4] == 0).sum(axis=1), rtol=1e-5)


def test_the_tracker_smooths_noisy_velocities_over_an_episode():
    """Exact positions with velocities 2 m/s off: the tracked velocities are far closer to the
    truth, and a reset forgets the last episode."""
    frames = drive_frames("left_turn", [3], [1.0], [False], [0.0], progress=False)
    config = perception_config("left_turn")
    tracker, rng = Tracker(config), np.random.default_rng(0)
    noisy_errors, tracked_errors = [], []
    for truth, ego in zip(frames.objects, frames.ego_velocity, strict=True):
        shown = truth[:, 4] >= 0
        noisy = truth.copy()
        noisy[shown, 2:4] += rng.normal(0.0, 0.2, (shown.sum(), 2))  # 2 m/s
        tracked = tracker(noisy, ego)
        noisy_errors += list(np.linalg.norm(noisy[shown, 2:4] - truth[shown, 2:4], axis=1))
        tracked_errors += list(np.linalg.norm(tracked[shown, 2:4] - truth[shown, 2:4], axis=1))
    assert len(noisy_errors) > 100
    assert np.median(tracked_errors) < 0.5 * np.median(noisy_errors)
    tracker.reset()
    assert len(tracker.kinds) == 0


def test_decode_merges_peaks_that_point_at_one_car_but_keeps_pedestrians_apart():
    config = perception_config("overtake")
    h, w = config.grid
    heatmap = torch.full((1, 2, h, w), -10.0)
    regression = torch.zeros((1, 4, h, w))
    # two car peaks 4 cells apart whose offsets both point at cell column 12
    heatmap[0, 0, 5, 10], regression[0, 0, 5, 10] = 9.0, 2.0
    heatmap[0, 0, 5, 14], regression[0, 0, 5, 14] = 8.0, -2.0
    # two pedestrians 2 cells (about 2 m) apart
    heatmap[0, 1, 15, 10] = heatmap[0, 1, 15, 12] = 9.0
    rows = decode(heatmap, regression, torch.zeros((1, 2)), config)[0].numpy()
    kinds = rows[rows[:, 4] >= 0, 4]
    assert (kinds == 0).sum() == 1
    assert (kinds == 1).sum() == 2


def test_two_pedestrians_a_metre_apart_decode_to_two():
    """Pedestrians walking a metre apart lie in adjacent cells: the weaker one's score is not a
    3x3 local maximum, and decoding keeps it all the same (every pedestrian cell above
    ``pedestrian_threshold``); a neighbour below the threshold adds nothing."""
    config = perception_config("left_turn")
    objects = np.zeros((1, config.rows, 5), np.float32)
    objects[..., 4] = -1.0
    places = [(5.0, 3.0), (6.0, 3.0), (-8.0, 4.0)]  # [m]: two a metre apart, one alone
    for n, (x, y) in enumerate(places):
        objects[0, n] = [x / config.position_scale, y / config.position_scale, 0.1, 0.0, 1.0]
    target = targets(objects, np.zeros((1, 2), np.float32), config)
    cells = [(row, col) for _, row, col in target["index"]]
    assert len(set(cells)) == 3 and abs(cells[0][1] - cells[1][1]) == 1, "adjacent cells"
    heatmap = torch.full((1, 2, *config.grid), -10.0)
    regression = torch.zeros((1, 4, *config.grid))
    for (row, col), score, offset, v in zip(
        cells, (3.0, 1.0, 3.0), target["offset"], target["velocity"], strict=True
    ):
        heatmap[0, 1, row, col] = score
        heatmap[0, 1, row + 1, col] = -0.5  # a neighbour at 0.38: under the threshold
        regression[0, :2, row, col] = torch.from_numpy(offset)
        regression[0, 2:, row, col] = torch.from_numpy(v)
    rows = decode(heatmap, regression, torch.zeros((1, 2)), config)[0].numpy()
    found = rows[rows[:, 4] == 1]
    assert len(found) == 3
    assert len(match(objects[0, :3] * 40.0, found * 40.0, 0.01)) == 3


def test_loading_a_perception_model_leaves_the_callers_random_draws(overtake_perception):
    """A stage that loads (or bundles) a perception model before it draws its networks' weights
    draws the same weights as without it: a run's seed means the same with either perception."""
    torch.manual_seed(3)
    plain = torch.rand(4)
    torch.manual_seed(3)
    load_perception(overtake_perception[0])
    assert torch.equal(torch.rand(4), plain)


@pytest.mark.parametrize("scenario", ["overtake", "left_turn"])
def test_the_protocol_frame_draws_every_listed_road_user(scenario):
    """Under the test protocol's blind spot the frame draws every listed road user, those that
    reach out of the blind spot included (drawn whole): a perfect detector of the frame can
    match ``exact``, short only of road users entering the frame's edge by under a pixel."""
    env = gym.make(ENV_IDS[scenario], density=1.0, blind_spot=TEST_BLIND_SPOT)
    observation, _ = env.reset(seed=4)
    scene, reaching = env.unwrapped, 0
    size = np.array([scene.camera.width, scene.camera.height])
    bx0, by0, bx1, by1 = scene._blind_spot_pixels()
    for _ in range(60):
        drawn = scene.drawn_road_users(observation["image"])
        for user, row in zip(scene._shown_road_users(), observation["objects"], strict=False):
            box = scene.footprint_box(user)
            shown = np.minimum(box[2:], size) - np.maximum(box[:2], 0.0)
            if (shown >= 1.0).all():
                assert any(np.array_equal(row, other) for other in drawn)
            x0, y0, x1, y1 = box
            reaching += bool(x0 < bx1 and y0 < by1 and x1 > bx0 and y1 > by0)
        observation, _, terminated, truncated, _ = env.step(np.zeros(1, np.float32))
        if terminated or truncated:
            break
    env.close()
    assert reaching > 0, "no road user reached out of the blind spot: the test saw no edge"


def test_the_settled_breakdown_keeps_exact_velocities_for_a_road_users_first_two_steps(
    overtake_perception,
):
    """``lab.perception_gap``'s ``settled`` mode: the exact rows, the detector's velocities only
    for road users the list has shown for two steps or more (``velocity`` gives them to all)."""
    from lab.perception_gap import BlendedAgent

    env = gym.make(ENV_IDS["overtake"], density=1.0, blind_spot=TEST_BLIND_SPOT)
    perception = load_perception(overtake_perception[0])
    agents = {m: BlendedAgent(None, perception, m, env=env) for m in ("settled", "velocity")}
    for agent in agents.values():
        agent.reset()
    observation, _ = env.reset(seed=2)
    differed = 0
    for step in range(6):
        truth = observation["objects"]
        state = agents["velocity"].frames(observation["image"])
        speed = float(observation["state"][STATE_FIELDS.index("speed")])
        found = perception.detect_numpy(state, speed)[0]
        settled = agents["settled"].rows(truth, found)
        velocity = agents["velocity"].rows(truth, found)
        np.testing.assert_array_equal(settled[:, :2], truth[:, :2])
        np.testing.assert_array_equal(settled, truth if step < 2 else velocity)
        differed += step >= 2 and bool((velocity != truth).any())
        observation, *_ = env.step(np.zeros(1, np.float32))
    env.close()
    assert differed > 0, "the detector's velocities never differed from the list's"
