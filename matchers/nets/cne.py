"""CNe, "Learning to Find Good Correspondences" (Yi et al., CVPR 2018), PyTorch port of the TF release.

12 ResNet blocks of ``conv -> context norm -> BN -> ReLU`` (twice, ReLU before the identity add),
BN without affine as in the released checkpoint, and a weighted eight-point on
``relu(tanh(logits))``. :meth:`CNeNet.from_tf_variables` loads the ``Matchnet/*`` variables.
"""

from __future__ import annotations

import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from .geometry import episym, weighted_eight_point
from .inputs import with_sides

__all__ = ["CNeNet"]


def _conv(cin: int, cout: int) -> nn.Conv2d:
    conv = nn.Conv2d(cin, cout, 1)
    nn.init.trunc_normal_(conv.weight, std=2.0 / cin, a=-4.0 / cin, b=4.0 / cin)
    nn.init.zeros_(conv.bias)
    return conv


class CNeLayer(nn.Module):
    """``relu(BN(CN(conv(x))))`` with TF's eps 1e-3 and momentum 0.99 (PyTorch 0.01)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv = _conv(channels, channels)
        self.cn = nn.InstanceNorm2d(channels, eps=1e-3, affine=False)
        self.bn = nn.BatchNorm2d(channels, eps=1e-3, momentum=0.01, affine=False)

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.bn(self.cn(self.conv(x))))


class CNeBlock(nn.Module):
    """Identity-shortcut ResNet block, ``x + layer2(layer1(x))`` (no activation after the add)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = CNeLayer(channels)
        self.conv2 = CNeLayer(channels)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(self.conv1(x))


class CNeNet(nn.Module):
    """CNe correspondence classifier; inliers are ``logits > 0`` (official demo/test rule).

    Init follows the TF code: truncated normal with std ``2/fan_in`` (sic), zero biases.
    """

    min_points = 8

    def __init__(self, depth: int = 12, channels: int = 128, side_channels: int = 0):
        super().__init__()
        self.side_channels = side_channels
        self.hidden_input = _conv(4 + side_channels, channels)
        self.blocks = nn.ModuleList([CNeBlock(channels) for _ in range(depth)])
        self.output = _conv(channels, 1)

    def forward(self, xs: Tensor, sides: Tensor | None = None) -> dict[str, Any]:
        """xs (B, 1, N, 4), ``sides`` (B, N, S) iff ``side_channels`` = S > 0 (the project's extension, as for
        LeCoT) -> ``logits`` [(B,N)], ``essential`` (B,3,3), ``residuals`` (B,N)."""
        if xs.dim() != 4 or xs.shape[1] != 1 or xs.shape[3] != 4:
            raise ValueError(f"xs must be (B, 1, N, 4), got {tuple(xs.shape)}")
        n = xs.shape[2]
        if n < self.min_points:
            raise ValueError(f"CNeNet needs at least {self.min_points} correspondences, got {n}")
        h = self.hidden_input(with_sides(xs, sides, self.side_channels).transpose(1, 3))
        for block in self.blocks:
            h = block(h)
        logits = self.output(h)[:, 0, :, 0]
        e_hat = weighted_eight_point(xs[:, 0], torch.relu(torch.tanh(logits)))
        residuals = episym(xs[:, 0, :, :2], xs[:, 0, :, 2:], e_hat)
        return {"logits": [logits], "essential": e_hat, "residuals": residuals}

    @classmethod
    def from_tf_variables(cls, variables: Mapping[str, np.ndarray]) -> "CNeNet":
        """Build from the TF checkpoint's variables (name -> array), mapped by name.

        ``Optimization/*``, ``global_step`` and ``beta*_power`` are ignored. BN ``gamma``/``beta``
        (first-release checkpoints) must be 1/0 since the port has no affine BN. Returned in eval mode.
        """
        hidden = sorted(
            {int(m.group(1)) for k in variables if (m := re.match(r"Matchnet/hidden-(\d+)/", k))}
        )
        if hidden != list(range(len(hidden))) or not hidden:
            raise ValueError(f"expected Matchnet/hidden-0..K variables, found blocks {hidden}")
        w_in = variables.get("Matchnet/hidden-input/self-conv/weights")
        if w_in is None:
            raise KeyError("missing Matchnet/hidden-input/self-conv/weights")
        net = cls(depth=len(hidden), channels=int(np.shape(w_in)[-1]))

        def ignored(name: str) -> bool:
            return (
                name.startswith("Optimization/")
                or name == "global_step"
                or re.fullmatch(r"(.*/)?beta[12]_power", name) is not None
            )

        targets: dict[str, tuple[nn.Module, str]] = {}

        def conv_entries(scope: str, conv: nn.Conv2d) -> None:
            targets[f"{scope}/self-conv/weights"] = (conv, "weight")
            targets[f"{scope}/self-conv/biases"] = (conv, "bias")

        conv_entries("Matchnet/hidden-input", net.hidden_input)
        conv_entries("Matchnet/output", net.output)
        for i, block in enumerate(net.blocks):
            for j, layer in ((1, block.conv1), (2, block.conv2)):
                scope = f"Matchnet/hidden-{i}/conv-branch/conv{j}"
                conv_entries(scope, layer.conv)
                bn = f"{scope}/bn/batch_normalization"
                targets[f"{bn}/moving_mean"] = (layer.bn, "running_mean")
                targets[f"{bn}/moving_variance"] = (layer.bn, "running_var")
                targets[f"{bn}/gamma"] = (layer.bn, "gamma")
                targets[f"{bn}/beta"] = (layer.bn, "beta")

        used = {k for k in variables if not ignored(k)}
        unexpected = sorted(used - set(targets))
        required = {k for k in targets if not k.endswith(("/gamma", "/beta"))}
        missing = sorted(required - used)
        if missing or unexpected:
            raise KeyError(f"CNe TF variables do not fit: missing {missing[:10]}, unexpected {unexpected[:10]}")

        with torch.no_grad():
            for name in sorted(used):
                module, attr = targets[name]
                value = torch.as_tensor(np.asarray(variables[name], dtype=np.float32))
                if attr in ("gamma", "beta"):
                    expected = 1.0 if attr == "gamma" else 0.0
                    if not torch.allclose(value, torch.full_like(value, expected)):
                        raise ValueError(
                            f"{name} is not all {expected:g}: affine BN is not supported by this port"
                        )
                    continue
                if attr == "weight":
                    value = value.permute(3, 2, 0, 1)
                target = getattr(module, attr)
                if tuple(value.shape) != tuple(target.shape):
                    raise ValueError(f"{name}: shape {tuple(value.shape)} does not fit {tuple(target.shape)}")
                target.copy_(value)
        return net.eval()
