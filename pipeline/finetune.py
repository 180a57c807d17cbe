"""Stage 2: online fine-tuning with TD3 and human guidance (RLHG, Eq. 7-17, Algorithm 1).

    python -m pipeline.finetune --scenario=overtake --method=pta-rlhg \
        --init=outputs/overtake/pta-bc --demonstrations=datasets/overtake-demos --episodes=500 \
        --seed=0 --out=outputs/overtake/pta-rlhg-s0

Each episode: the actor drives with exploration noise, the guide (the surrogate human unless a
person drives) may take over (Eq. 13), the episode is appended to the run's own LeRobot dataset
(``--dataset``, never the demonstrations unless asked: ``--append_to_demos``; and the
MCAP log), its transitions enter the replay buffer with the intervention penalty of Eq. 16, and
the learner makes one TD3 update per step driven (after the episode rather than between steps,
so driving and learning are timed apart; the count of updates is Algorithm 1's). The last 100
episodes (the last 20% of shorter runs) run without guidance, as in the paper's protocol.

The methods are presets of this one loop (:data:`METHODS`).
"""

from __future__ import annotations

import csv
import json
import math
import shutil
import signal
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import draccus
import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from guides import SessionEnded, SurrogateConfig
from pipeline.agent import PolicyAgent
from pipeline.cli import one_line_errors
from pipeline.dataset import scenario_features, total_episodes
from pipeline.faults import kill_point
from pipeline.mcap_log import McapLog
from pipeline.offline_data import (
    OBSERVATIONS,
    Transitions,
    demonstrations,
    episode_summaries,
    load_transitions,
    shaped_reward,
    transitions_from_frames,
)
from pipeline.protocol import check_training_seed, checkpoint_folder, policy_options
from pipeline.refit import LabelStore, RefitConfig, refit
from pipeline.replay import ReplayBuffer
from pipeline.rollout import run_episode
from pipeline.session import guide_of, make_training_env, write_card
from pipeline.writer import EpisodeWriter, journal_dir
from policies.checkpoint import CheckpointError, load_policy, load_training_state, save_pretrained
from policies.config import PolicyConfig
from policies.cpu import keep_freed_memory
from policies.device import resolve_device
from policies.networks import make_actor, make_critic
from policies.td3 import BATCH_KEYS as TD3_BATCH_KEYS
from policies.td3 import TD3Config, TD3Learner
from scenarios import ENV_IDS
from scenarios.config import RewardConfig

CHECKPOINT = "pretrained_model"
SNAPSHOTS = "snapshots"
"""Subfolder of a run that keeps the actor of every checkpoint, ``episode-NNNN`` each."""
FINETUNE_ACTOR_LR = 2e-5
"""Actor learning rate fine-tuning a pretrained actor. Table I gives 2e-6; with Adam that moves
the actor about as far in 300 episodes as 50 behaviour-cloning steps: too little for it to
absorb the guide's corrections (docs/experiments.md)."""
OBJECT_KIND = {"pta": "objects", "cnn": "pooled"}
"""The object-level actor of each method's pixel actor: the Transformer's, or its baseline."""
SCRATCH_ACTOR_LR = 2e-4
"""Actor learning rate of the from-scratch methods (Table I)."""


@dataclass(frozen=True)
class Method:
    policy: str
    """Actor - pta (Transformer) or cnn (none); on objects ``OBJECT_KIND`` of it."""
    pretrained: bool
    """Start from a behaviour-cloned actor (``--init``) with the fine-tuning actor lr
    (:data:`FINETUNE_ACTOR_LR`)."""
    guidance: bool
    """A guide may take over (Eq. 13); penalty at onset (Eq. 16); supervised actor term (Eq. 15)."""
    prioritized: bool
    """Prioritized replay favouring human-guided transitions (Hug-RL's mechanism)."""
    demonstrations: bool
    """Preload the demonstration dataset into the replay buffer (RLfD)."""


METHODS = {
    "pta-rlhg": Method(
        "pta", pretrained=True, guidance=True, prioritized=True, demonstrations=False
    ),
    "pta-rl": Method(
        "pta", pretrained=True, guidance=False, prioritized=False, demonstrations=False
    ),
    "pa-rlhg": Method(
        "cnn", pretrained=True, guidance=True, prioritized=True, demonstrations=False
    ),
    "hug-rl": Method(
        "cnn", pretrained=False, guidance=True, prioritized=True, demonstrations=False
    ),
    "rlfd": Method("cnn", pretrained=False, guidance=False, prioritized=False, demonstrations=True),
    "td3": Method("cnn", pretrained=False, guidance=False, prioritized=False, demonstrations=False),
}
"""The paper's RL methods (Section IV-D) as switches of one implementation."""


