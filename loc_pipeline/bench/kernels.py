"""Benchmarks: time and peak memory of matcher presets and of the match stage, against the machine's GEMM floor.

The rows are presets (:data:`MATCHERS`): hloc's NN-mutual and the pruners under the papers' protocol (``lecot-paper``
etc.: every 1-NN match of synthetic pairs of N keypoints, the bundled weights, no post-step).

``python -m loc_pipeline.bench [--device cpu|cuda] [--out DIR] [--sizes 512 1000 2000 4096 8192] [--quick]``
writes ``bench.json`` and ``bench.md`` to ``--out`` (nothing else). The floor of a model is its FLOPs (FlopCounterMode, with
the CPU flash-attention kernel added) divided by the best fp32 ``torch.matmul`` rate measured in the same run.
Peak memory on CPU is the high-water mark of torch allocations, summed from ``torch.profiler`` memory events
(scratch of MKL/oneDNN outside torch's allocator is not seen); on CUDA ``torch.cuda.max_memory_allocated``.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import json
import os
import shlex
import statistics
import sys
import tempfile
import time
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

import matchers
from matchers.base import DeviceError, check_device
from matchers.candidates import nearest_neighbors
from matchers.protocol import RANSAC_THRESHOLD
from matchers.pruner import ransac_filter

from .. import match as match_stage
from .machine import machine, synchronize
from .tables import loads, markdown_table
from ..formats.io import write_pairs

MATCHERS = ["NN-mutual", "cne-paper", "oanet-paper", "lecot-paper"]
"""The presets timed by default: hloc's NN-mutual and the pruners under the papers' protocol (every 1-NN match of the
N keypoints, their bundled weights, no post-step), so that N keypoints are N candidates."""
BENCH_PRESETS = ("NN-ratio", "NN-mutual", "lecot-paper", "oanet-paper", "cne-paper", "lecot-ratio", "oanet-ratio",
                 "cne-ratio")
"""The presets ``--matchers`` takes: those whose inputs the synthetic pairs hold (no scales or orientations)."""
PROFILED = "lecot-paper"
"""The preset whose time is broken down by op and by thread count."""
SIZES = [512, 1000, 2000, 4096, 8192]
IMAGE_SIZE = (1536.0, 1024.0)
FOCAL = 1200.0
INLIER_RATIO = 0.3


def gemm_rate(device: torch.device, shapes: list[tuple[int, int, int]], repeats: int) -> dict:
    """Best-of-``repeats`` fp32 ``torch.matmul`` rate (FLOP/s) for each (M, K, N); ``best`` is the floor's rate."""
    rates = {}
    for m, k, n in shapes:
        a = torch.randn(m, k, device=device)
        b = torch.randn(k, n, device=device)
        torch.matmul(a, b)
        synchronize(device)
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            torch.matmul(a, b)
            synchronize(device)
            best = min(best, time.perf_counter() - t)
        rates[f"{m}x{k}x{n}"] = 2 * m * k * n / best
    return {"rates_flops": rates, "best_flops": max(rates.values())}


def _sdpa_flops(q, k, v, *args, out_shape=None, **kwargs) -> int:
    b, h, n, d = q
    return 2 * b * h * n * k[2] * d + 2 * b * h * n * k[2] * v[3]


def _flop_mapping() -> dict:
    ops = [getattr(torch.ops.aten, name, None) for name in ("_scaled_dot_product_flash_attention_for_cpu",)]
    return {op: _sdpa_flops for op in ops if op is not None}


