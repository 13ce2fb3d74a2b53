"""Scale benchmark: time and peak memory of every stage against the map size, local against Ray (docs/scale.md).

``python -m loc_pipeline.bench --scale [--sizes 36 72 144] [--keypoints 1024] [--modes local ray-1 ray-2]``

For each size the embedded town is rendered with that many database images (and a query for every 6 of them,
half day, half night) and the whole job runs as a user would run it at city scale: database pairs from the
poses (20 per image), query pairs from VLAD retrieval (top 10), in one subprocess per mode:

- ``local``: the default executor, torch and OpenCV on 1 thread (the same work as one Ray worker);
- ``ray-K``: ``--executor ray`` on a cluster started on this machine with K CPUs (K workers of 1 thread).

Stage times and the driver's peak resident memory come from each run's manifest; a Ray run's results.txt and h5
files are compared with the local run's. Then the per-item rates at Aachen's settings (4096 keypoints, real
Aachen images when ../shared has them) give the plan for Aachen v1.1.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import json
import os
import shlex
import subprocess
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import torch

from .. import config, extract, match
from ..datasets import synthetic
from .machine import machine
from .tables import markdown_table
from ..formats.io import h5_differences, read_pairs, write_pairs

ROOT = Path(__file__).resolve().parents[2]
SIZES = [36, 72, 144]
MODES = ["local", "ray-1", "ray-2"]
STAGES = ["extract", "pairs_db", "match_db", "triangulate", "pairs_loc", "match_loc", "localize"]
AACHEN_V11 = {"db_images": 6697, "queries": 1015, "db_pairs": 134_000, "loc_pairs": 50_750}
"""Aachen Day-Night v1.1: images, covisibility pairs of the map (20 per image, as hloc builds them) and
retrieval pairs of the queries (top 50)."""
PAPER_LECOT_MS = 74.0
"""LeCoT paper: 74 ms per pair on an RTX 3090 (their figure, not measured here)."""


LOCAL_ENTRY = ("import sys, cv2; cv2.setNumThreads(1); from loc_pipeline.localize import main; "
               "sys.exit(main(sys.argv[1:]))")
"""The localize CLI with OpenCV on one thread, as in a Ray task (torch follows OMP_NUM_THREADS=1)."""


def queries_for(size: int) -> int:
    """Queries of the town with ``size`` database images: one per 6, half day, half night."""
    return 2 * max(2, size // 12)


def scene_for(size: int, work: Path) -> Path:
    half = queries_for(size) // 2
    return synthetic.generate(work / f"town-{size}", seed=0, num_db=size, num_day=half, num_night=half)


def run_mode(scene: Path, out: Path, mode: str, keypoints: int, matcher: str) -> dict:
    """One whole localization run in a subprocess; its manifest, wall time and the command."""
    command = [sys.executable, "-c", LOCAL_ENTRY, "--dataset", "synthetic", "--data-dir", str(scene),
               "--outputs", str(out), "--matcher", matcher, "--set", f"extract.max_keypoints={keypoints}",
               "--set", "pairs.db.method=poses", "--set", "pairs.loc.method=vlad", "--set", "pairs.loc.num_matched=10"]
    if mode.startswith("ray-"):
        command += ["--executor", "ray", "--set", f"executor.local_cpus={int(mode.split('-')[1])}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed ({done.returncode}):\n{done.stderr[-3000:]}")
    manifest = json.loads((out / "manifest.json").read_text())
    return {"wall_s": round(wall, 1), "manifest": manifest,
            "command": "python -m loc_pipeline.localize " + " ".join(shlex.quote(c) for c in command[3:])}


def summarize(size: int, mode: str, run: dict, out: Path, reference: Path | None) -> dict:
    m = run["manifest"]

    def per_stage(values: dict) -> dict:
        return {s: next((v for k, v in values.items() if k == s or k.endswith("/" + s)), None) for s in STAGES}

    row = {"size": size, "mode": mode, "wall_s": run["wall_s"],
           "stages_s": per_stage(m["timings_s"]), "peak_rss_mib": per_stage(m.get("peak_rss_mib", {})),
           "db_pairs": len(read_pairs(Path(m["pairs_db"]))), "loc_pairs": len(read_pairs(Path(m["pairs_loc"]))),
           "summary": m.get("evaluation", {}).get("summary", {}), "command": run["command"]}
    row["stage_total_s"] = round(sum(v for v in row["stages_s"].values() if v), 1)
    if reference is not None:
        same = (out / "results.txt").read_text() == (reference / "results.txt").read_text()
        diffs = []
        for key in ("features", "matches_db", "matches_loc"):
            diffs += h5_differences(Path(m[key]), reference / Path(m[key]).name, limit=3)
        row["identical_to_local"] = same and not diffs
        row["differences"] = diffs
    return row


def rate_matcher(spec: str) -> dict:
    """The matcher section of a ``--rate-matchers`` entry ``PRESET[:KEY=VALUE,...]`` (e.g.
    ``lecot:max_candidates=1024``), validated; a bad preset or key raises ConfigError naming it."""
    name, _, sets = spec.partition(":")
    section = config.matcher_conf(name)
    for assignment in filter(None, sets.split(",")):
        key, eq, value = assignment.partition("=")
        if not eq:
            raise config.ConfigError(f"{spec}: expected KEY=VALUE after ':', got {assignment!r}")
        section[key.strip()] = config.parse_value(value)
    config.resolve_matcher(section)
    return section


def rates_at(keypoints: int, work: Path, images: Path, names: list[str], matchers: list[str]) -> dict:
    """Per-item rates of extraction and of matching with each ``--matcher`` preset of ``matchers`` at Aachen's
    settings, one process, torch on 1 thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        feats = work / f"rates-{keypoints}.h5"
        start = time.perf_counter()
        extract.main({"max_keypoints": keypoints}, images, feats, names)
        out = {"extract_img_per_s": len(names) / (time.perf_counter() - start), "images": len(names)}
        pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
        for name in matchers:
            conf = rate_matcher(name)
            subset = pairs if conf["name"] == "nearest_neighbor" else pairs[:16]
            path = write_pairs(work / f"pairs-{name}.txt", subset)
            start = time.perf_counter()
            match.main(conf, path, feats, work / f"matches-{name}.h5")
            out[f"{name}_pairs_per_s"] = len(subset) / (time.perf_counter() - start)
            out[f"{name}_pairs"] = len(subset)
    finally:
        torch.set_num_threads(threads)
    return out


