"""The guides: surrogate intervention rule on the real simulator; keyboard and gamepad driven by
real pygame events posted to the event queue (offscreen, no display). ``test_person.py`` drives
the real recorder in a real X server."""

import time

import gymnasium as gym
import numpy as np
import pygame
import pytest

import scenarios
from guides import SessionEnded, SurrogateConfig, SurrogateHuman
from guides.display import YOU
from guides.gamepad import PROFILES, Axis, GamepadGuide
from guides.keyboard import KeyboardGuide
from guides.surrogate import DAGGER_SPEED_OFFSETS
from pipeline.record import RecordConfig
from pipeline.rollout import run_episode
from pipeline.session import guide_of, make_guide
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
    expert = OvertakeExpert(perception=guide.expert.perception)  # drives as the guide would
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


def test_a_surrogate_that_labels_every_step_says_what_its_expert_would_do(overtake):
    labelling = SurrogateHuman("overtake", SurrogateConfig(label_every_step=True))
    silent = SurrogateHuman("overtake")
    expert = OvertakeExpert(perception=labelling.expert.perception)
    for _ in range(10):
        wanted = np.asarray(expert(overtake), np.float32)
        decision = labelling(overtake, wanted + 0.1)  # close enough that it leaves the agent be
        assert not decision.takeover
        np.testing.assert_allclose(decision.label, wanted, atol=1e-6)
        assert silent(overtake, wanted + 0.1).label is None
        overtake.step(wanted)
    assert labelling.settings == {"label_every_step": True} and silent.settings == {}


def test_each_episodes_noise_is_its_own_stream_after_one_spent_draw(overtake):
    """Episode k's noise is the stream (seed, k) after its first draw, which is spent (it once
    decided a tired surrogate's willingness): drawing it keeps every recorded dataset and run
    reproducible, and an episode's noise does not depend on the episodes before it."""
    config = SurrogateConfig(seed=7)
    guide = SurrogateHuman("overtake", config)
    expert = OvertakeExpert(perception=guide.expert.perception)
    wanted = np.asarray(expert(overtake), np.float32)
    for episode in (3, 0, 3):
        guide.reset(episode)
        stream = np.random.default_rng([7, episode])
        stream.uniform()
        expected = [np.clip(wanted + stream.normal(0.0, 0.05, 1), -1, 1) for _ in range(5)]
        driven = [guide(overtake, None) for _ in range(5)]
        assert all(d.reason == "demonstration" for d in driven)
        np.testing.assert_allclose([d.action for d in driven], expected, atol=1e-6)
        np.testing.assert_allclose(driven[0].label, wanted, atol=1e-6)  # labelled without noise


@pytest.mark.parametrize("bias", [0.25, -0.25])
def test_a_lane_change_is_not_danger_but_drifting_off_the_road_is(bias):
    """An agent a quarter off the expert's steering (within the disagreement rule) changes lane
    twice and is never taken over: mid-change the ego is far from its old lane's centre while
    holding the crossing heading, which is not a route-off. Steering steadily to the right, it
    is taken over for danger before it leaves the road."""
    env = gym.make(scenarios.ENV_IDS["overtake"])
    env.reset(seed=0)
    config = SurrogateConfig(ttc_threshold=0.0, action_noise=0.0)
    guide = SurrogateHuman("overtake", config)
    expert = OvertakeExpert(perception=guide.expert.perception)
    lanes, done = set(), False
    while not done:
        action = np.clip(expert(env) + bias, -1.0, 1.0).astype(np.float32)
        assert not guide(env, action).takeover
        _, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
        lanes.add(env.unwrapped.paper_lane())
    assert lanes == {1, 2, 3} and info["is_success"]

    env.reset(seed=0)
    guide = SurrogateHuman("overtake", config)
    right = np.array([0.3], np.float32)
    decisions, done = [], False
    while not done:
        decisions.append(guide(env, right))
        _, _, terminated, truncated, info = env.step(right)
        done = terminated or truncated
    assert info["route_off"]
    takeovers = [d.reason for d in decisions if d.takeover]
    assert takeovers and takeovers[0] == "danger"


def test_the_surrogate_takes_over_in_every_episode(overtake):
    """It never tires: a disagreeing agent is taken over however many episodes came before."""
    guide = SurrogateHuman("overtake", SurrogateConfig(ttc_threshold=0.0))
    guide.reset(episode=50)
    decisions = [guide(overtake, np.array([1.0], np.float32)) for _ in range(6)]
    assert any(d.takeover and d.reason == "disagreement" for d in decisions)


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


