"""What the camera shows, the expert that sees only that, and the perception-bound probe."""

import csv
import json

import gymnasium as gym
import numpy as np
import pytest

from evaluation.perception_bound import ExpertSettings, PerceptionBoundConfig, perception_bound
from pipeline.protocol import TEST_SEED_BASE, evaluation_densities, evaluation_seeds
from scenarios import ENV_IDS
from scenarios.experts import OvertakeExpert


def _overtake_with_one_car(blind_spot):
    env = gym.make(ENV_IDS["overtake"], blind_spot=blind_spot)
    env.reset(seed=5)
    base = env.unwrapped
    car = next(v for v in base.road.vehicles if v is not base.vehicle)
    base.road.vehicles = [base.vehicle, car]
    car.heading = base.vehicle.heading
    return base, car


def _pixels_of(base, car, at):
    """Whether ``car`` placed ``at`` (metres from the ego) changes the camera frame."""
    car.position = base.vehicle.position + np.asarray(at, float)
    with_car = base.camera_image()
    base.road.vehicles = [base.vehicle]
    without = base.camera_image()
    base.road.vehicles = [base.vehicle, car]
    return bool((with_car != without).any())


# (metres ahead, metres to the right) of the ego; the overtaking camera sees ~14 m back, ~32 m
# ahead, and its blind spot hides ~4-14 m back on the left (paper lanes 2-3)
PLACES = [
    (10.0, -4.0),
    (25.0, 0.0),
    (-2.0, -4.0),
    (-9.0, -4.0),
    (-9.0, 4.0),
    (-25.0, -4.0),
    (45.0, 0.0),
]


@pytest.mark.parametrize("blind_spot", [False, "road_users"])
@pytest.mark.parametrize("at", PLACES)
def test_camera_shows_exactly_the_road_users_drawn_in_the_frame(blind_spot, at):
    base, car = _overtake_with_one_car(blind_spot)
    car.position = base.vehicle.position + np.asarray(at, float)
    assert base.camera_shows(car) == _pixels_of(base, car, at)


def test_the_blind_spot_hides_a_car_behind_left_and_the_frame_ends_behind_it():
    base, car = _overtake_with_one_car("road_users")
    car.position = base.vehicle.position + np.array([-9.0, -4.0])
    assert not base.camera_shows(car)
    base.blind_spot = False
    assert base.camera_shows(car)
    car.position = base.vehicle.position + np.array([-25.0, -4.0])
    assert not base.camera_shows(car)


def test_the_camera_expert_ignores_what_the_camera_misses():
    """A fast car 9 m behind in the target lane makes the gap unsafe; hidden in the blind spot,
    the camera expert accepts the gap, the full one still refuses it."""
    base, car = _overtake_with_one_car("road_users")
    target = base.paper_lane() + 1
    lane = base.road.network.get_lane(("0", "1", base.LANES - target))
    car.speed = base.vehicle.speed + 8.0
    full, camera = (OvertakeExpert(perception=p) for p in OvertakeExpert.PERCEPTIONS)
    lateral = lane.local_coordinates(base.vehicle.position)[1]
    car.position = base.vehicle.position + np.array([-2.5, -lateral])  # beside it, in view
    assert base.camera_shows(car)
    assert not camera.gap_is_safe(base, target)
    car.position = base.vehicle.position + np.array([-9.0, -lateral])  # into the blind spot
    assert not base.camera_shows(car)
    assert not full.gap_is_safe(base, target)
    assert camera.gap_is_safe(base, target)


def test_an_unknown_perception_is_refused():
    with pytest.raises(ValueError, match="perception must be one of"):
        OvertakeExpert(perception="lidar")
    with pytest.raises(ValueError, match="--perceptions"):
        perception_bound(PerceptionBoundConfig(perceptions=["lidar"], episodes=1, seeds=1))


def test_perception_bound_drives_the_validation_protocols_episodes_for_each_perception(tmp_path):
    result = perception_bound(PerceptionBoundConfig(episodes=3, seeds=2, out=str(tmp_path)))
    assert list(result["by_perception"]) == list(OvertakeExpert.PERCEPTIONS)
    assert all(m["episodes"] == 6 for m in result["by_perception"].values())
    with (tmp_path / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(OvertakeExpert.PERCEPTIONS) * 6
    protocol = [
        (reset_seed, round(density, 6))
        for seed in range(2)
        for reset_seed, density in zip(
            evaluation_seeds(seed, 3, "validation"),
            evaluation_densities(seed, 3, 0.6, 0.8, "validation"),
            strict=True,
        )
    ]
    assert all(reset_seed < TEST_SEED_BASE for reset_seed, _ in protocol), "a probe's episodes"
    for perception in OvertakeExpert.PERCEPTIONS:
        drove = [
            (int(r["seed"]), float(r["density"])) for r in rows if r["perception"] == perception
        ]
        assert drove == protocol, "the probe drives make evaluate PROTOCOL=validation's episodes"
    assert json.loads((tmp_path / "metrics.json").read_text())["driver"] == "scripted expert"


def test_the_probes_expert_settings_default_to_the_demonstrators():
    demonstrator = OvertakeExpert()
    for name, value in vars(ExpertSettings()).items():
        assert getattr(demonstrator, name) == value, name


def test_the_probe_checks_its_protocol_like_evaluate():
    with pytest.raises(ValueError, match="--blind_spot must be"):
        perception_bound(PerceptionBoundConfig(blind_spot="grey", episodes=1, seeds=1))
    with pytest.raises(ValueError, match="density_low <= density_high"):
        perception_bound(PerceptionBoundConfig(density_low=0.9, density_high=0.6, episodes=1))
