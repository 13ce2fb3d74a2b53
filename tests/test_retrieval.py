"""VLAD retrieval: k-means, the descriptor's normalizations, caching, and top-K pairs on real features."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from loc_pipeline import retrieval
from loc_pipeline.io import read_pairs


def test_kmeans_finds_separated_clusters():
    g = torch.Generator().manual_seed(0)
    truth = torch.tensor([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    x = torch.cat([c + 0.3 * torch.randn(200, 2, generator=g) for c in truth])
    centres = retrieval.kmeans(x, 3, 10, seed=0)
    dist = torch.cdist(truth, centres).min(1).values
    assert (dist < 0.2).all(), centres
    with pytest.raises(ValueError, match="vocabulary_size"):
        retrieval.kmeans(x[:2], 3, 10, seed=0)


def test_vlad_is_unit_and_intra_normalized():
    g = torch.Generator().manual_seed(1)
    centres = torch.randn(4, 8, generator=g)
    desc = torch.randn(50, 8, generator=g)
    v = retrieval.vlad(desc, centres)
    assert v.shape == (32,) and torch.isclose(v.norm(), torch.tensor(1.0))
    blocks = v.reshape(4, 8).norm(dim=1)
    used = torch.bincount(retrieval.nearest_word(desc, centres), minlength=4) > 0
    assert torch.allclose(blocks[used], blocks[used][0].expand(int(used.sum())), atol=1e-6)
    assert retrieval.vlad(torch.zeros(0, 8), centres).abs().sum() == 0


def test_recall_at_k():
    pairs = [("q1", "a"), ("q1", "b"), ("q2", "c")]
    assert retrieval.recall_at_k(pairs, {"q1": {"b"}, "q2": {"d"}, "q3": set()}) == 0.5


def _features(path, names, rng, offsets):
    with h5py.File(path, "w") as f:
        for name, offset in zip(names, offsets):
            g = f.create_group(name)
            d = np.abs(rng.normal(size=(128, 200)) + offset[:, None]).astype(np.float32)
            g["descriptors"] = d / np.linalg.norm(d, axis=0)
            g["keypoints"] = rng.uniform(0, 100, size=(200, 2)).astype(np.float32)


def test_queries_retrieve_the_database_images_they_resemble(tmp_path):
    """Three 'places' with their own descriptor statistics: each query's top-2 come from its place."""
    rng = np.random.default_rng(0)
    places = [rng.normal(scale=2.0, size=128) for _ in range(3)]
    db = [f"db/{p}_{i}.jpg" for p in range(3) for i in range(3)]
    queries = [f"q/{p}.jpg" for p in range(3)]
    features = tmp_path / "features.h5"
    _features(features, db + queries, rng, [places[int(n.split("/")[1][0])] for n in db + queries])
    conf = {"vocabulary_size": 8, "descriptors_per_image": 100}
    out = retrieval.main(features, db, queries, tmp_path / "pairs.txt", conf, 2, tmp_path)
    pairs = read_pairs(out)
    assert len(pairs) == 6
    assert all(q.split("/")[1][0] == d.split("/")[1][0] for q, d in pairs), pairs
    vocab = list(tmp_path.glob("vlad-vocab-*.h5"))
    assert len(vocab) == 1
    stamp = vocab[0].stat().st_mtime_ns
    assert read_pairs(retrieval.main(features, db, queries, tmp_path / "pairs2.txt", conf, 2, tmp_path)) == pairs
    assert vocab[0].stat().st_mtime_ns == stamp, "the cached vocabulary must be reused"
    db_pairs = read_pairs(retrieval.main(features, db, db, tmp_path / "db.txt", conf, 2, tmp_path))
    assert all(a != b for a, b in db_pairs), "an image never retrieves itself"
