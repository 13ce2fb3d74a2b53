"""``python -m loc_pipeline.bench --peer hloc DIR --e2e``: the whole pipeline against hloc's on a Strecha split.

One fold of a Strecha scene (``--scene``, ``--folds``/``--fold``: every K-th photo a query, the rest the posed
database) runs through both pipelines in one process, each stage timed: SIFT extraction, exhaustive database pairs,
NN-ratio matching (ratio 0.8 + mutual check), triangulation of the posed database, exhaustive query-database pairs
and matching, localization. The project runs its defaults (``loc_pipeline.localize.run_split``, OpenCV SIFT at 4096
keypoints); hloc runs ``extract_features`` ``sift`` (pycolmap's DoG with RootSIFT, its SIFT option ``max_num_features`` set to
the same 4096 so both match as many keypoints; hloc's own ``max_keypoints`` fails at this commit, indexing with
``topk``'s tuple), ``pairs_from_exhaustive``, ``match_features`` ``NN-ratio``,
``triangulation`` (its two-view geometries made CALIBRATED, :class:`CalibratedGeometries`, without which
pycolmap 4 triangulates nothing) and ``localize_sfm``, imported from the checkout DIR. The two sides alternate over
``--rounds`` (P H, H P, ...) on fresh folders, so a machine shared with other work disturbs both alike; each side's
poses are evaluated against the ground truth by the same evaluator. Writes ``e2e.json`` and ``e2e.md`` to ``--out``.
"""
from __future__ import annotations

import argparse
import copy
import importlib
import json
import os
import shlex
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import pycolmap
import torch

from .. import config as config_mod, evaluate, match
from ..datasets.base import kfold_localization_splits
from ..datasets.strecha import load_scene
from ..formats.io import write_query_list
from .machine import machine
from .peer import PEER_PACKAGE, git_commit, load_hloc
from .tables import machine_line, markdown_table

DEFAULT_SCENE = Path(__file__).resolve().parents[3] / "shared" / "data" / "strecha" / "fountain-P11"
STAGES = ("extract", "pairs_db", "match_db", "triangulate", "pairs_loc", "match_loc", "localize")


def split_of(scene: Path, folds: int, fold: int, work: Path):
    """Fold ``fold`` of ``folds`` of the Strecha scene: its reference model is written under ``work``."""
    splits = kfold_localization_splits(load_scene(scene), scene.name, scene, work, folds)
    if not 0 <= fold < len(splits):
        raise ValueError(f"--fold {fold}: the scene has folds 0 to {len(splits) - 1}")
    return splits[fold]


def run_project(split, out: Path, keypoints: int) -> tuple[dict, Path]:
    """The project's stages on ``split`` in ``out`` (its default config, NN-ratio); stage seconds, results."""
    from .. import localize
    conf = config_mod.load(None, [f"extract.max_keypoints={keypoints}"])
    timings: dict = {}
    entry = localize.run_split(split, conf, out, out, overwrite=False, skip_unreadable=False, timings=timings)
    return {stage: timings[f"{split.name}/{stage}"] for stage in STAGES}, Path(entry["results"])


def hloc_module(name: str):
    return importlib.import_module(f"{PEER_PACKAGE}.{name}")


class CalibratedGeometries:
    """pycolmap as hloc's ``triangulation`` module sees it, except that a two-view geometry made with inlier
    matches is CALIBRATED: hloc leaves it UNDEFINED, which pycolmap 4 ignores, so that it triangulates no point
    (``loc_pipeline.triangulate``). The shim touches nothing else of hloc."""

    def __getattr__(self, name):
        return getattr(pycolmap, name)

    @staticmethod
    def TwoViewGeometry(**kwargs):  # noqa: N802 (pycolmap's name)
        geometry = pycolmap.TwoViewGeometry(**kwargs)
        if "inlier_matches" in kwargs:
            geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
        return geometry


def run_hloc(split, out: Path, keypoints: int) -> tuple[dict, Path]:
    """hloc's stages on ``split`` in ``out``, as its pipelines chain them; stage seconds, results."""
    extract, match = hloc_module("extract_features"), hloc_module("match_features")
    exhaustive, triangulation = hloc_module("pairs_from_exhaustive"), hloc_module("triangulation")
    triangulation.pycolmap = CalibratedGeometries()
    localize_sfm = hloc_module("localize_sfm")
    out.mkdir(parents=True, exist_ok=True)
    qnames = [q for q, _ in split.queries]
    feature_conf = copy.deepcopy(extract.confs["sift"])
    feature_conf["model"]["options"] = {**hloc_module("extractors.dog").DoG.default_conf["options"],
                                        "max_num_features": keypoints}
    features, timings = out / "features.h5", {}

    def timed(stage, fn, *args, **kwargs):
        start = time.perf_counter()
        result = fn(*args, **kwargs)
        timings[stage] = round(time.perf_counter() - start, 3)
        return result

    timed("extract", extract.main, feature_conf, split.image_dir, image_list=split.db_names + qnames,
          feature_path=features)
    pairs_db = timed("pairs_db", exhaustive.main, out / "pairs-db.txt", image_list=split.db_names) or \
        out / "pairs-db.txt"
    matches_db = out / "matches-db.h5"
    timed("match_db", match.main, match.confs["NN-ratio"], pairs_db, features=features, matches=matches_db)
    sfm = timed("triangulate", triangulation.main, out / "sfm", split.reference_model, split.image_dir, pairs_db,
                features, matches_db)
    pairs_loc = out / "pairs-loc.txt"
    timed("pairs_loc", exhaustive.main, pairs_loc, image_list=qnames, ref_list=split.db_names)
    matches_loc = out / "matches-loc.h5"
    timed("match_loc", match.main, match.confs["NN-ratio"], pairs_loc, features=features, matches=matches_loc)
    queries = write_query_list(out / "queries_with_intrinsics.txt", split.queries)
    results = out / "results.txt"
    timed("localize", localize_sfm.main, sfm, queries, pairs_loc, features, matches_loc, results)
    return timings, results