class Instrumented:
    """Counts FLOPs and the peak of torch allocations of one call (profiler events on CPU, CUDA stats on GPU)."""

    def __init__(self, device: torch.device):
        self.device = device

    def __call__(self, fn) -> tuple[int, int, object]:
        counter = FlopCounterMode(display=False, custom_mapping=_flop_mapping())
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)
            torch.cuda.reset_peak_memory_stats(self.device)
            base = torch.cuda.memory_allocated(self.device)
            with counter:
                out = fn()
            torch.cuda.synchronize(self.device)
            return counter.get_total_flops(), torch.cuda.max_memory_allocated(self.device) - base, out
        with profile(activities=[ProfilerActivity.CPU], profile_memory=True) as prof, counter:
            out = fn()
        events = sorted((e.start_ns(), e.nbytes()) for e in prof.profiler.kineto_results.events()
                        if e.name() == "[memory]" and e.device_type() == torch.autograd.DeviceType.CPU)
        level = peak = 0
        for _, nbytes in events:
            level += nbytes
            peak = max(peak, level)
        return counter.get_total_flops(), peak, out


def timed(fn, device: torch.device, repeats: int, budget_s: float) -> list[float]:
    """Wall times of ``fn``: at least one call, at most ``repeats``, stopping once ``budget_s`` is spent."""
    times: list[float] = []
    while len(times) < repeats and (not times or sum(times) < budget_s):
        synchronize(device)
        t = time.perf_counter()
        fn()
        synchronize(device)
        times.append(time.perf_counter() - t)
    return times


def two_view_pair(n: int, seed: int, inlier_ratio: float = INLIER_RATIO) -> dict[str, np.ndarray]:
    """A synthetic calibrated pair: ``n`` keypoints per image, 1-NN descriptors, ``inlier_ratio`` true matches."""
    rng = np.random.default_rng(seed)
    w, h = IMAGE_SIZE
    K = np.array([[FOCAL, 0, (w - 1) / 2], [0, FOCAL, (h - 1) / 2], [0, 0, 1]])
    angle = np.deg2rad(10.0)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    t = np.array([-1.0, 0.05, 0.2])
    kp0, kp1 = np.zeros((0, 2)), np.zeros((0, 2))
    while len(kp0) < n:
        X = np.stack([rng.uniform(-6, 6, 4 * n), rng.uniform(-4, 4, 4 * n), rng.uniform(8, 20, 4 * n)], 1)
        p0 = X @ K.T
        p1 = (X @ R.T + t) @ K.T
        p0, p1 = p0[:, :2] / p0[:, 2:], p1[:, :2] / p1[:, 2:]
        ok = np.all((p0 >= 0) & (p0 < [w, h]) & (p1 >= 0) & (p1 < [w, h]), axis=1)
        kp0, kp1 = np.concatenate([kp0, p0[ok]]), np.concatenate([kp1, p1[ok]])
    kp0, kp1 = kp0[:n], kp1[:n] + rng.normal(0, 0.5, (n, 2))
    inlier = rng.random(n) < inlier_ratio
    kp1[~inlier] = rng.uniform([0, 0], [w, h], ((~inlier).sum(), 2))
    desc0 = rng.normal(size=(128, n))
    desc0 /= np.linalg.norm(desc0, axis=0)
    desc1 = desc0 + rng.normal(0, 0.02, (128, n))
    desc1 /= np.linalg.norm(desc1, axis=0)
    return {"keypoints0": kp0.astype(np.float32), "keypoints1": kp1.clip([0, 0], [w - 1, h - 1]).astype(np.float32),
            "descriptors0": desc0.astype(np.float32), "descriptors1": desc1.astype(np.float32),
            "K": K.astype(np.float32), "inlier": inlier}


def matcher_inputs(pairs: list[dict], device: torch.device) -> dict:
    """The batched matcher input of equal-size synthetic pairs, with their intrinsics."""
    def stack(key):
        return torch.from_numpy(np.stack([p[key] for p in pairs])).to(device)
    b = len(pairs)
    return {"keypoints0": stack("keypoints0"), "keypoints1": stack("keypoints1"),
            "descriptors0": stack("descriptors0"), "descriptors1": stack("descriptors1"),
            "K0": stack("K"), "K1": stack("K"),
            "image_size0": torch.tensor([IMAGE_SIZE] * b), "image_size1": torch.tensor([IMAGE_SIZE] * b)}


