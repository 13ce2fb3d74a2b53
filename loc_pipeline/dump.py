"""Dump SIFT 1-NN correspondences of posed image pairs into an OANet-format hdf5 file (spec §6).

SIFT (2000 keypoints, contrastThreshold 1e-5), 1-NN by descriptor L2 with ratio d1/d2 and mutual flags,
intrinsics-normalized coordinates, episym labels, GT relative pose dR = R_j R_i^T and unit dt. Pairs are kept when
their optical axes differ by less than ``--max-angle`` degrees, the baseline is non-zero and at least
``--min-inliers`` correspondences are GT inliers (a visibility proxy). Synthetic towns are first restricted to the
pairs whose rendered covisible share (``scene.json``) is at least ``--min-overlap``: db-db and query-db pairs.

Sources: Strecha ``.camera`` scenes, Middlebury ``*_par.txt``, synthetic towns (seeds ≥ 100; seed 0 is the demo
scene and is refused), KITTI odometry excerpts (``poses.txt`` + ``calib.txt``; pairs a few frames apart), any
images + COLMAP model (``custom``), unposed photos reconstructed here or a COLMAP model with its points (``sfm``:
pairs by covisibility, labels from the SfM poses), and pure-geometry random scenes (``geometric``).

``--night-fraction F`` replaces the second image of a share F of the pairs by its night-like version
(``loc_pipeline.datasets.photometric.night_like``), so that real photos carry day–night appearance change.
"""
from __future__ import annotations

import argparse
import itertools
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from .runtime.progress import tqdm

from loc_pipeline.datasets.photometric import night_like, night_seed

from matchers.training.data import episym_np, write_pairs

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".ppm", ".bmp", ".tif", ".tiff")


@dataclass
class View:
    """One posed image: world-to-camera R, t and pixel intrinsics K (OpenCV pixel-centre convention)."""

    name: str
    path: Path | None
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    image: np.ndarray | None = None


def load_strecha(scene_dir: Path) -> list[View]:
    """Strecha scene: ``images/*.jpg`` + ``gt_dense_cameras/<img>.camera`` (R camera-to-world, C centre)."""
    views = []
    for cam in sorted((scene_dir / "gt_dense_cameras").glob("*.camera")):
        v = np.array(cam.read_text().split(), dtype=np.float64)
        K, R_cw, C, (w, h) = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24], v[24:26]
        img = scene_dir / "images" / cam.name[: -len(".camera")]
        if not img.exists():
            continue
        iw, ih = _image_size(img)
        if abs(iw - w) > 1 or abs(ih - h) > 1:
            s = np.diag([iw / w, ih / h, 1.0])
            K = s @ K
            K[0, 2] = (v[2] + 0.5) * iw / w - 0.5
            K[1, 2] = (v[5] + 0.5) * ih / h - 0.5
        R = R_cw.T
        views.append(View(img.name, img, K, R, -R @ C))
    return views


def load_middlebury(scene_dir: Path) -> list[View]:
    """Middlebury ``*_par.txt``: ``name k11..k33 r11..r33 t1 t2 t3`` with P = K[R|t] world-to-camera."""
    par = next(iter(sorted(scene_dir.glob("*_par.txt"))))
    lines = par.read_text().split("\n")[1:]
    views = []
    for line in lines:
        tok = line.split()
        if len(tok) < 22:
            continue
        v = np.array(tok[1:22], dtype=np.float64)
        views.append(View(tok[0], scene_dir / tok[0], v[:9].reshape(3, 3), v[9:18].reshape(3, 3), v[18:21]))
    return views


