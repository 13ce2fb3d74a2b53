"""A localization run read back from its outputs folder: errors, recalls, the worst queries and their 2D-3D
inliers, and ``save_plots`` (the CLI's ``--plots``)."""
from __future__ import annotations

import csv
import json
import logging
import shlex
import textwrap
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from matplotlib.figure import Figure

from .curves import plot_cumulative_errors
from .figures import INLIER_COLOUR, OUTLIER_COLOUR, PLOT_FILES, as_rgb, new_figure, read_image, save_figure
from .tables import plot_threshold_table

logger = logging.getLogger("loc_pipeline")


@dataclass
class RunSplit:
    """Where one split of a run keeps its files (absolute paths); ``queries`` maps names to cameras."""

    name: str
    features: Path
    pairs_loc: Path
    matches_loc: Path
    sfm: Path
    results: Path
    log: Path
    errors: Path
    image_dir: Path | None = None
    queries: dict = field(default_factory=dict)
    warning: str | None = None


@dataclass
class Run:
    """A localization run read from its manifest.json."""

    path: Path
    manifest: dict
    label: str
    splits: list[RunSplit]
    thresholds: list[tuple[float, float]]

    @property
    def summaries(self) -> dict[str, dict]:
        return self.manifest.get("evaluation", {}).get("summary", {})


def _resolve(value: str | None, run_dir: Path) -> Path | None:
    """A manifest path, absolute or relative to the folder the CLI ran in (an ancestor of the run)."""
    if value is None:
        return None
    p = Path(value)
    if p.is_absolute() or p.exists():
        return p.resolve() if p.exists() else p
    for base in (run_dir, *run_dir.parents):
        if (base / p).exists():
            return (base / p).resolve()
    return run_dir / p.name


def _guess_data_dir(manifest: dict, run_dir: Path) -> Path | None:
    command = manifest.get("command", "")
    try:
        argv = shlex.split(command)
    except ValueError:
        argv = []
    if "--data-dir" in argv[:-1]:
        return _resolve(argv[argv.index("--data-dir") + 1], run_dir)
    from ..datasets import DEFAULT_DATA_DIRS
    default = DEFAULT_DATA_DIRS.get(manifest.get("dataset", ""))
    return _resolve(default, run_dir) if default else None


def _split_queries(manifest_value, data_dir: Path | None, run_dir: Path) -> dict:
    from ..formats.io import read_query_list
    if manifest_value:
        path = _resolve(manifest_value, run_dir)
        if path is not None and path.exists():
            return dict(read_query_list(path))
    if data_dir is not None and (data_dir / "queries").exists():
        from ..datasets.layout import read_queries
        return dict(read_queries(data_dir)[0])
    return {}


def load_run(path: Path, image_dir: Path | None = None, data_dir: Path | None = None) -> Run:
    """Read a run folder (or its manifest.json); one RunSplit per split of a multi-split run.

    Query images and intrinsics (for the 2D-3D inliers) come from the manifest's ``image_dir`` and ``queries``
    when it has them, else from ``image_dir`` / ``data_dir`` (Aachen-like layout), else the dataset's default
    folder or the ``--data-dir`` of the recorded command.
    """
    path = Path(path)
    manifest_path = path if path.suffix == ".json" else path / "manifest.json"
    if not manifest_path.exists():
        raise FileNotFoundError(f"{manifest_path}: no manifest (run python -m loc_pipeline.localize first)")
    manifest = json.loads(manifest_path.read_text())
    run_dir = manifest_path.parent.resolve()
    data_dir = Path(data_dir) if data_dir else _guess_data_dir(manifest, run_dir)
    results = manifest["results"]
    split_names = list(results) if isinstance(results, dict) else [next(iter(manifest.get("evaluation", {})
                                                                            .get("summary", {"": 0})))]

    def field_of(key, split):
        value = manifest.get(key)
        return value.get(split) if isinstance(value, dict) else value

    splits = []
    for name in split_names:
        res = _resolve(field_of("results", name), run_dir)
        if res is None:
            raise FileNotFoundError(f"{manifest_path}: no results path for split '{name}'")
        img = field_of("image_dir", name)
        img = _resolve(img, run_dir) if img else (Path(image_dir) if image_dir else
                                                  data_dir / "images_upright" if data_dir else None)
        splits.append(RunSplit(
            name=name, features=_resolve(field_of("features", name), run_dir),
            pairs_loc=_resolve(field_of("pairs_loc", name), run_dir),
            matches_loc=_resolve(field_of("matches_loc", name), run_dir),
            sfm=_resolve(field_of("sfm", name), run_dir),
            results=res, log=_resolve(field_of("log", name), run_dir), errors=res.parent / "errors.csv",
            image_dir=img if img is not None and img.exists() else None,
            queries=_split_queries(field_of("queries", name), data_dir, run_dir), warning=field_of("warning", name)))
    thresholds = [tuple(t) for t in manifest.get("evaluation", {}).get("thresholds", [])]
    matcher = manifest.get("matcher_preset") or manifest.get("config", {}).get("matcher", {}).get("name", run_dir.name)
    return Run(path=run_dir, manifest=manifest, label=matcher, splits=splits, thresholds=thresholds)


