"""Bad input to a stage's command line: one line naming the problem and the fix, exit code 2."""

from __future__ import annotations

import subprocess
import sys

import pytest

from pipeline.record import RecordConfig, record


@pytest.fixture(scope="module")
def demos(tmp_path_factory):
    root = tmp_path_factory.mktemp("errors") / "demos"
    record(RecordConfig(scenario="overtake", episodes=1, dataset=str(root), seed=5))
    return root


def one_line_error(*args: str) -> str:
    done = subprocess.run(
        [sys.executable, "-m", *args], capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 2, done.stderr[-2000:]
    assert "Traceback" not in done.stderr
    lines = [line for line in done.stderr.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, done.stderr[-2000:]
    return lines[0]


@pytest.mark.slow
def test_evaluate_without_a_checkpoint():
    line = one_line_error("evaluation.evaluate", "--checkpoint=")
    assert "no checkpoint given: pass CHECKPOINT=" in line


@pytest.mark.slow
def test_evaluate_a_checkpoint_that_is_not_there(tmp_path):
    line = one_line_error("evaluation.evaluate", f"--checkpoint={tmp_path / 'nothing'}")
    assert f"no checkpoint folder at {tmp_path / 'nothing'}" in line


def test_evaluate_zero_episodes(tmp_path):
    line = one_line_error("evaluation.evaluate", f"--checkpoint={tmp_path}", "--episodes=0")
    assert "--episodes in [1, " in line and "got 0" in line


@pytest.mark.slow
def test_pretrain_on_a_missing_dataset(tmp_path):
    line = one_line_error("pipeline.pretrain", f"--dataset={tmp_path / 'none'}", "--steps=1")
    assert str(tmp_path / "none") in line


@pytest.mark.slow
def test_finetune_with_an_unknown_method_or_device(tmp_path):
    assert "unknown method 'nope'" in one_line_error("pipeline.finetune", "--method=nope")
    line = one_line_error("pipeline.finetune", "--method=td3", "--device=tpu", f"--out={tmp_path}")
    assert "--device must be one of" in line


@pytest.mark.slow
def test_finetune_into_the_demonstrations(demos, tmp_path):
    line = one_line_error(
        "pipeline.finetune",
        "--method=td3",
        f"--dataset={demos}",
        f"--out={tmp_path / 'run'}",
    )
    assert "holds 1 demonstrations" in line and "--append_to_demos=true" in line
