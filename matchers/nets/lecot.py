"""LeCoT (Dai et al., SCIS 2024) as released: two pruning blocks of Spatial-Channel Fusion Transformers.

Module and parameter names reproduce the official checkpoint (``model/yfcc/model_best.pth``,
without the DataParallel ``module.`` prefix), including the unused ``right`` convs of the
ResNet blocks and the quirks listed in the spec: ``fc_ca*`` is the spatial attention and
``fc_sa*`` the channel attention, the spatial scale is ``128**-0.5``, the FFNs are shared
within a Transformer, and the final head reads the block's initial conv embedding.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ._checkpoint import load_strict, read_checkpoint
from .geometry import episym, weighted_eight_point
from .inputs import with_sides

__all__ = ["LeCoTNet", "clnet_eight_point_weights"]


def clnet_eight_point_weights(head: Tensor) -> Tensor:
    """CLNet/LeCoT eight-point weights from the 2-channel head: (B, 2, N, 1) -> (B, N).

    ``w = sigmoid(ch0) * exp(ch1)``, normalised to sum to one (``+1e-5``).
    """
    w = torch.exp(head[:, 1, :, 0]) * torch.sigmoid(head[:, 0, :, 0])
    return w / (w.sum(dim=-1, keepdim=True) + 1e-5)


class ResNetBlock(nn.Module):
    """CLNet ``ResNet_Block(pre=False)``: ``relu(left(x) + x)``; ``right`` exists only for the checkpoint."""

    def __init__(self, channels: int = 128):
        super().__init__()
        self.right = nn.Sequential(nn.Conv2d(channels, channels, 1))
        self.left = nn.Sequential(
            nn.Conv2d(channels, channels, 1),
            nn.InstanceNorm2d(channels),
            nn.BatchNorm2d(channels),
            nn.ReLU(),
            nn.Conv2d(channels, channels, 1),
            nn.InstanceNorm2d(channels),
            nn.BatchNorm2d(channels),
        )

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.left(x) + x)


class FeedForward(nn.Module):
    """``Linear -> GELU -> Linear`` on (B, T, C)."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, dim))

    def forward(self, x: Tensor) -> Tensor:
        return self.net(x)


class Attention(nn.Module):
    """Token-by-token multi-head self-attention (official name ``Attention``, used as ``fc_ca*``).

    The released scale is ``dim**-0.5`` with ``dim = 128``, not ``dim_head**-0.5``.
    ``scaled_dot_product_attention`` keeps memory linear in the number of tokens.
    """

    def __init__(self, dim: int = 128, heads: int = 4, dim_head: int = 32):
        super().__init__()
        self.heads = heads
        self.scale = dim**-0.5
        inner = heads * dim_head
        self.to_qkv = nn.Linear(dim, inner * 3, bias=False)
        self.to_out = nn.Sequential(nn.Linear(inner, dim))

    def forward(self, x: Tensor) -> Tensor:
        b, n, _ = x.shape
        q, k, v = (
            t.reshape(b, n, self.heads, -1).transpose(1, 2)
            for t in self.to_qkv(x).chunk(3, dim=-1)
        )
        out = F.scaled_dot_product_attention(q, k, v, scale=self.scale)
        return self.to_out(out.transpose(1, 2).reshape(b, n, -1))


