"""``python -m loc_pipeline.report OUTPUTS``: one self-contained HTML page per run, ``OUTPUTS/report.html``.

The page holds the accuracy table (``table.md``), the standard figures (``viz.save_plots``: cumulative errors,
recall per threshold, the worst queries with their 2D-3D matches) as inline PNG, an interactive 3D view of the
map and the queries (``viz.scene3d``, with the plotly bundle inlined), and the run's timings and versions. It
needs no network and no server: open it in a browser from the disk. Without plotly the 3D view is a note that
says how to install it. ``localize`` writes it after every run (``--no-report`` skips); a folder written by
``loc_pipeline.reconstruct`` gets a page with its map alone.
"""
from __future__ import annotations

if __name__ == "__main__":  # a command: its process set up before torch and pycolmap load OpenMP
    from loc_pipeline.runtime.cli import configure_process
    configure_process()

import argparse
import base64
import datetime
import html
import json
import logging
import math
import shlex
import sys
from pathlib import Path

import numpy as np

from .formats.io import atomic_write_text, read_poses

logger = logging.getLogger("loc_pipeline")

REPORT_FILE = "report.html"
MAX_POINTS = 30000
STYLE = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:1.5em auto;max-width:1200px;
color:#222;padding:0 1em}
h1{font-size:1.5em;margin-bottom:.2em}h2{font-size:1.2em;margin-top:1.6em;border-bottom:1px solid #ddd}
table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:.25em .6em;text-align:right}
th{background:#f3f3f3}td:first-child,th:first-child{text-align:left}
.meta{color:#555;font-size:.9em}.note{background:#fff6dd;border:1px solid #e8cf7a;padding:.5em .8em}
img{max-width:100%;height:auto;border:1px solid #eee}code{background:#f4f4f4;padding:0 .2em}
.scene3d{width:100%;min-height:400px;border:1px solid #ddd}
"""


def markdown_tables(text: str) -> str:
    """table.md as HTML: each ``| a | b |`` block a table (header row first), bold lines as headings."""
    out, rows = [], []

    def flush():
        if rows:
            head, body = rows[0], rows[1:]
            out.append("<table class='accuracy'><thead><tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in head)
                       + "</tr></thead><tbody>" + "".join(
                           "<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
                       + "</tbody></table>")
            rows.clear()

    for line in text.splitlines():
        line = line.strip()
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if not all(set(c) <= set("-: ") for c in cells):
                rows.append(cells)
            continue
        flush()
        if line:
            out.append(f"<h3>{html.escape(line.strip('*'))}</h3>")
    flush()
    return "\n".join(out)


def table_cells(text: str) -> list[list[str]]:
    """The cells of every table row in table.md (header rows included), in order: what the page must show."""
    return [[c.strip() for c in line.strip().strip("|").split("|")] for line in text.splitlines()
            if line.strip().startswith("|") and not set(line.strip()) <= set("|-: ")]


def png_tag(path: Path, alt: str) -> str:
    data = base64.b64encode(Path(path).read_bytes()).decode("ascii")
    return f"<p><img alt='{html.escape(alt)}' src='data:image/png;base64,{data}'></p>"


def figures(outputs_dir: Path, num_queries: int) -> list[Path]:
    """The run's standard PNG figures: reused when newer than its manifest, else made by ``viz.save_plots``."""
    from .viz import PLOT_FILES, save_plots
    manifest_time = (outputs_dir / "manifest.json").stat().st_mtime
    existing = [outputs_dir / f for f in PLOT_FILES.values() if (outputs_dir / f).exists()]
    if existing and all(p.stat().st_mtime >= manifest_time for p in existing):
        return existing
    return save_plots(outputs_dir, num_queries=num_queries)


def ground_truth_file(manifest: dict, run_dir: Path) -> Path | None:
    """The run's ground-truth poses file: the command's ``--gt``, else ``DATA_DIR/gt/query_poses.txt``."""
    from .datasets import DEFAULT_DATA_DIRS
    try:
        argv = shlex.split(manifest.get("command", ""))
    except ValueError:
        argv = []
    candidates = []
    for flag in ("--gt", "--data-dir"):
        if flag in argv[:-1]:
            value = Path(argv[argv.index(flag) + 1])
            candidates.append(value if flag == "--gt" else value / "gt" / "query_poses.txt")
    default = DEFAULT_DATA_DIRS.get(manifest.get("dataset", ""))
    if default:
        candidates.append(Path(default) / "gt" / "query_poses.txt")
    for c in candidates:
        for base in (Path.cwd(), run_dir, *run_dir.parents):
            path = c if c.is_absolute() else base / c
            if path.is_file():
                return path
    return None


def _by_basename(d: dict) -> dict:
    return {**{k.split("/")[-1]: v for k, v in d.items()}, **d}


def query_poses(split, truth: dict | None) -> list:
    """The split's queries for the 3D view: estimate, ground truth, errors and inliers, matched by name."""
    from .localization import log_path, read_log
    from .viz import QueryPose, read_errors
    estimates = _by_basename(read_poses(split.results)) if split.results.exists() else {}
    errors = read_errors(split.errors) if split.errors.exists() else {}
    raw_log = read_log(split.results) if log_path(split.results).exists() else {}
    log, truth = _by_basename(raw_log), _by_basename(truth or {})
    names = list(split.queries) or list(errors) or list(raw_log)
    out = []
    for name in names:
        base = name.split("/")[-1]
        err = errors.get(name)
        row = log.get(name, log.get(base, {}))
        inliers = row.get("num_inliers")
        out.append(QueryPose(name=name, camera=split.queries.get(name), estimate=estimates.get(name,
                             estimates.get(base)), truth=truth.get(name, truth.get(base)),
                             error_t=err[1] if err else None, error_R=err[2] if err else None,
                             inliers=int(inliers) if inliers not in (None, "") else None,
                             condition=err[0] if err else None))
    return out


def truth_agrees(queries: list) -> bool:
    """Whether the ground truth reproduces errors.csv (e_t = distance of the centres) for every localized query;
    a poses file found beside the run but belonging to another scene fails this check."""
    from .viz.scene3d import centre
    for q in queries:
        if q.estimate is not None and q.truth is not None and q.error_t is not None and math.isfinite(q.error_t):
            if abs(float(np.linalg.norm(centre(q.estimate) - centre(q.truth))) - q.error_t) > 1e-3 * (1 + q.error_t):
                return False
    return True


def plotly_bundle() -> str:
    from plotly.offline import get_plotlyjs
    return "<script>" + get_plotlyjs() + "</script>"


def scene_div(fig, index: int) -> str:
    """A 3D figure as a div and the script that draws it; counts drawn scenes in ``body[data-scenes-ready]`` and
    their drawing time (ms, from the figure's script to plotly's promise) in ``body[data-scene-ms]``."""
    import plotly.io as pio
    spec = pio.to_json(fig, validate=False).replace("</", "<\\/")
    div = f"scene-{index}"
    return (f"<div id='{div}' class='scene3d'></div><script>(function(){{var t0=performance.now(),f={spec};"
            f"Plotly.newPlot('{div}',f.data,f.layout,{{responsive:true,displaylogo:false}}).then(function(){{"
            "var b=document.body;b.dataset.scenesReady=(+(b.dataset.scenesReady||0))+1;"
            "b.dataset.sceneMs=(+(b.dataset.sceneMs||0))+performance.now()-t0;});})();</script>")


def scene_sections(scenes: list[tuple[str, object, list]], max_points: int) -> tuple[str, str]:
    """(script bundle, HTML) of the 3D views; a note instead where plotly is not installed."""
    from .viz import plot_scene, plotly_available, sample_points
    if not scenes:
        return "", "<p class='note'>No map to show (the run has no reconstruction).</p>"
    if not plotly_available():
        return "", ("<p class='note'>The interactive 3D view needs plotly, which is not installed: "
                    "<code>pip install -e \".[report]\"</code> (or <code>pip install plotly</code>), then "
                    "<code>python -m loc_pipeline.report OUTPUTS</code>.</p>")
    parts = []
    for i, (name, rec, queries) in enumerate(scenes):
        sample = sample_points(rec, max_points)
        colour = "translation error (log scale)" if any(q.error_t is not None for q in queries) else \
            "inlier count (no ground truth)"
        head = f"<h3>{html.escape(name)}</h3>" if name else ""
        parts.append(f"{head}<p class='meta'>Drawn: {sample.note}; database cameras in grey; "
                     f"{len(queries)} queries coloured by {colour}" +
                     (", their ground-truth pose in blue" if any(q.truth is not None for q in queries) else "") +
                     ". Hover a query's marker for its name, errors and inliers; drag to turn, scroll to zoom.</p>"
                     + scene_div(plot_scene(rec, queries, max_points=max_points), i))
    return plotly_bundle(), "\n".join(parts)


def details(manifest: dict) -> str:
    """Timings, peak memory and versions of the run as a small table."""
    timings, memory = manifest.get("timings_s", {}), manifest.get("peak_rss_mib", {})
    rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{v:.1f}</td><td>{memory.get(k, '')}</td></tr>"
                   for k, v in timings.items())
    versions = ", ".join(f"{k} {v}" for k, v in manifest.get("versions", {}).items())
    return (f"<table><thead><tr><th>stage</th><th>seconds</th><th>peak RSS (MiB)</th></tr></thead>"
            f"<tbody>{rows}</tbody></table><p class='meta'>{html.escape(versions)}</p>")


def page(title: str, meta: str, sections: list[tuple[str, str]], head: str = "") -> str:
    body = "\n".join(f"<section><h2>{html.escape(h)}</h2>\n{content}</section>" for h, content in sections)
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
            f"<style>{STYLE}</style>{head}</head><body><h1>{html.escape(title)}</h1>"
            f"<p class='meta'>{meta}</p>\n{body}</body></html>\n")


def run_page(outputs_dir: Path, manifest: dict, gt: dict | None, max_points: int, num_queries: int) -> str:
    """The page of a localization run."""
    import pycolmap
    from .viz import load_run
    run = load_run(outputs_dir)
    gt = gt if gt is not None else {}
    if not gt and (gt_file := ground_truth_file(manifest, run.path)) is not None:
        logger.info("report: ground truth for the 3D view from %s", gt_file)
        gt = {split.name: read_poses(gt_file) for split in run.splits}
    table = outputs_dir / "table.md"
    sections = [("Accuracy", markdown_tables(table.read_text()) if table.exists() else
                 "<p class='note'>No ground truth: no accuracy table (poses are in results.txt).</p>")]
    scenes = []
    for split in run.splits:
        if split.sfm is None or not (split.sfm / "images.bin").exists():
            continue
        queries = query_poses(split, gt.get(split.name))
        if not truth_agrees(queries):
            logger.warning("WARNING: report: the ground truth found does not reproduce %s; not drawn "
                           "(pass --gt FILE)", split.errors)
            queries = query_poses(split, None)
        scenes.append((split.name if len(run.splits) > 1 else "", pycolmap.Reconstruction(str(split.sfm)), queries))
    bundle, scene_html = scene_sections(scenes, max_points)
    sections.append(("3D view: the map and the localized queries", scene_html))
    pngs = figures(outputs_dir, num_queries)
    sections.append(("Figures", "\n".join(png_tag(p, p.stem) for p in pngs) or
                     "<p class='note'>No figures could be made (see the log).</p>"))
    sections.append(("Run", details(manifest)))
    when = datetime.datetime.fromtimestamp((outputs_dir / "manifest.json").stat().st_mtime, datetime.timezone.utc)
    meta = (f"{html.escape(str(outputs_dir))} · written {when:%Y-%m-%d %H:%M} UTC · "
            f"<code>{html.escape(manifest.get('command', ''))}</code>")
    return page(f"Localization · {manifest.get('dataset', '')} · {run.label}", meta, sections, bundle)


def map_page(outputs_dir: Path, manifest: dict, max_points: int) -> str:
    """The page of a ``loc_pipeline.reconstruct`` folder: its statistics and its map in 3D."""
    import pycolmap
    sfm = Path(manifest["sfm"])
    sfm = sfm if sfm.is_absolute() or sfm.exists() else outputs_dir / "sfm"
    stats = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
                    for k, v in manifest.get("stats", {}).items())
    bundle, scene_html = scene_sections([("", pycolmap.Reconstruction(str(sfm)), [])], max_points)
    sections = [("Reconstruction", f"<table><tbody>{stats}</tbody></table>"), ("3D view: the map", scene_html),
                ("Run", details(manifest))]
    return page(f"Reconstruction · {outputs_dir.name}", html.escape(str(sfm)), sections, bundle)


def write_report(outputs_dir: Path, gt: dict | None = None, max_points: int = MAX_POINTS,
                 num_queries: int = 6) -> Path:
    """Write ``OUTPUTS/report.html`` for a run folder (or a reconstruct folder); returns its path.

    ``gt`` maps a split name to its ground-truth poses; without it they are read from the run's ``--gt`` or its
    dataset's ``gt/query_poses.txt`` where those exist.
    """
    outputs_dir = Path(outputs_dir)
    manifest_path = outputs_dir / "manifest.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{manifest_path}: no manifest (run python -m loc_pipeline.localize first)")
    manifest = json.loads(manifest_path.read_text())
    if "results" in manifest:
        text = run_page(outputs_dir, manifest, gt, max_points, num_queries)
    elif "sfm" in manifest:
        text = map_page(outputs_dir, manifest, max_points)
    else:
        raise ValueError(f"{manifest_path}: neither a localization run ('results') nor a reconstruction ('sfm')")
    path = outputs_dir / REPORT_FILE
    atomic_write_text(path, text)
    return path