def read_errors(path: Path) -> dict[str, tuple[str, float, float]]:
    """errors.csv as ``{name: (condition, e_t in m, e_R in degrees)}``."""
    with open(path, newline="") as f:
        return {r["name"]: (r["condition"], float(r["error_t_m"]), float(r["error_R_deg"]))
                for r in csv.DictReader(f)}


def run_errors(run: Run, with_all: bool = True) -> dict[str, np.ndarray]:
    """(N, 2) errors per condition over every split of a run (plus 'all' when there are several conditions)."""
    per: dict[str, list] = {}
    for split in run.splits:
        if split.errors.exists():
            for cond, et, er in read_errors(split.errors).values():
                per.setdefault(cond, []).append((et, er))
    out = {c: np.array(v, np.float64).reshape(-1, 2) for c, v in sorted(per.items())}
    if with_all and len(out) > 1:
        out["all"] = np.concatenate(list(out.values()))
    return out


def run_summaries(runs: Sequence[Run]) -> dict[str, dict]:
    """``{row label: {condition: summary}}`` of several runs, one row group per (run, split)."""
    out = {}
    for run in runs:
        for split, summary in run.summaries.items():
            out[run.label if len(run.summaries) == 1 else f"{run.label} · {split}"] = summary
    return out


def worst_queries(run: Run, k: int = 6) -> list[tuple[RunSplit, str]]:
    """The ``k`` queries with the largest errors (failed first), else the fewest inliers when there is no GT."""
    scored = []
    for split in run.splits:
        if split.errors.exists():
            for name, (_, et, er) in read_errors(split.errors).items():
                scored.append(((not np.isfinite(et), er / 10 + et, 0), split, name))
        elif split.log is not None and split.log.exists():
            from ..localization import read_log
            for name, row in read_log(split.results).items():
                scored.append(((row["success"] == "0", -int(row["num_inliers"]), 0), split, name))
    scored.sort(key=lambda s: s[0], reverse=True)
    return [(split, name) for _, split, name in scored[:k]]


# --------------------------------------------------------------------------------------------------- 2D-3D
@dataclass
class QueryInliers:
    """A query's 2D-3D matches (hloc pixel convention) and which are inliers of its estimated pose."""

    name: str
    image: np.ndarray | None
    points2D: np.ndarray
    inliers: np.ndarray
    success: bool
    condition: str | None = None
    error_t: float | None = None
    error_R: float | None = None
    num_keypoints: int = 0


def query_inliers(split: RunSplit, query: str, ransac_max_error: float = 12.0) -> QueryInliers:
    """Recompute a query's 2D-3D matches from the run's files and mark those its estimated pose explains.

    A match is an inlier when it reprojects within ``ransac_max_error`` px under the pose in results.txt
    (the localization's RANSAC threshold), so the drawn inliers are those of the pose that was evaluated.
    A split whose triangulation failed (no sfm in the manifest) has no 2D-3D matches.
    """
    import pycolmap
    from ..formats.io import get_keypoints, open_h5, parse_retrieval, read_poses
    from ..localization import correspondences_2d3d
    kp = get_keypoints(split.features, query)
    idx, ids = np.zeros(0, np.int64), np.zeros(0, np.int64)
    if split.sfm is not None and split.sfm.exists() and split.matches_loc is not None:
        rec = pycolmap.Reconstruction(str(split.sfm))
        name_to_id = {im.name: i for i, im in rec.images.items()}
        retrieval = parse_retrieval(split.pairs_loc)
        db_ids = [name_to_id[n] for n in retrieval.get(query, []) if n in name_to_id]
        with open_h5(split.matches_loc) as f:
            idx, ids = correspondences_2d3d(rec, f, query, db_ids)
    poses = {n.split("/")[-1]: p for n, p in read_poses(split.results).items()} if split.results.exists() else {}
    pose = poses.get(query.split("/")[-1])
    inliers = np.zeros(len(idx), bool)
    camera = split.queries.get(query)
    if pose is not None and camera is not None and len(idx):
        xyz = np.array([rec.points3D[j].xyz for j in ids], np.float64)
        cam = xyz @ pose.rotation.matrix().T + pose.translation
        front = cam[:, 2] > 1e-6
        proj = np.full((len(idx), 2), np.inf)
        if front.any():
            proj[front] = camera.img_from_cam(cam[front])
        err = np.linalg.norm(proj - (kp[idx] + 0.5), axis=1)
        inliers = front & (err <= ransac_max_error)
    elif pose is not None:
        warnings.warn(f"{query}: no intrinsics for this query, cannot tell inliers from outliers")
    image = None
    if split.image_dir is not None and (split.image_dir / query).exists():
        image = read_image(split.image_dir / query)
    err_row = read_errors(split.errors).get(query) if split.errors.exists() else None
    return QueryInliers(name=query, image=image, points2D=kp[idx] if len(idx) else np.zeros((0, 2)),
                        inliers=inliers, success=pose is not None, condition=err_row[0] if err_row else None,
                        error_t=err_row[1] if err_row else None, error_R=err_row[2] if err_row else None,
                        num_keypoints=len(kp))


