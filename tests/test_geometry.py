"""Closed-form checks of matchers.nets.geometry."""

import math

import numpy as np
import pytest
import torch

from matchers.nets.geometry import (
    _eight_point_rows,
    episym,
    episym_np,
    essential_from_pose,
    essential_np,
    normalize_keypoints,
    pseudo_intrinsics,
    skew,
    skew_np,
    weighted_eight_point,
)

pytestmark = pytest.mark.numerics  # rerun under other kernels (tests/test_other_kernels.py)


@pytest.fixture(autouse=True, scope="module")
def _one_thread(single_thread):
    """Tiny tensors: threads only add contention on shared CPUs."""


def random_rotation(gen: torch.Generator, dtype=torch.float64, max_angle: float = 0.5) -> torch.Tensor:
    axis = torch.nn.functional.normalize(torch.randn(3, generator=gen, dtype=dtype), dim=0)
    angle = max_angle * torch.rand((), generator=gen, dtype=dtype)
    return torch.linalg.matrix_exp(skew(angle * axis))


def random_scene(n: int, seed: int, dtype=torch.float64):
    """Noise-free calibrated correspondences (1, n, 4) of a random pose, and its E (3, 3)."""
    gen = torch.Generator().manual_seed(seed)
    R = random_rotation(gen, dtype)
    t = torch.randn(3, generator=gen, dtype=dtype) * 0.5
    X1 = torch.rand(n, 3, generator=gen, dtype=dtype) * torch.tensor([4.0, 4.0, 3.0], dtype=dtype)
    X1 = X1 + torch.tensor([-2.0, -2.0, 3.0], dtype=dtype)
    X2 = X1 @ R.T + t
    x1 = X1[:, :2] / X1[:, 2:]
    x2 = X2[:, :2] / X2[:, 2:]
    return torch.cat([x1, x2], dim=-1)[None], essential_from_pose(R, t)


def abs_cos(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    a, b = a.reshape(-1, 9), b.reshape(-1, 9)
    return ((a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))).abs()


@pytest.mark.parametrize("dtype,tol", [(torch.float64, 1e-12), (torch.float32, 1e-4)])
def test_eight_point_recovers_essential(dtype, tol):
    xs, E = random_scene(50, seed=1)
    E_hat = weighted_eight_point(xs.to(dtype), torch.ones(1, 50, dtype=dtype))
    assert E_hat.shape == (1, 3, 3)
    assert abs_cos(E_hat.double(), E) > 1 - tol
    assert torch.allclose(E_hat.reshape(-1).norm(), torch.tensor(1.0, dtype=dtype))


def test_eight_point_ignores_zero_weight_outliers():
    xs, E = random_scene(40, seed=2)
    gen = torch.Generator().manual_seed(3)
    outliers = torch.randn(1, 60, 4, generator=gen, dtype=torch.float64)
    w = torch.cat([torch.rand(1, 40, generator=gen, dtype=torch.float64) + 0.1, torch.zeros(1, 60, dtype=torch.float64)], 1)
    E_hat = weighted_eight_point(torch.cat([xs, outliers], 1), w)
    assert abs_cos(E_hat, E) > 1 - 1e-12


def test_eight_point_is_batched():
    scenes = [random_scene(30, seed=s) for s in range(4)]
    xs = torch.cat([s[0] for s in scenes])
    gen = torch.Generator().manual_seed(0)
    xs = xs + 1e-4 * torch.randn(xs.shape, generator=gen, dtype=xs.dtype)
    w = torch.rand(4, 30, generator=gen, dtype=xs.dtype)
    batched = weighted_eight_point(xs, w)
    single = torch.cat([weighted_eight_point(xs[i : i + 1], w[i : i + 1]) for i in range(4)])
    assert torch.allclose(abs_cos(batched, single), torch.ones(4, dtype=xs.dtype), atol=1e-12)
    for i, (_, E) in enumerate(scenes):
        assert abs_cos(batched[i], E) > 0.99


def test_eight_point_row_layout_matches_epipolar_constraint():
    gen = torch.Generator().manual_seed(4)
    xs = torch.randn(1, 9, 4, generator=gen, dtype=torch.float64)
    E = torch.randn(3, 3, generator=gen, dtype=torch.float64)
    x1h = torch.cat([xs[0, :, :2], torch.ones(9, 1, dtype=torch.float64)], 1)
    x2h = torch.cat([xs[0, :, 2:], torch.ones(9, 1, dtype=torch.float64)], 1)
    assert torch.allclose(_eight_point_rows(xs)[0] @ E.reshape(9), ((x2h @ E) * x1h).sum(-1))


def test_eight_point_rejects_bad_shapes():
    with pytest.raises(ValueError):
        weighted_eight_point(torch.zeros(1, 1, 10, 4), torch.ones(1, 10))
    with pytest.raises(ValueError):
        weighted_eight_point(torch.zeros(1, 10, 4), torch.ones(1, 9))


