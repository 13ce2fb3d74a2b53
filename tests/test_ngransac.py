"""NG-RANSAC's released guidance networks (BSD 3-Clause, ``../shared/weights/ngransac/LICENSE``) as the ``cne``
matcher: strict loading, the forward pass against a transcription of the published one, a real Strecha pair."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import matchers
from matchers.nets.ngransac import NAMED_WEIGHTS, MissingNamedWeightsError, NGRansacNet, named_weights_path
from tests.conftest import SHARED, shared_path

WEIGHTS = SHARED / "weights" / "ngransac"
needs_weights = pytest.mark.skipif(not WEIGHTS.is_dir(), reason=f"{WEIGHTS} not found: these tests need NG-RANSAC's "
                                   "released .net files in ../shared/weights/ngransac (see its README.md)")


@pytest.fixture(autouse=True)
def released_files_here(monkeypatch):
    """The shared copies stand for the user's downloads (verified by their hashes all the same)."""
    monkeypatch.setenv("LOC_PIPELINE_WEIGHTS", str(WEIGHTS))


def published_forward(state: dict, x: torch.Tensor) -> torch.Tensor:
    """NG-RANSAC's ``CNNet.forward`` in eval mode, written out with functional ops on the state dict: x (B, 5, N, 1)
    → log probabilities (B, N)."""
    def bn(h, name):
        return F.batch_norm(h, state[f"{name}.running_mean"], state[f"{name}.running_var"], state[f"{name}.weight"],
                            state[f"{name}.bias"], training=False, eps=1e-5)

    h = F.relu(F.conv2d(x, state["p_in.weight"], state["p_in.bias"]))
    for i in range(12):
        res = h
        h = F.relu(bn(F.instance_norm(F.conv2d(h, state[f"{i}s0.weight"], state[f"{i}s0.bias"])), f"{i}s1"))
        h = F.relu(bn(F.instance_norm(F.conv2d(h, state[f"{i}s2.weight"], state[f"{i}s2.bias"])), f"{i}s3"))
        h = h + res
    log_probs = F.logsigmoid(F.conv2d(h, state["p_out.weight"], state["p_out.bias"])).view(x.shape[0], -1)
    return log_probs - torch.logsumexp(log_probs, dim=1, keepdim=True)


