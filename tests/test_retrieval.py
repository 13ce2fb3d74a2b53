"""VLAD retrieval: k-means, the descriptor's normalizations, caching, and top-K pairs on real features."""
from __future__ import annotations

import h5py
import numpy as np
import pytest
import torch

from loc_pipeline import retrieval
from loc_pipeline.formats.io import read_pairs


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
    assert (tmp_path / "vlad-60b14f75.h5").exists(), "the descriptors keep the file name outputs folders hold"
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


def test_a_moved_outputs_folder_resumes_retrieval(tmp_path):
    """Every stage resumes in a copied or moved folder: the descriptors' provenance names the features file, not
    where it lay."""
    import shutil

    rng = np.random.default_rng(1)
    names = [f"db/{i}.jpg" for i in range(4)] + ["q/0.jpg"]
    (tmp_path / "run").mkdir()
    _features(tmp_path / "run" / "features.h5", names, rng, [rng.normal(size=128) for _ in names])
    conf = {"vocabulary_size": 4, "descriptors_per_image": 100}
    first = read_pairs(retrieval.main(tmp_path / "run" / "features.h5", names[:4], names[4:], tmp_path / "run" /
                                      "p.txt", conf, 2, tmp_path / "run"))
    shutil.copytree(tmp_path / "run", tmp_path / "moved")
    (descs,) = (tmp_path / "moved").glob("vlad-[0-9a-f]*.h5")
    stamp = descs.stat().st_mtime_ns
    again = retrieval.main(tmp_path / "moved" / "features.h5", names[:4], names[4:], tmp_path / "moved" / "p2.txt",
                           conf, 2, tmp_path / "moved")
    assert read_pairs(again) == first and descs.stat().st_mtime_ns == stamp


def test_unknown_and_removed_keys_are_refused(tmp_path):
    from matchers.base import ConfigError
    with pytest.raises(ConfigError, match="retrieval.dense"):
        retrieval.main(tmp_path / "f.h5", ["db/0.jpg"], ["q/0.jpg"], tmp_path / "p.txt", {"dense": True}, 1, tmp_path)


def test_keypoint_vlad_retrieves_the_right_scene(strecha_dir, tmp_path):
    """Real photos of two scenes: every query's top-2 database images come from its own scene."""
    from loc_pipeline import extract
    images = tmp_path / "images"
    for scene in ("fountain-P11", "Herz-Jesus-P8"):
        (images / scene).mkdir(parents=True)
        for i in range(6):
            (images / scene / f"{i:04d}.jpg").symlink_to(strecha_dir / scene / "images" / f"{i:04d}.jpg")
    names = extract.list_images(images)
    queries = [n for n in names if n.endswith("0005.jpg")]
    db = [n for n in names if n not in queries]
    extract.main({"max_keypoints": 512}, images, tmp_path / "f.h5", names)
    pairs = read_pairs(retrieval.main(tmp_path / "f.h5", db, queries, tmp_path / "p.txt", {"vocabulary_size": 8}, 2,
                                      tmp_path))
    assert len(pairs) == 4
    assert all(q.split("/")[0] == d.split("/")[0] for q, d in pairs), pairs


def test_count_matches_and_rerank_put_the_true_match_first(tmp_path):
    """A database image with the query's own descriptors wins the re-ranking though VLAD put it last."""
    rng = np.random.default_rng(3)

    def unit(n):
        d = np.abs(rng.normal(size=(128, n))).astype(np.float32)
        return d / np.linalg.norm(d, axis=0)

    query = unit(300)
    db = {f"db/{i}.jpg": unit(300) for i in range(5)}
    db["db/same.jpg"] = query + 0.01 * unit(300)
    with h5py.File(tmp_path / "f.h5", "w") as f:
        for name, d in {"q.jpg": query, **db}.items():
            f.create_group(name)["descriptors"] = d / np.linalg.norm(d, axis=0)
            f[name]["scores"] = rng.uniform(size=d.shape[1]).astype(np.float32)
    t = lambda x: torch.from_numpy(x)  # noqa: E731
    assert retrieval.count_matches(t(query), t(query), 0.8) == 300
    assert retrieval.count_matches(t(query), t(db["db/0.jpg"]), 0.8) < 30
    names = list(db)
    sim = np.array([[0.9, 0.8, 0.7, 0.6, 0.5, 0.1]])
    top = retrieval.rerank(tmp_path / "f.h5", ["q.jpg"], names, sim, candidates=6, k=2, keypoints=200, ratio=0.8)
    assert names[top[0, 0]] == "db/same.jpg"
    top = retrieval.rerank(tmp_path / "f.h5", ["q.jpg"], names, sim, candidates=3, k=2, keypoints=200, ratio=0.8)
    assert "db/same.jpg" not in [names[j] for j in top[0]], "only the top candidates are re-ranked"