def load_colmap(images_dir: Path, model_dir: Path) -> list[View]:
    """Images + a COLMAP model (pinhole-like cameras); COLMAP's 0.5 pixel offset is removed."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    views = []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        pose = image.cam_from_world
        pose = pose() if callable(pose) else pose
        path = images_dir / image.name
        if not path.exists():
            continue
        views.append(_colmap_view(image.name, path, rec.cameras[image.camera_id], pose))
    return views


def load_kitti(seq_dir: Path) -> list[View]:
    """KITTI odometry excerpt (``loc_pipeline.datasets.kitti.read_excerpt``): names ``<excerpt>/%06d.png``."""
    from loc_pipeline.datasets.base import DatasetError
    from loc_pipeline.datasets.kitti import read_excerpt

    try:
        K, frames = read_excerpt(seq_dir)
    except DatasetError as err:
        raise SystemExit(str(err)) from None
    views = []
    for name, T in frames:
        R = T[:, :3].T
        views.append(View(f"{seq_dir.name}/{Path(name).name}", seq_dir / name, K.copy(), R, -R @ T[:, 3]))
    return views


def covisible_pairs(model_dir: Path, views: list[View], min_shared: int, max_share: float
                    ) -> list[tuple[int, int]]:
    """Ordered pairs of ``views`` that share at least ``min_shared`` 3D points of the COLMAP model, and at most
    ``max_share`` of the smaller image's points (nearly identical views teach nothing about geometry)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    index = {v.name: i for i, v in enumerate(views)}
    points_of: dict[int, set[int]] = {}
    for image in rec.images.values():
        if image.name in index:
            points_of[index[image.name]] = {p.point3D_id for p in image.points2D if p.has_point3D()}
    pairs = []
    for i, j in itertools.permutations(sorted(points_of), 2):
        shared = len(points_of[i] & points_of[j])
        smaller = max(1, min(len(points_of[i]), len(points_of[j])))
        if shared >= min_shared and shared / smaller <= max_share:
            pairs.append((i, j))
    return pairs


def frame_gap_pairs(views: list[View], gaps: range) -> list[tuple[int, int]]:
    """Ordered pairs of views whose frame numbers differ by a value in ``gaps`` (both directions)."""
    return [(i, j) for i in range(len(views)) for j in range(len(views)) if abs(i - j) in gaps]


def _colmap_view(name: str, path: Path, camera, cam_from_world) -> View:
    """A View from a pycolmap camera and pose, with COLMAP's 0.5 pixel principal-point offset removed."""
    K = np.array(camera.calibration_matrix(), dtype=np.float64)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    return View(name, path, K, np.array(cam_from_world.rotation.matrix()), np.array(cam_from_world.translation))


def load_synthetic(seed: int, workdir: Path, num_queries: int = 10) -> tuple[list[View], dict[str, dict[str, float]]]:
    """A synthetic town (``loc_pipeline.datasets.synthetic.generate``): db and query views, and its overlap table.

    The overlap table maps an image name to ``{other name: covisible share}`` from ``scene.json``'s ``db_overlap``
    (db-db) and ``query_overlap`` (query-db), so that pairs can be chosen by what the renderer knows is shared.
    """
    if seed == 0:
        raise SystemExit("seed 0 is the demo/test scene and must not be used for training dumps")
    import json

    from loc_pipeline.datasets import synthetic
    from loc_pipeline.datasets.layout import read_queries
    from loc_pipeline.formats.io import read_poses

    root = workdir / f"seed{seed}"
    synthetic.generate(root, seed, num_db=36, num_day=num_queries, num_night=num_queries)
    info = json.loads((root / "scene.json").read_text())
    views = load_colmap(root / "images_upright", root / "3D-models" / "reference")
    gt = read_poses(root / "gt" / "query_poses.txt")
    views += [_colmap_view(name, root / "images_upright" / name, camera, gt[name])
              for name, camera in read_queries(root)[0]]
    overlap: dict[str, dict[str, float]] = {}
    for name, rows in info["db_overlap"].items():
        overlap.setdefault(name, {}).update({o: float(c) for o, c in rows})
    for name, entry in info["query_overlap"].items():
        overlap.setdefault(name, {}).update({o: float(c) for o, c in entry["covisible"]})
    return views, overlap


