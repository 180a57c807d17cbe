"""Counterfactual speed labels: the surrogate's pedal in the same scene at other ego speeds, kept in
the dataset and cloned as states of their own, on the real simulator and lerobot's writer."""

import gymnasium as gym
import numpy as np
import pytest

import scenarios
from guides.base import SPEED_LABELS
from guides.surrogate import DAGGER_SPEED_OFFSETS, SurrogateConfig, SurrogateHuman
from pipeline.dataset import Frame, pad_speed_labels
from pipeline.offline_data import load_transitions, with_speed_labels
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.record import RecordConfig, record
from pipeline.refit import LabelStore
from pipeline.rollout import run_episode
from scenarios.state import EGO_SCALES

SPEED = list(EGO_SCALES).index("speed")


def labelling() -> SurrogateConfig:
    """The surrogate of the DAgger reference row: counterfactual speed labels (no default gives
    them)."""
    return SurrogateConfig(speed_offsets=list(DAGGER_SPEED_OFFSETS))


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "left_turn-demos"
    record(
        RecordConfig(
            scenario="left_turn", episodes=2, dataset=str(root), seed=5, surrogate=labelling()
        )
    )
    return root


def test_each_speed_label_is_the_experts_pedal_at_that_speed_and_the_scene_is_untouched():
    env = gym.make(scenarios.ENV_IDS["left_turn"], frames=False)
    env.reset(seed=5)
    surrogate = SurrogateHuman("left_turn", labelling())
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


@pytest.mark.slow
def test_speed_labels_change_nothing_the_episode_records():
    def drive(offsets):
        env = gym.make(scenarios.ENV_IDS["left_turn"], frames=False)
        guide = SurrogateHuman("left_turn", SurrogateConfig(speed_offsets=offsets))
        return run_episode(env, guide, 0, 11)[0]

    plain, labelled = drive([]), drive(list(DAGGER_SPEED_OFFSETS))
    assert len(plain) == len(labelled)
    for a, b in zip(plain, labelled, strict=True):
        np.testing.assert_array_equal(a.objects, b.objects)
        np.testing.assert_array_equal(a.action, b.action)
        np.testing.assert_array_equal(a.guide_action, b.guide_action)
    assert np.all(plain[0].speed_labels[:, 0] == -1), "no offsets - empty rows"
    assert any(np.any(f.speed_labels[:, 0] >= 0) for f in labelled)


def test_speed_offsets_are_checked():
    with pytest.raises(ValueError, match="overtaking steers"):
        SurrogateHuman("overtake", SurrogateConfig(speed_offsets=[2.0]))
    with pytest.raises(ValueError, match="at most 4"):
        SurrogateHuman("left_turn", SurrogateConfig(speed_offsets=[-2.0, -1.0, 1.0, 2.0, 3.0]))
    assert SurrogateHuman("overtake").speed_offsets == (), "overtaking gives none by default"
    assert SurrogateHuman("left_turn").speed_offsets == (), "nor the left turn (a person can't)"
    with pytest.raises(ValueError, match="at most 4"):
        pad_speed_labels(np.zeros((5, 2)))


@pytest.mark.slow
def test_the_dataset_keeps_the_labels_and_cloning_makes_states_of_them(demos, tmp_path):
    data = load_transitions(demos, observation="objects")
    assert data.speed_labels.shape == (len(data), SPEED_LABELS, 2)
    present = data.speed_labels[:, :, 0] >= 0
    assert present.any(axis=1).mean() > 0.9, "a demonstration labels (nearly) every step"
    cloned = with_speed_labels(data)
    assert len(cloned) == len(data) + present.sum()
    extra = cloned.select(np.arange(len(data), len(cloned)))
    rows, slots = np.nonzero(present)
    np.testing.assert_allclose(
        extra.state[:, 0, SPEED] * EGO_SCALES["speed"], data.speed_labels[rows, slots, 0], rtol=1e-6
    )
    np.testing.assert_array_equal(extra.guide_action[:, 0], data.speed_labels[rows, slots, 1])
    unchanged = np.ones(extra.state.shape[1:], bool)
    unchanged[0, SPEED] = False
    np.testing.assert_array_equal(extra.state[:, unchanged], data.state[rows][:, unchanged])
    frames = load_transitions(demos, observation="frames")
    assert len(with_speed_labels(frames)) == len(frames), "a frame's speed cannot be replaced"

    store = LabelStore()
    store.add(data)
    assert len(store) == len(cloned)

    common = dict(dataset=str(demos), policy="objects", steps=2, eval_episodes=0, threads=1)
    on = pretrain(PretrainConfig(out=str(tmp_path / "on"), **common))
    off = pretrain(PretrainConfig(out=str(tmp_path / "off"), speed_labels=False, **common))
    assert on["train_frames"] == off["train_frames"]
    assert on["speed_label_states"] > on["train_frames"] and off["speed_label_states"] == 0


def test_a_frame_without_speed_labels_has_empty_rows():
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
