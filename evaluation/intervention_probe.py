"""How often the surrogate human takes over from each checkpoint, on the same unseen episodes.

    python -m evaluation.intervention_probe \
        --checkpoints='[outputs/study-demo/overtake/tebc,outputs/study-demo/overtake/pta-rlhg-s0]' \
        --episodes=40 --out=outputs/eval/intervention-probe.json

    python -m evaluation.intervention_probe --run=outputs/study-demo/overtake/pta-rlhg-s0 \
        --episodes=120 --out=outputs/eval/probe-curve.json

``--run`` probes a fine-tuning run over its course: the actor it started from (``--init``) and
the one kept at each checkpoint (``snapshots/episode-NNNN``), and draws the curve beside
``--out`` (``.png``). A checkpoint whose weights equal an earlier one's (a pretrained actor
before its warm-up ends) is not driven again: the episodes are fixed, so its counts are that
one's (``same_as``).

A fine-tuning run counts its interventions on a new episode each time (reset seed ``1000 * (seed
+ 1) + k``), so a window's mean mixes the policy's progress with how hard those episodes were.
The probe drives every checkpoint through one fixed set of episodes (unseen reset seeds of the
validation protocol, at training density, no blind spot) under the surrogate's rule, as
fine-tuning does but without learning and, by default, without the agent's exploration noise
(the policy as tested), and counts the interventions by reason. Surrogate only: the numbers are
a scripted stand-in's, not a person's.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import draccus
import gymnasium as gym
import matplotlib
import numpy as np
import torch
from tqdm import tqdm

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from guides import SurrogateConfig, SurrogateHuman
from pipeline.agent import PolicyAgent
from pipeline.cli import one_line_errors
from pipeline.perception import learned_perception
from pipeline.protocol import checkpoint_folder, evaluation_seeds
from pipeline.rollout import run_episode
from pipeline.run_folder import SNAPSHOTS
from policies.checkpoint import load_policy, weights_digest
from policies.device import resolve_device
from policies.perception import BUNDLED
from scenarios import ENV_IDS

PROBE_SEED = 90
"""Evaluation-seed block of the probe's episodes: the validation protocol's block 90 (reset
seeds 1,900,000 on), unseen in training, apart from the blocks of the tests (0-2) and from the
test protocol's seeds altogether."""


@dataclass
class ProbeConfig:
    checkpoints: list[str] = field(default_factory=list)
    """Run folders, checkpoint folders or Hub ids; all of one scenario."""
    run: str | None = None
    """A fine-tuning run folder whose initial actor and snapshots are probed, in episode order
    (instead of ``checkpoints``)."""
    episodes: int = 40
    """Episodes per checkpoint (the same reset seeds for each)."""
    exploration_noise: float = 0.0
    """Std of the agent's action noise (0 - the deterministic policy, as tested; fine-tuning
    drives with ``--td3.exploration_noise``, 0.1). The noise is the same at every checkpoint and,
    under a good clone, sets off most of the danger takeovers, hiding what the policy learnt."""
    density: float = 1.0
    """Traffic density (fine-tuning's)."""
    surrogate: SurrogateConfig = field(default_factory=SurrogateConfig)
    """The surrogate's intervention rule (fine-tuning's default); a run's own rule replaces it,
    see below."""
    run_rule: bool = True
    """Probing a run, take over by the run's own rule (the surrogate of its config.json, such as
    danger only) instead, so that the curve counts what the run's guide did; its labels are left
    out (a probe learns nothing)."""
    perception: str | None = None
    """exact or learned - where the agent's road users come from (``evaluate``'s option;
    default - the run's own, exact for checkpoints)."""
    perception_model: str | None = None
    """The perception checkpoint for ``learned`` (default - the run's ``perception/`` folder, or
    each checkpoint's bundled one)."""
    threads: int = 1
    """torch CPU threads."""
    device: str = "auto"
    """Where the actor runs - auto (CUDA when available), cpu or cuda."""
    out: str | None = None
    """JSON file for the results (default - print only)."""


def run_checkpoints(run: Path) -> list[tuple[int, str]]:
    """(episode, checkpoint) of a fine-tuning run: its initial actor at 0 if it had one, then
    each snapshot."""
    settings = run / "config.json"
    if not settings.exists():
        raise FileNotFoundError(f"{run} is not a fine-tuning run (no config.json)")
    init = json.loads(settings.read_text()).get("init")
    points = [(0, init)] if init else []
    for folder in sorted((run / SNAPSHOTS).glob("episode-[0-9][0-9][0-9][0-9]")):
        points.append((int(folder.name.split("-")[1]), str(folder)))
    if not points:
        raise FileNotFoundError(
            f"{run} has no snapshots to probe (runs keep them with --snapshots=true, the default)"
        )
    return points


