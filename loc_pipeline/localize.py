"""Main job: ``python -m loc_pipeline.localize --dataset NAME`` — features → pairs → matching →
triangulation → localization → evaluation, printing the accuracy table (conditions × thresholds).

Writes ``OUTPUTS/results.txt`` (hloc format) and ``OUTPUTS/manifest.json`` (paths of every stage's output,
resolved config, versions, stage timings and peak memory, evaluation). Every stage resumes; ``--overwrite`` recomputes.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import functools
import logging
import platform
import sys
import time
from pathlib import Path

import h5py
import numpy as np

from matchers.base import check_device

from . import (__version__, adapt, config as config_mod, datasets, evaluate, extract, localization, match, pairs, reconstruct,
               retrieval, triangulate)
from .runtime import errors, executor, lock
from .datasets.base import Split
from .runtime.progress import PeakMemory
from .formats.io import atomic_write_json, atomic_write_text, config_hash, read_poses, write_query_list

logger = logging.getLogger("loc_pipeline")

EXHAUSTIVE_MAX_DB = 60
NIGHT_QUERY_DATASETS = ("strecha", "middlebury", "kitti", "custom")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m loc_pipeline.localize", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dataset", choices=datasets.NAMES, default=None,
                   help="dataset to localize (default: the config's 'dataset', else 'synthetic', the embedded scene)")
    p.add_argument("--data-dir", type=Path, help="dataset folder (default: datasets/<name>)")
    p.add_argument("--config", type=Path, help="YAML config (e.g. configs/aachen/sift_lecot.yaml)")
    p.add_argument("--matcher", metavar="PRESET", help=config_mod.MATCHER_HELP)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set matcher.ratio_threshold=0.8 (repeatable)")
    p.add_argument("--outputs", type=Path, help="output folder (default: outputs/<dataset>/<matcher>)")
    p.add_argument("--adapt", type=float, metavar="MINUTES", default=None,
                   help="fine-tune the pruner on the map's own database pairs for at most MINUTES before matching the "
                        "queries (config section 'adapt'; loc_pipeline.adapt, docs/usage.md)")
    p.add_argument("--overwrite", action="store_true", help="recompute every stage instead of resuming")
    p.add_argument("--skip-unreadable", action="store_true",
                   help="skip unreadable images with a warning instead of stopping")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic scene (default 0)")
    p.add_argument("--folds", type=int, default=3, help="strecha / middlebury / kitti: number of query folds")
    p.add_argument("--night-queries", type=int, default=None, metavar="SEED",
                   help="strecha / middlebury / kitti / custom with --gt: add a night-like copy of every query "
                        "(dark, uneven light, noise; loc_pipeline.datasets.photometric), scored as 'night'")
    p.add_argument("--images", type=Path, help="custom: image folder")
    p.add_argument("--reference", type=Path, help="custom: COLMAP model of the database images")
    p.add_argument("--queries", type=Path, help="custom: query list with intrinsics")
    p.add_argument("--gt", type=Path, help="ground-truth poses (results format) to evaluate against")
    p.add_argument("--pairs-db", type=Path, help="pairs file for the database (replaces config pairs.db)")
    p.add_argument("--pairs-loc", type=Path, help="pairs / retrieval file for the queries")
    p.add_argument("--submission", type=Path,
                   help="also write a benchmark submission (visuallocalization.net format, every query once)")
    executor.add_arguments(p)
    p.add_argument("--plots", action="store_true", help="write the standard figures as PNG next to the results")
    p.add_argument("--no-report", action="store_true", help="do not write OUTPUTS/report.html (loc_pipeline.report)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def check_weights(matcher: dict) -> None:
    """Refuse a pruner whose weights file is absent, or contradicts the candidates the conf gives it, before any
    stage runs, naming the option that sets it (untrained weights only when asked for:
    ``--set matcher.weights=random``)."""
    import matchers
    from matchers.pruner import BUNDLED, MissingWeightsError, resolve_weights
    if matcher["name"] not in BUNDLED:
        return
    conf = {**matchers.get(matcher["name"]).default_conf, **matcher}
    path = resolve_weights(matcher["name"], conf)
    if path is not None and not path.exists():
        raise MissingWeightsError(
            f"--set matcher.weights: {matcher['name']} has no weights at {path}; pass --set matcher.weights=FILE (an "
            "official model_best.pth or one from matchers.training.train), restore the bundled file, or pass "
            "--set matcher.weights=random to run it untrained on purpose")
    matchers.get(matcher["name"])(conf)  # refuses a conf its weights contradict (candidates, side cues, order)


def run_label(matcher: dict) -> str:
    """The name a run goes by (its default output folder, its table's title): the preset its matcher section is, else
    the matcher module's name and the section's hash, so that a variant never writes into a preset's folder."""
    return config_mod.preset_name(matcher) or f"{matcher['name']}-{config_hash(matcher)[:8]}"


def feature_tag(conf: dict) -> str:
    e = conf["extract"]
    return f"feats-sift-n{e['max_keypoints']}-r{e['resize_max']}-{config_hash(e)[:8]}"


def db_pairs(split: Split, conf: dict, out: Path, features: Path) -> Path:
    c = conf["pairs"]["db"]
    method = c["method"]
    if split.pairs_db is not None or method == "file":
        source = split.pairs_db or c["file"]
        if source is None:
            raise config_mod.ConfigError("config key 'pairs.db.method' is 'file' but 'pairs.db.file' is not set")
        return pairs.from_file(out / "pairs-db.txt", Path(source), known=set(split.db_names))
    if method == "auto":
        method = "exhaustive" if len(split.db_names) <= EXHAUSTIVE_MAX_DB else "poses"
    if method == "exhaustive":
        return pairs.exhaustive(out / "pairs-db.txt", split.db_names)
    if method == "vlad":
        return retrieval.main(features, split.db_names, split.db_names, out / f"pairs-db-vlad{c['num_matched']}.txt",
                              conf["retrieval"], c["num_matched"], out)
    if method == "covisibility":
        return pairs.from_covisibility(out / f"pairs-db-covis{c['num_matched']}.txt", split.reference_model,
                                       c["num_matched"])
    return pairs.from_poses(out / f"pairs-db-poses{c['num_matched']}.txt", split.reference_model, c["num_matched"])


def loc_pairs(split: Split, conf: dict, out: Path, features: Path) -> Path:
    c = conf["pairs"]["loc"]
    qnames = [q for q, _ in split.queries]
    source = split.pairs_loc or c["file"]
    if c["method"] == "file" or (c["method"] == "auto" and source is not None):
        if source is None:
            raise config_mod.ConfigError("config key 'pairs.loc.method' is 'file' but 'pairs.loc.file' is not set")
        return pairs.from_file(out / f"pairs-loc-top{c['num_matched']}.txt", Path(source), qnames, c["num_matched"],
                               known=set(split.db_names) | set(qnames))
    if c["method"] == "vlad":
        return retrieval.main(features, split.db_names, qnames, out / f"pairs-loc-vlad{c['num_matched']}.txt",
                              conf["retrieval"], c["num_matched"], out)
    return pairs.exhaustive(out / "pairs-loc.txt", qnames, split.db_names)


def run_split(split: Split, conf: dict, out: Path, root: Path, overwrite: bool, skip_unreadable: bool,
              timings: dict, memory: dict | None = None) -> dict:
    """All stages of one split; returns its manifest entries."""
    out.mkdir(parents=True, exist_ok=True)
    scene = split.extra.get("scene", split.name.split("/")[0])
    features = root / scene / f"{feature_tag(conf)}.h5" if scene != split.name else out / f"{feature_tag(conf)}.h5"
    tag = match.matcher_tag(conf["matcher"])

    def timed(stage, fn, *args, **kwargs):
        key = f"{split.name}/{stage}" if split.name else stage
        start = time.perf_counter()
        with PeakMemory() as peak:
            result = fn(*args, **kwargs)
        timings[key] = round(time.perf_counter() - start, 3)
        if memory is not None and peak.peak_mib is not None:
            memory[key] = round(peak.peak_mib, 1)
        return result

    names = split.db_names + [q for q, _ in split.queries]
    extract_conf = dict(conf["extract"])
    if extract_conf.pop("backend") == "kornia":
        from . import extract_kornia
        timed("extract", extract_kornia.main, extract_conf, split.image_dir, features, names, overwrite,
              skip_unreadable, conf["device"], executor=conf["executor"])
    else:
        timed("extract", extract.main, extract_conf, split.image_dir, features, names, overwrite, skip_unreadable,
              executor=conf["executor"])
    skipped = features.with_name(features.stem + "_skipped.txt")
    bad: set[str] = set()
    if skipped.exists() and skip_unreadable:
        bad = set(skipped.read_text().split())
        split.db_names = [n for n in split.db_names if n not in bad]
        split.queries = [(q, c) for q, c in split.queries if q not in bad]
    pairs_db = timed("pairs_db", db_pairs, split, conf, out, features)
    intrinsics = split.intrinsics()
    matches_db = timed("match_db", match.main, conf["matcher"], pairs_db, features, out / f"matches-db-{tag}.h5",
                       overwrite, intrinsics, conf["device"], conf["match"]["batch_size"], conf["executor"])
    pairs_q = timed("pairs_loc", loc_pairs, split, conf, out, features)
    entry = {"features": str(features), "pairs_db": str(pairs_db), "matches_db": str(matches_db),
             "pairs_loc": str(pairs_q), "matches_loc": None, "sfm": None, "image_dir": str(split.image_dir),
             "queries": str(write_query_list(out / "queries_with_intrinsics.txt", split.queries))}
    try:
        sfm = timed("triangulate", triangulate.main, out / f"sfm-{tag}", split.reference_model, split.image_dir,
                    pairs_db, features, matches_db, conf["triangulation"], overwrite, bad)
    except triangulate.TriangulationError as err:
        logger.warning("WARNING: %s — every query of %s counts as failed", err, split.name)
        results = localization.write_all_failed(split.queries, out / "results.txt", str(err))
        return {**entry, "results": str(results), "log": str(localization.log_path(results)), "warning": str(err)}
    matcher_loc = conf["matcher"]
    if conf["adapt"]["minutes"] > 0:
        matcher_loc, entry["adapt"] = timed("adapt", adapted_matcher, conf, sfm, split, features, out / f"adapt-{tag}")
    matches_loc = timed("match_loc", match.main, matcher_loc, pairs_q, features,
                        out / f"matches-loc-{match.matcher_tag(matcher_loc)}.h5", overwrite, intrinsics, conf["device"],
                        conf["match"]["batch_size"], conf["executor"])
    results = timed("localize", localization.main, sfm, split.queries, pairs_q, features, matches_loc,
                    out / "results.txt", conf["localization"], overwrite)
    entry.update(matches_loc=str(matches_loc), sfm=str(sfm), results=str(results),
                 log=str(localization.log_path(results)))
    entry["config_hashes"] = {key: h5_config_hash(Path(entry[key]))
                              for key in ("features", "matches_db", "matches_loc")}
    shares = {key: match.network_share(Path(entry[key])) for key in ("matches_db", "matches_loc")}
    if any(shares.values()):
        entry["network_share"] = shares
    return entry


def adapted_matcher(conf: dict, sfm: Path, split: Split, features: Path, workdir: Path) -> tuple[dict, dict]:
    """The matcher section to match the queries with after adapting it to the map ``sfm`` (``loc_pipeline.adapt``),
    and what the manifest records of it; a map too small to adapt is reported by name and runs unadapted."""
    extract_conf = {k: v for k, v in conf["extract"].items() if k != "backend"}
    try:
        report = adapt.adapt_to_map(conf["matcher"], sfm, split.image_dir, features, conf["adapt"], extract_conf,
                                    workdir, conf["extract"]["backend"], conf["device"])
    except adapt.MapTooSmallError as err:
        logger.warning("WARNING: %s — matching %s's queries unadapted", err, split.name or "the")
        return conf["matcher"], {"skipped": str(err)}
    keep = ("kept", "scores", "pairs", "iterations", "train_s", "wall_s", "held_out_images", "control")
    return report["matcher"], {"report": str(workdir / adapt.REPORT), **{k: report[k] for k in keep if k in report}}


def h5_config_hash(path: Path) -> str:
    """The provenance hash an h5 output carries (its 'config_hash' attribute)."""
    with h5py.File(path, "r") as f:
        return str(f.attrs.get("config_hash", ""))


def versions() -> dict:
    import cv2
    import pycolmap
    import torch
    return {"loc_pipeline": __version__, "python": platform.python_version(), "torch": torch.__version__,
            "pycolmap": pycolmap.__version__, "opencv": cv2.__version__, "h5py": h5py.__version__,
            "numpy": np.__version__, "platform": platform.platform()}


def with_night_queries(splits: list[Split], dataset: str, work_dir: Path, seed: int, gt: Path | None) -> list[Split]:
    """Every split with a night-like twin of each query (``datasets.night``); only where GT poses exist."""
    if dataset not in NIGHT_QUERY_DATASETS:
        raise datasets.DatasetError(f"--night-queries: not for dataset '{dataset}' (it has night queries of its own "
                                    f"or no ground truth); use it with {', '.join(NIGHT_QUERY_DATASETS)}")
    if gt is not None:
        poses = read_poses(gt)
        for split in splits:
            split.gt = split.gt or poses
    from .datasets.night import add_night_queries
    return [add_night_queries(split, work_dir, seed) for split in splits]


def run(args: argparse.Namespace) -> dict:
    overrides = [*args.overrides, *([f"adapt.minutes={args.adapt}"] if args.adapt is not None else [])]
    conf = config_mod.load(args.config, overrides, args.matcher)
    executor.apply_arguments(conf, args)
    dataset = args.dataset or conf.get("dataset") or "synthetic"
    check_device(conf["device"], "--set device=")
    check_weights(conf["matcher"])
    if conf["adapt"]["minutes"] > 0:
        adapt.check_matcher(conf["matcher"])
    label = run_label(conf["matcher"]) + (f"-adapt{conf['adapt']['minutes']:g}" if conf["adapt"]["minutes"] > 0 else "")
    out = Path(args.outputs or Path("outputs") / dataset / label)
    with lock.hold(out), executor.session(conf["executor"]):
        return run_locked(args, conf, dataset, out)


def run_locked(args: argparse.Namespace, conf: dict, dataset: str, out: Path) -> dict:
    """The whole job on the output folder ``out``, which this process holds (``lock.hold``)."""
    options = {"seed": args.seed, "folds": args.folds, "images": args.images, "reference": args.reference,
               "build_reference": functools.partial(
                   reconstruct.reference_from_photos, config=conf,
                   features=out / f"{feature_tag(conf)}.h5" if conf["extract"]["backend"] == "opencv" else None),
               "queries": args.queries, "gt": args.gt, "pairs_db": args.pairs_db,
               "pairs_loc": args.pairs_loc or conf["pairs"]["loc"]["file"]}
    start = time.perf_counter()
    splits = datasets.prepare(dataset, out / "derived", args.data_dir, **options)
    if args.night_queries is not None:
        splits = with_night_queries(splits, dataset, out / "derived", args.night_queries, args.gt)
    timings = {"prepare_dataset": round(time.perf_counter() - start, 3)}
    memory: dict[str, float] = {}
    entries, evaluations, tables = {}, {}, []
    all_errors, all_conditions = {}, {}
    for split in splits:
        if args.pairs_db:
            split.pairs_db = args.pairs_db
        if args.pairs_loc:
            split.pairs_loc = args.pairs_loc
        if args.gt and split.gt is None:
            split.gt = read_poses(args.gt)
        thr = evaluate.resolve_thresholds(conf["evaluation"]["thresholds"], split.thresholds)
        split_out = out if len(splits) == 1 else out / split.name
        entries[split.name] = run_split(split, conf, split_out, out, args.overwrite, args.skip_unreadable, timings,
                                        memory)
        if args.submission:
            from .submission import write_submission
            target = args.submission if len(splits) == 1 else args.submission.with_name(
                f"{args.submission.stem}_{split.name.replace('/', '_')}{args.submission.suffix}")
            info = write_submission(target, split, Path(entries[split.name]["results"]))
            entries[split.name]["submission"] = str(target)
            print(f"submission: {info['num_queries']} queries ({info['num_localized']} localized, "
                  f"{info['num_fallback']} with the fallback pose) -> {target}")
        if split.gt:
            ev = evaluate.main(Path(entries[split.name]["results"]), split.gt, split.conditions, thr,
                               split_out / "errors.csv")
            evaluations[split.name] = ev["summary"]
            for q, e in ev["per_query"].items():
                all_errors[f"{split.name}:{q}"] = e
                all_conditions[f"{split.name}:{q}"] = split.conditions.get(q, "all")
            if len(splits) > 1:
                tables.append(evaluate.format_table(ev["summary"], thr, split.name))
    manifest = {"dataset": dataset, "matcher_preset": config_mod.preset_name(conf["matcher"]), "config": conf,
                "versions": versions(), "timings_s": timings, "peak_rss_mib": memory,
                "threads": match.thread_settings(), "config_hash": config_hash(conf), "command": " ".join(sys.argv)}
    if len(splits) == 1:
        manifest.update(next(iter(entries.values())))
    else:
        for key in next(iter(entries.values())):
            manifest[key] = {name: e[key] for name, e in entries.items()}
        if all_errors:
            pooled = evaluate.summarize(all_errors, all_conditions, thr)
            evaluations["pooled"] = pooled
            tables.append(evaluate.format_table(pooled, thr, f"all {len(splits)} splits pooled"))
    if evaluations:
        manifest["evaluation"] = {"thresholds": [list(t) for t in thr], "summary": evaluations}
        if len(splits) == 1:
            tables.append(evaluate.format_table(next(iter(evaluations.values())), thr,
                                                f"{dataset} · {run_label(conf['matcher'])}"))
    atomic_write_json(out / "manifest.json", manifest)
    if tables:
        atomic_write_text(out / "table.md", "\n\n".join(tables) + "\n")
        print("\n\n".join(tables))
    else:
        print(f"No ground truth for {dataset}: poses written to {out}/results.txt")
        for split in splits:
            if split.extra.get("no_gt_message"):
                print(split.extra["no_gt_message"])
    if args.plots:
        from .viz import save_plots
        for path in save_plots(out):
            print(f"plot: {path}")
    if not args.no_report:
        from . import report
        report.after_run(out, splits)
    print(f"\nmanifest: {out / 'manifest.json'}")
    return manifest


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(message)s")
    return errors.exit_status(lambda: run(args), args.verbose)


if __name__ == "__main__":
    sys.exit(main())
