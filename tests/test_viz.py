"""loc_pipeline.viz on small synthetic inputs: figures carry a title, axis labels with units and a legend."""
from __future__ import annotations

import io
import json
import zlib  # noqa: F401  (before pycolmap: see loc_pipeline.viz.zlib_works)
from pathlib import Path

import numpy as np
import pycolmap
import pytest

pytest.importorskip("matplotlib")
from loc_pipeline import config, viz  # noqa: E402
from loc_pipeline.formats.io import write_poses, write_query_list  # noqa: E402
from matchers.training import metrics  # noqa: E402


def texts(fig) -> str:
    """Every title, suptitle, axis label, colourbar label, legend entry and table cell of a figure."""
    out = [fig._suptitle.get_text() if fig._suptitle else "", fig._supxlabel.get_text() if fig._supxlabel else ""]
    for ax in fig.axes:
        out += [ax.get_title(), ax.get_xlabel(), ax.get_ylabel()]
        if ax.get_legend():
            out += [t.get_text() for t in ax.get_legend().get_texts()]
        out += [t.get_text() for t in ax.texts]
        for table in ax.tables:
            out += [c.get_text().get_text() for c in table.get_celld().values()]
    return "\n".join(out)


def not_blank(fig) -> np.ndarray:
    from PIL import Image
    img = np.asarray(Image.open(io.BytesIO(viz.figure_png(fig, dpi=50))).convert("L"), np.float64)
    assert img.var() > 50
    return img


def image(seed=0, h=120, w=160):
    return (np.random.default_rng(seed).random((h, w, 3)) * 255).astype(np.uint8)


def test_plot_matches_values_colourbar_and_legend():
    rng = np.random.default_rng(0)
    kp0, kp1 = rng.random((50, 2)) * [160, 120], rng.random((50, 2)) * [160, 120]
    fig = viz.plot_matches(image(0), image(1), kp0, kp1, rng.random(50) * 10, log=True,
                           value_label="GT epipolar error (px)", title="pair", names=("a.jpg", "b.jpg"), mark=4)
    t = texts(fig)
    assert "pair" in t and "a.jpg" in t and "GT epipolar error (px)" in t and "matches (50)" in t
    not_blank(fig)


def test_plot_matches_kept_and_pruned_legend():
    rng = np.random.default_rng(1)
    kept = np.arange(40) % 4 == 0
    fig = viz.plot_matches(image(), image(2, h=100), rng.random((40, 2)) * 100, rng.random((40, 2)) * 90,
                           kept=kept, title="kept", max_lines=6)
    t = texts(fig)
    assert "kept (10, 6 drawn)" in t and "pruned (30, 3 drawn)" in t


def test_plot_match_stages_one_panel_per_stage():
    rng = np.random.default_rng(2)
    n = 32
    stages = [("N", np.ones(n, bool)), ("N/2", np.arange(n) < 16), ("N/4", np.arange(n) < 8)]
    fig = viz.plot_match_stages(image(), image(3), rng.random((n, 2)) * 100, rng.random((n, 2)) * 100, stages,
                                rng.random(n), value_label="confidence (0-1)", title="LeCoT")
    assert len([ax for ax in fig.axes if ax.get_title() in ("N", "N/2", "N/4")]) == 3
    assert "confidence (0-1)" in texts(fig) and "LeCoT" in texts(fig)


def test_plot_keypoints_axes_in_pixels():
    fig = viz.plot_keypoints(image(), np.random.default_rng(3).random((20, 2)) * 100, title="kp")
    t = texts(fig)
    assert "x (px)" in t and "y (px)" in t and "keypoints (20)" in t and "kp" in t
    fig = viz.plot_keypoints(image(), np.random.default_rng(3).random((20, 2)) * 100, np.arange(20),
                             value_label="score (unitless)")
    assert "score (unitless)" in texts(fig)


def test_plot_cumulative_errors_units_and_plateau():
    errors = {"nn": {"day": np.array([[0.1, 1.0], [0.2, 2.0], [np.inf, 180.0], [1.0, 5.0]]),
                     "night": np.array([[0.5, 3.0], [np.inf, 180.0]])},
              "lecot": {"day": np.array([[0.05, 0.5], [0.3, 1.0], [0.4, 2.0], [2.0, 4.0]])}}
    fig = viz.plot_cumulative_errors(errors, [(0.25, 2.0), (0.5, 5.0)], title="curves")
    t = texts(fig)
    assert "translation error (m" in t and "rotation error (°" in t and "queries with a smaller error (%)" in t
    assert "nn · day (3/4 localized)" in t and "lecot · day (4/4 localized)" in t and "thresholds" in t
    day = next(line for line in fig.axes[0].lines if line.get_label().startswith("nn · day"))
    assert max(day.get_ydata()) == pytest.approx(75.0)
    not_blank(fig)


