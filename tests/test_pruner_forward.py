"""The pruners' forward gathers every pair's candidates at once; it must give exactly the matches of the
straightforward loop (one pair at a time: ``nonzero``, index, stack, scatter), on real features."""
from __future__ import annotations

import pytest
import torch

import matchers
from matchers.candidates import nearest_neighbors
from matchers.presets import PAPER_RULES, PRESETS
from matchers.pruner import normalized_coordinates

IMAGES = ("0000.jpg", "0001.jpg", "0003.jpg")


def reference_forward(model, data: dict) -> dict:
    """The pruner's forward written pair by pair, as it was before the candidates were gathered in one go."""
    d0, d1 = data["descriptors0"], data["descriptors1"]
    b, n0 = d0.shape[0], d0.shape[-1]
    matches0 = torch.full((b, n0), -1, dtype=torch.long)
    scores0 = torch.zeros((b, n0))
    cands = nearest_neighbors(d0, d1)
    keep, nn = model.given(cands), cands.matches0
    quantities = model.quantities(data, cands)
    x0, _ = normalized_coordinates(data, "0")
    x1, _ = normalized_coordinates(data, "1")
    groups: dict[int, list] = {}
    for k in range(b):
        idx = torch.nonzero(keep[k]).squeeze(1)
        j = nn[k, idx]
        if len(idx) >= model.net.min_points:
            groups.setdefault(len(idx), []).append((k, idx, j))
        elif len(idx) and model.conf["small_input"] == "nn":
            matches0[k, idx] = j
            scores0[k, idx] = 0.5
    for group in groups.values():
        xs = torch.stack([torch.cat([x0[k, idx], x1[k, j]], dim=-1) for k, idx, j in group])[:, None]
        pruned = model.prune(xs.float(), {key: torch.stack([q[k, idx] for k, idx, _ in group])
                                          for key, q in quantities.items()})
        for g, (k, idx, j) in enumerate(group):
            inlier, confidence = pruned.inliers[g], pruned.confidence[g]
            matches0[k, idx[inlier]] = j[inlier]
            scores0[k, idx] = torch.where(inlier, confidence, torch.zeros_like(confidence))
    return {"matches0": matches0, "matching_scores0": scores0}


@pytest.fixture(scope="module")
def fountain(tmp_path_factory):
    """SIFT (1024 keypoints) of three Strecha fountain photos with their intrinsics, as matcher inputs."""
    from loc_pipeline import extract
    from loc_pipeline.datasets.strecha import load_scene
    from loc_pipeline.match import FeatureCache
    from tests.conftest import shared_path
    scene = shared_path("data", "strecha", "fountain-P11")
    path = extract.main({"max_keypoints": 1024}, scene / "images", tmp_path_factory.mktemp("f") / "features.h5",
                        list(IMAGES))
    calibration = {name.split("/")[-1]: cam.calibration_matrix() for name, cam, _ in load_scene(scene)}
    cache = FeatureCache(path)
    features = {name: cache(name) for name in IMAGES}
    cache.close()
    return features, calibration


def batch(fountain, pairs, calibrated=True) -> dict:
    from loc_pipeline.match import collate, pair_inputs
    features, calibration = fountain
    return collate([pair_inputs(features[a], features[b], *((calibration[a], calibration[b]) if calibrated
                                                             else (None, None))) for a, b in pairs])


def same(model, data):
    ours, ref = model(data), reference_forward(model, data)
    assert torch.equal(ours["matches0"], ref["matches0"])
    assert torch.equal(ours["matching_scores0"], ref["matching_scores0"])
    return ours


LECOT_RATIO = {k: v for k, v in PRESETS["lecot-ratio"].items() if k != "name"}


@pytest.mark.parametrize("name,conf,calibrated", [("lecot", {}, True), ("lecot", LECOT_RATIO, True),
                                                  ("oanet", PAPER_RULES, True),
                                                  ("oanet", {"weights": "random", "side": ["ratio", "mutual"],
                                                             "ransac": None}, False)])
def test_forward_gives_the_loop_s_matches_on_real_features(fountain, single_thread, name, conf, calibrated):
    torch.manual_seed(0)
    model = matchers.get(name)(dict(conf)).eval()
    pairs = [(IMAGES[0], IMAGES[1]), (IMAGES[1], IMAGES[2]), (IMAGES[0], IMAGES[1])]
    out = same(model, batch(fountain, pairs, calibrated))
    assert int((out["matches0"] > -1).sum()) > 100


@pytest.mark.parametrize("small_input", ["nn", "none"])
def test_pairs_with_too_few_candidates_are_decided_as_the_loop_does(fountain, single_thread, small_input):
    model = matchers.get("oanet")({"small_input": small_input}).eval()
    data = batch(fountain, [(IMAGES[0], IMAGES[1]), (IMAGES[0], IMAGES[2])])
    counts = model.given(nearest_neighbors(data["descriptors0"], data["descriptors1"])).sum(1)
    model.net.min_points = int(counts.max())
    assert int(counts.min()) < model.net.min_points
    out = same(model, data)
    assert (int((out["matches0"][1] > -1).sum()) > 0) == (small_input == "nn")
