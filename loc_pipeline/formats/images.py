"""Image files: which files below a folder are images, and reading one as grayscale with a clear error."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from matchers.base import UserError

IMAGE_GLOBS = ("*.jpg", "*.jpeg", "*.png", "*.JPG", "*.JPEG", "*.PNG")


class ImageError(UserError, ValueError):
    """An image that cannot be read (missing, zero bytes, truncated, not an image)."""


def list_images(image_dir: Path) -> list[str]:
    """Every image below ``image_dir``, as POSIX paths relative to it, sorted."""
    names = {p.relative_to(image_dir).as_posix() for g in IMAGE_GLOBS for p in Path(image_dir).rglob(g)}
    return sorted(names)


def read_gray(path: Path) -> np.ndarray:
    """Grayscale uint8 image, EXIF orientation ignored (as hloc); ImageError naming the file otherwise."""
    path = Path(path)
    if not path.exists():
        raise ImageError(f"{path}: image not found")
    if path.stat().st_size == 0:
        raise ImageError(f"{path}: empty file (0 bytes)")
    if is_truncated(path):
        raise ImageError(f"{path}: truncated image file (no end-of-image marker)")
    image = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None or image.size == 0:
        raise ImageError(f"{path}: not a readable image (corrupt or truncated?)")
    return image


def is_truncated(path: Path) -> bool:
    """JPEG without its end marker or PNG without IEND: OpenCV would decode the rest as grey, silently."""
    suffix = path.suffix.lower()
    if suffix not in (".jpg", ".jpeg", ".png"):
        return False
    with open(path, "rb") as f:
        f.seek(max(0, path.stat().st_size - 1024))
        tail = f.read()
    return (b"\xff\xd9" not in tail) if suffix in (".jpg", ".jpeg") else (b"IEND" not in tail)
