"""Stage 2: image pairs to match — exhaustive, from camera poses, from covisibility, or from a file.

All write hloc's pairs format (``name0 name1`` per line) and return its path.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from .formats.io import FormatError, read_pairs, write_pairs

logger = logging.getLogger("loc_pipeline")


def exhaustive(output: Path, names: Sequence[str], ref_names: Sequence[str] | None = None) -> Path:
    """All pairs within ``names`` (i < j), or every name × every ``ref_names`` entry."""
    if ref_names is None:
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    else:
        pairs = [(a, b) for a in names for b in ref_names if a != b]
    logger.info("pairs: %d exhaustive pairs -> %s", len(pairs), output)
    return write_pairs(output, pairs)


def _centers_and_axes(rec: pycolmap.Reconstruction, names: Sequence[str]):
    by_name = {im.name: im for im in rec.images.values()}
    poses = [by_name[n].cam_from_world() for n in names]
    centers = np.array([p.inverse().translation for p in poses])
    axes = np.array([p.rotation.matrix()[2] for p in poses])
    return centers, axes


def from_poses(output: Path, model: Path, num_matched: int, rotation_threshold: float = 30.0,
               names: Sequence[str] | None = None, ref_names: Sequence[str] | None = None) -> Path:
    """For each image, the ``num_matched`` nearest cameras whose optical axes differ by < the threshold (hloc)."""
    rec = pycolmap.Reconstruction(str(model))
    all_names = sorted(im.name for im in rec.images.values())
    names = list(names or all_names)
    ref_names = list(ref_names or all_names)
    c0, a0 = _centers_and_axes(rec, names)
    c1, a1 = _centers_and_axes(rec, ref_names)
    dist = np.linalg.norm(c0[:, None] - c1[None], axis=-1)
    cos = np.clip(a0 @ a1.T, -1, 1)
    dist[np.degrees(np.arccos(cos)) >= rotation_threshold] = np.inf
    for i, n in enumerate(names):
        dist[i, [j for j, m in enumerate(ref_names) if m == n]] = np.inf
    pairs = []
    for i, n in enumerate(names):
        order = np.argsort(dist[i], kind="stable")[:num_matched]
        pairs += [(n, ref_names[j]) for j in order if np.isfinite(dist[i, j])]
    logger.info("pairs: %d pairs from poses (top %d, < %.0f deg) -> %s", len(pairs), num_matched,
                rotation_threshold, output)
    return write_pairs(output, pairs)


def from_covisibility(output: Path, model: Path, num_matched: int) -> Path:
    """For each image of a model with 3D points, the ``num_matched`` images sharing most points (hloc)."""
    rec = pycolmap.Reconstruction(str(model))
    if rec.num_points3D() == 0:
        raise FormatError(f"{model}: reference model has no 3D points; covisibility pairs need them "
                         "(use pairs method 'poses' or 'exhaustive')")
    pairs = []
    for image_id, image in rec.images.items():
        counts: dict[int, int] = {}
        for p2d in image.points2D:
            if p2d.has_point3D():
                for el in rec.points3D[p2d.point3D_id].track.elements:
                    if el.image_id != image_id:
                        counts[el.image_id] = counts.get(el.image_id, 0) + 1
        best = sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))[:num_matched]
        pairs += [(image.name, rec.images[j].name) for j, _ in best]
    logger.info("pairs: %d covisibility pairs (top %d) -> %s", len(pairs), num_matched, output)
    return write_pairs(output, pairs)


def from_file(output: Path, source: Path, names: Sequence[str] | None = None, num_matched: int | None = None,
              known: set[str] | None = None) -> Path:
    """Copy an existing pairs / retrieval file (e.g. hloc's Aachen NetVLAD lists), optionally top-k per query.

    ``names`` keeps only pairs whose first image is listed and requires each of them to have pairs;
    ``known`` are the images of the dataset: a pair naming another image is refused, naming the file.
    """
    pairs = read_pairs(source)
    if names is not None:
        keep = set(names)
        pairs = [p for p in pairs if p[0] in keep]
    if known is not None:
        absent = sorted({n for p in pairs for n in p if n not in known})
        if absent:
            raise FormatError(f"{source}: {len(absent)} image(s) not in the dataset, e.g. '{absent[0]}'")
    if num_matched:
        count: dict[str, int] = {}
        kept = []
        for a, b in pairs:
            count[a] = count.get(a, 0) + 1
            if count[a] <= num_matched:
                kept.append((a, b))
        pairs = kept
    if not pairs:
        raise FormatError(f"{source}: no pairs" + (" for these images" if names is not None else " (empty file?)"))
    if names is not None:
        covered = {a for a, _ in pairs}
        missing = [n for n in names if n not in covered]
        if missing:
            raise FormatError(f"{source}: {len(missing)} query(ies) have no pairs, e.g. '{missing[0]}'")
    logger.info("pairs: %d pairs read from %s -> %s", len(pairs), source, output)
    return write_pairs(output, pairs)