def accuracy(split, results: Path, out: Path) -> dict:
    """The evaluator's summary of ``results`` on the split's ground truth (recall at each threshold)."""
    ev = evaluate.main(results, split.gt, split.conditions, split.thresholds, out / "errors.csv")
    summary = ev["summary"]["day"]
    return {"recall": summary["recall"], "localized": summary["num_localized"], "queries": summary["num_queries"],
            "median_t": summary["median_t"], "median_R": summary["median_R"]}


def measure(split, out: Path, rounds: int, keypoints: int, log) -> dict:
    """Both pipelines ``rounds`` times each, alternating their order; stage times and accuracy of every run."""
    sides = {"project": run_project, "hloc": run_hloc}
    runs: dict[str, list] = {k: [] for k in sides}
    for r in range(rounds):
        order = list(sides) if r % 2 == 0 else list(sides)[::-1]
        for side in order:
            folder = out / f"round{r}" / side
            start = time.perf_counter()
            timings, results = sides[side](split, folder, keypoints)
            total = time.perf_counter() - start
            runs[side].append({"total_s": round(total, 3), "stages_s": timings,
                               "accuracy": accuracy(split, results, folder)})
            log(f"round {r} {side}: {total:.1f} s " + ", ".join(f"{k} {v:.1f}" for k, v in timings.items()))
    ratio = [p["total_s"] / h["total_s"] for p, h in zip(runs["project"], runs["hloc"])]
    return {"runs": runs, "x_hloc_per_round": ratio, "x_hloc_median": statistics.median(ratio)}


def _format_summary(acc: dict, thresholds) -> str:
    return f"{acc['localized']}/{acc['queries']} localized; " + ", ".join(
        f"{v:.0f}% at ({t} m, {d}°)" for v, (t, d) in zip(acc["recall"], thresholds)) + \
        f"; median {100 * acc['median_t']:.1f} cm, {acc['median_R']:.2f}°"


def markdown(result: dict) -> str:
    """The run as a markdown section for docs/benchmarks.md."""
    r = result["result"]
    lines = [f"## End to end vs hloc, {result['date']}", "", f"`{result['command']}`", "",
             f"{machine_line(result)}; OMP_WAIT_POLICY {result['threads']['omp_wait_policy'] or 'unset'}",
             f"- hloc checkout: `{result['hloc']}` ({result['hloc_commit'] or 'commit unknown'})",
             f"- split: {result['split']}", ""]
    runs = [(i, side, r["runs"][side][i]) for i in range(len(r["x_hloc_per_round"])) for side in ("project", "hloc")]
    lines += markdown_table(["round", "side", "total s", *STAGES, "accuracy"],
                            [[i, side, f"{run['total_s']:.1f}", *(f"{run['stages_s'][s]:.1f}" for s in STAGES),
                              _format_summary(run["accuracy"], result["thresholds"])] for i, side, run in runs])
    lines += ["", f"Project / hloc wall time per round: {', '.join(f'{x:.2f}' for x in r['x_hloc_per_round'])} "
              f"(median **{r['x_hloc_median']:.2f}x**)."]
    return "\n".join(lines) + "\n"


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m loc_pipeline.bench --peer hloc DIR --e2e",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--peer", nargs=2, metavar=("NAME", "DIR"), required=True)
    parser.add_argument("--e2e", action="store_true", required=True)
    parser.add_argument("--scene", type=Path, default=DEFAULT_SCENE,
                        help="a Strecha scene folder (default ../shared/data/strecha/fountain-P11)")
    parser.add_argument("--folds", type=int, default=3, help="every FOLDS-th image a query (default 3)")
    parser.add_argument("--fold", type=int, default=0)
    parser.add_argument("--keypoints", type=int, default=4096, help="SIFT keypoints per image, both sides")
    parser.add_argument("--rounds", type=int, default=2, help="runs of each side, alternating (default 2)")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=Path("outputs") / "bench" / "e2e")
    args = parser.parse_args(argv)
    if args.peer[0] != "hloc":
        parser.error(f"--peer {args.peer[0]}: only hloc is known")
    return args


def main(argv: list[str] | None = None) -> int:
    """Run both pipelines on the split; write ``e2e.json`` and ``e2e.md`` to ``--out``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    checkout = Path(args.peer[1])
    try:
        load_hloc(checkout)
    except (FileNotFoundError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    split = split_of(args.scene, args.folds, args.fold, args.out / "derived")
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
              "command": "python -m loc_pipeline.bench" + "".join(f" {shlex.quote(a)}" for a in argv),
              "machine": machine(torch.device("cpu")), "threads": match.thread_settings(), "hloc": str(checkout),
              "hloc_commit": git_commit(checkout),
              "split": f"{split.name} of {args.scene}: {len(split.db_names)} database images, {len(split.queries)} "
                       f"queries, exhaustive pairs, {args.keypoints} SIFT keypoints, NN-ratio 0.8 + mutual",
              "thresholds": [list(t) for t in split.thresholds]}
    result["result"] = measure(split, args.out, args.rounds, args.keypoints, print)
    result["load_average_end"] = list(os.getloadavg())
    (args.out / "e2e.json").write_text(json.dumps(result, indent=1, default=str))
    text = markdown(result)
    (args.out / "e2e.md").write_text(text)
    print(text)
    return 0
