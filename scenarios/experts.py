"""Scripted expert drivers that read the simulator's true state.

They are the stand-in demonstrators and the core of the surrogate human guide: not a person, and
every output built on them says so. Each expert is called with the (unwrapped or wrapped)
scenario environment and returns the action in [-1, 1] of shape (1,).
"""

from __future__ import annotations

import numpy as np
from highway_env.utils import wrap_to_pi

from scenarios.base import DrivingScenario
from scenarios.vehicles import PedalEgo, Pedestrian

PEDESTRIAN_HALF = Pedestrian.LENGTH / 2


def _unwrap(env) -> DrivingScenario:
    base = getattr(env, "unwrapped", env)
    if not isinstance(base, DrivingScenario):
        raise TypeError(f"an expert drives a pta scenario, got {type(base).__name__}")
    return base


def lane_keeping_steering(
    vehicle, lane, max_steering: float, tau_lateral=1.0, tau_heading=0.45, max_heading=0.12
):
    """Steering command in [-1, 1] that brings ``vehicle`` onto the centre line of ``lane``.

    A cascade like highway-env's ``steering_control``: lateral error -> heading reference ->
    yaw-rate -> steering angle, with gains softened for a 5 Hz controller and a smooth ride.
    ``max_heading`` caps the heading reference relative to the lane [rad]: how fast it crosses.
    """
    longitudinal, lateral = lane.local_coordinates(vehicle.position)
    speed = max(vehicle.speed, 1.0)
    lane_heading = lane.heading_at(longitudinal + speed * 0.3)
    heading_command = np.arcsin(np.clip(-lateral / tau_lateral / speed, -1, 1))
    heading_ref = lane_heading + np.clip(heading_command, -max_heading, max_heading)
    yaw_rate = wrap_to_pi(heading_ref - vehicle.heading) / tau_heading
    slip = np.arcsin(np.clip(vehicle.LENGTH / 2 / speed * yaw_rate, -1, 1))
    steering = np.arctan(2 * np.tan(slip))
    return float(np.clip(steering / max_steering, -1.0, 1.0))


PERCEPTIONS = ("full", "camera")
"""What an expert decides from: full, every road user (the simulator's state: how it
demonstrates); camera, only those the ego's camera frame shows at this step
(``DrivingScenario.camera_shows``, blind spot included: what a policy on its frames can know)."""


