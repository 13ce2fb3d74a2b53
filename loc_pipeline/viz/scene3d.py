"""An interactive 3D view of a map and its localized queries (plotly, as hloc's viewer).

The map's 3D points (a seeded uniform subsample above ``max_points``), its database cameras as grey frusta, each
localized query as a frustum coloured by its translation error (by its inlier count where there is no ground
truth), the ground-truth pose beside it, and a marker per query whose hover shows its name, errors and inliers.
plotly is an optional extra (``pip install -e ".[report]"``); ``plotly_available`` tells whether it is there.
"""
from __future__ import annotations

import importlib.util
import math
from dataclasses import dataclass
from typing import Sequence

import numpy as np

DB_COLOUR = "rgba(90, 90, 90, 0.55)"
GT_COLOUR = "rgb(30, 60, 200)"
FAILED_COLOUR = "rgb(215, 25, 28)"
ERROR_SCALE = "RdYlGn_r"
INLIER_SCALE = "Viridis"


def plotly_available() -> bool:
    return importlib.util.find_spec("plotly") is not None


@dataclass
class QueryPose:
    """One query for the 3D view: world-to-camera poses (pycolmap.Rigid3d) estimated and true, where known."""

    name: str
    camera: object | None
    estimate: object | None
    truth: object | None = None
    error_t: float | None = None
    error_R: float | None = None
    inliers: int | None = None
    condition: str | None = None


@dataclass
class SceneSample:
    """The points drawn and how they were chosen, for the page to say."""

    xyz: np.ndarray
    rgb: np.ndarray
    total: int

    @property
    def note(self) -> str:
        if len(self.xyz) == self.total:
            return f"all {self.total:,} 3D points"
        return f"{len(self.xyz):,} of {self.total:,} 3D points, drawn uniformly at random (seed 0)"


def sample_points(rec, max_points: int = 30000, seed: int = 0) -> SceneSample:
    """The reconstruction's points, at most ``max_points`` of them (a seeded uniform subsample)."""
    ids = np.array(sorted(rec.points3D), np.int64)
    total = len(ids)
    if total > max_points:
        ids = np.sort(np.random.default_rng(seed).choice(ids, max_points, replace=False))
    xyz = np.array([rec.points3D[int(i)].xyz for i in ids], np.float64).reshape(-1, 3)
    rgb = np.array([rec.points3D[int(i)].color for i in ids], np.uint8).reshape(-1, 3)
    return SceneSample(xyz=xyz, rgb=rgb, total=total)


def cam_from_world(image):
    """An image's world-to-camera pose (a method in pycolmap 4, an attribute before)."""
    pose = image.cam_from_world
    return pose() if callable(pose) else pose


def centre(pose) -> np.ndarray:
    R = np.asarray(pose.rotation.matrix(), np.float64)
    return -R.T @ np.asarray(pose.translation, np.float64)


def frustum_lines(pose, camera, size: float) -> np.ndarray:
    """Vertices (12, 3) of one frustum's wireframe with NaN rows as breaks: apex, image-plane rectangle at depth
    ``size``. Without intrinsics a 4:3 frustum with a 60° field of view is drawn."""
    if camera is not None:
        w, h = float(camera.width), float(camera.height)
        rays = np.asarray(camera.cam_from_img(np.array([[0, 0], [w, 0], [w, h], [0, h]], np.float64)))
    else:
        rays = np.array([[-0.58, -0.43], [0.58, -0.43], [0.58, 0.43], [-0.58, 0.43]])
    corners = np.concatenate([rays, np.ones((4, 1))], axis=1) * size
    R = np.asarray(pose.rotation.matrix(), np.float64)
    world = (corners - np.asarray(pose.translation, np.float64)) @ R
    c = centre(pose)
    nan = np.full(3, np.nan)
    return np.stack([world[0], world[1], world[2], world[3], world[0], c, world[1], nan,
                     world[2], c, world[3], nan])


