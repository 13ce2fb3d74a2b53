"""What the learned pruners (LeCoT, OANet, CNe) share behind hloc's matcher contract.

Nearest-neighbour candidates → coordinates normalized with the intrinsics ``K0``/``K1`` when given (COLMAP
pixel convention, as pycolmap's ``calibration_matrix()``), else with pseudo-intrinsics from the image size →
network → inlier decision → optional RANSAC post-step. ``matches0`` are the kept candidates;
``matching_scores0`` a confidence in [0, 1].

The candidates are, by default, the 1-NN matches that pass Lowe's ratio test (0.8) and the mutual check: the
network prunes what NN-ratio would keep. That is the localization protocol, measured best for it
(``docs/results.md``). The papers' protocol feeds every 1-NN match (``ratio_threshold: null``,
``do_mutual_check: false``, ``small_input: none``; ``configs/aachen/sift_lecot_paper.yaml``). With fewer
candidates than the network accepts (``net.min_points``), ``small_input`` decides: ``"nn"`` returns them
unpruned, ``"none"`` returns no matches. ``weights: bundled`` loads the file selected for the kind of
candidates the conf gives (``BUNDLED``).
"""
from __future__ import annotations

import functools
import hashlib
from pathlib import Path

import cv2
import numpy as np
import torch

from .base import BaseModel, ConfigError, UserError
from .nearest_neighbor import descriptor_similarity
from .nets.geometry import normalize_keypoints, pseudo_intrinsics

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

PRUNER_CONF = {
    "weights": "bundled",
    "ratio_threshold": 0.8,
    "do_mutual_check": True,
    "small_input": "nn",
    "ransac": None,
    "ransac_threshold": 1e-3,
    "amp": False,
}

BUNDLED = {
    "lecot": {"ratio-mutual": "lecot.pth", "nn": "lecot.pth"},
    "oanet": {"ratio-mutual": "oanet.pth", "nn": "oanet_1nn.pth"},
    "cne": {"ratio-mutual": "cne.pth", "nn": "cne_1nn.pth"},
}
"""The bundled file of each network for each kind of candidates: ``ratio-mutual`` where the pruner is given a
pre-filtered set (the localization default), ``nn`` where it sees every 1-NN match (the papers). A network whose
weights won on both (model cards in ``matchers/weights/``) has one file for both."""


def candidate_kind(conf: dict) -> str:
    """``ratio-mutual`` when the conf pre-filters the candidates (ratio test or mutual check), else ``nn``."""
    return "ratio-mutual" if conf.get("ratio_threshold") or conf.get("do_mutual_check") else "nn"


def bundled_weights(name: str, candidates: str = "ratio-mutual") -> Path:
    """Path of the bundled weights of ``name`` selected for ``candidates`` (``ratio-mutual`` or ``nn``)."""
    return WEIGHTS_DIR / BUNDLED[name][candidates]


def resolve_weights(name: str, conf: dict) -> Path | None:
    """The weights file a pruner conf loads (``bundled`` resolved by its candidates); None for ``random``."""
    conf = {**PRUNER_CONF, **conf}
    if conf["weights"] == "random":
        return None
    return bundled_weights(name, candidate_kind(conf)) if conf["weights"] == "bundled" else Path(conf["weights"])


@functools.lru_cache(maxsize=16)
def _file_sha256(path: str, size: int, mtime_ns: int, ctime_ns: int, inode: int) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()[:16]


def weights_sha256(name: str, conf: dict) -> str | None:
    """A digest of the weights a pruner conf loads, so that outputs made with other weights (a changed bundled
    file, another checkpoint at the same path) are never taken for these; None for random or absent weights."""
    path = resolve_weights(name, conf)
    if path is None or not path.exists():
        return None
    st = path.stat()
    return _file_sha256(str(path.resolve()), st.st_size, st.st_mtime_ns, st.st_ctime_ns, st.st_ino)


