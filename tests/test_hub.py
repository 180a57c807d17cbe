"""Sharing on the Hub, offline: what would be uploaded, a hub-like copy loads, clear errors."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.hub import HubError, pull, push, upload_plan
from pipeline.record import RecordConfig, record


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("hub") / "overtake-demos"
    record(RecordConfig(scenario="overtake", episodes=2, dataset=str(root)))
    return root


def listing(root: Path):
    return sorted(
        (str(p.relative_to(root)), p.stat().st_mtime_ns) for p in root.rglob("*") if p.is_file()
    )


def test_upload_plan_is_the_dataset_card_and_logs(dataset):
    plan = upload_plan(dataset)
    assert "README.md" in plan and "meta/info.json" in plan
    assert any(p.startswith("data/") for p in plan) and any(p.startswith("logs/") for p in plan)
    assert not any(p.startswith("images/") or ".last_good" in p for p in plan)


def test_a_copy_laid_out_like_the_hub_loads(dataset, tmp_path):
    copy = tmp_path / "hub-copy"
    for relative in upload_plan(dataset):
        (copy / relative).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(dataset / relative, copy / relative)
    original, mirrored = LeRobotDataset("u/x", root=dataset), LeRobotDataset("u/x", root=copy)
    assert len(mirrored) == len(original) and mirrored.meta.total_episodes == 2


def test_push_without_credentials_or_network_changes_nothing(dataset, monkeypatch):
    before = listing(dataset)
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setenv("HF_HOME", str(dataset.parent / "no-hf-home"))
    with pytest.raises(HubError, match="token"):
        push(dataset, "someone/overtake-demos")
    assert listing(dataset) == before


def test_pull_offline_is_a_clear_error_and_creates_nothing(tmp_path):
    target = tmp_path / "pulled"
    with pytest.raises(HubError, match="pull of someone/missing failed"):
        pull("someone/missing", target)
    assert not target.exists() and not any(tmp_path.iterdir())


@pytest.mark.slow
def test_push_command_reports_the_error(dataset, tmp_path):
    result = subprocess.run(
        [
            sys.executable,
            "-m",
            "pipeline.hub",
            "--command=push",
            f"--dataset={dataset}",
            "--repo_id=someone/x",
        ],
        capture_output=True,
        text=True,
        env={
            "PATH": "",
            "HF_HOME": str(tmp_path),
            "HF_HUB_OFFLINE": "1",
            "XDG_RUNTIME_DIR": "/tmp",
        },
    )
    assert result.returncode != 0
    assert "Nothing local was changed" in result.stderr


def test_checkpoint_push_checks_the_checkpoint_first_then_credentials(tmp_path, monkeypatch):
    from pipeline.hub import push_checkpoint
    from policies.checkpoint import save_pretrained
    from policies.config import PolicyConfig
    from policies.networks import make_actor

    with pytest.raises(HubError, match="checkpoint"):
        push_checkpoint(tmp_path / "nothing-here", "someone/policy")
    save_pretrained(make_actor(PolicyConfig(kind="cnn")), tmp_path / "run" / "pretrained_model")
    monkeypatch.delenv("HF_TOKEN", raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "no-hf-home"))
    with pytest.raises(HubError, match="token"):
        push_checkpoint(tmp_path / "run", "someone/policy")
