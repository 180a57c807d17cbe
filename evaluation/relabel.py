"""Interactive imitation on the guide's labels: does a clone approach its demonstrator when it is
taught in the states it drives into itself?

    python -m evaluation.relabel --demonstrations=datasets/study-demo/left_turn-demos \
        --init=outputs/study-demo/left_turn/tebc --labels=every_step --rounds=8 --episodes=50 \
        --out=outputs/relabel/left_turn-every_step

Each round, the current clone drives ``--episodes`` training episodes (reset seeds
``RELABEL_SEED_BASE + 1000 * round + k``: below the test seeds, above any recording's), and its
states are labelled by the surrogate human:

- ``every_step``: the surrogate's expert (the demonstrator, without its action noise) labels
  every state while the clone keeps driving - DAgger (Ross et al., 2011) with no mixing. A
  script can do this; a person cannot without driving along, so this is a diagnostic of the
  learner: what the same actor reaches with labels where it goes wrong.
- ``takeovers``: the surrogate guides as it does in fine-tuning, and only the steps it drives
  are kept - HG-DAgger (Kelly et al., 2019), what a person's takeovers give.

A new actor of the same kind is then cloned from scratch on the demonstrations plus every
round's labelled states, as ``pipeline.pretrain`` clones (steps, rate, validation on the same
held-out demonstrations). Writes ``<out>/round-NN/pretrained_model/`` and the round's labelled
states (``labels.npz``) - a run resumes after its last finished round - and ``<out>/rounds.json``,
one row per round: the clone's outcomes in the episodes it drove, the labelled frames, the
takeovers and the held-out variance explained. Test a round's clone with ``evaluation.evaluate``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import draccus
import numpy as np
import torch
from tqdm import tqdm

from guides import SurrogateConfig
from guides.base import GuideDecision
from guides.surrogate import SurrogateHuman
from pipeline.agent import PolicyAgent
from pipeline.cli import one_line_errors
from pipeline.offline_data import (
    Transitions,
    concatenate,
    split_episodes,
    transitions_from_frames,
)
from pipeline.pretrain import (
    CHECKPOINT,
    PretrainConfig,
    explained_variance,
    fit_bc,
    load_demonstrations,
)
from pipeline.protocol import checkpoint_folder, policy_options
from pipeline.rollout import EpisodeSummary, run_episode
from pipeline.session import make_training_env
from policies.checkpoint import load_policy, save_pretrained
from policies.config import PolicyConfig
from policies.device import resolve_device
from policies.networks import make_actor

LABELS = ("every_step", "takeovers")
RELABEL_SEED_BASE = 200_000
"""Reset seeds of the relabelling rounds start here (recordings use small seeds, tests 1e6+)."""


@dataclass
class RelabelConfig:
    demonstrations: str = "datasets/left_turn-demos"
    """The LeRobot dataset the clone was cloned from (its demonstrations stay in every round)."""
    init: str = "outputs/left_turn/tebc"
    """Run folder or checkpoint of the clone that drives the first round."""
    labels: str = "every_step"
    """every_step (the expert labels every state the clone visits) or takeovers (only the steps
    the surrogate takes over)."""
    rounds: int = 4
    """Rounds of driving, labelling and cloning again."""
    episodes: int = 50
    """Episodes the clone drives per round."""
    out: str = "outputs/relabel/left_turn"
    """Run folder - one subfolder per round, and rounds.json."""
    density: float = 1.0
    """Traffic density of the rounds' episodes (fraction of training traffic)."""
    density_low: float | None = 0.5
    """Each episode draws its density in [density_low, density] (None - all at density), as
    fine-tuning's varied traffic."""
    steps: int = 12000
    """Behaviour cloning steps of each round's new clone (three times pretraining's: the data
    grows by about 5000 labelled frames a round)."""
    keep_best: bool = False
    """Keep the weights of the lowest validation loss (early stopping), as pretraining does. Off:
    the validation episodes are demonstrations, and the labels are in other states - stopping
    on them leaves the clone short of fitting its labels."""
    lr: float | None = None
    """Behaviour cloning rate (default - pipeline.pretrain's for the actor kind)."""
    seed: int = 0
    """Seeds the weights, the split and the batches of every round's cloning."""
    threads: int = 1
    """torch CPU threads."""
    device: str = "auto"
    """Where the clones learn and drive - auto (CUDA when available), cpu or cuda."""
    surrogate: SurrogateConfig = field(default_factory=SurrogateConfig)
    """The surrogate human that labels (its expert) or takes over."""


