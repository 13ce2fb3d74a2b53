"""One image pair with its ground truth: what each matcher keeps, LeCoT stage by stage, and precision/recall
against the GT epipolar error; the helpers the notebooks call."""
from __future__ import annotations

import json
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure

from .figures import GT_INLIER_PX, read_image
from .tables import plot_table

if TYPE_CHECKING:
    from matchers.candidates import Candidates


@dataclass
class PairData:
    """Two images, their features (hloc convention) and, where known, intrinsics (COLMAP) and GT poses."""

    names: tuple[str, str]
    images: tuple[np.ndarray, np.ndarray]
    features: tuple[dict, dict]
    K: tuple[np.ndarray | None, np.ndarray | None]
    poses: tuple[object | None, object | None]

    @property
    def keypoints(self) -> tuple[np.ndarray, np.ndarray]:
        return (self.features[0]["keypoints"][0].numpy().astype(np.float64),
                self.features[1]["keypoints"][0].numpy().astype(np.float64))

    @property
    def has_gt(self) -> bool:
        return all(p is not None for p in self.poses) and all(k is not None for k in self.K)


def split_cameras(split) -> dict[str, tuple[np.ndarray, object | None]]:
    """``{image: (K, cam_from_world or None)}`` for the database (reference model) and the queries (GT)."""
    import pycolmap
    rec = pycolmap.Reconstruction(str(split.reference_model))
    out = {im.name: (rec.cameras[im.camera_id].calibration_matrix(), im.cam_from_world())
           for im in rec.images.values()}
    gt = {n.split("/")[-1]: p for n, p in (split.gt or {}).items()}
    for name, cam in split.queries:
        out[name] = (cam.calibration_matrix(), gt.get(name.split("/")[-1]))
    return out


def load_pair(split, name0: str, name1: str, features: Path) -> PairData:
    """A pair of a dataset split with features read from ``features`` (extract them first)."""
    from ..match import FeatureCache
    cams = split_cameras(split)
    cache = FeatureCache(features)
    try:
        feats = (cache(name0), cache(name1))
    finally:
        cache.close()
    return PairData(names=(name0, name1),
                    images=(read_image(split.image_dir / name0), read_image(split.image_dir / name1)),
                    features=feats, K=(cams.get(name0, (None,))[0], cams.get(name1, (None,))[0]),
                    poses=(cams.get(name0, (None, None))[1], cams.get(name1, (None, None))[1]))


def epipolar_error_px(kp0: np.ndarray, kp1: np.ndarray, K0: np.ndarray, K1: np.ndarray, pose0, pose1) -> np.ndarray:
    """Symmetric epipolar distance (px, the larger of the two point-to-line distances) under the GT poses.

    ``kp0``/``kp1`` are (M, 2) matched keypoints in hloc's convention, ``K`` in COLMAP's, poses cam_from_world;
    the same measure the triangulation stage thresholds (``max_epipolar_error``).
    """
    from matchers.nets.geometry import skew_np
    rel = pose1 * pose0.inverse()
    F = np.linalg.inv(K1).T @ skew_np(rel.translation) @ rel.rotation.matrix() @ np.linalg.inv(K0)
    x0 = np.concatenate([np.asarray(kp0, np.float64).reshape(-1, 2) + 0.5, np.ones((len(kp0), 1))], 1)
    x1 = np.concatenate([np.asarray(kp1, np.float64).reshape(-1, 2) + 0.5, np.ones((len(kp1), 1))], 1)
    l1 = x0 @ F.T
    l0 = x1 @ F
    num = np.abs(np.sum(x1 * l1, 1))
    d1 = num / np.maximum(np.linalg.norm(l1[:, :2], axis=1), 1e-12)
    d0 = num / np.maximum(np.linalg.norm(l0[:, :2], axis=1), 1e-12)
    return np.maximum(d0, d1)


def pair_inputs(pair: PairData) -> dict:
    from ..match import pair_inputs as build
    return build(pair.features[0], pair.features[1], pair.K[0], pair.K[1])


def candidates(pair: PairData) -> np.ndarray:
    """Every 1-NN match of the pair: (N0, 2) [index in image 0, index in image 1]."""
    return nn_candidates(pair)[0]


def nn_candidates(pair: PairData) -> tuple[np.ndarray, Candidates]:
    """Every 1-NN match (as ``candidates``) with its side information, as the matchers see them."""
    from matchers.candidates import nearest_neighbors
    found = nearest_neighbors(pair.features[0]["descriptors"], pair.features[1]["descriptors"])
    nn = found.matches0[0].numpy()
    return np.stack([np.arange(len(nn)), nn], 1), found


