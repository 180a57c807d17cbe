"""A recorded LeRobot dataset as in-memory transitions for behaviour cloning and replay.

The dataset is read with lerobot's stock ``LeRobotDataset`` and every frame is turned into the
policy state by the one preprocessing function of its observation: for ``frames``,
``scenarios.state.policy_state`` - the previous frame of the same episode and this one, the
first frame of an episode repeated (as lerobot's ``delta_timestamps`` padding does); for
``objects``, ``scenarios.state.object_state`` - the ego's row and the recorded road users.
Decoding the whole dataset once and sampling batches from memory is much faster than lerobot's
per-item ``delta_timestamps`` path (``make bench``).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, fields, replace
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.dataset import Frame, episode_columns, pad_speed_labels, total_episodes
from pipeline.writer import SUMMARIES
from policies.perception import PerceptionModel, detect_episodes
from scenarios.base import STATE_FIELDS
from scenarios.config import RewardConfig
from scenarios.left_turn import LeftTurnEnv
from scenarios.overtake import OvertakeEnv
from scenarios.reward import TERMINALS, constants_used
from scenarios.state import EGO_SCALES, object_state, policy_state

OBSERVATIONS = ("frames", "objects")
"""What a policy state is made of: two stacked camera frames, or the object-level rows."""


@dataclass
class Transitions:
    """Column arrays, one row per recorded step."""

    state: np.ndarray
    """(N, 2, H, W) uint8 (frames) or (N, 1 + rows, 5) float32 (objects) policy state s_t."""
    next_state: np.ndarray
    """s_{t+1} alike; for an episode's last step, s_t itself (see ``bootstrap``)."""
    action: np.ndarray
    """(N, A) float32 executed action a_t (the guide's where it intervened)."""
    reward: np.ndarray
    """(N,) float32 environment reward r_t."""
    done: np.ndarray
    """(N,) bool - the episode terminated at this step (collision, success, route-off...)."""
    bootstrap: np.ndarray
    """(N,) bool - s_{t+1} is known, or not needed (terminal); False only on the last step of an
    episode cut by its time limit, whose next observation lerobot does not store."""
    is_intervention: np.ndarray
    """(N,) bool - the guide was in control, I(s_t)."""
    policy_action: np.ndarray
    """(N, A) float32 what the agent proposed, a_RL."""
    guide_action: np.ndarray
    """(N, A) float32 the guide's action for s_t: its own where it drove, its label where it
    only labelled; ``action`` elsewhere (where ``is_labelled`` is False, unused)."""
    is_labelled: np.ndarray
    """(N,) bool - the guide drove s_t or labelled it: the supervised term's samples."""
    episode_index: np.ndarray
    """(N,) int64 dataset episode of each step."""
    speed_labels: np.ndarray | None = None
    """(N, ``SPEED_LABELS``, 2) float32 the guide's counterfactual labels of s_t: rows of (ego
    speed [m/s], its action at that speed), speed -1 in empty rows (None - a dataset without
    them). Behaviour cloning turns them into states of their own (:func:`with_speed_labels`)."""

    def __len__(self) -> int:
        return len(self.action)

    def select(self, mask: np.ndarray) -> Transitions:
        return Transitions(
            **{
                f.name: None if getattr(self, f.name) is None else getattr(self, f.name)[mask]
                for f in fields(self)
            }
        )

    def intervention_onsets(self) -> np.ndarray:
        """(N,) bool: the first step of each intervention (Eq. 16's penalty goes there)."""
        previous = np.concatenate([[False], self.is_intervention[:-1]])
        starts = np.concatenate([[True], self.episode_index[1:] != self.episode_index[:-1]])
        return self.is_intervention & (~previous | starts)


def concatenate(parts: list[Transitions]) -> Transitions:
    """The rows of ``parts``, one after another (speed labels empty where a part has none)."""
    columns = {
        f.name: np.concatenate([getattr(p, f.name) for p in parts])
        for f in fields(Transitions)
        if f.name != "speed_labels"
    }
    if any(p.speed_labels is not None for p in parts):
        columns["speed_labels"] = np.concatenate([_speed_labels_of(p) for p in parts])
    return Transitions(**columns)


def _speed_labels_of(part: Transitions) -> np.ndarray:
    return part.speed_labels if part.speed_labels is not None else _no_speed_labels(len(part))


def _no_speed_labels(n: int) -> np.ndarray:
    empty = pad_speed_labels(None)
    return np.broadcast_to(empty, (n, *empty.shape)).copy()


