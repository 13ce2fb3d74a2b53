"""What the learned pruners (LeCoT, OANet, CNe) share behind hloc's matcher contract.

Nearest-neighbour candidates → coordinates normalized with the intrinsics ``K0``/``K1`` when given (COLMAP
pixel convention, as pycolmap's ``calibration_matrix()``), else with pseudo-intrinsics from the image size →
network → inlier decision → optional RANSAC post-step (``ransac``: ``opencv``, ``pycolmap``,
``prosac`` or ``magsac``, :mod:`matchers.estimators`). ``matches0`` are the kept candidates;
``matching_scores0`` a confidence in [0, 1].

The candidates are hloc's ``nearest_neighbor`` rule under the conf's ``ratio_threshold`` and
``do_mutual_check`` (:func:`matchers.candidates.candidate_mask`). The default (:data:`PRUNER_CONF`, each pruner's
``default_conf``, the ``lecot``/``oanet``/``cne`` presets) gives the network every 1-NN match up to ratio 0.95
without the mutual check, the wide candidates, and runs PROSAC after it. With fewer candidates than the network
accepts (``net.min_points``), ``small_input`` decides: ``"nn"`` returns them unpruned, ``"none"`` returns no
matches.

Weights (:func:`resolve_weights`): ``weights: bundled`` loads the file of :data:`BUNDLED` for the conf's kind of
candidates: ``<network>.pth`` for the wide candidates, ``<network>_ratio.pth`` for NN-ratio's matches,
``<network>_1nn.pth`` for every 1-NN match; any other candidate rule has no bundled file and is refused. A weights
file records the candidates and side cues it is for (``meta.candidates``, ``meta.side``), and a conf that
contradicts them is refused with the name of the preset that fits the file.
"""
from __future__ import annotations

import functools
import hashlib
from dataclasses import dataclass
from pathlib import Path

import torch

from .base import BaseModel, ConfigError, UserError
from .candidates import Candidates, candidate_mask, nearest_neighbors
from .cascade import cap_candidates, inlier_counts, nn_ratio_matches
from .estimators import ransac_filter
from .nets.geometry import normalize_keypoints, pseudo_intrinsics
from .nets._checkpoint import read_meta
from .presets import CANDIDATE_KINDS, PRESETS
from .protocol import RANSAC_THRESHOLD, WIDE_RATIO_THRESHOLD
from .side import candidate_quantities, check_side, needs_geometry, num_channels, side_channels
from .weights_download import official_weights

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"

POST_STEPS = ("opencv", "pycolmap", "prosac", "magsac")
"""The estimators of the optional post-step (``ransac``, :mod:`matchers.estimators`): ``opencv`` is OpenCV's RANSAC;
``prosac`` samples the kept matches in the matcher's order (:attr:`Pruned.order`)."""

PRUNER_CONF = {
    "weights": "bundled",
    "ratio_threshold": WIDE_RATIO_THRESHOLD,
    "do_mutual_check": False,
    "small_input": "nn",
    "ransac": "prosac",
    "ransac_threshold": RANSAC_THRESHOLD,
    "min_matches": 0,
    "amp": False,
    "side": None,
    "cascade_inliers": None,
    "max_candidates": None,
}
"""The keys every pruner's ``default_conf`` starts from: the wide candidates, then PROSAC in the network's order.
``side``: the side cues fed to the network (``matchers.side``), e.g. ``[ratio, mutual]``; null takes those the
weights file records (``meta.side``), none for a file that records none. ``min_matches``: a pair that keeps fewer
matches (after the post-step) keeps none, as COLMAP's two-view verification drops a pair under its
``min_num_inliers`` (15); 0 by default, since that floor left queries without a pose (``docs/results.md``).
``cascade_inliers``: T, or null for no cascade: a pair where the post-step's estimator (OpenCV's RANSAC without a
post-step) finds at least T inliers among NN-ratio's matches keeps exactly NN-ratio's matches, and only the other
pairs reach the network (:mod:`matchers.cascade`). ``max_candidates``: K, or null: the network is given at most the K
candidates of a pair with the lowest ratios."""