def build(name: str, device: torch.device):
    """The matcher of preset ``name`` on ``device``."""
    return matchers.build(name).to(device)


def batch_for(n: int, quick: bool) -> int:
    """Pairs per batched forward at ``n`` correspondences: 8 up to 2000, fewer above (16384 points in all)."""
    return 2 if quick else max(2, min(8, 16384 // n))


def bench_matchers(names, sizes, device, floor_rate, repeats, budget_s, quick, log) -> list[dict]:
    """ms per pair, FLOPs, floor multiple and peak memory of every matcher, one pair per forward and batched."""
    rows = []
    instrumented = Instrumented(device)
    for name in names:
        model = build(name, device)
        for n in sizes:
            row = {"matcher": name, "n": n}
            for mode, b in (("single", 1), ("batched", batch_for(n, quick))):
                data = matcher_inputs([two_view_pair(n, seed) for seed in range(b)], device)
                t0 = time.perf_counter()
                flops, peak, out = instrumented(lambda: model(data))
                if time.perf_counter() - t0 < budget_s / 2:
                    model(data)
                times = timed(lambda: model(data), device, repeats, budget_s)
                ms = 1e3 * min(times) / b
                floor_ms = 1e3 * flops / b / floor_rate
                row[mode] = {"batch": b, "ms_per_pair": ms, "ms_per_pair_median": 1e3 * statistics.median(times) / b,
                             "repeats": len(times), "gflop_per_pair": flops / b / 1e9, "floor_ms": floor_ms,
                             "x_floor": ms / floor_ms if floor_ms else None, "peak_mib": peak / 2**20,
                             "matches_per_pair": float((out["matches0"] > -1).sum()) / b}
            if hasattr(model, "net"):
                xs = torch.rand(1, 1, n, 4, device=device) - 0.5
                with torch.no_grad():
                    row["net_peak_mib"] = instrumented(lambda: model.net(xs))[1] / 2**20
            rows.append(row)
            log(f"{name:>16} N={n:<5} {row['single']['ms_per_pair']:9.1f} ms/pair "
                f"({row['single']['x_floor'] or 0:.2f}x floor), batched x{row['batched']['batch']}: "
                f"{row['batched']['ms_per_pair']:9.1f} ms/pair, peak {row['single']['peak_mib']:.0f} MiB")
        del model
    return rows


def bench_ransac(sizes, repeats, budget_s, log) -> list[dict]:
    """OpenCV and pycolmap essential-matrix RANSAC on the 1-NN candidates of the same synthetic pairs."""
    rows = []
    for n in sizes:
        pair = two_view_pair(n, 0)
        data = matcher_inputs([pair], torch.device("cpu"))
        nn = nearest_neighbors(data["descriptors0"], data["descriptors1"]).matches0[0].numpy()
        K = pair["K"].astype(np.float64)
        x0 = (pair["keypoints0"] - K[:2, 2]) / FOCAL
        x1 = (pair["keypoints1"][nn] - K[:2, 2]) / FOCAL
        true = pair["inlier"] & (nn == np.arange(n))
        for method in ("opencv", "pycolmap"):
            try:
                ransac_filter(x0[:16], x1[:16], method, RANSAC_THRESHOLD)
            except ImportError:
                continue
            keep = None

            def run():
                nonlocal keep
                keep = ransac_filter(x0, x1, method, RANSAC_THRESHOLD)
            times = timed(run, torch.device("cpu"), repeats, budget_s)
            rows.append({"method": method, "n": n, "ms": 1e3 * min(times), "repeats": len(times),
                         "inliers": int(keep.sum()), "true_inliers": int(true.sum()),
                         "true_found": int((keep & true).sum())})
            log(f"{'ransac ' + method:>16} N={n:<5} {rows[-1]['ms']:9.1f} ms, {rows[-1]['inliers']} inliers "
                f"({rows[-1]['true_found']}/{rows[-1]['true_inliers']} true)")
    return rows


def stage_inputs(work: Path, quick: bool, keypoints: int) -> tuple[Path, list[tuple[str, str]], str]:
    """Features and pairs for the match-stage benchmark.

    The embedded scene (``datasets.synthetic``, seed 0): SIFT on its 20 queries and the db images, each query paired
    with its 3 most covisible db images (``scene.json``), as localization would match them. ``--quick`` uses random
    features on 4 images instead.
    """
    path = work / "features.h5"
    if not quick:
        import json

        from .. import extract
        from ..datasets import synthetic

        root = synthetic.generate(work / "embedded_scene", seed=0)
        overlap = json.loads((root / "scene.json").read_text())["query_overlap"]
        pairs = [(q, db) for q, entry in sorted(overlap.items()) for db, _ in entry["covisible"][:3]]
        names = sorted({n for pair in pairs for n in pair})
        extract.main({"max_keypoints": keypoints}, root / "images_upright", path, names)
        return path, pairs, (f"SIFT (max {keypoints}) on the embedded scene: {len(overlap)} queries x their 3 most "
                             f"covisible db images")
    rng = np.random.default_rng(0)
    names = [f"random/{i:04d}.jpg" for i in range(4)]
    with h5py.File(path, "w") as f:
        for name in names:
            g = f.create_group(name)
            desc = rng.normal(size=(128, keypoints)).astype(np.float32)
            g["descriptors"] = desc / np.linalg.norm(desc, axis=0)
            g["keypoints"] = (rng.random((keypoints, 2)) * IMAGE_SIZE).astype(np.float32)
            g["scores"] = rng.random(keypoints).astype(np.float32)
            g["image_size"] = np.array(IMAGE_SIZE, np.int64)
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1:]]
    return path, pairs, f"random features ({keypoints} per image, {len(names)} images; --quick)"


