"""The perception stage: drive the scenario for frames, fit ``policies.perception`` to the
simulator's object lists, save it as a checkpoint (``config.json`` + ``model.safetensors``).

The simulator labels every frame for free: ``observation["objects"]`` is what a perfect detector
would report from the same frame. The scripted expert drives training episodes (reset seeds below
the evaluation seeds, densities drawn in the training range), every other episode with Gaussian
noise on its command so that the frames also hold the poses of a policy that errs, and half of
them with the test protocol's blind spot, so that the model learns both what a frame shows and
what a blind spot hides. Each step gives one sample: the policy state's two grayscale frames, the
exact object rows, the ego's odometer speed and (for the ego head only) its world velocity.

    python -m pipeline.perception --scenario=left_turn --out=outputs/left_turn/perception
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from pipeline.cli import one_line_errors
from pipeline.protocol import (
    SCENARIO_CAMERAS,
    TEST_BLIND_SPOT,
    check_training_seed,
    checkpoint_folder,
)
from policies.device import resolve_device
from policies.perception import (
    PerceptionConfig,
    PerceptionModel,
    bundled_perception,
    load_perception,
    perception_loss,
    save_perception,
    targets,
)
from scenarios import ENV_IDS
from scenarios.base import ROAD_USER_ROWS
from scenarios.experts import make_expert
from scenarios.state import to_grayscale


@dataclass
class PerceptionStageConfig:
    scenario: str = "overtake"
    """overtake or left_turn."""
    out: str | None = None
    """Checkpoint folder (default outputs/<scenario>/perception)."""
    episodes: int = 60
    """Training episodes driven for frames (about 110 frames each on the left turn)."""
    seed: int = 0
    """First training reset seed; also seeds the driving noise and the fit."""
    density_low: float = 0.5
    """Lowest traffic density of the driven episodes (each draws one in [low, high])."""
    density_high: float = 1.0
    """Highest traffic density of the driven episodes."""
    action_noise: float = 0.3
    """Std of the Gaussian noise on the expert's command, on every other episode."""
    steps: int = 3000
    """Gradient steps of the fit."""
    batch_size: int = 64
    """Frames per gradient step."""
    lr: float = 2e-3
    """Adam learning rate (cosine-decayed to zero over ``steps``)."""
    channels: int = 32
    """Feature channels of the detector (``PerceptionConfig.channels``)."""
    threads: int = 2
    """torch CPU threads."""
    device: str = "auto"
    """Where the fit runs - auto (CUDA when available), cpu or cuda; the model is saved for the
    CPU either way."""
    progress: bool = True
    """Show progress bars."""


@dataclass
class Frames:
    """Samples of one driven set: ``states`` (N, 2, H, W) uint8 policy states, ``objects`` (N,
    rows, 5), ``speed`` (N,) [m/s], ``ego_velocity`` (N, 2) [m/s], ``blind_spot`` (N,) bool,
    ``episode`` (N,) the index of the episode each step belongs to (steps in order)."""

    states: np.ndarray
    objects: np.ndarray
    speed: np.ndarray
    ego_velocity: np.ndarray
    blind_spot: np.ndarray
    episode: np.ndarray

    def __len__(self) -> int:
        return len(self.states)


def perception_config(scenario: str, **options) -> PerceptionConfig:
    """The detector for ``scenario``'s camera (its size, pixels per metre, the ego's place)."""
    if scenario not in SCENARIO_CAMERAS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {sorted(SCENARIO_CAMERAS)}")
    camera = SCENARIO_CAMERAS[scenario]
    return PerceptionConfig(
        width=camera.width,
        height=camera.height,
        scaling=camera.scaling,
        centering=tuple(camera.centering),
        rows=ROAD_USER_ROWS,
        **options,
    )


PERCEPTION_MODES = ("exact", "learned")
"""Where an object-level policy's road users come from: ``exact`` - the simulator's list of what
the frame shows (the upper reference: a perfect perception stage); ``learned`` - a perception
model (``make perception``) applied to the camera's frames."""


