"""``--device``: every stage runs on the CPU when asked, and on CUDA where there is a GPU."""

from __future__ import annotations

import pytest
import torch

from evaluation.evaluate import EvaluateConfig, evaluate
from evaluation.study import PROFILES, plan
from pipeline.finetune import FinetuneConfig, finetune
from pipeline.pretrain import PretrainConfig, pretrain
from pipeline.record import RecordConfig, record
from policies.device import resolve_device
from policies.td3 import TD3Config

needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="torch sees no CUDA GPU")


def run_stages(tmp_path, device: str) -> dict:
    demos = tmp_path / "demos"
    record(RecordConfig(scenario="overtake", episodes=2, dataset=str(demos), seed=7))
    bc = pretrain(
        PretrainConfig(
            dataset=str(demos),
            out=str(tmp_path / "bc"),
            steps=3,
            batch_size=8,
            log_every=1,
            eval_episodes=1,
            device=device,
        )
    )
    run = finetune(
        FinetuneConfig(
            observation="objects",  # the TEBC above: the recipe's object-level actor
            init=str(tmp_path / "bc"),
            dataset=str(tmp_path / "online"),
            demonstrations=str(demos),
            out=str(tmp_path / "run"),
            episodes=2,
            unguided_episodes=1,
            learning_starts=32,
            td3=TD3Config(batch_size=16),
            device=device,
        )
    )
    test = evaluate(
        EvaluateConfig(
            checkpoint=str(tmp_path / "run"),
            episodes=1,
            seeds=1,
            out=str(tmp_path / "test"),
            device=device,
        )
    )
    return {"bc": bc, "run": run, "test": test}


def test_every_stage_runs_with_device_cpu(tmp_path):
    results = run_stages(tmp_path, "cpu")
    assert results["bc"]["evaluation"]["episodes"] == 1
    assert results["run"]["episodes"] == 2
    assert results["test"]["pooled"]["episodes"] == 1
    commands = [" ".join(t.command) for t in plan(PROFILES["demo"], tmp_path, tmp_path, "cpu")]
    trained = [c for c in commands if "pipeline.record" not in c]
    assert trained and all("--device=cpu" in c for c in trained)


def test_auto_is_the_gpu_when_there_is_one():
    expected = "cuda" if torch.cuda.is_available() else "cpu"
    assert resolve_device("auto").type == expected
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="--device=cuda but torch sees no CUDA GPU"):
            resolve_device("cuda")


@needs_cuda
def test_every_stage_runs_on_cuda(tmp_path):
    results = run_stages(tmp_path, "cuda")
    assert results["run"]["episodes"] == 2
    assert results["test"]["pooled"]["episodes"] == 1