@dataclass
class FinetuneConfig:
    scenario: str = "overtake"
    """overtake or left_turn."""
    method: str = "pta-rlhg"
    """One of METHODS - pta-rlhg, pta-rl, pa-rlhg, hug-rl, rlfd, td3."""
    observation: str = "frames"
    """The policy state - frames (the method's pixel actor) or objects (the road users the frames
    show: the Transformer over them for pta methods, their pooled baseline for cnn ones)."""
    init: str | None = None
    """Behaviour-cloned actor (run folder, checkpoint folder or Hub id); pretrained methods only."""
    dataset: str | None = None
    """LeRobot dataset the run's episodes are appended to, created if missing (default - one of
    the run's own, ``datasets/<scenario>-<method>-s<seed>``)."""
    demonstrations: str | None = None
    """Demonstrations (read only) that rlfd and the pretrained guided methods preload into the
    replay buffer."""
    append_to_demos: bool = False
    """Allow ``dataset`` to hold demonstrations - the run's episodes then join them, and a later
    pretraining on that dataset clones them too (refused unless set)."""
    out: str = "outputs/overtake/pta-rlhg-s0"
    """Run folder - checkpoint, episodes.csv, TensorBoard, run.json."""
    episodes: int = 500
    """Training episodes (Table I - 500)."""
    seed: int = 0
    """Seeds networks, noise and replay; episode k is reset with seed ``1000 * (seed + 1) + k``."""
    guide: str = "surrogate"
    """surrogate (scripted stand-in), keyboard, gamepad or g29 (a person; g29 - the gamepad guide
    with the Logitech G29 profile)."""
    gamepad_profile: str = "gamepad"
    """Axis mapping of the gamepad guide - gamepad or g29 (Logitech G29 wheel and pedals)."""
    realtime_factor: float = 1.0
    """A person's guided episodes run at this times real time (0.5 - half speed)."""
    countdown: int = 3
    """Seconds of countdown before each of a person's guided episodes."""
    unguided_episodes: int | None = None
    """Final episodes without guidance (default - 100, or the last fifth of shorter runs)."""
    penalty: float = 1.0
    """r_penalty of Eq. 16, subtracted on the first step of each intervention."""
    random_steps: int = 500
    """Steps of uniform random actions before a from-scratch actor drives (not for pretrained)."""
    learning_starts: int = 256
    """Transitions in the buffer before updates start."""
    updates_per_step: float = 1.0
    """Gradient updates per environment step, run after each episode (1 - one per step, as
    TD3; more trains the networks harder on the same episodes, 0.25 - one per four steps)."""
    checkpoint_every: int = 25
    """Episodes between checkpoints (one is always written at the end)."""
    snapshots: bool = True
    """Keep the actor of every checkpoint in ``out/snapshots/episode-NNNN`` (weights only, for
    the intervention probe's curve over the run)."""
    resume: bool = False
    """Continue the run in ``out`` from its last checkpoint, replay rebuilt from the dataset."""
    buffer_size: int = 38_400
    """Replay capacity (Table I)."""
    threads: int = 2
    """torch CPU threads."""
    device: str = "auto"
    """Where the networks learn - auto (CUDA when available), cpu or cuda."""
    density: float = 1.0
    """Training traffic density."""
    rear_vacancy: float = 0.0
    """Overtaking - chance that each car coming from behind is left out of an episode (the
    scenario's ``rear_vacancy``; 0, the default, keeps the fixed counts of the study)."""
    density_low: float | None = None
    """Varied traffic - each episode draws its density uniformly in [density_low, density] from
    its seed; None, the default, keeps every episode at ``density``."""
    reward: RewardConfig = field(default_factory=RewardConfig)
    """Reward constants of the online episodes (``--reward.wrong_destination=-10``, ...); the
    preloaded demonstrations keep the rewards they were recorded with."""
    human_replay: bool | None = None
    """Preload the demonstrations (``demonstrations``) into the replay buffer as human
    transitions (I = 1, no penalty), so the supervised term of Eq. 15 and the human priority of
    the replay act on them too: the actor keeps imitating its pretraining data while it learns
    from the interventions. Default: on for the guided methods that start from a pretrained
    actor (pta-rlhg, pa-rlhg: their demonstrations exist), off otherwise. Not in Algorithm 1 (its
    buffer starts empty)."""
    actor_warmup: int = 2000
    """Critic-only updates before a pretrained actor is fine-tuned (0 for from-scratch methods)."""
    actor_lr: float | None = None
    """Actor learning rate (default - FINETUNE_ACTOR_LR = 2e-5 for a pretrained actor, Table I's
    2e-4 from scratch; Table I's fine-tuning value is 2e-6)."""
    td3: TD3Config = field(default_factory=TD3Config)
    """The other TD3 hyperparameters (Table I); ``td3.actor_lr`` is replaced by ``actor_lr``."""
    surrogate: SurrogateConfig = field(default_factory=SurrogateConfig)
    """The surrogate human's intervention rule."""
    refit: RefitConfig = field(default_factory=RefitConfig)
    """Guided methods - every ``refit.every`` guided episodes, clone the actor again on every step
    the guide labelled so far and, for a pretrained actor, its demonstrations
    (``pipeline.refit``; 0 - never)."""


