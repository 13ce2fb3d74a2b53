"""Adapt a pruner to the map it localizes in: fine-tune its weights on the map's own covisible database pairs.

The reference model is labelled data: its poses label every covisible pair of database images (symmetric
epipolar distances), from the scene, camera and features the queries will be matched against. This stage dumps
those pairs with the run's features (``loc_pipeline.dump``; a share ``night_fraction`` of them with the second
image night-like, ``datasets.night``), holds a share ``holdout`` of the database images out, fine-tunes the matcher's
weights on the pairs of the others for at most ``minutes`` of wall time (``matchers.training.train``), and keeps the
checkpoint that scores best on the pairs of the held-out images (mAP5 with PROSAC, the presets' post-step), or the
original weights when none beats them. Query images are never read. ``map-pairs.txt`` lists the covisible pairs
considered (``train`` or ``val``; the dump keeps those with 15 ground-truth inliers, optical axes under 60° apart).

``control: DUMP.h5`` (a generic training dump, ``loc_pipeline.dump``) also fine-tunes for the same minutes on that
dump and scores it on the same held-out pairs: a gain that the control matches is more training, not the map.

Standalone: ``python -m loc_pipeline.adapt --reference MODEL --images DIR --matcher lecot --minutes 5 --out
lecot_map.pth``. In the pipeline: ``python -m loc_pipeline.localize ... --matcher lecot --adapt 5`` adapts once the
map is triangulated and matches the queries with the result (config section ``adapt``, off by default). A rerun
with the same map, matcher and ``adapt`` section reuses ``adapt.json`` and the weights it names.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import hashlib
import json
import logging
import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from matchers.base import ConfigError, UserError

from .config import check_adapt

logger = logging.getLogger("loc_pipeline")

NETWORKS = ("lecot", "oanet", "cne")
REPORT = "adapt.json"


class MapTooSmallError(UserError, ValueError):
    """A map with too few covisible database pairs to fine-tune on and to score with."""


def check_matcher(matcher: dict) -> None:
    """Refuse adapting a matcher without weights (NN-ratio, AdaLAM) or with random ones, naming the option."""
    if matcher["name"] not in NETWORKS:
        raise ConfigError(f"--adapt / adapt.minutes: the matcher '{matcher['name']}' has no weights to adapt; use "
                          f"it with {', '.join(NETWORKS)} (e.g. --matcher lecot)")
    if matcher.get("weights") == "random":
        raise ConfigError("--adapt / adapt.minutes: matcher.weights is 'random'; adaptation fine-tunes trained "
                          "weights (bundled or a file)")


@dataclass
class MapSplit:
    """The map's posed database views, its covisible pairs for training and for scoring, and the held-out images."""

    source: object
    train: list[tuple[int, int]]
    val: list[tuple[int, int]]
    held_out: list[str]


def split_map(images: Path, model_dir: Path, conf: dict) -> MapSplit:
    """The covisible ordered pairs of the model's database images, split by image: a pair with a held-out image
    (a random share ``holdout`` of the images) scores checkpoints, a pair of two others trains."""
    from .dump import covisible_pairs, load_colmap

    source = load_colmap(images, model_dir)
    names = sorted(v.name for v in source.views)
    if len(names) < 3:
        raise MapTooSmallError(f"adapt: the map {model_dir} has {len(names)} registered database images below "
                               f"{images}; adaptation needs at least 3")
    rng = np.random.default_rng(conf["seed"])
    count = min(len(names) - 2, max(1, round(conf["holdout"] * len(names))))
    held = {names[k] for k in rng.permutation(len(names))[:count]}
    pairs = covisible_pairs(model_dir, source.views, conf["min_covisible"], 1.0)
    train = [(i, j) for i, j in pairs if source.views[i].name not in held and source.views[j].name not in held]
    val = [(i, j) for i, j in pairs if source.views[i].name in held or source.views[j].name in held]
    return MapSplit(source, train, val, sorted(held))


