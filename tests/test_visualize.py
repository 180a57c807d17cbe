"""Episode videos from a real recorded dataset: playable H.264, the banner follows the control
flag, the policy panel is the policy input, and bad arguments give one line."""

import json
import subprocess
import sys

import av
import cv2
import numpy as np
import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from evaluation.visualize import (
    AGENT_COLOUR,
    BANNER_H,
    END_FRAMES,
    FRAME_H,
    FRAME_W,
    GUIDE_COLOUR,
    OUTCOME_COLOURS,
    POLICY_W,
    VIEW_H,
    VIEW_W,
    VisualizeConfig,
    compose,
    episode_from_dataset,
    strip_chart,
    visualize,
)
from pipeline.agent import PolicyAgent
from pipeline.dataset import features_for
from pipeline.offline_data import load_transitions
from pipeline.record import RecordConfig, record
from pipeline.rollout import run_episode
from pipeline.session import make_guide, make_training_env
from pipeline.writer import EpisodeWriter
from policies.config import PolicyConfig
from policies.networks import make_actor

GUIDED = 2
"""The dataset's third episode: a still agent the surrogate takes over from now and then."""


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """Two surrogate demonstrations (make record), then one guided episode (as fine-tuning
    writes them): an agent that never steers, the surrogate taking over and handing back."""
    root = tmp_path_factory.mktemp("viz") / "demos"
    record(RecordConfig(scenario="overtake", guide="surrogate", episodes=2, dataset=str(root)))
    actor = make_actor(PolicyConfig(kind="cnn"))
    with torch.no_grad():
        actor.decoder[-1].weight.zero_()
        actor.decoder[-1].bias.zero_()
    env = make_training_env("overtake", 1.0)
    base = env.unwrapped
    fps = base.config["policy_frequency"]
    features = features_for(base.ACTION_NAME)
    with EpisodeWriter(root, f"local/{root.name}", fps, features, base.TASK) as writer:
        frames, summary = run_episode(
            env, make_guide("overtake", "surrogate"), GUIDED, 1, agent=PolicyAgent(actor.eval())
        )
        writer.write(frames, {**summary.__dict__, "guide": "surrogate", "surrogate": True})
    env.close()
    return root


def _decode(path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(path))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    capture.release()
    return frames


def _nearest(pixel: np.ndarray, colours: dict) -> str:
    return min(colours, key=lambda k: np.abs(pixel - np.array(colours[k])).sum())


def _summaries(root) -> dict[int, dict]:
    lines = (root / "meta" / "pta_episodes.jsonl").read_text().splitlines()
    return {row["index"]: row for row in map(json.loads, lines)}


@pytest.mark.slow
def test_every_episode_becomes_a_playable_h264_video_and_a_png(dataset, tmp_path, one_thread):
    paths = visualize(VisualizeConfig(dataset=str(dataset), out=str(tmp_path)))
    assert [p.name for p in paths] == ["episode_0.mp4", "episode_1.mp4", "episode_2.mp4"]
    summaries = _summaries(dataset)
    for k, path in enumerate(paths):
        frames = _decode(path)
        assert len(frames) == summaries[k]["steps"] + END_FRAMES
        assert frames[0].shape == (FRAME_H, FRAME_W, 3)
        with av.open(str(path)) as container:
            stream = container.streams.video[0]
            assert (stream.codec_context.name, stream.format.name) == ("h264", "yuv420p")
        png = cv2.imread(str(path.with_suffix(".png")))
        assert png.shape == (FRAME_H, FRAME_W, 3)
        status = {"running": (0, 0, 0), **OUTCOME_COLOURS}  # the bottom line's colours
        assert _nearest(frames[0][FRAME_H - 4, 4], status) == "running"
        assert _nearest(frames[-1][FRAME_H - 4, 4], status) == _outcome(summaries[k])


def _outcome(row: dict) -> str:
    for key, name in (("success", "success"), ("collision", "collision")):
        if row[key]:
            return name
    return "route-off" if row["route_off"] else "wrong destination"


def test_the_banner_colour_follows_is_intervention(dataset, tmp_path, one_thread):
    path = visualize(VisualizeConfig(dataset=str(dataset), episode=GUIDED, out=str(tmp_path)))[0]
    table = LeRobotDataset(f"local/{dataset.name}", root=dataset, episodes=[GUIDED]).hf_dataset
    flags = np.asarray(table.with_format("numpy")["complementary_info.is_intervention"], bool)
    assert 0 < flags.sum() < len(flags), "the guided episode has both drivers"
    colours = {"agent": AGENT_COLOUR, "guide": GUIDE_COLOUR}
    banner = [_nearest(f[3, FRAME_W - 8].astype(int), colours) for f in _decode(path)]
    assert banner[: len(flags)] == ["guide" if f else "agent" for f in flags]
    assert len(set(banner[:-END_FRAMES])) == 2


def test_the_policy_panel_is_what_behaviour_cloning_trains_on(dataset, one_thread):
    view = episode_from_dataset(dataset, GUIDED)
    trained = load_transitions(dataset)
    state = trained.state[trained.episode_index == GUIDED]
    chart = strip_chart(view)
    for t in (0, 1, len(view) // 2, len(view) - 1):
        panel = compose(view, t, chart)[BANNER_H : BANNER_H + VIEW_H, VIEW_W:]
        assert panel.shape == (VIEW_H, POLICY_W, 3)
        shown = panel[::3, ::3, 0].reshape(2, 45, 80)  # x3 nearest-neighbour, grey: R = G = B
        np.testing.assert_array_equal(shown, state[t])


def test_an_episode_out_of_range_is_one_line(dataset, tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "evaluation.visualize", f"--dataset={dataset}", "--episode=7"]
        + [f"--out={tmp_path}"],
        capture_output=True,
        text=True,
    )
    assert result.returncode == 2
    assert result.stderr.strip().splitlines() == [
        f"error: episode 7 is out of range: {dataset} has 3 episodes; choose --episode in 0..2"
    ]
    assert not list(tmp_path.iterdir())


def test_a_missing_dataset_or_a_negative_episode_names_the_fix(dataset, tmp_path):
    with pytest.raises(FileNotFoundError, match="no LeRobot dataset at .*make record"):
        visualize(VisualizeConfig(dataset=str(tmp_path / "none"), out=str(tmp_path / "out")))
    with pytest.raises(ValueError, match=r"episode -1 is out of range: .* 0\.\.2"):
        visualize(VisualizeConfig(dataset=str(dataset), episode=-1, out=str(tmp_path / "out")))
    assert not (tmp_path / "out").exists()


def test_lerobots_own_rerun_view_works_through_the_adapter(dataset, tmp_path):
    """The stock ``lerobot-dataset-viz`` fails on our 0-d actions; its ``visualize_dataset``
    behind :class:`_VectorActions` writes a recording with the action in it."""
    import rerun.dataframe as rd

    from evaluation.visualize import write_rerun

    path = write_rerun(dataset, 1, tmp_path)
    recording = rd.load_recording(str(path))
    entities = {c.entity_path for c in recording.schema().component_columns()}
    assert {"/observation.image", "/action/0", "/next.done"} <= entities
    actions = recording.view(index="frame_index", contents="/action/0").select().read_all()
    assert actions.num_rows == _summaries(dataset)[1]["steps"]