def test_threshold_table_rows_per_run_and_condition():
    s = {"recall": [50.0, 75.0], "num_localized": 3, "num_queries": 4, "median_t": 0.2, "median_R": 1.5}
    fig = viz.plot_threshold_table({"nn": {"all": s, "day": s}, "lecot": {"day": s}}, [(0.25, 2.0), (0.5, 5.0)],
                                   title="recall table")
    t = texts(fig)
    assert "recall table" in t and "(0.25m, 2°)" in t and "median e_t (m)" in t and "median e_R (°)" in t
    assert t.count("75.0") == 3 and "3/4" in t
    cells = fig.axes[0].tables[0].get_celld()
    assert cells[(1, 1)].get_text().get_text() == "day" and cells[(2, 1)].get_text().get_text() == "all"


def test_pose_eval_and_precision_recall_tables():
    fig = viz.plot_pose_eval_table([("lecot", {"precision": 0.5, "recall": 0.25, "fscore": 1 / 3,
                                               "mAP5_noransac": 0.1, "mAP20_noransac": 0.2}),
                                    ("NN + RANSAC", {"mAP5_ransac": 0.3})], 7)
    t = texts(fig)
    assert "precision (%)" in t and "50.00" in t and "—" in t and "7 pairs" in t
    gt = np.array([1, 1, 0, 0], bool)
    assert metrics.precision_recall(np.array([1, 0, 1, 0], bool), gt, th=None) == (0.5, 0.5)  # gt: a mask
    assert metrics.precision_recall(np.array([1, 0, 1, 0], bool), np.where(gt, 0.0, 1.0)) == (0.5, 0.5)  # residuals
    fig = viz.pair_precision_recall_table([("nn", np.array([1, 0, 1, 0], bool), gt)], 2)
    assert "50.0" in texts(fig) and "4 px" in texts(fig)


def test_training_curves_from_log(tmp_path):
    log = tmp_path / "log.csv"
    log.write_text("iteration,loss,cls,geo,lr,skipped,val_mAP5,val_mAP20,val_precision,val_recall,val_fscore,"
                   "elapsed_s\n2,1.0,0.9,0.1,0.001,0,,,,,,0.5\n4,0.8,0.7,0.1,0.001,0,,,,,,1.0\n"
                   "4,,,,0.001,,0.1,0.3,0.4,0.5,0.45,1.2\n6,0.6,0.5,0.1,0.001,0,,,,,,1.5\n"
                   "6,,,,0.001,,0.2,0.4,0.5,0.6,0.55,1.8\n")
    fig = viz.plot_training_curves(log, title="tiny")
    t = texts(fig)
    assert "iteration" in t and "training loss" in t and "validation metric (%)" in t
    assert "total loss" in t and "mAP20° (no RANSAC)" in t and "tiny" in t
    loss = next(line for line in fig.axes[0].lines if line.get_label() == "total loss")
    assert list(loss.get_ydata()) == [1.0, 0.8, 0.6]
    not_blank(fig)


def test_epipolar_error_is_zero_for_true_correspondences():
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    pose0 = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0, 0, 1])), np.zeros(3))
    pose1 = pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0.1, 0, 0.995]) / np.linalg.norm([0.1, 0.995])),
                             np.array([1.0, 0.1, 0]))
    X = np.random.default_rng(0).random((20, 3)) * [4, 3, 1] + [-2, -1.5, 6]

    def project(pose):
        x = X @ pose.rotation.matrix().T + pose.translation
        return (x[:, :2] / x[:, 2:]) * 500 + [320, 240] - 0.5

    kp0, kp1 = project(pose0), project(pose1)
    assert viz.epipolar_error_px(kp0, kp1, K, K, pose0, pose1).max() < 1e-6
    shifted = viz.epipolar_error_px(kp0, kp1 + [0, 10], K, K, pose0, pose1)
    assert shifted.mean() > 1


def test_png_without_zlib_compressor_decodes():
    from PIL import Image
    rgb = (np.random.default_rng(0).random((70, 90, 3)) * 255).astype(np.uint8)
    back = np.asarray(Image.open(io.BytesIO(viz.png_uncompressed(rgb))))
    assert np.array_equal(back, rgb)
    assert viz.zlib_works()