BUNDLED = {
    "lecot": {"wide": "lecot.pth", "ratio-mutual": "lecot_ratio.pth", "nn": "lecot_ratio.pth"},
    "oanet": {"wide": "oanet.pth", "ratio-mutual": "oanet_ratio.pth", "nn": "oanet_1nn.pth"},
    "cne": {"wide": "cne.pth", "ratio-mutual": "cne_ratio.pth", "nn": "cne_1nn.pth"},
}
"""``weights: bundled``: the file of ``matchers/weights/`` for the network and the conf's kind of candidates
(:func:`candidate_kind`). ``<network>.pth`` is for the wide candidates (the ``lecot``, ``oanet``, ``cne`` presets),
``<network>_ratio.pth`` for NN-ratio's matches (``*-ratio``), ``<network>_1nn.pth`` for every 1-NN match
(``*-paper``); LeCoT's ``_ratio`` file was chosen for both of the last two. Each file's ``meta.candidates`` says which
kinds it is for."""

def candidate_kind(conf: dict) -> str | None:
    """The kind of candidates (a key of :data:`matchers.presets.CANDIDATE_KINDS`: ``wide``, ``ratio-mutual``,
    ``nn``) whose rule the conf's ``ratio_threshold`` and ``do_mutual_check`` are; None for any other rule."""
    rule = {k: conf.get(k, PRUNER_CONF[k]) for k in ("ratio_threshold", "do_mutual_check")}
    return next((kind for kind, kind_rule in CANDIDATE_KINDS.items() if kind_rule == rule), None)


def bundled_weights(name: str, candidates: str = "wide") -> Path:
    """Path of the bundled weights of network ``name`` for the kind of ``candidates`` (:data:`BUNDLED`)."""
    return WEIGHTS_DIR / BUNDLED[name][candidates]


def fitting_preset(name: str, kind: str) -> str:
    """The preset of network ``name`` whose candidates are of ``kind`` (every network has one of each kind)."""
    found = [p for p, section in PRESETS.items()
             if section["name"] == name and candidate_kind({**PRUNER_CONF, **section}) == kind]
    if not found:
        raise ValueError(f"no preset of {name} has the {kind} candidates")
    return found[0]


def _rule_text(rule: dict) -> str:
    """``ratio_threshold R, do_mutual_check B`` of a conf or a candidate rule."""
    ratio, mutual = rule["ratio_threshold"], rule["do_mutual_check"]
    return (f"ratio_threshold {ratio if ratio is not None else 'null'}, "
            f"do_mutual_check {'true' if mutual else 'false'}")


class CandidatesMismatchError(UserError, ValueError):
    """A conf whose candidate rule is not the one its weights were trained for, or has no bundled weights."""


def no_bundled_weights(name: str, conf: dict) -> CandidatesMismatchError:
    """The error for ``weights: bundled`` with a candidate rule none of the bundled files was trained on."""
    fits = ", ".join(f"{fitting_preset(name, k)} ({_rule_text(rule)})" for k, rule in CANDIDATE_KINDS.items())
    return CandidatesMismatchError(
        f"{name}: no bundled weights were trained on the candidates {_rule_text(conf)}; the bundled files fit the "
        f"presets {fits}: use one of them, or set {name}.weights to a file trained on these candidates")


def recorded_kinds(path: Path | None) -> list[str]:
    """The kinds of candidates weights file ``path`` records that it is for (``meta.candidates``, one kind or a
    list); empty for a file that records none (a checkpoint of another tool). A kind this version does not know is
    an error, not a file to take unchecked."""
    recorded = read_meta(path).get("candidates") if path is not None and path.exists() else None
    kinds = [recorded] if isinstance(recorded, str) else list(recorded or [])
    unknown = [k for k in kinds if k not in CANDIDATE_KINDS]
    if unknown:
        raise CandidatesMismatchError(f"{path}: meta.candidates names {', '.join(map(repr, unknown))}, not one of "
                                      f"{', '.join(CANDIDATE_KINDS)}")
    return kinds


