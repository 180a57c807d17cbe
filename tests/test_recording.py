"""Recording guided episodes into LeRobot datasets, crash safety, and the MCAP log."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

import scenarios
from guides import SurrogateConfig, SurrogateHuman
from pipeline.dataset import DatasetError, episode_columns, features_for, total_episodes
from pipeline.mcap_log import McapLog, read_messages, summarize
from pipeline.offline_data import load_transitions
from pipeline.record import RecordConfig, record
from pipeline.rollout import run_episode
from pipeline.writer import EpisodeWriter, journal_dir, wait_for_writer

pytestmark = pytest.mark.slow  # real runs: make test-fast leaves this module out


def episodes_on_disk(info: Path) -> int:
    """total_episodes of an info.json that lerobot may be rewriting right now (not atomic)."""
    try:
        return json.loads(info.read_text())["total_episodes"]
    except (FileNotFoundError, json.JSONDecodeError, KeyError):
        return 0


def load(root: Path, **kwargs) -> LeRobotDataset:
    return LeRobotDataset(f"local/{root.name}", root=root, **kwargs)


def test_recorded_dataset_loads_with_every_feature_and_two_frame_stacks(tmp_path):
    root = tmp_path / "overtake-demos"
    result = record(RecordConfig(scenario="overtake", episodes=2, dataset=str(root)))
    dataset = load(root)
    assert dataset.meta.total_episodes == 2 and len(dataset) == result["frames"]
    item = dataset[5]
    assert item["observation.image"].shape == (3, 45, 80)
    for key, dtype in features_for("steering").items():
        assert key in item
        assert dataset.meta.features[key]["dtype"] == dtype["dtype"]
    assert item["complementary_info.is_intervention"].dtype.is_floating_point is False
    fps = dataset.meta.fps
    stacked = load(root, delta_timestamps={"observation.image": [-1 / fps, 0.0]})
    first = stacked[0]
    assert first["observation.image"].shape == (2, 3, 45, 80)
    assert first["observation.image_is_pad"].tolist() == [True, False]
    np.testing.assert_array_equal(first["observation.image"][0], first["observation.image"][1])
    later = stacked[4]
    np.testing.assert_array_equal(later["observation.image"][0], dataset[3]["observation.image"])
    card = (root / "README.md").read_text()
    assert "surrogate" in card and "episodes: 2" in card


def test_intervention_flags_and_policy_actions_round_trip_exactly(tmp_path):
    env = gym.make(scenarios.ENV_IDS["overtake"])
    guide = SurrogateHuman("overtake", SurrogateConfig(disagreement_steps=1))
    swerving = lambda obs: np.array([0.9], np.float32)  # noqa: E731 - an agent that drifts right
    frames, summary = run_episode(env, guide, 0, seed=4, agent=swerving)
    assert summary.interventions >= 1
    root = tmp_path / "guided"
    with EpisodeWriter(root, "local/guided", 5, features_for("steering"), env.unwrapped.TASK) as w:
        w.write(frames)
    dataset = load(root)
    flags = np.array(
        [dataset[i]["complementary_info.is_intervention"].item() for i in range(len(dataset))]
    )
    proposed = np.array(
        [dataset[i]["complementary_info.policy_action"].item() for i in range(len(dataset))]
    )
    executed = np.array([dataset[i]["action"].item() for i in range(len(dataset))])
    np.testing.assert_array_equal(flags, [f.is_intervention for f in frames])
    np.testing.assert_array_equal(proposed, np.float32(0.9))
    np.testing.assert_array_equal(executed, np.concatenate([f.action for f in frames]))
    assert flags.any() and not flags.all()


def test_the_guides_labels_round_trip_and_older_datasets_load_without_them(tmp_path):
    env = gym.make(scenarios.ENV_IDS["overtake"])
    guide = SurrogateHuman("overtake", SurrogateConfig(disagreement_steps=1, label_every_step=True))
    swerving = lambda obs: np.array([0.9], np.float32)  # noqa: E731 - an agent that drifts right
    frames, summary = run_episode(env, guide, 0, seed=4, agent=swerving)
    assert summary.interventions >= 1 and all(f.is_labelled for f in frames)
    left = [f for f in frames if not f.is_intervention]
    assert left and all(f.guide_action[0] != f.action[0] for f in left)  # the label, not 0.9
    driven = [f for f in frames if f.is_intervention]
    assert any(f.guide_action[0] != f.action[0] for f in driven), "labelled without the noise"
    task, features = env.unwrapped.TASK, features_for("steering")
    root = tmp_path / "labelled"
    with EpisodeWriter(root, "local/labelled", 5, features, task) as w:
        w.write(frames)
    data = load_transitions(root)
    np.testing.assert_array_equal(data.guide_action[:, 0], [f.guide_action[0] for f in frames])
    assert data.is_labelled.all() and not data.is_intervention.all()
    # A dataset recorded before the labels: the guide labelled the steps it drove.
    older = {k: v for k, v in features.items() if "guide_action" not in k and "labelled" not in k}
    dataset = LeRobotDataset.create("local/older", 5, features=older, root=tmp_path / "older",
                                    use_videos=False)  # fmt: skip
    for frame in frames:
        row = frame.as_lerobot(task)
        dataset.add_frame({k: v for k, v in row.items() if k in older or k == "task"})
    dataset.save_episode()
    dataset.finalize()
    old = load_transitions(tmp_path / "older")
    np.testing.assert_array_equal(old.is_labelled, old.is_intervention)
    np.testing.assert_array_equal(old.guide_action, old.action)
    np.testing.assert_array_equal(old.action, data.action)


def test_append_and_schema_mismatch(tmp_path):
    root = tmp_path / "demos"
    record(RecordConfig(scenario="overtake", episodes=1, dataset=str(root)))
    record(RecordConfig(scenario="overtake", episodes=1, dataset=str(root)))
    dataset = load(root)
    assert dataset.meta.total_episodes == 2
    assert sorted(set(int(e) for e in dataset.hf_dataset["episode_index"])) == [0, 1]
    before = sorted((p.relative_to(root), p.stat().st_size) for p in root.rglob("*") if p.is_file())
    with pytest.raises(DatasetError, match="action|scenario|observation.image"):
        record(RecordConfig(scenario="left_turn", episodes=1, dataset=str(root)))
    after = sorted((p.relative_to(root), p.stat().st_size) for p in root.rglob("*") if p.is_file())
    assert before == after, "a refused recording writes nothing"


def test_workers_record_the_same_dataset_and_log_as_one_process(tmp_path):
    """Episodes driven by two worker processes reach the dataset and the MCAP log in order and
    equal to the ones a single process drives (seeds, surrogate noise, every column)."""
    roots = {}
    for workers in (1, 2):
        roots[workers] = tmp_path / f"workers-{workers}"
        record(
            RecordConfig(
                scenario="left_turn", episodes=3, seed=7, duration=5.0, workers=workers,
                dataset=str(roots[workers]),
            )
        )  # fmt: skip
    one, two = (load(roots[w]).hf_dataset.with_format("numpy") for w in (1, 2))
    assert len(one) == len(two) > 0
    for key in ("action", "observation.state", "observation.objects", "episode_index"):
        np.testing.assert_array_equal(np.stack(one[key]), np.stack(two[key]), err_msg=key)
    assert not np.all(np.stack(one["action"]) == np.round(np.stack(one["action"]))), "no noise"
    logs = [list(read_messages(next((roots[w] / "logs").glob("*.mcap")))) for w in (1, 2)]
    assert [t for t, _ in logs[0]] == [t for t, _ in logs[1]]
    assert summarize(next((roots[2] / "logs").glob("*.mcap")))["episodes"] == 3
    with pytest.raises(ValueError, match="a person drives one episode at a time"):
        record(RecordConfig(guide="keyboard", workers=2, dataset=str(tmp_path / "refused")))


@pytest.mark.parametrize(
    ("signum", "workers"),
    [(signal.SIGKILL, 1), (signal.SIGTERM, 1), (signal.SIGINT, 1), (signal.SIGKILL, 2)],
)  # fmt: skip
def test_killed_mid_episode_keeps_every_finished_episode(tmp_path, signum, workers):
    root = tmp_path / "killed"
    command = [
        sys.executable,
        "-m",
        "pipeline.record",
        "--scenario=overtake",
        "--episodes=50",
        f"--dataset={root}",
        f"--workers={workers}",
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    info = root / "meta" / "info.json"
    deadline = time.time() + 120
    while time.time() < deadline:
        if episodes_on_disk(info) >= 2:
            break
        time.sleep(0.05)
    time.sleep(0.3)  # into the next episode
    process.send_signal(signum)
    process.wait()
    wait_for_writer(root)  # after a SIGKILL the orphaned writer process finishes the journal
    dataset = load(root)
    finished = dataset.meta.total_episodes
    assert finished >= 2
    lengths = [int(e["length"]) for e in dataset.meta.episodes]
    assert sum(lengths) == len(dataset)
    record(RecordConfig(scenario="overtake", episodes=1, dataset=str(root)))
    assert load(root).meta.total_episodes == finished + 1


def test_mcap_summary_matches_the_dataset(tmp_path):
    root = tmp_path / "logged"
    env = gym.make(scenarios.ENV_IDS["overtake"])
    guide = SurrogateHuman("overtake", SurrogateConfig(disagreement_steps=1))
    log = McapLog(tmp_path / "run.mcap", fps=5)
    writer = EpisodeWriter(root, "local/logged", 5, features_for("steering"), env.unwrapped.TASK)
    agent = lambda obs: np.array([0.9 if obs["state"][6] < 40 else 0.0], np.float32)  # noqa: E731
    for episode in range(2):
        frames, _ = run_episode(env, guide, episode, seed=10 + episode, agent=agent, log=log)
        writer.write(frames)
    log.close()
    writer.close()
    dataset = load(root)
    flags = np.array(dataset.hf_dataset["complementary_info.is_intervention"]).reshape(-1)
    episodes = np.array(dataset.hf_dataset["episode_index"]).reshape(-1)
    starts = 0
    for e in np.unique(episodes):
        f = flags[episodes == e].astype(int)
        starts += int(f[0]) + int(np.sum(np.diff(f) == 1))
    summary = summarize(tmp_path / "run.mcap")
    assert summary["episodes"] == 2
    assert summary["interventions"] == starts > 0


def test_a_write_cut_off_is_repaired_on_the_next_open(tmp_path):
    root = tmp_path / "cut"
    record(RecordConfig(scenario="overtake", episodes=2, dataset=str(root)))
    frames = len(load(root))
    orphan = root / "data" / "chunk-000" / "file-009.parquet"
    orphan.write_bytes(b"PAR1 half a file")  # what a killed writer leaves: no footer
    (root / "meta" / "info.json").write_text("{")  # and metadata cut mid-write
    episodes_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    episodes_file.write_bytes(b"PAR1" + bytes(100))  # lerobot rewrites this one in place
    record(RecordConfig(scenario="overtake", episodes=1, dataset=str(root)))
    dataset = load(root)
    assert dataset.meta.total_episodes == 3 and len(dataset) > frames
    assert not orphan.exists()


def test_both_processes_killed_the_journal_is_replayed_once(tmp_path):
    root = tmp_path / "group-killed"
    command = [sys.executable, "-m", "pipeline.record", "--episodes=50", f"--dataset={root}"]
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True
    )
    journal = journal_dir(root)
    deadline = time.time() + 120
    while time.time() < deadline and len(list(journal.glob("episode_*.npz"))) < 3:
        time.sleep(0.02)
    os.killpg(process.pid, signal.SIGKILL)  # recorder and writer process together
    process.wait()
    on_disk = total_episodes(root) if (root / "meta" / "info.json").exists() else 0
    journaled = {int(p.stem.split("_")[1]) for p in journal.glob("episode_*.npz")}
    assert journaled, "the kill came while episodes were waiting in the journal"
    expected = max(journaled | {on_disk - 1}) + 1
    record(RecordConfig(episodes=1, dataset=str(root)))
    dataset = load(root)
    assert dataset.meta.total_episodes == expected + 1
    assert sorted(set(int(e) for e in dataset.hf_dataset["episode_index"])) == list(
        range(expected + 1)
    )
    assert not journal.exists()


def test_a_journal_entry_already_in_the_dataset_is_not_written_twice(tmp_path):
    env = gym.make(scenarios.ENV_IDS["overtake"])
    guide = SurrogateHuman("overtake")
    root = tmp_path / "replayed"
    episodes = [run_episode(env, guide, k, seed=20 + k)[0] for k in range(2)]
    args = (root, "local/replayed", 5, features_for("steering"), env.unwrapped.TASK)
    with EpisodeWriter(*args) as writer:
        writer.write(episodes[0])
    journal = journal_dir(root)
    journal.mkdir()
    # a crash after the dataset was finalized, before episode 0 left the journal; episode 1 waits
    for index, frames in enumerate(episodes):
        with (journal / f"episode_{index:06d}.npz").open("wb") as f:
            np.savez(f, **episode_columns(frames), summary=np.array(json.dumps({"index": index})))
    with EpisodeWriter(*args) as writer:
        assert writer.next_episode == 2
    dataset = load(root)
    assert dataset.meta.total_episodes == 2
    assert len(dataset) == sum(len(e) for e in episodes)
    np.testing.assert_array_equal(
        np.array(dataset.hf_dataset["action"]).reshape(-1)[len(episodes[0]) :],
        np.concatenate([f.action for f in episodes[1]]),
    )


@pytest.mark.parametrize("cut", ["before_finalize", "inside_finalize"])
def test_a_first_write_killed_before_finalize_is_replayed_from_the_journal(tmp_path, cut):
    env = gym.make(scenarios.ENV_IDS["overtake"])
    frames = run_episode(env, SurrogateHuman("overtake"), 0, seed=30)[0]
    root = tmp_path / "first-killed"
    features = features_for("steering")
    # what a kill inside the very first append leaves: lerobot's create() has written
    # meta/info.json, no episode was finalized; the episode itself waits in the journal
    partial = LeRobotDataset.create("local/first-killed", 5, features, root=root, use_videos=False)
    partial.add_frame(frames[0].as_lerobot(env.unwrapped.TASK))
    del partial
    assert (root / "meta" / "info.json").exists()
    if cut == "inside_finalize":  # the episodes file half-written, as a SIGKILL there leaves it
        episodes_file = root / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
        episodes_file.parent.mkdir(parents=True)
        episodes_file.write_bytes(b"PAR1" + bytes(100))
    journal = journal_dir(root)
    journal.mkdir()
    with (journal / "episode_000000.npz").open("wb") as f:
        np.savez(f, **episode_columns(frames), summary=np.array(json.dumps({"index": 0})))
    args = (root, "local/first-killed", 5, features, env.unwrapped.TASK)
    with EpisodeWriter(*args) as writer:
        assert writer.next_episode == 1
    dataset = load(root)
    assert dataset.meta.total_episodes == 1 and len(dataset) == len(frames)


def test_the_card_names_a_surrogate_that_takes_over_only_in_danger():
    from pipeline.session import _guide_line

    settings = {"danger_only": True, "label_every_step": True}
    line = _guide_line({"surrogate": True, "guide": "surrogate", "guide_settings": settings})
    assert line == (
        "surrogate (scripted stand-in, not a person, labelling every step, "
        "taking over only in danger)"
    )
