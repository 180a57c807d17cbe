"""The perception model through the stages: behaviour cloning on its rows, fine-tuning that
drives and replays with them, checkpoints that carry it, the probe and the study that use it."""

import json

import gymnasium as gym
import numpy as np
import pytest

from evaluation.evaluate import EvaluateConfig, evaluate
from evaluation.intervention_probe import ProbeConfig, probe
from evaluation.report import discover, display_name
from evaluation.study import PROFILES, plan
from pipeline.agent import PolicyAgent
from pipeline.finetune import FinetuneConfig, finetune
from pipeline.offline_data import load_transitions
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.protocol import policy_options
from pipeline.record import RecordConfig, record
from pipeline.rollout import run_episode
from policies.config import PolicyConfig
from policies.perception import load_perception
from policies.td3 import TD3Config
from scenarios import ENV_IDS


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("data") / "overtake-demos"
    record(RecordConfig(scenario="overtake", episodes=2, dataset=str(root), seed=7))
    return root


def test_learned_dataset_states_are_what_the_agent_sees_driving(
    demos, overtake_perception, replay_actor
):
    """The demonstrations' object states under a perception model are the states an agent
    driving with it is shown when it replays their actions in the simulator: behaviour cloning
    and the replay train on the rows the actor reads (from the frames, not the object list)."""
    model = load_perception(overtake_perception[0])
    learned = load_transitions(demos, observation="objects", perception=model)
    exact = load_transitions(demos, observation="objects")
    episode = learned.select(learned.episode_index == 0)
    config = PolicyConfig(
        scenario="overtake", kind="objects", **policy_options("objects", "overtake")
    )
    actor = replay_actor(episode.action, config)
    env = gym.make(ENV_IDS["overtake"])
    _, summary = run_episode(env, None, 0, seed=7, agent=PolicyAgent(actor, perception=model))
    env.close()
    assert summary.steps == len(episode)
    np.testing.assert_allclose(np.stack(actor.states), episode.state, atol=1e-4)
    assert learned.state.shape == exact.state.shape
    np.testing.assert_array_equal(learned.state[:, 0], exact.state[:, 0])  # the ego's odometry
    assert not np.allclose(learned.state[:, 1:], exact.state[:, 1:], atol=1e-3)


@pytest.mark.slow
def test_cloning_fine_tuning_and_the_probe_carry_the_perception_model(
    demos, overtake_perception, tmp_path
):
    """BC on the detector's rows bundles its model; evaluate, a fine-tuning run from that clone
    and the probe of that run all find it there with nothing more than --perception=learned."""
    model_folder = overtake_perception[0]
    bc = tmp_path / "tebc"
    pretrain(
        PretrainConfig(
            dataset=str(demos),
            policy="tebc",
            out=str(bc),
            steps=20,
            batch_size=16,
            log_every=10,
            eval_episodes=0,
            threads=1,
            perception="learned",
            perception_model=str(model_folder),
        )
    )
    bundled = bc / "pretrained_model" / "perception"
    assert (bundled / "model.safetensors").read_bytes() == (
        model_folder / "model.safetensors"
    ).read_bytes()
    tested = evaluate(
        EvaluateConfig(
            checkpoint=str(bc),
            episodes=2,
            seeds=1,
            out=str(tmp_path / "eval"),
            perception="learned",
        )
    )
    assert tested["protocol"]["perception_model"] == str(bundled)
    assert tested["perception_digest"] is not None

    run = tmp_path / "run"
    finetune(
        FinetuneConfig(
            scenario="overtake",
            method="pta-rlhg",
            observation="objects",
            init=str(bc),
            demonstrations=str(demos),
            dataset=str(tmp_path / "run-data"),
            out=str(run),
            episodes=2,
            unguided_episodes=1,
            learning_starts=32,
            actor_warmup=0,
            td3=TD3Config(batch_size=16),
            threads=1,
            perception="learned",
        )
    )
    settings = json.loads((run / "config.json").read_text())
    assert settings["perception"] == "learned"
    assert settings["perception_model"] == str(bundled)
    assert (run / "pretrained_model" / "perception" / "config.json").exists()
    curve = probe(ProbeConfig(run=str(run), episodes=1, out=str(tmp_path / "probe.json")))
    assert {point["perception"] for point in curve} == {"learned"}
    rows = {run.folder.name: run.method for run in discover(tmp_path)}
    assert rows["run"] == "pta-rlhg-camera" and rows["tebc"] == "tebc-camera", rows
    assert display_name(rows["run"]) == "PTA-RLHG (trained from the camera)"
    with pytest.raises(ValueError, match="no policy gives one"):
        finetune(
            FinetuneConfig(
                scenario="overtake",
                method="td3",
                observation="objects",
                out=str(tmp_path / "td3"),
                episodes=1,
                perception="learned",
            )
        )


def test_the_demo_plans_the_perception_stage_and_tests_under_both(tmp_path):
    trials = {t.name: t for t in plan(PROFILES["demo"], tmp_path / "runs", tmp_path / "data")}
    stage = trials["overtake/perception"]
    assert "pipeline.perception" in stage.command
    model = f"--perception_model={tmp_path / 'runs' / 'overtake' / 'perception'}"
    for name in ("overtake/tebc", "overtake/pta-rlhg-s0"):
        assert model in trials[name].command and "overtake/perception" in trials[name].needs
    for name in ("overtake/tebc", "overtake/pta-rlhg-s0"):
        assert "--perception=exact" in trials[f"{name}/test"].command
        assert "--perception=learned" in trials[f"{name}/test-learned"].command
    # the camera's path: a clone of the detector's rows; RL fine-tuned from the camera
    for name in ("overtake/tebc-camera", "overtake/pta-rlhg-camera-s0"):
        assert "--perception=learned" in trials[name].command and model in trials[name].command
        tests = [t for t in trials if t.startswith(f"{name}/")]
        assert tests == [f"{name}/test-learned"], "tested from the camera only"
    camera = trials["overtake/pta-rlhg-camera-s0"]
    assert f"--init={tmp_path / 'runs' / 'overtake' / 'tebc'}" in camera.command
    assert "overtake/tebc" in camera.needs, "fine-tuned from the camera from the list's clone"
    quick = {t.name for t in plan(PROFILES["quick"], tmp_path / "q", tmp_path / "qd")}
    assert not any(name.endswith("perception") or "learned" in name for name in quick)
