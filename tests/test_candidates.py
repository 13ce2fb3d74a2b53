"""The one candidate function: hloc's nearest-neighbour semantics, side information, blocking, and every user of
the candidates (NN matcher, pruners, the dumps' stored rule, viz) keeping the same set."""
import numpy as np
import pytest
import torch

import matchers
from matchers.candidates import candidate_mask, nearest_neighbors, stored_candidate_mask
from matchers.training import data as tdata
from untrained import untrained


def unit(*columns):
    d = torch.zeros(128, len(columns))
    for j, entries in enumerate(columns):
        for axis, value in entries.items():
            d[axis, j] = value
    return torch.nn.functional.normalize(d, dim=0)[None]


def reverse_ratio_case():
    """a -> b passes its own ratio test (c is far) and b's nearest neighbour is a, but a2 is almost as near to b:
    b's ratio fails, so hloc's mutual NN-ratio rejects a -> b although a one-way ratio test + mutual would keep it."""
    desc0 = unit({0: 1.0, 3: 0.30}, {0: 1.0, 4: 0.32}, {5: 1.0})   # a, a2, far
    desc1 = unit({0: 1.0}, {1: 1.0})                                # b, c
    return desc0, desc1


def test_the_reverse_ratio_decides_with_the_mutual_check():
    desc0, desc1 = reverse_ratio_case()
    c = nearest_neighbors(desc0, desc1)
    assert c.matches0[0, 0] == 0 and c.matches0[0, 1] == 0
    assert bool(c.mutual[0, 0]) and not bool(c.mutual[0, 1])
    assert c.ratio0[0, 0] < 0.8 < c.ratio1[0, 0]
    assert not bool(candidate_mask(c, 0.8, None, mutual_check=True)[0, 0])
    assert bool(candidate_mask(c, 0.8, None, mutual_check=False)[0, 0]), "one-way ratio test only"
    assert bool(candidate_mask(c, None, None, mutual_check=True)[0, 0]), "mutual check only"


def test_side_information_is_what_it_says():
    torch.manual_seed(0)
    d0 = torch.nn.functional.normalize(torch.randn(2, 128, 50), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(2, 128, 40), dim=1)
    c = nearest_neighbors(d0, d1)
    sim = torch.einsum("bdn,bdm->bnm", d0, d1)
    dist = torch.sqrt(torch.clamp(2 - 2 * sim, min=0))
    two = dist.sort(dim=-1).values
    assert torch.equal(c.matches0, sim.argmax(-1))
    torch.testing.assert_close(c.ratio0, two[..., 0] / two[..., 1])
    torch.testing.assert_close(c.similarity, sim.max(-1).values)
    back = dist.transpose(1, 2).sort(dim=-1).values
    torch.testing.assert_close(c.ratio1, torch.gather(back[..., 0] / back[..., 1], 1, c.matches0))
    assert torch.equal(c.mutual, torch.gather(sim.argmax(1), 1, c.matches0) == torch.arange(50)[None])
    torch.testing.assert_close(c.distance, two[..., 0])


@pytest.mark.parametrize("block", [1, 7, 64, 4096])
def test_blocking_does_not_change_the_candidates(block):
    torch.manual_seed(1)
    d0 = torch.nn.functional.normalize(torch.randn(1, 128, 300), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(1, 128, 250), dim=1)
    ref, c = nearest_neighbors(d0, d1, block=300), nearest_neighbors(d0, d1, block=block)
    assert torch.equal(ref.matches0, c.matches0) and torch.equal(ref.mutual, c.mutual)
    for name in ("sq_dist0", "sq_dist1", "similarity"):
        # the GEMM of a block may round differently from the whole one: compare to a few ulps
        torch.testing.assert_close(getattr(c, name), getattr(ref, name), rtol=1e-5, atol=1e-6)


def test_one_keypoint_on_a_side_has_no_ratio():
    d0 = torch.nn.functional.normalize(torch.randn(1, 128, 5), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(1, 128, 1), dim=1)
    c = nearest_neighbors(d0, d1)
    assert torch.equal(c.matches0, torch.zeros(1, 5, dtype=torch.long))
    assert torch.equal(c.ratio0, torch.zeros(1, 5)), "no second neighbour: the ratio test cannot reject"
    assert int(c.mutual.sum()) == 1


def test_empty_images_are_refused():
    with pytest.raises(ValueError, match="keypoints in both images"):
        nearest_neighbors(torch.zeros(1, 128, 0), torch.zeros(1, 128, 3))