def learned_perception(
    mode: str,
    model: str | None,
    scenario: str,
    observation: str = "objects",
    policy: str | None = None,
) -> PerceptionModel | None:
    """The perception model a stage drives or trains with: None for ``exact``; for ``learned``,
    the checkpoint ``model`` (folder or Hub id) or, without one, the one bundled with the policy
    checkpoint ``policy`` (its ``perception/`` folder, :func:`policies.perception.bundle`).
    A one-line ``ValueError`` (or ``CheckpointError``) where they do not fit together."""
    if mode not in PERCEPTION_MODES:
        raise ValueError(f"--perception must be one of {list(PERCEPTION_MODES)}, got {mode!r}")
    if mode == "exact":
        return None
    if observation != "objects":
        raise ValueError("--perception=learned serves object-level policies; this one reads frames")
    if model is None:
        model = bundled_perception(checkpoint_folder(policy)) if policy is not None else None
        if model is None:
            where = f"{policy} has no perception/ folder" if policy else "no policy gives one"
            raise ValueError(
                f"--perception=learned needs --perception_model=<make perception's folder> "
                f"({where})"
            )
    perception = load_perception(model)
    trained_on = perception.trained.get("scenario")
    if trained_on is not None and trained_on != scenario:
        raise ValueError(
            f"the perception model {model} was trained on {trained_on}, not {scenario}"
        )
    camera = SCENARIO_CAMERAS[scenario]
    size = (perception.config.width, perception.config.height)
    if size != (camera.width, camera.height):
        raise ValueError(
            f"the perception model {model} reads {size[0]}x{size[1]} frames, "
            f"{scenario}'s camera gives {camera.width}x{camera.height}"
        )
    return perception


def drive_frames(
    scenario: str,
    seeds: list[int],
    densities: list[float],
    blind_spots: list[bool | str],
    noise: list[float],
    progress: bool = True,
    desc: str = "frames",
) -> Frames:
    """Drive one expert episode per seed (its density, blind spot and command noise) and keep
    every step's policy state, exact object rows, speed and world velocity."""
    states, objects, speeds, velocities, hidden, index = [], [], [], [], [], []
    envs: dict = {}
    expert = make_expert(scenario)
    episodes = list(zip(seeds, densities, blind_spots, noise, strict=True))
    for k, (seed, density, blind_spot, std) in enumerate(
        tqdm(episodes, desc=desc, disable=not progress)
    ):
        key = (round(float(density), 6), blind_spot)
        if key not in envs:
            envs[key] = gym.make(ENV_IDS[scenario], density=key[0], blind_spot=blind_spot)
        env = envs[key]
        rng = np.random.default_rng(seed)
        observation, _ = env.reset(seed=seed)
        expert.reset()
        previous = to_grayscale(observation["image"])
        done = False
        while not done:
            image = to_grayscale(observation["image"])
            vehicle = env.unwrapped.vehicle
            states.append(np.stack([previous, image]))
            objects.append(observation["objects"])
            speeds.append(observation["state"][0])
            velocities.append(np.asarray(vehicle.velocity, np.float32))
            hidden.append(bool(blind_spot))
            index.append(k)
            previous = image
            action = np.asarray(expert(env), np.float32)
            if std > 0:
                action = np.clip(action + rng.normal(0.0, std, action.shape), -1, 1)
            observation, _, terminated, truncated, _ = env.step(action.astype(np.float32))
            done = terminated or truncated
    for env in envs.values():
        env.close()
    return Frames(
        np.asarray(states, np.uint8),
        np.asarray(objects, np.float32),
        np.asarray(speeds, np.float32),
        np.asarray(velocities, np.float32),
        np.asarray(hidden, bool),
        np.asarray(index, np.int64),
    )


def training_frames(config: PerceptionStageConfig) -> Frames:
    """The stage's driven set: ``episodes`` training episodes from ``seed``."""
    check_training_seed(config.seed, config.episodes)
    rng = np.random.default_rng(config.seed)
    n = config.episodes
    return drive_frames(
        config.scenario,
        [config.seed + k for k in range(n)],
        [float(d) for d in rng.uniform(config.density_low, config.density_high, n)],
        [TEST_BLIND_SPOT if k % 2 else False for k in range(n)],
        [config.action_noise if k % 4 >= 2 else 0.0 for k in range(n)],
        progress=config.progress,
        desc=f"{config.scenario} frames",
    )