def scene_up(poses: Sequence) -> list[float]:
    """The mean 'up' of the cameras (minus their image y axis) in world coordinates, for the initial view."""
    if not poses:
        return [0.0, 0.0, 1.0]
    ups = np.array([-np.asarray(p.rotation.matrix(), np.float64)[1] for p in poses])
    up = ups.mean(axis=0)
    norm = np.linalg.norm(up)
    return (up / norm).tolist() if norm > 1e-9 else [0.0, 0.0, 1.0]


def frustum_size(centres: np.ndarray, points: np.ndarray) -> float:
    """A frustum depth of 3 % of the scene's robust extent (5th–95th percentile of points and cameras)."""
    everything = np.concatenate([centres.reshape(-1, 3), points.reshape(-1, 3)])
    if len(everything) < 2:
        return 1.0
    lo, hi = np.percentile(everything, [5, 95], axis=0)
    return float(max(np.linalg.norm(hi - lo), 1e-6) * 0.03)


def _hover(q: QueryPose) -> str:
    cond = f"[{q.condition}] " if q.condition else ""
    lines = [f"<b>{cond}{q.name}</b>"]
    if q.estimate is None:
        lines.append("FAILED: no pose")
    elif q.error_t is not None and math.isfinite(q.error_t):
        lines.append(f"e_t {q.error_t:.3f} m, e_R {q.error_R:.2f}°")
    elif q.truth is None:
        lines.append("no ground truth")
    if q.inliers is not None:
        lines.append(f"{q.inliers} inliers")
    return "<br>".join(lines)


def _lines(poses_cameras, size: float) -> np.ndarray:
    parts = [frustum_lines(p, c, size) for p, c in poses_cameras]
    return np.concatenate(parts) if parts else np.zeros((0, 3))


def _colour_values(queries: Sequence[QueryPose], error_range: tuple[float, float]):
    """Per query a colour value, the colorbar's title and its ticks: log10 e_t with ground truth, else inliers."""
    by_error = any(q.error_t is not None for q in queries)
    if by_error:
        lo, hi = error_range
        values = [math.log10(min(max(q.error_t, lo), hi)) if q.error_t is not None and math.isfinite(q.error_t)
                  else math.log10(hi) for q in queries]
        ticks = [10.0 ** k for k in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)]
        bar = dict(title="e_t (m)", tickvals=[math.log10(t) for t in ticks], ticktext=[f"{t:g}" for t in ticks])
        return values, dict(colorscale=ERROR_SCALE, cmin=math.log10(lo), cmax=math.log10(hi), colorbar=bar)
    values = [float(q.inliers or 0) for q in queries]
    return values, dict(colorscale=INLIER_SCALE, cmin=0.0, cmax=max(values + [1.0]),
                        colorbar=dict(title="inliers"))


def _xyz(a: np.ndarray) -> dict:
    return dict(x=a[:, 0], y=a[:, 1], z=a[:, 2])


def map_traces(rec, sample: SceneSample, size: float, max_cameras: int = 2000, seed: int = 0) -> list:
    """The map: its sampled points in their colours and its database cameras as grey frusta."""
    import plotly.graph_objects as go
    images = [rec.images[i] for i in sorted(rec.images)]
    shown = images
    if len(images) > max_cameras:
        keep = np.sort(np.random.default_rng(seed).choice(len(images), max_cameras, replace=False))
        shown = [images[i] for i in keep]
    colours = [f"rgb({r},{g},{b})" for r, g, b in sample.rgb]
    points = go.Scatter3d(**_xyz(sample.xyz), mode="markers", name=sample.note, hoverinfo="skip",
                          marker=dict(size=2, color=colours, line=dict(width=0)))
    label = f"{len(images)} database cameras" if shown is images else \
        f"{len(shown)} of {len(images)} database cameras (seed 0)"
    lines = _lines([(cam_from_world(im), rec.cameras[im.camera_id]) for im in shown], size)
    cameras = go.Scatter3d(**_xyz(lines), mode="lines", name=label, hoverinfo="skip",
                           line=dict(color=DB_COLOUR, width=1.5))
    return [points, cameras]