def unguided_tail(config: FinetuneConfig) -> int:
    if config.unguided_episodes is not None:
        return config.unguided_episodes
    return 100 if config.episodes >= 500 else int(round(0.2 * config.episodes))


def replays_humans(config: FinetuneConfig, method: Method) -> bool:
    """Whether the demonstrations enter the replay as human data (``human_replay``; guided
    methods only: without guidance there is no supervised term to use them)."""
    wanted = method.pretrained if config.human_replay is None else config.human_replay
    return method.guidance and wanted


def episode_seed(seed: int, episode: int) -> int:
    return 1000 * (seed + 1) + episode


def build_learner(config: FinetuneConfig, method: Method, device: torch.device) -> TD3Learner:
    td3 = config.td3
    kind = method.policy if config.observation == "frames" else OBJECT_KIND[method.policy]
    if method.pretrained:
        if config.init is None:
            raise ValueError(f"method {config.method} fine-tunes a pretrained actor: give --init")
        folder = checkpoint_folder(config.init)
        actor = load_policy(folder, scenario=config.scenario, kind=kind, device=device)
        lr = FINETUNE_ACTOR_LR if config.actor_lr is None else config.actor_lr
    else:
        policy = PolicyConfig(
            kind=kind, scenario=config.scenario, **policy_options(kind, config.scenario)
        )
        actor = make_actor(policy).to(device)
        lr = SCRATCH_ACTOR_LR if config.actor_lr is None else config.actor_lr
    warmup = config.actor_warmup if method.pretrained else 0
    td3 = TD3Config(
        **{
            **asdict(td3),
            "actor_lr": lr,
            "human_guidance": method.guidance,
            "seed": config.seed,
            "actor_warmup": warmup,
        }
    )
    return TD3Learner(actor, make_critic(actor.config).to(device), td3)


def to_batch(sample: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {
        k: torch.from_numpy(np.ascontiguousarray(sample[k])) for k in TD3_BATCH_KEYS if k in sample
    }


def add_to_buffer(buffer: ReplayBuffer, data: Transitions, penalty: float | None) -> None:
    """Transitions whose successor is known; the critic learns the shaped reward (Eq. 16)."""
    reward = shaped_reward(data, penalty) if penalty is not None else data.reward
    keep = data.bootstrap
    if keep.any():
        buffer.add_batch(
            data.state[keep],
            data.action[keep],
            reward[keep],
            data.next_state[keep],
            data.done[keep],
            data.is_intervention[keep],
            data.policy_action[keep],
            data.guide_action[keep],
            data.is_labelled[keep],
        )


class RandomAgent:
    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def __call__(self, observation: dict) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=1).astype(np.float32)


