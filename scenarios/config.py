"""Reward constants and camera settings shared by both scenarios (paper Section IV-B-3).

The paper gives the reward's form but not its constants; these are ours, chosen so that one
success outweighs the speed reward of a whole episode and a crash undoes a success.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class RewardConfig:
    """``r = r_success + r_collision + r_route-off + r_speed + r_comfort`` (paper IV-B-3): the
    constants; ``scenarios.reward.reward_terms`` is the one function that applies them."""

    success: float = 10.0
    """C1 - reward on the step the destination is reached."""
    collision: float = -10.0
    """C2 - reward on the step of a collision with a vehicle or pedestrian."""
    route_off: float = -10.0
    """C3 - reward on the step the ego leaves the road or its route."""
    wrong_destination: float = 0.0
    """Reward on the step the ego reaches the destination line in the wrong lane (overtaking),
    counted in the ``route_off`` term: the route ends in lane 3. Not a constant of the paper's,
    which names no reward for it; 0 (the default) leaves it as the missed success alone."""
    speed_weight: float = 0.01
    """w1 - ``r_speed = w1 * v`` with v in m/s, every step."""
    steering_comfort_weight: float = 0.2
    """w2 (overtaking) - ``r_comfort = -w2 * |steering command|``, command in [-1, 1]."""
    acceleration_comfort_weight: float = 0.05
    """w3 (left turn) - ``r_comfort = -w3 * |longitudinal acceleration|`` in m/s^2."""

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass(frozen=True)
class CameraConfig:
    """The simulated camera: highway-env's renderer, centred on the ego, at the paper's 80x45."""

    width: int = 80
    """Image width in pixels (the paper's 80)."""
    height: int = 45
    """Image height in pixels (the paper's 45)."""
    scaling: float = 1.75
    """Pixels per metre."""
    centering: tuple[float, float] = (0.3, 0.5)
    """Where the ego sits in the image, as fractions of width and height."""
    blind_spot: tuple[float, float, float, float] = (0.0, 0.0, 0.25, 0.45)
    """Region hidden when the blind spot is on - (x0, y0, x1, y1) as fractions of the image."""
    empty_colour: tuple[int, int, int] = (100, 100, 100)
    """RGB of highway-env's bare world surface - what a hidden region shows in ``"empty"`` mode."""


BLIND_SPOT_MODES = ("road_users", "empty", "black")
"""How the blind spot hides its region: ``road_users`` (the test protocol's) drops the road users
wholly inside it (vehicles, pedestrians) and keeps the road and its markings, as a bird's-eye
perception raster does when its sensors miss the objects but the map is known; a road user that
reaches out of the region is detected, and drawn whole (``DrivingScenario.camera_image``);
``empty`` shows the bare surface (nothing at all is perceived there: road users and markings
vanish); ``black`` a dead patch of the sensor (a black block)."""


REWARD_TERMS = ("success", "collision", "route_off", "speed", "comfort")
"""The itemised reward terms reported in ``info["reward_terms"]``, in the paper's order."""
