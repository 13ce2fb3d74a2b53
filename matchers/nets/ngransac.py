"""NG-RANSAC's guidance network (Brachmann and Rother, "Neural-Guided RANSAC", ICCV 2019), to run the authors'
released ``.net`` files.

A CNe re-implementation with one side channel (Lowe's ratio d1/d2): ``p_in`` conv 5 → 128 and ReLU, 12 residual
blocks of ``relu(BN(IN(conv(x))))`` twice (instance norm without affine, then an affine BatchNorm, PyTorch's eps),
``p_out`` conv 128 → 1, ``logsigmoid``, normalized over the correspondences of a pair: the output is a log
sampling probability for RANSAC's minimal sets, not an inlier logit. The input coordinates are calibrated
(``cv2.undistortPoints(pts, K, None)`` in their code). The released files are BSD 3-Clause (the LICENSE of
``github.com/vislearn/ngransac`` travels with them); they are not part of this repository.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ..base import UserError
from ..weights_download import WeightsDownloadError, official_weights
from ._checkpoint import load_strict, read_checkpoint
from .geometry import episym, weighted_eight_point
from .inputs import with_sides

__all__ = ["NGRansacNet", "NAMED_WEIGHTS", "is_official_state", "named_weights_path", "MissingNamedWeightsError"]

RELEASE = "https://github.com/vislearn/ngransac/raw/866530a287c0a788822ce147f609e9f93841a1bb/models/"
"""Where the released files are published (BSD 3-Clause, the repository's LICENSE)."""

NAMED_WEIGHTS = {
    "ngransac-rs-r1.00": "weights_e2e_E_rs_r1.00_.net",
    "ngransac-rs-r0.80": "weights_e2e_E_rs_r0.80_.net",
    "ngransac-r1.00": "weights_e2e_E_r1.00_.net",
    "ngransac-r0.80": "weights_e2e_E_r0.80_.net",
}
"""The essential-matrix networks by name: RootSIFT (``rs``) or SIFT, trained on every 1-NN match (r1.00) or on
those with a ratio below 0.8 (r0.80)."""

MissingNamedWeightsError = WeightsDownloadError


def named_weights_path(name: str) -> Path:
    """The verified file of the released network ``name`` (:data:`NAMED_WEIGHTS`): from ``$LOC_PIPELINE_WEIGHTS``,
    the user cache, or downloaded (``matchers.weights_download``); the error names the file and its URL."""
    if name not in NAMED_WEIGHTS:
        raise MissingNamedWeightsError(f"unknown NG-RANSAC network {name!r}; choose among {', '.join(NAMED_WEIGHTS)}")
    return official_weights(name)


def is_official_state(state: dict) -> bool:
    """Whether a state dict has the layout of NG-RANSAC's ``CNNet`` (``p_in``, ``0s0`` …, ``p_out``)."""
    return "p_in.weight" in state and "0s0.weight" in state and "p_out.weight" in state


class NGRansacBlock(nn.Module):
    """``x + relu(s3(IN(s2(relu(s1(IN(s0(x))))))))``: NG-RANSAC's residual block (no activation after the add)."""

    def __init__(self, channels: int):
        super().__init__()
        self.s0 = nn.Conv2d(channels, channels, 1)
        self.s1 = nn.BatchNorm2d(channels)
        self.s2 = nn.Conv2d(channels, channels, 1)
        self.s3 = nn.BatchNorm2d(channels)

    def forward(self, x: Tensor) -> Tensor:
        h = torch.relu(self.s1(F.instance_norm(self.s0(x))))
        return x + torch.relu(self.s3(F.instance_norm(self.s2(h))))


class NGRansacNet(nn.Module):
    """NG-RANSAC's guidance network on calibrated correspondences with the ratio as side channel.

    ``forward`` gives ``log_probs`` (B, N), the log sampling probabilities (they sum to 1 over a pair), and for the
    pruner contract ``logits`` = [``log_probs + log N``] (0 = the uniform probability; not a calibrated logit),
    ``essential`` ê from the eight-point weighted by the probabilities and ``residuals`` episym to ê.
    """

    min_points = 8
    side_channels = 1

    def __init__(self, depth: int = 12, channels: int = 128):
        super().__init__()
        self.p_in = nn.Conv2d(4 + self.side_channels, channels, 1)
        self.blocks = nn.ModuleList([NGRansacBlock(channels) for _ in range(depth)])
        self.p_out = nn.Conv2d(channels, 1, 1)

    def forward(self, xs: Tensor, sides: Tensor | None = None) -> dict[str, Any]:
        """xs (B, 1, N, 4) calibrated ``[x1, y1, x2, y2]``, ``sides`` (B, N, 1) the ratios d1/d2."""
        if xs.dim() != 4 or xs.shape[1] != 1 or xs.shape[3] != 4:
            raise ValueError(f"xs must be (B, 1, N, 4), got {tuple(xs.shape)}")
        n = xs.shape[2]
        if n < self.min_points:
            raise ValueError(f"NGRansacNet needs at least {self.min_points} correspondences, got {n}")
        h = torch.relu(self.p_in(with_sides(xs, sides, self.side_channels).transpose(1, 3)))
        for block in self.blocks:
            h = block(h)
        log_sig = F.logsigmoid(self.p_out(h)[:, 0, :, 0].float())
        log_probs = log_sig - torch.logsumexp(log_sig, dim=1, keepdim=True)
        relative = log_probs + math.log(n)
        e_hat = weighted_eight_point(xs[:, 0].float(), torch.exp(relative))
        residuals = episym(xs[:, 0, :, :2].float(), xs[:, 0, :, 2:].float(), e_hat)
        return {"log_probs": log_probs, "logits": [relative], "essential": e_hat, "residuals": residuals}

    @classmethod
    def load_official(cls, path: str | os.PathLike) -> "NGRansacNet":
        """One of the authors' ``.net`` files (a bare ``CNNet`` state dict, 172 entries for 12 blocks), loaded
        strictly; in eval mode."""
        state, source = read_checkpoint(path)
        if not is_official_state(state):
            raise UserError(f"{source} is not an NG-RANSAC network (no p_in/0s0/p_out entries)")
        depth = 1 + max(int(k.split("s", 1)[0]) for k in state if k[0].isdigit())
        net = cls(depth=depth, channels=int(state["p_in.weight"].shape[0]))
        load_strict(net, {_our_key(k): v for k, v in state.items()}, source)
        return net.eval()


def _our_key(key: str) -> str:
    """``3s1.running_mean`` (their ``add_module`` names) → ``blocks.3.s1.running_mean``."""
    if key[0].isdigit():
        block, rest = key.split("s", 1)
        return f"blocks.{block}.s{rest}"
    return key