def test_distance_threshold_acts_on_the_l2_distance():
    desc0, desc1 = reverse_ratio_case()
    c = nearest_neighbors(desc0, desc1)
    d = float(c.distance[0, 0])
    assert bool(candidate_mask(c, None, d + 1e-4, mutual_check=False)[0, 0])
    assert not bool(candidate_mask(c, None, d - 1e-4, mutual_check=False)[0, 0])
    assert np.isclose(d, np.linalg.norm(desc0[0, :, 0].numpy() - desc1[0, :, 0].numpy()), atol=1e-6)


def test_identical_descriptors_have_ratio_zero_not_nan():
    d = torch.nn.functional.normalize(torch.randn(1, 128, 30, generator=torch.Generator().manual_seed(2)), dim=1)
    c = nearest_neighbors(d, d)
    assert torch.isfinite(c.ratio0).all() and torch.isfinite(c.ratio1).all()
    assert (c.ratio0 < 1e-3).all() and candidate_mask(c, 0.8).all()


@pytest.mark.parametrize("n0,n1", [(1, 6), (6, 1)])
def test_a_single_keypoint_turns_the_ratio_test_off_both_ways(n0, n1):
    """hloc drops the ratio test when an image has one keypoint, also for the neighbour looking back."""
    g = torch.Generator().manual_seed(4)
    d0 = torch.nn.functional.normalize(torch.randn(1, 16, n0, generator=g), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(1, 16, n1, generator=g), dim=1)
    c = nearest_neighbors(d0, d1)
    assert torch.equal(candidate_mask(c, 0.01, None, True), candidate_mask(c, None, None, True))
    assert int(candidate_mask(c, 0.01, None, True).sum()) == 1


def reverse_ratio_pairs():
    """``reverse_ratio_case`` plus a clean match d -> e: hloc keeps d -> e only; a one-way ratio test with the
    mutual check would also keep a -> b."""
    desc0, desc1 = reverse_ratio_case()
    desc0 = torch.cat([desc0, unit({6: 1.0})], -1)
    desc1 = torch.cat([desc1, unit({6: 1.0, 7: 0.1})], -1)
    return desc0, desc1


CONFS = [(0.8, True), (0.8, False), (None, True), (None, False)]


def candidate_pair_data(desc0, desc1):
    g = torch.Generator().manual_seed(0)
    return {"descriptors0": desc0, "descriptors1": desc1,
            "keypoints0": torch.rand(1, desc0.shape[-1], 2, generator=g) * 400,
            "keypoints1": torch.rand(1, desc1.shape[-1], 2, generator=g) * 400,
            "image_size0": torch.tensor([[640.0, 480.0]]), "image_size1": torch.tensor([[640.0, 480.0]])}


@pytest.mark.parametrize("ratio,mutual", CONFS)
def test_every_user_keeps_the_same_candidates_on_the_reverse_ratio_case(ratio, mutual):
    desc0, desc1 = reverse_ratio_pairs()
    c = nearest_neighbors(desc0, desc1)
    keep = candidate_mask(c, ratio, None, mutual)[0]
    assert bool(keep[3]) and bool(keep[0]) == (ratio is None or not mutual)
    expected = torch.where(keep, c.matches0[0], -1)
    data = candidate_pair_data(desc0, desc1)
    nn = matchers.get("nearest_neighbor")({"ratio_threshold": ratio, "do_mutual_check": mutual})(data)
    assert torch.equal(nn["matches0"][0], expected)
    for name in ("lecot", "oanet", "cne"):
        pruner = matchers.get(name)(untrained(name, ratio_threshold=ratio, do_mutual_check=mutual,
                                          small_input="nn", ransac=None)).eval()
        assert desc0.shape[-1] < pruner.net.min_points, "the pruner must pass its given set on unpruned"
        assert torch.equal(pruner(data)["matches0"][0], expected), name
        assert torch.equal(pruner.given(c)[0], keep), name
    stored = stored_candidate_mask(c.ratio0.numpy(), c.mutual.float().numpy(), c.ratio1.numpy(), ratio, mutual)
    np.testing.assert_array_equal(stored[0], keep.numpy())


@pytest.mark.parametrize("kind,ratio,mutual", [("ratio-mutual", 0.8, True), ("nn", None, False)])
def test_the_dump_rule_keeps_what_the_matcher_is_given(kind, ratio, mutual):
    desc0, desc1 = reverse_ratio_pairs()
    c = nearest_neighbors(desc0, desc1)
    n = desc0.shape[-1]
    pair = {"xs": np.zeros((1, n, 4), np.float32), "ratios": c.ratio0[0].numpy(), "ratios1": c.ratio1[0].numpy(),
            "mutuals": c.mutual[0].float().numpy()}
    np.testing.assert_array_equal(tdata.candidate_mask(pair, kind), candidate_mask(c, ratio, None, mutual)[0].numpy())


