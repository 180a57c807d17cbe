"""The two scenarios on the real highway-env simulator."""

import signal
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import scenarios
from scenarios.base import STATE_FIELDS
from scenarios.config import REWARD_TERMS, RewardConfig
from scenarios.left_turn import EGO_ROUTE
from scenarios.vehicles import Car, Pedestrian

IDS = list(scenarios.ENV_IDS.values())


def make(name: str, **kwargs):
    return gym.make(scenarios.ENV_IDS[name], **kwargs)


@pytest.mark.parametrize("env_id", IDS)
def test_env_checker_passes(env_id):
    env = gym.make(env_id)
    check_env(env.unwrapped, skip_render_check=True)


@pytest.mark.parametrize("env_id", IDS)
def test_observation_is_camera_and_documented_state(env_id):
    env = gym.make(env_id)
    obs, info = env.reset(seed=3)
    camera = env.unwrapped.camera
    assert obs["image"].shape == (camera.height, camera.width, 3)
    assert obs["image"].dtype == np.uint8
    assert obs["state"].shape == (len(STATE_FIELDS),) and obs["state"].dtype == np.float32
    assert obs["image"].std() > 0, "the camera renders a scene, not a blank frame"
    assert env.observation_space.contains(obs)
    for key in ("distance", "is_success", "collision", "route_off", "speed", "ttc"):
        assert key in info
    assert info["distance"] == 0.0


@pytest.mark.parametrize("env_id", IDS)
def test_same_seed_same_episode_other_seed_other_episode(env_id):
    def rollout(seed):
        env = gym.make(env_id)
        obs, _ = env.reset(seed=seed)
        frames, rewards = [obs["image"]], []
        for k in range(8):
            obs, reward, terminated, truncated, _ = env.step(np.array([0.3 * np.sin(k)]))
            frames.append(obs["image"])
            rewards.append(reward)
            if terminated or truncated:
                break
        return np.stack(frames), rewards

    a, b, c = rollout(11), rollout(11), rollout(12)
    np.testing.assert_array_equal(a[0], b[0])
    assert a[1] == b[1]
    assert not np.array_equal(a[0], c[0])


@pytest.mark.parametrize("env_id", IDS)
def test_bad_actions_and_options_are_clear_errors(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(np.array([np.nan]))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(2))
    with pytest.raises(TypeError, match="number"):
        env.step("left")
    with pytest.raises(TypeError, match="unknown option"):
        gym.make(env_id, traffic_density=0.7)
    with pytest.raises(ValueError, match="density"):
        gym.make(env_id, density=0.0)


@pytest.mark.parametrize("env_id", IDS)
def test_out_of_range_action_is_clipped(env_id):
    env = gym.make(env_id)
    env.reset(seed=0)
    obs, *_ = env.step(np.array([7.0]))
    assert obs["state"][STATE_FIELDS.index("last_action")] == pytest.approx(1.0)


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("mode", ["empty", "black"])
def test_blind_spot_hides_its_region_and_nothing_else(env_id, mode):
    def frame_after_20_steps(env):
        env.reset(seed=5)
        for _ in range(20):  # into the intersection, where the left-turn region shows road
            obs = env.step(np.array([0.6 if env_id == IDS[1] else 0.0]))[0]
        return obs["image"]

    plain = frame_after_20_steps(gym.make(env_id))
    blind = frame_after_20_steps(gym.make(env_id, blind_spot=mode))
    camera = gym.make(env_id).unwrapped.camera
    x0, y0, x1, y1 = camera.blind_spot
    h, w = camera.height, camera.width
    region = (slice(int(y0 * h), int(y1 * h)), slice(int(x0 * w), int(x1 * w)))
    fill = (0, 0, 0) if mode == "black" else camera.empty_colour
    assert (blind[region] == np.array(fill, np.uint8)).all()
    assert (plain[region] != np.array(fill, np.uint8)).any(), "the region shows something"
    outside = np.ones(plain.shape[:2], bool)
    outside[region] = False
    np.testing.assert_array_equal(plain[outside], blind[outside])


