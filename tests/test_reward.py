"""The one reward definition: the environments' itemised reward, the constants each recorded
episode stores, and demonstrations refused under a reward that would reward them otherwise."""

import json

import gymnasium as gym
import numpy as np
import pytest

import scenarios
from guides import SurrogateHuman
from pipeline.dataset import scenario_features
from pipeline.offline_data import demonstrations, episode_summaries, load_transitions
from pipeline.record import RecordConfig, record
from pipeline.rollout import run_episode
from pipeline.session import make_training_env
from pipeline.writer import SUMMARIES, EpisodeWriter
from scenarios.config import RewardConfig
from scenarios.reward import TERMINALS, Outcome, constants_used, reward_terms

OTHER = RewardConfig(
    success=7.0,
    collision=-3.0,
    route_off=-4.0,
    wrong_destination=-2.0,
    speed_weight=0.03,
    steering_comfort_weight=0.7,
    acceleration_comfort_weight=0.3,
)
"""Constants unlike the defaults and unlike each other: a term that took the wrong one shows."""


def comfort_quantity(scenario: str, action: np.ndarray, info: dict) -> float:
    """What the comfort term penalises, from outside the environment: the executed (clipped,
    float32) steering command, or the step's longitudinal acceleration from ``info``."""
    if scenario == "overtake":
        return float(np.clip(np.float32(action[0]), -1.0, 1.0))
    return info["longitudinal_acceleration"]


@pytest.mark.parametrize("scenario", ["overtake", "left_turn"])
def test_the_environment_rewards_every_step_with_the_one_reward_function(scenario):
    env = gym.make(scenarios.ENV_IDS[scenario], reward=OTHER, frames=False)
    env.reset(seed=3)
    comfort = env.unwrapped.COMFORT
    rng = np.random.default_rng(0)
    for _ in range(40):
        action = rng.uniform(-1.3, 1.3, size=1)  # beyond [-1, 1] too: the clipped command counts
        _, reward, terminated, truncated, info = env.step(action)
        outcome = Outcome(**{t: info["is_success" if t == "success" else t] for t in TERMINALS})
        expected = reward_terms(
            OTHER, outcome, info["speed"], comfort, comfort_quantity(scenario, action, info)
        )
        assert info["reward_terms"] == expected  # exactly: the same float operations
        assert reward == float(sum(expected.values()))
        if terminated or truncated:
            break
    env.close()


def test_the_terminal_constants_go_to_their_terms():
    terms = reward_terms(OTHER, Outcome(wrong_destination=True), 10.0, "steering", -0.5)
    assert terms == {
        "success": 0.0,
        "collision": 0.0,
        "route_off": -2.0,
        "speed": 0.03 * 10.0,
        "comfort": -(0.7 * 0.5),
    }
    terms = reward_terms(OTHER, Outcome(collision=True), 4.0, "longitudinal_acceleration", -2.0)
    assert terms["collision"] == -3.0 and terms["comfort"] == -(0.3 * 2.0)


def test_an_episode_holds_the_constants_of_its_outcome_and_its_scenarios_weights():
    assert constants_used(OTHER, "steering", []) == {
        "speed_weight": 0.03,
        "steering_comfort_weight": 0.7,
    }
    assert constants_used(OTHER, "longitudinal_acceleration", ["collision"]) == {
        "collision": -3.0,
        "speed_weight": 0.03,
        "acceleration_comfort_weight": 0.3,
    }


@pytest.fixture(scope="module")
def default_demos(tmp_path_factory):
    """Two short overtaking demonstrations recorded by ``pipeline.record`` (default reward)."""
    root = tmp_path_factory.mktemp("data") / "overtake-demos"
    record(RecordConfig(scenario="overtake", episodes=2, dataset=str(root), duration=3.0))
    return root


def write_demonstrations(root, reward: RewardConfig, episodes: int = 1) -> list:
    """Demonstrations driven by the surrogate under ``reward`` and written as recording writes
    them (``pipeline.record``: the rollout's summary, tagged with the guide)."""
    env = make_training_env("overtake", 1.0, reward=reward)
    env.unwrapped.config["duration"] = 3.0
    guide, driven = SurrogateHuman("overtake"), []
    base = env.unwrapped
    fps = base.config["policy_frequency"]
    with EpisodeWriter(root, f"local/{root.name}", fps, scenario_features(env), base.TASK) as w:
        for k in range(episodes):
            frames, summary = run_episode(env, guide, k, seed=20 + k)
            w.write(frames, {**summary.__dict__, "guide": guide.kind, "surrogate": True})
            driven.append(frames)
    env.close()
    return driven


def test_recording_stores_the_reward_constants_with_every_episode(default_demos):
    rows = episode_summaries(default_demos)
    assert len(rows) == 2
    assert all(row["reward_config"] == RewardConfig().as_dict() for row in rows)


def test_a_default_load_is_unchanged_and_only_constants_the_rewards_hold_are_compared(
    default_demos,
):
    plain = demonstrations(default_demos, "objects")
    checked = demonstrations(default_demos, "objects", reward=RewardConfig())
    np.testing.assert_array_equal(checked.reward, plain.reward)
    np.testing.assert_array_equal(checked.state, plain.state)
    np.testing.assert_array_equal(
        plain.reward, load_transitions(default_demos, None, "objects").reward
    )
    ended = {t for row in episode_summaries(default_demos) for t in TERMINALS if row[t]}
    unused = {t: -99.0 for t in TERMINALS if t not in ended}
    assert unused, "the two demonstrations cannot end in every outcome"
    # the left turn's weight and the constants of outcomes no demonstration reached: same rewards
    same = RewardConfig(acceleration_comfort_weight=1.0, **unused)
    assert len(demonstrations(default_demos, "objects", reward=same)) == len(plain)


def test_demonstrations_are_refused_under_other_constants_with_the_fix(default_demos):
    with pytest.raises(ValueError) as refused:
        demonstrations(default_demos, "objects", reward=RewardConfig(speed_weight=0.02))
    message = str(refused.value)
    assert str(default_demos) in message and "\n" not in message
    assert "speed_weight=0.01" in message and "--reward.speed_weight=0.02" in message
    assert "drop the option" in message


def test_demonstrations_recorded_under_other_constants_load_only_under_them(tmp_path):
    root = tmp_path / "other-demos"
    reward = RewardConfig(success=5.0, speed_weight=0.02, steering_comfort_weight=0.5)
    driven = write_demonstrations(root, reward)
    assert episode_summaries(root)[0]["reward_config"] == reward.as_dict()
    loaded = demonstrations(root, "objects", reward=reward)
    np.testing.assert_array_equal(loaded.reward, np.float32([f.reward for f in driven[0]]))
    with pytest.raises(ValueError, match=r"speed_weight=0\.02, steering_comfort_weight=0\.5"):
        demonstrations(root, "objects", reward=RewardConfig())


def test_a_dataset_recorded_before_episodes_stored_their_constants_counts_as_default(tmp_path):
    root = tmp_path / "old-demos"
    write_demonstrations(root, RewardConfig())
    path = root / "meta" / SUMMARIES
    rows = [json.loads(line) for line in path.read_text().splitlines()]
    path.write_text(
        "".join(
            json.dumps({k: v for k, v in r.items() if k != "reward_config"}) + "\n" for r in rows
        )
    )
    assert len(demonstrations(root, "objects", reward=RewardConfig())) > 0
    with pytest.raises(ValueError, match="steering_comfort_weight=0.2, this run with"):
        demonstrations(root, "objects", reward=RewardConfig(steering_comfort_weight=0.1))
