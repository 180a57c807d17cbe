"""What both scenarios share: the observation, the action checks, the reward terms and ``info``.

A scenario subclasses :class:`DrivingScenario` and provides the road, the traffic, the ego and
its route geometry (``_create_scene``, ``_route_progress``, ``_outcome_flags``).
"""

from __future__ import annotations

import math

import numpy as np
from gymnasium import spaces
from highway_env.envs.common.abstract import AbstractEnv
from highway_env.envs.common.action import ActionType
from highway_env.envs.common.graphics import EnvViewer
from highway_env.envs.common.observation import ObservationType

from scenarios.config import BLIND_SPOT_MODES, REWARD_TERMS, CameraConfig, RewardConfig
from scenarios.geometry import NO_CONFLICT_TTC, time_to_collision
from scenarios.reward import Outcome, reward_terms
from scenarios.vehicles import Pedestrian

STATE_FIELDS = (
    "speed",
    "heading_error",
    "lateral_offset",
    "longitudinal_acceleration",
    "lateral_acceleration",
    "last_action",
    "distance",
    "ttc",
    "lane",
)
"""Fields of ``observation["state"]`` (float32), in order:

- ``speed`` [m/s] of the ego;
- ``heading_error`` [rad], ego heading minus the route's heading at its position;
- ``lateral_offset`` [m] from the centre of the lane the ego is in (positive = right);
- ``longitudinal_acceleration`` / ``lateral_acceleration`` [m/s^2] over the last policy step;
- ``last_action``, the executed command in [-1, 1] (steering or pedal), 0 at reset;
- ``distance`` [m] travelled along the route (the paper's survival distance);
- ``ttc`` [s], time to collision with the most critical road user (10 = none);
- ``lane``, the lane the ego drives in, counted from the right from 1 (overtaking: the paper's
  lane number; 1 where the route has one lane, as the left turn's). The frames show it through
  the road's edges and markings; the object-level state needs it to know its destination lane.
"""

STATE_LOW = np.array([0.0, -np.pi, -50.0, -100.0, -100.0, -1.0, 0.0, 0.0, 1.0], dtype=np.float32)
STATE_HIGH = np.array([50.0, np.pi, 50.0, 100.0, 100.0, 1.0, 1000.0, 10.0, 10.0], dtype=np.float32)
"""Bounds of the state fields; values are clipped into them (none is reached in normal driving)."""


class EgoCommand(ActionType):
    """The one continuous command of the scenario, in [-1, 1], forwarded to the ego vehicle."""

    def __init__(self, env: DrivingScenario, ego_class: type, **kwargs) -> None:
        super().__init__(env)
        self.ego_class = ego_class

    def space(self) -> spaces.Box:
        return spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    @property
    def vehicle_class(self) -> type:
        return self.ego_class

    def act(self, action: np.ndarray) -> None:
        self.controlled_vehicle.command(float(action[0]))


ROAD_USER_ROWS = 16
"""Rows of ``observation["objects"]``: the nearest road users the frame shows (more are dropped)."""
ROAD_USER_FIELDS = ("dx", "dy", "vx", "vy", "kind")
"""Columns of ``observation["objects"]`` (float32), per road user the camera frame shows:

- ``dx``, ``dy`` - position relative to the ego's, in the camera's (world-aligned) axes, / 40 m;
- ``vx``, ``vy`` - velocity in the same axes, / 10 m/s;
- ``kind`` - 0 car, 1 pedestrian; -1 marks an empty row (the rows after the last road user).

What a perfect detector and tracker would report from the same frames.
"""


class CameraObservation(ObservationType):
    """``{"image": (H, W, 3) uint8 RGB frame, "state": float32 ego kinematics, "objects":
    (ROAD_USER_ROWS, 5) float32 road users the frame shows}``."""

    def __init__(self, env: DrivingScenario, **kwargs) -> None:
        super().__init__(env)
        self.camera: CameraConfig = env.camera
        self._frame_shape = (self.camera.height, self.camera.width, 3)

    def space(self) -> spaces.Dict:
        return spaces.Dict(
            {
                "image": spaces.Box(
                    0, 255, shape=(self.camera.height, self.camera.width, 3), dtype=np.uint8
                ),
                "state": spaces.Box(STATE_LOW, STATE_HIGH, dtype=np.float32),
                "objects": spaces.Box(
                    -np.inf, np.inf, shape=(ROAD_USER_ROWS, len(ROAD_USER_FIELDS)), dtype=np.float32
                ),
            }
        )

    def _black(self) -> np.ndarray:
        return np.zeros(self._frame_shape, np.uint8)  # a new array: observations share nothing

    def observe(self) -> dict[str, np.ndarray]:
        return {
            "image": self.env.camera_image() if self.env.frames else self._black(),
            "state": self.env.ego_state(),
            "objects": self.env.visible_road_users(),
        }