@pytest.mark.parametrize("env_id", IDS)
@pytest.mark.parametrize("mode", [True, "road_users"])
def test_the_road_users_blind_spot_drops_road_users_and_keeps_the_road(env_id, mode):
    """The protocol's blind spot: a road user wholly inside the region is not drawn (nor
    listed), the markings are; one that reaches out of it is drawn whole (and listed), so the
    frame draws what ``observation["objects"]`` holds."""
    env = gym.make(env_id, blind_spot=mode)
    base = env.unwrapped
    assert base.blind_spot == "road_users"
    camera = base.camera
    x0, y0, x1, y1 = camera.blind_spot
    h, w = camera.height, camera.width
    region = (slice(int(y0 * h), int(y1 * h)), slice(int(x0 * w), int(x1 * w)))
    env.reset(seed=5)
    for _ in range(20):  # into the intersection, where the left-turn region shows road
        env.step(np.array([0.6 if env_id == IDS[1] else 0.0]))
    other = next(v for v in base.road.vehicles if v is not base.vehicle)
    base.road.vehicles, base.road.objects = [base.vehicle, other], []
    # put a car where the region shows: its centre at the region's middle, in world metres
    centre_px = np.array([(x0 + x1) / 2 * w, (y0 + y1) / 2 * h])
    ego_px = np.array([camera.centering[0] * w, camera.centering[1] * h])
    other.position = base.vehicle.position + (centre_px - ego_px) / camera.scaling
    other.heading = base.vehicle.heading
    hidden = base.camera_image()
    assert not base.camera_shows(other)
    # then its front half a pixel past the region's right edge
    front = base.footprint_box(other)[2]
    other.position = other.position + np.array([(int(x1 * w) + 0.5 - front) / camera.scaling, 0])
    assert base.camera_shows(other)
    reaching = base.camera_image()
    base.blind_spot = False
    plain = base.camera_image()
    np.testing.assert_array_equal(reaching, plain)  # drawn whole, inside the region too
    assert (plain[region] != hidden[region]).any(), "the car shows in the region unhidden"
    base.road.vehicles = [base.vehicle]
    road_only = base.camera_image()
    np.testing.assert_array_equal(hidden, road_only)
    assert len(np.unique(road_only[region].reshape(-1, 3), axis=0)) > 1, "markings stay"


@pytest.mark.parametrize("env_id", IDS)
def test_the_empty_colour_is_the_bare_world_surface(env_id):
    image = gym.make(env_id).reset(seed=5)[0]["image"]
    colours, counts = np.unique(image.reshape(-1, 3), axis=0, return_counts=True)
    assert tuple(colours[counts.argmax()]) == gym.make(env_id).unwrapped.camera.empty_colour


@pytest.mark.parametrize("env_id", IDS)
def test_without_frames_the_image_is_black_and_the_episode_the_same(env_id):
    """``frames=False`` (drivers that read the object rows) skips the camera and nothing else:
    the same actions give the same states, road users, rewards and end."""
    runs = []
    for frames in (True, False):
        env = gym.make(env_id, blind_spot="road_users", frames=frames)
        obs, _ = env.reset(seed=11)
        steps, done, previous = [], False, obs
        while not done:
            action = np.array([0.4 if env_id == IDS[1] else 0.1 * np.sin(len(steps))], np.float32)
            obs, reward, terminated, truncated, _ = env.step(action)
            steps.append((obs["state"], obs["objects"], reward, obs["image"].any()))
            done = terminated or truncated
            assert not np.shares_memory(obs["image"], previous["image"])
            previous = obs
        runs.append(steps)
    drawn, black = runs
    assert len(drawn) == len(black) > 5
    for (s1, o1, r1, any1), (s2, o2, r2, any2) in zip(drawn, black, strict=True):
        np.testing.assert_array_equal(s1, s2)
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and any1 and not any2


def test_an_unknown_blind_spot_mode_is_refused():
    with pytest.raises(TypeError, match="blind_spot must be"):
        gym.make(IDS[0], blind_spot="grey")


@pytest.mark.parametrize("env_id", IDS)
def test_the_blind_spot_never_hides_the_ego(env_id):
    """The camera follows the ego, so its footprint sits at the centering point; the blind spot
    (paper V-A: a gap in perception) must not cover the car the policy steers."""
    env = gym.make(env_id)
    env.reset(seed=5)
    base = env.unwrapped
    camera, ego = base.camera, base.vehicle
    half = max(ego.LENGTH, ego.WIDTH) / 2 * camera.scaling
    cx, cy = camera.centering[0] * camera.width, camera.centering[1] * camera.height
    x0, y0, x1, y1 = camera.blind_spot
    x0, x1, y0, y1 = x0 * camera.width, x1 * camera.width, y0 * camera.height, y1 * camera.height
    overlaps = x0 < cx + half and cx - half < x1 and y0 < cy + half and cy - half < y1
    assert not overlaps


