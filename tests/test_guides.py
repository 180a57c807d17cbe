"""The guides: surrogate intervention rule on the real simulator; keyboard and gamepad driven by
real pygame events posted to the event queue (offscreen, no display)."""

import gymnasium as gym
import numpy as np
import pygame
import pytest

import scenarios
from guides import SurrogateConfig, SurrogateHuman
from guides.gamepad import PROFILES, Axis, GamepadGuide
from guides.keyboard import KeyboardGuide
from scenarios.experts import OvertakeExpert


@pytest.fixture()
def overtake():
    env = gym.make(scenarios.ENV_IDS["overtake"])
    env.reset(seed=0)
    return env


def post(kind, **attributes):
    pygame.event.post(pygame.event.Event(kind, **attributes))


def test_surrogate_demonstrates_when_there_is_no_agent(overtake):
    guide = SurrogateHuman("overtake", SurrogateConfig(action_noise=0.0))
    decision = guide(overtake, None)
    assert decision.takeover and decision.reason == "demonstration"
    assert guide.is_surrogate and guide.kind == "surrogate"


def test_surrogate_leaves_an_expert_like_agent_alone(overtake):
    guide = SurrogateHuman("overtake")
    expert = OvertakeExpert()
    for _ in range(25):
        decision = guide(overtake, expert(overtake))
        assert not decision.takeover
        overtake.step(expert(overtake))


def test_surrogate_takes_over_after_disagreement_and_reaction_delay(overtake):
    config = SurrogateConfig(disagreement_steps=2, reaction_delay=1, min_hold=3, ttc_threshold=0)
    guide = SurrogateHuman("overtake", config)
    decisions = []
    for _ in range(6):
        decision = guide(overtake, np.array([1.0], np.float32))  # hard right, against the expert
        decisions.append(decision)
        overtake.step(decision.action if decision.takeover else np.array([1.0]))
    flags = [d.takeover for d in decisions]
    assert flags[:2] == [False, False]  # two disagreeing steps, then one step of reaction
    assert True in flags[2:4]
    first = flags.index(True)
    assert decisions[first].reason in ("disagreement", "danger")
    assert all(flags[first : first + config.min_hold])


def test_tired_surrogate_stops_intervening(overtake):
    guide = SurrogateHuman("overtake", SurrogateConfig(fatigue=0.0))
    guide.reset(episode=3)
    for _ in range(6):
        assert not guide(overtake, np.array([1.0], np.float32)).takeover


def test_keyboard_takes_over_while_a_key_is_held(overtake):
    guide = KeyboardGuide("steering", window=False)
    pygame.event.clear()
    agent = np.zeros(1, np.float32)
    assert not guide(overtake, agent).takeover
    post(pygame.KEYDOWN, key=pygame.K_LEFT)
    commands = [guide(overtake, agent) for _ in range(4)]
    assert all(d.takeover for d in commands)
    assert commands[0].action[0] < 0 and commands[-1].action[0] == -1.0  # ramps to full left
    post(pygame.KEYUP, key=pygame.K_LEFT)
    released = guide(overtake, agent)
    assert not released.takeover and released.action[0] == 0.0
    assert guide.interventions == 1


def test_keyboard_pedal_and_window_close():
    env = gym.make(scenarios.ENV_IDS["left_turn"])
    env.reset(seed=0)
    guide = KeyboardGuide("pedal", window=False)
    pygame.event.clear()
    post(pygame.KEYDOWN, key=pygame.K_DOWN)
    assert guide(env, np.zeros(1, np.float32)).action[0] < 0  # down arrow brakes
    post(pygame.QUIT)
    with pytest.raises(KeyboardInterrupt):
        guide(env, np.zeros(1, np.float32))


def test_keyboard_window_renders_offscreen(overtake):
    guide = KeyboardGuide("steering", window=True)
    guide(overtake, None)
    frame = pygame.surfarray.array3d(guide.window.screen)
    assert frame.shape == (640, 360, 3) and frame.std() > 0


def test_gamepad_axis_deadzone_and_release(overtake):
    guide = GamepadGuide("steering", window=False)
    pygame.event.clear()
    agent = np.zeros(1, np.float32)
    post(pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=0, value=0.05)  # inside the deadzone
    assert not guide(overtake, agent).takeover
    post(pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=0, value=-0.6)
    decision = guide(overtake, agent)
    assert decision.takeover and decision.action[0] < -0.5
    post(pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=0, value=0.0)
    flags = [guide(overtake, agent).takeover for _ in range(guide.profile.release_steps)]
    assert flags[:-1] == [True] * (guide.profile.release_steps - 1) and flags[-1] is False
    post(pygame.JOYBUTTONDOWN, joy=0, instance_id=0, button=0)
    assert guide(overtake, agent).takeover  # the takeover button alone gives control
    assert guide.interventions == 2


def test_g29_pedals_rest_at_plus_one():
    env = gym.make(scenarios.ENV_IDS["left_turn"])
    env.reset(seed=0)
    guide = GamepadGuide("pedal", profile="g29", window=False)
    pygame.event.clear()
    assert not guide(env, np.zeros(1, np.float32)).takeover  # both pedals released (+1)
    post(pygame.JOYAXISMOTION, joy=0, instance_id=0, axis=1, value=-1.0)  # brake fully pressed
    decision = guide(env, np.zeros(1, np.float32))
    assert decision.takeover and decision.action[0] == pytest.approx(-1.0)
    assert PROFILES["g29"].throttle.index == 2


def test_axis_inversion_by_configuration():
    inverted = Axis(0, rest=0.0, full=-1.0, deadzone=0.0)
    assert inverted.read(-0.5) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="profile"):
        GamepadGuide("steering", profile="wheel", window=False)