@pytest.fixture
def tiny_run(tmp_path) -> Path:
    """A one-split run folder written by hand: 2 db images, 2 queries (one localized, one failed)."""
    import cv2
    import h5py
    from loc_pipeline.formats.io import names_to_pair
    width, height = 160, 120
    K = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    cam = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[100.0, 100.0, 80.0, 60.0])
    images = tmp_path / "data" / "images_upright"
    rng = np.random.default_rng(0)
    X = rng.random((30, 3)) * [4, 3, 0.5] + [-2, -1.5, 5]
    ident = pycolmap.Rotation3d(np.array([0.0, 0, 0, 1]))
    poses = {"db/a.jpg": pycolmap.Rigid3d(ident, np.zeros(3)), "db/b.jpg": pycolmap.Rigid3d(ident, [-0.5, 0, 0]),
             "query/day/q0.jpg": pycolmap.Rigid3d(ident, [-0.25, 0, 0]),
             "query/night/q1.jpg": pycolmap.Rigid3d(ident, [-0.1, 0, 0])}
    rec = pycolmap.Reconstruction()
    kps = {}
    for i, (name, pose) in enumerate(poses.items(), 1):
        (images / name).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(images / name), (rng.random((height, width, 3)) * 255).astype(np.uint8))
        x = X @ pose.rotation.matrix().T + pose.translation
        kps[name] = (x[:, :2] / x[:, 2:]) * 100 + [80, 60] - 0.5
        if name.startswith("db"):
            c = pycolmap.Camera(model="PINHOLE", width=width, height=height, params=[100.0, 100.0, 80.0, 60.0],
                                camera_id=i)
            rec.add_camera_with_trivial_rig(c)
            rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=i, image_id=i,
                                                            points2D=pycolmap.Point2DList([pycolmap.Point2D(p + 0.5)
                                                                                           for p in kps[name]])), pose)
    for j in range(len(X)):
        track = pycolmap.Track()
        track.add_element(1, j)
        track.add_element(2, j)
        rec.add_point3D(X[j], track)
    run = tmp_path / "run"
    (run / "sfm").mkdir(parents=True)
    rec.write(str(run / "sfm"))
    with h5py.File(run / "features.h5", "w") as f:
        for name, kp in kps.items():
            f.create_dataset(f"{name}/keypoints", data=kp.astype(np.float32))
    with h5py.File(run / "matches-loc.h5", "w") as f:
        for q in ("query/day/q0.jpg", "query/night/q1.jpg"):
            m = np.arange(len(X), dtype=np.int32)
            if q.endswith("q1.jpg"):
                m[5:] = -1
            f.create_dataset(f"{names_to_pair(q, 'db/a.jpg')}/matches0", data=m)
            f.create_dataset(f"{names_to_pair(q, 'db/a.jpg')}/matching_scores0", data=np.ones(len(X), np.float32))
    (run / "pairs-loc.txt").write_text("query/day/q0.jpg db/a.jpg\nquery/night/q1.jpg db/a.jpg\n")
    write_poses(run / "results.txt", {"query/day/q0.jpg": poses["query/day/q0.jpg"]})
    (run / "results_log.csv").write_text("name,success,num_db,num_matches,num_inliers,time_s\n"
                                         "query/day/q0.jpg,1,1,30,30,0.1\nquery/night/q1.jpg,0,1,5,0,0.1\n")
    (run / "errors.csv").write_text("name,condition,error_t_m,error_R_deg\nquery/day/q0.jpg,day,0.01,0.1\n"
                                    "query/night/q1.jpg,night,inf,180.0\n")
    write_query_list(run / "queries.txt", [(q, cam) for q in poses if q.startswith("query")])
    s = {"recall": [50.0, 50.0, 50.0], "num_localized": 1, "num_queries": 2, "median_t": 0.01, "median_R": 0.1}
    manifest = {"dataset": "custom", "config": {"matcher": {"name": "nearest_neighbor"},
                                                "localization": {"ransac_max_error": 12.0}},
                "features": str(run / "features.h5"), "pairs_loc": str(run / "pairs-loc.txt"),
                "matches_loc": str(run / "matches-loc.h5"), "sfm": "sfm", "results": str(run / "results.txt"),
                "log": str(run / "results_log.csv"), "image_dir": str(images), "queries": str(run / "queries.txt"),
                "evaluation": {"thresholds": [[0.25, 2], [0.5, 5], [5, 10]],
                               "summary": {"custom": {"day": s, "night": s, "all": s}}}}
    (run / "manifest.json").write_text(json.dumps(manifest))
    return run