def read_matches(path: Path, key: str = "matches0") -> dict[str, np.ndarray]:
    """Every pair's ``matches0`` (or ``matching_scores0``) of a matches file, by h5 path."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, v: out.__setitem__(k, v[()]) if k.endswith(f"/{key}") else None)
    return out


def flip_margin(one: dict, many: dict, scores_one: dict, scores_many: dict) -> float:
    """Largest distance from 0.5 (every pruner's decision boundary) of the kept side's score where decisions differ.

    A flip from rounding keeps a candidate whose score is near 0.5; 0.0 when nothing differs.
    """
    worst = 0.0
    for k, m1 in one.items():
        m2 = many.get(k)
        if m2 is None or m2.shape != m1.shape:
            continue
        differ = m1 != m2
        if differ.any():
            key = k.replace("matches0", "matching_scores0")
            s1, s2 = scores_one[key], scores_many[key]
            kept = np.where(m1[differ] > -1, s1[differ], s2[differ])
            worst = max(worst, float(np.abs(kept - 0.5).max()))
    return worst


def bench_match_stage(names, work: Path, quick: bool, keypoints: int, batch_size: int, repeats: int,
                      device: torch.device, log) -> dict:
    """End-to-end pairs/s of ``match.main`` (h5 read to h5 write), one pair at a time vs batched."""
    features, pairs, source = stage_inputs(work, quick, keypoints)
    pairs_path = write_pairs(work / "pairs.txt", pairs)
    rows = []
    for name in names:
        conf = matchers.section(name)
        best = {}
        for _ in range(repeats):
            for b in (1, batch_size):
                out = work / f"matches-{name}-{b}.h5"
                torch.manual_seed(0)
                t = time.perf_counter()
                match_stage.main(conf, pairs_path, features, out, overwrite=True, device=str(device), batch_size=b)
                best[b] = min(best.get(b, float("inf")), time.perf_counter() - t)
        files = (work / f"matches-{name}-1.h5", work / f"matches-{name}-{batch_size}.h5")
        one, many = (read_matches(f) for f in files)
        equal = one.keys() == many.keys() and all(np.array_equal(one[k], many[k]) for k in one)
        differing = sum(int((one[k] != many[k]).sum()) for k in one if k in many and one[k].shape == many[k].shape)
        margin = flip_margin(one, many, *(read_matches(f, "matching_scores0") for f in files))
        row = {"matcher": name, "pairs": len(pairs), "pairs_per_s_single": len(pairs) / best[1],
               "pairs_per_s_batched": len(pairs) / best[batch_size], "batch_size": batch_size,
               "speedup": best[1] / best[batch_size], "same_matches0": equal, "matches0_differing": differing,
               "flip_max_distance_from_0.5": margin,
               "matches0_entries": sum(len(m) for m in one.values()),
               "matches_per_pair": float(sum((m > -1).sum() for m in one.values())) / len(pairs)}
        rows.append(row)
        log(f"{'match stage ' + name:>28}: {row['pairs_per_s_single']:.2f} -> {row['pairs_per_s_batched']:.2f} "
            f"pairs/s (x{row['speedup']:.2f}), same matches0: {equal}")
    return {"features": source, "keypoints": keypoints, "rows": rows}


def lecot_profile(n: int, device: torch.device, top: int = 8) -> list[dict]:
    """Where LeCoT's time goes at ``n``: the ops with the most self time in one forward (torch.profiler)."""
    model = build(PROFILED, device)
    data = matcher_inputs([two_view_pair(n, 0)], device)
    model(data)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities) as prof:
        model(data)
    averages = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in averages)
    ranked = sorted(averages, key=lambda e: e.self_cpu_time_total, reverse=True)[:top]
    return [{"op": e.key, "calls": e.count, "self_ms": e.self_cpu_time_total / 1e3,
             "share": e.self_cpu_time_total / total} for e in ranked]


