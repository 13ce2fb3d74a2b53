"""OANet-format correspondence dumps: hdf5 read/write, a torch Dataset and a subsampling collate.

The layout is the one CNe/OANet/CLNet/LeCoT share (spec §6): top-level groups ``xs, ys, Rs, ts, ratios, mutuals,
cx1s, cy1s, cx2s, cy2s, f1s, f2s``, each holding one float32 dataset per pair named ``"0", "1", ...``. Dumps of
format 2 add ``ratios1`` (the 1-NN's own ratio looking back into image 0) and ``sims`` (cosine similarity), format 3
``logscales`` and ``doris`` (the candidates' log scale ratio and orientation difference), and each says in the
file's attributes how it was made (:func:`read_attrs`).
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import h5py
import numpy as np
import torch

from matchers.base import UserError
from matchers.candidates import stored_candidate_mask
from matchers.nets.geometry import essential_np
from matchers.protocol import RATIO_THRESHOLD, WIDE_RATIO_THRESHOLD
from matchers.side import CUE_INPUTS, check_side, side_channels

KEYS = ("xs", "ys", "Rs", "ts", "ratios", "mutuals", "cx1s", "cy1s", "cx2s", "cy2s", "f1s", "f2s")
SHAPES = {
    "xs": lambda n: (1, n, 4),
    "ys": lambda n: (n, 1),
    "Rs": lambda n: (3, 3),
    "ts": lambda n: (3, 1),
    "ratios": lambda n: (n,),
    "mutuals": lambda n: (n,),
    "cx1s": lambda n: (1,),
    "cy1s": lambda n: (1,),
    "cx2s": lambda n: (1,),
    "cy2s": lambda n: (1,),
    "f1s": lambda n: (1, 2),
    "f2s": lambda n: (1, 2),
    "ratios1": lambda n: (n,),
    "sims": lambda n: (n,),
    "logscales": lambda n: (n,),
    "doris": lambda n: (n,),
}
OPTIONAL_KEYS = ("ratios1", "sims", "logscales", "doris")
"""Per-correspondence groups a dump may hold besides ``KEYS``; a file holds each for every pair or for none."""

DUMP_FORMAT = 3
"""What a dump's ``dump_format`` attribute says. 1 (files without the attribute): the dump's own SIFT-2000 with raw
descriptors and its own 1-NN, no ``ratios1``. 2: the localization pipeline's features (its ``extract`` conf in the
``extract`` attribute) and candidates (``matchers.candidates.nearest_neighbors``), with ``ratios1`` and ``sims``.
3: as 2, plus ``logscales`` and ``doris`` (the scale and orientation cues of ``matchers.side``)."""


def _check_pair(pair: dict, keys: Sequence[str]) -> dict:
    n = np.asarray(pair["xs"]).reshape(-1, 4).shape[0]
    out = {}
    for key in keys:
        if key not in pair:
            raise KeyError(f"pair is missing '{key}'")
        out[key] = np.asarray(pair[key], dtype=np.float32).reshape(SHAPES[key](n))
    return out


def write_pairs(path: str | Path, pairs: Iterable[dict], start: int = 0, attrs: dict | None = None) -> int:
    """Write pairs (dicts with the 12 keys, and the optional ones of the first pair in every pair) to an OANet
    hdf5 file; returns the number written. ``attrs`` become the file's attributes (dicts and lists as JSON);
    appending (``start`` > 0) with attributes that differ from the file's is refused."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = "a" if start else "w"
    encoded = {k: json.dumps(v, sort_keys=True) if isinstance(v, (dict, list, tuple)) or v is None else v
               for k, v in (attrs or {}).items()}
    count = 0
    with h5py.File(path, mode) as f:
        if start:
            _check_attrs(path, f, encoded)
        f.attrs.update(encoded)
        keys: tuple[str, ...] | None = None
        for i, pair in enumerate(pairs, start):
            if keys is None:
                keys = KEYS + tuple(k for k in OPTIONAL_KEYS if k in pair or (start and k in f))
                groups = {k: (f[k] if k in f else f.create_group(k)) for k in keys}
            pair = _check_pair(pair, keys)
            for key in keys:
                groups[key].create_dataset(str(i), data=pair[key])
            count += 1
    return count


def _check_attrs(path: Path, f: h5py.File, attrs: dict) -> None:
    for key, value in attrs.items():
        if key in f.attrs and f.attrs[key] != value:
            raise ValueError(f"{path}: attribute '{key}' is {f.attrs[key]!r}, the pairs to append say {value!r}")
    if "dump_format" in attrs and "dump_format" not in f.attrs and len(f.get("xs", {})):
        raise ValueError(f"{path}: a format-1 dump (no 'dump_format' attribute); write format-2 pairs to a new file")