def surrogate_rule(config: ProbeConfig) -> SurrogateConfig:
    """The rule the probe's surrogate takes over by (``run_rule``)."""
    settings = Path(config.run) / "config.json" if config.run else None
    if not (config.run_rule and settings and settings.exists()):
        return config.surrogate
    saved = json.loads(settings.read_text()).get("surrogate") or {}
    known = {f.name for f in fields(SurrogateConfig)}
    rule = SurrogateConfig(**{k: v for k, v in saved.items() if k in known})
    return replace(rule, label_every_step=False, speed_offsets=[])


def perception_mode(config: ProbeConfig) -> tuple[str, str | None]:
    """The perception the probe drives with and its model, a run's own by default (what it
    was fine-tuned with, its ``perception/`` folder)."""
    if not config.run:
        return config.perception or "exact", config.perception_model
    settings = json.loads((Path(config.run) / "config.json").read_text())
    mode = config.perception or settings.get("perception", "exact")
    kept = Path(config.run) / BUNDLED
    return mode, config.perception_model or (str(kept) if kept.exists() else None)


def probe(config: ProbeConfig) -> list[dict]:
    if config.run:
        points = run_checkpoints(Path(config.run))
    elif config.checkpoints:
        points = [(None, path) for path in config.checkpoints]
    else:
        raise ValueError("give --checkpoints='[path, ...]' or --run=<fine-tuning run folder>")
    torch.set_num_threads(config.threads)
    device = resolve_device(config.device)
    seeds = evaluation_seeds(PROBE_SEED, config.episodes, "validation")
    rule = surrogate_rule(config)
    mode, model = perception_mode(config)
    results = []
    probed: dict[str, dict] = {}
    for episode, path in points:
        actor = load_policy(checkpoint_folder(path), device=device).eval()
        scenario = actor.config.scenario
        digest = weights_digest(actor)
        if digest in probed:
            same = probed[digest]
            results.append(
                {**same, "checkpoint": str(path), "run_episode": episode,
                 "same_as": same["checkpoint"]}
            )  # fmt: skip
            continue
        perception = learned_perception(
            mode, model, scenario, actor.config.observation, policy=path
        )
        agent = PolicyAgent(
            actor,
            noise_std=config.exploration_noise,
            rng=np.random.default_rng(0),
            perception=perception,
        )
        # the surrogate reads the simulator: the camera is drawn only for a policy that reads it
        frames = not agent.reads_objects or perception is not None
        env = gym.make(ENV_IDS[scenario], density=config.density, frames=frames)
        guide = SurrogateHuman(scenario, rule)
        totals = {"interventions": 0, "intervened_steps": 0, "steps": 0, "success": 0}
        reasons: dict[str, int] = {}
        for k, seed in enumerate(tqdm(seeds, desc=f"probe {Path(path).name}")):
            _, summary = run_episode(env, guide, k, seed, agent=agent)
            totals["interventions"] += summary.interventions
            totals["intervened_steps"] += summary.intervened_steps
            totals["steps"] += summary.steps
            totals["success"] += int(summary.success)
            for reason, count in summary.reasons.items():
                reasons[reason] = reasons.get(reason, 0) + count
        env.close()
        results.append(
            {
                "checkpoint": str(path),
                "run_episode": episode,
                "scenario": scenario,
                "guide": "surrogate (a scripted stand-in, not a person)",
                "perception": mode,
                "episodes": config.episodes,
                "interventions_per_episode": totals["interventions"] / config.episodes,
                "intervened_fraction": totals["intervened_steps"] / max(totals["steps"], 1),
                "guided_success_rate": totals["success"] / config.episodes,
                "reasons": dict(sorted(reasons.items())),
                **totals,
            }
        )
        probed[digest] = results[-1]
    if config.out:
        out = Path(config.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "config": asdict(config),
            "surrogate": asdict(rule),
            "seeds": [seeds[0], seeds[-1]],
            "results": results,
        }
        out.write_text(json.dumps(payload, indent=2) + "\n")
        if config.run:
            plot_curve(results, out.with_suffix(".png"), config.run)
    return results


def plot_curve(results: list[dict], path: Path, title: str) -> None:
    """Interventions per probe episode against the run's episode (the paper's Fig. 7 axis)."""
    episodes = [r["run_episode"] for r in results]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot(episodes, [r["interventions_per_episode"] for r in results], marker="o")
    ax.set_xlabel("fine-tuning episode")
    ax.set_ylabel("takeovers per probe episode")
    ax.set_ylim(bottom=0)
    ax.set_title(f"{Path(title).name}: surrogate takeovers, {results[0]['episodes']} episodes")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=ProbeConfig)
    for r in probe(config):
        reasons = ", ".join(f"{k} {v}" for k, v in r["reasons"].items()) or "none"
        at = f"episode {r['run_episode']} " if r["run_episode"] is not None else ""
        print(
            f"{at}{r['checkpoint']}: {r['interventions_per_episode']:.2f} interventions per "
            f"episode ({reasons}), {r['intervened_fraction']:.0%} of steps guided, guided success "
            f"{r['guided_success_rate']:.0%} over {r['episodes']} episodes (guide: {r['guide']})"
        )


if __name__ == "__main__":
    main()
