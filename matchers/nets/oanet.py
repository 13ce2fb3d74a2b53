"""OANet (Zhang et al., ICCV 2019), the released "OANet++" (``zjhthu/OANet`` ``core/oan.py``).

Two OANBlocks (``iter_num=1``), each PointCN -> differentiable pooling to 500 clusters ->
Order-Aware filtering -> unpooling -> PointCN, and a weighted eight-point with
``relu(tanh(logits))`` weights. Module names reproduce the official checkpoints.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch
from torch import Tensor, nn

from ._checkpoint import load_strict, read_checkpoint
from .geometry import episym, weighted_eight_point
from .inputs import with_sides

__all__ = ["OANetNet"]


def _in(c: int) -> nn.InstanceNorm2d:
    return nn.InstanceNorm2d(c, eps=1e-3)


class Transpose12(nn.Module):
    """Swap dims 1 and 2 (official ``trans(1, 2)``); holds no parameters."""

    def forward(self, x: Tensor) -> Tensor:
        return x.transpose(1, 2)


class PointCN(nn.Module):
    """Pre-activation context-normalisation residual block, conv shortcut when channels change."""

    def __init__(self, channels: int, out_channels: int | None = None):
        super().__init__()
        out_channels = out_channels or channels
        self.shot_cut = nn.Conv2d(channels, out_channels, 1) if out_channels != channels else None
        self.conv = nn.Sequential(
            _in(channels),
            nn.BatchNorm2d(channels),
            nn.ReLU(),
            nn.Conv2d(channels, out_channels, 1),
            _in(out_channels),
            nn.BatchNorm2d(out_channels),
            nn.ReLU(),
            nn.Conv2d(out_channels, out_channels, 1),
        )

    def forward(self, x: Tensor) -> Tensor:
        return self.conv(x) + (self.shot_cut(x) if self.shot_cut is not None else x)


class OAFilter(nn.Module):
    """Order-Aware filter on (B, C, P, 1): per-cluster MLP plus a 1x1 conv across the P clusters."""

    def __init__(self, channels: int, points: int):
        super().__init__()
        self.conv1 = nn.Sequential(
            _in(channels), nn.BatchNorm2d(channels), nn.ReLU(), nn.Conv2d(channels, channels, 1), Transpose12()
        )
        self.conv2 = nn.Sequential(nn.BatchNorm2d(points), nn.ReLU(), nn.Conv2d(points, points, 1))
        self.conv3 = nn.Sequential(
            Transpose12(), _in(channels), nn.BatchNorm2d(channels), nn.ReLU(), nn.Conv2d(channels, channels, 1)
        )

    def forward(self, x: Tensor) -> Tensor:
        out = self.conv1(x)
        out = out + self.conv2(out)
        return self.conv3(out) + x


class DiffPool(nn.Module):
    """Soft assignment of N points to K clusters (softmax over N): (B,C,N,1) -> (B,C,K,1)."""

    def __init__(self, in_channel: int, output_points: int):
        super().__init__()
        self.conv = nn.Sequential(
            _in(in_channel), nn.BatchNorm2d(in_channel), nn.ReLU(), nn.Conv2d(in_channel, output_points, 1)
        )

    def forward(self, x: Tensor) -> Tensor:
        S = torch.softmax(self.conv(x), dim=2).squeeze(3)
        return (x.squeeze(3) @ S.transpose(1, 2)).unsqueeze(3)


class DiffUnpool(nn.Module):
    """Cluster features back to N points (softmax over clusters): -> (B,C,N,1)."""

    def __init__(self, in_channel: int, output_points: int):
        super().__init__()
        self.conv = nn.Sequential(
            _in(in_channel), nn.BatchNorm2d(in_channel), nn.ReLU(), nn.Conv2d(in_channel, output_points, 1)
        )

    def forward(self, x_up: Tensor, x_down: Tensor) -> Tensor:
        S = torch.softmax(self.conv(x_up), dim=1).squeeze(3)
        return (x_down.squeeze(3) @ S).unsqueeze(3)


class OANBlock(nn.Module):
    """One OANet stage: logits, E and the residuals of all inputs against E."""

    def __init__(self, net_channels: int, input_channel: int, depth: int, clusters: int):
        super().__init__()
        c = net_channels
        self.conv1 = nn.Conv2d(input_channel, c, 1)
        self.l1_1 = nn.Sequential(*[PointCN(c) for _ in range(depth // 2)])
        self.down1 = DiffPool(c, clusters)
        self.l2 = nn.Sequential(*[OAFilter(c, clusters) for _ in range(depth // 2)])
        self.up1 = DiffUnpool(c, clusters)
        self.l1_2 = nn.Sequential(PointCN(2 * c, c), *[PointCN(c) for _ in range(depth // 2 - 1)])
        self.output = nn.Conv2d(c, 1, 1)

    def forward(self, data: Tensor, xs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x1 = self.l1_1(self.conv1(data))
        x_up = self.up1(x1, self.l2(self.down1(x1)))
        out = self.l1_2(torch.cat([x1, x_up], dim=1))
        logits = self.output(out)[:, 0, :, 0]
        e_hat = weighted_eight_point(xs[:, 0], torch.relu(torch.tanh(logits)))
        residual = episym(xs[:, 0, :, :2], xs[:, 0, :, 2:4], e_hat)
        return logits, e_hat, residual


class OANetNet(nn.Module):
    """OANet correspondence classifier; inliers are ``logits[-1] > 0`` (official test rule)."""

    min_points = 8

    def __init__(
        self,
        side_channels: int = 0,
        depth: int = 12,
        clusters: int = 500,
        channels: int = 128,
        iter_num: int = 1,
    ):
        super().__init__()
        self.side_channels = side_channels
        self.iter_num = iter_num
        per_stage = depth // (iter_num + 1)
        self.weights_init = OANBlock(channels, 4 + side_channels, per_stage, clusters)
        self.weights_iter = nn.Sequential(
            *[OANBlock(channels, 6 + side_channels, per_stage, clusters) for _ in range(iter_num)]
        )

    def forward(self, xs: Tensor, sides: Tensor | None = None) -> dict[str, Any]:
        """Run all stages.

        Args:
            xs: (B, 1, N, 4) calibrated correspondences, N >= ``min_points``.
            sides: (B, N, S) side information (``matchers.side``; official: ratio, mutual flag), required iff S > 0.

        Returns:
            dict with ``logits`` [per stage (B,N)], ``essential`` (B,3,3) of the last stage,
            ``essentials`` [per stage (B,3,3)] and ``residuals`` (B,N) against the last E.
        """
        if xs.dim() != 4 or xs.shape[1] != 1 or xs.shape[3] != 4:
            raise ValueError(f"xs must be (B, 1, N, 4), got {tuple(xs.shape)}")
        b, _, n, _ = xs.shape
        if n < self.min_points:
            raise ValueError(f"OANetNet needs at least {self.min_points} correspondences, got {n}")
        inp = with_sides(xs, sides, self.side_channels).transpose(1, 3)

        logits, e_hat, residual = self.weights_init(inp, xs)
        all_logits, all_e = [logits], [e_hat]
        for block in self.weights_iter:
            extra = torch.stack([residual, torch.relu(torch.tanh(logits))], dim=1).unsqueeze(3).detach()
            logits, e_hat, residual = block(torch.cat([inp, extra], dim=1), xs)
            all_logits.append(logits)
            all_e.append(e_hat)
        return {"logits": all_logits, "essential": e_hat, "essentials": all_e, "residuals": residual}

    @classmethod
    def load_official(
        cls,
        path_or_state: str | os.PathLike | Mapping[str, Any],
        map_location: str | torch.device = "cpu",
        trusted: bool = False,
        **kwargs: Any,
    ) -> "OANetNet":
        """Build from an official checkpoint (as :meth:`LeCoTNet.load_official`), in eval mode.

        ``side_channels`` is read from the first conv unless given.
        """
        state, source = read_checkpoint(path_or_state, map_location, trusted)
        if "side_channels" not in kwargs and "weights_init.conv1.weight" in state:
            kwargs["side_channels"] = int(state["weights_init.conv1.weight"].shape[1]) - 4
        net = cls(**kwargs)
        load_strict(net, state, source)
        return net.eval()