def read_attrs(path: str | Path) -> dict:
    """A dump's attributes, JSON decoded; ``dump_format`` is 1 for files written without one."""
    with h5py.File(path, "r") as f:
        out = {}
        for key, value in f.attrs.items():
            value = value.decode() if isinstance(value, bytes) else value
            try:
                out[key] = json.loads(value) if isinstance(value, str) else value
            except json.JSONDecodeError:
                out[key] = value
    out["dump_format"] = int(out.get("dump_format", 1))
    return out


def num_pairs(path: str | Path) -> int:
    with h5py.File(path, "r") as f:
        return len(f["xs"])


def read_pair(f: h5py.File, idx: int) -> dict:
    """One pair of an open OANet hdf5 file as float32 arrays; missing ``ratios``/``mutuals`` are filled with
    zeros, the optional groups (``ratios1``, ``sims``) are returned only where the file has them."""
    name = str(idx)
    out = {}
    for key in KEYS + OPTIONAL_KEYS:
        if key in f and name in f[key]:
            out[key] = np.asarray(f[key][name], dtype=np.float32)
    n = out["xs"].reshape(-1, 4).shape[0]
    out.setdefault("ratios", np.zeros(n, np.float32))
    out.setdefault("mutuals", np.zeros(n, np.float32))
    return out


def read_pairs(path: str | Path) -> list[dict]:
    with h5py.File(path, "r") as f:
        return [read_pair(f, i) for i in range(len(f["xs"]))]


CANDIDATES = ("nn", "ratio-mutual", "union", "wide")

PAIR_QUANTITIES = {"ratio": "ratios", "mutual": "mutuals", "log_scale": "logscales", "ori_diff": "doris"}
"""Which dump group holds each side quantity of :func:`matchers.side.candidate_quantities`."""


class DumpError(UserError, ValueError):
    """A dump without what a command asks of it (the reverse ratios of the NN-ratio rule, the side cues' groups)."""


def pair_quantities(pair: dict, idx: np.ndarray | None = None) -> dict[str, torch.Tensor]:
    """The side quantities (N,) a dump pair holds, at correspondences ``idx`` (all by default)."""
    out = {}
    for key, group in PAIR_QUANTITIES.items():
        if group in pair:
            value = np.asarray(pair[group], np.float32).reshape(-1)
            out[key] = torch.from_numpy(value if idx is None else value[idx])
    return out


def check_side_data(path: str | Path, side) -> None:
    """Refuse, naming the file, a dump without the groups the side cues ``side`` need (format 3 for the scale and
    orientation cues)."""
    needed = {PAIR_QUANTITIES[CUE_INPUTS[name]] for name in check_side(side)}
    with h5py.File(path, "r") as f:
        missing = sorted(g for g in needed if g not in f or len(f[g]) != len(f["xs"]))
    if missing:
        raise DumpError(f"{path} has no {', '.join(missing)}, which the side cues {list(side)} need: "
                         "re-dump it with python -m loc_pipeline.dump (format 3)")


def _needs_ratios1(source) -> str:
    return (f"{source} has no 'ratios1' (each neighbour's own ratio), which hloc's mutual NN-ratio rule needs for "
            "--candidates ratio-mutual or union: re-dump it with python -m loc_pipeline.dump")


def check_candidates(path: str | Path, candidates: str = "nn") -> None:
    """Refuse, naming the file, a dump that lacks what ``candidates`` needs (``ratios1`` for the NN-ratio rule; the
    wide rule reads each keypoint's own ratio only)."""
    if candidates not in CANDIDATES:
        raise ValueError(f"candidates must be one of {', '.join(CANDIDATES)}, got {candidates!r}")
    if candidates in ("nn", "wide"):
        return
    with h5py.File(path, "r") as f:
        if "ratios1" not in f or len(f["ratios1"]) != len(f["xs"]):
            raise DumpError(_needs_ratios1(path))


def candidate_mask(pair: dict, candidates: str = "nn") -> np.ndarray:
    """Which 1-NN correspondences of a dump pair a pruner sees: all (``nn``, the ``-paper`` presets'; ``union``),
    those hloc's NN-ratio (0.8) with the mutual check keeps (``ratio-mutual``, the ``-ratio`` presets'), or those up
    to ratio 0.95 without the mutual check (``wide``, the pruners' recommended presets'), by
    :func:`matchers.candidates.stored_candidate_mask` on the stored ``ratios``, ``ratios1`` and ``mutuals``: the
    matcher's own candidates up to float rounding of a ratio exactly at the threshold."""
    n = pair["xs"].reshape(-1, 4).shape[0]
    if candidates in ("nn", "union"):
        return np.ones(n, bool)
    if candidates == "ratio-mutual":
        if "ratios1" not in pair:
            raise DumpError(_needs_ratios1("this dump pair"))
        return stored_candidate_mask(pair["ratios"], pair["mutuals"], pair["ratios1"], RATIO_THRESHOLD, True)
    if candidates == "wide":
        return stored_candidate_mask(pair["ratios"], pair["mutuals"], None, WIDE_RATIO_THRESHOLD, False)
    raise ValueError(f"candidates must be one of {', '.join(CANDIDATES)}, got {candidates!r}")


