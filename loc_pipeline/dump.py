"""Dump posed image pairs into an OANet-format hdf5 file (spec §6) from the localization pipeline's own features and
candidates, so that a pruner is trained on what it is given at localization time.

Features are those of the extract stage (``loc_pipeline.extract``, the localization config's ``extract`` section
unless ``--config``/``--set`` say otherwise), read from or written into a ``features.h5``. Candidates are every
1-NN match of ``matchers.candidates.nearest_neighbors``, stored with their ratio (``ratios``), the ratio of the
neighbour looking back (``ratios1``), the mutual flag, the cosine similarity (``sims``), the log scale ratio
(``logscales``) and the orientation difference (``doris``, degrees), so that any of the matcher's pre-filters
and side cues (``matchers.side``) can be applied to a stored dump. Coordinates are normalized as the pruners normalize them
(``matchers.pruner.normalized_coordinates``: COLMAP pixel convention, keypoint + 0.5 − c over f); labels are the
symmetric epipolar distances under the GT relative pose dR = R_j R_iᵀ, unit dt. Pairs are kept when their optical
axes differ by less than ``--max-angle`` degrees (and by at least ``--min-angle``), the baseline is non-zero and at least ``--min-inliers``
candidates are GT inliers (a visibility proxy). Synthetic towns are first restricted to the pairs whose rendered
covisible share (``scene.json``) is at least ``--min-overlap``: db-db and query-db pairs.

Sources: Strecha ``.camera`` scenes, Middlebury ``*_par.txt``, synthetic towns (seeds ≥ 100; seed 0 is the demo
scene and is refused), KITTI odometry excerpts (pairs a few frames apart), any images + COLMAP model
(``custom``), unposed photos reconstructed here or a COLMAP model with its points (``sfm``: pairs by covisibility,
labels from the SfM poses), all read by ``loc_pipeline.datasets``; and pure-geometry random scenes
(``geometric``, simulated side information).

``--night-fraction F`` replaces the second image of a share F of the pairs by its night-like copy
(``loc_pipeline.datasets.night.render``, the transform of the pipeline's night-like queries).
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import itertools
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from matchers.candidates import nearest_neighbors
from matchers.nets.geometry import episym_np, skew_np
from matchers.protocol import GT_INLIER_THRESHOLD
from matchers.side import candidate_quantities
from matchers.training.data import DUMP_FORMAT, write_pairs

from . import config as config_mod, extract
from .datasets import kitti, middlebury, strecha
from .datasets.night import render
from .datasets.photometric import night_seed
from .formats.io import config_hash
from .match import FeatureCache
from .runtime.progress import tqdm

CANDIDATES = "matchers.candidates.nearest_neighbors: every 1-NN match of image 0 in image 1"
INTRINSICS = ("COLMAP pixel convention (centre of the top-left pixel at 0.5, 0.5): cx/cy are calibration_matrix()'s, "
              "xs = (features.h5 keypoint + 0.5 - c) / f")


@dataclass
class View:
    """One posed image: its name below the source's image root (its key in features.h5), world-to-camera R, t,
    pixel intrinsics K in COLMAP's convention, and the name its night-like copy is seeded from."""

    name: str
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    night_key: str = ""

    def __post_init__(self):
        self.night_key = self.night_key or self.name


@dataclass
class Source:
    """Posed views under one image root (one features file), and the ordered index pairs to consider (None:
    all)."""

    label: str
    root: Path
    views: list[View]
    pairs: list[tuple[int, int]] | None = None


@dataclass
class Settings:
    """How a dump selects pairs and where it keeps features and night-like copies."""

    extract_conf: dict
    workdir: Path
    backend: str = "opencv"
    device: str = "cpu"
    features: Path | None = None
    max_angle: float = 60.0
    min_inliers: int = 15
    max_pairs: int | None = None
    night_fraction: float = 0.0
    night_seed: int = 0
    min_angle: float = 0.0
    summary: dict = field(default_factory=dict)


