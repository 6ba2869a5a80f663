"""Random-shift image augmentation (DrQ, Kostrikov et al. 2021), per view.

Each image of a batch (B, V, H, W, C) is shifted by an integer offset drawn uniformly from
``[-pad, pad]`` in each axis, independently per sample and per view, with edge pixels repeated
(DrQ's replicate padding followed by a random crop). RGB and depth of one view share the offset.
Images keep their dtype (uint8 / uint16) and shape; ``pad = 0`` is the identity.
"""

from __future__ import annotations

import torch
from torch import Tensor


def random_shift(images: list[Tensor], pad: int, generator: torch.Generator) -> list[Tensor]:
    """Shift every image tensor in ``images`` (each (B, V, H, W, C), same B, V, H, W) by one offset
    per (sample, view) drawn from ``generator``; returns new tensors of the same shapes and dtypes."""
    return shift_with_offsets(images, pad, generator)[0]


def shift_with_offsets(
    images: list[Tensor], pad: int, generator: torch.Generator
) -> tuple[list[Tensor], Tensor | None]:
    """:func:`random_shift` that also returns its offsets (2, B, V) in pixels, (rows, columns): the
    content of image ``(b, v)`` moved by ``-offset``, so a point at pixel (x, y) is now at
    (x - offset[1], y - offset[0]) (``None`` at ``pad = 0``)."""
    if pad < 0:
        raise ValueError(f"random shift needs pad >= 0, got {pad}")
    if pad == 0 or not images:
        return list(images), None
    b, v, h, w = images[0].shape[:4]
    dev = images[0].device
    shift = torch.randint(-pad, pad + 1, (2, b, v), generator=generator).to(dev)
    ys = (torch.arange(h, device=dev)[None, None, :] + shift[0][..., None]).clamp(0, h - 1)  # (B, V, H)
    xs = (torch.arange(w, device=dev)[None, None, :] + shift[1][..., None]).clamp(0, w - 1)  # (B, V, W)
    # each output pixel's flat index into the (B * V * H * W) pixels: one row gather per image, a
    # third of the time of indexing with four broadcast index tensors (the same pixels)
    first = (torch.arange(b * v, device=dev).view(b, v, 1, 1) * h + ys[..., :, None]) * w
    flat = (first + xs[..., None, :]).reshape(-1)
    return [img.reshape(b * v * h * w, -1).index_select(0, flat).view(img.shape) for img in images], shift
