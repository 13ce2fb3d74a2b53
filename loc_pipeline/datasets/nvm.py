"""VisualSFM NVM_V3 and Bundler ``.out`` reconstructions: readers, an NVM writer, conversion to COLMAP.

Aachen v1.0 ships its reference model as NVM_V3. Camera line: ``name focal qw qx qy qz cx cy cz radial 0``,
the quaternion world-to-camera and (cx, cy, cz) the camera centre, so t = −R·C (the ``NVM_V3_R9T`` variant
stores R row-major and t instead). Point line: ``x y z r g b n`` then ``image feature x y`` per observation.
A file may hold several models one after the other, ended by a model with 0 cameras.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import pycolmap

from ..formats.io import FormatError, MissingFileError, read_query_list
from .base import DatasetError

logger = logging.getLogger("loc_pipeline")

D_BUNDLER = np.diag([1.0, -1.0, -1.0])


def rotmat_to_qvec(R) -> np.ndarray:
    """Unit Hamilton quaternion (w, x, y, z), w ≥ 0, of a rotation matrix: that of the nearest rotation where
    ``R`` is not quite orthonormal (a matrix read from text), by Bar-Itzhack's eigenvector method."""
    R = np.asarray(R, np.float64)
    K = np.array([
        [R[0, 0] - R[1, 1] - R[2, 2], R[1, 0] + R[0, 1], R[2, 0] + R[0, 2], R[2, 1] - R[1, 2]],
        [R[1, 0] + R[0, 1], R[1, 1] - R[0, 0] - R[2, 2], R[2, 1] + R[1, 2], R[0, 2] - R[2, 0]],
        [R[2, 0] + R[0, 2], R[2, 1] + R[1, 2], R[2, 2] - R[0, 0] - R[1, 1], R[1, 0] - R[0, 1]],
        [R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1], R[0, 0] + R[1, 1] + R[2, 2]],
    ]) / 3.0
    w, v = np.linalg.eigh(K)
    q = v[[3, 0, 1, 2], np.argmax(w)]
    return -q if q[0] < 0 else q


