"""Stage 2: online fine-tuning with TD3 and human guidance (RLHG, Eq. 7-17, Algorithm 1).

    python -m pipeline.finetune --scenario=overtake --method=pta-rlhg \
        --init=outputs/overtake/pta-bc --demonstrations=datasets/overtake-demos --episodes=500 \
        --seed=0 --out=outputs/overtake/pta-rlhg-s0

On the command line the scenario's recipe (``pipeline.recipes``) gives the defaults; an option
given there wins, and the run's ``config.json`` records the resolved options.

:func:`finetune` is the stage, to be read top to bottom (as CleanRL's ``td3_continuous_action.py``):
it sets the run up, then each episode of Algorithm 1's outer loop goes through five steps:

1. drive - the actor with exploration noise (from scratch: uniform random actions first); the
   guide (the surrogate human unless a person drives) may take over (Eq. 13);
2. store - the episode is appended to the run's own LeRobot dataset (``--dataset``, never the
   demonstrations unless asked: ``--append_to_demos``) and its MCAP log; its transitions enter
   the replay buffer with the intervention penalty of Eq. 16 (:func:`add_to_buffer`, the one
   place it is applied), its labels the refits' store;
3. learn - one TD3 update (Eq. 8-15, ``policies.td3``) per step driven, after the episode rather
   than between steps, so driving and learning are timed apart (the count of updates is
   Algorithm 1's); then the learning rates decay (Table I: once per episode);
4. log - a row of ``episodes.csv``, TensorBoard, the progress bar;
5. save - a refit of the actor where one is due (``pipeline.refit``), a checkpoint every
   ``checkpoint_every`` episodes (``pipeline.run_folder``).

The last 100 episodes (the last 20% of shorter runs) run without guidance, as in the paper's
protocol. The methods are presets of this one loop (``pipeline.recipes.METHODS``).

A resumed run (``--resume=true``) goes on from its last checkpoint as if it had never stopped:
the checkpoint holds the learner, the generators, and the replay's priorities and sampling state;
the replay's transitions and the refits' labels are rebuilt from the demonstrations and the
run's dataset in the order the run added them (:func:`resume`). Killed just after a checkpoint,
it ends as the run never killed, byte for byte; episodes that reached the dataset after the
checkpoint are kept (not driven again) and replayed, their rows rebuilt if a kill lost them.
"""

from __future__ import annotations

import math
import signal
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.tensorboard import SummaryWriter
from tqdm import tqdm

from guides import SessionEnded, SurrogateConfig
from pipeline.agent import PolicyAgent
from pipeline.cli import one_line_errors, parse_with_defaults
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
from pipeline.perception import learned_perception
from pipeline.protocol import check_training_seed, checkpoint_folder, policy_options
from pipeline.recipes import METHODS, Method, actor_kind, finetune_defaults
from pipeline.refit import LabelStore, RefitConfig, refit
from pipeline.replay import ReplayBuffer
from pipeline.rollout import EpisodeSummary, run_episode
from pipeline.run_folder import (
    CHECKPOINT,
    RunFolder,
    TrainingState,
    episode_row,
    flush_journal,
    rebuilt_row,
    run_episodes,
)
from pipeline.session import guide_of, make_training_env, write_card
from pipeline.writer import EpisodeWriter
from policies.checkpoint import load_policy
from policies.config import PolicyConfig
from policies.cpu import keep_freed_memory
from policies.device import resolve_device
from policies.networks import make_actor, make_critic
from policies.perception import PerceptionModel, bundled_perception
from policies.td3 import BATCH_KEYS as TD3_BATCH_KEYS
from policies.td3 import TD3Config, TD3Learner
from scenarios import ENV_IDS
from scenarios.config import RewardConfig

FINETUNE_ACTOR_LR = 2e-5
"""Actor learning rate fine-tuning a pretrained actor. Table I gives 2e-6; with Adam that moves
the actor about as far in 300 episodes as 50 behaviour-cloning steps: too little for it to
absorb the guide's corrections (docs/experiments.md)."""
SCRATCH_ACTOR_LR = 2e-4
"""Actor learning rate of the from-scratch methods (Table I)."""
CHECKPOINT_EVERY = 25
"""Episodes between checkpoints, unless refits come more often (``checkpoint_every``)."""