def check_weights_candidates(name: str, conf: dict, path: Path | None) -> None:
    """Refuse a conf whose candidate rule is none of those its weights are for: what weights file ``path`` records
    (:func:`recorded_kinds`), or for an official name what the authors trained on (:data:`OFFICIAL_KINDS`); the
    message names the preset that fits. A file that records none is taken as it is."""
    kinds = OFFICIAL_KINDS.get(name, {}).get(conf["weights"]) or recorded_kinds(path)
    if kinds and candidate_kind(conf) not in kinds:
        preset = fitting_preset(name, kinds[0])
        raise CandidatesMismatchError(
            f"{name}: {path} was trained on the {kinds[0]} candidates ({_rule_text(CANDIDATE_KINDS[kinds[0]])}), the "
            f"conf gives {_rule_text(conf)}: use --matcher {preset} (matcher name '{preset}' in a config file), or "
            "weights trained on these candidates")


OFFICIAL_WEIGHTS = {
    "lecot": {"official": "lecot/yfcc"},
    "cne": {n: n for n in ("ngransac-r0.80", "ngransac-r1.00", "ngransac-rs-r0.80", "ngransac-rs-r1.00")},
}
"""The ``weights`` names of each network that load the authors' released files
(:data:`matchers.weights_download.OFFICIAL`), downloaded into the user cache on first use and verified."""

OFFICIAL_KINDS = {"lecot": {"official": ["nn"]}}
"""The candidates an official file was trained on, where they are one of the kinds: LeCoT's YFCC model saw every 1-NN
match (the ``lecot-paper`` preset). NG-RANSAC's networks saw 1-NN matches under their own ratio cut."""


def resolve_weights(name: str, conf: dict) -> Path | None:
    """The weights file a pruner conf loads: ``bundled`` resolved by its candidates, an official name
    (``OFFICIAL_WEIGHTS``) as its verified cached file (downloaded on first use), else the path; None for
    ``random``."""
    conf = {**PRUNER_CONF, **conf}
    weights = conf["weights"]
    if weights == "random":
        return None
    if weights == "bundled":
        kind = candidate_kind(conf)
        if kind is None:
            raise no_bundled_weights(name, conf)
        return bundled_weights(name, kind)
    official = OFFICIAL_WEIGHTS.get(name, {})
    if isinstance(weights, str) and weights in official:
        return official_weights(official[weights])
    others = {n for table in OFFICIAL_WEIGHTS.values() for n in table}
    if isinstance(weights, str) and weights in others and not Path(weights).exists():
        raise MissingWeightsError(f"{name}: {weights!r} names official weights of another network; {name} takes "
                                  f"{', '.join(official) or 'no official name'} (or bundled, random, a file)")
    return Path(weights)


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


LOGIT_CUT_KEYS = {"lecot": "logit_threshold", "oanet": "inlier_threshold", "cne": "inlier_threshold"}
"""The conf key of each network's cut on its logit."""


class SideMismatchError(UserError, ValueError):
    """A weights file has another number of side-information channels than the conf's ``side`` cues need."""


def checked_sides(net: torch.nn.Module, side_channels: int, path) -> torch.nn.Module:
    """``net`` as loaded from ``path`` if its side channels are those the conf's cues need, else a clear error naming
    the cues the file records and the preset that fits it."""
    if net.side_channels != side_channels:
        meta = read_meta(path)
        recorded = f" (it records side {list(meta['side'])})" if meta.get("side") else ""
        kinds = recorded_kinds(path)
        preset = (f", or use the preset that fits it: --matcher {fitting_preset(meta['model'], kinds[0])}"
                  if meta.get("model") in BUNDLED and kinds else "")
        raise SideMismatchError(f"{path} has {net.side_channels} side-information channels{recorded}, the conf's side "
                                f"cues need {side_channels}: set 'side' to the cues the weights were trained with, or "
                                f"to null to take the file's{preset}")
    return net


class MissingWeightsError(UserError, FileNotFoundError):
    """A pruner asked to run without weights; it never runs silently on random ones."""


