"""The pruned lane searches answer exactly as highway-env's own, on both scenarios' roads."""

import gymnasium as gym
import numpy as np
import pytest
from highway_env.road.lane import CircularLane
from highway_env.road.road import Road, RoadNetwork

import scenarios
from scenarios.lane_search import LaneSearchNetwork, NeighbourSearchRoad, arc_box


def drive(name: str, seed: int, steps: int):
    """Yield the scenario's raw env after each of ``steps`` steps of a seeded random pedal."""
    env = gym.make(scenarios.ENV_IDS[name])
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for _ in range(steps):
        action = np.clip(rng.normal(0.2, 0.5, size=env.action_space.shape), -1, 1)
        _, _, terminated, truncated, _ = env.step(action.astype(np.float32))
        yield env.unwrapped
        if terminated or truncated:
            env.reset(seed=int(rng.integers(1 << 30)))
    env.close()


@pytest.mark.parametrize("name", ["left_turn", "overtake"])
def test_closest_lane_is_highway_envs(name):
    checked = 0
    for env in drive(name, seed=3, steps=40):
        network = env.road.network
        assert isinstance(network, LaneSearchNetwork)
        rng = np.random.default_rng(env.steps)
        users = env.road.vehicles
        # every vehicle where it is, and random points and headings around and far from them
        queries = [(v.position, v.heading) for v in users]
        for v in users:
            for _ in range(5):
                point = v.position + rng.normal(0.0, 8.0, size=2)
                queries.append((point, float(rng.uniform(-np.pi, np.pi))))
        queries.append((np.array([500.0, -300.0]), None))
        for position, heading in queries:
            expected = RoadNetwork.get_closest_lane_index(network, position, heading)
            assert network.get_closest_lane_index(position, heading) == expected
            checked += 1
    assert checked > 500


@pytest.mark.parametrize("name", ["left_turn", "overtake"])
def test_neighbours_are_highway_envs(name):
    checked = found = 0
    for env in drive(name, seed=5, steps=40):
        road = env.road
        assert isinstance(road, NeighbourSearchRoad)
        network = road.network
        others = [(a, b, 0) for a in network.graph for b in network.graph[a]][:6]
        for vehicle in road.vehicles:
            for lane_index in [vehicle.lane_index, *others]:
                # the pruned search against highway-env's, over the same road users (the left
                # turn's road also leaves the pedestrians on the kerb out, before either)
                got = NeighbourSearchRoad.neighbour_vehicles(road, vehicle, lane_index)
                expected = Road.neighbour_vehicles(road, vehicle, lane_index)
                assert got[0] is expected[0] and got[1] is expected[1]
                checked += 1
                found += (got[0] is not None) + (got[1] is not None)
        assert road.vehicles and all(hasattr(v, "position") for v in road.vehicles)
    assert checked > 500 and found > 100  # leaders and followers were there to find


def test_search_leaves_the_road_as_it_was():
    env = next(drive("left_turn", seed=1, steps=1))
    vehicles, objects = list(env.road.vehicles), list(env.road.objects)
    env.road.neighbour_vehicles(env.road.vehicles[0])
    assert env.road.vehicles == vehicles and env.road.objects == objects


def test_arc_box_holds_the_arc():
    for start, end in [(0.0, np.pi / 2), (np.pi, 1.5 * np.pi), (2.0, -1.0), (-3.0, 3.0)]:
        lane = CircularLane(np.array([3.0, -2.0]), 7.0, start, end, clockwise=end > start)
        x_min, y_min, x_max, y_max = arc_box(lane)
        for s in np.linspace(0.0, lane.length, 200):
            x, y = lane.position(s, 0.0)
            assert x_min - 1e-9 <= x <= x_max + 1e-9 and y_min - 1e-9 <= y <= y_max + 1e-9
        # tight: the box's sides are touched by the arc
        points = np.array([lane.position(s, 0.0) for s in np.linspace(0.0, lane.length, 2000)])
        assert np.allclose(points.min(axis=0), [x_min, y_min], atol=0.05)
        assert np.allclose(points.max(axis=0), [x_max, y_max], atol=0.05)
