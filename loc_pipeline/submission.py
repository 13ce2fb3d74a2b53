"""Benchmark submission file (visuallocalization.net): every query of a split once, failed ones included.

One line per query in query-list order: ``basename.jpg qw qx qy qz tx ty tz``, world-to-camera (COLMAP),
as hloc's results. The server scores a missing query as not localized and may refuse a file without every
query, so a query the pipeline could not localize gets a fallback pose:

* ``"identity"`` (default): identity rotation, zero translation, far from any real pose, so it is
  counted as a failure;
* ``"retrieval"``: the pose of the query's first retrieved database image (``pairs`` file, else the
  split's ``pairs_loc``), hloc's fallback; it can fall within the coarse (5 m, 10°) bin by chance.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap

from matchers.base import UserError

from .datasets.base import Split
from .formats.io import MissingFileError, atomic_write_text, parse_retrieval, pose_to_line, read_poses

FALLBACKS = ("identity", "retrieval")


class SubmissionError(UserError, ValueError):
    """A split or results file that cannot give a complete benchmark submission."""


def _fallback_poses(split: Split, names: list[str], fallback: str, pairs: Path | None) -> dict[str, pycolmap.Rigid3d]:
    if fallback == "identity":
        return {n: pycolmap.Rigid3d() for n in names}
    source = pairs or split.pairs_loc
    if source is None:
        raise ValueError("write_submission: fallback 'retrieval' needs a pairs file (argument 'pairs' or "
                         "Split.pairs_loc)")
    retrieval = parse_retrieval(Path(source))
    rec = pycolmap.Reconstruction(str(split.reference_model))
    by_name = {im.name: im for im in rec.images.values()}
    poses = {}
    for n in names:
        db = next((d for d in retrieval.get(n, []) if d in by_name), None)
        poses[n] = by_name[db].cam_from_world() if db is not None else pycolmap.Rigid3d()
    return poses


def write_submission(path: Path, split: Split, results: Path, fallback: str = "identity",
                     pairs: Path | None = None) -> dict:
    """Write the submission of ``split`` from a results file; returns the counts and the path.

    ``results`` is hloc's results format, keyed by basename or by full name; poses of images that are not
    queries of the split are ignored. Returns ``{'num_queries', 'num_localized', 'num_fallback', 'path'}``.
    """
    if fallback not in FALLBACKS:
        raise ValueError(f"write_submission: fallback must be one of {', '.join(FALLBACKS)}, got {fallback!r}")
    names = [q for q, _ in split.queries]
    if not names:
        raise SubmissionError(f"write_submission: split '{split.name}' has no queries")
    basenames = [n.split("/")[-1] for n in names]
    if len(set(basenames)) != len(basenames):
        dup = next(b for b in basenames if basenames.count(b) > 1)
        raise SubmissionError(f"write_submission: two queries of '{split.name}' share the basename {dup}")
    results = Path(results)
    if not results.exists():
        raise MissingFileError(f"{results}: results file not found")
    poses = read_poses(results)
    by_base = {k.split("/")[-1]: v for k, v in poses.items()}
    found = {n: poses.get(n, by_base.get(b)) for n, b in zip(names, basenames)}
    failed = [n for n in names if found[n] is None]
    found.update(_fallback_poses(split, failed, fallback, pairs) if failed else {})
    for n in names:
        q = np.asarray(found[n].rotation.quat)
        if not np.all(np.isfinite(q)) or not np.all(np.isfinite(found[n].translation)):
            raise SubmissionError(f"{results}: non-finite pose for {n}")
    path = Path(path)
    atomic_write_text(path, "".join(pose_to_line(b, found[n]) for n, b in zip(names, basenames)))
    return {"num_queries": len(names), "num_localized": len(names) - len(failed), "num_fallback": len(failed),
            "path": str(path)}