def map_features(features: Path, names: list[str], out: Path) -> Path:
    """A features file holding only the map images ``names`` of the run's ``features`` (its provenance attributes
    kept), so that the night-like copies the dump adds never touch the run's file."""
    if out.exists():
        return out
    tmp = out.with_suffix(".tmp.h5")
    out.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(features, "r") as src, h5py.File(tmp, "w") as dst:
        for key, value in src.attrs.items():
            dst.attrs[key] = value
        for name in names:
            if name not in src:
                raise MapTooSmallError(f"adapt: {features} has no features of the map image {name}")
            parent = dst.require_group(str(Path(name).parent)) if "/" in name else dst
            src.copy(src[name], parent, name=Path(name).name)
    tmp.replace(out)
    return out


def dump_map(split: MapSplit, features: Path, conf: dict, extract_conf: dict, backend: str, device: str,
             workdir: Path) -> tuple[Path, Path, dict]:
    """The training and the held-out dumps of the map (written once, atomically), and their pair counts."""
    from matchers.training.data import DUMP_FORMAT, read_pairs, write_pairs

    from .dump import CANDIDATES, INTRINSICS, Settings, Source, dump_source

    paths = {"train": workdir / "map-train.h5", "val": workdir / "map-val.h5"}
    if all(p.exists() for p in paths.values()):
        return paths["train"], paths["val"], {k: len(read_pairs(p)) for k, p in paths.items()}
    settings = Settings(extract_conf, workdir, backend, device, features, night_fraction=conf["night_fraction"],
                        night_seed=conf["seed"])
    rng = np.random.default_rng(conf["seed"])
    counts = {}
    for part, pairs in (("train", split.train), ("val", split.val)):
        source = Source("map", split.source.root, split.source.views, pairs)
        records = dump_source(source, settings, rng) if pairs else []
        counts[part] = len(records)
        if records:
            attrs = {"dump_format": DUMP_FORMAT, "dataset": "map", "seed": conf["seed"],
                     "night_fraction": conf["night_fraction"], "night_seed": conf["seed"],
                     "extract": {**extract_conf, "backend": backend}, "candidates": CANDIDATES,
                     "intrinsics": INTRINSICS}
            tmp = paths[part].with_suffix(".tmp.h5")
            write_pairs(tmp, records, attrs=attrs)
            tmp.replace(paths[part])
    return paths["train"], paths["val"], counts


def train_args(preset: str, kind: str, side: list[str], weights: Path, train: Path, val: Path, run_dir: Path,
               conf: dict, minutes: float):
    """``matchers.training.train``'s arguments of one fine-tune (constant rate, geometric loss from the start, the
    checkpoint scored on the held-out pairs with PROSAC)."""
    from matchers.training import train as train_mod

    argv = ["--model", preset, "--train", str(train), "--val", str(val), "--candidates", kind, "--side", *side,
            "--init", str(weights), "--iters", str(conf["max_iterations"] or 10**7), "--batch", str(conf["batch"]),
            "--num-corr", str(conf["num_corr"]), "--lr", str(conf["lr"]), "--schedule", "constant",
            "--geo-warmup", "0", "--val-every", str(conf["val_every"]), "--val-metric", "mAP5_prosac",
            "--val-draws", str(conf["val_draws"]), "--val-pairs", str(conf["max_val_pairs"]),
            "--save-every", str(10**7), "--max-minutes", str(minutes), "--seed", str(conf["seed"]),
            "--out", str(run_dir), "--no-progress"]
    return train_mod.parse_args(argv)


