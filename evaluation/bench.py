"""``make bench``: simulator throughput of each scenario against raw highway-env, in one run.

Each scenario is timed beside the highway-env environment it is built on, configured with the
same simulation and policy frequencies, the same camera size and about the same traffic, driven by
the same zero action. Steps and resets are timed apart (a reset pre-simulates traffic). Runs are
interleaved (ours, raw, ours, raw, ...) so that machine noise hits both alike; the table reports
the median of ``--repeats`` runs and the overhead ``raw / ours - 1``.
"""

from __future__ import annotations

import json
import statistics
import time
from dataclasses import dataclass, field
from pathlib import Path

import draccus
import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0 and intersection-v0)
import numpy as np

import scenarios
from scenarios.left_turn import LeftTurnEnv
from scenarios.overtake import OvertakeEnv
from scenarios.state import GRAY_WEIGHTS


@dataclass
class BenchConfig:
    steps: int = 300
    """Environment steps per timed run."""
    repeats: int = 5
    """Timed runs per environment; the median is reported."""
    seed: int = 0
    """Reset seed of the first episode of each run."""
    json: str | None = "outputs/bench/simulator.json"
    """Where to write the results (None - print only)."""
    parts: list[str] = field(default_factory=lambda: list(PARTS))
    """Which benchmarks to run (default - all of ``PARTS``)."""


PARTS = ("simulator", "recording", "bc_data", "learner", "camera", "perception", "workers")
"""simulator, recording (overtaking, one process), bc_data, learner, camera (the test
protocol's step with and without the camera drawn), perception (the learned detector's frames/s,
batched and one at a time), workers (left-turn recording, 1 and 2 processes)."""
PERCEPTION_TARGET = 2000.0
"""Frames/s the perception model must reach batched on two threads (issue 47's target)."""


def camera_observation(camera) -> dict:
    """highway-env's own image observation at the scenario camera's size and scale."""
    return {
        "type": "GrayscaleObservation",
        "observation_shape": (camera.width, camera.height),
        "stack_size": 1,
        "weights": list(GRAY_WEIGHTS),
        "scaling": camera.scaling,
    }


def raw_overtake() -> gym.Env:
    """highway-v0 at the Overtake settings: 3 lanes, 8 vehicles, 15/5 Hz, 80x45 camera."""
    camera = OvertakeEnv.camera
    return gym.make(
        "highway-v0",
        config={
            "lanes_count": 3,
            "vehicles_count": 8,
            "simulation_frequency": 15,
            "policy_frequency": 5,
            "duration": 15,
            "action": {"type": "ContinuousAction", "longitudinal": False, "lateral": True},
            "observation": camera_observation(camera),
        },
    )


def raw_left_turn() -> gym.Env:
    """intersection-v0 at the LeftTurn settings: 15/5 Hz, connected-lane IDM, 80x45 camera."""
    camera = LeftTurnEnv.camera
    traffic = LeftTurnEnv.traffic
    return gym.make(
        "intersection-v0",
        config={
            "simulation_frequency": 15,
            "policy_frequency": 5,
            "duration": 35,
            "neighbour_vehicles_connected_lanes": True,
            "initial_vehicle_count": traffic.initial_vehicles,
            "spawn_probability": traffic.spawn_rate / 5,
            "action": {"type": "ContinuousAction", "longitudinal": True, "lateral": False},
            "observation": camera_observation(camera),
        },
    )


def steps_per_second(env: gym.Env, steps: int, seed: int) -> float:
    """Step throughput, timing ``env.step`` only (resets are timed by ``resets_per_second``)."""
    action = np.zeros(env.action_space.shape, dtype=np.float32)
    env.reset(seed=seed)
    episode, elapsed = 0, 0.0
    for _ in range(steps):
        start = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(action)
        elapsed += time.perf_counter() - start
        if terminated or truncated:
            episode += 1
            env.reset(seed=seed + episode)
    return steps / elapsed


def resets_per_second(env: gym.Env, resets: int, seed: int) -> float:
    start = time.perf_counter()
    for k in range(resets):
        env.reset(seed=seed + k)
    return resets / (time.perf_counter() - start)