def query_traces(queries: Sequence[QueryPose], size: float, error_range: tuple[float, float] = (0.01, 10.0)) -> list:
    """The queries: estimated frusta coloured by error (or inliers), ground-truth frusta, hover markers."""
    import plotly.graph_objects as go
    traces = []
    truth = [(q.truth, q.camera) for q in queries if q.truth is not None]
    if truth:
        traces.append(go.Scatter3d(**_xyz(_lines(truth, size)), mode="lines", hoverinfo="skip",
                                   name=f"ground truth ({len(truth)})", line=dict(color=GT_COLOUR, width=2)))
    located = [q for q in queries if q.estimate is not None]
    values, scale = _colour_values(located, error_range)
    if located:
        per_vertex = np.repeat(np.asarray(values, np.float64), 12)
        lines = _lines([(q.estimate, q.camera) for q in located], size)
        traces.append(go.Scatter3d(**_xyz(lines), mode="lines", hoverinfo="skip", showlegend=False,
                                   line=dict(color=per_vertex, width=4, colorscale=scale["colorscale"],
                                             cmin=scale["cmin"], cmax=scale["cmax"])))
        marks = np.array([centre(q.estimate) for q in located])
        traces.append(go.Scatter3d(**_xyz(marks), mode="markers", name=f"localized queries ({len(located)})",
                                   text=[_hover(q) for q in located], hovertemplate="%{text}<extra></extra>",
                                   marker=dict(size=4, color=values, **scale)))
    failed = [q for q in queries if q.estimate is None and q.truth is not None]
    if failed:
        marks = np.array([centre(q.truth) for q in failed])
        traces.append(go.Scatter3d(**_xyz(marks), mode="markers", name=f"failed queries ({len(failed)}, at GT)",
                                   text=[_hover(q) for q in failed], hovertemplate="%{text}<extra></extra>",
                                   marker=dict(size=5, color=FAILED_COLOUR, symbol="x")))
    return traces


def plot_scene(rec, queries: Sequence[QueryPose] = (), *, max_points: int = 30000, max_cameras: int = 2000,
               title: str | None = None, error_range: tuple[float, float] = (0.01, 10.0), height: int = 680):
    """The 3D view of a pycolmap Reconstruction (or its folder) and, optionally, localized queries.

    Works for a localization run's map, a ``loc_pipeline.reconstruct`` model (``OUT/sfm``) and in notebooks
    (``fig.show()``). Returns a plotly Figure; raises ImportError naming the extra when plotly is absent.
    """
    if not plotly_available():
        raise ImportError('the 3D view needs plotly: pip install -e ".[report]" (or pip install plotly)')
    import plotly.graph_objects as go
    import pycolmap
    if not isinstance(rec, pycolmap.Reconstruction):
        rec = pycolmap.Reconstruction(str(rec))
    sample = sample_points(rec, max_points)
    poses = [cam_from_world(rec.images[i]) for i in sorted(rec.images)]
    centres = np.array([centre(p) for p in poses]).reshape(-1, 3)
    size = frustum_size(centres, sample.xyz)
    fig = go.Figure(map_traces(rec, sample, size, max_cameras) + query_traces(queries, size, error_range))
    fig.update_layout(
        title=title, height=height, margin=dict(l=0, r=0, t=40 if title else 10, b=0),
        legend=dict(x=0.01, y=0.99, bgcolor="rgba(255,255,255,0.8)"), uirevision="scene",
        scene=dict(aspectmode="data", xaxis=dict(visible=False), yaxis=dict(visible=False),
                   zaxis=dict(visible=False), camera=dict(up=dict(zip("xyz", scene_up(poses))))))
    return fig
