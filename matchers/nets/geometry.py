"""Two-view geometry of the correspondence pruners: the networks, their losses and the training labels.

Small typed functions on batched tensors, and beside them the numpy versions (``*_np``, float64, one pair)
that label training dumps on the CPU, so that a network's residual and a dump's label are one definition.
Coordinates are calibrated (intrinsics-normalised) unless stated otherwise; ``E`` maps image-1 points to
epipolar lines in image 2, ``x2h^T E x1h = 0``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = [
    "weighted_eight_point",
    "episym",
    "skew",
    "essential_from_pose",
    "normalize_keypoints",
    "pseudo_intrinsics",
    "skew_np",
    "essential_np",
    "episym_np",
]


def _eight_point_rows(xs: Tensor) -> Tensor:
    """Rows ``X_i`` with ``X_i . vec(E) = x2h^T E x1h`` for row-major ``vec``: (B,N,4) -> (B,N,9)."""
    x1, y1, x2, y2 = xs.unbind(-1)
    return torch.stack(
        [x2 * x1, x2 * y1, x2, y2 * x1, y2 * y1, y2, x1, y1, torch.ones_like(x1)],
        dim=-1,
    )


def weighted_eight_point(xs: Tensor, weights: Tensor) -> Tensor:
    """Differentiable weighted eight-point solver, as in CNe/OANet/CLNet/LeCoT.

    Args:
        xs: (B, N, 4) correspondences ``[x1, y1, x2, y2]``.
        weights: (B, N) non-negative per-correspondence weights.

    Returns:
        (B, 3, 3) unit-Frobenius-norm ``E``: the eigenvector of the smallest
        eigenvalue of ``X^T diag(w) X`` reshaped row-major. As released, no
        rank-2 projection and no Hartley normalisation are applied. The sign is
        arbitrary. On the CPU each sample is solved on its own (2-D ``mm`` and
        ``eigh``), so its E is bit-identical whatever it is batched with; other
        devices keep one batched ``eigh``.
    """
    if xs.dim() != 3 or xs.shape[-1] != 4:
        raise ValueError(f"xs must be (B, N, 4), got {tuple(xs.shape)}")
    if weights.shape != xs.shape[:2]:
        raise ValueError(f"weights must be (B, N) = {tuple(xs.shape[:2])}, got {tuple(weights.shape)}")
    X = _eight_point_rows(xs)
    wX = weights.unsqueeze(-1) * X
    if xs.device.type == "cpu" and X.shape[0] > 0:
        e = torch.stack([torch.linalg.eigh(X[i].T @ wX[i])[1][:, 0] for i in range(X.shape[0])])
    else:
        e = torch.linalg.eigh(X.transpose(1, 2) @ wX)[1][..., 0]
    e = e / torch.linalg.norm(e, dim=-1, keepdim=True)
    return e.reshape(-1, 3, 3)


def episym(x1: Tensor, x2: Tensor, E: Tensor) -> Tensor:
    """Squared symmetric epipolar distance (the ``batch_episym`` of the released code).

    ``d = (x2h^T E x1h)^2 (1/((E x1h)_0^2 + (E x1h)_1^2 + 1e-15)
    + 1/((E^T x2h)_0^2 + (E^T x2h)_1^2 + 1e-15))``.

    Args:
        x1: (B, N, 2) points in image 1.
        x2: (B, N, 2) points in image 2.
        E: (B, 3, 3) essential or fundamental matrix (also accepted as (B, 9), row-major).

    Returns:
        (B, N) distances.
    """
    E = E.reshape(-1, 3, 3)
    x1h = torch.cat([x1, torch.ones_like(x1[..., :1])], dim=-1)
    x2h = torch.cat([x2, torch.ones_like(x2[..., :1])], dim=-1)
    Ex1 = x1h @ E.transpose(1, 2)
    Etx2 = x2h @ E
    x2Ex1 = (x2h * Ex1).sum(-1)
    return x2Ex1**2 * (
        1.0 / (Ex1[..., 0] ** 2 + Ex1[..., 1] ** 2 + 1e-15)
        + 1.0 / (Etx2[..., 0] ** 2 + Etx2[..., 1] ** 2 + 1e-15)
    )


def skew(t: Tensor) -> Tensor:
    """Cross-product matrix ``[t]_x`` with ``[t]_x v = t x v``: (..., 3) -> (..., 3, 3)."""
    t1, t2, t3 = t.unbind(-1)
    z = torch.zeros_like(t1)
    return torch.stack([z, -t3, t2, t3, z, -t1, -t2, t1, z], dim=-1).reshape(*t.shape[:-1], 3, 3)


def essential_from_pose(R: Tensor, t: Tensor) -> Tensor:
    """``E = [t/|t|]_x R`` for the relative pose ``x_cam2 = R x_cam1 + t``.

    Args:
        R: (..., 3, 3) relative rotation.
        t: (..., 3) relative translation (any non-zero scale).

    Returns:
        (..., 3, 3) essential matrix.
    """
    t = t / torch.linalg.norm(t, dim=-1, keepdim=True)
    return skew(t) @ R


def normalize_keypoints(kpts: Tensor, K: Tensor) -> Tensor:
    """Pixel to calibrated coordinates, ``((u - cx)/fx, (v - cy)/fy)`` (skew ignored).

    Args:
        kpts: (..., N, 2) pixel coordinates.
        K: (..., 3, 3) intrinsics broadcastable to the batch dimensions of ``kpts``.

    Returns:
        (..., N, 2) normalised coordinates.
    """
    f = torch.stack([K[..., 0, 0], K[..., 1, 1]], dim=-1).unsqueeze(-2)
    c = torch.stack([K[..., 0, 2], K[..., 1, 2]], dim=-1).unsqueeze(-2)
    return (kpts - c) / f


def pseudo_intrinsics(
    width: int | float,
    height: int | float,
    dtype: torch.dtype = torch.float32,
    device: torch.device | str | None = None,
) -> Tensor:
    """Intrinsics for uncalibrated images, CLNet demo convention: (3, 3).

    ``c = ((w-1)/2, (h-1)/2)`` and ``f = max(w-1, h-1)``. This matches keypoints in
    hloc's convention where pixel centres lie on integer coordinates.
    """
    f = float(max(width - 1, height - 1))
    return torch.tensor(
        [[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]],
        dtype=dtype,
        device=device,
    )


def skew_np(t: np.ndarray) -> np.ndarray:
    """``[t]_x`` of one 3-vector in float64, the numpy twin of :func:`skew`: (3,) or (3, 1) -> (3, 3)."""
    t = np.asarray(t, dtype=np.float64).reshape(3)
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def essential_np(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``E = [t]_x R`` scaled to unit Frobenius norm (float64), the essential matrix of a dump pair's pose."""
    E = skew_np(t) @ np.asarray(R, dtype=np.float64).reshape(3, 3)
    return E / max(np.linalg.norm(E), 1e-12)


def episym_np(x1: np.ndarray, x2: np.ndarray, E: np.ndarray) -> np.ndarray:
    """:func:`episym` of one pair in float64, the dumps' GT label: (N, 2), (N, 2), (3, 3) -> (N,)."""
    n = len(x1)
    x1h = np.concatenate([x1, np.ones((n, 1))], 1).astype(np.float64)
    x2h = np.concatenate([x2, np.ones((n, 1))], 1).astype(np.float64)
    E = np.asarray(E, dtype=np.float64).reshape(3, 3)
    Ex1 = x1h @ E.T
    Etx2 = x2h @ E
    num = np.sum(x2h * Ex1, 1) ** 2
    return num * (1.0 / (Ex1[:, 0] ** 2 + Ex1[:, 1] ** 2 + 1e-15) + 1.0 / (Etx2[:, 0] ** 2 + Etx2[:, 1] ** 2 + 1e-15))
