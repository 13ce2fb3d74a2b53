"""nearest_neighbor against a brute-force reference of hloc's semantics."""
import numpy as np
import pytest
import torch

import matchers
from matchers.base import ConfigError

pytestmark = pytest.mark.numerics  # rerun under other kernels (tests/test_other_kernels.py)


def brute_force(d0, d1, ratio, distance, mutual):
    dist = np.linalg.norm(d0.T[:, None] - d1.T[None], axis=-1)

    def one_way(D):
        m = np.full(D.shape[0], -1)
        for i, row in enumerate(D):
            order = np.argsort(row)
            ok = True
            if ratio and D.shape[1] > 1 and D.shape[0] > 1:
                ok &= row[order[0]] <= ratio * row[order[1]]
            if distance:
                ok &= row[order[0]] <= distance
            m[i] = order[0] if ok else -1
        return m

    m0 = one_way(dist)
    if mutual:
        m1 = one_way(dist.T)
        m0 = np.array([j if j > -1 and m1[j] == i else -1 for i, j in enumerate(m0)])
    return m0


@pytest.mark.parametrize("ratio,distance,mutual", [(None, None, True), (0.8, None, True), (0.9, None, False),
                                                   (None, 0.7, True), (0.8, 0.9, False)])
def test_matches_brute_force(ratio, distance, mutual):
    rng = np.random.default_rng(1)
    d0 = rng.normal(size=(16, 40))
    d0 /= np.linalg.norm(d0, axis=0)
    d1 = np.concatenate([d0[:, :25] + 0.3 * rng.normal(size=(16, 25)), rng.normal(size=(16, 20))], 1)
    d1 /= np.linalg.norm(d1, axis=0)
    model = matchers.get("nearest_neighbor")({"ratio_threshold": ratio, "distance_threshold": distance,
                                              "do_mutual_check": mutual})
    out = model({"descriptors0": torch.from_numpy(d0)[None].float(), "descriptors1": torch.from_numpy(d1)[None].float()})
    np.testing.assert_array_equal(out["matches0"][0].numpy(), brute_force(d0, d1, ratio, distance, mutual))
    assert out["matches0"].shape == (1, 40) and out["matching_scores0"].shape == (1, 40)


@pytest.mark.parametrize("n0,n1", [(0, 5), (5, 0), (1, 5), (5, 1)])
def test_degenerate_sizes(n0, n1):
    model = matchers.get("nearest_neighbor")({"ratio_threshold": 0.8})
    out = model({"descriptors0": torch.randn(1, 8, n0), "descriptors1": torch.randn(1, 8, n1)})
    assert out["matches0"].shape == (1, n0)
    assert ((out["matches0"] >= -1) & (out["matches0"] < max(n1, 1))).all()


def test_unknown_conf_key_lists_valid_keys():
    with pytest.raises(ConfigError, match="ratio_threshold"):
        matchers.get("nearest_neighbor")({"ratio": 0.8})


def test_registry_lists_matchers():
    assert "nearest_neighbor" in matchers.available()
    with pytest.raises(ConfigError, match="available"):
        matchers.get("superglue")


def hloc_reference(d0, d1, ratio, distance, mutual):
    """hloc's ``nearest_neighbor._forward`` on the full similarity matrix (its ``find_nn`` and ``mutual_check``)."""
    sim = torch.einsum("bdn,bdm->bnm", d0, d1)

    def find_nn(s):
        top, ind = s.topk(2 if ratio else 1, dim=-1)
        dist = 2 * (1 - top)
        mask = torch.ones(ind.shape[:-1], dtype=torch.bool)
        if ratio:
            mask &= dist[..., 0] <= (ratio ** 2) * dist[..., 1]
        if distance:
            mask &= dist[..., 0] <= distance ** 2
        return torch.where(mask, ind[..., 0], -1), torch.where(mask, (top[..., 0] + 1) / 2, 0)

    m0, s0 = find_nn(sim)
    if mutual:
        m1, _ = find_nn(sim.transpose(1, 2))
        loop = torch.gather(m1, -1, m0.clamp(min=0))
        m0 = torch.where((m0 > -1) & (loop == torch.arange(m0.shape[-1])), m0, -1)
    return m0, s0


@pytest.mark.slow
@pytest.mark.parametrize("ratio,distance,mutual", [(0.8, None, True), (0.8, None, False), (None, None, True),
                                                   (0.9, 0.7, True)])
def test_real_sift_matches_are_hlocs(strecha_dir, ratio, distance, mutual):
    """SIFT of two fountain images (2048 keypoints, so the candidates are computed in two blocks): hloc's matches.
    A candidate may only differ where its ratio or distance lies within float rounding of a threshold."""
    from loc_pipeline import extract
    from matchers.candidates import nearest_neighbors
    images = sorted((strecha_dir / "fountain-P11" / "images").iterdir())[3:5]
    conf = {**extract.DEFAULT_CONF, "max_keypoints": 2048}
    d0, d1 = (torch.from_numpy(extract.extract_image(p, conf)["descriptors"]).float()[None] for p in images)
    assert d0.shape[-1] > 1024 and d1.shape[-1] > 1024
    model = matchers.get("nearest_neighbor")({"ratio_threshold": ratio, "distance_threshold": distance,
                                              "do_mutual_check": mutual})
    out = model({"descriptors0": d0, "descriptors1": d1})
    m0, s0 = hloc_reference(d0, d1, ratio, distance, mutual)
    c = nearest_neighbors(d0, d1)
    near = torch.zeros_like(c.mutual)
    for value, threshold in ((c.ratio0, ratio), (c.ratio1, ratio), (c.distance, distance)):
        if threshold:
            near |= (value - threshold).abs() < 1e-5
    differ = out["matches0"] != m0
    assert not (differ & ~near).any() and int((m0 > -1).sum()) > 100
    torch.testing.assert_close(out["matching_scores0"][~differ], s0[~differ], rtol=0, atol=1e-6)