def normalized_coordinates(data: dict, i: str):
    """Calibrated keypoints of image ``i`` ('0' or '1') and which normalization was used."""
    kpts = data[f"keypoints{i}"].float()
    if f"K{i}" in data:
        return normalize_keypoints(kpts + 0.5, data[f"K{i}"].float().to(kpts.device)), "intrinsics"
    w, h = (float(v) for v in data[f"image_size{i}"][0])
    K = pseudo_intrinsics(w, h, device=kpts.device)
    return normalize_keypoints(kpts, K), "pseudo_intrinsics"


@dataclass
class Pruned:
    """A pruner's decision on B sets of N correspondences (:meth:`PrunerMatcher.prune`); every field is (B, N)."""

    inliers: torch.Tensor
    """bool: kept, after the optional RANSAC post-step."""
    confidence: torch.Tensor
    """float32 in [0, 1]: the decision's confidence in each correspondence (0.5 at its threshold)."""
    score: torch.Tensor
    """float32: the network's own inlier score, larger = more likely an inlier (OANet's protocol ranks the
    correspondences by it to recover the pose from ê without RANSAC)."""
    order: torch.Tensor
    """float32: a priority of each correspondence, larger first, by which a PROSAC post-step (or the evaluator's
    PROSAC) samples the kept ones; given for every candidate whatever the post-step. The confidence unless the
    matcher ranks otherwise (:meth:`PrunerMatcher.order`)."""
    outputs: dict
    """The network's outputs (``essential`` ê (B, 3, 3), ``logits``, LeCoT's ``residuals`` and ``indices``)."""