def finetune(config: FinetuneConfig) -> dict:
    config, method = checked_config(config)
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    keep_freed_memory()  # process-wide: glibc keeps freed batch memory for reuse
    out = Path(config.out)
    run_id = str(out.resolve())
    check_destination(config, run_id)
    learner = build_learner(config, method, device)
    buffer = make_buffer(config, method, learner)
    rng = np.random.default_rng(config.seed)
    penalty = config.penalty if method.guidance else None
    replays_demos = method.demonstrations or config.human_replay
    labels = LabelStore() if config.refit.every else None
    # A refit clones what the actor was cloned on before: a from-scratch method only its labels.
    refits_on_demos = labels is not None and method.pretrained
    demos = None
    if replays_demos or refits_on_demos:
        demos = preloaded_demonstrations(config, method)
    if refits_on_demos:
        labels.add(demos)
    start = Progress()
    if config.resume:
        start = _resume(config, learner, buffer, penalty, run_id, rng, labels)
    if replays_demos:
        add_to_buffer(buffer, demos, None)
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(asdict(config), indent=2) + "\n")
    timing = {"drive_s": 0.0, "learn_s": 0.0, "refit_s": 0.0}
    with Session(config, method, run_id) as session:
        loop = OnlineLoop(config, method, session, learner, buffer, rng, timing, labels)
        progress = loop.run(start)
    _save(out, learner, progress, rng, config.snapshots)
    result = _summarize(out, config, timing, session.guide, progress.refits)
    (out / "run.json").write_text(json.dumps(result, indent=2) + "\n")
    return result


def checked_config(config: FinetuneConfig) -> tuple[FinetuneConfig, Method]:
    """The config with its defaults resolved (dataset, human_replay), or a ``ValueError``."""
    if config.method not in METHODS:
        raise ValueError(f"unknown method {config.method!r}; choose one of {list(METHODS)}")
    if config.scenario not in ENV_IDS:
        raise ValueError(f"unknown scenario {config.scenario!r}; choose one of {sorted(ENV_IDS)}")
    if config.observation not in OBSERVATIONS:
        raise ValueError(
            f"unknown observation {config.observation!r}; choose one of {list(OBSERVATIONS)}"
        )
    if not config.updates_per_step > 0:
        raise ValueError(f"--updates_per_step must be positive, got {config.updates_per_step}")
    if config.episodes < 1:
        raise ValueError(f"--episodes must be at least 1, got {config.episodes}")
    method = METHODS[config.method]
    final_steps = config.refit.final_steps
    if (
        config.refit.every < 0
        or config.refit.steps < 1
        or (final_steps is not None and final_steps < 1)
    ):
        raise ValueError("--refit.every must be >= 0, --refit.steps and --refit.final_steps >= 1")
    if config.refit.every and not method.guidance:
        raise ValueError(f"--refit.every needs a guide's labels; {config.method} has no guide")
    check_training_seed(episode_seed(config.seed, 0), config.episodes)
    dataset = config.dataset or default_dataset(config)
    return replace(config, dataset=dataset, human_replay=replays_humans(config, method)), method


def default_dataset(config: FinetuneConfig) -> str:
    """A dataset of the run's own: ``datasets/<scenario>-<method>-s<seed>``."""
    return f"datasets/{config.scenario}-{config.method}-s{config.seed}"


def check_destination(config: FinetuneConfig, run_id: str) -> None:
    """Refuse to start over a run, or to append to demonstrations unless asked to."""
    out, dataset = Path(config.out), Path(config.dataset)
    if not config.resume and ((out / CHECKPOINT).exists() or (out / "episodes.csv").exists()):
        raise FileExistsError(f"{out} holds a run already: pass --resume=true or another --out")
    if journal_dir(dataset).exists():
        _flush_journal(config)  # a killed run's last episodes, and its dataset repaired
    if not dataset.exists():
        return
    summaries = episode_summaries(dataset)
    if not config.resume and any(s.get("run") == run_id for s in summaries):
        raise FileExistsError(
            f"{dataset} holds episodes of the run in {out}: pass --resume=true to continue it"
        )
    demos = total_episodes(dataset) - sum("run" in s for s in summaries)
    same = config.demonstrations and Path(config.demonstrations).resolve() == dataset.resolve()
    if (demos > 0 or same) and not config.append_to_demos:
        raise ValueError(
            f"--dataset={dataset} holds {demos} demonstrations: a fine-tuning run appends to a "
            f"dataset of its own (default {default_dataset(config)}); pass "
            "--append_to_demos=true to append to it anyway"
        )


def make_buffer(config: FinetuneConfig, method: Method, learner: TD3Learner) -> ReplayBuffer:
    actor = learner.actor.config
    return ReplayBuffer(
        config.buffer_size,
        state_shape=actor.state_shape,
        state_dtype=np.uint8 if actor.observation == "frames" else np.float32,
        action_dim=actor.action_dim,
        seed=config.seed,
        prioritized=method.prioritized,
    )