def bench_simulators(config: BenchConfig) -> list[dict]:
    pairs = {
        "overtake": (lambda: gym.make(scenarios.ENV_IDS["overtake"]), raw_overtake),
        "left_turn": (lambda: gym.make(scenarios.ENV_IDS["left_turn"]), raw_left_turn),
    }
    rows = []
    for name, (make_ours, make_raw) in pairs.items():
        ours_env, raw_env = make_ours(), make_raw()
        steps_per_second(ours_env, 20, config.seed)  # warm-up: pygame surfaces, imports
        steps_per_second(raw_env, 20, config.seed)
        ours, raw, ours_resets, raw_resets = [], [], [], []
        for repeat in range(config.repeats):
            seed = config.seed + 100 * repeat
            ours.append(steps_per_second(ours_env, config.steps, seed))
            raw.append(steps_per_second(raw_env, config.steps, seed))
            ours_resets.append(resets_per_second(ours_env, 10, seed))
            raw_resets.append(resets_per_second(raw_env, 10, seed))
        ours_env.close()
        raw_env.close()
        rows.append(
            {
                "scenario": name,
                "ours_steps_per_s": statistics.median(ours),
                "raw_highway_env_steps_per_s": statistics.median(raw),
                "overhead": statistics.median(raw) / statistics.median(ours) - 1.0,
                "ours_resets_per_s": statistics.median(ours_resets),
                "raw_highway_env_resets_per_s": statistics.median(raw_resets),
                "repeats": config.repeats,
                "steps": config.steps,
            }
        )
    return rows


def bench_recording(config: BenchConfig, episodes: int = 20) -> dict:
    """Frames/s of surrogate-guided overtaking, bare and while writing the LeRobot dataset + MCAP
    log, interleaved; "recording" counts until the last episode is in the dataset (the writer
    process drained), "while driving" until the last episode was handed to the writer."""
    import tempfile

    from guides import SurrogateHuman
    from pipeline.dataset import features_for
    from pipeline.mcap_log import McapLog
    from pipeline.rollout import run_episode
    from pipeline.writer import EpisodeWriter

    env = gym.make(scenarios.ENV_IDS["overtake"])
    bare, driving, recording = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(config.repeats):
            seeds = [config.seed + 100 * repeat + k for k in range(episodes)]
            guide = SurrogateHuman("overtake")
            start, frames = time.perf_counter(), 0
            for k, seed in enumerate(seeds):
                frames += len(run_episode(env, guide, k, seed)[0])
            bare.append(frames / (time.perf_counter() - start))
            root = Path(tmp) / f"run{repeat}"
            guide = SurrogateHuman("overtake")
            start, frames = time.perf_counter(), 0
            log = McapLog(Path(tmp) / f"run{repeat}.mcap", 5)
            writer = EpisodeWriter(root, "local/bench", 5, features_for("steering"), "bench")
            for k, seed in enumerate(seeds):
                recorded, _ = run_episode(env, guide, k, seed, log=log)
                writer.write(recorded)
                frames += len(recorded)
            log.close()
            driving.append(frames / (time.perf_counter() - start))
            writer.close()
            recording.append(frames / (time.perf_counter() - start))
    return {
        "bare_frames_per_s": statistics.median(bare),
        "driving_frames_per_s": statistics.median(driving),
        "recording_frames_per_s": statistics.median(recording),
        "slowdown": 1.0 - statistics.median(recording) / statistics.median(bare),
        "slowdown_while_driving": 1.0 - statistics.median(driving) / statistics.median(bare),
        "episodes": episodes,
        "repeats": config.repeats,
    }