def test_query_inliers_recomputed_from_the_files(tiny_run):
    run = viz.load_run(tiny_run)
    split = run.splits[0]
    assert split.sfm == (tiny_run / "sfm").resolve() and split.image_dir is not None and len(split.queries) == 2
    q0 = viz.query_inliers(split, "query/day/q0.jpg")
    assert q0.success and len(q0.inliers) == 30 and q0.inliers.all() and q0.image is not None
    q1 = viz.query_inliers(split, "query/night/q1.jpg")
    assert not q1.success and len(q1.inliers) == 5 and not q1.inliers.any()
    assert [name for _, name in viz.worst_queries(run, 2)] == ["query/night/q1.jpg", "query/day/q0.jpg"]
    fig = viz.plot_query_gallery([q1, q0], title="gallery")
    t = texts(fig)
    assert "FAILED" in t and "2D-3D inliers (30)" in t and "2D-3D outliers (5)" in t and "[day] q0.jpg" in t


def test_save_plots_writes_the_standard_figures(tiny_run):
    from PIL import Image
    paths = viz.save_plots(tiny_run)
    assert sorted(p.name for p in paths) == sorted(viz.PLOT_FILES.values())
    for p in paths:
        assert p.parent == tiny_run
        img = np.asarray(Image.open(p).convert("L"), np.float64)
        assert img.var() > 50


def _synthetic_pair(n: int, n_true: int, seed: int = 0) -> "viz.PairData":
    """n keypoints per image; the first n_true descriptors of image 1 are noisy copies of image 0's."""
    import torch
    rng = np.random.default_rng(seed)
    d0 = rng.normal(size=(128, n)).astype(np.float32)
    d1 = rng.normal(size=(128, n)).astype(np.float32)
    d1[:, :n_true] = d0[:, :n_true] + 0.1 * rng.normal(size=(128, n_true))
    feats = []
    for d in (d0, d1):
        kp = rng.uniform([0, 0], [640, 480], size=(n, 2)).astype(np.float32)
        feats.append({"keypoints": torch.from_numpy(kp)[None],
                      "descriptors": torch.from_numpy(d / np.linalg.norm(d, axis=0))[None],
                      "scores": torch.ones(1, n), "image_size": torch.tensor([[640, 480]]),
                      "scales": torch.from_numpy(rng.uniform(1, 8, size=(1, n)).astype(np.float32)),
                      "oris": torch.from_numpy(rng.uniform(-180, 180, size=(1, n)).astype(np.float32))})
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    return viz.PairData(("a.jpg", "b.jpg"), (image(0), image(1)), tuple(feats), (K, K), (None, None))


RATIO = {k: v for k, v in config.matcher_conf("lecot-ratio").items() if k != "name"}
PAPER = {k: v for k, v in config.matcher_conf("lecot-paper").items() if k != "name"}
WIDE_PRESET = {}


@pytest.mark.parametrize("conf", [RATIO, PAPER, WIDE_PRESET], ids=["ratio", "paper", "preset"])
@pytest.mark.parametrize("n_true", [200, 20], ids=["pruned", "small-input"])
def test_lecot_stages_final_mask_is_the_matchers_decision(conf, n_true):
    pair = _synthetic_pair(300, n_true)
    run = viz.run_matcher("lecot", pair, {"weights": "bundled", **conf})
    stages = viz.lecot_stages(run["model"], pair)
    np.testing.assert_array_equal(stages["masks"][-1], run["kept"])
    small = stages["masks"][0].sum() < run["model"].net.min_points
    assert len(stages["masks"]) == (2 if small else 4)  # given, [N/2, N/4,] kept
    assert small == (n_true == 20 and conf is RATIO), "only the NN-ratio candidates of the small-input pair are too few"
    if conf is PAPER:
        assert stages["masks"][0].sum() == 300
    if conf is WIDE_PRESET and not small:
        assert "wide candidates (ratio ≤ 0.95)" in stages["captions"][0] and "then prosac" in stages["captions"][-1]


@pytest.mark.parametrize("preset", ["lecot", "lecot-ratio", "oanet", "NN-ratio"])
def test_localize_args_run_a_pruner_untrained_when_its_file_is_missing(preset, tmp_path, monkeypatch):
    """Without the bundled file the notebooks' runs go on untrained, with a warning, and the CLI accepts the
    arguments: LeCoT's fitted order (in the file) gives way to its decision's."""
    import warnings

    import matchers
    import matchers.pruner
    from loc_pipeline.localize import build_parser, check_weights
    monkeypatch.setattr(matchers.pruner, "WEIGHTS_DIR", tmp_path / "none")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        argv = viz.localize_args(preset, tmp_path / "town", tmp_path / "out")
    untrained = matchers.section(preset)["name"] in matchers.pruner.BUNDLED
    assert ("matcher.weights=random" in argv) == untrained == bool(caught)
    args = build_parser().parse_args(argv)
    conf = config.load(None, args.overrides, args.matcher)
    check_weights(conf["matcher"])
