"""Map adaptation's gain against its minutes: one fine-tune cut at each budget, each budget's kept weights re-scored.

``python -m experiments.adapt_minutes --reference MODEL --images DIR --features FEATS --matcher lecot --budgets 1 3
5 10 --workdir W`` splits and dumps the map as ``localize --adapt`` does (``loc_pipeline.adapt.prepare_map``; the
config's ``adapt`` section, ``--set adapt.KEY=VALUE``) and fine-tunes with the stage's arguments, stopping when the
fine-tune's wall time reaches each budget and continuing from its checkpoint (``--resume``) to the next: the best
checkpoint at budget t is the one ``--adapt t`` keeps (same seed, constant rate; each stop validates, as a capped run
does). A budget keeps that checkpoint when it beats the original weights on the fine-tune's own held-out score,
else the original, as the stage does; ``W/budget-T/adapt.json`` records it in the stage's layout, so that
``experiments.adapt_pool`` pools it with other maps. Then every held-out pair is scored with ``--draws`` PROSAC
draws (``--max-pairs``: that many, spread evenly): a row a budget, mAP5° minus the original's and minus NN-ratio's
with the paired 95 % bootstrap interval. A run cut short starts its fine-tune over (its budgets are wall time); the
map's dumps are reused; ``--rescore`` only scores the budgets a finished run wrote.
"""
from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import torch

from loc_pipeline import adapt as stage
from matchers.training.data import read_pairs
from matchers.training.evaluate import evaluate_baseline, evaluate_model, pruner
from matchers.training.intervals import paired_interval, pose_scores

from experiments.adapt_pool import NN_RATIO, spread

def run_budgets(a, budgets: list[float], original_score: float, meta: dict, workdir: Path) -> list[dict]:
    """Fine-tune to each cumulative budget (minutes) in turn; a record a budget of what the stage would keep."""
    from matchers.training import train as train_mod
    from matchers.training.export import export

    if a.out.exists():
        shutil.rmtree(a.out)
    spent, records, summary = 0.0, [], None
    for minutes in budgets:
        if summary is None or minutes - spent / 60.0 > 0:
            a.max_minutes = minutes - spent / 60.0
            summary = train_mod.train(a)
            spent += training_seconds(a.out / "log.csv", summary["wall_s"], a.val_every)
            a.init, a.resume = None, a.out / "checkpoint.pth"  # the next budget continues this fine-tune
        folder = workdir / f"budget-{minutes:g}"
        folder.mkdir(parents=True, exist_ok=True)
        record = {"minutes": minutes, "train_s": round(spent, 1), "iterations": summary["iterations"],
                  "best_checkpoint_score": summary["best_acc"], "score": original_score, "kept": "original"}
        kept = folder / f"{meta['model']}_adapted.pth"
        if summary["best_acc"] > original_score:
            export(a.out / "model_best.pth", kept, {**meta, "adapted": {**meta["adapted"], "minutes": minutes}},
                   fp32=True)
            score = stage.held_out_score(a, kept)
            if score > original_score:
                record.update(score=score, kept="adapted")
        records.append({**record, "weights": str(kept) if record["kept"] == "adapted" else None,
                        "folder": str(folder)})
    return records


def training_seconds(log: Path, wall_s: float, val_every: int) -> float:
    """A fine-tune's wall time less the validation it ran only because it stopped (``log.csv``'s last row, off the
    ``val_every`` grid, logs the time before it): what a continuous run of the stage's cap would have spent by then,
    so that a continued budget trains as long as a capped run."""
    import csv

    with open(log) as f:
        last = list(csv.DictReader(f))[-1]
    return float(last["elapsed_s"]) if int(last["iteration"]) % val_every else wall_s


def written_record(folder: Path) -> dict:
    """A budget's record back from the ``adapt.json`` an earlier run wrote in ``folder`` (``--rescore``)."""
    path = folder / stage.REPORT
    if not path.exists():
        raise SystemExit(f"--rescore: no {path}; run without --rescore first")
    report = json.loads(path.read_text())
    weights = report["matcher"]["weights"] if report["kept"] == "adapted" else None
    return {"minutes": report["minutes"], "train_s": report["train_s"], "iterations": report["iterations"],
            "kept": report["kept"], "score": report["scores"]["adapted"], "weights": weights, "folder": str(folder)}


def budget_report(record: dict, base: dict) -> dict:
    """A budget's ``adapt.json`` in the stage's layout (what ``experiments.adapt_pool`` reads)."""
    matcher = {**base["matcher"], "weights": record["weights"]} if record["kept"] == "adapted" else base["matcher"]
    return {**base, "matcher": matcher, "kept": record["kept"], "iterations": record["iterations"],
            "train_s": record["train_s"], "minutes": record["minutes"],
            "scores": {**base["scores"], "adapted": record["score"]}}


def score_budgets(records: list[dict], preset: str, network: str, original: Path, val: Path, draws: int,
                  max_pairs: int | None = None) -> tuple[dict[str, np.ndarray], dict[float, np.ndarray]]:
    """Per held-out pair (``max_pairs`` of them, spread evenly): the original's and NN-ratio's scores, and each
    budget's kept weights' (one pass a file)."""
    pairs = spread(read_pairs(val), max_pairs)
    cache: dict[str, np.ndarray] = {}

    def score(weights: Path) -> np.ndarray:
        if str(weights) not in cache:
            cache[str(weights)] = pose_scores(evaluate_model(pruner(preset, weights=weights), network, pairs,
                                                             estimator="prosac", draws=draws))
        return cache[str(weights)]

    fixed = {"original": score(original),
             NN_RATIO: pose_scores(evaluate_baseline(pairs, ratio=0.8, mutual=True, estimator="prosac", draws=draws))}
    return fixed, {r["minutes"]: score(Path(r["weights"]) if r["weights"] else original) for r in records}


