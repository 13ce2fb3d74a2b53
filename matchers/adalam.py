"""AdaLAM (Cavalli et al., ECCV 2020): handcrafted outlier filtering of the 1-NN matches by local affine models.

Kornia's ``AdalamFilter`` runs on every 1-NN match of image 0 in image 1 (no ratio-test pre-filter: the ratio
ranks the matches and picks the seeds, those under 0.8 that are mutual nearest neighbours). Around each seed it
collects the matches whose orientation change and scale change agree with the seed's and keeps those a local
affine RANSAC accepts. It needs no weights and no global model of the scene. Its sampling is deterministic (the
first couples of the matches sorted by ratio), so the same features give the same matches on every run.
"""
from __future__ import annotations

import torch
from kornia.feature.adalam import AdalamFilter, get_adalam_default_config

from .base import BaseModel, ConfigError, UserError
from .candidates import nearest_neighbors


class MissingGeometryError(UserError, KeyError):
    """A features file without the keypoints' scales or orientations that AdaLAM's checks read."""

    def __str__(self) -> str:
        return str(self.args[0])


GEOMETRY_INPUTS = {"scale_rate_threshold": ("scales0", "scales1"),
                   "orientation_difference_threshold": ("oris0", "oris1")}
"""The inputs each of AdaLAM's checks reads; a check set to null needs none."""


KORNIA_KEYS = ("area_ratio", "search_expansion", "ransac_iters", "min_inliers", "min_confidence",
               "orientation_difference_threshold", "scale_rate_threshold", "detected_scale_rate_threshold", "refit",
               "force_seed_mnn")
"""The matcher's keys that are kornia's AdaLAM config keys (all but ``no_seed_fallback``)."""

FALLBACK_RATIO_SQ = 0.95
"""Kornia keeps the matches with a squared ratio up to this when no seed survives."""


def kornia_config(conf: dict, device: torch.device) -> dict:
    """Kornia's AdaLAM config: its defaults, the kornia keys of ``conf`` and ``device``."""
    return {**get_adalam_default_config(), **{k: conf[k] for k in KORNIA_KEYS}, "device": device}


def _is_fallback(idx: torch.Tensor, inverse: torch.Tensor, ratio_sq: torch.Tensor) -> bool:
    """Whether kornia returned its no-seed answer: every match with ``ratio_sq`` <= 0.95, in index order, scored by
    its own ``ratio_sq`` (a local RANSAC's inverse confidence never equals all of them)."""
    fallback = torch.nonzero(ratio_sq <= FALLBACK_RATIO_SQ).squeeze(1)
    return (len(idx) == len(fallback) and torch.equal(idx[:, 0], fallback)
            and torch.equal(inverse.reshape(-1), ratio_sq[fallback]))


