"""Embedded default scene: a deterministic metric town rendered into an Aachen-Day-Night-like folder.

Lets the whole localization pipeline run on a fresh machine with nothing downloaded. The world frame is
x east, y north, z up, in metres (ground z = 0, town in [-30, 30]^2); cameras follow COLMAP (x right,
y down, z forward, x_cam = R x_world + t, pixel centres at integer + 0.5). Layout under ``root``::

    images_upright/db/db_0000.jpg, images_upright/query/{day,night}/{day,night}_0000.jpg
    queries/{day,night}_time_queries_with_intrinsics.txt   name PINHOLE W H fx fy cx cy
    3D-models/database_intrinsics.txt                       name PINHOLE W H fx fy cx cy
    3D-models/reference/                                    COLMAP model of the db images, no points
    gt/query_poses.txt                                      name qw qx qy qz tx ty tz (world-to-camera)
    scene.json                                              written last: version, seed, parameters, ...
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from ..nvm import rotmat_to_qvec
from .render import (INNER_HALF, SCENE_VERSION, TOWN_HALF, Scene, cast_rays, make_scene,
                               render_view)

__all__ = ["SCENE_VERSION", "Scene", "generate", "make_scene", "render_view", "look_at", "rotmat_to_qvec",
           "covisibility", "image_rng"]

FRAME_DOC = ("world: x east, y north, z up, metres, ground plane z=0, town block [-30,30]x[-30,30]; "
             "camera: COLMAP (x right, y down, z forward), x_cam = R x_world + t, "
             "pixel (col i,row j) centred at (i+0.5, j+0.5); quaternions Hamilton, w first")
CAMERA_REGION = 31.0


def look_at(center, yaw_deg: float, pitch_deg: float = 0.0, roll_deg: float = 0.0):
    """World-to-camera (R, t) of a camera at ``center`` looking along yaw (from +x towards +y) and pitch (up)."""
    y, p, r = np.deg2rad([yaw_deg, pitch_deg, roll_deg])
    z = np.array([np.cos(p) * np.cos(y), np.cos(p) * np.sin(y), np.sin(p)])
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    yv = np.cross(z, x)
    x, yv = np.cos(r) * x + np.sin(r) * yv, -np.sin(r) * x + np.cos(r) * yv
    R = np.stack([x, yv, z])
    return R, -R @ np.asarray(center, np.float64)


DB_CLUSTER = 3
QUERY_OFFSET_M = (3.0, 12.0)
QUERY_YAW_DEG = (15, 50)


def _grid_rays(R, t, K, width, height, nx, ny):
    u = (np.arange(nx) + 0.5) * width / nx
    v = (np.arange(ny) + 0.5) * height / ny
    uu, vv = np.meshgrid(u, v)
    dc = np.stack([(uu.ravel() - K[0, 2]) / K[0, 0], (vv.ravel() - K[1, 2]) / K[1, 1], np.ones(uu.size)], 1)
    dw = dc @ R
    return dw / np.linalg.norm(dw, axis=1, keepdims=True)


def _view_ok(scene: Scene, cams, width, height, nx=9, ny=6):
    """Whether each camera mostly sees building facades at 6-30 m and nothing closer than 3 m."""
    dirs, origins = [], []
    for R, t, K in cams:
        dirs.append(_grid_rays(R, t, K, width, height, nx, ny))
        origins.append(np.repeat((-R.T @ t)[None], nx * ny, 0))
    dist, face = cast_rays(scene, np.concatenate(origins), np.concatenate(dirs))
    dist = dist.reshape(len(cams), -1)
    face = face.reshape(len(cams), -1)
    wall = (face >= 0) & (face < scene.ground_face) & (face % 6 < 4)
    ok = np.zeros(len(cams), bool)
    for i in range(len(cams)):
        d = dist[i][wall[i]]
        if wall[i].mean() < 0.5:
            continue
        med = np.median(d)
        ok[i] = 6.0 <= med <= 30.0 and np.min(dist[i]) > 3.0
    return ok


def covisibility(scene: Scene, cam_a, cams_b, width, height, nx=16, ny=12) -> np.ndarray:
    """Share of camera a's visible surface (pixel grid) that each camera b sees at a matchable scale.

    A point counts when it is unoccluded and inside b, its image scale in a and b differs by less than
    2x and the two viewing rays meet at under 45 degrees; cameras are (R, t, K) triples.
    """
    Ra, ta, Ka = cam_a
    Ca = -Ra.T @ ta
    dirs = _grid_rays(Ra, ta, Ka, width, height, nx, ny)
    dist, face = cast_rays(scene, Ca, dirs)
    keep = (face >= 0) & (dist < 80)
    if not keep.any():
        return np.zeros(len(cams_b))
    P = Ca + dist[keep, None] * dirs[keep]
    da = dist[keep]
    fa = np.sqrt(Ka[0, 0] * Ka[1, 1])
    out = np.zeros(len(cams_b))
    origins, rays, owners, lengths = [], [], [], []
    for j, (R, t, K) in enumerate(cams_b):
        pc = P @ R.T + t
        uv = pc[:, :2] / np.maximum(pc[:, 2:3], 1e-9) * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
        C = -R.T @ t
        v = P - C
        n = np.linalg.norm(v, axis=1)
        scale = (fa / da) / (np.sqrt(K[0, 0] * K[1, 1]) / n)
        cos = np.einsum("ij,ij->i", v / n[:, None], dirs[keep])
        ok = ((pc[:, 2] > 0.1) & (uv[:, 0] >= 0) & (uv[:, 0] < width) & (uv[:, 1] >= 0) & (uv[:, 1] < height)
              & (scale > 0.5) & (scale < 2.0) & (cos > np.cos(np.pi / 4)))
        if not ok.any():
            continue
        origins.append(np.repeat(C[None], ok.sum(), 0))
        rays.append(v[ok] / n[ok, None])
        owners.append(np.full(ok.sum(), j))
        lengths.append(n[ok])
    if origins:
        d, _ = cast_rays(scene, np.concatenate(origins), np.concatenate(rays))
        n = np.concatenate(lengths)
        vis = np.abs(d - n) < 0.02 + 0.002 * n
        out += np.bincount(np.concatenate(owners), weights=vis, minlength=len(cams_b))
    return out / keep.sum()


def _neighbour_view(scene: Scene, anchor, K, rng, width, height, offset, yaw, min_covisibility=0.4,
                    pitch=(-2, 6), roll=0.0):
    """A view ``offset`` metres from ``anchor``, turned by ``yaw`` degrees either way, that still sees at
    least ``min_covisibility`` of what the anchor sees; the anchor itself if none is found."""
    Ra, ta, _ = anchor
    Ca = -Ra.T @ ta
    yaw_a = np.rad2deg(np.arctan2(Ra[2, 1], Ra[2, 0]))
    for _ in range(500):
        ang = rng.uniform(0, 2 * np.pi)
        r = rng.uniform(*offset)
        C = np.array([Ca[0] + r * np.cos(ang), Ca[1] + r * np.sin(ang), rng.uniform(1.5, 1.8)])
        if not scene.free_space(C[None, :2], 1.2)[0]:
            continue
        R, t = look_at(C, yaw_a + rng.choice([-1, 1]) * rng.uniform(*yaw), rng.uniform(*pitch),
                       rng.uniform(-roll, roll) if roll else 0.0)
        if not _view_ok(scene, [(R, t, K)], width, height)[0]:
            continue
        if covisibility(scene, (R, t, K), [anchor], width, height, 12, 9)[0] < min_covisibility:
            continue
        return R, t, K
    return anchor


def _sample_cameras(scene: Scene, seed, num_db, num_day, num_night, width, height):
    """Database cameras in small clusters (an anchor spread by farthest-point sampling plus neighbours 1–3 m
    away), so that every facade is seen by several db images and can be triangulated, as in Aachen's
    database; queries perturbed from db views."""
    rng = np.random.default_rng([int(seed), 1])
    f_db = round(0.75 * width, 3)
    K_db = np.array([[f_db, 0, width / 2], [0, f_db, height / 2], [0, 0, 1.0]])
    cands = []
    while len(cands) < max(8 * num_db, 200):
        xy = rng.uniform(-CAMERA_REGION, CAMERA_REGION, (256, 2))
        xy = xy[scene.free_space(xy, 1.5)]
        batch = []
        for p in xy:
            C = np.array([p[0], p[1], rng.uniform(1.5, 1.8)])
            R, t = look_at(C, rng.uniform(0, 360), rng.uniform(-2, 6))
            batch.append((R, t, K_db))
        ok = _view_ok(scene, batch, width, height)
        cands += [c for c, k in zip(batch, ok) if k]
    feats = np.array([np.concatenate([-R.T @ t, 6.0 * R[2]]) for R, t, _ in cands])
    num_anchors = max(1, -(-num_db // DB_CLUSTER))
    chosen = [int(rng.integers(len(cands)))]
    dmin = np.linalg.norm(feats - feats[chosen[0]], axis=1)
    while len(chosen) < num_anchors:
        k = int(np.argmax(dmin))
        chosen.append(k)
        dmin = np.minimum(dmin, np.linalg.norm(feats - feats[k], axis=1))
    anchors = [cands[k] for k in chosen]
    db = []
    for i in range(num_db):
        anchor = anchors[i % num_anchors]
        if i < num_anchors:
            db.append(anchor)
            continue
        db.append(_neighbour_view(scene, anchor, K_db, rng, width, height, offset=(1.0, 3.0), yaw=(5, 20)))

    def queries(n, stream):
        qrng = np.random.default_rng([int(seed), stream])
        anchors = qrng.permutation(len(db))
        out = []
        for i in range(n):
            a = int(anchors[i % len(db)])
            for _ in range(500):
                f = round(qrng.uniform(0.65, 0.875) * width, 3)
                K = np.array([[f, 0, round(width / 2 + qrng.uniform(-4, 4), 3)],
                              [0, f, round(height / 2 + qrng.uniform(-4, 4), 3)], [0, 0, 1.0]])
                view = _neighbour_view(scene, db[a], K, qrng, width, height, offset=QUERY_OFFSET_M,
                                       yaw=QUERY_YAW_DEG, min_covisibility=0.15, pitch=(-4, 8), roll=3.0)
                if view is not db[a]:
                    out.append((view, a))
                    break
            else:
                raise RuntimeError(f"could not place query {i} near db {a}")
        return out

    return db, queries(num_day, 2), queries(num_night, 3)


def image_rng(seed: int, group: int, index: int) -> np.random.Generator:
    """Exposure/noise generator of one image (group 1: db, 2: day queries, 3: night queries)."""
    return np.random.default_rng([int(seed), 100 + int(group), int(index)])


def _intr_line(name, K, width, height):
    vals = " ".join(repr(float(v)) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))
    return f"{name} PINHOLE {int(width)} {int(height)} {vals}\n"


def _pose_line(name, R, t):
    q = rotmat_to_qvec(R)
    return name + " " + " ".join(repr(float(x)) for x in (*q, *t)) + "\n"


def _params(seed, num_db, num_day, num_night, width, height):
    return dict(seed=int(seed), num_db=int(num_db), num_day=int(num_day), num_night=int(num_night),
                width=int(width), height=int(height))


def _is_complete(root: Path, params) -> bool:
    try:
        info = json.loads((root / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    if not (info.get("complete") is True and info.get("version") == SCENE_VERSION
            and info.get("parameters") == params):
        return False
    img = root / "images_upright"
    return ((img / "db" / f"db_{params['num_db'] - 1:04d}.jpg").exists()
            and (root / "3D-models" / "reference" / "images.bin").exists()
            and (root / "gt" / "query_poses.txt").exists())


def _is_ours(root: Path) -> bool:
    try:
        info = json.loads((root / "scene.json").read_text())
    except (OSError, ValueError):
        return False
    return isinstance(info, dict) and str(info.get("version", "")).startswith("synthetic-town")


def _write_model(path: Path, names, cams, width, height):
    rec = pycolmap.Reconstruction()
    for i, (name, (R, t, K)) in enumerate(zip(names, cams), 1):
        cam = pycolmap.Camera(model="PINHOLE", width=width, height=height,
                              params=[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], camera_id=i)
        rec.add_camera_with_trivial_rig(cam)
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(R), np.asarray(t, np.float64))
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i, image_id=i), pose)
    path.mkdir(parents=True, exist_ok=True)
    rec.write(str(path))


def generate(root: str | Path, seed: int = 0, num_db: int = 36, num_day: int = 10, num_night: int = 10,
             width: int = 800, height: int = 600, overwrite: bool = False) -> Path:
    """Render the town of ``seed`` into ``root`` (Aachen-like layout) and return ``root``.

    Returns at once if ``root`` already holds a complete dataset of this version and these parameters.
    A folder holding another dataset made by this function is replaced; any other non-empty folder is
    only replaced with ``overwrite=True``. Everything is written to a sibling temporary folder that is
    renamed into place at the end, so an interrupted run never leaves a partial dataset.
    """
    root = Path(root)
    params = _params(seed, num_db, num_day, num_night, width, height)
    if width < 640 or height < 480:
        raise ValueError("images must be at least 640x480")
    if not overwrite and _is_complete(root, params):
        return root
    if root.exists() and any(root.iterdir()) and not overwrite and not _is_ours(root):
        raise FileExistsError(f"{root} exists and does not hold a synthetic dataset; pass overwrite=True")

    scene = make_scene(seed)
    db, day, night = _sample_cameras(scene, seed, num_db, num_day, num_night, width, height)
    root.parent.mkdir(parents=True, exist_ok=True)
    tmp = root.parent / f".{root.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        _write_dataset(tmp, scene, seed, params, db, day, night, width, height)
        _swap_into_place(tmp, root, params, overwrite)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return root


def _write_dataset(tmp: Path, scene, seed, params, db, day, night, width, height):
    img_dir = tmp / "images_upright"
    db_names = [f"db/db_{i:04d}.jpg" for i in range(len(db))]
    day_names = [f"query/day/day_{i:04d}.jpg" for i in range(len(day))]
    night_names = [f"query/night/night_{i:04d}.jpg" for i in range(len(night))]
    for sub in ("db", "query/day", "query/night"):
        (img_dir / sub).mkdir(parents=True, exist_ok=True)
    jobs = [(n, c, "day", (1, i)) for i, (n, c) in enumerate(zip(db_names, db))]
    jobs += [(n, c, "day", (2, i)) for i, (n, (c, _)) in enumerate(zip(day_names, day))]
    jobs += [(n, c, "night", (3, i)) for i, (n, (c, _)) in enumerate(zip(night_names, night))]

    def work(job):
        name, (R, t, K), cond, key = job
        rng = image_rng(seed, *key)
        img = render_view(scene, R, t, K, width, height, cond, rng)
        ok, buf = cv2.imencode(".jpg", img[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])
        if not ok:
            raise RuntimeError(f"JPEG encoding failed for {name}")
        (img_dir / name).write_bytes(buf.tobytes())

    with ThreadPoolExecutor(max_workers=max(1, min(2, os.cpu_count() or 1))) as ex:
        list(ex.map(work, jobs))

    (tmp / "queries").mkdir()
    (tmp / "queries" / "day_time_queries_with_intrinsics.txt").write_text(
        "".join(_intr_line(n, K, width, height) for n, ((_, _, K), _) in zip(day_names, day)))
    (tmp / "queries" / "night_time_queries_with_intrinsics.txt").write_text(
        "".join(_intr_line(n, K, width, height) for n, ((_, _, K), _) in zip(night_names, night)))
    (tmp / "3D-models").mkdir()
    (tmp / "3D-models" / "database_intrinsics.txt").write_text(
        "".join(_intr_line(n, K, width, height) for n, (_, _, K) in zip(db_names, db)))
    _write_model(tmp / "3D-models" / "reference", db_names, db, width, height)
    (tmp / "gt").mkdir()
    (tmp / "gt" / "query_poses.txt").write_text(
        "".join(_pose_line(n, R, t) for n, ((R, t, _), _) in zip(day_names + night_names, day + night)))

    overlap = {}
    for n, (cam, a) in zip(day_names + night_names, day + night):
        cov = covisibility(scene, cam, db, width, height)
        top = np.argsort(-cov, kind="stable")[:10]
        overlap[n] = {"anchor": db_names[a],
                      "covisible": [[db_names[j], round(float(cov[j]), 3)] for j in top if cov[j] > 0.02]}
    db_overlap = {}
    for i, cam in enumerate(db):
        cov = covisibility(scene, cam, db, width, height)
        cov[i] = 0
        top = np.argsort(-cov, kind="stable")[:10]
        db_overlap[db_names[i]] = [[db_names[j], round(float(cov[j]), 3)] for j in top if cov[j] > 0.02]
    info = {
        "version": SCENE_VERSION,
        "seed": int(seed),
        "parameters": params,
        "units": "metres",
        "frame": FRAME_DOC,
        "town_half_extent": TOWN_HALF,
        "ground_fine_half_extent": INNER_HALF,
        "boxes": [{"kind": k, "min": [round(float(v), 6) for v in lo], "max": [round(float(v), 6) for v in hi]}
                  for k, lo, hi in zip(scene.kind, scene.lo, scene.hi)],
        "lamps": np.round(scene.lamps, 6).tolist(),
        "sun_direction": np.round(scene.sun, 6).tolist(),
        "overlap_note": "covisible: share of a 16x12 pixel grid's surface points that the db image sees unoccluded, "
                        "at < 2x scale change and < 45 deg viewing-angle change",
        "query_overlap": overlap,
        "db_overlap": db_overlap,
        "complete": True,
    }
    (tmp / "scene.json").write_text(json.dumps(info, indent=1))


def _swap_into_place(tmp: Path, root: Path, params, overwrite: bool):
    if not overwrite and _is_complete(root, params):
        return
    old = None
    if root.exists():
        old = root.parent / f".{root.name}.old-{os.getpid()}-{uuid.uuid4().hex[:8]}"
        os.replace(root, old)
    try:
        os.replace(tmp, root)
    except OSError:
        if _is_complete(root, params):
            return
        if old is not None and not root.exists():
            os.replace(old, root)
            old = None
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
