"""Policies: the Transformer-enabled actor and its CNN baseline, twin critics, TD3 with human
guidance, and checkpoints as ``config.json`` + ``model.safetensors`` folders."""

from policies.checkpoint import CheckpointError, load_policy, load_training_state, save_pretrained
from policies.config import PolicyConfig
from policies.networks import Actor, CNNActor, PTAActor, TwinCritic, make_actor
from policies.td3 import TD3Config, TD3Learner

__all__ = [
    "Actor",
    "CNNActor",
    "CheckpointError",
    "PTAActor",
    "PolicyConfig",
    "TD3Config",
    "TD3Learner",
    "TwinCritic",
    "load_policy",
    "load_training_state",
    "make_actor",
    "save_pretrained",
]
