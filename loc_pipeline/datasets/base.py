"""What every dataset provides to the pipeline: one or more localization splits."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import pycolmap

from matchers.base import UserError

AACHEN_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
PAPER_THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (1.0, 10.0))


class DatasetError(UserError, FileNotFoundError):
    """A dataset folder that is missing or incomplete; the message says what to download and where."""


@dataclass
class Split:
    """One localization problem: a posed database (reference model), queries with intrinsics, optional GT."""

    name: str
    image_dir: Path
    reference_model: Path
    db_names: list[str]
    queries: list[tuple[str, pycolmap.Camera]]
    conditions: dict[str, str]
    gt: dict[str, pycolmap.Rigid3d] | None = None
    thresholds: Sequence[tuple[float, float]] = AACHEN_THRESHOLDS
    pairs_db: Path | None = None
    pairs_loc: Path | None = None
    extra: dict = field(default_factory=dict)

    def intrinsics(self) -> dict[str, np.ndarray]:
        """K (3×3, COLMAP pixel convention) of every database and query image, for the pruners."""
        rec = pycolmap.Reconstruction(str(self.reference_model))
        ks = {im.name: rec.cameras[im.camera_id].calibration_matrix() for im in rec.images.values()}
        ks.update({name: cam.calibration_matrix() for name, cam in self.queries})
        return ks


def write_reference_model(path: Path, images: Sequence[tuple[str, pycolmap.Camera, pycolmap.Rigid3d]]) -> Path:
    """A COLMAP model (no points) of posed images; one camera per image, ids in list order from 1."""
    rec = pycolmap.Reconstruction()
    for i, (name, camera, cam_from_world) in enumerate(images, 1):
        cam = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                              params=camera.params, camera_id=i)
        rec.add_camera_with_trivial_rig(cam)
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i, image_id=i), cam_from_world)
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    rec.write(str(path))
    return path


def kfold_splits(names: Sequence[str], folds: int) -> list[list[str]]:
    """Query sets of K interleaved folds (image i is a query of fold i mod K), so each image is a query once."""
    return [[n for i, n in enumerate(names) if i % folds == k] for k in range(folds)]


def kfold_localization_splits(views: Sequence[tuple[str, pycolmap.Camera, pycolmap.Rigid3d]], scene: str,
                              image_dir: Path, work_dir: Path, folds: int,
                              thresholds: Sequence[tuple[float, float]] = AACHEN_THRESHOLDS) -> list[Split]:
    """K-fold splits of one posed scene (``kfold_splits``): the rest of the views are the database, whose
    reference model is written to ``work_dir/scene/foldK/reference``; queries are "day", with GT poses."""
    splits = []
    for k, query_names in enumerate(kfold_splits([v[0] for v in views], folds)):
        qset = set(query_names)
        db = [v for v in views if v[0] not in qset]
        ref = write_reference_model(Path(work_dir) / scene / f"fold{k}" / "reference", db)
        splits.append(Split(name=f"{scene}/fold{k}", image_dir=Path(image_dir), reference_model=ref,
                            db_names=[v[0] for v in db], queries=[(v[0], v[1]) for v in views if v[0] in qset],
                            conditions={q: "day" for q in query_names},
                            gt={v[0]: v[2] for v in views if v[0] in qset}, thresholds=thresholds))
    return splits
