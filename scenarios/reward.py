"""The environment reward, defined once (paper IV-B-3).

``r = r_success + r_collision + r_route-off + r_speed + r_comfort``. The constants are a
:class:`~scenarios.config.RewardConfig`; a scenario supplies the step's :class:`Outcome`, the
ego's speed and its comfort quantity, named by its ``COMFORT`` (the steering command on
overtaking, the longitudinal acceleration on the left turn). :func:`constants_used` says which
constants a recorded episode's rewards hold, so that demonstrations are only replayed under a
reward that would have given them the same rewards (``pipeline.offline_data.demonstrations``).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

from scenarios.config import RewardConfig

TERMINALS = ("success", "collision", "route_off", "wrong_destination")
"""The terminal outcomes, named as :class:`Outcome`'s flags and as their ``RewardConfig``
constants (``wrong_destination`` counts in the ``route_off`` term)."""

COMFORT_WEIGHTS = {
    "steering": "steering_comfort_weight",
    "longitudinal_acceleration": "acceleration_comfort_weight",
}
"""A scenario's comfort quantity -> the ``RewardConfig`` weight of its penalty."""


@dataclass
class Outcome:
    """How the episode stands after a step; at most one terminal flag is set."""

    success: bool = False
    collision: bool = False
    route_off: bool = False
    wrong_destination: bool = False

    @property
    def terminal(self) -> bool:
        return self.success or self.collision or self.route_off or self.wrong_destination


def reward_terms(
    config: RewardConfig, outcome: Outcome, speed: float, comfort: str, quantity: float
) -> dict[str, float]:
    """The step's itemised reward (``REWARD_TERMS``, in order): the constant of the step's
    terminal outcome, ``w1 * speed`` [m/s], and ``-w * |quantity|`` with ``w`` the weight of
    the comfort quantity ``comfort`` (a key of ``COMFORT_WEIGHTS``)."""
    weight = getattr(config, COMFORT_WEIGHTS[comfort])
    return {
        "success": config.success if outcome.success else 0.0,
        "collision": config.collision if outcome.collision else 0.0,
        "route_off": config.route_off
        if outcome.route_off
        else config.wrong_destination
        if outcome.wrong_destination
        else 0.0,
        "speed": config.speed_weight * float(speed),
        "comfort": -(weight * abs(quantity)),
    }


def constants_used(config: RewardConfig, comfort: str, outcomes: Iterable[str]) -> dict:
    """The constants of ``config`` that the rewards of a scenario with comfort quantity
    ``comfort`` hold, for episodes ending in ``outcomes`` (``TERMINALS`` names; a truncated
    episode adds none): the speed weight and the comfort weight every step, a terminal constant
    on its outcome's step only. Two configs equal on these give those episodes equal rewards."""
    outcomes = set(outcomes)
    names = [*(t for t in TERMINALS if t in outcomes), "speed_weight", COMFORT_WEIGHTS[comfort]]
    return {name: getattr(config, name) for name in names}
