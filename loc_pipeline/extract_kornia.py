"""Stage 1, GPU-capable: kornia's scale-space SIFT (``SIFTFeatureScaleSpace``) into the same features.h5 layout.

Same groups and datasets as ``extract.py``: ``keypoints`` (N, 2) float32 original pixels, hloc convention
(kornia's LAF centres already are: a blob centred on pixel (i, j) is found at (i, j), where OpenCV's SIFT
reports it about 0.25 px further right and down); ``descriptors`` (128, N) RootSIFT (or L2-normalised SIFT),
OpenCV's bin layout; ``scores`` the absolute DoG response; ``scales`` as OpenCV's keypoint size (2σ, the
six-sigma LAF scale / 3); ``oris`` in degrees as OpenCV's angle (kornia's LAF angle negated, mod 360);
``image_size`` [W, H]. Runs on CUDA when available, else on the CPU (slow: prefer ``extract.py`` there).
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
import torch
from tqdm import tqdm

from .extract import DEFAULT_CONF, ImageError, list_images, read_gray
from .h5store import H5Writer

logger = logging.getLogger("loc_pipeline")

BACKEND = "kornia"


def resolve_device(device: str | None = None) -> torch.device:
    if device in (None, "auto"):
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if str(device).startswith("cuda") and not torch.cuda.is_available():
        raise ValueError(f"extract_kornia: device '{device}' asked but no CUDA GPU is available (use cpu)")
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


def extract_image(path: Path, conf: dict, sift: KorniaSIFT) -> dict[str, np.ndarray]:
    """Features of one image file, resized as ``extract.py`` does and rescaled to the original resolution."""
    image = read_gray(path)
    height, width = image.shape[:2]
    scale = 1.0
    if conf["resize_max"] and max(width, height) > conf["resize_max"]:
        scale = conf["resize_max"] / max(width, height)
        image = cv2.resize(image, (int(round(width * scale)), int(round(height * scale))),
                           interpolation=cv2.INTER_AREA)
    feats = sift(image)
    if scale != 1.0:
        factor = np.array([width / image.shape[1], height / image.shape[0]])
        feats["keypoints"] = (feats["keypoints"] + 0.5) * factor - 0.5
        feats["scales"] = feats["scales"] * float(factor.mean())
    feats["keypoints"] = feats["keypoints"].astype(np.float32)
    feats["descriptors"] = feats["descriptors"].astype(conf["descriptor_dtype"])
    feats["image_size"] = np.array([width, height], np.int64)
    return feats


def main(conf: dict, image_dir: Path, feature_path: Path, image_list: Sequence[str] | None = None,
         overwrite: bool = False, skip_unreadable: bool = False, device: str | None = None) -> Path:
    """Extract features of ``image_list`` (default: all images) into ``feature_path``; resumes, as extract.main.

    ``device``: "cuda", "cpu" or None (CUDA when available). OpenCV-only keys of ``conf``
    (contrast/edge thresholds, octave layers) do not apply to kornia's detector.
    """
    conf = {**DEFAULT_CONF, **conf}
    image_dir = Path(image_dir)
    names = list(image_list) if image_list is not None else list_images(image_dir)
    if not names:
        raise ImageError(f"{image_dir}: no images found")
    provenance = {"extract": {**conf, "backend": BACKEND}}
    writer = H5Writer(feature_path, provenance, "features", overwrite=overwrite)
    todo = [n for n in dict.fromkeys(names) if n not in writer.done]
    skipped: list[str] = []
    empty = 0
    sift = KorniaSIFT(conf, resolve_device(device)) if todo else None
    try:
        for name in tqdm(todo, desc="extract (kornia)", unit="img", disable=not todo):
            try:
                feats = extract_image(image_dir / name, conf, sift)
            except ImageError as err:
                if not skip_unreadable:
                    raise
                logger.warning("skipping unreadable image: %s", err)
                skipped.append(name)
                continue
            empty += len(feats["keypoints"]) == 0
            writer.add(name, feats, {"keypoints": {"uncertainty": 1.0}})
    finally:
        writer.flush()
    writer.finalize()
    logger.info("extract (kornia, %s): %d images (%d new, %d already done, %d skipped unreadable, "
                "%d without keypoints) -> %s", sift.device if sift else "-", len(names), len(todo) - len(skipped),
                len(names) - len(todo), len(skipped), empty, feature_path)
    if skipped:
        (Path(feature_path).with_name(Path(feature_path).stem + "_skipped.txt")).write_text("\n".join(skipped) + "\n")
    return Path(feature_path)