@dataclass
class FinetuneConfig:
    scenario: str = "overtake"
    """overtake or left_turn; on the command line its recipe (``pipeline.recipes``) gives the
    other options' defaults."""
    method: str = "pta-rlhg"
    """One of METHODS - pta-rlhg, pta-rl, pa-rlhg, hug-rl, rlfd, td3, and dagger (a scripted
    labeller's reference row, the left turn only)."""
    observation: str = "frames"
    """The policy state - frames (the method's pixel actor) or objects (the road users the frames
    show: the Transformer over them for pta methods, their pooled baseline for cnn ones)."""
    init: str | None = None
    """Behaviour-cloned actor (run folder, checkpoint folder or Hub id); pretrained methods only."""
    perception: str = "exact"
    """Where the object-level actor's and critic's road users come from, driving and in the
    replay (the demonstrations' too) - exact (the simulator's list) or learned
    (``perception_model``'s detections on the camera's frames)."""
    perception_model: str | None = None
    """A perception checkpoint (``make perception``; default - the one bundled with ``init``),
    what ``learned`` detects with; with either mode it is bundled into the run's checkpoints."""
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
    realtime_factor: float = 1.0
    """A person's guided episodes run at this times real time (0.5 - half speed)."""
    countdown: int = 3
    """Seconds of countdown before each of a person's guided episodes."""
    unguided_episodes: int | None = None
    """Final episodes without guidance (default - 100, or the last fifth of shorter runs)."""
    unguided_every: int = 0
    """Guided methods - every this many episodes before the unguided tail, one runs without the
    guide (0 - none), so that the critic also learns what the agent's own actions lead to where
    a guide would have prevented it (a collision the guide hides is never in the replay)."""
    penalty: float = 1.0
    """r_penalty of Eq. 16, subtracted on the first step of each intervention."""
    random_steps: int = 500
    """Steps of uniform random actions before a from-scratch actor drives (not for pretrained)."""
    learning_starts: int = 256
    """Transitions in the buffer before updates start."""
    updates_per_step: float = 1.0
    """Gradient updates per environment step, run after each episode (1 - one per step, as
    TD3; more trains the networks harder on the same episodes, 0.25 - one per four steps)."""
    checkpoint_every: int | None = None
    """Episodes between checkpoints, one always written at the end (default - 25, or the refit
    spacing where refits come more often: a snapshot at each refit, none between)."""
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
    """Reward constants of the online episodes (``--reward.wrong_destination=-10``, ...);
    preloaded demonstrations must have been rewarded with the same (else refused, one line)."""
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
    """Guided methods - ``refit.rounds`` times a run, evenly spaced over its guided episodes,
    clone the actor again on every step the guide labelled so far and, for a pretrained actor,
    its demonstrations (``pipeline.refit``; 0 - never)."""


