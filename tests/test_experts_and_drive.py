"""The scripted experts on seeded episodes, and the drive command."""

import json
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import scenarios
from scenarios.drive import DriveConfig, drive
from scenarios.experts import make_expert


@pytest.mark.parametrize("name", ["overtake", "left_turn"])
def test_expert_succeeds_on_seeded_episodes(name):
    env = gym.make(scenarios.ENV_IDS[name])
    expert = make_expert(name)
    successes, steering = 0, []
    for seed in range(4):
        env.reset(seed=seed)
        expert.reset()
        done = False
        while not done:
            action = expert(env)
            assert action.shape == (1,) and -1.0 <= action[0] <= 1.0
            steering.append(action[0])
            _, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        successes += info["is_success"]
        assert not info["collision"]
    assert successes >= 3


def test_unknown_scenario_and_driver_are_clear_errors():
    with pytest.raises(ValueError, match="scenario"):
        drive(DriveConfig(scenario="roundabout", episodes=1))
    with pytest.raises(ValueError, match="driver"):
        drive(DriveConfig(driver="human", episodes=1))
    with pytest.raises(ValueError, match="expert"):
        make_expert("roundabout")


def test_drive_command_writes_the_summary(tmp_path):
    out = tmp_path / "summary.json"
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "scenarios.drive",
            "--scenario=overtake",
            "--driver=zero",
            "--episodes=2",
            "--seed=3",
            f"--json={out}",
            "--progress=false",
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    summary = json.loads(out.read_text())
    for key in ("success_rate", "collision_rate", "route_off_rate", "mean_distance", "steps_per_s"):
        assert key in summary
    assert summary["success_rate"] == 0.0  # never steering never reaches lane 3
    assert summary["mean_distance"] > 50.0
    assert "overtake" in result.stdout and "success 0%" in result.stdout
    assert np.isfinite(summary["steps_per_s"])