def overlapping_pairs(views: list[View], overlap: dict[str, dict[str, float]], min_overlap: float
                      ) -> list[tuple[int, int]]:
    """Ordered index pairs whose covisible share (in either direction) is at least ``min_overlap``."""
    def share(a: str, b: str) -> float:
        return max(overlap.get(a, {}).get(b, 0.0), overlap.get(b, {}).get(a, 0.0))

    return [(i, j) for i, j in itertools.permutations(range(len(views)), 2)
            if share(views[i].name, views[j].name) >= min_overlap]


def _image_size(path: Path) -> tuple[int, int]:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise SystemExit(f"cannot read {path}")
    return img.shape[1], img.shape[0]


def sift_features(gray: np.ndarray, num: int = 2000) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints (N,2) and descriptors (N,128), as the official dump (contrastThreshold 1e-5)."""
    sift = cv2.SIFT_create(nfeatures=num, contrastThreshold=1e-5)
    kps, desc = sift.detectAndCompute(gray, None)
    if desc is None or len(kps) == 0:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    kps, desc = kps[:num], desc[:num]
    return np.array([k.pt for k in kps], np.float32), desc.astype(np.float32)


def nn_match(d1: np.ndarray, d2: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-NN of every descriptor of image 1 in image 2: indices, ratio d1/d2, mutual flag."""
    dist = (d1 ** 2).sum(1)[:, None] + (d2 ** 2).sum(1)[None] - 2.0 * d1 @ d2.T
    dist = np.sqrt(np.maximum(dist, 0.0))
    if dist.shape[1] >= 2:
        two = np.argpartition(dist, 1, axis=1)[:, :2]
        dd = np.take_along_axis(dist, two, 1)
        order = np.argsort(dd, 1)
        nn = np.take_along_axis(two, order, 1)[:, 0]
        dd = np.sort(dd, 1)
        ratio = dd[:, 0] / np.maximum(dd[:, 1], 1e-12)
    else:
        nn = np.argmin(dist, 1)
        ratio = np.ones(len(d1))
    back = np.argmin(dist, 0)
    mutual = (back[nn] == np.arange(len(d1))).astype(np.float32)
    return nn, ratio.astype(np.float32), mutual


def relative_pose(a: View, b: View) -> tuple[np.ndarray, np.ndarray, float]:
    dR = b.R @ a.R.T
    dt = b.t - dR @ a.t
    return dR, dt, float(np.linalg.norm(dt))


def axis_angle_deg(a: View, b: View) -> float:
    za, zb = a.R[2], b.R[2]
    return float(np.degrees(np.arccos(np.clip(za @ zb, -1.0, 1.0))))


def normalize(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    return np.stack([(kpts[:, 0] - K[0, 2]) / K[0, 0], (kpts[:, 1] - K[1, 2]) / K[1, 1]], 1)


def make_pair(a: View, b: View, fa, fb) -> dict | None:
    """The OANet record of pair (a, b) from their features, or None without a usable baseline."""
    dR, dt, base = relative_pose(a, b)
    if base <= 1e-5 or len(fa[0]) < 8 or len(fb[0]) < 8:
        return None
    dt = dt / base
    nn, ratio, mutual = nn_match(fa[1], fb[1])
    x1 = normalize(fa[0], a.K)
    x2 = normalize(fb[0][nn], b.K)
    E = _skew(dt) @ dR
    ys = episym_np(x1, x2, E)
    return {
        "xs": np.concatenate([x1, x2], 1)[None],
        "ys": ys[:, None],
        "Rs": dR,
        "ts": dt[:, None],
        "ratios": ratio,
        "mutuals": mutual,
        "cx1s": [a.K[0, 2]],
        "cy1s": [a.K[1, 2]],
        "cx2s": [b.K[0, 2]],
        "cy2s": [b.K[1, 2]],
        "f1s": [[a.K[0, 0], a.K[1, 1]]],
        "f2s": [[b.K[0, 0], b.K[1, 1]]],
    }


def _skew(t):
    return np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])