def held_out_pairs(a) -> list[dict]:
    """The held-out pairs the fine-tune scores on (``max_val_pairs`` of them, spread evenly, as ``train`` thins)."""
    from matchers.training.data import read_pairs

    pairs = read_pairs(a.val)
    if a.val_pairs and len(pairs) > a.val_pairs:
        pairs = pairs[:: -(-len(pairs) // a.val_pairs)]
    return pairs


def held_out_score(a, weights: Path) -> float:
    """mAP5 with PROSAC (``val_draws`` draws a pair) of the weights file on the held-out pairs, as the fine-tune
    scores its checkpoints."""
    from matchers.training.evaluate import load_model
    from matchers.training.train import validate

    net = load_model(a.preset, weights)
    m = validate(net, a.model, held_out_pairs(a), a.val_num_corr, ransac=True, candidates=a.candidates,
                 decision=a.decision, side=a.side, estimator="prosac", draws=a.val_draws)
    return float(m["mAP5_ransac"])


def nn_ratio_score(a) -> float:
    """NN-ratio's (0.8, mutual: hloc's) mAP5 with PROSAC on the same held-out pairs: what a pruner must beat."""
    from matchers.protocol import RATIO_THRESHOLD
    from matchers.training import metrics
    from matchers.training.evaluate import evaluate_baseline

    m = metrics.summarize(evaluate_baseline(held_out_pairs(a), RATIO_THRESHOLD, True, "prosac", a.val_draws))
    return float(np.mean(m["mAP5_ransac_draws"]) if "mAP5_ransac_draws" in m else m["mAP5_ransac"])


def fine_tune(a, original_score: float, out: Path, meta: dict) -> dict:
    """Run one fine-tune; export its best checkpoint to ``out`` when it beats ``original_score`` on the held-out
    pairs (scored again from the exported file). Returns what happened."""
    from matchers.training import train as train_mod
    from matchers.training.export import export

    if a.out.exists():
        shutil.rmtree(a.out)  # a fine-tune cut short starts over: its budget is wall time
    summary = train_mod.train(a)
    result = {"iterations": summary["iterations"], "train_s": round(summary["wall_s"], 1),
              "best_checkpoint_score": summary["best_acc"], "score": original_score, "kept": "original"}
    if summary["best_acc"] > original_score:
        tmp = out.with_suffix(".tmp.pth")
        export(a.out / "model_best.pth", tmp, meta, fp32=True)  # fp16 rounding undid a fine-tune's gain
        score = held_out_score(a, tmp)
        if score > original_score:
            tmp.replace(out)
            result.update(score=score, kept="adapted")
        else:
            tmp.unlink()
    return result


def model_digest(model_dir: Path) -> str:
    """A digest of a COLMAP model's files (binary or text), so that a rerun on another map adapts anew."""
    h = hashlib.sha256()
    for path in sorted(Path(model_dir).iterdir()):
        if path.is_file() and path.suffix in (".bin", ".txt"):
            h.update(path.name.encode())
            h.update(path.read_bytes())
    return h.hexdigest()[:16]


def reusable_report(path: Path, key: str) -> dict | None:
    """The ``adapt.json`` of an earlier run with the same ``key`` whose chosen weights still exist, else None."""
    if not path.exists():
        return None
    report = json.loads(path.read_text())
    if report.get("key") != key or (report["kept"] == "adapted" and not Path(report["matcher"]["weights"]).exists()):
        return None
    logger.info("adapt: reusing %s (%s weights)", path, report["kept"])
    return report


def prepare_map(model_dir: Path, images: Path, features: Path, conf: dict, extract_conf: dict, backend: str,
                device: str, workdir: Path) -> tuple[MapSplit, Path, Path, dict]:
    """Split the map, list its pairs (``map-pairs.txt``), copy its features and dump its pairs into ``workdir`` (one
    folder per map, features and split keys, so that no stale dump is reused); a map too small for
    ``min_train_pairs`` / ``min_val_pairs`` raises :class:`MapTooSmallError` naming them."""
    from .formats.io import atomic_write_text

    workdir.mkdir(parents=True, exist_ok=True)
    split = split_map(images, model_dir, conf)
    views = split.source.views
    atomic_write_text(workdir / "map-pairs.txt", "".join(
        f"{views[i].name} {views[j].name} {part}\n" for part, pairs in (("train", split.train), ("val", split.val))
        for i, j in pairs))
    names = sorted(v.name for v in views)
    feats = map_features(features, names, workdir / "features.h5")
    train_h5, val_h5, counts = dump_map(split, feats, conf, extract_conf, backend, device, workdir)
    if counts["train"] < conf["min_train_pairs"] or counts["val"] < conf["min_val_pairs"]:
        raise MapTooSmallError(
            f"adapt: the map {model_dir} gives {counts['train']} training and {counts['val']} held-out pairs "
            f"({len(names)} database images, {len(split.held_out)} held out); adaptation needs at least "
            f"adapt.min_train_pairs={conf['min_train_pairs']} and adapt.min_val_pairs={conf['min_val_pairs']}")
    return split, train_h5, val_h5, counts


def weights_meta(original: Path, network: str, kind: str, side: list[str], adapted: dict, conf: dict) -> dict:
    """The meta of an adapted weights file: what it is for, how it was adapted, and the original file's fitted
    PROSAC order (kept as it was fitted for the original weights)."""
    from matchers.nets._checkpoint import read_meta

    base = read_meta(original)
    meta = {"model": network, "candidates": kind, "side": side, "adapted": adapted,
            "train_args": {"lr": conf["lr"], "batch": conf["batch"], "num_corr": conf["num_corr"],
                           "schedule": "constant", "geo_warmup": 0}}
    return {**meta, **{k: base[k] for k in ("order_weights", "order_fit") if k in base}}


def adapt_to_map(matcher_conf: dict, model_dir: Path, images: Path, features: Path, conf: dict, extract_conf: dict,
                 workdir: Path, backend: str = "opencv", device: str = "cpu") -> dict:
    """Adapt the matcher of ``matcher_conf`` to the map ``model_dir`` (``features`` of its images, read only);
    writes ``workdir/adapt.json`` and returns it: the matcher conf to match queries with (``matcher``: the
    adapted weights, or ``matcher_conf`` itself when the original weights scored best), the pairs, the held-out
    images, the scores before and after, the control's and the cost."""
    import matchers
    from matchers.pruner import candidate_kind, fitting_preset

    from .formats.io import atomic_write_json, config_hash

    check_matcher(matcher_conf)
    check_adapt(conf)
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    key = config_hash({"matcher": matcher_conf, "adapt": conf, "extract": extract_conf, "backend": backend,
                       "model": model_digest(model_dir)})
    report_path = workdir / REPORT
    previous = reusable_report(report_path, key)
    if previous is not None:
        return previous
    start = time.perf_counter()
    matcher = matchers.get(matcher_conf["name"])(matcher_conf)
    network, kind = matcher_conf["name"], candidate_kind(matcher_conf)
    if kind is None:
        raise ConfigError(f"--adapt: matcher.ratio_threshold / do_mutual_check of {network} make candidates no preset "
                          "trains on; adapt a preset's candidates (e.g. --matcher lecot)")
    control = Path(conf["control"]) if conf["control"] else None
    if control is not None and not control.is_file():
        raise ConfigError(f"config key 'adapt.control': no such dump {control}")
    original = Path(matcher.weights_path)
    preset = fitting_preset(network, kind)
    digest = {k: conf[k] for k in ("holdout", "night_fraction", "seed", "min_covisible")}
    digest.update(extract=extract_conf, backend=backend, model=model_digest(model_dir))
    map_dir = workdir / f"map-{config_hash(digest)[:8]}"
    split, train_h5, val_h5, counts = prepare_map(model_dir, images, features, conf, extract_conf, backend, device,
                                                  map_dir)
    names = sorted(v.name for v in split.source.views)
    dumped_s = time.perf_counter() - start
    side = list(matcher.side)
    meta = weights_meta(original, network, kind, side, {
        "from": original.name, "map_images": len(names), "held_out_images": len(split.held_out), "pairs": counts,
        "minutes": conf["minutes"]}, conf)
    a = train_args(preset, kind, side, original, train_h5, val_h5, workdir / "run", conf, conf["minutes"])
    score0 = held_out_score(a, original)
    adapted = workdir / f"{network}_adapted.pth"
    result = fine_tune(a, score0, adapted, meta)
    report = {"key": key, "preset": preset, "original_weights": str(original), "held_out_images": split.held_out,
              "map_dir": str(map_dir), "pairs_file": str(map_dir / "map-pairs.txt"),
              "map_images": len(names), "pairs": counts, "dump_s": round(dumped_s, 1),
              "scores": {"metric": "mAP5 (PROSAC) on the held-out map pairs", "original": score0,
                         "adapted": result["score"], "NN-ratio": nn_ratio_score(a)},
              "iterations": result["iterations"], "train_s": result["train_s"], "kept": result["kept"],
              "matcher": {**matcher_conf, "weights": str(adapted)} if result["kept"] == "adapted" else matcher_conf}
    if control is not None:
        c = train_args(preset, kind, side, original, control, val_h5, workdir / "control", conf, conf["minutes"])
        c_result = fine_tune(c, score0, workdir / f"{network}_control.pth", {**meta, "control": control.name})
        report["scores"]["control"] = c_result["score"]
        report["control"] = {"dump": str(control), "iterations": c_result["iterations"], "kept": c_result["kept"]}
    report["wall_s"] = round(time.perf_counter() - start, 1)
    atomic_write_json(report_path, report)
    logger.info("adapt: held-out mAP5 %.1f -> %.1f (%s weights, %d iterations in %.0f s; NN-ratio %.1f)%s",
                100 * score0, 100 * result["score"], result["kept"], result["iterations"], result["train_s"],
                100 * report["scores"]["NN-ratio"],
                f"; control {100 * report['scores']['control']:.1f}" if control is not None else "")
    return report


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m loc_pipeline.adapt",
                                description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--reference", type=Path, required=True,
                   help="COLMAP model of the database images, with its points")
    p.add_argument("--images", type=Path, required=True, help="image folder the model's names are relative to")
    p.add_argument("--matcher", required=True, metavar="PRESET",
                   help="the pruner preset to adapt (lecot, oanet, cne, ...)")
    p.add_argument("--minutes", type=float, required=True, help="the fine-tune's wall-time budget")
    p.add_argument("--out", type=Path, required=True, help="the weights file to write (the chosen weights)")
    p.add_argument("--config", type=Path, help="localization config (its extract and adapt sections)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. adapt.holdout=0.3 or matcher.weights=FILE (repeatable)")
    p.add_argument("--control", type=Path, help="a generic training dump for the equal-compute control")
    p.add_argument("--features", type=Path, help="features.h5 of the images (default: extracted into --workdir)")
    p.add_argument("--workdir", type=Path, help="keep dumps and the fine-tune here (default: next to --out); resumes")
    return p


def main(argv=None) -> int:
    from . import config as config_mod, extract
    from .runtime import errors

    a = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")

    def job() -> None:
        sets = [*a.overrides, f"adapt.minutes={a.minutes}"] + ([f"adapt.control={a.control}"] if a.control else [])
        conf = config_mod.load(a.config, sets, a.matcher)
        workdir = a.workdir or a.out.with_name(a.out.stem + "-adapt")
        extract_conf = {k: v for k, v in conf["extract"].items() if k != "backend"}
        features = a.features
        if features is None:
            from .dump import load_colmap
            names = [v.name for v in load_colmap(a.images, a.reference).views]
            features = workdir / "map-features.h5"
            if conf["extract"]["backend"] == "kornia":
                from . import extract_kornia
                extract_kornia.main(extract_conf, a.images, features, names, device=conf["device"])
            else:
                extract.main(extract_conf, a.images, features, names)
        report = adapt_to_map(conf["matcher"], a.reference, a.images, features, conf["adapt"], extract_conf, workdir,
                              conf["extract"]["backend"], conf["device"])
        a.out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(report["matcher"].get("weights") if report["kept"] == "adapted"
                        else report["original_weights"], a.out)
        s = report["scores"]
        print(json.dumps({"kept": report["kept"], "held_out_mAP5": {k: v for k, v in s.items() if k != "metric"},
                          "pairs": report["pairs"], "iterations": report["iterations"], "out": str(a.out)}))

    return errors.exit_status(job)


if __name__ == "__main__":
    raise SystemExit(main())
