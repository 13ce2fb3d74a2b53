"""Image retrieval without network weights: VLAD over the project's RootSIFT descriptors (DenseVLAD tradition).

A vocabulary of ``vocabulary_size`` words is learned by k-means (k-means++ seeding, Lloyd iterations) on a
sample of the database descriptors (``descriptors_per_image`` from each of at most ``vocabulary_images`` database
images, evenly spread, so its memory does not grow with the map). Each image's VLAD sums the residuals of its descriptors to their nearest
word, then power normalization (signed square root), intra-normalization (L2 per word) and a global L2 norm.
Queries get the ``num_matched`` most similar database images by cosine similarity, written as an hloc pairs file.

``rerank_candidates: N`` re-ranks each query's top N by the number of mutual nearest-neighbour matches that
pass the ratio test (``rerank_ratio``) between the ``rerank_keypoints`` highest-scoring keypoints of both
images (ties by VLAD similarity), then keeps the top ``num_matched``: a cheap local-feature check on a few
hundred thousand descriptor products per candidate, against the full matching of the pairs that remain.

Files: ``vlad-vocab-<hash>.h5`` (``centres`` (K, D)) and ``vlad-<hash>.h5`` (hloc's global-descriptor layout:
one group per image with ``global_descriptor``), both tagged with their config; the descriptors resume.
"""
from __future__ import annotations

import logging
from collections import OrderedDict
from pathlib import Path
from typing import Callable, Sequence

import h5py
import numpy as np
import torch
from .runtime.progress import tqdm

from matchers.base import UserError, merge_strict
from matchers.candidates import candidate_mask, nearest_neighbors

from .formats.h5store import H5Writer, h5_output
from .formats.io import config_hash, open_h5, read_features, write_pairs

logger = logging.getLogger("loc_pipeline")

DEFAULT_CONF = {"vocabulary_size": 64, "descriptors_per_image": 1000, "kmeans_iterations": 25, "seed": 0,
                "vocabulary_images": 300, "rerank_candidates": 30, "rerank_keypoints": 1024, "rerank_ratio": 0.8}

DESCRIPTORS_TAG_KEYS = ("vocabulary_size", "descriptors_per_image", "kmeans_iterations", "seed")
DESCRIPTORS_TAG_FIXED = {"pca_whitening": False, "pca_dim": 256}
"""The hash in ``vlad-<hash>.h5`` covers the vocabulary keys and these fixed values, the defaults of two keys
configs held until PCA whitening was removed, so that outputs folders made with them keep their descriptors."""

class RetrievalError(UserError, ValueError):
    """Retrieval that cannot run as configured (e.g. too few descriptors for the vocabulary)."""


def _descriptors(features: Path, name: str) -> torch.Tensor:
    """RootSIFT descriptors of one image as (N, D) float32."""
    return torch.from_numpy(read_features(features, name, ["descriptors"])["descriptors"].T.astype(np.float32))


def nearest_word(x: torch.Tensor, centres: torch.Tensor, block: int = 65536) -> torch.Tensor:
    """Index of the nearest centre of every row of ``x`` (L2), computed in blocks of rows."""
    out = torch.empty(len(x), dtype=torch.long)
    c2 = (centres ** 2).sum(1)
    for start in range(0, len(x), block):
        chunk = x[start:start + block]
        out[start:start + block] = (c2[None] - 2 * chunk @ centres.T).argmin(1)
    return out


def kmeans(x: torch.Tensor, k: int, iterations: int, seed: int) -> torch.Tensor:
    """k-means++ seeding and Lloyd iterations on (N, D) rows; empty clusters are re-seeded from the farthest rows."""
    if len(x) < k:
        raise RetrievalError(f"k-means: {len(x)} descriptors for a vocabulary of {k} words; lower "
                             "retrieval.vocabulary_size or add database images")
    g = torch.Generator().manual_seed(seed)
    centres = [x[torch.randint(len(x), (1,), generator=g)].squeeze(0)]
    d2 = ((x - centres[0]) ** 2).sum(1)
    for _ in range(1, k):
        probs = d2 / d2.sum() if d2.sum() > 0 else torch.full_like(d2, 1.0 / len(d2))
        centres.append(x[torch.multinomial(probs, 1, generator=g)].squeeze(0))
        d2 = torch.minimum(d2, ((x - centres[-1]) ** 2).sum(1))
    c = torch.stack(centres)
    for _ in range(iterations):
        assign = nearest_word(x, c)
        sums = torch.zeros_like(c).index_add_(0, assign, x)
        counts = torch.bincount(assign, minlength=k).to(x.dtype)
        empty = counts == 0
        c = torch.where(empty[:, None], c, sums / counts.clamp(min=1)[:, None])
        if empty.any():
            far = ((x - c[assign]) ** 2).sum(1).topk(int(empty.sum())).indices
            c[empty] = x[far]
    return c