def finetune(config: FinetuneConfig) -> dict:
    """Algorithm 1's online stage for ``config.method``; returns the summary in ``run.json``."""
    config, method = checked_config(config)
    device = resolve_device(config.device)
    torch.manual_seed(config.seed)
    torch.set_num_threads(config.threads)
    keep_freed_memory()  # process-wide: glibc keeps freed batch memory for reuse
    folder = RunFolder(config.out)
    check_destination(config, folder)
    perception = learned_perception(
        config.perception, config.perception_model, config.scenario, config.observation, config.init
    )
    kept = perception.source if perception is not None else config.perception_model
    if kept is None and config.init is not None:
        kept = bundled_perception(checkpoint_folder(config.init))  # carried over from the clone
    if kept is not None:
        folder.keep_perception(kept)
        config = replace(config, perception_model=str(kept))
    learner = build_learner(config, method, device)
    schedule = Schedule.of(config)
    run = Run(
        learner,
        make_buffer(config, method, learner),
        rng=np.random.default_rng(config.seed),  # exploration noise and random actions
        labels=LabelStore() if schedule.refit_every else None,
    )
    penalty = config.penalty if method.guidance else None  # r_penalty of Eq. 16
    # Algorithm 1's buffer starts empty. RLfD and human_replay put the demonstrations in first,
    # and a refit of a pretrained actor clones them, as its pretraining did.
    replays_demos = method.demonstrations or config.human_replay
    refits_on_demos = run.labels is not None and method.pretrained
    if replays_demos or refits_on_demos:
        demos = preloaded_demonstrations(config, method, perception)
        if replays_demos:
            add_to_buffer(run.buffer, demos, None)
        if refits_on_demos:
            run.labels.add(demos)
    if config.resume:
        resume(run, folder, config, penalty, perception)
    folder.write_config(asdict(config))
    timing = Timing()

    with Session(config, method, folder.run_id) as session:
        agent = PolicyAgent(
            learner.actor,
            noise_std=learner.config.exploration_noise,
            rng=run.rng,
            perception=perception,
        )
        random_agent = RandomAgent(run.rng)
        start = run.progress.episodes
        bar = tqdm(
            range(start, config.episodes),
            initial=start,
            total=config.episodes,
            desc=f"finetune {config.method} on {config.scenario}",
        )
        recent: list[bool] = []
        if run.progress.refits < schedule.refits_due(start):  # killed between refit and save
            refit_actor(run, config, schedule, session.board, timing)
            folder.save(learner.actor, run.training_state(), config.snapshots)
        try:
            for episode in bar:
                # 1. drive: the actor, noisy; the guide may take over until the unguided tail
                guide = session.guide if schedule.guided(episode) else None
                scratch = not method.pretrained and run.progress.steps < config.random_steps
                t0 = time.perf_counter()
                learner.actor.eval()
                frames, summary = run_episode(
                    session.env,
                    guide,
                    episode,
                    episode_seed(config.seed, episode),
                    agent=random_agent if scratch else agent,
                    log=session.log,
                )
                data = transitions_from_frames(frames, episode, config.observation, perception)
                t1 = time.perf_counter()

                # 2. store: the dataset (journaled: a kill keeps it), the replay, the labels
                session.writer.write(frames, dataset_summary(summary, guide, folder.run_id, config))
                kill_point("episode_journaled")
                shaped_return = add_to_buffer(run.buffer, data, penalty)
                if run.labels is not None and guide is not None:
                    run.labels.add(data)

                # 3. learn: the updates owed for the steps driven, then the rates decay
                updates = updates_owed(run.progress.steps, len(frames), config.updates_per_step)
                if guide is not None:
                    guide.notice(f"learning: {updates} updates ...")
                losses = learn(learner, run.buffer, updates, config.learning_starts)
                learner.decay_lr()
                run.progress = Progress(
                    episode + 1, run.progress.steps + len(frames), run.progress.refits
                )
                timing.drive_s += t1 - t0
                timing.learn_s += time.perf_counter() - t1

                # 4. log: episodes.csv, TensorBoard, the progress bar
                row = episode_row(
                    summary,
                    guided=guide is not None,
                    shaped_return=summary.reward if shaped_return is None else shaped_return,
                    updates=learner.updates,
                    losses=losses,
                    actor_lr=learner.actor_optimizer.param_groups[0]["lr"],
                )
                folder.append_row(row)
                log_to_board(session.board, episode, row, losses)
                recent = (recent + [summary.success])[-20:]
                bar.set_postfix(success=f"{np.mean(recent):.0%}", guided=guide is not None)

                # 5. save: a refit and its checkpoint where one is due, else a checkpoint
                if run.progress.refits < schedule.refits_due(run.progress.episodes):
                    if guide is not None:
                        guide.notice("learning: cloning the actor on every label so far ...")
                    refit_actor(run, config, schedule, session.board, timing)
                    folder.save(learner.actor, run.training_state(), config.snapshots)
                elif run.progress.episodes % config.checkpoint_every == 0:
                    folder.save(learner.actor, run.training_state(), config.snapshots)
        except SessionEnded:
            bar.close()
            print(
                f"the person ended the session after {run.progress.episodes} episodes; they are "
                f"in {config.dataset}: resume with --resume=true (make finetune ... RESUME=1)"
            )

    folder.save(learner.actor, run.training_state(), config.snapshots)
    result = summarize(folder, config, timing, session.guide, run.progress.refits)
    folder.write_summary(result)
    return result


