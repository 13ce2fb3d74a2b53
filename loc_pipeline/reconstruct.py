"""Reference maps from unposed photos (hloc's ``reconstruction`` stage) with pycolmap 4.

``python -m loc_pipeline.reconstruct --images DIR --outputs OUT [--camera SPEC] [--config FILE] [--set k=v]``

extract (the project's SIFT) → pairs (exhaustive, sequential or a file) → match (any registered matcher) →
COLMAP database (cameras from ``--camera``, else EXIF focal length or a guess that bundle adjustment refines)
→ geometric verification (``pycolmap.verify_matches``) → ``pycolmap.incremental_mapping``. Writes the binary
model to ``OUT/sfm/`` and ``OUT/manifest.json`` (registered images, mean reprojection error, mean track
length, number of models, timings, config). A collection that does not reconstruct — too few images
registered, or several disconnected models — is refused with the names of what is missing; the models
found are kept under ``OUT/sfm.partial/`` for inspection. Every step resumes: features and matches from
their parts, the model when ``OUT/sfm/`` is complete.

``--camera`` takes a COLMAP ``cameras.txt`` (its first camera, scaled to the images' size when they were
resized), a ``K.txt`` with a 3×3 matrix, or ``MODEL:p1,p2,...`` in COLMAP's parameter order. All images
then share that camera; its focal length is refined only with ``--refine-intrinsics``.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import logging
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from matchers.base import UserError

from . import config as config_mod, extract, match
from .runtime import errors, executor, faults, lock
from .formats.images import ImageError, list_images
from .formats.io import (MissingFileError, atomic_write_json, config_hash, get_keypoints, get_matches, read_pairs,
                         read_query_list, reporting_full_disk_in_pycolmap, unique_pairs, write_model, write_pairs)

logger = logging.getLogger("loc_pipeline")

DEFAULT_MIN_REGISTERED = 0.8


class ReconstructionError(UserError, RuntimeError):
    """The collection did not reconstruct into one model holding enough of its images."""


class CameraError(UserError, ValueError):
    """A ``--camera`` value or file that does not give a usable COLMAP camera."""


@dataclass
class Camera:
    """Known intrinsics: a COLMAP camera model, its parameters and the image size they refer to."""

    model: str
    params: list[float]
    width: int | None = None
    height: int | None = None

    def scaled_to(self, width: int, height: int) -> "Camera":
        """The same camera for images resized to ``width`` × ``height`` (focal and principal point scale)."""
        if self.width is None or (self.width, self.height) == (width, height):
            return Camera(self.model, list(self.params), width, height)
        sx, sy = width / self.width, height / self.height
        if abs(sx - sy) > 0.01 * sx:
            raise CameraError(f"camera of {self.width}x{self.height} does not scale to {width}x{height} images "
                              "(different aspect ratio)")
        cam = pycolmap.Camera(model=self.model, width=self.width, height=self.height, params=self.params)
        cam.rescale(width, height)
        return Camera(self.model, [float(v) for v in cam.params], width, height)


def parse_camera(spec: str) -> Camera:
    """``--camera``: a cameras.txt, a K.txt (3×3) or ``MODEL:p1,p2,...``; CameraError naming the problem."""
    path = Path(spec)
    if path.is_file():
        numbers_only = [line.split() for line in path.read_text().splitlines()
                        if line.strip() and not line.lstrip().startswith("#")]
        if numbers_only and all(_is_number(t) for row in numbers_only for t in row):
            values = np.array([float(t) for row in numbers_only for t in row])
            if values.size != 9:
                raise CameraError(f"--camera {path}: a K file needs the 9 numbers of a 3×3 matrix, got {values.size}")
            K = values.reshape(3, 3)
            return Camera("PINHOLE", [K[0, 0], K[1, 1], K[0, 2], K[1, 2]])
        for row in numbers_only:
            if len(row) >= 5:
                _, model, width, height, *params = row
                _check_model(model, len(params), f"--camera {path}")
                return Camera(model, [float(p) for p in params], int(width), int(height))
        raise CameraError(f"--camera {path}: no camera line ('ID MODEL WIDTH HEIGHT params...') found")
    model, sep, params = spec.partition(":")
    if not sep:
        raise CameraError(f"--camera {spec!r}: not a file, and not 'MODEL:p1,p2,...' "
                          "(e.g. SIMPLE_RADIAL:1000,600,450,0)")
    if not all(_is_number(p) for p in params.split(",") if p.strip()):
        raise CameraError(f"--camera {spec!r}: the parameters must be numbers (e.g. SIMPLE_RADIAL:1000,600,450,0)")
    values = [float(p) for p in params.split(",") if p.strip()]
    _check_model(model, len(values), "--camera")
    return Camera(model, values)


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _check_model(model: str, num_params: int, where: str) -> None:
    try:
        expected = len(pycolmap.Camera.create_from_model_name(1, model, 1.0, 1, 1).params)
    except (ValueError, RuntimeError, TypeError):
        raise CameraError(f"{where}: unknown camera model {model!r}") from None
    if expected != num_params:
        raise CameraError(f"{where}: {model} takes {expected} parameters, got {num_params}")


def image_size(path: Path) -> tuple[int, int]:
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageError(f"{path}: not a readable image")
    return image.shape[1], image.shape[0]


def make_pairs(names: list[str], output: Path, method: str, overlap: int, pairs_file: Path | None) -> Path:
    """Image pairs to match: all of them, each image with its ``overlap`` successors by name, or a file."""
    if pairs_file is not None:
        known = set(names)
        pairs = [p for p in read_pairs(pairs_file) if p[0] in known and p[1] in known]
        if not pairs:
            raise ReconstructionError(f"{pairs_file}: no pair of images from the collection")
    elif method == "sequential":
        pairs = [(a, names[j]) for i, a in enumerate(names) for j in range(i + 1, min(i + 1 + overlap, len(names)))]
    else:
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    logger.info("pairs: %d %s pairs -> %s", len(pairs), "file" if pairs_file else method, output)
    return write_pairs(output, pairs)


def build_database(path: Path, image_dir: Path, names: list[str], camera: Camera | None) -> dict[str, int]:
    """A new COLMAP database with the images and their cameras; returns name → image id."""
    path.unlink(missing_ok=True)
    pycolmap.Database.open(str(path)).close()
    options = pycolmap.ImageReaderOptions()
    mode = pycolmap.CameraMode.AUTO
    if camera is not None:
        width, height = image_size(image_dir / names[0])
        camera = camera.scaled_to(width, height)
        options.camera_model = camera.model
        options.camera_params = ",".join(repr(float(p)) for p in camera.params)
        mode = pycolmap.CameraMode.SINGLE
    else:
        options.camera_model = "SIMPLE_RADIAL"
    pycolmap.import_images(str(path), str(image_dir), mode, names, options)
    with pycolmap.Database.open(str(path)) as db:
        return {image.name: image.image_id for image in db.read_all_images()}


def import_matches(database: Path, image_ids: dict[str, int], features: Path, matches: Path,
                   pairs: list[tuple[str, str]]) -> int:
    """Keypoints (+0.5: COLMAP's pixel convention) and raw matches into the database; returns the match count."""
    total = 0
    with pycolmap.Database.open(str(database)) as db:
        for name, image_id in image_ids.items():
            db.write_keypoints(image_id, (get_keypoints(features, name) + 0.5).astype(np.float32))
        for name0, name1 in pairs:
            m, _ = get_matches(matches, name0, name1)
            db.write_matches(image_ids[name0], image_ids[name1], m.astype(np.uint32))
            total += len(m)
    return total


def model_stats(rec: pycolmap.Reconstruction, total: int) -> dict:
    return {"registered": rec.num_reg_images(), "images": total, "points3D": rec.num_points3D(),
            "mean_reprojection_error_px": float(rec.compute_mean_reprojection_error()),
            "mean_track_length": float(rec.compute_mean_track_length())}


def check_models(models: dict[int, pycolmap.Reconstruction], names: list[str], min_registered: float,
                 partial: Path) -> pycolmap.Reconstruction:
    """The one model holding the collection, or ReconstructionError naming what did not register."""
    if not models:
        raise ReconstructionError(f"no model: not even an initial pair of the {len(names)} images could be "
                                  "reconstructed (too little overlap, or wrong intrinsics?)")
    ranked = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
    best = ranked[0]
    registered = {im.name for im in best.images.values() if im.has_pose}
    missing = [n for n in names if n not in registered]
    if len(ranked) > 1 and ranked[1].num_reg_images() >= 3:
        parts = "; ".join(f"model {k} ({r.num_reg_images()} images: {_names(r)})" for k, r in enumerate(ranked))
        raise ReconstructionError(f"the images fall apart into {len(ranked)} disconnected models: {parts}. "
                                  f"Add photos that link them, or reconstruct each part alone (models kept in "
                                  f"{partial})")
    if len(registered) < min_registered * len(names):
        raise ReconstructionError(
            f"only {len(registered)} of {len(names)} images registered (need {min_registered:.0%}); not registered: "
            f"{', '.join(missing[:20])}{' ...' if len(missing) > 20 else ''} (models kept in {partial})")
    return best


def _names(rec: pycolmap.Reconstruction, limit: int = 6) -> str:
    names = sorted(im.name for im in rec.images.values() if im.has_pose)
    return ", ".join(names[:limit]) + (" ..." if len(names) > limit else "")


def run(image_dir: Path, outputs: Path, conf: dict, camera: Camera | None = None, names: list[str] | None = None,
        pairs_method: str = "exhaustive", overlap: int = 10, pairs_file: Path | None = None,
        min_registered: float = DEFAULT_MIN_REGISTERED, refine_intrinsics: bool = False, overwrite: bool = False,
        num_threads: int = -1, features: Path | None = None) -> dict:
    """Reconstruct ``names`` (default: every image below ``image_dir``) into ``outputs/sfm``; returns the manifest.

    ``features``: an existing or shared features file to extract into (default ``outputs/features-<hash>.h5``).
    """
    image_dir, outputs = Path(image_dir), Path(outputs)
    if not image_dir.is_dir():
        raise MissingFileError(f"--images {image_dir}: not a folder")
    names = sorted(names) if names is not None else list_images(image_dir)
    if len(names) < 3:
        raise ReconstructionError(f"{image_dir}: {len(names)} image(s); a reconstruction needs at least 3")
    outputs.mkdir(parents=True, exist_ok=True)
    timings: dict[str, float] = {}

    def timed(stage, fn, *args, **kwargs):
        start = time.perf_counter()
        result = fn(*args, **kwargs)
        timings[stage] = round(time.perf_counter() - start, 3)
        return result

    extract_conf = {k: v for k, v in conf["extract"].items() if k != "backend"}
    features = timed("extract", extract.main, extract_conf, image_dir,
                     features or outputs / f"features-{config_hash(extract_conf)[:8]}.h5", names, overwrite,
                     executor=conf["executor"])
    pairs_path = timed("pairs", make_pairs, names, outputs / "pairs-sfm.txt", pairs_method, overlap, pairs_file)
    tag = match.matcher_tag(conf["matcher"])
    matches = timed("match", match.main, conf["matcher"], pairs_path, features, outputs / f"matches-sfm-{tag}.h5",
                    overwrite, None, conf["device"], conf["match"]["batch_size"], conf["executor"])
    sfm = outputs / "sfm"
    if (sfm / "points3D.bin").exists() and not overwrite:
        rec = pycolmap.Reconstruction(str(sfm))
        logger.info("reconstruct: reusing %s (%d/%d images registered)", sfm, rec.num_reg_images(), len(names))
        stats = {**model_stats(rec, len(names)), "models": None}
    else:
        partial = outputs / "sfm.partial"
        shutil.rmtree(partial, ignore_errors=True)
        (partial / "models").mkdir(parents=True)
        database = partial / "database.db"
        with reporting_full_disk_in_pycolmap(database):
            image_ids = timed("database", build_database, database, image_dir, names, camera)
            pairs = [p for p in unique_pairs(read_pairs(pairs_path)) if p[0] in image_ids and p[1] in image_ids]
            num_matches = import_matches(database, image_ids, features, matches, pairs)
            timed("verify", pycolmap.verify_matches, str(database), str(pairs_path),
                  pycolmap.TwoViewGeometryOptions())
        faults.checkpoint("reconstruct", 0)
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = num_threads
        options.random_seed = 0
        if camera is not None and not refine_intrinsics:
            options.ba_refine_focal_length = False
            options.ba_refine_principal_point = False
            options.ba_refine_extra_params = False
        models = timed("mapping", pycolmap.incremental_mapping, str(database), str(image_dir),
                       str(partial / "models"), options)
        rec = check_models(models, names, min_registered, partial)
        stats = {**model_stats(rec, len(names)), "models": len(models), "raw_matches": num_matches}
        write_model(rec, partial)
        shutil.rmtree(partial / "models")
        if sfm.exists():
            shutil.rmtree(sfm)
        partial.rename(sfm)
    registered = {im.name for im in rec.images.values() if im.has_pose}
    stats["unregistered"] = [n for n in names if n not in registered]
    manifest = {"images": str(image_dir), "sfm": str(sfm), "features": str(features), "pairs": str(pairs_path),
                "matches": str(matches), "camera": camera.__dict__ if camera else "EXIF or guess, refined",
                "stats": stats, "config": conf, "timings_s": timings, "command": " ".join(sys.argv)}
    atomic_write_json(outputs / "manifest.json", manifest)
    logger.info("reconstruct: %d/%d images registered, %d points, mean track %.2f, reprojection %.2f px, "
                "%s model(s) -> %s", stats["registered"], len(names), stats["points3D"], stats["mean_track_length"],
                stats["mean_reprojection_error_px"], stats["models"] or "1", sfm)
    return manifest


def similarity_alignment(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama's least-squares similarity (s, R, t) with target ≈ s R source + t, for (N, 3) point sets."""
    mu_s, mu_t = source.mean(0), target.mean(0)
    xs, xt = source - mu_s, target - mu_t
    U, d, Vt = np.linalg.svd(xt.T @ xs / len(source))
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1
    R = U @ S @ Vt
    scale = float(np.trace(np.diag(d) @ S) / xs.var(0).sum())
    return scale, R, mu_t - scale * R @ mu_s


def center_errors(rec: pycolmap.Reconstruction, centers: dict[str, np.ndarray]) -> dict[str, float]:
    """Distance of each registered camera centre to ``centers`` (by image name) after a similarity alignment."""
    ours = {im.name: np.asarray(im.projection_center()) for im in rec.images.values() if im.has_pose}
    common = sorted(set(ours) & set(centers))
    if len(common) < 3:
        raise ReconstructionError(f"only {len(common)} registered images have reference centres; need 3")
    src = np.array([ours[n] for n in common])
    dst = np.array([centers[n] for n in common])
    s, R, t = similarity_alignment(src, dst)
    err = np.linalg.norm((s * src @ R.T + t) - dst, axis=1)
    return dict(zip(common, err.tolist()))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m loc_pipeline.reconstruct", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--images", type=Path, required=True, help="folder of the photos (searched recursively)")
    p.add_argument("--outputs", type=Path, required=True, help="output folder (model in OUTPUTS/sfm)")
    p.add_argument("--camera",
                   help="known intrinsics: cameras.txt, K.txt or MODEL:p1,p2,... (default: EXIF or a guess)")
    p.add_argument("--refine-intrinsics", action="store_true", help="let bundle adjustment refine --camera")
    p.add_argument("--config", type=Path, help="YAML config (its extract, matcher and match sections are used)")
    p.add_argument("--matcher", metavar="PRESET", help=config_mod.MATCHER_HELP + "; default: the config's")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--pairs", choices=["exhaustive", "sequential"], default="exhaustive",
                   help="exhaustive (default) or sequential: each image with its --overlap successors by name")
    p.add_argument("--overlap", type=int, default=10, help="sequential pairs: successors per image")
    p.add_argument("--pairs-file", type=Path, help="pairs to match (hloc format), instead of --pairs")
    p.add_argument("--min-registered", type=float, default=DEFAULT_MIN_REGISTERED,
                   help="refuse a model holding fewer than this share of the images "
                        f"(default {DEFAULT_MIN_REGISTERED})")
    p.add_argument("--overwrite", action="store_true", help="recompute every step")
    executor.add_arguments(p)
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def reference_from_photos(images: Path, queries: Path, work_dir: Path, config: dict | None = None,
                          features: Path | None = None) -> Path:
    """Reconstruct the database images (all images that are not queries) into ``work_dir/reference/sfm``.

    The map is built with the run's features (extracted into ``features``, the run's own file, when given, so
    that localization does not extract them again) and the default NN-ratio matcher, so that a pruner under
    test is compared on the same map as the baseline.
    """
    query_names = {name for name, _ in read_query_list(queries)}
    db_names = [n for n in list_images(images) if n not in query_names]
    conf = config_mod.load()
    if config:
        conf.update(extract=config["extract"], device=config["device"], match=config["match"])
    manifest = run(images, work_dir / "reference", conf, names=db_names, features=features)
    return Path(manifest["sfm"])


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    return errors.exit_status(lambda: run_cli(args), args.verbose)


def run_cli(args: argparse.Namespace) -> None:
    """The CLI's job: the map of ``--images`` in ``--outputs`` (held with ``lock.hold``), its summary printed."""
    conf = config_mod.load(args.config, args.overrides, args.matcher)
    executor.apply_arguments(conf, args)
    camera = parse_camera(args.camera) if args.camera else None
    with lock.hold(args.outputs), executor.session(conf["executor"]):
        manifest = run(args.images, args.outputs, conf, camera, pairs_method=args.pairs, overlap=args.overlap,
                       pairs_file=args.pairs_file, min_registered=args.min_registered,
                       refine_intrinsics=args.refine_intrinsics, overwrite=args.overwrite)
    s = manifest["stats"]
    print(f"registered {s['registered']}/{s['images']} images, {s['points3D']} points, mean track length "
          f"{s['mean_track_length']:.2f}, mean reprojection error {s['mean_reprojection_error_px']:.2f} px\n"
          f"model: {manifest['sfm']}\nmanifest: {Path(args.outputs) / 'manifest.json'}")


if __name__ == "__main__":
    sys.exit(main())
