"""Middlebury multi-view (Seitz et al., CVPR 2006), e.g. templeSparseRing: ``*_par.txt`` with P = K[R|t].

R, t are world-to-camera in metres. The object is ~0.16 m across at 0.56 m, so Aachen's metre thresholds
mean nothing here: splits are scored at (1 cm, 2°) / (2 cm, 5°) / (20 cm, 10°), about Aachen's scaled to
the scene.
"""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pycolmap

from .base import DatasetError, Split, kfold_localization_splits

THRESHOLDS = ((0.01, 2.0), (0.02, 5.0), (0.2, 10.0))


def read_par_file(path: Path) -> list[tuple[str, pycolmap.Camera, pycolmap.Rigid3d]]:
    lines = Path(path).read_text().split("\n")
    views = []
    for i, line in enumerate(lines[1:], 2):
        parts = line.split()
        if not parts:
            continue
        if len(parts) != 22:
            raise DatasetError(f"{path}:{i}: expected 'name k11..k33 r11..r33 t1 t2 t3', got {len(parts)} fields")
        name, values = parts[0], np.array(parts[1:], dtype=np.float64)
        K, R, t = values[:9].reshape(3, 3), values[9:18].reshape(3, 3), values[18:21]
        image = Path(path).parent / name
        img = cv2.imread(str(image), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DatasetError(f"{image}: image listed in {path} is missing or unreadable")
        h, w = img.shape
        camera = pycolmap.Camera(model="PINHOLE", width=w, height=h,
                                 params=[K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5])
        views.append((name, camera, pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)))
    return views


def prepare(data_dir: Path, work_dir: Path, folds: int = 3) -> list[Split]:
    data_dir = Path(data_dir)
    par = sorted(data_dir.glob("*_par.txt"))
    if not par:
        raise DatasetError(f"{data_dir}: no Middlebury *_par.txt here; download templeSparseRing from "
                           "vision.middlebury.edu/mview/data and unpack it there")
    return kfold_localization_splits(read_par_file(par[0]), data_dir.name, data_dir, work_dir, folds, THRESHOLDS)
