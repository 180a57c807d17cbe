"""Share datasets on the Hugging Face Hub with lerobot's own push, and bring them back.

    python -m pipeline.hub --command=push --dataset=datasets/overtake-demos --repo_id=user/name
    python -m pipeline.hub --command=pull --repo_id=user/name --dataset=datasets/name
    python -m pipeline.hub --command=push --checkpoint=outputs/overtake/pta-bc --repo_id=user/name

A checkpoint goes to a Hub *model* repository (``config.json`` + ``model.safetensors`` + a model
card); ``policies.checkpoint.load_policy("user/name")`` loads it back.

Without network or credentials the command fails with the reason and changes nothing on disk:
a push only reads the dataset; a pull downloads into a staging folder, checks that lerobot loads
it, and only then moves it into place.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path

import draccus
from huggingface_hub import get_token, snapshot_download
from huggingface_hub.utils import filter_repo_objects
from lerobot.datasets.lerobot_dataset import LeRobotDataset

from pipeline.cli import one_line_errors

UPLOADED = [
    "README.md",
    "data/**",
    "meta/info.json",
    "meta/stats.json",
    "meta/tasks.parquet",
    "meta/pta_episodes.jsonl",
    "meta/episodes/**",
    "logs/**",
]
"""What a push uploads: the dataset, its card and MCAP logs; not lerobot's image scratch folder
nor our metadata backups (patterns are fnmatch-style, where ``*`` also crosses folders)."""


class HubError(RuntimeError):
    """The Hub could not be reached or refused; nothing local was changed."""


def upload_plan(root: Path) -> list[str]:
    """The files a push would upload, relative to the dataset root."""
    root = Path(root)
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    return list(filter_repo_objects(files, allow_patterns=UPLOADED))


def push(root: Path, repo_id: str, private: bool = False) -> None:
    root = Path(root)
    if not (root / "meta" / "info.json").exists():
        raise HubError(f"{root} is not a LeRobot dataset")
    if get_token() is None:
        raise HubError("no Hugging Face token: run `huggingface-cli login` or set HF_TOKEN")
    dataset = LeRobotDataset(repo_id, root=root)
    try:
        dataset.push_to_hub(private=private, allow_patterns=UPLOADED, tags=["pta-rlhg"])
    except Exception as error:  # noqa: BLE001 - network, auth and Hub errors alike
        raise HubError(f"push of {root} to {repo_id} failed: {error}") from error


def pull(repo_id: str, root: Path) -> Path:
    root = Path(root)
    if root.exists():
        raise HubError(f"{root} already exists; pull into a new folder")
    staging = root.parent / f".{root.name}.pulling"
    shutil.rmtree(staging, ignore_errors=True)
    try:
        snapshot_download(repo_id, repo_type="dataset", local_dir=staging)
        LeRobotDataset(repo_id, root=staging)  # it must load before it goes into place
    except Exception as error:  # noqa: BLE001
        shutil.rmtree(staging, ignore_errors=True)
        raise HubError(f"pull of {repo_id} failed: {error}") from error
    shutil.rmtree(staging / ".cache", ignore_errors=True)
    staging.rename(root)
    return root


CHECKPOINT_FILES = [
    "config.json",
    "model.safetensors",
    "README.md",
    "perception/config.json",
    "perception/model.safetensors",
]
"""What a checkpoint push uploads: the policy and the perception model it bundles, if any (the
optimizer state in ``training_state.pt`` stays local)."""


def push_checkpoint(path: Path, repo_id: str, private: bool = False) -> str:
    """Upload a policy checkpoint (a run folder stands for its ``pretrained_model/``)."""
    from policies.checkpoint import CheckpointError, load_policy
    from policies.perception import bundled_perception, load_perception

    folder = Path(path)
    if (folder / "pretrained_model" / "config.json").exists():
        folder = folder / "pretrained_model"
    try:
        actor = load_policy(folder)  # only a checkpoint that loads is shared
        bundled = bundled_perception(folder)
        if bundled is not None:
            load_perception(bundled)
    except CheckpointError as error:
        raise HubError(str(error)) from error
    if get_token() is None:
        raise HubError("no Hugging Face token: run `huggingface-cli login` or set HF_TOKEN")
    config = actor.config
    card = (
        f"---\ntags: [pta-rlhg, highway-env, {config.scenario}]\n---\n# {repo_id}\n\n"
        f"A `{config.kind}` driving policy for the `{config.scenario}` scenario, trained with "
        'pta-rlhg. Load it with `policies.checkpoint.load_policy("' + repo_id + '")`.\n'
    )
    if bundled is not None:
        card += (
            "\nIts `perception/` folder holds the perception model it drives with from the "
            f"camera: `make evaluate CHECKPOINT={repo_id} PERCEPTION=learned`.\n"
        )
    (folder / "README.md").write_text(card)
    from huggingface_hub import HfApi

    try:
        api = HfApi()
        api.create_repo(repo_id, repo_type="model", private=private, exist_ok=True)
        api.upload_folder(
            repo_id=repo_id,
            folder_path=folder,
            repo_type="model",
            allow_patterns=CHECKPOINT_FILES,
        )
    except Exception as error:  # noqa: BLE001 - network, auth and Hub errors alike
        raise HubError(f"push of {folder} to {repo_id} failed: {error}") from error
    return f"https://huggingface.co/{repo_id}"


@dataclass
class HubConfig:
    command: str = "push"
    """push or pull."""
    dataset: str = "datasets/overtake-demos"
    """The local dataset folder (pushed from, or pulled into)."""
    checkpoint: str | None = None
    """Push this policy checkpoint (run folder or checkpoint folder) instead of a dataset."""
    repo_id: str = ""
    """The Hub dataset id, ``user/name``."""
    private: bool = False
    """Create the Hub repository as private (push)."""


@one_line_errors
def main() -> None:
    config = draccus.parse(config_class=HubConfig)
    if not config.repo_id:
        raise SystemExit("--repo_id=user/name is required")
    try:
        if config.command == "push" and config.checkpoint:
            url = push_checkpoint(Path(config.checkpoint), config.repo_id, config.private)
            print(f"pushed {config.checkpoint} to {url}")
        elif config.command == "push":
            push(Path(config.dataset), config.repo_id, config.private)
            print(f"pushed {config.dataset} to https://huggingface.co/datasets/{config.repo_id}")
        elif config.command == "pull":
            print(f"pulled {config.repo_id} into {pull(config.repo_id, Path(config.dataset))}")
        else:
            raise SystemExit(f"unknown command {config.command!r}: push or pull")
    except HubError as error:
        raise SystemExit(f"error: {error}. Nothing local was changed.") from None


if __name__ == "__main__":
    main()
