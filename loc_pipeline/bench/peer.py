"""``python -m loc_pipeline.bench --peer hloc DIR``: the nearest-neighbour kernel against hloc's, on real features.

hloc's ``hloc.matchers.nearest_neighbor.NearestNeighbor`` is imported from the checkout DIR (never installed or
copied here). Every pair of the images' RootSIFT features runs, interleaved in one process, through hloc's
matcher, the project's ``nearest_neighbor`` matcher, the candidate kernel (:func:`matchers.candidates.
nearest_neighbors` with :func:`~matchers.candidates.candidate_mask`) and the fp32 similarity GEMM alone (the floor),
with the same ratio test and mutual check; the matches of every pair must be identical. Wall times are reported
with the process's CPU time, which a machine shared with other work inflates less. Writes ``peer.json`` and
``peer.md`` to ``--out`` (and the extracted features under it, unless ``--features`` is given).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import itertools
import json
import os
import shlex
import statistics
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import h5py
import torch

import matchers
from matchers.candidates import candidate_mask, nearest_neighbors

from .machine import machine
from .tables import machine_line, markdown_table

PEER_PACKAGE = "_peer_hloc"
DEFAULT_IMAGES = Path(__file__).resolve().parents[3] / "shared" / "data" / "strecha" / "fountain-P11" / "images"


def load_hloc(checkout: Path):
    """hloc's ``NearestNeighbor`` class from the checkout ``checkout`` (the folder holding ``hloc/``).

    The package is loaded from its files under a private name, so an installed hloc neither shadows it nor is
    replaced by it.
    """
    package = checkout / "hloc"
    module_file = package / "matchers" / "nearest_neighbor.py"
    if not module_file.is_file():
        raise FileNotFoundError(f"--peer hloc {checkout}: {module_file} not found; give the folder of an hloc "
                                "checkout (github.com/cvg/Hierarchical-Localization)")
    name = PEER_PACKAGE
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, package / "__init__.py",
                                                      submodule_search_locations=[str(package)])
        sys.modules[name] = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(sys.modules[name])
    module = importlib.import_module(f"{name}.matchers.nearest_neighbor")
    if Path(module.__file__).resolve() != module_file.resolve():
        raise ImportError(f"--peer hloc {checkout}: {PEER_PACKAGE} was loaded from {module.__file__} already")
    return module.NearestNeighbor


def features(args, out: Path) -> tuple[Path, list[str]]:
    """The features file to match and its image names: ``--features`` or RootSIFT extracted from ``--images``."""
    if args.features:
        with h5py.File(args.features, "r") as f:
            names = sorted(k for k in f if "descriptors" in f[k])
        return args.features, names[:args.num_images]
    from .. import extract
    images = sorted(p.name for p in args.images.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
    if len(images) < 2:
        raise FileNotFoundError(f"--images {args.images}: fewer than two images")
    names = images[:args.num_images]
    path = out / f"features-{args.keypoints}.h5"
    extract.main({"max_keypoints": args.keypoints}, args.images, path, names)
    return path, names


def contenders(hloc_cls, ratio: float) -> dict:
    """name -> function(desc0, desc1) giving matches0 (or the similarity, for the GEMM floor)."""
    conf = {"ratio_threshold": ratio, "distance_threshold": None, "do_mutual_check": True}
    hloc = hloc_cls(conf).eval()
    ours = matchers.get("nearest_neighbor")(conf).eval()

    def kernel(d0, d1):
        c = nearest_neighbors(d0, d1)
        return torch.where(candidate_mask(c, ratio, None, mutual_check=True), c.matches0, -1)

    return {"gemm": lambda d0, d1: torch.einsum("bdn,bdm->bnm", d0, d1),
            "hloc": lambda d0, d1: hloc({"descriptors0": d0, "descriptors1": d1})["matches0"],
            "matcher": lambda d0, d1: ours({"descriptors0": d0, "descriptors1": d1})["matches0"],
            "kernel": kernel}


def measure(funcs: dict, descriptors: dict, repeats: int, log) -> dict:
    """Interleaved wall times (A, B, C, D, A, B, ...) of every contender on every pair, and the matches check."""
    times = {k: [] for k in funcs}
    cpu = {k: [] for k in funcs}
    ratios = {k: [] for k in funcs if k != "hloc"}
    pairs = list(itertools.combinations(sorted(descriptors), 2))
    identical = {k: 0 for k in funcs if k not in ("hloc", "gemm")}
    with torch.inference_mode():
        for a, b in pairs:
            d0, d1 = descriptors[a], descriptors[b]
            out = {k: f(d0, d1) for k, f in funcs.items()}
            for k in identical:
                identical[k] += bool(torch.equal(out[k], out["hloc"]))
            for _ in range(repeats):
                round_times = {}
                for k, f in funcs.items():
                    t, c = time.perf_counter(), time.process_time()
                    f(d0, d1)
                    round_times[k] = time.perf_counter() - t
                    times[k].append(round_times[k])
                    cpu[k].append(time.process_time() - c)
                for k in ratios:
                    ratios[k].append(round_times[k] / round_times["hloc"])
            log(f"{a} {b}: " + ", ".join(f"{k} {1e3 * statistics.median(v[-repeats:]):.1f} ms" for k, v in
                                          times.items()) + f"; matches {int((out['hloc'] > -1).sum())}")
    return {"pairs": len(pairs), "repeats": repeats,
            "ms_median": {k: 1e3 * statistics.median(v) for k, v in times.items()},
            "ms_min": {k: 1e3 * min(v) for k, v in times.items()},
            "cpu_ms_median": {k: 1e3 * statistics.median(v) for k, v in cpu.items()},
            "x_hloc_median": {k: statistics.median(v) for k, v in ratios.items()},
            "x_gemm_median": {k: statistics.median(v) / statistics.median(times["gemm"]) for k, v in times.items()},
            "identical_pairs": identical}


def markdown(result: dict) -> str:
    """The run as a markdown section for docs/benchmarks.md."""
    r = result["result"]
    lines = [f"## NN kernel vs hloc, {result['date']}", "", f"`{result['command']}`", "", machine_line(result),
             f"- hloc checkout: `{result['hloc']}` ({result['hloc_commit'] or 'commit unknown'})",
             f"- features: {result['features']}; {r['pairs']} pairs x {r['repeats']} interleaved repeats; ratio "
             f"{result['ratio']} + mutual check", ""]
    lines += markdown_table(["contender", "median ms/pair", "min ms/pair", "x hloc (median of per-round ratios)",
                             "x GEMM floor", "CPU ms/pair (all threads)", "pairs with hloc's matches"],
                            [[k, f"{r['ms_median'][k]:.1f}", f"{r['ms_min'][k]:.1f}",
                              f"{r['x_hloc_median'][k]:.2f}" if k in r["x_hloc_median"] else "1",
                              f"{r['x_gemm_median'][k]:.2f}", f"{r['cpu_ms_median'][k]:.1f}",
                              f"{r['identical_pairs'][k]} / {r['pairs']}" if k in r["identical_pairs"] else "–"]
                             for k in r["ms_median"]])
    return "\n".join(lines) + "\n"


def git_commit(path: Path) -> str | None:
    """The checkout's commit, when it is a git work tree."""
    try:
        return subprocess.run(["git", "-C", str(path), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m loc_pipeline.bench --peer hloc DIR",
                                     description=__doc__.splitlines()[0])
    parser.add_argument("--peer", nargs=2, metavar=("NAME", "DIR"), required=True,
                        help="hloc and the folder of its checkout")
    parser.add_argument("--images", type=Path, default=DEFAULT_IMAGES, help="images to extract (default: "
                        "../shared/data/strecha/fountain-P11/images)")
    parser.add_argument("--features", type=Path, help="an existing features file instead of --images")
    parser.add_argument("--num-images", type=int, default=6, help="images used, all pairs of them (default 6)")
    parser.add_argument("--keypoints", type=int, default=4096)
    parser.add_argument("--ratio", type=float, default=0.8)
    parser.add_argument("--repeats", type=int, default=3, help="interleaved rounds per pair")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--out", type=Path, default=Path("outputs") / "bench")
    args = parser.parse_args(argv)
    if args.peer[0] != "hloc":
        parser.error(f"--peer {args.peer[0]}: only hloc is known")
    return args


def main(argv: list[str] | None = None) -> int:
    """Compare the kernels; write ``peer.json`` and ``peer.md`` to ``--out``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    checkout = Path(args.peer[1])
    try:
        hloc_cls = load_hloc(checkout)
    except (FileNotFoundError, ImportError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"),
              "command": "python -m loc_pipeline.bench" + "".join(f" {shlex.quote(a)}" for a in argv),
              "machine": machine(torch.device("cpu")), "hloc": str(checkout), "hloc_commit": git_commit(checkout),
              "ratio": args.ratio}
    path, names = features(args, args.out)
    with h5py.File(path, "r") as f:
        descriptors = {n: torch.from_numpy(f[n]["descriptors"][()]).float()[None] for n in names}
    sizes = sorted(d.shape[-1] for d in descriptors.values())
    result["features"] = f"{len(names)} images of {path}, {sizes[0]}-{sizes[-1]} keypoints"
    result["result"] = measure(contenders(hloc_cls, args.ratio), descriptors, args.repeats, print)
    result["load_average_end"] = list(os.getloadavg())
    (args.out / "peer.json").write_text(json.dumps(result, indent=1, default=str))
    text = markdown(result)
    (args.out / "peer.md").write_text(text)
    print(text)
    identical = result["result"]["identical_pairs"]
    return 0 if all(v == result["result"]["pairs"] for v in identical.values()) else 1