def after_run(outputs_dir: Path, splits) -> None:
    """The report at the end of ``localize``; a failure to write it is a warning, never a failed run."""
    try:
        path = write_report(outputs_dir, {s.name: s.gt for s in splits if s.gt})
    except (ImportError, OSError, ValueError, RuntimeError) as err:
        logger.warning("WARNING: report not written: %s", err)
        return
    print(f"report: {path} ({path.stat().st_size / 2**20:.1f} MiB; open it in a browser)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m loc_pipeline.report", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("outputs", type=Path, help="a localize --outputs folder (or a reconstruct --outputs folder)")
    p.add_argument("--gt", type=Path, help="ground-truth poses (results format) for the 3D view")
    p.add_argument("--max-points", type=int, default=MAX_POINTS,
                   help=f"3D points drawn at most, a seeded uniform subsample above it (default {MAX_POINTS})")
    p.add_argument("--num-queries", type=int, default=6, help="worst queries in the gallery (default 6)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.max_points < 1:
        print(f"error: --max-points must be at least 1, got {args.max_points}", file=sys.stderr)
        return 2
    try:
        gt = None
        if args.gt is not None:
            poses = read_poses(args.gt)
            gt = {name: poses for name in _split_names(args.outputs)}
        path = write_report(args.outputs, gt, args.max_points, args.num_queries)
    except (FileNotFoundError, ValueError, KeyError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(f"report: {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return 0


def _split_names(outputs_dir: Path) -> list[str]:
    manifest = json.loads((Path(outputs_dir) / "manifest.json").read_text())
    results = manifest.get("results")
    if isinstance(results, dict):
        return list(results)
    return list(manifest.get("evaluation", {}).get("summary", {})) or [""]


if __name__ == "__main__":
    sys.exit(main())
