"""Any image collection: ``--images DIR --queries FILE [--reference DIR] [--gt FILE]``.

``--reference`` is a COLMAP model (cameras/images, points not needed) of the database images, named
relative to ``--images``. Without it, the database images (every image below ``--images`` that is not a
query) are first reconstructed with ``loc_pipeline.reconstruct`` into ``OUTPUTS/derived/reference``: the
normal case for a user with only photos. ``--queries`` lists ``name MODEL W H params...``; ``--gt`` is in
the results format. Optional ``--pairs-db`` / ``--pairs-loc`` replace the default pairs.
"""
from __future__ import annotations

from pathlib import Path
from typing import Callable

import pycolmap

from ..formats.io import read_poses, read_query_list
from .base import AACHEN_THRESHOLDS, DatasetError, Split


def prepare(images: Path | None = None, reference: Path | None = None, queries: Path | None = None,
            gt: Path | None = None, pairs_db: Path | None = None, pairs_loc: Path | None = None,
            condition: str = "day", work_dir: Path | None = None,
            build_reference: Callable[[Path, Path, Path], Path] | None = None, **_) -> list[Split]:
    """The custom split; without ``reference``, ``build_reference(images, queries, work_dir)`` makes the map
    (``loc_pipeline.reconstruct.reference_from_photos``, passed in by the CLI)."""
    for flag, value in (("--images", images), ("--queries", queries)):
        if value is None:
            raise DatasetError(f"--dataset custom needs {flag}")
    for flag, value in (("--images", images), ("--reference", reference), ("--queries", queries)):
        if value is not None and not Path(value).exists():
            raise DatasetError(f"{flag} {value}: not found")
    if reference is None:
        if build_reference is None:
            raise DatasetError("--dataset custom without --reference needs a map builder (run it through "
                               "python -m loc_pipeline.localize, which reconstructs the photos)")
        reference = build_reference(Path(images), Path(queries), Path(work_dir or "outputs/custom"))
    rec = pycolmap.Reconstruction(str(reference))
    if rec.num_images() == 0:
        raise DatasetError(f"--reference {reference}: the model has no images")
    query_list = read_query_list(Path(queries))
    return [Split(name="custom", image_dir=Path(images), reference_model=Path(reference),
                  db_names=sorted(im.name for im in rec.images.values()), queries=query_list,
                  conditions={q: condition for q, _ in query_list},
                  gt=read_poses(gt) if gt else None, thresholds=AACHEN_THRESHOLDS,
                  pairs_db=Path(pairs_db) if pairs_db else None, pairs_loc=Path(pairs_loc) if pairs_loc else None)]
