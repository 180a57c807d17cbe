"""Episodes you can watch: an MP4 and a PNG frame per episode of a dataset or of a test run.

    python -m evaluation.visualize --dataset=datasets/overtake-demos --episode=3 --out=videos

Every frame shows, top to bottom: a banner saying who is in control (agent or guide, from
``complementary_info.is_intervention``); the driver's view (the stored 45x80 camera frame enlarged
with nearest-neighbour, or, for ``make evaluate VIDEOS=n``, highway-env's wider render of the
scene) beside the policy's two stacked grayscale frames exactly as the policy gets them
(``scenarios.state.policy_state``); a strip chart of the action (and the agent's proposal in
guided episodes) with a cursor at the current step; a status line, with the outcome on the
closing frames. The videos are H.264 (browser-playable), written with PyAV (a lerobot dependency).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import av
import cv2
import draccus
import numpy as np
import torch
from highway_env.envs.common.graphics import EnvViewer
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.cli import one_line_errors
from pipeline.dataset import total_episodes
from pipeline.offline_data import (
    assemble,
    decode_images,
    episode_summaries,
    transitions_from_frames,
)

AGENT_COLOUR = (40, 110, 230)
"""RGB of the banner while the agent drives."""
GUIDE_COLOUR = (240, 140, 0)
"""RGB of the banner while the guide (a person or the surrogate) drives."""
OUTCOME_COLOURS = {
    "success": (30, 170, 70),
    "collision": (210, 40, 40),
    "route-off": (150, 60, 200),
    "wrong destination": (200, 160, 0),
    "time limit": (110, 110, 110),
    "ended": (110, 110, 110),
}
"""RGB of the closing status line per outcome (``ended``: a dataset episode that terminated
without success or collision and has no summary row to say whether it left the route)."""
VIEW_H, VIEW_W = 270, 480
"""The driver's view panel (the 45x80 camera frame x6)."""
POLICY_W = 240
"""Width of the policy-input panel: two 45x80 grayscale frames x3, stacked."""
BANNER_H, STRIP_H, STATUS_H = 32, 120, 26
FRAME_W, FRAME_H = VIEW_W + POLICY_W, BANNER_H + VIEW_H + STRIP_H + STATUS_H
END_FRAMES = 5
"""Closing frames that hold the last view with the outcome (1 s at the scenarios' 5 Hz)."""
SCENE_SCALING = 5.0
"""Pixels per metre of the scene render in test videos: 96 m x 54 m, about twice the field of the
overtaking camera (1.75 px/m) and three times the left turn's (2.5 px/m)."""
FONT = cv2.FONT_HERSHEY_SIMPLEX


@dataclass
class EpisodeView:
    """What a video shows of one episode, one row per policy step."""

    title: str
    """Top-left of the status line (dataset and episode, or test seed)."""
    driver: np.ndarray
    """(T, H, W, 3) uint8 RGB driver's view; resized to the panel with nearest-neighbour."""
    state: np.ndarray
    """(T, 2, 45, 80) uint8 policy state, older frame first."""
    action: np.ndarray
    """(T,) executed action."""
    policy_action: np.ndarray
    """(T,) the agent's proposal (equal to ``action`` where the agent drove)."""
    is_intervention: np.ndarray
    """(T,) bool - the guide was in control."""
    outcome: str
    """A key of :data:`OUTCOME_COLOURS`."""
    fps: int = 5
    action_name: str = "action"
    driver_label: str = "driver's view"
    final_driver: np.ndarray | None = None
    """The view after the last step (test videos - the crash itself), for the closing frames."""

    def __len__(self) -> int:
        return len(self.action)

    @property
    def kind(self) -> str:
        """demonstration (the guide drove throughout), guided, or agent alone."""
        if self.is_intervention.all():
            return "demonstration"
        return "guided episode" if self.is_intervention.any() else "agent alone"

    @property
    def guided(self) -> bool:
        """Agent and guide both drove: the agent's proposal is worth its own line."""
        return bool(self.is_intervention.any() and not self.is_intervention.all())