def dump_views(views: list[View], max_angle: float, min_inliers: int, num_kp: int, max_pairs: int | None,
               rng: np.random.Generator, desc: str = "", candidates: list[tuple[int, int]] | None = None,
               night_fraction: float = 0.0, night_base_seed: int = 0) -> list[dict]:
    """Ordered pairs of ``views`` (all, or ``candidates``) that pass the overlap test, as OANet records.

    A share ``night_fraction`` of the pairs (drawn from ``rng``) sees the second image night-like.
    """
    if candidates is None:
        candidates = list(itertools.permutations(range(len(views)), 2))
    cand = [(i, j) for i, j in candidates
            if axis_angle_deg(views[i], views[j]) < max_angle and relative_pose(views[i], views[j])[2] > 1e-5]
    if max_pairs is not None and len(cand) > max_pairs:
        cand = [cand[k] for k in sorted(rng.permutation(len(cand))[:max_pairs])]
    night = rng.uniform(size=len(cand)) < night_fraction if night_fraction > 0 else np.zeros(len(cand), bool)
    feats: dict[tuple[int, bool], tuple] = {}

    def feat(i, dark=False):
        if (i, dark) not in feats:
            v = views[i]
            gray = v.image if v.image is not None else cv2.imread(str(v.path), cv2.IMREAD_GRAYSCALE)
            if gray is None:
                raise SystemExit(f"cannot read image {v.path}")
            if gray.ndim == 3:
                gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
            if dark:
                gray = night_like(gray, night_seed(v.name, night_base_seed))
            feats[(i, dark)] = sift_features(gray, num_kp)
        return feats[(i, dark)]

    pairs = []
    for (i, j), dark in zip(tqdm(cand, desc=desc or "pairs", leave=False), night):
        rec = make_pair(views[i], views[j], feat(i), feat(j, bool(dark)))
        if rec is not None and int((rec["ys"] < 1e-4).sum()) >= min_inliers:
            pairs.append(rec)
    return pairs


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.radians(rng.uniform(0, max_deg))
    R, _ = cv2.Rodrigues(axis * ang)
    return R


def geometric_pairs(num: int, rng: np.random.Generator, n_corr: int = 2000) -> list[dict]:
    """Pure-geometry pairs: random scene and cameras, pixel noise, random and structured outliers."""
    pairs = []
    while len(pairs) < num:
        w, h = 1024, 768
        f = rng.uniform(500, 1500)
        K = np.array([[f, 0, (w - 1) / 2], [0, f, (h - 1) / 2], [0, 0, 1.0]])
        depth = rng.uniform(5, 30)
        R2 = random_rotation(rng, 30)
        C2 = rng.normal(size=3) * depth * rng.uniform(0.05, 0.4)
        t2 = -R2 @ C2
        inl = rng.uniform(0.03, 0.5)
        n_in = max(8, int(n_corr * inl))
        uv = rng.uniform([0, 0], [w, h], size=(4 * n_in, 2))
        z = depth * np.exp(rng.normal(scale=0.4, size=len(uv)))
        X = np.concatenate([(uv - K[:2, 2]) / f * z[:, None], z[:, None]], 1)
        Xc = X @ R2.T + t2
        ok = Xc[:, 2] > 0.1
        uv2 = Xc[:, :2] / Xc[:, 2:3] * f + K[:2, 2]
        ok &= (uv2[:, 0] >= 0) & (uv2[:, 0] < w) & (uv2[:, 1] >= 0) & (uv2[:, 1] < h)
        if ok.sum() < n_in:
            continue
        idx = np.flatnonzero(ok)[:n_in]
        p1_in = uv[idx] + rng.normal(scale=rng.uniform(0.3, 1.5), size=(n_in, 2))
        p2_in = uv2[idx] + rng.normal(scale=rng.uniform(0.3, 1.5), size=(n_in, 2))
        n_out = n_corr - n_in
        p1_out = rng.uniform([0, 0], [w, h], size=(n_out, 2))
        p2_out = rng.uniform([0, 0], [w, h], size=(n_out, 2))
        n_struct = int(n_out * rng.uniform(0, 0.5))
        if n_struct:
            src = rng.integers(0, n_in, n_struct)
            p1_out[:n_struct] = p1_in[src] + rng.normal(scale=2.0, size=(n_struct, 2))
            p2_out[:n_struct] = p2_in[rng.permutation(src)] + rng.normal(scale=20.0, size=(n_struct, 2))
            shift = rng.normal(scale=60, size=2)
            m = n_struct // 3
            p2_out[:m] = p2_in[src[:m]] + shift
        p1 = np.concatenate([p1_in, p1_out])
        p2 = np.concatenate([p2_in, p2_out])
        perm = rng.permutation(len(p1))
        p1, p2 = p1[perm], p2[perm]
        dt = t2 / np.linalg.norm(t2)
        x1, x2 = normalize(p1, K), normalize(p2, K)
        ys = episym_np(x1, x2, _skew(dt) @ R2)
        inlier = ys < 1e-4
        ratios = np.where(inlier, rng.uniform(0.3, 1.0, len(ys)), rng.uniform(0.6, 1.0, len(ys)))
        mutuals = (rng.uniform(size=len(ys)) < np.where(inlier, 0.8, 0.3)).astype(np.float32)
        pairs.append({
            "xs": np.concatenate([x1, x2], 1)[None], "ys": ys[:, None], "Rs": R2, "ts": dt[:, None],
            "ratios": ratios, "mutuals": mutuals, "cx1s": [K[0, 2]], "cy1s": [K[1, 2]], "cx2s": [K[0, 2]],
            "cy2s": [K[1, 2]], "f1s": [[f, f]], "f2s": [[f, f]],
        })
    return pairs