class OvertakeExpert:
    """Moves one lane left whenever the gaps in the next lane are safe, then keeps its lane.

    Gap acceptance: the bumper-to-bumper gap to the next lane's leader must exceed
    ``front_margin + front_headway * closing speed`` and the gap to its follower
    ``rear_margin + rear_headway * the follower's closing speed``. A change that becomes unsafe
    before the ego has crossed half-way is abandoned.

    ``perception`` says which vehicles the gaps are judged from: ``full``, every vehicle (the
    simulator's true state: the demonstrator and the surrogate human); ``camera``, only those the
    ego's camera frame shows at this step (``DrivingScenario.camera_shows``, blind spot included:
    what a policy on the current frames can know; the perception bound's diagnostic).
    While it moves across, its heading relative to the lane is capped at
    :data:`LANE_CHANGE_HEADING`.
    """

    PERCEPTIONS = PERCEPTIONS
    LANE_CHANGE_HEADING = 0.2
    """Heading cap of a lane change [rad]: at ~10 m/s about 2 s for one lane. Deciding from the
    camera, the expert then finishes every test-protocol episode (a slower change, 0.12, left it
    in lane 2 at the route's end in 7%)."""

    DRIFT_SPEED = 0.5
    """Lateral speed away from the target lane's centre above which :meth:`drifting` counts the
    ego as leaving it [m/s] (lane keeping's own sway stays below)."""

    def __init__(
        self,
        front_margin: float = 6.0,
        front_headway: float = 1.5,
        rear_margin: float = 5.0,
        rear_headway: float = 1.5,
        perception: str = "full",
    ) -> None:
        if perception not in self.PERCEPTIONS:
            raise ValueError(f"perception must be one of {self.PERCEPTIONS}, got {perception!r}")
        self.front_margin = front_margin
        self.front_headway = front_headway
        self.rear_margin = rear_margin
        self.rear_headway = rear_headway
        self.perception = perception
        self.target_lane: int | None = None

    def reset(self) -> None:
        self.target_lane = None

    def _known_vehicles(self, env) -> list[tuple[np.ndarray, float, float]]:
        """(position, speed, length) of every vehicle the expert knows of (``perception``)."""
        others = [v for v in env.road.vehicles if v is not env.vehicle]
        if self.perception == "camera":
            others = [v for v in others if env.camera_shows(v)]
        return [(v.position, v.speed, v.LENGTH) for v in others]

    def _lane(self, env, paper_lane: int):
        return env.road.network.get_lane(("0", "1", env.LANES - paper_lane))

    def gap_is_safe(self, env, paper_lane: int) -> bool:
        ego = env.vehicle
        lane = self._lane(env, paper_lane)
        s_ego = lane.local_coordinates(ego.position)[0]
        for position, speed, length in self._known_vehicles(env):
            s, lat = lane.local_coordinates(position)
            if abs(lat) > lane.width_at(s) / 2 + 0.5:
                continue
            gap = abs(s - s_ego) - (length + ego.LENGTH) / 2
            if s >= s_ego:
                closing = max(ego.speed - speed, 0.0)
                if gap < self.front_margin + self.front_headway * closing:
                    return False
            else:
                closing = max(speed - ego.speed, 0.0)
                if gap < self.rear_margin + self.rear_headway * closing:
                    return False
        return True

    def drifting(self, env, limit: float) -> bool:
        """Whether the ego is more than ``limit`` [m] from the centre of the lane this expert
        steers for and moving further away (faster than :data:`DRIFT_SPEED`): leaving the road
        or the route, not changing lane.

        Mid-change the ego is far from its old lane's centre while the expert holds the
        crossing heading with little steering; it is then closing on the target lane."""
        env = _unwrap(env)
        ego = env.vehicle
        target = env.paper_lane() if self.target_lane is None else self.target_lane
        lane = self._lane(env, target)
        longitudinal, lateral = lane.local_coordinates(ego.position)
        relative_heading = wrap_to_pi(ego.heading - lane.heading_at(longitudinal))
        away = ego.speed * np.sin(relative_heading) * np.sign(lateral)
        return bool(abs(lateral) > limit and away > self.DRIFT_SPEED)

    def __call__(self, env) -> np.ndarray:
        env = _unwrap(env)
        ego = env.vehicle
        current = env.paper_lane()
        if self.target_lane is None:
            self.target_lane = current
        if self.target_lane == current and current < env.LANES:
            if self.gap_is_safe(env, current + 1):
                self.target_lane = current + 1
        elif self.target_lane != current:
            # still in the old lane: abandon the change if the gap closed
            if not self.gap_is_safe(env, self.target_lane):
                lateral = self._lane(env, current).local_coordinates(ego.position)[1]
                if abs(lateral) < 1.0:
                    self.target_lane = current
        lane = self._lane(env, self.target_lane)
        steering = lane_keeping_steering(
            ego, lane, ego.MAX_STEERING, max_heading=self.LANE_CHANGE_HEADING
        )
        return np.array([steering], dtype=np.float32)


