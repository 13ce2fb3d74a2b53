"""AdaLAM on the stored 1-NN matches of an OANet-format dump, scored as ``matchers.training.evaluate`` scores a
baseline, beside NN-ratio(0.8, mutual) + RANSAC in the same run.

``python -m experiments.adalam_eval --data hard20.h5`` prints the evaluator's markdown table. A dump holds
calibrated coordinates and side cues, no descriptors, so :func:`adalam_mask` rebuilds what AdaLAM reads: pixel
coordinates ``x·f + c − 0.5`` (the dump's ``xs = (keypoint + 0.5 − c) / f``), image sizes ``2·c``, Lowe's ratio
squared (``ratios``²), the mutual flags, and scales and orientations relative to image 0 (1 and 0 there,
``exp(logscales)`` and ``doris`` in image 1), which is all AdaLAM's checks read of them. It needs a format-3 dump.
``--estimator prosac`` fits the poses with PROSAC, AdaLAM's matches in the order of their confidence and
NN-ratio's in the order of their ratio, as ``evaluate --estimator prosac`` orders them.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import torch
import yaml

from matchers.adalam import AdaLAM, filter_matches, kornia_config
from matchers.base import ConfigError
from matchers.candidates import stored_candidate_mask
from matchers.protocol import RATIO_THRESHOLD

from matchers.training import metrics
from matchers.training.data import read_pairs
from matchers.training.evaluate import (ESTIMATOR_LABELS, NN_RATIO_MUTUAL, baseline_label, evaluate_baseline,
                                        markdown_table, pose_draws)

GEOMETRY_GROUPS = {"scale_rate_threshold": "logscales", "orientation_difference_threshold": "doris"}
"""The dump group each of AdaLAM's checks reads."""


def pixel_points(xs: np.ndarray, f: np.ndarray, cx: np.ndarray, cy: np.ndarray) -> np.ndarray:
    """Pixel coordinates (hloc's convention, features.h5's) of calibrated points (N, 2) of one image."""
    return xs * np.asarray(f, np.float64).reshape(2) + np.array([float(cx[0]), float(cy[0])]) - 0.5


def adalam_mask(pair: dict, conf: dict) -> np.ndarray:
    """Which of a dump pair's 1-NN matches AdaLAM keeps, (N,) bool, with the matcher conf ``conf``."""
    return adalam_confidence(pair, conf) > 0


def adalam_confidence(pair: dict, conf: dict) -> np.ndarray:
    """AdaLAM's confidence in (0, 1] of each of a dump pair's 1-NN matches it keeps, 0 where it drops one, (N,)."""
    xs = pair["xs"].reshape(-1, 4).astype(np.float64)
    n = len(xs)
    confidence = np.zeros(n, np.float64)
    if n < 2:
        return confidence
    for key, group in GEOMETRY_GROUPS.items():
        if conf[key] is not None and group not in pair:
            raise ConfigError(f"this dump has no '{group}', which AdaLAM's {key} reads: re-dump it with "
                              f"python -m loc_pipeline.dump (format 3), or set {key}=null")
    k0 = pixel_points(xs[:, :2], pair["f1s"], pair["cx1s"], pair["cy1s"])
    k1 = pixel_points(xs[:, 2:], pair["f2s"], pair["cx2s"], pair["cy2s"])
    size0 = (2 * float(pair["cx1s"][0]), 2 * float(pair["cy1s"][0]))
    size1 = (2 * float(pair["cx2s"][0]), 2 * float(pair["cy2s"][0]))
    oris = ((torch.zeros(n), torch.from_numpy(pair["doris"].reshape(n)))
            if conf["orientation_difference_threshold"] is not None else (None, None))
    scales = ((torch.ones(n), torch.exp(torch.from_numpy(pair["logscales"].reshape(n))))
              if conf["scale_rate_threshold"] is not None else (None, None))
    ratio = torch.from_numpy(pair["ratios"].reshape(n).astype(np.float32))
    idx, conf_kept = filter_matches(kornia_config(conf, torch.device("cpu")), torch.from_numpy(k0),
                                    torch.from_numpy(k1), torch.arange(n), ratio.square(),
                                    torch.from_numpy(pair["mutuals"].reshape(n) > 0.5), size0, size1, *oris, *scales,
                                    conf["no_seed_fallback"])
    confidence[idx[:, 0].numpy()] = conf_kept.double().clamp_min(np.finfo(np.float64).tiny).numpy()
    return confidence


