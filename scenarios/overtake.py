"""Continuous overtaking on a 3-lane highway (paper IV-A-1).

The ego starts in lane 1 (the rightmost) behind a slow group, must change to lane 2, drive on,
and change to lane 3 to pass a second slow group in lane 2. The destination is lane 3 at the end
of the route: reaching the end of the route in another lane is a wrong destination, not a success,
so a policy that never steers cannot succeed. IDM drives the ego's pedal; the agent steers.

Lanes are numbered as in the paper: 1 = rightmost (start), 3 = leftmost (destination). In
highway-env's coordinates the paper's lane k is lane index ``3 - k`` (y grows to the right).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env.road.road import RoadNetwork
from highway_env.utils import wrap_to_pi

from scenarios.base import DrivingScenario
from scenarios.config import CameraConfig
from scenarios.lane_search import LaneSearchNetwork, NeighbourSearchRoad
from scenarios.reward import Outcome
from scenarios.vehicles import Car, SteeredEgo, Truck


@dataclass(frozen=True)
class OvertakeTraffic:
    """Traffic of one episode at density 1; counts scale with ``density``."""

    route_length: float = 100.0
    """Start to destination line [m]; the paper's survival distances top out near 100 m."""
    ego_start_x: float = 60.0
    """Where the ego starts on the road [m]."""
    ego_speed: tuple[float, float] = (12.0, 15.0)
    """Initial ego speed range [m/s]."""
    slow_speed: tuple[float, float] = (6.5, 9.5)
    """Speed range of the two slow groups [m/s]."""
    first_group_gap: tuple[float, float] = (20.0, 30.0)
    """Distance from the ego to the first slow group's leader, lane 1 [m]."""
    second_group_gap: tuple[float, float] = (45.0, 60.0)
    """Distance from the ego to the second slow group's leader, lane 2 [m]."""
    group_size: int = 2
    """Vehicles per slow group at density 1 (the leader is always there)."""
    lane2_windows: tuple = (((-45.0, -25.0), (15.0, 18.0)),)
    """Lane-2 traffic at density 1 - one vehicle per ((from, to) [m] from the ego, speeds [m/s]).

    It comes from behind and passes the ego while the ego waits behind the first group."""
    lane3_windows: tuple = (((-70.0, -35.0), (18.0, 22.0)), ((5.0, 35.0), (18.0, 22.0)))
    """Lane-3 traffic at density 1, as ``lane2_windows`` - fast vehicles the ego must merge with."""
    truck_probability: float = 0.25
    """Chance that a generated vehicle is a truck rather than a car."""


