"""The online stage: every method for a few real episodes, appending to the dataset; resume."""

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from safetensors.torch import load_file

from evaluation.intervention_probe import ProbeConfig, probe
from guides import SurrogateConfig
from pipeline.finetune import METHODS, FinetuneConfig, checked_config, finetune
from pipeline.offline_data import load_transitions
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.record import RecordConfig, record
from pipeline.refit import RefitConfig
from pipeline.writer import wait_for_writer
from policies.checkpoint import load_training_state
from policies.td3 import TD3Config

pytestmark = pytest.mark.slow  # real runs: make test-fast leaves this module out

SMALL = dict(learning_starts=32, random_steps=20, td3=TD3Config(batch_size=16))


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    base = tmp_path_factory.mktemp("finetune")
    demos = base / "demos"
    record(RecordConfig(scenario="overtake", episodes=2, dataset=str(demos), seed=3))
    inits = {}
    for policy in ("pta", "cnn"):
        out = base / f"{policy}-bc"
        pretrain(
            PretrainConfig(
                dataset=str(demos),
                policy=policy,
                out=str(out),
                steps=3,
                batch_size=8,
                log_every=1,
                eval_episodes=0,
            )
        )
        inits[policy] = str(out)
    return base, demos, inits


def rows(out):
    with (out / "episodes.csv").open() as f:
        return list(csv.DictReader(f))


def dataset_episodes(root):
    wait_for_writer(root)
    return LeRobotDataset(f"local/{root.name}", root=root).meta.total_episodes


@pytest.mark.parametrize("name", list(METHODS))
def test_three_real_episodes_per_method_append_to_the_dataset(setup, name, tmp_path):
    base, demos, inits = setup
    method = METHODS[name]
    dataset = tmp_path / "online"
    config = FinetuneConfig(
        method=name,
        init=inits[method.policy] if method.pretrained else None,
        dataset=str(dataset),
        demonstrations=str(demos),
        out=str(tmp_path / "run"),
        episodes=3,
        unguided_episodes=1,
        **SMALL,
    )
    result = finetune(config)
    assert dataset_episodes(dataset) == 3
    log = rows(tmp_path / "run")
    assert [int(r["episode"]) for r in log] == [0, 1, 2]
    assert int(log[-1]["updates"]) > 0, "the learner updated"
    assert log[-1]["guided"] == "False", "the last episodes run without guidance"
    for r in log:
        onsets = int(r["interventions"])
        assert onsets == 0 or method.guidance
        penalty = config.penalty if method.guidance else 0.0
        assert float(r["shaped_return"]) == pytest.approx(
            float(r["return"]) - penalty * onsets, abs=1e-4
        ), "Eq. 16: the penalty fires once per intervention, at its onset"
    assert result["guide"] == ("surrogate" if method.guidance else "none")
    summaries = [
        json.loads(line)
        for line in (dataset / "meta" / "pta_episodes.jsonl").read_text().splitlines()
    ]
    assert [s["method"] for s in summaries] == [name] * 3
    assert (tmp_path / "run" / "pretrained_model" / "model.safetensors").exists()


def test_resume_continues_the_episode_count_after_a_sigkill(setup, tmp_path):
    base, demos, inits = setup
    dataset, out = tmp_path / "online", tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "pipeline.finetune",
        "--method=td3",
        "--observation=frames",  # as the resume below (the recipe's actor reads objects)
        "--episodes=60",
        f"--dataset={dataset}",
        f"--out={out}",
        "--checkpoint_every=2",
        "--learning_starts=32",
        "--random_steps=20",
        "--td3.batch_size=16",
    ]
    process = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 180
    while time.time() < deadline:
        if (out / "episodes.csv").exists() and len(rows(out)) >= 5:
            break
        time.sleep(0.05)
    process.send_signal(signal.SIGKILL)
    process.wait()
    driven = len(rows(out))
    kept = dataset_episodes(dataset)
    assert kept >= driven - 1, "a SIGKILL loses at most the episode in flight"
    total = kept + 2
    finetune(
        FinetuneConfig(
            method="td3", dataset=str(dataset), out=str(out), episodes=total, resume=True, **SMALL
        )
    )
    episodes = [int(r["episode"]) for r in rows(out)]
    assert episodes == list(range(total))
    assert dataset_episodes(dataset) == total


