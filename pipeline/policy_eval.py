"""Rollouts of a policy without human guidance, and the paper's metrics (Section IV-C)."""

from __future__ import annotations

import statistics
from collections.abc import Callable
from typing import Protocol

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from pipeline.agent import PolicyAgent
from pipeline.dataset import Frame
from pipeline.rollout import run_episode
from scenarios import ENV_IDS
from scenarios.base import STATE_FIELDS

OUTCOMES = ("success", "collision", "route_off", "wrong_destination")
"""The outcome columns of an evaluation row; at most one is true per episode."""

SMOOTHNESS_FIELD = {"overtake": "lateral_acceleration", "left_turn": "longitudinal_acceleration"}
"""The acceleration whose mean absolute value measures smoothness (the paper's last figure)."""


class EpisodeObserver(Protocol):
    """Watches unguided episodes (``evaluation.visualize.SceneRecorder`` films them). It must not
    act on the environment: the episodes are the same with and without it."""

    def step(self, env: gym.Env) -> None:
        """Before each action, the environment showing the observation the agent gets."""

    def episode(self, row: dict, frames: list[Frame], env: gym.Env) -> object:
        """After each episode (the environment in its final state), with its row and frames."""


class _Observed:
    """An agent that lets ``observer`` see the environment before each of its actions."""

    def __init__(self, agent: Callable, env: gym.Env, observer: EpisodeObserver) -> None:
        self.agent, self.env, self.observer = agent, env, observer

    def reset(self) -> None:
        if hasattr(self.agent, "reset"):
            self.agent.reset()

    def __call__(self, observation: dict) -> np.ndarray:
        self.observer.step(self.env)
        return self.agent(observation)


def evaluate_policy(
    actor: torch.nn.Module,
    scenario: str,
    seeds: list[int],
    densities: list[float] | None = None,
    blind_spot: bool | str = False,
    progress: bool = True,
    observer: EpisodeObserver | None = None,
    perception: torch.nn.Module | None = None,
) -> list[dict]:
    """One row per episode of ``actor``: outcome, survival distance, return and smoothness.
    The camera is drawn only for a policy on the frames or through ``perception`` (see
    :class:`PolicyAgent`), or for ``observer``'s films."""
    agent = PolicyAgent(actor.eval(), perception=perception)
    return drive_unguided(
        lambda env: agent,
        scenario,
        seeds,
        densities,
        blind_spot,
        progress,
        observer=observer,
        frames=not agent.reads_objects or perception is not None or observer is not None,
    )


def drive_unguided(
    make_agent: Callable[[gym.Env], Callable[[dict], np.ndarray]],
    scenario: str,
    seeds: list[int],
    densities: list[float] | None = None,
    blind_spot: bool | str = False,
    progress: bool = True,
    desc: str | None = None,
    observer: EpisodeObserver | None = None,
    frames: bool = True,
) -> list[dict]:
    """One row per episode driven by ``make_agent(env)`` without guidance (a policy, or a
    scripted driver that reads the environment): outcome, distance, return and smoothness.
    ``observer`` (None: nothing is called) sees every step and every finished episode;
    ``frames=False`` leaves the camera undrawn (a driver that does not read the image)."""
    densities = densities or [1.0] * len(seeds)
    if len(densities) != len(seeds):
        raise ValueError("one density per seed")
    field = STATE_FIELDS.index(SMOOTHNESS_FIELD[scenario])
    rows, envs = [], {}
    bar = tqdm(
        list(zip(seeds, densities, strict=True)),
        desc=desc or f"evaluate {scenario}",
        disable=not progress,
    )
    for k, (seed, density) in enumerate(bar):
        key = round(float(density), 6)
        if key not in envs:
            envs[key] = gym.make(
                ENV_IDS[scenario], density=key, blind_spot=blind_spot, frames=frames
            )
        agent = make_agent(envs[key])
        if observer is not None:
            agent = _Observed(agent, envs[key], observer)
        steps, summary = run_episode(envs[key], None, k, seed, agent=agent)
        rows.append(
            {
                "seed": seed,
                "density": key,
                "success": summary.success,
                "collision": summary.collision,
                "route_off": summary.route_off,
                "wrong_destination": summary.wrong_destination,
                "distance": summary.distance,
                "return": summary.reward,
                "steps": summary.steps,
                "smoothness": float(np.mean([abs(f.state[field]) for f in steps])),
            }
        )
        if observer is not None:
            observer.episode(rows[-1], steps, envs[key])
        bar.set_postfix(success=f"{np.mean([r['success'] for r in rows]):.0%}")
    for env in envs.values():
        env.close()
    return rows


def metrics(rows: list[dict]) -> dict:
    """Collision rate, success rate, survival distance (mean, std), smoothness, return."""
    distances = [r["distance"] for r in rows]
    return {
        "episodes": len(rows),
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "collision_rate": float(np.mean([r["collision"] for r in rows])),
        "route_off_rate": float(np.mean([r["route_off"] for r in rows])),
        "wrong_destination_rate": float(np.mean([r["wrong_destination"] for r in rows])),
        "distance_mean": float(np.mean(distances)),
        "distance_std": float(np.std(distances)),
        "smoothness_mean": float(np.mean([r["smoothness"] for r in rows])),
        "return_mean": float(np.mean([r["return"] for r in rows])),
        "return_median": float(statistics.median([r["return"] for r in rows])),
    }