def given_mask(model, pair: PairData) -> np.ndarray:
    """Which 1-NN matches (rows of ``candidates``) a pruner ``model`` is given under its conf."""
    return model.given(nn_candidates(pair)[1])[0].numpy()


def matcher_conf(name: str, conf: Mapping | None = None) -> dict:
    """A matcher conf using the bundled weights of a pruner when present, else ``weights: random`` + a warning."""
    import matchers
    from matchers.pruner import BUNDLED, bundled_weights, candidate_kind
    conf = dict(conf or {})
    if name in BUNDLED and "weights" not in conf:
        kind = candidate_kind({**matchers.get(name).default_conf, **conf})
        path = bundled_weights(name, kind) if kind is not None else None
        if path is None or path.exists():
            conf["weights"] = "bundled"
        else:
            warnings.warn(f"{name}: no bundled weights at {path}; running UNTRAINED "
                          "(weights: random) — what it keeps below is meaningless", stacklevel=2)
            conf["weights"] = "random"
            if name == "lecot" and conf.get("prosac_order", "fitted") == "fitted":
                conf["prosac_order"] = "decision"
    return conf


def run_matcher(name: str, pair: PairData, conf: Mapping | None = None) -> dict:
    """Run a registered matcher on the pair.

    Returns ``matches`` (M, 2), ``scores`` (M,), ``scores0`` (N0,), ``kept`` (which 1-NN candidates it kept),
    ``weights`` ('bundled', 'random', a path or None), the registry ``name`` and the ``model``.
    """
    import matchers
    import torch
    model = matchers.get(name)(matcher_conf(name, conf)).eval()
    with torch.no_grad():
        pred = model(pair_inputs(pair))
    m0 = pred["matches0"][0].numpy()
    s0 = pred["matching_scores0"][0].numpy()
    idx = np.nonzero(m0 > -1)[0]
    cand = candidates(pair)
    return {"matches": np.stack([idx, m0[idx]], 1), "scores": s0[idx], "scores0": s0, "model": model,
            "kept": m0[cand[:, 0]] == cand[:, 1], "weights": model.conf.get("weights"), "name": name}


def lecot_stages(model, pair: PairData) -> dict:
    """LeCoT's survivors over the 1-NN matches: ``masks`` for its candidates (N), N/2, N/4 and the final inliers.

    Feeds the matcher's :meth:`~matchers.pruner.PrunerMatcher.prune` exactly what ``matchers.lecot`` does with the
    model's conf (its candidates, coordinates normalized with K when known), so the last mask equals the matcher's
    ``matches0``. ``residuals`` are over the candidates; a set below the net's minimum is passed on whole or
    dropped, as ``small_input`` says.
    """
    import torch
    from matchers.pruner import candidate_kind, normalized_coordinates
    data = pair_inputs(pair)
    cand, found = nn_candidates(pair)
    given = np.nonzero(model.given(found)[0].numpy())[0]
    n_all, n = len(cand), len(given)

    def over_all(local: np.ndarray) -> np.ndarray:
        m = np.zeros(n_all, bool)
        m[given[local]] = True
        return m
    kind = candidate_kind(model.conf)
    names = {"nn": "1-NN candidates", "ratio-mutual": "NN-ratio candidates"}
    label = (f"wide candidates (ratio ≤ {model.conf['ratio_threshold']:g})" if kind == "wide"
             else names.get(kind, "candidates")) + f": N = {n}"
    if n < model.net.min_points:
        final = over_all(np.arange(n)) if model.conf["small_input"] == "nn" else np.zeros(n_all, bool)
        return {"candidates": cand, "masks": [over_all(np.arange(n)), final], "residuals": np.zeros(n),
                "captions": [label, f"fewer than {model.net.min_points}: small_input {model.conf['small_input']!r}"]}
    x0, _ = normalized_coordinates(data, "0")
    x1, _ = normalized_coordinates(data, "1")
    sel = torch.from_numpy(cand[given])
    xs = torch.cat([x0[0, sel[:, 0]], x1[0, sel[:, 1]]], -1)[None, None]
    pruned = model.prune(xs, {k: v[:, given] for k, v in model.quantities(data, found).items()})
    masks = [over_all(idx[0].numpy()) for idx in pruned.outputs["indices"]]
    final = over_all(np.nonzero(pruned.inliers[0].numpy())[0])
    return {"candidates": cand, "masks": [over_all(np.arange(n)), *masks, final],
            "residuals": pruned.outputs["residuals"][0].float().numpy(),
            "captions": [label, f"after pruning block 1: N/2 = {int(masks[0].sum())}",
                         f"after pruning block 2: N/4 = {int(masks[1].sum())}",
                         f"kept by the {model.conf['decision']} rule on all N"
                         + (f", then {model.conf['ransac']}" if model.conf["ransac"] else "")
                         + (f", at least {model.conf['min_matches']}" if model.conf["min_matches"] else "")
                         + f": {int(final.sum())}"]}


