"""Stage 1, GPU-capable: kornia's scale-space SIFT (``SIFTFeatureScaleSpace``) into the same features.h5 layout.

Same groups and datasets as ``extract.py``: ``keypoints`` (N, 2) float32 original pixels, hloc convention
(kornia's LAF centres already are: a blob centred on pixel (i, j) is found at (i, j), where OpenCV's SIFT
reports it about 0.25 px further right and down); ``descriptors`` (128, N) RootSIFT (or L2-normalised SIFT),
OpenCV's bin layout; ``scores`` the absolute DoG response; ``scales`` as OpenCV's keypoint size (2σ, the
six-sigma LAF scale / 3); ``oris`` in degrees as OpenCV's angle (kornia's LAF angle negated, mod 360);
``image_size`` [W, H]. Runs on CUDA when available, else on the CPU (slow: prefer ``extract.py`` there).
"""
from __future__ import annotations

import functools

from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from matchers.base import ConfigError

from . import extract

BACKEND = "kornia"


def resolve_device(device: str | None = None) -> torch.device:
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"extract_kornia: device '{device}' asked but no CUDA GPU is available (use cpu)")
    return torch.device(device)


class KorniaSIFT:
    """Kornia SIFT for one configuration and device, reused across images."""

    def __init__(self, conf: dict, device: torch.device):
        import kornia.feature as KF
        self.KF = KF
        self.conf = conf
        self.device = device
        self.model = KF.SIFTFeatureScaleSpace(num_features=int(conf["max_keypoints"]), upright=False,
                                              rootsift=bool(conf["rootsift"]), device=device,
                                              descriptor_layout="opencv").eval()

    @torch.inference_mode()
    def __call__(self, image: np.ndarray) -> dict[str, np.ndarray]:
        """Features of a grayscale uint8 image, in that image's pixels."""
        KF = self.KF
        tensor = torch.from_numpy(image).to(self.device)[None, None].float() / 255.0
        lafs, responses, descs = self.model(tensor)
        keep = KF.laf_is_filled(lafs)[0] if hasattr(KF, "laf_is_filled") else torch.ones(lafs.shape[1], dtype=bool)
        lafs, responses, descs = lafs[:, keep], responses[:, keep], descs[:, keep]
        xy = KF.get_laf_center(lafs)[0].double().cpu().numpy()
        scales = (KF.get_laf_scale(lafs)[0, :, 0, 0] / 3.0).float().cpu().numpy()
        oris = np.mod(-KF.get_laf_orientation(lafs)[0, :, 0].double().cpu().numpy(), 360.0).astype(np.float32)
        scores = responses[0].abs().float().cpu().numpy()
        desc = descs[0].float().cpu().numpy()
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
        order = np.lexsort((xy[:, 1], xy[:, 0], -scores))[: self.conf["max_keypoints"]]
        return {"keypoints": xy[order], "descriptors": np.ascontiguousarray(desc[order].T),
                "scores": scores[order], "scales": scales[order], "oris": oris[order]}


def main(conf: dict, image_dir: Path, feature_path: Path, image_list: Sequence[str] | None = None,
         overwrite: bool = False, skip_unreadable: bool = False, device: str | None = None,
         executor: dict | None = None) -> Path:
    """``extract.main`` with kornia's SIFT: same resizing, resuming, layout and error handling.

    ``device``: "cuda", "cpu" or None (CUDA when available). OpenCV-only keys of ``conf``
    (contrast/edge thresholds, octave layers) do not apply to kornia's detector.
    """
    return extract.main(conf, image_dir, feature_path, image_list, overwrite, skip_unreadable,
                        detector=functools.partial(_detector, device=device), backend=BACKEND, executor=executor)


def _detector(conf: dict, device: str | None) -> KorniaSIFT:
    return KorniaSIFT(conf, resolve_device(device))
