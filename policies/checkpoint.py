"""Policy checkpoints: a folder of ``config.json``, ``model.safetensors`` and ``training_state.pt``.

- ``config.json``: the :class:`PolicyConfig` fields plus ``format`` / ``format_version`` markers;
- ``model.safetensors``: the actor's weights, nothing else;
- ``training_state.pt`` (optional): whatever the trainer passes to resume (e.g. the
  :class:`TD3Learner` state with critics, targets and optimizers), loaded with
  ``weights_only=True``.

The same folder can be uploaded to the Hugging Face Hub as a model repository and loaded back by
repo id. Every file is written to a temporary name beside it and renamed, so an interrupted save
leaves the previous file, never half of one.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from policies.config import PolicyConfig
from policies.networks import Actor, make_actor

FORMAT = "pta-rlhg-policy"
"""Value of ``format`` in ``config.json``."""
FORMAT_VERSION = 1
"""Value of ``format_version`` in ``config.json``; bumped when the layout changes."""
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
TRAINING_STATE_FILE = "training_state.pt"


class CheckpointError(Exception):
    """A checkpoint is missing, unreadable, or does not fit what the caller asked for."""


def write_atomically(path: Path, write: Callable[[Path], None]) -> None:
    """``write(temporary_path)``, then rename it onto ``path`` (same folder, so same disk)."""
    descriptor, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(descriptor)
    try:
        write(Path(temporary))
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def save_pretrained(
    policy: Actor, path: str | os.PathLike, training_state: dict | None = None
) -> Path:
    """Write ``policy`` to the folder ``path`` (created if needed) and return it.

    Without ``training_state`` a ``training_state.pt`` left by an earlier save is removed, so the
    folder never pairs new weights with an old trainer state.
    """
    folder = Path(path)
    folder.mkdir(parents=True, exist_ok=True)
    # safetensors refuses non-contiguous tensors (e.g. a module moved to channels-last).
    weights = {
        name: value.detach().cpu().contiguous() for name, value in policy.state_dict().items()
    }
    config = {"format": FORMAT, "format_version": FORMAT_VERSION, **policy.config.to_dict()}
    config_text = json.dumps(config, indent=2) + "\n"

    training_path = folder / TRAINING_STATE_FILE
    if training_state is None:
        training_path.unlink(missing_ok=True)
    else:
        write_atomically(training_path, lambda temporary: torch.save(training_state, temporary))
    write_atomically(
        folder / WEIGHTS_FILE,
        lambda temporary: save_file(weights, temporary, metadata={"format": "pt"}),
    )
    write_atomically(folder / CONFIG_FILE, lambda temporary: temporary.write_text(config_text))
    return folder


def resolve(path_or_repo_id: str | os.PathLike) -> Path:
    """A local folder, or a Hub repo id (``owner/name``, not a local path) fetched to the cache."""
    text = str(path_or_repo_id)
    local = Path(text)
    if local.exists():
        if not local.is_dir():
            raise CheckpointError(f"{local} is not a checkpoint folder")
        return local
    looks_like_repo_id = text.count("/") == 1 and not text.startswith((".", "/", "~"))
    if not looks_like_repo_id:
        raise CheckpointError(f"no checkpoint folder at {local}")
    from huggingface_hub import snapshot_download

    try:
        return Path(snapshot_download(repo_id=text))
    except Exception as error:  # offline, unknown repo, bad id, network: all mean "not found"
        raise CheckpointError(f"could not fetch {text!r} from the Hub: {error}") from error


def read_marked_config(folder: Path, fmt: str, version: int, what: str) -> dict:
    """``folder/config.json`` as a dict without its ``format`` / ``format_version`` markers,
    which must be ``fmt`` and ``version``; a missing, unreadable or foreign file raises
    :class:`CheckpointError` naming it (``what``: what the folder should hold)."""
    path = folder / CONFIG_FILE
    try:
        values = json.loads(path.read_text())
    except FileNotFoundError as error:
        raise CheckpointError(f"{path} is missing") from error
    except (OSError, ValueError) as error:
        raise CheckpointError(f"{path} is not readable JSON: {error}") from error
    if not isinstance(values, dict) or values.pop("format", None) != fmt:
        raise CheckpointError(f"{path} is not a {what} (format marker {fmt!r} missing)")
    found = values.pop("format_version", None)
    if found != version:
        raise CheckpointError(f"{path} has format_version {found}; this code reads {version}")
    return values


def read_config(folder: Path) -> PolicyConfig:
    path = folder / CONFIG_FILE
    values = read_marked_config(folder, FORMAT, FORMAT_VERSION, f"{FORMAT} config")
    try:
        return PolicyConfig.from_dict(values)
    except (TypeError, ValueError) as error:
        raise CheckpointError(f"{path} holds an invalid policy config: {error}") from error


def load_policy(
    path_or_repo_id: str | os.PathLike,
    scenario: str | None = None,
    action_dim: int | None = None,
    device: str | torch.device = "cpu",
    kind: str | None = None,
) -> Actor:
    """The actor saved at a folder or Hub repo id, checked against what the caller expects.

    ``scenario`` / ``action_dim`` / ``kind``, when given, must match the checkpoint's; any mismatch,
    unknown kind, missing or corrupt weights, or weights that do not fit the config raise
    :class:`CheckpointError` naming the problem and the path.
    """
    folder = resolve(path_or_repo_id)
    config = read_config(folder)
    if scenario is not None and config.scenario != scenario:
        raise CheckpointError(
            f"{folder} holds a policy for scenario {config.scenario!r}, not {scenario!r}"
        )
    if kind is not None and config.kind != kind:
        raise CheckpointError(f"{folder} holds a {config.kind} actor, not a {kind} one")
    if action_dim is not None and config.action_dim != action_dim:
        raise CheckpointError(
            f"{folder} holds a policy with action_dim {config.action_dim}, not {action_dim}"
        )
    weights_path = folder / WEIGHTS_FILE
    if not weights_path.is_file():
        raise CheckpointError(f"{weights_path} is missing")
    try:
        weights = load_file(weights_path)
    except (SafetensorError, OSError, ValueError) as error:
        raise CheckpointError(f"{weights_path} is corrupt: {error}") from error
    actor = make_actor(config)
    try:
        actor.load_state_dict(weights, strict=True)
    except RuntimeError as error:
        raise CheckpointError(
            f"{weights_path} does not fit its config ({config.kind}): {error}"
        ) from error
    return actor.to(device)


def load_training_state(path_or_repo_id: str | os.PathLike) -> dict | None:
    """The ``training_state`` saved with a policy, or None if it was saved without one."""
    path = resolve(path_or_repo_id) / TRAINING_STATE_FILE
    if not path.is_file():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch.load raises many types for a damaged pickle
        raise CheckpointError(f"{path} is corrupt: {error}") from error


def weights_digest(actor: torch.nn.Module) -> str:
    """A digest of the actor's parameters and buffers: equal digests, equal policies."""
    digest = hashlib.sha256()
    for name, tensor in sorted(actor.state_dict().items()):
        digest.update(name.encode())
        digest.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return digest.hexdigest()
