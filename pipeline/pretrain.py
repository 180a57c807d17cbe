"""Stage 1: behaviour cloning of a PTA (TEBC), CNN (BC) or object-level actor from a LeRobot
dataset (Eq. 5).

    python -m pipeline.pretrain --dataset=datasets/overtake-demos --policy=pta \
        --out=outputs/overtake/pta-bc

Writes ``<out>/pretrained_model/`` (config.json + model.safetensors + training_state.pt), the
loss curves (``<out>/train_log.csv`` and TensorBoard events in ``<out>/tensorboard/``) and the
test rollouts of the final policy (``<out>/eval.json``, seeds disjoint from training).
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import draccus
import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from pipeline.cli import one_line_errors
from pipeline.offline_data import Transitions, demonstrations, split_episodes, with_speed_labels
from pipeline.perception import learned_perception
from pipeline.policy_eval import evaluate_policy, metrics
from pipeline.protocol import evaluation_seeds, frame_options, policy_options, scenario_of_task
from pipeline.recipes import BASELINES, recipe
from policies.augment import random_shift
from policies.checkpoint import save_pretrained
from policies.config import KINDS, PolicyConfig
from policies.cpu import keep_freed_memory
from policies.device import resolve_device
from policies.networks import make_actor
from policies.perception import PerceptionModel, bundle

BC_LR = {"pta": 2e-4, "cnn": 2e-4, "objects": 1e-3, "pooled": 1e-3}
"""Behaviour cloning's default learning rate per actor kind: Table I's BC rate for the paper's
actors; the object-level actor underfits at it (docs/experiments.md, "the left turn on object
tokens")."""

CHECKPOINT = "pretrained_model"
"""Subfolder of a run that holds its checkpoint (LeRobot's name)."""


@dataclass
class PretrainConfig:
    dataset: str = "datasets/overtake-demos"
    """LeRobot dataset recorded by ``make record`` (its scenario is read from its task)."""
    policy: str = "tebc"
    """tebc or bc - the paper's baseline with the actor of the dataset's scenario recipe
    (``pipeline.recipes``: on both scenarios the object-level actors, ``objects`` for TEBC and
    ``pooled`` for BC); or an actor kind - pta (the Transformer-enabled actor on frames), cnn
    (its baseline without the Transformer), objects (the Transformer over the road users the
    frames show; needs a dataset with observation.objects) or pooled (those road users
    max-pooled, no Transformer)."""
    out: str = "outputs/overtake/pta-bc"
    """Run folder - checkpoint, loss curves, evaluation."""
    steps: int | None = None
    """Gradient steps (default - the recipe's, 4000 x 128 samples on both scenarios)."""
    batch_size: int = 128
    """Samples per step."""
    lr: float | None = None
    """Adam learning rate (default - BC_LR, Table I's 2e-4 for the pixel actors, 1e-3 for the
    object-level ones)."""
    validation_fraction: float = 0.1
    """Fraction of the dataset's episodes held out for the validation loss."""
    log_every: int = 100
    """Steps between validation-loss measurements."""
    eval_episodes: int = 50
    """Test episodes run at the end (training density, no guidance); 0 skips them."""
    seed: int = 0
    """Seeds the weights, the split, the batches and the test episodes."""
    threads: int = 2
    """torch CPU threads."""
    device: str = "auto"
    """Where the actor learns - auto (CUDA when available), cpu or cuda."""
    shift: int = 4
    """Random translation of the training frames by up to this many pixels (0 - none). Not in the
    paper: with 20 demonstrations the actor otherwise memorises exact pixel positions."""
    keep_best: bool = True
    """Save the weights of the lowest validation loss seen (early stopping), not the last ones."""
    perception: str = "exact"
    """Where the object-level actor's road users come from - exact (the recorded list, the
    simulator's) or learned (``perception_model``'s detections on the recorded frames, errors
    and all: what the actor will see driving from the camera)."""
    perception_model: str | None = None
    """A perception checkpoint (``make perception``; folder or Hub id) - what ``learned`` detects
    with; with either mode it is bundled into the checkpoint's ``perception/`` folder, so that
    ``make evaluate PERCEPTION=learned`` and fine-tuning find it."""
    speed_labels: bool = True
    """Also clone the guide's counterfactual speed labels of the training episodes, each as a
    state of its own (``pipeline.offline_data.with_speed_labels``; the object-level actor, on
    datasets that have them)."""


def bc_loss(actor: torch.nn.Module, state: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
    """Eq. 5: mean squared error between the policy's and the demonstrated action (the guide's
    label, ``Transitions.guide_action``: for the surrogate, its action without its noise)."""
    return torch.mean((actor(state) - action) ** 2)


def validation_loss(actor: torch.nn.Module, data: Transitions, batch_size: int) -> float:
    if len(data) == 0:
        return float("nan")
    total = 0.0
    device = next(actor.parameters()).device
    with torch.inference_mode():
        for start in range(0, len(data), batch_size):
            state = torch.from_numpy(data.state[start : start + batch_size]).to(device)
            action = torch.from_numpy(data.guide_action[start : start + batch_size]).to(device)
            total += bc_loss(actor, state, action).item() * len(action)
    return total / len(data)


def resolved(config: PretrainConfig, scenario: str) -> PretrainConfig:
    """The config with the recipe of ``scenario`` filled in: a baseline's name (tebc, bc)
    replaced by its actor kind, and the steps by the recipe's where none were given."""
    choices = [*BASELINES, *KINDS]
    if config.policy not in choices:
        raise ValueError(f"unknown policy {config.policy!r}; choose one of {choices}")
    steps = recipe(scenario).bc_steps if config.steps is None else config.steps
    if steps < 1:
        raise ValueError(f"--steps must be at least 1, got {steps}")
    policy = config.policy
    if policy in BASELINES:
        policy = recipe(scenario).pretrain_defaults(policy)["policy"]
    return replace(config, policy=policy, steps=steps)


def pretrain(config: PretrainConfig) -> dict:
    root = Path(config.dataset)
    config = resolved(config, dataset_scenario(root))
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    keep_freed_memory()  # process-wide: glibc keeps freed batch memory for reuse
    observation = PolicyConfig(kind=config.policy).observation
    perception = learned_perception(
        config.perception, config.perception_model, dataset_scenario(root), observation
    )
    transitions, scenario = load_demonstrations(root, observation, perception)
    train, val = split_episodes(transitions, config.validation_fraction, config.seed)
    frames = len(train)
    if config.speed_labels:
        train = with_speed_labels(train)
    actor = make_actor(
        PolicyConfig(
            kind=config.policy,
            scenario=scenario,
            action_dim=train.action.shape[1],
            **policy_options(config.policy, scenario),
        )
    ).to(device)
    out = Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    fit = fit_bc(actor, train, val, config, out, desc=f"pretrain {config.policy} on {root.name}")
    seconds = time.perf_counter() - start
    actor.eval()
    training_state = {
        "stage": "pretrain",
        "step": config.steps,
        "optimizer": fit.pop("optimizer"),
        "config": asdict(config),
    }
    save_pretrained(actor, out / CHECKPOINT, training_state=training_state)
    if config.perception_model is not None:
        bundle(config.perception_model, out / CHECKPOINT)
    result = {
        "scenario": scenario,
        "policy": config.policy,
        "seed": config.seed,
        "perception": config.perception,
        "dataset": str(root),
        "train_frames": frames,
        "speed_label_states": len(train) - frames,
        "validation_frames": len(val),
        "train_episodes": int(len(np.unique(train.episode_index))),
        "steps": config.steps,
        "train_seconds": seconds,
        "samples_per_s": config.steps * config.batch_size / seconds,
        **fit,
        "validation_explained_variance": explained_variance(fit["kept_validation_loss"], val),
    }
    if config.eval_episodes > 0:
        seeds = evaluation_seeds(config.seed, config.eval_episodes)
        rows = evaluate_policy(actor, scenario, seeds, perception=perception)
        result["evaluation"] = {
            **metrics(rows),
            "density": 1.0,
            "guidance": "none",
            "perception": config.perception,
            "seeds": [seeds[0], seeds[-1]],
        }
        result["episodes"] = rows
    (out / "eval.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def dataset_scenario(root: Path) -> str:
    """The scenario of a dataset of demonstrations, read from its one task."""
    from lerobot.datasets.lerobot_dataset import LeRobotDatasetMetadata

    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    tasks = list(LeRobotDatasetMetadata(f"local/{root.name}", root=root).tasks.index)
    if len(tasks) != 1:
        raise ValueError(f"{root} holds {len(tasks)} tasks; behaviour cloning needs one scenario")
    return scenario_of_task(tasks[0])


def load_demonstrations(
    root: Path, observation: str = "frames", perception: PerceptionModel | None = None
) -> tuple[Transitions, str]:
    """The dataset's demonstrations (not the episodes fine-tuning runs appended) as policy
    states of ``observation`` (frames or objects; with ``perception``, the object states that
    model detects on the recorded frames), and their scenario, read from the dataset's one
    task."""
    scenario = dataset_scenario(root)
    transitions = demonstrations(root, observation, perception=perception)
    if len(transitions) == 0:
        raise ValueError(f"{root} holds no demonstrations, only fine-tuning episodes")
    if observation == "objects":
        return transitions, scenario
    options = frame_options(scenario)
    recorded = transitions.state.shape[2:]
    if recorded != (options["height"], options["width"]):
        raise ValueError(
            f"{root} holds {recorded[1]}x{recorded[0]} frames; {scenario}'s camera now gives "
            f"{options['width']}x{options['height']}: record the demonstrations again"
        )
    return transitions, scenario


def explained_variance(mse: float, data: Transitions) -> float | None:
    """1 - MSE / variance of the actions: the fraction of the demonstrated actions' variance
    the policy explains (0: no better than their mean; None without validation data)."""
    if len(data) == 0 or not np.isfinite(mse):
        return None
    variance = float(np.mean(np.var(data.guide_action, axis=0)))
    return 1.0 - mse / variance if variance > 0 else None


def bc_step(actor, optimizer, data: Transitions, rows, shift: int, shifts) -> float:
    """One Adam step of Eq. 5 on ``data``'s ``rows`` (pixel states shifted by up to ``shift``
    pixels, drawn from the generator ``shifts``); returns the batch's loss."""
    device = next(actor.parameters()).device
    inputs = actor.prepare(torch.from_numpy(data.state[rows]))
    if actor.config.observation == "frames":
        inputs = random_shift(inputs, shift, shifts)
    prediction = actor.forward_prepared(inputs.to(device))
    target = torch.from_numpy(data.guide_action[rows]).to(device)
    loss = torch.mean((prediction - target) ** 2)
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    optimizer.step()
    return loss.item()


def fit_bc(actor, train: Transitions, val: Transitions, config: PretrainConfig, out, desc) -> dict:
    """Eq. 5 by Adam on batches (frames randomly shifted), validated every ``log_every`` steps;
    keeps the best validation weights if asked. Writes ``train_log.csv`` and TensorBoard curves."""
    lr = BC_LR[actor.config.kind] if config.lr is None else config.lr
    optimizer = torch.optim.Adam(actor.parameters(), lr=lr)
    rng = np.random.default_rng(config.seed)
    shifts = torch.Generator().manual_seed(config.seed)
    best_loss, best_step, best_weights = float("inf"), 0, None
    board = SummaryWriter(out / "tensorboard")
    curve = []
    bar = tqdm(range(1, config.steps + 1), desc=desc)
    for step in bar:
        rows = rng.integers(0, len(train), size=config.batch_size)
        loss = bc_step(actor, optimizer, train, rows, config.shift, shifts)
        board.add_scalar("bc/train_loss", loss, step)
        if step % config.log_every == 0 or step == config.steps:
            actor.eval()
            val_loss = validation_loss(actor, val, 512)
            actor.train()
            board.add_scalar("bc/validation_loss", val_loss, step)
            if val_loss < best_loss:
                best_loss, best_step = val_loss, step
                best_weights = {k: v.clone() for k, v in actor.state_dict().items()}
            curve.append({"step": step, "train_loss": loss, "validation_loss": val_loss})
            bar.set_postfix(train=f"{loss:.4f}", val=f"{val_loss:.4f}")
    board.close()
    with (out / "train_log.csv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=["step", "train_loss", "validation_loss"])
        writer.writeheader()
        writer.writerows(curve)
    kept = config.keep_best and best_weights is not None
    if kept:
        actor.load_state_dict(best_weights)
    return {
        "optimizer": optimizer.state_dict(),
        "lr": lr,
        "final_train_loss": curve[-1]["train_loss"],
        "final_validation_loss": curve[-1]["validation_loss"],
        "kept_step": best_step if kept else config.steps,
        "kept_validation_loss": best_loss if kept else curve[-1]["validation_loss"],
    }


def _fraction(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=PretrainConfig)
    result = pretrain(config)
    line = (
        f"{result['policy']} behaviour cloning on {result['train_frames']} frames"
        + (f" and {n} speed-label states" if (n := result["speed_label_states"]) else "")
        + ": "
        f"validation loss {result['kept_validation_loss']:.4f}, held-out variance explained "
        f"{_fraction(result['validation_explained_variance'])}"
    )
    if "evaluation" in result:
        e = result["evaluation"]
        line += (
            f"; {e['episodes']} test episodes: success {e['success_rate']:.0%}, "
            f"collision {e['collision_rate']:.0%}, distance {e['distance_mean']:.1f} m"
        )
    print(line + f"\ncheckpoint: {Path(config.out) / CHECKPOINT}")


if __name__ == "__main__":
    main()