def relabel(config: RelabelConfig) -> list[dict]:
    _check(config)
    device = resolve_device(config.device)
    torch.set_num_threads(config.threads)
    actor = load_policy(checkpoint_folder(config.init), device=device)
    kind, observation = actor.config.kind, actor.config.observation
    demos, scenario = load_demonstrations(Path(config.demonstrations), observation)
    if scenario != actor.config.scenario:
        raise ValueError(
            f"{config.init} drives {actor.config.scenario}, the demonstrations are {scenario}"
        )
    train_demos, val = split_episodes(demos, PretrainConfig.validation_fraction, config.seed)
    out = Path(config.out)
    rows, labelled = _finished_rounds(out, config)
    if rows:
        actor = load_policy(out / _round_name(len(rows)) / CHECKPOINT, device=device)
    env = make_training_env(scenario, config.density, density_low=config.density_low)
    guide = SurrogateHuman(scenario, config.surrogate)
    for number in range(len(rows) + 1, config.rounds + 1):
        folder = out / _round_name(number)
        if config.labels == "every_step":
            shadow = _ExpertLabels(scenario, config.surrogate)
            data, outcome = _shadowed(env, shadow, actor, number, config.episodes, observation)
        else:
            data, outcome = _guided(env, guide, actor, number, config.episodes, observation)
        torch.manual_seed(config.seed)
        actor = make_actor(
            PolicyConfig(
                kind=kind, scenario=scenario, action_dim=1, **policy_options(kind, scenario)
            )
        ).to(device)
        train = concatenate([train_demos, *labelled, data])
        bc = PretrainConfig(
            dataset=config.demonstrations,
            policy=kind,
            out=str(folder),
            steps=config.steps,
            lr=config.lr,
            seed=config.seed,
            eval_episodes=0,
            keep_best=config.keep_best,
        )
        folder.mkdir(parents=True, exist_ok=True)
        fit = fit_bc(actor, train, val, bc, folder, desc=f"round {number} clone")
        actor.eval()
        state = {"stage": "relabel", "round": number, "optimizer": fit.pop("optimizer")}
        save_pretrained(actor, folder / CHECKPOINT, training_state=state)
        np.savez(folder / "labels.npz", state=data.state, action=data.action,
                 episode_index=data.episode_index)  # fmt: skip
        labelled.append(data)
        rows.append(
            {
                "round": number,
                **outcome,
                "labelled_frames": len(data),
                "train_frames": len(train),
                "validation_explained_variance": explained_variance(
                    fit["kept_validation_loss"], val
                ),
                **fit,
            }
        )
        (out / "rounds.json").write_text(
            json.dumps({"config": asdict(config), "rounds": rows}, indent=2) + "\n"
        )
    return rows


def _check(config: RelabelConfig) -> None:
    if config.labels not in LABELS:
        raise ValueError(f"--labels must be one of {list(LABELS)}, got {config.labels!r}")
    if config.rounds < 1 or config.episodes < 1:
        raise ValueError(
            f"--rounds and --episodes must be at least 1, got {config.rounds}, {config.episodes}"
        )
    if config.episodes > 1000:
        raise ValueError(
            f"--episodes must be at most 1000 (the seeds of a round), got {config.episodes}"
        )


def _round_name(number: int) -> str:
    return f"round-{number:02d}"