def colmap_view(name: str, camera, cam_from_world, night_key: str = "") -> View:
    """A View from a pycolmap camera (K = ``calibration_matrix()``; distortion is not applied) and pose."""
    pose = cam_from_world() if callable(cam_from_world) else cam_from_world
    return View(name, np.array(camera.calibration_matrix(), dtype=np.float64), np.array(pose.rotation.matrix()),
                np.array(pose.translation, dtype=np.float64), night_key)


def load_strecha(scene_dir: Path) -> Source:
    """A Strecha scene (``datasets.strecha.load_scene``); names ``images/NNNN.jpg``, night copies seeded by the
    file name."""
    views = [colmap_view(n, c, p, Path(n).name) for n, c, p in strecha.load_scene(scene_dir)]
    return Source(Path(scene_dir).name, Path(scene_dir), views)


def load_middlebury(scene_dir: Path) -> Source:
    """A Middlebury scene (``datasets.middlebury.read_par_file`` of its ``*_par.txt``)."""
    par = sorted(Path(scene_dir).glob("*_par.txt"))
    if not par:
        raise SystemExit(f"{scene_dir}: no Middlebury *_par.txt here")
    return Source(Path(scene_dir).name, Path(scene_dir), [colmap_view(*v) for v in middlebury.read_par_file(par[0])])


def load_kitti(seq_dir: Path, gaps: range | None = None) -> Source:
    """A KITTI excerpt (``datasets.kitti.load_views``), paired by ``gaps`` frames; night copies seeded by
    ``<excerpt>/<frame>.png``."""
    seq_dir = Path(seq_dir)
    views = [colmap_view(n, c, p, f"{seq_dir.name}/{Path(n).name}") for n, c, p in kitti.load_views(seq_dir)]
    return Source(seq_dir.name, seq_dir, views, frame_gap_pairs(views, gaps) if gaps is not None else None)


