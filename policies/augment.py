"""Image augmentations of pixel batches ``(B, frames, H, W)`` in [0, 1], shared by behaviour
cloning and TD3 (not in the paper; README, "Pretraining" and "Fine-tuning")."""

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


def random_erase(pixels: torch.Tensor, chance: float, generator: torch.Generator) -> torch.Tensor:
    """Erase one random rectangle per chosen sample, the same in every frame of its stack."""
    if chance == 0.0:
        return pixels
    n, _, h, w = pixels.shape
    chosen = torch.rand(n, generator=generator) < chance
    size_h = (torch.rand(n, generator=generator) * 0.3 + 0.1) * h
    size_w = (torch.rand(n, generator=generator) * 0.3 + 0.1) * w
    top = torch.rand(n, generator=generator) * (h - size_h)
    left = torch.rand(n, generator=generator) * (w - size_w)
    rows = torch.arange(h)[None, :, None]
    cols = torch.arange(w)[None, None, :]
    inside = (
        (rows >= top[:, None, None])
        & (rows < (top + size_h)[:, None, None])
        & (cols >= left[:, None, None])
        & (cols < (left + size_w)[:, None, None])
        & chosen[:, None, None]
    )[:, None]
    fill = torch.rand(n, generator=generator)[:, None, None, None].expand_as(pixels)
    return torch.where(inside, fill, pixels)
