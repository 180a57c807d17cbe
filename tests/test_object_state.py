"""The object-level policy state: what the scenarios report, what the datasets keep, what the
object-level actor learns from, on the real simulator."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import scenarios
from evaluation.learner_bench import OBJECTS_PRESENT, bench_learner
from evaluation.report import discover
from pipeline.agent import PolicyAgent
from pipeline.dataset import features_for
from pipeline.finetune import FinetuneConfig, finetune
from pipeline.offline_data import load_transitions
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.record import RecordConfig, record
from pipeline.replay import ReplayBuffer
from pipeline.rollout import run_episode
from policies.checkpoint import load_policy
from policies.config import PolicyConfig
from policies.networks import make_actor, make_critic
from policies.td3 import TD3Config, TD3Learner
from scenarios.base import ROAD_USER_ROWS, STATE_FIELDS
from scenarios.experts import LeftTurnExpert, make_expert, ways_out
from scenarios.state import object_state


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "left_turn-demos"
    record(RecordConfig(scenario="left_turn", episodes=3, dataset=str(root), seed=3))
    return root


def _drive(env, steps: int, pedal: float = 0.3) -> dict:
    obs = None
    for _ in range(steps):
        obs, *_ = env.step(np.array([pedal], np.float32))
    return obs


@pytest.mark.parametrize("blind_spot", [False, "road_users"])
def test_objects_list_exactly_the_road_users_the_frame_shows(blind_spot):
    env = gym.make(scenarios.ENV_IDS["left_turn"], blind_spot=blind_spot)
    env.reset(seed=11)
    seen_some = False
    for _ in range(6):
        obs = _drive(env, 5)
        base = env.unwrapped
        ego = base.vehicle.position
        shown = [u for u in base._other_road_users() if base.camera_shows(u)]
        rows = obs["objects"][obs["objects"][:, 4] >= 0]
        assert len(rows) == min(len(shown), ROAD_USER_ROWS)
        expected = sorted(((u.position - ego) / 40.0).tolist() for u in shown)
        np.testing.assert_allclose(sorted(rows[:, :2].tolist()), expected, atol=1e-5)
        distances = np.hypot(rows[:, 0], rows[:, 1])
        assert (np.diff(distances) >= 0).all(), "nearest first"
        seen_some |= len(rows) > 0
    assert seen_some
    env.close()


def test_the_blind_spot_hides_road_users_from_the_object_list():
    views = {}
    for blind_spot in (False, "road_users"):
        env = gym.make(scenarios.ENV_IDS["left_turn"], blind_spot=blind_spot)
        env.reset(seed=5)
        counts = [int((_drive(env, 2)["objects"][:, 4] >= 0).sum()) for _ in range(40)]
        views[blind_spot] = counts
        env.close()
    assert all(h <= s for h, s in zip(views["road_users"], views[False], strict=True))
    assert sum(views["road_users"]) < sum(views[False])


def test_object_state_puts_the_ego_first():
    env = gym.make(scenarios.ENV_IDS["overtake"])
    obs, _ = env.reset(seed=0)
    state = object_state(obs["objects"], obs["state"])
    assert state.shape == (1 + ROAD_USER_ROWS, 5) and state.dtype == np.float32
    assert state[0, 0] == pytest.approx(obs["state"][0] / 10.0)
    assert state[0, 4] == pytest.approx(1 / 3), "the ego's lane (1 of 3) closes its row"
    np.testing.assert_array_equal(state[1:], obs["objects"])
    batch = object_state(np.stack([obs["objects"]] * 3), np.stack([obs["state"]] * 3))
    np.testing.assert_array_equal(batch[1], state)
    env.close()


@pytest.mark.slow
def test_dataset_object_states_equal_the_simulator_ones(demos, replay_actor):
    transitions = load_transitions(demos, observation="objects")
    episode0 = transitions.select(transitions.episode_index == 0)
    actor = replay_actor(episode0.action, PolicyConfig(kind="objects", scenario="left_turn"))
    env = gym.make(scenarios.ENV_IDS["left_turn"])
    _, summary = run_episode(env, None, 0, seed=3, agent=PolicyAgent(actor))
    assert summary.steps == len(episode0)
    np.testing.assert_array_equal(np.stack(actor.states), episode0.state)
    np.testing.assert_array_equal(episode0.next_state[:-1], episode0.state[1:])
    env.close()


def test_the_lane_field_follows_the_ego_through_both_lane_changes():
    env = gym.make(scenarios.ENV_IDS["overtake"])
    obs, _ = env.reset(seed=0)
    expert = make_expert("overtake")
    lanes, done = [], False
    while not done:
        lane = float(obs["state"][STATE_FIELDS.index("lane")])
        if not lanes or lanes[-1] != lane:
            lanes.append(lane)
        obs, _, terminated, truncated, info = env.step(expert(env.unwrapped))
        done = terminated or truncated
    assert info["is_success"] and lanes == [1.0, 2.0, 3.0]
    env.close()


def _earlier_features(change: str) -> dict:
    """The dataset features of an earlier pta-rlhg: without the object list, or without the
    ego's lane in the state."""
    features = features_for("pedal")
    if change == "no objects":
        del features["observation.objects"]
    else:
        state = features["observation.state"]
        state["names"], state["shape"] = state["names"][:-1], (len(STATE_FIELDS) - 1,)
    return features