def vlad(desc: torch.Tensor, centres: torch.Tensor) -> torch.Tensor:
    """Power- and intra-normalized VLAD of (N, D) descriptors: a unit (K·D,) vector (zeros for no descriptors)."""
    k, d = centres.shape
    v = torch.zeros(k, d)
    if len(desc):
        assign = nearest_word(desc, centres)
        v.index_add_(0, assign, desc - centres[assign])
    v = torch.sign(v) * v.abs().sqrt()
    v = v / v.norm(dim=1, keepdim=True).clamp(min=1e-12)
    v = v.reshape(-1)
    return v / v.norm().clamp(min=1e-12)


def vocabulary_sample(db_names: Sequence[str], conf: dict) -> list[str]:
    """At most ``vocabulary_images`` database images, evenly spread, whose descriptors the k-means sees."""
    step = max(1, -(-len(db_names) // conf["vocabulary_images"]))
    return list(db_names[::step])


def vocabulary(source: Callable[[str], torch.Tensor], db_names: Sequence[str], conf: dict, path: Path,
               overwrite: bool = False, source_tag: str = "features") -> torch.Tensor:
    """The k-means vocabulary of the database descriptors ``source(name)``, cached in ``path``."""
    tag = config_hash({"vocab": {k: conf[k] for k in ("vocabulary_size", "descriptors_per_image",
                                                      "kmeans_iterations", "seed")}, "db": sorted(db_names),
                       **({} if source_tag == "features" else {"source": source_tag})})
    if path.exists() and not overwrite:
        with h5py.File(path, "r") as f:
            if f.attrs.get("config_hash") == tag:
                return torch.from_numpy(f["centres"][()])
    g = np.random.default_rng(conf["seed"])
    sample = []
    for name in tqdm(db_names, desc="vocabulary sample", unit="img"):
        desc = source(name)
        if len(desc) > conf["descriptors_per_image"]:
            desc = desc[np.sort(g.choice(len(desc), conf["descriptors_per_image"], replace=False))]
        sample.append(desc)
    centres = kmeans(torch.cat(sample), conf["vocabulary_size"], conf["kmeans_iterations"], conf["seed"])
    with h5_output(path.with_name(path.name + ".partial"), "w", path) as (f, _):
        f.create_dataset("centres", data=centres.numpy())
        f.attrs["config_hash"] = tag
    return centres


def global_descriptors(source: Callable[[str], torch.Tensor], names: Sequence[str], centres: torch.Tensor, path: Path,
                       overwrite: bool = False, source_tag: str = "") -> Path:
    """VLAD of every image's ``source(name)`` into hloc's global-descriptor layout; resumes from its parts."""
    provenance = {"vlad_centres": config_hash({"c": centres.numpy().round(6).tolist()}), "features": source_tag}
    writer = H5Writer(path, provenance, "global descriptors", overwrite=overwrite)
    todo = [n for n in dict.fromkeys(names) if n not in writer.done]
    try:
        for name in tqdm(todo, desc="vlad", unit="img", disable=not todo):
            writer.add(name, {"global_descriptor": vlad(source(name), centres).numpy()})
    finally:
        writer.flush()
    return writer.finalize()


def read_global(path: Path, names: Sequence[str]) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return np.stack([f[name]["global_descriptor"][()] for name in names])


def main(features: Path, db_names: Sequence[str], query_names: Sequence[str], output: Path, conf: dict,
         num_matched: int, cache_dir: Path, overwrite: bool = False) -> Path:
    """Write the ``num_matched`` most similar database images of each query (itself excluded) to ``output``."""
    conf = merge_strict(DEFAULT_CONF, conf, "retrieval")
    db_names, query_names = list(db_names), list(query_names)
    names = list(dict.fromkeys(db_names + query_names))
    tag = config_hash({**{k: conf[k] for k in DESCRIPTORS_TAG_KEYS}, **DESCRIPTORS_TAG_FIXED})[:8]

    def sparse(name):
        return _descriptors(features, name)

    centres = vocabulary(sparse, vocabulary_sample(db_names, conf), conf, cache_dir / f"vlad-vocab-{tag}.h5",
                         overwrite)
    # the features file's name (it holds the extract config's hash), not its path: a moved outputs folder resumes
    descs = global_descriptors(sparse, names, centres, cache_dir / f"vlad-{tag}.h5", overwrite, Path(features).name)
    db, q = read_global(descs, db_names), read_global(descs, query_names)
    sim = q @ db.T
    index = {n: i for i, n in enumerate(db_names)}
    for i, name in enumerate(query_names):
        if name in index:
            sim[i, index[name]] = -np.inf
    k = min(num_matched, len(db_names) - (1 if set(query_names) & set(db_names) else 0))
    top = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    if conf["rerank_candidates"] > k:
        top = rerank(features, query_names, db_names, sim, conf["rerank_candidates"], k, conf["rerank_keypoints"],
                     conf["rerank_ratio"])
    pairs = [(name, db_names[j]) for i, name in enumerate(query_names) for j in top[i]]
    logger.info("pairs: %d VLAD retrieval pairs (top %d of %d database images, %d words%s) -> %s", len(pairs), k,
                len(db_names), conf["vocabulary_size"],
                f", re-ranked from {conf['rerank_candidates']}" if conf["rerank_candidates"] > k else "", output)
    return write_pairs(output, pairs)


def strongest_descriptors(features: Path, name: str, keypoints: int) -> torch.Tensor:
    """Descriptors (D, n) of the ``keypoints`` highest-scoring keypoints of ``name`` (the first ones if the
    file has no scores)."""
    with open_h5(features) as f:
        group = f[name]
        desc = group["descriptors"][()]
        scores = group["scores"][()] if "scores" in group else None
    order = (np.argsort(-scores, kind="stable") if scores is not None else np.arange(desc.shape[1]))[:keypoints]
    return torch.from_numpy(desc[:, order].astype(np.float32))


def count_matches(desc0: torch.Tensor, desc1: torch.Tensor, ratio: float) -> int:
    """Mutual nearest neighbours passing the ratio test between two (D, n) descriptor sets (hloc's rules)."""
    if desc0.shape[1] < 2 or desc1.shape[1] < 2:
        return 0
    return int(candidate_mask(nearest_neighbors(desc0[None], desc1[None]), ratio, None, mutual_check=True).sum())


def rerank(features: Path, query_names: Sequence[str], db_names: Sequence[str], sim: np.ndarray, candidates: int,
           k: int, keypoints: int, ratio: float) -> np.ndarray:
    """Indices (Q, k) of each query's top ``candidates`` re-ordered by ``count_matches``, then VLAD similarity."""
    cache: OrderedDict[str, torch.Tensor] = OrderedDict()

    def descriptors(name):
        if name not in cache:
            cache[name] = strongest_descriptors(features, name, keypoints)
            if len(cache) > 256:
                cache.popitem(last=False)
        cache.move_to_end(name)
        return cache[name]

    out = np.empty((len(query_names), k), dtype=np.int64)
    for i, name in enumerate(tqdm(query_names, desc="re-rank", unit="query")):
        pool = [j for j in np.argsort(-sim[i], kind="stable")[:candidates] if np.isfinite(sim[i, j])]
        query = descriptors(name)
        counts = {j: count_matches(query, descriptors(db_names[j]), ratio) for j in pool}
        out[i] = sorted(pool, key=lambda j: (-counts[j], -sim[i, j]))[:k]
    return out


def recall_at_k(pairs: Sequence[tuple[str, str]], relevant: dict[str, set[str]]) -> float:
    """Share of queries with at least one relevant database image among their retrieved pairs."""
    got: dict[str, set[str]] = {}
    for q, db in pairs:
        got.setdefault(q, set()).add(db)
    queries = [q for q in relevant if relevant[q]]
    return float(np.mean([bool(got.get(q, set()) & relevant[q]) for q in queries])) if queries else float("nan")
