"""A person records by keyboard, as a person would: the real recorder runs in a real X server
(Xvfb), its window is found with ``xwininfo`` and keys are pressed with ``xdotool``.

Skipped only where no X server can be started (Xvfb, xdotool or xwininfo missing: ``make test``
installs them on Debian). The window's title carries its state (ready, countdown, driving,
episode over), which is how the test, like a person, knows when to press what.
"""

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pygame
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from guides.display import YOU
from pipeline.mcap_log import summarize
from pipeline.recipes import recipe
from pipeline.session import make_training_env

TOOLS = ("Xvfb", "xdotool", "xwininfo", "import")
pytestmark = pytest.mark.skipif(
    any(shutil.which(tool) is None for tool in TOOLS),
    reason="needs an X server and its tools: apt-get install xvfb xdotool x11-utils imagemagick",
)
DURATION = 3.0
"""Simulated seconds per test episode: 15 steps at 5 Hz."""


@pytest.fixture()
def display():
    """A fresh Xvfb on a free display (Xvfb picks the number and writes it to a pipe)."""
    read, write = os.pipe()
    server = subprocess.Popen(
        ["Xvfb", "-displayfd", str(write), "-screen", "0", "1280x800x24", "-nolisten", "tcp"],
        pass_fds=(write,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(write)
    with os.fdopen(read) as numbers:
        number = numbers.readline().strip()
    if not number:
        server.kill()
        pytest.skip("Xvfb did not start")
    yield f":{number}"
    server.terminate()
    server.wait(timeout=10)


class Window:
    """The recorder's window on ``display``, seen as a person sees it."""

    def __init__(self, display: str) -> None:
        self.env = {**os.environ, "DISPLAY": display}
        self.id = ""

    def x(self, *command: str) -> str:
        return subprocess.run(
            command, env=self.env, capture_output=True, text=True, check=True
        ).stdout

    def title(self) -> str:
        found = re.search(
            r'(0x[0-9a-f]+) "pta-rlhg guide \(keyboard\): ([^"]*)"',
            self.x("xwininfo", "-root", "-children"),
        )
        if found:
            self.id = found.group(1)
        return found.group(2) if found else ""

    def wait_for(self, state: str, timeout: float = 30.0) -> float:
        """Wait until the title shows ``state``; returns when it was first seen."""
        deadline = time.perf_counter() + timeout
        while time.perf_counter() < deadline:
            if state in self.title():
                return time.perf_counter()
            time.sleep(0.02)
        raise AssertionError(f"the window never showed {state!r} (title: {self.title()!r})")

    def key(self, *keys: str, action: str = "key") -> None:
        self.x("xdotool", "windowfocus", "--sync", self.id)
        self.x("xdotool", action, *keys)

    def screenshot(self, path: Path) -> None:
        self.x("import", "-window", self.id, str(path))


@pytest.mark.slow
def test_a_person_records_by_keyboard_in_real_time(tmp_path, display):
    root = tmp_path / "by-hand"
    command = [
        sys.executable,
        "-m",
        "pipeline.record",
        "--scenario=overtake",
        "--guide=keyboard",
        "--episodes=5",
        f"--duration={DURATION}",
        "--countdown=1",
        f"--dataset={root}",
    ]
    window = Window(display)
    recorder = subprocess.Popen(
        command,
        env={**window.env, "XDG_RUNTIME_DIR": "/tmp", "HF_HUB_OFFLINE": "1"},
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        window.wait_for("episode 0 ready", timeout=60)
        # episode 0: wait, hold Left for a second, let go; kept with Space on the end screen
        window.key("space")
        driving = window.wait_for("episode 0 driving")
        time.sleep(0.6)
        window.key("Left", action="keydown")
        time.sleep(0.5)
        window.screenshot(tmp_path / "guide-window.png")
        time.sleep(0.5)
        window.key("Left", action="keyup")
        over = window.wait_for("episode 0 episode over")
        window.key("space")  # keeps episode 0 and starts the next one (after the countdown)
        # episode 1: driven, then discarded with Backspace; it comes back to be driven again
        window.wait_for("episode 1 driving")
        window.wait_for("episode 1 episode over")
        window.key("BackSpace")
        window.wait_for("episode 1 ready")
        # the retry of episode 1: Esc while driving ends the session, the episode is dropped
        window.key("space")
        window.wait_for("episode 1 driving")
        time.sleep(0.5)
        window.key("Escape")
        out, err = recorder.communicate(timeout=60)
    finally:
        if recorder.poll() is None:
            recorder.kill()
            recorder.wait()
    assert recorder.returncode == 0, err[-2000:]
    assert "recorded 1 episodes kept, 1 discarded" in out, out + err
    _keep_artifact(tmp_path / "guide-window.png")

    dataset = LeRobotDataset(f"local/{root.name}", root=root)
    assert dataset.meta.total_episodes == 1  # the discarded and the unfinished are not there
    actions = np.array(dataset.hf_dataset["action"], np.float32).reshape(-1)
    steps = len(actions)
    assert 10 <= steps <= DURATION * 5, "holding Left for a second does not end the episode"
    wall = over - driving
    print(f"episode 0: {steps} steps ({steps / 5:.1f} s simulated) in {wall:.2f} s of wall time")
    assert 0.8 * steps / 5 - 0.3 <= wall <= 1.5 * steps / 5 + 1.5, (steps, wall)

    steered = actions < 0
    assert actions[0] == 0.0 and actions[-1] == 0.0  # no key at the start, released at the end
    assert np.all(actions <= 0.0) and actions.min() == -1.0  # Left ramps to full left
    assert 3 <= steered.sum() <= 8, actions  # about 1 s of Left at 5 Hz
    assert np.all(np.diff(np.flatnonzero(steered)) == 1), actions  # one press, one stretch

    _assert_observations_replay_headless(dataset, actions)
    _assert_card_and_log_name_the_guide(root)
    _assert_screenshot_shows_the_person_driving(tmp_path / "guide-window.png")


def _assert_observations_replay_headless(dataset, actions) -> None:
    """The frames stored by the recorder with its window open under X are byte for byte those
    of the same episode replayed here without any window."""
    # make record's traffic: the scenario's recipe (overtaking leaves out cars from behind)
    env = make_training_env("overtake", 1.0, recipe("overtake").rear_vacancy)
    env.unwrapped.config["duration"] = DURATION
    obs, _ = env.reset(seed=0)
    for i, action in enumerate(actions):
        stored = (dataset[i]["observation.image"].numpy() * 255).round().astype(np.uint8)
        assert np.array_equal(stored.transpose(1, 2, 0), obs["image"]), f"frame {i}"
        obs, *_ = env.step(np.array([action], np.float32))


def _assert_card_and_log_name_the_guide(root: Path) -> None:
    card = (root / "README.md").read_text()
    assert "guide: keyboard (ramp=0.34, realtime_factor=1.0)" in card, card
    row = json.loads((root / "meta" / "pta_episodes.jsonl").read_text().splitlines()[0])
    assert row["guide"] == "keyboard" and row["guide_settings"]["realtime_factor"] == 1.0
    (log,) = (root / "logs").glob("*.mcap")
    summary = summarize(log)
    assert summary["episodes"] == 1 and summary["guides"] == ["keyboard"]


def _assert_screenshot_shows_the_person_driving(path: Path) -> None:
    shot = pygame.image.load(str(path))
    assert shot.get_size() == (960 + 320, 440)
    assert tuple(shot.get_at((2, 200)))[:3] == YOU  # the red border: the person drives
    pixels = pygame.surfarray.array3d(shot)
    assert pixels[10:950, 10:430].std() > 10  # a road with vehicles, not a blank frame


def _keep_artifact(path: Path) -> None:
    folder = os.environ.get("PTA_ARTIFACTS")
    if folder:
        Path(folder).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(folder) / path.name)
