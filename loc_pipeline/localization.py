"""Stage 5: localize queries from 2D-3D matches through the triangulated model (pycolmap absolute pose).

Query keypoints matched to database keypoints that have a 3D point give 2D-3D correspondences (a query
keypoint may map to several 3D points, as in hloc); ``pycolmap.estimate_and_refine_absolute_pose`` runs
LO-RANSAC (12 px by default) and refinement. A query that fails is recorded as failed — never given a
database image's pose. Progress is journaled per query, so a rerun resumes after a crash.
"""
from __future__ import annotations

import json
import logging
import os
import time
from pathlib import Path

import numpy as np
import pycolmap
from .runtime.progress import tqdm

from matchers.base import UserError

from .runtime import faults
from .formats.io import atomic_write_text, get_keypoints, get_matches, open_h5, parse_retrieval, write_poses

logger = logging.getLogger("loc_pipeline")

DEFAULT_CONF = {"ransac_max_error": 12.0, "covisibility_clustering": False, "seed": 0,
                "refine_focal_length": False, "min_inlier_ratio": 0.01, "max_num_trials": 10000}


class LocalizationError(UserError, ValueError):
    """Localization inputs that cannot work: no queries, or queries absent from the pairs."""


def covisibility_clusters(rec: pycolmap.Reconstruction, image_ids: list[int]) -> list[list[int]]:
    """Connected components of the retrieved images linked by shared 3D points, largest first (hloc)."""
    todo = set(image_ids)
    clusters = []
    while todo:
        seed = todo.pop()
        cluster, frontier = [seed], [seed]
        while frontier:
            image = rec.images[frontier.pop()]
            linked = {el.image_id for p in image.points2D if p.has_point3D()
                      for el in rec.points3D[p.point3D_id].track.elements}
            for j in linked & todo:
                todo.discard(j)
                cluster.append(j)
                frontier.append(j)
        clusters.append(sorted(cluster))
    return sorted(clusters, key=lambda c: (-len(c), c[0]))


def correspondences_2d3d(rec: pycolmap.Reconstruction, matches_file, query: str, db_ids: list[int]):
    """Indices of query keypoints and the ids of the 3D points they match through ``db_ids``."""
    kp_to_3d: dict[int, list[int]] = {}
    for image_id in db_ids:
        image = rec.images[image_id]
        if image.num_points3D == 0:
            continue
        p3d = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], dtype=np.int64)
        m, _ = get_matches(matches_file, query, image.name)
        if len(m) == 0:
            continue
        m = m[p3d[m[:, 1]] != -1]
        for q_idx, db_idx in m:
            ids = kp_to_3d.setdefault(int(q_idx), [])
            if p3d[db_idx] not in ids:
                ids.append(int(p3d[db_idx]))
    idx = [i for i in sorted(kp_to_3d) for _ in kp_to_3d[i]]
    ids = [j for i in sorted(kp_to_3d) for j in kp_to_3d[i]]
    return np.array(idx, dtype=np.int64), np.array(ids, dtype=np.int64)


def estimate_pose(rec, camera, kpq, idx, ids, conf):
    if len(idx) < 4:
        return None
    points2D = kpq[idx]
    points3D = np.array([rec.points3D[j].xyz for j in ids], dtype=np.float64)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = conf["ransac_max_error"]
    est.ransac.min_inlier_ratio = conf["min_inlier_ratio"]
    est.ransac.max_num_trials = conf["max_num_trials"]
    est.estimate_focal_length = conf["refine_focal_length"]
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = conf["refine_focal_length"]
    return pycolmap.estimate_and_refine_absolute_pose(points2D, points3D, camera, est, ref)


def localize_query(rec, name_to_id, camera, query, db_names, features, matches_file, conf) -> dict:
    """One query's journal entry: success, pose (cam_from_world), matches, inliers, time."""
    start = time.perf_counter()
    pycolmap.set_random_seed(conf["seed"])
    db_ids = [name_to_id[n] for n in db_names if n in name_to_id]
    kpq = get_keypoints(features, query) + 0.5
    entry = {"name": query, "success": False, "num_matches": 0, "num_inliers": 0, "num_db": len(db_ids)}
    clusters = covisibility_clusters(rec, db_ids) if conf["covisibility_clustering"] else [db_ids]
    best = None
    for cluster in clusters:
        idx, ids = correspondences_2d3d(rec, matches_file, query, cluster)
        ret = estimate_pose(rec, camera, kpq, idx, ids, conf)
        entry["num_matches"] = max(entry["num_matches"], len(idx))
        if ret is not None and (best is None or ret["num_inliers"] > best[0]["num_inliers"]):
            best = (ret, len(idx))
    if best is not None:
        ret, n = best
        pose = ret["cam_from_world"]
        entry.update(success=True, num_matches=n, num_inliers=int(ret["num_inliers"]),
                     qvec_xyzw=[float(v) for v in pose.rotation.quat], tvec=[float(v) for v in pose.translation])
    entry["time_s"] = time.perf_counter() - start
    return entry