class LeftTurnExpert:
    """Gap acceptance by rollout: go when the whole crossing stays clear, else stop at a line.

    Every call rolls the ego forward along its planned route for a few speed profiles: *go*
    (track the cruise speed), *stop at the entry line*, *stop before the south crosswalk*, *stop
    before the west crosswalk*, and constant full brake / throttle as last resorts. Cars are
    predicted along their routes at constant speed and, separately, speeding up; pedestrians walk
    on at their speed once their kerb pause ends. The first profile in that order whose footprint
    stays clear of everyone over ``horizon`` seconds is driven; if none is, the one with the
    largest clearance.

    ``prediction`` says what the predictions use. ``intent``: what the simulator knows and the
    frames do not show - each car's route and target speed, each pedestrian's remaining kerb
    pause. ``visible``: only what two frames show - a car may take any way out of its lane, at
    its speed or speeding up to ``VISIBLE_TOP_SPEED``; a pedestrian at the kerb may step off now.
    A ``visible`` demonstrator's actions are then a function of what its policy can see.

    After each call ``crossing_clear`` says whether the *go* profile (cruise on, no car ahead to
    stop behind) was clear of everyone it knows of: the gap decision itself, which a policy has
    to read from its frames (``lab.learnability``).
    """

    BRAKE_MAX = PedalEgo.BRAKE_MAX
    PERCEPTIONS = PERCEPTIONS
    PREDICTIONS = ("intent", "visible")
    VISIBLE_TOP_SPEED = 9.0
    """The fastest a car is assumed to speed up to when its target speed is not known [m/s]."""

    def __init__(
        self,
        cruise_speed: float = 8.0,
        horizon: float = 6.5,
        dt: float = 0.25,
        margin: tuple[float, float] = (1.5, 0.8),
        pedestrian_margin: float = 1.0,
        comfort_deceleration: float = 2.5,
        perception: str = "full",
        prediction: str = "intent",
    ) -> None:
        if perception not in self.PERCEPTIONS:
            raise ValueError(f"perception must be one of {self.PERCEPTIONS}, got {perception!r}")
        if prediction not in self.PREDICTIONS:
            raise ValueError(f"prediction must be one of {self.PREDICTIONS}, got {prediction!r}")
        self.perception, self.prediction = perception, prediction
        self.cruise_speed = cruise_speed
        self.dt = dt
        self.times = np.arange(dt, horizon + 1e-9, dt)
        self.margin = margin
        self.pedestrian_margin = pedestrian_margin
        self.comfort_deceleration = comfort_deceleration
        self._route = None
        self.crossing_clear = False

    def reset(self) -> None:
        self._route = None
        self.crossing_clear = False

    # --- the ego's route as a polyline with stop lines ------------------------------------------
    def _route_geometry(self, env):
        if self._route is None:
            from scenarios.left_turn import EGO_ROUTE

            points, offsets, total = [], [], 0.0
            for index in EGO_ROUTE:
                lane = env.road.network.get_lane(index)
                offsets.append(total)
                for s in np.arange(0.0, lane.length, 0.25):
                    points.append((*lane.position(s, 0.0), lane.heading_at(s)))
                total += lane.length
            points = np.array(points)
            points[:, 2] = np.unwrap(points[:, 2])
            along = np.concatenate(
                [[0.0], np.cumsum(np.linalg.norm(np.diff(points[:, :2], axis=0), axis=1))]
            )
            half = env.vehicle.LENGTH / 2
            entry = offsets[1]
            crosswalks = env.crosswalk_positions()
            stops = {
                "entry": entry - half - 1.5,
                "south_crosswalk": crosswalks["south"] - half - PEDESTRIAN_HALF - 1.5,
                "west_crosswalk": crosswalks["west"] - half - PEDESTRIAN_HALF - 1.5,
            }
            stops["box_exit"] = offsets[2] + half + 0.5  # the ego wholly out of the box
            stops["box_entry"] = offsets[1] - half  # the ego's nose at the box
            self._route = (along, points, stops)
        return self._route

    def _ego_progress(self, env) -> float:
        along, points, _ = self._route_geometry(env)
        return float(along[np.argmin(np.linalg.norm(points[:, :2] - env.vehicle.position, axis=1))])

    def _pedals(self, hold, value, stops, s: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The pedal each profile applies at its route position ``s`` and speed ``v`` (P,):
        ``hold`` - a constant pedal, ``value``; ``stops`` - tracking a stop at ``value``; else
        cruising."""
        room = np.where(stops, np.maximum(value - s, 0.0), 1.0)
        target = np.where(
            room < 0.3,
            0.0,
            np.minimum(self.cruise_speed, np.sqrt(2 * self.comfort_deceleration * room)),
        )
        # above the stopping curve: add the braking needed to stop at the line
        braking = np.where(v > target, v**2 / (2 * np.maximum(room, 0.3)) / self.BRAKE_MAX, 0.0)
        tracked = np.clip(0.6 * (target - v) - braking, -1.0, 1.0)
        cruise = np.clip(0.6 * (self.cruise_speed - v), -1.0, 1.0)
        return np.where(hold, value, np.where(stops, tracked, cruise))

    def _rollouts(self, env, profiles, speeds: np.ndarray):
        """Ego positions (P, T, 2), headings (P, T) and first pedals (P,) for speed profiles
        driven from the ego's place, each from its speed in ``speeds`` (P,).

        A profile is ``("track", stop_s)`` (cruise, stopping at ``stop_s`` if given) or
        ``("hold", pedal)`` (a constant pedal).
        """
        ego = env.vehicle
        along, points, _ = self._route_geometry(env)
        n = len(profiles)
        s = np.full(n, self._ego_progress(env))
        v = np.asarray(speeds, float).copy()
        xs = np.empty((n, len(self.times)))
        first = np.zeros(n)
        hold = np.array([kind == "hold" for kind, _ in profiles])
        value = np.array([0.0 if x is None else x for _, x in profiles], float)
        stops = ~hold & np.array([x is not None for _, x in profiles])
        for k in range(len(self.times)):
            pedal = self._pedals(hold, value, stops, s, v)
            if k == 0:
                first = pedal.copy()
            acceleration = np.where(pedal >= 0, pedal * ego.THROTTLE_MAX, pedal * ego.BRAKE_MAX)
            v_next = np.clip(v + acceleration * self.dt, 0.0, ego.MAX_SPEED)
            s = s + 0.5 * (v + v_next) * self.dt
            v = v_next
            xs[:, k] = s
        xs = np.minimum(xs, along[-1])
        xy = np.stack([np.interp(xs, along, points[:, 0]), np.interp(xs, along, points[:, 1])], -1)
        return xy, np.interp(xs, along, points[:, 2]), first

    # --- the others -----------------------------------------------------------------------------
    def known(self, env) -> tuple[list, list]:
        """The cars and the pedestrians the expert knows of (``perception``)."""
        cars = [v for v in env.road.vehicles if v is not env.vehicle]
        pedestrians = list(env.road.pedestrians)
        if self.perception == "camera":
            cars = [v for v in cars if env.camera_shows(v)]
            pedestrians = [p for p in pedestrians if env.camera_shows(p)]
        return cars, pedestrians

    def _predictions(self, env):
        """Positions (N, T, 2), headings (N, T), half extents (N, 2), is-pedestrian (N,)."""
        positions, headings, extents = [], [], []
        cars, walkers = self.known(env)
        visible = self.prediction == "visible"
        for vehicle in cars:
            extent = (vehicle.LENGTH / 2 + self.margin[0], vehicle.WIDTH / 2 + self.margin[1])
            for xy, heading in self._car_futures(env.road.network, vehicle, visible):
                positions.append(xy)
                headings.append(heading)
                extents.append(extent)
        for pedestrian in walkers:
            positions.append(pedestrian.position_after(self.times, kerb_pause=not visible))
            headings.append(np.full(len(self.times), pedestrian.heading))
            size = pedestrian.LENGTH / 2 + self.pedestrian_margin
            extents.append((size, size))
        is_pedestrian = np.arange(len(positions)) >= len(positions) - len(walkers)
        if not positions:
            empty = np.zeros((0, len(self.times)))
            return empty[..., None].repeat(2, -1), empty, np.zeros((0, 2)), np.zeros(0, bool)
        return np.array(positions), np.array(headings), np.array(extents), is_pedestrian

    def _car_futures(self, network, vehicle, visible: bool) -> list[tuple[np.ndarray, np.ndarray]]:
        """Positions (T, 2) and headings (T,) of a car along each route it may take (its planned
        one, or with ``visible`` every way out of its lane), at its speed and, if slow, speeding
        up to its target speed (``VISIBLE_TOP_SPEED`` with ``visible``)."""
        s0 = vehicle.lane.local_coordinates(vehicle.position)[0]
        speed = max(vehicle.speed, 0.0)
        profiles = [speed * self.times]
        target = self.VISIBLE_TOP_SPEED if visible else getattr(vehicle, "target_speed", speed)
        if speed < target - 1.0:  # a slow or stopped car may move off
            speeding = np.minimum(speed + 1.5 * np.maximum(self.times - 1.0, 0.0), target)
            profiles.append(np.cumsum(speeding * self.dt))
        routes = ways_out(network, vehicle.lane_index) if visible else [_route_of(vehicle)]
        futures = []
        for route in routes:
            for distances in profiles:
                pose = [
                    network.position_heading_along_route(route, s0 + d, 0.0, vehicle.lane_index)
                    for d in distances
                ]
                futures.append((np.array([p for p, _ in pose]), np.array([h for _, h in pose])))
        return futures

    def clearances(
        self, env, ego_xy, ego_heading, predictions=None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Smallest normalised separation per ego rollout from cars and from pedestrians
        (``predictions`` - :meth:`_predictions`' of this step, made here if not given).

        Above 1 the footprints (inflated by the margins) stay apart over the whole horizon.
        """
        ego = env.vehicle
        if predictions is None:
            predictions = self._predictions(env)
        others_xy, others_heading, extents, is_pedestrian = predictions
        if len(others_xy) == 0:
            return np.full(len(ego_xy), np.inf), np.full(len(ego_xy), np.inf)
        rel = others_xy[None] - ego_xy[:, None]  # (P, N, T, 2)
        c, s = np.cos(ego_heading)[:, None], np.sin(ego_heading)[:, None]
        dx = rel[..., 0] * c + rel[..., 1] * s
        dy = -rel[..., 0] * s + rel[..., 1] * c
        phi = others_heading[None] - ego_heading[:, None]
        cos_p, sin_p = np.abs(np.cos(phi)), np.abs(np.sin(phi))
        hx = ego.LENGTH / 2 + extents[None, :, None, 0] * cos_p + extents[None, :, None, 1] * sin_p
        hy = ego.WIDTH / 2 + extents[None, :, None, 0] * sin_p + extents[None, :, None, 1] * cos_p
        q = np.sqrt((dx / hx) ** 2 + (dy / hy) ** 2).min(axis=2)  # (P, N)
        # Cars closing on the ego from behind, going its way, are theirs to keep clear of it.
        forward = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        rel0 = others_xy[:, 0] - ego.position
        behind = rel0 @ forward < 0
        near_lane = np.abs(rel0 @ np.array([-forward[1], forward[0]])) < 6.0
        same_way = np.cos(others_heading[:, 0] - ego.heading) > 0.5
        q = np.where((behind & near_lane & same_way & ~is_pedestrian)[None], np.inf, q)
        vehicles = np.where(is_pedestrian[None], np.inf, q).min(axis=1)
        pedestrians = np.where(is_pedestrian[None], q, np.inf).min(axis=1)
        return vehicles, pedestrians

    def _leader_stop(self, env, s_ego: float) -> float | None:
        """Where to stop behind the nearest car ahead on the ego's own route, if any."""
        along, points, _ = self._route_geometry(env)
        ego = env.vehicle
        best = None
        for vehicle in self.known(env)[0]:
            distances = np.linalg.norm(points[:, :2] - vehicle.position, axis=1)
            k = int(np.argmin(distances))
            if (
                distances[k] > 1.5
                or along[k] <= s_ego
                or np.cos(vehicle.heading - points[k, 2]) < 0.7
            ):
                continue
            stop = along[k] - (vehicle.LENGTH + ego.LENGTH) / 2 - 2.0
            best = stop if best is None else min(best, stop)
        return best

    def _profiles(self, env) -> list[tuple]:
        """The speed profiles to try from the ego's place on its route, in order of preference."""
        _, _, stops = self._route_geometry(env)
        s = self._ego_progress(env)
        leader = self._leader_stop(env, s)
        lines = [None] + sorted((v for k, v in stops.items() if "box" not in k), reverse=True)
        if leader is not None:
            if s < stops["box_entry"] and leader < stops["box_exit"]:
                # do not block the box: enter only when there is room behind the car ahead
                lines = [line for line in lines if line is not None and line <= stops["entry"]]
            lines = [line if line is not None and line < leader else leader for line in lines]
        profiles = [
            ("track", line) for line in dict.fromkeys(lines) if line is None or line > s - 0.2
        ]
        return profiles + [("hold", -1.0), ("hold", 1.0), ("hold", 0.5)]

    def _decide(self, env, profiles, predictions, speeds) -> tuple[np.ndarray, np.ndarray]:
        """The pedal at each ego speed in ``speeds`` (K,), and whether the *go* profile was
        clear at it (K,): every profile rolled out from every speed at once."""
        n, k = len(profiles), len(speeds)
        xy, heading, first = self._rollouts(env, profiles * k, np.repeat(speeds, n))
        cars, pedestrians = self.clearances(env, xy, heading, predictions)
        cars, pedestrians, first = (a.reshape(k, n) for a in (cars, pedestrians, first))
        pedals, clear = np.zeros(k, np.float32), np.zeros(k, bool)
        for i in range(k):
            safe = np.flatnonzero((cars[i] > 1.0) & (pedestrians[i] > 1.0))
            clear[i] = profiles[0] == ("track", None) and 0 in safe
            if len(safe):
                index = int(safe[0])
            else:  # nothing is clear of everyone: never risk a pedestrian, then best effort
                spare_pedestrians = pedestrians[i] > 1.0
                score = np.where(spare_pedestrians, cars[i], -np.inf)
                index = int(
                    np.argmax(score) if spare_pedestrians.any() else np.argmax(pedestrians[i])
                )
            pedals[i] = first[i, index]
        return pedals, clear

    def __call__(self, env) -> np.ndarray:
        return self.act_at_speeds(env, ())[0]

    def act_at_speeds(self, env, speeds) -> tuple[np.ndarray, np.ndarray]:
        """The expert's action (1,) and (K,) the pedal it would apply in this very scene had
        the ego been driving at each of ``speeds`` [m/s] instead: counterfactual labels, which a
        script can give and a person cannot. One plan serves all: the others' predictions do
        not depend on the ego and are made once, the rollouts from every speed at once. Sets
        ``crossing_clear`` for the ego's own speed, as a call does."""
        env = _unwrap(env)
        everyone = np.concatenate([[env.vehicle.speed], np.asarray(speeds, float)])
        pedals, clear = self._decide(env, self._profiles(env), self._predictions(env), everyone)
        self.crossing_clear = bool(clear[0])
        return pedals[:1], pedals[1:]


def _route_of(vehicle) -> list:
    """A car's planned route, starting with the lane it is in."""
    route = list(vehicle.route or [])
    if not route or route[0][:2] != vehicle.lane_index[:2]:
        route = [vehicle.lane_index] + route  # the route may already omit this lane
    return route


def ways_out(network, lane_index, depth: int = 2) -> list[list]:
    """Every route of ``depth`` more lanes from ``lane_index``: where a car in that lane may go
    when its planned route is not known."""
    routes = [[lane_index]]
    for _ in range(depth):
        grown = []
        for route in routes:
            _, end, lane_id = route[-1]
            following = network.graph.get(end, {})
            if not following:
                grown.append(route)
            for after, lanes in following.items():
                grown.append([*route, (end, after, lane_id if lane_id < len(lanes) else 0)])
        routes = grown
    return routes


def make_expert(scenario: str, **options):
    """The scripted expert of a scenario, by short name (``overtake`` or ``left_turn``), with
    its constructor's ``options``."""
    experts = {"overtake": OvertakeExpert, "left_turn": LeftTurnExpert}
    if scenario not in experts:
        raise ValueError(f"no expert for scenario {scenario!r}; choose one of {sorted(experts)}")
    return experts[scenario](**options)