@needs_weights
@pytest.mark.parametrize("name", sorted(NAMED_WEIGHTS))
def test_released_networks_load_and_score_as_published(name):
    path = named_weights_path(name)
    state = torch.load(path, map_location="cpu", weights_only=True)
    assert len(state) == 172
    net = NGRansacNet.load_official(path)
    gen = torch.Generator().manual_seed(3)
    xs = torch.randn(2, 1, 700, 4, generator=gen) * 0.4
    ratios = torch.rand(2, 700, 1, generator=gen) * 0.3 + 0.7
    with torch.no_grad():
        out = net(xs, ratios)
        ref = published_forward(state, torch.cat([xs[:, 0], ratios], -1).permute(0, 2, 1)[..., None])
    torch.testing.assert_close(out["log_probs"], ref, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(out["log_probs"].exp().sum(1), torch.ones(2), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(out["logits"][0], ref + math.log(700), rtol=1e-4, atol=1e-4)
    assert out["log_probs"].std() > 0.1
    assert out["essential"].shape == (2, 3, 3) and out["residuals"].shape == (2, 700)


def test_a_missing_named_file_is_named_in_the_error(monkeypatch, tmp_path):
    monkeypatch.setenv("LOC_PIPELINE_WEIGHTS", str(tmp_path))
    monkeypatch.setenv("LOC_PIPELINE_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("LOC_PIPELINE_WEIGHTS_URL", "http://127.0.0.1:9")
    with pytest.raises(MissingNamedWeightsError, match="weights_e2e_E_rs_r0.80_.net"):
        named_weights_path("ngransac-rs-r0.80")
    with pytest.raises(MissingNamedWeightsError, match="ngransac-rs-r1.00"):
        named_weights_path("ngransac-rs-r2")


@needs_weights
def test_the_environment_folder_is_looked_in_first(monkeypatch, tmp_path):
    file = NAMED_WEIGHTS["ngransac-r1.00"]
    (tmp_path / file).write_bytes((WEIGHTS / file).read_bytes())
    monkeypatch.setenv("LOC_PIPELINE_WEIGHTS", str(tmp_path))
    assert named_weights_path("ngransac-r1.00") == tmp_path / file


@needs_weights
def test_the_matcher_takes_a_file_or_a_name_and_forces_the_ratio_cue():
    by_file = matchers.get("cne")({"weights": str(WEIGHTS / NAMED_WEIGHTS["ngransac-rs-r0.80"])})
    by_name = matchers.get("cne")({"weights": "ngransac-rs-r0.80"})
    for model in (by_file, by_name):
        assert isinstance(model.net, NGRansacNet) and model.side == ("ratio",)
    with pytest.raises(matchers.ConfigError, match="only side input is the ratio"):
        matchers.get("cne")({"weights": "ngransac-rs-r0.80", "side": ["ratio", "mutual"]})


@pytest.fixture(scope="module")
def fountain_pair(tmp_path_factory):
    """The extract stage's RootSIFT of two neighbouring fountain-P11 photos, their K and GT essential matrix."""
    import h5py

    from loc_pipeline import extract
    from loc_pipeline.datasets import strecha
    scene = shared_path("data", "strecha", "fountain-P11")
    views = {name.split("/")[-1]: (cam, pose) for name, cam, pose in strecha.load_scene(scene)}
    names = ["0004.jpg", "0005.jpg"]
    path = extract.main({"max_keypoints": 2048}, scene / "images", tmp_path_factory.mktemp("f") / "features.h5", names)
    with h5py.File(path, "r") as f:
        feats = [{k: torch.from_numpy(np.asarray(f[n][k][()], np.float32))[None] for k in f[n]} for n in names]
    (c0, p0), (c1, p1) = views[names[0]], views[names[1]]
    rel = p1 * p0.inverse()
    t = rel.translation / np.linalg.norm(rel.translation)
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return feats, c0.calibration_matrix(), c1.calibration_matrix(), tx @ rel.rotation.matrix()


@needs_weights
def test_matcher_end_to_end_on_a_real_pair_keeps_mostly_inliers(fountain_pair):
    from loc_pipeline.match import pair_inputs
    from matchers.candidates import nearest_neighbors
    from matchers.nets.geometry import episym
    from matchers.pruner import normalized_coordinates
    (f0, f1), K0, K1, E = fountain_pair
    data = pair_inputs(f0, f1, K0, K1)
    model = matchers.get("cne")({"weights": "ngransac-rs-r1.00", "ratio_threshold": None, "do_mutual_check": False})
    out = model(data)
    m = out["matches0"][0]
    kept = torch.nonzero(m >= 0).squeeze(1)
    x0, _ = normalized_coordinates(data, "0")
    x1, _ = normalized_coordinates(data, "1")
    every = torch.arange(len(m))
    nn = nearest_neighbors(data["descriptors0"], data["descriptors1"]).matches0[0]
    err_all = episym(x0[:, every], x1[:, nn], torch.as_tensor(E, dtype=torch.float32)[None])[0]
    err_kept = episym(x0[:, kept], x1[:, m[kept]], torch.as_tensor(E, dtype=torch.float32)[None])[0]
    assert 150 < len(kept) < 0.9 * len(m)
    precision_all, precision_kept = (float((e < 1e-4).float().mean()) for e in (err_all, err_kept))
    assert precision_kept > max(0.6, precision_all + 0.15), (precision_all, precision_kept)
    scores = out["matching_scores0"][0]
    assert torch.all((scores[kept] > 0.5) & (scores[kept] <= 1))