def filter_matches(config: dict, kpts0: torch.Tensor, kpts1: torch.Tensor, nn: torch.Tensor, ratio_sq: torch.Tensor,
                   mutual: torch.Tensor | None, size0, size1, oris0=None, oris1=None, scales0=None,
                   scales1=None, no_seed_fallback: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The matches (M, 2) AdaLAM keeps among the 1-NN matches ``nn`` (N0,) of ``kpts0`` (N0, 2) in ``kpts1``
    (N1, 2), in pixels, and their confidence in (0, 1] (M,), larger = better.

    ``ratio_sq`` (N0,) is Lowe's ratio of squared distances, kornia's score (seeds below 0.8²); ``mutual`` the
    mutual-NN flags, which restrict the seeds (None: any match may seed). ``size0``/``size1`` are image sizes, read
    only through their area. Orientations are in degrees and scales in any unit common to both images: only the
    change of each between the images is read, so OpenCV's angle (the negated kornia one) and keypoint size work
    as they are. The confidence is 1 - kornia's inverse RANSAC confidence. If no seed survives (no neighbourhood
    with ``min_inliers`` matches), kornia keeps the matches with ``ratio_sq`` <= 0.95 (confidence 1 - ``ratio_sq``);
    without ``no_seed_fallback`` there are then no matches.
    """
    ratio_sq = ratio_sq.float()
    idx, inverse = AdalamFilter(config).filter_matches(
        kpts0.float(), kpts1.float(), nn, ratio_sq, mutual if config["force_seed_mnn"] else None,
        tuple(float(s) for s in size0), tuple(float(s) for s in size1), oris0, oris1, scales0, scales1,
        return_dist=True)
    if not no_seed_fallback and _is_fallback(idx, inverse, ratio_sq):
        return idx[:0], inverse.new_zeros(0)
    return idx, 1 - inverse.reshape(-1)


class AdaLAM(BaseModel):
    """AdaLAM on the 1-NN matches, with the keypoints' stored scales and orientations (``scales``, ``oris`` of
    features.h5); ``matching_scores0`` is the confidence of :func:`filter_matches`.

    The keys are kornia's (``kornia.feature.adalam.core.AdalamConfig``), defaults kornia's:
    ``area_ratio`` 100 (image area / seed circle area: more seeds, smaller neighbourhoods),
    ``search_expansion`` 4 (neighbourhood radius / seed radius), ``ransac_iters`` 128 (couples per local RANSAC),
    ``min_inliers`` 6, ``min_confidence`` 200 (inlier density a local model needs),
    ``orientation_difference_threshold`` 30 (degrees; null or >= 180 turns the check off),
    ``scale_rate_threshold`` 1.5 (null or >= 10 turns it off), ``detected_scale_rate_threshold`` 5 (largest scale
    change of a local affinity), ``refit`` true, ``force_seed_mnn`` true (only mutual NN seed). It runs on the
    device of its inputs.

    ``no_seed_fallback`` (false) is this matcher's: true keeps kornia's (and the reference code's) answer for a
    pair where no seed survives, every match with a ratio below sqrt(0.95). Localization matches many pairs that
    do not overlap, where that answer is about a thousand wrong matches: on the embedded scene it took the night
    queries from 70 / 80 / 80 to 40 / 40 / 40 (docs/usage.md).
    """

    default_conf = {"area_ratio": 100, "search_expansion": 4, "ransac_iters": 128, "min_inliers": 6,
                    "min_confidence": 200, "orientation_difference_threshold": 30, "scale_rate_threshold": 1.5,
                    "detected_scale_rate_threshold": 5, "refit": True, "force_seed_mnn": True,
                    "no_seed_fallback": False}
    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1", "image_size0", "image_size1"]

    def _init(self, conf):
        for key, value in conf.items():
            if key in ("refit", "force_seed_mnn", "no_seed_fallback"):
                if not isinstance(value, bool):
                    raise ConfigError(f"adalam.{key} must be true or false, got {value!r}")
            elif value is None and key in GEOMETRY_INPUTS:
                continue
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not value > 0:
                raise ConfigError(f"adalam.{key} must be a number > 0{' or null' * (key in GEOMETRY_INPUTS)}, "
                                  f"got {value!r}")
        if conf["ransac_iters"] != int(conf["ransac_iters"]):
            raise ConfigError(f"adalam.ransac_iters must be an integer, got {conf['ransac_iters']!r}")
        self.geometry_inputs = [k for key, keys in GEOMETRY_INPUTS.items() if conf[key] is not None for k in keys]
        self.required_inputs += self.geometry_inputs

    def forward(self, data: dict) -> dict:
        missing = [k for k in self.geometry_inputs if k not in data]
        if missing:
            check = next(c for c, keys in GEOMETRY_INPUTS.items() if missing[0] in keys)
            raise MissingGeometryError(
                f"AdaLAM needs the keypoints' '{missing[0][:-1]}' ('{missing[0]}' missing from the matcher input): "
                f"the features file has none, as from an extractor other than loc_pipeline.extract; extract the "
                f"features with it, or set matcher.{check}: null to run without that check")
        return super().forward(data)

    def _forward(self, data):
        d0, d1 = data["descriptors0"], data["descriptors1"]
        b, n0, n1 = d0.shape[0], d0.shape[-1], d1.shape[-1]
        matches0 = torch.full((b, n0), -1, dtype=torch.long, device=d0.device)
        scores0 = torch.zeros((b, n0), device=d0.device)
        if n0 < 2 or n1 < 2:
            return {"matches0": matches0, "matching_scores0": scores0}
        cands = nearest_neighbors(d0, d1)
        sq = cands.sq_dist0.clamp(min=0)
        ratio_sq = sq[..., 0] / sq[..., 1].clamp(min=1e-3)
        config = kornia_config(self.conf, d0.device)
        geometry = {k: data[k].float() if k in self.geometry_inputs else None
                    for k in ("oris0", "oris1", "scales0", "scales1")}
        for k in range(b):
            idx, confidence = filter_matches(
                config, data["keypoints0"][k], data["keypoints1"][k], cands.matches0[k], ratio_sq[k],
                cands.mutual[k], data["image_size0"][k], data["image_size1"][k],
                *(None if v is None else v[k] for v in geometry.values()), self.conf["no_seed_fallback"])
            matches0[k, idx[:, 0]] = idx[:, 1]
            scores0[k, idx[:, 0]] = confidence.to(scores0.dtype)
        return {"matches0": matches0, "matching_scores0": scores0}
