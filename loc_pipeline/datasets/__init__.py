"""Datasets: each turns its files into one or more localization :class:`Split` objects."""
from __future__ import annotations

from pathlib import Path

from .base import AACHEN_THRESHOLDS, PAPER_THRESHOLDS, DatasetError, Split

NAMES = ("synthetic", "strecha", "middlebury", "kitti", "custom", "aachen", "aachen_v1.1")
DEFAULT_DATA_DIRS = {"synthetic": "datasets/synthetic", "strecha": "datasets/strecha",
                     "middlebury": "datasets/middlebury/templeSparseRing", "aachen": "datasets/aachen",
                     "aachen_v1.1": "datasets/aachen_v1.1",
                     "kitti": "datasets/kitti"}


def prepare(name: str, work_dir: Path, data_dir: Path | None = None, **options) -> list[Split]:
    """Splits of dataset ``name``; files the pipeline derives (reference models) go to ``work_dir``."""
    if name not in NAMES:
        raise DatasetError(f"unknown dataset '{name}'; available: {', '.join(NAMES)}")
    data_dir = Path(data_dir or DEFAULT_DATA_DIRS.get(name, "."))
    if name == "synthetic":
        import json

        from . import synthetic, layout
        marker = data_dir / "scene.json"
        existing = json.loads(marker.read_text()) if marker.exists() else {}
        if (existing.get("complete") and existing.get("version") == synthetic.SCENE_VERSION
                and existing.get("seed") == options.get("seed", 0)):
            root = data_dir
        else:
            root = synthetic.generate(data_dir, seed=options.get("seed", 0))
        return [layout.read_split(root, root / "3D-models" / "reference", "synthetic",
                                  gt_file=root / "gt" / "query_poses.txt")]
    if name == "strecha":
        from . import strecha
        return strecha.prepare(data_dir, work_dir, folds=options.get("folds", 3))
    if name == "middlebury":
        from . import middlebury
        return middlebury.prepare(data_dir, work_dir, folds=options.get("folds", 3))
    if name == "kitti":
        from . import kitti
        return kitti.prepare(data_dir, work_dir, folds=options.get("folds", 3))
    if name == "custom":
        from . import custom
        return custom.prepare(work_dir=work_dir, **options)
    from . import aachen
    return aachen.prepare(name, data_dir, work_dir, **options)