GRID = np.stack(np.meshgrid(np.arange(-1, 1, 0.1), np.arange(-1, 1, 0.1)), -1).reshape(-1, 2)


def virtual_correspondences(E: np.ndarray) -> np.ndarray:
    """400 points corrected onto the GT epipolar geometry by cv2.correctMatches (spec §1.5): (400, 4)."""
    pts = GRID.reshape(1, -1, 2).astype(np.float64)
    try:
        p1, p2 = cv2.correctMatches(np.asarray(E, np.float64).reshape(3, 3), pts, pts)
        virt = np.concatenate([p1.reshape(-1, 2), p2.reshape(-1, 2)], 1)
        if not np.all(np.isfinite(virt)):
            raise cv2.error("non-finite corrected points")
    except cv2.error:
        virt = np.concatenate([GRID, GRID], 1)
    return virt.astype(np.float32)


def restrict(pair: dict, keep: np.ndarray) -> dict:
    """A dump pair with only the correspondences ``keep`` (a boolean mask over its 1-NN set)."""
    n = pair["xs"].reshape(-1, 4).shape[0]
    out = dict(pair)
    out["xs"] = pair["xs"].reshape(n, 4)[keep][None]
    out["ys"] = pair["ys"].reshape(n, -1)[keep]
    for key in ("ratios", "mutuals") + OPTIONAL_KEYS:
        if key in pair:
            out[key] = pair[key].reshape(n)[keep]
    return out


class CorrespondenceDataset(torch.utils.data.Dataset):
    """Pairs of an OANet hdf5 dump, loaded into memory; optional virtual correspondences per item.

    ``candidates="ratio-mutual"`` keeps only the correspondences the localization matcher gives a pruner, and pairs
    left with fewer than ``min_corr`` are dropped.
    """

    def __init__(self, path: str | Path, virtual: bool = True, max_pairs: int | None = None,
                 candidates: str = "nn", min_corr: int = 0, side=()):
        self.path = Path(path)
        self.side = check_side(side)
        if candidates == "ratio-mutual":
            check_candidates(self.path, candidates)
        check_side_data(self.path, self.side)
        self.pairs = read_pairs(self.path)
        if max_pairs is not None:
            self.pairs = self.pairs[:max_pairs]
        if candidates != "nn":
            self.pairs = [restrict(p, candidate_mask(p, candidates)) for p in self.pairs]
        self.pairs = [p for p in self.pairs if p["xs"].reshape(-1, 4).shape[0] >= min_corr]
        self.virtual = virtual

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, idx: int) -> dict:
        p = self.pairs[idx]
        xs = p["xs"].reshape(-1, 4)
        item = {
            "xs": xs,
            "ys": p["ys"].reshape(-1),
            "R": p["Rs"].reshape(3, 3),
            "t": p["ts"].reshape(3),
        }
        sides = side_channels(self.side, pair_quantities(p))
        item["sides"] = np.zeros((len(xs), 0), np.float32) if sides is None else sides.numpy()
        if self.virtual:
            item["virt"] = virtual_correspondences(essential_np(item["R"], item["t"]))
        return item


def collate(items: Sequence[dict], num_corr: int | None = None, rng: np.random.Generator | None = None) -> dict:
    """Stack a batch, subsampling every pair to a common N without replacement.

    N is the smallest count in the batch (OANet collate), capped by ``num_corr`` when given.
    """
    rng = rng if rng is not None else np.random.default_rng()
    n = min(len(it["xs"]) for it in items)
    if num_corr:
        n = min(n, int(num_corr))
    out: dict = {"xs": [], "ys": [], "sides": []}
    for it in items:
        m = len(it["xs"])
        sel = np.sort(rng.choice(m, n, replace=False)) if m > n else np.arange(m)
        out["xs"].append(it["xs"][sel])
        out["ys"].append(it["ys"][sel])
        out["sides"].append(it["sides"][sel])
    batch = {
        "xs": torch.from_numpy(np.stack(out["xs"])[:, None].astype(np.float32)),
        "ys": torch.from_numpy(np.stack(out["ys"]).astype(np.float32)),
        "sides": torch.from_numpy(np.stack(out["sides"]).astype(np.float32)),
        "R": torch.from_numpy(np.stack([it["R"] for it in items]).astype(np.float32)),
        "t": torch.from_numpy(np.stack([it["t"] for it in items]).astype(np.float32)),
    }
    if all("virt" in it for it in items):
        batch["virt"] = torch.from_numpy(np.stack([it["virt"] for it in items]).astype(np.float32))
    return batch
