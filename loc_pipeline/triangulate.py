"""Stage 4: triangulate a reference model from known poses with pycolmap 4.

A fresh COLMAP database gets the reference cameras, rigs, frames and images (ids kept), keypoints (+0.5,
COLMAP's pixel convention) and matches. Each pair is verified against the KNOWN relative pose (symmetric
epipolar distance in pixels) and written as a CALIBRATED two-view geometry: pycolmap 4 ignores geometries
whose config is UNDEFINED, which is what hloc writes, and then triangulates nothing.
"""
from __future__ import annotations

import logging
import shutil
from pathlib import Path

import numpy as np
import pycolmap
from .runtime.progress import tqdm

from matchers.base import UserError

from .runtime import faults
from .formats.io import (get_keypoints, get_matches, read_pairs, reporting_full_disk_in_pycolmap, unique_pairs,
                         write_model)

logger = logging.getLogger("loc_pipeline")

DEFAULT_CONF = {"max_epipolar_error": 4.0, "min_inliers": 15, "min_match_score": None}


class TriangulationError(UserError, RuntimeError):
    """The reference model could not be triangulated (no images, no verified pairs, no points)."""


def create_database(reference: pycolmap.Reconstruction, path: Path) -> dict[str, int]:
    """A new database holding the reference model's cameras, rigs, frames and images, ids preserved."""
    path.unlink(missing_ok=True)
    with pycolmap.Database.open(str(path)) as db:
        for camera in reference.cameras.values():
            db.write_camera(camera, use_camera_id=True)
        for rig in reference.rigs.values():
            db.write_rig(rig, use_rig_id=True)
        for frame in reference.frames.values():
            db.write_frame(frame, use_frame_id=True)
        for image in reference.images.values():
            db.write_image(image, use_image_id=True)
    return {image.name: image_id for image_id, image in reference.images.items()}


def epipolar_errors(reference: pycolmap.Reconstruction, id0: int, id1: int, kp0: np.ndarray, kp1: np.ndarray):
    """Symmetric epipolar distance in pixels of matched COLMAP-convention keypoints under the known poses."""
    im0, im1 = reference.images[id0], reference.images[id1]
    cam0, cam1 = reference.cameras[im0.camera_id], reference.cameras[im1.camera_id]
    cam1_from_cam0 = im1.cam_from_world() * im0.cam_from_world().inverse()
    E = pycolmap.essential_matrix_from_pose(cam1_from_cam0)
    x0 = np.concatenate([cam0.cam_from_img(kp0), np.ones((len(kp0), 1))], 1)
    x1 = np.concatenate([cam1.cam_from_img(kp1), np.ones((len(kp1), 1))], 1)
    l1 = x0 @ E.T
    l0 = x1 @ E
    num = np.abs(np.sum(x1 * l1, 1))
    d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12) * cam1.mean_focal_length()
    d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12) * cam0.mean_focal_length()
    return np.maximum(d0, d1), cam1_from_cam0, E


def import_and_verify(reference: pycolmap.Reconstruction, database: Path, image_ids: dict[str, int],
                      pairs: list[tuple[str, str]], features: Path, matches: Path, conf: dict,
                      skip_images: set[str] = frozenset()) -> dict:
    """Write keypoints, matches and pose-verified CALIBRATED two-view geometries; returns statistics."""
    stats = {"pairs": 0, "verified": 0, "matches": 0, "inliers": 0}
    keypoints = {}
    with pycolmap.Database.open(str(database)) as db:
        for name, image_id in tqdm(image_ids.items(), desc="import keypoints", unit="img"):
            kp = np.zeros((0, 2)) if name in skip_images else get_keypoints(features, name) + 0.5
            keypoints[image_id] = kp
            db.write_keypoints(image_id, kp.astype(np.float32))
        for name0, name1 in tqdm(pairs, desc="verify pairs", unit="pair"):
            id0, id1 = image_ids[name0], image_ids[name1]
            m, scores = get_matches(matches, name0, name1)
            if conf["min_match_score"] is not None:
                m = m[scores > conf["min_match_score"]]
            stats["pairs"] += 1
            stats["matches"] += len(m)
            db.write_matches(id0, id1, m.astype(np.uint32))
            if len(m) == 0:
                continue
            err, cam1_from_cam0, E = epipolar_errors(reference, id0, id1, keypoints[id0][m[:, 0]],
                                                     keypoints[id1][m[:, 1]])
            inliers = m[err <= conf["max_epipolar_error"]]
            if len(inliers) < conf["min_inliers"]:
                continue
            geometry = pycolmap.TwoViewGeometry()
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
            geometry.inlier_matches = inliers.astype(np.uint32)
            geometry.E = E
            geometry.cam2_from_cam1 = cam1_from_cam0
            db.write_two_view_geometry(id0, id1, geometry)
            stats["verified"] += 1
            stats["inliers"] += len(inliers)
    return stats


def main(sfm_dir: Path, reference_model: Path, image_dir: Path, pairs_path: Path, features: Path,
         matches: Path, conf: dict | None = None, overwrite: bool = False,
         skip_images: set[str] = frozenset()) -> Path:
    """Triangulate ``reference_model`` (poses kept fixed) into ``sfm_dir``; skipped if already complete.

    ``skip_images``: reference images left out on purpose (unreadable), imported without keypoints.
    """
    conf = {**DEFAULT_CONF, **(conf or {})}
    sfm_dir = Path(sfm_dir)
    if (sfm_dir / "points3D.bin").exists() and not overwrite:
        rec = pycolmap.Reconstruction(str(sfm_dir))
        logger.info("triangulate: reusing %s (%d points)", sfm_dir, rec.num_points3D())
        return sfm_dir
    reference = pycolmap.Reconstruction(str(reference_model))
    if reference.num_images() == 0:
        raise TriangulationError(f"{reference_model}: reference model has no images")
    work = sfm_dir.with_name(sfm_dir.name + ".partial")
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    database = work / "database.db"
    with reporting_full_disk_in_pycolmap(database):
        image_ids = create_database(reference, database)
    pairs = [p for p in unique_pairs(read_pairs(pairs_path))
             if p[0] in image_ids and p[1] in image_ids and not set(p) & set(skip_images)]
    if not pairs:
        raise TriangulationError(f"{pairs_path}: no pair of reference images to triangulate from")
    with reporting_full_disk_in_pycolmap(database):
        stats = import_and_verify(reference, database, image_ids, pairs, features, matches, conf, skip_images)
    if stats["verified"] == 0:
        raise TriangulationError(f"{matches}: no pair has {conf['min_inliers']} matches consistent with the "
                                 f"known poses (max {conf['max_epipolar_error']} px)")
    faults.checkpoint("triangulate", 0)
    options = pycolmap.IncrementalPipelineOptions()
    rec = pycolmap.triangulate_points(reference, str(database), str(image_dir), str(work),
                                      clear_points=True, options=options, refine_intrinsics=False)
    if rec.num_points3D() == 0:
        raise TriangulationError(f"triangulation of {reference_model} produced no 3D points")
    write_model(rec, work)
    if sfm_dir.exists():
        shutil.rmtree(sfm_dir)
    work.rename(sfm_dir)
    logger.info("triangulate: %d/%d pairs verified (%.0f%% of %d matches are inliers), %d points, "
                "mean track %.2f, reprojection %.2f px -> %s", stats["verified"], stats["pairs"],
                100 * stats["inliers"] / max(stats["matches"], 1), stats["matches"], rec.num_points3D(),
                rec.compute_mean_track_length(), rec.compute_mean_reprojection_error(), sfm_dir)
    return sfm_dir