def load_colmap(images_dir: Path, model_dir: Path) -> Source:
    """Images + a COLMAP model: the registered images found below ``images_dir``."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    views = [colmap_view(im.name, rec.cameras[im.camera_id], im.cam_from_world)
             for im in sorted(rec.images.values(), key=lambda im: im.name) if (Path(images_dir) / im.name).exists()]
    return Source(Path(images_dir).name, Path(images_dir), views)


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


def load_synthetic(seed: int, workdir: Path, num_queries: int = 10, min_overlap: float = 0.3) -> Source:
    """A synthetic town (``loc_pipeline.datasets.synthetic.generate``): db and query views, paired by overlap.

    The overlap of two images is their covisible share in ``scene.json``'s ``db_overlap`` (db-db) and
    ``query_overlap`` (query-db), so that pairs are chosen by what the renderer knows is shared.
    """
    if seed == 0:
        raise SystemExit("seed 0 is the demo/test scene and must not be used for training dumps")
    import json

    from .datasets import synthetic
    from .datasets.layout import read_queries
    from .formats.io import read_poses

    root = Path(workdir) / f"seed{seed}"
    synthetic.generate(root, seed, num_db=36, num_day=num_queries, num_night=num_queries)
    info = json.loads((root / "scene.json").read_text())
    source = load_colmap(root / "images_upright", root / "3D-models" / "reference")
    gt = read_poses(root / "gt" / "query_poses.txt")
    source.views += [colmap_view(name, camera, gt[name]) for name, camera in read_queries(root)[0]]
    overlap: dict[str, dict[str, float]] = {}
    for name, rows in info["db_overlap"].items():
        overlap.setdefault(name, {}).update({o: float(c) for o, c in rows})
    for name, entry in info["query_overlap"].items():
        overlap.setdefault(name, {}).update({o: float(c) for o, c in entry["covisible"]})
    source.label = f"seed{seed}"
    source.pairs = overlapping_pairs(source.views, overlap, min_overlap)
    return source


def overlapping_pairs(views: list[View], overlap: dict[str, dict[str, float]], min_overlap: float
                      ) -> list[tuple[int, int]]:
    """Ordered index pairs whose covisible share (in either direction) is at least ``min_overlap``."""
    def share(a: str, b: str) -> float:
        return max(overlap.get(a, {}).get(b, 0.0), overlap.get(b, {}).get(a, 0.0))

    return [(i, j) for i, j in itertools.permutations(range(len(views)), 2)
            if share(views[i].name, views[j].name) >= min_overlap]


def relative_pose(a: View, b: View) -> tuple[np.ndarray, np.ndarray, float]:
    dR = b.R @ a.R.T
    dt = b.t - dR @ a.t
    return dR, dt, float(np.linalg.norm(dt))


def axis_angle_deg(a: View, b: View) -> float:
    za, zb = a.R[2], b.R[2]
    return float(np.degrees(np.arccos(np.clip(za @ zb, -1.0, 1.0))))


def normalize(kpts: np.ndarray, K: np.ndarray) -> np.ndarray:
    """features.h5 keypoints (centre of the top-left pixel at 0) to calibrated coordinates under a COLMAP K."""
    kpts = np.asarray(kpts, np.float64) + 0.5
    return np.stack([(kpts[:, 0] - K[0, 2]) / K[0, 0], (kpts[:, 1] - K[1, 2]) / K[1, 1]], 1)


def make_pair(a: View, b: View, fa: dict, fb: dict) -> dict | None:
    """The OANet record of pair (a, b) from their features (``keypoints`` (N, 2), ``descriptors`` (D, N), as
    in features.h5), or None without a usable baseline or with fewer than 8 keypoints in an image."""
    dR, dt, base = relative_pose(a, b)
    ka, kb = np.asarray(fa["keypoints"]).reshape(-1, 2), np.asarray(fb["keypoints"]).reshape(-1, 2)
    if base <= 1e-5 or len(ka) < 8 or len(kb) < 8:
        return None
    dt = dt / base
    da = torch.as_tensor(np.asarray(fa["descriptors"]), dtype=torch.float32).reshape(1, -1, len(ka))
    db = torch.as_tensor(np.asarray(fb["descriptors"]), dtype=torch.float32).reshape(1, -1, len(kb))
    cand = nearest_neighbors(da, db)
    nn = cand.matches0[0].numpy()
    x1 = normalize(ka, a.K)
    x2 = normalize(kb[nn], b.K)
    ys = episym_np(x1, x2, skew_np(dt) @ dR)
    return {
        "xs": np.concatenate([x1, x2], 1)[None],
        "ys": ys[:, None],
        "Rs": dR,
        "ts": dt[:, None],
        "ratios": cand.ratio0[0].numpy(),
        "ratios1": cand.ratio1[0].numpy(),
        "mutuals": cand.mutual[0].numpy().astype(np.float32),
        "sims": cand.similarity[0].numpy(),
        **geometry_quantities(fa, fb, nn),
        "cx1s": [a.K[0, 2]],
        "cy1s": [a.K[1, 2]],
        "cx2s": [b.K[0, 2]],
        "cy2s": [b.K[1, 2]],
        "f1s": [[a.K[0, 0], a.K[1, 1]]],
        "f2s": [[b.K[0, 0], b.K[1, 1]]],
    }


def geometry_quantities(fa: dict, fb: dict, nn: np.ndarray) -> dict:
    """Each candidate's ``logscales`` (log s1 / s0) and ``doris`` (o1 − o0 in degrees, in [0, 360)), as
    :func:`matchers.side.candidate_quantities` defines them, where both images' features have scales and
    orientations (the extract stages write them); empty otherwise."""
    if any(k not in f for f in (fa, fb) for k in ("scales", "oris")):
        return {}
    q = candidate_quantities(torch.zeros(len(nn)), torch.zeros(len(nn)),
                             torch.as_tensor(fa["scales"]), torch.as_tensor(fb["scales"])[nn],
                             torch.as_tensor(fa["oris"]), torch.as_tensor(fb["oris"])[nn])
    return {"logscales": q["log_scale"].numpy(), "doris": q["ori_diff"].numpy()}


def select_pairs(source: Source, s: Settings, rng: np.random.Generator) -> tuple[list[tuple[int, int]], np.ndarray]:
    """The source's candidate pairs that pass the angle and baseline tests (a random ``max_pairs`` of them), and
    which of them see their second image night-like (a share ``night_fraction``, drawn from ``rng``)."""
    views = source.views
    candidates = source.pairs if source.pairs is not None else list(itertools.permutations(range(len(views)), 2))
    cand = [(i, j) for i, j in candidates
            if s.min_angle <= axis_angle_deg(views[i], views[j]) < s.max_angle and relative_pose(views[i], views[j])[2] > 1e-5]
    if s.max_pairs is not None and len(cand) > s.max_pairs:
        cand = [cand[k] for k in sorted(rng.permutation(len(cand))[:s.max_pairs])]
    night = rng.uniform(size=len(cand)) < s.night_fraction if s.night_fraction > 0 else np.zeros(len(cand), bool)
    return cand, night


def night_copy_name(view: View, seed: int) -> str:
    """The features.h5 key of a view's night-like copy: its name under ``night-s<seed>/``."""
    return f"night-s{seed}/{view.name}"


