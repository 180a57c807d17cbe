"""Road users of the scenarios: the two ego vehicles, traffic types and pedestrians."""

from __future__ import annotations

import numpy as np
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.graphics import VehicleGraphics
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import RoadObject


class SteeredEgo(IDMVehicle):
    """Overtaking ego: the agent steers; IDM drives the pedal, following the leader in its lane."""

    MAX_STEERING = 0.15
    """Steering angle [rad] commanded by an action of +-1."""
    TARGET_SPEED = 20.0
    """IDM desired speed of the ego [m/s]."""

    def __init__(self, road, position, heading=0.0, speed=0.0, **kwargs) -> None:
        super().__init__(road, position, heading, speed, target_speed=self.TARGET_SPEED)
        self.enable_lane_change = False
        self.steering_command = 0.0
        self.color = VehicleGraphics.EGO_COLOR

    def command(self, steering: float) -> None:
        self.steering_command = steering

    def act(self, action=None) -> None:
        if self.crashed:
            Vehicle.act(self, {"steering": 0.0, "acceleration": 0.0})
            return
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = float(np.clip(self.acceleration(self, front, rear), -6.0, 3.0))
        Vehicle.act(
            self,
            {"steering": self.steering_command * self.MAX_STEERING, "acceleration": acceleration},
        )


class PedalEgo(ControlledVehicle):
    """Left-turn ego: its route is planned and steered for it; the agent works the pedal."""

    THROTTLE_MAX = 3.0
    """Acceleration [m/s^2] at full throttle (pedal +1)."""
    BRAKE_MAX = 6.0
    """Deceleration [m/s^2] at full brake (pedal -1)."""
    MAX_SPEED = 12.0
    MIN_SPEED = 0.0

    def __init__(self, road, position, heading=0.0, speed=0.0, **kwargs) -> None:
        super().__init__(road, position, heading, speed, **kwargs)
        self.pedal = 0.0
        self.color = VehicleGraphics.EGO_COLOR

    def command(self, pedal: float) -> None:
        self.pedal = pedal

    def pedal_acceleration(self, pedal: float) -> float:
        return pedal * (self.THROTTLE_MAX if pedal >= 0 else self.BRAKE_MAX)

    def act(self, action=None) -> None:
        if self.crashed:
            Vehicle.act(self, {"steering": 0.0, "acceleration": 0.0})
            return
        self.follow_road()
        Vehicle.act(
            self,
            {
                "steering": self.steering_control(self.target_lane_index),
                "acceleration": self.pedal_acceleration(self.pedal),
            },
        )

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:  # a brake stops the car; it never reverses
            self.speed = 0.0


class ForwardOnlyIDM(IDMVehicle):
    """IDM traffic that brakes to a stop but never reverses.

    highway-env lets a vehicle's speed go below zero (``MIN_SPEED = -40``), so an IDM car told
    to yield overshoots and backs up into the traffic behind it.
    """

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0.0:
            self.speed = 0.0


class Car(ForwardOnlyIDM):
    """An IDM-driven passenger car (5 m)."""

    LENGTH = 5.0
    WIDTH = 2.0


class Truck(ForwardOnlyIDM):
    """An IDM-driven truck (9 m)."""

    LENGTH = 9.0
    WIDTH = 2.5


class AggressiveCar(ForwardOnlyIDM):
    """Urban traffic that keeps short gaps and never yields to the ego (paper IV-A-2)."""

    LENGTH = 5.0
    WIDTH = 2.0
    DISTANCE_WANTED = 7.0  # centre to centre: a 5 m car plus a 2 m gap
    TIME_WANTED = 1.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0


class Pedestrian(RoadObject):
    """A person who waits at the kerb, then walks once over a crosswalk and leaves.

    The footprint is enlarged to 1.2 m so that a pedestrian covers at least two pixels of the
    80x45 camera. Pedestrians do not crash into cars; the scenario checks ego-pedestrian contact,
    and IDM traffic stops for a pedestrian in its lane as for any obstacle.
    """

    LENGTH = 1.2
    WIDTH = 1.2

    def __init__(self, road, start, end, speed: float, wait: float) -> None:
        self.start = np.asarray(start, dtype=float)
        self.end = np.asarray(end, dtype=float)
        self.walk_speed = float(speed)
        self.span = float(np.linalg.norm(self.end - self.start))
        self.axis = (self.end - self.start) / self.span
        self.along = 0.0
        self.wait = float(wait)
        self.arrived = False
        super().__init__(road, self.start, float(np.arctan2(self.axis[1], self.axis[0])), 0.0)
        self.collidable = False
        self.color = (250, 220, 40)

    KERB = 2.0
    """Width of the kerb at each end of the crosswalk [m]."""

    def on_carriageway(self) -> bool:
        return self.KERB < self.along < self.span - self.KERB

    def position_after(self, times: np.ndarray, kerb_pause: bool = True) -> np.ndarray:
        """Where the pedestrian will be after each of ``times`` seconds, (T, 2); with
        ``kerb_pause`` false, as if the pause at the kerb ended now."""
        wait = self.wait if kerb_pause else 0.0
        walked = np.maximum(times - wait, 0.0) * self.walk_speed
        along = np.clip(self.along + walked, 0.0, self.span)
        return self.start + self.axis * along[:, None]

    def step(self, dt: float) -> None:
        if self.wait > 0.0:
            self.wait -= dt
            self.speed = 0.0
            return
        self.speed = self.walk_speed
        self.along += self.walk_speed * dt
        if self.along >= self.span:
            self.along, self.arrived = self.span, True
        self.position = self.start + self.axis * self.along