# --- the run's parts ---------------------------------------------------------------------------


@dataclass
class Progress:
    """How far a run is: episodes finished, environment steps driven, refits made."""

    episodes: int = 0
    steps: int = 0
    refits: int = 0


@dataclass
class Run:
    """What the run's next episode depends on and a resumed run restores: the learner, the
    replay, the generator of the exploration noise and random actions, the refits' labels."""

    learner: TD3Learner
    buffer: ReplayBuffer
    rng: np.random.Generator
    labels: LabelStore | None
    progress: Progress = field(default_factory=Progress)

    def training_state(self) -> TrainingState:
        """The checkpoint's state (the replay's transitions aside: the datasets hold them)."""
        return TrainingState(
            episodes=self.progress.episodes,
            steps=self.progress.steps,
            refits=self.progress.refits,
            learner=self.learner.state_dict(),
            rng=self.rng.bit_generator.state,
            replay=self.buffer.state_dict(),
            torch_rng=torch.random.get_rng_state(),
        )

    def restore(self, state: TrainingState) -> None:
        """Continue from ``state``, the replay refilled with the transitions it had then."""
        self.learner.load_state_dict(state.learner)
        self.rng.bit_generator.state = state.rng
        if state.replay is not None:
            self.buffer.load_state_dict(state.replay)
        if state.torch_rng is not None:
            torch.random.set_rng_state(state.torch_rng)


