"""The one candidate function: hloc's nearest-neighbour semantics, side information, blocking."""
import numpy as np
import pytest
import torch

from matchers.candidates import candidate_mask, nearest_neighbors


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