def thread_scaling(n: int, device: torch.device, quick: bool, log) -> list[dict]:
    """LeCoT at ``n`` and the GEMM rate with 1 thread and with the run's thread count (CPU only)."""
    if device.type != "cpu":
        return []
    threads = torch.get_num_threads()
    model = build(PROFILED, device)
    data = matcher_inputs([two_view_pair(n, 0)], device)
    with FlopCounterMode(display=False, custom_mapping=_flop_mapping()) as counter:
        model(data)
    rows = []
    try:
        for t in sorted({1, threads}):
            torch.set_num_threads(t)
            rate = gemm_rate(device, [(256, 256, 256)] if quick else [(2048, 2048, 2048)], 2 if quick else 5)
            model(data)
            ms = 1e3 * min(timed(lambda: model(data), device, 1 if quick else 3, 0.0))
            floor_ms = 1e3 * counter.get_total_flops() / rate["best_flops"]
            rows.append({"threads": t, "gemm_gflops": rate["best_flops"] / 1e9, "lecot_ms": ms,
                         "x_floor": ms / floor_ms})
            log(f"threads {t}: GEMM {rows[-1]['gemm_gflops']:.1f} GFLOP/s, lecot N={n} {ms:.1f} ms "
                f"({rows[-1]['x_floor']:.2f}x its floor at this rate)")
    finally:
        torch.set_num_threads(threads)
    return rows


def _fmt(value, digits=1) -> str:
    return "–" if value is None else f"{value:.{digits}f}"