class CAAttention(nn.Module):
    """Channel (d x d) attention per head, official ``CAAttention`` (used as ``fc_sa*``).

    q and k are L2-normalised over the tokens, scaled by a learnable per-head temperature;
    the result is projected and added to the module's input (the LayerNorm output).
    """

    def __init__(self, channels: int = 128, heads: int = 4):
        super().__init__()
        self.heads = heads
        self.temperature = nn.Parameter(torch.ones(heads, 1, 1))
        self.query_filter = nn.Conv2d(channels, channels, 1)
        self.key_filter = nn.Conv2d(channels, channels, 1)
        self.value_filter = nn.Conv2d(channels, channels, 1)
        self.project_out = nn.Conv2d(channels, channels, 1)

    @staticmethod
    def _pointwise(conv: nn.Conv2d, x: Tensor) -> Tensor:
        return F.linear(x, conv.weight.flatten(1), conv.bias)

    def forward(self, x: Tensor) -> Tensor:
        b, n, c = x.shape

        def heads(t: Tensor) -> Tensor:
            return t.transpose(1, 2).reshape(b, self.heads, c // self.heads, n)

        q = F.normalize(heads(self._pointwise(self.query_filter, x)), dim=-1)
        k = F.normalize(heads(self._pointwise(self.key_filter, x)), dim=-1)
        v = heads(self._pointwise(self.value_filter, x))
        attn = ((q @ k.transpose(-2, -1)) * self.temperature).softmax(dim=-1)
        out = (attn @ v).reshape(b, c, n).transpose(1, 2)
        return self._pointwise(self.project_out, out) + x


class Transformer(nn.Module):
    """Two spatial + channel attention pairs sharing ``ff0`` and ``ff1`` (official ``Transformer``)."""

    def __init__(self, dim: int = 128, heads: int = 4, dim_head: int = 32, mlp_dim: int = 128):
        super().__init__()
        self.fc_ca1 = nn.Sequential(nn.LayerNorm(dim), Attention(dim, heads, dim_head))
        self.fc_sa1 = nn.Sequential(nn.LayerNorm(dim), CAAttention(dim, heads))
        self.fc_ca2 = nn.Sequential(nn.LayerNorm(dim), Attention(dim, heads, dim_head))
        self.fc_sa2 = nn.Sequential(nn.LayerNorm(dim), CAAttention(dim, heads))
        self.ff0 = FeedForward(dim, mlp_dim)
        self.ff1 = FeedForward(dim, mlp_dim)

    def forward(self, x: Tensor) -> Tensor:
        x = x + self.ff0(self.fc_ca1(x))
        x = x + self.ff1(self.fc_sa1(x))
        x = x + self.ff0(self.fc_ca2(x))
        x = x + self.ff1(self.fc_sa2(x))
        return x


class TransM(nn.Module):
    """One Spatial-Channel Fusion Transformer unit on (B, C, N, 1), with a learned cls token."""

    def __init__(self, channels: int = 128, heads: int = 4, dim_head: int = 32, mlp_dim: int = 128):
        super().__init__()
        self.patch_to_embedding = nn.Linear(channels, channels)
        self.cls_token = nn.Parameter(torch.randn(1, 1, channels))
        self.transformer = Transformer(channels, heads, dim_head, mlp_dim)

    def forward(self, x: Tensor) -> Tensor:
        b = x.shape[0]
        tokens = self.patch_to_embedding(x[..., 0].transpose(1, 2))
        tokens = torch.cat([self.cls_token.expand(b, -1, -1), tokens], dim=1)
        tokens = self.transformer(tokens)
        return tokens[:, 1:].transpose(1, 2).unsqueeze(-1)


class LeCoTBlock(nn.Module):
    """One pruning module (official ``LeCoT_Block``): embed, 2+3 TransM, two scorers, keep ``int(N*sr)``."""

    def __init__(self, initial: bool, predict: bool, channels: int = 128, sampling_rate: float = 0.5,
                 side_channels: int = 0):
        super().__init__()
        self.predict = predict
        self.sr = sampling_rate
        in_channels = 4 + side_channels if initial else 6
        self.conv = nn.Sequential(
            nn.Conv2d(in_channels, channels, 1), nn.BatchNorm2d(channels), nn.ReLU(inplace=True)
        )
        self.l0 = nn.Sequential(*[TransM(channels) for _ in range(2)])
        self.l1 = nn.Sequential(*[TransM(channels) for _ in range(3)])
        self.embed_01 = nn.Sequential(ResNetBlock(channels))
        self.linear_01 = nn.Conv2d(channels, 1, 1)
        self.embed_1 = nn.Sequential(ResNetBlock(channels))
        layers: list[nn.Module] = []
        for cin, cout in ((channels, 64), (64, 16), (16, 4)):
            layers += [
                nn.Conv2d(cin, cout, 1),
                nn.InstanceNorm2d(cout, eps=1e-3),
                nn.BatchNorm2d(cout),
                nn.ReLU(),
            ]
        self.linear_1 = nn.Sequential(*layers, nn.Conv2d(4, 1, 1))
        if predict:
            self.embed_2 = ResNetBlock(channels)
            self.linear_2 = nn.Conv2d(channels, 2, 1)

    def forward(self, x: Tensor) -> dict[str, Any]:
        """x: (B, 1, N, C) -> scores, survivors' indices, and (predict only) E."""
        b, _, n, _ = x.shape
        out = self.conv(x.transpose(1, 3))
        x0 = self.l0(out)
        w0 = self.linear_01(self.embed_01(x0)).view(b, -1)
        x1 = self.l1(x0)
        w1 = self.linear_1(self.embed_1(x1)).view(b, -1)

        k = int(n * self.sr)
        w1_sorted, order = torch.sort(w1, dim=-1, descending=True)
        idx = order[:, :k]
        res: dict[str, Any] = {"w0": w0, "w1": w1, "idx": idx, "w1_ds": w1_sorted[:, :k]}
        with torch.no_grad():
            res["x_ds"] = torch.gather(x[:, 0, :, :4], 1, idx.unsqueeze(-1).expand(-1, -1, 4))
            res["w0_ds"] = torch.gather(w0, 1, idx)
        if self.predict:
            feats = torch.gather(out, 2, idx.view(b, 1, k, 1).expand(-1, out.shape[1], -1, -1))
            head = self.linear_2(self.embed_2(feats))
            res["w2"] = head[:, 0, :, 0]
            res["weights8"] = clnet_eight_point_weights(head)
            res["essential"] = weighted_eight_point(res["x_ds"], res["weights8"])
        return res


class LeCoTNet(nn.Module):
    """LeCoT correspondence pruner: N -> int(N/2) -> int(N/4) survivors, then a weighted eight-point.

    Input ``xs`` (B, 1, N, 4) calibrated ``[x1, y1, x2, y2]``. Inliers are decided afterwards on all
    N correspondences from ``residuals`` (official test: ``residuals < 1e-4``). ``side_channels`` > 0 adds
    side information (``matchers.side``) as extra input channels of the first block's embedding only: the
    project's extension, not in the official code (``docs/nets.md``).
    """

    min_points = 32

    def __init__(self, sampling_rate: float = 0.5, channels: int = 128, side_channels: int = 0):
        super().__init__()
        self.side_channels = side_channels
        self.LeCoT_0 = LeCoTBlock(initial=True, predict=False, channels=channels, sampling_rate=sampling_rate,
                                  side_channels=side_channels)
        self.LeCoT_1 = LeCoTBlock(initial=False, predict=True, channels=channels, sampling_rate=sampling_rate)

    def forward(self, xs: Tensor, ys: Tensor | None = None, sides: Tensor | None = None) -> dict[str, Any]:
        """Run both pruning modules.

        Args:
            xs: (B, 1, N, 4) correspondences, N >= ``min_points``.
            ys: optional (B, N) ground-truth epipolar distances; pruned alongside for the loss.
            sides: (B, N, S) side information, required iff the net has S = ``side_channels`` > 0.

        Returns:
            dict with ``logits`` [w0 (B,N), w1 (B,N), w0' (B,N/2), w1' (B,N/2), w2 (B,N/4)],
            ``essential`` (B,3,3), ``residuals`` (B,N) (no grad), ``indices`` [idx1 (B,N/2),
            idx2 (B,N/4)] into the original N, ``weights8`` (B,N/4), and ``labels``
            [y, y, y1, y1, y2] when ``ys`` is given.
        """
        if xs.dim() != 4 or xs.shape[1] != 1 or xs.shape[3] != 4:
            raise ValueError(f"xs must be (B, 1, N, 4), got {tuple(xs.shape)}")
        b, _, n, _ = xs.shape
        if n < self.min_points:
            raise ValueError(
                f"LeCoTNet needs at least {self.min_points} correspondences "
                f"(two halvings must leave 8 for the eight-point solver), got {n}"
            )
        if ys is not None and ys.shape != (b, n):
            raise ValueError(f"ys must be (B, N) = {(b, n)}, got {tuple(ys.shape)}")

        s0 = self.LeCoT_0(with_sides(xs, sides, self.side_channels))
        side = torch.stack(
            [torch.relu(torch.tanh(s0["w0_ds"])), torch.relu(torch.tanh(s0["w1_ds"]))], dim=-1
        ).detach()
        x_ = torch.cat([s0["x_ds"], side], dim=-1).unsqueeze(1)
        s1 = self.LeCoT_1(x_)

        with torch.no_grad():
            residuals = episym(xs[:, 0, :, :2], xs[:, 0, :, 2:], s1["essential"])
        idx1 = s0["idx"]
        idx2 = torch.gather(idx1, 1, s1["idx"])
        res: dict[str, Any] = {
            "logits": [s0["w0"], s0["w1"], s1["w0"], s1["w1"], s1["w2"]],
            "essential": s1["essential"],
            "residuals": residuals,
            "indices": [idx1, idx2],
            "weights8": s1["weights8"],
        }
        if ys is not None:
            with torch.no_grad():
                y1 = torch.gather(ys, 1, idx1)
                y2 = torch.gather(y1, 1, s1["idx"])
            res["labels"] = [ys, ys, y1, y1, y2]
        return res

    @classmethod
    def load_official(
        cls,
        path_or_state: str | os.PathLike | Mapping[str, Any],
        map_location: str | torch.device = "cpu",
        trusted: bool = False,
    ) -> "LeCoTNet":
        """Build the net from an official checkpoint (path, ``{'state_dict': ...}`` or bare state_dict).

        The ``module.`` prefix is stripped; keys and shapes are checked strictly; ``side_channels`` is read
        from the first embedding. Returned in eval mode.
        """
        state, source = read_checkpoint(path_or_state, map_location, trusted)
        first = state.get("LeCoT_0.conv.0.weight")
        net = cls(side_channels=int(first.shape[1]) - 4 if first is not None else 0)
        load_strict(net, state, source)
        return net.eval()
