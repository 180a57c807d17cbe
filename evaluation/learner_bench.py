"""Learner throughput of the PTA and CNN actors: BC samples/s and TD3 updates/s, in one run.

    python -m evaluation.learner_bench --repeats=5 --batch=128

A BC step is actor forward + backward + Adam on the MSE to a target action (Eq. 5-6). A TD3
update is one :meth:`TD3Learner.update` (both critics, the delayed actor step every second call,
soft target update) on a fixed random batch with some interventions (the object-level actor's,
with ``--objects_dataset``, a batch of a recorded dataset's steps: its cost depends on how many
road users are in view). Each timed run lasts about
``seconds``; runs are interleaved (PTA BC, PTA TD3, CNN BC, CNN TD3, then again) so that machine
noise hits all alike, and the table reports the median of ``repeats`` runs.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import draccus
import numpy as np
import torch
import torch.nn.functional as F

from pipeline.finetune import add_to_buffer
from pipeline.offline_data import load_transitions
from pipeline.protocol import policy_options
from pipeline.replay import ReplayBuffer
from policies.config import OBJECT_KINDS, PolicyConfig
from policies.cpu import keep_freed_memory
from policies.networks import Actor, make_actor, make_critic
from policies.td3 import TD3Config, TD3Learner


@dataclass
class LearnerBenchConfig:
    repeats: int = 5
    """Timed runs per measurement; the median is reported."""
    batch: int = 128
    """Minibatch size (Table I - 128)."""
    seconds: float = 2.5
    """Approximate length of one timed run."""
    keep_freed_memory: bool = True
    """Apply :func:`policies.cpu.keep_freed_memory` first, as the training programs do."""
    json: str | None = "outputs/bench/learner.json"
    """Where to write the results (None - print only)."""
    objects_dataset: str | None = None
    """A recorded dataset with object-level states, e.g. ``datasets/study-demo/left_turn-demos``.
    The objects row then times a batch of its steps, with as many road users in view as the
    scenes had, instead of random states with ``OBJECTS_PRESENT`` in every one."""


OBJECTS_TD3_TARGET = 100.0
"""TD3 updates/s the object-level learner must make at batch 128 on 2 threads on the left turn's
recorded scenes (``--objects_dataset``): at one update per step the paper's 500 left-turn
episodes of ~110 steps are 55,000 updates, about 9 minutes at this rate."""

OBJECTS_PRESENT = 11
"""Road users in view in the object-level bench states: the most seen in a left-turn
demonstration (50 cautious surrogate demonstrations; the median is 5)."""


def random_states(config: PolicyConfig, size: int, generator: torch.Generator) -> torch.Tensor:
    """Random uint8 frames, or object-level rows with ``OBJECTS_PRESENT`` road users."""
    if config.observation == "frames":
        shape = (size, *config.state_shape)
        return torch.randint(0, 256, shape, dtype=torch.uint8, generator=generator)
    rows = torch.rand(size, *config.state_shape, generator=generator) * 2 - 1
    rows[:, 1:, -1] = (torch.arange(config.road_users) < OBJECTS_PRESENT).float() * 2 - 1
    return rows


def random_batch(config: PolicyConfig, size: int, generator: torch.Generator) -> dict:
    """A replay batch of random states with random actions, rewards and 25% interventions."""
    return {
        "state": random_states(config, size, generator),
        "next_state": random_states(config, size, generator),
        "action": torch.rand(size, config.action_dim, generator=generator) * 2 - 1,
        "reward": torch.randn(size, generator=generator),
        "done": (torch.rand(size, generator=generator) < 0.05).float(),
        "is_intervention": (torch.rand(size, generator=generator) < 0.25).float(),
        "weight": torch.rand(size, generator=generator) + 0.5,
    }


def busy_cpu_seconds() -> float | None:
    """CPU seconds all processes have spent busy since boot (Linux), or None."""
    try:
        with open("/proc/stat") as stat:
            ticks = [int(field) for field in stat.readline().split()[1:]]
    except (OSError, ValueError):
        return None
    idle = ticks[3] + ticks[4]  # idle + iowait
    return (sum(ticks) - idle) / os.sysconf("SC_CLK_TCK")


@dataclass
class Run:
    calls_per_s: float
    page_faults_per_call: float
    other_cores: float | None
    """CPU cores other processes kept busy meanwhile - above ~0.05 the run was disturbed."""


def timed_run(step: Callable[[], object], seconds: float, warmup: int = 3) -> Run:
    """Calls of ``step`` per second over a run of about ``seconds``."""
    for _ in range(warmup):
        step()
    busy, mine = busy_cpu_seconds(), sum(os.times()[:2])
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    calls, start = 0, time.perf_counter()
    while (elapsed := time.perf_counter() - start) < seconds:
        step()
        calls += 1
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
    others = None
    if busy is not None:
        others = (busy_cpu_seconds() - busy - (sum(os.times()[:2]) - mine)) / elapsed
    return Run(calls / elapsed, faults / calls, others)


def bc_step(actor: Actor, batch: dict) -> Callable[[], None]:
    optimizer = torch.optim.Adam(actor.parameters(), lr=2e-4)

    def step() -> None:
        loss = F.mse_loss(actor(batch["state"]), batch["action"])
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def dataset_batch(data, config: PolicyConfig, size: int, seed: int = 0) -> dict:
    """A replay batch of ``size`` recorded steps (:class:`pipeline.offline_data.Transitions`),
    drawn as fine-tuning draws them: through the replay buffer it fills."""
    buffer = ReplayBuffer(
        len(data), state_shape=config.state_shape, state_dtype=np.float32, seed=seed
    )
    add_to_buffer(buffer, data, penalty=None)
    return {key: torch.from_numpy(value) for key, value in buffer.sample(size).items()}


def default_configs() -> dict[str, PolicyConfig]:
    """Both pixel actors on each scenario's frame (the left turn's is 160x90), and both
    object-level ones."""
    configs = {
        f"{kind} ({scenario})": PolicyConfig(
            kind=kind, scenario=scenario, **policy_options(kind, scenario)
        )
        for scenario in ("overtake", "left_turn")
        for kind in ("pta", "cnn")
    }
    for kind in OBJECT_KINDS:
        configs[kind] = PolicyConfig(
            kind=kind, scenario="left_turn", **policy_options(kind, "left_turn")
        )
    return configs


def bench_learner(
    repeats: int = 5,
    batch: int = 128,
    seconds: float = 2.5,
    configs: dict[str, PolicyConfig] | None = None,
    objects_data=None,
) -> list[dict]:
    """One row per actor kind: median BC samples/s and TD3 updates/s over ``repeats`` runs
    (the object-level actor's on a batch of ``objects_data``'s steps where given)."""
    configs = configs or default_configs()
    generator = torch.Generator().manual_seed(0)
    steps, present = {}, {}
    for name, config in configs.items():
        torch.manual_seed(0)
        if config.observation == "objects" and objects_data is not None:
            data = dataset_batch(objects_data, config, batch)
        else:
            data = random_batch(config, batch, generator)
        if config.observation == "objects":
            present[name] = float((data["state"][:, 1:, -1] >= 0).sum(1).float().mean())
        learner = TD3Learner(make_actor(config), make_critic(config), TD3Config(batch_size=batch))
        steps[name] = (bc_step(make_actor(config), data), lambda ln=learner, d=data: ln.update(d))
    runs: dict[str, dict[str, list[Run]]] = {name: {"bc": [], "td3": []} for name in configs}
    for _ in range(repeats):
        for name, (bc, td3) in steps.items():
            runs[name]["bc"].append(timed_run(bc, seconds))
            runs[name]["td3"].append(timed_run(td3, seconds))
    rows = []
    for name, config in configs.items():
        bc, td3 = runs[name]["bc"], runs[name]["td3"]
        others = [run.other_cores for run in bc + td3 if run.other_cores is not None]
        rows.append(
            {
                "actor": name,
                "tokens": config.tokens
                if config.observation == "frames"
                else round(1 + present[name], 1),
                "d_model": config.d_model,
                "bc_samples_per_s": batch * statistics.median(run.calls_per_s for run in bc),
                "td3_updates_per_s": statistics.median(run.calls_per_s for run in td3),
                "td3_page_faults_per_update": statistics.median(
                    run.page_faults_per_call for run in td3
                ),
                "other_cores_max": max(others) if others else None,
                "bc_samples_per_s_runs": [batch * run.calls_per_s for run in bc],
                "td3_updates_per_s_runs": [run.calls_per_s for run in td3],
                "batch": batch,
                "repeats": repeats,
                "threads": torch.get_num_threads(),
            }
        )
    return rows


def format_table(rows: list[dict]) -> str:
    lines = [
        "| actor | tokens x width | BC [samples/s] | TD3 [updates/s] | page faults/update |",
        "|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['actor']} | {row['tokens']:g} x {row['d_model']} | "
            f"{row['bc_samples_per_s']:.0f} | {row['td3_updates_per_s']:.1f} | "
            f"{row['td3_page_faults_per_update']:.0f} |"
        )
    return "\n".join(lines)


def main() -> None:
    config = draccus.parse(config_class=LearnerBenchConfig)
    if config.keep_freed_memory:
        keep_freed_memory()
    objects_data = None
    if config.objects_dataset:
        objects_data = load_transitions(config.objects_dataset, observation="objects")
    rows = bench_learner(config.repeats, config.batch, config.seconds, objects_data=objects_data)
    print(
        f"learner throughput, batch {config.batch}, {torch.get_num_threads()} threads, "
        f"keep_freed_memory={config.keep_freed_memory}, "
        f"median of {config.repeats} runs of ~{config.seconds:g} s"
    )
    print(format_table(rows))
    objects = next(row for row in rows if row["actor"] == "objects")
    verdict = "met" if objects["td3_updates_per_s"] >= OBJECTS_TD3_TARGET else "NOT met"
    scenes = "recorded scenes" if config.objects_dataset else "random scenes, not the target's"
    print(
        f"objects TD3: {objects['td3_updates_per_s']:.1f} updates/s on {scenes}, target >= "
        f"{OBJECTS_TD3_TARGET:g} at batch 128 on 2 threads: {verdict}"
    )
    disturbed = max((row["other_cores_max"] or 0.0) for row in rows)
    if disturbed > 0.05:
        print(f"\nwarning: other processes kept up to {disturbed:.2f} cores busy during a run")
    if config.json:
        path = Path(config.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(rows, indent=2) + "\n")


if __name__ == "__main__":
    main()