def plan(rows: list[dict], rates: dict) -> dict:
    """Hours for Aachen v1.1 from the measured rates: one worker, K workers (at the measured 2-worker
    efficiency), and what the GPU figure of the paper would give for LeCoT."""
    largest = max(r["size"] for r in rows)
    one = next(r for r in rows if r["size"] == largest and r["mode"] == "ray-1")
    two = next((r for r in rows if r["size"] == largest and r["mode"] == "ray-2"), None)
    efficiency = (one["stage_total_s"] / (2 * two["stage_total_s"])) if two else None
    a = AACHEN_V11
    tri_per_img = (one["stages_s"]["triangulate"] or 0) / largest
    loc_per_query = (one["stages_s"]["localize"] or 0) / queries_for(largest)
    retrieval_per_img = (one["stages_s"]["pairs_loc"] or 0) / (largest + queries_for(largest))
    hours = {"extract": (a["db_images"] + a["queries"]) / rates["extract_img_per_s"] / 3600}
    for key, per_s in rates.items():
        if key.endswith("_pairs_per_s"):
            hours[f"match ({key[:-len('_pairs_per_s')]})"] = (a["db_pairs"] + a["loc_pairs"]) / per_s / 3600
    hours["retrieval (VLAD + re-rank)"] = retrieval_per_img * (a["db_images"] + a["queries"]) / 3600
    hours["triangulate"] = tri_per_img * a["db_images"] / 3600
    hours["localize"] = loc_per_query * a["queries"] / 3600
    return {"efficiency_2_workers": efficiency, "hours_1_worker": hours,
            "lecot_gpu_paper_hours": (a["db_pairs"] + a["loc_pairs"]) * PAPER_LECOT_MS / 1000 / 3600,
            "triangulate_s_per_db_image": tri_per_img, "localize_s_per_query": loc_per_query}


def _run_cells(r: dict, local_total: dict) -> list:
    """A run's row of the stage table: its seconds per stage, and against the local run of its size."""
    ratio = r["stage_total_s"] / local_total[r["size"]] if r["size"] in local_total else None
    same = "" if r["mode"] == "local" else ("yes" if r.get("identical_to_local") else "**no**")
    return [r["size"], queries_for(r["size"]), r["db_pairs"], r["loc_pairs"], r["mode"],
            *(f"{r['stages_s'][s]:.1f}" if r["stages_s"][s] is not None else "–" for s in STAGES),
            f"{r['stage_total_s']:.1f}", f"{r['wall_s']:.1f}", "" if ratio is None else f"{ratio:.2f}×", same]


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [f"## {result['date']} · {m['cpu']}, {m['logical_cpus']} logical CPUs",
             "", f"`{result['command']}` ({result['seconds'] / 60:.0f} min; load average at the end "
             f"{', '.join(f'{x:.1f}' for x in result['load_average_end'])})", "",
             f"Keypoints {result['keypoints']}, matcher `{result['matcher']}`. Seconds per stage from each run's "
             "manifest; *wall* is the whole subprocess (Ray's start included); memory is the driver's peak RSS "
             "during the stage (Ray workers not included).", ""]
    local_total = {r["size"]: r["stage_total_s"] for r in result["rows"] if r["mode"] == "local"}
    lines += markdown_table(["db images", "queries", "db pairs", "loc pairs", "mode", *STAGES, "stages", "wall",
                             "vs local", "same files"], [_run_cells(r, local_total) for r in result["rows"]])
    lines += ["", "Peak driver RSS (MiB) per stage, local runs:", ""]
    lines += markdown_table(["db images", *STAGES],
                            [[r["size"], *(f"{r['peak_rss_mib'][s]:.0f}" if r["peak_rss_mib"][s] else "–"
                                           for s in STAGES)] for r in result["rows"] if r["mode"] == "local"])
    rates = result["rates"]
    lines += ["", f"Rates at {rates['keypoints']} keypoints on {rates['images']} {rates['source']} "
              "(1 thread): extraction {:.2f} img/s".format(rates["extract_img_per_s"]) +
              "".join(f", {k[:-len('_pairs_per_s')]} {v:.2f} pairs/s" for k, v in rates.items()
                      if k.endswith("_pairs_per_s")) + "."]
    p = result["plan"]
    a = AACHEN_V11
    eff = p["efficiency_2_workers"]
    lines += ["", f"Aachen v1.1 ({a['db_images']} db images, {a['queries']} queries, {a['db_pairs']} + "
              f"{a['loc_pairs']} pairs), hours from these rates; K workers at the measured 2-worker efficiency "
              f"({'–' if eff is None else f'{eff:.2f}'}) assumed to hold:", ""]
    lines += markdown_table(["stage", "1 worker", "2 workers", "8 workers", "32 workers"],
                            [[stage, *(f"{c:.2f}" for c in [h] + [h / (k * (eff or 1.0)) for k in (2, 8, 32)])]
                             for stage, h in p["hours_1_worker"].items()])
    lines += ["", f"LeCoT on one GPU at the paper's 74 ms per pair (RTX 3090, not measured here): "
              f"{p['lecot_gpu_paper_hours']:.1f} h for the matching."]
    return "\n".join(lines) + "\n"