@pytest.mark.parametrize("name", ["overtake", "left_turn"])
def test_lower_density_means_fewer_road_users(name):
    def count(density):
        env = make(name, density=density)
        total = 0
        for seed in range(6):
            env.reset(seed=seed)
            road = env.unwrapped.road
            total += len(road.vehicles) + len(getattr(road, "pedestrians", []))
        return total

    assert count(0.5) < count(1.0)


@pytest.mark.parametrize("name", ["overtake", "left_turn"])
def test_density_low_draws_each_episodes_traffic_from_its_seed(name):
    varied = make(name, config={"density_low": 0.5})
    drawn = []
    for seed in range(8):
        _, info = varied.reset(seed=seed)
        drawn.append(info["density"])
        assert 0.5 <= info["density"] <= 1.0
    assert len(set(drawn)) == 8
    _, again = varied.reset(seed=3)
    assert again["density"] == drawn[3]
    # the default draws nothing: the same scene as an env that never heard of the option
    plain, default = make(name), make(name, config={"density_low": None})
    for env in (plain, default):
        _, info = env.reset(seed=5)
        assert info["density"] == 1.0
    positions = [
        [tuple(v.position) for v in env.unwrapped.road.vehicles] for env in (plain, default)
    ]
    assert positions[0] == positions[1]


@pytest.mark.parametrize("low", [0.0, 1.5, "0.5"])
def test_density_low_outside_0_density_is_refused(low):
    with pytest.raises(ValueError, match="density_low"):
        make("overtake", config={"density_low": low})


def test_timeout_truncates():
    env = make("overtake", config={"duration": 1.0})
    env.reset(seed=0)
    outcomes = []
    for _ in range(5):
        _, _, terminated, truncated, _ = env.step(np.zeros(1))
        outcomes.append((terminated, truncated))
    assert outcomes[-1] == (False, True)
    assert not any(t for _, t in outcomes[:-1])


# --- Overtake: constructed situations --------------------------------------------------------


def overtake_alone(seed=0, **options):
    env = make("overtake", **options)
    env.reset(seed=seed)
    base = env.unwrapped
    base.road.vehicles = [base.vehicle]
    return env, base


def put_ego(base, paper_lane: int, distance: float):
    lane = base.road.network.get_lane(("0", "1", base.LANES - paper_lane))
    x = base.traffic.ego_start_x + distance
    base.vehicle.position = lane.position(x, 0.0)
    base.vehicle.heading = 0.0
    base.vehicle.lane_index = ("0", "1", base.LANES - paper_lane)
    base.vehicle.lane = lane


def test_overtake_speed_and_comfort_terms():
    env, base = overtake_alone()
    _, reward, _, _, info = env.step(np.array([0.5]))
    terms = info["reward_terms"]
    assert set(terms) == set(REWARD_TERMS)
    r = RewardConfig()
    assert terms["speed"] == pytest.approx(r.speed_weight * info["speed"])
    assert terms["comfort"] == pytest.approx(-r.steering_comfort_weight * 0.5)
    assert reward == pytest.approx(sum(terms.values()))
    assert terms["success"] == terms["collision"] == terms["route_off"] == 0.0


def test_overtake_collision():
    env, base = overtake_alone()
    ego = base.vehicle
    blocker = Car(base.road, ego.position + np.array([4.0, 0.0]), 0.0, 0.0)
    blocker.target_speed = 0.0
    base.road.vehicles.append(blocker)
    _, _, terminated, _, info = env.step(np.zeros(1))
    assert terminated and info["collision"] and not info["is_success"]
    assert info["reward_terms"]["collision"] == RewardConfig().collision


def test_overtake_route_off_when_steering_off_the_road():
    env, _ = overtake_alone()
    for _ in range(40):
        _, _, terminated, _, info = env.step(np.array([1.0]))  # hard right, off lane 1
        if terminated:
            break
    assert info["route_off"] and not info["collision"]
    assert info["reward_terms"]["route_off"] == RewardConfig().route_off