def qvec_to_rotmat(qvec: Sequence[float]) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion, normalised first."""
    w, x, y, z = np.asarray(qvec, np.float64) / np.linalg.norm(qvec)
    return pycolmap.Rotation3d(np.array([x, y, z, w])).matrix()


@dataclass
class NVMCamera:
    """One NVM camera: focal (px), world-to-camera quaternion (w, x, y, z), centre, VisualSFM radial term."""

    name: str
    focal: float
    qvec: np.ndarray
    center: np.ndarray
    radial: float = 0.0

    def cam_from_world(self) -> pycolmap.Rigid3d:
        R = qvec_to_rotmat(self.qvec)
        return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ np.asarray(self.center, np.float64))


@dataclass
class NVMModel:
    """Cameras and points of one model; observations flattened (``obs_point[k]`` is the point of row k)."""

    cameras: list[NVMCamera]
    xyz: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rgb: np.ndarray = field(default_factory=lambda: np.zeros((0, 3), np.uint8))
    obs_point: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    obs_image: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    obs_feature: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    obs_xy: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))

    @property
    def names(self) -> list[str]:
        return [c.name for c in self.cameras]

    def covisibility(self) -> np.ndarray:
        """(I, I) number of 3D points each pair of images shares (diagonal zero)."""
        n = len(self.cameras)
        pairs = np.unique(np.stack([self.obs_point, self.obs_image], 1), axis=0) if len(self.obs_point) else \
            np.zeros((0, 2), np.int64)
        counts = np.zeros((n, n), np.int32)
        if len(pairs) == 0:
            return counts
        starts = np.flatnonzero(np.r_[True, pairs[1:, 0] != pairs[:-1, 0]])
        ends = np.r_[starts[1:], len(pairs)]
        sizes = ends - starts
        for size in np.unique(sizes[sizes > 1]):
            rows = starts[sizes == size]
            images = pairs[rows[:, None] + np.arange(size)[None], 1]
            a = np.repeat(images, size, axis=1).ravel()
            b = np.tile(images, (1, size)).ravel()
            np.add.at(counts, (a, b), 1)
        np.fill_diagonal(counts, 0)
        return counts

    def covisibility_pairs(self, num_matched: int) -> list[tuple[str, str]]:
        """For each image, the ``num_matched`` images sharing most points (ties by index), as hloc."""
        counts = self.covisibility()
        pairs = []
        for i, cam in enumerate(self.cameras):
            order = np.lexsort((np.arange(len(counts)), -counts[i]))
            pairs += [(cam.name, self.cameras[j].name) for j in order[:num_matched] if counts[i, j] > 0]
        return pairs


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    with open(path) as f:
        for i, line in enumerate(f, 1):
            line = line.strip()
            if line:
                yield i, line


def _count(path: Path, item: tuple[int, str] | None, what: str) -> int:
    if item is None:
        return 0
    i, line = item
    try:
        return int(line.split()[0])
    except ValueError:
        raise FormatError(f"{path}:{i}: expected the number of {what}, got {line[:80]!r}") from None


def _camera(path: Path, i: int, line: str, r9t: bool) -> NVMCamera:
    parts = line.split()
    numbers = 16 if r9t else 10
    if len(parts) < numbers + 1:
        raise FormatError(f"{path}:{i}: expected 'name focal {'r11..r33 tx ty tz' if r9t else 'qw qx qy qz cx cy cz'}"
                          f" radial 0', got {line[:120]!r}")
    name = " ".join(parts[:-numbers])
    try:
        v = np.array(parts[-numbers:], np.float64)
    except ValueError:
        raise FormatError(f"{path}:{i}: non-numeric camera values in {line[:120]!r}") from None
    if r9t:
        R = v[1:10].reshape(3, 3)
        return NVMCamera(name, float(v[0]), rotmat_to_qvec(R), -R.T @ v[10:13], float(v[13]))
    q = v[1:5]
    if not np.isfinite(q).all() or np.linalg.norm(q) < 1e-8:
        raise FormatError(f"{path}:{i}: invalid quaternion for {name}")
    return NVMCamera(name, float(v[0]), q / np.linalg.norm(q), v[5:8], float(v[8]))


def read_nvm(path: Path, with_points: bool = True) -> list[NVMModel]:
    """Every model of an NVM_V3 (or NVM_V3_R9T) file; ``with_points=False`` skips parsing the points."""
    path = Path(path)
    if not path.exists():
        raise MissingFileError(f"{path}: NVM file not found")
    lines = _lines(path)
    first = next(lines, None)
    if first is None or not first[1].startswith("NVM_V3"):
        raise FormatError(f"{path}:1: not an NVM file (expected an 'NVM_V3' header)")
    r9t = first[1].split()[0] == "NVM_V3_R9T"
    models = []
    while True:
        num_cameras = _count(path, next(lines, None), "cameras")
        if num_cameras == 0:
            break
        cameras = []
        for _ in range(num_cameras):
            item = next(lines, None)
            if item is None:
                raise FormatError(f"{path}: ends inside the camera list of model {len(models)}")
            cameras.append(_camera(path, *item, r9t))
        num_points = _count(path, next(lines, None), "points")
        xyz, rgb, obs = [], [], []
        for k in range(num_points):
            item = next(lines, None)
            if item is None:
                raise FormatError(f"{path}: ends inside the point list of model {len(models)}")
            if not with_points:
                continue
            i, line = item
            v = np.fromstring(line, sep=" ")
            n = int(v[6]) if len(v) >= 7 else -1
            if n < 0 or len(v) != 7 + 4 * n:
                raise FormatError(f"{path}:{i}: expected 'x y z r g b n' and n × 'image feature x y', "
                                  f"got {line[:120]!r}")
            xyz.append(v[:3])
            rgb.append(v[3:6])
            o = v[7:].reshape(n, 4)
            if n and (o[:, 0].min() < 0 or o[:, 0].max() >= num_cameras):
                raise FormatError(f"{path}:{i}: observation of image index {int(o[:, 0].max())} but the model "
                                  f"has {num_cameras} cameras")
            obs.append(np.concatenate([np.full((n, 1), k), o], 1))
        model = NVMModel(cameras)
        if with_points and num_points:
            o = np.concatenate(obs) if obs else np.zeros((0, 5))
            model = NVMModel(cameras, np.array(xyz), np.clip(np.array(rgb), 0, 255).astype(np.uint8),
                             o[:, 0].astype(np.int64), o[:, 1].astype(np.int64), o[:, 2].astype(np.int64),
                             o[:, 3:5].copy())
        models.append(model)
    if not models:
        raise FormatError(f"{path}: the NVM file holds no camera")
    return models


def write_nvm(path: Path, models: NVMModel | Sequence[NVMModel]) -> Path:
    """Write one or several models as NVM_V3 (17 significant digits)."""
    models = [models] if isinstance(models, NVMModel) else list(models)
    out = ["NVM_V3\n"]
    for model in models:
        out.append(f"\n{len(model.cameras)}\n")
        for c in model.cameras:
            values = [c.focal, *np.asarray(c.qvec, np.float64), *np.asarray(c.center, np.float64), c.radial]
            out.append(f"{c.name} {' '.join(repr(float(v)) for v in values)} 0\n")
        out.append(f"\n{len(model.xyz)}\n")
        order = np.argsort(model.obs_point, kind="stable")
        starts = np.searchsorted(model.obs_point[order], np.arange(len(model.xyz) + 1))
        for k, (p, col) in enumerate(zip(model.xyz, model.rgb)):
            rows = order[starts[k]:starts[k + 1]]
            obs = " ".join(f"{model.obs_image[r]} {model.obs_feature[r]} {float(model.obs_xy[r, 0])!r} "
                           f"{float(model.obs_xy[r, 1])!r}" for r in rows)
            out.append(f"{float(p[0])!r} {float(p[1])!r} {float(p[2])!r} {int(col[0])} {int(col[1])} {int(col[2])} "
                       f"{len(rows)}{' ' + obs if obs else ''}\n")
    out.append("\n0\n")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("".join(out))
    return path


def image_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image file as stored (EXIF orientation ignored, as features are extracted)."""
    path = Path(path)
    if not path.exists():
        raise DatasetError(f"{path}: image not found; it is needed for its size (no intrinsics file given)")
    try:
        from PIL import Image
        with Image.open(path) as im:
            return int(im.width), int(im.height)
    except ImportError:
        import cv2
        im = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
        if im is None:
            raise DatasetError(f"{path}: not a readable image") from None
        return int(im.shape[1]), int(im.shape[0])
    except OSError as err:
        raise DatasetError(f"{path}: not a readable image ({err})") from err