PAPER_PROTOCOL = {"ratio_threshold": None, "do_mutual_check": False, "small_input": "none"}
"""The candidate settings of the pruners' papers (every 1-NN match), as opposed to the localization default."""


class MissingWeightsError(UserError, FileNotFoundError):
    """A pruner asked to run without weights; it never runs silently on random ones."""


def candidates(desc0: torch.Tensor, desc1: torch.Tensor, block: int = 1024):
    """1-NN of every keypoint of image 0 in image 1, with Lowe's ratio d1/d2 and the mutual-NN flag.

    The similarity is computed ``block`` rows at a time, so memory grows linearly with N0 (a full
    N0 × N1 matrix is 256 MiB at 8192 keypoints). Returns ``nn`` (B, N0) indices into image 1,
    ``ratio`` (B, N0), ``mutual`` (B, N0) bool.
    """
    b, n0, n1 = desc0.shape[0], desc0.shape[-1], desc1.shape[-1]
    k = 2 if n1 > 1 else 1
    nn = desc0.new_empty((b, n0), dtype=torch.long)
    ratio = desc0.new_zeros((b, n0), dtype=torch.float32)
    col_best = torch.full((b, n1), -float("inf"), device=desc0.device)
    col_arg = torch.zeros((b, n1), dtype=torch.long, device=desc0.device)
    for start in range(0, n0, block):
        sim = descriptor_similarity(desc0[..., start:start + block], desc1)
        top, idx = sim.topk(k, dim=-1)
        nn[:, start:start + block] = idx[..., 0]
        if k == 2:
            dist = torch.sqrt(torch.clamp(2 * (1 - top), min=0))
            ratio[:, start:start + block] = dist[..., 0] / dist[..., 1].clamp(min=1e-12)
        best, arg = sim.max(dim=1)
        better = best > col_best
        col_best = torch.where(better, best, col_best)
        col_arg = torch.where(better, arg + start, col_arg)
    mutual = torch.gather(col_arg, 1, nn) == torch.arange(n0, device=nn.device)[None]
    return nn, ratio, mutual


def given_candidates(ratio: torch.Tensor, mutual: torch.Tensor, conf: dict) -> torch.Tensor:
    """Which 1-NN candidates a pruner is given under ``conf``: its ratio pre-filter and mutual check."""
    keep = torch.ones_like(mutual)
    if conf["ratio_threshold"]:
        keep &= ratio <= conf["ratio_threshold"]
    if conf["do_mutual_check"]:
        keep &= mutual
    return keep


def normalized_coordinates(data: dict, i: str):
    """Calibrated keypoints of image ``i`` ('0' or '1') and which normalization was used."""
    kpts = data[f"keypoints{i}"].float()
    if f"K{i}" in data:
        return normalize_keypoints(kpts + 0.5, data[f"K{i}"].float().to(kpts.device)), "intrinsics"
    w, h = (float(v) for v in data[f"image_size{i}"][0])
    K = pseudo_intrinsics(w, h, device=kpts.device)
    return normalize_keypoints(kpts, K), "pseudo_intrinsics"


def ransac_filter(x0: np.ndarray, x1: np.ndarray, method: str, threshold: float) -> np.ndarray:
    """Inlier mask of an essential matrix fitted to calibrated points; all False when it cannot fit."""
    keep = np.zeros(len(x0), bool)
    if len(x0) < 5:
        return keep
    if method == "opencv":
        try:
            E, mask = cv2.findEssentialMat(x0, x1, np.eye(3), method=cv2.RANSAC, prob=0.999, threshold=threshold)
        except cv2.error:
            return keep
        return keep if E is None or mask is None else mask.ravel().astype(bool)
    import pycolmap
    cam = pycolmap.Camera(model="PINHOLE", width=2, height=2, params=[1.0, 1.0, 0.0, 0.0])
    opts = pycolmap.RANSACOptions()
    opts.max_error = threshold
    ret = pycolmap.estimate_essential_matrix(x0.astype(np.float64), x1.astype(np.float64), cam, cam, opts)
    return keep if ret is None else np.asarray(ret["inlier_mask"], bool)


