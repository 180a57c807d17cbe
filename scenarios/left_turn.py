"""Unprotected left turn at a busy unsignalised intersection, with pedestrians (paper IV-A-2).

The ego approaches from the south and turns left to the west exit. Its steering follows the
planned route; the agent works the pedal (negative = brake, positive = throttle). Pedestrians walk
over a crosswalk before the intersection and one on the exit road; cars come from every arm, drive
with short gaps and never yield to the ego (they still yield to each other and stop for
pedestrians in their lane). Success is only the real destination: the west exit, past its
crosswalk; highway-env's own ``has_arrived`` would accept any exit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from highway_env import utils
from highway_env.envs.intersection_env import IntersectionEnv
from highway_env.road.lane import AbstractLane
from highway_env.road.regulation import RegulatedRoad

from scenarios.base import DrivingScenario
from scenarios.config import CameraConfig
from scenarios.lane_search import LaneSearchNetwork, NeighbourSearchRoad
from scenarios.reward import Outcome
from scenarios.vehicles import AggressiveCar, PedalEgo, Pedestrian

EGO_ROUTE = (("o0", "ir0", 0), ("ir0", "il1", 0), ("il1", "o1", 0))
"""Incoming south lane -> left-turn arc -> west exit lane (highway-env intersection node names)."""


@dataclass(frozen=True)
class LeftTurnTraffic:
    """Traffic of one episode at density 1; counts and spawn rates scale with ``density``."""

    ego_start: tuple[float, float] = (76.0, 82.0)
    """Ego start, metres along the 100 m incoming lane (its end is the intersection entry)."""
    ego_speed: tuple[float, float] = (4.0, 7.0)
    """Initial ego speed [m/s]."""
    crosswalk_before_entry: float = 7.0
    """Distance from the south crosswalk to the intersection entry [m] (room for a car between)."""
    crosswalk_after_exit: float = 10.0
    """Distance from the intersection exit to the west crosswalk [m]."""
    destination: float = 16.0
    """Metres into the west exit lane that count as arrived (past the exit crosswalk)."""
    initial_vehicles: int = 4
    """Cars placed on the approaches before the episode starts."""
    spawn_rate: float = 0.25
    """New cars per second, over all approaches."""
    car_speed: tuple[float, float] = (7.0, 10.0)
    """Speed of the traffic [m/s]."""
    gridlock_timeout: float = 4.0
    """Seconds a car may stand still inside the box before it is cleared away."""
    pedestrians_per_crosswalk: int = 3
    """Pedestrians waiting at each of the two crosswalks at the start."""
    pedestrian_start: tuple[float, float] = (0.0, 4.0)
    """When each of the first pedestrians steps off the kerb [s]."""
    pedestrian_rate: float = 0.04
    """Pedestrians arriving per second at each crosswalk during the episode."""
    pedestrian_speed: tuple[float, float] = (1.1, 1.7)
    """Walking speed [m/s]."""


class LeftTurnRoad(NeighbourSearchRoad, RegulatedRoad):
    """highway-env's regulated road, except that nobody yields to the ego, plus pedestrians
    (lane searches: ``scenarios.lane_search``)."""

    def __init__(self, *args, ego_getter=None, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.ego_getter = ego_getter
        self.pedestrians: list[Pedestrian] = []
        self.ego_hit_pedestrian = False

    def enforce_road_rules(self) -> None:
        ego = self.ego_getter() if self.ego_getter else None
        vehicles = self.vehicles
        self.vehicles = [v for v in vehicles if v is not ego]
        try:
            super().enforce_road_rules()
        finally:
            self.vehicles = vehicles

    def neighbour_vehicles(self, vehicle, lane_index=None):
        # Only pedestrians on the carriageway can be a car's leader; leaving the ones on the
        # kerbs out of the search keeps pedestrians from slowing every IDM car's lookup.
        objects = self.objects
        self.objects = [p for p in self.pedestrians if p.on_carriageway()]
        try:
            return super().neighbour_vehicles(vehicle, lane_index)
        finally:
            self.objects = objects

    def step(self, dt: float) -> None:
        for pedestrian in self.pedestrians:
            pedestrian.step(dt)
        super().step(dt)
        ego = self.ego_getter() if self.ego_getter else None
        if ego is None or ego.crashed:
            return
        for pedestrian in self.pedestrians:
            if np.linalg.norm(pedestrian.position - ego.position) > ego.diagonal:
                continue
            if utils.are_polygons_intersecting(
                ego.polygon(), pedestrian.polygon(), np.zeros(2), np.zeros(2)
            )[0]:
                ego.crashed = True
                pedestrian.hit = True
                self.ego_hit_pedestrian = True
                return


class LeftTurnEnv(DrivingScenario):
    """``pta/LeftTurn-v0``: work the pedal through pedestrians and crossing traffic."""

    SCENARIO = "left_turn"
    TASK = "Turn left at the unsignalised intersection, yielding to pedestrians and traffic."
    ACTION_NAME = "pedal"
    COMFORT = "longitudinal_acceleration"
    camera = CameraConfig(
        width=160, height=90, scaling=2.0, centering=(0.5, 0.6), blind_spot=(0.0, 0.2, 0.25, 0.7)
    )
    """80 m x 45 m around the ego, world-aligned: at the entry line the crossing road shows 40 m
    to either side (4-6 s of its traffic) and the whole box and its far side ahead; pedestrians
    are 2-3 pixels. The paper's 80x45 frame at this reach would leave them one pixel, so the
    frame is twice the paper's each way (the actor's first convolution grows with it). The blind
    spot hides the west arm 20-40 m to the ego's left, where crossing cars come from."""
    traffic = LeftTurnTraffic()
    BOX_HALF_SIZE = 11.0
    """Half-size of highway-env's intersection box [m]."""

    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        # cars also look past a junction, so they see a car stopped just after it
        config.update({"duration": 35.0, "neighbour_vehicles_connected_lanes": True})
        return config

    def ego_class(self) -> type:
        return PedalEgo

    # --- scene ----------------------------------------------------------------------------------
    def _create_scene(self) -> None:
        t = self.traffic
        IntersectionEnv._make_road(self)  # highway-env's 4-way intersection geometry
        self.road = LeftTurnRoad(
            network=LaneSearchNetwork.of(self.road.network),
            np_random=self.np_random,
            ego_getter=lambda: self.vehicle,
        )
        self.controlled_vehicles = []
        for longitudinal in np.linspace(0.0, 80.0, self._scaled(t.initial_vehicles)):
            self._spawn_car(longitudinal + self.np_random.uniform(-5.0, 5.0))
        warmup = self.config["simulation_frequency"] * 3
        for _ in range(warmup):
            self.road.act()
            self.road.step(1 / self.config["simulation_frequency"])

        lane = self.road.network.get_lane(EGO_ROUTE[0])
        start = float(self.np_random.uniform(*t.ego_start))
        ego = PedalEgo(
            self.road,
            lane.position(start, 0.0),
            lane.heading_at(start),
            float(self.np_random.uniform(*t.ego_speed)),
        )
        ego.plan_route_to("o1")
        self.road.vehicles = [
            v for v in self.road.vehicles if np.linalg.norm(v.position - ego.position) > 15.0
        ]
        self.road.vehicles.append(ego)
        self.controlled_vehicles = [ego]
        self._route_offsets = self._lane_offsets()
        self._start_progress = start
        self._add_pedestrians()

    def _scaled(self, count: float) -> int:
        return int(np.floor(count * self.density + self.np_random.uniform()))

    def _lane_offsets(self) -> dict:
        offsets, total = {}, 0.0
        for index in EGO_ROUTE:
            offsets[index] = total
            total += self.road.network.get_lane(index).length
        return offsets

    def _spawn_car(self, longitudinal: float = 0.0):
        origin, destination = self.np_random.choice(4, size=2, replace=False)
        lane_index = (f"o{origin}", f"ir{origin}", 0)
        lane = self.road.network.get_lane(lane_index)
        position = lane.position(longitudinal, 0.0)
        others = [v.position for v in self.road.vehicles] + [
            p.position for p in getattr(self.road, "pedestrians", [])
        ]
        if any(np.linalg.norm(position - other) < 12.0 for other in others):
            return None
        speed = float(self.np_random.uniform(*self.traffic.car_speed))
        car = AggressiveCar(
            self.road, position, lane.heading_at(longitudinal), speed, target_speed=speed
        )
        car.plan_route_to(f"o{destination}")
        car.randomize_behavior()
        self.road.vehicles.append(car)
        return car

    def _crosswalks(self) -> list[tuple[tuple[float, float], tuple[float, float]]]:
        """Two crosswalks, as kerb-to-kerb segments: the south arm and the west arm."""
        half_road = AbstractLane.DEFAULT_WIDTH + Pedestrian.KERB  # a lane each way, kerbs
        south_y, west_x = self._crosswalk_lines()
        return [
            ((-half_road, south_y), (half_road, south_y)),
            ((west_x, -half_road), (west_x, half_road)),
        ]

    def _add_pedestrians(self) -> None:
        """A group waits to cross at each crosswalk at the start; more arrive during the episode."""
        self.road.pedestrians = []
        for crosswalk in self._crosswalks():
            for _ in range(self._scaled(self.traffic.pedestrians_per_crosswalk)):
                self._spawn_pedestrian(
                    crosswalk, wait=self.np_random.uniform(*self.traffic.pedestrian_start)
                )
        self.road.objects = list(self.road.pedestrians)

    def _spawn_pedestrian(self, crosswalk, wait: float) -> None:
        start, end = crosswalk if self.np_random.uniform() < 0.5 else crosswalk[::-1]
        pedestrian = Pedestrian(
            self.road,
            start,
            end,
            speed=self.np_random.uniform(*self.traffic.pedestrian_speed),
            wait=wait,
        )
        self.road.pedestrians.append(pedestrian)

    def _crosswalk_lines(self) -> tuple[float, float]:
        """y of the south crosswalk and x of the west crosswalk [m]."""
        entry = self.road.network.get_lane(EGO_ROUTE[0]).end
        exit_start = self.road.network.get_lane(EGO_ROUTE[2]).start
        return entry[1] + self.traffic.crosswalk_before_entry, exit_start[
            0
        ] - self.traffic.crosswalk_after_exit

    def crosswalk_positions(self) -> dict[str, float]:
        """Where the crosswalks cross the ego's route [m along the route from its first lane]."""
        south_y, west_x = self._crosswalk_lines()
        entry = self.road.network.get_lane(EGO_ROUTE[0]).end
        exit_start = self.road.network.get_lane(EGO_ROUTE[2]).start
        return {
            "south": self._route_offsets[EGO_ROUTE[1]] - (south_y - entry[1]),
            "west": self._route_offsets[EGO_ROUTE[2]] + (exit_start[0] - west_x),
        }

    def _after_simulation(self) -> None:
        dt = 1 / self.config["policy_frequency"]
        self._clear_traffic(dt)
        if self.np_random.uniform() < self.traffic.spawn_rate * self.density * dt:
            self._spawn_car()
        self.road.pedestrians = [p for p in self.road.pedestrians if not p.arrived]
        for crosswalk in self._crosswalks():
            if self.np_random.uniform() < self.traffic.pedestrian_rate * self.density * dt:
                self._spawn_pedestrian(crosswalk, wait=self.np_random.uniform(1.0, 3.0))
        self.road.objects = list(self.road.pedestrians)

    def _clear_traffic(self, dt: float) -> None:
        """Remove cars that left, crashed among themselves, or stand gridlocked in the box.

        highway-env's pairwise yielding can deadlock the box at this density; clearing it keeps
        every episode decided by the ego's driving rather than by a traffic jam it cannot see.
        """
        kept = []
        for vehicle in self.road.vehicles:
            if vehicle is self.vehicle:
                kept.append(vehicle)
                continue
            in_box = np.all(np.abs(vehicle.position) < self.BOX_HALF_SIZE)
            stopped = in_box and vehicle.speed < 0.5
            vehicle.stopped_for = getattr(vehicle, "stopped_for", 0.0) + dt if stopped else 0.0
            gone = self._has_left(vehicle) or vehicle.crashed and not self._touches_ego(vehicle)
            if not gone and vehicle.stopped_for < self.traffic.gridlock_timeout:
                kept.append(vehicle)
        self.road.vehicles = kept

    def _touches_ego(self, vehicle) -> bool:
        return bool(np.linalg.norm(vehicle.position - self.vehicle.position) < 6.0)

    @staticmethod
    def _has_left(vehicle) -> bool:
        lane_from, lane_to, _ = vehicle.lane_index
        return (
            lane_from.startswith("il")
            and lane_to.startswith("o")
            and vehicle.lane.local_coordinates(vehicle.position)[0] > 60.0
        ) or vehicle.route is None

    # --- geometry and outcome -------------------------------------------------------------------
    def _route_lane_index(self):
        index = self.vehicle.target_lane_index
        return index if index in self._route_offsets else None

    def _route_progress(self) -> float:
        index = self._route_lane_index()
        if index is None:
            return self._distance
        lane = self.road.network.get_lane(index)
        longitudinal = lane.local_coordinates(self.vehicle.position)[0]
        along = self._route_offsets[index] + np.clip(longitudinal, 0, lane.length)
        return float(max(along - self._start_progress, 0.0))

    def _route_frame(self) -> tuple[float, float]:
        index = self._route_lane_index() or self.vehicle.lane_index
        lane = self.road.network.get_lane(index)
        longitudinal, lateral = lane.local_coordinates(self.vehicle.position)
        heading_error = utils.wrap_to_pi(self.vehicle.heading - lane.heading_at(longitudinal))
        return float(heading_error), float(lateral)

    def route_length(self) -> float:
        return self._route_offsets[EGO_ROUTE[2]] + self.traffic.destination - self._start_progress

    def _outcome_flags(self) -> Outcome:
        ego = self.vehicle
        if ego.crashed:
            return Outcome(collision=True)
        _, lateral = self._route_frame()
        if self._route_lane_index() is None or abs(lateral) > AbstractLane.DEFAULT_WIDTH:
            return Outcome(route_off=True)
        if self._distance >= self.route_length():
            return Outcome(success=True)
        return Outcome()

    def _other_road_users(self) -> list:
        return [v for v in self.road.vehicles if v is not self.vehicle] + self.road.pedestrians

    def _scenario_info(self) -> dict:
        return {"hit_pedestrian": bool(self.road.ego_hit_pedestrian)}