def test_a_dump_without_reverse_ratios_is_refused_by_name(tmp_path):
    import h5py
    path = tmp_path / "old_dump.h5"
    with h5py.File(path, "w") as f:
        for key in ("xs", "ratios", "mutuals"):
            f.create_group(key).create_dataset("0", data=np.zeros((4,), np.float32))
    with pytest.raises(ValueError, match="old_dump.h5 has no 'ratios1'.*re-dump"):
        tdata.check_candidates(path, "ratio-mutual")
    tdata.check_candidates(path, "nn")
    with pytest.raises(ValueError, match="re-dump"):
        tdata.candidate_mask({"xs": np.zeros((1, 4, 4)), "ratios": np.zeros(4), "mutuals": np.ones(4)}, "ratio-mutual")


@pytest.mark.parametrize("ratio,mutual", CONFS)
def test_viz_shows_the_candidates_the_pruner_is_given(ratio, mutual):
    pytest.importorskip("matplotlib")
    from loc_pipeline import viz
    desc0, desc1 = reverse_ratio_pairs()
    c = nearest_neighbors(desc0, desc1)
    data = candidate_pair_data(desc0, desc1)
    feats = tuple({"keypoints": data[f"keypoints{i}"], "descriptors": data[f"descriptors{i}"],
                   "scores": torch.ones(1, data[f"descriptors{i}"].shape[-1]), "image_size": data[f"image_size{i}"]}
                  for i in "01")
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pair = viz.PairData(("a.jpg", "b.jpg"), (None, None), feats, (K, K), (None, None))
    model = matchers.get("lecot")(untrained("lecot", ratio_threshold=ratio, do_mutual_check=mutual, ransac=None)).eval()
    keep = candidate_mask(c, ratio, None, mutual)[0].numpy()
    np.testing.assert_array_equal(viz.given_mask(model, pair), keep)
    stages = viz.lecot_stages(model, pair)
    np.testing.assert_array_equal(stages["masks"][0], keep)
    np.testing.assert_array_equal(stages["candidates"][:, 1], c.matches0[0].numpy())


def full_matrix(d0, d1):
    """The straightforward version: the whole similarity matrix and ``topk(2)`` along both of its dims."""
    sim = torch.einsum("bdn,bdm->bnm", d0, d1)
    rows, cols = sim.topk(2, dim=-1), sim.transpose(1, 2).topk(2, dim=-1)
    return sim, rows, cols


def assert_same_as_full_matrix(c, d0, d1):
    sim, rows, cols = full_matrix(d0, d1)
    assert torch.equal(c.matches0, rows.indices[..., 0])
    assert torch.equal(c.mutual, torch.gather(cols.indices[..., 0], 1, c.matches0) == torch.arange(d0.shape[-1]))
    # the kernel's block GEMM may round differently from the whole one on another CPU: compare to a few ulps
    torch.testing.assert_close(c.sq_dist0, 2 * (1 - rows.values), rtol=1e-5, atol=1e-6)
    back = torch.stack([torch.gather(cols.values[..., k], 1, c.matches0) for k in (0, 1)], -1)
    torch.testing.assert_close(c.sq_dist1, 2 * (1 - back), rtol=1e-5, atol=1e-6)


def hloc_matches(d0, d1, ratio):
    """hloc's ``nearest_neighbor`` decisions on the full matrix (topk both ways, ratio test each way, mutual check)."""
    sim = torch.einsum("bdn,bdm->bnm", d0, d1)

    def find_nn(s):
        top, idx = s.topk(2, dim=-1)
        dist = 2 * (1 - top)
        return torch.where(dist[..., 0] <= ratio ** 2 * dist[..., 1], idx[..., 0], -1)

    m0, m1 = find_nn(sim), find_nn(sim.transpose(1, 2))
    loop = torch.gather(m1, -1, m0.clamp(min=0))
    return torch.where((m0 > -1) & (loop == torch.arange(m0.shape[-1])), m0, -1)