def test_overtake_success_only_in_lane_3():
    env, base = overtake_alone()
    put_ego(base, paper_lane=3, distance=99.0)
    _, _, terminated, _, info = env.step(np.zeros(1))
    assert terminated and info["is_success"] and info["lane"] == 3
    assert info["reward_terms"]["success"] == RewardConfig().success

    env, base = overtake_alone()
    put_ego(base, paper_lane=2, distance=99.0)
    _, _, terminated, _, info = env.step(np.zeros(1))
    assert terminated and info["wrong_destination"] and not info["is_success"]
    assert info["reward_terms"]["success"] == 0.0
    assert info["reward_terms"]["route_off"] == 0.0  # the paper's reward names no penalty


def test_a_wrong_destination_penalty_lands_in_the_route_off_term():
    env, base = overtake_alone(reward=RewardConfig(wrong_destination=-7.0))
    put_ego(base, paper_lane=2, distance=99.0)
    _, reward, _, _, info = env.step(np.zeros(1))
    assert info["wrong_destination"] and info["reward_terms"]["route_off"] == -7.0
    assert reward == pytest.approx(sum(info["reward_terms"].values()))
    env, base = overtake_alone(reward=RewardConfig(wrong_destination=-7.0))
    put_ego(base, paper_lane=3, distance=99.0)
    _, _, _, _, info = env.step(np.zeros(1))
    assert info["is_success"] and info["reward_terms"]["route_off"] == 0.0


def test_overtake_never_steering_cannot_succeed():
    env = make("overtake")
    for seed in range(3):
        env.reset(seed=seed)
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(np.zeros(1))
            done = terminated or truncated
        assert not info["is_success"]
        assert info["lane"] == 1


# --- Left turn: constructed situations -------------------------------------------------------


def left_turn_alone(seed=0):
    env = make("left_turn")
    env.reset(seed=seed)
    base = env.unwrapped
    base.road.vehicles = [base.vehicle]
    base.road.pedestrians = []
    base.road.objects = []
    base.traffic = type(base.traffic)(spawn_rate=0.0, pedestrian_rate=0.0)
    return env, base


def test_left_turn_comfort_is_acceleration_penalty():
    env, base = left_turn_alone()
    _, _, _, _, info = env.step(np.array([1.0]))
    r = RewardConfig()
    acc = info["longitudinal_acceleration"]
    assert acc > 0
    assert info["reward_terms"]["comfort"] == pytest.approx(
        -r.acceleration_comfort_weight * abs(acc)
    )


def test_left_turn_hitting_a_pedestrian_is_a_collision():
    env, base = left_turn_alone()
    ego = base.vehicle
    ahead = ego.position + 4.0 * ego.direction
    walker = Pedestrian(base.road, ahead, ahead + np.array([0.0, 0.1]), speed=0.0, wait=100.0)
    base.road.pedestrians = [walker]
    base.road.objects = [walker]
    for _ in range(10):
        _, _, terminated, _, info = env.step(np.array([1.0]))
        if terminated:
            break
    assert info["collision"] and info["hit_pedestrian"]
    assert info["reward_terms"]["collision"] == RewardConfig().collision


def test_left_turn_braking_stops_without_reversing():
    env, base = left_turn_alone()
    for _ in range(15):
        obs, *_ = env.step(np.array([-1.0]))
    assert base.vehicle.speed == 0.0
    before = base.vehicle.position.copy()
    env.step(np.array([-1.0]))
    np.testing.assert_allclose(base.vehicle.position, before)


def test_left_turn_success_only_at_the_west_exit():
    env, base = left_turn_alone()
    done, info = False, {}
    while not done:
        _, _, terminated, truncated, info = env.step(np.array([0.5]))
        done = terminated or truncated
    assert info["is_success"], info
    assert base.vehicle.lane_index[:2] == EGO_ROUTE[2][:2]
    assert info["distance"] == pytest.approx(base.route_length(), abs=2.0)
    assert info["reward_terms"]["success"] == RewardConfig().success


def test_sigterm_stops_a_process_that_draws_the_camera():
    """SDL (the camera's renderer) would turn SIGTERM into a quit event nobody reads."""
    script = (
        "import sys, time, gymnasium as gym, numpy as np, scenarios\n"
        "env = gym.make(scenarios.ENV_IDS['left_turn'])\n"
        "env.reset(seed=0)\n"
        "env.step(np.zeros(1, np.float32))\n"
        "print('drawn', flush=True)\n"
        "time.sleep(60)\n"
    )
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == "drawn"
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=20) == -signal.SIGTERM
    finally:
        process.kill()