def parse_args(argv):
    p = argparse.ArgumentParser(prog="python -m loc_pipeline.bench --scale", description=__doc__.splitlines()[0])
    p.add_argument("--sizes", type=int, nargs="+", default=SIZES, help="database images of each town")
    p.add_argument("--modes", nargs="+", default=MODES, help="local, ray-1, ray-2, ... (ray-K: K workers)")
    p.add_argument("--keypoints", type=int, default=1024, help="keypoints per image of the scaling runs")
    p.add_argument("--matcher", default="NN-mutual", help="the scaling runs' --matcher preset (default NN-mutual)")
    p.add_argument("--rate-keypoints", type=int, default=4096, help="keypoints of the rates the plan uses")
    p.add_argument("--rate-matchers", nargs="+", default=["NN-ratio", "lecot", "lecot-ratio"],
                   help="--matcher presets whose matching rates the plan uses, each PRESET[:KEY=VALUE,...] (e.g. "
                        "lecot:max_candidates=1024; default NN-ratio lecot lecot-ratio)")
    p.add_argument("--out", type=Path, default=Path("outputs") / "bench_scale",
                   help="folder for scale.json and scale.md, the only files written (default outputs/bench_scale)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if "local" not in args.modes:
        print("error: --modes must include local (the reference of every comparison)", file=sys.stderr)
        return 2
    try:
        config.matcher_conf(args.matcher)
        for spec in args.rate_matchers:
            rate_matcher(spec)
    except config.ConfigError as err:
        print(f"error: --matcher / --rate-matchers: {err}", file=sys.stderr)
        return 2
    started = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(dir=args.out) as tmp:
        work = Path(tmp)
        for size in args.sizes:
            scene = scene_for(size, work)
            for mode in sorted(args.modes, key=lambda m: m != "local"):
                out = work / f"run-{size}-{mode}"
                run = run_mode(scene, out, mode, args.keypoints, args.matcher)
                reference = None if mode == "local" else work / f"run-{size}-local"
                row = summarize(size, mode, run, out, reference)
                rows.append(row)
                print(f"{size} db images, {mode}: stages {row['stage_total_s']:.1f} s, wall {row['wall_s']:.1f} s"
                      + ("" if reference is None else f", identical to local: {row['identical_to_local']}"),
                      flush=True)
        aachen = ROOT.parent / "shared" / "data" / "aachen_sample" / "images_upright"
        if aachen.exists():
            images, source = aachen, "Aachen sample images"
        else:
            images, source = scene_for(args.sizes[0], work) / "images_upright", "embedded-town images"
        names = [n for n in extract.list_images(images) if "night" not in n][:10]
        rates = rates_at(args.rate_keypoints, work, images, names, args.rate_matchers)
        rates.update(keypoints=args.rate_keypoints, source=source)
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
              "command": "python -m loc_pipeline.bench --scale" + "".join(f" {shlex.quote(a)}" for a in argv),
              "machine": machine(torch.device("cpu")), "keypoints": args.keypoints, "matcher": args.matcher,
              "rows": rows, "rates": rates}
    result["plan"] = plan(rows, rates) if any(r["mode"] == "ray-1" for r in rows) else None
    result["load_average_end"] = list(os.getloadavg())
    result["seconds"] = time.perf_counter() - started
    (args.out / "scale.json").write_text(json.dumps(result, indent=1, default=str))
    text = markdown(result) if result["plan"] else json.dumps(rows, indent=1, default=str)
    (args.out / "scale.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
