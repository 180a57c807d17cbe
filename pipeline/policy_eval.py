"""Rollouts of a policy without human guidance, and the paper's metrics (Section IV-C)."""

from __future__ import annotations

import statistics
from collections.abc import Callable

import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from pipeline.agent import PolicyAgent
from pipeline.rollout import run_episode
from scenarios import ENV_IDS
from scenarios.base import STATE_FIELDS

OUTCOMES = ("success", "collision", "route_off", "wrong_destination")
"""The outcome columns of an evaluation row; at most one is true per episode."""

SMOOTHNESS_FIELD = {"overtake": "lateral_acceleration", "left_turn": "longitudinal_acceleration"}
"""The acceleration whose mean absolute value measures smoothness (the paper's last figure)."""


def evaluate_policy(
    actor: torch.nn.Module,
    scenario: str,
    seeds: list[int],
    densities: list[float] | None = None,
    blind_spot: bool | str = False,
    progress: bool = True,
) -> list[dict]:
    """One row per episode of ``actor``: outcome, survival distance, return and smoothness."""
    agent = PolicyAgent(actor.eval())
    return drive_unguided(lambda env: agent, scenario, seeds, densities, blind_spot, progress)


def drive_unguided(
    make_agent: Callable[[gym.Env], Callable[[dict], np.ndarray]],
    scenario: str,
    seeds: list[int],
    densities: list[float] | None = None,
    blind_spot: bool | str = False,
    progress: bool = True,
    desc: str | None = None,
) -> list[dict]:
    """One row per episode driven by ``make_agent(env)`` without guidance (a policy, or a
    scripted driver that reads the environment): outcome, distance, return and smoothness."""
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
            envs[key] = gym.make(ENV_IDS[scenario], density=key, blind_spot=blind_spot)
        frames, summary = run_episode(envs[key], None, k, seed, agent=make_agent(envs[key]))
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
                "smoothness": float(np.mean([abs(f.state[field]) for f in frames])),
            }
        )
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
