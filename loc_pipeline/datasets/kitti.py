"""KITTI odometry excerpts as localization splits: ``image_l/%06d.png``, ``poses.txt``, ``calib.txt``.

``poses.txt`` holds one camera-to-world 3×4 matrix a line (metres, GPS/INS), frame i ↔ ``image_l/%06d.png``;
the first line of ``calib.txt`` is P0 = K[I|0] of the left grey camera. Each fold uses every K-th frame as a
query (all "day"), so a query's neighbours one frame away are in the database.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .base import DatasetError, Split, kfold_localization_splits


def read_excerpt(seq_dir: Path) -> tuple[np.ndarray, list[tuple[str, np.ndarray]]]:
    """K of the left camera (OpenCV pixel-centre convention) and (image name, camera-to-world 3×4) per frame."""
    seq_dir = Path(seq_dir)
    for f in ("poses.txt", "calib.txt", "image_l"):
        if not (seq_dir / f).exists():
            raise DatasetError(f"{seq_dir}: no {f} (expected a KITTI excerpt: image_l/, poses.txt, calib.txt)")
    P0 = np.array((seq_dir / "calib.txt").read_text().split("\n")[0].split(), dtype=np.float64)
    if P0.size != 12:
        raise DatasetError(f"{seq_dir / 'calib.txt'}: first line must hold the 12 numbers of P0")
    frames = []
    for i, line in enumerate(l for l in (seq_dir / "poses.txt").read_text().split("\n") if l.strip()):
        T = np.array(line.split(), dtype=np.float64)
        if T.size != 12:
            raise DatasetError(f"{seq_dir / 'poses.txt'} line {i + 1}: expected 12 numbers, got {T.size}")
        name = f"image_l/{i:06d}.png"
        if (seq_dir / name).exists():
            frames.append((name, T.reshape(3, 4)))
    if not frames:
        raise DatasetError(f"{seq_dir / 'image_l'}: none of the frames listed in poses.txt is there")
    return P0.reshape(3, 4)[:, :3], frames


def load_views(seq_dir: Path) -> list[tuple[str, pycolmap.Camera, pycolmap.Rigid3d]]:
    """(name, PINHOLE camera in COLMAP's pixel convention, world-to-camera pose) of every frame."""
    K, frames = read_excerpt(seq_dir)
    views = []
    for name, T in frames:
        img = cv2.imread(str(Path(seq_dir) / name), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DatasetError(f"{Path(seq_dir) / name}: unreadable image")
        h, w = img.shape
        camera = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                                 params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
        R = T[:, :3].T
        views.append((name, camera, pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ T[:, 3])))
    return views


def prepare(data_dir: Path, work_dir: Path, folds: int = 3) -> list[Split]:
    """K-fold splits of one excerpt; reference models written under ``work_dir``."""
    data_dir = Path(data_dir)
    return kfold_localization_splits(load_views(data_dir), data_dir.name, data_dir, work_dir, folds)