def test_resume_rebuilds_the_row_of_an_episode_that_reached_only_the_dataset(setup, tmp_path):
    _, demos, inits = setup
    dataset, out = tmp_path / "online", tmp_path / "run"
    options = dict(
        init=inits["pta"],
        dataset=str(dataset),
        demonstrations=str(demos),
        out=str(out),
        unguided_episodes=0,
        **SMALL,
    )
    finetune(FinetuneConfig(episodes=3, **options))
    written = rows(out)
    # a kill during the last episode's updates: the dataset has it, episodes.csv does not
    lines = (out / "episodes.csv").read_text().splitlines()
    (out / "episodes.csv").write_text("\n".join(lines[:-1]) + "\n")
    finetune(FinetuneConfig(episodes=4, resume=True, **options))
    after = rows(out)
    assert [int(r["episode"]) for r in after] == [0, 1, 2, 3]
    rebuilt, original = after[2], written[2]
    for key in ("seed", "guided", "success", "collision", "steps", "interventions"):
        assert rebuilt[key] == original[key], key
    for key in ("return", "shaped_return", "distance"):
        assert float(rebuilt[key]) == pytest.approx(float(original[key]), abs=1e-4), key
    assert rebuilt["updates"] == ""  # the learner's columns of a rebuilt row are unknown
    moved = tmp_path / "moved"
    out.rename(moved)  # its episodes in the dataset are known by the old path
    with pytest.raises(ValueError, match="holds none of the episodes of the run") as error:
        finetune(FinetuneConfig(**{**options, "out": str(moved)}, episodes=5, resume=True))
    assert "\n" not in str(error.value)
    assert dataset_episodes(dataset) == 4, "nothing appended"


@pytest.mark.parametrize("name", ["pta-rlhg", "pa-rlhg"])
def test_a_pretrained_guided_method_without_its_demonstrations_says_what_to_give(
    setup, name, tmp_path
):
    _, _, inits = setup
    config = FinetuneConfig(
        method=name,
        init=inits[METHODS[name].policy],
        dataset=str(tmp_path / "fresh"),  # no demonstrations in it, none given
        out=str(tmp_path / "run"),
        episodes=2,
        **SMALL,
    )
    with pytest.raises(FileNotFoundError, match="--demonstrations=.*--human_replay=false"):
        finetune(config)
    assert not (tmp_path / "fresh").exists(), "nothing written"


def test_the_demonstrations_enter_the_replay_of_pretrained_guided_methods_only(setup, tmp_path):
    _, demos, inits = setup
    replayed = {}
    for name in ("pta-rlhg", "hug-rl"):
        method = METHODS[name]
        out = tmp_path / name
        finetune(
            FinetuneConfig(
                method=name,
                init=inits[method.policy] if method.pretrained else None,
                dataset=str(tmp_path / f"{name}-online"),
                demonstrations=str(demos),
                out=str(out),
                episodes=1,
                unguided_episodes=0,
                **{**SMALL, "learning_starts": 100},
            )
        )
        replayed[name] = json.loads((out / "config.json").read_text())["human_replay"]
        # updates start once the buffer holds 100 transitions: one episode (< 100 steps) alone
        # does not reach it, the two demonstrations (> 100 frames) with it do
        assert int(rows(out)[0]["steps"]) < 100
        assert (int(rows(out)[0]["updates"]) > 0) == replayed[name]
    assert replayed == {"pta-rlhg": True, "hug-rl": False}


