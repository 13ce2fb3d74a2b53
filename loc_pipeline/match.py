"""Stage 3: run a registered matcher over a pairs file into hloc's matches.h5 layout.

Key ``names_to_pair(name0, name1)`` (``/`` separator, nested groups); ``matches0`` (N0,) int32 with -1 for
unmatched and ``matching_scores0`` (N0,) float32; a pruner's ``matches0`` has the attribute ``network``, whether the
pair went through the network (:func:`network_share`). Readers also accept hloc's legacy ``_`` keys. Resumes by
skipping pairs already stored (in either order). The next pairs' features are read and the last ones' matches
written in background threads while the matcher runs (``thread_settings``). ``batch_size > 1`` stacks pairs of
equal input shapes into one forward; the stored matches are the same as one pair at a time.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import json
import logging
import os
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import h5py
import numpy as np
import torch
from .runtime.progress import tqdm
from .runtime.threads import cpu_threads

import matchers
from matchers.base import UserError

from .runtime import executor as executor_mod, faults
from .formats.h5store import H5Writer
from .runtime.progress import RateEstimate
from .formats.io import (FormatError, config_hash, names_to_pair, names_to_pair_old, open_h5, read_pairs,
                         unique_pairs)

logger = logging.getLogger("loc_pipeline")


class PairsError(UserError, ValueError):
    """A pairs file that cannot be matched: empty, or naming images absent from the features."""


class WeightsMismatchError(UserError, RuntimeError):
    """A worker whose weights file is not the one the driver recorded in the matches file."""


def stored_pair_keys(done: set[str], a: str, b: str) -> bool:
    return any(k in done for k in (names_to_pair(a, b), names_to_pair(b, a),
                                   names_to_pair_old(a, b), names_to_pair_old(b, a)))


class FeatureCache:
    """Reads per-image features as matcher inputs (hloc's FeaturePairsDataset), keeping recent images."""

    def __init__(self, path: Path, size: int = 128):
        self.path = Path(path)
        self.file = open_h5(self.path)
        self.size = size
        self.cache: OrderedDict[str, dict[str, torch.Tensor]] = OrderedDict()

    def __call__(self, name: str) -> dict[str, torch.Tensor]:
        if name in self.cache:
            self.cache.move_to_end(name)
            return self.cache[name]
        group = self.file[name]
        feats = {k: torch.from_numpy(np.asarray(group[k][()], dtype=np.float32))[None] for k in group.keys()}
        if not torch.isfinite(feats["keypoints"]).all():
            raise FormatError(f"{self.path}: image '{name}' has NaN or infinite keypoints")
        self.cache[name] = feats
        if len(self.cache) > self.size:
            self.cache.popitem(last=False)
        return feats

    def signature(self, name: str) -> tuple:
        """What must be equal for two images' features to be stacked: shapes of every array and the image size."""
        group = self.file[name]
        return tuple((k, group[k].shape) for k in sorted(group.keys())) + (tuple(group["image_size"][()]),)

    def close(self):
        self.file.close()


def pair_inputs(f0: dict, f1: dict, K0: np.ndarray | None = None, K1: np.ndarray | None = None) -> dict:
    """The dict a matcher receives for one pair, as hloc's match stage builds it (+ optional K0/K1)."""
    data = {k + "0": v for k, v in f0.items()}
    data.update({k + "1": v for k, v in f1.items()})
    for i in "01":
        w, h = (int(x) for x in data[f"image_size{i}"][0])
        data[f"image{i}"] = torch.empty(1).expand(1, 1, h, w)
    if K0 is not None and K1 is not None:
        data["K0"] = torch.as_tensor(K0, dtype=torch.float32)[None]
        data["K1"] = torch.as_tensor(K1, dtype=torch.float32)[None]
    return data


def collate(items: list[dict]) -> dict:
    """One matcher input for several pairs of equal shapes (``pair_inputs`` of each), stacked along the batch."""
    if len(items) == 1:
        return items[0]
    out = {}
    for key, value in items[0].items():
        if key.startswith("image") and not key.startswith("image_size"):
            out[key] = value.expand(len(items), *value.shape[1:])
        else:
            out[key] = torch.cat([item[key] for item in items])
    return out


def batch_pairs(pairs: list[tuple[str, str]], cache: FeatureCache, intrinsics: dict | None,
                batch_size: int) -> list[list[tuple[str, str]]]:
    """Pairs bucketed by input shapes (and whether both intrinsics are known), in chunks of ``batch_size``."""
    buckets: dict[tuple, list[tuple[str, str]]] = {}
    signatures: dict[str, tuple] = {}
    for a, b in pairs:
        for n in (a, b):
            if n not in signatures:
                signatures[n] = cache.signature(n)
        calibrated = bool(intrinsics) and intrinsics.get(a) is not None and intrinsics.get(b) is not None
        buckets.setdefault((signatures[a], signatures[b], calibrated), []).append((a, b))
    return [group[i:i + batch_size] for group in buckets.values() for i in range(0, len(group), batch_size)]


def matcher_identity(conf: dict) -> dict:
    """The matcher conf (``{'name': ..., **params}``) with its defaults filled in plus, for a pruner, the digest of
    the weights it loads and the candidate rule: what a matches file's name and provenance record, so that a
    changed default, new weights or another candidate rule never reuse old matches. (The NN matcher's matches are
    the same under every rule so far, so its files keep their names.)"""
    from matchers.candidates import CANDIDATE_RULE
    from matchers.pruner import BUNDLED, weights_sha256
    params = {**matchers.get(conf["name"]).default_conf, **{k: v for k, v in conf.items() if k != "name"}}
    if conf["name"] not in BUNDLED:
        return {"name": conf["name"], **params}
    digest = weights_sha256(conf["name"], params)
    return {"name": conf["name"], **params, "candidates": CANDIDATE_RULE,
            **({"weights_sha256": digest} if digest else {})}


def matcher_tag(conf: dict) -> str:
    """``<name>-<hash>`` of ``matcher_identity``: the part of a matches file name that says who made it."""
    return f"{conf['name']}-{config_hash(matcher_identity(conf))[:8]}"


def has_features(f, name: str) -> bool:
    """Whether the open features file ``f`` holds image ``name``: a group with datasets (hloc's rule, as
    ``list_h5_names``), looked up by name instead of visiting every dataset of the file."""
    try:
        group = f.get(name)
    except (KeyError, ValueError, TypeError):
        return False
    return isinstance(group, h5py.Group) and any(isinstance(group.get(k), h5py.Dataset) for k in group.keys())


def check_names(pairs: list[tuple[str, str]], features: Path, pairs_path: Path) -> None:
    """Refuse pairs naming images without features in ``features``, naming the first few."""
    with open_h5(features) as f:
        missing = sorted(n for n in {n for p in pairs for n in p} if not has_features(f, n))
    if missing:
        shown = ", ".join(missing[:5]) + (f" and {len(missing) - 5} more" if len(missing) > 5 else "")
        raise PairsError(f"{pairs_path}: {len(missing)} image(s) have no features in {features}: {shown}")


def main(conf: dict, pairs_path: Path, features: Path, matches_path: Path, overwrite: bool = False,
         intrinsics: dict[str, np.ndarray] | None = None, device: str = "cpu", batch_size: int = 1,
         executor: dict | None = None) -> Path:
    """Match every pair of ``pairs_path`` with the matcher ``conf`` (``{'name': ..., **params}``).

    ``batch_size`` > 1 runs up to that many pairs of equal input shapes per forward (see the module doc).
    ``executor`` (the config's ``executor`` section) with ``name: ray`` runs chunks of pairs as Ray tasks
    (see executor.py); the file is the same.
    """
    conf = dict(conf)
    name = conf.pop("name")
    model = matchers.get(name)(conf).eval()
    pairs = unique_pairs(read_pairs(pairs_path))
    if not pairs:
        raise PairsError(f"{pairs_path}: no pairs to match (empty file?)")
    check_names(pairs, Path(features), Path(pairs_path))
    writer = H5Writer(matches_path, {"matcher": matcher_identity({"name": name, **model.conf})}, "matches",
                      overwrite=overwrite)
    todo = [p for p in pairs if not stored_pair_keys(writer.done, *p)]
    n_matches = 0
    if executor is not None and executor["name"] == "ray" and todo:
        results = executor_mod.map_chunks(
            match_chunk, todo, executor["chunk_pairs"], writer, executor, f"match ({name})", "pair",
            conf={"name": name, **conf}, features=Path(features), intrinsics=intrinsics,
            device="cuda" if executor["num_gpus"] else device, batch_size=batch_size)
        n_matches = sum(results)
    else:
        model = model.to(device)
        cache = FeatureCache(features)
        try:
            n_matches = match_into(writer, model, todo, cache, intrinsics, device, batch_size, name)
        finally:
            writer.flush()
            cache.close()
        writer.finalize()
    logger.info("match (%s): %d pairs (%d new, %d already done), %.1f matches per new pair -> %s", name,
                len(pairs), len(todo), len(pairs) - len(todo), n_matches / max(len(todo), 1), matches_path)
    return Path(matches_path)


READ_THREADS = WRITE_THREADS = 1
"""Threads around the matcher: one reads the next pairs' features while it runs, one writes the last results."""


def thread_settings() -> dict:
    """The threads the stages run on, as a manifest records them: torch's intra-op and inter-op threads (set
    with ``torch.set_num_threads``, or OMP_NUM_THREADS), the match stage's reader and writer thread, the extract
    stage's image threads (``runtime.threads.cpu_threads``), and OpenMP's wait policy
    (``PASSIVE`` keeps idle OpenMP threads from spinning on a machine shared with other work)."""
    return {"torch_intra_op": torch.get_num_threads(), "torch_inter_op": torch.get_num_interop_threads(),
            "read": READ_THREADS, "write": WRITE_THREADS, "extract": cpu_threads(),
            **{k.lower(): os.environ.get(k) for k in ("OMP_NUM_THREADS", "OMP_WAIT_POLICY")}}


def match_into(writer: H5Writer, model, todo: list[tuple[str, str]], cache: FeatureCache, intrinsics: dict | None,
               device: str, batch_size: int, name: str, progress: bool = True) -> int:
    """Matches of each pair of ``todo`` added to ``writer``; returns the number of matches.

    One pair at a time keeps the pairs' order; ``batch_size`` > 1 groups them by input shapes. Either way a reader
    thread loads the next forward's features (pairs sharing an image reuse them from ``cache``) and a writer
    thread stores the last one's matches while the matcher runs.
    """
    batches = batch_pairs(todo, cache, intrinsics, batch_size) if batch_size > 1 else [[p] for p in todo]
    label = f"match ({name})" if batch_size == 1 else f"match ({name}, batch {batch_size})"
    return _match_pipelined(model, batches, cache, writer, intrinsics, device, name, label, progress)


def _match_pipelined(model, batches: list[list[tuple[str, str]]], cache: FeatureCache, writer: H5Writer,
                     intrinsics: dict | None, device: str, name: str, label: str, progress: bool = True) -> int:
    """The loop of ``match_into``: one reader and one writer thread around the forward; returns #matches."""
    total = sum(len(batch) for batch in batches)

    def load(batch):
        items = [pair_inputs(cache(a), cache(b), *((intrinsics.get(a), intrinsics.get(b)) if intrinsics
                                                    else (None, None))) for a, b in batch]
        return {k: (v.to(device) if not k.startswith("image") else v) for k, v in collate(items).items()}

    def store(batch, m0, s0, network):
        for i, (a, b) in enumerate(batch):
            attrs = {"matches0": {"network": bool(network[i])}} if network is not None else None
            writer.add(names_to_pair(a, b), {"matches0": m0[i], "matching_scores0": s0[i]}, attrs)
            faults.checkpoint("match", writer.added)
        return int((m0 > -1).sum())

    n_matches = 0
    written = None
    estimate = RateEstimate(f"match ({name})", total, "pairs") if progress else None
    with ThreadPoolExecutor(READ_THREADS, "match-read") as reader, \
            ThreadPoolExecutor(WRITE_THREADS, "match-write") as writing, \
            tqdm(total=total, desc=label, unit="pair", disable=not total or not progress) as bar:
        loading = reader.submit(load, batches[0]) if batches else None
        for i, batch in enumerate(batches):
            data = loading.result()
            if i + 1 < len(batches):
                loading = reader.submit(load, batches[i + 1])
            with torch.no_grad():
                pred = model(data)
            m0 = pred["matches0"].cpu().numpy().astype(np.int32)
            s0 = pred["matching_scores0"].cpu().numpy().astype(np.float32)
            network = pred["network"].cpu().numpy() if "network" in pred else None
            if written is not None:
                n_matches += written.result()
            written = writing.submit(store, batch, m0, s0, network)
            bar.update(len(batch))
            if estimate:
                estimate.tick(len(batch))
        if written is not None:
            n_matches += written.result()
    return n_matches


def network_share(matches_path: Path) -> dict | None:
    """How many of a matches file's pairs went through a pruner's network (``{"pairs", "network", "share"}``),
    from each pair's ``network`` attribute; None for a file of a matcher without a network."""
    flags = []
    with open_h5(Path(matches_path)) as f:
        f.visititems(lambda name, obj: flags.append(bool(obj.attrs["network"]))
                     if isinstance(obj, h5py.Dataset) and name.endswith("matches0") and "network" in obj.attrs
                     else None)
    if not flags:
        return None
    return {"pairs": len(flags), "network": sum(flags), "share": round(sum(flags) / len(flags), 4)}


_MODELS: dict[str, torch.nn.Module] = {}


def _worker_model(conf: dict, device: str) -> torch.nn.Module:
    """The matcher of ``conf``, built once per worker process (Ray reuses its workers)."""
    key = json.dumps(conf, sort_keys=True, default=str) + device
    if key not in _MODELS:
        params = dict(conf)
        name = params.pop("name")
        _MODELS.clear()
        _MODELS[key] = matchers.get(name)(params).eval().to(device)
    return _MODELS[key]


def check_weights(name: str, conf: dict, expected: str | None) -> None:
    """Refuse to match on a worker whose weights file differs from the one the driver recorded."""
    from matchers.pruner import BUNDLED, resolve_weights, weights_sha256
    found = weights_sha256(name, conf) if name in BUNDLED else None
    if found != expected:
        raise WeightsMismatchError(
            f"match ({name}): the weights at {resolve_weights(name, conf)} on this worker have digest {found}, the "
            f"driver recorded {expected}; give every machine the same weights file")


def match_chunk(writer: H5Writer, pairs: list[list[str]], conf: dict, features: Path, intrinsics: dict | None,
                device: str, batch_size: int) -> int:
    """One chunk of pairs for the executor: their matches added to ``writer``; returns the number of matches."""
    todo = [(a, b) for a, b in pairs if not stored_pair_keys(writer.done, a, b)]
    model = _worker_model(conf, device)
    check_weights(conf["name"], model.conf, writer.config["matcher"].get("weights_sha256"))
    cache = FeatureCache(features)
    try:
        return match_into(writer, model, todo, cache, intrinsics, device, batch_size, conf["name"], progress=False)
    finally:
        cache.close()


def _cli() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--pairs", type=Path, required=True)
    parser.add_argument("--features", type=Path, required=True)
    parser.add_argument("--matches", type=Path, required=True)
    parser.add_argument("--matcher", default="NN-ratio",
                        help="a preset of matchers/presets.py or a matcher module's name (its default_conf)")
    parser.add_argument("--overwrite", action="store_true")
    parser.add_argument("--batch_size", type=int, default=1, help="pairs of equal shapes per forward")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    main(matchers.section(args.matcher), args.pairs, args.features, args.matches, args.overwrite,
         batch_size=args.batch_size)


if __name__ == "__main__":
    _cli()
