"""The report of a large run, measured: ``python tests/report_benchmark.py RUN FAKE [--queries 1000]``.

Builds the folder FAKE from a finished run RUN (e.g. the embedded scene's ``outputs/synthetic/NN-ratio``)
with as many queries as asked over the same map: RUN's own queries as they are, plus fake ones placed up to
3 m and 10° from a real query's ground truth, each with an estimate millimetres off it (so the worst
queries of the gallery stay RUN's real ones, whose features exist), their errors evaluated by
``loc_pipeline.evaluate`` into ``errors.csv`` and ``table.md``. Then it writes FAKE/report.html and opens it in
headless Chromium, and prints the page's size, the time to write it, and the time until the 3D view is drawn.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))


def small_rotation(rng, max_deg: float) -> np.ndarray:
    import pycolmap
    axis = rng.normal(size=3)
    angle = np.deg2rad(rng.uniform(0, max_deg))
    return pycolmap.Rotation3d(axis / np.linalg.norm(axis) * angle).matrix()


def make_pose(R: np.ndarray, t: np.ndarray):
    import pycolmap
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), t)


def fake_run(run: Path, fake: Path, num_queries: int, gt_file: Path | None = None, seed: int = 0) -> Path:
    """FAKE as described above; returns its ground-truth file."""
    from loc_pipeline import evaluate
    from loc_pipeline.formats.io import pose_to_line, read_poses, write_query_list
    from loc_pipeline.report import ground_truth_file
    from loc_pipeline.viz import load_run, read_errors
    rng = np.random.default_rng(seed)
    real = load_run(run)
    split = real.splits[0]
    manifest = json.loads((run / "manifest.json").read_text())
    gt = read_poses(gt_file or ground_truth_file(manifest, real.path))
    queries = list(split.queries.items())
    results = split.results.read_text()
    log = split.log.read_text().splitlines()
    conditions = {name: cond for name, (cond, _, _) in read_errors(split.errors).items()}
    fake.mkdir(parents=True, exist_ok=True)
    gt_lines = [pose_to_line(n, p) for n, p in gt.items()]
    extra_q, res_lines, log_lines = [], [], []
    for k in range(num_queries - len(queries)):
        name, camera = queries[k % len(queries)]
        base = gt[name]
        R0, t0 = np.asarray(base.rotation.matrix()), np.asarray(base.translation)
        c = -R0.T @ t0 + rng.uniform(-3, 3, 3)
        R = small_rotation(rng, 10) @ R0
        fname = f"query/fake/fake_{k:04d}.jpg"
        truth = make_pose(R, -R @ c)
        Re = small_rotation(rng, 0.2) @ R
        ce = c + rng.normal(size=3) * rng.uniform(0.0005, 0.005)
        gt_lines.append(pose_to_line(fname, truth))
        res_lines.append(pose_to_line(fname, make_pose(Re, -Re @ ce)))
        extra_q.append((fname, camera))
        conditions[fname] = "day" if k % 2 else "night"
        row = log[1].split(",")
        row[0] = fname
        log_lines.append(",".join(row))
    (fake / "gt.txt").write_text("".join(gt_lines))
    (fake / "results.txt").write_text(results + "".join(res_lines))
    (fake / "results_log.csv").write_text("\n".join(log + log_lines) + "\n")
    write_query_list(fake / "queries_with_intrinsics.txt", queries + extra_q)
    ev = evaluate.main(fake / "results.txt", fake / "gt.txt", conditions, real.thresholds, fake / "errors.csv")
    title = f"synthetic (fake {num_queries} queries) · {real.label}"
    (fake / "table.md").write_text(evaluate.format_table(ev["summary"], real.thresholds, title) + "\n")
    for key in ("features", "pairs_loc", "matches_loc", "sfm"):
        manifest[key] = str(getattr(split, key))
    manifest.update(results=str(fake / "results.txt"), log=str(fake / "results_log.csv"),
                    queries=str(fake / "queries_with_intrinsics.txt"), image_dir=str(split.image_dir),
                    evaluation={"thresholds": [list(t) for t in real.thresholds],
                                "summary": {next(iter(real.summaries)): ev["summary"]}})
    manifest["command"] = f"python tests/report_benchmark.py {run} {fake} --queries {num_queries}"
    (fake / "manifest.json").write_text(json.dumps(manifest, indent=1))
    return fake / "gt.txt"


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("run", type=Path)
    p.add_argument("fake", type=Path)
    p.add_argument("--queries", type=int, default=1000)
    p.add_argument("--gt", type=Path, help="RUN's ground truth (default: found as loc_pipeline.report does)")
    p.add_argument("--screenshot", type=Path)
    args = p.parse_args()
    from loc_pipeline import report
    from browser import DevTools, chromium_path, open_page
    if args.fake.exists():
        shutil.rmtree(args.fake)
    gt = fake_run(args.run, args.fake, args.queries, args.gt)
    start = time.perf_counter()
    assert report.main([str(args.fake), "--gt", str(gt)]) == 0
    written = time.perf_counter() - start
    page_path = args.fake / "report.html"
    tools = DevTools(chromium_path())
    try:
        page = open_page(tools, page_path, "document.body.dataset.scenesReady >= 1", timeout=120)
        drawing = float(page.evaluate("document.body.dataset.sceneMs")) / 1000
        if args.screenshot:
            args.screenshot.write_bytes(page.screenshot())
    finally:
        tools.close()
    print(f"{args.queries} queries: report.html {page_path.stat().st_size / 2**20:.1f} MiB, written in "
          f"{written:.1f} s; in headless Chromium: loaded {page.load_s:.2f} s, 3D view drawn {page.ready_s:.2f} s "
          f"after navigation, {drawing:.2f} s of it in plotly's drawing; console errors: {len(page.errors)} {page.errors[:3]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
