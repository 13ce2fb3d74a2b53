"""Strecha et al. (CVPR 2008) multi-view scenes: ``images/NNNN.jpg`` + ``gt_dense_cameras/NNNN.jpg.camera``.

A ``.camera`` file holds K (3×3), 3 zeros, R (camera-to-world), C (camera centre), width height. The world
z axis points down. K is rescaled to the size of the image found, so the full-size release and the
downscaled copy give the same cameras. Each fold uses every K-th image as a query (all "day").
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .base import DatasetError, Split, kfold_localization_splits


def read_camera_file(path: Path, image_size: tuple[int, int] | None = None) -> tuple[pycolmap.Camera, pycolmap.Rigid3d]:
    """COLMAP camera (PINHOLE, COLMAP pixel convention) and world-to-camera pose from a .camera file."""
    values = np.array(Path(path).read_text().split(), dtype=np.float64)
    if values.size != 26:
        raise DatasetError(f"{path}: expected 26 numbers (K, 3 zeros, R, C, width height), got {values.size}")
    K = values[:9].reshape(3, 3)
    R_c2w = values[12:21].reshape(3, 3)
    C = values[21:24]
    width, height = int(values[24]), int(values[25])
    scale = 1.0
    if image_size is not None and image_size[0] != width:
        scale = image_size[0] / width
        width, height = image_size
    fx, fy = K[0, 0] * scale, K[1, 1] * scale
    cx, cy = (K[0, 2] + 0.5) * scale, (K[1, 2] + 0.5) * scale
    camera = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[fx, fy, cx, cy])
    R = R_c2w.T
    return camera, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ C)


def load_scene(scene_dir: Path) -> list[tuple[str, pycolmap.Camera, pycolmap.Rigid3d]]:
    scene_dir = Path(scene_dir)
    images = sorted((scene_dir / "images").glob("*.jpg")) if (scene_dir / "images").exists() else []
    if not images:
        raise DatasetError(f"{scene_dir}: no Strecha scene here (expected images/*.jpg and gt_dense_cameras/); "
                           "download it from the openMVG SfM_quality_evaluation repository "
                           "(Benchmarking_Camera_Calibration_2008/<scene>)")
    out = []
    for image in images:
        cam_file = scene_dir / "gt_dense_cameras" / f"{image.name}.camera"
        if not cam_file.exists():
            raise DatasetError(f"{cam_file}: camera file missing for {image}")
        h, w = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION).shape[:2]
        camera, pose = read_camera_file(cam_file, (w, h))
        out.append((f"images/{image.name}", camera, pose))
    return out


def scene_dirs(data_dir: Path) -> list[Path]:
    """``data_dir`` itself if it is a scene, else every scene below it."""
    data_dir = Path(data_dir)
    if (data_dir / "gt_dense_cameras").exists():
        return [data_dir]
    scenes = sorted(p for p in data_dir.iterdir() if (p / "gt_dense_cameras").exists()) if data_dir.exists() else []
    if not scenes:
        raise DatasetError(f"{data_dir}: no Strecha scene found (folders with images/ and gt_dense_cameras/)")
    return scenes


def prepare(data_dir: Path, work_dir: Path, folds: int = 3) -> list[Split]:
    """K-fold splits of every scene below ``data_dir``; reference models written under ``work_dir``."""
    splits = []
    for scene in scene_dirs(data_dir):
        splits += kfold_localization_splits(load_scene(scene), scene.name, scene, work_dir, folds)
    return splits