def preloaded_demonstrations(config: FinetuneConfig, method: Method) -> Transitions:
    """The demonstrations rlfd and the pretrained guided methods put into the replay."""
    fix = "give --demonstrations=<dataset>" + (
        "" if method.demonstrations else " or --human_replay=false"
    )
    if config.demonstrations is None:
        raise FileNotFoundError(
            f"{config.method} preloads demonstrations into the replay buffer: {fix}"
        )
    try:
        return demonstrations(Path(config.demonstrations), config.observation)
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{config.method} preloads {error}; {fix}") from error


@dataclass
class Progress:
    """How far a run is: episodes finished and environment steps driven."""

    episodes: int = 0
    steps: int = 0
    refits: int = 0


class Session:
    """What a run drives with: environment, guide, dataset writer, MCAP log, TensorBoard.
    Closing it waits for every episode to reach the dataset and writes the dataset card."""

    def __init__(self, config: FinetuneConfig, method: Method, run_id: str) -> None:
        self.config, self.run_id = config, run_id
        self.env = make_training_env(
            config.scenario, config.density, config.rear_vacancy, config.density_low, config.reward
        )
        self.base = self.env.unwrapped
        fps = self.base.config["policy_frequency"]
        self.guide = guide_of(config) if method.guidance else None
        dataset = Path(config.dataset)
        features = scenario_features(self.env)
        self.writer = EpisodeWriter(dataset, f"local/{dataset.name}", fps, features, self.base.TASK)
        out = Path(config.out)
        self.log = McapLog(out / "logs" / f"{time.strftime('%Y%m%d-%H%M%S')}.mcap", fps)
        self.board = SummaryWriter(out / "tensorboard")

    def __enter__(self) -> Session:
        self._previous_sigterm = signal.signal(signal.SIGTERM, _exit_on_sigterm)
        return self

    def __exit__(self, *exc) -> None:
        signal.signal(signal.SIGTERM, self._previous_sigterm)
        self.log.close()
        self.env.close()
        self.board.close()
        self.writer.close()
        dataset = Path(self.config.dataset)
        if (dataset / "meta" / "info.json").exists():
            write_card(dataset, self.config.scenario, self.base.TASK)


