"""Side information (matchers.side) and wide candidates: channel layout, the nets' extra inputs, checkpoints that
record their cues, the trainer's widening of an input embedding, and a wide-candidate pruner keeping planted
inliers that the 0.8 ratio test throws away."""
import math

import numpy as np
import pytest
import torch

import matchers
from matchers.base import ConfigError
from matchers.nets import CNeNet, LeCoTNet, OANetNet
from matchers.presets import NN_RATIO_CANDIDATES
from matchers.pruner import SideMismatchError
from matchers.side import candidate_quantities, num_channels, side_channels
from matchers.training.train import load_init

ALL = ["ratio", "mutual", "scale", "orientation"]


def quantities(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    s0, s1 = torch.rand(n, generator=g) + 0.5, torch.rand(n, generator=g) + 0.5
    o0, o1 = 360 * torch.rand(n, generator=g), 360 * torch.rand(n, generator=g)
    return candidate_quantities(torch.rand(n, generator=g), torch.rand(n, generator=g) > 0.5, s0, s1, o0, o1), \
        (s0, s1, o0, o1)


def test_channels_follow_the_named_order_and_orientation_is_cos_sin():
    q, (s0, s1, o0, o1) = quantities()
    out = side_channels(ALL, q)
    assert out.shape == (6, 5) and num_channels(ALL) == 5
    assert torch.equal(out[:, 0], q["ratio"]) and torch.equal(out[:, 1], q["mutual"])
    assert torch.allclose(out[:, 2], torch.log(s1 / s0), atol=1e-6)
    diff = torch.deg2rad(o1 - o0)
    assert torch.allclose(out[:, 3], torch.cos(diff), atol=1e-5) and torch.allclose(out[:, 4], torch.sin(diff), atol=1e-5)
    assert torch.equal(side_channels(["mutual", "ratio"], q), out[:, [1, 0]])
    assert side_channels([], q) is None


def test_unknown_repeated_or_unavailable_cues_are_refused():
    q, _ = quantities()
    with pytest.raises(ConfigError, match="unknown side cue 'depth'"):
        side_channels(["depth"], q)
    with pytest.raises(ConfigError, match="named twice"):
        side_channels(["ratio", "ratio"], q)
    with pytest.raises(ValueError, match="scale.*log_scale"):
        side_channels(["scale"], {"ratio": q["ratio"], "mutual": q["mutual"]})
    with pytest.raises(ConfigError, match="lecot.side"):
        matchers.get("lecot")({"weights": "random", "side": ["colour"]})


@pytest.mark.parametrize("factory", [lambda s: LeCoTNet(side_channels=s), lambda s: CNeNet(side_channels=s),
                                     lambda s: OANetNet(side_channels=s)])
def test_nets_take_side_channels_at_their_first_layer(factory):
    torch.manual_seed(0)
    net = factory(5).eval()
    xs, sides = torch.rand(2, 1, 64, 4) - 0.5, torch.rand(2, 64, 5)
    with torch.no_grad():
        out = net(xs, sides=sides)
    assert out["logits"][0].shape[0] == 2 and out["essential"].shape == (2, 3, 3)
    with pytest.raises(ValueError, match="sides must be"):
        net(xs)
    with pytest.raises(ValueError, match="sides must be"):
        net(xs, sides=sides[..., :4])
    with pytest.raises(ValueError, match="side_channels=0"):
        factory(0)(xs, sides=sides)


def test_a_checkpoint_records_its_cues_and_the_matcher_reads_them(tmp_path):
    torch.manual_seed(0)
    net = LeCoTNet(side_channels=num_channels(ALL))
    path = tmp_path / "checkpoint.pth"
    torch.save({"state_dict": net.state_dict(), "side": ALL, "iteration": 3}, path)
    m = matchers.get("lecot")({"weights": str(path), "prosac_order": "decision"})
    assert m.side == tuple(ALL) and m.net.side_channels == 5
    assert {"scales0", "oris1"} <= set(m.required_inputs)
    with pytest.raises(SideMismatchError, match="5 side-information channels.*need 2"):
        matchers.get("lecot")({"weights": str(path), "side": ["ratio", "mutual"], "prosac_order": "decision"})
    bundled = matchers.get("lecot")({})
    assert bundled.side == tuple(ALL) and bundled.net.side_channels == 5
    ratio = matchers.get("lecot")({**NN_RATIO_CANDIDATES, "prosac_order": "decision"})
    assert ratio.side == () and ratio.net.side_channels == 0


def test_an_exported_checkpoint_keeps_its_cues_for_the_matcher(tmp_path):
    from matchers.training.export import export
    torch.manual_seed(0)
    net = OANetNet(side_channels=num_channels(ALL))
    torch.save({"state_dict": net.state_dict(), "side": ALL, "iteration": 3}, tmp_path / "checkpoint.pth")
    assert export(tmp_path / "checkpoint.pth", tmp_path / "small.pth")["side"] == list(ALL)
    m = matchers.get("oanet")({"weights": str(tmp_path / "small.pth")})
    assert m.side == tuple(ALL) and m.net.side_channels == 5


def test_oanet_reads_an_official_side_information_checkpoint_as_ratio_and_mutual(tmp_path):
    torch.manual_seed(0)
    net = OANetNet(side_channels=2)
    path = tmp_path / "model_best.pth"
    torch.save({"epoch": 1, "state_dict": {"module." + k: v for k, v in net.state_dict().items()}}, path)
    m = matchers.get("oanet")({"weights": str(path)})
    assert m.side == ("ratio", "mutual")
    xs = torch.rand(1, 1, 50, 4) - 0.5
    q = {"ratio": torch.rand(1, 50), "mutual": torch.rand(1, 50) > 0.5}
    with torch.no_grad():
        expected = net.eval()(xs, torch.stack([q["ratio"], q["mutual"].float()], -1))["logits"][-1]
    assert torch.allclose(m.prune(xs, q).score, expected, atol=1e-6)


def test_widened_initial_weights_start_as_the_network_they_came_from():
    torch.manual_seed(0)
    old = LeCoTNet().eval()
    new = LeCoTNet(side_channels=5)
    load_init(new, old.state_dict(), "old.pth")
    new.eval()
    xs, sides = torch.rand(1, 1, 80, 4) - 0.5, torch.rand(1, 80, 5)
    with torch.no_grad():
        a, b = old(xs), new(xs, sides=sides)
    assert torch.allclose(a["logits"][1], b["logits"][1], atol=1e-5)
    assert torch.allclose(a["residuals"], b["residuals"], atol=1e-6)


def planted_pair(seed=0):
    """Two calibrated views of 400 points: 150 distinctive inliers, 100 inliers with a look-alike distractor in
    image 1 (ratio ~0.87: the 0.8 test throws them away, the wide 0.95 keeps them), 150 outliers on both sides."""
    rng = np.random.default_rng(seed)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    ang = math.radians(8)
    R = np.array([[math.cos(ang), 0, math.sin(ang)], [0, 1, 0], [-math.sin(ang), 0, math.cos(ang)]])
    t = np.array([-1.0, 0.05, 0.1])
    n_good, n_amb, n_out = 150, 100, 150
    P = np.c_[rng.uniform(-3, 3, n_good + n_amb), rng.uniform(-2, 2, n_good + n_amb), rng.uniform(6, 12, n_good + n_amb)]

    def project(X):
        x = (K @ X.T).T
        return x[:, :2] / x[:, 2:] - 0.5

    k0 = project(P)
    k1 = project((R @ P.T).T + t) + rng.normal(0, 0.3, (len(P), 2))
    d = rng.normal(size=(len(P), 128))
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def offset(scale):
        u = rng.normal(size=d.shape)
        return scale * u / np.linalg.norm(u, axis=1, keepdims=True)

    d0, d1 = d.copy(), d + offset(0.1)
    decoy = d[n_good:] + offset(0.1 / 0.87)[n_good:]
    decoy_k = rng.uniform([0, 0], [640, 480], (n_amb, 2))
    out0, out1 = rng.uniform([0, 0], [640, 480], (n_out, 2)), rng.uniform([0, 0], [640, 480], (n_out, 2))
    kp0 = np.r_[k0, out0]
    kp1 = np.r_[k1, decoy_k, out1]
    desc0 = np.r_[d0, rng.normal(size=(n_out, 128))]
    desc1 = np.r_[d1, decoy, rng.normal(size=(n_out, 128))]
    desc0 /= np.linalg.norm(desc0, axis=1, keepdims=True)
    desc1 /= np.linalg.norm(desc1, axis=1, keepdims=True)
    data = {"keypoints0": torch.tensor(kp0, dtype=torch.float32)[None],
            "keypoints1": torch.tensor(kp1, dtype=torch.float32)[None],
            "descriptors0": torch.tensor(desc0.T, dtype=torch.float32)[None],
            "descriptors1": torch.tensor(desc1.T, dtype=torch.float32)[None],
            "image_size0": torch.tensor([[640.0, 480.0]]), "image_size1": torch.tensor([[640.0, 480.0]]),
            "K0": torch.tensor(K, dtype=torch.float32)[None], "K1": torch.tensor(K, dtype=torch.float32)[None]}
    scales = rng.uniform(2, 8, len(P))
    oris = rng.uniform(0, 360, len(P))
    data["scales0"] = torch.tensor(np.r_[scales, rng.uniform(2, 8, n_out)], dtype=torch.float32)[None]
    data["oris0"] = torch.tensor(np.r_[oris, rng.uniform(0, 360, n_out)], dtype=torch.float32)[None]
    data["scales1"] = torch.tensor(np.r_[scales * 1.05, rng.uniform(2, 8, n_amb + n_out)], dtype=torch.float32)[None]
    data["oris1"] = torch.tensor(np.r_[(oris + 3) % 360, rng.uniform(0, 360, n_amb + n_out)], dtype=torch.float32)[None]
    return data, n_good, n_amb


@pytest.mark.parametrize("name", ["lecot", "oanet", "cne"])
def test_a_wide_candidate_pruner_keeps_planted_inliers_beyond_ratio_08(name):
    """The bundled wide-candidate files (side information: ratio, mutual, scale and orientation changes), the
    network's decision alone (no post-step)."""
    data, n_good, n_amb = planted_pair()
    ambiguous = np.arange(n_good, n_good + n_amb)
    nn_ratio = matchers.get("nearest_neighbor")({"ratio_threshold": 0.8, "do_mutual_check": True})(data)
    kept_nn = nn_ratio["matches0"][0].numpy()
    assert (kept_nn[:n_good] == np.arange(n_good)).mean() > 0.9, "NN-ratio keeps the distinctive inliers"
    assert (kept_nn[ambiguous] == ambiguous).sum() == 0, "and none of the look-alike ones"
    wide = matchers.get(name)({"ransac": None})(data)["matches0"][0].numpy()
    kept_amb = (wide[ambiguous] == ambiguous).sum()
    assert kept_amb >= n_amb // 2, f"the wide-candidate pruner kept only {kept_amb} of {n_amb} look-alike inliers"
    true = np.r_[np.arange(n_good + n_amb), np.full(150, -2)]
    kept = wide > -1
    assert (wide[kept] == true[kept]).mean() > 0.9, "what it keeps is mostly right"
