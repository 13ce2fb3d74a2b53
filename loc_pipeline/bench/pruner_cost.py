"""``python -m loc_pipeline.bench --pruner-cost``: where a pruner's time per pair goes, on real features.

Every pruner preset of ``--matchers`` (bundled weights; by default the pruners' recommended presets ``lecot``,
``oanet``, ``cne`` on the wide candidates with PROSAC, their ``-ratio`` variants on NN-ratio's matches and their
``-paper`` variants on every 1-NN match) runs on real pairs of neighbouring Strecha photos at each ``--keypoints``,
one pair per forward. Each step of
``matchers.pruner.PrunerMatcher._forward`` is timed by wrapping it for the run: the nearest-neighbour kernel, the
candidate rule (``given``), the coordinates' normalization, the side quantities, the network, the decision, and
what is left (gathering the candidates, writing the matches, the rest of ``prune``). The network's FLOPs over
the same call (``kernels.Instrumented``) divided by the fp32 GEMM rate measured at the start are its floor; the
network's floor leaves out the FLOPs of the nearest-neighbour kernel.
Writes ``pruner_cost.json`` and ``pruner_cost.md`` to ``--out`` (and the features under it).
"""
from __future__ import annotations

import argparse
import collections
import contextlib
import itertools
import json
import os
import shlex
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import torch

import matchers
import matchers.pruner as pruner_mod
from matchers.presets import PRUNER_PRESETS

from .kernels import Instrumented, gemm_rate
from .machine import machine
from .peer import DEFAULT_IMAGES
from .tables import machine_line, markdown_table

STEPS = ("nearest_neighbors", "given", "normalize", "quantities", "network", "decide", "other")


@contextlib.contextmanager
def step_timers(model, totals: dict):
    """Adds each step's seconds to ``totals`` while active; every wrapped function is restored after."""
    wrapped = [(pruner_mod, "nearest_neighbors", "nearest_neighbors"),
               (pruner_mod, "normalized_coordinates", "normalize"), (model, "given", "given"),
               (model, "quantities", "quantities"), (model.net, "forward", "network"), (model, "decide", "decide")]
    saved = []
    for owner, attr, step in wrapped:
        original = getattr(owner, attr)
        saved.append((owner, attr, original, attr in vars(owner)))

        def timed(*args, _f=original, _step=step, **kwargs):
            start = time.perf_counter()
            try:
                return _f(*args, **kwargs)
            finally:
                totals[_step] += time.perf_counter() - start
        setattr(owner, attr, timed)
    try:
        yield
    finally:
        for owner, attr, original, own in reversed(saved):
            if own:
                setattr(owner, attr, original)
            else:
                delattr(owner, attr)


def pair_data(features: Path, images: Path, num_pairs: int) -> list[dict]:
    """Matcher inputs of the first ``num_pairs`` pairs of photos at most two apart, with their intrinsics."""
    from ..datasets.strecha import load_scene
    from ..match import FeatureCache, pair_inputs
    calibration = {name.split("/")[-1]: cam.calibration_matrix() for name, cam, _ in load_scene(images.parent)}
    cache = FeatureCache(features)
    names = sorted(cache.file.keys())
    pairs = [(a, b) for (i, a), (j, b) in itertools.combinations(enumerate(names), 2) if j - i <= 2][:num_pairs]
    data = [pair_inputs(cache(a), cache(b), calibration[a], calibration[b]) for a, b in pairs]
    cache.close()
    return data


def measure_one(name: str, data: list[dict], repeats: int, floor_rate: float) -> dict:
    """Time per pair and per step of pruner preset ``name`` over the pairs ``data``."""
    model = matchers.build(name)
    counts = [int(model.given(pruner_mod.nearest_neighbors(d["descriptors0"], d["descriptors1"])).sum())
              for d in data]
    instrumented = Instrumented(torch.device("cpu"))
    flops = statistics.mean(instrumented(lambda: model(d))[0] for d in data)
    net_flops = flops - statistics.mean(
        instrumented(lambda: pruner_mod.nearest_neighbors(d["descriptors0"], d["descriptors1"]))[0] for d in data)
    totals: dict = collections.defaultdict(float)
    total = 0.0
    with step_timers(model, totals):
        for _ in range(repeats):
            for d in data:
                start = time.perf_counter()
                model(d)
                total += time.perf_counter() - start
    calls = repeats * len(data)
    totals["other"] = total - sum(totals.values())
    ms = 1e3 * total / calls
    floor_ms = 1e3 * flops / floor_rate
    return {"matcher": name, "kind": pruner_mod.candidate_kind(model.conf), "candidates_mean": statistics.mean(counts),
            "candidates_range": [min(counts), max(counts)], "ms_per_pair": ms,
            "steps_ms": {s: 1e3 * totals[s] / calls for s in STEPS}, "gflop_per_pair": flops / 1e9,
            "floor_ms": floor_ms, "x_floor": ms / floor_ms if floor_ms else None,
            "network_floor_ms": 1e3 * net_flops / floor_rate,
            "network_x_floor": totals["network"] / calls / (net_flops / floor_rate) if net_flops else None}