def _finished_rounds(out: Path, config: RelabelConfig) -> tuple[list[dict], list[Transitions]]:
    """The rows and labelled states of the rounds a previous run finished (checkpoint written);
    a ``ValueError`` if that run labelled otherwise or started from other data."""
    path = out / "rounds.json"
    if not path.exists():
        return [], []
    saved = json.loads(path.read_text())
    for key in ("labels", "demonstrations", "init"):
        if saved["config"][key] != getattr(config, key):
            raise ValueError(
                f"{out} holds rounds with --{key}={saved['config'][key]}, not "
                f"{getattr(config, key)}: pass another --out to start afresh"
            )
    rows = saved["rounds"]
    done = []
    for row in rows:
        folder = out / _round_name(row["round"])
        if not (folder / CHECKPOINT / "config.json").exists():
            break
        saved = np.load(folder / "labels.npz")
        done.append(_labelled(saved["state"], saved["action"], saved["episode_index"]))
    return rows[: len(done)], done


def _seed(number: int, k: int) -> int:
    return RELABEL_SEED_BASE + 1000 * number + k


class _ExpertLabels(SurrogateHuman):
    """The surrogate as a guide that never takes over and labels every step with its expert's
    action (without the surrogate's noise)."""

    def __call__(self, env, agent_action: np.ndarray | None) -> GuideDecision:
        label = np.asarray(self.expert(env), np.float32).reshape(1)
        return GuideDecision(False, label, None, label)


def _shadowed(env, shadow, actor, number, episodes, observation):
    """The clone drives alone; the surrogate's expert labels every state it visits."""
    agent = PolicyAgent(actor)
    parts, summaries = [], []
    for k in tqdm(range(episodes), desc=f"round {number} - clone drives, expert labels"):
        frames, summary = run_episode(env, shadow, k, _seed(number, k), agent=agent)
        steps = transitions_from_frames(frames, number * 1000 + k, observation)
        parts.append(steps)
        summaries.append(summary)
    data = concatenate(parts)
    return _labelled(data.state, data.guide_action, data.episode_index), _outcome(summaries)


def _guided(env, guide, actor, number, episodes, observation):
    """The surrogate guides the clone as in fine-tuning; the steps it drives are the labels."""
    agent = PolicyAgent(actor)
    parts, summaries = [], []
    for k in tqdm(range(episodes), desc=f"round {number} - clone drives, surrogate takes over"):
        frames, summary = run_episode(env, guide, k, _seed(number, k), agent=agent)
        steps = transitions_from_frames(frames, number * 1000 + k, observation)
        parts.append(steps.select(steps.is_intervention))
        summaries.append(summary)
    return concatenate(parts), _outcome(summaries)


def _outcome(summaries: list[EpisodeSummary]) -> dict:
    n = len(summaries)
    return {
        "episodes": n,
        "success_rate": sum(s.success for s in summaries) / n,
        "collision_rate": sum(s.collision for s in summaries) / n,
        "takeovers": sum(s.interventions for s in summaries),
        "steps": sum(s.steps for s in summaries),
        "intervened_steps": sum(s.intervened_steps for s in summaries),
    }


def _labelled(state: np.ndarray, action: np.ndarray, episode_index: np.ndarray) -> Transitions:
    """Labelled states as :class:`Transitions` for behaviour cloning (which reads state and
    action only; the other columns are placeholders)."""
    n = len(action)
    return Transitions(
        state=state,
        next_state=state,
        action=np.asarray(action, np.float32).reshape(n, -1),
        reward=np.zeros(n, np.float32),
        done=np.zeros(n, bool),
        bootstrap=np.ones(n, bool),
        is_intervention=np.ones(n, bool),
        policy_action=np.asarray(action, np.float32).reshape(n, -1),
        guide_action=np.asarray(action, np.float32).reshape(n, -1),
        is_labelled=np.ones(n, bool),
        episode_index=np.asarray(episode_index, np.int64),
    )


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=RelabelConfig)
    rows = relabel(config)
    for row in rows:
        print(
            f"round {row['round']}: the clone drove {row['success_rate']:.0%} success, "
            f"{row['collision_rate']:.0%} collisions ({row['takeovers']} takeovers); "
            f"{row['labelled_frames']} frames labelled; new clone: held-out variance explained "
            f"{row['validation_explained_variance']:.2f}"
        )
    print(f"checkpoints: {Path(config.out)}/round-NN/{CHECKPOINT}")


if __name__ == "__main__":
    main()
