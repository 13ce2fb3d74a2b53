"""LeCoT / OANet / CNe modules: checkpoint layout, parameter counts, output contract, batching."""

import copy
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from matchers.nets import CNeNet, LeCoTNet, OANetNet, episym
from matchers.nets._checkpoint import CheckpointMismatchError
from matchers.nets.lecot import Attention

pytestmark = pytest.mark.numerics  # rerun under other kernels (tests/test_other_kernels.py)

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
KEYS_DIR = SHARED / "docs" / "checkpoint_keys"


@pytest.fixture(autouse=True, scope="module")
def _one_thread(single_thread):
    """Tiny tensors: threads only add contention on shared CPUs."""


def keys_file(name: str) -> Path:
    path = KEYS_DIR / name
    if not path.is_file():
        pytest.skip(f"../shared/docs not found ({path}); checkpoint key lists unavailable")
    return path


def read_key_list(name: str) -> list[tuple[str, tuple[int, ...], str]]:
    rows = []
    for line in keys_file(name).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        key, shape, kind = line.split("\t")
        rows.append((key.removeprefix("module."), tuple(int(s) for s in shape.strip("[]").split(",") if s.strip()), kind))
    return rows


def n_trainable(model: torch.nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def randomize_(model: torch.nn.Module, seed: int) -> torch.nn.Module:
    """Perturb every parameter and give BatchNorms non-trivial running statistics."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.mul_(1 + 0.2 * torch.randn(p.shape, generator=gen)).add_(0.01 * torch.randn(p.shape, generator=gen))
        for name, b in model.named_buffers():
            if name.endswith("running_mean"):
                b.copy_(0.2 * torch.randn(b.shape, generator=gen))
            elif name.endswith("running_var"):
                b.copy_(0.5 + torch.rand(b.shape, generator=gen))
            elif name.endswith("num_batches_tracked"):
                b.fill_(12345)
    return model


def random_xs(b: int, n: int, seed: int) -> torch.Tensor:
    return torch.randn(b, 1, n, 4, generator=torch.Generator().manual_seed(seed)) * 0.5


def official_checkpoint(model: torch.nn.Module, prefix: str) -> dict:
    return {
        "epoch": 500000,
        "state_dict": {prefix + k: v.clone() for k, v in model.state_dict().items()},
        "best_acc": 0.0,
        "optimizer": {},
    }


def same_up_to_sign(a: torch.Tensor, b: torch.Tensor, tol: float = 1e-5) -> bool:
    a, b = a.reshape(-1, 9), b.reshape(-1, 9)
    s = torch.sign((a * b).sum(-1, keepdim=True))
    return bool(torch.allclose(a, s * b, atol=tol))


@pytest.fixture(scope="module")
def lecot() -> LeCoTNet:
    torch.manual_seed(0)
    return randomize_(LeCoTNet(), 1).eval()


@pytest.fixture(scope="module")
def oanet() -> OANetNet:
    torch.manual_seed(0)
    return randomize_(OANetNet(), 2).eval()


# ---------------------------------------------------------------- checkpoint layout


@pytest.mark.parametrize(
    "name,factory",
    [("lecot.txt", LeCoTNet), ("oanet.txt", OANetNet), ("oanet_side2.txt", lambda: OANetNet(side_channels=2))],
)
def test_state_dict_matches_official_key_list(name, factory):
    expected = read_key_list(name)
    model = factory()
    got = [(k, tuple(v.shape)) for k, v in model.state_dict().items()]
    assert got == [(k, s) for k, s, _ in expected]
    params = {k for k, _ in model.named_parameters()}
    assert {k for k, _, kind in expected if kind == "param"} == params


def cne_tf_variables(seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for line in keys_file("cne_tf_vars.tsv").read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        name, dtype, shape, _ = line.split("\t")
        shape = tuple(int(s) for s in shape.strip("[]").split(",") if s.strip())
        if name.endswith("/gamma"):
            out[name] = np.ones(shape, dtype)
        elif name.endswith("/beta"):
            out[name] = np.zeros(shape, dtype)
        elif name.endswith("moving_variance"):
            out[name] = rng.uniform(0.5, 1.5, shape).astype(dtype)
        else:
            out[name] = (0.1 * rng.standard_normal(shape)).astype(dtype)
    return out


def cne_numpy_reference(v: dict[str, np.ndarray], xs: np.ndarray) -> np.ndarray:
    """The TF graph in NHWC with numpy: conv = x @ W[0, 0], context norm over axis 2, BN on moving stats."""

    def conv(x, scope):
        return x @ v[f"{scope}/self-conv/weights"][0, 0] + v[f"{scope}/self-conv/biases"]

    def bn_act(x, scope):
        x = (x - x.mean(axis=2, keepdims=True)) / np.sqrt(x.var(axis=2, keepdims=True) + 1e-3)
        bn = f"{scope}/bn/batch_normalization"
        x = (x - v[f"{bn}/moving_mean"]) / np.sqrt(v[f"{bn}/moving_variance"] + 1e-3)
        return np.maximum(x, 0)

    h = conv(xs.astype(np.float64), "Matchnet/hidden-input")
    for i in range(12):
        s = f"Matchnet/hidden-{i}/conv-branch"
        h = h + bn_act(conv(bn_act(conv(h, f"{s}/conv1"), f"{s}/conv1"), f"{s}/conv2"), f"{s}/conv2")
    return conv(h, "Matchnet/output")[:, 0, :, 0]


def test_cne_from_tf_variables_matches_numpy_graph():
    v = cne_tf_variables()
    net = CNeNet.from_tf_variables(v).eval()
    xs = random_xs(2, 20, 3)
    with torch.no_grad():
        out = net(xs)
    ref = cne_numpy_reference(v, xs.numpy())
    np.testing.assert_allclose(out["logits"][0].numpy(), ref, rtol=1e-4, atol=1e-4)
    assert out["essential"].shape == (2, 3, 3) and out["residuals"].shape == (2, 20)


def test_cne_from_tf_variables_is_strict():
    v = cne_tf_variables()
    gamma = next(k for k in v if k.endswith("/gamma"))
    with pytest.raises(ValueError, match="gamma"):
        CNeNet.from_tf_variables({**v, gamma: v[gamma] * 2})
    with pytest.raises(KeyError, match="missing"):
        CNeNet.from_tf_variables({k: a for k, a in v.items() if not k.endswith("conv2/self-conv/biases")})
    with pytest.raises(KeyError, match="unexpected"):
        CNeNet.from_tf_variables({**v, "Matchnet/extra/weights": np.zeros(1)})
    no_affine = {k: a for k, a in v.items() if not k.endswith(("/gamma", "/beta"))}
    CNeNet.from_tf_variables(no_affine)


def test_read_tf_checkpoint_without_tensorflow(monkeypatch):
    import sys

    from matchers.nets.cne_tf import read_tf_checkpoint

    monkeypatch.setitem(sys.modules, "tensorflow", None)
    with pytest.raises(ImportError, match=r"pip install \.\[tensorflow\]"):
        read_tf_checkpoint("models/models-best")


# ---------------------------------------------------------------- parameter counts


def test_parameter_counts():
    assert n_trainable(LeCoTNet()) == 3_743_318
    assert n_trainable(OANetNet()) == 2_472_538
    assert n_trainable(OANetNet(side_channels=2)) == 2_473_050
    assert n_trainable(CNeNet()) == 397_057


# ---------------------------------------------------------------- official checkpoints


def test_lecot_official_checkpoint_outputs(tmp_path, lecot):
    path = tmp_path / "model_best.pth"
    torch.save(official_checkpoint(lecot, "module."), path)
    net = LeCoTNet.load_official(path).eval()
    for k, v in lecot.state_dict().items():
        assert torch.equal(net.state_dict()[k], v), k

    B, N = 2, 64
    xs = random_xs(B, N, 4)
    ys = torch.rand(B, N, generator=torch.Generator().manual_seed(5)) * 2e-4
    with torch.no_grad():
        out = net(xs, ys)
        again = LeCoTNet.load_official(path).eval()(xs, ys)

    assert [tuple(t.shape) for t in out["logits"]] == [(B, N), (B, N), (B, N // 2), (B, N // 2), (B, N // 4)]
    assert out["essential"].shape == (B, 3, 3)
    assert out["residuals"].shape == (B, N)
    assert [tuple(t.shape) for t in out["indices"]] == [(B, N // 2), (B, N // 4)]
    assert out["weights8"].shape == (B, N // 4)
    idx1, idx2 = out["indices"]
    w0, w1, w0b, w1b, w2 = out["logits"]
    assert torch.equal(idx1, torch.sort(w1, dim=-1, descending=True).indices[:, : N // 2])
    local = torch.sort(w1b, dim=-1, descending=True).indices[:, : N // 4]
    assert torch.equal(idx2, torch.gather(idx1, 1, local))
    assert [torch.equal(a, b) for a, b in zip(out["labels"][:2], (ys, ys))] == [True, True]
    assert torch.equal(out["labels"][2], torch.gather(ys, 1, idx1))
    assert torch.equal(out["labels"][3], out["labels"][2])
    assert torch.equal(out["labels"][4], torch.gather(ys, 1, idx2))
    assert (out["weights8"] > 0).all()
    assert torch.allclose(out["weights8"].sum(-1), torch.ones(B), atol=1e-4)
    assert torch.allclose(torch.linalg.matrix_norm(out["essential"]), torch.ones(B))
    assert torch.allclose(out["residuals"], episym(xs[:, 0, :, :2], xs[:, 0, :, 2:], out["essential"]))
    for a, b in zip(out["logits"], again["logits"]):
        assert torch.equal(a, b)
    assert torch.equal(out["essential"], again["essential"])
    assert "labels" not in net(xs)


def test_lecot_load_official_variants(tmp_path, lecot):
    ck = official_checkpoint(lecot, "module.")
    bare = {k.removeprefix("module."): v for k, v in ck["state_dict"].items()}
    for obj in (ck, ck["state_dict"], bare, {"state_dict": bare}):
        net = LeCoTNet.load_official(obj)
        assert torch.equal(net.LeCoT_1.linear_2.weight, lecot.LeCoT_1.linear_2.weight)

    broken = dict(ck["state_dict"])
    broken.pop("module.LeCoT_1.embed_2.right.0.bias")
    broken["module.LeCoT_1.extra.weight"] = torch.zeros(1)
    path = tmp_path / "broken.pth"
    torch.save({**ck, "state_dict": broken}, path)
    with pytest.raises(CheckpointMismatchError) as err:
        LeCoTNet.load_official(path)
    msg = str(err.value)
    assert "broken.pth" in msg and "LeCoT_1.embed_2.right.0.bias" in msg and "LeCoT_1.extra.weight" in msg


def test_load_official_reads_numpy_scalars(tmp_path, oanet):
    ck = official_checkpoint(oanet, "")
    ck["best_acc"] = np.float64(0.5)
    path = tmp_path / "model_best.pth"
    torch.save(ck, path)
    OANetNet.load_official(path)


def test_oanet_official_checkpoint_outputs(tmp_path, oanet):
    path = tmp_path / "model_best.pth"
    torch.save(official_checkpoint(oanet, ""), path)
    B, N = 2, 48
    xs = random_xs(B, N, 6)
    net = OANetNet.load_official(path).eval()
    with torch.no_grad():
        out = net(xs)
        again = OANetNet.load_official(path).eval()(xs)
    assert [tuple(t.shape) for t in out["logits"]] == [(B, N), (B, N)]
    assert [tuple(t.shape) for t in out["essentials"]] == [(B, 3, 3), (B, 3, 3)]
    assert out["essential"] is out["essentials"][-1]
    assert torch.allclose(out["residuals"], episym(xs[:, 0, :, :2], xs[:, 0, :, 2:], out["essential"]))
    for a, b in zip(out["logits"] + out["essentials"], again["logits"] + again["essentials"]):
        assert torch.equal(a, b)


def test_oanet_side_channels():
    torch.manual_seed(0)
    net = randomize_(OANetNet(side_channels=2), 7).eval()
    loaded = OANetNet.load_official(official_checkpoint(net, ""))
    assert loaded.side_channels == 2
    xs = random_xs(1, 40, 8)
    sides = torch.rand(1, 40, 2)
    with torch.no_grad():
        assert torch.equal(net(xs, sides)["logits"][1], loaded(xs, sides)["logits"][1])
    with pytest.raises(ValueError, match="sides"):
        net(xs)
    with pytest.raises(CheckpointMismatchError):
        OANetNet.load_official(official_checkpoint(net, ""), side_channels=0)


# ---------------------------------------------------------------- batching, sizes, gradients


def test_batched_equals_single(lecot, oanet):
    """In float64, so that only a leak between samples, not rounding, could break equality.

    The relu(tanh) nets get a positive output bias so that every weight is non-zero and the
    eight-point null space is unique.
    """
    torch.manual_seed(0)
    cne = randomize_(CNeNet(), 3).eval()
    for net32, n in ((lecot, 64), (oanet, 40), (cne, 40)):
        net = copy.deepcopy(net32).double()
        with torch.no_grad():
            for name, p in net.named_parameters():
                if name.endswith("output.bias"):
                    p.add_(5.0)
        xs = random_xs(3, n, 9).double()
        with torch.no_grad():
            batched = net(xs)
            singles = [net(xs[i : i + 1]) for i in range(3)]
        for i, single in enumerate(singles):
            for a, b in zip(batched["logits"], single["logits"]):
                assert torch.allclose(a[i], b[0], atol=1e-10, rtol=1e-10), type(net).__name__
            assert same_up_to_sign(batched["essential"][i], single["essential"][0], 1e-10)
            assert torch.allclose(batched["residuals"][i], single["residuals"][0], rtol=1e-8, atol=1e-12)
            if "indices" in single:
                for a, b in zip(batched["indices"], single["indices"]):
                    assert torch.equal(a[i], b[0])


def test_minimum_number_of_correspondences(lecot, oanet):
    with torch.no_grad():
        out = lecot(random_xs(1, LeCoTNet.min_points, 0))
    assert out["logits"][-1].shape == (1, 8)
    assert int(31 * 0.5 * 0.5) < 8 and LeCoTNet.min_points == 32
    with pytest.raises(ValueError, match="at least 32"):
        lecot(random_xs(1, 31, 0))
    with pytest.raises(ValueError, match="at least 8"):
        oanet(random_xs(1, 7, 0))
    with pytest.raises(ValueError, match="at least 8"):
        CNeNet()(random_xs(1, 7, 0))
    with pytest.raises(ValueError, match=r"\(B, 1, N, 4\)"):
        lecot(torch.zeros(1, 64, 4))
    with torch.no_grad():
        assert oanet(random_xs(1, 8, 0))["logits"][0].shape == (1, 8)


def test_lecot_gradients_skip_unused_right_convs():
    torch.manual_seed(0)
    net = LeCoTNet().train()
    xs = random_xs(2, 32, 10)
    out = net(xs, torch.rand(2, 32))
    (sum(t.sum() for t in out["logits"]) + out["essential"].abs().sum()).backward()
    for name, p in net.named_parameters():
        if ".right." in name:
            assert p.grad is None, name
        else:
            assert p.grad is not None and torch.isfinite(p.grad).all(), name


def test_spatial_attention_uses_dim_scale():
    torch.manual_seed(0)
    att = Attention(128, heads=4, dim_head=32)
    x = torch.randn(2, 7, 128)
    q, k, v = (t.reshape(2, 7, 4, 32).transpose(1, 2) for t in att.to_qkv(x).chunk(3, -1))
    attn = ((q @ k.transpose(-1, -2)) * 128**-0.5).softmax(-1)
    ref = att.to_out((attn @ v).transpose(1, 2).reshape(2, 7, 128))
    assert torch.allclose(att(x), ref, atol=1e-5)
    assert not math.isclose(att.scale, 32**-0.5)