def source_features(source: Source, s: Settings, used: set[int], dark: set[int]) -> Path:
    """The features file of ``source`` holding views ``used`` and the night-like copies of views ``dark``,
    extracted through the extract stage with ``s.extract_conf`` where missing (a file made with another conf is
    refused by the stage)."""
    features = s.features or s.workdir / source.label / f"features-{config_hash(s.extract_conf)[:8]}.h5"
    names = [source.views[i].name for i in sorted(used)]
    if names:
        _extract(s, source.root, features, names)
    if dark:
        night_root = s.workdir / source.label
        night_names = []
        for i in sorted(dark):
            view = source.views[i]
            name = night_copy_name(view, s.night_seed)
            render(source.root / view.name, night_root / name, night_seed(view.night_key, s.night_seed))
            night_names.append(name)
        _extract(s, night_root, features, night_names)
    return features


def _extract(s: Settings, image_dir: Path, features: Path, names: list[str]) -> None:
    if s.backend == "kornia":
        from . import extract_kornia
        extract_kornia.main(s.extract_conf, image_dir, features, names, device=s.device)
    else:
        extract.main(s.extract_conf, image_dir, features, names)


def dump_source(source: Source, s: Settings, rng: np.random.Generator) -> list[dict]:
    """The OANet records of the selected pairs of ``source`` that have at least ``s.min_inliers`` GT inliers."""
    cand, night = select_pairs(source, s, rng)
    used = {i for i, _ in cand} | {j for (_, j), d in zip(cand, night) if not d}
    dark = {j for (_, j), d in zip(cand, night) if d}
    features = source_features(source, s, used, dark)
    cache = FeatureCache(features)
    pairs = []
    try:
        for (i, j), d in zip(tqdm(cand, desc=source.label or "pairs", leave=False), night):
            a, b = source.views[i], source.views[j]
            fb = cache(night_copy_name(b, s.night_seed) if d else b.name)
            rec = make_pair(a, b, as_arrays(cache(a.name)), as_arrays(fb))
            if rec is not None and int((rec["ys"] < GT_INLIER_THRESHOLD).sum()) >= s.min_inliers:
                pairs.append(rec)
    finally:
        cache.close()
    s.summary[source.label] = {"features": str(features), "pairs": len(pairs), "night": int(night.sum())}
    print(f"{source.label}: {len(pairs)} pairs (features {features})", file=sys.stderr)
    return pairs


def as_arrays(feats: dict) -> dict:
    """A ``match.FeatureCache`` entry as the numpy ``keypoints`` (N, 2), ``descriptors`` (D, N) and, where
    stored, ``scales``/``oris`` (N,) of one image."""
    out = {"keypoints": feats["keypoints"][0].numpy(), "descriptors": feats["descriptors"][0].numpy()}
    out.update({k: feats[k][0].numpy() for k in ("scales", "oris") if k in feats})
    return out


def random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    ang = np.radians(rng.uniform(0, max_deg))
    R, _ = cv2.Rodrigues(axis * ang)
    return R


def _geometric_points(rng: np.random.Generator, n_corr: int):
    """One random scene seen by two cameras: pixel correspondences with noise and outliers, K, R2, unit dt."""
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
        return None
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
    return p1[perm], p2[perm], K, R2, t2 / np.linalg.norm(t2)


