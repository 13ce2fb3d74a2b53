"""Any image collection: ``--images DIR --queries FILE [--reference DIR] [--gt FILE]``.

``--reference`` is a COLMAP model (cameras/images, points not needed) of the database images, named
relative to ``--images``. Without it, the database images (every image below ``--images`` that is not a
query) are first reconstructed with ``loc_pipeline.reconstruct`` into ``OUTPUTS/derived/reference``: the
normal case for a user with only photos. ``--queries`` lists ``name MODEL W H params...``; ``--gt`` is in
the results format. Optional ``--pairs-db`` / ``--pairs-loc`` replace the default pairs.
"""
from __future__ import annotations

from pathlib import Path

import pycolmap

from ..io import read_poses, read_query_list
from .base import AACHEN_THRESHOLDS, DatasetError, Split


def prepare(images: Path | None = None, reference: Path | None = None, queries: Path | None = None,
            gt: Path | None = None, pairs_db: Path | None = None, pairs_loc: Path | None = None,
            condition: str = "day", work_dir: Path | None = None, config: dict | None = None,
            features: Path | None = None, **_) -> list[Split]:
    for flag, value in (("--images", images), ("--queries", queries)):
        if value is None:
            raise DatasetError(f"--dataset custom needs {flag}")
    for flag, value in (("--images", images), ("--reference", reference), ("--queries", queries)):
        if value is not None and not Path(value).exists():
            raise DatasetError(f"{flag} {value}: not found")
    if reference is None:
        reference = reference_from_photos(Path(images), Path(queries), Path(work_dir or "outputs/custom"), config,
                                          features)
    rec = pycolmap.Reconstruction(str(reference))
    if rec.num_images() == 0:
        raise DatasetError(f"--reference {reference}: the model has no images")
    query_list = read_query_list(Path(queries))
    return [Split(name="custom", image_dir=Path(images), reference_model=Path(reference),
                  db_names=sorted(im.name for im in rec.images.values()), queries=query_list,
                  conditions={q: condition for q, _ in query_list},
                  gt=read_poses(gt) if gt else None, thresholds=AACHEN_THRESHOLDS,
                  pairs_db=Path(pairs_db) if pairs_db else None, pairs_loc=Path(pairs_loc) if pairs_loc else None)]


def reference_from_photos(images: Path, queries: Path, work_dir: Path, config: dict | None,
                          features: Path | None = None) -> Path:
    """Reconstruct the database images (all images that are not queries) into ``work_dir/reference/sfm``.

    The map is built with the run's features (extracted into ``features``, the run's own file, when given, so
    that localization does not extract them again) and the default NN-ratio matcher, so that a pruner under
    test is compared on the same map as the baseline.
    """
    from .. import config as config_mod, extract, reconstruct
    query_names = {name for name, _ in read_query_list(queries)}
    db_names = [n for n in extract.list_images(images) if n not in query_names]
    conf = config_mod.load()
    if config:
        conf.update(extract=config["extract"], device=config["device"], match=config["match"])
    manifest = reconstruct.run(images, work_dir / "reference", conf, names=db_names, features=features)
    return Path(manifest["sfm"])