class OnlineLoop:
    """Algorithm 1's outer loop: each episode is driven (guided until the unguided tail),
    appended to the dataset, stored in the replay and learned from; rows, TensorBoard and
    checkpoints on the way."""

    def __init__(self, config, method, session, learner, buffer, rng, timing, labels) -> None:
        self.config, self.method, self.session = config, method, session
        self.learner, self.buffer, self.rng, self.timing = learner, buffer, rng, timing
        self.labels = labels
        self.penalty = config.penalty if method.guidance else None
        self.tail_start = config.episodes - unguided_tail(config)
        self.agent = PolicyAgent(learner.actor, noise_std=learner.config.exploration_noise, rng=rng)
        self.random_agent = RandomAgent(rng)
        self.recent: list[bool] = []

    def run(self, start: Progress) -> Progress:
        """Episodes ``start.episodes`` .. ``episodes - 1``, or until the person ends the session
        (the finished episodes kept; the run resumes from them)."""
        config, progress = self.config, start
        bar = tqdm(
            range(start.episodes, config.episodes),
            initial=start.episodes,
            total=config.episodes,
            desc=f"finetune {config.method} on {config.scenario}",
        )
        if progress.refits < self.refits_due(progress.episodes):  # killed between refit and save
            progress = self.refit(progress)
        try:
            for episode in bar:
                progress = self.episode(episode, progress, bar)
        except SessionEnded:
            bar.close()
            print(
                f"the person ended the session after {progress.episodes} episodes; they are in "
                f"{config.dataset}: resume with --resume=true (make finetune ... RESUME=1)"
            )
        return progress

    def episode(self, episode: int, progress: Progress, bar) -> Progress:
        config, learner = self.config, self.learner
        guide = self.session.guide if episode < self.tail_start else None
        scratch = not self.method.pretrained and progress.steps < config.random_steps
        t0 = time.perf_counter()
        learner.actor.eval()
        frames, summary = run_episode(
            self.session.env,
            guide,
            episode,
            episode_seed(config.seed, episode),
            agent=self.random_agent if scratch else self.agent,
            log=self.session.log,
        )
        data = transitions_from_frames(frames, episode, config.observation)
        t1 = time.perf_counter()
        self.session.writer.write(
            frames, _dataset_summary(summary, guide, self.session.run_id, config)
        )
        kill_point("episode_journaled")
        add_to_buffer(self.buffer, data, self.penalty)
        if self.labels is not None and guide is not None:
            self.labels.add(data)
        updates = updates_owed(progress.steps, len(frames), config.updates_per_step)
        progress = Progress(episode + 1, progress.steps + len(frames), progress.refits)
        if guide is not None:
            guide.notice(f"learning: {updates} updates ...")
        losses = _learn(learner, self.buffer, updates, config.learning_starts)
        learner.decay_lr()
        self.timing["drive_s"] += t1 - t0
        self.timing["learn_s"] += time.perf_counter() - t1
        row = _episode_row(episode, summary, guide is not None, data, self.penalty, learner, losses)
        _append_row(Path(config.out) / "episodes.csv", row)
        _log_to_board(self.session.board, episode, row, losses)
        self.recent = (self.recent + [summary.success])[-20:]
        bar.set_postfix(success=f"{np.mean(self.recent):.0%}", guided=guide is not None)
        if progress.refits < self.refits_due(progress.episodes):
            if guide is not None:
                guide.notice("learning: cloning the actor on every label so far ...")
            progress = self.refit(progress)
        elif (episode + 1) % config.checkpoint_every == 0:
            _save(Path(config.out), learner, progress, self.rng, config.snapshots)
        return progress

    def refits_due(self, episodes: int) -> int:
        """Refits owed after ``episodes`` episodes: one per ``refit.every`` guided episodes."""
        every = self.config.refit.every
        return min(episodes, self.tail_start) // every if every else 0

    def refit(self, progress: Progress) -> Progress:
        """Clone the actor on every label so far (``pipeline.refit``), then checkpoint; with no
        label yet (a from-scratch actor that its guide has not taken over from) the round is
        counted and skipped."""
        config = self.config
        t0 = time.perf_counter()
        seed = 1000 * config.seed + progress.refits
        final = progress.refits + 1 == self.refits_due(config.episodes)
        settings = config.refit.for_refit(final)
        if len(self.labels):
            result = refit(self.learner, self.labels.transitions(), settings, seed)
        else:  # a from-scratch actor whose guide has not taken over yet: nothing to clone
            tqdm.write(f"refit {progress.refits + 1} skipped: no labelled state yet")
            result = {"refit_samples": 0, "refit_steps": 0}
        self.timing["refit_s"] += time.perf_counter() - t0
        self.timing["refit_samples"] = result["refit_samples"]
        for key, value in result.items():
            self.session.board.add_scalar(f"refit/{key}", value, progress.episodes)
        kill_point("refitted")
        progress = replace(progress, refits=progress.refits + 1)
        _save(Path(config.out), self.learner, progress, self.rng, config.snapshots)
        return progress


def _dataset_summary(summary, guide, run_id: str, config: FinetuneConfig) -> dict:
    return {
        **summary.__dict__,
        "guide": guide.kind if guide is not None else "none",
        "surrogate": bool(guide is not None and guide.is_surrogate),
        "run": run_id,
        "method": config.method,
        "run_episode": summary.episode,
    }


def _episode_row(episode, summary, guided, data, penalty, learner, losses) -> dict:
    shaped = shaped_reward(data, penalty).sum() if penalty is not None else summary.reward
    return {
        "episode": episode,
        "seed": summary.seed,
        "guided": guided,
        "return": summary.reward,
        "shaped_return": float(shaped),
        "distance": summary.distance,
        "success": summary.success,
        "collision": summary.collision,
        "steps": summary.steps,
        "interventions": summary.interventions,
        "intervened_steps": summary.intervened_steps,
        "updates": learner.updates,
        **losses,
        "actor_lr": learner.actor_optimizer.param_groups[0]["lr"],
    }


def _log_to_board(board: SummaryWriter, episode: int, row: dict, losses: dict) -> None:
    for key in ("return", "shaped_return", "distance", "interventions", "intervened_steps"):
        board.add_scalar(f"episode/{key}", row[key], episode)
    board.add_scalar("episode/success", float(row["success"]), episode)
    for key, value in losses.items():
        board.add_scalar(f"learner/{key}", value, episode)