def budget_table(records: list[dict], fixed: dict[str, np.ndarray], budgets: dict[float, np.ndarray]) -> str:
    """Markdown: a row a budget, mAP5° and its paired differences to the original and to NN-ratio."""
    def diff(a: np.ndarray, b: np.ndarray) -> str:
        d = paired_interval(a, b)
        return f"{100 * d['mean']:+.2f} [{100 * d['lo']:+.2f}, {100 * d['hi']:+.2f}]"

    n = len(fixed["original"])
    lines = [f"original {100 * fixed['original'].mean():.2f}, {NN_RATIO} {100 * fixed[NN_RATIO].mean():.2f} mAP5° "
             f"on {n} held-out pairs", "",
             "| budget (min) | fine-tune s | iterations | kept | mAP5° | − original | − NN-ratio |",
             "|---|---|---|---|---|---|---|"]
    for r in records:
        s = budgets[r["minutes"]]
        lines.append(f"| {r['minutes']:g} | {r['train_s']:.0f} | {r['iterations']} | {r['kept']} | "
                     f"{100 * s.mean():.2f} | {diff(s, fixed['original'])} | {diff(s, fixed[NN_RATIO])} |")
    return "\n".join(lines)


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--reference", type=Path, required=True, help="COLMAP model of the database images, with points")
    p.add_argument("--images", type=Path, required=True, help="image folder the model's names are relative to")
    p.add_argument("--features", type=Path, required=True, help="features.h5 of the map images (a run's)")
    p.add_argument("--matcher", required=True, metavar="PRESET", help="the pruner preset to adapt (lecot, ...)")
    p.add_argument("--budgets", type=float, nargs="+", required=True, help="fine-tune minutes, ascending")
    p.add_argument("--workdir", type=Path, required=True, help="dumps, the fine-tune and a folder a budget")
    p.add_argument("--draws", type=int, default=10, help="PROSAC draws a held-out pair when re-scoring")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. adapt.holdout=0.3 (repeatable)")
    p.add_argument("--max-pairs", type=int, default=None,
                   help="re-score at most this many held-out pairs, spread evenly (a large map has thousands)")
    p.add_argument("--rescore", action="store_true",
                   help="only re-score the budgets an earlier run of this --workdir wrote (W/budget-T/adapt.json)")
    p.add_argument("--threads", type=int, default=None)
    a = p.parse_args(argv)
    if any(b <= 0 for b in a.budgets) or a.budgets != sorted(set(a.budgets)):
        p.error(f"--budgets must be positive and strictly ascending, got {a.budgets}")
    return a


def main(argv=None) -> int:
    import matchers
    from loc_pipeline import config as config_mod
    from loc_pipeline.formats.io import atomic_write_json
    from matchers.pruner import candidate_kind, fitting_preset

    a = parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    conf = config_mod.load(None, [*a.overrides, f"adapt.minutes={a.budgets[-1]}"], a.matcher)
    stage.check_matcher(conf["matcher"])
    extract_conf = {k: v for k, v in conf["extract"].items() if k != "backend"}
    matcher = matchers.get(conf["matcher"]["name"])(conf["matcher"])
    network, kind = conf["matcher"]["name"], candidate_kind(conf["matcher"])
    preset, original, side = fitting_preset(network, kind), Path(matcher.weights_path), list(matcher.side)
    split, train_h5, val_h5, counts = stage.prepare_map(a.reference, a.images, a.features, conf["adapt"],
                                                        extract_conf, conf["extract"]["backend"], "cpu",
                                                        a.workdir / "map")
    names = sorted(v.name for v in split.source.views)
    meta = stage.weights_meta(original, network, kind, side, {
        "from": original.name, "map_images": len(names), "held_out_images": len(split.held_out), "pairs": counts,
        "minutes": a.budgets[-1]}, conf["adapt"])
    if a.rescore:
        records = [written_record(a.workdir / f"budget-{m:g}") for m in a.budgets]
    else:
        t = stage.train_args(preset, kind, side, original, train_h5, val_h5, a.workdir / "run", conf["adapt"],
                             a.budgets[0])
        score0 = stage.held_out_score(t, original)
        records = run_budgets(t, a.budgets, score0, meta, a.workdir)
        base = {"preset": preset, "original_weights": str(original), "held_out_images": split.held_out,
                "map_dir": str(a.workdir / "map"), "map_images": len(names), "pairs": counts,
                "matcher": conf["matcher"],
                "scores": {"metric": "mAP5 (PROSAC) on the held-out map pairs", "original": score0}}
        for r in records:
            atomic_write_json(Path(r["folder"]) / stage.REPORT, budget_report(r, base))
    fixed, scored = score_budgets(records, preset, network, original, val_h5, a.draws, a.max_pairs)
    print(f"\n{a.reference}: {len(names)} database images, {len(split.held_out)} held out; {counts['train']} "
          f"training, {counts['val']} held-out pairs; {a.draws} PROSAC draws a pair\n")
    print(budget_table(records, fixed, scored))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