def geometric_pairs(num: int, rng: np.random.Generator, n_corr: int = 2000) -> list[dict]:
    """Pure-geometry pairs: random scene and cameras, pixel noise, random and structured outliers.

    The side information is simulated: ``ratios`` and ``mutuals`` from ``rng`` as they always were, ``ratios1``
    from a generator spawned from it, so that a seed gives the same pairs as before ``ratios1`` existed.
    """
    back_rng = rng.spawn(1)[0]
    pairs = []
    while len(pairs) < num:
        got = _geometric_points(rng, n_corr)
        if got is None:
            continue
        p1, p2, K, R2, dt = got
        f = K[0, 0]
        x1 = np.stack([(p1[:, 0] - K[0, 2]) / f, (p1[:, 1] - K[1, 2]) / f], 1)
        x2 = np.stack([(p2[:, 0] - K[0, 2]) / f, (p2[:, 1] - K[1, 2]) / f], 1)
        ys = episym_np(x1, x2, skew_np(dt) @ R2)
        inlier = ys < GT_INLIER_THRESHOLD
        ratios = np.where(inlier, rng.uniform(0.3, 1.0, len(ys)), rng.uniform(0.6, 1.0, len(ys)))
        mutuals = (rng.uniform(size=len(ys)) < np.where(inlier, 0.8, 0.3)).astype(np.float32)
        ratios1 = np.where(inlier, back_rng.uniform(0.3, 1.0, len(ys)), back_rng.uniform(0.6, 1.0, len(ys)))
        pairs.append({
            "xs": np.concatenate([x1, x2], 1)[None], "ys": ys[:, None], "Rs": R2, "ts": dt[:, None],
            "ratios": ratios, "ratios1": ratios1, "mutuals": mutuals, "cx1s": [K[0, 2]], "cy1s": [K[1, 2]],
            "cx2s": [K[0, 2]], "cy2s": [K[1, 2]], "f1s": [[f, f]], "f2s": [[f, f]],
        })
    return pairs


def reconstruct_for_dump(images: Path, workdir: Path, conf: dict, camera: str | None,
                         features: Path | None = None) -> Path:
    """Structure from motion of ``images`` (``loc_pipeline.reconstruct`` with ``conf``), extracting into
    ``features`` (the dump's own file, so that the images are extracted once); the model's folder."""
    from . import reconstruct

    cam = reconstruct.parse_camera(camera) if camera else None
    return Path(reconstruct.run(images, workdir, conf, cam, features=features)["sfm"])


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--dataset", required=True,
                   choices=["strecha", "middlebury", "synthetic", "kitti", "custom", "sfm", "geometric"])
    p.add_argument("--data-dir", nargs="*", type=Path, default=[],
                   help="strecha: scene dirs (or their parent); middlebury: scene dirs; kitti: excerpt dirs")
    p.add_argument("--exclude", nargs="*", default=[], help="scene names to skip (e.g. castle-P19)")
    p.add_argument("--seeds", nargs="*", type=int, default=[], help="synthetic seeds (>= 100 for training)")
    p.add_argument("--images", type=Path, help="custom, sfm: image directory")
    p.add_argument("--model", type=Path, help="custom: COLMAP model directory; sfm: an existing model (with points)")
    p.add_argument("--camera", help="sfm: known intrinsics for the reconstruction (cameras.txt, K.txt, MODEL:params)")
    p.add_argument("--sfm-dir", type=Path, default=None,
                   help="sfm: keep the reconstruction here (default: under --workdir); resumes")
    p.add_argument("--min-covisible", type=int, default=50, help="sfm: 3D points two images must share")
    p.add_argument("--max-covisible-share", type=float, default=0.9,
                   help="sfm: skip near-duplicate views sharing more than this share of their points")
    p.add_argument("--num-pairs", type=int, default=1000, help="geometric: number of pairs")
    p.add_argument("--config", type=Path, default=None,
                   help="localization config whose extract section makes the features (default: the defaults)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. extract.max_keypoints=2048 (repeatable)")
    p.add_argument("--features", type=Path, default=None,
                   help="one source only: its features.h5 (read, completed through the extract stage if needed)")
    p.add_argument("--max-angle", type=float, default=60.0)
    p.add_argument("--min-angle", type=float, default=0.0,
                   help="keep only pairs whose optical axes differ by at least this many degrees (wide baselines)")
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
    p.add_argument("--workdir", type=Path, default=None,
                   help="keep features, night-like copies, reconstructions and rendered towns here (default: a "
                        "temporary folder); a rerun reuses them")
    p.add_argument("--out", type=Path, required=True)
    return p


