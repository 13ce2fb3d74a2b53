"""Any posed image collection: ``--images DIR --reference DIR --queries FILE [--gt FILE]``.

``--reference`` is a COLMAP model (cameras/images, points not needed) of the database images, named
relative to ``--images``; ``--queries`` lists ``name MODEL W H params...``; ``--gt`` is in the results
format. Optional ``--pairs-db`` / ``--pairs-loc`` replace the default pairs.
"""
from __future__ import annotations

from pathlib import Path

import pycolmap

from ..io import read_poses, read_query_list
from .base import AACHEN_THRESHOLDS, DatasetError, Split


def prepare(images: Path | None = None, reference: Path | None = None, queries: Path | None = None,
            gt: Path | None = None, pairs_db: Path | None = None, pairs_loc: Path | None = None,
            condition: str = "day", **_) -> list[Split]:
    for flag, value in (("--images", images), ("--reference", reference), ("--queries", queries)):
        if value is None:
            raise DatasetError(f"--dataset custom needs {flag}")
        if not Path(value).exists():
            raise DatasetError(f"{flag} {value}: not found")
    rec = pycolmap.Reconstruction(str(reference))
    if rec.num_images() == 0:
        raise DatasetError(f"--reference {reference}: the model has no images")
    query_list = read_query_list(Path(queries))
    return [Split(name="custom", image_dir=Path(images), reference_model=Path(reference),
                  db_names=sorted(im.name for im in rec.images.values()), queries=query_list,
                  conditions={q: condition for q, _ in query_list},
                  gt=read_poses(gt) if gt else None, thresholds=AACHEN_THRESHOLDS,
                  pairs_db=Path(pairs_db) if pairs_db else None, pairs_loc=Path(pairs_loc) if pairs_loc else None)]