def markdown(result: dict) -> str:
    """The run as a markdown section (machine, command, tables, targets)."""
    m = result["machine"]
    g = result["gemm"]
    lines = [f"## Run {result['date']}", "",
             f"`{result['command']}`", "",
             f"- machine: {m['cpu']}, {m['logical_cpus']} logical CPUs, device `{m['device']}`"
             + (f" ({m['gpu']})" if m.get("gpu") else "") + f", torch {m['torch']} with {m['threads']} threads, "
             f"pycolmap {m['pycolmap']}, OpenCV {m['opencv']}, Python {m['python']}",
             f"- load average at start / end: {loads(m['load_average'])} / {loads(result['load_average_end'])}",
             "- GEMM (fp32 `torch.matmul`, best of " + str(result["gemm_repeats"]) + "): "
             + ", ".join(f"{k}: {v / 1e9:.1f} GFLOP/s" for k, v in g["rates_flops"].items())
             + f"; floor rate = best = **{g['best_flops'] / 1e9:.1f} GFLOP/s**",
             f"- peak memory: {result['memory_method']}",
             f"- synthetic pairs: {IMAGE_SIZE[0]:.0f}x{IMAGE_SIZE[1]:.0f}, f = {FOCAL:.0f} px, "
             f"{INLIER_RATIO:.0%} inliers, descriptors make the 1-NN candidate the true one; K given; "
             "the pruners run their bundled weights", "",
             "### Matchers (N keypoints per image = N candidates)", ""]
    lines += markdown_table(["matcher", "N", "ms/pair, 1 per forward", "ms/pair, batched (B)", "GFLOP/pair",
                             "floor ms", "x floor (1 / B)", "peak MiB (1 / B)", "net MiB"],
                            [_matcher_cells(r) for r in result["matchers"]])
    lines += ["", "### Classical reference: essential-matrix RANSAC on the same 1-NN candidates", "",
              f"`matchers.pruner.ransac_filter`, threshold {RANSAC_THRESHOLD} (calibrated units, "
              f"{RANSAC_THRESHOLD * FOCAL:.1f} px); OpenCV `findEssentialMat` (prob 0.999, its default "
              "1000 iterations), pycolmap `estimate_essential_matrix` (default RANSACOptions).", ""]
    lines += markdown_table(["method", "N", "ms", "inliers", "true inliers found"],
                            [[r["method"], r["n"], _fmt(r["ms"]), r["inliers"],
                              f"{r['true_found']} / {r['true_inliers']}"] for r in result.get("ransac", [])])
    s = result.get("match_stage", {"features": "not run (--matchers-only)", "rows": []})
    lines += ["", f"### Match stage end to end (`match.main`, h5 read to h5 write): {s['features']}, "
              f"all {s['rows'][0]['pairs'] if s['rows'] else 0} pairs", ""]
    lines += markdown_table(["matcher", "pairs/s, 1 pair at a time", "pairs/s, batched (batch_size)", "speed-up",
                             "same matches0", "matches/pair"], [_match_stage_cells(r) for r in s["rows"]])
    if result.get("lecot_profile"):
        lines += ["", f"### Where LeCoT's time goes (N = {result['lecot_profile_n']}, torch.profiler self time)", ""]
        lines += markdown_table(["op", "calls", "self ms", "share"],
                                [[f"`{p['op']}`", p["calls"], _fmt(p["self_ms"]), f"{p['share']:.0%}"]
                                 for p in result["lecot_profile"]])
    if result.get("thread_scaling"):
        lines += ["", f"### Threads (LeCoT N = {result['lecot_profile_n']}; floor from the 2048³ GEMM rate at each "
                  "thread count)", ""]
        lines += markdown_table(["threads", "GEMM GFLOP/s", "LeCoT ms", "x floor"],
                                [[r["threads"], _fmt(r["gemm_gflops"]), _fmt(r["lecot_ms"]), _fmt(r["x_floor"], 2)]
                                 for r in result["thread_scaling"]])
    if result.get("targets"):
        lines += ["", "### Targets", ""]
        lines += markdown_table(["target", "measured", "met"], [[t["target"], t["measured"],
                                                                 "yes" if t["met"] else "**no**"]
                                                                for t in result["targets"]])
    return "\n".join(lines) + "\n"