def nvm_camera_model(cam: NVMCamera, width: int, height: int) -> pycolmap.Camera:
    """SIMPLE_RADIAL from the NVM focal and radial term, principal point at the image centre (W/2, H/2).

    VisualSFM's radial term undistorts measurements, COLMAP's distorts projections: k = −radial is the
    first-order inverse (what COLMAP's own NVM export writes, negated).
    """
    return pycolmap.Camera(model="SIMPLE_RADIAL", width=int(width), height=int(height),
                           params=np.array([cam.focal, width / 2.0, height / 2.0, -cam.radial]))


def nvm_to_colmap(nvm: Path | NVMModel, intrinsics_file: Path | None, image_dir: Path, out_dir: Path,
                  with_points: bool = True, model_index: int = 0) -> Path:
    """A COLMAP model (``cameras/images/points3D.bin``) of an NVM model; ids 1.. in NVM order, one camera each.

    Intrinsics come from ``intrinsics_file`` (``name MODEL W H params``) when given; images it does not list,
    or all when it is None, get :func:`nvm_camera_model` with the size read from ``image_dir / name``.
    With points, each image's 2D points are its NVM observations in file order (coordinates as written);
    only the tracks matter downstream (covisibility), triangulation replaces them with new features.
    """
    if isinstance(nvm, NVMModel):
        model, source = nvm, "NVM model"
    else:
        models = read_nvm(nvm, with_points=with_points)
        if model_index >= len(models):
            raise FormatError(f"{nvm}: has {len(models)} model(s), model_index {model_index} asked")
        if len(models) > 1:
            logger.warning("%s: %d models, converting model %d (%d cameras) only", nvm, len(models), model_index,
                           len(models[model_index].cameras))
        model, source = models[model_index], str(nvm)
    intrinsics: dict[str, pycolmap.Camera] = {}
    if intrinsics_file is not None:
        intrinsics = dict(read_query_list(intrinsics_file))
    missing = [c.name for c in model.cameras if c.name not in intrinsics]
    if intrinsics_file is not None and missing:
        logger.warning("%s: %d of %d NVM images not listed (e.g. %s); using the NVM focal and image size",
                       intrinsics_file, len(missing), len(model.cameras), missing[0])
    names = model.names
    if len(set(names)) != len(names):
        raise FormatError(f"{source}: duplicate image names in the NVM model")
    rec = pycolmap.Reconstruction()
    obs_by_image: list[np.ndarray] = [np.zeros(0, np.int64)] * len(names)
    if with_points and len(model.obs_point):
        order = np.argsort(model.obs_image, kind="stable")
        bounds = np.searchsorted(model.obs_image[order], np.arange(len(names) + 1))
        obs_by_image = [order[bounds[i]:bounds[i + 1]] for i in range(len(names))]
    point2d_index = np.zeros(len(model.obs_point), np.int64)
    for i, cam in enumerate(model.cameras, 1):
        camera = intrinsics.get(cam.name)
        if camera is None:
            camera = nvm_camera_model(cam, *image_size(Path(image_dir) / cam.name))
        camera = pycolmap.Camera(model=camera.model, width=camera.width, height=camera.height,
                                 params=camera.params, camera_id=i)
        rec.add_camera_with_trivial_rig(camera)
        image = pycolmap.Image(name=cam.name, camera_id=i, image_id=i)
        rows = obs_by_image[i - 1]
        if len(rows):
            image.points2D = [pycolmap.Point2D(xy) for xy in model.obs_xy[rows]]
            point2d_index[rows] = np.arange(len(rows))
        rec.add_image_with_trivial_frame(image, cam.cam_from_world())
    if with_points and len(model.obs_point):
        order = np.argsort(model.obs_point, kind="stable")
        bounds = np.searchsorted(model.obs_point[order], np.arange(len(model.xyz) + 1))
        for k in range(len(model.xyz)):
            rows = order[bounds[k]:bounds[k + 1]]
            if len(rows) == 0:
                continue
            track = pycolmap.Track()
            for r in rows:
                track.add_element(int(model.obs_image[r]) + 1, int(point2d_index[r]))
            rec.add_point3D(model.xyz[k], track, model.rgb[k])
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rec.write(str(out_dir))
    logger.info("nvm: %s -> %s (%d images, %d points)", source, out_dir, rec.num_images(), rec.num_points3D())
    return out_dir