def read_journal(path: Path) -> dict[str, dict]:
    """Completed entries of a journal; a last line cut by a crash is ignored."""
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                entry = json.loads(line)
                done[entry["name"]] = entry
            except (json.JSONDecodeError, KeyError):
                continue
    return done


def entry_pose(entry: dict) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array(entry["qvec_xyzw"])), np.array(entry["tvec"]))


def main(reference_sfm: Path, queries: list[tuple[str, pycolmap.Camera]], pairs_path: Path, features: Path,
         matches: Path, results: Path, conf: dict | None = None, overwrite: bool = False) -> Path:
    """Localize ``queries`` and write hloc's results file plus ``<results>_log.csv`` (one row per query)."""
    conf = {**DEFAULT_CONF, **(conf or {})}
    if not queries:
        raise LocalizationError("the query list is empty")
    retrieval = parse_retrieval(pairs_path)
    missing = [q for q, _ in queries if q not in retrieval]
    if missing:
        raise LocalizationError(f"{pairs_path}: {len(missing)} query(ies) have no pairs, e.g. '{missing[0]}'")
    rec = pycolmap.Reconstruction(str(reference_sfm))
    name_to_id = {im.name: i for i, im in rec.images.items()}
    results = Path(results)
    journal = results.with_name(results.name + ".journal")
    stamp = json.dumps({"conf": conf, "pairs": str(pairs_path), "matches": str(matches), "sfm": str(reference_sfm)},
                       sort_keys=True)
    header = results.with_name(results.name + ".journal.config")
    if overwrite or not header.exists() or header.read_text() != stamp:
        journal.unlink(missing_ok=True)
        atomic_write_text(header, stamp)
    done = read_journal(journal)
    todo = [(q, cam) for q, cam in queries if q not in done]
    with open_h5(matches) as matches_file, open(journal, "a") as log:
        for query, camera in tqdm(todo, desc="localize", unit="query", disable=not todo):
            entry = localize_query(rec, name_to_id, camera, query, retrieval[query], features, matches_file, conf)
            log.write(json.dumps(entry) + "\n")
            log.flush()
            os.fsync(log.fileno())
            done[query] = entry
            faults.checkpoint("localize", len(done))
    entries = [done[q] for q, _ in queries]
    write_poses(results, {e["name"]: entry_pose(e) for e in entries if e["success"]})
    write_log(results, entries)
    n_ok = sum(e["success"] for e in entries)
    logger.info("localize: %d / %d queries localized (%d failed), median %d inliers -> %s", n_ok, len(entries),
                len(entries) - n_ok, int(np.median([e["num_inliers"] for e in entries])), results)
    return results


def write_log(results: Path, entries: list[dict]) -> None:
    rows = ["name,success,num_db,num_matches,num_inliers,time_s\n"] + [
        f"{e['name']},{int(e['success'])},{e['num_db']},{e['num_matches']},{e['num_inliers']},{e['time_s']:.4f}\n"
        for e in entries]
    atomic_write_text(log_path(results), "".join(rows))


def write_all_failed(queries: list[tuple[str, pycolmap.Camera]], results: Path, reason: str) -> Path:
    """Results of a split whose model could not be built: no pose, every query logged as failed."""
    write_poses(results, {})
    write_log(results, [{"name": q, "success": False, "num_db": 0, "num_matches": 0, "num_inliers": 0,
                         "time_s": 0.0} for q, _ in queries])
    logger.info("localize: 0 / %d queries localized (%s) -> %s", len(queries), reason, results)
    return Path(results)


def log_path(results: Path) -> Path:
    return Path(results).with_name(Path(results).stem + "_log.csv")


def read_log(results: Path) -> dict[str, dict]:
    """The per-query log written next to a results file."""
    lines = log_path(results).read_text().splitlines()
    keys = lines[0].split(",")
    return {row.split(",")[0]: dict(zip(keys, row.split(","))) for row in lines[1:]}