class DrivingScenario(AbstractEnv):
    """Base of the paper's scenarios on highway-env: one continuous command, camera + state."""

    metadata = {"render_modes": ["human", "rgb_array"], "render_fps": 5}
    SCENARIO = ""
    """Short name used on the command line and in datasets (``overtake``, ``left_turn``)."""
    TASK = ""
    """Natural-language instruction of the scenario (the LeRobot task string)."""
    ACTION_NAME = ""
    """What the one action dimension commands (``steering`` or ``pedal``)."""
    COMFORT = ""
    """What the comfort term penalises (a key of ``scenarios.reward.COMFORT_WEIGHTS``): the
    ``steering`` command or the ``longitudinal_acceleration``."""
    camera = CameraConfig()

    def __init__(
        self,
        density: float = 1.0,
        blind_spot: bool | str = False,
        reward: RewardConfig | None = None,
        config: dict | None = None,
        render_mode: str | None = None,
        frames: bool = True,
        **unknown,
    ) -> None:
        if unknown:
            raise TypeError(
                f"{type(self).__name__} got unknown option(s) {sorted(unknown)}; "
                "valid options are density, blind_spot, reward, config, render_mode, frames"
            )
        if not isinstance(density, int | float) or not 0.0 < float(density) <= 2.0:
            raise ValueError(f"density must be a number in (0, 2], got {density!r}")
        if blind_spot is True:
            blind_spot = BLIND_SPOT_MODES[0]
        if blind_spot is not False and blind_spot not in BLIND_SPOT_MODES:
            raise TypeError(
                f"blind_spot must be False, True (= {BLIND_SPOT_MODES[0]!r}) or one of "
                f"{BLIND_SPOT_MODES}, "
                f"got {blind_spot!r}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be one of {self.metadata['render_modes']}, got {render_mode!r}"
            )
        self.frames = bool(frames)
        """False - ``observation["image"]`` stays black and the camera is not drawn: for drivers
        that read the object rows or the simulator, whose steps it would slow by a third."""
        self.density = float(density)
        self.nominal_density = self.density
        self.blind_spot = blind_spot
        self.reward_config = reward or RewardConfig()
        self._camera_viewer: EnvViewer | None = None
        self._last_action = 0.0
        self._previous_kinematics: tuple[float, float] | None = None
        self._accelerations = (0.0, 0.0)
        self._distance = 0.0
        self._ttc = (NO_CONFLICT_TTC, -1)
        low = (config or {}).get("density_low")
        if low is not None and not (
            isinstance(low, int | float) and 0.0 < float(low) <= self.nominal_density
        ):
            raise ValueError(
                f"density_low must be a number in (0, density={self.nominal_density}], got {low!r}"
            )
        super().__init__(config=config, render_mode=render_mode)

    # --- highway-env hooks --------------------------------------------------------------------
    @classmethod
    def default_config(cls) -> dict:
        config = super().default_config()
        config.update(
            {
                "simulation_frequency": 15,
                "policy_frequency": 5,
                "screen_width": cls.camera.width * 8,
                "screen_height": cls.camera.height * 8,
                "scaling": cls.camera.scaling * 8,
                "centering_position": list(cls.camera.centering),
                "duration": 15.0,
                # density_low: when set, each reset draws the episode's traffic density
                # uniformly in [density_low, density] from the episode's seed (varied training
                # traffic); None, the default, keeps every episode at ``density``.
                "density_low": None,
            }
        )
        return config

    def define_spaces(self) -> None:
        self.observation_type = CameraObservation(self)
        self.action_type = EgoCommand(self, self.ego_class())
        self.observation_space = self.observation_type.space()
        self.action_space = self.action_type.space()

    def ego_class(self) -> type:
        raise NotImplementedError

    def _reset(self) -> None:
        self._last_action = 0.0
        self._accelerations = (0.0, 0.0)
        self._distance = 0.0
        low = self.config["density_low"]
        if low is not None:  # drawn only when asked: the default episodes stay as they were
            self.density = float(self.np_random.uniform(low, self.nominal_density))
        self._create_scene()
        self._previous_kinematics = (self.vehicle.speed, self.vehicle.heading)
        self._distance = self._route_progress()
        self._ttc = self._time_to_collision()
        self._outcome = Outcome()
        self._terms = dict.fromkeys(REWARD_TERMS, 0.0)

    def _create_scene(self) -> None:
        raise NotImplementedError

    # --- the step -----------------------------------------------------------------------------
    def step(self, action):
        command = self.check_action(action)
        self._last_action = float(command[0])
        self.time += 1 / self.config["policy_frequency"]
        self._simulate(command)
        self._after_simulation()
        self._update_kinematics()
        self._distance = max(self._distance, self._route_progress())
        self._ttc = self._time_to_collision()
        self._outcome = self._outcome_flags()
        self._terms = self._reward_terms(self._outcome)
        reward = float(sum(self._terms.values()))
        terminated = self._outcome.terminal
        truncated = not terminated and self.time >= self.config["duration"] - 1e-9
        obs = self.observation_type.observe()
        info = self._info(obs, command)
        if self.render_mode == "human":
            self.render()
        return obs, reward, terminated, truncated, info

    def check_action(self, action) -> np.ndarray:
        """The action as a float32 ``(1,)`` array clipped to [-1, 1]; bad actions raise."""
        try:
            command = np.asarray(action, dtype=np.float32)
        except (TypeError, ValueError) as error:
            raise TypeError(
                f"{self.SCENARIO}: the action must be a number or a (1,) array, got {action!r}"
            ) from error
        if command.shape not in ((), (1,)):
            raise ValueError(
                f"{self.SCENARIO}: the action is the {self.ACTION_NAME} command, shape (1,); "
                f"got shape {command.shape}"
            )
        command = command.reshape(1)
        if not np.isfinite(command).all():
            raise ValueError(f"{self.SCENARIO}: the action must be finite, got {command[0]}")
        return np.clip(command, -1.0, 1.0)

    def _after_simulation(self) -> None:
        """Hook run once per policy step after the simulation frames (spawning, clean-up)."""

    def _update_kinematics(self) -> None:
        dt = 1 / self.config["policy_frequency"]
        speed, heading = self.vehicle.speed, self.vehicle.heading
        previous_speed, previous_heading = self._previous_kinematics
        yaw_rate = math.remainder(heading - previous_heading, 2 * math.pi) / dt
        self._accelerations = ((speed - previous_speed) / dt, speed * yaw_rate)
        self._previous_kinematics = (speed, heading)

    # --- what scenarios define ----------------------------------------------------------------
    def _route_progress(self) -> float:
        """Metres along the route at the ego's position."""
        raise NotImplementedError

    def _route_frame(self) -> tuple[float, float]:
        """(heading error [rad], lateral offset [m]) of the ego relative to its lane."""
        raise NotImplementedError

    def lane_number(self) -> int:
        """The ego's lane counted from the right from 1 (``STATE_FIELDS``' ``lane``): 1 unless
        the scenario's road has several lanes in the ego's direction."""
        return 1

    def _outcome_flags(self) -> Outcome:
        raise NotImplementedError

    def _other_road_users(self) -> list:
        return [v for v in self.road.vehicles if v is not self.vehicle] + list(self.road.objects)

    # --- reward, state, info ------------------------------------------------------------------
    def _comfort_quantity(self) -> float:
        """The quantity the comfort term penalises, as ``COMFORT`` names it: the executed
        command (``steering``) or the longitudinal acceleration over the step [m/s^2]."""
        if self.COMFORT == "steering":
            return self._last_action
        return self._accelerations[0]

    def _reward_terms(self, outcome: Outcome) -> dict[str, float]:
        """The step's itemised reward: the one definition, ``scenarios.reward.reward_terms``."""
        return reward_terms(
            self.reward_config, outcome, self.vehicle.speed, self.COMFORT, self._comfort_quantity()
        )

    # highway-env's abstract hooks, for code that calls them directly; ``step`` above does not.
    def _reward(self, action) -> float:
        return float(sum(self._terms.values()))

    def _rewards(self, action) -> dict[str, float]:
        return dict(self._terms)

    def _is_terminated(self) -> bool:
        return self._outcome.terminal

    def _is_truncated(self) -> bool:
        return self.time >= self.config["duration"]

    def _time_to_collision(self) -> tuple[float, int]:
        ego = self.vehicle
        others = self._other_road_users()
        if not others:
            return NO_CONFLICT_TTC, -1
        return time_to_collision(
            ego.position,
            ego.velocity,
            ego.heading,
            (ego.LENGTH / 2, ego.WIDTH / 2),
            np.array([o.position for o in others]),
            np.array([o.velocity for o in others]),
            np.array([o.heading for o in others]),
            np.array([(o.LENGTH / 2, o.WIDTH / 2) for o in others]),
        )

    def ego_state(self) -> np.ndarray:
        heading_error, lateral_offset = self._route_frame()
        return np.array(
            [
                self.vehicle.speed,
                heading_error,
                lateral_offset,
                self._accelerations[0],
                self._accelerations[1],
                self._last_action,
                self._distance,
                self._ttc[0],
                self.lane_number(),
            ],
            dtype=np.float32,
        ).clip(STATE_LOW, STATE_HIGH)

    def _info(self, obs, action=None) -> dict:
        outcome = self._outcome
        return {
            "scenario": self.SCENARIO,
            "distance": float(self._distance),
            "is_success": bool(outcome.success),
            "collision": bool(outcome.collision),
            "route_off": bool(outcome.route_off),
            "wrong_destination": bool(outcome.wrong_destination),
            "speed": float(self.vehicle.speed),
            "longitudinal_acceleration": float(self._accelerations[0]),
            "lateral_acceleration": float(self._accelerations[1]),
            "ttc": float(self._ttc[0]),
            "reward_terms": dict(self._terms),
            "density": self.density,
            **self._scenario_info(),
        }

    def _scenario_info(self) -> dict:
        return {}

    # --- camera ---------------------------------------------------------------------------------
    def camera_image(self) -> np.ndarray:
        """The ego-centred RGB frame, (H, W, 3) uint8, with the blind spot hidden if set.

        In ``road_users`` mode (the test protocol's) the frame draws the road and, whole, the
        road users :meth:`camera_shows`: a road user wholly inside the blind spot is not drawn,
        one that reaches out of it is drawn entire, as a bird's-eye perception raster draws a
        detected object's box. The frame so draws exactly the road users the object list
        (``observation["objects"]``) holds, and a perfect detector of the frame can match it.
        """
        self._place_camera()
        if self.blind_spot == "road_users":
            return np.ascontiguousarray(self._render_shown_road_users(), dtype=np.uint8)
        image = self._render_camera()
        if self.blind_spot:
            x0, y0, x1, y1 = self._blind_spot_pixels()
            region = (slice(y0, y1), slice(x0, x1))
            image[region] = self.camera.empty_colour if self.blind_spot == "empty" else 0
        return np.ascontiguousarray(image, dtype=np.uint8)

    def _render_shown_road_users(self) -> np.ndarray:
        """The frame with only the ego and the road users :meth:`camera_shows` on the road."""
        return self._render_with(
            [user for user in self._other_road_users() if self.camera_shows(user)]
        )

    def _render_with(self, road_users: list) -> np.ndarray:
        """The frame with only the ego and ``road_users`` on the road (drawn in the road's
        order); the road's lists are restored after."""
        kept = {id(user) for user in road_users}
        vehicles, objects = self.road.vehicles, self.road.objects
        self.road.vehicles = [v for v in vehicles if v is self.vehicle or id(v) in kept]
        self.road.objects = [o for o in objects if id(o) in kept]
        try:
            return self._render_camera()
        finally:
            self.road.vehicles, self.road.objects = vehicles, objects

    def _place_camera(self) -> None:
        """The camera's offscreen viewer (made on first use), following the ego."""
        if self._camera_viewer is None:
            viewer_config = dict(self.config)
            viewer_config.update(
                {
                    "offscreen_rendering": True,
                    "screen_width": self.camera.width,
                    "screen_height": self.camera.height,
                    "scaling": self.camera.scaling,
                    "centering_position": list(self.camera.centering),
                }
            )
            self._camera_viewer = EnvViewer(self, config=viewer_config)
        self._camera_viewer.observer_vehicle = self.vehicle

    def camera_shows(self, road_user) -> bool:
        """Whether the camera frame shows any part of ``road_user``: its footprint reaches into
        the image and, with the blind spot on, not only into the blind-spot region."""
        size = np.array([self.camera.width, self.camera.height], dtype=float)
        box = self.footprint_box(road_user)
        low, high = np.maximum(box[:2], 0.0), np.minimum(box[2:], size)
        if (low >= high).any():
            return False
        if not self.blind_spot:
            return True
        x0, y0, x1, y1 = self._blind_spot_pixels()
        return bool((low < (x0, y0)).any() or (high > (x1, y1)).any())

    def visible_road_users(self) -> np.ndarray:
        """``observation["objects"]``: the road users :meth:`camera_shows`, nearest first (see
        ``ROAD_USER_FIELDS``)."""
        ego = self.vehicle
        rows = []
        for user in self._shown_road_users():
            offset = (user.position - ego.position) / 40.0
            velocity = user.speed * np.array([np.cos(user.heading), np.sin(user.heading)]) / 10.0
            rows.append([*offset, *velocity, float(isinstance(user, Pedestrian))])
        table = np.zeros((ROAD_USER_ROWS, len(ROAD_USER_FIELDS)), np.float32)
        table[:, -1] = -1.0
        if rows:
            rows = np.asarray(rows[:ROAD_USER_ROWS], np.float32)
            table[: len(rows)] = rows
        return table

    def drawn_road_users(self, image: np.ndarray) -> np.ndarray:
        """The rows of :meth:`visible_road_users` whose road user has at least one pixel drawn
        in ``image``, this step's camera frame: a pixel inside its footprint's box (outside a
        blanked ``empty`` or ``black`` blind spot) that differs from the frame with the ego
        alone on the road. The list counts a road user whose footprint reaches into the frame by
        less than a pixel; the frame may draw nothing of it, and no detector can report it (the
        camera's information bound, ``lab.perception_gap``'s ``drawn`` mode). Renders the
        frame's road layer again: a diagnostic's cost, not a step's."""
        self._place_camera()
        road_only = self._render_with([])
        drawn = (np.asarray(image) != road_only).any(axis=-1)
        if self.blind_spot and self.blind_spot != "road_users":
            x0, y0, x1, y1 = self._blind_spot_pixels()
            drawn[y0:y1, x0:x1] = False
        size = np.array([self.camera.width, self.camera.height])
        table = self.visible_road_users()
        kept = [
            row
            for row, user in zip(table, self._shown_road_users(), strict=False)
            if self._drawn_pixels(user, drawn, size) > 0
        ]
        out = np.zeros_like(table)
        out[:, -1] = -1.0
        if kept:
            out[: len(kept)] = np.asarray(kept)
        return out

    def _drawn_pixels(self, road_user, drawn: np.ndarray, size: np.ndarray) -> int:
        box = self.footprint_box(road_user)
        low = np.floor(np.maximum(box[:2], 0.0)).astype(int)
        high = np.ceil(np.minimum(box[2:], size)).astype(int)
        if (low >= high).any():
            return 0
        return int(drawn[low[1] : high[1], low[0] : high[0]].sum())

    def _shown_road_users(self) -> list:
        """The road users :meth:`camera_shows`, nearest first (the order of the rows)."""
        ego = self.vehicle.position

        def distance(user) -> float:  # of the rows' scaled offsets, as they are ordered
            dx, dy = (user.position - ego) / 40.0
            return dx**2 + dy**2

        shown = [user for user in self._other_road_users() if self.camera_shows(user)]
        return sorted(shown, key=distance)

    def footprint_box(self, road_user) -> np.ndarray:
        """The camera-pixel box ``(x0, y0, x1, y1)`` of ``road_user``'s footprint (unclipped)."""
        camera = self.camera
        size = np.array([camera.width, camera.height], dtype=float)
        centre = np.array(camera.centering) * size  # the camera follows the ego, unrotated
        corners = (road_user.polygon()[:4] - self.vehicle.position) * camera.scaling + centre
        return np.concatenate([corners.min(axis=0), corners.max(axis=0)])

    def _blind_spot_pixels(self) -> tuple[int, int, int, int]:
        """The blind-spot region in pixels: (x0, y0, x1, y1), x1 and y1 exclusive."""
        x0, y0, x1, y1 = self.camera.blind_spot
        w, h = self.camera.width, self.camera.height
        return int(x0 * w), int(y0 * h), int(x1 * w), int(y1 * h)

    def _render_camera(self) -> np.ndarray:
        """One frame of the camera, as highway-env's viewer draws it."""
        self._camera_viewer.display()
        return self._camera_viewer.get_image()

    def close(self) -> None:
        if self._camera_viewer is not None:
            self._camera_viewer.close()
            self._camera_viewer = None
        super().close()
