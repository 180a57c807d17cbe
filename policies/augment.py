"""Image augmentation of pixel batches ``(B, frames, H, W)`` in [0, 1] for behaviour cloning
(not in the paper: with a few demonstrations an actor otherwise memorises exact pixel positions)."""

from __future__ import annotations

import torch


def random_shift(pixels: torch.Tensor, pad: int, generator: torch.Generator) -> torch.Tensor:
    """Translate each sample by up to ``pad`` pixels, edges repeated (DrQ-style augmentation)."""
    if pad == 0:
        return pixels
    n, _, h, w = pixels.shape
    padded = torch.nn.functional.pad(pixels, (pad, pad, pad, pad), mode="replicate")
    dx = torch.randint(0, 2 * pad + 1, (n,), generator=generator)
    dy = torch.randint(0, 2 * pad + 1, (n,), generator=generator)
    rows = (dy[:, None] + torch.arange(h)[None])[:, None, :, None]
    cols = (dx[:, None] + torch.arange(w)[None])[:, None, None, :]
    batch = torch.arange(n)[:, None, None, None]
    channel = torch.arange(pixels.shape[1])[None, :, None, None]
    return padded[batch, channel, rows, cols]