def updates_owed(steps_before: int, steps: int, per_step: float) -> int:
    """Gradient updates after an episode of ``steps`` that follows ``steps_before``: the whole
    updates the run owes at ``per_step`` updates per step, minus those it made, so a fractional
    rate sums exactly over the run."""
    return math.floor((steps_before + steps) * per_step) - math.floor(steps_before * per_step)


def _learn(learner: TD3Learner, buffer: ReplayBuffer, updates: int, learning_starts: int) -> dict:
    if len(buffer) < max(learning_starts, learner.config.batch_size):
        return {}
    critic, actor = [], []
    learner.actor.train()
    for _ in range(updates):
        sample = buffer.sample(learner.config.batch_size)
        metrics = learner.update(to_batch(sample))
        if buffer.prioritized:
            buffer.update_priorities(sample["index"], learner.td_errors)
        critic.append(metrics["critic_loss"])
        if "actor_loss" in metrics:
            actor.append(metrics["actor_loss"])
    learner.actor.eval()
    out = {"critic_loss": float(np.mean(critic))}
    if actor:
        out["actor_loss"] = float(np.mean(actor))
    return out


ROW_COLUMNS = (
    "episode",
    "seed",
    "guided",
    "return",
    "shaped_return",
    "distance",
    "success",
    "collision",
    "steps",
    "interventions",
    "intervened_steps",
    "updates",
    "critic_loss",
    "actor_loss",
    "actor_lr",
)
"""The columns of a run's ``episodes.csv``, one row per episode."""


def _append_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=ROW_COLUMNS)
        if new:
            writer.writeheader()
        writer.writerow({k: row.get(k, "") for k in ROW_COLUMNS})


def _save(out: Path, learner: TD3Learner, progress: Progress, rng, snapshot: bool) -> None:
    """Write the checkpoint beside the old one, then swap, so a kill leaves one whole; with
    ``snapshot`` keep its actor under ``snapshots/`` too."""
    staging, final, old = out / f"{CHECKPOINT}.tmp", out / CHECKPOINT, out / f"{CHECKPOINT}.old"
    shutil.rmtree(staging, ignore_errors=True)
    state = {
        "stage": "finetune",
        "episodes": progress.episodes,
        "steps": progress.steps,
        "refits": progress.refits,
        "learner": learner.state_dict(),
        "rng": rng.bit_generator.state,
    }
    save_pretrained(learner.actor, staging, training_state=state)
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        final.rename(old)
        kill_point("checkpoint_swap")
    staging.rename(final)
    shutil.rmtree(old, ignore_errors=True)
    if snapshot:
        kept = out / SNAPSHOTS / f"episode-{progress.episodes:04d}"
        partial = kept.with_name(kept.name + ".tmp")
        shutil.rmtree(partial, ignore_errors=True)
        save_pretrained(learner.actor, partial)
        shutil.rmtree(kept, ignore_errors=True)
        partial.rename(kept)


def _resume(config, learner, buffer, penalty, run_id, rng, labels) -> Progress:
    """Continue the run in ``out``: from its last checkpoint if it has one, else from the
    initial policy; either way the run's episodes already in the dataset refill the replay and
    the count goes on after the last of them. A run that never started starts."""
    out = Path(config.out)
    state = _last_checkpoint(out)
    if state is not None:
        learner.load_state_dict(state["learner"])
        rng.bit_generator.state = state["rng"]
    dataset = Path(config.dataset)
    ours = [
        s for s in episode_summaries(dataset) if s.get("run") == run_id
    ]  # what this run appended
    steps = int(state["steps"]) if state is not None else 0
    if state is not None and state["episodes"] > 0 and not ours:
        raise ValueError(
            f"{dataset} holds none of the episodes of the run in {out} (runs are known by their "
            "folder's path: resume a moved run where it was, or start a new one)"
        )
    data = load_transitions(dataset, observation=config.observation) if ours else None
    if ours:
        mask = np.isin(data.episode_index, sorted(s["index"] for s in ours))
        add_to_buffer(buffer, data.select(mask), penalty)
        if labels is not None:
            guided = [s["index"] for s in ours if s["guide"] != "none"]
            labels.add(data.select(np.isin(data.episode_index, guided)))
        steps = int(mask.sum())
    # episodes driven after the checkpoint are in the dataset and the buffer: keep counting
    checkpointed = state["episodes"] if state is not None else 0
    done = max([checkpointed, *[s["run_episode"] + 1 for s in ours]])
    _repair_rows(out / "episodes.csv", ours, data, done, penalty)
    refits = int(state.get("refits", 0)) if state is not None else 0
    return Progress(done, steps, refits)


