"""A fixed night-like photometric transform: dark, unevenly lit, noisy images from day photos.

Used to put day–night appearance change into training dumps of real photos and to make night-like
queries for evaluation. The transform was fixed before any training on it, and is deterministic in
``seed``: the same image and seed give the same bytes on every machine (numpy's PCG64 and float64
arithmetic only).

Model, per image: exposure ``e`` in [0.12, 0.35] and a gamma in [1.4, 2.2] darken the image; one to
three Gaussian "street-light" pools (amplitude 0.5–1.5, width 15–40 % of the diagonal) on an
ambient floor of 0.1–0.3 light it unevenly; sensor noise is signal-dependent (shot) plus read noise
(σ 1.5–4 grey levels); the result is quantized to uint8.
"""
from __future__ import annotations

import numpy as np

__all__ = ["night_like", "night_seed"]


def night_seed(name: str, seed: int) -> int:
    """A per-image seed from the image name and a global seed (stable across processes and machines)."""
    h = 2166136261
    for byte in name.encode():
        h = ((h ^ byte) * 16777619) & 0xFFFFFFFF
    return (h ^ (int(seed) * 2654435761)) & 0xFFFFFFFF


def _light_field(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    diag = float(np.hypot(h, w))
    field = np.full((h, w), rng.uniform(0.1, 0.3))
    for _ in range(int(rng.integers(1, 4))):
        cx, cy = rng.uniform(0, w), rng.uniform(0, h)
        sigma = rng.uniform(0.15, 0.4) * diag
        field += rng.uniform(0.5, 1.5) * np.exp(-((xs - cx) ** 2 + (ys - cy) ** 2) / (2 * sigma ** 2))
    return field


def night_like(image: np.ndarray, seed: int) -> np.ndarray:
    """The night-like version of a uint8 image (H×W grey or H×W×C colour), same shape and dtype."""
    if image.dtype != np.uint8 or image.ndim not in (2, 3):
        raise ValueError(f"night_like expects an H×W or H×W×C uint8 image, got {image.dtype} {image.shape}")
    rng = np.random.default_rng(seed)
    exposure, gamma = rng.uniform(0.12, 0.35), rng.uniform(1.4, 2.2)
    shot, read = rng.uniform(0.5, 2.0), rng.uniform(1.5, 4.0)
    h, w = image.shape[:2]
    light = _light_field(h, w, rng)
    x = (image.astype(np.float64) / 255.0) ** gamma
    x = x * (exposure * light if image.ndim == 2 else (exposure * light)[..., None]) * 255.0
    noise = rng.standard_normal(x.shape) * np.sqrt(shot * np.maximum(x, 0.0) + read ** 2)
    return np.clip(np.rint(x + noise), 0, 255).astype(np.uint8)