def _matcher_cells(r: dict) -> list[str]:
    """A matcher's row of the matchers table: one pair per forward, then batched (``/`` between the two)."""
    s, b = r["single"], r["batched"]
    return [r["matcher"], r["n"], _fmt(s["ms_per_pair"]), f"{_fmt(b['ms_per_pair'])} ({b['batch']})",
            _fmt(s["gflop_per_pair"], 2), _fmt(s["floor_ms"]), f"{_fmt(s['x_floor'], 2)} / {_fmt(b['x_floor'], 2)}",
            f"{_fmt(s['peak_mib'])} / {_fmt(b['peak_mib'])}", _fmt(r.get("net_peak_mib"))]


def _match_stage_cells(r: dict) -> list[str]:
    """A matcher's row of the match-stage table."""
    same = f"**no**: {r['matches0_differing']} of {r['matches0_entries']} entries differ"
    return [r["matcher"], _fmt(r["pairs_per_s_single"], 2), f"{_fmt(r['pairs_per_s_batched'], 2)} ({r['batch_size']})",
            _fmt(r["speedup"], 2), "yes" if r["same_matches0"] else same, _fmt(r["matches_per_pair"])]


def targets(result: dict) -> list[dict]:
    """The issue's goals, checked against this run where it measured them."""
    out = []
    rows = {(r["matcher"], r["n"]): r for r in result["matchers"]}
    if (PROFILED, 2000) in rows:
        x = rows[PROFILED, 2000]["single"]["x_floor"]
        out.append({"target": "LeCoT N=2000 within 1.5x of its FLOP floor", "measured": f"{x:.2f}x", "met": x <= 1.5})
    lecot = sorted((n, r) for (name, n), r in rows.items() if name == PROFILED)
    if len(lecot) >= 2:
        (n_lo, lo), (n_hi, hi) = lecot[0], lecot[-1]
        for what, peak_lo, peak_hi in (("net", lo.get("net_peak_mib"), hi.get("net_peak_mib")),
                                       ("matcher (with 1-NN)", lo["single"]["peak_mib"], hi["single"]["peak_mib"])):
            grow = (peak_hi or 0) / max(peak_lo or 0, 1e-9)
            out.append({"target": f"LeCoT {what} memory linear in N: N x{n_hi / n_lo:.0f} ({n_lo} -> {n_hi})",
                        "measured": f"memory x{grow:.1f}", "met": grow <= 1.5 * n_hi / n_lo})
    if (PROFILED, 8192) in rows:
        peak = rows[PROFILED, 8192]["single"]["peak_mib"]
        out.append({"target": "LeCoT N=8192 peak under 2 GiB", "measured": f"{peak:.0f} MiB", "met": peak < 2048})
    for r in result.get("match_stage", {"rows": []})["rows"]:
        out.append({"target": f"match stage ({r['matcher']}) batched >= 2x one pair at a time",
                    "measured": f"x{r['speedup']:.2f}", "met": r["speedup"] >= 2})
        out.append({"target": f"match stage ({r['matcher']}) batched == unbatched matches0",
                    "measured": "identical" if r["same_matches0"] else
                    f"{r['matches0_differing']} of {r['matches0_entries']} entries differ", "met": r["same_matches0"]})
    return out


MODES = ("The other benchmarks of the command, each with its own --help: --pruner-cost (a pruner's steps on real "
         "features), --scale (every stage against the map size, local against Ray), --gpu-check (the report of a "
         "CUDA machine: equivalence, forward, training, localization), --peer hloc DIR (the "
         "nearest-neighbour kernel against an hloc checkout), --peer hloc DIR --e2e (the pipeline against hloc's).")