def _flush_journal(config: FinetuneConfig) -> None:
    """Write into the dataset the episodes a kill left in its journal, so that they are counted
    (and refill the replay) like the others rather than driven again."""
    dataset = Path(config.dataset)
    env = make_training_env(config.scenario, config.density)
    base = env.unwrapped
    fps, features = base.config["policy_frequency"], scenario_features(env)
    EpisodeWriter(dataset, f"local/{dataset.name}", fps, features, base.TASK).close()
    env.close()


def _last_checkpoint(out: Path) -> dict | None:
    """The training state of the run's checkpoint (the old one if a kill came mid-swap)."""
    for name in (CHECKPOINT, f"{CHECKPOINT}.old"):
        folder = out / name
        if (folder / "config.json").exists():
            state = load_training_state(folder)
            if state is None or state.get("stage") != "finetune":
                raise CheckpointError(f"{folder} is not a fine-tuning checkpoint")
            return state
    return None


def _repair_rows(path: Path, ours: list[dict], data, done: int, penalty) -> None:
    """Keep the rows of the first ``done`` episodes, and rebuild from the dataset (``ours``:
    this run's episode summaries, ``data``: the dataset's transitions) those a kill left out:
    it lands between the dataset write and the row, during the episode's updates."""
    rows = []
    if path.exists():
        with path.open(newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["episode"]) < done]
    have = {int(r["episode"]) for r in rows}
    for summary in ours:
        if summary["run_episode"] in have:
            continue
        episode = data.select(data.episode_index == summary["index"])
        shaped = shaped_reward(episode, penalty).sum() if penalty is not None else None
        rows.append(
            {
                **{k: summary[k] for k in ROW_COLUMNS if k in summary},
                "return": summary["reward"],
                "guided": summary["guide"] != "none",
                "shaped_return": float(summary["reward"] if shaped is None else shaped),
            }
        )  # the learner's columns (updates, losses) of a lost row stay empty
    path.unlink(missing_ok=True)
    for row in sorted(rows, key=lambda r: int(r["episode"])):
        _append_row(path, row)


def _summarize(out: Path, config: FinetuneConfig, timing: dict, guide, refits: int) -> dict:
    with (out / "episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    unguided = [r for r in rows if r["guided"] == "False"]
    # the final window: the unguided tail, or the last fifth of a run guided throughout
    tail = unguided[-unguided_tail(config) :] if unguided else rows[-max(1, len(rows) // 5) :]

    def mean(key, part):
        return float(np.mean([float(r[key]) for r in part])) if part else None

    def rate(key, part):
        return float(np.mean([r[key] == "True" for r in part])) if part else None

    return {
        "scenario": config.scenario,
        "method": config.method,
        "seed": config.seed,
        "episodes": len(rows),
        "guide": "none" if guide is None else guide.kind,
        "surrogate": bool(guide is not None and guide.is_surrogate),
        "labels_every_step": bool(guide is not None and guide.settings.get("label_every_step")),
        "danger_only": bool(guide is not None and guide.settings.get("danger_only")),
        "final_window": len(tail),
        "final_window_guided": not unguided,
        "final_return_mean": mean("return", tail),
        "final_success_rate": rate("success", tail),
        "final_collision_rate": rate("collision", tail),
        "final_distance_mean": mean("distance", tail),
        "interventions_total": int(sum(int(r["interventions"]) for r in rows)),
        "drive_seconds": timing["drive_s"],
        "learn_seconds": timing["learn_s"],
        "refits": refits,
        "refit_every": config.refit.every,
        "refit_seconds": timing["refit_s"],
        "refit_samples": timing.get("refit_samples", 0),
        "checkpoint": str(out / CHECKPOINT),
    }


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=FinetuneConfig)
    result = finetune(config)
    guided = "guided" if result["final_window_guided"] else "no guidance"
    print(
        f"{config.method} on {config.scenario}: last {result['final_window']} episodes "
        f"({guided}) return {result['final_return_mean']:.2f}, success "
        f"{result['final_success_rate']:.0%}; interventions {result['interventions_total']} "
        f"(guide: {result['guide']}{', a scripted stand-in' if result['surrogate'] else ''}); "
        f"checkpoint {result['checkpoint']}"
    )


if __name__ == "__main__":
    main()