def evaluate_adalam(pairs: list[dict], conf: dict, estimator: str = "ransac", draws: int = 1) -> list[dict]:
    """AdaLAM + ``estimator`` rows (prec, rec, err_q/err_t under the keys ``*_ransac``, ``ransac_draws`` for
    ``draws`` > 1), as ``evaluate.evaluate_baseline`` makes them, and the number of matches AdaLAM ``kept``;
    ``prosac`` samples the kept matches in the order of AdaLAM's confidence."""
    rows = []
    for p in pairs:
        xs, ys = p["xs"].reshape(-1, 4), p["ys"].reshape(-1)
        confidence = adalam_confidence(p, conf)
        mask = confidence > 0
        prec, rec = metrics.precision_recall(mask, ys)
        eq, et = metrics.eval_decompose(xs[:, :2], xs[:, 2:], p["Rs"].reshape(3, 3), p["ts"].reshape(3), mask=mask,
                                        method=estimator, confidence=confidence)
        row = {"prec": prec, "rec": rec, "err_q_ransac": eq, "err_t_ransac": et, "kept": int(mask.sum())}
        if draws > 1:
            row["ransac_draws"] = pose_draws(xs, p["Rs"].reshape(3, 3), p["ts"].reshape(3), mask, draws, estimator,
                                             confidence)
        rows.append(row)
    return rows


def parse_conf(assignments: list[str]) -> dict:
    """The AdaLAM matcher conf from ``KEY=VALUE`` strings (YAML values), checked as the matcher checks it."""
    conf = {}
    for text in assignments:
        key, sep, value = text.partition("=")
        if not sep:
            raise ConfigError(f"--set expects KEY=VALUE, got {text!r}")
        conf[key.strip()] = yaml.safe_load(value)
    return AdaLAM(conf).conf


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--data", type=Path, required=True, help="an OANet-format dump (format 3)")
    p.add_argument("--max-pairs", type=int, default=None)
    p.add_argument("--seed", type=int, default=0,
                   help="cv2.setRNGSeed before each method (OpenCV 5.1's estimators do not draw from it: "
                        "matchers.estimators)")
    p.add_argument("--estimator", choices=tuple(ESTIMATOR_LABELS), default="ransac",
                   help="the pose estimator of both rows (matchers.estimators); prosac orders AdaLAM's matches by "
                        "its confidence and NN-ratio's by the ratio")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="KEY=VALUE",
                   help="an AdaLAM conf key (matchers.adalam), e.g. --set min_inliers=8 (repeatable)")
    a = p.parse_args(argv)
    try:
        conf = parse_conf(a.sets)
    except ConfigError as err:
        p.error(str(err))
    pairs = read_pairs(a.data)
    pairs = pairs[:a.max_pairs] if a.max_pairs else pairs
    results, rows = [], {}
    adalam = baseline_label("AdaLAM", a.estimator)
    for name, run in ((adalam, lambda: evaluate_adalam(pairs, conf, a.estimator)),
                      (baseline_label(NN_RATIO_MUTUAL, a.estimator),
                       lambda: evaluate_baseline(pairs, ratio=RATIO_THRESHOLD, mutual=True, estimator=a.estimator))):
        cv2.setRNGSeed(a.seed)
        t0 = time.time()
        rows[name] = run()
        results.append((name, metrics.summarize(rows[name])))
        print(f"{name}: {time.time() - t0:.1f} s", file=sys.stderr)
    print(markdown_table(results, len(pairs), a.estimator))
    print(kept_line(pairs, rows[adalam]))
    return 0


def kept_line(pairs: list[dict], adalam_rows: list[dict]) -> str:
    """Mean matches per pair: the 1-NN set, what AdaLAM keeps, what NN-ratio(0.8, mutual) keeps."""
    nn = np.mean([p["xs"].reshape(-1, 4).shape[0] for p in pairs])
    adalam = np.mean([r["kept"] for r in adalam_rows])
    ratio = np.mean([stored_candidate_mask(p["ratios"], p["mutuals"], p.get("ratios1"), RATIO_THRESHOLD, True).sum()
                     for p in pairs])
    return (f"matches per pair: {nn:.1f} 1-NN, AdaLAM keeps {adalam:.1f}, {NN_RATIO_MUTUAL} {ratio:.1f}")


if __name__ == "__main__":
    raise SystemExit(main())