def parse_args(argv):
    parser = argparse.ArgumentParser(prog="python -m loc_pipeline.bench", description=__doc__.splitlines()[0],
                                     epilog=MODES)
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    parser.add_argument("--out", type=Path, default=Path("outputs") / "bench",
                        help="folder for bench.json and bench.md, the only files written (default outputs/bench)")
    parser.add_argument("--sizes", type=int, nargs="+")
    parser.add_argument("--quick", action="store_true", help="tiny sizes, one repeat: a smoke test")
    parser.add_argument("--matchers", nargs="+", default=MATCHERS, choices=BENCH_PRESETS,
                        help="presets to time (default: " + " ".join(MATCHERS) + ")")
    parser.add_argument("--threads", type=int, help="torch threads (default: torch's)")
    parser.add_argument("--repeats", type=int, help="timed calls per measurement, at most (default 5, quick 1)")
    parser.add_argument("--budget", type=float, default=2.0, help="seconds after which repeats stop")
    parser.add_argument("--match-keypoints", type=int, help="keypoints per image of the match-stage features")
    parser.add_argument("--batch-size", type=int, default=8, help="batch_size of the batched match stage")
    parser.add_argument("--matchers-only", action="store_true",
                        help="only the matchers' table (no RANSAC, match stage, profile or thread scaling)")
    return parser.parse_args(argv)


def bench_rest(result: dict, args, sizes, repeats, budget, keypoints, device, log) -> None:
    """RANSAC, the match stage, LeCoT's profile and thread scaling, added to ``result``."""
    result["ransac"] = bench_ransac(sizes, repeats, budget, log)
    with tempfile.TemporaryDirectory(dir=args.out) as work:
        result["match_stage"] = bench_match_stage(args.matchers, Path(work), args.quick, keypoints, args.batch_size,
                                                  1 if args.quick else 3, device, log)
    if PROFILED in args.matchers:
        result["lecot_profile_n"] = 2000 if 2000 in sizes else sizes[len(sizes) // 2]
        result["lecot_profile"] = lecot_profile(result["lecot_profile_n"], device)
        result["thread_scaling"] = thread_scaling(result["lecot_profile_n"], device, args.quick, log)


def main(argv: list[str] | None = None) -> int:
    """Run every benchmark; write ``bench.json`` and ``bench.md`` to ``--out``."""
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parse_args(argv)
    try:
        device = check_device(args.device)
    except DeviceError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    quick = args.quick
    sizes = args.sizes or ([64] if quick else SIZES)
    repeats = args.repeats or (1 if quick else 5)
    budget = 0.0 if quick else args.budget
    keypoints = args.match_keypoints or (64 if quick else 1024)
    args.out.mkdir(parents=True, exist_ok=True)

    def log(msg):
        print(msg, flush=True)

    started = time.perf_counter()
    command = "python -m loc_pipeline.bench" + "".join(f" {shlex.quote(a)}" for a in argv)
    result = {"date": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), "command": command,
              "machine": machine(device),
              "memory_method": ("torch.cuda.max_memory_allocated" if device.type == "cuda" else
                                "high-water mark of torch CPU allocations from torch.profiler memory events "
                                "(profile_memory=True), above what was allocated before the call; allocations "
                                "outside torch's allocator (MKL/oneDNN scratch) are not seen")}
    gemm_shapes = [(256, 256, 256)] if quick else [(2048, 2048, 2048), (4096, 128, 384), (2048, 128, 128)]
    result["gemm_repeats"] = 2 if quick else 7
    result["gemm"] = gemm_rate(device, gemm_shapes, result["gemm_repeats"])
    log(f"GEMM: {result['gemm']['best_flops'] / 1e9:.1f} GFLOP/s (threads {torch.get_num_threads()})")
    result["matchers"] = bench_matchers(args.matchers, sizes, device, result["gemm"]["best_flops"], repeats, budget,
                                        quick, log)
    if not args.matchers_only:
        bench_rest(result, args, sizes, repeats, budget, keypoints, device, log)
    result["targets"] = targets(result)
    result["load_average_end"] = list(os.getloadavg()) if hasattr(os, "getloadavg") else None
    result["seconds"] = time.perf_counter() - started
    text = markdown(result)
    (args.out / "bench.json").write_text(json.dumps(result, indent=1, default=str))
    (args.out / "bench.md").write_text(text)
    log(f"wrote {args.out / 'bench.json'}, {args.out / 'bench.md'} ({result['seconds']:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