def with_speed_labels(data: Transitions) -> Transitions:
    """``data``'s labelled steps, then one labelled state more per counterfactual speed label:
    the same object-level state with the ego's speed replaced, labelled with the guide's action
    at that speed. Steps of pixel states, or without speed labels, come back as they are (a
    frame's speed is in its motion, not in a number to replace)."""
    labelled = data.select(data.is_labelled.astype(bool))
    if labelled.speed_labels is None or labelled.state.ndim != 3:
        return labelled
    rows, slots = np.nonzero(labelled.speed_labels[:, :, 0] >= 0)
    if not len(rows):
        return labelled
    extra = labelled.select(rows)
    speeds = labelled.speed_labels[rows, slots, 0]
    column = list(EGO_SCALES).index("speed")
    state = extra.state.copy()
    state[:, 0, column] = speeds / EGO_SCALES["speed"]
    actions = labelled.speed_labels[rows, slots, 1:].astype(np.float32)
    extra = replace(
        extra,
        state=state,
        next_state=state,
        guide_action=actions,
        speed_labels=_no_speed_labels(len(rows)),
    )
    return concatenate([labelled, extra])


def shaped_reward(transitions: Transitions, penalty: float) -> np.ndarray:
    """Eq. 16: ``r_t - r_penalty`` on the first step of each intervention, ``r_t`` elsewhere."""
    return transitions.reward - np.float32(penalty) * transitions.intervention_onsets()


def check_object_features(root: Path, features: dict) -> None:
    """A ``ValueError`` unless the dataset holds what the object-level state is made of."""
    fix = "record the demonstrations again for an object-level policy"
    if "observation.objects" not in features:
        raise ValueError(f"{root} has no observation.objects (an earlier pta-rlhg): {fix}")
    recorded = tuple(features["observation.state"].get("names") or ())
    if recorded != STATE_FIELDS:
        raise ValueError(
            f"{root} records the ego state {list(recorded)}, not {list(STATE_FIELDS)} (an earlier "
            f"pta-rlhg): {fix}"
        )


def load_transitions(
    root: Path,
    repo_id: str | None = None,
    observation: str = "frames",
    perception: PerceptionModel | None = None,
) -> Transitions:
    """Every step of a LeRobot dataset recorded by this project, as :class:`Transitions` whose
    states are of ``observation`` (frames or objects). With ``perception``, the object states'
    road users are that model's detections on the recorded frames (:func:`learned_views`), not
    the recorded object list."""
    if observation not in OBSERVATIONS:
        raise ValueError(f"observation must be one of {list(OBSERVATIONS)}, got {observation!r}")
    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/info.json)")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset  # seconds to import: on first use

    dataset = LeRobotDataset(repo_id or f"local/{root.name}", root=root)
    if "complementary_info.is_intervention" not in dataset.meta.features:
        raise ValueError(f"{root} was not recorded by pta-rlhg: no intervention flags")
    if observation == "objects":
        check_object_features(root, dataset.meta.features)
    table = dataset.hf_dataset.data
    episode = arrow_column(table, "episode_index").astype(np.int64)
    order = np.lexsort((arrow_column(table, "frame_index"), episode))
    episode = episode[order]

    def column(name: str) -> np.ndarray:
        return arrow_column(table, name, tuple(dataset.meta.features[name]["shape"]))[order]

    def optional(name: str) -> np.ndarray | None:
        """A column that datasets recorded before it existed lack (assemble's default then)."""
        return column(name) if name in dataset.meta.features else None

    if perception is not None and observation != "objects":
        raise ValueError("a perception model gives object states, not frames")
    if observation == "frames" or perception is not None:
        views = decode_images(dataset.hf_dataset.data.column("observation.image"))[order]
    if perception is not None:
        views = learned_views(views, column("observation.state"), episode, perception)
    elif observation == "objects":
        views = object_state(column("observation.objects"), column("observation.state"))
    return assemble(
        views,
        episode,
        observation,
        action=column("action"),
        reward=column("next.reward"),
        done=column("next.done"),
        is_intervention=column("complementary_info.is_intervention"),
        policy_action=column("complementary_info.policy_action"),
        guide_action=optional("complementary_info.guide_action"),
        is_labelled=optional("complementary_info.is_labelled"),
        speed_labels=optional("complementary_info.speed_labels"),
    )


STEP_COLUMNS = (
    "action",
    "reward",
    "done",
    "is_intervention",
    "policy_action",
    "guide_action",
    "is_labelled",
    "speed_labels",
)


def transitions_from_frames(
    frames: list[Frame],
    episode: int,
    observation: str = "frames",
    perception: PerceptionModel | None = None,
) -> Transitions:
    """One episode just driven, as :class:`Transitions` (the same path as a loaded dataset)."""
    columns = episode_columns(frames)
    if observation == "frames":
        views = columns["image"]
    elif perception is not None:
        episodes = np.full(len(frames), episode, np.int64)
        views = learned_views(columns["image"], columns["state"], episodes, perception)
    else:
        views = object_state(columns["objects"], columns["state"])
    return assemble(
        views,
        np.full(len(frames), episode, np.int64),
        observation,
        **{k: columns[k] for k in STEP_COLUMNS},
    )