@dataclass(frozen=True)
class Schedule:
    """When, in a run, the guide may take over and the actor is refitted."""

    tail_start: int
    """The first episode of the unguided tail."""
    unguided_every: int
    """Every this many episodes before the tail, one unguided (0 - none)."""
    refit_rounds: int
    """Refits in the run (``refit.rounds``)."""
    refit_every: int
    """Guided episodes between refits (0 - none)."""

    @classmethod
    def of(cls, config: FinetuneConfig) -> Schedule:
        tail_start = config.episodes - unguided_tail(config)
        return cls(
            tail_start, config.unguided_every, config.refit.rounds, config.refit.every(tail_start)
        )

    def guided(self, episode: int) -> bool:
        every = self.unguided_every
        return episode < self.tail_start and not (every and (episode + 1) % every == 0)

    def refits_due(self, episodes: int) -> int:
        """Refits owed after ``episodes`` episodes: one per ``refit_every`` guided episodes, at
        most ``refit_rounds``."""
        if not self.refit_every:
            return 0
        return min(self.refit_rounds, min(episodes, self.tail_start) // self.refit_every)


@dataclass
class Timing:
    """Wall-clock seconds of the run's parts, and the samples of its last refit."""

    drive_s: float = 0.0
    learn_s: float = 0.0
    refit_s: float = 0.0
    refit_samples: int = 0


class Session:
    """What a run drives with: environment, guide, dataset writer, MCAP log, TensorBoard.
    Closing it waits for every episode to reach the dataset and writes the dataset card. A
    SIGTERM inside it ends the run as an exception does (the finished episodes kept)."""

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


def _exit_on_sigterm(signum, frame) -> None:
    raise SystemExit(128 + signum)


class RandomAgent:
    """Uniform random actions, a from-scratch actor's first ``random_steps``."""

    def __init__(self, rng: np.random.Generator) -> None:
        self.rng = rng

    def __call__(self, observation: dict) -> np.ndarray:
        return self.rng.uniform(-1.0, 1.0, size=1).astype(np.float32)


# --- setting up --------------------------------------------------------------------------------


def checked_config(config: FinetuneConfig) -> tuple[FinetuneConfig, Method]:
    """The config with its defaults resolved (dataset, human_replay, checkpoint_every), or a
    ``ValueError``."""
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
    if config.unguided_every < 0:
        raise ValueError(f"--unguided_every must be >= 0, got {config.unguided_every}")
    if config.checkpoint_every is not None and config.checkpoint_every < 1:
        raise ValueError(f"--checkpoint_every must be at least 1, got {config.checkpoint_every}")
    method = METHODS[config.method]
    refits = config.refit
    if refits.rounds < 0 or refits.steps < 1 or (refits.final_steps or 1) < 1:
        raise ValueError("--refit.rounds must be >= 0, --refit.steps and --refit.final_steps >= 1")
    if refits.rounds and not method.guidance:
        raise ValueError(f"--refit.rounds needs a guide's labels; {config.method} has no guide")
    check_training_seed(episode_seed(config.seed, 0), config.episodes)
    every = refits.every(config.episodes - unguided_tail(config))
    checkpoint_every = config.checkpoint_every or (
        every if 0 < every < CHECKPOINT_EVERY else CHECKPOINT_EVERY
    )
    return replace(
        config,
        dataset=config.dataset or default_dataset(config),
        human_replay=replays_humans(config, method),
        checkpoint_every=checkpoint_every,
    ), method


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


def default_dataset(config: FinetuneConfig) -> str:
    """A dataset of the run's own: ``datasets/<scenario>-<method>-s<seed>``."""
    return f"datasets/{config.scenario}-{config.method}-s{config.seed}"


def check_destination(config: FinetuneConfig, folder: RunFolder) -> None:
    """Refuse to start over a run, or to append to demonstrations unless asked to; first write
    in the dataset the episodes a killed run left in its journal."""
    dataset = Path(config.dataset)
    if not config.resume and folder.holds_a_run():
        raise FileExistsError(
            f"{folder.out} holds a run already: pass --resume=true or another --out"
        )
    flush_journal(dataset, config.scenario)
    if not dataset.exists():
        return
    summaries = episode_summaries(dataset)
    if not config.resume and any(s.get("run") == folder.run_id for s in summaries):
        raise FileExistsError(
            f"{dataset} holds episodes of the run in {folder.out}: pass --resume=true to "
            "continue it"
        )
    demos = total_episodes(dataset) - sum("run" in s for s in summaries)
    same = config.demonstrations and Path(config.demonstrations).resolve() == dataset.resolve()
    if (demos > 0 or same) and not config.append_to_demos:
        raise ValueError(
            f"--dataset={dataset} holds {demos} demonstrations: a fine-tuning run appends to a "
            f"dataset of its own (default {default_dataset(config)}); pass "
            "--append_to_demos=true to append to it anyway"
        )


def build_learner(config: FinetuneConfig, method: Method, device: torch.device) -> TD3Learner:
    td3 = config.td3
    kind = actor_kind(method.policy, config.observation)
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


def preloaded_demonstrations(
    config: FinetuneConfig, method: Method, perception: PerceptionModel | None = None
) -> Transitions:
    """The demonstrations that rlfd and the pretrained guided methods put into the replay (with
    ``perception``, their road users detected on their frames)."""
    fix = "give --demonstrations=<dataset>" + (
        "" if method.demonstrations else " or --human_replay=false"
    )
    if config.demonstrations is None:
        raise FileNotFoundError(
            f"{config.method} preloads demonstrations into the replay buffer: {fix}"
        )
    try:
        return demonstrations(
            Path(config.demonstrations), config.observation, config.reward, perception
        )
    except FileNotFoundError as error:
        raise FileNotFoundError(f"{config.method} preloads {error}; {fix}") from error


def resume(
    run: Run,
    folder: RunFolder,
    config: FinetuneConfig,
    penalty: float | None,
    perception: PerceptionModel | None = None,
) -> None:
    """Continue the run in ``out`` from its last checkpoint (none: from the initial actor). The
    run's episodes in the dataset refill the replay after the demonstrations, as the run added
    them, and the checkpoint's state is restored over those it had seen; the episodes driven
    after it are kept too (their lost rows rebuilt), and the count goes on after them."""
    state = folder.last_checkpoint()
    dataset = Path(config.dataset)
    ours = run_episodes(dataset, folder.run_id)
    checkpointed = state.episodes if state is not None else 0
    if checkpointed > 0 and not ours:
        raise ValueError(
            f"{dataset} holds none of the episodes of the run in {folder.out} (runs are known "
            "by their folder's path: resume a moved run where it was, or start a new one)"
        )
    data = (
        load_transitions(dataset, observation=config.observation, perception=perception)
        if ours
        else None
    )
    seen = [s for s in ours if s["run_episode"] < checkpointed]
    rebuilt = replay_episodes(run, data, seen, penalty)
    if state is not None:
        run.restore(state)  # over the transitions the replay held at the checkpoint
    after = [s for s in ours if s["run_episode"] >= checkpointed]
    rebuilt |= replay_episodes(run, data, after, penalty)
    done = max([checkpointed, *[s["run_episode"] + 1 for s in ours]])
    folder.repair_rows(done, rebuilt)
    steps = sum(s["steps"] for s in ours) if ours else (state.steps if state else 0)
    run.progress = Progress(done, steps, state.refits if state is not None else 0)


def replay_episodes(
    run: Run, data: Transitions | None, summaries: list[dict], penalty: float | None
) -> dict[int, dict]:
    """Add the episodes of ``summaries`` (the run's, from its dataset ``data``) to the replay and
    the guided ones to the labels, in order; returns the row of each (the learner's columns
    empty), for those a kill left out of ``episodes.csv``."""
    rows = {}
    for summary in summaries:
        episode = data.select(data.episode_index == summary["index"])
        shaped_return = add_to_buffer(run.buffer, episode, penalty)
        if run.labels is not None and summary["guide"] != "none":
            run.labels.add(episode)
        shaped_return = summary["reward"] if shaped_return is None else shaped_return
        rows[summary["run_episode"]] = rebuilt_row(summary, shaped_return)
    return rows


# --- storing, learning, logging ----------------------------------------------------------------


def add_to_buffer(buffer: ReplayBuffer, data: Transitions, penalty: float | None) -> float | None:
    """Store the transitions whose successor is known, the reward shaped by Eq. 16 where a
    ``penalty`` is given (guided methods; demonstrations keep theirs): the one place the
    penalty is applied. Returns the shaped return of ``data`` (None without a penalty)."""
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
    return float(reward.sum()) if penalty is not None else None


def updates_owed(steps_before: int, steps: int, per_step: float) -> int:
    """Gradient updates after an episode of ``steps`` that follows ``steps_before``: the whole
    updates the run owes at ``per_step`` updates per step, minus those it made, so a fractional
    rate sums exactly over the run."""
    return math.floor((steps_before + steps) * per_step) - math.floor(steps_before * per_step)


def learn(learner: TD3Learner, buffer: ReplayBuffer, updates: int, learning_starts: int) -> dict:
    """``updates`` TD3 updates on prioritized (or uniform) batches, the priorities following the
    TD errors. Returns the mean losses, the actor steps made (``actor_updates``) and, over the
    sampled takeovers, Q1 of the guide's and of the agent's rejected actions (``q_guide``,
    ``q_agent``); nothing before the buffer holds ``learning_starts``."""
    if len(buffer) < max(learning_starts, learner.config.batch_size):
        return {}
    critic, actor, guide_q, agent_q, takeovers = [], [], [], [], []
    learner.actor.train()
    for _ in range(updates):
        sample = buffer.sample(learner.config.batch_size)
        metrics = learner.update(to_batch(sample))
        if buffer.prioritized:
            buffer.update_priorities(sample["index"], learner.td_errors)
        critic.append(metrics["critic_loss"])
        if "actor_loss" in metrics:
            actor.append(metrics["actor_loss"])
        if "takeover_samples" in metrics:
            takeovers.append(metrics["takeover_samples"])
            guide_q.append(metrics["q_guide"])
            agent_q.append(metrics["q_agent"])
    learner.actor.eval()
    out = {"critic_loss": float(np.mean(critic)), "actor_updates": len(actor)}
    if actor:
        out["actor_loss"] = float(np.mean(actor))
    if takeovers:
        out["q_guide"] = float(np.average(guide_q, weights=takeovers))
        out["q_agent"] = float(np.average(agent_q, weights=takeovers))
    return out


def to_batch(sample: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    return {
        k: torch.from_numpy(np.ascontiguousarray(sample[k])) for k in TD3_BATCH_KEYS if k in sample
    }


def refit_actor(
    run: Run, config: FinetuneConfig, schedule: Schedule, board: SummaryWriter, timing: Timing
) -> None:
    """Clone the actor on every label so far (``pipeline.refit``) and count the refit; with no
    label yet (a from-scratch actor that its guide has not taken over from) the round is
    counted and skipped. The caller checkpoints."""
    t0 = time.perf_counter()
    progress = run.progress
    final = progress.refits + 1 == schedule.refits_due(config.episodes)
    if len(run.labels):
        result = refit(
            run.learner,
            run.labels.transitions(),
            steps=config.refit.steps_of(final),
            scratch=final and config.refit.final_scratch,
            seed=1000 * config.seed + progress.refits,
        )
    else:  # a from-scratch actor whose guide has not taken over yet: nothing to clone
        tqdm.write(f"refit {progress.refits + 1} skipped: no labelled state yet")
        result = {"refit_samples": 0, "refit_steps": 0}
    timing.refit_s += time.perf_counter() - t0
    timing.refit_samples = result["refit_samples"]
    for key, value in result.items():
        board.add_scalar(f"refit/{key}", value, progress.episodes)
    kill_point("refitted")
    run.progress = replace(progress, refits=progress.refits + 1)


def dataset_summary(summary: EpisodeSummary, guide, run_id: str, config: FinetuneConfig) -> dict:
    """The episode's row in the dataset's ``pta_episodes.jsonl``: its outcome, guide and run."""
    return {
        **summary.__dict__,
        "guide": guide.kind if guide is not None else "none",
        "surrogate": bool(guide is not None and guide.is_surrogate),
        "run": run_id,
        "method": config.method,
        "run_episode": summary.episode,
    }


def log_to_board(board: SummaryWriter, episode: int, row: dict, losses: dict) -> None:
    for key in ("return", "shaped_return", "distance", "interventions", "intervened_steps"):
        board.add_scalar(f"episode/{key}", row[key], episode)
    board.add_scalar("episode/success", float(row["success"]), episode)
    for key, value in losses.items():
        board.add_scalar(f"learner/{key}", value, episode)


def summarize(
    folder: RunFolder, config: FinetuneConfig, timing: Timing, guide, refits: int
) -> dict:
    """``run.json``: the run's final window (its unguided tail, or the last fifth of a run guided
    throughout), its interventions, times and refits."""
    rows = folder.rows()
    unguided = [r for r in rows if r["guided"] == "False"]
    tail = unguided[-unguided_tail(config) :] if unguided else rows[-max(1, len(rows) // 5) :]

    def mean(key, part):
        return float(np.mean([float(r[key]) for r in part])) if part else None

    def rate(key, part):
        return float(np.mean([r[key] == "True" for r in part])) if part else None

    return {
        "scenario": config.scenario,
        "method": config.method,
        "seed": config.seed,
        "perception": config.perception,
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
        "drive_seconds": timing.drive_s,
        "learn_seconds": timing.learn_s,
        "refits": refits,
        "refit_rounds": config.refit.rounds,
        "refit_every": Schedule.of(config).refit_every,
        "refit_seconds": timing.refit_s,
        "refit_samples": timing.refit_samples,
        "checkpoint": str(folder.out / CHECKPOINT),
    }


@one_line_errors
def main() -> None:
    config = parse_with_defaults(FinetuneConfig, finetune_defaults)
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