def frame_count(view: EpisodeView) -> int:
    """Frames of the video of ``view``: one per step, then :data:`END_FRAMES`."""
    return len(view) + END_FRAMES


def _text(image, text, origin, scale=0.45, colour=(255, 255, 255), thickness=1) -> None:
    cv2.putText(image, text, origin, FONT, scale, colour, thickness, cv2.LINE_AA)


def _label(image, text, origin, colour=(255, 255, 0)) -> None:
    """Small text on a black box, readable over any picture."""
    (w, h), _ = cv2.getTextSize(text, FONT, 0.4, 1)
    x, y = origin
    image[max(y - h - 3, 0) : y + 4, max(x - 3, 0) : x + w + 3] = 0
    _text(image, text, origin, 0.4, colour)


def _x(step: int, steps: int) -> int:
    return int(round(40 + (FRAME_W - 50) * step / max(steps - 1, 1)))


def _y(value: float) -> int:
    return int(round(10 + (STRIP_H - 20) * (1.0 - float(np.clip(value, -1, 1))) / 2))


def strip_chart(view: EpisodeView) -> np.ndarray:
    """(STRIP_H, FRAME_W, 3) chart of the whole episode, without the cursor: guided steps shaded,
    the action in white, the agent's proposal in cyan (guided episodes)."""
    chart = np.full((STRIP_H, FRAME_W, 3), 25, np.uint8)
    steps = len(view)
    for t in np.flatnonzero(view.is_intervention):
        x0, x1 = _x(t, steps), _x(t + 1, steps) if t + 1 < steps else FRAME_W - 10
        chart[_y(1) : _y(-1) + 1, x0:x1] = (90, 60, 20)
    for value in (-1.0, 0.0, 1.0):
        cv2.line(chart, (40, _y(value)), (FRAME_W - 10, _y(value)), (70, 70, 70), 1)
        _text(chart, f"{value:+.0f}" if value else "0", (8, _y(value) + 4), 0.35, (160,) * 3)
    lines = [(view.action, (255, 255, 255), "executed")]
    if view.guided:
        lines.insert(0, (view.policy_action, (0, 220, 230), "agent's proposal"))
    for k, (values, colour, label) in enumerate(lines):
        points = np.array([(_x(t, steps), _y(v)) for t, v in enumerate(values)], np.int32)
        cv2.polylines(chart, [points], False, colour, 1, cv2.LINE_AA)
        _text(chart, label, (FRAME_W - 150, 14 + 14 * k), 0.38, colour)
    _text(chart, view.action_name, (44, 14), 0.4, (200, 200, 200))
    return chart


def _panel(image: np.ndarray, height: int, width: int) -> np.ndarray:
    if image.shape[:2] == (height, width):
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_NEAREST)