def learned_views(
    images: np.ndarray, ego_state: np.ndarray, episode: np.ndarray, perception: PerceptionModel
) -> np.ndarray:
    """Object states whose road users ``perception`` detects on the recorded RGB ``images``
    (each stacked with its predecessor in the episode, as the policy state is), their
    velocities tracked over each episode: what ``pipeline.agent.PolicyAgent`` gives the actor
    while driving with the same model. The ego's row stays its odometry."""
    states = stacked_states(images, episode)
    speeds = np.asarray(ego_state, np.float32)[:, STATE_FIELDS.index("speed")]
    return object_state(detect_episodes(perception, states, speeds, episode), ego_state)


def stacked_states(images: np.ndarray, episode: np.ndarray) -> np.ndarray:
    """The pixel policy states of RGB ``images`` ordered by episode, then step: each frame
    stacked with its predecessor in the episode, the first frame repeated."""
    first = np.concatenate([[True], episode[1:] != episode[:-1]])
    index = np.arange(len(episode))
    return policy_state(images[np.where(first, index, index - 1)], images)


def assemble(
    views,
    episode,
    observation,
    action,
    reward,
    done,
    is_intervention,
    policy_action,
    guide_action=None,
    is_labelled=None,
    speed_labels=None,
) -> Transitions:
    """Transitions from per-step columns ordered by episode, then step. ``views``: the RGB
    frames (frames; stacked here with their predecessors) or the object states (objects).
    Without the guide's labels, it labelled the steps it drove (``action``, ``is_intervention``)."""
    last = np.concatenate([episode[1:] != episode[:-1], [True]])
    index = np.arange(len(episode))
    if observation == "frames":
        state = stacked_states(views, episode)
    else:
        state = np.asarray(views, np.float32)
    done = np.asarray(done).reshape(-1).astype(bool)
    n = len(index)
    return Transitions(
        state=state,
        next_state=state[np.where(last, index, index + 1)],
        action=np.asarray(action, np.float32).reshape(n, -1),
        reward=np.asarray(reward, np.float32).reshape(-1),
        done=done,
        bootstrap=~last | done,
        is_intervention=np.asarray(is_intervention).reshape(-1).astype(bool),
        policy_action=np.asarray(policy_action, np.float32).reshape(n, -1),
        guide_action=np.asarray(
            action if guide_action is None else guide_action, np.float32
        ).reshape(n, -1),
        is_labelled=np.asarray(is_intervention if is_labelled is None else is_labelled)
        .reshape(-1)
        .astype(bool),
        episode_index=np.asarray(episode, np.int64),
        speed_labels=None if speed_labels is None else np.asarray(speed_labels, np.float32),
    )


def arrow_column(table, name: str, shape: tuple[int, ...] = ()) -> np.ndarray:
    """A numeric column of a dataset's Arrow table as one array: ``(N,)`` for scalars (``shape``
    ``()`` or ``(1,)``), else ``(N, *shape)``. Read from Arrow's buffers directly: ``datasets``'
    numpy formatting converts row by row (18 s against a fraction of a second for the 100
    left-turn demonstrations' object rows)."""
    values = table.column(name).combine_chunks()
    rows = len(values)
    if isinstance(values, pa.ExtensionArray):
        values = values.storage
    while pa.types.is_list(values.type) or pa.types.is_fixed_size_list(values.type):
        values = values.flatten()
    flat = values.to_numpy(zero_copy_only=False)
    item = () if tuple(shape) in ((), (1,)) else tuple(shape)
    if flat.size != rows * int(np.prod(item)):
        raise ValueError(f"column {name} holds {flat.size} values, not {rows} x {item}")
    return flat.reshape(rows, *item)


def decode_images(column) -> np.ndarray:
    """The image column's PNG bytes -> (N, H, W, 3) uint8 RGB. OpenCV decodes about 8x faster
    than going through ``datasets``' PIL decoding."""
    images = []
    for chunk in column.chunks:
        for data in chunk.field("bytes").to_pylist():
            bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
            images.append(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB))
    return np.stack(images)


def split_episodes(
    transitions: Transitions, validation_fraction: float, seed: int
) -> tuple[Transitions, Transitions]:
    """Episode-level train/validation split (no episode on both sides); at least one each when
    there are two or more episodes."""
    episodes = np.unique(transitions.episode_index)
    rng = np.random.default_rng(seed)
    shuffled = rng.permutation(episodes)
    n_val = int(round(validation_fraction * len(episodes)))
    if len(episodes) >= 2:
        n_val = min(max(n_val, 1), len(episodes) - 1)
    else:
        n_val = 0
    val = np.isin(transitions.episode_index, shuffled[:n_val])
    return transitions.select(~val), transitions.select(val)