@pytest.fixture(scope="module")
def strecha_descriptors(tmp_path_factory):
    """RootSIFT (4096 keypoints) of two Strecha fountain photos, as the extract stage writes them."""
    import h5py

    from loc_pipeline import extract
    from tests.conftest import shared_path
    images = shared_path("data", "strecha", "fountain-P11", "images")
    path = extract.main({"max_keypoints": 4096}, images, tmp_path_factory.mktemp("features") / "features.h5",
                        ["0000.jpg", "0002.jpg"])
    with h5py.File(path, "r") as f:
        return [torch.from_numpy(f[name]["descriptors"][()])[None].float() for name in ("0000.jpg", "0002.jpg")]


@pytest.mark.parametrize("block", [100, 1024, 4096])
def test_kernel_gives_the_full_matrix_candidates_on_real_features(strecha_descriptors, block):
    d0, d1 = strecha_descriptors
    assert d0.shape[-1] > 3000 and d1.shape[-1] > 3000
    for a, b in ((d0, d1), (d1, d0)):
        c = nearest_neighbors(a, b, block=block)
        assert_same_as_full_matrix(c, a, b)
        for ratio in (0.8, 0.9):
            kept = torch.where(candidate_mask(c, ratio, None, mutual_check=True), c.matches0, -1)
            hloc = hloc_matches(a, b, ratio)
            assert torch.equal(kept, hloc) and int((kept > -1).sum()) > 100


@pytest.mark.parametrize("n0,n1", [(1, 1), (1, 300), (17, 1), (255, 257), (300, 256), (16, 512), (33, 1000)])
def test_sizes_that_are_not_whole_chunks(n0, n1):
    torch.manual_seed(n0 * 1000 + n1)
    d0 = torch.nn.functional.normalize(torch.randn(1, 128, n0), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(1, 128, n1), dim=1)
    for block in (1, 16, 1024):
        c = nearest_neighbors(d0, d1, block=block)
        sim = torch.einsum("bdn,bdm->bnm", d0, d1)
        assert torch.equal(c.matches0, sim.argmax(-1))
        assert torch.equal(c.mutual, torch.gather(sim.argmax(1), 1, c.matches0) == torch.arange(n0)[None])
        assert torch.isinf(c.sq_dist0[..., 1]).all() == (n1 == 1)
        assert torch.isinf(c.sq_dist1[..., 1]).all() == (n0 == 1)
        if n0 > 1 and n1 > 1:
            assert_same_as_full_matrix(c, d0, d1)


def duplicates_case():
    """Image 1 holds the same descriptor at 5 and 300 (and 299 is the nearest of row 2 alone); image 0 holds the
    same descriptor at 1, 3 and 20 (one 16-row chunk, and another block at ``block`` 16), whose nearest neighbour
    is the pair 5 / 300."""
    torch.manual_seed(3)
    d0 = torch.nn.functional.normalize(torch.randn(1, 128, 40), dim=1)
    d1 = torch.nn.functional.normalize(torch.randn(1, 128, 400), dim=1)
    d1[..., 300] = d1[..., 5] = torch.nn.functional.normalize(d0[..., 1] + 0.2 * torch.randn(1, 128), dim=1)
    d0[..., 3] = d0[..., 20] = d0[..., 1]
    d1[..., 299] = d0[..., 2]
    return d0, d1


def test_ties_go_to_the_lowest_index():
    """``topk`` orders ties as it likes (torch 2.13 on CPU gave [3000, 10] for a row with its maximum at 10 and
    3000); the kernel picks the lowest index both ways, and a ratio test below 1 rejects every tied best, as in
    hloc."""
    d0, d1 = duplicates_case()
    for block in (1, 16, 1024):
        c = nearest_neighbors(d0, d1, block=block)
        assert c.matches0[0, [1, 3, 20]].tolist() == [5, 5, 5], "the lower of the tied columns"
        assert c.mutual[0, [1, 3, 20]].tolist() == [True, False, False], "column 5's tie goes to the lowest row"
        assert float(c.ratio0[0, 1]) == 1.0 and float(c.ratio1[0, 1]) == 1.0, "a tie is its own second best"
        assert float(c.ratio0[0, 3]) == 1.0
        assert int(c.matches0[0, 2]) == 299 and bool(c.mutual[0, 2])
        kept = candidate_mask(c, 0.8, None, mutual_check=True)
        assert not bool(kept[0, 1]) and not bool(kept[0, 3])
        assert torch.equal(torch.where(kept, c.matches0, -1), hloc_matches(d0, d1, 0.8))
        sim, rows, cols = full_matrix(d0, d1)
        torch.testing.assert_close(c.sq_dist0, 2 * (1 - rows.values), rtol=1e-5, atol=1e-6)