class OvertakeEnv(DrivingScenario):
    """``pta/Overtake-v0``: steer through two lane changes; action = steering, negative = left."""

    SCENARIO = "overtake"
    TASK = "Overtake the slow vehicles: change from lane 1 to lane 2, then to lane 3."
    ACTION_NAME = "steering"
    COMFORT = "steering"
    LANES = 3
    camera = CameraConfig(scaling=1.75, centering=(0.3, 0.5), blind_spot=(0.0, 0.0, 0.22, 0.4))
    traffic = OvertakeTraffic()

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        # rear_vacancy: chance that each car coming from behind (the lane-2 and lane-3 windows
        # behind the ego) is left out of an episode, at any density. 0 (the default) keeps the
        # fixed counts, with which every training episode has both cars.
        config.update({"duration": 15.0, "rear_vacancy": 0.0})
        return config

    def ego_class(self) -> type:
        return SteeredEgo

    # --- scene ----------------------------------------------------------------------------------
    def _create_scene(self) -> None:
        t = self.traffic
        network = RoadNetwork.straight_road_network(
            self.LANES, length=t.ego_start_x + t.route_length + 300.0, speed_limit=30.0
        )
        self.road = NeighbourSearchRoad(
            network=LaneSearchNetwork.of(network), np_random=self.np_random
        )
        rng = self.np_random
        x0 = t.ego_start_x
        ego_lane = self.road.network.get_lane(("0", "1", self._lane_index(1)))
        ego = SteeredEgo(
            self.road, ego_lane.position(x0, 0.0), 0.0, float(rng.uniform(*t.ego_speed))
        )
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]

        occupied: dict[int, list[float]] = {1: [x0], 2: [], 3: []}
        self._add_group(1, x0 + rng.uniform(*t.first_group_gap), t.slow_speed, occupied)
        self._add_group(2, x0 + rng.uniform(*t.second_group_gap), t.slow_speed, occupied)
        vacancy = float(self.config["rear_vacancy"])
        for lane, windows in ((2, t.lane2_windows), (3, t.lane3_windows)):
            chosen = rng.permutation(len(windows))[: self._scaled(len(windows))]
            for index in sorted(chosen):
                (low, high), speeds = windows[index]
                if vacancy > 0.0 and high < 0.0 and rng.uniform() < vacancy:
                    continue  # drawn only when asked: the default episodes stay as they were
                x = x0 + rng.uniform(low, high)
                self._add_vehicle(lane, x, rng.uniform(*speeds), occupied, spacing=25.0)

    def _scaled(self, count: int) -> int:
        """A count at this density, rounded at random so fractional densities average out."""
        expected = count * self.density
        return int(np.floor(expected + self.np_random.uniform()))

    def _add_group(self, lane: int, leader_x: float, speeds, occupied) -> None:
        speed = float(self.np_random.uniform(*speeds))
        x = leader_x
        self._add_vehicle(lane, x, speed, occupied, force=True)
        for _ in range(max(self._scaled(self.traffic.group_size) - 1, 0)):
            x -= self.np_random.uniform(15.0, 22.0)
            if x < leader_x - 30.0:
                break
            self._add_vehicle(lane, x, speed * self.np_random.uniform(0.95, 1.05), occupied)

    def _add_vehicle(
        self, lane: int, x: float, speed: float, occupied, force=False, spacing=14.0
    ) -> None:
        if not force and any(abs(x - other) < spacing for other in occupied[lane]):
            return
        kind = Truck if self.np_random.uniform() < self.traffic.truck_probability else Car
        lane_obj = self.road.network.get_lane(("0", "1", self._lane_index(lane)))
        vehicle = kind(self.road, lane_obj.position(x, 0.0), 0.0, float(speed))
        vehicle.target_speed = float(speed)
        vehicle.enable_lane_change = False
        vehicle.randomize_behavior()
        self.road.vehicles.append(vehicle)
        occupied[lane].append(x)

    @classmethod
    def _lane_index(cls, paper_lane: int) -> int:
        return cls.LANES - paper_lane

    # --- geometry and outcome -------------------------------------------------------------------
    def paper_lane(self, vehicle=None) -> int:
        """The lane ``vehicle`` (default: the ego) is in, numbered as in the paper (1 = start,
        3 = destination)."""
        return self.LANES - (self.vehicle if vehicle is None else vehicle).lane_index[2]

    def lane_number(self) -> int:
        return self.paper_lane()

    def _route_progress(self) -> float:
        return float(max(self.vehicle.position[0] - self.traffic.ego_start_x, 0.0))

    def _route_frame(self) -> tuple[float, float]:
        lane = self.vehicle.lane
        _, lateral = lane.local_coordinates(self.vehicle.position)
        return float(wrap_to_pi(self.vehicle.heading)), float(lateral)

    def _outcome_flags(self) -> Outcome:
        ego = self.vehicle
        if ego.crashed:
            return Outcome(collision=True)
        if not ego.on_road or abs(wrap_to_pi(ego.heading)) > np.pi / 3:
            return Outcome(route_off=True)
        if self._distance >= self.traffic.route_length:
            if self.paper_lane() == self.LANES:
                return Outcome(success=True)
            return Outcome(wrong_destination=True)
        return Outcome()

    def _scenario_info(self) -> dict:
        return {"lane": self.paper_lane()}