def test_a_surrogate_labelling_every_step_labels_the_guided_episodes_in_the_dataset(
    setup, tmp_path
):
    _, demos, inits = setup
    dataset = tmp_path / "online"
    finetune(
        FinetuneConfig(
            init=inits["pta"],
            dataset=str(dataset),
            demonstrations=str(demos),
            out=str(tmp_path / "run"),
            episodes=2,
            unguided_episodes=1,
            surrogate=SurrogateConfig(label_every_step=True),
            **SMALL,
        )
    )
    wait_for_writer(dataset)
    data = load_transitions(dataset)
    guided, unguided = data.episode_index == 0, data.episode_index == 1
    assert data.is_labelled[guided].all() and not data.is_labelled[unguided].any()
    assert (data.guide_action[guided] != data.action[guided]).any(), "labels, not the actions"
    assert "labelling every step" in (dataset / "README.md").read_text()


def test_refits_come_evenly_over_the_guided_episodes_and_survive_a_kill_before_their_checkpoint(
    setup, tmp_path
):
    _, demos, inits = setup
    out = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "pipeline.finetune",
        f"--init={inits['pta']}",
        "--observation=frames",  # the pixel clone (the recipe's actor reads objects)
        f"--demonstrations={demos}",
        f"--dataset={tmp_path / 'online'}",
        f"--out={out}",
        "--episodes=4",
        "--unguided_episodes=1",
        "--refit.rounds=3",
        "--refit.steps=5",
        "--refit.final_steps=9",
        "--refit.final_scratch=true",
        "--learning_starts=32",
        "--td3.batch_size=16",
        "--device=cpu",
    ]
    env = {**os.environ, "PTA_RLHG_KILL_AT": "refitted:2"}  # the second refit, before its save
    killed = subprocess.run(
        command, env=env, capture_output=True, text=True, start_new_session=True, timeout=600
    )
    assert killed.returncode == -signal.SIGKILL, killed.stderr[-2000:]
    assert load_training_state(out / "pretrained_model")["refits"] == 1
    env.pop("PTA_RLHG_KILL_AT")
    resumed = subprocess.run(
        [*command, "--resume=true"], env=env, capture_output=True, text=True, timeout=600
    )
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    summary = json.loads((out / "run.json").read_text())
    assert summary["refits"] == 3 and summary["refit_every"] == 1, "one per guided episode"
    assert load_training_state(out / "pretrained_model")["refits"] == 3
    assert [int(r["episode"]) for r in rows(out)] == [0, 1, 2, 3]
    assert sorted(p.name for p in (out / "snapshots").iterdir()) == [
        f"episode-000{k}" for k in (1, 2, 3, 4)
    ], "refits every episode: a checkpoint at each"
    options = json.loads((out / "config.json").read_text())
    assert options["checkpoint_every"] == 1, "resolved: the refit spacing"
    assert options["observation"] == "frames", "the command line over the recipe"
    assert options["rear_vacancy"] == 0.3, "the overtaking recipe's traffic"
    assert options["refit"] == {"rounds": 3, "steps": 5, "final_steps": 9, "final_scratch": True}
    with pytest.raises(ValueError, match="needs a guide"):
        finetune(FinetuneConfig(method="td3", out=str(tmp_path / "x"), refit=RefitConfig(rounds=5)))


def test_checkpoints_come_every_25_episodes_or_at_each_refit_when_refits_come_more_often():
    def every(**options) -> int:
        return checked_config(FinetuneConfig(**options))[0].checkpoint_every

    assert every(episodes=150) == 25
    assert every(episodes=150, unguided_episodes=0, refit=RefitConfig(rounds=3)) == 25  # 50
    assert every(episodes=150, unguided_episodes=0, refit=RefitConfig(rounds=10)) == 15
    assert every(episodes=150, refit=RefitConfig(rounds=10)) == 12, "over the 120 guided ones"
    assert every(episodes=150, refit=RefitConfig(rounds=10), checkpoint_every=7) == 7
    with pytest.raises(ValueError, match="checkpoint_every"):
        every(checkpoint_every=0)


