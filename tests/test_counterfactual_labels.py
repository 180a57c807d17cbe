"""Counterfactual labels: the surrogate's pedal in the same scene at other ego speeds and places,
kept in the dataset and cloned as states of their own, on the real simulator and lerobot's
writer."""

import gymnasium as gym
import numpy as np
import pytest

import scenarios
from guides.base import PLACE_LABELS, SPEED_LABELS
from guides.surrogate import SurrogateConfig, SurrogateHuman
from pipeline.dataset import Frame, pad_place_labels, pad_speed_labels
from pipeline.offline_data import assemble, load_transitions, with_counterfactuals
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.record import RecordConfig, record
from pipeline.refit import LabelStore
from pipeline.rollout import run_episode
from scenarios.base import ROAD_USER_POSITION_SCALE
from scenarios.state import EGO_SCALES, object_state

SPEED = list(EGO_SCALES).index("speed")
DISTANCE = list(EGO_SCALES).index("distance")


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "left_turn-demos"
    record(RecordConfig(scenario="left_turn", episodes=2, dataset=str(root), seed=5))
    return root


def test_each_speed_label_is_the_experts_pedal_at_that_speed_and_the_scene_is_untouched():
    env = gym.make(scenarios.ENV_IDS["left_turn"], frames=False)
    env.reset(seed=5)
    surrogate = SurrogateHuman("left_turn", SurrogateConfig(place_offsets=[]))
    base = env.unwrapped
    checked = set()
    for step in range(60):
        decision = surrogate(env, None)
        rows = decision.speed_labels
        own = base.vehicle.speed
        assert rows is not None and 1 <= len(rows) <= SPEED_LABELS
        assert np.all(np.abs(rows[:, 0] - own) >= 0.5) and np.all(np.diff(rows[:, 0]) >= 0.5)
        assert np.all((rows[:, 0] >= 0) & (rows[:, 0] <= base.vehicle.MAX_SPEED))
        if step % 6 == 0:
            position = base.vehicle.position.copy()
            for speed, pedal in rows:
                base.vehicle.speed = float(speed)
                assert surrogate.expert(env)[0] == pytest.approx(pedal, abs=1e-6)
                checked.add(float(pedal))
            base.vehicle.speed = own
            assert np.array_equal(base.vehicle.position, position)
        env.step(decision.action)
    assert len(checked) > 1, "the labels differ with the speed somewhere in the episode"


def _moved(base, expert, shift):
    """The ego moved ``shift`` metres along its route as the expert's counterfactual moves it:
    by the route's own displacement and change of heading. Returns what to restore."""
    along, points, _ = expert._route_geometry(base)
    here = expert._ego_progress(base)
    delta = [
        np.interp(here + shift, along, points[:, i]) - np.interp(here, along, points[:, i])
        for i in range(3)
    ]
    saved = (base.vehicle.position.copy(), base.vehicle.heading)
    base.vehicle.position = saved[0] + np.array(delta[:2])
    base.vehicle.heading = saved[1] + delta[2]
    return saved


def test_each_place_label_is_the_experts_pedal_there_and_its_state_what_the_camera_reports():
    env = gym.make(scenarios.ENV_IDS["left_turn"], frames=False)
    obs, _ = env.reset(seed=7)
    # every road user known wherever the ego stands: the label is then the expert's own call there
    surrogate = SurrogateHuman("left_turn", SurrogateConfig(perception="full", speed_offsets=[]))
    base = env.unwrapped
    checked, compared = set(), 0
    for step in range(80):
        decision = surrogate(env, None)
        rows = decision.place_labels
        assert rows is not None and len(rows) <= PLACE_LABELS
        assert set(rows[:, 0]) <= {-4.0, -2.0, 2.0, 4.0}
        if step % 5 == 0 and len(rows):
            labelled = assemble(
                object_state(obs["objects"], obs["state"])[None],
                np.zeros(1, np.int64),
                "objects",
                action=decision.action[None],
                reward=[0.0],
                done=[False],
                is_intervention=[True],
                policy_action=decision.action[None],
                place_labels=pad_place_labels(rows)[None],
            )
            states = with_counterfactuals(labelled).state[1:]
            own = base.vehicle.position.copy()
            seen_here = [u for u in base._other_road_users() if base.camera_shows(u)]
            for (shift, dx, dy, pedal), state in zip(rows, states, strict=True):
                saved = _moved(base, surrogate.expert, float(shift))
                np.testing.assert_allclose(base.vehicle.position - own, (dx, dy), atol=1e-4)
                assert surrogate.expert(env)[0] == pytest.approx(pedal, abs=1e-5)
                checked.add(float(pedal))
                assert state[0, DISTANCE] * EGO_SCALES["distance"] == pytest.approx(
                    base._route_progress(), abs=0.3
                )
                offsets = state[1:][state[1:, -1] >= 0, :2] * ROAD_USER_POSITION_SCALE
                for user in filter(base.camera_shows, seen_here):  # still in the frame there
                    where = user.position - base.vehicle.position
                    assert np.linalg.norm(offsets - where, axis=1).min() < 1e-3
                    compared += 1
                base.vehicle.position, base.vehicle.heading = saved
            np.testing.assert_array_equal(base.vehicle.position, own)
        obs, *_ = env.step(decision.action)
    assert len(checked) > 1, "the labels differ with the place somewhere in the episode"
    assert compared > 10, "road users were compared"


