"""What a learner can read from the frames: the demonstrator's targets, fitted from pixels and
from an object list.

    python -m lab.learnability --scenario=left_turn --episodes=100 --held_out=20

The surrogate human demonstrates (as ``make record`` does: training density, no blind spot) on
``episodes`` training and ``held_out`` other episodes. At every step it keeps both policy states
- the two stacked frames and the object-level state (the ego's row and the road users the frames
show: what a perfect detector-tracker would give from the same frames;
``scenarios.state.object_state``) - and the targets: the demonstrated ``action``, the ego's
``speed`` and, on the left turn, ``crossing_clear`` (``LeftTurnExpert.crossing_clear``: the gap
decision itself). Each target is fitted by two learners with behaviour cloning's recipe (Adam,
batch 128, random shifts for frames): ``frames`` - the scenario's PTA actor on the frames - and
``objects`` - the object-level actor (``policies.networks.ObjectActor``) on the object-level
state. Reported: the fraction of variance explained on the training frames and on the held-out
episodes. A target that ``objects`` fits and ``frames`` does not is one the frames hold but the
actor does not extract: a perception problem, not an imitation one. Writes ``metrics.json``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import gymnasium as gym
import numpy as np
import torch
from tqdm import tqdm

from guides.surrogate import SurrogateConfig, SurrogateHuman
from pipeline.cli import one_line_errors
from pipeline.pretrain import BC_LR
from pipeline.protocol import policy_options
from policies.augment import random_shift
from policies.config import PolicyConfig
from policies.networks import make_actor
from scenarios import ENV_IDS
from scenarios.base import STATE_FIELDS
from scenarios.state import FrameStacker, object_state

TARGETS = ("action", "speed", "crossing_clear")
"""What can be fitted; ``crossing_clear`` exists on the left turn only."""
LEARNERS = ("frames", "objects")
COLUMN = {"frames": "state", "objects": "objects"}
"""The policy state each learner reads."""
HELD_OUT_SEED_BASE = 500_000
"""Held-out episodes are reset from here on: disjoint from any training seed below it."""


@dataclass
class LearnabilityConfig:
    scenario: str = "left_turn"
    """overtake or left_turn."""
    episodes: int = 100
    """Training episodes, reset from seeds ``seed`` on (as ``make record`` does)."""
    held_out: int = 20
    """Held-out episodes, reset from ``HELD_OUT_SEED_BASE + seed`` on."""
    seed: int = 0
    """Seeds the episodes, the weights and the batches."""
    style: str = "auto"
    """The demonstrator's style - auto, standard or cautious (``guides.surrogate.STYLES``)."""
    targets: list[str] = field(default_factory=lambda: list(TARGETS))
    """What to fit - action, speed, crossing_clear (left turn only; skipped on overtaking)."""
    learners: list[str] = field(default_factory=lambda: list(LEARNERS))
    """Who fits it - frames (the PTA actor on the frames), objects (the object-level actor)."""
    steps: int = 4000
    """Gradient steps per fit (behaviour cloning's default)."""
    threads: int = 2
    """torch CPU threads."""
    out: str = "outputs/lab/learnability"
    """Folder for metrics.json."""


def collect(
    scenario: str, seeds: list[int], desc: str, style: str = "auto"
) -> dict[str, np.ndarray]:
    """The surrogate's demonstrations on ``seeds``: both policy states and the targets."""
    env = gym.make(ENV_IDS[scenario], density=1.0)
    guide = SurrogateHuman(scenario, SurrogateConfig(style=style))
    columns = {k: [] for k in ("state", "objects", "action", "speed", "crossing_clear")}
    speed = STATE_FIELDS.index("speed")
    for k, seed in enumerate(tqdm(seeds, desc=desc)):
        obs, _ = env.reset(seed=seed)
        guide.reset(k)
        frames, done = FrameStacker(), False
        while not done:
            decision = guide(env, None)
            columns["state"].append(frames(obs["image"]))
            columns["objects"].append(object_state(obs["objects"], obs["state"]))
            columns["action"].append(float(decision.action[0]))
            columns["speed"].append(float(obs["state"][speed]))
            columns["crossing_clear"].append(float(getattr(guide.expert, "crossing_clear", 0.0)))
            obs, _, terminated, truncated, _ = env.step(decision.action)
            done = terminated or truncated
    env.close()
    return {k: np.asarray(v, np.uint8 if k == "state" else np.float32) for k, v in columns.items()}


def scaled_target(data: dict, target: str, top_speed: float) -> np.ndarray:
    """Every target in [-1, 1], the range of the actor's output."""
    if target == "speed":
        return 2.0 * data["speed"] / top_speed - 1.0
    if target == "crossing_clear":
        return 2.0 * data["crossing_clear"] - 1.0
    return data["action"]