def short(scenario: str, seconds: float):
    env = gym.make(scenarios.ENV_IDS[scenario])
    env.unwrapped.config["duration"] = seconds
    return env


def test_the_window_shows_a_drivers_view_a_panel_and_who_drives(overtake):
    guide = KeyboardGuide("steering", window=True)
    guide(overtake, None)  # a demonstration: the person drives
    frame = pygame.surfarray.array3d(guide.window.screen)  # (x, y, rgb)
    assert frame.shape == (960 + 320, 440, 3)
    view, panel = frame[:960], frame[960:]
    assert view[6:-6, 6:-6].std() > 0 and panel.std() > 0
    assert tuple(view[2, 200]) == YOU  # the red border: you drive
    inset = panel[12 : 12 + 240, 208 : 208 + 135]
    policy = np.swapaxes(np.kron(overtake.unwrapped.camera_image(), np.ones((3, 3, 1))), 0, 1)
    np.testing.assert_array_equal(inset, policy)  # the policy's frame, enlarged
    left_turn = gym.make(scenarios.ENV_IDS["left_turn"])
    left_turn.reset(seed=0)
    KeyboardGuide("pedal", window=True)(left_turn, None)
    assert pygame.display.get_surface().get_size() == (640 + 320, 640)


def test_the_window_does_not_change_the_policys_observation():
    def drive(guide):
        env = short("overtake", 3.0)
        steer = iter(0.15 * np.sin(np.arange(100) / 3.0).astype(np.float32))
        pygame.event.clear()
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_SPACE))  # start
        frames, _ = run_episode(env, guide, 0, seed=5, agent=lambda obs: np.array([next(steer)]))
        return frames

    alone = drive(None)
    watched = drive(KeyboardGuide("steering", window=True, realtime_factor=20.0, countdown=0))
    assert len(alone) == len(watched) == 15
    for a, b in zip(alone, watched, strict=True):
        assert a.image.tobytes() == b.image.tobytes() and a.state.tobytes() == b.state.tobytes()
        assert not b.is_intervention


def test_a_person_drives_in_wall_clock_time_and_the_surrogate_does_not():
    env = short("overtake", 2.0)
    guide = KeyboardGuide("steering", window=False, realtime_factor=2.5)
    start = time.perf_counter()
    frames, summary = run_episode(env, guide, 0, seed=1)
    took = time.perf_counter() - start
    assert len(frames) == 10 and summary.guide_settings["realtime_factor"] == 2.5
    assert 0.75 <= summary.wall_s <= took < 2.0  # 10 steps at 5 Hz x 2.5 = 0.8 s
    env = gym.make(scenarios.ENV_IDS["overtake"])
    frames, summary = run_episode(env, SurrogateHuman("overtake"), 0, seed=1)
    assert summary.wall_s < 0.5 * len(frames) / 5  # 15 s of driving in well under 7.5 s
    assert summary.guide_settings == {}


def drive_one(guide, *keys):
    """One short episode, started with Space; then ``keys`` are pressed on the end screen."""
    env = short("overtake", 0.4)
    pygame.event.clear()
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_SPACE))
    _, summary = run_episode(env, guide, 0, seed=2)
    for key in keys:
        pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=key))
    return env, summary


def test_the_end_of_episode_screen_keeps_discards_and_ends():
    guide = KeyboardGuide("steering", window=True, realtime_factor=10.0, countdown=0)
    _, summary = drive_one(guide, pygame.K_BACKSPACE)
    assert guide.review(summary) is False and guide.discarded == 1
    _, summary = drive_one(guide, pygame.K_RETURN)
    assert guide.review(summary) is True and guide.kept == 1
    env, summary = drive_one(guide, pygame.K_ESCAPE)
    assert guide.review(summary) is True and guide.kept == 2  # Esc keeps the finished episode
    with pytest.raises(SessionEnded, match="Esc"):  # ... and ends the session
        run_episode(env, guide, 1, seed=3)


def test_closing_the_window_mid_episode_ends_the_session():
    guide = KeyboardGuide("steering", window=True, realtime_factor=10.0, countdown=0)
    env = short("overtake", 2.0)
    pygame.event.clear()
    pygame.event.post(pygame.event.Event(pygame.KEYDOWN, key=pygame.K_SPACE))
    pygame.event.post(pygame.event.Event(pygame.QUIT))
    with pytest.raises(SessionEnded, match="closed"):
        run_episode(env, guide, 0, seed=0)
    assert "_automatic_rendering" not in vars(env.unwrapped)  # the pacing hook is gone