def bench_bc_data(config: BenchConfig, episodes: int = 4) -> dict:
    """Frames/s of the two ways to get 2-frame policy states out of a LeRobot dataset: lerobot's
    ``delta_timestamps`` per item (then grayscale), or decoding it once into memory
    (``pipeline.offline_data.load_transitions``), on a freshly recorded dataset."""
    import tempfile

    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from pipeline.offline_data import load_transitions
    from pipeline.record import RecordConfig, record
    from scenarios.state import policy_state

    per_item, preload = [], []
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "bench-demos"
        record(RecordConfig(scenario="overtake", episodes=episodes, dataset=str(root)))
        for _ in range(config.repeats):
            dataset = LeRobotDataset(
                "local/bench-demos", root=root, delta_timestamps={"observation.image": [-0.2, 0.0]}
            )
            start = time.perf_counter()
            for i in range(len(dataset)):
                frames = (dataset[i]["observation.image"] * 255).round().byte()
                policy_state(*frames.permute(0, 2, 3, 1).numpy())
            per_item.append(len(dataset) / (time.perf_counter() - start))
            start = time.perf_counter()
            n = len(load_transitions(root))
            preload.append(n / (time.perf_counter() - start))
    return {
        "delta_timestamps_frames_per_s": statistics.median(per_item),
        "preload_frames_per_s": statistics.median(preload),
        "frames": n,
        "repeats": config.repeats,
    }


def bench_camera(config: BenchConfig) -> list[dict]:
    """Steps/s of each scenario under the test protocol's blind spot (``road_users``), the camera
    drawn (a policy on frames) and not drawn (``frames=False``: a policy on objects), runs
    interleaved; the median of ``repeats``."""
    rows = []
    for name, env_id in scenarios.ENV_IDS.items():
        drawn = gym.make(env_id, blind_spot="road_users")
        undrawn = gym.make(env_id, blind_spot="road_users", frames=False)
        with_camera, without = [], []
        for repeat in range(config.repeats):
            seed = config.seed + 100 * repeat
            with_camera.append(steps_per_second(drawn, config.steps, seed))
            without.append(steps_per_second(undrawn, config.steps, seed))
        rows.append(
            {
                "scenario": name,
                "camera_steps_per_s": statistics.median(with_camera),
                "no_camera_steps_per_s": statistics.median(without),
            }
        )
    return rows


def bench_perception(config: BenchConfig, batch: int = 256) -> list[dict]:
    """Per scenario, the learned detector (``pipeline.perception``'s model for its camera; the
    speed does not depend on the weights): frames/s on batches of ``batch`` frame pairs on two
    threads, and milliseconds per single pair (a policy's step) on one thread; the median of
    ``repeats``."""
    import torch

    from pipeline.perception import perception_config
    from policies.perception import PerceptionModel

    rows, threads = [], torch.get_num_threads()
    for name in scenarios.ENV_IDS:
        model = PerceptionModel(perception_config(name)).eval()
        c = model.config
        frames = torch.randint(0, 256, (batch, 2, c.height, c.width), dtype=torch.uint8)
        speed = torch.rand(batch) * 10
        batched, single = [], []
        for _ in range(config.repeats):
            torch.set_num_threads(2)
            model.detect(frames, speed)
            start = time.perf_counter()
            model.detect(frames, speed)
            batched.append(batch / (time.perf_counter() - start))
            torch.set_num_threads(1)
            start = time.perf_counter()
            for k in range(50):
                model.detect(frames[k : k + 1], speed[k : k + 1])
            single.append((time.perf_counter() - start) / 50 * 1e3)
        torch.set_num_threads(threads)
        rows.append(
            {
                "scenario": name,
                "batched_frames_per_s": statistics.median(batched),
                "single_ms": statistics.median(single),
            }
        )
    return rows


def bench_workers(config: BenchConfig, episodes: int = 10) -> list[dict]:
    """Wall seconds to record ``episodes`` left-turn demonstrations with the surrogate, until
    the dataset is closed, with one and two driving processes (``pipeline.record --workers``)."""
    import tempfile

    from pipeline.record import RecordConfig, record

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            start = time.perf_counter()
            record(
                RecordConfig(
                    scenario="left_turn",
                    episodes=episodes,
                    seed=config.seed,
                    workers=workers,
                    dataset=str(Path(tmp) / f"workers-{workers}"),
                )
            )
            rows.append(
                {"workers": workers, "episodes": episodes, "seconds": time.perf_counter() - start}
            )
    return rows


