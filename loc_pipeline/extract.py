"""Stage 1: OpenCV SIFT (RootSIFT) features into hloc's features.h5 layout.

One group per image path relative to the image root; ``keypoints`` (N, 2) float32 in original-image pixels
with hloc's convention (centre of the top-left pixel = (0, 0)), ``descriptors`` (D, N), ``scores`` (N,),
``scales`` (N,), ``oris`` (N,) in degrees, ``image_size`` (2,) = [W, H]. Keypoints stay float32 (hloc's
float16 rounds them to 1 px above 1024).
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import itertools
import logging
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from .runtime.progress import tqdm

from .formats.images import ImageError, list_images, read_gray
from .runtime import executor as executor_mod, faults
from .formats.h5store import H5Writer
from .runtime.progress import RateEstimate
from .runtime.threads import cpu_threads

logger = logging.getLogger("loc_pipeline")

DEFAULT_CONF = {
    "max_keypoints": 4096,
    "rootsift": True,
    "resize_max": 1600,
    "contrast_threshold": 0.01,
    "edge_threshold": 10.0,
    "n_octave_layers": 3,
    "descriptor_dtype": "float32",
}

OPENCV_SIFT_OFFSET = 0.25
"""OpenCV SIFT reports keypoints 0.25 px right of and below the pixel-centre convention: it halves the
coordinates of its 2× upsampled first octave without the half-pixel shift of the upsampling (a Gaussian blob
centred at (50, 40) comes back at (50.24, 40.24) at every octave). Subtracted here."""

FEATURES_FORMAT = 2
"""Bumped when extraction changes its output for the same config, so older files are refused, not mixed."""

def sift_features(image: np.ndarray, conf: dict) -> dict[str, np.ndarray]:
    """SIFT on a grayscale uint8 image; keypoints returned in that image's pixels (hloc convention)."""
    sift = cv2.SIFT_create(nfeatures=conf["max_keypoints"], nOctaveLayers=conf["n_octave_layers"],
                           contrastThreshold=conf["contrast_threshold"], edgeThreshold=conf["edge_threshold"])
    kpts, desc = sift.detectAndCompute(image, None)
    n = len(kpts)
    if n == 0 or desc is None:
        return {"keypoints": np.zeros((0, 2), np.float32), "descriptors": np.zeros((128, 0), np.float32),
                "scores": np.zeros(0, np.float32), "scales": np.zeros(0, np.float32),
                "oris": np.zeros(0, np.float32)}
    xy = np.array([k.pt for k in kpts], np.float64) - OPENCV_SIFT_OFFSET
    response = np.array([k.response for k in kpts], np.float32)
    size = np.array([k.size for k in kpts], np.float32)
    angle = np.array([k.angle for k in kpts], np.float32)
    order = np.lexsort((xy[:, 1], xy[:, 0], -response))[: conf["max_keypoints"]]
    desc = desc[order].astype(np.float32)
    if conf["rootsift"]:
        desc /= np.maximum(np.abs(desc).sum(1, keepdims=True), 1e-12)
        desc = np.sqrt(desc)
    else:
        desc /= np.maximum(np.linalg.norm(desc, axis=1, keepdims=True), 1e-12)
    return {"keypoints": xy[order], "descriptors": desc.T.copy(), "scores": response[order],
            "scales": size[order], "oris": angle[order]}


def extract_image(path: Path, conf: dict, detect: Callable[[np.ndarray], dict] | None = None) -> dict[str, np.ndarray]:
    """Features of one image file, keypoints rescaled to the original resolution.

    ``detect`` maps a grayscale uint8 image to features in its pixels (default: OpenCV SIFT with ``conf``).
    """
    image = read_gray(path)
    height, width = image.shape[:2]
    scale = 1.0
    if conf["resize_max"] and max(width, height) > conf["resize_max"]:
        scale = conf["resize_max"] / max(width, height)
        size = (int(round(width * scale)), int(round(height * scale)))
        image = cv2.resize(image, size, interpolation=cv2.INTER_AREA)
    feats = detect(image) if detect is not None else sift_features(image, conf)
    if scale != 1.0:
        factor = np.array([width / image.shape[1], height / image.shape[0]])
        feats["keypoints"] = (feats["keypoints"] + 0.5) * factor - 0.5
        feats["scales"] = feats["scales"] * float(factor.mean())
    feats["keypoints"] = feats["keypoints"].astype(np.float32)
    feats["descriptors"] = feats["descriptors"].astype(conf["descriptor_dtype"])
    feats["image_size"] = np.array([width, height], np.int64)
    return feats


