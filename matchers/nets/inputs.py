"""The networks' input: calibrated correspondences with optional side information as extra channels."""
from __future__ import annotations

import torch
from torch import Tensor


def with_sides(xs: Tensor, sides: Tensor | None, side_channels: int) -> Tensor:
    """``xs`` (B, 1, N, 4) with ``sides`` (B, N, S) appended along the last axis: (B, 1, N, 4 + S).

    A net built with ``side_channels`` = S needs exactly such ``sides``; a net built without refuses them."""
    b, _, n, _ = xs.shape
    if side_channels == 0:
        if sides is not None:
            raise ValueError("this net was built with side_channels=0 but sides were given")
        return xs
    if sides is None or tuple(sides.shape) != (b, n, side_channels):
        got = None if sides is None else tuple(sides.shape)
        raise ValueError(f"sides must be (B, N, {side_channels}) = {(b, n, side_channels)}, got {got}")
    return torch.cat([xs, sides.to(xs.dtype).unsqueeze(1)], dim=-1)