def test_counterfactual_labels_change_nothing_the_episode_records():
    def drive(offsets):
        env = gym.make(scenarios.ENV_IDS["left_turn"], frames=False)
        config = SurrogateConfig(speed_offsets=offsets, place_offsets=offsets)
        guide = SurrogateHuman("left_turn", config)
        return run_episode(env, guide, 0, 11)[0]

    plain, labelled = drive([]), drive(None)
    assert len(plain) == len(labelled)
    for a, b in zip(plain, labelled, strict=True):
        np.testing.assert_array_equal(a.objects, b.objects)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.guide_action, b.guide_action)
    assert np.all(plain[0].speed_labels[:, 0] == -1), "no offsets - empty rows"
    assert any(np.any(f.speed_labels[:, 0] >= 0) for f in labelled)
    assert np.all(plain[0].place_labels == 0), "no offsets - empty rows"
    assert any(np.any(f.place_labels[:, 0] != 0) for f in labelled)


def test_offsets_are_checked():
    with pytest.raises(ValueError, match="overtaking steers"):
        SurrogateHuman("overtake", SurrogateConfig(speed_offsets=[2.0]))
    with pytest.raises(ValueError, match="overtaking steers"):
        SurrogateHuman("overtake", SurrogateConfig(place_offsets=[2.0]))
    with pytest.raises(ValueError, match="at most 4"):
        SurrogateHuman("left_turn", SurrogateConfig(place_offsets=[-3.0, -2.0, 1.0, 2.0, 3.0]))
    with pytest.raises(ValueError, match="must not hold 0"):
        SurrogateHuman("left_turn", SurrogateConfig(place_offsets=[0.0, 2.0]))
    assert SurrogateHuman("overtake").place_offsets == (), "overtaking gives none by default"
    with pytest.raises(ValueError, match="at most 4"):
        SurrogateHuman("left_turn", SurrogateConfig(speed_offsets=[-2.0, -1.0, 1.0, 2.0, 3.0]))
    assert SurrogateHuman("overtake").speed_offsets == (), "overtaking gives none by default"
    with pytest.raises(ValueError, match="at most 4"):
        pad_speed_labels(np.zeros((5, 2)))


def test_the_dataset_keeps_the_labels_and_cloning_makes_states_of_them(demos, tmp_path):
    data = load_transitions(demos, observation="objects")
    assert data.speed_labels.shape == (len(data), SPEED_LABELS, 2)
    present = data.speed_labels[:, :, 0] >= 0
    assert present.any(axis=1).mean() > 0.9, "a demonstration labels (nearly) every step"
    assert data.place_labels.shape == (len(data), PLACE_LABELS, 4)
    places = data.place_labels[:, :, 0] != 0
    assert places.any(axis=1).mean() > 0.9, "a demonstration labels (nearly) every step"
    cloned = with_counterfactuals(data)
    assert len(cloned) == len(data) + present.sum() + places.sum()
    extra = cloned.select(np.arange(len(data), len(data) + present.sum()))
    rows, slots = np.nonzero(present)
    np.testing.assert_allclose(
        extra.state[:, 0, SPEED] * EGO_SCALES["speed"], data.speed_labels[rows, slots, 0], rtol=1e-6
    )
    np.testing.assert_array_equal(extra.guide_action[:, 0], data.speed_labels[rows, slots, 1])
    unchanged = np.ones(extra.state.shape[1:], bool)
    unchanged[0, SPEED] = False
    np.testing.assert_array_equal(extra.state[:, unchanged], data.state[rows][:, unchanged])
    moved = cloned.select(np.arange(len(data) + present.sum(), len(cloned)))
    rows, slots = np.nonzero(places)
    np.testing.assert_array_equal(moved.guide_action[:, 0], data.place_labels[rows, slots, 3])
    np.testing.assert_allclose(
        (moved.state[:, 0, DISTANCE] - data.state[rows, 0, DISTANCE]) * EGO_SCALES["distance"],
        np.maximum(
            data.place_labels[rows, slots, 0],
            -data.state[rows, 0, DISTANCE] * EGO_SCALES["distance"],
        ),
        atol=1e-3,
    )
    np.testing.assert_array_equal(moved.state[:, 1:, 2:], data.state[rows][:, 1:, 2:])
    ego = np.arange(moved.state.shape[2]) != DISTANCE
    np.testing.assert_array_equal(moved.state[:, 0, ego], data.state[rows][:, 0, ego])
    frames = load_transitions(demos, observation="frames")
    assert len(with_counterfactuals(frames)) == len(frames), "a frame's place cannot be edited"

    store = LabelStore()
    store.add(data)
    assert len(store) == len(cloned)

    common = dict(dataset=str(demos), policy="objects", steps=2, eval_episodes=0, threads=1)
    on = pretrain(PretrainConfig(out=str(tmp_path / "on"), **common))
    off = pretrain(PretrainConfig(out=str(tmp_path / "off"), counterfactual_labels=False, **common))
    assert on["train_frames"] == off["train_frames"]
    assert on["counterfactual_states"] > on["train_frames"] and off["counterfactual_states"] == 0


def test_a_frame_without_counterfactual_labels_has_empty_rows():
    frame = Frame(
        image=np.zeros((2, 2, 3), np.uint8),
        state=np.zeros(9, np.float32),
        objects=np.zeros((16, 5), np.float32),
        action=np.zeros(1, np.float32),
        reward=0.0,
        done=False,
        is_intervention=False,
        policy_action=np.zeros(1, np.float32),
        collision=False,
        is_success=False,
        distance=0.0,
    )
    assert frame.speed_labels.shape == (SPEED_LABELS, 2) and np.all(frame.speed_labels[:, 0] == -1)
    assert frame.place_labels.shape == (PLACE_LABELS, 4) and np.all(frame.place_labels == 0)
