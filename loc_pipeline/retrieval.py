"""Image retrieval without network weights: VLAD over the project's RootSIFT descriptors (DenseVLAD tradition).

A vocabulary of ``vocabulary_size`` words is learned by k-means (k-means++ seeding, Lloyd iterations) on a
sample of the database descriptors. Each image's VLAD sums the residuals of its descriptors to their nearest
word, then power normalization (signed square root), intra-normalization (L2 per word) and a global L2 norm.
Optional PCA whitening is fitted on the database. Queries get the ``num_matched`` most similar database
images by cosine similarity, written as an hloc pairs file.

Files: ``vlad-vocab-<hash>.h5`` (``centres`` (K, D)) and ``vlad-<hash>.h5`` (hloc's global-descriptor layout:
one group per image with ``global_descriptor``), both tagged with their config; the descriptors resume.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import h5py
import numpy as np
import torch
from tqdm import tqdm

from .h5store import H5Writer
from .io import config_hash, read_features, write_pairs

logger = logging.getLogger("loc_pipeline")

DEFAULT_CONF = {"vocabulary_size": 64, "descriptors_per_image": 1000, "kmeans_iterations": 25,
                "pca_whitening": False, "pca_dim": 256, "seed": 0}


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
        raise ValueError(f"k-means: {len(x)} descriptors for a vocabulary of {k} words; lower "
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


def vocabulary(features: Path, db_names: Sequence[str], conf: dict, path: Path,
               overwrite: bool = False) -> torch.Tensor:
    """The k-means vocabulary of the database, cached in ``path`` (refused if made with another config)."""
    tag = config_hash({"vocab": {k: conf[k] for k in ("vocabulary_size", "descriptors_per_image",
                                                      "kmeans_iterations", "seed")}, "db": sorted(db_names)})
    if path.exists() and not overwrite:
        with h5py.File(path, "r") as f:
            if f.attrs.get("config_hash") == tag:
                return torch.from_numpy(f["centres"][()])
    g = np.random.default_rng(conf["seed"])
    sample = []
    for name in tqdm(db_names, desc="vocabulary sample", unit="img"):
        desc = _descriptors(features, name)
        if len(desc) > conf["descriptors_per_image"]:
            desc = desc[np.sort(g.choice(len(desc), conf["descriptors_per_image"], replace=False))]
        sample.append(desc)
    centres = kmeans(torch.cat(sample), conf["vocabulary_size"], conf["kmeans_iterations"], conf["seed"])
    tmp = path.with_name(path.name + ".partial")
    with h5py.File(tmp, "w") as f:
        f.create_dataset("centres", data=centres.numpy())
        f.attrs["config_hash"] = tag
    tmp.replace(path)
    return centres


def global_descriptors(features: Path, names: Sequence[str], centres: torch.Tensor, path: Path,
                       overwrite: bool = False) -> Path:
    """VLAD of every image into hloc's global-descriptor layout; resumes from its parts."""
    provenance = {"vlad_centres": config_hash({"c": centres.numpy().round(6).tolist()}), "features": str(features)}
    writer = H5Writer(path, provenance, "global descriptors", overwrite=overwrite)
    todo = [n for n in dict.fromkeys(names) if n not in writer.done]
    try:
        for name in tqdm(todo, desc="vlad", unit="img", disable=not todo):
            writer.add(name, {"global_descriptor": vlad(_descriptors(features, name), centres).numpy()})
    finally:
        writer.flush()
    return writer.finalize()


def read_global(path: Path, names: Sequence[str]) -> np.ndarray:
    with h5py.File(path, "r") as f:
        return np.stack([f[name]["global_descriptor"][()] for name in names])


def pca_whiten(db: np.ndarray, *others: np.ndarray, dim: int) -> list[np.ndarray]:
    """PCA whitening fitted on the database rows, applied to every array, rows re-normalized to unit length."""
    mean = db.mean(0)
    _, s, vt = np.linalg.svd(db - mean, full_matrices=False)
    keep = min(dim, int((s > 1e-6 * s[0]).sum()))
    proj = vt[:keep].T / s[:keep]
    out = []
    for x in (db, *others):
        y = (x - mean) @ proj
        out.append(y / np.maximum(np.linalg.norm(y, axis=1, keepdims=True), 1e-12))
    return out


def main(features: Path, db_names: Sequence[str], query_names: Sequence[str], output: Path, conf: dict,
         num_matched: int, cache_dir: Path, overwrite: bool = False) -> Path:
    """Write the ``num_matched`` most similar database images of each query (itself excluded) to ``output``."""
    conf = {**DEFAULT_CONF, **conf}
    db_names, query_names = list(db_names), list(query_names)
    tag = config_hash(conf)[:8]
    centres = vocabulary(features, db_names, conf, cache_dir / f"vlad-vocab-{tag}.h5", overwrite)
    descs = global_descriptors(features, list(dict.fromkeys(db_names + query_names)), centres,
                               cache_dir / f"vlad-{tag}.h5", overwrite)
    db, q = read_global(descs, db_names), read_global(descs, query_names)
    if conf["pca_whitening"]:
        db, q = pca_whiten(db, q, dim=conf["pca_dim"])
    sim = q @ db.T
    index = {n: i for i, n in enumerate(db_names)}
    for i, name in enumerate(query_names):
        if name in index:
            sim[i, index[name]] = -np.inf
    k = min(num_matched, len(db_names) - (1 if set(query_names) & set(db_names) else 0))
    top = np.argsort(-sim, axis=1, kind="stable")[:, :k]
    pairs = [(name, db_names[j]) for i, name in enumerate(query_names) for j in top[i]]
    logger.info("pairs: %d VLAD retrieval pairs (top %d of %d database images, %d words) -> %s", len(pairs), k,
                len(db_names), conf["vocabulary_size"], output)
    return write_pairs(output, pairs)


def recall_at_k(pairs: Sequence[tuple[str, str]], relevant: dict[str, set[str]]) -> float:
    """Share of queries with at least one relevant database image among their retrieved pairs."""
    got: dict[str, set[str]] = {}
    for q, db in pairs:
        got.setdefault(q, set()).add(db)
    queries = [q for q in relevant if relevant[q]]
    return float(np.mean([bool(got.get(q, set()) & relevant[q]) for q in queries])) if queries else float("nan")