def load_sources(a: argparse.Namespace, p: argparse.ArgumentParser, conf: dict, work: Path) -> list[Source]:
    """The posed image sources of the command line."""
    if a.dataset == "strecha":
        scenes = [s for d in a.data_dir for s in strecha.scene_dirs(d)]
        return [load_strecha(s) for s in scenes if s.name not in a.exclude]
    if a.dataset == "middlebury":
        return [load_middlebury(d) for d in a.data_dir]
    if a.dataset == "kitti":
        if not a.data_dir:
            p.error("kitti needs --data-dir with one or more excerpt folders")
        return [load_kitti(d, range(a.frame_gaps[0], a.frame_gaps[1] + 1)) for d in a.data_dir]
    if a.dataset == "synthetic":
        if 0 in a.seeds:
            p.error("seed 0 is the demo/test scene: never dump it for training")
        return [load_synthetic(s, work, a.num_queries, a.min_overlap) for s in a.seeds]
    if a.dataset == "custom":
        if not a.images or not a.model:
            p.error("custom needs --images and --model")
        return [load_colmap(a.images, a.model)]
    if not a.images:
        p.error("sfm needs --images (and optionally --model, an existing COLMAP model of them)")
    features = a.features or work / a.images.name / f"features-{config_hash(extract_conf(conf))[:8]}.h5"
    model = a.model or reconstruct_for_dump(a.images, a.sfm_dir or work / a.images.name / "sfm", conf, a.camera,
                                            features)
    source = load_colmap(a.images, model)
    source.pairs = covisible_pairs(model, source.views, a.min_covisible, a.max_covisible_share)
    return [source]


def extract_conf(conf: dict) -> dict:
    """The extract stage's conf of a localization config (its ``backend`` key picks the stage)."""
    return {k: v for k, v in conf["extract"].items() if k != "backend"}


def file_attrs(a: argparse.Namespace, s: Settings | None) -> dict:
    """What a dump records about how it was made (``matchers.training.data.read_attrs``)."""
    attrs = {"dump_format": DUMP_FORMAT, "dataset": a.dataset, "seed": a.seed, "night_fraction": a.night_fraction,
             "night_seed": a.night_seed}
    if s is None:
        return {**attrs, "extract": None, "candidates": "simulated (geometric)", "intrinsics": INTRINSICS}
    return {**attrs, "extract": {**s.extract_conf, "backend": s.backend}, "candidates": CANDIDATES,
            "intrinsics": INTRINSICS, "sources": s.summary}


def main(argv=None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if not 0.0 <= a.night_fraction <= 1.0:
        p.error(f"--night-fraction {a.night_fraction}: must lie in [0, 1]")
    rng = np.random.default_rng(a.seed)
    settings = None
    if a.dataset == "geometric":
        pairs = geometric_pairs(a.num_pairs, rng)
    else:
        conf = config_mod.load(a.config, a.set)
        with tempfile.TemporaryDirectory() as tmp:
            work = a.workdir or Path(tmp)
            sources = load_sources(a, p, conf, work)
            if a.features is not None and len(sources) != 1:
                p.error(f"--features names one file, but the command gives {len(sources)} sources")
            settings = Settings(extract_conf(conf), work, conf["extract"]["backend"], conf["device"], a.features,
                                a.max_angle, a.min_inliers, a.max_pairs, a.night_fraction, a.night_seed, a.min_angle)
            pairs = [rec for source in sources for rec in dump_source(source, settings, rng)]
    if not pairs:
        print("no pair passed the selection", file=sys.stderr)
        return 1
    n = write_pairs(a.out, pairs, attrs=file_attrs(a, settings))
    inl = np.mean([float((q["ys"] < GT_INLIER_THRESHOLD).mean()) for q in pairs])
    print(f"wrote {n} pairs to {a.out} (mean inlier ratio {inl:.3f})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