def fit(learner: str, scenario: str, train: dict, y: np.ndarray, steps: int, seed: int):
    """Behaviour cloning's recipe on one target; returns a prediction function."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    kind = "pta" if learner == "frames" else "objects"
    model = make_actor(PolicyConfig(kind=kind, scenario=scenario, **policy_options(kind, scenario)))
    optimizer = torch.optim.Adam(model.parameters(), lr=BC_LR[kind])
    inputs = torch.from_numpy(train[COLUMN[learner]])
    targets = torch.from_numpy(y)[:, None]
    for _ in tqdm(range(steps), desc=f"fit {learner}", leave=False):
        rows = torch.randint(0, len(targets), (128,), generator=generator)
        prepared = model.prepare(inputs[rows])
        if learner == "frames":
            prepared = random_shift(prepared, 4, generator)
        prediction = model.forward_prepared(prepared)
        loss = torch.mean((prediction - targets[rows]) ** 2)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
    model.eval()

    @torch.inference_mode()
    def predict(data: dict) -> np.ndarray:
        x = torch.from_numpy(data[COLUMN[learner]])
        parts = [model(x[i : i + 512]) for i in range(0, len(x), 512)]
        return torch.cat(parts).numpy()[:, 0]

    return predict


def explained_variance(prediction: np.ndarray, y: np.ndarray) -> float:
    """1 - MSE / Var(y): 1 for a perfect fit, 0 for predicting the mean, below 0 for worse."""
    return float(1.0 - np.mean((prediction - y) ** 2) / max(float(np.var(y)), 1e-12))


def subset(data: dict, size: int, seed: int) -> dict:
    """At most ``size`` rows drawn without replacement: the training fit is scored on these."""
    rows = np.random.default_rng(seed).permutation(len(data["action"]))[:size]
    return {k: v[rows] for k, v in data.items()}


def learnability(config: LearnabilityConfig) -> dict:
    if config.scenario not in ENV_IDS:
        raise ValueError(f"unknown scenario {config.scenario!r}; choose one of {sorted(ENV_IDS)}")
    if config.episodes < 1 or config.held_out < 1 or config.steps < 1:
        raise ValueError("--episodes, --held_out and --steps must each be at least 1")
    for name, given, allowed in (
        ("targets", config.targets, TARGETS),
        ("learners", config.learners, LEARNERS),
    ):
        if not given or set(given) - set(allowed):
            raise ValueError(f"--{name} must name some of {list(allowed)}, got {given}")
    targets = [t for t in config.targets if t != "crossing_clear" or config.scenario == "left_turn"]
    torch.set_num_threads(config.threads)
    train = collect(
        config.scenario,
        [config.seed + k for k in range(config.episodes)],
        "demonstrate (train)",
        config.style,
    )
    held = collect(
        config.scenario,
        [HELD_OUT_SEED_BASE + config.seed + k for k in range(config.held_out)],
        "demonstrate (held out)",
        config.style,
    )
    top_speed = max(float(train["speed"].max()), 1e-3)
    fitted = subset(train, 3000, config.seed)
    results = {}
    for target in targets:
        y_train, y_fitted, y_held = (
            scaled_target(d, target, top_speed) for d in (train, fitted, held)
        )
        results[target] = {"held_out_variance": float(np.var(y_held))}
        for learner in config.learners:
            predict = fit(learner, config.scenario, train, y_train, config.steps, config.seed)
            on_held = predict(held)
            row = {
                "train_ev": explained_variance(predict(fitted), y_fitted),
                "held_out_ev": explained_variance(on_held, y_held),
            }
            if target == "crossing_clear":
                row["held_out_accuracy"] = float(np.mean((on_held > 0) == (y_held > 0)))
            results[target][learner] = row
    result = {
        "scenario": config.scenario,
        "settings": asdict(config),
        "frames": {"train": len(train["action"]), "held_out": len(held["action"])},
        "crossing_clear_rate": float(np.mean(train["crossing_clear"])),
        "by_target": results,
    }
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def format_table(result: dict) -> str:
    """The explained variances as a markdown table, one row per target."""
    learners = [k for k in LEARNERS if any(k in row for row in result["by_target"].values())]
    header = " | ".join(f"{k}: train / held-out EV" for k in learners)
    lines = [f"| target | {header} |", "|---" * (1 + len(learners)) + "|"]
    for target, row in result["by_target"].items():
        cells = " | ".join(
            f"{row[k]['train_ev']:.2f} / {row[k]['held_out_ev']:.2f}" for k in learners
        )
        lines.append(f"| {target} | {cells} |")
    return "\n".join(lines)


@one_line_errors
def main() -> None:
    config = draccus.parse(LearnabilityConfig)
    result = learnability(config)
    print(format_table(result))
    print(f"-> {Path(config.out) / 'metrics.json'}")


if __name__ == "__main__":
    main()