@pytest.mark.parametrize("method", ["pta-rlhg", "hug-rl"])
def test_a_refit_clones_the_demonstrations_only_for_a_pretrained_actor(setup, tmp_path, method):
    _, demos, inits = setup
    dataset = tmp_path / "online"
    summary = finetune(
        FinetuneConfig(
            method=method,
            init=inits["pta"] if METHODS[method].pretrained else None,
            dataset=str(dataset),
            demonstrations=str(demos),
            out=str(tmp_path / "run"),
            episodes=1,
            unguided_episodes=0,
            surrogate=SurrogateConfig(label_every_step=True),
            refit=RefitConfig(rounds=1, steps=2),
            **SMALL,
        )
    )
    wait_for_writer(dataset)
    labelled = int(load_transitions(dataset).is_labelled.sum())
    cloned = int(load_transitions(demos).is_labelled.sum()) if METHODS[method].pretrained else 0
    assert labelled > 0 and summary["refit_samples"] == labelled + cloned


def test_a_refit_before_any_takeover_of_a_from_scratch_run_is_skipped(setup, tmp_path):
    _, demos, _ = setup
    never = SurrogateConfig(
        danger_only=True, ttc_threshold=0.0, lateral_limit=1e9, heading_limit=1e9
    )
    out = tmp_path / "run"
    summary = finetune(
        FinetuneConfig(
            method="hug-rl",
            dataset=str(tmp_path / "online"),
            demonstrations=str(demos),
            out=str(out),
            episodes=2,
            unguided_episodes=0,
            surrogate=never,
            refit=RefitConfig(rounds=2, steps=2),
            **SMALL,
        )
    )
    assert [int(r["interventions"]) for r in rows(out)] == [0, 0], "the guide never took over"
    assert summary["refits"] == 2 and summary["refit_samples"] == 0
    assert load_training_state(out / "pretrained_model")["refits"] == 2


def test_updates_per_step_scales_the_gradient_updates_per_episode(setup, tmp_path):
    _, demos, inits = setup
    counts = {}
    for k in (1, 3, 0.25):
        out = tmp_path / f"utd{k}"
        finetune(
            FinetuneConfig(
                init=inits["pta"],
                dataset=str(tmp_path / f"utd{k}-online"),
                demonstrations=str(demos),
                out=str(out),
                episodes=1,
                unguided_episodes=0,
                updates_per_step=k,
                **SMALL,
            )
        )
        (row,) = rows(out)
        counts[k] = (int(row["steps"]), int(row["updates"]))
    assert counts[1][0] == counts[3][0], "same seed, same episode"
    assert counts[3][1] == 3 * counts[1][1] == 3 * counts[1][0]
    assert counts[0.25][1] == counts[1][0] // 4
    with pytest.raises(ValueError, match="updates_per_step"):
        finetune(FinetuneConfig(init=inits["pta"], out=str(tmp_path / "x"), updates_per_step=0))


def test_the_readme_example_leaves_the_demonstrations_unchanged(setup, tmp_path, monkeypatch):
    """make finetune ... DEMOS=<demos> without DATASET: the run writes a dataset of its own."""
    _, demos, inits = setup
    before = {p: p.read_bytes() for p in sorted(demos.rglob("*")) if p.is_file()}
    monkeypatch.chdir(tmp_path)
    result = finetune(
        FinetuneConfig(
            init=inits["pta"],
            demonstrations=str(demos),
            out=str(tmp_path / "run"),
            episodes=2,
            unguided_episodes=0,
            **SMALL,
        )
    )
    assert {p: p.read_bytes() for p in sorted(demos.rglob("*")) if p.is_file()} == before
    assert dataset_episodes(tmp_path / "datasets" / "overtake-pta-rlhg-s0") == 2
    # guided throughout: the final window is the run's last fifth (its last episode), not an
    # empty mean, and run.json reports that episode
    assert result["final_window"] == 1 and result["final_window_guided"]
    last = rows(tmp_path / "run")[-1]
    assert result["final_success_rate"] == float(last["success"] == "True")
    assert result["final_return_mean"] == pytest.approx(float(last["return"]))
    assert result == json.loads((tmp_path / "run" / "run.json").read_text())


