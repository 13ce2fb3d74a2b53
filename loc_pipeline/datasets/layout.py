"""Reader of an Aachen-shaped folder: ``images_upright/``, ``queries/*_time_queries_with_intrinsics.txt``.

Shared by the embedded synthetic scene and by Aachen itself; the condition of a query is the prefix of
the list it comes from (``day_time_...`` → day, ``night_time_...`` → night).
"""
from __future__ import annotations

from pathlib import Path

import pycolmap

from ..formats.io import read_poses, read_query_list
from .base import AACHEN_THRESHOLDS, DatasetError, Split


def read_queries(root: Path) -> tuple[list[tuple[str, pycolmap.Camera]], dict[str, str]]:
    lists = sorted((Path(root) / "queries").glob("*_time_queries_with_intrinsics.txt"))
    if not lists:
        raise DatasetError(f"{root}/queries: no *_time_queries_with_intrinsics.txt query list")
    queries, conditions = [], {}
    for path in lists:
        condition = path.name.split("_time_queries")[0]
        for name, camera in read_query_list(path):
            queries.append((name, camera))
            conditions[name] = condition
    return queries, conditions


def read_split(root: Path, reference_model: Path, name: str, gt_file: Path | None = None,
               thresholds=AACHEN_THRESHOLDS) -> Split:
    root = Path(root)
    image_dir = root / "images_upright"
    if not image_dir.exists():
        raise DatasetError(f"{image_dir}: image folder missing")
    if not (Path(reference_model) / "images.bin").exists() and not (Path(reference_model) / "images.txt").exists():
        raise DatasetError(f"{reference_model}: no COLMAP reference model (images.bin / images.txt)")
    rec = pycolmap.Reconstruction(str(reference_model))
    if rec.num_images() == 0:
        raise DatasetError(f"{reference_model}: reference model has no images")
    queries, conditions = read_queries(root)
    gt = None
    if gt_file is not None and Path(gt_file).exists():
        gt = read_poses(gt_file)
    return Split(name=name, image_dir=image_dir, reference_model=Path(reference_model),
                 db_names=sorted(im.name for im in rec.images.values()), queries=queries,
                 conditions=conditions, gt=gt, thresholds=thresholds)
