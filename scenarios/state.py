"""The paper's policy state ``s_t = [x_{t-1}, x_t]``: two consecutive grayscale camera frames.

This module is the single implementation of the preprocessing. Recording, behaviour cloning and
evaluation all go through :func:`policy_state` (or :class:`FrameStacker`, which calls it), so a
policy sees identical tensors whether its frames come from a LeRobot dataset or the simulator.
"""

from __future__ import annotations

import numpy as np

from scenarios.base import STATE_FIELDS

GRAY_WEIGHTS = np.array([0.2989, 0.5870, 0.1140], dtype=np.float32)
"""ITU-R 601 luma weights, the ones highway-env's own ``GrayscaleObservation`` uses."""


def to_grayscale(image: np.ndarray) -> np.ndarray:
    """``(..., H, W, 3)`` uint8 RGB -> ``(..., H, W)`` uint8 luma."""
    image = np.asarray(image)
    if image.ndim < 3 or image.shape[-1] != 3:
        raise ValueError(f"expected an RGB image of shape (..., H, W, 3), got {image.shape}")
    gray = image.astype(np.float32) @ GRAY_WEIGHTS
    return np.clip(gray + 0.5, 0, 255).astype(np.uint8)


def policy_state(previous_image: np.ndarray, image: np.ndarray) -> np.ndarray:
    """Stack two RGB frames into the policy state: ``(..., 2, H, W)`` uint8, older frame first.

    Batched inputs are accepted (any leading dimensions), so the dataset path can convert a whole
    batch of ``(B, H, W, 3)`` frames in one call.
    """
    if np.shape(previous_image) != np.shape(image):
        raise ValueError(f"frames differ in shape: {np.shape(previous_image)} vs {np.shape(image)}")
    return np.stack([to_grayscale(previous_image), to_grayscale(image)], axis=-3)


class FrameStacker:
    """Keeps the previous frame of an episode and returns the policy state for each new frame.

    At the first frame of an episode the previous frame repeats the first one (not zeros), which
    is also what LeRobot's ``delta_timestamps`` padding gives at an episode start.
    """

    def __init__(self) -> None:
        self._previous: np.ndarray | None = None

    def reset(self, image: np.ndarray) -> np.ndarray:
        self._previous = np.asarray(image)
        return policy_state(self._previous, self._previous)

    def __call__(self, image: np.ndarray) -> np.ndarray:
        if self._previous is None:
            return self.reset(image)
        state = policy_state(self._previous, image)
        self._previous = np.asarray(image)
        return state


EGO_SCALES = {
    "speed": 10.0,
    "heading_error": 1.0,
    "lateral_offset": 4.0,
    "distance": 100.0,
    "lane": 3.0,
}
"""The ego's fields in the object state's first row, each divided by its scale (as many as a
road user's row has columns)."""


def object_state(objects: np.ndarray, ego_state: np.ndarray) -> np.ndarray:
    """The object-level policy state: ``(..., 1 + rows, 5)`` float32, the ego's row
    (``EGO_SCALES``' fields scaled) above the road users the frame shows
    (``observation["objects"]``). Batched inputs are accepted (any leading dimensions)."""
    objects, ego_state = np.asarray(objects, np.float32), np.asarray(ego_state, np.float32)
    columns = [STATE_FIELDS.index(name) for name in EGO_SCALES]
    ego_row = ego_state[..., None, columns] / np.array(list(EGO_SCALES.values()), np.float32)
    if ego_row.shape[-1] != objects.shape[-1]:
        raise ValueError(f"road-user rows have {objects.shape[-1]} columns, expected 5")
    return np.concatenate([ego_row, objects], axis=-2)
