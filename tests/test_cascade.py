"""The cascade and the candidate cap (matchers.cascade): a settled pair keeps exactly NN-ratio's matches, the network
sees only the others, the cap keeps the lowest ratios, and the match stage records, resumes and batches as for
every matcher."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

import matchers
from loc_pipeline import config, extract, match, pairs
from matchers.candidates import nearest_neighbors
from matchers.cascade import cap_candidates, inlier_counts, nn_ratio_matches
from matchers.pruner import normalized_coordinates

ROOT = Path(__file__).resolve().parents[1]


def test_the_cap_keeps_the_lowest_ratios_lower_index_first():
    keep = torch.tensor([[True, True, False, True, True, True], [True, False, False, False, False, True]])
    ratio = torch.tensor([[0.9, 0.2, 0.1, 0.5, 0.2, 0.7], [0.3, 0.1, 0.1, 0.1, 0.1, 0.2]])
    capped = cap_candidates(keep, ratio, 3)
    assert capped.tolist() == [[False, True, False, True, True, False], [True, False, False, False, False, True]]
    assert torch.equal(cap_candidates(keep, ratio, None), keep) and torch.equal(cap_candidates(keep, ratio, 5), keep)


@pytest.fixture(scope="module")
def town(small_town, tmp_path_factory) -> tuple[Path, Path]:
    """Features of five database images of the small town (the CLI's extraction at 2048 keypoints), their ten
    pairs."""
    out = tmp_path_factory.mktemp("cascade")
    image_dir = small_town / "images_upright"
    names = sorted(str(p.relative_to(image_dir)) for p in (image_dir / "db").glob("*.jpg"))[:5]
    conf = config.load(overrides=["extract.max_keypoints=2048"])["extract"]
    features = extract.main({k: v for k, v in conf.items() if k != "backend"}, image_dir, out / "features.h5", names)
    return features, pairs.exhaustive(out / "pairs.txt", names)


def pair_data(features: Path, pairs_path: Path) -> list[dict]:
    cache = match.FeatureCache(features)
    try:
        return [match.pair_inputs(cache(a), cache(b)) for a, b in match.read_pairs(pairs_path)]
    finally:
        cache.close()


def nn_ratio_inliers(data: dict) -> int:
    """What the cascade counts on one pair: PROSAC's inliers among NN-ratio's matches."""
    cands = nearest_neighbors(data["descriptors0"], data["descriptors1"])
    x0, _ = normalized_coordinates(data, "0")
    x1, _ = normalized_coordinates(data, "1")
    return inlier_counts(nn_ratio_matches(cands)[0], cands.ratio0, x0, x1, "prosac", 1e-3)[0]


@pytest.fixture(scope="module")
def threshold(town) -> int:
    """A T between the pairs' inlier counts, so that some pairs are settled and some are not."""
    counts = sorted({nn_ratio_inliers(d) for d in pair_data(*town)} - {0})
    assert len(counts) >= 2, counts
    return counts[len(counts) // 2]


def test_settled_pairs_keep_nn_ratios_matches_and_only_the_others_reach_the_network(town, threshold, tmp_path):
    features, pairs_path = town
    model = matchers.build("oanet", cascade_inliers=threshold)
    given = []
    prune = model.prune
    model.prune = lambda xs, quantities=None: given.append(xs.shape[0]) or prune(xs, quantities)
    nn = matchers.build("NN-ratio")
    settled = 0
    for data in pair_data(features, pairs_path):
        out, ref = model(data), nn(data)
        if nn_ratio_inliers(data) >= threshold:
            settled += 1
            assert not out["network"][0]
            assert torch.equal(out["matches0"], ref["matches0"])
            assert torch.equal(out["matching_scores0"], ref["matching_scores0"])
        else:
            candidates = int(model.given(nearest_neighbors(data["descriptors0"], data["descriptors1"])).sum())
            assert bool(out["network"][0]) == (candidates >= model.net.min_points)
    assert 0 < settled < 10 and sum(given) == 10 - settled, "the network ran on exactly the unsettled pairs"


def test_the_stage_records_the_share_and_batches_the_unsettled_pairs(town, threshold, tmp_path):
    """Batched, the pairs that reach the network are the same and the settled ones keep the same matches (the
    network's own batched and single kernels round differently, tests/test_bench.py)."""
    features, pairs_path = town
    conf = config.load(matcher="lecot", overrides=[f"matcher.cascade_inliers={threshold}",
                                                   "matcher.max_candidates=256"])["matcher"]
    one = match.main(conf, pairs_path, features, tmp_path / "one.h5")
    four = match.main(conf, pairs_path, features, tmp_path / "four.h5", batch_size=4)
    share = match.network_share(one)
    assert share == match.network_share(four) and 0 < share["network"] < share["pairs"] == 10
    with h5py.File(one) as a, h5py.File(four) as b:
        for k in (f"{g}/{p}" for g in a for p in a[g]):
            assert a[k]["matches0"].attrs["network"] == b[k]["matches0"].attrs["network"], k
            if not a[k]["matches0"].attrs["network"]:
                np.testing.assert_array_equal(a[k]["matches0"][()], b[k]["matches0"][()], k)
    assert match.network_share(match.main(config.load(matcher="NN-ratio")["matcher"], pairs_path, features,
                                          tmp_path / "nn.h5")) is None


KILLED = """
import sys
from loc_pipeline import config, match
conf = config.load(matcher="oanet", overrides=["matcher.cascade_inliers={t}"])["matcher"]
match.main(conf, "{pairs}", "{features}", sys.argv[1])
"""


def test_a_killed_cascade_resumes_to_the_clean_file(town, threshold, tmp_path):
    features, pairs_path = town
    script = KILLED.format(t=threshold, pairs=pairs_path, features=features)
    clean = tmp_path / "clean.h5"
    subprocess.run([sys.executable, "-c", script, str(clean)], check=True, capture_output=True, cwd=ROOT)
    killed = tmp_path / "killed.h5"
    env = {**os.environ, "LOC_PIPELINE_KILL_AT": "match:4"}
    done = subprocess.run([sys.executable, "-c", script, str(killed)], capture_output=True, env=env, cwd=ROOT)
    assert done.returncode == -9 and not killed.exists()
    subprocess.run([sys.executable, "-c", script, str(killed)], check=True, capture_output=True, cwd=ROOT)
    with h5py.File(clean) as a, h5py.File(killed) as b:
        keys = sorted(f"{g}/{p}" for g in a for p in a[g])
        assert keys == sorted(f"{g}/{p}" for g in b for p in b[g])
        for k in keys:
            np.testing.assert_array_equal(a[k]["matches0"][()], b[k]["matches0"][()], k)
            assert a[k]["matches0"].attrs["network"] == b[k]["matches0"].attrs["network"], k


@pytest.mark.parametrize("key,bad", [("cascade_inliers", 0), ("max_candidates", -3), ("cascade_inliers", 2.5)])
def test_bad_values_are_refused_by_name(key, bad):
    with pytest.raises(matchers.ConfigError, match=key):
        matchers.build("oanet", **{key: bad})


def test_the_cap_bounds_what_the_network_is_given(town):
    data = pair_data(*town)[0]
    model = matchers.build("lecot", max_candidates=100)
    cands = nearest_neighbors(data["descriptors0"], data["descriptors1"])
    full = matchers.build("lecot").given(cands)
    capped = model.given(cands)
    assert int(full.sum()) > 100 and int(capped.sum()) == 100 and not (capped & ~full).any()
    ratios = cands.ratio0[0]
    assert ratios[capped[0]].max() <= ratios[full[0] & ~capped[0]].min()