def main() -> None:
    config = draccus.parse(config_class=BenchConfig)
    unknown = set(config.parts) - set(PARTS)
    if unknown:
        raise SystemExit(f"unknown --parts {sorted(unknown)}; choose from {list(PARTS)}")
    results = {}
    if "simulator" in config.parts:
        results["simulator"] = _print_simulators(config, bench_simulators(config))
    if "recording" in config.parts:
        results["recording"] = _print_recording(config, bench_recording(config))
    if "bc_data" in config.parts:
        results["bc_data"] = _print_bc_data(bench_bc_data(config))
    if "learner" in config.parts:
        from evaluation.learner_bench import bench_learner, format_table
        from policies.cpu import keep_freed_memory

        keep_freed_memory()
        results["learner"] = bench_learner(config.repeats)
        print(f"\nlearner, batch 128, median of {config.repeats} runs")
        print(format_table(results["learner"]))
    if "camera" in config.parts:
        results["camera"] = bench_camera(config)
        print(f"\ntest protocol's step (blind spot road_users), median of {config.repeats}")
        print("| scenario | camera drawn [steps/s] | frames=False [steps/s] |\n|---|---|---|")
        for row in results["camera"]:
            print(
                f"| {row['scenario']} | {row['camera_steps_per_s']:.1f} | "
                f"{row['no_camera_steps_per_s']:.1f} |"
            )
    if "perception" in config.parts:
        results["perception"] = bench_perception(config)
        print(f"\nlearned perception, median of {config.repeats}")
        print(
            "| scenario | batch 256, 2 threads [frames/s] | one pair, 1 thread [ms] |\n"
            "|---|---|---|"
        )
        for row in results["perception"]:
            print(
                f"| {row['scenario']} | {row['batched_frames_per_s']:.0f} | "
                f"{row['single_ms']:.2f} |"
            )
        slowest = min(row["batched_frames_per_s"] for row in results["perception"])
        verdict = "met" if slowest >= PERCEPTION_TARGET else "NOT met"
        print(
            f"perception: {slowest:.0f} frames/s at worst, "
            f"target >= {PERCEPTION_TARGET:.0f}: {verdict}"
        )
    if "workers" in config.parts:
        results["workers"] = bench_workers(config)
        print("\nleft-turn recording, surrogate, until the dataset is closed")
        for row in results["workers"]:
            print(
                f"  {row['workers']} worker(s): {row['episodes']} episodes in "
                f"{row['seconds']:.1f} s"
            )
    if config.json:
        path = Path(config.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(results, indent=2, default=str) + "\n")


def _print_simulators(config: BenchConfig, rows: list[dict]) -> list[dict]:
    print(f"simulator throughput, zero action, median of {config.repeats} x {config.steps} steps")
    print(
        "| scenario | ours [steps/s] | raw highway-env [steps/s] | overhead | resets/s ours / raw |"
    )
    print("|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['scenario']} | {row['ours_steps_per_s']:.1f} | "
            f"{row['raw_highway_env_steps_per_s']:.1f} | {row['overhead']:+.1%} | "
            f"{row['ours_resets_per_s']:.1f} / {row['raw_highway_env_resets_per_s']:.1f} |"
        )
    return rows


def _print_recording(config: BenchConfig, recording: dict) -> dict:
    print(
        f"\nrecording (overtake, surrogate guide, median of {config.repeats} x "
        f"{recording['episodes']} episodes): {recording['bare_frames_per_s']:.1f} frames/s bare, "
        f"{recording['recording_frames_per_s']:.1f} frames/s recording into a LeRobot dataset + "
        f"MCAP log, last episode on disk ({recording['slowdown']:.1%} slower); "
        f"{recording['driving_frames_per_s']:.1f} frames/s while driving "
        f"({recording['slowdown_while_driving']:.1%} slower)"
    )
    return recording


def _print_bc_data(bc_data: dict) -> dict:
    print(
        f"\nBC data path ({bc_data['frames']} frames, median of {bc_data['repeats']}): "
        f"{bc_data['delta_timestamps_frames_per_s']:.0f} frames/s through lerobot's "
        f"delta_timestamps, {bc_data['preload_frames_per_s']:.0f} frames/s decoded once "
        "into memory (pipeline.offline_data)"
    )
    return bc_data


if __name__ == "__main__":
    main()