def _policy_panel(state: np.ndarray) -> np.ndarray:
    """The two grayscale frames of the policy state, stacked (older on top), x3; nothing is
    drawn over them (their labels are in the banner)."""
    gray = np.concatenate([_panel(frame, VIEW_H // 2, POLICY_W) for frame in state], axis=0)
    return np.repeat(gray[..., None], 3, axis=2)


def compose(view: EpisodeView, t: int, chart: np.ndarray, closing: bool = False) -> np.ndarray:
    """Frame ``t`` of the video (RGB, FRAME_H x FRAME_W); ``closing`` adds the outcome."""
    frame = np.empty((FRAME_H, FRAME_W, 3), np.uint8)
    guide = bool(view.is_intervention[t])
    frame[:BANNER_H] = GUIDE_COLOUR if guide else AGENT_COLOUR
    _text(frame, "GUIDE in control" if guide else "AGENT in control", (10, 22), 0.6, thickness=2)
    _text(frame, f"({view.kind})", (220, 21), 0.5)
    _text(frame, "policy input: t-1 above, t below", (VIEW_W + 8, 20), 0.4)
    driver = view.final_driver if closing and view.final_driver is not None else view.driver[t]
    top = BANNER_H
    frame[top : top + VIEW_H, :VIEW_W] = _panel(driver, VIEW_H, VIEW_W)
    _label(frame, view.driver_label, (6, top + VIEW_H - 8))
    frame[top : top + VIEW_H, VIEW_W:] = _policy_panel(view.state[t])
    top += VIEW_H
    frame[top : top + STRIP_H] = chart
    x = _x(t, len(view))
    cv2.line(frame, (x, top + 4), (x, top + STRIP_H - 4), (255, 60, 60), 1)
    top += STRIP_H
    status = frame[top:]
    status[:] = OUTCOME_COLOURS[view.outcome] if closing else (0, 0, 0)
    seconds = (t + 1) / view.fps
    line = f"{view.title}   step {t + 1}/{len(view)}   {seconds:.1f} s"
    _text(status, line + (f"   outcome: {view.outcome}" if closing else ""), (8, 18), 0.45)
    return frame


def frames_of(view: EpisodeView):
    """Every frame of the video, in order (a generator: an episode is never held composed)."""
    chart = strip_chart(view)
    for t in range(len(view)):
        yield compose(view, t, chart)
    for _ in range(END_FRAMES):
        yield compose(view, len(view) - 1, chart, closing=True)


def write_video(view: EpisodeView, path: Path) -> Path:
    """``path`` (.mp4, H.264 yuv420p, ``view.fps``) and a PNG of the middle step beside it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with av.open(str(path), "w", options={"movflags": "+faststart"}) as container:
        stream = container.add_stream("libx264", rate=view.fps, options={"crf": "20"})
        stream.width, stream.height, stream.pix_fmt = FRAME_W, FRAME_H, "yuv420p"
        for frame in frames_of(view):
            container.mux(stream.encode(av.VideoFrame.from_ndarray(frame, format="rgb24")))
        container.mux(stream.encode())
    middle = compose(view, len(view) // 2, strip_chart(view))
    cv2.imwrite(str(path.with_suffix(".png")), cv2.cvtColor(middle, cv2.COLOR_RGB2BGR))
    return path


# --- episodes of a dataset --------------------------------------------------------------------
def outcome_of(row: dict) -> str:
    """The outcome of an episode summary or evaluation row (booleans or their CSV strings)."""

    def flag(key: str) -> bool:
        return str(row.get(key)) == "True"

    for key, name in (("success", "success"), ("collision", "collision")):
        if flag(key):
            return name
    if flag("route_off"):
        return "route-off"
    return "wrong destination" if flag("wrong_destination") else "time limit"


COLUMNS = (
    "action",
    "next.done",
    "complementary_info.policy_action",
    "complementary_info.is_intervention",
    "complementary_info.is_success",
    "complementary_info.collision",
)
"""The dataset columns a video reads besides the image (one value per step each)."""


def _dataset_outcome(table: dict, summary: dict | None) -> str:
    """From the episode's last row; the summary tells route-off from wrong destination."""
    last = {k: bool(table[k][-1]) for k in COLUMNS[1:]}
    if last["complementary_info.is_success"]:
        return "success"
    if last["complementary_info.collision"]:
        return "collision"
    if summary is not None:
        return outcome_of(summary)
    return "ended" if last["next.done"] else "time limit"


def check_episode(root: Path, episode: int) -> int:
    """The number of episodes of the dataset at ``root``; a missing dataset or an episode out of
    range raise an error naming the fix."""
    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(
            f"no LeRobot dataset at {root} (no meta/info.json); record one with "
            f"make record DATASET={root} or give --dataset=<a dataset folder>"
        )
    total = total_episodes(root)
    if not 0 <= episode < total:
        raise ValueError(
            f"episode {episode} is out of range: {root} has {total} episodes; "
            f"choose --episode in 0..{total - 1}"
        )
    return total


def episode_from_dataset(root: Path, episode: int, repo_id: str | None = None) -> EpisodeView:
    """Episode ``episode`` of a dataset recorded by the project, as an :class:`EpisodeView`."""
    root = Path(root)
    check_episode(root, episode)
    dataset = LeRobotDataset(repo_id or f"local/{root.name}", root=root, episodes=[episode])
    if "complementary_info.is_intervention" not in dataset.meta.features:
        raise ValueError(f"{root} was not recorded by pta-rlhg: no intervention flags")
    data = dataset.hf_dataset.with_format("numpy")
    order = np.argsort(np.asarray(data["frame_index"]).reshape(-1))
    table = {k: np.asarray(data[k]).reshape(len(order), -1)[order, 0] for k in COLUMNS}
    images = decode_images(dataset.hf_dataset.data.column("observation.image"))[order]
    n = len(order)
    steps = assemble(
        images,
        np.zeros(n, np.int64),
        "frames",
        action=table["action"],
        reward=np.zeros(n),
        done=table["next.done"],
        is_intervention=table["complementary_info.is_intervention"],
        policy_action=table["complementary_info.policy_action"],
    )
    return EpisodeView(
        title=f"{root.name} episode {episode}",
        driver=images,
        state=steps.state,
        action=steps.action[:, 0],
        policy_action=steps.policy_action[:, 0],
        is_intervention=steps.is_intervention,
        outcome=_dataset_outcome(
            table, {r["index"]: r for r in episode_summaries(root)}.get(episode)
        ),
        fps=int(dataset.meta.fps),
        action_name=(dataset.meta.features["action"].get("names") or ["action"])[0],
        driver_label="camera 80x45 (x6), as recorded",
    )


# --- test episodes, from the live simulator -----------------------------------------------------
class SceneRecorder:
    """``make evaluate VIDEOS=n``: videos of the first ``n`` failed and the first ``n`` successful
    test episodes into ``out``. An observer of ``pipeline.policy_eval.drive_unguided``: it renders
    highway-env's view of the scene before every action, with a viewer of its own (the env and its
    random draws are not touched), and only while a video is still wanted."""

    def __init__(self, out: Path, videos: int) -> None:
        self.out, self.videos = Path(out), videos
        self.written = {"success": 0, "failed": 0}
        self.paths: list[Path] = []
        """The videos written, in order."""
        self.context = ""
        """Prefix of the next videos' names (``evaluate`` sets the evaluation seed)."""
        self._viewers: dict[int, EnvViewer] = {}
        self._scene: list[np.ndarray] = []

    @property
    def wanted(self) -> bool:
        return min(self.written.values()) < self.videos

    def step(self, env) -> None:
        if self.wanted:
            self._scene.append(self.render(env))

    def episode(self, row: dict, frames: list, env) -> Path | None:
        scene, self._scene = self._scene, []
        kind = "success" if row["success"] else "failed"
        if not scene or self.written[kind] >= self.videos:
            return None
        self.written[kind] += 1
        steps = transitions_from_frames(frames, 0)
        base = env.unwrapped
        view = EpisodeView(
            title=f"test seed {row['seed']} density {row['density']:.2f}",
            driver=np.stack(scene),
            state=steps.state,
            action=steps.action[:, 0],
            policy_action=steps.policy_action[:, 0],
            is_intervention=steps.is_intervention,
            outcome=outcome_of(row),
            fps=int(base.config["policy_frequency"]),
            action_name=base.ACTION_NAME,
            driver_label="scene (highway-env render); white: camera field, red: blind spot",
            final_driver=self.render(env),
        )
        name = f"{kind}_{self.written[kind] - 1:02d}_{self.context}seed{row['seed']}.mp4"
        self.paths.append(write_video(view, self.out / name))
        return self.paths[-1]

    def render(self, env) -> np.ndarray:
        """highway-env's render of the scene around the ego (VIEW_H x VIEW_W RGB), with the
        camera's field and blind spot outlined."""
        base = env.unwrapped
        viewer = self._viewers.get(id(base))
        if viewer is None:
            config = dict(base.config)
            config.update(offscreen_rendering=True, screen_width=VIEW_W, screen_height=VIEW_H)
            config.update(scaling=SCENE_SCALING, centering_position=list(base.camera.centering))
            viewer = self._viewers[id(base)] = EnvViewer(base, config=config)
        viewer.observer_vehicle = base.vehicle
        viewer.display()
        image = np.ascontiguousarray(viewer.get_image(), np.uint8)
        _outline_camera(image, base)
        return image

    def close(self) -> None:
        for viewer in self._viewers.values():
            viewer.close()
        self._viewers.clear()


def _outline_camera(image: np.ndarray, base) -> None:
    camera = base.camera
    size = np.array([camera.width, camera.height]) / camera.scaling * SCENE_SCALING
    ego = np.array(camera.centering) * (VIEW_W, VIEW_H)
    low = ego - np.array(camera.centering) * size
    cv2.rectangle(image, tuple(low.astype(int)), tuple((low + size).astype(int)), (255,) * 3, 1)
    if base.blind_spot:
        x0, y0, x1, y1 = camera.blind_spot
        a, b = low + (x0, y0) * size, low + (x1, y1) * size
        cv2.rectangle(image, tuple(a.astype(int)), tuple(b.astype(int)), (255, 40, 40), 1)


# --- the command ----------------------------------------------------------------------------------
@dataclass
class VisualizeConfig:
    dataset: str = "datasets/overtake-demos"
    """Dataset folder recorded by the project (make record / make finetune)."""
    episode: int | None = None
    """Episode index to render; left out, every episode of the dataset."""
    out: str = "outputs/videos"
    """Folder for episode_<k>.mp4 and episode_<k>.png (the middle frame)."""
    repo_id: str | None = None
    """Dataset id (default local/<folder name>)."""
    rerun: bool = False
    """Also write lerobot's own Rerun recording (.rrd) of each episode (see docs/videos.md)."""


def visualize(config: VisualizeConfig) -> list[Path]:
    """Write ``episode_<k>.mp4`` and ``episode_<k>.png`` for the chosen episodes."""
    root = Path(config.dataset)
    episodes = [config.episode] if config.episode is not None else None
    if episodes is None:
        episodes = list(range(check_episode(root, 0)))
    out = Path(config.out)
    paths = []
    for k in episodes:
        view = episode_from_dataset(root, k, config.repo_id)
        paths.append(write_video(view, out / f"episode_{k}.mp4"))
        if config.rerun:
            write_rerun(root, k, out, config.repo_id)
    return paths


class _VectorActions(torch.utils.data.Dataset):
    """A LeRobotDataset whose 0-d ``action`` items (lerobot 0.4.4 stores a shape-(1,) feature as
    a scalar column) come back as shape (1,), the form ``lerobot-dataset-viz`` iterates over."""

    def __init__(self, dataset: LeRobotDataset) -> None:
        self.dataset, self.meta, self.repo_id = dataset, dataset.meta, dataset.repo_id

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, index: int) -> dict:
        item = self.dataset[index]
        item["action"] = item["action"].reshape(-1)
        return item


def write_rerun(root: Path, episode: int, out: Path, repo_id: str | None = None) -> Path:
    """lerobot's ``visualize_dataset`` (what ``lerobot-dataset-viz --save 1`` runs) on episode
    ``episode``: ``out/<repo id>_episode_<k>.rrd``, to open with ``rerun FILE.rrd``. It shows the
    camera, action, state, reward and done; not the ``complementary_info`` columns."""
    from lerobot.scripts.lerobot_dataset_viz import visualize_dataset

    root = Path(root)
    check_episode(root, episode)
    dataset = LeRobotDataset(repo_id or f"local/{root.name}", root=root, episodes=[episode])
    return visualize_dataset(
        _VectorActions(dataset), episode, batch_size=64, num_workers=0, save=True, output_dir=out
    )


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=VisualizeConfig)
    extra = " + a Rerun .rrd" if config.rerun else ""
    for path in visualize(config):
        print(f"{path} (+ {path.with_suffix('.png').name}{extra})")


if __name__ == "__main__":
    main()