def test_episym_hand_computed():
    # E = [[1,2,0],[0,1,0],[0,0,1]], x1 = (1,1), x2 = (2,0):
    # E x1h = (3,1,1), E^T x2h = (2,4,1), x2h^T E x1h = 7
    # d = 49 * (1/(9+1) + 1/(4+16)) = 7.35
    E = torch.tensor([[[1.0, 2.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]], dtype=torch.float64)
    # E = [t]_x for t = (1,0,0): x1 = (0,0), x2 = (0,1): E x1h = (0,-1,0), E^T x2h = (0,1,-1), x2^T E x1 = -1, d = 2
    Et = skew(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))
    x1 = torch.tensor([[[1.0, 1.0]]], dtype=torch.float64)
    x2 = torch.tensor([[[2.0, 0.0]]], dtype=torch.float64)
    assert torch.allclose(episym(x1, x2, E), torch.tensor([[7.35]], dtype=torch.float64))
    assert torch.allclose(
        episym(torch.zeros(1, 1, 2, dtype=torch.float64), torch.tensor([[[0.0, 1.0]]], dtype=torch.float64), Et),
        torch.tensor([[2.0]], dtype=torch.float64),
    )
    assert torch.allclose(episym(x1, x2, E.reshape(1, 9)), torch.tensor([[7.35]], dtype=torch.float64))


def test_episym_zero_on_true_matches_and_denominator_guard():
    xs, E = random_scene(20, seed=5)
    d = episym(xs[..., :2], xs[..., 2:], E[None])
    assert d.shape == (1, 20) and d.abs().max() < 1e-20
    assert torch.isfinite(episym(torch.zeros(1, 3, 2), torch.zeros(1, 3, 2), torch.zeros(1, 3, 3))).all()


def test_skew_and_essential_from_pose():
    gen = torch.Generator().manual_seed(6)
    t, v = torch.randn(2, 5, 3, generator=gen, dtype=torch.float64)
    assert torch.allclose((skew(t) @ v[..., None])[..., 0], torch.linalg.cross(t, v))
    R = random_rotation(gen)
    E1 = essential_from_pose(R, t[0])
    assert torch.allclose(E1, essential_from_pose(R, 7.5 * t[0]))
    assert torch.allclose(torch.linalg.matrix_norm(E1), torch.tensor(math.sqrt(2.0), dtype=torch.float64))
    assert essential_from_pose(R.expand(5, 3, 3), t).shape == (5, 3, 3)


def test_numpy_twins_match_the_torch_functions():
    """The dumps' labels (numpy) and the networks' residuals (torch) are one definition: float64 agreement."""
    gen = torch.Generator().manual_seed(8)
    R, t = random_rotation(gen), torch.randn(3, generator=gen, dtype=torch.float64)
    np.testing.assert_allclose(skew_np(t.numpy()), skew(t).numpy(), rtol=0, atol=0)
    np.testing.assert_allclose(skew_np(t.numpy()[:, None]) @ [1.0, 2.0, 3.0], np.cross(t.numpy(), [1.0, 2.0, 3.0]),
                               rtol=1e-12)
    E = essential_np(R.numpy(), t.numpy())
    assert np.linalg.norm(E) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(E * math.sqrt(2.0), essential_from_pose(R, t).numpy(), rtol=1e-12, atol=1e-15)
    x = torch.randn(1, 30, 4, generator=gen, dtype=torch.float64)
    d = episym(x[..., :2], x[..., 2:], torch.from_numpy(E)[None])[0].numpy()
    np.testing.assert_allclose(episym_np(x[0, :, :2].numpy(), x[0, :, 2:].numpy(), E), d, rtol=1e-12)
    assert np.all(np.isfinite(episym_np(np.zeros((3, 2)), np.zeros((3, 2)), np.zeros((3, 3)))))


def test_normalize_keypoints_with_pseudo_intrinsics():
    K = pseudo_intrinsics(640, 480)
    assert torch.allclose(K, torch.tensor([[639.0, 0, 319.5], [0, 639.0, 239.5], [0, 0, 1]]))
    kp = torch.tensor([[319.5, 239.5], [958.5, 239.5], [319.5, 878.5]])
    assert torch.allclose(normalize_keypoints(kp, K), torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]))
    K2 = torch.tensor([[[500.0, 0, 10], [0, 250.0, 20], [0, 0, 1]]]).expand(2, 3, 3)
    out = normalize_keypoints(torch.tensor([[[510.0, 270.0]]]).expand(2, 1, 2), K2)
    assert torch.allclose(out, torch.tensor([[[1.0, 1.0]]]).expand(2, 1, 2))