def partly_shown(frames: Frames, scenario: str) -> np.ndarray:
    """``(N, rows)`` bool: the road users whose centre the frame does not show - beyond the
    image's border, or inside the blind-spot region of a frame that had it on. The frame shows
    only a part of them (a car's front at the border, a sliver beside the blind spot)."""
    camera, config = SCENARIO_CAMERAS[scenario], perception_config(scenario)
    ex, ey = config.ego_pixel
    metres = config.scaling * config.position_scale
    x = ex + frames.objects[:, :, 0] * metres
    y = ey + frames.objects[:, :, 1] * metres
    outside = (x < 0) | (x >= config.width) | (y < 0) | (y >= config.height)
    x0, y0, x1, y1 = camera.blind_spot
    inside_blind = (
        (x >= x0 * config.width) & (x < x1 * config.width)
        & (y >= y0 * config.height) & (y < y1 * config.height)
    )  # fmt: skip
    hidden = inside_blind & frames.blind_spot[:, None]
    return (outside | hidden) & (frames.objects[:, :, 4] >= 0)


def batch_tensors(frames: Frames, rows: np.ndarray, config: PerceptionConfig) -> tuple:
    """The model's inputs and targets for the samples ``rows``."""
    target = targets(frames.objects[rows], frames.ego_velocity[rows], config)
    return (
        torch.from_numpy(frames.states[rows]),
        torch.from_numpy(frames.speed[rows]),
        {key: torch.from_numpy(value) for key, value in target.items()},
        torch.from_numpy(frames.ego_velocity[rows]),
    )


def fit(model: PerceptionModel, frames: Frames, config: PerceptionStageConfig) -> list[dict]:
    """Adam with a cosine schedule on random batches; returns the loss curve (every 100 steps)."""
    generator = np.random.default_rng(config.seed)
    device = next(model.parameters()).device
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, config.steps)
    curve, running = [], {}
    bar = tqdm(range(config.steps), desc="fit perception", disable=not config.progress)
    model.train()
    for step in bar:
        rows = generator.integers(0, len(frames), config.batch_size)
        states, speed, target, velocity = batch_tensors(frames, rows, model.config)
        states, speed, velocity = states.to(device), speed.to(device), velocity.to(device)
        target = {key: value.to(device) for key, value in target.items()}
        loss, terms = perception_loss(model, states, speed, target, velocity)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        schedule.step()
        for key, value in terms.items():
            running[key] = running.get(key, 0.0) + value
        if (step + 1) % 100 == 0:
            mean = {key: value / 100 for key, value in running.items()}
            curve.append({"step": step + 1, **mean})
            bar.set_postfix(
                heatmap=f"{mean['heatmap']:.3f}", velocity=f"{mean.get('velocity', 0):.3f}"
            )
            running = {}
    return curve


def train_perception(config: PerceptionStageConfig) -> dict:
    """Drive, fit, save; returns the summary written to ``<out>/perception_train.json``."""
    if config.steps < 1 or config.batch_size < 1 or config.episodes < 1:
        raise ValueError("steps, batch_size and episodes must be at least 1")
    out = Path(config.out or f"outputs/{config.scenario}/perception")
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    start = time.perf_counter()
    frames = training_frames(config)
    driven = time.perf_counter() - start
    model = PerceptionModel(perception_config(config.scenario, channels=config.channels))
    curve = fit(model.to(resolve_device(config.device)), frames, config)
    model.cpu().eval()
    summary = {
        "scenario": config.scenario,
        "frames": len(frames),
        "drive_s": round(driven, 1),
        "fit_s": round(time.perf_counter() - start - driven, 1),
        "final": curve[-1] if curve else {},
        "config": asdict(config),
    }
    save_perception(model, out, extra={"scenario": config.scenario, "frames": len(frames)})
    (out / "perception_train.json").write_text(json.dumps({**summary, "curve": curve}, indent=2))
    return summary | {"out": str(out)}


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=PerceptionStageConfig)
    summary = train_perception(config)
    print(
        f"perception for {summary['scenario']}: {summary['frames']} frames driven in "
        f"{summary['drive_s']} s, fitted in {summary['fit_s']} s -> {summary['out']}"
    )


if __name__ == "__main__":
    main()
