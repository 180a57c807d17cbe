"""A trained actor driving a scenario: observation -> policy state -> action."""

from __future__ import annotations

import numpy as np
import torch

from policies.perception import Tracker
from scenarios.base import STATE_FIELDS
from scenarios.state import FrameStacker, object_state


class PolicyAgent:
    """Callable agent for :func:`pipeline.rollout.run_episode`; builds the actor's policy state
    (stacked frames, or the object-level rows) with the same preprocessing the dataset path
    uses, so the actor sees identical tensors in both.

    ``noise_std`` adds Gaussian exploration noise (clipped to [-1, 1]); ``rng`` makes it
    reproducible. With ``perception`` (a ``policies.perception.PerceptionModel``), an
    object-level actor's road-user rows come from that model applied to the camera's two frames
    and the ego's odometer speed, their velocities tracked over the episode
    (``policies.perception.Tracker``): ``observation["objects"]`` is never read."""

    def __init__(
        self,
        actor: torch.nn.Module,
        noise_std: float = 0.0,
        rng: np.random.Generator | None = None,
        perception: torch.nn.Module | None = None,
    ) -> None:
        self.actor, self.noise_std = actor, noise_std
        # where the actor's weights are (an actor without weights runs on the CPU)
        self.device = next(actor.parameters(), torch.empty(0)).device
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.frames = FrameStacker()
        config = getattr(actor, "config", None)  # a bare module reads frames
        self.reads_objects = getattr(config, "observation", "frames") == "objects"
        self.perception = perception.eval() if perception is not None else None
        self.tracker = Tracker(perception.config) if perception is not None else None
        if perception is not None and not self.reads_objects:
            raise ValueError("a perception model serves an object-level actor, not a frames actor")
        self.last_state: np.ndarray | None = None
        self.last_objects: np.ndarray | None = None

    def reset(self) -> None:
        self.frames = FrameStacker()
        if self.tracker is not None:
            self.tracker.reset()

    @torch.inference_mode()
    def __call__(self, observation: dict) -> np.ndarray:
        if self.perception is not None:
            frames = self.frames(observation["image"])
            speed = float(observation["state"][STATE_FIELDS.index("speed")])
            rows, ego_velocity = self.perception.detect_numpy(frames, speed)
            self.last_objects = self.tracker(rows, ego_velocity)
            self.last_state = object_state(self.last_objects, observation["state"])
        elif self.reads_objects:
            self.last_state = object_state(observation["objects"], observation["state"])
        else:
            self.last_state = self.frames(observation["image"])
        state = torch.from_numpy(self.last_state)[None].to(self.device)
        action = self.actor(state).cpu().numpy()[0]
        if self.noise_std > 0:
            action = action + self.rng.normal(0.0, self.noise_std, size=action.shape)
        return np.clip(action, -1.0, 1.0).astype(np.float32)