def episode_summaries(root: Path) -> list[dict]:
    """The dataset's per-episode outcome rows (``meta/pta_episodes.jsonl``), in write order."""
    path = Path(root) / "meta" / SUMMARIES
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def demonstrations(
    root: Path,
    observation: str = "frames",
    reward: RewardConfig | None = None,
    perception: PerceptionModel | None = None,
) -> Transitions:
    """The recorded demonstrations of a dataset: its episodes no fine-tuning run appended.
    With ``reward`` (the constants of the run they are replayed in), a ``ValueError`` unless
    ``reward`` gives them the rewards they hold (:func:`check_demonstration_rewards`); with
    ``perception``, object states from that model (:func:`load_transitions`)."""
    if reward is not None:
        check_demonstration_rewards(root, reward)
    data = load_transitions(root, observation=observation, perception=perception)
    online = [r["index"] for r in episode_summaries(root) if "run" in r]
    return data.select(~np.isin(data.episode_index, online))


def check_demonstration_rewards(root: Path, reward: RewardConfig) -> None:
    """A ``ValueError`` naming the constants that differ unless every demonstration of
    ``root`` was rewarded with ``reward``'s value of each constant its rewards hold
    (``scenarios.reward.constants_used``: the speed and comfort weights, and the constant of
    the outcome it ended in); an episode stored without its constants was rewarded with the
    default ``RewardConfig``. A mismatch is refused, not re-rewarded: a step's reward is the
    float32 of a float64 sum, and the speed and acceleration it rewards are those after the
    step, which the dataset keeps only as the next state's float32 and not at all after an
    episode's last step, so a re-rewarded step would differ from the environment's."""
    recorded, ours = _demonstration_constants(Path(root), reward)
    differing = {n: v for n, v in recorded.items() if v != {ours[n]}}
    if differing:
        was = ", ".join(f"{n}={'/'.join(map(str, sorted(v)))}" for n, v in differing.items())
        now = ", ".join(f"{n}={ours[n]}" for n in differing)
        flags = " ".join(f"--reward.{n}={ours[n]}" for n in differing)
        raise ValueError(
            f"{root}: its demonstrations were rewarded with {was}, this run with {now}: record "
            f"the demonstrations again with the same --reward ({flags}), or drop the option"
        )


def _demonstration_constants(root: Path, reward: RewardConfig) -> tuple[dict, dict]:
    """The values each constant the demonstrations' rewards hold was recorded with (name ->
    set), and ``reward``'s values of the same constants. An episode without a summary row, or
    whose row lacks an outcome flag, may have ended in any outcome: their constants count."""
    comfort = dataset_comfort(root)
    rows = {r["index"]: r for r in episode_summaries(root)}  # a replayed journal may repeat one
    recorded, ours = {}, {}
    for index in range(total_episodes(root)):
        row = rows.get(index)
        if row is not None and "run" in row:
            continue  # a fine-tuning run's episode, not a demonstration
        outcomes = TERMINALS if row is None else [t for t in TERMINALS if row.get(t, True)]
        for name, value in constants_used(recorded_reward(root, row), comfort, outcomes).items():
            recorded.setdefault(name, set()).add(value)
        ours.update(constants_used(reward, comfort, outcomes))
    return recorded, ours


def recorded_reward(root: Path, row: dict | None) -> RewardConfig:
    """The constants an episode was rewarded with, from its summary row; the default
    ``RewardConfig`` for a row written before episodes stored theirs (or no row at all)."""
    stored = (row or {}).get("reward_config") or {}
    unknown = sorted(set(stored) - {f.name for f in fields(RewardConfig)})
    if unknown:
        raise ValueError(
            f"{root}: episode {row['index']} was rewarded with constants this code does not know "
            f"({unknown}): load it with the version of pta-rlhg that recorded it"
        )
    return RewardConfig(**stored)


def dataset_comfort(root: Path) -> str:
    """The comfort quantity of the dataset's scenario (its ``COMFORT``), read from its task."""
    path = Path(root) / "meta" / "tasks.parquet"
    if not path.exists():
        raise FileNotFoundError(f"{root} is not a LeRobot dataset (no meta/tasks.parquet)")
    tasks = list(pq.read_table(path).to_pandas().index)
    scenarios = {cls.TASK: cls for cls in (OvertakeEnv, LeftTurnEnv)}
    if len(tasks) != 1 or tasks[0] not in scenarios:
        raise ValueError(f"{root} holds the tasks {tasks}, not one scenario's: record it again")
    return scenarios[tasks[0]].COMFORT