class PrunerMatcher(BaseModel):
    """Common forward of the pruning matchers; subclasses define ``net_class``, ``load_net``, ``decide``."""

    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1", "image_size0", "image_size1"]
    weights_name = ""

    def _init(self, conf):
        if conf["small_input"] not in ("none", "nn"):
            raise ConfigError(f"{self.weights_name}.small_input must be 'none' or 'nn', got {conf['small_input']!r}")
        if conf["ransac"] not in (None, "opencv", "pycolmap"):
            raise ConfigError(f"{self.weights_name}.ransac must be null, 'opencv' or 'pycolmap', got {conf['ransac']!r}")
        self.net = self.build_net(conf)
        weights = conf["weights"]
        if weights == "random":
            return
        path = resolve_weights(self.weights_name, conf)
        if not path.exists():
            raise MissingWeightsError(
                f"{self.weights_name}: no weights at {path}; set '{self.weights_name}.weights' to a checkpoint "
                "(bundled, an official model_best.pth, or one from matchers.training.train) — or to 'random' "
                "to run untrained on purpose")
        self.net = self.load_net(path, conf).eval()
        self.weights_path = str(path)

    def build_net(self, conf):
        raise NotImplementedError

    def load_net(self, path: Path, conf):
        raise NotImplementedError

    def net_inputs(self, xs, ratio, mutual) -> dict:
        return {"xs": xs}

    def decide(self, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(inlier mask (B, N), confidence in [0, 1] (B, N)) from the network outputs."""
        raise NotImplementedError

    def _forward(self, data):
        d0, d1 = data["descriptors0"], data["descriptors1"]
        b, n0, n1 = d0.shape[0], d0.shape[-1], d1.shape[-1]
        device = d0.device
        matches0 = torch.full((b, n0), -1, dtype=torch.long, device=device)
        scores0 = torch.zeros((b, n0), device=device)
        result = {"matches0": matches0, "matching_scores0": scores0}
        if n0 == 0 or n1 == 0:
            return result
        nn, ratio, mutual = candidates(d0, d1)
        keep = given_candidates(ratio, mutual, self.conf)
        x0, norm = normalized_coordinates(data, "0")
        x1, _ = normalized_coordinates(data, "1")
        result["normalization"] = norm
        samples = []
        for k in range(b):
            idx = torch.nonzero(keep[k]).squeeze(1)
            j = nn[k, idx]
            if len(idx) >= self.net.min_points:
                samples.append((k, idx, j))
            elif len(idx) and self.conf["small_input"] == "nn":
                matches0[k, idx] = j
                scores0[k, idx] = 0.5
        groups: dict[int, list] = {}
        for sample in samples:
            groups.setdefault(len(sample[1]), []).append(sample)
        for group in groups.values():
            xs = torch.stack([torch.cat([x0[k, idx], x1[k, j]], dim=-1) for k, idx, j in group])[:, None]
            side_ratio = torch.stack([ratio[k, idx] for k, idx, _ in group])
            side_mutual = torch.stack([mutual[k, idx] for k, idx, _ in group])
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.conf["amp"]):
                out = self.net(**self.net_inputs(xs.float(), side_ratio, side_mutual))
            inliers, confidences = self.decide(out)
            for g, (k, idx, j) in enumerate(group):
                inlier, confidence = inliers[g], confidences[g].float()
                if self.conf["ransac"] and inlier.sum() >= 5:
                    sel = torch.nonzero(inlier).squeeze(1)
                    pts = xs[g, 0, sel].double().cpu().numpy()
                    ok = ransac_filter(pts[:, :2], pts[:, 2:], self.conf["ransac"], self.conf["ransac_threshold"])
                    inlier = torch.zeros_like(inlier)
                    inlier[sel[torch.from_numpy(ok).to(sel.device)]] = True
                matches0[k, idx[inlier]] = j[inlier]
                scores0[k, idx] = torch.where(inlier, confidence, torch.zeros_like(confidence))
        return result