class PrunerMatcher(BaseModel):
    """Common forward of the pruning matchers; subclasses define ``build_net``, ``load_net``, ``decide``, ``score``.

    :meth:`prune` is the one decision: ``_forward``, the evaluator, viz and the benchmarks all call it."""

    required_inputs = ["keypoints0", "keypoints1", "descriptors0", "descriptors1", "image_size0", "image_size1"]
    weights_name = ""

    def _init(self, conf):
        if conf["small_input"] not in ("none", "nn"):
            raise ConfigError(f"{self.weights_name}.small_input must be 'none' or 'nn', got {conf['small_input']!r}")
        if conf["ransac"] not in (None,) + POST_STEPS:
            raise ConfigError(f"{self.weights_name}.ransac must be null, 'opencv', 'pycolmap', 'prosac' or 'magsac', "
                              f"got {conf['ransac']!r}")
        floor = conf["min_matches"]
        if isinstance(floor, bool) or not isinstance(floor, int) or floor < 0:
            raise ConfigError(f"{self.weights_name}.min_matches must be a whole number >= 0, got {floor!r}")
        for key in ("cascade_inliers", "max_candidates"):
            value = conf[key]
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ConfigError(f"{self.weights_name}.{key} must be null or a whole number >= 1, got {value!r}")
        path = resolve_weights(self.weights_name, conf)
        if path is not None and not path.exists():
            raise MissingWeightsError(
                f"{self.weights_name}: no weights at {path}; set '{self.weights_name}.weights' to a checkpoint "
                "(bundled, an official model_best.pth, or one from matchers.training.train) — or to 'random' "
                "to run untrained on purpose")
        check_weights_candidates(self.weights_name, conf, path)
        self.side = self.resolve_side(conf, path)
        if needs_geometry(self.side):
            self.required_inputs += ["scales0", "scales1", "oris0", "oris1"]
        if path is None:
            self.net = self.build_net(conf, num_channels(self.side))
            return
        self.net = self.load_net(path, conf, num_channels(self.side)).eval()
        self.weights_path = str(path)

    def resolve_side(self, conf: dict, path: Path | None) -> tuple[str, ...]:
        """The side cues: the conf's, else those the weights file records, else none."""
        if conf["side"] is not None:
            return check_side(conf["side"], f"{self.weights_name}.side")
        recorded = read_meta(path).get("side") if path is not None else None
        return check_side(recorded or (), f"{path}: meta.side")

    @classmethod
    def around(cls, net: torch.nn.Module, conf: dict | None = None) -> "PrunerMatcher":
        """This matcher deciding with ``net`` (e.g. one being trained) instead of loading weights; the global RNG
        is left as it was."""
        with torch.random.fork_rng(devices=[]):
            model = cls({**(conf or {}), "weights": "random"})
        model.net = net
        return model

    def build_net(self, conf, side_channels: int):
        raise NotImplementedError

    def load_net(self, path: Path, conf, side_channels: int):
        raise NotImplementedError

    def decide(self, out: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """(inlier mask (B, N), confidence in [0, 1] (B, N)) from the network outputs."""
        raise NotImplementedError

    def score(self, out: dict) -> torch.Tensor:
        """The network's own inlier score (B, N), larger = more likely an inlier (:attr:`Pruned.score`)."""
        raise NotImplementedError

    def order(self, out: dict, confidence: torch.Tensor, quantities: dict | None = None) -> torch.Tensor:
        """The order (B, N) PROSAC samples the kept correspondences in, larger first (:attr:`Pruned.order`):
        the decision's ``confidence`` (a subclass may rank by the candidates' side ``quantities`` too)."""
        return confidence

    def given(self, candidates: Candidates) -> torch.Tensor:
        """Which candidates (B, N0) this pruner is given: hloc's rule under its ratio threshold and mutual check, at
        most ``max_candidates`` of them (the lowest ratios)."""
        keep = candidate_mask(candidates, self.conf["ratio_threshold"], None, self.conf["do_mutual_check"])
        return cap_candidates(keep, candidates.ratio0, self.conf["max_candidates"])

    def settled(self, candidates: Candidates, x0: torch.Tensor, x1: torch.Tensor) -> torch.Tensor:
        """Which pairs (B,) the cascade settles with NN-ratio's matches: at least ``cascade_inliers`` inliers of the
        post-step's estimator among them; none without a cascade."""
        threshold = self.conf["cascade_inliers"]
        if threshold is None:
            return torch.zeros(candidates.matches0.shape[0], dtype=torch.bool, device=candidates.matches0.device)
        matches0, _ = nn_ratio_matches(candidates)
        counts = inlier_counts(matches0, candidates.ratio0, x0, x1, self.conf["ransac"] or "opencv",
                               self.conf["ransac_threshold"])
        return torch.tensor([c >= threshold for c in counts], device=candidates.matches0.device)

    @torch.no_grad()
    def prune(self, xs: torch.Tensor, quantities: dict[str, torch.Tensor] | None = None) -> Pruned:
        """The decision on correspondences ``xs`` (B, 1, N, 4) in calibrated coordinates: network, :meth:`decide`,
        optional RANSAC post-step, then ``min_matches``. ``quantities`` are the candidates' (B, N) ``ratio``,
        ``mutual``, ``log_scale``, ``ori_diff`` (:func:`matchers.side.candidate_quantities`), of which the network's
        side cues need some.

        N must be at least ``self.net.min_points``.
        """
        sides = side_channels(self.side, quantities or {})
        inputs = {"xs": xs.float()} if sides is None else {"xs": xs.float(), "sides": sides.to(xs.device)}
        with torch.autocast(xs.device.type, dtype=torch.bfloat16, enabled=self.conf["amp"]):
            out = self.net(**inputs)
        inliers, confidence = self.decide(out)
        order = self.order(out, confidence, quantities or {}).float()
        if self.conf["ransac"]:
            inliers = torch.stack([self._ransac(xs[g, 0], inlier, order[g]) for g, inlier in enumerate(inliers)])
        inliers = self.enough(inliers)
        return Pruned(inliers, confidence.float(), self.score(out).float(), order, out)

    def enough(self, keep: torch.Tensor) -> torch.Tensor:
        """``keep`` (B, N) with the rows that keep fewer than ``min_matches`` emptied."""
        return keep & (keep.sum(1, keepdim=True) >= self.conf["min_matches"])

    def _ransac(self, xs: torch.Tensor, inlier: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
        """The inliers of an essential-matrix estimator among ``inlier`` (fewer than 5 are kept as they are);
        ``prosac`` samples them in their ``order``, larger first."""
        if inlier.sum() < 5:
            return inlier
        sel = torch.nonzero(inlier).squeeze(1)
        pts = xs[sel].double().cpu().numpy()
        ok = ransac_filter(pts[:, :2], pts[:, 2:], self.conf["ransac"], self.conf["ransac_threshold"],
                           order[sel].float().cpu().numpy())
        kept = torch.zeros_like(inlier)
        kept[sel[torch.from_numpy(ok).to(sel.device)]] = True
        return kept

    def quantities(self, data: dict, cands: Candidates) -> dict[str, torch.Tensor]:
        """The side quantities (B, N0) of every candidate that the network's cues need: none for a network
        without side channels, the scale and orientation ones only where the cues need them (from the features'
        ``scales``/``oris``)."""
        if not self.side:
            return {}
        if not needs_geometry(self.side):
            return candidate_quantities(cands.ratio0, cands.mutual)
        nn = cands.matches0
        return candidate_quantities(cands.ratio0, cands.mutual, data["scales0"], torch.gather(data["scales1"], 1, nn),
                                    data["oris0"], torch.gather(data["oris1"], 1, nn))

    def _forward(self, data):
        d0, d1 = data["descriptors0"], data["descriptors1"]
        b, n0, n1 = d0.shape[0], d0.shape[-1], d1.shape[-1]
        device = d0.device
        matches0 = torch.full((b, n0), -1, dtype=torch.long, device=device)
        scores0 = torch.zeros((b, n0), device=device)
        result = {"matches0": matches0, "matching_scores0": scores0}
        if n0 == 0 or n1 == 0:
            return result
        cands = nearest_neighbors(d0, d1)
        keep = self.given(cands)
        x0, norm = normalized_coordinates(data, "0")
        x1, _ = normalized_coordinates(data, "1")
        result["normalization"] = norm
        settled = self.settled(cands, x0, x1)
        if settled.any():
            nn_matches0, nn_scores0 = nn_ratio_matches(cands)
            matches0[settled], scores0[settled] = nn_matches0[settled], nn_scores0[settled]
            keep = keep & ~settled[:, None]
        counts = keep.sum(1)
        result["network"] = (counts >= self.net.min_points) & ~settled
        small = self.enough((counts < self.net.min_points)[:, None] & keep)
        if self.conf["small_input"] == "nn":
            matches0[small] = cands.matches0[small]
            scores0[small] = 0.5
        quantities = self.quantities(data, cands)
        for count, rows in group_rows(counts.tolist(), self.net.min_points).items():
            self._prune_rows(rows, count, keep, cands.matches0, x0, x1, quantities, result)
        return result

    def _prune_rows(self, rows: list[int], count: int, keep: torch.Tensor, nn: torch.Tensor, x0: torch.Tensor,
                    x1: torch.Tensor, quantities: dict[str, torch.Tensor], result: dict) -> None:
        """One :meth:`prune` of the pairs ``rows``, each with ``count`` candidates, written into ``result``.

        The candidates of every pair are gathered at once (their indices in ascending order, as ``nonzero`` lists
        them), so the network sees the same (G, 1, count, 4) input as stacking the pairs one by one."""
        at = torch.tensor(rows, device=keep.device)
        idx = torch.nonzero(keep[at])[:, 1].view(len(rows), count)
        j = torch.gather(nn[at], 1, idx)
        xs = torch.cat([gather_points(x0[at], idx), gather_points(x1[at], j)], dim=-1)[:, None]
        pruned = self.prune(xs.float(), {key: torch.gather(q[at], 1, idx) for key, q in quantities.items()})
        inlier, confidence = pruned.inliers, pruned.confidence
        result["matches0"][at[:, None], idx] = torch.where(inlier, j, j.new_tensor(-1))
        result["matching_scores0"][at[:, None], idx] = torch.where(inlier, confidence, torch.zeros_like(confidence))


def group_rows(counts: list[int], min_points: int) -> dict[int, list[int]]:
    """The pairs (rows) with at least ``min_points`` candidates, grouped by their number of candidates."""
    groups: dict[int, list[int]] = {}
    for k, count in enumerate(counts):
        if count >= min_points:
            groups.setdefault(count, []).append(k)
    return groups


def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Rows ``idx`` (G, M) of every pair's points ``x`` (G, N, C): (G, M, C)."""
    return torch.gather(x, 1, idx[..., None].expand(-1, -1, x.shape[-1]))