def markdown(result: dict) -> str:
    """The run as a markdown section for docs/benchmarks.md."""
    lines = [f"## Pruner cost per pair on real features, {result['date']}", "", f"`{result['command']}`", "",
             f"{machine_line(result)}; GEMM floor rate {result['gemm']['best_flops'] / 1e9:.1f} GFLOP/s; "
             f"OMP_WAIT_POLICY {os.environ.get('OMP_WAIT_POLICY') or 'unset'}",
             f"- {result['pairs']} pairs of {result['images']}, x {result['repeats']} repeats, one pair per forward", ""]
    lines += markdown_table(["keypoints", "matcher", "candidates", "mean (range)", "ms/pair", "x floor (all / network)",
                             *(f"{s} ms" for s in STEPS)],
                            [[r["keypoints"], r["matcher"], r["kind"],
                              f"{r['candidates_mean']:.0f} ({r['candidates_range'][0]}-{r['candidates_range'][1]})",
                              f"{r['ms_per_pair']:.1f}", f"{r['x_floor']:.2f} / {r['network_x_floor']:.2f}",
                              *(f"{r['steps_ms'][s]:.1f}" for s in STEPS)] for r in result["rows"]])
    return "\n".join(lines) + "\n"


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m loc_pipeline.bench --pruner-cost",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=Path, default=DEFAULT_IMAGES,
                        help="a Strecha scene's images/ (default ../shared/data/strecha/fountain-P11/images)")
    parser.add_argument("--keypoints", type=int, nargs="+", default=[1024, 4096])
    parser.add_argument("--matchers", nargs="+", default=list(PRUNER_PRESETS), choices=PRUNER_PRESETS, metavar="PRESET",
                        help="pruner presets (default: " + " ".join(PRUNER_PRESETS) + ")")
    parser.add_argument("--pairs", type=int, default=4)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=Path("outputs") / "bench" / "pruner_cost")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    """Measure; write ``pruner_cost.json`` and ``pruner_cost.md`` to ``--out``."""
    from .. import extract
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
              "command": "python -m loc_pipeline.bench --pruner-cost" + "".join(f" {shlex.quote(a)}" for a in argv),
              "machine": machine(torch.device("cpu")), "images": str(args.images), "pairs": args.pairs,
              "repeats": args.repeats, "rows": []}
    result["gemm"] = gemm_rate(torch.device("cpu"), [(2048, 2048, 2048), (4096, 128, 384)], 5)
    names = sorted(p.name for p in args.images.iterdir() if p.suffix.lower() in (".jpg", ".png"))
    text = write(result, args.out)
    for keypoints in args.keypoints:
        features = extract.main({"max_keypoints": keypoints}, args.images, args.out / f"features-{keypoints}.h5",
                                names)
        data = pair_data(features, args.images, args.pairs)
        for name in args.matchers:
            row = {"keypoints": keypoints, **measure_one(name, data, args.repeats, result["gemm"]["best_flops"])}
            result["rows"].append(row)
            print(f"{keypoints} {name}: {row['candidates_mean']:.0f} candidates, {row['ms_per_pair']:.1f} ms "
                  f"per pair, network {row['steps_ms']['network']:.1f} ms", flush=True)
            text = write(result, args.out)
    print(text)
    return 0


def write(result: dict, out: Path) -> str:
    """``pruner_cost.json`` and ``pruner_cost.md`` of the rows so far (a long run keeps what it measured)."""
    result["load_average_end"] = list(os.getloadavg())
    (out / "pruner_cost.json").write_text(json.dumps(result, indent=1, default=str))
    text = markdown(result)
    (out / "pruner_cost.md").write_text(text)
    return text
