"""Night-like copies of a split's queries, for day–night evaluation on datasets that have only day photos.

Every query ``dir/q.jpg`` gains a twin ``night/dir/q_night.jpg`` (a basename of its own, since hloc's results
files keep only basenames): the same camera and ground-truth pose, its pixels passed through
the fixed transform :func:`loc_pipeline.datasets.photometric.night_like` (dark, unevenly lit, noisy), condition
``night``; the originals stay as ``day``. The split then reads its images from a folder under ``work_dir``
that links to the originals and holds the rendered twins, written once per image (atomically, so a killed
run leaves no half image) and reused by later runs with the same seed.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import cv2

from .photometric import night_like, night_seed
from .base import DatasetError, Split

PREFIX = "night/"


def night_name(query: str) -> str:
    """The name of a query's night-like twin: ``images/0003.jpg`` → ``night/images/0003_night.jpg``."""
    path = Path(query)
    return PREFIX + path.with_name(f"{path.stem}_night{path.suffix}").as_posix()


def render(source: Path, target: Path, seed: int) -> None:
    """Write the night-like version of ``source`` to ``target`` unless it is there (same format, JPEG q95)."""
    if target.exists():
        return
    image = cv2.imread(str(source), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None:
        raise DatasetError(f"{source}: cannot read this image to render its night-like query")
    if image.dtype != "uint8":
        raise DatasetError(f"{source}: night-like queries need 8-bit images, got {image.dtype}")
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(f".{target.stem}.partial{target.suffix}")
    if not cv2.imwrite(str(tmp), night_like(image, seed), [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise DatasetError(f"{target}: could not write the night-like query")
    os.replace(tmp, target)


def _link(source: Path, target: Path) -> None:
    if target.is_symlink() or target.exists():
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    target.symlink_to(source.resolve())


def add_night_queries(split: Split, work_dir: Path, seed: int) -> Split:
    """``split`` with a night-like twin of every query; its images are read from ``work_dir``'s folder."""
    if not split.gt:
        raise DatasetError(f"--night-queries: split {split.name} has no ground truth to evaluate night queries on")
    scene = split.extra.get("scene", split.name.split("/")[0])
    root = Path(work_dir) / scene / f"night-queries-s{seed}"
    query_names = [q for q, _ in split.queries]
    for name in split.db_names + query_names:
        if name.startswith(PREFIX):
            raise DatasetError(f"--night-queries: image name {name!r} already starts with {PREFIX!r}")
        source = Path(split.image_dir) / name
        if not source.exists():
            raise DatasetError(f"{source}: image of split {split.name} not found")
        _link(source, root / name)
    for name in query_names:
        render(Path(split.image_dir) / name, root / night_name(name), night_seed(name, seed))
    night = [(night_name(q), cam) for q, cam in split.queries]
    conditions = {**split.conditions, **{night_name(q): "night" for q in query_names}}
    gt = {**split.gt, **{night_name(q): split.gt[q] for q in query_names if q in split.gt}}
    return dataclasses.replace(split, image_dir=root, queries=split.queries + night, conditions=conditions, gt=gt,
                               extra={**split.extra, "scene": scene, "night_seed": seed})