def main(conf: dict, image_dir: Path, feature_path: Path, image_list: Sequence[str] | None = None,
         overwrite: bool = False, skip_unreadable: bool = False,
         detector: Callable[[dict], Callable[[np.ndarray], dict]] | None = None, backend: str = "opencv",
         executor: dict | None = None) -> Path:
    """Extract features of ``image_list`` (default: all images) into ``feature_path``; resumes.

    ``detector(conf)`` builds another backend's detection function (see extract_kornia); ``backend`` names
    it in the summary and the file's provenance. ``executor`` (the config's ``executor`` section) with
    ``name: ray`` runs chunks of images as Ray tasks (see executor.py); the file is the same.
    """
    conf = {**DEFAULT_CONF, **conf}
    image_dir = Path(image_dir)
    names = list(image_list) if image_list is not None else list_images(image_dir)
    if not names:
        raise ImageError(f"{image_dir}: no images found")
    provenance = {"extract": conf, "format": FEATURES_FORMAT}
    if backend != "opencv":
        provenance["extract"] = {**conf, "backend": backend}
    writer = H5Writer(feature_path, provenance, "features", overwrite=overwrite)
    todo = [n for n in dict.fromkeys(names) if n not in writer.done]
    label = "extract" if backend == "opencv" else f"extract ({backend})"
    if executor is not None and executor["name"] == "ray" and todo:
        results = executor_mod.map_chunks(
            extract_chunk, todo, executor["chunk_images"], writer, executor, label, "img",
            image_dir=image_dir, conf=conf, skip_unreadable=skip_unreadable,
            detector=detector)
        skipped = [n for r in results for n in r["skipped"]]
        empty = sum(r["empty"] for r in results)
    else:
        try:
            skipped, empty = extract_into(writer, todo, image_dir, conf, skip_unreadable,
                                          detector(conf) if detector is not None and todo else None, label)
        finally:
            writer.flush()
        writer.finalize()
    logger.info("%s: %d images (%d new, %d already done, %d skipped unreadable, %d without keypoints) -> %s",
                label, len(names), len(todo) - len(skipped), len(names) - len(todo), len(skipped), empty, feature_path)
    skipped_file = Path(feature_path).with_name(Path(feature_path).stem + "_skipped.txt")
    if skipped:
        skipped_file.write_text("\n".join(skipped) + "\n")
    elif todo:
        skipped_file.unlink(missing_ok=True)
    return Path(feature_path)


def extract_into(writer: H5Writer, todo: Sequence[str], image_dir: Path, conf: dict, skip_unreadable: bool,
                 detect: Callable[[np.ndarray], dict] | None, label: str = "extract",
                 progress: bool = True) -> tuple[list[str], int]:
    """Features of each image of ``todo`` added to ``writer``; returns (skipped unreadable names, #empty)."""
    skipped: list[str] = []
    empty = 0
    estimate = RateEstimate(label, len(todo), "img") if progress else None
    results = in_parallel(todo, image_dir, conf, detect)
    for name in tqdm(todo, desc=label, unit="img", disable=not todo or not progress):
        if estimate:
            estimate.tick()
        feats = next(results)
        if isinstance(feats, ImageError):
            if not skip_unreadable:
                raise feats
            logger.warning("skipping unreadable image: %s", feats)
            skipped.append(name)
            continue
        empty += len(feats["keypoints"]) == 0
        writer.add(name, feats, {"keypoints": {"uncertainty": 1.0}})
        faults.checkpoint("extract", writer.added)
    return skipped, empty


def in_parallel(todo: Sequence[str], image_dir: Path, conf: dict, detect: Callable[[np.ndarray], dict] | None):
    """The features of each image of ``todo``, in order, extracted by up to ``cpu_threads()`` threads (OpenCV
    SIFT releases the GIL) with a bounded lookahead; one at a time for another backend's ``detect``. An image's
    error is raised when its turn comes, so what came before it is written first."""
    workers = cpu_threads() if detect is None else 1
    if workers <= 1 or len(todo) <= 1:
        for name in todo:
            yield _run(extract_image, image_dir / name, conf, detect)
        return
    with ThreadPoolExecutor(workers, thread_name_prefix="extract") as pool:
        window: deque = deque()
        names = iter(todo)
        for name in itertools.islice(names, 2 * workers):
            window.append(pool.submit(extract_image, image_dir / name, conf, detect))
        while window:
            future = window.popleft()
            nxt = next(names, None)
            if nxt is not None:
                window.append(pool.submit(extract_image, image_dir / nxt, conf, detect))
            yield _run(future.result)


def _run(fn, *args):
    """``fn(*args)``, or the ImageError it raised, returned to be raised by the consumer in order."""
    try:
        return fn(*args)
    except ImageError as err:
        return err


def extract_chunk(writer: H5Writer, names: list[str], image_dir: Path, conf: dict, skip_unreadable: bool,
                  detector: Callable[[dict], Callable[[np.ndarray], dict]] | None) -> dict:
    """One chunk of images for the executor: their features added to ``writer`` (skips what it holds already)."""
    todo = [n for n in names if n not in writer.done]
    detect = detector(conf) if detector is not None and todo else None
    skipped, empty = extract_into(writer, todo, Path(image_dir), conf, skip_unreadable, detect, progress=False)
    return {"skipped": skipped, "empty": empty}


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--image_dir", type=Path, required=True)
    parser.add_argument("--features", type=Path, required=True, help="output features .h5")
    parser.add_argument("--image_list", type=Path, help="text file with one image name per line")
    parser.add_argument("--max_keypoints", type=int, default=DEFAULT_CONF["max_keypoints"])
    parser.add_argument("--resize_max", type=int, default=DEFAULT_CONF["resize_max"])
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--skip-unreadable", action="store_true")
    args = parser.parse_args()
    names = args.image_list.read_text().split() if args.image_list else None
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    main({"max_keypoints": args.max_keypoints, "resize_max": args.resize_max}, args.image_dir, args.features,
         names, args.overwrite, args.skip_unreadable)


if __name__ == "__main__":
    _cli()