def test_a_run_pointed_at_its_demonstrations_is_refused_unless_asked(setup, tmp_path):
    _, demos, inits = setup
    copy = tmp_path / "demos"
    shutil.copytree(demos, copy)
    options = dict(init=inits["pta"], dataset=str(copy), demonstrations=str(copy), episodes=1)
    with pytest.raises(ValueError, match="holds 2 demonstrations.*--append_to_demos=true"):
        finetune(FinetuneConfig(out=str(tmp_path / "refused"), **options, **SMALL))
    assert dataset_episodes(copy) == 2 and not (tmp_path / "refused").exists()
    finetune(FinetuneConfig(out=str(tmp_path / "asked"), append_to_demos=True, **options, **SMALL))
    assert dataset_episodes(copy) == 3


def test_each_checkpoint_keeps_its_actor_and_the_probe_draws_the_run(setup, tmp_path):
    _, demos, inits = setup
    out = tmp_path / "run"
    finetune(
        FinetuneConfig(
            method="pta-rlhg",
            init=inits["pta"],
            dataset=str(tmp_path / "online"),
            demonstrations=str(demos),
            out=str(out),
            episodes=3,
            unguided_episodes=1,
            checkpoint_every=1,
            actor_warmup=0,
            surrogate=SurrogateConfig(danger_only=True, label_every_step=True),
            **SMALL,
        )
    )
    kept = sorted(p.name for p in (out / "snapshots").iterdir())
    assert kept == ["episode-0001", "episode-0002", "episode-0003"]
    weights = {name: load_file(out / "snapshots" / name / "model.safetensors") for name in kept}
    final = load_file(out / "pretrained_model" / "model.safetensors")
    assert all(torch.equal(final[k], weights["episode-0003"][k]) for k in final)
    assert any(not torch.equal(weights["episode-0001"][k], final[k]) for k in final), (
        "the actor learned between the first and the last checkpoint"
    )
    assert not (out / "snapshots" / "episode-0003" / "training_state.pt").exists()

    curve = tmp_path / "curve.json"
    results = probe(ProbeConfig(run=str(out), episodes=1, out=str(curve)))
    assert [r["run_episode"] for r in results] == [0, 1, 2, 3]
    assert results[0]["checkpoint"] == inits["pta"]
    assert curve.with_suffix(".png").stat().st_size > 0
    rule = json.loads(curve.read_text())["surrogate"]
    assert rule["danger_only"] and not rule["label_every_step"], "the run's rule, no labels"
    probe(ProbeConfig(run=str(out), episodes=1, out=str(curve), run_rule=False))
    assert not json.loads(curve.read_text())["surrogate"]["danger_only"]
    assert not any("same_as" in r for r in results), "every checkpoint's actor differs"
    twice = probe(ProbeConfig(checkpoints=[inits["pta"], inits["pta"], str(out)], episodes=1))
    assert twice[1]["same_as"] == inits["pta"] and "same_as" not in twice[2]
    counts = ("interventions", "steps", "success")
    assert [twice[1][k] for k in counts] == [twice[0][k] for k in counts]


def test_unguided_episodes_interleave_and_the_rows_show_the_actor_steps_and_takeover_values(
    setup, tmp_path
):
    _, demos, inits = setup
    out = tmp_path / "interleaved"
    finetune(
        FinetuneConfig(
            init=inits["pta"],
            dataset=str(tmp_path / "interleaved-online"),
            demonstrations=str(demos),
            out=str(out),
            episodes=4,
            unguided_episodes=0,
            unguided_every=2,
            actor_warmup=0,
            **{**SMALL, "td3": TD3Config(batch_size=16, takeover_margin=1.0)},
        )
    )
    table = rows(out)
    assert [r["guided"] for r in table] == ["True", "False", "True", "False"]
    updates = [int(r["updates"]) for r in table]
    actor_steps = [int(r["actor_updates"]) for r in table]
    # every second TD3 update steps the actor (policy_delay 2), none held back by a warm-up
    assert sum(actor_steps) == updates[-1] // 2 > 0
    # the 3-step clone is taken over from; its takeovers are sampled and their values logged
    assert sum(int(r["interventions"]) for r in table) > 0
    logged = [r for r in table if r["q_guide"]]
    assert logged and all(r["q_agent"] for r in logged)
    with pytest.raises(ValueError, match="unguided_every"):
        checked_config(FinetuneConfig(unguided_every=-1))
