"""The one preprocessing function: s_t = [x_{t-1}, x_t] as two grayscale frames."""

import gymnasium as gym
import numpy as np
import pytest

import scenarios
from scenarios import FrameStacker, policy_state, to_grayscale


def test_policy_state_shapes_and_order():
    rng = np.random.default_rng(0)
    previous, current = (rng.integers(0, 256, (45, 80, 3), dtype=np.uint8) for _ in range(2))
    state = policy_state(previous, current)
    assert state.shape == (2, 45, 80) and state.dtype == np.uint8
    np.testing.assert_array_equal(state[0], to_grayscale(previous))
    np.testing.assert_array_equal(state[1], to_grayscale(current))
    batch = policy_state(np.stack([previous] * 4), np.stack([current] * 4))
    assert batch.shape == (4, 2, 45, 80)
    np.testing.assert_array_equal(batch[2], state)


def test_grayscale_weights():
    pixel = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255], [100, 100, 100]]], np.uint8)
    np.testing.assert_array_equal(to_grayscale(pixel)[0], [76, 150, 29, 100])


def test_bad_frames_are_rejected():
    with pytest.raises(ValueError, match="RGB"):
        to_grayscale(np.zeros((45, 80), np.uint8))
    with pytest.raises(ValueError, match="shape"):
        policy_state(np.zeros((45, 80, 3), np.uint8), np.zeros((44, 80, 3), np.uint8))


def test_first_frame_repeats_at_reset_on_the_real_simulator():
    env = gym.make(scenarios.ENV_IDS["overtake"])
    obs, _ = env.reset(seed=0)
    stacker = FrameStacker()
    first = stacker.reset(obs["image"])
    np.testing.assert_array_equal(first[0], first[1])
    assert first.any(), "the repeated frame is the real first frame, not zeros"
    obs, *_ = env.step(np.zeros(1))
    second = stacker(obs["image"])
    np.testing.assert_array_equal(second[0], first[1])
    np.testing.assert_array_equal(second[1], to_grayscale(obs["image"]))
