"""The embedded synthetic town: layout, determinism, geometric consistency, caching, image content."""
from __future__ import annotations

import json
import re
import time
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest

from loc_pipeline.datasets import synthetic
from loc_pipeline.datasets.synthetic import SCENE_VERSION, generate, make_scene, render_view

SMALL = dict(num_db=4, num_day=2, num_night=2, width=640, height=480)
FLOAT = r"-?\d+(\.\d+)?(e-?\d+)?"


@pytest.fixture(scope="module")
def small(tmp_path_factory) -> Path:
    return generate(tmp_path_factory.mktemp("syn") / "town", seed=0, **SMALL)


@pytest.fixture(scope="module")
def scene():
    return make_scene(0)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _intrinsics(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        name, model, w, h, fx, fy, cx, cy = line.split()
        out[name] = np.array([[float(fx), 0, float(cx)], [0, float(fy), float(cy)], [0, 0, 1]])
    return out


def _gt(path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    out = {}
    for line in path.read_text().splitlines():
        name, *v = line.split()
        qw, qx, qy, qz, tx, ty, tz = map(float, v)
        R = pycolmap.Rotation3d(np.array([qx, qy, qz, qw])).matrix()
        out[name] = (np.array(R), np.array([tx, ty, tz]))
    return out


def _model_poses(root: Path):
    rec = pycolmap.Reconstruction(str(root / "3D-models" / "reference"))
    out = {}
    for im in rec.images.values():
        pose = im.cam_from_world()
        out[im.name] = (np.array(pose.rotation.matrix()), np.array(pose.translation),
                        np.array(rec.cameras[im.camera_id].calibration_matrix()))
    return rec, out


def test_layout_and_formats(small):
    img = small / "images_upright"
    assert sorted(p.name for p in (img / "db").iterdir()) == [f"db_{i:04d}.jpg" for i in range(4)]
    for cond in ("day", "night"):
        assert sorted(p.name for p in (img / "query" / cond).iterdir()) == [f"{cond}_{i:04d}.jpg" for i in range(2)]
        lines = (small / "queries" / f"{cond}_time_queries_with_intrinsics.txt").read_text().splitlines()
        assert len(lines) == 2
        for i, line in enumerate(lines):
            assert re.fullmatch(rf"query/{cond}/{cond}_{i:04d}\.jpg PINHOLE 640 480( {FLOAT}){{4}}", line), line
            fx, fy, cx, cy = map(float, line.split()[4:])
            assert 400 < fx < 600 and fx == fy and abs(cx - 320) < 8 and abs(cy - 240) < 8
    db_lines = (small / "3D-models" / "database_intrinsics.txt").read_text().splitlines()
    assert db_lines == [f"db/db_{i:04d}.jpg PINHOLE 640 480 480.0 480.0 320.0 240.0" for i in range(4)]
    gt = (small / "gt" / "query_poses.txt").read_text().splitlines()
    assert [g.split()[0] for g in gt] == [f"query/day/day_{i:04d}.jpg" for i in range(2)] + \
        [f"query/night/night_{i:04d}.jpg" for i in range(2)]
    for line in gt:
        q = np.array(line.split()[1:5], float)
        assert abs(np.linalg.norm(q) - 1) < 1e-12 and q[0] >= 0
    for p in img.rglob("*.jpg"):
        im = cv2.imread(str(p))
        assert im.shape == (480, 640, 3)
    info = json.loads((small / "scene.json").read_text())
    assert info["complete"] is True and info["version"] == SCENE_VERSION and info["seed"] == 0
    assert info["units"] == "metres" and "z up" in info["frame"]
    assert info["parameters"] == dict(seed=0, **SMALL)
    assert set(info["query_overlap"]) == {g.split()[0] for g in gt}
    assert not [p for p in small.parent.iterdir() if p.name.startswith(".")]


def test_metric_scene(scene, small):
    heights = [hi[2] for hi, k in zip(scene.hi, scene.kind) if k == "building"]
    assert 6 <= len(heights) <= 12 and min(heights) >= 6 and max(heights) <= 20
    _, db = _model_poses(small)
    gt = _gt(small / "gt" / "query_poses.txt")
    for R, t, *_ in list(db.values()) + list(gt.values()):
        C = -R.T @ t
        assert 1.4 <= C[2] <= 1.9 and np.all(np.abs(C[:2]) < 34)
        assert abs(R[2, 2]) < np.sin(np.deg2rad(10))
        assert scene.free_space(C[None, :2], 1.0)[0]
    info = json.loads((small / "scene.json").read_text())
    for name, (R, t) in gt.items():
        Ra, ta, _ = db[info["query_overlap"][name]["anchor"]]
        offset = np.linalg.norm((R.T @ t - Ra.T @ ta)[:2])
        lo, hi = synthetic.QUERY_OFFSET_M
        assert lo - 1e-6 <= offset <= hi + 1e-6


def test_reference_model_matches_rendered_poses(small, scene):
    rec, db = _model_poses(small)
    assert rec.num_images() == 4 and rec.num_points3D() == 0
    cams, _, _ = synthetic._sample_cameras(scene, 0, 4, 2, 2, 640, 480)
    for i, (R, t, K) in enumerate(cams):
        Rm, tm, Km = db[f"db/db_{i:04d}.jpg"]
        assert np.allclose(Rm, R, atol=1e-12) and np.allclose(tm, t, atol=1e-12) and np.allclose(Km, K)
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        assert cam.model_name == "PINHOLE" and (cam.width, cam.height) == (640, 480)


def test_depth_backprojection_and_corners(small, scene):
    _, db = _model_poses(small)
    qK = {**_intrinsics(small / "queries" / "day_time_queries_with_intrinsics.txt"),
          **_intrinsics(small / "queries" / "night_time_queries_with_intrinsics.txt")}
    views = [(n, R, t, K) for n, (R, t, K) in db.items()]
    views += [(n, R, t, qK[n]) for n, (R, t) in _gt(small / "gt" / "query_poses.txt").items()]
    groups = {"db": 1, "day": 2, "night": 3}
    rng = np.random.default_rng(0)
    corners_checked = 0
    for name, R, t, K in views:
        cond = "night" if "night" in name else "day"
        stem, index = Path(name).stem.split("_")
        rng = synthetic.image_rng(0, groups[stem], int(index))
        img, depth, ids = render_view(scene, R, t, K, 640, 480, cond, rng, return_depth=True, return_ids=True)
        stored = cv2.imread(str(small / "images_upright" / name))[:, :, ::-1]
        assert np.array_equal(ids == -1, ~np.isfinite(depth))
        diff = cv2.blur(stored.astype(np.float32), (5, 5)) - cv2.blur(img.astype(np.float32), (5, 5))
        assert np.abs(diff).mean() < 1.5
        ok = np.isfinite(depth)
        assert ok.mean() > 0.5
        jj, ii = np.nonzero(ok)
        pick = rng.choice(len(jj), 300, replace=False)
        jj, ii = jj[pick], ii[pick]
        z = depth[jj, ii].astype(np.float64)
        rays = np.linalg.inv(K) @ np.stack([ii + 0.5, jj + 0.5, np.ones_like(z)])
        X = (R.T @ (rays * z - t[:, None])).T
        assert scene.distance_to_surface(X).max() < 0.01
        C = -R.T @ t
        for b, (lo, hi) in enumerate(zip(scene.lo, scene.hi)):
            for c in np.array([[x, y, zc] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for zc in (hi[2],)]):
                pc = R @ c + t
                if pc[2] < 1:
                    continue
                u, v = (K @ pc)[:2] / pc[2]
                if not (4 <= u < 636 and 4 <= v < 476):
                    continue
                d = c - C
                dist, _ = synthetic.cast_rays(scene, C, (d / np.linalg.norm(d))[None])
                if dist[0] < np.linalg.norm(d) - 0.05:
                    continue
                block = ids[int(v) - 1:int(v) + 2, int(u) - 1:int(u) + 2]
                assert np.any(block // 6 == b) and len(np.unique(block)) >= 2, (name, c)
                corners_checked += 1
    assert corners_checked > 0


def test_determinism_and_seed(small, scene, tmp_path, monkeypatch):
    # the town of seed 0 built by the ``scene`` fixture, not by ``small``'s generate: still two make_scene(0) calls
    monkeypatch.setattr(synthetic, "make_scene", lambda seed, build=make_scene: scene if seed == 0 else build(seed))
    again = generate(tmp_path / "again", seed=0, **SMALL)
    assert _files(again) == _files(small)
    other = generate(tmp_path / "again", seed=1, **SMALL)
    assert json.loads((other / "scene.json").read_text())["seed"] == 1
    a, b = _files(small), _files(other)
    for name in ("images_upright/db/db_0000.jpg", "images_upright/query/night/night_0000.jpg",
                 "gt/query_poses.txt"):
        assert a[name] != b[name]


def test_cache_returns_without_rewriting(small):
    marker = small / "scene.json"
    before = {p: p.stat().st_mtime_ns for p in small.rglob("*") if p.is_file()}
    t0 = time.perf_counter()
    assert generate(small, seed=0, **SMALL) == small
    assert time.perf_counter() - t0 < 0.5
    assert {p: p.stat().st_mtime_ns for p in small.rglob("*") if p.is_file()} == before
    assert marker.exists()


def test_refuses_foreign_folder_and_leaves_nothing_on_crash(tmp_path, scene, monkeypatch):
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep")
    with pytest.raises(FileExistsError):
        generate(foreign, **SMALL)
    assert (foreign / "notes.txt").read_text() == "keep"

    monkeypatch.setattr(synthetic, "make_scene", lambda seed: scene)
    calls = []

    def boom(*args, **kwargs):
        calls.append(1)
        if len(calls) > 2:
            raise RuntimeError("crash")
        return render_view(*args, **kwargs)

    monkeypatch.setattr(synthetic, "render_view", boom)
    with pytest.raises(RuntimeError):
        generate(tmp_path / "crash", **SMALL)
    assert not (tmp_path / "crash").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_night_darker_and_sift_rich(small):
    img = small / "images_upright"
    gray = {p.name: cv2.imread(str(p), cv2.IMREAD_GRAYSCALE) for p in img.rglob("*.jpg")}
    day = np.mean([g.mean() for n, g in gray.items() if not n.startswith("night")])
    night = np.mean([g.mean() for n, g in gray.items() if n.startswith("night")])
    assert night < 0.8 * day
    sift = cv2.SIFT_create()
    counts = [len(sift.detect(gray[f"db_{i:04d}.jpg"])) for i in range(4)]
    assert counts[0] > 1000 and np.median(counts) > 1000, counts


def test_render_view_api(scene):
    R, t = synthetic.look_at([0.0, 0.0, 1.6], 30.0, 2.0)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    img = render_view(scene, R, t, K, 640, 480)
    assert img.shape == (480, 640, 3) and img.dtype == np.uint8
    assert np.array_equal(img, render_view(scene, R, t, K, 640, 480))
    assert np.allclose(synthetic.rotmat_to_qvec(R), np.roll(pycolmap.Rotation3d(R).quat, 1) *
                       np.sign(pycolmap.Rotation3d(R).quat[3]))
    with pytest.raises(ValueError):
        render_view(scene, R, t, K, 640, 480, condition="dusk")