def reconstruct_for_dump(images: Path, workdir: Path, camera: str | None) -> Path:
    """Structure from motion of ``images`` (``loc_pipeline.reconstruct``, default config); the model's folder."""
    from loc_pipeline import config, reconstruct

    cam = reconstruct.parse_camera(camera) if camera else None
    return Path(reconstruct.run(images, workdir, config.load(), cam)["sfm"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--dataset", required=True,
                   choices=["strecha", "middlebury", "synthetic", "kitti", "custom", "sfm", "geometric"])
    p.add_argument("--data-dir", nargs="*", type=Path, default=[],
                   help="strecha: scene dirs (or their parent); middlebury: the scene dir")
    p.add_argument("--exclude", nargs="*", default=[], help="scene names to skip (e.g. castle-P19)")
    p.add_argument("--seeds", nargs="*", type=int, default=[], help="synthetic seeds (>= 100 for training)")
    p.add_argument("--images", type=Path, help="custom, sfm: image directory")
    p.add_argument("--model", type=Path, help="custom: COLMAP model directory; sfm: an existing model (with points)")
    p.add_argument("--camera", help="sfm: known intrinsics for the reconstruction (cameras.txt, K.txt, MODEL:params)")
    p.add_argument("--sfm-dir", type=Path, default=None,
                   help="sfm: keep the reconstruction here (default: a temporary folder); resumes")
    p.add_argument("--min-covisible", type=int, default=50, help="sfm: 3D points two images must share")
    p.add_argument("--max-covisible-share", type=float, default=0.9,
                   help="sfm: skip near-duplicate views sharing more than this share of their points")
    p.add_argument("--num-pairs", type=int, default=1000, help="geometric: number of pairs")
    p.add_argument("--num-kp", type=int, default=2000)
    p.add_argument("--max-angle", type=float, default=60.0)
    p.add_argument("--min-inliers", type=int, default=15)
    p.add_argument("--max-pairs", type=int, default=None, help="per scene, random subset")
    p.add_argument("--min-overlap", type=float, default=0.3,
                   help="synthetic: keep pairs whose rendered covisible share is at least this (scene.json)")
    p.add_argument("--num-queries", type=int, default=10,
                   help="synthetic: day and night query views per town, paired with the db views they overlap")
    p.add_argument("--frame-gaps", type=int, nargs=2, default=(2, 8), metavar=("MIN", "MAX"),
                   help="kitti: pair frames whose numbers differ by MIN..MAX (adjacent frames are near-degenerate)")
    p.add_argument("--night-fraction", type=float, default=0.0,
                   help="share of pairs whose second image is replaced by its night-like version")
    p.add_argument("--night-seed", type=int, default=0, help="seed of the night-like transform")
    p.add_argument("--seed", type=int, default=1234)
    p.add_argument("--workdir", type=Path, default=None, help="synthetic: keep the rendered towns here")
    p.add_argument("--out", type=Path, required=True)
    a = p.parse_args(argv)
    if not 0.0 <= a.night_fraction <= 1.0:
        p.error(f"--night-fraction {a.night_fraction}: must lie in [0, 1]")
    rng = np.random.default_rng(a.seed)
    night = {"night_fraction": a.night_fraction, "night_base_seed": a.night_seed}

    pairs: list[dict] = []
    if a.dataset == "strecha":
        scenes = []
        for d in a.data_dir:
            scenes += [d] if (d / "gt_dense_cameras").is_dir() else sorted(s for s in d.iterdir() if (s / "gt_dense_cameras").is_dir())
        for s in scenes:
            if s.name in a.exclude:
                continue
            got = dump_views(load_strecha(s), a.max_angle, a.min_inliers, a.num_kp, a.max_pairs, rng, s.name,
                             **night)
            print(f"{s.name}: {len(got)} pairs", file=sys.stderr)
            pairs += got
    elif a.dataset == "middlebury":
        for d in a.data_dir:
            got = dump_views(load_middlebury(d), a.max_angle, a.min_inliers, a.num_kp, a.max_pairs, rng, d.name,
                             **night)
            print(f"{d.name}: {len(got)} pairs", file=sys.stderr)
            pairs += got
    elif a.dataset == "kitti":
        if not a.data_dir:
            p.error("kitti needs --data-dir with one or more excerpt folders")
        gaps = range(a.frame_gaps[0], a.frame_gaps[1] + 1)
        for d in a.data_dir:
            views = load_kitti(d)
            got = dump_views(views, a.max_angle, a.min_inliers, a.num_kp, a.max_pairs, rng, d.name,
                             frame_gap_pairs(views, gaps), **night)
            print(f"{d.name}: {len(got)} pairs", file=sys.stderr)
            pairs += got
    elif a.dataset == "synthetic":
        if 0 in a.seeds:
            p.error("seed 0 is the demo/test scene: never dump it for training")
        with tempfile.TemporaryDirectory() as tmp:
            work = a.workdir or Path(tmp)
            for s in a.seeds:
                views, overlap = load_synthetic(s, work, a.num_queries)
                got = dump_views(views, a.max_angle, a.min_inliers, a.num_kp, a.max_pairs, rng, f"seed{s}",
                                 overlapping_pairs(views, overlap, a.min_overlap), **night)
                print(f"seed {s}: {len(got)} pairs", file=sys.stderr)
                pairs += got
    elif a.dataset == "custom":
        if not a.images or not a.model:
            p.error("custom needs --images and --model")
        pairs = dump_views(load_colmap(a.images, a.model), a.max_angle, a.min_inliers, a.num_kp, a.max_pairs, rng,
                           **night)
    elif a.dataset == "sfm":
        if not a.images:
            p.error("sfm needs --images (and optionally --model, an existing COLMAP model of them)")
        with tempfile.TemporaryDirectory() as tmp:
            model = a.model or reconstruct_for_dump(a.images, a.sfm_dir or Path(tmp), a.camera)
            views = load_colmap(a.images, model)
            pairs = dump_views(views, a.max_angle, a.min_inliers, a.num_kp, a.max_pairs, rng, a.images.name,
                               covisible_pairs(model, views, a.min_covisible, a.max_covisible_share), **night)
    else:
        pairs = geometric_pairs(a.num_pairs, rng)
    if not pairs:
        print("no pair passed the selection", file=sys.stderr)
        return 1
    n = write_pairs(a.out, pairs)
    inl = np.mean([float((q["ys"] < 1e-4).mean()) for q in pairs])
    print(f"wrote {n} pairs to {a.out} (mean inlier ratio {inl:.3f})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