def test_make_guide_names_the_persons_guide_and_its_settings():
    wheel = make_guide("left_turn", "g29", realtime_factor=0.5)
    assert wheel.kind == "gamepad" and wheel.realtime and wheel.profile is PROFILES["g29"]
    assert wheel.settings == {"realtime_factor": 0.5, "profile": "g29"}
    assert make_guide("overtake", "gamepad").profile is PROFILES["gamepad"]
    recorded = guide_of(RecordConfig(scenario="left_turn", guide="g29", countdown=0))
    assert recorded.profile is PROFILES["g29"] and recorded.countdown == 0  # the stage's config
    keyboard = make_guide("overtake", "keyboard")
    assert keyboard.settings == {"realtime_factor": 1.0, "ramp": 0.34}
    assert not make_guide("overtake", "surrogate").realtime
    with pytest.raises(ValueError, match="realtime_factor must be > 0"):
        make_guide("overtake", "keyboard", realtime_factor=0.0)
    with pytest.raises(ValueError, match="g29"):
        make_guide("overtake", "wheel")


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


def test_a_gamepad_button_starts_and_keeps_and_the_window_shows_notices():
    guide = GamepadGuide("steering", window=True, realtime_factor=10.0, countdown=0)
    env = short("overtake", 0.4)
    pygame.event.clear()
    pygame.event.post(pygame.event.Event(pygame.JOYBUTTONDOWN, joy=0, instance_id=0, button=3))
    _, summary = run_episode(env, guide, 0, seed=2)
    assert summary.steps == 2 and summary.guide_settings["profile"] == "gamepad"
    pygame.event.post(pygame.event.Event(pygame.JOYBUTTONDOWN, joy=0, instance_id=0, button=3))
    assert guide.review(summary) is True
    before = pygame.surfarray.array3d(guide.window.screen).astype(float)
    guide.notice("learning: 40 updates ...")
    assert pygame.display.get_caption()[0].endswith("learning")
    after = pygame.surfarray.array3d(guide.window.screen).astype(float)
    assert after[:960].mean() < before[:960].mean()  # the view is dimmed under the notice


def test_the_surrogates_expert_decides_from_the_configured_perception():
    for scenario in ("overtake", "left_turn"):
        for perception in ("camera", "full"):
            guide = SurrogateHuman(scenario, SurrogateConfig(perception=perception))
            assert guide.expert.perception == perception
    # by default the surrogate decides on what the frames show, in both scenarios
    assert SurrogateHuman("left_turn").expert.perception == "camera"
    assert SurrogateHuman("overtake").expert.perception == "camera"
    with pytest.raises(ValueError, match="perception must be one of"):
        SurrogateHuman("left_turn", SurrogateConfig(perception="lidar"))


def _takeover_reasons(config: SurrogateConfig, pedal: float, steps: int = 60) -> list[str]:
    """The surrogate's reasons on a left turn whose agent holds ``pedal`` ('' - the agent's)."""
    env = gym.make(scenarios.ENV_IDS["left_turn"])
    env.reset(seed=3)
    guide = SurrogateHuman("left_turn", config)
    reasons = []
    for _ in range(steps):
        decision = guide(env, np.array([pedal], np.float32))
        reasons.append(decision.reason if decision.takeover else "")
        _, _, terminated, truncated, _ = env.step(
            decision.action if decision.takeover else np.array([pedal], np.float32)
        )
        if terminated or truncated:
            break
    return reasons


def test_a_danger_only_surrogate_leaves_a_disagreeing_agent_be_until_danger():
    default = _takeover_reasons(SurrogateConfig(), pedal=-1.0)  # waits where the expert goes
    assert "disagreement" in default
    standing = _takeover_reasons(SurrogateConfig(danger_only=True), pedal=-1.0)
    assert "disagreement" not in standing
    first = [r != "" for r in default].index(True)
    assert not any(standing[: first + 5])  # waiting is no danger until traffic comes close
    rushing = _takeover_reasons(SurrogateConfig(danger_only=True), pedal=1.0)
    assert "danger" in rushing and "disagreement" not in rushing
    takeovers = [r != "" for r in rushing]
    assert not all(takeovers[takeovers.index(True) :])  # hands back once calm, though disagreeing
    guide = SurrogateHuman("left_turn", SurrogateConfig(danger_only=True))
    assert guide.settings == {"danger_only": True}, "no speed labels by default"
    offsets = SurrogateConfig(danger_only=True, speed_offsets=list(DAGGER_SPEED_OFFSETS))
    guide = SurrogateHuman("left_turn", offsets)
    assert guide.settings == {"danger_only": True, "speed_offsets": [-3.0, -1.5, 1.5, 3.0]}
