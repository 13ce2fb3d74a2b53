"""Side information: what a pruner may know of each candidate besides its coordinates.

One definition for the matchers, the dumps and the trainer. A conf names the cues it feeds (``side: [...]``);
:func:`side_channels` stacks them, in the order named, into the (B, N, S) tensor the networks take as extra
input channels after the four coordinates:

- ``ratio``: Lowe's ratio d1 / d2 of the keypoint (best / second-best L2 distance), OANet's and NG-RANSAC's side
  input (``use_ratio=2``); 0 where image 1 has a single keypoint.
- ``mutual``: 1 where the keypoint is its neighbour's nearest neighbour too (OANet's ``use_mutual=2``).
- ``scale``: log(s1 / s0) of the two keypoints' scales, the cue AdaLAM's scale check uses.
- ``orientation``: the orientation difference o1 − o0 as its cosine and sine (two channels, so that 359° and 1°
  are neighbours), the cue of AdaLAM's orientation check.

OANet's official side-information checkpoints (``use_ratio=2, use_mutual=2``) are ``[ratio, mutual]``.
"""
from __future__ import annotations

import math
from typing import Mapping, Sequence

import torch
from torch import Tensor

from .base import ConfigError

CUES = {"ratio": 1, "mutual": 1, "scale": 1, "orientation": 2}
"""Each cue and the number of channels it takes."""

CUE_INPUTS = {"ratio": "ratio", "mutual": "mutual", "scale": "log_scale", "orientation": "ori_diff"}
"""The per-candidate quantity (key of :func:`candidate_quantities`) each cue is made from."""


def check_side(side: Sequence[str] | None, owner: str = "side") -> tuple[str, ...]:
    """The conf's cue names as a tuple, refusing an unknown or repeated name by ``owner``."""
    names = tuple(side or ())
    for name in names:
        if name not in CUES:
            raise ConfigError(f"{owner}: unknown side cue {name!r}; choose among {', '.join(CUES)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"{owner}: a side cue is named twice in {list(names)}")
    return names


def num_channels(side: Sequence[str] | None) -> int:
    """Input channels the cues ``side`` add to the four coordinates."""
    return sum(CUES[name] for name in check_side(side))


def needs_geometry(side: Sequence[str] | None) -> bool:
    """Whether the cues need the keypoints' scales and orientations (``scales``/``oris`` of features.h5)."""
    return any(name in ("scale", "orientation") for name in side or ())


def candidate_quantities(ratio: Tensor, mutual: Tensor, scales0: Tensor | None = None, scales1: Tensor | None = None,
                         oris0: Tensor | None = None, oris1: Tensor | None = None) -> dict[str, Tensor]:
    """The per-candidate quantities the cues are made from, every one (..., N): ``scales*`` as features.h5's
    ``scales`` and ``oris*`` in degrees, each already gathered at the candidates (index ``matches0`` for image 1)."""
    out = {"ratio": ratio.float(), "mutual": mutual.float()}
    if scales0 is not None and scales1 is not None:
        out["log_scale"] = torch.log(scales1.float().clamp(min=1e-6) / scales0.float().clamp(min=1e-6))
    if oris0 is not None and oris1 is not None:
        out["ori_diff"] = torch.remainder(oris1.float() - oris0.float(), 360.0)
    return out


def side_channels(side: Sequence[str] | None, quantities: Mapping[str, Tensor]) -> Tensor | None:
    """The (..., N, S) side input of cues ``side`` from :func:`candidate_quantities`; None for no cues."""
    names = check_side(side)
    if not names:
        return None
    columns = []
    for name in names:
        key = CUE_INPUTS[name]
        if key not in quantities:
            raise ValueError(f"side cue {name!r} needs '{key}' (the features' scales and orientations)")
        value = torch.as_tensor(quantities[key]).float()
        if name == "orientation":
            rad = value * (math.pi / 180.0)
            columns += [torch.cos(rad), torch.sin(rad)]
        else:
            columns.append(value)
    return torch.stack(columns, dim=-1)