# --------------------------------------------------------------------------------------------------- Bundler
@dataclass
class BundlerCamera:
    """One Bundler camera converted to COLMAP's frame: focal, k1, k2 (normalised radial), cam_from_world."""

    name: str
    focal: float
    k1: float
    k2: float
    cam_from_world: pycolmap.Rigid3d


def read_bundler(out_path: Path, list_path: Path) -> tuple[list[BundlerCamera], np.ndarray]:
    """Cameras (COLMAP convention: x right, y down, z forward) and point positions of a Bundler v0.3 file.

    Bundler looks down −z with y up: R_colmap = diag(1, −1, −1)·R, t_colmap = diag(1, −1, −1)·t. Cameras with
    f = 0 (unregistered) are skipped. Image names come from ``list_path`` (first token of each line).
    """
    out_path, list_path = Path(out_path), Path(list_path)
    for p in (out_path, list_path):
        if not p.exists():
            raise MissingFileError(f"{p}: Bundler file not found")
    names = [line.split()[0] for line in list_path.read_text().splitlines() if line.strip()]
    lines = [line for line in out_path.read_text().splitlines() if line.strip() and not line.startswith("#")]
    try:
        num_cameras, num_points = map(int, lines[0].split()[:2])
        values = [np.array(line.split(), np.float64) for line in lines[1:1 + 5 * num_cameras]]
    except (ValueError, IndexError):
        raise FormatError(f"{out_path}: expected 'num_cameras num_points' and 5 lines per camera") from None
    if num_cameras != len(names):
        raise FormatError(f"{out_path}: {num_cameras} cameras but {list_path} lists {len(names)} images")
    cameras = []
    for i, name in enumerate(names):
        f, k1, k2 = values[5 * i]
        if f == 0:
            continue
        R = D_BUNDLER @ np.stack(values[5 * i + 1:5 * i + 4])
        t = D_BUNDLER @ values[5 * i + 4]
        cameras.append(BundlerCamera(name, float(f), float(k1), float(k2),
                                     pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)))
    rest = lines[1 + 5 * num_cameras:]
    xyz = np.array([np.array(rest[3 * k].split(), np.float64) for k in range(min(num_points, len(rest) // 3))])
    return cameras, xyz.reshape(-1, 3)