@pytest.mark.parametrize(
    "change, message",
    [("no objects", "no observation.objects"), ("no lane", "records the ego state")],
)
def test_a_dataset_recorded_earlier_is_refused_in_one_line(tmp_path, change, message):
    """A dataset recorded before the object-level state existed still loads for a pixel policy."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    features = _earlier_features(change)
    old = LeRobotDataset.create("local/old", 5, features=features, root=tmp_path / "old")
    for step in range(4):
        frame = {
            k: np.zeros(v["shape"], np.uint8 if v["dtype"] == "image" else v["dtype"])
            for k, v in features.items()
        }
        frame["next.done"] = np.array([step == 3])
        old.add_frame({**frame, "task": "left turn"})
    old.save_episode()
    old.finalize()
    assert len(load_transitions(tmp_path / "old")) == 4
    with pytest.raises(ValueError, match=message) as error:
        load_transitions(tmp_path / "old", observation="objects")
    assert "\n" not in str(error.value)


@pytest.mark.slow
def test_object_actor_and_critics_learn_on_the_recorded_states(demos, one_thread):
    data = load_transitions(demos, observation="objects")
    config = PolicyConfig(kind="objects", scenario="left_turn", d_model=32, layers=1)
    torch.manual_seed(0)  # the networks' initialisation, whatever tests ran before
    # gamma 0: the critics regress the recorded rewards, a fixed target they must fit
    learner = TD3Learner(make_actor(config), make_critic(config), TD3Config(seed=0, gamma=0.0))
    buffer = ReplayBuffer(len(data), state_shape=config.state_shape, state_dtype=np.float32, seed=0)
    buffer.add_batch(
        data.state,
        data.action,
        data.reward,
        data.next_state,
        data.done,
        data.is_intervention,
        data.policy_action,
    )
    batch = buffer.sample(len(data))
    before = [p.detach().clone() for p in learner.actor.parameters()]
    first = learner.update(batch)["critic_loss"]
    for _ in range(600):
        learner.update(buffer.sample(128))
    # Both critics' squared errors, against the best constant's (twice the rewards' variance):
    # 600 updates bring it to about a fifth of either (0.32-0.44 over initialisation seeds 0-3).
    constant = 2.0 * float(np.var(data.reward))
    last = learner.update(batch)["critic_loss"]
    assert last < 0.5 * first and last < 0.5 * constant, (first, constant, last)
    moved = [not torch.equal(a, b) for a, b in zip(before, learner.actor.parameters(), strict=True)]
    assert all(moved), "every actor parameter receives a gradient"
    action = learner.act(data.state[0])
    assert action.shape == (1,) and -1 <= action[0] <= 1


def test_replay_keeps_float_states_and_names_a_wrong_dtype():
    buffer = ReplayBuffer(4, state_shape=(17, 5), state_dtype=np.float32)
    state = np.full((17, 5), 0.25, np.float32)
    buffer.add(state, [0.1], 1.0, state, False, False, [0.1])
    np.testing.assert_array_equal(buffer.sample(1)["state"][0], state)
    with pytest.raises(ValueError, match="state must be float32"):
        buffer.add(state.astype(np.uint8), [0.1], 1.0, state, False, False, [0.1])


@pytest.mark.parametrize(
    "kind, method, report_name", [("objects", "pta-rlhg", "tebc"), ("pooled", "pa-rlhg", "bc")]
)
@pytest.mark.slow
def test_pretrain_and_finetune_an_object_level_policy(demos, tmp_path, kind, method, report_name):
    result = pretrain(
        PretrainConfig(
            dataset=str(demos),
            policy=kind,
            out=str(tmp_path / "bc"),
            steps=300,
            log_every=100,
            eval_episodes=2,
        )
    )
    assert result["final_train_loss"] < 0.5 * float(np.var(load_transitions(demos).action))
    actor = load_policy(tmp_path / "bc" / "pretrained_model", scenario="left_turn", kind=kind)
    assert actor.config.observation == "objects"
    assert len(actor.encoder.blocks) == (0 if kind == "pooled" else actor.config.layers)
    run = finetune(
        FinetuneConfig(
            scenario="left_turn",
            method=method,
            observation="objects",
            init=str(tmp_path / "bc"),
            demonstrations=str(demos),
            dataset=str(tmp_path / "online"),
            out=str(tmp_path / "ft"),
            episodes=2,
            learning_starts=32,
        )
    )
    assert run["episodes"] == 2
    tuned = load_policy(tmp_path / "ft" / "pretrained_model", kind=kind)
    assert len(tuned.encoder.blocks) == len(actor.encoder.blocks)
    online = load_transitions(tmp_path / "online", observation="objects")
    assert online.state.shape[1:] == (1 + ROAD_USER_ROWS, 5)
    methods = {run.folder.name: run.method for run in discover(tmp_path)}
    assert methods["bc"] == report_name, "the report names the clone by its actor"
    with pytest.raises(ValueError, match="unknown observation"):
        finetune(FinetuneConfig(scenario="left_turn", observation="lidar", out=str(tmp_path)))


def test_a_visible_demonstrator_predicts_only_from_what_frames_show():
    env = gym.make(scenarios.ENV_IDS["left_turn"])
    env.reset(seed=2)
    base = env.unwrapped
    car = next(v for v in base.road.vehicles if v is not base.vehicle)
    routes = ways_out(base.road.network, car.lane_index)
    assert len(routes) > 1 and all(r[0] == car.lane_index for r in routes)
    intent, visible = (LeftTurnExpert(prediction=p) for p in ("intent", "visible"))
    walker = base.road.pedestrians[0]
    walker.wait = 3.0
    times = np.array([1.0, 2.0])
    assert np.allclose(walker.position_after(times), walker.position)
    assert not np.allclose(walker.position_after(times, kerb_pause=False), walker.position)
    # every car has at least as many predicted futures as with its route known
    assert len(visible._predictions(base)[0]) > len(intent._predictions(base)[0])
    with pytest.raises(ValueError, match="prediction must be one of"):
        LeftTurnExpert(prediction="psychic")
    env.close()


def test_the_learner_bench_times_the_object_actor_on_recorded_states(demos, one_thread):
    data = load_transitions(demos, observation="objects")
    config = PolicyConfig(kind="objects", scenario="left_turn", d_model=32, layers=1)
    (row,) = bench_learner(1, 16, 0.05, configs={"objects": config}, objects_data=data)
    in_view = (data.state[:, 1:, -1] >= 0).sum(1)
    assert in_view.mean() < OBJECTS_PRESENT - 3, "recorded scenes show fewer than the random ones"
    assert in_view.min() <= row["tokens"] - 1 < OBJECTS_PRESENT
    assert row["bc_samples_per_s"] > 0 and row["td3_updates_per_s"] > 0