def plot_query_gallery(items: Sequence[QueryInliers], *, ncols: int = 3,
                       title: str = "Queries with their 2D-3D matches", note: str | None = None) -> Figure:
    """One panel per query: 2D-3D inliers of the estimated pose in green, the other 2D-3D matches in red."""
    ncols = max(1, min(ncols, len(items)))
    nrows = max(1, -(-len(items) // ncols))
    fig = new_figure(4.6 * ncols, 3.9 * nrows + 0.4)
    axes = fig.subplots(nrows, ncols, squeeze=False).ravel()
    for ax in axes[len(items):]:
        ax.set_axis_off()
    for ax, q in zip(axes, items):
        if q.image is not None:
            ax.imshow(as_rgb(q.image))
        else:
            ax.set_facecolor("#f0f0f0")
            ax.text(0.5, 0.5, "image not found", transform=ax.transAxes, ha="center", va="center")
            ax.invert_yaxis()
        pts, inl = np.asarray(q.points2D).reshape(-1, 2), np.asarray(q.inliers, bool)
        ax.scatter(pts[~inl, 0], pts[~inl, 1], s=16, c=OUTLIER_COLOUR, edgecolors="white", linewidths=0.4,
                   marker="X", label=f"2D-3D outliers ({int((~inl).sum())})")
        ax.scatter(pts[inl, 0], pts[inl, 1], s=14, c=INLIER_COLOUR, edgecolors="white", linewidths=0.4,
                   label=f"2D-3D inliers ({int(inl.sum())})")
        ax.set_xticks([])
        ax.set_yticks([])
        if q.error_t is None:
            status = "localized" if q.success else "FAILED"
        elif not np.isfinite(q.error_t):
            status = "FAILED (no pose)"
        else:
            status = f"e_t {q.error_t:.2f} m, e_R {q.error_R:.2f}°"
        cond = f"[{q.condition}] " if q.condition else ""
        ax.set_title(f"{cond}{q.name.split('/')[-1]}\n{status}", fontsize=9,
                     color="black" if q.success else OUTLIER_COLOUR)
        ax.legend(loc="lower left", fontsize=7, framealpha=0.85, markerscale=2)
    fig.suptitle(title)
    if note:
        fig.supxlabel(textwrap.fill(note, int(25 * ncols)), fontsize=8, color=OUTLIER_COLOUR)
    return fig


# --------------------------------------------------------------------------------------------------- save_plots
def save_plots(outputs_dir: Path, num_queries: int = 6, data_dir: Path | None = None,
               image_dir: Path | None = None) -> list[Path]:
    """Write the standard figures of a run (manifest.json in ``outputs_dir``) as PNG next to its results.

    Cumulative error curves and the threshold table need the run's evaluation (ground truth); the gallery of the
    worst queries needs the query images and intrinsics (see ``load_run``). Figures that cannot be made are
    skipped with a log line.
    """
    outputs_dir = Path(outputs_dir)
    run = load_run(outputs_dir, image_dir=image_dir, data_dir=data_dir)
    written = []
    errors = run_errors(run)
    if errors:
        dataset = run.manifest.get("dataset", "")
        fig = plot_cumulative_errors({run.label: errors}, run.thresholds,
                                     title=f"Cumulative pose errors · {dataset} · {run.label}")
        written.append(save_figure(fig, outputs_dir / PLOT_FILES["cumulative"]))
    else:
        logger.info("plots: no errors.csv (no ground truth): skipping the cumulative error curves")
    if run.summaries:
        fig = plot_threshold_table(run_summaries([run]), run.thresholds,
                                   title=f"Localization recall · {run.manifest.get('dataset', '')} · {run.label}")
        written.append(save_figure(fig, outputs_dir / PLOT_FILES["thresholds"]))
    picks = worst_queries(run, num_queries)
    if picks and all(s.image_dir is not None and s.queries for s, _ in picks):
        max_error = run.manifest.get("config", {}).get("localization", {}).get("ransac_max_error", 12.0)
        items = [query_inliers(split, name, max_error) for split, name in picks]
        kind = "largest pose errors" if any(s.errors.exists() for s, _ in picks) else "fewest inliers"
        warnings_ = sorted({s.warning for s, _ in picks if s.warning})
        fig = plot_query_gallery(items, title=f"{len(items)} queries with the {kind} · {run.label} · "
                                              "2D-3D inliers of the estimated pose",
                                 note="; ".join(warnings_) if warnings_ else None)
        written.append(save_figure(fig, outputs_dir / PLOT_FILES["gallery"]))
    elif picks:
        logger.info("plots: query images or intrinsics not found: skipping the query gallery")
    return written