def pair_precision_recall_table(rows: Sequence[tuple[str, np.ndarray, np.ndarray]], num_gt: int,
                                threshold_px: float = GT_INLIER_PX, *, title: str | None = None) -> Figure:
    """Per matcher (``(name, kept mask over candidates, GT-inlier mask)``): kept, precision, recall, as a table."""
    from matchers.training.metrics import precision_recall
    table = []
    for name, kept, gt in rows:
        p, r = precision_recall(kept, gt, th=None)
        table.append([name, str(int(np.sum(kept))), f"{100 * p:.1f}", f"{100 * r:.1f}"])
    return plot_table(["matcher", "kept matches", "precision (%)", "recall (%)"], table,
                      title=title or "What each matcher keeps, against the ground truth",
                      note=f"GT inlier: symmetric epipolar distance < {threshold_px:g} px under the GT poses "
                           f"({num_gt} of the 1-NN candidates); recall is relative to the 1-NN candidates")


def evaluate_pruners(data: Path, models: Sequence[str] = ("lecot-paper", "oanet-paper", "cne-paper"),
                     weights: Mapping[str, Path] | None = None, max_pairs: int | None = None,
                     baselines: bool = True, seed: int = 0,
                     checkpoints: Mapping[str, tuple[str, Path]] | None = None) -> tuple[list[tuple[str, dict]], int]:
    """``matchers.training.evaluate`` as data: ``([(method, summary)], number of pairs)``; missing weights skipped.

    ``models`` are pruner presets (by default the papers' protocol, every 1-NN match, which any dump holds), with
    their bundled weights unless ``weights`` names a file; ``checkpoints`` adds rows ``{label: (preset, checkpoint
    path)}``, e.g. a training run's model_best.pth.
    """
    import cv2
    from matchers.base import UserError
    from matchers.presets import PRESETS
    from matchers.protocol import RATIO_THRESHOLD
    from matchers.training import evaluate as tev, metrics
    from matchers.training.data import read_pairs
    pairs = read_pairs(data)[:max_pairs] if max_pairs else read_pairs(data)
    results = []

    def row(label: str, preset: str, path: Path | None) -> None:
        network = PRESETS[preset]["name"]
        cv2.setRNGSeed(seed)  # RANSAC reads no PROSAC order: LeCoT ranks by its decision, for any weights file
        matcher = tev.pruner(preset, path, sets={"prosac_order": "decision"} if network == "lecot" else None)
        rows = tev.evaluate_model(matcher, network, pairs, candidates=tev.preset_kind(preset))
        results.append((label, metrics.summarize(rows)))

    for preset in models:
        path = (weights or {}).get(preset)
        if path is not None and not Path(path).exists():
            warnings.warn(f"{preset}: no weights at {path}; left out of the table", stacklevel=2)
            continue
        try:
            row(preset, preset, path)
        except UserError as err:
            warnings.warn(f"{preset}: {err}; left out of the table", stacklevel=2)
    for label, (preset, path) in (checkpoints or {}).items():
        row(label, preset, path)
    if baselines:
        cv2.setRNGSeed(seed)
        results.append(("NN + RANSAC", metrics.summarize(tev.evaluate_baseline(pairs))))
        cv2.setRNGSeed(seed)
        results.append((f"NN-ratio({RATIO_THRESHOLD:g}) + RANSAC",
                        metrics.summarize(tev.evaluate_baseline(pairs, RATIO_THRESHOLD))))
    return results, len(pairs)


def default_pair(root: Path) -> tuple[str, str]:
    """The first day query of a synthetic scene and the database image it was placed next to (scene.json)."""
    info = json.loads((Path(root) / "scene.json").read_text())
    query = sorted(info["query_overlap"])[0]
    return query, info["query_overlap"][query]["anchor"]


def localize_args(matcher: str, data_dir: Path, outputs: Path, extra: Sequence[str] = ()) -> list[str]:
    """CLI arguments to localize the synthetic scene with preset ``matcher`` (pruners untrained, with a warning,
    when their bundled weights are missing)."""
    import matchers
    argv = ["--dataset", "synthetic", "--data-dir", str(data_dir), "--outputs", str(outputs), "--matcher", matcher]
    keys = matchers.section(matcher)
    conf = matcher_conf(keys.pop("name"), keys)
    if conf.get("weights") == "random":
        argv += ["--set", "matcher.weights=random"]
        if "prosac_order" in conf:
            argv += ["--set", f"matcher.prosac_order={conf['prosac_order']}"]
    return argv + list(extra)
